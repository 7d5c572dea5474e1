"""The FRI client against the robot-controller emulator over real UDP on 127.0.0.1 (virtual time)."""

from __future__ import annotations

import asyncio
import dataclasses
import math
import socket
import struct

import numpy as np
import pytest

from vistad.io.fri import codec
from vistad.io.fri.messages import (
    COMMAND_MESSAGE_ID,
    MONITOR_MESSAGE_ID,
    ConnectionInfo,
    ConnectionQuality,
    Header,
    MonitorData,
    MonitoringMessage,
    SessionState,
)
from vistad.sim.robot import DEFAULT_Q0_DEG

from .fri_helpers import LOCAL, RecordingApp, make_pair, wait_for

pytestmark = pytest.mark.looptime

S = SessionState
Q0 = tuple(float(x) for x in np.radians(DEFAULT_Q0_DEG))


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_session_walks_every_state_with_the_sdk_reply_contents(version):
    p = await make_pair(version, 5, relay=True)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        await asyncio.sleep(0.05)
        assert p.app.transitions == [(S.IDLE, S.MONITORING_WAIT), (S.MONITORING_WAIT, S.MONITORING_READY),
                                     (S.MONITORING_READY, S.COMMANDING_WAIT), (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)]
        replies = list(p.emu.replies)
        seen = {st for st, _ in replies}
        assert {S.MONITORING_WAIT, S.MONITORING_READY, S.COMMANDING_WAIT, S.COMMANDING_ACTIVE} <= seen
        for st, m in replies:
            assert m.header.message_identifier == COMMAND_MESSAGE_ID
            if st in (S.MONITORING_WAIT, S.MONITORING_READY):
                if version == "1.15":   # mirrors monitorData.commandedJointPosition (= the hold pose)
                    assert m.command_data.joint_position == pytest.approx(Q0, abs=1e-12)
                else:                   # 2.x: header only
                    assert m.command_data is None
            else:                       # commanding: the IPO mirror (nothing commanded by the app)
                assert m.command_data.joint_position == pytest.approx(Q0, abs=1e-12)
        # own counter from 0, one per reply; the first reply reflects the robot's first message
        seqs = [m.header.sequence_counter for _, m in replies]
        assert seqs == list(range(len(seqs)))
        assert replies[0][1].header.reflected_sequence_counter == 1
        refl = [m.header.reflected_sequence_counter for _, m in replies]
        assert refl == list(range(1, len(refl) + 1))
        # on the wire: 1.x MONITORING reply = the 77-byte message, 2.7 = the 18-byte framed header
        first = p.relay.replies_raw[0]
        if version == "1.15":
            assert len(first) == 77 and first[:2] == b"\x0a\x08"
        else:
            assert len(first) == 18 and first[:4] == struct.pack("<I", 10)
        replies_before = p.client.stats.replies
        datagrams_before = p.client.stats.datagrams
        await p.emu.stop()   # three IDLE messages, then silence
        await asyncio.sleep(0.02)
        assert p.app.transitions[-1] == (S.COMMANDING_ACTIVE, S.IDLE)
        assert p.client.stats.datagrams == datagrams_before + 3
        assert p.client.stats.replies == replies_before   # no reply in IDLE
        assert "fri_left_commanding" in p.fault_reasons()
    finally:
        await p.close()


async def test_receive_multiplier_gates_replies():
    p = await make_pair("2.7", 2, receive_multiplier=3)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        s = p.client.stats
        assert s.replies == s.datagrams // 3
        assert s.gated == s.datagrams - s.replies
        assert p.emu.stats.missing == 0
    finally:
        await p.close()


