"""SIGKILL at a random time: nothing recorded is lost but the frame in flight, and no output is
ever half written.

* A real-time run of the simulated bench is killed at a random moment. Every frame the daemon
  had handed to its outputs (its debug ``frame`` log event, flushed after every output's
  ``record()``) must be in the recording except at most the newest, the frame in flight: the
  recording output flushes each line as it is queued (it used to flush every 30 frames, losing
  up to 29). Every complete line is strict JSON; at most the last line is partial. The summary,
  written atomically at the end, is the old file untouched.
* ``vistad twin build`` killed at a random moment leaves the old twin or the complete new one.

The printed gap (kill time minus the last recorded acquisition) uses the recording's ``t``, the
daemon's loop clock: CLOCK_MONOTONIC on Linux, the same clock as ``time.monotonic()`` here.

``VISTAD_CRASH_TRIALS`` (default 2) sets how many random kills the bench test makes.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.bad_input.corpus import PHANTOM, REPO, Good, config_text

FPS = 15.0
TRIALS = int(os.environ.get("VISTAD_CRASH_TRIALS", "2"))
CLI = [sys.executable, "-c", "import sys; from vistad.cli import main; sys.exit(main())"]
ENV = {**os.environ, "PYTHONPATH": str(REPO)}


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Good:
    return Good(tmp_path_factory.mktemp("crash-good"))


def _frames(rec: Path) -> tuple[list[dict], bool]:
    """The frame records of a recording and whether its last line is partial (not terminated)."""
    text = rec.read_text(encoding="utf-8") if rec.exists() else ""
    lines = text.split("\n")
    partial = bool(lines and lines[-1])
    complete = lines[:-1]
    out = []
    for i, line in enumerate(complete, 1):
        obj = json.loads(line, parse_constant=lambda c: (_ for _ in ()).throw(ValueError(c)))  # strict
        if "frame" in obj:
            out.append(obj)
    return out, partial


def _wait_for_lines(rec: Path, n: int, timeout_s: float) -> None:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if rec.exists() and rec.read_bytes().count(b'"frame"') >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"{rec}: fewer than {n} frame lines after {timeout_s} s")


def _handed_to_outputs(log: Path) -> set[int]:
    """Frames the daemon had handed to its outputs: its debug ``frame`` event is logged (and
    flushed) right after every output's ``record()`` returned."""
    out = set()
    for line in log.read_text(encoding="utf-8", errors="replace").splitlines():
        try:
            ev = json.loads(line)
        except ValueError:
            continue  # a line cut by the kill
        if isinstance(ev, dict) and ev.get("event") == "frame" and isinstance(ev.get("frame"), int):
            out.add(ev["frame"])
    return out


@pytest.mark.realtime
@pytest.mark.slow
@pytest.mark.parametrize("trial", range(TRIALS))
def test_sigkill_mid_run_loses_at_most_the_frame_in_flight(trial: int, tmp_path: Path, good: Good):
    rng = random.Random(1000 + trial)
    rec = tmp_path / "rec.jsonl"
    log = tmp_path / "stderr.log"
    summary = tmp_path / "summary.json"
    summary.write_text('{"result": "previous run"}\n')
    old = summary.read_bytes()
    cfg = tmp_path / "vistad.toml"
    cfg.write_text(config_text(good).replace(json.dumps(str(good.root / "run" / "vistad-{session}.jsonl")), json.dumps(str(rec)))
                   .replace("max_run_s = 900.0", "max_run_s = 60.0"))
    with open(log, "wb") as err:
        p = subprocess.Popen([*CLI, "run", "-c", str(cfg), "--summary", str(summary), "--log-level", "debug", "--log-format", "json"],
                             stdout=subprocess.DEVNULL, stderr=err, env=ENV, cwd=str(REPO))
        try:
            _wait_for_lines(rec, 3, timeout_s=60.0)
            time.sleep(rng.uniform(0.2, 3.0))
            t_kill = time.monotonic()
            os.kill(p.pid, signal.SIGKILL)
            p.wait(timeout=10)
        finally:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert p.returncode == -signal.SIGKILL
    frames, partial = _frames(rec)
    recorded = [f["frame"] for f in frames]
    assert recorded == sorted(recorded) and len(set(recorded)) == len(recorded)
    handed = _handed_to_outputs(log)
    lost = sorted(handed - set(recorded))
    gap_s = t_kill - frames[-1]["t"]
    print(f"trial {trial}: {len(handed)} frames handed to the outputs, {len(recorded)} recorded, lost {lost} "
          f"(partial last line: {partial}); kill {gap_s * 1000:.0f} ms = {gap_s * FPS:.2f} frame periods after the last recorded acquisition")
    assert len(handed) >= 3
    assert len(lost) <= 1, f"frames handed to the recording but not in it: {lost}"
    assert not lost or lost[0] == max(handed), "only the frame in flight (the newest) may be missing"
    assert summary.read_bytes() == old, "the summary was half written"


@pytest.mark.slow
def test_sigkill_during_twin_build_leaves_old_or_complete_twin(tmp_path: Path):
    """Killed at random moments of ``vistad twin build`` (start-up, build, the write): the
    target holds the old twin or the complete new one, never a part."""
    from vistad.twin.model import Twin

    pts = tmp_path / "pts.csv"
    pts.write_text("".join(f"{i * 0.5},{0.01 * i * i},{0.002 * i ** 1.5}\n" for i in range(400)))
    out = tmp_path / "twin.json"
    old = (PHANTOM / "twin.json").read_bytes()
    t0 = time.monotonic()
    full = subprocess.run([*CLI, "twin", "build", str(pts), "-o", str(tmp_path / "ref.json")], env=ENV, cwd=str(REPO),
                          capture_output=True, timeout=300)
    assert full.returncode == 0, full.stderr
    duration = time.monotonic() - t0
    rng = random.Random(7)
    outcomes = []
    for _ in range(3):
        out.write_bytes(old)
        p = subprocess.Popen([*CLI, "twin", "build", str(pts), "-o", str(out)], env=ENV, cwd=str(REPO),
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rng.uniform(0.8, 1.1) * duration)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=10)
        data = out.read_bytes()
        if data == old:
            outcomes.append("old")
        else:
            Twin.load(out)  # complete and valid, or this raises
            outcomes.append("new")
    print(f"twin build ({duration:.1f} s) killed 3 times: {outcomes}")
