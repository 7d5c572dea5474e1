"""The systemd notify protocol, driven through a unix datagram socket the test creates and names
in NOTIFY_SOCKET: message contents and order over a whole daemon run in virtual time."""

from __future__ import annotations

import asyncio
import os
import time

import pytest

from tests.service.helpers import NotifySocket, make_daemon, wait_for
from vistad.io.sd_notify import Notifier, socket_address, watchdog_interval_s
from vistad.service import SdNotifyService, status_line


def test_no_socket_is_a_noop(monkeypatch):
    monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
    n = Notifier()
    assert not n.enabled
    assert n.ready("x") is False and n.watchdog() is False and n.stopping() is False
    assert n.sent == 0 and n.dropped == 0
    n.close()


def test_path_socket_fields_in_order_and_status_on_one_line(tmp_path):
    rx = NotifySocket(str(tmp_path / "n.sock"))
    n = Notifier(str(tmp_path / "n.sock"))
    assert n.ready("IDLE, misses 0")
    assert n.status("two\nlines  here")
    assert n.reloading()
    rx.drain()
    raw = [m for _, m in rx.messages]
    assert raw[0] == {"READY": "1", "STATUS": "IDLE, misses 0"}
    assert raw[1] == {"STATUS": "two lines here"}  # a newline would have started a new assignment
    assert list(raw[2]) == ["RELOADING", "MONOTONIC_USEC"]
    now_us = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert 0 <= now_us - int(raw[2]["MONOTONIC_USEC"]) < 5_000_000
    assert n.sent == 3
    n.close()
    rx.close()


def test_abstract_namespace_socket():
    name = f"@vistad-test-{os.getpid()}-{time.monotonic_ns()}"
    assert socket_address(name) == b"\0" + name[1:].encode()
    rx = NotifySocket(b"\0" + name[1:].encode())
    n = Notifier(name)
    assert n.enabled and n.watchdog()
    rx.drain()
    assert [m for _, m in rx.messages] == [{"WATCHDOG": "1"}]
    n.close()
    rx.close()


def test_manager_gone_counts_drops_without_raising(tmp_path):
    n = Notifier(str(tmp_path / "nobody-listens.sock"))
    assert n.enabled
    assert n.ready() is False and n.status("x") is False
    assert n.dropped == 2 and n.sent == 0


def test_unsupported_socket_kind_is_disabled():
    assert Notifier("vsock:2:1234").enabled is False
    assert socket_address("relative/path") is None


def test_watchdog_interval_from_environment():
    pid = str(os.getpid())
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000"}) == 4.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": pid}) == 4.0
    assert watchdog_interval_s({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid() + 1)}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "0"}) is None
    assert watchdog_interval_s({"WATCHDOG_USEC": "soon"}) is None
    assert watchdog_interval_s({}) is None


def test_status_line_names_state_milestone_and_counts():
    line = status_line({"state": "HOLD", "reason": "stale: no frame for 1.2 s", "navigation": {"milestone": 7, "s_mm": 35.25},
                        "latency_ms": {"n": 10, "p99": 3.14}, "deadline_misses": 2, "arm_movements": 8}, fps=14.96)
    assert line == "HOLD, milestone 7, s 35.2 mm, 15.0 fps, e2e p99 3.1 ms, misses 2, arm moves 8, (stale: no frame for 1.2 s)"
    assert "\n" not in line


@pytest.mark.looptime
async def test_notify_sequence_over_a_run(tmp_path, monkeypatch):
    """READY (with STATUS) first; STATUS on state changes; WATCHDOG every half interval while
    healthy and none while not; RELOADING + MONOTONIC_USEC then READY on reload; STOPPING last."""
    sock = str(tmp_path / "notify.sock")
    rx = NotifySocket(sock)
    rx.attach()
    monkeypatch.setenv("NOTIFY_SOCKET", sock)
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    svc = SdNotifyService()
    assert svc.watchdog_s == 2.0
    d = make_daemon(tmp_path, services=[svc], navigation={"start": "on-request"})
    loop = asyncio.get_running_loop()
    marks: dict[str, float | str] = {}
    mono0 = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000

    async def operator():
        await wait_for(lambda: d.state is not None)
        d.request("arm")
        await asyncio.sleep(5.0)
        marks["result"] = await svc.request_reload()
        await asyncio.sleep(2.0)
        marks["sick"] = loop.time()
        d.healthy = lambda: False  # as if a task had died or the loop had stalled
        await asyncio.sleep(4.0)
        marks["well"] = loop.time()
        del d.healthy
        await asyncio.sleep(2.2)
        d.stop("test done")

    task = asyncio.ensure_future(operator())
    await d.serve()
    await task
    await asyncio.sleep(0)
    rx.drain()
    rx.close()
    mono1 = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    kinds = rx.kinds()
    msgs = [m for _, m in rx.messages]

    assert kinds[0] == "READY" and msgs[0]["STATUS"].startswith("IDLE")
    assert kinds[-1] == "STOPPING" and kinds.count("STOPPING") == 1
    assert kinds.count("READY") == 2 and kinds.count("RELOADING") == 1
    # the arm request shows in the status line at once
    assert any(m.get("STATUS", "").startswith("ARMED") for m in msgs[1:kinds.index("RELOADING")])
    # reload: RELOADING with the kernel's monotonic time, then READY saying what happened
    i = kinds.index("RELOADING")
    assert mono0 <= int(msgs[i]["MONOTONIC_USEC"]) <= mono1
    j = next(k for k in range(i + 1, len(kinds)) if kinds[k] in ("READY", "RELOADING", "STOPPING"))
    assert kinds[j] == "READY" and msgs[j]["STATUS"].startswith("reloaded; ARMED")
    assert marks["result"] == "reloaded"
    # watchdog: every 1.0 s (half of WATCHDOG_USEC) while healthy, none while unhealthy
    pings = [t for (t, m) in rx.messages if m.get("WATCHDOG") == "1"]
    healthy_before = [t for t in pings if t <= marks["sick"]]
    assert len(healthy_before) >= 7
    gaps = [b - a for a, b in zip(healthy_before, healthy_before[1:])]
    assert all(abs(g - 1.0) < 0.05 for g in gaps), gaps
    assert not [t for t in pings if marks["sick"] + 0.01 < t < marks["well"]]
    assert len([t for t in pings if t > marks["well"]]) >= 2  # and back once healthy again
    assert 3 <= svc.watchdog_skipped <= 4
    assert svc.watchdog_pings == len(pings)
