"""The supervisor's state machine.

::

    IDLE ──arm──► ARMED ──start──► NAVIGATING ⇄ PAUSED ──► DONE
      any ──fault(HOLD)──► HOLD ──(cause cleared | resume)──► NAVIGATING
      any ──fault(SAFE_STOP)──► SAFE_STOP  (latched; only "acknowledge" leaves it, to IDLE)

Pure logic: it validates transitions and records why each happened; the daemon performs the
side effects (holding outputs, asking the actuation for commands). One info log per change.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Callable

import structlog

from vistad.errors import TransitionError  # noqa: F401  (re-exported: its home is vistad.errors)

log = structlog.get_logger("vistad.supervisor")


class State(str, enum.Enum):
    IDLE = "IDLE"
    ARMED = "ARMED"
    NAVIGATING = "NAVIGATING"
    PAUSED = "PAUSED"
    DONE = "DONE"
    HOLD = "HOLD"
    SAFE_STOP = "SAFE_STOP"


# request -> (allowed from, to)
_REQUESTS: dict[str, tuple[frozenset[State], State]] = {
    "arm": (frozenset({State.IDLE, State.DONE}), State.ARMED),
    "start": (frozenset({State.ARMED}), State.NAVIGATING),
    "pause": (frozenset({State.NAVIGATING}), State.PAUSED),
    "resume": (frozenset({State.PAUSED, State.HOLD}), State.NAVIGATING),  # from HOLD: the state before it
    "stop": (frozenset({State.ARMED, State.NAVIGATING, State.PAUSED, State.HOLD}), State.IDLE),
    "acknowledge": (frozenset({State.SAFE_STOP}), State.IDLE),
}


@dataclass(frozen=True)
class Transition:
    old: State
    new: State
    reason: str
    t: float


class Supervisor:
    def __init__(self, now: Callable[[], float], on_change: Callable[[Transition], None] | None = None) -> None:
        self._now = now
        self.state = State.IDLE
        self.reason = "start-up"
        self.hold_causes: dict[str, str] = {}  # source -> reason
        self.history: list[Transition] = []
        self._on_change = on_change
        self.holds = 0
        self.safe_stops = 0
        self._resume_to = State.NAVIGATING  # where leaving HOLD goes: the state the HOLD came from

    # -- requests from the operator / auto-start ---------------------------------------------
    def request(self, what: str, reason: str = "") -> Transition:
        if what not in _REQUESTS:
            raise TransitionError(f"unknown request '{what}'; valid: {', '.join(_REQUESTS)}")
        allowed, target = _REQUESTS[what]
        if self.state not in allowed:
            raise TransitionError(f"cannot {what} while {self.state.value}")
        if what == "resume" and self.state is State.HOLD:
            self.hold_causes.clear()
            target = self._resume_to  # back to where the HOLD came from
        if what in ("acknowledge", "stop", "arm", "start"):
            self.hold_causes.clear()
        return self._go(target, reason or what)

    def can(self, what: str) -> bool:
        allowed, _ = _REQUESTS.get(what, (frozenset(), State.IDLE))
        return self.state in allowed

    # -- faults ----------------------------------------------------------------------------------
    def hold(self, source: str, reason: str) -> Transition | None:
        """Enter (or stay in) HOLD for ``source``. Ignored in IDLE/DONE/SAFE_STOP (nothing moves)."""
        if self.state in (State.SAFE_STOP, State.IDLE, State.DONE):
            return None
        self.hold_causes[source] = reason
        if self.state is State.HOLD:
            return None
        self.holds += 1
        self._resume_to = self.state  # ARMED stays ARMED: a HOLD never starts navigation
        return self._go(State.HOLD, f"{source}: {reason}")

    def clear(self, source: str) -> Transition | None:
        """A HOLD cause went away; leave HOLD when none is left (auto-recovery)."""
        if self.hold_causes.pop(source, None) is None:
            return None
        if self.state is State.HOLD and not self.hold_causes:
            return self._go(self._resume_to, f"{source} recovered")
        return None

    def safe_stop(self, source: str, reason: str) -> Transition | None:
        if self.state is State.SAFE_STOP:
            return None
        self.safe_stops += 1
        return self._go(State.SAFE_STOP, f"{source}: {reason}")

    def done(self, reason: str = "goal reached") -> Transition | None:
        if self.state in (State.NAVIGATING,):
            return self._go(State.DONE, reason)
        return None

    # -- queries (also the pipeline's gate: what it may do now) --------------------------------
    @property
    def navigating(self) -> bool:
        """True when fresh states make commands."""
        return self.state is State.NAVIGATING

    @property
    def state_name(self) -> str:
        return self.state.value

    def _go(self, new: State, reason: str) -> Transition:
        tr = Transition(self.state, new, reason, self._now())
        self.state = new
        self.reason = reason
        self.history.append(tr)
        log.info("supervisor_state", old=tr.old.value, new=new.value, reason=reason)
        if self._on_change:
            self._on_change(tr)
        return tr
