"""A resume that must image first: after the C-arm was off (PAUSED, or a HOLD that waits for
the operator), or when the newest navigation state may not drive (a prediction, uncertain).

The navigation state is then older than ``navigation.max_stale_s`` or not a measurement:
driving from it would be driving blind. So the daemon does not resume at once: it publishes
``RESUMING`` (the imaging policy fires at the next pulse opportunity), and the first fresh state
after the request that may drive (``drivable()``: measured, certain, on the route) completes
the resume through the daemon's own ``request("resume")`` (which checks everything again).
None within ``max_stale_s`` of the request and the wait is given up with a warning; the
supervisor stays where it was. Times are the daemon's clock (s).
"""

from __future__ import annotations

from typing import Any, Callable

import structlog

from vistad import bus as topics
from vistad.bus import Bus
from vistad.errors import TransitionError

log = structlog.get_logger("vistad.daemon")


class ResumeWait:
    def __init__(self, bus: Bus, request: Callable[[str], Any], drivable: Callable[[], bool] = lambda: True) -> None:
        self.since: float | None = None   # clock time of the pending resume, or None
        self._bus, self._request, self._drivable = bus, request, drivable
        bus.subscribe(topics.STATE, self._on_state)

    def begin(self, now: float, why: str = "the beam was off") -> None:
        if self.since is None:
            self.since = now
            log.info("resume_pending", reason=f"{why}: imaging for a fresh state first")
            self._bus.publish(topics.RESUMING, now)

    def end(self, failed: str | None = None) -> None:
        if self.since is None:
            return
        self.since = None
        self._bus.publish(topics.RESUMING, None)
        if failed:
            log.warning("resume_failed", reason=failed)

    def tick(self, now: float, max_stale_s: float) -> None:
        if self.since is not None and now - self.since > max_stale_s:
            self.end(f"no fresh navigation state within navigation.max_stale_s = {max_stale_s} s of the beam coming on")

    def _on_state(self, st: Any) -> None:
        since = self.since
        if since is None or st.detection is None or not st.initialized or not st.t >= since or not self._drivable():
            return
        self.end()
        try:
            self._request("resume")
        except TransitionError as e:
            log.warning("resume_failed", reason=str(e))
