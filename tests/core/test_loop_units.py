"""Mailbox, supervisor and deadline monitor as units."""

from __future__ import annotations

import asyncio

import pytest

from vistad.loop.deadline import DeadlineMonitor, DeadlinePolicy, LatencyStats
from vistad.loop.mailbox import LatestMailbox
from vistad.loop.supervisor import State, Supervisor, TransitionError
from vistad.types import FaultLevel


async def test_mailbox_keeps_latest_and_counts_drops():
    mb: LatestMailbox[int] = LatestMailbox()
    for i in range(5):
        mb.put(i)
    assert mb.dropped == 4
    assert await mb.get() == 4
    getter = asyncio.ensure_future(mb.get())
    await asyncio.sleep(0)
    assert not getter.done()
    mb.put(7)
    assert await getter == 7
    mb.close()
    assert await mb.get() is None


async def test_mailbox_wait_empty_for_lossless_sources():
    mb: LatestMailbox[int] = LatestMailbox()
    mb.put(1)
    waiter = asyncio.ensure_future(mb.wait_empty())
    await asyncio.sleep(0)
    assert not waiter.done()
    assert await mb.get() == 1
    await asyncio.wait_for(waiter, 1)
    assert mb.dropped == 0


def test_supervisor_transitions_and_latch():
    t = [0.0]
    s = Supervisor(lambda: t[0])
    with pytest.raises(TransitionError):
        s.request("start")  # not armed
    s.request("arm")
    s.request("start")
    s.request("pause")
    assert s.state is State.PAUSED
    s.request("resume")
    assert s.hold("deadline", "misses").new is State.HOLD
    assert s.hold("stale", "no detection") is None  # already holding: a second cause
    assert s.clear("deadline") is None  # one cause left
    assert s.clear("stale").new is State.NAVIGATING
    s.safe_stop("fri", "link lost")
    assert s.state is State.SAFE_STOP
    for req in ("resume", "start", "arm", "stop"):
        with pytest.raises(TransitionError):
            s.request(req)
    assert s.hold("x", "y") is None and s.state is State.SAFE_STOP  # latched
    s.request("acknowledge")
    assert s.state is State.IDLE
    assert [tr.new for tr in s.history] == [State.ARMED, State.NAVIGATING, State.PAUSED, State.NAVIGATING, State.HOLD, State.NAVIGATING, State.SAFE_STOP, State.IDLE]


def test_deadline_policy_hold_then_safe_stop():
    faults = []
    m = DeadlineMonitor(DeadlinePolicy(budget_ms=33, hold_after_misses=3, safe_stop_after_misses=5), faults.append)
    for _ in range(2):
        m.record({"end_to_end": 50.0}, 0.0)
    assert faults == []
    m.record({"end_to_end": 50.0}, 0.0)
    assert [f.level for f in faults] == [FaultLevel.HOLD]
    m.record({"end_to_end": 50.0}, 0.0)
    m.record({"end_to_end": 50.0}, 0.0)
    assert [f.level for f in faults] == [FaultLevel.HOLD, FaultLevel.SAFE_STOP]
    m.record({"end_to_end": 50.0}, 0.0)
    assert len(faults) == 2  # no repeats
    assert m.misses == 6


def test_deadline_miss_counter_resets_on_a_good_frame():
    faults = []
    m = DeadlineMonitor(DeadlinePolicy(budget_ms=33, hold_after_misses=3, safe_stop_after_misses=5), faults.append)
    for _ in range(10):
        m.record({"end_to_end": 50.0}, 0.0)
        m.record({"end_to_end": 50.0}, 0.0)
        m.record({"end_to_end": 10.0}, 0.0)
    assert faults == [] and m.misses == 20


def test_stale_enforcement():
    m = DeadlineMonitor(DeadlinePolicy(budget_ms=33, tolerance_ms=5), lambda f: None)
    assert not m.is_stale(1.000, 1.037)
    assert m.is_stale(1.000, 1.039)
    assert m.stale == 1


def test_latency_stats_percentiles():
    st = LatencyStats(window=100)
    for i in range(1, 201):
        st.add(float(i))
    w = st.window_summary()
    assert w["max"] == 200 and 149 < w["p50"] < 152 and w["n"] == 100
    r = st.run_summary()
    assert r["max"] == 200 and 99 < r["p50"] < 102 and r["n"] == 200
