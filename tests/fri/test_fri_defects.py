"""Issue #11 defects, each injected and its reaction asserted (virtual time, real UDP on loopback):

1. the send period the robot CLAIMS never sizes a limit: a session reporting another period than
   configured (or sending faster than it) is refused: one HOLD fault naming both values, no motion;
2. Cartesian mirrors and commands are complete, finite and valid, or the last good one is held;
3. Cartesian targets are verified through our IK (joint limits and joint speeds);
4. decode errors are counted (the codec's bounds are in test_fri_codec_bounds.py).
"""

from __future__ import annotations

import asyncio
import dataclasses
import math

import numpy as np
import pytest

from vistad import bus as topics
from vistad.bus import Bus
from vistad.clock import LoopClock
from vistad.io import kinematics
from vistad.io.fri import codec
from vistad.io.fri.client import CartesianCommand, ClientConfig, FRIApplication, FRIClient, valid_cartesian
from vistad.io.fri.messages import (
    MONITOR_MESSAGE_ID,
    ClientCommandMode,
    ConnectionInfo,
    ConnectionQuality,
    Header,
    IpoData,
    MonitorData,
    MonitoringMessage,
    OverlayType,
    QuaternionTransformation,
    RedundancyInformation,
    RedundancyStrategy,
    SessionState,
)
from vistad.plugins.outputs.fri import FriOutput
from vistad.protocols import PluginContext
from vistad.sim.robot import EmulatorConfig, RobotEmulator
from vistad.types import FaultLevel, MagnetCommand, Sense

from .fri_helpers import LOCAL, wait_for

pytestmark = pytest.mark.looptime

S = SessionState
VERSIONS = ["1.15", "2.7"]


def _cmd(seq: int, position_mm, spin_axis=(0.0, 0.0, 1.0)) -> MagnetCommand:
    return MagnetCommand(seq=seq, t_issued=0.0, frame_seq=0, milestone=0, position_mm=tuple(position_mm),
                         spin_axis=tuple(spin_axis), field_axis=(1.0, 0.0, 0.0), sense=Sense.FORWARD,
                         frequency_hz=5.0, rotating=True)


async def _output_and_emulator(version: str, configured_ms: int, real_ms: int, claimed_ms: int | None, **opts):
    faults: list = []
    ctx = PluginContext(clock=LoopClock(), bus=Bus(), report_fault=faults.append)
    out = FriOutput(FriOutput.Options(version=version, controller_host=LOCAL, controller_port=0, local_host=LOCAL,
                                      local_port=0, send_period_ms=configured_ms, **opts), ctx)
    await out.start()
    ekw = {"command_mode": "cartesian"} if opts.get("command_mode") == "cartesian" else {}
    emu = RobotEmulator(EmulatorConfig(version=version, period_ms=real_ms, claimed_period_ms=claimed_ms,
                                       client_port=out.client.local_address[1], noise_std_rad=0.0,
                                       record_replies=20000, **ekw), ctx.clock)
    await emu.start()
    return out, emu, faults


