"""What the loop does when the robot took a wrong turn at a junction (route twins, #17).

A localizer with a route twin flags ``NavState.off_route`` when a detection lies in a branch the
route does not take (docs/trees.md). ``[navigation] off_route`` says what follows:

* ``"hold"`` (default): HOLD with "off route after junction k (entered edge j)"; no command from
  an off-route state; the operator decides.
* ``"reverse"``: the **deliberate reverse manoeuvre**. On the first measured off-route state the
  policy issues ONE command of its own (reason ``off_route_reverse``): the magnet over the
  junction at the route's standoff, the field at the junction rotating about the WRONG branch's
  direction (the chord of its first few mm, away from the junction) with the travel sense
  reversed, so the robot backs out of the branch along its own axis. Nothing else is commanded
  until the robot is back on the route at least ``BACK_MM`` before the junction (the
  localizer's s, no longer held at the junction); then the actuation re-aims from that milestone
  (its ``resume`` request: the pose just before the junction aims the field along the taken
  branch, twin/route.py) and the robot tries again (reason ``off_route_retry``). After
  ``off_route_retries`` recovered wrong turns another one is a SAFE_STOP, as is a reverse that
  has not brought the robot back within ``REVERSE_TIMEOUT_S``.

No command is ever derived from an off-route state except that one reverse command: while the
robot is off the route (and until the retry) the actuation is not called, and a ``resume``
meanwhile (after a HOLD held the outputs) re-issues the reverse (:meth:`OffRoutePolicy.request`).

Sequence numbers: the policy's own command takes the next number after the last command it
saw, and every later actuation command is shifted past it (:meth:`OffRoutePolicy.numbered`), so
the commands the outputs and the recording see stay strictly increasing. Before the first
reverse nothing is shifted (runs without a wrong turn are unchanged).

Frames: twin frame, mm.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Awaitable, Callable

import numpy as np
import structlog

from vistad.twin.magnet import spin_axis_for
from vistad.twin.route import off_route_reason
from vistad.types import Fault, FaultLevel, MagnetCommand, NavState, Sense, as_vec3

log = structlog.get_logger("vistad.offroute")

BACK_MM = 3.0             # the retry starts once the robot is this far before the junction, on the route
REVERSE_TIMEOUT_S = 30.0  # a reverse that has not brought the robot back by then: SAFE_STOP
DEFAULT_FREQUENCY_HZ = 5.0     # the reverse spin when the last command was not spinning (PHYSICS 1.6)
BRANCH_CHORD_MM = (0.5, 4.0)   # the wrong branch's direction: its chord over this stretch from the junction


class OffRoutePolicy:
    """The off-route reaction of one daemon run (see the module doc). ``mode``: "hold" or
    "reverse"; ``retries``: wrong turns recovered at most; ``twin``: the route twin (None or a
    twin without a route: nothing can be off route)."""

    def __init__(self, mode: str, retries: int, twin: Any) -> None:
        if mode not in ("hold", "reverse"):
            raise ValueError(f"off_route = {mode!r}: expected 'hold' or 'reverse'")
        self.mode = mode
        self.retries = int(retries)
        self.twin = twin
        self.wrong_turns = 0         # off-route episodes seen while navigating
        self.reverses = 0            # reverse commands issued
        self.recovered = 0           # retries after a reverse
        self.arm_moves = 0           # arm movements the policy itself caused (reverses, forced retries): the run's count adds them
        self.events: list[dict[str, Any]] = []
        self._reversing: dict[str, Any] | None = None   # the episode under way
        self._offset = 0             # actuation seq shift (one per policy command)
        self._last_seq = 0
        self._spent = False
        self._pending: Fault | None = None   # a HOLD the next state reports (no reverse possible, a failed retry)
        self._no_reverse: tuple[Any, Any] | None = None  # (junction, edge) of a wrong turn no reverse can be built for

    def abort(self, why: str) -> None:
        """End an episode without a retry (the operator stopped, or the run was re-armed): the
        next start is judged like any other, from an on-route state only."""
        if self._reversing is not None:
            log.info("off_route_episode_aborted", junction=self._reversing["junction"], edge=self._reversing["edge"], why=why)
        self._reversing = None
        self._no_reverse = None
        self._pending = None

    def refusal(self, what: str) -> str | None:
        """Why an operator request may not be carried out now, or None: while the robot backs
        out of a wrong turn only pause, stop and resume (which re-issues the reverse) apply."""
        rev = self._reversing
        if rev is None or what in ("pause", "stop", "resume", "acknowledge"):
            return None
        return f"the robot is backing out of a wrong turn (junction {rev['junction']}, edge {rev['edge']}); wait for the retry, pause or stop"

    @property
    def active(self) -> bool:
        """True from the reverse command until the retry: the actuation must not be called."""
        return self._reversing is not None

    def stats(self) -> dict[str, Any]:
        return {"mode": self.mode, "wrong_turns": self.wrong_turns, "reverses": self.reverses,
                "recovered": self.recovered, "arm_moves": self.arm_moves, "events": list(self.events)}

    # -- faults ------------------------------------------------------------------------------
    def fault(self, state: NavState, now: float) -> Fault | None:
        """The fault an (off-route) state raises while navigating: HOLD under "hold"; under
        "reverse" a SAFE_STOP once the retries are spent or a reverse timed out; else None."""
        reason = off_route_reason(state)
        rev = self._reversing
        if self._pending is not None:
            pending, self._pending = self._pending, None
            return pending
        if self.mode == "reverse" and rev is not None and now - rev["t"] > REVERSE_TIMEOUT_S:
            return Fault("route", f"off route after junction {rev['junction']} (entered edge {rev['edge']}): the reverse did not "
                         f"bring the robot back within {REVERSE_TIMEOUT_S:g} s", FaultLevel.SAFE_STOP, now, {"auto_clear": False})
        if reason is None:
            return None
        if self.mode == "hold":
            return Fault("route", reason, FaultLevel.HOLD, now, {"auto_clear": False})
        if rev is None and self._no_reverse is not None:
            k, edge = self._no_reverse
            return Fault("route", f"{reason}: no reverse possible (junction {k} / edge {edge} not in the route twin)", FaultLevel.HOLD, now, {"auto_clear": False})
        if rev is None and self.recovered >= self.retries:
            if not self._spent:   # this wrong turn is flagged too (it ends the run)
                self.wrong_turns += 1
                self.events.append({"event": "spent", "t": round(now, 4), "junction": state.off_route_junction,
                                    "edge": state.off_route_edge, "frame": state.seq})
            self._spent = True
            return Fault("route", f"{reason}: {self.retries} reverse attempts spent", FaultLevel.SAFE_STOP, now, {"auto_clear": False})
        return None

    # -- commands ----------------------------------------------------------------------------
    async def command(self, state: NavState, now: float, actuate: Callable[[NavState, float], Awaitable[MagnetCommand | None]],
                      actuation: Any) -> MagnetCommand | None:
        """The command for a measured state while navigating: the actuation's (``actuate``), or,
        around a wrong turn, the policy's (see the module doc)."""
        if self.mode == "hold" or self._spent:
            return None if state.off_route else self.numbered(await actuate(state, now))
        rev = self._reversing
        if state.off_route:
            if rev is None:
                if self._no_reverse is not None:
                    return None   # the HOLD of fault() stands
                return self._reverse(state, now, actuation)
            return None   # backing out: the reverse command stands
        self._no_reverse = None
        if rev is None:
            return self.numbered(await actuate(state, now))
        s_j = rev["s_j_mm"]
        if state.s_mm > s_j - BACK_MM:
            return None   # on the route again but not yet behind the junction: keep backing
        # re-aim from this milestone, forward again; the episode ends only when that command exists
        # (else the reverse would stay on the outputs with no owner)
        try:
            cmd = actuation.request("resume", state, now)
        except Exception as e:
            cmd, why = None, f"raised {type(e).__name__}: {e}"
        else:
            why = "returned no command"
        if cmd is None:
            self._pending = Fault("route", f"off route after junction {rev['junction']}: the retry's resume {why}", FaultLevel.HOLD, now, {"auto_clear": False})
            log.error("off_route_retry_failed", junction=rev["junction"], edge=rev["edge"], why=why)
            return None
        self._reversing = None
        self.recovered += 1
        self.events.append({"event": "retry", "t": round(now, 4), "junction": rev["junction"], "edge": rev["edge"],
                            "frame": state.seq, "s_mm": round(state.s_mm, 3)})
        log.info("off_route_retry", junction=rev["junction"], edge=rev["edge"], s_mm=round(state.s_mm, 3), frame_seq=state.seq,
                 attempt=self.recovered, of=self.retries)
        # arm_move True whatever the actuation says: it compares with ITS last command (often the
        # same aimed pose as before the reverse, so "no move"), but the arm is at the REVERSE's
        # pose, and the FRI output keeps its target for a non-move: the retry then drove forward
        # with the field still about the wrong branch (tree_v seeds 204-206: P(wrong) 0.96)
        if not cmd.arm_move:
            self.arm_moves += 1   # the actuation did not count this move (rev17e item 9)
        return self.numbered(dataclasses.replace(cmd, reason="off_route_retry", arm_move=True))

    def request(self, actuation: Any, what: str, state: NavState | None, now: float, goal: int | None = None) -> MagnetCommand | None:
        """An operator or supervisor request through the actuation, numbered. While a reverse
        is under way a ``resume`` (the daemon's after a HOLD that held the outputs) re-issues the
        REVERSE, not the actuation's forward drive: the robot is still in the wrong branch, and
        driving it forward from there is exactly the command an off-route state must not give.
        The actuation still sees the request (its phase follows)."""
        rev = self._reversing
        if what == "stop":
            self.abort("stop requested")
            return self.numbered(actuation.request(what, state, now, goal=goal))
        if rev is not None and what not in ("pause", "resume"):
            log.warning("request_refused_mid_reverse", request=what, junction=rev["junction"], edge=rev["edge"])
            return None   # the operator's request path refuses these first (refusal); never a forward drive from here
        if rev is not None and what == "resume" and now - rev["t"] > REVERSE_TIMEOUT_S:
            # the reverse ran out of time (a long HOLD or pause): no re-issue; the next state SAFE_STOPs
            log.warning("off_route_reverse_expired", junction=rev["junction"], edge=rev["edge"])
            return None
        cmd = actuation.request(what, state, now, goal=goal)
        if rev is not None and what == "resume" and cmd is not None:
            self._offset += 1
            self._last_seq += 1
            again = dataclasses.replace(rev["command"], seq=self._last_seq, t_issued=float(now),
                                        frame_seq=int(state.seq) if state is not None else rev["command"].frame_seq)
            log.info("off_route_reverse_reissued", junction=rev["junction"], edge=rev["edge"], request=what)
            return again
        return self.numbered(cmd)

    def numbered(self, cmd: MagnetCommand | None) -> MagnetCommand | None:
        """An actuation command with its seq shifted past the policy's own commands."""
        if cmd is None:
            return None
        if self._offset:
            cmd = dataclasses.replace(cmd, seq=cmd.seq + self._offset)
        self._last_seq = max(self._last_seq, cmd.seq)
        return cmd

    def _reverse(self, state: NavState, now: float, actuation: Any) -> MagnetCommand | None:
        self.wrong_turns += 1
        k, edge = state.off_route_junction, state.off_route_edge
        junctions = (self.twin.route or {}).get("junctions", []) if self.twin is not None else []
        if k is None or not 0 <= k < len(junctions):
            self._no_reverse = (k, edge)
            return None
        j = junctions[k]
        branch = next((o for o in j["other_edges"] if o["edge"] == edge), None)
        if branch is None:
            self._no_reverse = (k, edge)
            return None
        p_j = np.asarray(j["position_mm"], dtype=float)
        d = _branch_direction(np.asarray(branch["centerline_mm"], dtype=float))
        # the route's standoff over the junction: the actuator milestone nearest to it, moved there
        i = int(np.argmin(np.linalg.norm(self.twin.milestones_mm - p_j, axis=1)))
        am = self.twin.actuator_milestones[i] if self.twin.actuator_milestones else None
        offset = (np.asarray(am.position_mm) - self.twin.milestones_mm[i]) if am is not None else np.array([0.0, 0.0, 90.0])
        magnet = p_j + offset
        spin = spin_axis_for(p_j - magnet, d)
        sign = 1
        last = actuation.last_command if actuation is not None else None
        if last is not None and float(np.dot(spin, last.spin_axis)) < 0.0:
            spin, sign = -spin, -1   # the same axis line, no half turn of the arm
        freq = float(last.frequency_hz) if last is not None and last.frequency_hz > 0 else DEFAULT_FREQUENCY_HZ
        self._offset += 1
        self._last_seq += 1
        cmd = MagnetCommand(seq=self._last_seq, t_issued=float(now), frame_seq=int(state.seq), milestone=int(state.milestone or 0),
                            position_mm=as_vec3(magnet), spin_axis=as_vec3(spin), field_axis=as_vec3(d), sense=Sense.BACKWARD,
                            frequency_hz=freq, rotating=True, motor_sign=sign, margin_mm=0.0, arm_move=True,
                            reason="off_route_reverse")
        self._reversing = {"t": float(now), "junction": int(k), "edge": int(edge), "s_j_mm": float(j["s_mm"]), "command": cmd}
        self.reverses += 1
        self.arm_moves += 1   # the arm goes over the junction: a movement the actuation never sees
        self.events.append({"event": "reverse", "t": round(now, 4), "junction": int(k), "edge": int(edge), "frame": state.seq,
                            "into_mm": None if state.off_route_mm is None else round(float(state.off_route_mm), 3)})
        log.warning("off_route_reverse", junction=k, edge=edge, into_mm=state.off_route_mm, frame_seq=state.seq,
                    wrong_turns=self.wrong_turns, retries_left=self.retries - self.recovered)
        return cmd


def _branch_direction(c: np.ndarray) -> np.ndarray:
    """Unit direction of a branch polyline (from the junction outward) over BRANCH_CHORD_MM."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    a = np.array([np.interp(min(BRANCH_CHORD_MM[0], s[-1]), s, c[:, q]) for q in range(3)])
    b = np.array([np.interp(min(BRANCH_CHORD_MM[1], s[-1]), s, c[:, q]) for q in range(3)])
    d = b - a
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else (c[-1] - c[0]) / max(1e-9, float(np.linalg.norm(c[-1] - c[0])))