@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_damaged_datagrams_are_dropped_and_counted(version):
    p = await make_pair(version, 5)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        good = codec.encode_monitoring(
            MonitoringMessage(Header(MONITOR_MESSAGE_ID, 99999, 0),
                              connection_info=ConnectionInfo(S.COMMANDING_ACTIVE, ConnectionQuality.GOOD, 5, 1)),
            version)
        wrong_id = codec.encode_monitoring(MonitoringMessage(Header(0x1234, 99999, 0)), version)
        six_joints_payload = (b"\x0a\x09\x08\xc2\xa2\x91\x01\x10\x01\x18\x00"
                              + b"\x1a\x38" + b"\x0a\x36" + b"".join(b"\x09" + struct.pack("<d", 0.1) for _ in range(6)))
        six = six_joints_payload if version == "1.15" else codec.frame(six_joints_payload)
        bad = [good[:5], b"\xff\xff\xff\xff", wrong_id, six]
        if version == "2.7":
            corrupted = bytearray(good)
            corrupted[8] ^= 0x40
            bad.append(bytes(corrupted))
        before = (p.client.stats.dropped, p.client.stats.replies, p.client.stats.datagrams)
        for b in bad:
            p.emu.inject(b)
        await asyncio.sleep(0.05)
        assert p.client.stats.dropped - before[0] == len(bad)
        assert p.client.stats.bad_id == 1
        assert p.client.session_state == S.COMMANDING_ACTIVE   # link unaffected, still answering
        assert p.client.stats.replies - before[1] == p.client.stats.datagrams - before[2] - len(bad)
    finally:
        await p.close()


async def test_datagrams_from_another_address_are_ignored():
    p = await make_pair("2.7", 5)
    # accept only the emulator's exact address from now on
    p.client.config = dataclasses.replace(p.client.config, controller_port=p.emu.local_address[1])
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind((LOCAL, 0))
    stranger.setblocking(False)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, 1, 0),
                                connection_info=ConnectionInfo(S.MONITORING_WAIT, ConnectionQuality.POOR))
        for _ in range(3):
            stranger.sendto(codec.encode_monitoring(msg, "2.7"), p.client.local_address)
        await asyncio.sleep(0.05)
        assert p.client.stats.ignored == 3
        with pytest.raises(BlockingIOError):
            stranger.recvfrom(2048)       # no reply went to the stranger
        assert p.client.session_state == S.COMMANDING_ACTIVE   # and its state did not leak in
        assert p.app.transitions[-1] == (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)
    finally:
        stranger.close()
        await p.close()


