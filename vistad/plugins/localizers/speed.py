"""Speeds along the vessel from a history of accepted (t, s) samples (shared by the localizers).

Units: ``t`` in seconds on the injected clock, ``s`` in millimetres of arc length along the
twin centerline; every speed is signed (positive toward increasing s, i.e. toward the outlet).

Definitions (VISTA's live view shows an instantaneous, a 1 s and a 10 s speed):

* **instantaneous**: the least-squares slope of s(t) over the samples of the last
  ``instant_window_s`` (default 0.25 s, at least the last two samples). A plain two-sample
  difference would amplify the detector's ~0.1 mm jitter into ~1.5 mm/s at 15 fps.
* **1 s / 10 s average**: displacement over the window divided by its duration,
  (s(t_last) - s(t_last - W)) / W, with s(t_last - W) linearly interpolated in the history.
  While the history is shorter than W the average runs over the span that exists.

All three are evaluated at the time of the last sample: a stale track reports the speeds it
last knew (the caller flags the staleness).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class Speeds:
    instant_mm_s: float = 0.0
    avg_1s_mm_s: float = 0.0
    avg_10s_mm_s: float = 0.0


class SpeedTracker:
    """A bounded history of (t, s) and the three speeds derived from it."""

    def __init__(self, instant_window_s: float = 0.25, horizon_s: float = 10.0) -> None:
        if not (instant_window_s > 0 and horizon_s > 0):
            raise ValueError("instant_window_s and horizon_s must be positive seconds")
        self.instant_window_s = float(instant_window_s)
        self.horizon_s = float(horizon_s)
        self._t: list[float] = []
        self._s: list[float] = []

    def __len__(self) -> int:
        return len(self._t)

    def reset(self) -> None:
        self._t.clear()
        self._s.clear()

    def add(self, t: float, s_mm: float) -> None:
        """Append a sample; samples not newer than the last one are ignored (time is monotonic)."""
        t = float(t)
        s_mm = float(s_mm)
        if not (math.isfinite(t) and math.isfinite(s_mm)):
            return
        if self._t and t <= self._t[-1]:
            return
        self._t.append(t)
        self._s.append(s_mm)
        # keep one sample older than the horizon so the 10 s window can be interpolated
        cut = bisect.bisect_left(self._t, t - self.horizon_s) - 1
        if cut > 0:
            del self._t[:cut]
            del self._s[:cut]

    def speeds(self) -> Speeds:
        if len(self._t) < 2:
            return Speeds()
        return Speeds(self._instant(), self._average(1.0), self._average(10.0))

    # -- internals ----------------------------------------------------------------------------
    def _s_at(self, t: float) -> float:
        ts, ss = self._t, self._s
        if t <= ts[0]:
            return ss[0]
        j = bisect.bisect_left(ts, t)
        t0, t1 = ts[j - 1], ts[j]
        w = (t - t0) / (t1 - t0)
        return ss[j - 1] + w * (ss[j] - ss[j - 1])

    def _average(self, window_s: float) -> float:
        t_end = self._t[-1]
        t_start = max(self._t[0], t_end - window_s)
        span = t_end - t_start
        if span <= 0:
            return 0.0
        return (self._s[-1] - self._s_at(t_start)) / span

    def _instant(self) -> float:
        ts, ss = self._t, self._s
        j = bisect.bisect_left(ts, ts[-1] - self.instant_window_s)
        j = min(j, len(ts) - 2)
        n = len(ts) - j
        tm = sum(ts[j:]) / n
        sm = sum(ss[j:]) / n
        num = 0.0
        den = 0.0
        for k in range(j, len(ts)):
            dt = ts[k] - tm
            num += dt * (ss[k] - sm)
            den += dt * dt
        return num / den if den > 0 else 0.0
