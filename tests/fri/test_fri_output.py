"""The ``fri`` output plugin driving the emulated controller over UDP (virtual time)."""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad import bus as topics
from vistad.bus import Bus
from vistad.clock import LoopClock
from vistad.errors import InputError
from vistad.io import kinematics
from vistad.io.fri.messages import SessionState
from vistad.plugins.outputs.fri import FriOutput
from vistad.protocols import PluginContext
from vistad.sim.robot import EmulatorConfig, RobotEmulator
from vistad.types import ArmTelemetry, FaultLevel, MagnetCommand, Sense

from .fri_helpers import LOCAL, wait_for

pytestmark = pytest.mark.looptime

S = SessionState
TOOL_MM = 80.0
IK_TOL_MM = 1e-3   # ik_step's per-cycle convergence tolerance: the commanded pose may be off by this


@dataclass
class Bench:
    out: FriOutput
    emu: RobotEmulator
    bus: Bus
    faults: list
    clock: LoopClock
    arm: list = field(default_factory=list)
    wire: list = field(default_factory=list)

    async def close(self) -> None:
        await self.emu.stop()
        await self.out.close()

    def reasons(self) -> list[str]:
        return [f.reason for f in self.faults]

    @property
    def tel(self) -> ArmTelemetry:
        return self.bus.latest(topics.ARM)


async def make_bench(version: str = "2.7", period_ms: int = 5, emu_kw: dict | None = None, **opts) -> Bench:
    clock = LoopClock()
    bus = Bus()
    faults: list = []
    ctx = PluginContext(clock=clock, bus=bus, report_fault=faults.append)
    o = dict(version=version, controller_host=LOCAL, controller_port=0, local_host=LOCAL, local_port=0,
             send_period_ms=period_ms)
    o.update(opts)
    out = FriOutput(FriOutput.Options(**o), ctx)
    await out.start()
    ekw = dict(record_replies=20000, noise_std_rad=0.0)
    ekw.update(emu_kw or {})
    if opts.get("command_mode") == "cartesian":
        ekw.setdefault("command_mode", "cartesian")
    emu = RobotEmulator(EmulatorConfig(version=version, period_ms=period_ms,
                                       client_port=out.client.local_address[1], **ekw), clock)
    b = Bench(out, emu, bus, faults, clock)
    bus.subscribe(topics.ARM, b.arm.append)
    bus.subscribe(topics.WIRE, b.wire.append)
    await emu.start()
    assert await wait_for(out.ready, 3.0)
    return b


_seq = iter(range(1, 10**6))


def cmd(position_mm, spin_axis=(0.0, 0.0, 1.0), arm_move: bool = True) -> MagnetCommand:
    return MagnetCommand(seq=next(_seq), t_issued=0.0, frame_seq=0, milestone=0, position_mm=tuple(position_mm),
                         spin_axis=tuple(spin_axis), field_axis=(1.0, 0.0, 0.0), sense=Sense.FORWARD,
                         frequency_hz=5.0, rotating=True, arm_move=arm_move)


def commanded_magnet_positions(b: Bench) -> np.ndarray:
    """Magnet centres (base, mm) of every joint command the controller received while active."""
    M_fm = np.eye(4)
    M_fm[2, 3] = TOOL_MM
    qs = [m.command_data.joint_position for st, m in b.emu.replies
          if st == S.COMMANDING_ACTIVE and m.command_data is not None and m.command_data.joint_position is not None]
    return np.array([(kinematics.fk(q) @ M_fm)[:3, 3] for q in qs])


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_a_command_moves_the_magnet_there_within_speed_and_joint_limits(version):
    b = await make_bench(version)
    try:
        assert b.tel.magnet_position_mm == pytest.approx((0.0, 0.0, 0.0), abs=1e-6)   # twin = magnet at connection
        c = cmd((30.0, -20.0, 15.0))
        b.out.submit(c)
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.2)   # the arm's lag settles
        assert b.tel.magnet_position_mm == pytest.approx((30.0, -20.0, 15.0), abs=0.05)
        assert b.tel.magnet_spin_axis == pytest.approx((0.0, 0.0, 1.0), abs=1e-4)
        assert [w[0] for w in b.wire] == [c.seq]
        # every per-cycle joint step within margin * v_max * dt; no safety stop
        assert b.emu.stats.safety_stops == 0
        assert float(b.emu.max_step_ratio.max()) <= 0.8 + 1e-9
        # the magnet moved at <= 50 mm/s (per-cycle distance of the commanded poses)
        p = commanded_magnet_positions(b)
        speeds = np.linalg.norm(np.diff(p, axis=0), axis=1) / 0.005
        assert speeds.max() <= 50.0 + 2 * IK_TOL_MM / 0.005
        assert speeds.max() > 45.0     # and it did cruise
        st = b.out.stats()
        for key in ("cycles", "replies", "late", "missed", "dropped", "reply_latency_ms", "movements_completed"):
            assert key in st
        assert st["replies"] > 100 and st["dropped"] == 0
        assert not b.faults
    finally:
        await b.close()


