"""Scoring a detector on labelled sequences, tracked as the loop tracks (no simulator import).

:func:`evaluate_detector` runs ``detect(image, hint)`` over sequences from any source (the
simulator's held-out sequences, :func:`vistad.sim.dataset.render_sequence`, or recorded ones),
one per orientation, and scores the top candidate against the true robot centre.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Protocol

import numpy as np

from vistad.types import SearchHint


class TruthFrame(Protocol):
    """A frame with its truth: ``image`` uint8 (H, W) and ``pixel`` (u, v) or None when not visible."""

    image: np.ndarray
    pixel: tuple[float, float] | None


@dataclass
class EvalStats:
    """Detector scores on one or more sequences (top-1 candidate vs the true robot centre)."""

    frames: int = 0
    visible: int = 0
    detected: int = 0          # top-1 within match_px of the truth
    false: int = 0             # top-1 present but not the robot (or any candidate with no robot)
    missed: int = 0            # visible robot, no candidate at all
    extra: int = 0             # frames with a non-robot candidate besides a correct top-1
    errors_px: list[float] | None = None
    latency_ms: list[float] | None = None

    def __post_init__(self) -> None:
        self.errors_px = [] if self.errors_px is None else self.errors_px
        self.latency_ms = [] if self.latency_ms is None else self.latency_ms

    @property
    def detection_rate(self) -> float:
        return self.detected / self.visible if self.visible else float("nan")

    @property
    def false_rate(self) -> float:
        return self.false / self.frames if self.frames else float("nan")

    @property
    def mean_error_px(self) -> float:
        return float(np.mean(self.errors_px)) if self.errors_px else float("nan")

    def add(self, other: "EvalStats") -> None:
        for k in ("frames", "visible", "detected", "false", "missed", "extra"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.errors_px += other.errors_px
        self.latency_ms += other.latency_ms

    def summary(self) -> dict[str, float]:
        lat = np.asarray(self.latency_ms) if self.latency_ms else np.array([float("nan")])
        return {"frames": self.frames, "detection_rate": self.detection_rate, "false_rate": self.false_rate,
                "mean_error_px": self.mean_error_px, "p50_ms": float(np.median(lat)), "p99_ms": float(np.percentile(lat, 99))}


def evaluate_detector(detect: Callable[[np.ndarray, Any], list[Any]], sequence: Callable[[float], Iterable[TruthFrame]],
                      orientations: Iterable[float], *, match_px: float = 6.0, hint_radius_px: float = 40.0, track: bool = True,
                      timer: Callable[[], float] | None = None) -> dict[float, EvalStats]:
    """Run ``detect(image, hint)`` over ``sequence(tilt)`` for each orientation (deg).

    With ``track`` the detector gets what a tracker would give it: no hint on the first frame,
    then a fresh :class:`~vistad.types.SearchHint` of ``hint_radius_px`` at the previous top-1
    candidate (stale hints after a miss). ``timer`` (e.g. ``time.perf_counter``) times each call.
    """
    out: dict[float, EvalStats] = {}
    for tilt in orientations:
        st = EvalStats()
        prev: tuple[float, float] | None = None
        fresh = False
        for fr in sequence(float(tilt)):
            hint = SearchHint(prev[0], prev[1], hint_radius_px, fresh=fresh) if (track and prev is not None) else None
            t0 = timer() if timer else 0.0
            dets = detect(fr.image, hint)
            if timer:
                st.latency_ms.append(1e3 * (timer() - t0))
            st.frames += 1
            top = dets[0] if dets else None
            if fr.pixel is None:
                st.false += int(top is not None)
            else:
                st.visible += 1
                if top is None:
                    st.missed += 1
                else:
                    err = math.hypot(top.u_px - fr.pixel[0], top.v_px - fr.pixel[1])
                    if err <= match_px:
                        st.detected += 1
                        st.errors_px.append(err)
                        st.extra += int(any(math.hypot(d.u_px - fr.pixel[0], d.v_px - fr.pixel[1]) > match_px for d in dets[1:]))
                    else:
                        st.false += 1
            if top is not None:
                prev, fresh = (top.u_px, top.v_px), True
            else:
                fresh = False
        out[float(tilt)] = st
    return out


__all__ = ["EvalStats", "TruthFrame", "evaluate_detector"]
