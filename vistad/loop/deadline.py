"""Per-frame latency accounting, deadline enforcement and the event-loop lag monitor.

Every frame carries its acquisition time. The pipeline stamps each stage on the injected clock;
this module keeps, per stage and end to end, a sliding window (for p50/p99/max) and totals.
A frame whose end-to-end latency exceeds the budget is a *miss*; consecutive misses trigger the
policy (HOLD after N, SAFE_STOP after M). Enforcement: :meth:`DeadlineMonitor.is_stale` tells
the pipeline that a result is already later than budget + tolerance, so it is not turned into a
command (counted as ``stale``); the next frame is processed fresh.
"""

from __future__ import annotations

import asyncio
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import structlog

from vistad.clock import Clock
from vistad.types import Fault, FaultLevel

log = structlog.get_logger("vistad.deadline")

STAGES = ("queue", "detect", "localize", "actuate", "output", "end_to_end", "wire")


class LatencyStats:
    """Sliding-window percentiles plus all-time totals for one latency series (milliseconds)."""

    def __init__(self, window: int = 1000) -> None:
        self._window: deque[float] = deque(maxlen=window)
        self.count = 0
        self.total_ms = 0.0
        self.max_ms = 0.0
        self._all_max = 0.0
        self._reservoir: list[float] = []  # every sample up to a cap, for run summaries
        self._cap = 200_000

    def add(self, ms: float) -> None:
        self._window.append(ms)
        self.count += 1
        self.total_ms += ms
        if ms > self._all_max:
            self._all_max = ms
        if len(self._reservoir) < self._cap:
            self._reservoir.append(ms)

    def window_summary(self) -> dict[str, float]:
        return _summary(self._window, self._window_max())

    def _window_max(self) -> float:
        return max(self._window) if self._window else 0.0

    def run_summary(self) -> dict[str, float]:
        """p50/p99/max over the whole run (max is exact; percentiles over up to 200k samples)."""
        return _summary(self._reservoir, self._all_max)


def _summary(samples, mx: float) -> dict[str, float]:
    if not samples:
        return {"p50": 0.0, "p99": 0.0, "max": 0.0, "n": 0}
    a = np.fromiter(samples, dtype=float)
    p50, p99 = np.percentile(a, [50, 99])
    return {"p50": round(float(p50), 4), "p99": round(float(p99), 4), "max": round(float(mx), 4), "n": int(a.size)}


@dataclass
class DeadlinePolicy:
    budget_ms: float = 33.0
    tolerance_ms: float = 0.0
    hold_after_misses: int = 3
    safe_stop_after_misses: int = 10