# -- 1. the period ---------------------------------------------------------------------------
@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("claimed_ms", [100, 1000, 255])
async def test_a_spoofed_send_period_is_refused_with_one_fault_naming_both_values(version, claimed_ms):
    # the robot really sends every 5 ms (as configured) but claims a longer period: before the
    # fix the joint-speed limit grew with the claim (1.47x at 100 ms, 14x at 1000 ms)
    out, emu, faults = await _output_and_emulator(version, 5, 5, claimed_ms)
    try:
        assert await wait_for(lambda: out.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        start = emu.setpoint_joints
        out.submit(_cmd(1, (40.0, 0.0, 0.0)))
        await asyncio.sleep(1.0)
        mism = [f for f in faults if f.reason == "fri_period_mismatch"]
        assert len(mism) == 1 and mism[0].level is FaultLevel.HOLD
        assert mism[0].detail["configured_ms"] == 5 and mism[0].detail["reported_ms"] == claimed_ms
        assert "5" in mism[0].detail["why"] and str(claimed_ms) in mism[0].detail["why"]
        assert not out.ready() and out.client.refused
        assert out.counts["rejected_not_ready"] == 1 and out.counts["commands"] == 0
        np.testing.assert_array_equal(emu.setpoint_joints, start)     # not one step
        assert float(emu.max_step_ratio.max()) == 0.0 and emu.stats.safety_stops == 0
        assert out.client.stats.period_mismatches > 100                # every datagram counted
        assert out.stats()["period_mismatches"] == out.client.stats.period_mismatches
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", VERSIONS)
async def test_a_spoof_mid_motion_stops_the_arm_and_the_limits_stay_the_configured_ones(version):
    out, emu, faults = await _output_and_emulator(version, 5, 5, None)
    try:
        assert await wait_for(out.ready, 3.0)
        out.submit(_cmd(1, (40.0, 0.0, 0.0)))
        await asyncio.sleep(0.3)
        emu.config = dataclasses.replace(emu.config, claimed_period_ms=100)   # spoofed datagrams from now on
        assert await wait_for(lambda: any(f.reason == "fri_period_mismatch" for f in faults), 0.05)
        await asyncio.sleep(0.02)
        held = emu.setpoint_joints
        await asyncio.sleep(0.5)
        np.testing.assert_array_equal(emu.setpoint_joints, held)
        # every step that did go out stayed within margin * v_max * (CONFIGURED 5 ms)
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9 and emu.stats.safety_stops == 0
        assert [f.reason for f in faults].count("fri_period_mismatch") == 1
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", VERSIONS)
async def test_datagrams_faster_than_the_configured_period_are_refused(version):
    # configured 10 ms, the robot claims 10 ms but really sends every 5 ms: each step sized for
    # 10 ms would go out twice as often (twice the joint speed)
    out, emu, faults = await _output_and_emulator(version, 10, 5, 10)
    try:
        assert await wait_for(lambda: any(f.reason == "fri_period_mismatch" for f in faults), 3.0)
        f = next(f for f in faults if f.reason == "fri_period_mismatch")
        assert f.detail["configured_ms"] == 10 and f.detail["measured_ms"] == pytest.approx(5.0, abs=0.05)
        assert out.client.refused and not out.ready()
        await asyncio.sleep(0.5)
        assert emu.stats.commands_applied == 0 or float(emu.max_step_ratio.max()) == 0.0
        assert [x.reason for x in faults].count("fri_period_mismatch") == 1
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("period_ms", [1, 2, 5, 10])
async def test_the_configured_period_is_accepted_and_sizes_every_step(version, period_ms):
    out, emu, faults = await _output_and_emulator(version, period_ms, period_ms, None)
    try:
        assert await wait_for(out.ready, 3.0)
        out.submit(_cmd(1, (30.0, 0.0, 0.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] == 1, 5.0)
        assert not faults and not out.client.refused
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9 and emu.stats.safety_stops == 0
        assert out.dt_s == pytest.approx(period_ms * 1e-3)
        # the magnet cruised at the 50 mm/s limit in REAL time: each step is sized for the real period
        M_fm = np.eye(4)
        M_fm[2, 3] = 80.0
        qs = [m.command_data.joint_position for st, m in emu.replies if st == S.COMMANDING_ACTIVE]
        p = np.array([(kinematics.fk(q) @ M_fm)[:3, 3] for q in qs])
        speeds = np.linalg.norm(np.diff(p, axis=0), axis=1) / (period_ms * 1e-3)
        assert 45.0 < speeds.max() <= 50.0 + 0.5
    finally:
        await emu.stop()
        await out.close()


# -- 2. Cartesian mirrors and commands --------------------------------------------------------
class _Transport:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data, addr) -> None:
        self.sent.append(bytes(data))


class _App(FRIApplication):
    def __init__(self) -> None:
        self.next = None

    def command(self, state):
        return self.next


GOOD_POSE = (500.0, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0)


def _cart_client(app: FRIApplication | None = None, **kw) -> tuple[FRIClient, _Transport, list]:
    faults: list = []
    c = FRIClient(ClientConfig(version="2.7", controller_host=LOCAL, controller_port=None, send_period_ms=5, **kw),
                  _FixedClock(), app or _App(), on_fault=lambda r, d: faults.append((r, d)))
    c._controller_ip = LOCAL
    tr = _Transport()
    c._transport = tr
    return c, tr, faults


class _FixedClock:
    t = 0.0

    def now(self) -> float:
        return self.t


def _mon(seq: int, st: SessionState, pose=GOOD_POSE, red=0.2) -> bytes:
    ipo = IpoData(joint_position=(0.0, 0.5, 0.0, -1.5, 0.0, 1.0, 0.0),
                  cartesian_pose=None if pose is None else QuaternionTransformation("", tuple(pose)),
                  redundancy_information=None if red is None else RedundancyInformation(RedundancyStrategy.E1, red),
                  client_command_mode=ClientCommandMode.CARTESIAN_POSE, overlay_type=OverlayType.CARTESIAN)
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, seq, 0), monitor_data=MonitorData(measured_joint_position=(0.0,) * 7),
                            connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, 5, 1), ipo_data=ipo)
    return codec.encode_monitoring(msg, "2.7")


