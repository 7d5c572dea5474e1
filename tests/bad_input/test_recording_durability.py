"""The recording output's durability (flush each line, fsync at least every fsync_interval_s),
strictness (a NaN becomes null, never a NaN literal) and its hold events."""

from __future__ import annotations

import json
import time
from types import SimpleNamespace

import pytest

from vistad.clock import ManualClock
from vistad.errors import InputError
from vistad.plugins.outputs.recording import RecordingOutput
from vistad.types import FrameRecord


def _ctx(tmp_path, clock):
    return SimpleNamespace(clock=clock, resolve_path=lambda p: tmp_path / p)


def _record(seq: int, truth=None) -> FrameRecord:
    return FrameRecord(seq=seq, t_acquired=seq / 15.0, detection=None, state=None, command=None,
                       latency_ms={"end_to_end": 1.0}, supervisor_state="NAVIGATING", truth=truth)


def _wait(pred, timeout_s: float = 5.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        assert time.monotonic() < end, "timed out"
        time.sleep(0.005)


def _lines(path):
    return [json.loads(x, parse_constant=lambda c: pytest.fail(f"wrote {c}")) for x in path.read_text().splitlines()]


async def test_each_line_reaches_the_file_at_once_and_fsyncs_are_paced(tmp_path):
    rec = RecordingOutput(RecordingOutput.Options(path="r.jsonl", fsync_interval_s=0.2), _ctx(tmp_path, ManualClock(0.0)))
    await rec.start()
    try:
        for i in range(3):
            rec.record(_record(i))
            # no close, no flush from us: the line is in the file (the kernel) right away
            _wait(lambda: rec.path.read_text().count("\n") == i + 1)
        assert rec.fsyncs == 0
        _wait(lambda: rec.fsyncs == 1, timeout_s=2.0)  # at most fsync_interval_s after the first write
        time.sleep(0.3)
        assert rec.fsyncs == 1  # nothing new written: no more fsyncs
    finally:
        await rec.close()
    assert [x["frame"] for x in _lines(rec.path)] == [0, 1, 2]


async def test_nan_is_written_as_null_and_holds_are_recorded(tmp_path):
    clock = ManualClock(12.5)
    rec = RecordingOutput(RecordingOutput.Options(path="r.jsonl"), _ctx(tmp_path, clock))
    await rec.start()
    rec.record(_record(0, truth={"s_mm": float("nan")}))
    rec.hold("shutdown")
    await rec.close()
    lines = _lines(rec.path)
    assert lines[0]["truth"] == {"s_mm": None}
    assert lines[1] == {"event": "hold", "t": 12.5, "reason": "shutdown"}
    assert rec.stats()["fsyncs"] >= 1 and rec.stats()["write_errors"] == 0


async def test_existing_file_and_directory_are_one_line(tmp_path):
    (tmp_path / "r.jsonl").write_text("old\n")
    rec = RecordingOutput(RecordingOutput.Options(path="r.jsonl"), _ctx(tmp_path, ManualClock(0.0)))
    with pytest.raises(InputError, match=r"recording file exists; .*overwrite = true"):
        await rec.start()
    assert (tmp_path / "r.jsonl").read_text() == "old\n"
    (tmp_path / "d").mkdir()
    rec = RecordingOutput(RecordingOutput.Options(path="d"), _ctx(tmp_path, ManualClock(0.0)))
    with pytest.raises(InputError, match=r"\[output.recording\] path is a directory"):
        await rec.start()


async def test_a_failing_disk_is_a_warn_fault_naming_the_file_once(tmp_path):
    """/dev/full: every write fails with ENOSPC, as a full disk does."""
    import asyncio

    faults = []
    ctx = SimpleNamespace(clock=ManualClock(3.0), resolve_path=lambda p: __import__("pathlib").Path(p), report_fault=faults.append)
    rec = RecordingOutput(RecordingOutput.Options(path="/dev/full", overwrite=True, fsync_interval_s=0.0), ctx)
    await rec.start()
    for i in range(3):
        rec.record(_record(i))
        await asyncio.sleep(0.05)
    for _ in range(100):
        if faults:
            break
        await asyncio.sleep(0.01)
    await rec.close()
    assert rec.stats()["write_errors"] >= 1
    assert len(faults) == 1, faults  # once per failing stretch, not once per line
    (f,) = faults
    assert f.source == "output.recording" and f.level.value == "warn" and "/dev/full" in f.reason and "incomplete" in f.reason
