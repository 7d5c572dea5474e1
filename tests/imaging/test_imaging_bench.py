"""Adaptive imaging on the closed-loop bench, in virtual time: it is refused where it cannot
work, it navigates the sinusoid to DONE on a fraction of the pulses, and a confirming pulse
that never arrives leads to HOLD, never to a command from the prediction."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from tests.bench.test_closed_loop import REPO, bench_config
from vistad import bus as topics
from vistad.errors import ConfigError
from vistad.loop.daemon import Daemon, InlineExecutor

SINUSOID = REPO / "etc/examples/sinusoid.toml"


def _adaptive(**over):
    over.setdefault("localizer", {"use": "kalman"})
    over.setdefault("imaging", {"use": "adaptive"})
    return over


@pytest.mark.looptime
async def test_adaptive_is_refused_with_a_localizer_that_does_not_predict():
    cfg = bench_config(SINUSOID, **_adaptive(localizer={"use": "milestone"}))
    with pytest.raises(ConfigError, match=r'\[imaging\] use = "adaptive" \(from the config\) needs a localizer that predicts \(kalman\); \[localizer\] use = "milestone"'):
        await Daemon(cfg, executor=InlineExecutor()).serve()


@pytest.mark.looptime
async def test_adaptive_is_refused_with_a_source_that_takes_no_pulse_requests(tmp_path):
    for k in range(3):
        cv2.imwrite(str(tmp_path / f"f{k:03d}.png"), np.full((1024, 1024), 128, np.uint8))
    cfg = bench_config(SINUSOID, **_adaptive(source={"use": "video", "video": {"path": str(tmp_path)}}))
    with pytest.raises(ConfigError, match=r'needs a source that accepts pulse requests.*\[source\] use = "video" \(from the config\) does not'):
        await Daemon(cfg, executor=InlineExecutor()).serve()


@pytest.mark.looptime
async def test_a_floor_rate_that_would_let_the_state_go_stale_is_refused():
    cfg = bench_config(SINUSOID, **_adaptive(imaging={"use": "adaptive", "adaptive": {"floor_hz": 1.0}}))
    with pytest.raises(ConfigError, match=r"floor_hz = 1 \(from the config\) leaves up to 1.00 s between pulses.*navigation.max_stale_s = 1 s.*raise floor_hz to at least 2 Hz"):
        await Daemon(cfg, executor=InlineExecutor()).serve()


@pytest.mark.looptime
@pytest.mark.slow
async def test_adaptive_navigates_the_sinusoid_on_a_fraction_of_the_pulses():
    cfg = bench_config(SINUSOID, daemon={"max_run_s": 300.0}, **_adaptive())
    d = Daemon(cfg, executor=InlineExecutor())
    s = await d.serve()
    assert s["result"] == "done", s["transitions"]
    assert s["holds"] == 0 and s["safe_stops"] == 0
    fired, skipped = s["pulses_fired"], s["pulses_skipped"]
    assert fired + skipped > 300
    assert fired < 0.6 * (fired + skipped), s["imaging"]
    # beam-on and dose count fired pulses only
    src = d.source
    assert src.frames_fired == fired
    assert s["xray_on_time_s"] == pytest.approx(fired / 15.0, abs=0.01)
    assert s["imaging"]["by_reason"]["event"] > 0 and s["imaging"]["by_reason"]["floor"] > 0


@pytest.mark.looptime
async def test_a_dropped_confirming_pulse_leads_to_hold_not_to_a_predicted_command():
    """From the first pulse fired to confirm an expected milestone change (after 8 s of
    navigation) every frame is lost. The prediction runs on past the midpoint, but no command
    follows it: the state goes stale and the supervisor HOLDs within max_stale_s."""
    cfg = bench_config(SINUSOID, daemon={"max_run_s": 60.0}, **_adaptive())
    d = Daemon(cfg, executor=InlineExecutor())
    seen: dict = {"t_drop": None, "hold": None, "commands_after": [], "last_milestone": None}

    def on_ready(what):
        if what != "ready":
            return
        im, src = d.imaging, d.source
        fire = im.fire

        def fire_and_drop(t: float) -> bool:
            before = im.by_reason["event"]
            ok = fire(t)
            if seen["t_drop"] is None and ok and im.by_reason["event"] > before and d.t_nav_start is not None and t - d.t_nav_start > 8.0:
                seen["t_drop"] = t
                seen["milestone_at_drop"] = d.state.milestone
                src._dropper.dropped = lambda: True  # noqa: SLF001 - the C-arm's frames stop arriving
            return ok

        src.set_pulse_gate(fire_and_drop)

    def on_command(cmd):
        if seen["t_drop"] is not None:
            seen["commands_after"].append(cmd)

    def on_supervisor(state):
        if seen["t_drop"] is not None and state == "HOLD" and seen["hold"] is None:
            seen["hold"] = d.clock.now()
            predicted_s, _ = d.localizer.predict(seen["hold"])
            seen["predicted_milestone"] = d.ctx.twin.milestone_of_s(predicted_s)
            d.stop("test done")

    d.bus.subscribe(topics.LIFECYCLE, on_ready)
    d.bus.subscribe(topics.COMMAND, on_command)
    d.bus.subscribe(topics.SUPERVISOR, on_supervisor)
    await d.serve()
    assert seen["t_drop"] is not None, "no confirming pulse was fired"
    assert seen["hold"] is not None, "no HOLD after the frames stopped"
    assert seen["hold"] - seen["t_drop"] <= cfg.navigation.max_stale_s + 0.3
    # the prediction had moved on to the next milestone, yet the only commands after the drop
    # are the HOLD's own (rotation off), none for a new milestone
    assert seen["predicted_milestone"] != seen["milestone_at_drop"]
    assert all(c.milestone == seen["milestone_at_drop"] for c in seen["commands_after"]), seen["commands_after"]
    assert all(not c.rotating or c.reason != "milestone" for c in seen["commands_after"])
    # caught as a silent source (its deadline) or a stale state, whichever comes first
    assert d.summary["faults"].get("stale", 0) + d.summary["faults"].get("source", 0) >= 1, d.summary["faults"]


@pytest.mark.looptime
async def test_armed_for_a_while_the_idle_pulses_keep_the_state_fresh_for_a_start():
    """rev15 6: with idle_hz = 0 (accepted then) nothing fired in ARMED after the first image and
    a start 1.5 s later was refused for good (a stale state). idle_hz must now be >= 0.2 and
    1/idle_hz within max_stale_s / 2 (tests/imaging/test_imaging_config.py); at the default the
    operator who looks at the screen for 1.5 s before pressing start gets NAVIGATING."""
    import asyncio

    cfg = bench_config(SINUSOID, navigation={"start": "on-request"}, daemon={"max_run_s": 20.0, "exit_when_done": False},
                       **_adaptive())
    d = Daemon(cfg, executor=InlineExecutor())
    out: dict = {}

    async def operator():
        for _ in range(150):
            if d.pipeline is not None and d.state is not None and d.pipeline.outputs_ready():
                break
            await asyncio.sleep(0.1)
        d.request("arm")
        await asyncio.sleep(1.5)
        fired_armed = d.imaging.stats()["by_reason"]["floor"]
        seen = out["bus"] = []
        d.bus.subscribe(topics.GOAL, lambda g: seen.append(("goal", g)))
        d.bus.subscribe(topics.COMMAND, lambda c: seen.append(("command", c.seq)))
        out["start"] = d.request("start")
        out["floor_in_armed"] = fired_armed
        d.stop("test done")

    task = asyncio.ensure_future(operator())
    await d.serve()
    if not task.done():
        task.cancel()
    assert out.get("start") == "NAVIGATING", out
    assert out["floor_in_armed"] >= 2, out   # idle_hz = 2 over 1.5 s
    # rev15 10: each command is preceded by the actuation's goal (the first leg: the far end)
    n = d.pipeline.ctx.twin.n_milestones
    assert out["bus"][:2] == [("goal", n - 1), ("command", 1)], out["bus"]
