"""What the pipeline checks before it trusts anything: each frame from the source, the
detector's candidates and the localizer's state. Nothing from a plugin is used unchecked: a
frame of the wrong size, dtype or time, a detection outside the image or with a non-finite
number, a state off the twin; each is rejected with its reason (counted, logged once)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import structlog

from vistad.types import Detection, Frame, NavState, is_finite

log = structlog.get_logger("vistad.pipeline")


class FrameValidator:
    """Checks each frame: a 2-D uint8 image of the registration's size that is not uniform, a
    finite acquisition time near the daemon's clock that never goes back, a sequence number that
    always grows. Times in seconds on the daemon's clock.

    Only an ACCEPTED frame moves the time reference, and a rejected one moves the number
    reference only by a plausible step (:data:`MAX_SEQ_JUMP`), so one bad frame (a future stamp,
    a number of 2**62) cannot make every good frame after it look like it goes back, while a
    repeat of a rejected frame's number is still a repeat. A source that really restarted its numbering or its clock (a reconnect) would then be
    rejected for ever: after :data:`REBASELINE_AFTER` consecutive "goes back" rejections of frames
    that are themselves fresh on the daemon's clock, the references restart from the next such
    frame (a warning says so)."""

    REBASELINE_AFTER = 15  # frames (1 s at 15 fps)
    MAX_SEQ_JUMP = 1000    # a rejected frame's number this far ahead still counts (about a minute)

    def __init__(self, image_size: tuple[int, int] | None) -> None:
        self.image_size = image_size  # (width, height) or None to accept any size
        self.rejected: dict[str, int] = {}
        self._warned: set[str] = set()
        self._last_seq: int | None = None
        self._last_t: float | None = None
        self._backwards_in_a_row = 0
        self._backwards_run: tuple[int, float] | None = None  # (seq, t) of the last frame that went back

    def check(self, frame: Frame, now: float | None = None, max_stale_s: float | None = None) -> str | None:
        """None if the frame is usable, else the reason (counted by kind, logged once per kind).
        With ``now`` and ``max_stale_s``: also a frame stamped more than ``max_stale_s`` before
        ``now`` or more than 0.5 s after it (a source clock that went back, a stalled transport)."""
        img = frame.image
        key = reason = None
        if not isinstance(img, np.ndarray):
            key, reason = "not an image", f"frame is {type(img).__name__}, expected a numpy image"
        elif img.size == 0:
            key, reason = "empty frame", "frame is empty"
        elif img.ndim != 2:
            key, reason = "wrong shape", f"frame has shape {list(img.shape)}, expected a 2-D grayscale image"
        elif img.dtype != np.uint8:
            key, reason = "wrong dtype", f"frame dtype is {img.dtype}, expected uint8"
        elif self.image_size is not None and (img.shape[1], img.shape[0]) != tuple(self.image_size):
            key, reason = "wrong size", f"frame is {img.shape[1]}x{img.shape[0]} px, the registration expects {self.image_size[0]}x{self.image_size[1]}"
        elif img.min() == img.max():
            key, reason = "uniform frame", f"frame is uniform (every pixel {int(img.flat[0])}), no image content"
        elif isinstance(frame.t_acquired, bool) or not (isinstance(frame.t_acquired, (int, float)) and math.isfinite(frame.t_acquired)):
            key, reason = "time not finite", f"frame time {frame.t_acquired!r} is not a finite number"
        elif now is not None and max_stale_s is not None and not (-0.5 <= now - frame.t_acquired <= max_stale_s):
            key = "frame time far from now"
            reason = f"frame is {now - frame.t_acquired:.2f} s old on arrival (navigation.max_stale_s = {max_stale_s})"
        elif isinstance(frame.seq, bool) or not isinstance(frame.seq, int):
            key, reason = "sequence number not an integer", f"frame sequence number {frame.seq!r} is not an integer"
        else:
            back_t = self._last_t is not None and frame.t_acquired < self._last_t
            back_seq = self._last_seq is not None and frame.seq <= self._last_seq
            if back_t or back_seq:
                # a restart shows as a run of frames that go back against the old references but
                # forward among themselves; a repeated number (a stuck source re-sending one
                # frame) never forms such a run
                run = self._backwards_run
                if run is not None and frame.seq > run[0] and frame.t_acquired >= run[1]:
                    self._backwards_in_a_row += 1
                else:
                    self._backwards_in_a_row = 1
                self._backwards_run = (frame.seq, float(frame.t_acquired))
                if now is not None and self._backwards_in_a_row > self.REBASELINE_AFTER:
                    log.warning("frame_references_restarted", seq=frame.seq, after_seq=self._last_seq,
                                reason=f"{self._backwards_in_a_row - 1} frames in a row went back: the source restarted its numbering or clock")
                elif back_t:
                    key, reason = "time goes back", f"frame time goes back, {frame.t_acquired:.3f} s after {self._last_t:.3f} s"
                else:
                    key, reason = "sequence number repeats or goes back", f"frame sequence number {frame.seq} repeats or goes back (after {self._last_seq})"
        if reason is not None:
            seq = frame.seq
            if isinstance(seq, int) and not isinstance(seq, bool) and (self._last_seq is None or self._last_seq < seq <= self._last_seq + self.MAX_SEQ_JUMP):
                # a plausible number counts even on a rejected frame: a repeat of it is a repeat
                # (one absurd number, a corrupt 2**62, does not move the reference)
                self._last_seq = seq
            self.rejected[key] = self.rejected.get(key, 0) + 1
            if key not in self._warned:
                self._warned.add(key)
                log.warning("frame_rejected", seq=frame.seq, reason=reason, source=frame.source)
            return reason
        self._backwards_in_a_row, self._backwards_run = 0, None
        self._last_t = float(frame.t_acquired)
        self._last_seq = frame.seq
        return None

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def usable_detections(cands: Any, image_shape: tuple[int, ...]) -> tuple[list[Detection], int]:
    """The detector's candidates that are Detections with finite numbers, a confidence in
    [0, 1] and a centre inside the image; and how many were dropped."""
    if not isinstance(cands, (list, tuple)):
        raise TypeError(f"detector returned {type(cands).__name__}, expected a list of Detection")
    h, w = image_shape[:2]
    out = [
        c for c in cands
        if isinstance(c, Detection) and is_finite(c.u_px, c.v_px, c.confidence)
        and 0.0 <= c.confidence <= 1.0 and -0.5 <= c.u_px <= w - 0.5 and -0.5 <= c.v_px <= h - 0.5
    ]
    return out, len(cands) - len(out)


def state_problem(state: Any, twin: Any, frame: Frame | None = None, hysteresis_mm: float = 0.0) -> str | None:
    """None when ``state`` is a usable NavState on ``twin`` for ``frame`` (the frame it was made
    from), else what is wrong with it: finite numbers (its time too: every freshness test
    subtracts it), a stale age >= 0, a confidence in [0, 1], the frame's number and time, an s on
    the twin, a milestone that agrees with s (within the localizer's hysteresis and 1 mm), a
    position near the centerline; and its off-route fields (:func:`off_route_problem`)."""
    if not isinstance(state, NavState):
        return f"returned {type(state).__name__}, expected a NavState"
    if not is_finite(state.s_mm, state.position_mm, state.tangent, state.stale_age_s, state.t, state.confidence):
        return f"returned non-finite numbers (s = {state.s_mm}, position = {list(state.position_mm)}, t = {state.t}, stale age = {state.stale_age_s})"
    if state.stale_age_s < 0.0:
        return f"returned a negative stale age ({state.stale_age_s} s)"
    if not 0.0 <= state.confidence <= 1.0:
        return f"returned confidence {state.confidence} outside 0..1"
    if frame is not None:
        if state.seq != frame.seq:
            return f"returned a state of frame {state.seq} for frame {frame.seq}"
        if abs(state.t - frame.t_acquired) > 1e-6:
            return f"returned a state at t = {state.t:.6f} s for a frame acquired at {frame.t_acquired:.6f} s"
    if twin is not None:
        if not -1.0 <= state.s_mm <= twin.length_mm + 1.0:
            return f"returned s = {state.s_mm:.1f} mm outside the twin (0..{twin.length_mm:.1f} mm)"
        if state.milestone is not None:
            if isinstance(state.milestone, bool) or not isinstance(state.milestone, (int, np.integer)) or not 0 <= state.milestone < twin.n_milestones:
                return f"returned milestone {state.milestone} outside 0..{twin.n_milestones - 1}"
            ms, m, slack = twin.milestone_s_mm, int(state.milestone), hysteresis_mm + 1.0
            lo = -math.inf if m == 0 else 0.5 * (ms[m - 1] + ms[m]) - slack
            hi = math.inf if m == len(ms) - 1 else 0.5 * (ms[m] + ms[m + 1]) + slack
            if not lo <= state.s_mm <= hi:
                return f"returned milestone {m} (s = {ms[m]:.1f} mm) for a robot at s = {state.s_mm:.1f} mm"
        if float(np.linalg.norm(np.subtract(state.position_mm, twin.point_at(state.s_mm)))) > 50.0:
            return f"returned a position {list(state.position_mm)} mm far off the twin centerline"
    return off_route_problem(state, twin)


def _index(x: Any) -> bool:
    return isinstance(x, (int, np.integer)) and not isinstance(x, (bool, np.bool_))


def off_route_problem(state: NavState, twin: Any) -> str | None:
    """What is wrong with a state's off-route fields (#17), or None: ``off_route`` a bool; when
    true, the twin has a route, ``off_route_junction`` indexes its ``route.junctions``,
    ``off_route_edge`` is one of that junction's branches not taken and ``off_route_mm`` is None
    or a finite distance >= 0; when false, no junction/edge/distance. Why: the off-route policy
    builds its reverse command from the junction and the edge (loop/offroute.py), and a state
    that says neither clearly "on" nor "off" must not reach the gate that forbids commands from
    off-route states."""
    off = state.off_route
    if not isinstance(off, (bool, np.bool_)):
        return f"returned off_route = {off!r}, expected true or false"
    k, edge, into = state.off_route_junction, state.off_route_edge, state.off_route_mm
    if not off:
        if k is not None or edge is not None or into is not None:
            return f"returned off_route = false with an off-route junction/edge/distance ({k!r}, {edge!r}, {into!r})"
        return None
    junctions = ((getattr(twin, "route", None) or {}).get("junctions") or []) if twin is not None else []
    if twin is not None and not junctions:
        return "returned off_route = true on a twin without route junctions"
    if not _index(k) or (twin is not None and not 0 <= int(k) < len(junctions)):
        span = f"0..{len(junctions) - 1}" if junctions else "an index into route.junctions"
        return f"returned off_route_junction = {k!r}, expected {span}"
    if not _index(edge):
        return f"returned off_route_edge = {edge!r}, expected a graph edge id (integer)"
    if twin is not None:
        others = [o.get("edge") for o in junctions[int(k)].get("other_edges") or []]
        if int(edge) not in others:
            return f"returned off_route_edge = {edge} at junction {k}, expected one of its branches not taken {others}"
    if into is not None and (isinstance(into, (bool, np.bool_)) or not isinstance(into, (int, float, np.integer, np.floating)) or not math.isfinite(into) or into < 0.0):
        return f"returned off_route_mm = {into!r}, expected a finite distance >= 0"
    return None
