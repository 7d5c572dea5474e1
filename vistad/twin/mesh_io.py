"""Reading the twin's source geometry: a lumen mesh, a points CSV or a 3D Slicer markups curve.

Every reader returns millimetres in the **twin frame**, which is the frame the file is written in:

* Meshes (STL, OBJ, PLY, OFF, through trimesh) and CSV points are taken as they are. 3D Slicer
  writes model files in LPS by default, so a mesh exported from Slicer is in LPS.
* A markups curve (``.mrk.json``) declares ``coordinateSystem`` ``LPS`` or ``RAS``; its points are
  converted to **LPS** (RAS -> LPS negates x and y) so that a curve and a mesh exported from the
  same Slicer scene share one frame. ``coordinateUnits`` ``um`` is scaled to mm.

Checks, each an :class:`InputError` naming the file: missing or unreadable file, empty file or
mesh, non-finite coordinates, coordinates that look like metres (bounding box under 1 mm) or
micrometres (over 10 m), a mesh that stays open after trimesh's repair (``fill_holes``,
``fix_normals``). A mesh in several pieces keeps the largest piece and any piece overlapping it
(overlapping shells are one lumen once voxelized); pieces apart from it are dropped with a
``mesh_pieces_dropped`` warning giving their sizes.
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
import warnings as _warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from vistad import jsonio
from vistad.errors import InputError

log = structlog.get_logger(__name__)

MESH_SUFFIXES = (".stl", ".obj", ".ply", ".off")
POINT_SUFFIXES = (".csv", ".txt", ".xyz")
MARKUPS_SUFFIXES = (".mrk.json", ".json")
METRES_BELOW_MM = 1.0          # a vessel whose bounding box is under 1 mm was written in metres
MICROMETRES_ABOVE_MM = 10_000.0


@dataclass(frozen=True)
class GeometryInput:
    """What a reader found: a repaired mesh or an ordered (N, 3) point list, in twin-frame mm."""

    path: Path
    kind: str                                   # "mesh" or "points"
    sha256: str
    mesh: Any = None                            # trimesh.Trimesh when kind == "mesh"
    points_mm: np.ndarray | None = None         # (N, 3) when kind == "points"
    warnings: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)


def load_geometry(path: str | Path) -> GeometryInput:
    """Read a mesh, points CSV or markups curve, chosen by the file name's ending."""
    path = Path(path)
    name = path.name.lower()
    if name.endswith(".mrk.json") or name.endswith(".json"):
        return load_markups_curve(path)
    if name.endswith(POINT_SUFFIXES):
        return load_points_csv(path)
    if name.endswith(MESH_SUFFIXES):
        return load_mesh(path)
    raise InputError(
        f"{path}: unknown geometry file type {path.suffix!r}; expected a mesh "
        f"({', '.join(MESH_SUFFIXES)}), points ({', '.join(POINT_SUFFIXES)}) or a Slicer curve (.mrk.json)"
    )


# -- meshes -------------------------------------------------------------------------------------

def load_mesh(path: str | Path) -> GeometryInput:
    """A watertight lumen mesh in mm (see the module docstring for the checks)."""
    import trimesh

    path = Path(path)
    data = _read_bytes(path)
    warnings: list[str] = []
    # numpy warnings from trimesh on degenerate input (a zero volume divides) are not the user's
    # message: the checks below say what is wrong, naming the file
    with np.errstate(all="ignore"), _warnings.catch_warnings():
        _warnings.simplefilter("ignore", RuntimeWarning)
        try:
            # process=False first: trimesh's processing silently drops NaN vertices, which would
            # turn "non-finite coordinates" into a misleading "not closed"
            loaded = trimesh.load(io.BytesIO(data), file_type=_mesh_type(path), force="mesh", process=False)
        except Exception as e:  # trimesh raises many types for malformed files
            raise InputError(f"{path}: cannot read mesh ({type(e).__name__}: {e}); expected a valid STL/OBJ/PLY file") from None
        if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
            raise InputError(f"{path}: the mesh is empty (no triangles); expected a lumen surface")
        bad = ~np.all(np.isfinite(loaded.vertices), axis=1)
        if bad.any():
            raise InputError(f"{path}: the mesh has non-finite vertex coordinates (NaN or infinite) in {int(bad.sum())} of "
                             f"{len(bad)} vertices (first: vertex {int(np.argmax(bad))}); expected finite coordinates in mm")
        loaded.process()
        mesh = loaded
        _check_units(path, mesh.extents)
        _check_not_degenerate(path, mesh)
        return _finish_mesh(path, data, mesh, warnings)


