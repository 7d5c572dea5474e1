"""Safety review of the #11 planner/playback: holds, re-targets and a starved planner (virtual time)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from vistad.io import kinematics
from vistad.io.fri.messages import SessionState

from .test_fri_defects import _cmd, _output_and_emulator
from .fri_helpers import wait_for

pytestmark = pytest.mark.looptime
S = SessionState


def _flange_mm(emu) -> np.ndarray:
    qs = [m.command_data.joint_position for st, m in emu.replies
          if st == S.COMMANDING_ACTIVE and m.command_data is not None and m.command_data.joint_position is not None]
    return np.array([kinematics.fk(np.asarray(q))[:3, 3] for q in qs])


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_a_hold_mid_motion_brakes_at_once_within_the_acceleration_limit(version):
    out, emu, faults = await _output_and_emulator(version, 5, 5, None, v_max_mm_s=50.0, a_max_mm_s2=250.0)
    try:
        assert await wait_for(out.ready, 3.0)
        out.submit(_cmd(1, (80.0, 0.0, 0.0)))
        await asyncio.sleep(0.4)                     # cruising at 50 mm/s
        n_before = len(_flange_mm(emu))
        out.hold("test")
        await asyncio.sleep(0.6)
        p = _flange_mm(emu)
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.005      # mm/s per cycle
        v_hold = v[n_before - 2]
        after = v[n_before - 1:]
        assert v_hold > 40.0
        # never faster after the hold, and at rest within v/a plus one knot (10 ms) plus a cycle
        assert np.all(after <= v_hold + 1.0)
        stop_cycles = int(np.ceil((v_hold / 250.0 + 0.010 + 0.005) / 0.005)) + 2
        assert np.all(after[stop_cycles:] < 1e-6)
        travel = np.linalg.norm(p[-1] - p[n_before - 1])
        assert travel <= v_hold ** 2 / (2 * 250.0) + v_hold * 0.015 + 0.5
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9 and not faults
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_a_reversed_target_mid_motion_keeps_every_step_within_the_limit(version):
    out, emu, faults = await _output_and_emulator(version, 5, 5, None, v_max_mm_s=100.0, a_max_mm_s2=500.0)
    try:
        assert await wait_for(out.ready, 3.0)
        out.submit(_cmd(1, (80.0, 0.0, 0.0)))
        await asyncio.sleep(0.3)
        out.submit(_cmd(2, (-80.0, 0.0, 30.0), (0.0, 0.5, 1.0)))
        await asyncio.sleep(0.013)                   # mid-knot
        out.submit(_cmd(3, (0.0, 60.0, 0.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] >= 1 and not out._moving, 10.0)
        assert out.counts["limit_violations"] == 0 and out.counts["ik_failures"] == 0 and not faults
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9 and emu.stats.safety_stops == 0
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_a_dead_planner_task_never_jumps_the_arm_playback_plans_inline(version):
    out, emu, faults = await _output_and_emulator(version, 5, 5, None)
    try:
        assert await wait_for(out.ready, 3.0)
        for t in out._tasks[:1]:
            t.cancel()                               # the planner never runs again
        out.submit(_cmd(1, (30.0, 10.0, 0.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] == 1, 10.0)
        assert out.counts["plan_underruns"] > 0
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9 and not faults
        p = _flange_mm(emu)
        assert np.all(np.isfinite(p))
    finally:
        await emu.stop()
        await out.close()


async def test_a_planner_exception_is_a_hold_the_planner_survives_and_close_still_works(monkeypatch):
    out, emu, faults = await _output_and_emulator("2.7", 5, 5, None)
    try:
        assert await wait_for(out.ready, 3.0)
        real = kinematics.ik_step
        calls = {"n": 0}

        def flaky(*a, **k):
            calls["n"] += 1
            if calls["n"] == 3:                      # in the planner task, not in submit()
                raise FloatingPointError("injected")
            return real(*a, **k)

        monkeypatch.setattr(kinematics, "ik_step", flaky)
        out.submit(_cmd(1, (30.0, 0.0, 0.0)))
        assert await wait_for(lambda: any(f.level.name == "HOLD" for f in faults), 1.0)
        held = emu.setpoint_joints.copy()
        await asyncio.sleep(0.3)
        np.testing.assert_allclose(emu.setpoint_joints, held, atol=1e-9)
        assert not out._tasks[0].done()              # the planner still runs for the next motion
        out.submit(_cmd(2, (0.0, 20.0, 0.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] == 1, 10.0)
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9
    finally:
        await emu.stop()
        await out.close()                            # must not raise the planner's exception
