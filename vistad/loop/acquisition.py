"""Acquisition: the source's frames into the pipeline's latest-frame mailbox, with a deadline.

The source never waits for perception (a paced source's stale frame is replaced in the mailbox,
counted as dropped); an unpaced one (a video read offline) waits until its frame was taken. A
source silent for ``Timeouts.source_s`` while navigating is a HOLD ("source has not delivered a
frame for 1.20 s") that clears when frames come again; a source whose ``frames()`` raises holds
until an explicit resume and is restarted, and after :data:`SOURCE_RESTARTS` failures in a row
the run SAFE_STOPs. The mailbox is closed when the source ends, which ends perception.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, AsyncIterator

import structlog

from vistad import bus as topics
from vistad.types import Fault, FaultLevel, Frame

if TYPE_CHECKING:
    from vistad.loop.pipeline import Pipeline

log = structlog.get_logger("vistad.acquisition")

SOURCE_RESTARTS = 3  # a source that raises this many times in a row: SAFE_STOP


async def acquire(p: "Pipeline", stop: asyncio.Event) -> None:
    """Run ``p.source`` into ``p.mailbox`` until the source ends, ``stop`` is set or the source
    failed :data:`SOURCE_RESTARTS` times in a row; faults go to ``p.policy``."""
    clock = p.ctx.clock
    failures = 0
    try:
        while not stop.is_set():
            try:
                async for frame in _frames_with_deadline(p):
                    failures = 0
                    if not p.paced:
                        await p.mailbox.wait_empty()
                    p.counters.frames += 1
                    p.ctx.bus.publish(topics.FRAME, frame)
                    p.mailbox.put(frame)
                    if stop.is_set():
                        break
                return  # the source ended
            except Exception as e:  # a source bug: hold, restart it, and give up after a few
                failures += 1
                level = FaultLevel.SAFE_STOP if failures >= SOURCE_RESTARTS else FaultLevel.HOLD
                name = f"source.{p.source.name}"
                log.error("plugin_failed", plugin=name, error=repr(e), restarts=failures)
                p.policy.report_fault(Fault(name, f"frames() raised {type(e).__name__}: {e}", level, clock.now(), {"auto_clear": False}))
                if level is FaultLevel.SAFE_STOP:
                    return
                await clock.sleep(0.5)
    finally:
        p.mailbox.close()
        log.info("source_ended", frames=p.counters.frames)


async def _frames_with_deadline(p: "Pipeline") -> AsyncIterator[Frame]:
    """The source's frames; a source silent for its deadline is reported (HOLD) and waited on."""
    limit_s = p.timeouts.source_s
    it = p.source.frames().__aiter__()
    loop = asyncio.get_running_loop()
    silent_since: float | None = None
    while True:
        nxt = loop.create_task(it.__anext__(), name="source-next")
        try:
            while True:
                done, _ = await asyncio.wait({nxt}, timeout=limit_s)
                if done:
                    break
                now = p.ctx.clock.now()
                silent_since = silent_since or (now - limit_s)
                if p.gate.navigating:
                    p.policy.report_fault(Fault("source", f"source has not delivered a frame for {now - silent_since:.2f} s", FaultLevel.HOLD, now, {"auto_clear": True}))
        except BaseException:
            nxt.cancel()
            raise
        try:
            frame = nxt.result()
        except StopAsyncIteration:
            return
        if silent_since is not None:
            silent_since = None
            p.policy.clear("source")
        yield frame
