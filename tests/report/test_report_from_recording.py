"""One source for dose and times: a bench run's recording ends with the run summary, `vistad
report` reads it without --summary, and the report's navigation time, beam-on, dose and pulses
are the summary's. The recording is named by the session id of the logs and the summary."""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

import pytest

from tests.bench.test_closed_loop import REPO, bench_config
from tests.imaging.test_imaging_beam import _drive, _until
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.report import build_report, cmd_report, load_recording

SINUSOID = REPO / "etc/examples/sinusoid.toml"


@pytest.mark.looptime
async def test_report_numbers_are_the_summary_line_of_the_recording(tmp_path):
    cfg = bench_config(SINUSOID, daemon={"max_run_s": 60.0})
    d = Daemon(cfg, executor=InlineExecutor())

    async def script() -> None:
        await _until(d, lambda: d.t_nav_start is not None and d.clock.now() - d.t_nav_start > 4.0)
        d.request("pause")
        await d.clock.sleep(2.0)  # beam off: a gap in the pulse chart
        d.request("resume")
        await _until(d, lambda: d.supervisor.state.value == "NAVIGATING", limit_s=1.0)
        await d.clock.sleep(2.0)
        d.stop("test done")

    box = _drive(d, script)
    s = await d.serve()
    if "error" in box:
        raise box["error"]
    path = Path(s["outputs"]["recording"]["path"])
    assert path.name == f"rec-{s['session']}.jsonl" and re.fullmatch(r"[0-9a-f]{12}", s["session"])
    last = json.loads(path.read_text().splitlines()[-1])
    assert last["event"] == "summary"
    rec = load_recording(path)
    assert rec.summary_source == f"{path.name} (summary line)"
    for key in ("navigation_time_s", "xray_on_time_s", "dose_mgy", "pulses_fired", "pulses_skipped", "holds", "frames", "session"):
        assert rec.summary[key] == s[key], key
    assert s["imaging"]["beam_off"] >= 25  # the 2 s pause at 15 p/s
    html = build_report(rec)
    assert f"{s['navigation_time_s']:.2f} s" in html and f"{s['dose_mgy']:.4g} mGy" in html
    assert f"{s['xray_on_time_s']:.2f} s" in html
    assert f"{s['pulses_fired']} fired, {s['pulses_skipped']} skipped" in html
    assert "with the beam off" in html and "X-ray pulses:" in html
    # the frames' own dose (truth) ends at the summary's (no pulse after the last delivered frame but the shutdown's)
    dose_frames = [r["truth"]["dose_mgy"] for r in rec.frames if r.get("truth")]
    assert dose_frames[-1] == pytest.approx(s["dose_mgy"], rel=0.02) and dose_frames == sorted(dose_frames)
    # and the command line, with no --summary
    out = tmp_path / "report.html"
    assert cmd_report(argparse.Namespace(recording=path, output=out, title=None, budget_ms=None)) == 0
    assert "summary line" in out.read_text() and 'aria-label="Dose"' in out.read_text()
