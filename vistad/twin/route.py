"""Routes through a vessel tree: a linear twin from one point of the tree to another.

``vistad twin route TWIN.json --from X,Y,Z (--to X,Y,Z | --to-node ID) -o ROUTE.json`` places
both points on the tree (the nearest point of any edge centerline, snapped to a node within
``SNAP_MM``), follows the shortest way along the tree (networkx on edge lengths) and writes a
linear twin in the ordinary schema along it (centerline, milestones, tangents, actuator
milestones), plus the graph and::

    "route": {"from": {...}, "to": {...}, "nodes": [ids], "edges": [ids],
              "junctions": [{"s_mm", "position_mm", "node", "arrived_edge", "taken_edge",
                             "other_edges": [{"edge", "centerline_mm"}]}]}

where each ``other_edges`` centerline is the first ``BRANCH_MM`` of a branch NOT taken, oriented
away from the junction (twin frame, mm): the localizers test detections against them to tell a
wrong turn (``off_route``).

Spacing: a route through a junction turns by the branch angle (25-45 deg) within a lumen
radius. The uniform VISTA rule sets ONE spacing from the worst bend, so a junction drives the
whole route to the 0.3 mm floor; the adaptive rule (:func:`vistad.twin.spacing.adaptive_twin`)
puts milestones close only at the junction, so it is the default for a route that passes one.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from vistad.errors import InputError
from vistad.twin.graph import GraphEdge, TwinGraph

BRANCH_MM = 30.0     # how much of each branch not taken a route twin keeps
SNAP_MM = 1.0        # a point this close (along the edge) to a node is that node
FAR_RADII = 4.0      # a point farther from the tree than this many lumen radii (at least FAR_MIN_MM) is refused
FAR_MIN_MM = 5.0


# -- placing points on the tree ----------------------------------------------------------------

class Place:
    """A point of the tree: a node, or a point inside an edge at arc length ``s_mm`` from the
    edge's ``from`` node."""

    def __init__(self, graph: TwinGraph, *, node: int | None = None, edge: GraphEdge | None = None, s_mm: float = 0.0,
                 query_mm: Sequence[float] | None = None, distance_mm: float = 0.0) -> None:
        self.graph, self.node, self.edge, self.s_mm = graph, node, edge, float(s_mm)
        self.query_mm = None if query_mm is None else [float(x) for x in query_mm]
        self.distance_mm = float(distance_mm)

    @property
    def position_mm(self) -> np.ndarray:
        if self.node is not None:
            return self.graph.node(self.node).position_mm
        assert self.edge is not None
        return _point_at(self.edge.centerline_mm, self.s_mm)

    def exits(self) -> list[tuple[int, float]]:
        """(node, distance mm to it along the tree) for the ways out of this place."""
        if self.node is not None:
            return [(self.node, 0.0)]
        assert self.edge is not None
        return [(self.edge.from_node, self.s_mm), (self.edge.to_node, self.edge.length_mm - self.s_mm)]

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"position_mm": [round(float(x), 4) for x in self.position_mm]}
        if self.node is not None:
            out["node"] = self.node
        else:
            assert self.edge is not None
            out.update({"edge": self.edge.id, "s_on_edge_mm": round(self.s_mm, 4)})
        if self.query_mm is not None:
            out.update({"query_mm": self.query_mm, "distance_mm": round(self.distance_mm, 4)})
        return out


def place_point(graph: TwinGraph, point_mm: Sequence[float], what: str, radius_mm: float | None, source: str) -> Place:
    p = np.asarray(point_mm, dtype=float)
    edge, s, dist = graph.nearest_point(p)
    far = max(FAR_MIN_MM, FAR_RADII * (radius_mm or 1.0))
    if dist > far:
        raise InputError(f"{source}: {what} {_xyz(p)} mm is {dist:.1f} mm from the vessel tree (nearest on edge {edge.id}); "
                         f"expected a point within {far:.1f} mm of it")
    if s <= SNAP_MM:
        return Place(graph, node=edge.from_node, query_mm=p, distance_mm=dist)
    if edge.length_mm - s <= SNAP_MM:
        return Place(graph, node=edge.to_node, query_mm=p, distance_mm=dist)
    return Place(graph, edge=edge, s_mm=s, query_mm=p, distance_mm=dist)


