"""``vistad report``: the HTML session report from a recording, and its bad-input errors."""

from __future__ import annotations

import argparse
import json
import re
import xml.etree.ElementTree as ET

import pytest

from tests.service.helpers import make_daemon
from vistad.errors import InputError
from vistad.report import (
    analyse,
    build_report,
    cmd_report,
    load_recording,
    nice_ticks,
    register,
)


def _args(recording, output=None, budget_ms=None, title=None):
    return argparse.Namespace(recording=recording, output=output, budget_ms=budget_ms, title=title)


@pytest.mark.looptime
async def test_report_from_a_real_recording(tmp_path):
    # a real recording: the test plugins navigate the straight twin to the end (virtual time)
    d = make_daemon(tmp_path, output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl"}})
    summary = await d.serve()
    path = tmp_path / "rec.jsonl"
    out = tmp_path / "out" / "report.html"
    assert cmd_report(_args(path, out, budget_ms=33.0)) == 0
    text = out.read_text()
    assert [p.name for p in out.parent.iterdir()] == ["report.html"]  # atomic: no temp file left
    # self-contained: no scripts, no external references
    assert "<script" not in text and not re.search(r'(src|href)="(https?:)?//', text)
    svgs = re.findall(r"<svg .*?</svg>", text, flags=re.DOTALL)
    for svg in svgs:
        ET.fromstring(svg)  # every chart is well-formed SVG
    titles = [re.search(r'aria-label="([^"]*)"', s).group(1) for s in svgs]
    assert titles[:6] == ["Trajectory along the vessel", "Milestone index", "Speed along the vessel",
                          "Position in the twin frame (estimate solid, truth dashed)",
                          "Image plane: detections (solid) and truth (dashed)", titles[5]]
    assert "Arm movements (commands that move the magnet)" in titles
    stages = [t.split(":")[0] for t in titles if ": p50" in t]
    assert stages == ["queue", "detect", "localize", "actuate", "output", "end_to_end"]
    assert titles[-2] == "Beam-on frames (no dose in the recording)" and titles[-1].startswith("X-ray pulses: ")
    # the numbers agree with the daemon's own summary
    assert f"<th>arm movements</th><td>{summary['arm_movements']}</td>" in text
    assert f"<th>commands</th><td>{summary['commands']}</td>" in text
    assert f"<th>frames recorded</th><td>{summary['frames_processed']}</td>" in text
    assert f"<th>final milestone</th><td>{summary['final_milestone']}</td>" in text
    assert "<th>supervisor states</th><td>IDLE → ARMED → NAVIGATING → DONE</td>" in text
    assert "<th>deadline misses (end to end &gt; 33.0 ms)</th><td>0</td>" in text
    assert "No stall margins in this session." in text


def _frame(i, t, s, milestone, supervisor="NAVIGATING", **extra):
    return {"frame": i, "t": t, "detection": {"u": 1, "v": 2, "confidence": 0.9}, "candidates": 1,
            "state": {"milestone": milestone, "s_mm": s, "speed_mm_s": 2.0, "speed_1s_mm_s": 2.0, "speed_10s_mm_s": 1.5},
            "command": None, "latency_ms": {"queue": 0.1, "detect": 5.0 + (i % 7), "localize": 0.2, "actuate": 0.05,
                                            "output": 0.01, "end_to_end": 6.0 + (i % 7) * (10 if i == 13 else 1)},
            "supervisor": supervisor, "stale": False, "truth": None, **extra}


def _cmd(t, milestone, reason, margin=0.0, arm_move=True):
    return {"event": "command", "t": t, "command": {"seq": 1, "milestone": milestone, "reason": reason, "margin_mm": margin,
                                                    "arm_move": arm_move, "rotating": True}}


def test_stalls_margins_dose_and_a_cut_off_last_line(tmp_path):
    lines = [_frame(i, 100.0 + 0.1 * i, 0.5 * i, i // 5, dose_mgy=0.01 * i) for i in range(40)]
    events = [_cmd(100.0, 0, "start"), _cmd(101.2, 2, "milestone"), _cmd(102.0, 3, "stall_margin", 25.0),
              _cmd(102.5, 3, "margin_released"), _cmd(103.0, 3, "pause", arm_move=False)]
    p = tmp_path / "rec.jsonl"
    p.write_text("\n".join(json.dumps(x) for x in lines[:20] + events + lines[20:]) + '\n{"frame": 40, "t": 10')
    rec = load_recording(p)
    assert rec.truncated_last_line and len(rec.frames) == 40 and len(rec.commands) == 5
    a = analyse(rec, budget_ms=20.0)
    assert len(a["arm"]) == 4 and len(a["stalls"]) == 1 and len(a["released"]) == 1
    assert a["deadline_misses"] == 1  # frame 13: 6 + 6 * 10 ms
    assert a["duration_s"] == pytest.approx(3.9) and a["final_milestone"] == 7
    html = build_report(rec, budget_ms=20.0, title="bench 3")
    assert "<h1>bench 3</h1>" in html and "cut off" in html
    assert "<th>stall margins applied / released</th><td>1 / 1</td>" in html
    assert "<tr><td>2.00</td><td>stall_margin</td><td>3</td><td>25.0</td></tr>" in html
    assert "<tr><td>2.50</td><td>margin_released</td><td>3</td><td>0.0</td></tr>" in html
    assert 'aria-label="Dose"' in html and "stall margin at milestone 3" in html


def test_bad_input_is_one_clear_error(tmp_path):
    cases = {
        "missing.jsonl": (None, "recording not found"),
        "empty.jsonl": ("", "no frame records"),
        "events-only.jsonl": (json.dumps(_cmd(1.0, 0, "start")) + "\n", "no frame records"),
        "text.jsonl": ("hello world\n", "line 1: not JSON"),
        "array.jsonl": ("[1, 2]\n", "line 1: a JSON list; expected an object per line"),
        "mid.jsonl": (json.dumps(_frame(0, 1.0, 0.0, 0)) + "\n{oops\n" + json.dumps(_frame(1, 1.1, 0.0, 0)) + "\n", "line 2: not JSON"),
        "badframe.jsonl": ('{"frame": "x", "t": 1.0}\n', "line 1: frame record needs an integer 'frame'"),
        "binary.jsonl": (b"\xff\xfe\x00\x01", "not a text file"),
    }
    for name, (content, expected) in cases.items():
        p = tmp_path / name
        if isinstance(content, bytes):
            p.write_bytes(content)
        elif content is not None:
            p.write_text(content)
        with pytest.raises(InputError) as e:
            cmd_report(_args(p, tmp_path / "r.html"))
        assert str(p) in str(e.value) and expected in str(e.value), (name, str(e.value))
        assert "\n" not in str(e.value)
    assert not (tmp_path / "r.html").exists()  # nothing written on bad input
    good = tmp_path / "good.jsonl"
    good.write_text(json.dumps(_frame(0, 1.0, 0.0, 0)) + "\n")
    with pytest.raises(InputError, match="is the recording itself"):
        cmd_report(_args(good, good))
    with pytest.raises(InputError, match="--budget-ms"):
        cmd_report(_args(good, tmp_path / "r.html", budget_ms=-1.0))
    assert cmd_report(_args(good)) == 0 and (tmp_path / "good.html").exists()  # default: beside the recording


def test_register_adds_the_report_command(tmp_path):
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["report", "rec.jsonl", "-o", "x.html", "--budget-ms", "33"])
    assert args.func is cmd_report and args.output.name == "x.html" and args.budget_ms == 33.0


def test_nice_ticks():
    assert nice_ticks(0.0, 12.13) == [0.0, 2.5, 5.0, 7.5, 10.0]
    assert nice_ticks(-0.3, 0.3, 5) == [-0.2, 0.0, 0.2]
    assert nice_ticks(0.0, 1234.0) == [0.0, 250.0, 500.0, 750.0, 1000.0]
    assert nice_ticks(5.0, 5.0) == [5.0, 5.2, 5.4, 5.6, 5.8, 6.0]  # an empty range still gets an axis
    assert nice_ticks(0.0, float("nan")) == []