async def test_late_replies_degrade_quality_and_report_hold_then_recover_without_motion():
    p = await make_pair("2.7", 5, relay=True, noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        setpoint = p.emu.setpoint_joints
        p.relay.delay_s = 0.0075          # 1.5 periods: every reply arrives after the next send
        assert await wait_for(lambda: p.emu.session_state != S.COMMANDING_ACTIVE, 0.5)
        assert p.emu.quality < ConnectionQuality.GOOD
        assert p.emu.stats.late > 0
        assert await wait_for(lambda: "fri_left_commanding" in p.fault_reasons(), 0.1)
        p.relay.delay_s = 0.0
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        await asyncio.sleep(0.1)
        # nothing was ever commanded: the arm never moved
        np.testing.assert_allclose(p.emu.setpoint_joints, setpoint, atol=1e-12)
    finally:
        await p.close()


async def test_quality_below_good_while_commanding_is_a_fault():
    p = await make_pair("2.7", 5)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        fake = MonitoringMessage(Header(MONITOR_MESSAGE_ID, 10**6, 0),
                                 connection_info=ConnectionInfo(S.COMMANDING_ACTIVE, ConnectionQuality.FAIR, 5, 1))
        p.emu.inject(codec.encode_monitoring(fake, "2.7"))
        await asyncio.sleep(0.02)
        assert p.fault_reasons().count("fri_quality_low") == 1
    finally:
        await p.close()


async def test_silence_is_a_timeout_fault_reported_once():
    p = await make_pair("2.7", 5, client_kw={"timeout_s": 0.05})
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        p.emu.link_up = False
        await asyncio.sleep(0.3)
        assert p.fault_reasons().count("fri_timeout") == 1
        assert p.client.stats.timeouts == 1
        assert p.emu.session_state == S.MONITORING_WAIT   # the robot saw the replies stop too
        p.emu.link_up = True
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        assert p.client.stats.timeouts == 1
    finally:
        await p.close()


def _ramp_app(start_t: list, speed_rad_s: float = 0.2):
    """Moves A1 at ``speed_rad_s`` from the IPO position seen at the first command."""
    base: list = []

    def fn(state):
        if not base:
            base.append(np.asarray(state.ipo_joint_position))
            start_t.append(state.t_received)
        q = base[0].copy()
        q[0] += speed_rad_s * (state.t_received - start_t[0])
        return q
    return RecordingApp(fn)


async def test_close_while_commanding_holds_until_the_robot_leaves_commanding():
    t0: list = []
    app = _ramp_app(t0)
    p = await make_pair("1.15", 5, app=app, noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        await asyncio.sleep(0.2)
        assert p.emu.setpoint_joints[0] - Q0[0] == pytest.approx(0.2 * 0.2, abs=0.003)
        close_task = asyncio.ensure_future(p.client.close())
        await asyncio.sleep(0.001)
        calls = app.command_calls
        held = p.client.last_command_joints
        setpoint = p.emu.setpoint_joints
        await asyncio.sleep(0.2)
        assert not close_task.done()                      # still answering: the robot still commands
        assert app.command_calls == calls                 # the application is no longer asked
        np.testing.assert_allclose(p.emu.setpoint_joints, setpoint, atol=0)   # no motion
        last = [m for st, m in p.emu.replies][-1]
        assert last.command_data.joint_position == held
        assert held == pytest.approx(tuple(p.client.last_state.ipo_joint_position), abs=0)   # = the IPO mirror
        p.emu.stop_commanding()
        t_leave = p.clock.now()
        await asyncio.wait_for(close_task, 0.05)
        assert p.clock.now() - t_leave < 0.02
        assert p.emu.session_state == S.MONITORING_READY
    finally:
        await p.emu.stop()


async def test_close_gives_up_after_the_grace_period():
    p = await make_pair("2.7", 5, client_kw={"close_grace_s": 0.3})
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        t = p.clock.now()
        await p.client.close()
        assert 0.3 <= p.clock.now() - t < 0.32
        assert p.client.local_address is None
    finally:
        await p.emu.stop()


async def test_invalid_application_command_keeps_the_last_good_one():
    cycle = {"n": 0}

    def fn(state):
        cycle["n"] += 1
        q = np.asarray(state.ipo_joint_position).copy()
        if cycle["n"] == 1:
            q[1] += 0.005                      # one small valid step
            return q
        return [math.nan] * 7 if cycle["n"] % 2 else [0.0] * 6   # NaN, then a wrong shape
    p = await make_pair("2.7", 5, app=RecordingApp(fn), noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        await asyncio.sleep(0.1)
        good = np.asarray(Q0)
        good[1] += 0.005
        np.testing.assert_allclose(p.emu.setpoint_joints, good, atol=1e-12)
        assert p.client.stats.invalid_commands >= 10
        assert "fri_command_invalid" in p.fault_reasons()
        assert p.emu.stats.safety_stops == 0
        active = [m for st, m in p.emu.replies if st == S.COMMANDING_ACTIVE]
        assert all(np.allclose(m.command_data.joint_position, good, atol=1e-12) for m in active[1:])
    finally:
        await p.close()


async def test_a_new_commanding_session_mirrors_the_ipo_again():
    p = await make_pair("2.7", 5, relay=True, noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        p.emu.stop_commanding()
        assert await wait_for(lambda: p.client.session_state == S.MONITORING_READY, 0.1)
        p.emu.start_commanding()
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 1.0)
        await asyncio.sleep(0.02)
        assert p.app.transitions[-2:] == [(S.MONITORING_READY, S.COMMANDING_WAIT), (S.COMMANDING_WAIT, S.COMMANDING_ACTIVE)]
        last = list(p.emu.replies)[-1][1]
        np.testing.assert_allclose(last.command_data.joint_position, p.emu.setpoint_joints, atol=1e-12)
    finally:
        await p.close()


async def test_canary_virtual_time_is_active():
    loop = asyncio.get_running_loop()
    assert getattr(loop, "looptime_on", False) is True
    t = loop.time()
    await asyncio.sleep(3600.0)          # an hour of loop time, instantly
    assert loop.time() - t == pytest.approx(3600.0)
