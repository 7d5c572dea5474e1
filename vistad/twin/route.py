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
AIM_MM = 5.0         # actuator milestones this far before a junction aim the field along the taken branch
AIM_CHORD_MM = (0.5, 3.0)   # the taken branch's direction: the chord over this stretch past the junction
MILESTONE_MERGE_MM = 1.0    # a junction milestone is not added this close to an existing one
MAX_GAP_MM = 10.0           # route twins: milestones at most this far apart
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


def place_node(graph: TwinGraph, node_id: int, source: str, what: str = "--to-node") -> Place:
    ids = sorted(n.id for n in graph.nodes)
    if node_id not in ids:
        raise InputError(f"{source}: {what} {node_id} is not a node of the tree; expected one of {ids} "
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
               retention: float = 0.95, branch_mm: float = BRANCH_MM, aim_mm: float = AIM_MM, source: str = "twin"):
    """A linear twin along the route start -> goal through ``twin``'s graph (see the module doc).

    ``spacing``: "adaptive" (default when the route passes a junction), "uniform" (the VISTA
    rule) or None with ``spacing_mm`` given. ``aim_mm``: the actuator milestones within this
    distance before each junction aim the field along the taken branch (:func:`aim_at_junctions`;
    0: along the route's own tangent, as on a single vessel)."""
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
    aimed: list[int] = []
    m, ms, t = route_milestones(out, info["junctions"] if aim_mm > 0 else [], aim_mm)
    if aim_mm > 0 and info["junctions"]:
        acts, aimed = aim_at_junctions(m, t, ms, route, info["junctions"], actuator, aim_mm)
    else:
        from vistad.twin.actuator import actuator_milestones

        acts, _ = actuator_milestones(m, t, ms, actuator)
    fields = {"milestones_mm": m, "milestone_s_mm": ms, "tangents": t, "actuator_milestones": acts}
    prov["route"] = {"of": source, "spacing": mode, "junctions": len(info["junctions"]), "aim_mm": float(aim_mm),
                     "aimed_milestones": aimed}
    prov.pop("build_s", None)
    return replace(out, graph=graph, route=info, provenance=prov, **fields)


