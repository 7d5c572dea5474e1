"""The report's views: one source for dose and times (the run summary when given, else the
frames by the same definitions), the holds table with plain-words reasons, x/y/z and
image-plane plots, and the estimate-vs-truth error when truth exists."""

from __future__ import annotations

import json
import re

import pytest

from vistad.cli import main
from vistad.report import analyse, build_report, holds_table, load_recording


def frame(i: int, sup: str, *, truth: bool = True) -> dict:
    s = 1.0 + 0.5 * i
    rec = {"frame": i, "t": 100.0 + i / 10, "supervisor": sup,
           "state": {"milestone": i // 10, "s_mm": s, "position_mm": [s, 2.0, 3.0]},
           "detection": {"u": 10.0 + i, "v": 50.0 + 0.5 * i, "confidence": 0.9},
           "latency_ms": {"end_to_end": 5.0}}
    if truth:
        rec["truth"] = {"s_mm": s + 0.2, "position_mm": [s + 0.3, 2.0, 3.4], "pixel": [10.0 + i + 3.0, 50.0 + 0.5 * i + 4.0]}
    return rec


STATES = ["ARMED"] * 5 + ["NAVIGATING"] * 20 + ["HOLD"] * 10 + ["NAVIGATING"] * 10 + ["DONE"] * 5
SUMMARY = {"result": "done", "navigation_time_s": 41.5, "xray_on_time_s": 4.9, "dose_mgy": 0.83, "holds": 1, "safe_stops": 0,
           "transitions": [{"t": 1.0, "from": "IDLE", "to": "ARMED", "reason": "arm"},
                           {"t": 1.5, "from": "ARMED", "to": "NAVIGATING", "reason": "start"},
                           {"t": 3.5, "from": "NAVIGATING", "to": "HOLD", "reason": "fri: fri_timeout"},
                           {"t": 9.5, "from": "HOLD", "to": "NAVIGATING", "reason": "resume"},
                           {"t": 11.0, "from": "NAVIGATING", "to": "DONE", "reason": "final goal reached"}]}


def write(tmp_path, frames, summary=None):
    p = tmp_path / "rec.jsonl"
    lines = [json.dumps(f) for f in frames]
    if summary is not None:
        lines.append(json.dumps({"event": "summary", "summary": summary}))
    p.write_text("\n".join(lines) + "\n")
    return p


def text(html: str) -> str:
    return re.sub(r"\s+", " ", re.sub(r"<[^>]+>", " ", html))


def test_the_summary_is_the_one_source_for_dose_times_and_hold_reasons(tmp_path):
    rec = load_recording(write(tmp_path, [frame(i, s) for i, s in enumerate(STATES)], SUMMARY))
    out = text(build_report(rec))
    assert "numbers from the run summary" in out
    assert "41.50 s" in out and "0.83 mGy" in out and "4.90 s" in out  # the summary's, not recomputed
    (h,) = holds_table(analyse(rec), rec.summary)
    assert h["state"] == "HOLD" and h["t"] == 3.5 and h["duration_s"] == pytest.approx(6.0)
    assert "robot link lost" in h["cause"] and "fri_timeout" not in h["cause"] and h["ended"].startswith("→ NAVIGATING")
    assert "robot link lost" in out


def test_without_a_summary_times_follow_the_summary_definition_and_holds_come_from_frames(tmp_path):
    rec = load_recording(write(tmp_path, [frame(i, s) for i, s in enumerate(STATES)]))
    a = analyse(rec)
    assert a["nav_span_s"] == pytest.approx(4.0)  # first NAVIGATING (frame 5) to DONE (frame 45), HOLD included
    assert a["navigating_s"] < a["nav_span_s"]
    (h,) = holds_table(a, None)
    assert h["state"] == "HOLD" and h["duration_s"] == pytest.approx(1.0) and "--summary" in h["cause"]
    out = text(build_report(rec))
    assert "numbers from the frames" in out and "4.00 s" in out


def test_position_image_plane_and_truth_error_views(tmp_path):
    rec = load_recording(write(tmp_path, [frame(i, s) for i, s in enumerate(STATES)]))
    a = analyse(rec)
    assert a["err_mm"] == pytest.approx([0.5] * len(STATES))  # |(0.3, 0, 0.4)|
    assert a["err_px"] == pytest.approx([5.0] * len(STATES))  # |(3, 4)|
    page = build_report(rec)
    for title in ("Position in the twin frame", "Image plane: detections", "Estimate vs truth"):
        assert title in page
    assert "position error median 0.50 mm" in text(page) and "detection error median 5.00 px" in text(page)
    no_truth = load_recording(write(tmp_path, [frame(i, s, truth=False) for i, s in enumerate(STATES)]))
    assert "No truth in this recording" in build_report(no_truth)


def test_summary_option_and_bad_summaries(tmp_path, capsys):
    rec = write(tmp_path, [frame(i, s) for i, s in enumerate(STATES)])
    summ = tmp_path / "summary.json"
    summ.write_text(json.dumps(SUMMARY))
    out = tmp_path / "r.html"
    assert main(["report", str(rec), "--summary", str(summ), "-o", str(out)]) == 0
    assert "0.83 mGy" in out.read_text()
    summ.write_text(json.dumps({**SUMMARY, "dose_mgy": "high"}))
    assert main(["report", str(rec), "--summary", str(summ), "-o", str(tmp_path / "r2.html")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "summary 'dose_mgy'" in err[0] and not (tmp_path / "r2.html").exists()
    summ.write_text("[1]")
    assert main(["report", str(rec), "--summary", str(summ)]) == 2
