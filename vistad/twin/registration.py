"""Registration: fit the projection Pi (twin mm -> image px) from fiducial pairs.

Fiducials file (JSON)::

    {
      "image_size": [1024, 1024],        # [width, height] px of the image the points were read from
      "sid_mm": 1000,                    # source-image distance (perspective model)
      "pixel_pitch_mm": 0.28,            # detector pixel pitch (perspective model)
      "model": "perspective",            # or "affine" (optional, default "perspective")
      "points": [                        # at least 4, not collinear, no duplicates
        {"name": "F1", "twin_mm": [x, y, z], "image_px": [u, v]},
        ...
      ]
    }

``twin_mm`` is in the twin frame (mm); ``image_px`` in the image frame (u right, v down, (0, 0)
at the centre of the top-left pixel).

* **perspective**: ``K = c_arm_intrinsics(sid_mm, pixel_pitch_mm, image_size)`` (principal point
  at the image centre) and the pose (R, t) from OpenCV's ``solvePnP``: seeded by both SQPnP and
  EPnP (the better seed wins), refined by ``SOLVEPNP_ITERATIVE`` and ``solvePnPRefineLM``.
  Coplanar fiducials are fine.
* **affine**: ``u = A [X; 1]`` by linear least squares (2 x 4 A). When the fiducials are coplanar
  the out-of-plane column is unobservable; the fit then assumes the beam along the plane's
  normal (``A n = 0``) and says so in ``note``.

The result is written as DESIGN.md's registration JSON plus ``rms_px`` (reprojection RMS over
the fiducials), ``rms_mm`` (each residual times the object-plane pixel size at its fiducial),
``max_px``, ``n_fiducials``, ``residuals_px`` (per name) and ``provenance``. Bad input raises
:class:`~vistad.errors.InputError` naming the file, the key and what was expected.
"""

from __future__ import annotations

import dataclasses
import hashlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

import vistad
from vistad import jsonio
from vistad.errors import InputError
from vistad.twin.projection import AffineProjection, PerspectiveProjection, c_arm_intrinsics

MODELS = ("perspective", "affine")
MIN_FIDUCIALS = 4


@dataclass(frozen=True)
class Fiducials:
    """Validated fiducial pairs: names, twin mm (N, 3), image px (N, 2), C-arm geometry."""

    names: tuple[str, ...]
    twin_mm: np.ndarray
    image_px: np.ndarray
    image_size: tuple[int, int]
    sid_mm: float | None = None
    pixel_pitch_mm: float | None = None
    model: str = "perspective"
    source: str = "<fiducials>"
    sha256: str | None = None

    def to_json(self) -> dict[str, Any]:
        return fiducials_json(self.names, self.twin_mm, self.image_px, self.image_size, self.sid_mm, self.pixel_pitch_mm, self.model)


@dataclass(frozen=True)
class Registration:
    """A fitted projection and its errors over the fiducials."""

    projection: PerspectiveProjection | AffineProjection
    names: tuple[str, ...]
    residuals_px: np.ndarray          # (N,) reprojection error per fiducial
    residuals_mm: np.ndarray          # (N,) the same at the object plane
    param_cov: np.ndarray | None      # pose (rvec, tvec) or A-row covariance, for predictions
    method: str
    note: str = ""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def n_fiducials(self) -> int:
        return int(len(self.residuals_px))

    @property
    def rms_px(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_px**2)))

    @property
    def rms_mm(self) -> float:
        return float(np.sqrt(np.mean(self.residuals_mm**2)))

    @property
    def max_px(self) -> float:
        return float(np.max(self.residuals_px))

    def to_json(self, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
        out = self.projection.to_json()
        out.update(
            rms_px=round(self.rms_px, 4),
            rms_mm=round(self.rms_mm, 5),
            max_px=round(self.max_px, 4),
            n_fiducials=self.n_fiducials,
            residuals_px={n: round(float(r), 4) for n, r in zip(self.names, self.residuals_px)},
        )
        if self.note:
            out["note"] = self.note
        out.update(self.extra)
        out["provenance"] = {"method": self.method, "vistad_version": vistad.__version__, **(provenance or {})}
        return out

    def predicted_error_px(self, points_mm: np.ndarray) -> np.ndarray | None:
        """1-sigma RMS image error (px) of Pi at twin points, propagated from the fit's
        covariance (residual variance times (J^T J)^-1). None when the fit has no spare
        degrees of freedom to estimate the noise."""
        if self.param_cov is None:
            return None
        X = np.asarray(points_mm, dtype=float).reshape(-1, 3)
        P = self.projection
        if isinstance(P, PerspectiveProjection):
            rvec, _ = cv2.Rodrigues(P.R)
            _, J = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, P.t.reshape(3, 1), P.K, None)
            J = J[:, :6].reshape(-1, 2, 6)
            cov_uv = np.einsum("nij,jk,nlk->nil", J, self.param_cov, J)
        else:
            Xh = np.hstack([X, np.ones((len(X), 1))])
            v = np.einsum("ni,ij,nj->n", Xh, self.param_cov, Xh)  # per image axis
            cov_uv = v[:, None, None] * np.eye(2)[None]
        return np.sqrt(np.maximum(0.0, np.trace(cov_uv, axis1=1, axis2=2)))


