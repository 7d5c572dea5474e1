"""The event-loop lag monitor measures real time only. On a virtual-time loop (looptime) every
lag would be 0 by construction, so it is not started there and the run summary says null (not
measured), not zeros that look like a measurement; a real-time loop still samples. Without its
timers a virtual-time run no longer depends on the sampling interval."""

from __future__ import annotations

import asyncio
from pathlib import Path

import looptime

from vistad.clock import LoopClock
from vistad.loop.deadline import LoopLagMonitor
from vistad.sweep import runner
from vistad.sweep.results import summary_scalars

REPO = Path(__file__).resolve().parents[2]
BASE = str(REPO / "etc/vistad.toml")
SEED_KEYS = ("sim.seed", "source.sim.seed")


def test_not_started_on_a_virtual_time_loop():
    async def main():
        return LoopLagMonitor.start_if_real_time(LoopClock(), 0.005)

    loop = looptime.new_event_loop(start=0.0, noop_cycles=1)
    try:
        assert loop.run_until_complete(main()) is None
    finally:
        loop.close()


def test_started_and_sampling_on_a_real_time_loop():
    async def main():
        mon = LoopLagMonitor.start_if_real_time(LoopClock(), 0.002)
        assert mon is not None
        await asyncio.sleep(0.05)
        await mon.stop()
        return mon

    mon = asyncio.run(main())
    assert mon.timer_stats.count >= 1 and mon.stats.count >= 1
    assert mon.stats.run_summary()["n"] == mon.stats.count


def test_a_virtual_time_run_says_not_measured_and_ignores_the_interval():
    ov = {"daemon.max_run_s": 10.0, "actuation.use": "margin"}  # ~5 s of navigation: commands, arm moves
    a = runner.execute(BASE, {**ov, "deadline.loop_lag_interval_ms": 5.0}, 2, SEED_KEYS)
    b = runner.execute(BASE, {**ov, "deadline.loop_lag_interval_ms": 1000.0}, 2, SEED_KEYS)
    assert a["status"] == b["status"] == "ok", (a.get("traceback"), b.get("traceback"))
    s = a["summary"]
    assert s["loop_lag_ms"] is None and s["timer_lag_ms"] is None
    assert s["commands"] > 0
    scalars = summary_scalars(s)
    assert "loop_lag_ms" not in scalars and "timer_lag_ms" not in scalars

    def comparable(x: dict) -> dict:
        return {k: v for k, v in x.items() if k not in ("session", "plugins")}

    assert comparable(a["summary"]) == comparable(b["summary"])
