"""The whole loop in virtual time (looptime) with test-only plugins, plus one real-time uvloop
smoke test."""

from __future__ import annotations

import asyncio
import json
import time

import pytest
import structlog

from tests.core import fakes
from vistad.config import load_config
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.loop.supervisor import State


def make(tmp_path, clock=None, **tables):
    cfg = load_config(fakes.write_bench(tmp_path, **tables), extra_plugins=(fakes,))
    shared = {}
    if clock is not None:
        shared["skew_clock"] = clock
    return Daemon(cfg, clock=clock, shared=shared, executor=InlineExecutor())


@pytest.mark.looptime
async def test_virtual_time_is_really_active():
    """Canary: 100 s of loop time must pass in well under a second of wall time."""
    loop = asyncio.get_running_loop()
    t0, w0 = loop.time(), time.perf_counter()
    await asyncio.sleep(100.0)
    assert loop.time() - t0 >= 100.0
    assert time.perf_counter() - w0 < 5.0


@pytest.mark.looptime
async def test_navigates_to_done_in_virtual_time(tmp_path):
    d = make(tmp_path)
    with structlog.testing.capture_logs() as logs:
        summary = await d.serve()
    assert summary["result"] == "done"
    assert d.supervisor.state is State.DONE
    # robot at 8 mm/s from 2 mm to the last milestone (100 mm): ~12 s of navigation
    assert 11.0 < summary["navigation_time_s"] < 14.0
    # one arm movement per milestone passed, 20 milestones after the start one
    assert summary["arm_movements"] == 21
    commands = [e for e in logs if e["event"] == "command"]
    assert len(commands) == summary["commands"]
    assert summary["deadline_misses"] == 0 and summary["frames_dropped"] == 0
    assert summary["detector"] == {} and summary["localizer"] == {}  # the test plugins declare no stats: the default
    assert set(summary["latency_ms"]) >= {"queue", "detect", "localize", "actuate", "output", "end_to_end"}
    states = [e["new"] for e in logs if e["event"] == "supervisor_state"]
    assert states == ["ARMED", "NAVIGATING", "DONE"]


# 1 no-op cycle per time jump (looptime's default 42 was ~3/4 of this test) and the loop-lag
# monitor once a virtual second (every 5 ms it was 2/3 of the rest; in virtual time every lag
# is 0): the same frames and commands, ~10x sooner (why a sweep keeps 5 ms: vistad/sweep/runner.py)
@pytest.mark.looptime(noop_cycles=1)
async def test_ten_virtual_minutes_deterministic(tmp_path):
    """10 simulated minutes at 15 fps (9,000 frames) in seconds, twice, identically."""
    results = []
    for k in range(2):
        sub = tmp_path / str(k)
        sub.mkdir()
        d = make(sub, daemon={"max_run_s": 600.0, "exit_when_done": False}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 0.1}},
                 deadline={"loop_lag_interval_ms": 1000.0})
        w0 = time.perf_counter()
        s = await d.serve()
        results.append((s["frames"], s["commands"], s["arm_movements"], s["final_milestone"]))
        assert s["result"] == "time_limit"
        assert 8990 <= s["frames"] <= 9001
    assert results[0] == results[1]


@pytest.mark.looptime
async def test_start_never_moves_without_request(tmp_path):
    d = make(tmp_path, navigation={"start": "on-request"}, daemon={"max_run_s": 5.0})
    s = await d.serve()
    assert s["commands"] == 0 and s["arm_movements"] == 0
    assert d.supervisor.state is State.IDLE


@pytest.mark.looptime
async def test_operator_requests_pause_resume(tmp_path):
    d = make(tmp_path, navigation={"start": "on-request"})

    async def operator():
        while d.state is None:
            await asyncio.sleep(0.1)
        assert d.request("arm") == "ARMED"
        assert d.request("start") == "NAVIGATING"
        await asyncio.sleep(2.0)
        assert d.request("pause") == "PAUSED"
        paused_cmds = d.counters.commands
        await asyncio.sleep(3.0)
        # the synthetic robot keeps moving (it is not physical), but no command while paused
        assert d.counters.commands == paused_cmds
        d.request("resume")

    task = asyncio.ensure_future(operator())
    s = await d.serve()
    await task
    assert s["result"] == "done"
    assert [t["to"] for t in s["transitions"]] == ["ARMED", "NAVIGATING", "PAUSED", "NAVIGATING", "DONE"]