# -- fiducials file ----------------------------------------------------------------------------

def fiducials_json(names, twin_mm, image_px, image_size, sid_mm=None, pixel_pitch_mm=None, model="perspective") -> dict[str, Any]:
    """The fiducials-file object for these pairs (the inverse of :func:`fiducials_from_json`)."""
    out: dict[str, Any] = {"image_size": [int(image_size[0]), int(image_size[1])], "model": model}
    if sid_mm is not None:
        out["sid_mm"] = float(sid_mm)
    if pixel_pitch_mm is not None:
        out["pixel_pitch_mm"] = float(pixel_pitch_mm)
    out["points"] = [
        {"name": str(n), "twin_mm": [round(float(x), 5) for x in X], "image_px": [round(float(x), 4) for x in u]}
        for n, X, u in zip(names, np.asarray(twin_mm, float), np.asarray(image_px, float))
    ]
    return out


def load_fiducials(path: str | Path) -> Fiducials:
    path = Path(path)
    data = jsonio.read_bytes(path, "fiducials file")
    fid = fiducials_from_json(jsonio.loads(data, source=str(path)), source=str(path))
    return dataclasses.replace(fid, sha256=hashlib.sha256(data).hexdigest())


def fiducials_from_json(raw: Any, source: str = "<fiducials>") -> Fiducials:
    n = jsonio.Node(raw, source).expect_object("a JSON object with 'image_size' and 'points' (a fiducials file)")
    size = n.sequence("image_size")
    if len(size) != 2 or not all(isinstance(x, int) and not isinstance(x, bool) and x > 0 for x in size):
        raise InputError(f"{source}: key 'image_size' = {size!r}, expected [width, height] as two positive integers")
    model = n.string("model", "perspective", choices=MODELS)
    sid = n.number("sid_mm", None, allow_null=True, positive=True, unit="of millimetres")
    pitch = n.number("pixel_pitch_mm", None, allow_null=True, positive=True, unit="of millimetres")
    names: list[str] = []
    X, U = [], []
    for i, p in enumerate(n.items("points")):
        name = p.value["name"] if "name" in p.value else f"#{i}"
        if not isinstance(name, (str, int)) or isinstance(name, bool):
            raise InputError(f"{source}: key '{p.key_path('name')}' = {name!r}, expected a string")
        name = str(name)
        if name in names:
            raise InputError(f"{source}: key '{p.key_path('name')}' = {name!r} is used twice; fiducial names must be unique")
        names.append(name)
        X.append(p.array("twin_mm", (3,), expected="[x, y, z] (3 numbers, mm)"))
        U.append(p.array("image_px", (2,), expected="[u, v] (2 numbers, px)"))
    if len(names) < MIN_FIDUCIALS:
        raise InputError(f"{source}: key 'points' has {len(names)} fiducials, expected at least {MIN_FIDUCIALS}")
    X_ = np.array(X)
    U_ = np.array(U)
    w, h = size
    for name, u in zip(names, U_):
        if not (-0.5 <= u[0] <= w - 0.5 and -0.5 <= u[1] <= h - 0.5):
            raise InputError(
                f"{source}: fiducial {name!r} image_px {u.tolist()} lies outside image_size [{w}, {h}]; "
                "expected pixels inside the image the points were read from"
            )
    _check_geometry(names, X_, U_, source)
    return Fiducials(tuple(names), X_, U_, (int(w), int(h)), sid, pitch, model, source)