async def test_minimal_rotation_and_axis_flip():
    b = await make_bench()
    try:
        R0 = Rotation.from_matrix((kinematics.fk(b.emu.setpoint_joints))[:3, :3])
        # nearly opposite axis: flipping is the small turn (10 deg), and the rotor sign flips
        tilt = math.radians(10.0)
        a = (math.sin(tilt), 0.0, -math.cos(tilt))
        b.out.submit(cmd((0.0, 0.0, 0.0), a))
        assert b.out.spin_sign == -1
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.2)
        z = np.array(b.tel.magnet_spin_axis)
        assert float(np.dot(z, a)) == pytest.approx(-1.0, abs=1e-4)
        R1 = Rotation.from_matrix((kinematics.fk(b.emu.setpoint_joints))[:3, :3])
        turn = R1 * R0.inv()
        assert math.degrees(turn.magnitude()) == pytest.approx(10.0, abs=0.05)
        # minimal: the turn axis is perpendicular to both spin axes (no twist about the axis)
        z0 = R0.apply([0, 0, 1])
        assert abs(float(np.dot(turn.as_rotvec() / turn.magnitude(), z0))) < 1e-3
        # a 60 deg change of axis, position kept: a 60 deg turn, sign back to +1 when aligned
        a2 = (0.0, math.sin(math.radians(60.0)), math.cos(math.radians(60.0)))
        b.out.submit(cmd((0.0, 0.0, 0.0), a2))
        assert b.out.spin_sign == 1
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 2, 8.0)
        await asyncio.sleep(0.2)
        assert np.dot(np.array(b.tel.magnet_spin_axis), a2) == pytest.approx(1.0, abs=1e-4)
        assert b.tel.magnet_position_mm == pytest.approx((0.0, 0.0, 0.0), abs=0.05)
        assert b.emu.stats.safety_stops == 0
        assert b.out.stats()["axis_flips"] == 1
    finally:
        await b.close()


@pytest.mark.parametrize("allow_flip, turn_deg, sign", [(True, 80.0, -1), (False, 100.0, 1)])
async def test_a_100_deg_axis_change_turns_80_deg_with_flip_or_100_without(allow_flip, turn_deg, sign):
    b = await make_bench(period_ms=10, allow_axis_flip=allow_flip)
    try:
        R0 = Rotation.from_matrix(kinematics.fk(b.emu.setpoint_joints)[:3, :3])
        a = Rotation.from_euler("x", 100.0, degrees=True).apply([0.0, 0.0, 1.0])   # twin frame
        b.out.submit(cmd((0.0, 0.0, 0.0), a))
        assert b.out.spin_sign == sign
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 8.0)
        await asyncio.sleep(0.2)
        assert float(np.dot(np.array(b.tel.magnet_spin_axis), a)) == pytest.approx(float(sign), abs=1e-4)
        R1 = Rotation.from_matrix(kinematics.fk(b.emu.setpoint_joints)[:3, :3])
        assert math.degrees((R1 * R0.inv()).magnitude()) == pytest.approx(turn_deg, abs=0.05)
        assert b.tel.magnet_position_mm == pytest.approx((0.0, 0.0, 0.0), abs=0.05)
        assert not b.faults and b.emu.stats.safety_stops == 0
    finally:
        await b.close()


