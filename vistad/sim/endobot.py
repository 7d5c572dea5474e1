"""The EndoBot's 1-D dynamics along the vessel (PHYSICS.md 1.7), as pure functions plus a state.

The robot is a helix locked to the lumen (at most ~3 deg of tilt), so its only coordinate is
the arc length ``s`` (mm) along the vessel centerline, positive toward increasing s. Per
integration step the world hands these functions the field at the robot (rotation axis,
mismatch theta, weakest field B_min, mean force F, see :mod:`vistad.sim.field`) and the drive
frequency ``f`` (Hz, signed: + = positive motor spin about the magnet's spin axis)::

    f_so  = f_so,ref (B_min / B_ref) cos^2 theta                       step-out frequency
    f_eff = |f|                    if |f| <= f_so                        synchronous
          = |f| - sqrt(f^2 - f_so^2) otherwise                           slipping (Adler)
    sigma = sign(f) sign(omega_h . t) chirality                          sense of travel
    v     = sigma k_v f_eff cos^n theta + kappa u + b F.t + eta           rotating
    ds/dt = first-order lag of v with tau_v

With the field not rotating (|f| below a threshold), Coulomb friction holds the robot: it moves
only when the axial drive ``b F.t + kappa u`` beats ``b mu_s N`` (velocity units; N is the
wall-normal force, the magnet's wall-ward pull and the robot's weight), and then at the excess.
While rotating, the mostly circumferential sliding "lubricates" axial friction (PHYSICS 1.4),
so no friction term appears.

A stall models the robot catching on the wall: the screw slips and the flow no longer carries
it, so propulsion, flow coupling and noise drop by ``stall_efficiency``; the magnetic pull, a
body force, still acts. That is the case the VISTA translational margin (a 25 mm lead of the
magnet, ~0.16 mN, ~1.6 mm/s) exists for.

Calibration (docs/sim-calibration.md): the bench's flow-phantom speeds, 10.8 mm/s with and
5.59 mm/s against an 11.8 mm/s lumen flow, give v_p and kappa; v_p at the assumed 5 Hz drive
gives k_v.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# -- calibration: the paper's flow phantom (PHYSICS 0, 1.6) ----------------------------------
BENCH_WITH_FLOW_MM_S = 10.8
BENCH_AGAINST_FLOW_MM_S = 5.59
BENCH_LUMEN_FLOW_MM_S = 11.8
DRIVE_FREQUENCY_HZ = 5.0  # not given in the paper; PHYSICS 1.6 default
PROPULSION_MM_S = 0.5 * (BENCH_WITH_FLOW_MM_S + BENCH_AGAINST_FLOW_MM_S)  # v_p = 8.195
FLOW_COUPLING = (BENCH_WITH_FLOW_MM_S - BENCH_AGAINST_FLOW_MM_S) / (2.0 * BENCH_LUMEN_FLOW_MM_S)  # 0.2208
ADVANCE_MM_PER_TURN = PROPULSION_MM_S / DRIVE_FREQUENCY_HZ  # k_v = 1.639


def step_out_hz(B_min_T: float, theta_deg: float, ref_hz: float, ref_T: float) -> float:
    """Step-out frequency: proportional to the weakest field, times cos^2 theta (the constrained
    rotor's projected field is weakest at B cos theta, where it must spin fastest)."""
    if B_min_T <= 0.0 or theta_deg >= 90.0:
        return 0.0
    c = math.cos(math.radians(theta_deg))
    return ref_hz * (B_min_T / ref_T) * c * c


def effective_spin_hz(f_abs_hz: float, f_so_hz: float) -> float:
    """Mean robot spin rate for a field turning at ``f_abs_hz``: synchronous up to step-out,
    then the overdamped-dipole slip law f - sqrt(f^2 - f_so^2)."""
    if f_abs_hz <= f_so_hz:
        return f_abs_hz
    return f_abs_hz - math.sqrt(f_abs_hz * f_abs_hz - f_so_hz * f_so_hz)


def mismatch_factor(theta_deg: float, exponent: float) -> float:
    """Forward-speed retention cos^n theta, zero from 90 deg on (bench: ~cos theta)."""
    if theta_deg >= 90.0:
        return 0.0
    return math.cos(math.radians(theta_deg)) ** exponent


def propulsion_mm_s(
    f_signed_hz: float,
    sense: int,
    theta_deg: float,
    B_min_T: float,
    *,
    advance_mm_per_turn: float,
    mismatch_exponent: float,
    chirality: int,
    step_out_ref_hz: float,
    step_out_ref_T: float,
) -> float:
    """The screw term sigma k_v f_eff cos^n theta (mm/s, + toward increasing s)."""
    if f_signed_hz == 0.0:
        return 0.0
    f_so = step_out_hz(B_min_T, theta_deg, step_out_ref_hz, step_out_ref_T)
    f_eff = effective_spin_hz(abs(f_signed_hz), f_so)
    sigma = (1 if f_signed_hz > 0.0 else -1) * sense * chirality
    return sigma * advance_mm_per_turn * f_eff * mismatch_factor(theta_deg, mismatch_exponent)


def held_speed_mm_s(free_mm_s: float, friction_mm_s: float) -> float:
    """Coulomb friction in velocity units: zero while the free drift ``free_mm_s``
    (b F.t + kappa u) is within ``friction_mm_s`` (b mu_s N), else the excess."""
    if abs(free_mm_s) <= friction_mm_s:
        return 0.0
    return free_mm_s - math.copysign(friction_mm_s, free_mm_s)


def lag_advance(s_mm: float, v_mm_s: float, target_mm_s: float, dt_s: float, tau_s: float) -> tuple[float, float]:
    """Exact step of ds/dt = v, dv/dt = (target - v)/tau over ``dt_s`` with a constant target.

    Exact (not Euler) so that splitting a step at an input time changes nothing.
    """
    decay = math.exp(-dt_s / tau_s)
    v_new = target_mm_s + (v_mm_s - target_mm_s) * decay
    s_new = s_mm + target_mm_s * dt_s + (v_mm_s - target_mm_s) * tau_s * (1.0 - decay)
    return s_new, v_new


def ou_coefficients(dt_s: float, sigma_mm_s: float, corr_s: float) -> tuple[float, float]:
    """(a, c) of the exact Ornstein-Uhlenbeck step eta <- a eta + c N(0, 1)."""
    a = math.exp(-dt_s / corr_s)
    return a, sigma_mm_s * math.sqrt(max(0.0, 1.0 - a * a))


@dataclass
class EndoBotState:
    """The robot's mutable state (world-owned). ``s_mm`` arc length, ``v_mm_s`` its rate;
    ``noise_mm_s`` the OU velocity noise held over the current step; the stall fields describe
    the stall in progress (``stall_left_s`` of time left, started at ``stall_origin_mm``) and the
    rotating time ``stall_countdown_s`` to the next random stall."""

    s_mm: float
    v_mm_s: float = 0.0
    noise_mm_s: float = 0.0
    stalled: bool = False
    stall_left_s: float = 0.0
    stall_origin_mm: float = 0.0
    stall_countdown_s: float = math.inf
    stalls: int = 0
    stalled_time_s: float = 0.0
