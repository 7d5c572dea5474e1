"""The C-arm's beam follows the supervisor, as an operator's foot on the pedal: no pulse, no dose
and no beam-on time while PAUSED, in a HOLD that waits for the operator, or in SAFE_STOP; a
resume then images first and drives from the first fresh state, with no second HOLD for the
frames that did not come meanwhile — on the closed-loop sinusoid bench, in virtual time."""

from __future__ import annotations

import asyncio

import pytest

from tests.bench.test_closed_loop import REPO, bench_config
from vistad import bus as topics
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.plugins.imaging.beam import Beam
from vistad.bus import Bus
from vistad.types import Fault, FaultLevel

SINUSOID = REPO / "etc/examples/sinusoid.toml"
QUIET_S = 3.0  # how long each beam-off stretch lasts (3 x navigation.max_stale_s)


def _beam_counts(d: Daemon) -> tuple[int, float, float]:
    src = d.source
    return src.frames_fired, src.dose_mgy, src.xray_on_time_s


async def _until(d: Daemon, cond, limit_s: float = 60.0) -> None:
    t0 = d.clock.now()
    while not cond():
        assert d.clock.now() - t0 < limit_s, "condition not reached"
        await d.clock.sleep(0.02)


def _drive(d: Daemon, script) -> None:
    """Run ``script()`` (a coroutine function) once the daemon is ready; a failure stops it."""
    box: dict = {}

    def on_ready(what):
        if what == "ready" and "task" not in box:
            async def run():
                try:
                    await script()
                except BaseException as e:  # noqa: BLE001 - re-raised by the test
                    box["error"] = e
                    d.stop("script failed")

            box["task"] = asyncio.get_running_loop().create_task(run())

    d.bus.subscribe(topics.LIFECYCLE, on_ready)
    return box


@pytest.mark.looptime
@pytest.mark.parametrize("imaging", ["fixed", pytest.param("adaptive", marks=pytest.mark.slow)])
async def test_paused_and_a_waiting_hold_fire_nothing_and_resume_continues_to_done(imaging):
    over = {"daemon": {"max_run_s": 400.0}, "imaging": {"use": imaging}}
    if imaging == "adaptive":
        over["localizer"] = {"use": "kalman"}
    cfg = bench_config(SINUSOID, **over)
    d = Daemon(cfg, executor=InlineExecutor())
    seen: dict = {"states": [], "holds": []}
    d.bus.subscribe(topics.STATE, lambda st: seen["states"].append((d.clock.now(), st)))
    d.bus.subscribe(topics.SUPERVISOR, lambda s: seen["holds"].append(d.clock.now()) if s == "HOLD" else None)

    async def quiet_then_resume(enter) -> None:
        enter()
        before = _beam_counts(d)
        t_quiet = d.clock.now()
        await d.clock.sleep(QUIET_S)
        assert _beam_counts(d) == before, f"{d.supervisor.state.value}: the beam fired"
        assert not [st for t, st in seen["states"] if t > t_quiet + 0.2], "frames processed with the beam off"
        t_resume = d.clock.now()
        assert d.request("resume") == d.supervisor.state.value  # pending: the state is 3 s old
        snap = d.status()  # what the panel and the dashboard read, straight from the snapshot
        assert snap["resume_pending"] is True and snap["state_since_s"] is not None
        assert snap["twin"]["n_milestones"] == d.pipeline.ctx.twin.n_milestones
        assert snap["leg"]["goal"] == d.pipeline.actuation.goal and snap["leg"]["count"] == 2
        await _until(d, lambda: d.supervisor.state.value == "NAVIGATING", limit_s=1.0)
        # the resume was driven from a fresh image: the newest state is measured after the request
        t, st = seen["states"][-1]
        assert st.detection is not None and st.t >= t_resume and st.stale_age_s == 0.0
        assert d.clock.now() - t_resume < 0.5  # the first pulse went at once
        assert _beam_counts(d)[0] > before[0]

    async def script() -> None:
        await _until(d, lambda: d.t_nav_start is not None and d.clock.now() - d.t_nav_start > 6.0)
        await quiet_then_resume(lambda: d.request("pause"))
        await d.clock.sleep(4.0)
        now = d.clock.now()
        # a fault only the operator clears (the robot link, as the FRI output reports it)
        await quiet_then_resume(lambda: d.report_fault(Fault("fri", "fri_timeout", FaultLevel.HOLD, now, {"auto_clear": False})))

    box = _drive(d, script)
    s = await d.serve()
    if "error" in box:
        raise box["error"]
    assert box["task"].done()
    assert s["result"] == "done", s["transitions"]
    # one HOLD, the injected one: the resumes did not HOLD again for the frames that never came
    assert s["holds"] == 1 and s["safe_stops"] == 0, s["hold_reasons"]
    assert s["faults"] == {"fri": 1}, s["faults"]
    assert s["imaging"]["beam_off"] >= 2 * QUIET_S * 15 - 4
    # beam-on and dose count the fired pulses only
    assert s["xray_on_time_s"] == pytest.approx(d.source.frames_fired / 15.0, abs=1e-3)
    assert s["pulses_fired"] == d.source.frames_fired


@pytest.mark.looptime
async def test_safe_stop_fires_nothing_until_acknowledged():
    cfg = bench_config(SINUSOID, daemon={"max_run_s": 60.0})
    d = Daemon(cfg, executor=InlineExecutor())

    async def script() -> None:
        await _until(d, lambda: d.t_nav_start is not None and d.clock.now() - d.t_nav_start > 3.0)
        d.report_fault(Fault("safety", "workspace box left", FaultLevel.SAFE_STOP, d.clock.now()))
        before = _beam_counts(d)
        await d.clock.sleep(QUIET_S)
        assert d.supervisor.state.value == "SAFE_STOP"
        assert _beam_counts(d) == before
        d.request("acknowledge")  # IDLE: localizing for a new start, the beam is on again
        await d.clock.sleep(0.5)
        assert _beam_counts(d)[0] > before[0]
        d.stop("test done")

    box = _drive(d, script)
    s = await d.serve()
    if "error" in box:
        raise box["error"]
    assert s["safe_stops"] == 1


def test_a_hold_that_images_can_clear_keeps_the_beam_on():
    bus = Bus()
    beam = Beam(bus)
    bus.publish(topics.SUPERVISOR, "NAVIGATING")
    assert beam.on()
    bus.publish(topics.SUPERVISOR, "HOLD")  # a stale state, deadline misses: frames clear it
    assert beam.on()
    bus.publish(topics.HOLD_WAITS, True)    # ... plus a cause only a resume clears
    assert not beam.on()
    bus.publish(topics.RESUMING, 12.0)      # the operator resumed: image at once
    assert beam.on()
    bus.publish(topics.RESUMING, None)
    bus.publish(topics.SUPERVISOR, "NAVIGATING")
    bus.publish(topics.SUPERVISOR, "HOLD")  # a new HOLD starts without the old one's wait
    assert beam.on()
    for state in ("PAUSED", "SAFE_STOP", "DONE"):
        bus.publish(topics.SUPERVISOR, state)
        assert not beam.on(), state
    for state in ("IDLE", "ARMED"):
        bus.publish(topics.SUPERVISOR, state)
        assert beam.on(), state
    bus.publish(topics.HOLD_WAITS, True)  # outside HOLD: ignored
    assert beam.on()
