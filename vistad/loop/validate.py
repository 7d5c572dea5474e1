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
    finite acquisition time that never goes back, a sequence number that always grows."""

    def __init__(self, image_size: tuple[int, int] | None) -> None:
        self.image_size = image_size  # (width, height) or None to accept any size
        self.rejected: dict[str, int] = {}
        self._warned: set[str] = set()
        self._last_seq: int | None = None
        self._last_t: float | None = None

    def check(self, frame: Frame) -> str | None:
        """None if the frame is usable, else the reason (counted, logged once per reason)."""
        img = frame.image
        reason = None
        if not isinstance(img, np.ndarray):
            reason = f"frame is {type(img).__name__}, expected a numpy image"
        elif img.size == 0:
            reason = "frame is empty"
        elif img.ndim != 2:
            reason = f"frame has shape {list(img.shape)}, expected a 2-D grayscale image"
        elif img.dtype != np.uint8:
            reason = f"frame dtype is {img.dtype}, expected uint8"
        elif self.image_size is not None and (img.shape[1], img.shape[0]) != tuple(self.image_size):
            reason = f"frame is {img.shape[1]}x{img.shape[0]} px, the registration expects {self.image_size[0]}x{self.image_size[1]}"
        elif img.min() == img.max():
            reason = f"frame is uniform (every pixel {int(img.flat[0])}), no image content"
        elif not (isinstance(frame.t_acquired, (int, float)) and math.isfinite(frame.t_acquired)):
            reason = f"frame time {frame.t_acquired!r} is not a finite number"
        elif self._last_t is not None and frame.t_acquired < self._last_t:
            reason = f"frame time goes back, {frame.t_acquired:.3f} s after {self._last_t:.3f} s"
        elif not isinstance(frame.seq, int) or (self._last_seq is not None and frame.seq <= self._last_seq):
            reason = f"frame sequence number {frame.seq} repeats or goes back (after {self._last_seq})"
        if isinstance(frame.seq, int) and (self._last_seq is None or frame.seq > self._last_seq):
            self._last_seq = frame.seq  # every delivered number counts: a repeat of a rejected one is a repeat
        if reason is not None:
            key = reason.split(",")[0].split(" (")[0]
            self.rejected[key] = self.rejected.get(key, 0) + 1
            if key not in self._warned:
                self._warned.add(key)
                log.warning("frame_rejected", seq=frame.seq, reason=reason, source=frame.source)
            return reason
        self._last_t = float(frame.t_acquired)
        return None

    def too_old(self, frame: Frame, now: float, max_stale_s: float) -> bool:
        """A frame stamped more than ``max_stale_s`` before ``now`` (or in the future): a source
        clock that went back or a stalled transport; never a basis for a command (counted)."""
        age = now - frame.t_acquired
        if -0.5 <= age <= max_stale_s:
            return False
        key = "frame time far from now"
        self.rejected[key] = self.rejected.get(key, 0) + 1
        log.warning("frame_rejected", seq=frame.seq, reason=f"frame is {age:.2f} s old on arrival (navigation.max_stale_s = {max_stale_s})")
        return True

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


def state_problem(state: Any, twin: Any) -> str | None:
    """None when ``state`` is a usable NavState on ``twin``, else what is wrong with it."""
    if not isinstance(state, NavState):
        return f"returned {type(state).__name__}, expected a NavState"
    if not is_finite(state.s_mm, state.position_mm, state.tangent, state.stale_age_s):
        return f"returned non-finite numbers (s = {state.s_mm}, position = {list(state.position_mm)})"
    if twin is not None:
        if not -1.0 <= state.s_mm <= twin.length_mm + 1.0:
            return f"returned s = {state.s_mm:.1f} mm outside the twin (0..{twin.length_mm:.1f} mm)"
        if state.milestone is not None and not 0 <= state.milestone < twin.n_milestones:
            return f"returned milestone {state.milestone} outside 0..{twin.n_milestones - 1}"
        if float(np.linalg.norm(np.subtract(state.position_mm, twin.point_at(state.s_mm)))) > 50.0:
            return f"returned a position {list(state.position_mm)} mm far off the twin centerline"
    return None