def route_milestones(twin, junctions: list[dict[str, Any]], aim_mm: float,
                     max_gap_mm: float = MAX_GAP_MM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The twin's milestones plus one ``aim_mm`` before and one ``AIM_CHORD_MM[1]`` after each
    of ``junctions`` (unless one lies within ``MILESTONE_MERGE_MM``): whatever the spacing rule
    gave, the pose changes just before the fork and again just past it, so the steering stretch
    is exactly that (a 30 mm adaptive cell would otherwise carry the trunk's axis across the
    fork). Gaps wider than ``max_gap_mm`` are split evenly: the adaptive rule spaces a gentle
    branch 30+ mm apart, and a goal is "reached" when the robot enters the last milestone's
    cell, which must not begin 15 mm before the leaf. Tangents by the VISTA rule (chords,
    :func:`vistad.twin.model.milestone_tangents`)."""
    from vistad.twin.model import milestone_tangents

    ms = [float(x) for x in twin.milestone_s_mm]
    for j in junctions:
        sj = float(j["s_mm"])
        for s_new in (sj - aim_mm, sj + AIM_CHORD_MM[1]):
            if 0.0 < s_new < twin.length_mm and min(abs(s_new - x) for x in ms) > MILESTONE_MERGE_MM:
                ms.append(s_new)
    ms = sorted(ms)
    dense = [ms[0]]
    for a, b in zip(ms[:-1], ms[1:]):
        k = int(math.ceil((b - a) / max_gap_mm - 1e-9))
        dense.extend(a + (b - a) * q / k for q in range(1, k + 1))
    ms = dense
    ms_arr = np.array(sorted(ms))
    m = np.asarray(twin.point_at(ms_arr), dtype=float)
    return m, ms_arr, milestone_tangents(m)


def taken_direction(route: "Route", s_junction_mm: float) -> np.ndarray:
    """The taken branch's direction leaving a junction at route arc length ``s_junction_mm``:
    the unit chord of the route over ``AIM_CHORD_MM`` past it (twin frame)."""
    a = _point_at(route.points_mm, min(route.length_mm, s_junction_mm + AIM_CHORD_MM[0]))
    b = _point_at(route.points_mm, min(route.length_mm, s_junction_mm + AIM_CHORD_MM[1]))
    d = b - a
    n = float(np.linalg.norm(d))
    return d / n if n > 1e-9 else _point_at(route.points_mm, route.length_mm) - a


def aim_at_junctions(milestones_mm, tangents, milestone_s_mm, route: "Route", junctions: list[dict[str, Any]],
                     actuator, aim_mm: float) -> tuple[tuple, list[int]]:
    """Actuator milestones whose field, for the milestones from ``aim_mm`` before a junction to
    ``AIM_CHORD_MM[1]`` past it, rotates about the TAKEN branch's direction instead of the route's tangent
    there: at a bifurcation the robot follows the field's axis more than its own heading
    (PHYSICS 1.3, sim/branching.py), so the strategy steers into the branch by driving the
    robot's last stretch before the fork with the axis already on it. The milestone geometry
    (positions, tangents) is unchanged: only the magnet poses (and their declared field axis)
    differ, so every strategy that drives from the actuator milestones (rotation, margin, its
    shifts along the field axis) follows the taken branch. Returns (actuator milestones, indices aimed)."""
    from vistad.twin.actuator import actuator_milestones

    t = np.array(tangents, dtype=float, copy=True)
    s = np.asarray(milestone_s_mm, dtype=float)
    aimed: list[int] = []
    for j in junctions:
        sj = float(j["s_mm"])
        d = taken_direction(route, sj)
        # (a milestone that stood in for an added one, within MILESTONE_MERGE_MM, counts)
        idx = np.nonzero((s >= sj - aim_mm - MILESTONE_MERGE_MM) & (s <= sj + AIM_CHORD_MM[1] + MILESTONE_MERGE_MM))[0]
        for i in idx:
            t[i] = d
            aimed.append(int(i))
    acts, _ = actuator_milestones(np.asarray(milestones_mm, dtype=float), t, s, actuator)
    return acts, sorted(set(aimed))


def parse_target(value: Any, source: str, key: str = "[navigation] target") -> int | tuple[float, float, float]:
    """A route target as written in a config: a node id (an integer >= 0, or its digits as a
    string) or "X,Y,Z" (twin mm). InputError naming ``key``, the value and what was expected."""
    expected = 'expected a node id of the vessel tree (an integer >= 0) or "X,Y,Z" (a point in twin mm)'
    if isinstance(value, bool):
        raise InputError(f"{source}: {key} = {value!r}: {expected}")
    if isinstance(value, int):
        if value < 0:
            raise InputError(f"{source}: {key} = {value!r}: {expected}")
        return int(value)
    if isinstance(value, str):
        text = value.strip()
        if text.isdigit():
            return int(text)
        try:
            return parse_xyz(text, f"{source}: {key} =")
        except InputError:
            raise InputError(f"{source}: {key} = {value!r}: {expected}") from None
    raise InputError(f"{source}: {key} = {value!r}: {expected}")


def navigation_twin(twin, target: Any, *, source: str, aim_mm: float = AIM_MM, key: str = "[navigation] target"):
    """The twin the daemon navigates: ``twin`` itself without a target, else the route twin from
    the tree's inlet to ``target`` (node id or X,Y,Z, :func:`parse_target`) — built at start-up
    from the branched twin, as `vistad twin route` would write it."""
    if target is None:
        return twin
    goal_spec = parse_target(target, source, key)
    graph = twin.graph
    if graph is None:
        raise InputError(f"{source}: {key} = {target!r}: the twin has no vessel tree (no \"graph\"); expected a branched twin "
                         "(`vistad twin build` of a branched lumen) or no target")
    what = f"{key} ="
    if isinstance(goal_spec, int):
        goal = place_node(graph, goal_spec, source, what)
    else:
        goal = place_point(graph, goal_spec, what, twin.lumen_radius_mm, source)
    start = Place(graph, node=graph.inlet)
    if goal.node is not None and goal.node == graph.inlet:
        raise InputError(f"{source}: {key} = {target!r} is the inlet (node {graph.inlet}), where navigation starts; "
                         "expected another node or point of the tree")
    return route_twin(twin, start, goal, aim_mm=aim_mm, source=source)


def milestone_of_node(twin, node: Any) -> int | str:
    """The milestone index at route node ``node`` of a route twin, or why not (a sentence)."""
    route = twin.route
    if isinstance(node, bool) or not isinstance(node, int):
        return f"node = {node!r}: expected an integer node id"
    if route is None or twin.graph is None:
        return f"node = {node}: this twin has no route through a vessel tree; give a milestone index"
    nodes = [int(n) for n in route.get("nodes", [])]
    if node not in nodes:
        return f"node = {node}: not on the route (its nodes: {nodes})"
    p = twin.graph.node(node).position_mm
    c = twin.centerline_mm
    k = int(np.argmin(np.linalg.norm(c - p, axis=1)))
    return int(twin.milestone_of_s(float(twin.centerline_s_mm[k])))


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


def search_polyline(twin) -> tuple[np.ndarray, np.ndarray]:
    """Where a detector should look on a route twin: the route's centerline with, at each
    junction, an excursion out along every branch not taken (its kept ``centerline_mm``) and
    back, so that one polyline covers the route AND the first ``branch_mm`` of every wrong turn
    (a robot that took one must still be detected, or the localizer cannot flag it and the
    reverse manoeuvre has nothing to steer by). Returns (points (N, 3) mm, s (N,) mm): a branch
    point carries its junction's s. Consecutive points are always neighbours on the tree (the
    excursions retrace themselves), so a distance to this polyline is a distance to route +
    branches. Without a route: the twin's centerline."""
    c = np.asarray(twin.centerline_mm, dtype=float)
    s = np.asarray(twin.centerline_s_mm, dtype=float)
    route = twin.route or {}
    junctions = sorted(route.get("junctions", []), key=lambda j: float(j["s_mm"]))
    if not junctions:
        return c, s
    pts: list[np.ndarray] = []
    ss: list[np.ndarray] = []
    prev = 0.0
    for j in junctions:
        sj = float(j["s_mm"])
        keep = (s >= prev) & (s < sj)
        pts.append(c[keep])
        ss.append(s[keep])
        pj = np.asarray(twin.point_at(sj), dtype=float)[None, :]
        pts.append(pj)
        ss.append(np.array([sj]))
        for o in j.get("other_edges", []):
            b = np.asarray(o["centerline_mm"], dtype=float)
            loop = np.vstack([pj, b, b[::-1], pj])
            pts.append(loop)
            ss.append(np.full(len(loop), sj))
        prev = sj
    keep = s >= prev
    pts.append(c[keep])
    ss.append(s[keep])
    return np.vstack(pts), np.concatenate(ss)