async def test_free_twist_tracks_position_and_axis_only():
    b = await make_bench(period_ms=10, free_twist=True)
    try:
        a = Rotation.from_euler("x", 100.0, degrees=True).apply([0.0, 0.0, 1.0])
        b.out.submit(cmd((10.0, 0.0, 0.0), a))
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 8.0)
        await asyncio.sleep(0.2)
        assert float(np.dot(np.array(b.tel.magnet_spin_axis), a)) == pytest.approx(-1.0, abs=1e-3)
        assert b.tel.magnet_position_mm == pytest.approx((10.0, 0.0, 0.0), abs=0.05)
        assert not b.faults and b.emu.stats.safety_stops == 0
        assert float(b.emu.max_step_ratio.max()) <= 0.8 + 1e-9
    finally:
        await b.close()


async def test_a_trajectory_keeps_every_joint_step_within_limits():
    b = await make_bench(period_ms=2)
    try:
        path = [((40.0, 0.0, 0.0), (0.0, 0.0, 1.0)), ((40.0, 40.0, -10.0), (0.3, 0.0, 1.0)),
                ((0.0, 40.0, 20.0), (0.0, -0.4, 1.0)), ((-30.0, 0.0, 0.0), (0.5, 0.5, 1.0)), ((0.0, 0.0, 0.0), (0.0, 0.0, 1.0))]
        for i, (p, a) in enumerate(path):
            b.out.submit(cmd(p, a))
            await asyncio.sleep(0.4)   # re-plan mid-motion: the next target comes before arrival
        assert await wait_for(lambda: b.out.counts["movements_completed"] >= 1 and not b.tel.moving, 10.0)
        assert b.emu.stats.safety_stops == 0
        assert float(b.emu.max_step_ratio.max()) <= 0.8 + 1e-9
        qs = np.array([m.command_data.joint_position for st, m in b.emu.replies if st == S.COMMANDING_ACTIVE])
        assert np.all(np.isfinite(qs))
        assert np.all(np.abs(np.diff(qs, axis=0)) <= kinematics.JOINT_VMAX_RAD_S * 0.002 * 0.8 + 1e-12)
        assert all(kinematics.within_limits(q) for q in qs)
        speeds = np.linalg.norm(np.diff(commanded_magnet_positions(b), axis=0), axis=1) / 0.002
        assert speeds.max() <= 50.0 + 2 * IK_TOL_MM / 0.002
        assert not b.faults
    finally:
        await b.close()


async def test_ik_failure_holds_the_last_good_command_and_reports_hold():
    b = await make_bench(period_ms=10, v_max_mm_s=250.0, a_max_mm_s2=2000.0)
    try:
        b.out.submit(cmd((0.0, 0.0, 2000.0)))     # far beyond the 800 mm reach
        assert await wait_for(lambda: "ik_failed" in b.reasons(), 20.0)
        f = next(f for f in b.faults if f.reason == "ik_failed")
        assert f.level is FaultLevel.HOLD and f.source == "fri"
        await asyncio.sleep(0.01)
        held = b.emu.setpoint_joints
        n = len(b.emu.replies)
        await asyncio.sleep(0.3)
        later = [m.command_data.joint_position for _, m in list(b.emu.replies)[n:]]
        assert later and all(np.array_equal(q, held) for q in later)   # the last good one, repeated
        assert np.all(np.isfinite(held)) and kinematics.within_limits(held) and np.any(held != 0.0)
        assert b.emu.stats.safety_stops == 0
        assert b.out.counts["ik_failures"] == 1
        # a reachable target afterwards moves again
        before = b.tel.magnet_position_mm
        b.out.submit(cmd((before[0], before[1], before[2] - 30.0)))
        assert await wait_for(lambda: b.out.counts["movements_completed"] >= 1, 5.0)
    finally:
        await b.close()


