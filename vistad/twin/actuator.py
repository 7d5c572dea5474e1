"""Actuator milestones: where the magnet sits for each vessel milestone and how it spins.

Twin frame, millimetres. For milestone m_i with held axis t_i:

* **Placement.** The magnet centre is ``m_i + lead_mm * t_i + distance_mm * a_i``: ``distance_mm``
  (VISTA: 90 mm) along the approach direction a_i, above a point ``lead_mm`` ahead of the
  milestone along the tangent (the positional margin; 0 by default, so the magnet is exactly
  ``distance_mm`` from m_i). With ``approach_mode="fixed"`` (default) a_i is the configured
  ``approach`` (default the twin's +z, "up"). With ``approach_mode="radial"`` a_i is the part of
  ``approach`` perpendicular to t_i (the magnet stays radial to the vessel, keeping the field's
  plane of rotation face-on), falling back to the previous milestone's direction where t_i is
  parallel to ``approach``.
* **Rotational margin.** In radial mode the per-milestone approach directions are smoothed along
  the path (Gaussian over arc length, sigma ``smoothing_mm``) and the turn of a_i between
  consecutive milestones is limited to ``max_turn_deg``, so that a small change of t_i never asks
  the arm for a large orbit around the vessel (VISTA: small axis changes can need large Cartesian
  arm motions). In fixed mode a_i never turns. Either way the spin axis then absorbs the rest
  exactly, and the largest spin-axis change between consecutive milestones is reported.
* **Spin axis.** ``spin_axis_for(m_i - magnet, t_i)``: the dipole relation, so that spinning the
  motor positively turns the field **at the robot** positively about t_i (not "parallel to t_i";
  for a radial placement the spin axis is antiparallel to t_i). ``field_axis = t_i`` and
  ``motor_sign = +1`` because ``spin_axis_for`` already carries the sense.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import structlog
from scipy.ndimage import gaussian_filter1d

from vistad.errors import InputError
from vistad.twin.magnet import field_rotation_axis, spin_axis_for
from vistad.twin.model import ActuatorMilestone

log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class ActuatorOptions:
    distance_mm: float = 90.0
    approach: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lead_mm: float = 0.0
    approach_mode: str = "fixed"        # "fixed" or "radial"
    smoothing_mm: float = 10.0          # radial mode: Gaussian sigma along s for a_i
    max_turn_deg: float = 15.0          # radial mode: largest turn of a_i between milestones

    def to_json(self) -> dict:
        return {"distance_mm": self.distance_mm, "approach": list(self.approach), "lead_mm": self.lead_mm,
                "approach_mode": self.approach_mode, "smoothing_mm": self.smoothing_mm, "max_turn_deg": self.max_turn_deg}


def actuator_milestones(
    milestones_mm: np.ndarray,
    tangents: np.ndarray,
    milestone_s_mm: np.ndarray,
    options: ActuatorOptions = ActuatorOptions(),
) -> tuple[tuple[ActuatorMilestone, ...], dict]:
    """One :class:`ActuatorMilestone` per milestone, plus a summary (largest spin-axis step, ...)."""
    m = np.asarray(milestones_mm, dtype=float)
    t = np.asarray(tangents, dtype=float)
    _check(options)
    a0 = np.asarray(options.approach, dtype=float)
    a0 = a0 / np.linalg.norm(a0)
    if options.approach_mode == "fixed":
        approach = np.repeat(a0[None, :], len(m), axis=0)
    else:
        approach = _radial_approach(a0, t, np.asarray(milestone_s_mm, dtype=float), options)
    out = []
    for i in range(len(m)):
        magnet = m[i] + options.lead_mm * t[i] + options.distance_mm * approach[i]
        rel = m[i] - magnet
        if np.linalg.norm(rel) < 1e-6:
            raise InputError(f"actuator: magnet would sit on milestone {i}; expected a positive magnet distance")
        spin = spin_axis_for(rel, t[i])
        out.append(ActuatorMilestone(position_mm=magnet, spin_axis=spin, field_axis=t[i].copy(), motor_sign=1))
    spins = np.array([a.spin_axis for a in out])
    steps = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", spins[1:], spins[:-1]), -1.0, 1.0))) if len(out) > 1 else np.zeros(0)
    turns = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", approach[1:], approach[:-1]), -1.0, 1.0))) if len(out) > 1 else np.zeros(0)
    check = max(float(np.linalg.norm(field_rotation_axis(m[i] - a.position_mm, a.spin_axis) - t[i])) for i, a in enumerate(out))
    summary = {
        **options.to_json(),
        "max_spin_step_deg": round(float(steps.max()) if len(steps) else 0.0, 3),
        "max_approach_turn_deg": round(float(turns.max()) if len(turns) else 0.0, 3),
        "field_axis_error": float(f"{check:.3g}"),
    }
    log.debug("actuator_milestones", n=len(out), **{k: summary[k] for k in ("max_spin_step_deg", "max_approach_turn_deg")})
    return tuple(out), summary


def _radial_approach(a0: np.ndarray, t: np.ndarray, s: np.ndarray, options: ActuatorOptions) -> np.ndarray:
    """Approach directions perpendicular to each tangent, smoothed and turn-limited along s."""
    raw = a0[None, :] - np.einsum("ij,j->i", t, a0)[:, None] * t
    n = np.linalg.norm(raw, axis=1)
    ok = n > 1e-3
    if not ok.any():
        raise InputError(f"actuator: approach {a0.tolist()} is parallel to the whole path; expected another approach direction")
    raw[ok] /= n[ok, None]
    first = int(np.argmax(ok))
    raw[:first] = raw[first]
    for i in range(first + 1, len(raw)):
        if not ok[i]:
            raw[i] = raw[i - 1]
    if options.smoothing_mm > 0 and len(s) > 1:
        step = float(np.median(np.diff(s)))
        raw = gaussian_filter1d(raw, sigma=options.smoothing_mm / step, axis=0, mode="nearest")
        # back to perpendicular unit vectors (smoothing drifts them off the normal plane)
        raw -= np.einsum("ij,ij->i", raw, t)[:, None] * t
        raw /= np.linalg.norm(raw, axis=1, keepdims=True)
    out = raw.copy()
    lim = math.radians(options.max_turn_deg)
    for i in range(1, len(out)):
        ang = math.acos(float(np.clip(out[i - 1] @ raw[i], -1.0, 1.0)))
        if ang > lim:
            # turn from the previous direction toward the wanted one by at most lim (slerp)
            f = lim / ang
            so = math.sin(ang)
            v = (math.sin((1 - f) * ang) * out[i - 1] + math.sin(f * ang) * raw[i]) / so
            out[i] = v / np.linalg.norm(v)
        else:
            out[i] = raw[i]
    return out


def _check(o: ActuatorOptions) -> None:
    if not (math.isfinite(o.distance_mm) and o.distance_mm > 0):
        raise InputError(f"actuator: magnet distance {o.distance_mm!r} mm, expected a positive number")
    a = np.asarray(o.approach, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-9:
        raise InputError(f"actuator: approach {o.approach!r}, expected a non-zero direction x, y, z")
    if not math.isfinite(o.lead_mm):
        raise InputError(f"actuator: lead {o.lead_mm!r} mm, expected a finite number")
    if o.approach_mode not in ("fixed", "radial"):
        raise InputError(f"actuator: approach_mode {o.approach_mode!r}, expected 'fixed' or 'radial'")
    if not (o.smoothing_mm >= 0 and o.max_turn_deg > 0):
        raise InputError("actuator: smoothing_mm must be >= 0 and max_turn_deg > 0")