def place_node(graph: TwinGraph, node_id: int, source: str) -> Place:
    ids = sorted(n.id for n in graph.nodes)
    if node_id not in ids:
        raise InputError(f"{source}: --to-node {node_id} is not a node of the tree; expected one of {ids} "
                         "(`vistad twin show` draws them)")
    return Place(graph, node=node_id)


# -- the route ---------------------------------------------------------------------------------

class Route:
    """A way along the tree: its polyline (mm), node path, edge ids and junction records."""

    def __init__(self, graph: TwinGraph, start: Place, goal: Place, branch_mm: float = BRANCH_MM, source: str = "twin") -> None:
        self.graph, self.start, self.goal = graph, start, goal
        if start.edge is not None and goal.edge is not None and start.edge.id == goal.edge.id:
            # both inside one edge: no node on the way
            self.nodes: list[int] = []
            self.points_mm = _slice(start.edge.centerline_mm, start.s_mm, goal.s_mm)
            self.edges = [start.edge.id]
        else:
            best: tuple[float, list[int]] | None = None
            dist_cache: dict[int, dict[int, float]] = {}
            for a, da in start.exits():
                d = dist_cache.setdefault(a, graph.distances_from(a))
                for b, db in goal.exits():
                    total = da + d[b] + db
                    if best is None or total < best[0] - 1e-9:
                        best = (total, [a, b])
            assert best is not None
            a, b = best[1]
            self.nodes = graph.node_path(a, b)
            parts = []
            if start.edge is not None:
                s_end = 0.0 if a == start.edge.from_node else start.edge.length_mm
                parts.append(_slice(start.edge.centerline_mm, start.s_mm, s_end))
            for x, y in zip(self.nodes[:-1], self.nodes[1:]):
                parts.append(graph.edge_between(x, y).from_end(x))
            if goal.edge is not None:
                s_beg = 0.0 if b == goal.edge.from_node else goal.edge.length_mm
                parts.append(_slice(goal.edge.centerline_mm, s_beg, goal.s_mm))
            if not parts:
                raise InputError(f"{source}: the route starts and ends at node {a}; expected two different places on the tree")
            pts = [parts[0]] + [p[1:] for p in parts[1:]]
            self.points_mm = np.vstack(pts)
            self.edges = ([start.edge.id] if start.edge is not None else []) + \
                [graph.edge_between(x, y).id for x, y in zip(self.nodes[:-1], self.nodes[1:])] + \
                ([goal.edge.id] if goal.edge is not None else [])
        seg = np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        self.points_mm = self.points_mm[keep]
        self.s_mm = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.points_mm, axis=0), axis=1))])
        if len(self.points_mm) < 2 or self.s_mm[-1] < 1.0:
            raise InputError(f"{source}: the route from {_xyz(start.position_mm)} to {_xyz(goal.position_mm)} mm is "
                             f"{self.s_mm[-1]:.2f} mm long; expected two places at least 1 mm apart along the tree")
        self.branch_mm = float(branch_mm)

    @property
    def length_mm(self) -> float:
        return float(self.s_mm[-1])

    def junctions(self) -> list[dict[str, Any]]:
        """One record per junction node passed (not the route's own ends), in route order."""
        out = []
        for k, node in enumerate(self.nodes):
            if self.graph.node(node).kind != "junction":
                continue
            prev_edge = self._edge_at(k, -1)
            next_edge = self._edge_at(k, +1)
            if next_edge is None:
                continue  # the route ends at this junction: nothing to take there
            # (a route that starts at a junction lists every other edge there as not taken)
            pos = self.graph.node(node).position_mm
            s_here = float(self.s_mm[int(np.argmin(np.linalg.norm(self.points_mm - pos, axis=1)))])
            others = []
            for e in self.graph.incident(node):
                if e.id in (prev_edge, next_edge):
                    continue
                c = e.from_end(node)
                others.append({"edge": e.id, "to_node": e.other(node), "length_mm": round(e.length_mm, 4),
                               "centerline_mm": [[round(float(x), 4) for x in p] for p in _slice(c, 0.0, min(self.branch_mm, e.length_mm))]})
            out.append({"s_mm": round(s_here, 4), "position_mm": [round(float(x), 4) for x in pos], "node": node,
                        "arrived_edge": prev_edge, "taken_edge": next_edge, "other_edges": others})
        return out

    def _edge_at(self, k: int, step: int) -> int | None:
        """The edge id entering (step -1) or leaving (+1) the k-th node of the node path."""
        j = k + step
        if 0 <= j < len(self.nodes):
            a, b = (self.nodes[j], self.nodes[k]) if step < 0 else (self.nodes[k], self.nodes[j])
            return self.graph.edge_between(a, b).id
        place = self.start if step < 0 else self.goal
        if place.edge is not None:
            return place.edge.id
        return None

    def to_json(self) -> dict[str, Any]:
        return {"from": self.start.to_json(), "to": self.goal.to_json(), "nodes": [int(n) for n in self.nodes],
                "edges": [int(e) for e in self.edges], "length_mm": round(self.length_mm, 4),
                "branch_mm": self.branch_mm, "junctions": self.junctions()}