async def test_hold_freezes_the_arm_mid_motion():
    b = await make_bench()
    try:
        b.out.submit(cmd((60.0, 0.0, 0.0)))
        await asyncio.sleep(0.4)
        x_hold = b.tel.magnet_position_mm[0]
        b.out.hold("test")
        # the arm brakes within a_max (never jumped): 50 mm/s at 250 mm/s^2 stops in 0.2 s, 5 mm
        await asyncio.sleep(0.35)
        frozen = b.emu.setpoint_joints
        await asyncio.sleep(0.3)
        np.testing.assert_array_equal(b.emu.setpoint_joints, frozen)
        x = b.tel.magnet_position_mm[0]
        assert 5.0 < x < 55.0   # stopped on the way
        assert x - x_hold < 5.0 + 1.0  # the braking distance
        assert not b.tel.moving
    finally:
        await b.close()


async def test_leaving_commanding_is_a_hold_and_the_next_session_waits_for_a_new_command():
    b = await make_bench()
    try:
        b.out.submit(cmd((60.0, 0.0, 0.0)))
        await asyncio.sleep(0.3)
        b.emu.stop_commanding()
        assert await wait_for(lambda: "fri_left_commanding" in b.reasons(), 0.1)
        assert all(f.level is FaultLevel.HOLD for f in b.faults)
        assert not b.out.ready()
        b.emu.start_commanding()
        assert await wait_for(b.out.ready, 2.0)
        still = b.emu.setpoint_joints
        await asyncio.sleep(0.5)
        np.testing.assert_array_equal(b.emu.setpoint_joints, still)   # it did not resume on its own
        b.out.submit(cmd((60.0, 0.0, 0.0)))
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.2)
        assert b.tel.magnet_position_mm == pytest.approx((60.0, 0.0, 0.0), abs=0.05)
    finally:
        await b.close()


async def test_silence_and_late_replies_report_hold_faults():
    b = await make_bench(timeout_s=0.05)
    try:
        b.emu.link_up = False
        assert await wait_for(lambda: "fri_timeout" in b.reasons(), 0.2)
        assert b.out.counts["faults"] >= 1
        b.emu.link_up = True
        assert await wait_for(lambda: "fri_left_commanding" in b.reasons(), 0.5)
        assert {f.level for f in b.faults} == {FaultLevel.HOLD}
    finally:
        await b.close()


async def test_close_while_commanding_holds_until_the_robot_leaves():
    b = await make_bench()
    try:
        b.out.submit(cmd((60.0, 0.0, 0.0)))
        await asyncio.sleep(0.3)
        task = asyncio.ensure_future(b.out.close())
        await asyncio.sleep(0.01)
        held = b.emu.setpoint_joints
        await asyncio.sleep(0.2)
        assert not task.done()
        np.testing.assert_array_equal(b.emu.setpoint_joints, held)
        b.emu.stop_commanding()
        await asyncio.wait_for(task, 0.05)
    finally:
        await b.emu.stop()


async def test_cartesian_mode_commands_the_flange_pose():
    b = await make_bench("2.7", command_mode="cartesian")
    try:
        b.out.submit(cmd((20.0, 10.0, -10.0), (0.2, 0.0, 1.0)))
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.2)
        assert b.tel.magnet_position_mm == pytest.approx((20.0, 10.0, -10.0), abs=0.05)
        a = np.array([0.2, 0.0, 1.0]) / math.hypot(0.2, 1.0)
        assert float(np.dot(b.tel.magnet_spin_axis, a)) == pytest.approx(1.0, abs=1e-4)
        last = list(b.emu.replies)[-1][1]
        assert last.command_data.cartesian_pose is not None and last.command_data.joint_position is None
        assert b.emu.stats.safety_stops == 0
    finally:
        await b.close()


