"""The measured-rate cross-check at the start of a window: a backlog that a stall leaves in the
socket queue is not a fast sender (it was a false fri_period_mismatch), while a fast sender, a
spoofer interleaving its datagrams and a burst-only flood are still refused, and a pause (IDLE)
does not hide a fast sender in one long first window."""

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
VERSIONS = ["1.15", "2.7"]


class _Clock:
    t = 0.0

    def now(self) -> float:
        return self.t


class _Transport:
    def sendto(self, data, addr) -> None:
        pass


class _Link:
    def __init__(self, version: str, period_ms: int = 10, **cfg) -> None:
        self.version = version
        self.period_ms = period_ms
        self.clock = _Clock()
        self.faults: list = []
        cfg = {"timeout_s": 0.1, **cfg}
        self.c = FRIClient(ClientConfig(version=version, controller_host=LOCAL, controller_port=None,
                                        send_period_ms=period_ms, **cfg),
                           self.clock, FRIApplication(), on_fault=lambda r, d: self.faults.append((r, d)))
        self.c._controller_ip = LOCAL
        self.c._transport = _Transport()
        self.seq = 0

    def send(self, n: int, dt_s: float, st: SessionState = S.MONITORING_READY) -> None:
        for _ in range(n):
            self.seq += 1
            self.clock.t += dt_s
            msg = MonitoringMessage(Header(MONITOR_MESSAGE_ID, self.seq, 0),
                                    monitor_data=MonitorData(measured_joint_position=(0.0,) * 7),
                                    connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, self.period_ms, 1),
                                    ipo_data=IpoData(joint_position=(0.0,) * 7))
            self.c.datagram_received(codec.encode_monitoring(msg, self.version), (LOCAL, 1))

    def backlog(self, stall_s: float, st: SessionState = S.MONITORING_READY) -> None:
        """The loop stalled ``stall_s`` while the robot kept sending: the queued datagrams are
        read back to back (30 us apart) when it resumes."""
        n = round(stall_s / (self.period_ms * 1e-3))
        self.clock.t += stall_s - n * 30e-6
        self.send(n, 30e-6, st)

    def reasons(self) -> list[str]:
        return [r for r, _ in self.faults]


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("period_ms", [1, 10])
def test_a_start_up_backlog_is_not_a_fast_sender(version, period_ms):
    link = _Link(version, period_ms)
    link.backlog(0.45)                                  # the daemon was still starting
    link.send(round(3.0 / (period_ms * 1e-3)), period_ms * 1e-3)
    assert not link.c.refused and link.faults == []


@pytest.mark.parametrize("version", VERSIONS)
def test_a_stall_past_the_timeout_is_a_timeout_not_a_period_mismatch(version):
    """After a 0.4 s loop stall the watchdog reports fri_timeout and the rate window restarts at
    the backlog: the only fault is the timeout, and commanding is not refused."""
    link = _Link(version, 10)
    link.send(150, 0.010, S.COMMANDING_ACTIVE)
    link.clock.t += 0.4
    link.c._timed_out = True                            # what the watchdog does when it runs after the stall
    link.backlog(0.0)
    link.send(40, 30e-6, S.COMMANDING_ACTIVE)           # the 0.4 s backlog
    link.send(300, 0.010, S.COMMANDING_ACTIVE)
    assert not link.c.refused
    assert "fri_period_mismatch" not in link.reasons()


@pytest.mark.parametrize("version", VERSIONS)
def test_a_backlog_at_a_window_boundary_is_skipped_too(version):
    link = _Link(version, 10, timeout_s=1.0)
    link.send(100, 0.010)                               # exactly one window
    link.clock.t += 0.35                                # a stall right after the window closed
    link.send(35, 30e-6)
    link.send(300, 0.010)
    assert not link.c.refused and link.faults == []


@pytest.mark.parametrize("version", VERSIONS)
def test_twice_the_configured_rate_is_still_refused_after_a_backlog(version):
    link = _Link(version, 10)
    link.backlog(0.3)
    link.send(300, 0.005)
    assert link.c.refused and link.reasons() == ["fri_period_mismatch"]


@pytest.mark.parametrize("version", VERSIONS)
def test_a_burst_only_flood_is_refused_within_two_windows(version):
    link = _Link(version, 10)
    link.send(250, 50e-6)                               # 250 datagrams in 12.5 ms, nothing live-spaced
    assert link.c.refused and link.reasons() == ["fri_period_mismatch"]


@pytest.mark.parametrize("version", VERSIONS)
def test_a_spoofer_right_behind_each_real_datagram_is_refused(version):
    """Each spoofed datagram arrives 0.1 ms after a real one (it looks like a backlog of one):
    one skip per window at most, so the window still counts two datagrams per 10 ms."""
    link = _Link(version, 10)
    for _ in range(300):
        link.send(1, 0.0099)
        link.send(1, 0.0001)
    assert link.c.refused and link.reasons() == ["fri_period_mismatch"]


@pytest.mark.parametrize("version", VERSIONS)
def test_a_pause_in_idle_does_not_hide_a_fast_sender(version):
    """A window that began before a long IDLE pause used to span it (one long interval): a
    sender at twice the rate right after the pause passed its first window."""
    link = _Link(version, 10)
    link.send(50, 0.010)
    link.send(1, 0.010, S.IDLE)
    link.clock.t += 5.0
    link.send(110, 0.005)                               # just over one window's count, at 2x
    assert link.c.refused and link.reasons() == ["fri_period_mismatch"]