# -- the route twin ----------------------------------------------------------------------------

def route_twin(twin, start: Place, goal: Place, *, spacing_mm: float | None = None, spacing: str | None = None,
               retention: float = 0.95, branch_mm: float = BRANCH_MM, source: str = "twin"):
    """A linear twin along the route start -> goal through ``twin``'s graph (see the module doc).

    ``spacing``: "adaptive" (default when the route passes a junction), "uniform" (the VISTA
    rule) or None with ``spacing_mm`` given."""
    from dataclasses import replace

    from vistad.twin.build import _actuator_options, _assemble
    from vistad.twin.centerline import Centerline
    graph = twin.graph
    route = Route(graph, start, goal, branch_mm, source)
    info = route.to_json()
    mode = spacing or ("given" if spacing_mm is not None else ("adaptive" if info["junctions"] else "uniform"))
    prov0 = twin.provenance or {}
    params = prov0.get("parameters") or {}
    act = params.get("actuator") or {}
    actuator = _actuator_options(float(act.get("distance_mm", 90.0)), act.get("approach", (0.0, 0.0, 1.0)),
                                 float(act.get("lead_mm", 0.0)), str(act.get("approach_mode", "fixed")))
    radius = twin.lumen_radius_mm
    cl = Centerline(points_mm=route.points_mm, length_mm=route.length_mm, lumen_radius_mm=radius,
                    pitch_mm=(prov0.get("centerline") or {}).get("pitch_mm"), details={"method": "route through the twin graph"})
    src = dict(prov0.get("source") or {}) if isinstance(prov0.get("source"), dict) else {}
    out = _assemble(cl, source={**src, "route_of": source}, input_warnings=[], t0=0.0,
                    spacing_mm=spacing_mm if mode == "given" else None, retention=None if mode == "given" else retention,
                    pitch_mm=None, inlet_mm=None, actuator=actuator, spacing_model="comsol", smoothing_mm=None,
                    adaptive=mode == "adaptive")
    prov = dict(out.provenance)
    prov["route"] = {"of": source, "spacing": mode, "junctions": len(info["junctions"])}
    prov.pop("build_s", None)
    return replace(out, graph=graph, route=info, provenance=prov)


def off_route_reason(state) -> str | None:
    """The HOLD reason for a navigation state that left the route, or None when on it."""
    if not getattr(state, "off_route", False):
        return None
    return f"off route after junction {state.off_route_junction} (entered edge {state.off_route_edge})"


# -- helpers -----------------------------------------------------------------------------------

def _point_at(c: np.ndarray, s: float) -> np.ndarray:
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    return np.array([np.interp(s, sc, c[:, k]) for k in range(3)])


def _slice(c: np.ndarray, s0: float, s1: float) -> np.ndarray:
    """The polyline between arc lengths s0 and s1 (either order; the result runs s0 -> s1)."""
    sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    lo, hi = min(s0, s1), max(s0, s1)
    inner = c[(sc > lo) & (sc < hi)]
    out = np.vstack([_point_at(c, lo)[None, :], inner, _point_at(c, hi)[None, :]])
    return out if s0 <= s1 else out[::-1]


def _xyz(p: Any) -> str:
    return "(" + ", ".join(f"{float(x):.1f}" for x in np.asarray(p).ravel()) + ")"


def parse_xyz(text: str, what: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"{what} {text!r}: expected X,Y,Z (three finite numbers in mm, separated by commas)")
    return vals  # type: ignore[return-value]
