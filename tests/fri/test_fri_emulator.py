"""The robot-controller emulator: start pose, arm dynamics, quality thresholds, safety stop, CLI."""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal

import numpy as np
import pytest

from vistad.clock import LoopClock
from vistad.errors import InputError
from vistad.io import kinematics
from vistad.io.fri.client import ClientConfig, FRIClient
from vistad.io.fri.messages import ConnectionQuality, SafetyState, SessionState
from vistad.sim import robot_cmd
from vistad.sim.robot import DEFAULT_Q0_DEG, EmulatorConfig

from .fri_helpers import LOCAL, RecordingApp, make_pair, wait_for

S = SessionState
Q = ConnectionQuality


def test_default_start_pose_points_the_flange_down_in_front_of_the_base():
    T = kinematics.fk(np.radians(DEFAULT_Q0_DEG))
    np.testing.assert_allclose(T[:3, 2], [0.0, 0.0, -1.0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [546.41, 0.0, 360.41], atol=0.01)
    J = kinematics.jacobian(np.radians(DEFAULT_Q0_DEG))
    assert np.linalg.svd(J, compute_uv=False)[-1] > 0.1    # well away from singularities


def test_config_is_validated():
    with pytest.raises(ValueError, match="period_ms"):
        EmulatorConfig(period_ms=3)
    with pytest.raises(ValueError, match="2.x"):
        EmulatorConfig(version="1.15", command_mode="cartesian")
    with pytest.raises(ValueError, match="q0_deg"):
        EmulatorConfig(q0_deg=(0.0,) * 6)


@pytest.mark.looptime
async def test_arm_follows_the_setpoint_with_a_first_order_lag():
    state = {"n": 0}

    def fn(st):
        state["n"] += 1
        q = np.radians(DEFAULT_Q0_DEG)
        q[0] += 0.005           # one step of 0.005 rad (< 1.71 rad/s * 5 ms), then held
        return q
    p = await make_pair("2.7", 5, app=RecordingApp(fn), noise_std_rad=0.0, lag_tau_s=0.02)
    try:
        assert await wait_for(lambda: state["n"] >= 1, 3.0)
        q_start = np.radians(DEFAULT_Q0_DEG)[0]
        await asyncio.sleep(0.0001)
        samples = []
        for _ in range(10):
            samples.append(p.emu.true_joints[0] - q_start)
            await asyncio.sleep(0.005)
        err = 0.005 - np.array(samples)
        ratios = err[1:] / err[:-1]
        np.testing.assert_allclose(ratios, math.exp(-0.005 / 0.02), rtol=1e-9)
        assert p.emu.stats.safety_stops == 0
    finally:
        await p.close()


@pytest.mark.looptime
async def test_measured_joints_carry_seeded_noise():
    p = await make_pair("2.7", 5, noise_std_rad=1e-4, seed=7)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        samples = []
        for _ in range(200):
            samples.append(np.asarray(p.client.last_state.measured_joint_position) - p.emu.true_joints)
            await asyncio.sleep(0.005)
        sd = float(np.std(np.array(samples)))
        assert 0.8e-4 < sd < 1.2e-4
    finally:
        await p.close()


@pytest.mark.looptime
@pytest.mark.parametrize("version", ["1.15", "2.7"])
async def test_monitoring_messages_carry_the_schema_fields(version):
    p = await make_pair(version, 5, noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 3.0)
        msg = p.client.last_state.msg
        md = msg.monitor_data
        assert len(msg.robot_info.drive_state) == 7 and msg.robot_info.safety_state == SafetyState.NORMAL_OPERATION
        assert msg.ipo_data.joint_position == pytest.approx(tuple(p.emu.setpoint_joints), abs=0)
        assert msg.connection_info.send_period_ms == 5
        if version == "1.15":
            assert md.commanded_joint_position is not None and md.measured_cartesian_pose is None
        else:
            assert md.commanded_joint_position is None and md.external_force == (0.0,) * 6
            T = kinematics.fk(md.measured_joint_position)
            assert md.measured_cartesian_pose.element[:3] == pytest.approx(tuple(T[:3, 3]), abs=1e-9)
            assert md.measured_redundancy_information.value == md.measured_joint_position[2]
    finally:
        await p.close()


@pytest.mark.looptime
@pytest.mark.parametrize("drop_every, delay_frac, expected, commanding", [
    (0, 0.0, {Q.EXCELLENT}, True),
    (100, 0.0, {Q.GOOD, Q.EXCELLENT}, True),     # <= 1 miss in a window of 50 (2 %)
    (20, 0.0, {Q.FAIR}, False),                   # 5 % missing
    (4, 0.0, {Q.POOR}, False),                    # 25 % missing
    (0, 0.3, {Q.GOOD}, True),                     # on time, but mean latency 0.3 P > 0.25 P
    (0, 0.6, {Q.FAIR}, False),                    # mean latency 0.6 P > 0.5 P
])
async def test_quality_follows_the_documented_thresholds(drop_every, delay_frac, expected, commanding):
    p = await make_pair("2.7", 5, relay=True)
    try:
        p.relay.drop_every = drop_every
        p.relay.delay_s = delay_frac * 0.005
        await asyncio.sleep(0.5)
        seen = set()
        for _ in range(200):
            seen.add(p.emu.quality)
            await asyncio.sleep(0.005)
        assert seen <= expected and seen
        assert (p.emu.session_state == S.COMMANDING_ACTIVE) is commanding
    finally:
        await p.close()


@pytest.mark.looptime
async def test_a_too_fast_step_is_a_latched_safety_stop():
    jump = {"on": True}

    def fn(st):
        q = np.asarray(st.ipo_joint_position).copy()
        if jump["on"]:
            q[3] += 0.05     # 0.05 rad in 5 ms = 10 rad/s on A4 (limit 2.27 rad/s)
        return q
    p = await make_pair("1.15", 5, app=RecordingApp(fn), noise_std_rad=0.0)
    try:
        assert await wait_for(lambda: p.emu.stats.safety_stops == 1, 3.0)
        start = np.radians(DEFAULT_Q0_DEG)
        np.testing.assert_allclose(p.emu.setpoint_joints, start, atol=1e-12)   # never applied
        assert "A4" in p.emu.last_safety_reason
        assert await wait_for(lambda: p.client.session_state == S.MONITORING_READY, 0.05)
        assert p.client.last_state.safety_state == SafetyState.SAFETY_STOP_LEVEL_0
        assert "fri_left_commanding" in p.fault_reasons()
        await asyncio.sleep(0.5)
        assert p.emu.session_state == S.MONITORING_READY      # latched: no new overlay
        jump["on"] = False
        p.emu.acknowledge()
        assert await wait_for(lambda: p.client.session_state == S.COMMANDING_ACTIVE, 1.0)
        assert p.client.last_state.safety_state == SafetyState.NORMAL_OPERATION
    finally:
        await p.close()


@pytest.mark.looptime
async def test_a_command_outside_the_joint_limits_is_a_safety_stop():
    q_edge = list(DEFAULT_Q0_DEG)
    q_edge[1] = 118.99                         # 0.01 deg inside the 119 deg command limit

    def fn(st):
        q = np.asarray(st.ipo_joint_position).copy()
        q[1] += math.radians(0.05)             # a small step that crosses the limit
        return q
    p = await make_pair("2.7", 5, app=RecordingApp(fn), noise_std_rad=0.0, q0_deg=tuple(q_edge))
    try:
        assert await wait_for(lambda: p.emu.stats.safety_stops == 1, 3.0)
        assert "joint limits" in p.emu.last_safety_reason
    finally:
        await p.close()


def _args(*argv: str) -> argparse.Namespace:
    ap = argparse.ArgumentParser()
    sub = ap.add_subparsers()
    robot_cmd.register(sub)
    return ap.parse_args(["robot", *argv])


def test_cli_arguments():
    cfg = robot_cmd.config_from_args(_args("--port", "30201", "--version", "1.15", "--period-ms", "2"))
    assert (cfg.client_host, cfg.client_port, cfg.bind_host, cfg.bind_port) == ("127.0.0.1", 30201, "127.0.0.2", 30201)
    assert cfg.version == "1.15" and cfg.period_ms == 2 and cfg.auto_command
    cfg = robot_cmd.config_from_args(_args("--client", "10.0.0.5:30205", "--bind", "0.0.0.0:0", "--no-auto-command"))
    assert (cfg.client_host, cfg.client_port, cfg.bind_port, cfg.auto_command) == ("10.0.0.5", 30205, 0, False)
    with pytest.raises(InputError, match="--client"):
        robot_cmd.config_from_args(_args("--client", "nohost"))
    with pytest.raises(InputError, match="q0-deg"):
        robot_cmd.config_from_args(_args("--q0-deg", "1,2,3"))
    with pytest.raises(InputError, match="cartesian"):
        robot_cmd.config_from_args(_args("--version", "1.15", "--command-mode", "cartesian"))
    assert _args().func is robot_cmd.run


@pytest.mark.realtime
async def test_standalone_emulator_serves_a_client_until_sigterm():
    clock = LoopClock()
    app = RecordingApp()
    client = FRIClient(ClientConfig(version="2.7", local_host=LOCAL, local_port=0, controller_host=LOCAL,
                                    controller_port=None), clock, app)
    await client.start()
    cfg = robot_cmd.config_from_args(_args("--client", f"{LOCAL}:{client.local_address[1]}", "--bind", f"{LOCAL}:0",
                                           "--period-ms", "10"))
    loop = asyncio.get_running_loop()
    handle = loop.call_later(0.8, os.kill, os.getpid(), signal.SIGTERM)
    try:
        summary = await asyncio.wait_for(robot_cmd.serve(cfg, duration_s=None, status_every_s=10.0), 5.0)
    finally:
        handle.cancel()
        await client.close()
    # wall-clock timing on a shared machine decides how far the session gets; the link itself
    # must have worked, and SIGTERM must have ended the session with IDLE messages
    assert summary["replies"] > 30 and summary["replies"] >= summary["sent"] - 3 - summary["missing"] - 1
    assert app.transitions[0] == (S.IDLE, S.MONITORING_WAIT)
    assert app.transitions[-1][1] == S.IDLE
    assert summary["state"] == "IDLE"