def _check_not_degenerate(path: Path, mesh) -> None:
    """A lumen is a volume: vertices on one line or one plane, or triangles without area, are a
    broken export (not something repair can fix)."""
    v = np.asarray(mesh.vertices, dtype=float)
    sv = np.linalg.svd(v - v.mean(axis=0), compute_uv=False) if len(v) >= 3 else np.zeros(3)
    sv = np.pad(sv, (0, 3 - len(sv)))
    if sv[1] <= 1e-9 * max(sv[0], 1e-300):
        raise InputError(f"{path}: the mesh is degenerate: all {len(v)} vertices lie on one line; expected a closed lumen surface")
    if sv[2] <= 1e-9 * sv[0]:
        raise InputError(f"{path}: the mesh is degenerate: all {len(v)} vertices lie in one plane (zero volume); expected a closed lumen surface")
    if not float(mesh.area) > 0:
        raise InputError(f"{path}: the mesh is degenerate: its triangles have no area; expected a closed lumen surface")


def _finish_mesh(path: Path, data: bytes, mesh, warnings: list[str]) -> GeometryInput:
    pieces = mesh.split(only_watertight=False)
    n_pieces = len(pieces)
    if n_pieces > 1:
        mesh, dropped = _keep_main_pieces(pieces)
        if dropped:
            sizes = [{"faces": len(p.faces), "area_mm2": round(float(p.area), 2),
                      "extent_mm": [round(float(x), 2) for x in p.extents]} for p in dropped]
            warnings.append(f"{path}: {len(dropped)} of {n_pieces} mesh pieces are apart from the main lumen and were dropped: {sizes}")
            log.warning("mesh_pieces_dropped", file=str(path), kept_faces=len(mesh.faces), dropped=sizes)
    repaired = _make_watertight(path, mesh)
    if repaired:
        warnings.append(f"{path}: mesh repaired ({repaired})")
    if not abs(float(mesh.volume)) > 0:
        raise InputError(f"{path}: the mesh is degenerate: it encloses no volume; expected a closed lumen surface")
    if mesh.volume < 0:
        mesh.invert()
    return GeometryInput(
        path=path,
        kind="mesh",
        sha256=hashlib.sha256(data).hexdigest(),
        mesh=mesh,
        warnings=tuple(warnings),
        details={"faces": len(mesh.faces), "pieces": n_pieces, "repaired": repaired or None,
                 "extent_mm": [round(float(x), 3) for x in mesh.extents], "frame": "as in file"},
    )


def _mesh_type(path: Path) -> str:
    return path.suffix.lower().lstrip(".")


def _keep_main_pieces(pieces: list) -> tuple[Any, list]:
    """Largest piece (by area) plus every piece whose bounding box overlaps the kept set."""
    import trimesh

    order = sorted(range(len(pieces)), key=lambda i: float(pieces[i].area), reverse=True)
    kept = [order[0]]
    lo, hi = pieces[order[0]].bounds
    rest = order[1:]
    grew = True
    while grew:
        grew = False
        for i in list(rest):
            b = pieces[i].bounds
            if np.all(b[0] <= hi) and np.all(b[1] >= lo):
                kept.append(i)
                rest.remove(i)
                lo, hi = np.minimum(lo, b[0]), np.maximum(hi, b[1])
                grew = True
    mesh = trimesh.util.concatenate([pieces[i] for i in kept]) if len(kept) > 1 else pieces[kept[0]]
    return mesh, [pieces[i] for i in rest]


def _make_watertight(path: Path, mesh) -> str:
    """Repair in place with trimesh (fill_holes, fix_normals); '' when nothing was needed."""
    import trimesh

    if mesh.is_watertight and mesh.is_winding_consistent:
        return ""
    before = _open_edges(mesh)
    trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh)
    if not mesh.is_watertight:
        raise InputError(
            f"{path}: the mesh is not closed ({_open_edges(mesh)} open edges after trimesh repair); "
            "expected a watertight lumen surface with capped ends (close it in the segmentation tool)"
        )
    return f"closed {before} open edges with fill_holes, fixed normals"


def _open_edges(mesh) -> int:
    import trimesh

    return len(trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1))


# -- points -------------------------------------------------------------------------------------

def load_points_csv(path: str | Path) -> GeometryInput:
    """Ordered centerline points, one ``x,y,z`` row each (mm); an optional header line.

    A header naming ``x``, ``y`` and ``z`` picks those columns from a wider table; otherwise every
    row must hold exactly three numbers. Commas, semicolons, tabs or spaces separate values.
    """
    path = Path(path)
    data = _read_bytes(path)
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file; expected x,y,z rows") from None
    numbered = [(i, ln) for i, ln in enumerate(text.splitlines(), start=1)
                if ln.strip() and not ln.lstrip().startswith("#")]
    if not numbered:
        raise InputError(f"{path}: no points; expected x,y,z rows in mm")
    delim = _delimiter(numbered[0][1])
    rows = [(i, ln, _split(ln, delim)) for i, ln in numbered]
    cols = (0, 1, 2)
    if not any(_numeric([c]) for c in rows[0][2]):  # a header has no numbers in it
        header = [h.strip().strip('"').lower() for h in rows[0][2]]
        if all(k in header for k in ("x", "y", "z")):
            cols = (header.index("x"), header.index("y"), header.index("z"))
        elif len(header) != 3:
            raise InputError(f"{path}: header {rows[0][1].strip()!r} has no x, y, z columns; expected x,y,z rows")
        rows = rows[1:]
    pts = []
    for lineno, line, row in rows:
        if cols == (0, 1, 2) and len(row) != 3:
            raise InputError(f"{path}: line {lineno} has {len(row)} values ({line.strip()!r}); expected x,y,z")
        try:
            pts.append([float(row[c]) for c in cols])
        except (ValueError, IndexError):
            raise InputError(f"{path}: line {lineno} ({line.strip()!r}) is not three numbers x,y,z") from None
    p = np.asarray(pts, dtype=float)
    return _points_input(path, data, p, {"format": "csv", "frame": "as in file"}, [])