class DeadlineMonitor:
    """Per-stage statistics and the consecutive-miss policy."""

    def __init__(self, policy: DeadlinePolicy, report_fault: Callable[[Fault], None], window: int = 1000) -> None:
        self.policy = policy
        self.report_fault = report_fault
        self.stats: dict[str, LatencyStats] = {s: LatencyStats(window) for s in STAGES}
        self.misses = 0
        self.consecutive_misses = 0
        self.stale = 0
        self._escalated: FaultLevel | None = None

    @classmethod
    def from_config(cls, d: "Any", report_fault: Callable[[Fault], None]) -> "DeadlineMonitor":
        """The monitor of a config's ``[deadline]`` table (``vistad.config.DeadlineOptions``)."""
        return cls(DeadlinePolicy(d.budget_ms, d.tolerance_ms, d.hold_after_misses, d.safe_stop_after_misses), report_fault, window=d.window)

    def is_stale(self, t_acquired: float, now: float) -> bool:
        """True when a result from a frame acquired at ``t_acquired`` is too late to act on."""
        late_ms = (now - t_acquired) * 1000.0
        if late_ms > self.policy.budget_ms + self.policy.tolerance_ms:
            self.stale += 1
            return True
        return False

    def record(self, stages_ms: dict[str, float], now: float) -> bool:
        """Add one frame's stage latencies; returns True if it missed the budget."""
        for k, v in stages_ms.items():
            st = self.stats.get(k)
            if st is not None:
                st.add(v)
        e2e = stages_ms.get("end_to_end", 0.0)
        missed = e2e > self.policy.budget_ms
        if missed:
            self.misses += 1
            self.consecutive_misses += 1
            n = self.consecutive_misses
            if n >= self.policy.safe_stop_after_misses and self._escalated is not FaultLevel.SAFE_STOP:
                self._escalated = FaultLevel.SAFE_STOP
                self.report_fault(Fault("deadline", f"{n} consecutive deadline misses (budget {self.policy.budget_ms} ms)", FaultLevel.SAFE_STOP, now, {"latency_ms": e2e}))
            elif n >= self.policy.hold_after_misses and self._escalated is None:
                self._escalated = FaultLevel.HOLD
                self.report_fault(Fault("deadline", f"{n} consecutive deadline misses (budget {self.policy.budget_ms} ms)", FaultLevel.HOLD, now, {"latency_ms": e2e, "auto_clear": True}))
        else:
            if self.consecutive_misses and self._escalated is FaultLevel.HOLD:
                log.info("deadline_recovered", after_misses=self.consecutive_misses)
            self.consecutive_misses = 0
            self._escalated = None if self._escalated is not FaultLevel.SAFE_STOP else self._escalated
        return missed

    def acknowledge(self) -> None:
        self._escalated = None
        self.consecutive_misses = 0

    def recovered(self) -> bool:
        return self.consecutive_misses == 0

    def add_sample(self, stage: str, ms: float) -> None:
        self.stats[stage].add(ms)

    def window_summary(self) -> dict[str, dict[str, float]]:
        return {k: v.window_summary() for k, v in self.stats.items() if v.count}

    def run_summary(self) -> dict[str, dict[str, float]]:
        return {k: v.run_summary() for k, v in self.stats.items() if v.count}


class LoopLagMonitor:
    """Two views of event-loop responsiveness, sampled every ``interval_s``:

    * ``stats`` (ready lag): how long a callback that is ready *now* waits before the loop runs
      it (``call_soon`` round trip) — what an arriving FRI datagram experiences;
    * ``timer_stats`` (timer lag): how late a periodic timer fires (includes the timer
      granularity of the loop: 1 ms on uvloop).
    """

    def __init__(self, clock: Clock, interval_s: float = 0.005, window: int = 2000) -> None:
        self.clock = clock
        self.interval_s = interval_s
        self.stats = LatencyStats(window)
        self.timer_stats = LatencyStats(window)
        self._task: asyncio.Task | None = None

    @classmethod
    def start_if_real_time(cls, clock: Clock, interval_s: float = 0.005, window: int = 2000) -> "LoopLagMonitor | None":
        """A started monitor on a real-time loop; None on a virtual-time loop (looptime).

        Virtual time does not lag: every sample there would be 0 by construction, so a
        run summary's ``loop_lag_ms`` / ``timer_lag_ms`` would be zeros that look like a
        measurement. The sampling was also not free: at 5 ms it was about a third of a
        virtual-time bench run's event-loop iterations. So on a virtual-time loop nothing is
        sampled and the summary says null (not measured)."""
        if _virtual_time_loop():
            log.debug("loop_lag_not_measured", reason="virtual-time loop")
            return None
        mon = cls(clock, interval_s, window)
        mon.start()
        return mon

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="loop-lag")

    def _ready(self, t_posted: float) -> None:
        self.stats.add(max(0.0, (self.clock.now() - t_posted) * 1000.0))

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        nxt = self.clock.now() + self.interval_s
        while True:
            await self.clock.sleep_until(nxt)
            now = self.clock.now()
            self.timer_stats.add(max(0.0, (now - nxt) * 1000.0))
            loop.call_soon(self._ready, now)
            nxt = max(nxt + self.interval_s, now)

    async def stop(self) -> None:
        if self._task:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass


def _virtual_time_loop() -> bool:
    """True on a looptime loop with time compaction on (its clock is virtual)."""
    return bool(getattr(asyncio.get_running_loop(), "looptime_on", False))
