"""Scripted robot motions along the vessel, and which fluoroscopy frames get delivered.

For tests and demos that need a known robot path without the closed-loop physics:

* :func:`forward_back` -- s(t) from ``s_start`` to ``s_end`` (default the whole vessel [0, L]) at
  ``speed_mm_s`` (~ the robot's own 8.2 mm/s, PHYSICS 0), a pause at the end, and back. Optional
  stops (the robot stays put for a while, as when rotation stalls), and multiplicative speed
  noise (a smooth Ornstein-Uhlenbeck process, so the speed wanders rather than jitters).
* :class:`FrameDropper` -- frames fired but not delivered: i.i.d. drops at ``drop_rate`` plus,
  optionally, Gilbert-Elliott bursts (PHYSICS 5: p good->bad 0.02, bad->good 0.3 per frame).

Everything is deterministic by seed. Times are seconds from the start of the script, s is arc
length in mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

TRAJECTORIES = ("forward-back",)


@dataclass(frozen=True)
class Trajectory:
    """s(t) sampled on a fine grid; :meth:`s_at` interpolates (clamped to the ends)."""

    t_s: np.ndarray    # (K,) increasing, from 0
    s_mm: np.ndarray   # (K,)
    name: str = "forward-back"

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1])

    def s_at(self, t: float | np.ndarray) -> float | np.ndarray:
        s = np.interp(t, self.t_s, self.s_mm)
        return float(s) if np.ndim(s) == 0 else s

    def speed_at(self, t: float) -> float:
        """Signed ds/dt (mm/s) at t, by a central difference over one grid step."""
        h = float(self.t_s[1] - self.t_s[0]) if len(self.t_s) > 1 else 1.0
        return float((self.s_at(t + h) - self.s_at(t - h)) / (2 * h))


def forward_back(
    length_mm: float,
    speed_mm_s: float = 8.0,
    pause_s: float = 1.0,
    s_start_mm: float = 0.0,
    s_end_mm: float | None = None,
    stops: Sequence[tuple[float, float]] = (),
    n_random_stops: int = 0,
    stop_duration_s: tuple[float, float] = (0.5, 2.0),
    speed_noise: float = 0.0,
    speed_noise_tau_s: float = 1.0,
    lead_in_s: float = 0.5,
    seed: int = 0,
    dt_s: float = 1.0 / 240.0,
) -> Trajectory:
    """Forward from ``s_start_mm`` to ``s_end_mm`` (default L), pause, and back.

    ``stops``: (s_mm, duration_s) pairs where the robot stays still on the way forward (and, at
    the same s, on the way back). ``n_random_stops`` adds that many stops at seeded random s with
    seeded durations in ``stop_duration_s``. ``speed_noise``: relative s.d. of the speed (an OU
    process with correlation time ``speed_noise_tau_s``; the speed never drops below 20 %).
    ``lead_in_s``: the robot rests at the start for this long before moving.
    """
    if not (math.isfinite(length_mm) and length_mm > 0):
        raise ValueError(f"length_mm must be positive, got {length_mm!r}")
    if not (math.isfinite(speed_mm_s) and speed_mm_s > 0):
        raise ValueError(f"speed_mm_s must be positive, got {speed_mm_s!r}")
    s_end = float(length_mm if s_end_mm is None else s_end_mm)
    s0 = float(s_start_mm)
    if not (0.0 <= s0 < s_end <= length_mm + 1e-9):
        raise ValueError(f"need 0 <= s_start_mm < s_end_mm <= length_mm, got {s0}, {s_end}, {length_mm}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7A1]))
    stop_list = [(float(s), float(d)) for s, d in stops]
    for _ in range(n_random_stops):
        stop_list.append((float(rng.uniform(s0 + 0.1 * (s_end - s0), s_end - 0.1 * (s_end - s0))), float(rng.uniform(*stop_duration_s))))
    stop_list.sort()

    t_list = [0.0]
    s_list = [s0]
    t = 0.0
    s = s0
    v_rel = 0.0  # OU deviation of the relative speed

    def hold(duration: float) -> None:
        nonlocal t
        n = max(1, int(round(duration / dt_s)))
        for _ in range(n):
            t += dt_s
            t_list.append(t)
            s_list.append(s)

    def move(target: float, sense: int, stops_here: list[tuple[float, float]]) -> None:
        nonlocal t, s, v_rel
        pending = list(stops_here)
        a = math.exp(-dt_s / speed_noise_tau_s)
        while (target - s) * sense > 1e-12:
            if speed_noise > 0:
                v_rel = a * v_rel + math.sqrt(1 - a * a) * speed_noise * float(rng.standard_normal())
            v = speed_mm_s * max(0.2, 1.0 + v_rel)
            s_next = s + sense * v * dt_s
            if pending and (pending[0][0] - s) * sense >= 0 and (pending[0][0] - s_next) * sense <= 0:
                # reach the stop exactly, then wait there
                frac = abs(pending[0][0] - s) / (v * dt_s)
                s = pending[0][0]
                if frac > 1e-9:  # already standing on the stop: no zero-length step
                    t += frac * dt_s
                    t_list.append(t)
                    s_list.append(s)
                hold(pending.pop(0)[1])
                continue
            if (target - s_next) * sense < 0:
                frac = abs(target - s) / (v * dt_s)
                s = target
                t += frac * dt_s
            else:
                s = s_next
                t += dt_s
            t_list.append(t)
            s_list.append(s)

    if lead_in_s > 0:
        hold(lead_in_s)
    move(s_end, +1, stop_list)
    hold(pause_s)
    move(s0, -1, list(reversed(stop_list)))
    return Trajectory(np.array(t_list), np.array(s_list), name="forward-back")


def make_trajectory(name: str, length_mm: float, seed: int = 0, **kwargs) -> Trajectory:
    """A named scripted trajectory (see :data:`TRAJECTORIES`)."""
    if name == "forward-back":
        return forward_back(length_mm, seed=seed, **kwargs)
    from vistad.errors import InputError

    raise InputError(f"unknown trajectory {name!r}; choices: {', '.join(TRAJECTORIES)}")


class FrameDropper:
    """Decides, frame by frame in order, whether a fired frame is lost (not delivered).

    A frame is dropped with probability ``drop_rate`` i.i.d.; with ``burst`` a Gilbert-Elliott
    chain also runs (good -> bad with ``p_good_bad``, bad -> good with ``p_bad_good`` per frame)
    and every frame in the bad state is dropped. Deterministic by seed.
    """

    def __init__(self, drop_rate: float = 0.0, burst: bool = False, seed: int = 0,
                 p_good_bad: float = 0.02, p_bad_good: float = 0.3) -> None:
        if not (0.0 <= drop_rate < 1.0):
            raise ValueError(f"drop_rate must be in [0, 1), got {drop_rate!r}")
        self.drop_rate = float(drop_rate)
        self.burst = bool(burst)
        self.p_good_bad = float(p_good_bad)
        self.p_bad_good = float(p_bad_good)
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xD80]))
        self._bad = False

    def dropped(self) -> bool:
        """The verdict for the next frame fired."""
        u_iid, u_chain = self._rng.random(2)
        if self.burst:
            self._bad = (u_chain >= self.p_bad_good) if self._bad else (u_chain < self.p_good_bad)
            if self._bad:
                return True
        return bool(u_iid < self.drop_rate)
