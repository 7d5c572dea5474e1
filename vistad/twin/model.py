"""The digital twin as loaded by the controller: centerline, milestones, tangents, magnet poses.

All coordinates are millimetres in the **twin** frame. ``s`` is arc length along the
centerline from its first point (the inlet), in [0, length_mm].

The file format (TWIN.json) is DESIGN.md's: ``centerline_mm``, ``length_mm``, ``spacing_mm``,
``milestones_mm``, ``milestone_s_mm``, ``tangents``, ``actuator_milestones`` (one
``{"position_mm", "spin_axis", "field_axis", "motor_sign"}`` per milestone), ``provenance``.
A branched lumen adds ``graph`` (the vessel tree: :class:`vistad.twin.graph.TwinGraph`) and
``route`` (the route these fields follow: edges, junctions with the branches not taken;
:mod:`vistad.twin.route`); both are validated on load. Writing is atomic (temp file in the same
folder, fsync, rename).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from vistad import jsonio
from vistad.errors import InputError

if TYPE_CHECKING:
    from vistad.twin.graph import TwinGraph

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
    graph: "TwinGraph | None" = None     # the vessel tree (branched lumens); the fields above are one route of it
    route: dict[str, Any] | None = None  # that route: edges, junctions with the branches not taken (twin/route.py)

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
            **({"graph": self.graph.to_json()} if self.graph is not None else {}),
            **({"route": self.route} if self.route is not None else {}),
        }

    def save(self, path: str | Path) -> None:
        write_json_atomic(path, self.to_json())

    @classmethod
    def load(cls, path: str | Path) -> "Twin":
        path = Path(path)
        return cls.from_json(jsonio.read_json(path, "twin file"), source=str(path))

    @classmethod
    def from_json(cls, raw: Any, source: str = "<twin>") -> "Twin":
        """Validate every field (type, shape, range; the error names the file and the field)."""
        n = jsonio.Node(raw, source).expect_object("a JSON object with centerline_mm, milestones_mm, tangents, ... (a vistad twin)")
        fmt = n.string("format", None, allow_null=True)
        if fmt is not None and fmt != "vistad-twin":
            raise InputError(f"{source}: key 'format' = {fmt!r}, expected 'vistad-twin'")
        version = n.integer("format_version", None, allow_null=True, minimum=1)
        if version is not None and version > FORMAT_VERSION:
            raise InputError(f"{source}: key 'format_version' = {version}, this vistad reads up to {FORMAT_VERSION}; "
                             "upgrade vistad or rebuild the twin")
        c = n.array("centerline_mm", (None, 3), min_rows=2)
        if float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()) <= 0:
            raise InputError(f"{source}: key 'centerline_mm' has zero length (all points coincide); expected a centerline in mm")
        m = n.array("milestones_mm", (None, 3), min_rows=2)
        t = n.array("tangents", (None, 3), min_rows=1)
        if len(t) != len(m):
            raise InputError(f"{source}: key 'tangents' has {len(t)} rows, expected one per milestone ({len(m)})")
        norms = np.linalg.norm(t, axis=1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            i = int(np.argmax(np.abs(norms - 1.0)))
            raise InputError(f"{source}: key 'tangents[{i}]' has length {norms[i]:.4f}, expected unit vectors (length 1)")
        spacing = n.number("spacing_mm", positive=True, unit="of millimetres")
        n.number("length_mm", None, allow_null=True, positive=True, unit="of millimetres")
        if n.has("milestone_s_mm"):
            ms = n.array("milestone_s_mm", (None,), min_rows=1)
            if len(ms) != len(m):
                raise InputError(f"{source}: key 'milestone_s_mm' has {len(ms)} values, expected one per milestone ({len(m)})")
        else:
            ms = np.arange(len(m)) * float(spacing)
        if np.any(np.diff(ms) <= 0):
            i = int(np.argmax(np.diff(ms) <= 0)) + 1
            raise InputError(f"{source}: key 'milestone_s_mm[{i}]' = {ms[i]:g} does not increase after {ms[i - 1]:g}; expected strictly increasing arc lengths")
        acts = []
        entries = n.items("actuator_milestones", [], allow_null=True)
        if entries and len(entries) != len(m):
            raise InputError(f"{source}: key 'actuator_milestones' has {len(entries)} entries, expected one per milestone ({len(m)})")
        for i, a in enumerate(entries):
            pos = a.array("position_mm", (3,), expected="[x, y, z] (3 numbers, mm)")
            spin = _unit(a.array("spin_axis", (3,), expected="[x, y, z] (a direction)"), a, "spin_axis")
            fax = _unit(a.array("field_axis", (3,), expected="[x, y, z] (a direction)"), a, "field_axis") if a.has("field_axis") else t[i] / norms[i]
            sign = a.integer("motor_sign", 1, choices=(1, -1))
            acts.append(ActuatorMilestone(pos, spin, fax, sign))
        radius = n.number("lumen_radius_mm", None, allow_null=True, positive=True, unit="of millimetres")
        graph = None
        if n.has("graph") and raw.get("graph") is not None:
            from vistad.twin.graph import TwinGraph

            graph = TwinGraph.from_json(raw["graph"], source)
        route = None
        if n.has("route") and raw.get("route") is not None:
            route = _check_route(n.child("route"), graph, float(np.linalg.norm(np.diff(c, axis=0), axis=1).sum()))
        return cls(
            centerline_mm=c,
            milestones_mm=m,
            milestone_s_mm=ms,
            tangents=t / norms[:, None],
            spacing_mm=float(spacing),
            actuator_milestones=tuple(acts),
            provenance=dict(n.mapping("provenance", {})),
            lumen_radius_mm=radius,
            extra=dict(n.mapping("extra", {})),
            graph=graph,
            route=route,
        )


def _check_route(r: jsonio.Node, graph: Any, length_mm: float) -> dict[str, Any]:
    """Validate a ``route`` object: edge ids (known to the graph when there is one), junctions
    with s inside the route and the centerlines of the branches not taken."""
    r.expect_object("an object with edges and junctions (a route twin)")
    known = None if graph is None else {e.id for e in graph.edges}
    for i, e in enumerate(r.sequence("edges")):
        if not isinstance(e, int) or isinstance(e, bool) or (known is not None and e not in known):
            raise InputError(f"{r.source}: key '{r.key_path('edges')}[{i}]' = {e!r}, expected an edge id of the graph"
                             + ("" if known is None else f" ({sorted(known)})"))
    for j in r.items("junctions", []):
        j.number("s_mm", minimum=0.0, maximum=length_mm + 1e-3, unit="of millimetres along the route")
        j.array("position_mm", (3,), expected="[x, y, z] (mm)")
        j.integer("taken_edge", minimum=0)
        for o in j.items("other_edges", []):
            o.integer("edge", minimum=0)
            o.array("centerline_mm", (None, 3), min_rows=2)
    return dict(r.value)


def milestone_tangents(milestones_mm: np.ndarray) -> np.ndarray:
    """VISTA's t_i = (m_i - m_{i-1}) / |m_i - m_{i-1}|; t_0 takes t_1 (there is no m_{-1})."""
    m = np.asarray(milestones_mm, dtype=float)
    d = np.diff(m, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.vstack([d[:1], d])


def write_json_atomic(path: str | Path, obj: Any) -> None:
    """Write JSON so that the target is either the old file or the complete new one (strict:
    NaN/Infinity is an error naming the field). Kept for callers; see :func:`vistad.jsonio.write_json`."""
    jsonio.write_json(path, obj, indent=1)


def _round_list(a: Any, nd: int) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(a, dtype=float).ravel()]


def _unit(v: np.ndarray, node: jsonio.Node, key: str) -> np.ndarray:
    n = float(np.linalg.norm(v))
    if not math.isfinite(n) or n < 1e-9:
        raise InputError(f"{node.source}: key '{node.key_path(key)}' = {v.tolist()} is not a direction (zero length); expected a non-zero [x, y, z]")
    return v / n