def _check_geometry(names: list[str], X: np.ndarray, U: np.ndarray, source: str) -> None:
    n = len(X)
    scale = max(1e-9, float(np.ptp(X, axis=0).max()))
    for i in range(n):
        for j in range(i + 1, n):
            if np.linalg.norm(X[i] - X[j]) < 1e-6 * scale + 1e-9:
                raise InputError(f"{source}: fiducials {names[i]!r} and {names[j]!r} have the same twin_mm {X[i].tolist()}; expected distinct points")
            if np.linalg.norm(U[i] - U[j]) < 1e-3:
                raise InputError(f"{source}: fiducials {names[i]!r} and {names[j]!r} have the same image_px {U[i].tolist()}; expected distinct points")
    sv = np.linalg.svd(X - X.mean(axis=0), compute_uv=False)
    if sv[1] < 1e-3 * sv[0]:
        raise InputError(f"{source}: the fiducials' twin_mm points are collinear; expected at least 3 points not on one line")
    su = np.linalg.svd(U - U.mean(axis=0), compute_uv=False)
    if su[1] < 1e-3 * su[0]:
        raise InputError(f"{source}: the fiducials' image_px points are collinear; expected at least 3 points not on one line")


# -- fitting -----------------------------------------------------------------------------------

def register_fiducials(fid: Fiducials, model: str | None = None) -> Registration:
    """Fit the model named (or the file's ``model``) to validated fiducials."""
    model = model or fid.model
    if model == "perspective":
        if fid.sid_mm is None or fid.pixel_pitch_mm is None:
            missing = "sid_mm" if fid.sid_mm is None else "pixel_pitch_mm"
            raise InputError(f"{fid.source}: missing key '{missing}' (the perspective model needs sid_mm and pixel_pitch_mm)")
        K = c_arm_intrinsics(fid.sid_mm, fid.pixel_pitch_mm, fid.image_size)
        return fit_perspective(fid.twin_mm, fid.image_px, K, fid.image_size, names=fid.names, source=fid.source)
    if model == "affine":
        return fit_affine(fid.twin_mm, fid.image_px, fid.image_size, names=fid.names, source=fid.source)
    raise InputError(f"{fid.source}: model {model!r}, expected one of: {', '.join(MODELS)}")


def fit_perspective(twin_mm: np.ndarray, image_px: np.ndarray, K: np.ndarray, image_size: tuple[int, int],
                    names: tuple[str, ...] | None = None, source: str = "<fiducials>") -> Registration:
    """The C-arm pose (R, t) for known intrinsics K from >= 4 pairs (solvePnP, see module doc)."""
    X = np.ascontiguousarray(np.asarray(twin_mm, dtype=np.float64).reshape(-1, 3))
    U = np.ascontiguousarray(np.asarray(image_px, dtype=np.float64).reshape(-1, 2))
    names = names or tuple(f"#{i}" for i in range(len(X)))
    if len(X) < MIN_FIDUCIALS:
        raise InputError(f"{source}: {len(X)} fiducials, expected at least {MIN_FIDUCIALS}")
    K = np.asarray(K, dtype=np.float64)
    best = None
    for flag, label in ((cv2.SOLVEPNP_SQPNP, "SQPnP"), (cv2.SOLVEPNP_EPNP, "EPnP")):
        try:
            ok, rvec, tvec = cv2.solvePnP(X, U, K, None, flags=flag)
        except cv2.error:
            continue
        if not ok or not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(tvec))):
            continue
        err = _pnp_rms(X, U, rvec, tvec, K)
        if best is None or err < best[0]:
            best = (err, rvec, tvec, label)
    if best is None:
        raise InputError(f"{source}: solvePnP found no pose for these fiducials; check the point correspondences")
    _, rvec, tvec, seed = best
    ok, rvec, tvec = cv2.solvePnP(X, U, K, None, rvec=rvec.copy(), tvec=tvec.copy(), useExtrinsicGuess=True, flags=cv2.SOLVEPNP_ITERATIVE)
    rvec, tvec = cv2.solvePnPRefineLM(X, U, K, None, rvec, tvec)
    R, _ = cv2.Rodrigues(rvec)
    t = tvec.reshape(3)
    err_orth = float(np.abs(R @ R.T - np.eye(3)).max())
    if not np.all(np.isfinite(R)) or err_orth > 1e-6 or np.linalg.det(R) < 0:
        raise InputError(f"{source}: the fitted R is not a rotation (|R R^T - I| = {err_orth:.2e}); check the fiducials")
    P = PerspectiveProjection(K=K, R=R, t=t, image_size=(int(image_size[0]), int(image_size[1])))
    depth = P.depth_mm(X)
    if np.any(depth <= 0):
        bad = names[int(np.argmin(depth))]
        raise InputError(f"{source}: the fit puts fiducial {bad!r} behind the X-ray source; check the point correspondences")
    res = np.linalg.norm(P.project(X) - U, axis=1)
    mmpp = depth / (0.5 * (K[0, 0] + K[1, 1]))
    dof = 2 * len(X) - 6
    cov = None
    if dof > 0:
        _, J = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tvec, K, None)
        J = J[:, :6]
        sigma2 = float(np.sum(res**2)) / dof
        try:
            cov = sigma2 * np.linalg.inv(J.T @ J)
        except np.linalg.LinAlgError:
            cov = None
    return Registration(P, tuple(names), res, res * mmpp, cov, method=f"solvePnP {seed} seed + ITERATIVE + RefineLM")


