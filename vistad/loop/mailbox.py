"""A one-slot latest-value mailbox: the source never waits for perception.

Putting into a full slot replaces the old frame, which is counted as dropped (stale). The
consumer always gets the newest frame. Closing wakes the consumer with ``None``.
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

T = TypeVar("T")


class LatestMailbox(Generic[T]):
    def __init__(self) -> None:
        self._item: T | None = None
        self._has = False
        self._closed = False
        self._event = asyncio.Event()
        self._taken = asyncio.Event()
        self.put_count = 0
        self.dropped = 0

    def put(self, item: T) -> None:
        if self._closed:
            raise RuntimeError("mailbox closed")
        if self._has:
            self.dropped += 1
        self._item = item
        self._has = True
        self.put_count += 1
        self._event.set()

    async def get(self) -> T | None:
        """The newest item, waiting if empty; None once closed and drained."""
        while not self._has:
            if self._closed:
                return None
            self._event.clear()
            await self._event.wait()
        item = self._item
        self._item = None
        self._has = False
        self._taken.set()
        return item

    async def wait_empty(self) -> None:
        """Wait until the consumer has taken the current item (for sources that must not drop)."""
        while self._has and not self._closed:
            self._taken.clear()
            await self._taken.wait()

    def close(self) -> None:
        self._closed = True
        self._event.set()
        self._taken.set()

    @property
    def closed(self) -> bool:
        return self._closed
