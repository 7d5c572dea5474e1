"""Safety review of the #11 FRI work: adversarial cases found by the review, each a regression test."""

from __future__ import annotations

import pytest

from vistad.io.fri import codec
from vistad.io.fri.client import ClientConfig, FRIApplication, FRIClient
from vistad.io.fri.messages import (
    MONITOR_MESSAGE_ID,
    ConnectionInfo,
    ConnectionQuality,
    Header,
    IpoData,
    MonitorData,
    MonitoringMessage,
    SessionState,
)

LOCAL = "127.0.0.1"
S = SessionState


class _Clock:
    t = 0.0

    def now(self) -> float:
        return self.t


class _Transport:
    def __init__(self) -> None:
        self.sent: list[bytes] = []

    def sendto(self, data, addr) -> None:
        self.sent.append(bytes(data))


def _mon(seq: int, st: SessionState, period_ms: int, version: str) -> bytes:
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, seq & 0xFFFFFFFF, 0),
                            monitor_data=MonitorData(measured_joint_position=(0.0,) * 7),
                            connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, period_ms, 1),
                            ipo_data=IpoData(joint_position=(0.0,) * 7))
    return codec.encode_monitoring(msg, version)


def _client(version: str, faults: list) -> tuple[FRIClient, _Clock]:
    clock = _Clock()
    c = FRIClient(ClientConfig(version=version, controller_host=LOCAL, controller_port=None, send_period_ms=10),
                  clock, FRIApplication(), on_fault=lambda r, d: faults.append((r, d)))
    c._controller_ip = LOCAL
    c._transport = _Transport()
    return c, clock


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_a_spoofer_interleaving_its_own_sequence_counter_is_still_caught_by_the_rate_check(version):
    # the real robot sends every 10 ms (as configured); a spoofer on the cell network interleaves
    # datagrams with the same claim but its OWN counter, so two datagrams (two plan steps sized
    # for 10 ms) arrive every 10 ms. Each counter jump used to restart the rate window: never caught.
    faults: list = []
    c, clock = _client(version, faults)
    for k in range(300):                         # 3 s
        clock.t += 0.005
        c.datagram_received(_mon(1000 + k, S.MONITORING_READY, 10, version), (LOCAL, 1))
        clock.t += 0.005
        c.datagram_received(_mon(7_000_000 + 3 * k, S.MONITORING_READY, 10, version), (LOCAL, 1))
    assert c.refused
    assert [r for r, _ in faults] == ["fri_period_mismatch"]


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_a_counter_that_jumps_every_datagram_does_not_switch_the_rate_check_off(version):
    faults: list = []
    c, clock = _client(version, faults)
    for k in range(300):                         # every 5 ms, configured 10 ms, counter +20000 each time
        clock.t += 0.005
        c.datagram_received(_mon(20_000 * k, S.MONITORING_READY, 10, version), (LOCAL, 1))
    assert c.refused


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_lost_datagrams_and_a_counter_wrap_are_not_a_rate_refusal(version):
    faults: list = []
    c, clock = _client(version, faults)
    seq = 0xFFFFFFFF - 50
    for k in range(400):                         # every 10 ms, every 3rd lost, the counter wraps
        clock.t += 0.010
        seq += 1
        if k % 3 == 0:
            continue
        c.datagram_received(_mon(seq, S.MONITORING_READY, 10, version), (LOCAL, 1))
    assert not c.refused and faults == []


class _Cmd(FRIApplication):
    def __init__(self) -> None:
        self.q = None

    def command(self, state):
        return self.q


def _mon_ipo(seq: int, st: SessionState, ipo, version: str) -> bytes:
    msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, seq, 0),
                            monitor_data=MonitorData(measured_joint_position=tuple(ipo)),
                            connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, 10, 1),
                            ipo_data=IpoData(joint_position=tuple(ipo)))
    return codec.encode_monitoring(msg, version)


@pytest.mark.parametrize("version", ["1.15", "2.7"])
def test_active_wait_active_never_replays_the_previous_sessions_command(version):
    # ACTIVE (the app moved the arm to qa) -> WAIT (the controller's IPO is qb: mirrored) -> ACTIVE
    # with the app holding: the hold must repeat what was sent last (the qb mirror), not jump
    # back to the previous session's qa in one cycle
    app = _Cmd()
    clock = _Clock()
    faults: list = []
    c = FRIClient(ClientConfig(version=version, controller_host=LOCAL, controller_port=None, send_period_ms=10),
                  clock, app, on_fault=lambda r, d: faults.append(r))
    c._controller_ip = LOCAL
    c._transport = tr = _Transport()
    qa = (0.3, 0.5, 0.0, -1.5, 0.0, 1.0, 0.0)
    qb = (0.0, 0.5, 0.0, -1.5, 0.0, 1.0, 0.0)
    seq = 0
    sent: list = []

    def step(st, ipo):
        nonlocal seq
        seq += 1
        clock.t += 0.010
        c.datagram_received(_mon_ipo(seq, st, ipo, version), (LOCAL, 1))
        sent.append(codec.decode_command(tr.sent[-1], version).command_data.joint_position)

    step(S.COMMANDING_WAIT, qb)
    app.q = qa
    step(S.COMMANDING_ACTIVE, qb)
    assert sent[-1] == qa
    step(S.COMMANDING_WAIT, qb)          # left ACTIVE (fri_left_commanding): the IPO mirror
    assert sent[-1] == qb
    app.q = None                         # a new ACTIVE with nothing commanded yet: hold
    step(S.COMMANDING_ACTIVE, qb)
    step(S.COMMANDING_ACTIVE, qb)
    assert sent[-2] == qb and sent[-1] == qb


def test_cartesian_active_wait_active_never_replays_the_previous_spells_pose():
    from vistad.io.fri.client import CartesianCommand

    from .test_fri_defects import GOOD_POSE, _App, _cart_client, _mon, _poses

    app = _App()
    c, tr, faults = _cart_client(app)
    moved = (560.0, 10.0, 300.0, 0.0, 1.0, 0.0, 0.0)
    c.datagram_received(_mon(1, S.COMMANDING_WAIT), (LOCAL, 1))
    app.next = CartesianCommand(moved, 0.2)
    c.datagram_received(_mon(2, S.COMMANDING_ACTIVE), (LOCAL, 1))
    c.datagram_received(_mon(3, S.COMMANDING_WAIT), (LOCAL, 1))      # the IPO (GOOD_POSE) mirrored
    app.next = None
    c.datagram_received(_mon(4, S.COMMANDING_ACTIVE), (LOCAL, 1))
    p = _poses(tr)
    assert p[1][0] == moved and p[2][0] == GOOD_POSE
    assert p[3][0] == GOOD_POSE          # not a 60 mm jump back to the previous spell's pose