def fit_affine(twin_mm: np.ndarray, image_px: np.ndarray, image_size: tuple[int, int],
               names: tuple[str, ...] | None = None, source: str = "<fiducials>") -> Registration:
    """Least-squares 2 x 4 A with u = A [X; 1] from >= 4 pairs (see module doc for coplanar)."""
    X = np.asarray(twin_mm, dtype=float).reshape(-1, 3)
    U = np.asarray(image_px, dtype=float).reshape(-1, 2)
    names = names or tuple(f"#{i}" for i in range(len(X)))
    if len(X) < MIN_FIDUCIALS:
        raise InputError(f"{source}: {len(X)} fiducials, expected at least {MIN_FIDUCIALS}")
    mu = X.mean(axis=0)
    _, sv, Vt = np.linalg.svd(X - mu)
    note = ""
    if sv[2] < 1e-3 * sv[0]:
        # coplanar: fit inside the plane, beam along its normal (A n = 0)
        E = Vt[:2]                                   # (2, 3) in-plane basis
        Q = np.hstack([(X - mu) @ E.T, np.ones((len(X), 1))])
        B, *_ = np.linalg.lstsq(Q, U, rcond=None)    # (3, 2)
        A3 = B[:2].T @ E
        A = np.hstack([A3, (B[2] - A3 @ mu)[:, None]])
        note = "fiducials coplanar: the beam is assumed along the plane normal"
        design = Q
        # map the in-plane parameter covariance back to [X; 1] coordinates
        T = np.zeros((3, 4))
        T[:2, :3] = E
        T[:2, 3] = -E @ mu
        T[2, 3] = 1.0
    else:
        design = np.hstack([X, np.ones((len(X), 1))])
        At, *_ = np.linalg.lstsq(design, U, rcond=None)
        A = At.T
        T = np.eye(4)
    if not np.all(np.isfinite(A)):
        raise InputError(f"{source}: the affine fit is not finite; check the fiducials")
    if abs(np.linalg.det(A[:, :3] @ A[:, :3].T)) < 1e-12:
        raise InputError(f"{source}: the affine fit is degenerate (rank < 2); check the fiducials")
    P = AffineProjection(A=A, image_size=(int(image_size[0]), int(image_size[1])))
    res = np.linalg.norm(P.project(X) - U, axis=1)
    dof = 2 * (len(X) - design.shape[1])
    cov = None
    if dof > 0:
        sigma2 = float(np.sum(res**2)) / dof
        cov = sigma2 * (T.T @ np.linalg.inv(design.T @ design) @ T)
    return Registration(P, tuple(names), res, res * P.mm_per_px(), cov, method="affine least squares", note=note)


def _pnp_rms(X: np.ndarray, U: np.ndarray, rvec: np.ndarray, tvec: np.ndarray, K: np.ndarray) -> float:
    proj, _ = cv2.projectPoints(X.reshape(-1, 1, 3), rvec, tvec, K, None)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - U) ** 2, axis=1))))


def write_registration(path: str | Path, reg: Registration, provenance: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write the registration JSON atomically; returns the object written."""
    obj = reg.to_json(provenance)
    jsonio.write_json(path, obj, what="registration file")
    return obj


def fiducials_provenance(fid: Fiducials) -> dict[str, Any]:
    out: dict[str, Any] = {"fiducials_file": fid.source}
    if fid.sha256:
        out["fiducials_sha256"] = fid.sha256
    if fid.sid_mm is not None:
        out["sid_mm"] = fid.sid_mm
    if fid.pixel_pitch_mm is not None:
        out["pixel_pitch_mm"] = fid.pixel_pitch_mm
    return out
