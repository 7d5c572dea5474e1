"""Rigid poses in millimetres, their composition, and the small rotation helpers the arm needs.

A :class:`Pose` ``T_a_b`` maps coordinates in frame *b* to frame *a*: ``x_a = R x_b + p``, with
``p`` in millimetres. Compose with ``@`` exactly like 4x4 matrices: ``T_base_tcp = T_base_flange @
T_flange_tcp``. Which frames a pose relates is the caller's to name (``base`` = ``lbr_link_0``,
``flange`` = ``lbr_link_ee``, ``twin``, ...; see :mod:`vistad.types`).

Quaternions follow FRI's order (w, x, y, z) wherever vistad reads or writes them; ``rpy_deg`` is
roll about x, then pitch about y, then yaw about z, all about the fixed (extrinsic) axes, i.e.
``R = Rz(yaw) @ Ry(pitch) @ Rx(roll)``, the URDF convention.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property
from typing import Any, Mapping

import numpy as np
from scipy.spatial.transform import Rotation

from vistad.errors import InputError

#: How far from unit norm a configured quaternion may be (typed-in digits) before it is refused.
QUAT_NORM_TOL = 1e-3


@dataclass(frozen=True, eq=False)
class Pose:
    """A rigid transform: ``position_mm`` (3,) and ``rotation`` (scipy Rotation, one rotation).

    Immutable: the position array is copied and made read-only. Construction refuses non-finite
    values or wrong shapes with ``ValueError``, so a Pose never carries NaN into a motion command.
    """

    position_mm: np.ndarray
    rotation: Rotation

    def __post_init__(self) -> None:
        p = np.array(self.position_mm, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise ValueError(f"Pose.position_mm must be 3 finite numbers, got {self.position_mm!r}")
        if not isinstance(self.rotation, Rotation) or not self.rotation.single:
            raise ValueError(f"Pose.rotation must be a single scipy Rotation, got {self.rotation!r}")
        if not np.all(np.isfinite(self.rotation.as_quat())):
            raise ValueError("Pose.rotation is not finite")
        p.setflags(write=False)
        object.__setattr__(self, "position_mm", p)

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def identity(cls) -> Pose:
        return cls(np.zeros(3), Rotation.identity())

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> Pose:
        """From a 4x4 homogeneous matrix (mm). The rotation block is re-orthonormalised by scipy."""
        M = np.asarray(T, dtype=float)
        if M.shape != (4, 4) or not np.all(np.isfinite(M)):
            raise ValueError(f"Pose.from_matrix needs a finite 4x4 array, got shape {M.shape}")
        return cls(M[:3, 3], Rotation.from_matrix(M[:3, :3]))

    @classmethod
    def from_quaternion_wxyz(cls, position_mm: Any, quaternion_wxyz: Any) -> Pose:
        """From a position (mm) and a quaternion in FRI's (w, x, y, z) order (normalised here)."""
        q = np.asarray(quaternion_wxyz, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-9:
            raise ValueError(f"quaternion_wxyz must be 4 finite numbers, not all zero, got {quaternion_wxyz!r}")
        return cls(np.asarray(position_mm, dtype=float), Rotation.from_quat(q, scalar_first=True))

    # -- views --------------------------------------------------------------------------------
    @cached_property
    def matrix(self) -> np.ndarray:
        """The 4x4 homogeneous matrix (translation in mm); a read-only array."""
        M = np.eye(4)
        M[:3, :3] = self.rotation.as_matrix()
        M[:3, 3] = self.position_mm
        M.setflags(write=False)
        return M

    @property
    def quaternion_wxyz(self) -> np.ndarray:
        """Unit quaternion (w, x, y, z) with w >= 0 (FRI order)."""
        q = self.rotation.as_quat(canonical=True, scalar_first=True)
        return q

    def to_json(self) -> dict[str, list[float]]:
        """The form :func:`pose_from_config` reads back."""
        return {
            "position_mm": [round(float(x), 6) for x in self.position_mm],
            "quaternion_wxyz": [round(float(x), 9) for x in self.quaternion_wxyz],
        }

    # -- algebra ------------------------------------------------------------------------------
    def __matmul__(self, other: Pose) -> Pose:
        if not isinstance(other, Pose):
            return NotImplemented
        # scipy's apply refuses read-only buffers, hence the copies.
        return Pose(self.position_mm + self.rotation.apply(np.array(other.position_mm)), self.rotation * other.rotation)

    def inverse(self) -> Pose:
        r_inv = self.rotation.inv()
        return Pose(-r_inv.apply(np.array(self.position_mm)), r_inv)

    def apply(self, points_mm: np.ndarray) -> np.ndarray:
        """Map points (3,) or (N, 3) from the pose's child frame into its parent frame (mm)."""
        pts = np.array(points_mm, dtype=float)
        return self.rotation.apply(pts) + self.position_mm

    def isclose(self, other: Pose, tol_mm: float = 1e-6, tol_deg: float = 1e-6) -> bool:
        """Positions within ``tol_mm`` and orientations within ``tol_deg`` of each other."""
        return bool(
            np.linalg.norm(self.position_mm - other.position_mm) <= tol_mm
            and angle_between_deg(self.rotation, other.rotation) <= tol_deg
        )

    def __repr__(self) -> str:
        p = ", ".join(f"{x:.3f}" for x in self.position_mm)
        q = ", ".join(f"{x:.5f}" for x in self.quaternion_wxyz)
        return f"Pose(position_mm=[{p}], quaternion_wxyz=[{q}])"


def angle_between_deg(Ra: Rotation, Rb: Rotation) -> float:
    """The angle (degrees, in [0, 180]) of the rotation taking ``Ra`` to ``Rb``."""
    return float(np.degrees((Ra.inv() * Rb).magnitude()))


def _unit(v: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(v, dtype=float).reshape(3)
    n = float(np.linalg.norm(a))
    if not math.isfinite(n) or n < 1e-12:
        raise ValueError(f"{what} must be a finite non-zero 3-vector, got {v!r}")
    return a / n


def _perpendicular(a: np.ndarray) -> np.ndarray:
    ref = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    c = np.cross(a, ref)
    return c / np.linalg.norm(c)


def _aligning(u: np.ndarray, v: np.ndarray) -> Rotation:
    """The smallest rotation taking unit ``u`` onto unit ``v`` (about u x v)."""
    c = float(np.clip(np.dot(u, v), -1.0, 1.0))
    axis = np.cross(u, v)
    s = float(np.linalg.norm(axis))
    angle = math.atan2(s, c)
    if s < 1e-12:
        if c > 0:
            return Rotation.identity()
        # Antiparallel: any axis perpendicular to u gives a half turn; pick a deterministic one.
        return Rotation.from_rotvec(math.pi * _perpendicular(u))
    return Rotation.from_rotvec(axis / s * angle)


def min_rotation_aligning(
    current: Rotation, axis_local: np.ndarray, target_dir: np.ndarray, allow_flip: bool = False
) -> tuple[Rotation, bool]:
    """The orientation nearest to ``current`` whose local ``axis_local`` points along ``target_dir``.

    Returns ``(rotation, flipped)``: ``rotation`` is the NEW absolute orientation
    ``delta * current``, where ``delta`` is the smallest rotation (about ``axis x target``, in
    the parent frame) that brings ``current.apply(axis_local)`` onto ``target_dir``. With
    ``allow_flip`` the axis may instead be brought onto ``-target_dir`` when that needs a smaller
    turn (a spin axis whose sign the rotor can reverse); ``flipped`` then says so. The change
    itself is ``rotation * current.inv()``; its angle is ``angle_between_deg(current, rotation)``.
    """
    u = _unit(current.apply(_unit(axis_local, "axis_local")), "axis_local")
    v = _unit(target_dir, "target_dir")
    flipped = bool(allow_flip and float(np.dot(u, v)) < 0.0)
    delta = _aligning(u, -v if flipped else v)
    return delta * current, flipped


# -- configuration --------------------------------------------------------------------------------
def _numbers(d: Mapping[str, Any], key: str, n: int, where: str) -> np.ndarray:
    raw = d[key]
    try:
        a = np.asarray(raw, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{where}: {key} = {raw!r}: expected {n} numbers") from None
    if a.shape != (n,):
        raise InputError(f"{where}: {key} = {raw!r}: expected {n} numbers, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise InputError(f"{where}: {key} = {raw!r}: expected {n} finite numbers")
    return a


def pose_from_config(d: Any, where: str) -> Pose:
    """A Pose from a config table ``{"position_mm": [x, y, z]}`` plus exactly one of
    ``"quaternion_wxyz": [w, x, y, z]`` (unit within 1e-3, normalised here) or
    ``"rpy_deg": [roll, pitch, yaw]`` (extrinsic x-y-z, the URDF convention).

    ``where`` names the file and table (e.g. ``"vistad.toml [output.fri] flange_from_tcp"``) and
    starts every InputError message, together with the key, the value and what was expected.
    """
    if not isinstance(d, Mapping):
        raise InputError(f"{where}: {d!r}: expected a table with position_mm and quaternion_wxyz or rpy_deg")
    allowed = {"position_mm", "quaternion_wxyz", "rpy_deg"}
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise InputError(f"{where}: unknown key {unknown[0]!r}: expected one of {sorted(allowed)}")
    if "position_mm" not in d:
        raise InputError(f"{where}: position_mm missing: expected [x, y, z] in mm")
    p = _numbers(d, "position_mm", 3, where)
    has_q, has_rpy = "quaternion_wxyz" in d, "rpy_deg" in d
    if has_q == has_rpy:
        raise InputError(
            f"{where}: {'both' if has_q else 'neither'} of quaternion_wxyz and rpy_deg given: expected exactly one"
        )
    if has_q:
        q = _numbers(d, "quaternion_wxyz", 4, where)
        norm = float(np.linalg.norm(q))
        if abs(norm - 1.0) > QUAT_NORM_TOL:
            raise InputError(
                f"{where}: quaternion_wxyz = {d['quaternion_wxyz']!r} has norm {norm:.6g}: expected a unit "
                f"quaternion (w, x, y, z) within {QUAT_NORM_TOL:g}"
            )
        return Pose(p, Rotation.from_quat(q / norm, scalar_first=True))
    rpy = _numbers(d, "rpy_deg", 3, where)
    return Pose(p, Rotation.from_euler("xyz", rpy, degrees=True))
