"""The vessel tree of a twin: nodes (ends and junctions) joined by edges with their centerlines.

All coordinates are millimetres in the **twin** frame. An edge's ``centerline_mm`` runs from its
``from`` node to its ``to`` node (first and last points are those nodes' positions), resampled
every <= 0.25 mm; ``radius_mm`` is its lumen radius (median of the cross-sections). Node and edge
ids are small integers numbered outward from the inlet (node 0), so a file reads in flow order.

In TWIN.json (DESIGN.md)::

    "graph": {"nodes": [{"id", "kind": "end"|"junction", "position_mm"}],
              "edges": [{"id", "from", "to", "centerline_mm", "length_mm", "radius_mm"}],
              "inlet": node id}

Routing is networkx's shortest path on edge lengths; a point is placed on the tree by the nearest
point of any edge centerline (scipy KD-tree over the edge points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np

from vistad import jsonio
from vistad.errors import InputError


@dataclass(frozen=True)
class GraphNode:
    id: int
    kind: str                      # "end" | "junction"
    position_mm: np.ndarray        # (3,)


@dataclass(frozen=True)
class GraphEdge:
    id: int
    from_node: int
    to_node: int
    centerline_mm: np.ndarray      # (N, 3), from_node -> to_node
    radius_mm: float | None = None

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.centerline_mm, axis=0), axis=1).sum())

    def s_mm(self) -> np.ndarray:
        return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(self.centerline_mm, axis=0), axis=1))])

    def other(self, node: int) -> int:
        return self.to_node if node == self.from_node else self.from_node

    def from_end(self, node: int) -> np.ndarray:
        """The centerline oriented away from ``node`` (one of its two ends)."""
        return self.centerline_mm if node == self.from_node else self.centerline_mm[::-1]


@dataclass(frozen=True)
class TwinGraph:
    nodes: tuple[GraphNode, ...]
    edges: tuple[GraphEdge, ...]
    inlet: int = 0
    _nx: Any = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        g = nx.Graph()
        for n in self.nodes:
            g.add_node(n.id)
        for e in self.edges:
            g.add_edge(e.from_node, e.to_node, weight=e.length_mm, edge=e.id)
        object.__setattr__(self, "_nx", g)

    # -- lookups ----------------------------------------------------------------------------
    def node(self, node_id: int) -> GraphNode:
        for n in self.nodes:
            if n.id == node_id:
                return n
        raise KeyError(node_id)

    def edge(self, edge_id: int) -> GraphEdge:
        for e in self.edges:
            if e.id == edge_id:
                return e
        raise KeyError(edge_id)

    @property
    def ends(self) -> list[GraphNode]:
        return [n for n in self.nodes if n.kind == "end"]

    @property
    def junctions(self) -> list[GraphNode]:
        return [n for n in self.nodes if n.kind == "junction"]

    def incident(self, node_id: int) -> list[GraphEdge]:
        return [e for e in self.edges if node_id in (e.from_node, e.to_node)]

    def node_path(self, a: int, b: int) -> list[int]:
        """Node ids of the shortest path a -> b along the tree (by centerline length)."""
        return nx.shortest_path(self._nx, a, b, weight="weight")

    def edge_between(self, a: int, b: int) -> GraphEdge:
        return self.edge(int(self._nx[a][b]["edge"]))

    def distances_from(self, node_id: int) -> dict[int, float]:
        return nx.single_source_dijkstra_path_length(self._nx, node_id, weight="weight")

    def farthest_end(self, node_id: int) -> int:
        """The end node farthest from ``node_id`` along the tree (never ``node_id`` itself)."""
        d = self.distances_from(node_id)
        ends = [n.id for n in self.ends if n.id != node_id]
        if not ends:
            raise InputError(f"the tree has no end other than node {node_id}")
        return max(ends, key=lambda n: (d.get(n, -1.0), -n))

    def nearest_point(self, point_mm: Any) -> tuple[GraphEdge, float, float]:
        """(edge, arc length along it from its ``from`` node, distance mm) of the tree point
        nearest to ``point_mm`` (linear between centerline points)."""
        p = np.asarray(point_mm, dtype=float)
        best: tuple[float, GraphEdge, float] | None = None
        for e in self.edges:
            c = e.centerline_mm
            a, d = c[:-1], np.diff(c, axis=0)
            dd = np.maximum((d * d).sum(axis=1), 1e-12)
            t = np.clip(((p - a) * d).sum(axis=1) / dd, 0.0, 1.0)
            q = a + t[:, None] * d
            dist = np.linalg.norm(q - p, axis=1)
            j = int(np.argmin(dist))
            if best is None or dist[j] < best[0]:
                s = e.s_mm()
                best = (float(dist[j]), e, float(s[j] + t[j] * (s[j + 1] - s[j])))
        assert best is not None
        return best[1], best[2], best[0]

    # -- I/O --------------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        return {
            "inlet": int(self.inlet),
            "nodes": [{"id": n.id, "kind": n.kind, "position_mm": _round_list(n.position_mm, 4)} for n in self.nodes],
            "edges": [
                {"id": e.id, "from": e.from_node, "to": e.to_node, "length_mm": round(e.length_mm, 4),
                 "radius_mm": None if e.radius_mm is None else round(float(e.radius_mm), 4),
                 "centerline_mm": [_round_list(p, 4) for p in e.centerline_mm]}
                for e in self.edges
            ],
        }

    @classmethod
    def from_json(cls, raw: Any, source: str = "<twin>") -> "TwinGraph":
        """Validate a ``graph`` object (ids unique, edges between known nodes, a tree)."""
        n = jsonio.Node(raw, source, "graph").expect_object("an object with nodes and edges")
        nodes = []
        for item in n.items("nodes"):
            kind = item.string("kind", choices=("end", "junction"))
            nodes.append(GraphNode(item.integer("id", minimum=0), kind, item.array("position_mm", (3,), expected="[x, y, z] (mm)")))
        ids = [x.id for x in nodes]
        if len(set(ids)) != len(ids):
            raise InputError(f"{source}: key 'graph.nodes' repeats a node id ({sorted(ids)}); expected unique ids")
        edges = []
        for item in n.items("edges"):
            eid = item.integer("id", minimum=0)
            a, b = item.integer("from", minimum=0), item.integer("to", minimum=0)
            for key, v in (("from", a), ("to", b)):
                if v not in ids:
                    raise InputError(f"{source}: key '{item.key_path(key)}' = {v} is not a node id; expected one of {sorted(ids)}")
            c = item.array("centerline_mm", (None, 3), min_rows=2)
            r = item.number("radius_mm", None, allow_null=True, positive=True, unit="of millimetres")
            edges.append(GraphEdge(eid, a, b, c, r))
        eids = [e.id for e in edges]
        if len(set(eids)) != len(eids):
            raise InputError(f"{source}: key 'graph.edges' repeats an edge id; expected unique ids")
        if not edges:
            raise InputError(f"{source}: key 'graph.edges' is empty; expected at least one edge")
        inlet = n.integer("inlet", ids[0] if ids else 0, minimum=0)
        if inlet not in ids:
            raise InputError(f"{source}: key 'graph.inlet' = {inlet} is not a node id; expected one of {sorted(ids)}")
        g = cls(tuple(nodes), tuple(edges), inlet)
        if not nx.is_tree(g._nx):
            raise InputError(f"{source}: key 'graph' is not a tree (it has a loop or separate pieces); expected a vessel tree")
        return g


def _round_list(a: Any, nd: int) -> list[float]:
    return [round(float(x), nd) for x in np.asarray(a, dtype=float).ravel()]


def line_intersection_mm(points: list[np.ndarray], directions: list[np.ndarray]) -> tuple[np.ndarray, float]:
    """The point nearest (least squares) to lines p_k + t d_k, and the conditioning: the
    smallest eigenvalue of sum(I - d d^T) (0 when the lines are all parallel)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for p, d in zip(points, directions):
        d = d / max(float(np.linalg.norm(d)), 1e-12)
        M = np.eye(3) - np.outer(d, d)
        A += M
        b += M @ p
    w = np.linalg.eigvalsh(A)
    if w[0] < 1e-9:
        return np.mean(points, axis=0), 0.0
    return np.linalg.solve(A, b), float(w[0]) if math.isfinite(w[0]) else 0.0
