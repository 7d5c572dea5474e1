"""A sweep run gives the same results as the bench run it stands for: looptime's no-op cycles
cut from 42 to 1 and the recording output left out change no summary value (same seed -> same
summary), and the same run twice is identical."""

from __future__ import annotations

from pathlib import Path

from vistad.sweep import runner
from vistad.sweep.results import summary_scalars

REPO = Path(__file__).resolve().parents[2]
BASE = str(REPO / "etc/vistad.toml")
OVERRIDES = {"daemon.max_run_s": 10.0, "actuation.use": "margin"}  # ~5 s of navigation: commands, arm moves


def comparable(s: dict) -> dict:
    out = {k: v for k, v in s.items() if k not in ("session", "outputs", "plugins")}
    out["outputs"] = {k: v for k, v in s["outputs"].items() if k != "recording"}
    return out


def test_fewer_noop_cycles_and_no_recording_change_nothing(tmp_path, monkeypatch):
    fast = runner.execute(BASE, OVERRIDES, 3, ("sim.seed", "source.sim.seed"))
    again = runner.execute(BASE, OVERRIDES, 3, ("sim.seed", "source.sim.seed"))
    monkeypatch.setattr(runner, "NOOP_CYCLES", 42)  # looptime's default, as tests/bench runs it
    slow = runner.execute(BASE, OVERRIDES, 3, ("sim.seed", "source.sim.seed"), recording=str(tmp_path / "rec.jsonl"))
    for rec in (fast, again, slow):
        assert rec["status"] == "ok", rec.get("traceback")
    assert (tmp_path / "rec.jsonl").stat().st_size > 0 and "recording" not in fast["summary"]["outputs"]
    assert fast["summary"]["commands"] > 0 and fast["summary"]["arm_movements"] > 0
    assert comparable(fast["summary"]) == comparable(again["summary"])
    assert comparable(fast["summary"]) == comparable(slow["summary"])
    assert summary_scalars(fast["summary"]) == {k: v for k, v in summary_scalars(slow["summary"]).items()}


def test_a_sweep_task_runs_opencv_on_one_thread_with_the_same_results():
    """A Ray task holds one CPU, so execute_task keeps OpenCV to one thread; the summary is the
    one of a run with OpenCV's default thread pool."""
    import cv2

    before = cv2.getNumThreads()
    try:
        cv2.setNumThreads(max(2, before))
        default = runner.execute(BASE, OVERRIDES, 4, ("sim.seed", "source.sim.seed"))
        one = runner.execute_task(BASE, OVERRIDES, 4, ("sim.seed", "source.sim.seed"))
        assert cv2.getNumThreads() == 1
    finally:
        cv2.setNumThreads(before)
    assert default["status"] == one["status"] == "ok", (default.get("traceback"), one.get("traceback"))
    assert one["setup_s"] < one["wall_s"]
    assert comparable(default["summary"]) == comparable(one["summary"])
