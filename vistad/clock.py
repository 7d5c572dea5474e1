"""The injected clock. Nothing in vistad reads ``time.*`` directly; it asks a :class:`Clock`.

In production the clock is the running event loop's monotonic time (``loop.time()``), so the
loop's timers, ``asyncio.sleep`` and every timestamp agree. Tests run the same code on a
virtual-time loop (``looptime``) or on :class:`ManualClock` and get deterministic results.
"""

from __future__ import annotations

import asyncio
import heapq
import itertools
import time
from typing import Protocol, runtime_checkable


@runtime_checkable
class Clock(Protocol):
    """Monotonic seconds plus the two ways to wait on them."""

    def now(self) -> float: ...

    async def sleep(self, delay_s: float) -> None: ...

    async def sleep_until(self, deadline_s: float) -> None: ...


class LoopClock:
    """The running event loop's clock (monotonic; virtual under looptime)."""

    def now(self) -> float:
        return asyncio.get_running_loop().time()

    async def sleep(self, delay_s: float) -> None:
        await asyncio.sleep(max(0.0, delay_s))

    async def sleep_until(self, deadline_s: float) -> None:
        loop = asyncio.get_running_loop()
        delay = deadline_s - loop.time()
        await asyncio.sleep(max(0.0, delay))


class MonotonicClock:
    """The production clock: ``time.monotonic()`` at full resolution (uvloop's own ``loop.time()``
    is cached per iteration and has 1 ms resolution, too coarse for per-stage latencies).
    Sleeping still goes through the loop's timers, on the same CLOCK_MONOTONIC base."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, delay_s: float) -> None:
        await asyncio.sleep(max(0.0, delay_s))

    async def sleep_until(self, deadline_s: float) -> None:
        delay = deadline_s - time.monotonic()
        await asyncio.sleep(max(0.0, delay))


class ManualClock:
    """A clock that only moves when told to (``advance``): for unit tests of timing logic.

    Sleepers wake in deadline order when the clock passes their deadline.
    """

    def __init__(self, start_s: float = 0.0) -> None:
        self._now = float(start_s)
        self._sleepers: list[tuple[float, int, asyncio.Future[None]]] = []
        self._ids = itertools.count()

    def now(self) -> float:
        return self._now

    async def sleep(self, delay_s: float) -> None:
        await self.sleep_until(self._now + max(0.0, delay_s))

    async def sleep_until(self, deadline_s: float) -> None:
        if deadline_s <= self._now:
            await asyncio.sleep(0)
            return
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
        heapq.heappush(self._sleepers, (deadline_s, next(self._ids), fut))
        await fut

    def advance(self, delta_s: float) -> None:
        """Move time forward and wake everyone whose deadline has passed."""
        self._now += float(delta_s)
        while self._sleepers and self._sleepers[0][0] <= self._now:
            _, _, fut = heapq.heappop(self._sleepers)
            if not fut.done():
                fut.set_result(None)