def _poses(tr: _Transport) -> list:
    out = []
    for d in tr.sent:
        cd = codec.decode_command(d, "2.7").command_data
        out.append(None if cd is None or cd.cartesian_pose is None else
                   (cd.cartesian_pose.element, cd.redundancy_information.value))
    return out


BAD_IPO = [
    ("nan", (500.0, math.nan, 300.0, 0.0, 1.0, 0.0, 0.0), 0.2),
    ("inf", (math.inf, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0), 0.2),
    ("inf redundancy", GOOD_POSE, math.inf),
    ("empty", (), 0.2),
    ("incomplete", (500.0, 10.0, 300.0), 0.2),
    ("not a unit quaternion", (500.0, 10.0, 300.0, 0.0, 2.0, 0.0, 0.0), 0.2),
    ("zero quaternion", (500.0, 10.0, 300.0, 0.0, 0.0, 0.0, 0.0), 0.2),
    ("beyond reach", (1e9, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0), 0.2),
    ("no redundancy", GOOD_POSE, None),
]


@pytest.mark.parametrize("why, pose, red", BAD_IPO, ids=[b[0] for b in BAD_IPO])
def test_a_bad_ipo_cartesian_pose_is_never_mirrored_the_last_good_one_is(why, pose, red):
    c, tr, faults = _cart_client()
    # first datagram in COMMANDING_WAIT is bad: nothing valid to mirror yet -> header only
    c.datagram_received(_mon(1, S.COMMANDING_WAIT, pose, red), (LOCAL, 1))
    c.datagram_received(_mon(2, S.COMMANDING_WAIT), (LOCAL, 1))             # a good one
    for k in range(3, 8):                                                   # bad again: hold the good one
        c.datagram_received(_mon(k, S.COMMANDING_WAIT, pose, red), (LOCAL, 1))
    c.datagram_received(_mon(8, S.COMMANDING_ACTIVE, pose, red), (LOCAL, 1))  # hold in ACTIVE too
    got = _poses(tr)
    non_finite = why in ("nan", "inf", "inf redundancy")
    if non_finite:   # the codec refuses the whole datagram: counted, never answered
        assert c.stats.decode_errors == 7 and got == [(GOOD_POSE, 0.2)]
        return
    assert got[0] is None
    assert got[1:] == [(GOOD_POSE, 0.2)] * 7
    assert c.stats.invalid_commands == 7
    assert [r for r, _ in faults] == ["fri_command_invalid"]   # reported once, counted every time


BAD_APP = [
    CartesianCommand((500.0, 10.0, math.nan, 0.0, 1.0, 0.0, 0.0)),
    CartesianCommand((500.0, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0), math.inf),
    CartesianCommand(()),
    CartesianCommand((500.0, 10.0)),
    CartesianCommand((500.0, 10.0, 300.0, 0.3, 0.3, 0.3, 0.3)),
    CartesianCommand(("a",) * 7),
    (0.0,) * 7,          # joints while the robot is in CARTESIAN_POSE mode
]


@pytest.mark.parametrize("bad", BAD_APP)
def test_a_bad_cartesian_command_is_not_sent_the_last_good_one_is(bad):
    app = _App()
    c, tr, faults = _cart_client(app)
    c.datagram_received(_mon(1, S.COMMANDING_WAIT), (LOCAL, 1))
    good = CartesianCommand((501.0, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0), 0.21)
    app.next = good
    c.datagram_received(_mon(2, S.COMMANDING_ACTIVE), (LOCAL, 1))
    app.next = bad
    for k in range(3, 6):
        c.datagram_received(_mon(k, S.COMMANDING_ACTIVE), (LOCAL, 1))
    got = _poses(tr)
    assert got == [(GOOD_POSE, 0.2)] + [(good.pose, 0.21)] * 4
    assert c.stats.invalid_commands == 3 and [r for r, _ in faults] == ["fri_command_invalid"]


def test_valid_cartesian_accepts_only_complete_finite_unit_poses():
    assert valid_cartesian(CartesianCommand(GOOD_POSE, 0.1)) == CartesianCommand(GOOD_POSE, 0.1)
    assert valid_cartesian(CartesianCommand(GOOD_POSE)) == CartesianCommand(GOOD_POSE, None)
    nearly = (0.0, 0.0, 0.0, 1.0 + 5e-4, 0.0, 0.0, 0.0)
    assert valid_cartesian(CartesianCommand(nearly)) is not None
    assert valid_cartesian(CartesianCommand((0.0, 0.0, 0.0, 1.01, 0.0, 0.0, 0.0))) is None


