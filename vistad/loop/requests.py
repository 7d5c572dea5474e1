"""Operator requests (arm, start, pause, resume, reverse, stop, acknowledge, goal): what each one
checks before the supervisor moves, and what reaches the pipeline after.

Start and resume need the arm checks (the cell check), ready outputs, no stage still stuck and
a state that may drive (:meth:`~vistad.loop.pipeline.Pipeline.drive_problem`); a resume whose
newest state may not drive yet (the beam was off, a prediction, uncertain) images first
(:mod:`vistad.loop.resume`). Reverse and goal while navigating command at once, so they need a
drivable state too (a reverse is allowed off the route: it is the way back). Only a transition
INTO navigating commands: a resume from a HOLD that came while PAUSED goes back to PAUSED and
sends nothing.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING

from vistad.errors import TransitionError
from vistad.loop.pipeline import state_age_s
from vistad.loop.supervisor import State
from vistad.protocols import capability

if TYPE_CHECKING:
    from vistad.loop.daemon import Daemon


def handle(d: "Daemon", what: str, goal: int | None = None) -> str:
    """Carry out ``what`` on ``d``; the resulting supervisor state, or TransitionError."""
    now = d.clock.now()
    p = d.pipeline
    if p is None:
        raise TransitionError(f"cannot {what}: the daemon is not running")
    sup = d.supervisor
    if what in ("reverse", "goal"):
        if sup.state not in (State.NAVIGATING, State.PAUSED, State.ARMED):
            raise TransitionError(f"cannot {what} while {sup.state.value}")
        if sup.state is State.NAVIGATING:  # it commands at once: from a drivable state only
            why = p.off_route.refusal(what) or p.drive_problem(now, what)  # reversing is the way back
            if why:
                raise TransitionError(f"cannot {what}: {why}")
        p.on_request(what, now, goal=goal)
        return sup.state.value
    if what in ("arm", "acknowledge"):
        p.off_route.abort(what)  # a new start is judged from an on-route state only
    if what == "start":
        why = p.off_route.refusal(what)
        if why:
            raise TransitionError(f"cannot {what}: {why}")
    if what in ("arm", "start", "resume"):
        for check in d.arm_checks:
            why = check(d, what)
            if why:
                raise TransitionError(f"cannot {what}: {why}")
    if what == "resume" and sup.can("resume") and d.resume_wait.since is None:
        why = p.drive_refusal(now, fresh=False)
        if why:
            raise TransitionError(f"cannot {what}: {why}")
        stale = not state_age_s(p.state, now) <= d.config.navigation.max_stale_s
        problem = p.drive_problem(now)
        if problem is not None and (not stale or capability(p.source, "source", "accepts_pulse_requests")):
            # the beam was off (the state is old), or the newest state is a prediction or
            # uncertain: image first and drive from the first state that may drive
            d.resume_wait.begin(now, problem)
            return sup.state.value
    if what in ("start", "resume"):
        why = p.drive_refusal(now)
        if why:
            raise TransitionError(f"cannot {what}: {why}")
    if what == "acknowledge":
        # devices that latch their own faults (a CiA 402 drive) reset them only on this request;
        # from HOLD that is all it does (a resume then continues); with no such device an
        # acknowledge outside SAFE_STOP is refused as before
        resettable = p.resettable_outputs()
        if sup.state is State.SAFE_STOP or (sup.state is State.HOLD and resettable):
            for out in resettable:
                asyncio.get_running_loop().create_task(out.acknowledge(), name=f"acknowledge-{out.name}")
        if sup.state is State.HOLD and resettable:
            return sup.state.value
    sup.request(what)
    if what == "acknowledge":
        d.deadline.acknowledge()
    navigating = sup.state is State.NAVIGATING
    if what in ("start", "resume") and d.t_nav_start is None and navigating:
        d.t_nav_start = now
        if d.faults is not None:
            d.faults.navigation_started(now)
    # a resume from a HOLD that came while PAUSED goes back to PAUSED: nothing is commanded
    if what in ("pause", "stop") or (what in ("start", "resume") and navigating):
        p.on_request(what, now)
    return sup.state.value
