"""The digital twin as loaded by the controller: centerline, milestones, tangents, magnet poses.

All coordinates are millimetres in the **twin** frame. ``s`` is arc length along the
centerline from its first point (the inlet), in [0, length_mm].

The file format (TWIN.json) is DESIGN.md's: ``centerline_mm``, ``length_mm``, ``spacing_mm``,
``milestones_mm``, ``milestone_s_mm``, ``tangents``, ``actuator_milestones`` (one
``{"position_mm", "spin_axis", "field_axis", "motor_sign"}`` per milestone), ``provenance``.
Writing is atomic (temp file in the same folder, fsync, rename).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vistad.errors import InputError

FORMAT_VERSION = 1


@dataclass(frozen=True)
class ActuatorMilestone:
    """Where the magnet sits for milestone i and how it spins (twin frame).

    ``position_mm``: magnet centre. ``spin_axis``: unit motor axis Omega. ``field_axis``: the
    axis the field at the robot then rotates about (= the milestone tangent). ``motor_sign``:
    +1 when spinning the motor positively about ``spin_axis`` turns the field at the robot
    positively about ``field_axis`` (axial-like placements), -1 when reversed (radial-like).
    """

    position_mm: np.ndarray
    spin_axis: np.ndarray
    field_axis: np.ndarray
    motor_sign: int = 1

    def to_json(self) -> dict[str, Any]:
        return {
            "position_mm": _round_list(self.position_mm, 4),
            "spin_axis": _round_list(self.spin_axis, 7),
            "field_axis": _round_list(self.field_axis, 7),
            "motor_sign": int(self.motor_sign),
        }


@dataclass(frozen=True)
class Twin:
    centerline_mm: np.ndarray            # (N, 3) ordered inlet -> outlet
    milestones_mm: np.ndarray            # (M, 3)
    milestone_s_mm: np.ndarray           # (M,) arc length of each milestone
    tangents: np.ndarray                 # (M, 3) unit, t_i = (m_i - m_{i-1})/|.|, t_0 = t_1
    spacing_mm: float
    actuator_milestones: tuple[ActuatorMilestone, ...] = ()
    provenance: dict[str, Any] = field(default_factory=dict)
    lumen_radius_mm: float | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        c = np.asarray(self.centerline_mm, dtype=float)
        seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
        object.__setattr__(self, "centerline_mm", c)
        object.__setattr__(self, "_s", np.concatenate([[0.0], np.cumsum(seg)]))

    # -- geometry on the centerline -------------------------------------------------------
    @property
    def length_mm(self) -> float:
        return float(self._s[-1])  # type: ignore[attr-defined]

    @property
    def centerline_s_mm(self) -> np.ndarray:
        """Arc length of every centerline point (N,)."""
        return self._s  # type: ignore[attr-defined]

    @property
    def n_milestones(self) -> int:
        return int(len(self.milestones_mm))

    def point_at(self, s_mm: float | np.ndarray) -> np.ndarray:
        """c(s): the centerline point(s) at arc length s (clamped to [0, L]); (3,) or (K, 3)."""
        s = np.clip(np.asarray(s_mm, dtype=float), 0.0, self.length_mm)
        c = self.centerline_mm
        out = np.stack([np.interp(s, self._s, c[:, k]) for k in range(3)], axis=-1)  # type: ignore[attr-defined]
        return out

    def tangent_at(self, s_mm: float) -> np.ndarray:
        """Unit tangent dc/ds at s (central difference over +-0.5 mm)."""
        h = 0.5
        a = self.point_at(max(0.0, s_mm - h))
        b = self.point_at(min(self.length_mm, s_mm + h))
        d = b - a
        n = float(np.linalg.norm(d))
        return d / n if n > 0 else np.array([1.0, 0.0, 0.0])

    def milestone_of_s(self, s_mm: float) -> int:
        """The milestone whose Voronoi cell along s contains s (the midpoint rule, no hysteresis)."""
        ms = self.milestone_s_mm
        i = int(np.searchsorted(ms, s_mm))
        if i <= 0:
            return 0
        if i >= len(ms):
            return len(ms) - 1
        return i if (s_mm - ms[i - 1]) > (ms[i] - s_mm) else i - 1

    # -- I/O ------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "format": "vistad-twin",
            "format_version": FORMAT_VERSION,
            "length_mm": round(self.length_mm, 4),
            "spacing_mm": round(float(self.spacing_mm), 4),
            "lumen_radius_mm": None if self.lumen_radius_mm is None else round(float(self.lumen_radius_mm), 4),
            "centerline_mm": [_round_list(p, 4) for p in self.centerline_mm],
            "milestones_mm": [_round_list(p, 4) for p in self.milestones_mm],
            "milestone_s_mm": _round_list(self.milestone_s_mm, 4),
            "tangents": [_round_list(t, 7) for t in self.tangents],
            "actuator_milestones": [a.to_json() for a in self.actuator_milestones],
            "provenance": self.provenance,
            **({"extra": self.extra} if self.extra else {}),
        }

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Twin":
        path = Path(path)
        try:
            raw = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError(f"{path}: twin file not found") from None
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{path}: cannot read twin file ({e})") from None
        except json.JSONDecodeError as e:
            raise InputError(f"{path}: not JSON ({e.msg} at line {e.lineno})") from None
        return cls.from_json(raw, source=str(path))

    @classmethod
    def from_json(cls, raw: Any, source: str = "<twin>") -> "Twin":
        if not isinstance(raw, dict):
            raise InputError(f"{source}: expected a JSON object with centerline_mm, milestones_mm, ...")
        c = _array(raw, "centerline_mm", source, ndim=2, width=3, min_len=2)
        m = _array(raw, "milestones_mm", source, ndim=2, width=3, min_len=2)
        t = _array(raw, "tangents", source, ndim=2, width=3, min_len=len(m))
        if len(t) != len(m):
            raise InputError(f"{source}: key 'tangents' has {len(t)} rows, expected one per milestone ({len(m)})")
        norms = np.linalg.norm(t, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise InputError(f"{source}: key 'tangents' must hold unit vectors (norms {norms.min():.4f}..{norms.max():.4f})")
        spacing = raw.get("spacing_mm")
        if not isinstance(spacing, (int, float)) or not math.isfinite(spacing) or spacing <= 0:
            raise InputError(f"{source}: key 'spacing_mm' = {spacing!r}, expected a positive number of millimetres")
        if "milestone_s_mm" in raw:
            ms = _array(raw, "milestone_s_mm", source, ndim=1)
            if len(ms) != len(m):
                raise InputError(f"{source}: key 'milestone_s_mm' has {len(ms)} values, expected {len(m)}")
        else:
            ms = np.arange(len(m)) * float(spacing)
        if np.any(np.diff(ms) <= 0):
            raise InputError(f"{source}: key 'milestone_s_mm' must increase strictly")
        acts = []
        for i, a in enumerate(raw.get("actuator_milestones") or []):
            key = f"actuator_milestones[{i}]"
            if not isinstance(a, dict):
                raise InputError(f"{source}: key '{key}' must be an object with position_mm and spin_axis")
            pos = _array(a, "position_mm", f"{source}: {key}", ndim=1, width=3)
            spin = _array(a, "spin_axis", f"{source}: {key}", ndim=1, width=3)
            fax = _array(a, "field_axis", f"{source}: {key}", ndim=1, width=3) if "field_axis" in a else t[i]
            sign = a.get("motor_sign", 1)
            if sign not in (1, -1):
                raise InputError(f"{source}: key '{key}.motor_sign' = {sign!r}, expected 1 or -1")
            acts.append(ActuatorMilestone(pos, _unit(spin), _unit(fax), int(sign)))
        if acts and len(acts) != len(m):
            raise InputError(f"{source}: key 'actuator_milestones' has {len(acts)} entries, expected {len(m)}")
        radius = raw.get("lumen_radius_mm")
        return cls(
            centerline_mm=c,
            milestones_mm=m,
            milestone_s_mm=ms,
            tangents=t / norms[:, None],
            spacing_mm=float(spacing),
            actuator_milestones=tuple(acts),
            provenance=dict(raw.get("provenance") or {}),
            lumen_radius_mm=float(radius) if isinstance(radius, (int, float)) else None,
            extra=dict(raw.get("extra") or {}),
        )


def milestone_tangents(milestones_mm: np.ndarray) -> np.ndarray:
    """VISTA's t_i = (m_i - m_{i-1}) / |m_i - m_{i-1}|; t_0 takes t_1 (there is no m_{-1})."""
    m = np.asarray(milestones_mm, dtype=float)
    d = np.diff(m, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.vstack([d[:1], d])


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON so that the target is either the old file or the complete new one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(obj, indent=1, allow_nan=False)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; a twin/registration is an ordinary file
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _round_list(a: Any, nd: int) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(a, dtype=float).ravel()]


def _unit(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n < 1e-9:
        raise InputError(f"axis {v.tolist()} is not a direction (zero or non-finite length)")
    return v / n


def _array(raw: dict, key: str, source: str, ndim: int, width: int | None = None, min_len: int = 1) -> np.ndarray:
    if key not in raw:
        raise InputError(f"{source}: missing key '{key}'")
    try:
        a = np.asarray(raw[key], dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{source}: key '{key}' must hold numbers") from None
    if ndim == 1 and width is not None:
        shape_ok = a.shape == (width,)
    elif ndim == 1:
        shape_ok = a.ndim == 1 and len(a) >= min_len
    else:
        shape_ok = a.ndim == 2 and a.shape[1] == width and len(a) >= min_len
    if not shape_ok:
        want = f"a list of {width} numbers" if (ndim == 1 and width) else (f"a list of [x, y, z] rows (at least {min_len})" if ndim == 2 else "a list of numbers")
        raise InputError(f"{source}: key '{key}' has shape {list(a.shape)}, expected {want}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{source}: key '{key}' holds NaN or infinite values")
    return a
