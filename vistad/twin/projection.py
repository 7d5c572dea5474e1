"""Projection operators Pi: twin millimetres -> image pixels (the registration).

Two models (DESIGN.md, "Registration file"):

* ``perspective``: a C-arm is a cone-beam projection from the X-ray source onto the detector,
  ``u ~ K (R X + t)`` with ``X`` in twin mm, ``R``/``t`` taking twin to the source (camera)
  frame (mm; +z from the source toward the detector) and ``K`` the 3x3 intrinsics in pixels.
* ``affine``: ``u = A [X; 1]`` with ``A`` 2x4 (pixels per mm and offset): a far-source or
  pre-calibrated approximation.

Pixel convention: u right, v down, (0, 0) at the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from vistad import jsonio
from vistad.errors import InputError

MODELS = ("perspective", "affine")


@runtime_checkable
class Projection(Protocol):
    model: str
    image_size: tuple[int, int]  # (width, height) px

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        """(N, 3) twin mm -> (N, 2) pixels [u, v]; a (3,) point gives (2,)."""
        ...

    def jacobian(self, point_mm: np.ndarray) -> np.ndarray:
        """d(u, v)/dX at one twin point: (2, 3) pixels per mm."""
        ...

    def mm_per_px(self, point_mm: np.ndarray | None = None) -> float:
        """Object-plane size of one pixel at a twin point (mm/px); at the twin origin if None."""
        ...

    def to_json(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class PerspectiveProjection:
    K: np.ndarray  # (3, 3)
    R: np.ndarray  # (3, 3) rotation, twin -> source frame
    t: np.ndarray  # (3,) mm
    image_size: tuple[int, int]
    model: str = "perspective"

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        X = np.asarray(points_mm, dtype=float)
        one = X.ndim == 1
        Xc = X.reshape(-1, 3) @ self.R.T + self.t
        uvw = Xc @ self.K.T
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = uvw[:, :2] / uvw[:, 2:3]
        return uv[0] if one else uv

    def depth_mm(self, points_mm: np.ndarray) -> np.ndarray:
        """Distance along the source axis (source frame z) of each point."""
        X = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        return (X @ self.R.T + self.t)[:, 2]

    def jacobian(self, point_mm: np.ndarray) -> np.ndarray:
        Xc = self.R @ np.asarray(point_mm, dtype=float).reshape(3) + self.t
        x, y, z = Xc
        fx, s, cx = self.K[0]
        _, fy, cy = self.K[1]
        # d(u,v)/dXc for u = (fx x + s y)/z + cx, v = fy y / z + cy
        J = np.array([[fx / z, s / z, -(fx * x + s * y) / z**2], [0.0, fy / z, -fy * y / z**2]])
        return J @ self.R

    def mm_per_px(self, point_mm: np.ndarray | None = None) -> float:
        p = np.zeros(3) if point_mm is None else np.asarray(point_mm, dtype=float)
        z = float(self.depth_mm(p)[0])
        f = 0.5 * (self.K[0, 0] + self.K[1, 1])
        return z / f

    @property
    def source_position_mm(self) -> np.ndarray:
        """The X-ray source (camera centre) in twin mm."""
        return -self.R.T @ self.t

    def to_json(self) -> dict[str, Any]:
        return {
            "model": "perspective",
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "K": [[round(float(x), 8) for x in row] for row in self.K],
            "R": [[round(float(x), 12) for x in row] for row in self.R],
            "t": [round(float(x), 6) for x in self.t],
        }


@dataclass(frozen=True)
class AffineProjection:
    A: np.ndarray  # (2, 4)
    image_size: tuple[int, int]
    model: str = "affine"

    def project(self, points_mm: np.ndarray) -> np.ndarray:
        X = np.asarray(points_mm, dtype=float)
        one = X.ndim == 1
        uv = X.reshape(-1, 3) @ self.A[:, :3].T + self.A[:, 3]
        return uv[0] if one else uv

    def jacobian(self, point_mm: np.ndarray) -> np.ndarray:
        return self.A[:, :3].copy()

    def mm_per_px(self, point_mm: np.ndarray | None = None) -> float:
        # the mean scale of the two image axes
        sx = float(np.linalg.norm(self.A[0, :3]))
        sy = float(np.linalg.norm(self.A[1, :3]))
        return 2.0 / (sx + sy)

    def to_json(self) -> dict[str, Any]:
        return {
            "model": "affine",
            "image_size": [int(self.image_size[0]), int(self.image_size[1])],
            "A": [[round(float(x), 10) for x in row] for row in self.A],
        }


def projection_from_json(raw: Any, source: str = "<registration>") -> PerspectiveProjection | AffineProjection:
    """Validate a registration object and build its projection (clear errors, never a traceback)."""
    n = jsonio.Node(raw, source).expect_object("a JSON object with 'model' and 'image_size' (a registration)")
    model = n.string("model", choices=MODELS)
    size = n.array("image_size", (2,), expected="[width, height] as two positive integers")
    if np.any(size <= 0) or np.any(size != np.round(size)):
        raise InputError(f"{source}: key 'image_size' = {raw.get('image_size')!r}, expected [width, height] as two positive integers")
    image_size = (int(size[0]), int(size[1]))
    if model == "perspective":
        K = n.array("K", (3, 3), expected="a 3x3 intrinsics matrix")
        R = n.array("R", (3, 3), expected="a 3x3 rotation matrix")
        t = n.array("t", (3,), expected="[x, y, z] (3 numbers, mm)")
        err = float(np.abs(R @ R.T - np.eye(3)).max())
        if err > 1e-6 or np.linalg.det(R) < 0:
            raise InputError(
                f"{source}: key 'R' is not a rotation matrix (|R R^T - I| = {err:.2e}, det = {np.linalg.det(R):.4f}); "
                "expected an orthonormal 3x3 matrix with determinant +1"
            )
        if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[1:, 0] != 0) or K[2, 1] != 0:
            raise InputError(f"{source}: key 'K' must be upper triangular with positive focal lengths and K[2][2] = 1")
        return PerspectiveProjection(K=K, R=R, t=t, image_size=image_size)
    A = n.array("A", (2, 4), expected="a 2x4 matrix")
    if abs(np.linalg.det(A[:, :3] @ A[:, :3].T)) < 1e-12:
        raise InputError(f"{source}: key 'A' is degenerate (its 2x3 part has rank < 2)")
    return AffineProjection(A=A, image_size=image_size)


def load_registration(path: str | Path, twin: Any = None) -> PerspectiveProjection | AffineProjection:
    """Read and validate a registration file; with ``twin`` (a :class:`~vistad.twin.model.Twin`)
    also check that it puts the whole twin in front of the X-ray source (:func:`check_in_front`)."""
    path = Path(path)
    projection = projection_from_json(jsonio.read_json(path, "registration file"), source=str(path))
    if twin is not None:
        check_in_front(projection, twin.centerline_mm, str(path), "the twin's centerline")
    return projection


def check_in_front(projection: Projection, points_mm: np.ndarray, source: str, what: str = "the twin") -> None:
    """A perspective registration must put every point of ``what`` in front of the X-ray source
    (positive depth); otherwise it is the wrong file or a flipped pose. One line naming ``source``."""
    if not isinstance(projection, PerspectiveProjection):
        return
    depth = projection.depth_mm(np.asarray(points_mm, dtype=float).reshape(-1, 3))
    behind = int(np.count_nonzero(depth <= 0))
    if behind:
        raise InputError(
            f"{source}: the registration puts {behind} of {len(depth)} points of {what} behind the X-ray source "
            f"(depth {float(depth.min()):.1f} mm); expected a registration of this twin (check the file, and R/t's sign)"
        )


def registration_meta(path: str | Path) -> dict[str, Any]:
    """The optional fields a registration file may carry beside the model (e.g. ``rms_px``)."""
    try:
        raw = jsonio.read_json(path, "registration file")
    except InputError:
        return {}
    return {k: v for k, v in raw.items() if k not in ("model", "image_size", "K", "R", "t", "A")} if isinstance(raw, dict) else {}


def look_at_rotation(source_mm: np.ndarray, target_mm: np.ndarray, up: np.ndarray = np.array([0.0, 1.0, 0.0])) -> np.ndarray:
    """R (twin -> source frame) for a source at ``source_mm`` looking at ``target_mm``.

    Source frame: +z toward the target (the detector), +x = z × (-up), +y = z × x (so +y, the
    image's v, points along the component of ``up`` perpendicular to the beam).
    """
    z = np.asarray(target_mm, float) - np.asarray(source_mm, float)
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    x = np.cross(z, -up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.vstack([x, y, z])


def c_arm_intrinsics(sid_mm: float, pixel_pitch_mm: float, image_size: tuple[int, int]) -> np.ndarray:
    """K for a flat detector ``sid_mm`` from the source with square pixels of ``pixel_pitch_mm``,
    principal point at the image centre."""
    if not (math.isfinite(sid_mm) and sid_mm > 0 and math.isfinite(pixel_pitch_mm) and pixel_pitch_mm > 0):
        raise InputError(f"C-arm geometry: source-image distance {sid_mm!r} mm and pixel pitch {pixel_pitch_mm!r} mm must be positive")
    f = sid_mm / pixel_pitch_mm
    w, h = image_size
    return np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