async def test_anchor_base_reports_the_magnet_in_the_configured_twin_frame():
    T = {"position_mm": [500.0, 20.0, 100.0], "rpy_deg": [180.0, 0.0, 90.0]}
    b = await make_bench(anchor="base", base_from_twin=T)
    try:
        M = kinematics.fk(b.emu.measured_joints)
        M_fm = np.eye(4)
        M_fm[2, 3] = TOOL_MM
        R = Rotation.from_euler("xyz", [180.0, 0.0, 90.0], degrees=True).as_matrix()
        p_base = (M @ M_fm)[:3, 3]
        expected = R.T @ (p_base - np.array([500.0, 20.0, 100.0]))
        assert b.tel.magnet_position_mm == pytest.approx(tuple(expected), abs=1e-6)
        # a command in that twin frame lands at the right base position
        target_twin = expected + np.array([10.0, 0.0, 0.0])
        axis_twin = R.T @ M[:3, 2]
        b.out.submit(cmd(target_twin, axis_twin))
        assert await wait_for(lambda: b.out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.2)
        p_now = (kinematics.fk(b.emu.measured_joints) @ M_fm)[:3, 3]
        np.testing.assert_allclose(p_now, p_base + R @ np.array([10.0, 0.0, 0.0]), atol=0.05)
    finally:
        await b.close()


async def test_bad_commands_and_small_moves_do_not_move_the_arm():
    b = await make_bench()
    try:
        start = b.emu.setpoint_joints
        b.out.submit(cmd((math.nan, 0.0, 0.0)))
        b.out.submit(cmd((1.0, 0.0, 0.0), (0.0, 0.0, 0.0)))
        b.out.submit(cmd((0.05, 0.0, 0.0)))            # inside the 0.1 mm deadband
        b.out.submit(cmd((5.0, 0.0, 0.0), arm_move=False))
        await asyncio.sleep(0.3)
        np.testing.assert_array_equal(b.emu.setpoint_joints, start)
        assert b.out.counts["rejected"] == 2 and b.out.counts["deadbanded"] == 1
    finally:
        await b.close()


async def test_commands_before_commanding_are_dropped_not_queued():
    clock = LoopClock()
    faults: list = []
    ctx = PluginContext(clock=clock, bus=Bus(), report_fault=faults.append)
    out = FriOutput(FriOutput.Options(controller_host=LOCAL, controller_port=0, local_host=LOCAL, local_port=0), ctx)
    await out.start()
    try:
        assert not out.ready()
        out.submit(cmd((10.0, 0.0, 0.0)))
        assert out.counts["rejected_not_ready"] == 1
    finally:
        await out.close()


def test_options_are_checked():
    ctx = PluginContext(clock=LoopClock(), bus=Bus(), report_fault=lambda f: None)
    with pytest.raises(InputError, match="cartesian"):
        FriOutput(FriOutput.Options(version="1.15", command_mode="cartesian"), ctx)
    with pytest.raises(InputError, match="flange_to_magnet"):
        FriOutput(FriOutput.Options(flange_to_magnet={"position_mm": [0, 0]}), ctx)
    with pytest.raises(InputError, match="base_from_twin"):
        FriOutput(FriOutput.Options(base_from_twin={"position_mm": [0, 0, 0], "quaternion_wxyz": [2, 0, 0, 0]}), ctx)


async def test_resume_after_hold_reaims_the_arm_at_the_same_target():
    """A HOLD stops the arm short of its target; the resume command (same pose, arm_move False)
    must bring it there, not leave the magnet where the hold froze it."""
    b = await make_bench()
    try:
        target = (60.0, 0.0, 0.0)
        b.out.submit(cmd(target))
        await asyncio.sleep(0.4)
        b.out.hold("test")
        await asyncio.sleep(0.5)
        stopped = np.array(b.tel.magnet_position_mm)
        assert np.linalg.norm(stopped - target) > 5.0
        b.out.submit(cmd(target, arm_move=False))
        assert await wait_for(lambda: np.linalg.norm(np.array(b.tel.magnet_position_mm) - target) < 0.5, 10.0)
    finally:
        await b.close()


async def test_ready_is_false_while_the_link_is_silent():
    b = await make_bench(timeout_s=0.05)
    try:
        assert b.out.ready()
        b.emu.link_up = False
        assert await wait_for(lambda: not b.out.ready(), 2.0)
        b.out.submit(cmd((10.0, 0.0, 0.0)))
        assert b.out.counts["rejected_not_ready"] >= 1
    finally:
        b.emu.link_up = True
        await b.close()
