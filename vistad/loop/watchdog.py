"""The daemon's watchdog task (10 Hz): the run limit, scheduled faults, a resume waiting for its
image, a stage that never returns (the processed-frame age while navigating), output readiness,
and the automatic arm and start of ``navigation.start = "auto"``.

It watches what the pipeline cannot see from inside a frame: a detector that never returns
produces no frame to judge, so the age of the last PROCESSED frame is checked here, whatever the
source still delivers (``Pipeline.stall``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import structlog

from vistad.errors import TransitionError
from vistad.loop.supervisor import State
from vistad.types import Fault, FaultLevel

if TYPE_CHECKING:
    from vistad.loop.daemon import Daemon

log = structlog.get_logger("vistad.daemon")

INTERVAL_S = 0.1


async def watchdog(d: "Daemon") -> None:
    """Until ``daemon.max_run_s`` (then the daemon stops with ``time_limit``) or cancelled."""
    nav = d.config.navigation
    limit = d.config.daemon.max_run_s
    p = d.pipeline
    while True:
        # wake at the tick, or exactly when the last processed frame turns max_stale_s old (a
        # stage that never returns then holds within max_stale_s, not up to a tick later)
        delay = INTERVAL_S
        if d.supervisor.state is State.NAVIGATING:
            ref = p.t_last_processed if p.t_last_processed is not None else d.t_nav_start
            if ref is not None:
                due = ref + nav.max_stale_s - d.clock.now()
                if 0.0 < due < delay:
                    delay = due
        await d.clock.sleep(delay)
        now = d.clock.now()
        if limit is not None and now - d.t_started >= limit:
            d.result = "time_limit" if d.result == "running" else d.result
            d.stop(f"daemon.max_run_s = {limit} reached")
            return
        if d.faults is not None:
            d.faults.tick(now, p)
        d.resume_wait.tick(now, nav.max_stale_s)
        if d.supervisor.state is State.NAVIGATING:
            stall = p.stall(now, d.t_nav_start or now)  # a stage that never returns, no frames
            if stall is not None:
                d.report_fault(stall)
            if not p.outputs_ready():
                d.report_fault(Fault("output", f"output not ready ({', '.join(p.not_ready())})", FaultLevel.HOLD, now, {"auto_clear": False}))
        if nav.start == "auto":
            auto_start(d)


def auto_start(d: "Daemon") -> None:
    """Arm once the outputs are ready, then start on the first fresh, initialised state."""
    st = d.supervisor.state
    state = d.state
    ready = d.pipeline is not None and d.pipeline.outputs_ready()
    try:
        if st is State.IDLE and d.t_nav_start is None and ready:
            d.request("arm")
        elif st is State.ARMED and state is not None and state.initialized and state.stale_age_s < 0.5 and ready:
            log.info("auto_start", milestone=state.milestone)
            d.request("start")
    except TransitionError as e:
        log.debug("auto_start_waiting", reason=str(e))