@pytest.mark.looptime
async def test_slow_detector_misses_hold_then_safe_stop(tmp_path):
    clock = fakes.SkewClock()
    d = make(
        tmp_path,
        clock=clock,
        detector={"use": "argmin", "argmin": {"delay_ms": 50.0, "slow_from": 30, "slow_count": 100}},
        deadline={"budget_ms": 33.0, "hold_after_misses": 3, "safe_stop_after_misses": 6},
        daemon={"max_run_s": 20.0},
    )
    with structlog.testing.capture_logs() as logs:
        s = await d.serve()
    states = [e["new"] for e in logs if e["event"] == "supervisor_state"]
    assert states[:4] == ["ARMED", "NAVIGATING", "HOLD", "SAFE_STOP"]
    assert d.supervisor.state is State.SAFE_STOP  # latched: never left without acknowledge
    assert s["deadline_misses"] >= 6
    # every result from a late frame was refused as a command source
    assert s["stale_results"] >= 1
    holds = [e for e in logs if e["event"] == "supervisor_state" and e["new"] == "HOLD"]
    assert "deadline" in holds[0]["reason"]


@pytest.mark.looptime
async def test_transient_misses_hold_and_recover(tmp_path):
    clock = fakes.SkewClock()
    d = make(
        tmp_path,
        clock=clock,
        detector={"use": "argmin", "argmin": {"delay_ms": 50.0, "slow_from": 30, "slow_count": 4}},
        deadline={"budget_ms": 33.0, "hold_after_misses": 3, "safe_stop_after_misses": 10},
    )
    s = await d.serve()
    assert s["result"] == "done"
    assert [t["to"] for t in s["transitions"]] == ["ARMED", "NAVIGATING", "HOLD", "NAVIGATING", "DONE"]
    # the 4th late frame arrives while already in HOLD: no command to refuse
    assert s["deadline_misses"] == 4 and s["stale_results"] == 3


@pytest.mark.looptime
async def test_plugin_exceptions_do_not_crash_and_repeated_ones_hold(tmp_path):
    d = make(tmp_path, detector={"use": "argmin", "argmin": {"fail_every": 7}})
    s = await d.serve()
    assert s["result"] == "done"  # isolated failures: frames dropped, loop goes on
    (tmp_path / "x").mkdir()
    d2 = make(tmp_path / "x", detector={"use": "argmin", "argmin": {"fail_every": 1}}, daemon={"max_run_s": 3.0})
    s2 = await d2.serve()
    assert s2["commands"] == 0 and s2["frames_processed"] == 0


@pytest.mark.looptime
async def test_bad_frames_rejected_counted_never_commanded(tmp_path):
    d = make(tmp_path, source={"use": "synthetic", "synthetic": {"bad_every": 5}})
    s = await d.serve()
    assert s["result"] == "done"
    assert s["frames_rejected"] >= s["frames"] // 5 - 1


@pytest.mark.looptime
async def test_stalled_stream_holds(tmp_path):
    d = make(tmp_path, source={"use": "synthetic", "synthetic": {"gap_after": 60}}, daemon={"max_run_s": 10.0})
    s = await d.serve()
    holds = [t for t in s["transitions"] if t["to"] == "HOLD"]
    assert holds and "source has not delivered a frame for" in holds[0]["reason"]
    # within max_stale_s (1.0) of the last frame (60 frames at 15 fps), plus the watchdog tick
    assert holds[0]["t"] - 60 / 15.0 <= 1.0 + 0.15