def test_decode_errors_are_counted_and_never_answered():
    c, tr, _ = _cart_client()
    good = _mon(1, S.MONITORING_READY)
    bad_crc = bytearray(good)
    bad_crc[-1] ^= 0xFF
    c.datagram_received(bytes(bad_crc), (LOCAL, 1))
    c.datagram_received(good[:-3], (LOCAL, 1))
    c.datagram_received(b"", (LOCAL, 1))
    assert c.stats.decode_errors == 3 and c.stats.dropped == 3 and not tr.sent
    c.datagram_received(good, (LOCAL, 1))
    assert len(tr.sent) == 1 and c.stats.decode_errors == 3


# -- 3. Cartesian targets through the IK ---------------------------------------------------------
async def _cartesian_bench(**opts):
    out, emu, faults = await _output_and_emulator("2.7", 5, 5, None, command_mode="cartesian", **opts)
    assert await wait_for(out.ready, 3.0)
    return out, emu, faults


async def test_cartesian_motion_sends_our_verified_a3_and_keeps_the_joint_speed_limit():
    out, emu, faults = await _cartesian_bench()
    try:
        out.submit(_cmd(1, (40.0, -20.0, 10.0), (0.3, 0.0, 1.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] == 1, 5.0)
        await asyncio.sleep(0.1)
        assert not faults and emu.stats.safety_stops == 0
        # the controller's own IK of every pose we sent stepped within margin * v_max * dt
        assert 0.1 < float(emu.max_step_ratio.max()) <= 0.8 + 0.02
        active = [m.command_data for st, m in emu.replies if st == S.COMMANDING_ACTIVE]
        assert all(cd.joint_position is None and cd.cartesian_pose is not None for cd in active)
        reds = np.array([cd.redundancy_information.value for cd in active])
        assert np.all(np.abs(np.diff(reds)) <= kinematics.JOINT_VMAX_RAD_S[2] * 0.005 * 0.8 + 1e-12)
        assert out.counts["knots_planned"] > 0
    finally:
        await emu.stop()
        await out.close()


async def test_a_cartesian_target_our_ik_cannot_reach_within_the_limits_is_a_hold_not_a_pose():
    out, emu, faults = await _cartesian_bench(v_max_mm_s=250.0, a_max_mm_s2=2000.0)
    try:
        out.submit(_cmd(1, (0.0, 0.0, 2000.0)))      # beyond the 800 mm reach: before the fix sent anyway
        assert await wait_for(lambda: any(f.reason == "ik_failed" for f in faults), 10.0)
        assert out.counts["ik_failures"] == 1
        await asyncio.sleep(0.02)
        n = len(emu.replies)
        await asyncio.sleep(0.3)
        later = [m.command_data.cartesian_pose.element for _, m in list(emu.replies)[n:]]
        assert later and all(p == later[0] for p in later)      # the last good pose, held
        assert emu.stats.safety_stops == 0 and float(emu.max_step_ratio.max()) <= 0.8 + 0.02
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("what", ["position limit", "speed limit"])
async def test_a_cartesian_target_whose_ik_breaks_a_joint_limit_is_refused(monkeypatch, what):
    """Before #11 the Cartesian branch checked no joint limit at all. Now every knot's IK
    solution is checked (limits, per-knot speed) and a violation holds the last good pose."""
    out, emu, faults = await _cartesian_bench()
    try:
        real = kinematics.ik_step

        def breaking(T, q, *a, **kw):
            step = real(T, q, *a, **kw)
            bad = np.array(step.q_next, dtype=float)
            if what == "position limit":
                bad[0] = math.radians(171.0)          # past the 169 deg command limit of A1
            else:
                bad[5] = q[5] + 0.2                    # 11 deg in one 10 ms knot: 6x the A6 speed limit
            return kinematics.IKStep(bad, step.residual_mm, step.residual_deg, True)

        monkeypatch.setattr(kinematics, "ik_step", breaking)
        before = [m.command_data.cartesian_pose.element for st, m in emu.replies if st == S.COMMANDING_ACTIVE][-1]
        out.submit(_cmd(1, (30.0, 0.0, 0.0)))
        assert await wait_for(lambda: any(f.reason == "joint_limit" for f in faults), 1.0)
        assert out.counts["limit_violations"] == 1
        await asyncio.sleep(0.2)
        after = [m.command_data.cartesian_pose.element for st, m in emu.replies if st == S.COMMANDING_ACTIVE]
        assert all(p == before for p in after[-30:])           # the last good pose, held
        assert emu.stats.safety_stops == 0 and float(emu.max_step_ratio.max()) < 1e-9   # (the controller's IK noise)
        f = next(f for f in faults if f.reason == "joint_limit")
        assert f.level is FaultLevel.HOLD
    finally:
        await emu.stop()
        await out.close()


async def test_telemetry_is_published_off_the_reply_path():
    out, emu, faults = await _output_and_emulator("2.7", 1, 1, None)
    seen = []
    out.ctx.bus.subscribe(topics.ARM, seen.append)
    try:
        assert await wait_for(out.ready, 3.0)
        calls = []
        orig = out._publish_telemetry
        out._publish_telemetry = lambda: (calls.append(out.client.stats.datagrams), orig())
        await asyncio.sleep(1.0)
        # at 1 ms, the telemetry task publishes at most every telemetry_interval_ms (4 ms)
        assert 150 <= len(calls) <= 260, len(calls)
        assert not faults
    finally:
        await emu.stop()
        await out.close()


@pytest.mark.parametrize("version", VERSIONS)
async def test_at_1ms_the_reply_only_samples_the_plan_no_ik_in_the_datagram_handler(monkeypatch, version):
    out, emu, faults = await _output_and_emulator(version, 1, 1, None)
    try:
        assert await wait_for(out.ready, 3.0)
        inside = {"now": False, "ik_inside": 0, "ik_total": 0, "fk_inside": 0}
        real_ik, real_fk = kinematics.ik_step, kinematics.fk

        def ik(*a, **k):
            inside["ik_total"] += 1
            inside["ik_inside"] += inside["now"]
            return real_ik(*a, **k)

        def fk(*a, **k):
            inside["fk_inside"] += inside["now"]
            return real_fk(*a, **k)

        monkeypatch.setattr(kinematics, "ik_step", ik)
        monkeypatch.setattr(kinematics, "fk", fk)
        handler = out.client.datagram_received

        def watched(data, addr):
            inside["now"] = True
            try:
                handler(data, addr)
            finally:
                inside["now"] = False

        monkeypatch.setattr(out.client, "datagram_received", watched)
        out.submit(_cmd(1, (30.0, 10.0, 0.0)))
        assert await wait_for(lambda: out.counts["movements_completed"] == 1, 5.0)
        assert not faults and emu.stats.safety_stops == 0
        cycles = out.counts["cycles_commanded"]
        # one IK per 10 ms knot (not per 1 ms reply), none of them and no FK on the reply path
        assert inside["ik_total"] == out.counts["knots_planned"] and cycles > 8 * inside["ik_total"]
        assert inside["ik_inside"] == 0 and inside["fk_inside"] == 0 and out.counts["plan_underruns"] == 0
        assert float(emu.max_step_ratio.max()) <= 0.8 + 1e-9
    finally:
        await emu.stop()
        await out.close()


def _mon_period(seq: int, st: SessionState, period_ms: int) -> bytes:
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, seq, 0), monitor_data=MonitorData(measured_joint_position=(0.0,) * 7),
                            connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, period_ms, 1),
                            ipo_data=IpoData(joint_position=(0.0,) * 7))
    return codec.encode_monitoring(msg, "2.7")


def test_a_rate_refusal_ends_only_after_a_whole_window_at_the_right_rate():
    clock = _FixedClock()
    faults: list = []
    c = FRIClient(ClientConfig(version="2.7", controller_host=LOCAL, controller_port=None, send_period_ms=10),
                  clock, FRIApplication(), on_fault=lambda r, d: faults.append((r, d)))
    c._controller_ip = LOCAL
    c._transport = _Transport()
    seq = 0

    def feed(n: int, dt: float, st=S.MONITORING_READY):
        nonlocal seq
        for _ in range(n):
            seq += 1
            clock.t += dt
            c.datagram_received(_mon_period(seq, st, 10), (LOCAL, 1))

    feed(150, 0.005)                 # twice as fast as configured: refused after ~1 s of sequence
    assert c.refused and [r for r, _ in faults] == ["fri_period_mismatch"]
    feed(20, 0.010)                  # right rate, but the window is not complete: still refused
    assert c.refused
    feed(120, 0.010)                 # a whole window at the right rate, outside commanding
    assert not c.refused and len(faults) == 1
    feed(150, 0.010, S.COMMANDING_ACTIVE)
    assert not c.refused and len(faults) == 1