def load_markups_curve(path: str | Path) -> GeometryInput:
    """A 3D Slicer markups file: ``markups[0].controlPoints[].position``, converted to LPS mm."""
    path = Path(path)
    data = _read_bytes(path)
    raw = jsonio.loads(data, source=str(path))
    markups = raw.get("markups") if isinstance(raw, dict) else None
    if not isinstance(markups, list) or not markups or not isinstance(markups[0], dict):
        raise InputError(f"{path}: missing key 'markups' (a non-empty list); expected a Slicer markups file (.mrk.json)")
    mk = markups[0]
    warnings: list[str] = []
    mtype = mk.get("type", "Curve")
    if mtype == "ClosedCurve":
        raise InputError(f"{path}: key 'markups[0].type' = 'ClosedCurve'; expected an open 'Curve' from inlet to outlet")
    if mtype != "Curve":
        warnings.append(f"{path}: markups[0].type is {mtype!r}; its control points are taken in order as a centerline")
    cs = mk.get("coordinateSystem", "LPS")
    if cs not in ("LPS", "RAS"):
        raise InputError(f"{path}: key 'markups[0].coordinateSystem' = {cs!r}, expected 'LPS' or 'RAS'")
    units = mk.get("coordinateUnits", "mm")
    scale = {"mm": 1.0, "um": 1e-3}.get(units)
    if scale is None:
        raise InputError(f"{path}: key 'markups[0].coordinateUnits' = {units!r}, expected 'mm' or 'um'")
    cps = mk.get("controlPoints")
    if not isinstance(cps, list):
        raise InputError(f"{path}: missing key 'markups[0].controlPoints' (a list of points with 'position')")
    pts = []
    for i, cp in enumerate(cps):
        if not isinstance(cp, dict) or "position" not in cp:
            raise InputError(f"{path}: key 'markups[0].controlPoints[{i}]' has no 'position'; expected [x, y, z]")
        if cp.get("positionStatus", "defined") == "undefined":
            continue
        pos = cp["position"]
        if not (isinstance(pos, list) and len(pos) == 3 and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in pos)):
            raise InputError(f"{path}: key 'markups[0].controlPoints[{i}].position' = {pos!r}, expected [x, y, z]")
        pts.append([float(v) for v in pos])
    p = np.asarray(pts, dtype=float).reshape(-1, 3) * scale
    if cs == "RAS":
        p = p * np.array([-1.0, -1.0, 1.0])
    return _points_input(path, data, p, {"format": "mrk.json", "type": mtype, "file_frame": cs, "frame": "LPS",
                                         "units": units}, warnings)


def _points_input(path: Path, data: bytes, p: np.ndarray, details: dict, warnings: list[str]) -> GeometryInput:
    if len(p) < 2:
        raise InputError(f"{path}: {len(p)} point(s); expected at least 2 ordered centerline points")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{path}: points hold NaN or infinite values")
    _check_units(path, p.max(axis=0) - p.min(axis=0))
    details = {**details, "points": len(p)}
    return GeometryInput(path=path, kind="points", sha256=hashlib.sha256(data).hexdigest(), points_mm=p,
                         warnings=tuple(warnings), details=details)


def _delimiter(line: str) -> str | None:
    for d in (",", ";", "\t"):
        if d in line:
            return d
    return None  # whitespace


def _split(line: str, delim: str | None) -> list[str]:
    if delim is None:
        return line.split()
    return [c.strip() for c in next(csv.reader([line], delimiter=delim))]


def _numeric(row: list[str]) -> bool:
    try:
        [float(c) for c in row]
    except ValueError:
        return False
    return True


# -- shared checks ------------------------------------------------------------------------------

def _read_bytes(path: Path) -> bytes:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory; expected a geometry file") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read file ({e.strerror or e})") from None
    if not data.strip():
        raise InputError(f"{path}: the file is empty; expected a lumen mesh or centerline points")
    return data


def _check_units(path: Path, extents: np.ndarray) -> None:
    size = float(np.max(extents))
    if not math.isfinite(size) or size <= 0:
        raise InputError(f"{path}: the geometry has no extent (all points coincide)")
    if size < METRES_BELOW_MM:
        raise InputError(
            f"{path}: bounding box is only {size:.4g} units across, which looks like metres; "
            "scale by 1000 (the twin expects millimetres)"
        )
    if size > MICROMETRES_ABOVE_MM:
        raise InputError(
            f"{path}: bounding box is {size:.4g} units across, which looks like micrometres; "
            "scale by 0.001 (the twin expects millimetres)"
        )