@pytest.mark.looptime
async def test_recording_writes_one_line_per_frame(tmp_path):
    d = make(tmp_path, output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl"}})
    s = await d.serve()
    recs = [json.loads(l) for l in (tmp_path / "rec.jsonl").read_text().splitlines()]
    frames = [r for r in recs if "frame" in r]
    events = [r for r in recs if r.get("event") == "command"]
    assert len(frames) == s["frames_processed"]
    assert {"frame", "t", "detection", "state", "command", "latency_ms", "supervisor"} <= set(frames[10])
    assert len(events) == s["commands"]
    # the start command comes from the request, every later one from a frame
    assert sum(1 for r in frames if r["command"]) == s["commands"] - 1


@pytest.mark.realtime
def test_realtime_smoke_on_uvloop(tmp_path):
    """A short real-time run on uvloop through vistad.loop.daemon.run() (owns the loop)."""
    from vistad.loop.daemon import run

    cfg = load_config(
        fakes.write_bench(tmp_path, daemon={"loop": "uvloop"}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 60.0, "fps": 30.0}}),
        extra_plugins=(fakes,),
    )
    w0 = time.perf_counter()
    rc = run(cfg, summary_path=tmp_path / "summary.json")
    assert rc == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["result"] == "done"
    # real time: the start waits for the 10 Hz watchdog, so the first milestone or two may pass first
    assert 17 <= s["arm_movements"] <= 21
    assert time.perf_counter() - w0 < 20
    assert s["loop_lag_ms"]["n"] > 10


@pytest.mark.looptime
async def test_reload_swaps_plugins_between_navigations_only(tmp_path):
    path = fakes.write_bench(tmp_path, navigation={"start": "on-request"})
    cfg = load_config(path, extra_plugins=(fakes,))
    d = Daemon(cfg, executor=InlineExecutor(), extra_plugins=(fakes,))
    outcomes = {}

    async def operator():
        while d.state is None:
            await asyncio.sleep(0.1)
        # valid new config while IDLE: plugins swapped
        text = path.read_text().replace("frequency_hz = 5.0", "frequency_hz = 7.0")
        if "frequency_hz" not in text:
            text += "\n[actuation.stepper]\nfrequency_hz = 7.0\n"
        path.write_text(text)
        old_source = d.source
        outcomes["valid"] = await d.reload()
        outcomes["swapped"] = d.source is not old_source and d.actuation.o.frequency_hz == 7.0
        # invalid config: rejected, old one keeps running
        good = path.read_text()
        path.write_text(good + "\n[detector.argmin]\nbogus = 1\n")
        outcomes["invalid"] = await d.reload()
        kept = d.source
        path.write_text(good)
        while d.state is None:
            await asyncio.sleep(0.1)
        d.request("arm")
        d.request("start")
        await asyncio.sleep(0.5)
        outcomes["navigating"] = await d.reload()
        outcomes["kept_while_navigating"] = d.source is kept

    task = asyncio.ensure_future(operator())
    s = await d.serve()
    await task
    assert outcomes["valid"] == "reloaded" and outcomes["swapped"]
    assert outcomes["invalid"].startswith("reload rejected:") and "bogus" in outcomes["invalid"]
    assert outcomes["navigating"].startswith("reload refused") and outcomes["kept_while_navigating"]
    assert s["result"] == "done"


@pytest.mark.looptime
async def test_refuses_to_navigate_with_a_poor_registration(tmp_path):
    from vistad.errors import InputError

    path = fakes.write_bench(tmp_path, navigation={"max_registration_rms_px": 0.2})
    cfg = load_config(path, extra_plugins=(fakes,))
    d = Daemon(cfg, executor=InlineExecutor())
    with pytest.raises(InputError, match=r"registration RMS 0.30 px is above navigation.max_registration_rms_px = 0.2"):
        await d.serve()


@pytest.mark.realtime
def test_detector_in_a_worker_process(tmp_path):
    """daemon.detector_executor = "process": the same run, the detector in a spawned worker."""
    from vistad.loop.daemon import run

    cfg = load_config(
        fakes.write_bench(tmp_path, daemon={"loop": "asyncio", "detector_executor": "process"},
                          source={"use": "synthetic", "synthetic": {"speed_mm_s": 30.0, "fps": 30.0}}),
        extra_plugins=(fakes,),
    )
    assert run(cfg, summary_path=tmp_path / "summary.json") == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert s["result"] == "done" and s["detections"] > 50


class _BrokenOutput:
    name = "broken"
    kind = "output"
    controls_arm = False

    from dataclasses import dataclass as _dc

    @_dc(frozen=True)
    class Options:
        pass

    def __init__(self, options, ctx):
        pass

    async def start(self):
        pass

    def submit(self, command):
        raise RuntimeError("output bug")

    def record(self, record):
        raise RuntimeError("recorder bug")

    def hold(self, reason):
        pass

    def ready(self):
        return True

    def stats(self):
        return {}

    async def close(self):
        pass


