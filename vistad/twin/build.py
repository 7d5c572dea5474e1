"""Building a digital twin: geometry file -> centerline -> milestones -> actuator milestones.

``build_twin(path)`` reads a lumen mesh (STL/OBJ/PLY), a points CSV or a Slicer curve, computes
the centerline (:mod:`vistad.twin.centerline`), chooses the milestone spacing with the VISTA rule
at 95 % retention unless told otherwise (:mod:`vistad.twin.spacing`), places milestones at
s_i = i Δ from the inlet (plus one at the end when the tail exceeds Δ/2), their tangents
t_i = (m_i - m_{i-1})/|.| and the magnet poses (:mod:`vistad.twin.actuator`). The returned
:class:`~vistad.twin.model.Twin` carries its provenance (source file, sha256, parameters,
vistad version, pitch, spacing rule, warnings); save it with ``Twin.save`` (atomic).

``twin_from_points`` / ``twin_from_mesh`` build the same from in-memory geometry (tests, the
simulated bench).
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import structlog

import vistad
from vistad.errors import InputError
from vistad.progress import stage
from vistad.twin import spacing as spacing_rule
from vistad.twin.actuator import ActuatorOptions, actuator_milestones
from vistad.twin.centerline import (
    Centerline,
    centerline_from_mesh,
    centerline_from_points,
)
from vistad.twin.mesh_io import load_geometry
from vistad.twin.model import Twin, milestone_tangents

log = structlog.get_logger(__name__)


def build_twin(
    path: str | Path,
    *,
    spacing_mm: float | None = None,
    retention: float | None = None,
    pitch_mm: float | None = None,
    inlet_mm: Sequence[float] | None = None,
    magnet_distance_mm: float = 90.0,
    approach: Sequence[float] = (0.0, 0.0, 1.0),
    lead_mm: float = 0.0,
    spacing_model: str = "comsol",
    approach_mode: str = "fixed",
    smoothing_mm: float = 0.0,
    adaptive: bool | None = None,
) -> Twin:
    """Build a twin from a geometry file (mm). ``spacing_mm`` and ``retention`` exclude each other;
    with neither, the spacing rule runs at 95 % retention. ``smoothing_mm`` applies to point input.

    ``adaptive``: adaptive milestones (:func:`vistad.twin.spacing.adaptive_twin`); None = only
    when the default route of a branched lumen passes a junction and no ``spacing_mm`` is given
    (a junction's bend would drive one uniform spacing to the 0.3 mm floor everywhere)."""
    t0 = time.perf_counter()
    _check_choice(spacing_mm, retention, spacing_model)
    geo = load_geometry(path)
    if geo.kind == "mesh":
        # the long step (seconds for a fine pitch): a spinner with the elapsed time on a terminal
        with stage(f"twin build: centerline of {geo.path.name} (voxelize, skeletonize)"):
            cl = centerline_from_mesh(geo.mesh, pitch_mm=pitch_mm, inlet_mm=inlet_mm, source=str(geo.path))
    else:
        if pitch_mm is not None:
            log.info("twin_pitch_ignored", file=str(geo.path), reason="point input is not voxelized")
        cl = centerline_from_points(geo.points_mm, smoothing_mm=smoothing_mm, inlet_mm=inlet_mm, source=str(geo.path))
    source = {"file": geo.path.name, "path": str(geo.path), "sha256": geo.sha256, "kind": geo.kind, **geo.details}
    twin = _assemble(
        cl, source=source, input_warnings=list(geo.warnings), t0=t0,
        spacing_mm=spacing_mm, retention=retention, pitch_mm=pitch_mm, inlet_mm=inlet_mm,
        actuator=_actuator_options(magnet_distance_mm, approach, lead_mm, approach_mode),
        spacing_model=spacing_model, smoothing_mm=smoothing_mm, adaptive=adaptive,
    )
    return _with_graph(twin, cl)


def twin_from_points(
    points_mm: np.ndarray,
    *,
    spacing_mm: float | None = None,
    retention: float | None = None,
    inlet_mm: Sequence[float] | None = None,
    magnet_distance_mm: float = 90.0,
    approach: Sequence[float] = (0.0, 0.0, 1.0),
    lead_mm: float = 0.0,
    spacing_model: str = "comsol",
    approach_mode: str = "fixed",
    smoothing_mm: float = 0.0,
    source: str = "points",
) -> Twin:
    """A twin from ordered centerline points (mm), e.g. ``Phantom.sample(0.5)``."""
    t0 = time.perf_counter()
    _check_choice(spacing_mm, retention, spacing_model)
    cl = centerline_from_points(points_mm, smoothing_mm=smoothing_mm, inlet_mm=inlet_mm, source=source)
    return _assemble(
        cl, source={"file": source, "kind": "points", "points": len(points_mm)}, input_warnings=[], t0=t0,
        spacing_mm=spacing_mm, retention=retention, pitch_mm=None, inlet_mm=inlet_mm,
        actuator=_actuator_options(magnet_distance_mm, approach, lead_mm, approach_mode),
        spacing_model=spacing_model, smoothing_mm=smoothing_mm,
    )


def twin_from_mesh(
    mesh,
    *,
    spacing_mm: float | None = None,
    retention: float | None = None,
    pitch_mm: float | None = None,
    inlet_mm: Sequence[float] | None = None,
    magnet_distance_mm: float = 90.0,
    approach: Sequence[float] = (0.0, 0.0, 1.0),
    lead_mm: float = 0.0,
    spacing_model: str = "comsol",
    approach_mode: str = "fixed",
    source: str = "mesh",
    adaptive: bool | None = None,
) -> Twin:
    """A twin from an in-memory watertight trimesh (mm), e.g. ``Phantom.mesh()``."""
    t0 = time.perf_counter()
    _check_choice(spacing_mm, retention, spacing_model)
    cl = centerline_from_mesh(mesh, pitch_mm=pitch_mm, inlet_mm=inlet_mm, source=source)
    twin = _assemble(
        cl, source={"file": source, "kind": "mesh", "faces": len(mesh.faces)}, input_warnings=[], t0=t0,
        spacing_mm=spacing_mm, retention=retention, pitch_mm=pitch_mm, inlet_mm=inlet_mm,
        actuator=_actuator_options(magnet_distance_mm, approach, lead_mm, approach_mode),
        spacing_model=spacing_model, smoothing_mm=None, adaptive=adaptive,
    )
    return _with_graph(twin, cl)


# -- assembly -----------------------------------------------------------------------------------

def _assemble(
    cl: Centerline,
    *,
    source: dict[str, Any],
    input_warnings: list[str],
    t0: float,
    spacing_mm: float | None,
    retention: float | None,
    pitch_mm: float | None,
    inlet_mm: Sequence[float] | None,
    actuator: ActuatorOptions,
    spacing_model: str,
    smoothing_mm: float | None,
    adaptive: bool | None = False,
) -> Twin:
    warnings = list(input_warnings) + list(cl.warnings)
    length = cl.length_mm
    if adaptive is None:
        adaptive = spacing_mm is None and cl.graph is not None and any(
            cl.graph.node(n).kind == "junction" for n in cl.route_nodes[1:-1])
    if spacing_mm is not None:
        spacing = float(spacing_mm)
        if spacing >= length:
            raise InputError(f"spacing {spacing} mm is not shorter than the path ({length:.2f} mm); expected a smaller --spacing")
        worst = spacing_rule.worst_mismatch_deg(cl.points_mm, spacing)
        rule = {"rule": "given", "spacing_mm": spacing, "worst_mismatch_deg": round(worst, 4)}
    else:
        choice = spacing_rule.choose_spacing(cl.points_mm, retention=0.95 if retention is None else float(retention),
                                             model=spacing_model)
        spacing, worst = choice.spacing_mm, choice.worst_mismatch_deg
        rule = choice.to_json()
        if not adaptive:  # the adaptive rule replaces these milestones (and says its own warnings)
            warnings += list(choice.warnings)
    ms, m = spacing_rule.milestones_at(cl.points_mm, spacing)
    t = milestone_tangents(m)
    acts, act_summary = actuator_milestones(m, t, ms, actuator)
    build_s = time.perf_counter() - t0
    provenance = {
        "source": source,
        "vistad_version": vistad.__version__,
        "parameters": {
            "spacing_mm": spacing_mm,
            "retention": retention,
            "spacing_model": spacing_model,
            "pitch_mm": pitch_mm,
            "inlet_mm": None if inlet_mm is None else [float(x) for x in inlet_mm],
            "smoothing_mm": smoothing_mm,
            "actuator": actuator.to_json(),
        },
        "centerline": {
            "pitch_mm": None if cl.pitch_mm is None else round(cl.pitch_mm, 5),
            "lumen_radius_mm": None if cl.lumen_radius_mm is None else round(cl.lumen_radius_mm, 5),
            "branch_points_mm": [[round(x, 3) for x in b] for b in cl.branch_points_mm],
            **cl.details,
        },
        "spacing": rule,
        "actuator": act_summary,
        "worst_mismatch_deg": round(worst, 4),
        "frame": "twin frame, mm: as in the source file (Slicer .mrk.json converted to LPS)",
        "build_s": round(build_s, 3),
        "warnings": warnings,
    }
    twin = Twin(
        centerline_mm=cl.points_mm,
        milestones_mm=m,
        milestone_s_mm=ms,
        tangents=t,
        spacing_mm=spacing,
        actuator_milestones=acts,
        provenance=provenance,
        lumen_radius_mm=cl.lumen_radius_mm,
    )
    if adaptive:
        from vistad.twin.spacing import adaptive_twin

        twin = adaptive_twin(twin, retention=0.95 if retention is None else float(retention), model=spacing_model)
    log.info("twin_built", source=source.get("file"), length_mm=round(length, 3), spacing_mm=round(twin.spacing_mm, 4),
             milestones=twin.n_milestones, worst_mismatch_deg=twin.provenance["worst_mismatch_deg"], build_s=round(build_s, 3),
             warnings=len(warnings), adaptive=bool(adaptive))
    return twin


def _with_graph(twin: Twin, cl: Centerline) -> Twin:
    """Attach the skeleton tree and the default route's record (junctions, branches not taken)."""
    if cl.graph is None:
        return twin
    from dataclasses import replace

    from vistad.twin.route import Place, Route

    g = cl.graph
    route = Route(g, Place(g, node=cl.route_nodes[0]), Place(g, node=cl.route_nodes[-1])).to_json()
    route["default"] = True
    return replace(twin, graph=g, route=route)


def _check_choice(spacing_mm: float | None, retention: float | None, model: str) -> None:
    """Fail fast, before any geometry work, on choices that cannot be right."""
    if spacing_mm is not None and retention is not None:
        raise InputError(f"spacing {spacing_mm} mm and retention {retention} both given; expected one of them")
    if spacing_mm is not None:
        if not (isinstance(spacing_mm, (int, float)) and math.isfinite(spacing_mm) and spacing_mm > 0):
            raise InputError(f"spacing {spacing_mm!r} mm: expected a positive number of millimetres")
        if spacing_mm < spacing_rule.RESOLUTION_FLOOR_MM:
            raise InputError(
                f"spacing {spacing_mm} mm is below the {spacing_rule.RESOLUTION_FLOOR_MM} mm resolution floor "
                "(fluoroscopy cannot resolve smaller robot motion); expected a larger --spacing"
            )
    if retention is not None:
        spacing_rule.tolerance_for_retention(float(retention), model)  # raises for unsupported values


def _actuator_options(distance: float, approach: Sequence[float], lead: float, mode: str) -> ActuatorOptions:
    try:
        a = tuple(float(x) for x in approach)
    except (TypeError, ValueError):
        raise InputError(f"approach {approach!r}: expected three numbers x, y, z") from None
    if len(a) != 3:
        raise InputError(f"approach {approach!r}: expected three numbers x, y, z")
    return ActuatorOptions(distance_mm=float(distance), approach=a, lead_mm=float(lead), approach_mode=mode)  # type: ignore[arg-type]
