"""Arm-to-twin calibration: the rigid transform T_base_twin from point pairs (``vistad cell calibrate``).

Frames (millimetres): **twin** (the digital twin, where the plan lives) and **base** (the robot's
``lbr_link_0``). The same physical points (registration fiducials, phantom landmarks) are known
in the twin and touched with a pointer tool in the base frame. The fit is the least-squares
rigid motion ``x_base = R x_twin + t`` (Kabsch / Umeyama without scale; the rotation from
:meth:`scipy.spatial.transform.Rotation.align_vectors` on the centred points). Scale is NOT
fitted: both sides are millimetres, and a fitted scale would hide a wrong tool offset.

Outliers (a mistouched point) are found by leave-one-out: each point's residual against the fit
of all the others. A bad point pulls an all-points fit toward itself and hides part of its own
error (5 mm of error shows as ~4 mm among 8 points); left out, it shows its full error. The
worst point whose leave-one-out residual exceeds ``outlier_mm`` is dropped and the search
repeats. At most a quarter of the points (at least one) may be dropped and at least 4 must stay;
beyond that the points disagree as a whole (a wrong tool offset, a moved phantom) and the
calibration is refused rather than fitted to whichever three agree.

CSV (``PAIRS.csv``), one header line then one row per point::

    name,x_twin,y_twin,z_twin,x_base,y_base,z_base
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from vistad import __version__, jsonio
from vistad.errors import InputError

COLUMNS: tuple[str, ...] = ("name", "x_twin", "y_twin", "z_twin", "x_base", "y_base", "z_base")
MIN_POINTS = 3
MIN_KEPT = 4          # points left after rejecting outliers (3 would leave the fit unchecked)
#: Points whose RMS distance from their best-fit line is below this are collinear (mm): the
#: rotation about that line is then undetermined.
COLLINEAR_MM = 1.0
#: Nearly collinear is refused too: the rotation about the points' common line rests on their
#: root-sum-square distance from it (the lever, sqrt(s2^2 + s3^2) of the centred points), and
#: touch noise turns it by about noise / lever rad, which the RMS does not show (the fit absorbs
#: it). Refused when that is above MAX_ROTATION_SD_DEG at TOUCH_NOISE_MM (lever < ~17 mm).
TOUCH_NOISE_MM = 0.3
MAX_ROTATION_SD_DEG = 1.0
DEFAULT_MAX_RMS_MM = 1.0
DEFAULT_OUTLIER_MM = 2.0


@dataclass(frozen=True)
class Pairs:
    """Validated point pairs: names, twin mm (N, 3), base mm (N, 3)."""

    names: tuple[str, ...]
    twin_mm: np.ndarray
    base_mm: np.ndarray
    source: str = "<pairs>"
    sha256: str = ""


@dataclass(frozen=True)
class RigidFit:
    """``x_base = R @ x_twin + t``; residuals (mm) per used point."""

    rotation: Rotation
    translation_mm: np.ndarray
    residuals_mm: np.ndarray

    @property
    def rms_mm(self) -> float:
        return float(math.sqrt(np.mean(self.residuals_mm ** 2)))

    def apply(self, twin_mm: np.ndarray) -> np.ndarray:
        return self.rotation.apply(np.asarray(twin_mm, dtype=float)) + self.translation_mm


@dataclass(frozen=True)
class Calibration:
    """The outcome of :func:`calibrate`: the fit on the kept points, and who was rejected."""

    fit: RigidFit
    pairs: Pairs
    used: tuple[str, ...]
    rejected: dict[str, float]          # name -> its leave-one-out residual (mm)
    residuals_mm: dict[str, float] = field(default_factory=dict)   # every point vs the final fit

    @property
    def rms_mm(self) -> float:
        return self.fit.rms_mm


# -- reading ------------------------------------------------------------------------------------
def read_pairs(path: str | Path) -> Pairs:
    """Read ``PAIRS.csv``; every problem is one InputError naming the file, the row and the column."""
    path = Path(path)
    data = jsonio.read_bytes(path, "points file")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (expected CSV with columns {','.join(COLUMNS)})") from None
    pairs = parse_pairs(text, str(path))
    return Pairs(pairs.names, pairs.twin_mm, pairs.base_mm, str(path), hashlib.sha256(data).hexdigest())


def parse_pairs(text: str, source: str = "<pairs>") -> Pairs:
    rows = [r for r in csv.reader(io.StringIO(text)) if r and any(c.strip() for c in r) and not r[0].lstrip().startswith("#")]
    if not rows:
        raise InputError(f"{source}: empty; expected a header {','.join(COLUMNS)} and one row per point")
    header = [c.strip() for c in rows[0]]
    if header != list(COLUMNS):
        raise InputError(f"{source}: header {','.join(header)!r}: expected {','.join(COLUMNS)}")
    names: list[str] = []
    twin, base = [], []
    for k, row in enumerate(rows[1:], start=2):
        if len(row) != len(COLUMNS):
            raise InputError(f"{source}: row {k} has {len(row)} columns, expected {len(COLUMNS)} ({','.join(COLUMNS)})")
        name = row[0].strip()
        if not name:
            raise InputError(f"{source}: row {k}: column 'name' is empty")
        if name in names:
            raise InputError(f"{source}: row {k}: name {name!r} is used twice; point names must be unique")
        vals = []
        for col, cell in zip(COLUMNS[1:], row[1:]):
            try:
                v = float(cell)
            except ValueError:
                raise InputError(f"{source}: row {k} ({name}): column '{col}' = {cell.strip()!r}: expected a number (mm)") from None
            if not math.isfinite(v):
                raise InputError(f"{source}: row {k} ({name}): column '{col}' = {cell.strip()!r}: expected a finite number (mm)")
            vals.append(v)
        names.append(name)
        twin.append(vals[:3])
        base.append(vals[3:])
    return Pairs(tuple(names), np.array(twin, dtype=float).reshape(-1, 3), np.array(base, dtype=float).reshape(-1, 3), source)


# -- fitting --------------------------------------------------------------------------------------
def line_spread_mm(points_mm: np.ndarray) -> float:
    """RMS distance (mm) of the points from their best-fit line (0 for collinear points)."""
    P = np.asarray(points_mm, dtype=float)
    if len(P) < 2:
        return 0.0
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return float(math.sqrt(float(np.sum(s[1:] ** 2)) / len(P)))


def lever_mm(points_mm: np.ndarray) -> float:
    """Root-sum-square distance (mm) of the points from their best-fit line: what holds the
    rotation about that line (the weakest axis of the fit)."""
    P = np.asarray(points_mm, dtype=float)
    if len(P) < 2:
        return 0.0
    s = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    return float(math.sqrt(float(np.sum(s[1:] ** 2))))


def _check_conditioning(P: np.ndarray, side: str, src: str, what: str = "points") -> None:
    lever = lever_mm(P)
    sd_deg = math.degrees(TOUCH_NOISE_MM / lever) if lever > 0.0 else math.inf
    if sd_deg > MAX_ROTATION_SD_DEG:
        raise InputError(
            f"{src}: the {side} {what} are nearly collinear ({lever:.1f} mm root-sum-square off their common "
            f"line): the rotation about that line would be uncertain by ~{min(sd_deg, 180.0):.1f} deg (1 sigma at "
            f"{TOUCH_NOISE_MM:g} mm touch noise; limit {MAX_ROTATION_SD_DEG:g} deg); touch points farther off the line")


def fit_rigid(twin_mm: np.ndarray, base_mm: np.ndarray) -> RigidFit:
    """Least-squares rigid motion (no scale) taking ``twin_mm`` onto ``base_mm`` (both (N, 3), N >= 3)."""
    A = np.asarray(twin_mm, dtype=float)
    B = np.asarray(base_mm, dtype=float)
    ca, cb = A.mean(axis=0), B.mean(axis=0)
    # align_vectors(a, b) finds R with a ~ R b: here base ~ R twin (Kabsch, proper rotation)
    R, _ = Rotation.align_vectors(B - cb, A - ca)
    t = cb - R.apply(ca)
    res = np.linalg.norm(R.apply(A) + t - B, axis=1)
    return RigidFit(R, t, res)


def calibrate(pairs: Pairs, outlier_mm: float = DEFAULT_OUTLIER_MM) -> Calibration:
    """Fit T_base_twin with leave-one-out outlier rejection (module docstring).

    Raises InputError when there are fewer than 3 points or they (or the kept ones) are collinear
    or nearly so (the rotation about their common line uncertain by more than MAX_ROTATION_SD_DEG).
    """
    n = len(pairs.names)
    src = pairs.source
    if n < MIN_POINTS:
        raise InputError(f"{src}: {n} point(s): expected at least {MIN_POINTS} pairs not on one line")
    for side, P in (("twin", pairs.twin_mm), ("base", pairs.base_mm)):
        spread = line_spread_mm(P)
        if spread < COLLINEAR_MM:
            raise InputError(
                f"{src}: the {side} points are collinear (RMS {spread:.3f} mm off their common line, "
                f"below {COLLINEAR_MM:g} mm): the rotation about that line is undetermined; touch a point off the line")
        _check_conditioning(P, side, src)
    keep = list(range(n))
    rejected: dict[str, float] = {}
    # outliers are a mistouched point or two, never the majority: at most a quarter of the points
    # (at least one) are rejected, and at least MIN_KEPT stay so that the RMS still checks the
    # fit; when more look wrong the points disagree as a whole (a wrong tool offset, the phantom
    # moved): refused, because stripping them down to a self-consistent three gives a fit with a
    # small RMS that can be millimetres wrong
    max_rejected = max(1, n // 4)
    while len(keep) > MIN_POINTS:
        loo = []
        for j in keep:
            others = [i for i in keep if i != j]
            if line_spread_mm(pairs.twin_mm[others]) < COLLINEAR_MM:
                loo.append(0.0)   # this point alone lifts the set off a line: it cannot be judged
                continue
            f = fit_rigid(pairs.twin_mm[others], pairs.base_mm[others])
            loo.append(float(np.linalg.norm(f.apply(pairs.twin_mm[j]) - pairs.base_mm[j])))
        worst = int(np.argmax(loo))
        if loo[worst] <= outlier_mm:
            break
        off = [f"{pairs.names[keep[k]]} ({loo[k]:.1f} mm)" for k in np.argsort(loo)[::-1] if loo[k] > outlier_mm]
        if len(keep) - 1 < MIN_KEPT:
            raise InputError(
                f"{src}: {', '.join(off)} off the fit of the others by more than --outlier-mm {outlier_mm:g}, and with "
                f"{len(keep)} points left none can be rejected safely (at least {MIN_KEPT} must stay to check the fit): "
                "touch more points or re-touch these")
        if len(rejected) >= max_rejected:
            raise InputError(
                f"{src}: the points disagree as a whole: after rejecting {', '.join(rejected)} still {', '.join(off)} "
                f"off the fit of the others by more than --outlier-mm {outlier_mm:g} (at most {max_rejected} of {n} "
                "may be outliers): check [cell] pointer_tip_mm, that the phantom did not move and the twin coordinates; re-touch")
        j = keep.pop(worst)
        rejected[pairs.names[j]] = loo[worst]
    if rejected:
        _check_conditioning(pairs.twin_mm[keep], "twin", src, f"points left after rejecting {', '.join(rejected)}")
    fit = fit_rigid(pairs.twin_mm[keep], pairs.base_mm[keep])
    all_res = np.linalg.norm(fit.apply(pairs.twin_mm) - pairs.base_mm, axis=1)
    return Calibration(fit, pairs, tuple(pairs.names[i] for i in keep), rejected,
                       {name: float(r) for name, r in zip(pairs.names, all_res)})


# -- the cell file ----------------------------------------------------------------------------------
def cell_json(cal: Calibration, max_rms_mm: float, outlier_mm: float) -> dict[str, Any]:
    """The CELL.json object (strict JSON: finite numbers only)."""
    q = cal.fit.rotation.as_quat(scalar_first=True)
    if q[0] < 0:
        q = -q   # one sign for one rotation: w >= 0
    return {
        "base_from_twin": {
            "position_mm": [round(float(x), 4) for x in cal.fit.translation_mm],
            "quaternion_wxyz": [round(float(x), 9) for x in q],
        },
        "rms_mm": round(cal.rms_mm, 4),
        "max_residual_mm": round(max(cal.residuals_mm[n] for n in cal.used), 4),
        "n_points": len(cal.used),
        "residuals_mm": {name: round(r, 4) for name, r in cal.residuals_mm.items()},
        "used": list(cal.used),
        "rejected": {name: round(r, 4) for name, r in cal.rejected.items()},
        "provenance": {
            "tool": "vistad cell calibrate",
            "vistad_version": __version__,
            "created_utc": datetime.now(timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "points_file": cal.pairs.source,
            "points_sha256": cal.pairs.sha256,
            "method": "rigid least squares (Kabsch, no scale), leave-one-out outlier rejection",
            "max_rms_mm": max_rms_mm,
            "outlier_mm": outlier_mm,
        },
    }


def write_atomic(path: str | Path, text: str, what: str = "output file") -> None:
    """Write ``text`` so that ``path`` is either the old file or the complete new one
    (:func:`vistad.jsonio.write_text`: temp file, fsync, rename)."""
    jsonio.write_text(path, text, what)