class _BrokenPlugins:
    from vistad.hookspecs import hookimpl as _h

    @_h
    def vistad_register_outputs(self):
        return [_BrokenOutput]


@pytest.mark.looptime
async def test_an_output_that_raises_holds_without_killing_the_loop(tmp_path):
    cfg = load_config(fakes.write_bench(tmp_path, output={"use": ["null", "broken"]}, daemon={"max_run_s": 5.0}), extra_plugins=(fakes, _BrokenPlugins()))
    s = await Daemon(cfg, executor=InlineExecutor()).serve()
    assert s["result"] == "time_limit"  # the loop ran to its limit
    assert s["frames_processed"] > 60
    assert any(t["to"] == "HOLD" and "output.broken" in t["reason"] for t in s["transitions"])


@pytest.mark.looptime
async def test_stop_mid_navigation_records_the_halt_and_the_real_final_state(tmp_path):
    """#12: after a stop (SIGTERM) the recording's last command has rotating = false and the
    summary's final_state is where the supervisor really ended (not NAVIGATING)."""
    d = make(tmp_path, output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl", "fsync_interval_s": 1.0}},
             source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}})

    async def stopper():
        await asyncio.sleep(5.0)
        assert d.supervisor.state is State.NAVIGATING
        d.stop("signal SIGTERM")

    t = asyncio.get_running_loop().create_task(stopper())
    s = await d.serve()
    await t
    assert s["result"] == "stopped" and s["final_state"] == "IDLE"
    lines = [json.loads(l) for l in (tmp_path / "rec.jsonl").read_text().splitlines()]
    last_cmd = [l for l in lines if l.get("event") == "command"][-1]["command"]
    assert last_cmd["rotating"] is False and last_cmd["reason"].startswith("hold: shutdown")
    from vistad.loop.run import ExitCode, exit_code

    assert exit_code(s) is ExitCode.STOPPED


def test_exit_codes_and_the_final_line_name_what_happened():
    from vistad.loop.run import ExitCode, exit_code
    from vistad.loop.summary import summary_line

    base = {"result": "done", "final_state": "DONE", "arm_movements": 3, "frames": 10, "frames_dropped": 0, "deadline_misses": 0, "holds": 0}
    assert exit_code(base) is ExitCode.DONE
    # a SAFE_STOP, then Ctrl-C: never 0
    ss = {**base, "result": "stopped", "final_state": "SAFE_STOP", "safe_stops": 1, "holds": 1,
          "hold_reasons": ["detector: detector has not returned for 0.33 s"], "safe_stop_reasons": ["detector: 3 in a row"]}
    assert exit_code(ss) is ExitCode.SAFE_STOP
    line = summary_line(ss)
    assert "1 hold (detector: detector has not returned for 0.33 s)" in line and "1 safe stop (detector: 3 in a row)" in line
    assert exit_code({**base, "result": "stopped", "final_state": "IDLE"}) is ExitCode.STOPPED
    assert exit_code({**base, "result": "time_limit", "final_state": "HOLD"}) is ExitCode.TIME_LIMIT
    assert exit_code({**base, "result": "time_limit"}, exit_when_done=False) is ExitCode.DONE
    assert exit_code({**base, "result": "source_ended", "final_state": "IDLE"}) is ExitCode.SOURCE_ENDED
    assert exit_code({**base, "result": "error"}) is ExitCode.INTERNAL_ERROR
    assert len({int(c) for c in ExitCode}) == len(ExitCode)


@pytest.mark.looptime
async def test_a_wedged_pipeline_makes_healthy_false(tmp_path):
    """The systemd watchdog sees a pipeline that processes nothing while navigating."""
    d = make(tmp_path)
    seen = []

    async def probe():
        while d.supervisor.state is not State.NAVIGATING:
            await asyncio.sleep(0.05)
        seen.append(d.healthy())
        d.pipeline.t_last_processed = d.clock.now() - 2.0  # as if nothing came through for 2 s
        seen.append(d.healthy())
        d.stop()

    t = asyncio.get_running_loop().create_task(probe())
    await d.serve()
    await t
    assert seen == [True, False]
