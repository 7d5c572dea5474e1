"""Lumen mesh (or ordered points) -> one smooth, arc-length-resampled centerline.

The mesh pipeline (all in the twin frame, millimetres)::

    mesh --voxelize + fill (pitch)--> solid --skeletonize (3-D, Lee)--> skeleton voxels
         --26-neighbour graph, minimum spanning tree--> tree --prune spurs < 2 radii--> tree
         --ends, junctions and the chains between them--> tree; per chain (edge):
         --centroids of the mesh's normal cross-sections (every pitch)--> refined points
         --extend leaf ends along the end tangent to the mesh (ray test)--> polyline
         --smoothing spline (smoothing tied to the pitch)--> c(u) --resample by arc length--> edge
         --inlet -> farthest end along the tree--> route points

The default pitch is a quarter of the lumen radius, estimated from the closed mesh as
r = 2 V / A (exact for a long tube); it keeps the skeleton's quantization (~pitch/2) well under the
accuracy target while the voxel grid stays small (the 243 mm helix is ~705 x 155 x 155).

Branches: after pruning, the skeleton is kept as a tree (:func:`_skeleton_graph`: ends,
junctions = forks merged within two radii, voxel chains between them) and every chain becomes
a refined, smoothed edge that meets its junction nodes (:func:`_refine_graph`; the junction
placed where the incident edges' extrapolated ends meet). ``Centerline.graph`` holds that tree
(:class:`vistad.twin.graph.TwinGraph`, numbered outward from the inlet) and ``points_mm`` its
default route: from the inlet (the end nearest ``inlet_mm``, else the widest end) to the end
farthest along the tree, never leaf to leaf. A branched lumen also gets a warning
(``centerline_branches``, with the branch points in mm). One vessel is the one-edge case.

Ordered points (CSV, Slicer curve) skip voxelization: they are fitted with the spline directly.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import networkx as nx
import numpy as np
import structlog
from scipy import interpolate, ndimage

from vistad.errors import InputError
from vistad.twin.graph import GraphEdge, GraphNode, TwinGraph, line_intersection_mm

log = structlog.get_logger(__name__)

RESAMPLE_STEP_MM = 0.25     # output point spacing (DESIGN.md asks for <= 0.5 mm)
PITCH_PER_RADIUS = 0.25     # default voxel pitch = lumen radius / 4
SPUR_RADII = 2.0            # side arms shorter than this many radii are skeleton noise
COARSE_SMOOTHING_PITCH = 0.35  # first spline through the voxel skeleton (tangents only), in pitches
SMOOTHING_PITCH = 0.1  # final spline RMS residual per centroid, in pitches
MAX_VOXELS = 60_000_000     # refuse grids that would not fit comfortably in memory
JUNCTION_TRIM_RADII = 3.5   # cross-sections this close to a junction cut the other branches too
JUNCTION_FIT_RADII = 4.0    # the edge end fitted by a line to place the junction node
WIDER_END = 1.10            # an end this much wider than every other is the inlet (vessels taper)


@dataclass(frozen=True)
class Centerline:
    """An ordered centerline (twin frame, mm), resampled every <= ``RESAMPLE_STEP_MM``."""

    points_mm: np.ndarray                 # (N, 3), first point = inlet end
    length_mm: float
    lumen_radius_mm: float | None = None
    pitch_mm: float | None = None         # voxel pitch (None for point input)
    branch_points_mm: tuple[tuple[float, float, float], ...] = ()
    warnings: tuple[str, ...] = ()
    details: dict[str, Any] = field(default_factory=dict)
    graph: "TwinGraph | None" = None      # the whole skeleton tree (mesh input); points_mm is its default route
    route_nodes: tuple[int, ...] = ()     # graph node ids of the default route, inlet first


# -- public entry points -------------------------------------------------------------------------

def estimate_lumen_radius_mm(mesh) -> float:
    """Lumen radius of a closed tube-like mesh from its volume and area: r = 2 V / A (mm)."""
    area = float(mesh.area)
    vol = abs(float(mesh.volume))
    if not (area > 0 and vol > 0):
        raise InputError("mesh: zero area or volume; expected a closed lumen surface")
    return 2.0 * vol / area


def centerline_from_mesh(
    mesh,
    *,
    pitch_mm: float | None = None,
    inlet_mm: tuple[float, float, float] | np.ndarray | None = None,
    step_mm: float = RESAMPLE_STEP_MM,
    source: str = "mesh",
) -> Centerline:
    """The centerline of a watertight lumen mesh (mm). ``source`` names the input in messages."""
    t0 = time.perf_counter()
    timings: dict[str, float] = {}
    warnings: list[str] = []
    radius = estimate_lumen_radius_mm(mesh)
    pitch = float(pitch_mm) if pitch_mm is not None else PITCH_PER_RADIUS * radius
    if not (math.isfinite(pitch) and pitch > 0):
        raise InputError(f"{source}: pitch {pitch_mm!r} mm, expected a positive number of millimetres")
    n_vox = float(np.prod(np.ceil(mesh.extents / pitch) + 3))
    if n_vox > MAX_VOXELS:
        raise InputError(
            f"{source}: pitch {pitch:.4g} mm gives {n_vox:.3g} voxels for extents {np.round(mesh.extents, 1).tolist()} mm "
            f"(limit {MAX_VOXELS:.0e}); expected a coarser --pitch"
        )
    if pitch > radius:
        warnings.append(f"pitch {pitch:.3g} mm exceeds the lumen radius {radius:.3g} mm; the centerline will be coarse")
        log.warning("centerline_coarse_pitch", source=source, pitch_mm=round(pitch, 4), lumen_radius_mm=round(radius, 4))

    solid, origin = _voxelize(mesh, pitch, source, warnings)
    timings["voxelize_s"] = time.perf_counter() - t0

    t1 = time.perf_counter()
    from skimage.morphology import skeletonize

    skel = skeletonize(solid)
    idx = np.argwhere(skel)
    timings["skeleton_s"] = time.perf_counter() - t1
    if len(idx) < 2:
        raise InputError(f"{source}: the lumen is too small for pitch {pitch:.4g} mm (skeleton has {len(idx)} voxels); expected a finer --pitch")

    t2 = time.perf_counter()
    pts = origin + idx * pitch
    tree = _skeleton_tree(idx, pts)
    _prune_spurs(tree, SPUR_RADII * radius)
    branches = _branch_points(tree, pts, SPUR_RADII * radius)
    inlet = None if inlet_mm is None else _as_point(inlet_mm, "inlet")
    skel = _skeleton_graph(tree, pts, SPUR_RADII * radius)
    timings["graph_s"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    graph, edge_details = _refine_graph(mesh, skel, radius, pitch, step_mm, warnings, source)
    timings["edges_s"] = time.perf_counter() - t3
    graph, route_nodes, inlet_note = _orient_from_inlet(graph, inlet)
    if inlet_note:
        warnings.append(f"{source}: {inlet_note}")
        log.warning("centerline_inlet_guessed", source=source, note=inlet_note)
    route_edges = tuple(graph.edge_between(a, b).id for a, b in zip(route_nodes[:-1], route_nodes[1:]))
    points = route_polyline(graph, route_nodes)
    length = float(np.linalg.norm(np.diff(points, axis=0), axis=1).sum())
    if branches:
        msg = (
            f"{source}: the lumen branches at {len(branches)} point(s) "
            f"{[[round(float(x), 2) for x in b] for b in branches]} mm; the twin keeps the tree (graph: "
            f"{len(graph.nodes)} nodes, {len(graph.edges)} edges) and its default route runs from the inlet "
            f"(node {route_nodes[0]}) to the farthest end (node {route_nodes[-1]}); `vistad twin route` picks another"
        )
        warnings.append(msg)
        log.warning("centerline_branches", source=source, branch_points_mm=[[round(float(x), 2) for x in b] for b in branches],
                    followed="inlet to farthest end", junctions=len(graph.junctions), ends=len(graph.ends))
    timings["total_s"] = time.perf_counter() - t0
    smoothing = SMOOTHING_PITCH * pitch
    details = {
        "method": "voxel skeleton",
        "voxels": int(solid.sum()),
        "grid_shape": [int(x) for x in solid.shape],
        "skeleton_voxels": len(idx),
        "path_voxels": int(sum(d["skeleton_voxels"] for d in edge_details if d["edge"] in route_edges)),
        "spur_prune_mm": round(SPUR_RADII * radius, 4),
        "smoothing_mm": round(smoothing, 4),
        "step_mm": step_mm,
        "junction_trim_mm": round(JUNCTION_TRIM_RADII * radius, 4),
        "route_nodes": [int(n) for n in route_nodes],
        "route_edges": [int(e) for e in route_edges],
        "edges": edge_details,
        "timings_s": {k: round(v, 4) for k, v in timings.items()},
    }
    log.info("centerline_built", source=source, length_mm=round(length, 3), pitch_mm=round(pitch, 4),
             lumen_radius_mm=round(radius, 4), branches=len(branches), edges=len(graph.edges), total_s=round(timings["total_s"], 3))
    return Centerline(
        points_mm=points,
        length_mm=length,
        lumen_radius_mm=radius,
        pitch_mm=pitch,
        branch_points_mm=tuple(tuple(float(x) for x in b) for b in branches),
        warnings=tuple(warnings),
        details=details,
        graph=graph,
        route_nodes=tuple(int(n) for n in route_nodes),
    )


def route_polyline(graph: "TwinGraph", node_path: Sequence[int]) -> np.ndarray:
    """The concatenated edge centerlines along a node path (mm): each edge oriented along the
    path, the shared junction point kept once (edges meet exactly there)."""
    parts: list[np.ndarray] = []
    for a, b in zip(node_path[:-1], node_path[1:]):
        c = graph.edge_between(a, b).from_end(a)
        parts.append(c if not parts else c[1:])
    return np.vstack(parts)


def centerline_from_points(
    points_mm: np.ndarray,
    *,
    smoothing_mm: float = 0.0,
    inlet_mm: tuple[float, float, float] | np.ndarray | None = None,
    step_mm: float = RESAMPLE_STEP_MM,
    source: str = "points",
) -> Centerline:
    """An ordered point list (mm) as a centerline: spline through it, resampled by arc length.

    ``smoothing_mm`` is the RMS distance the spline may keep from the points (0 = interpolate).
    With ``inlet_mm`` the list is reversed when its last point is nearer the inlet than its first.
    """
    p = np.asarray(points_mm, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise InputError(f"{source}: points have shape {list(p.shape)}, expected rows of x, y, z")
    if not np.all(np.isfinite(p)):
        raise InputError(f"{source}: points hold NaN or infinite values")
    if inlet_mm is not None:
        q = _as_point(inlet_mm, "inlet")
        if np.linalg.norm(p[-1] - q) < np.linalg.norm(p[0] - q):
            p = p[::-1]
    points, length = fit_and_resample(p, smoothing_mm=smoothing_mm, step_mm=step_mm, source=source)
    return Centerline(points_mm=points, length_mm=length, details={"method": "points", "input_points": len(p),
                                                                     "smoothing_mm": smoothing_mm, "step_mm": step_mm})


def fit_and_resample(points_mm: np.ndarray, *, smoothing_mm: float, step_mm: float = RESAMPLE_STEP_MM,
                     source: str = "points") -> tuple[np.ndarray, float]:
    """Fit a parametric smoothing spline to ordered points and resample it every <= ``step_mm``.

    The smoothing factor is scipy's ``s = n * smoothing_mm**2`` (the allowed sum of squared
    residuals). Returns (points (N, 3), arc length mm).
    """
    p = np.asarray(points_mm, dtype=float)
    # consecutive duplicates make the chord parameterization singular
    keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-9])
    p = p[keep]
    if len(p) < 2:
        raise InputError(f"{source}: fewer than 2 distinct points; expected an ordered centerline")
    chord = float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
    if chord <= 0:
        raise InputError(f"{source}: the points do not span any length")
    k = min(3, len(p) - 1)
    try:
        spline, u = interpolate.make_splprep(p.T, s=len(p) * smoothing_mm**2, k=k)
    except ValueError as e:
        raise InputError(f"{source}: cannot fit a spline through the points ({e})") from None
    # dense evaluation, then invert s(u) by interpolation
    n_dense = max(2000, int(20 * chord / step_mm))
    ud = np.linspace(u[0], u[-1], n_dense)
    dense = np.asarray(spline(ud)).T
    sd = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    length = float(sd[-1])
    n = max(2, int(math.ceil(length / step_mm)) + 1)
    s = np.linspace(0.0, length, n)
    out = np.asarray(spline(np.interp(s, sd, ud))).T
    if not np.all(np.isfinite(out)):
        raise InputError(f"{source}: spline fit produced non-finite points")
    return out, length


# -- voxels -------------------------------------------------------------------------------------

def _voxelize(mesh, pitch: float, source: str, warnings: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Filled boolean grid (padded by one empty voxel) and the mm position of voxel (0, 0, 0)."""
    vox = mesh.voxelized(pitch)
    vox = vox.fill()
    mat = np.asarray(vox.matrix, dtype=bool)
    origin = np.asarray(vox.translation, dtype=float)
    if not mat.any():
        raise InputError(f"{source}: voxelization at pitch {pitch:.4g} mm is empty; expected a closed lumen mesh")
    labels, n = ndimage.label(mat, structure=np.ones((3, 3, 3), dtype=bool))
    if n > 1:
        sizes = np.bincount(labels.ravel())[1:]
        big = int(np.argmax(sizes)) + 1
        others = sorted((int(x) for i, x in enumerate(sizes, start=1) if i != big), reverse=True)
        vol = pitch**3
        msg = (f"{source}: the voxelized lumen has {n} separate pieces; kept the largest "
               f"({sizes[big - 1] * vol:.1f} mm^3), dropped {[round(o * vol, 2) for o in others]} mm^3")
        warnings.append(msg)
        log.warning("centerline_pieces_dropped", source=source, kept_mm3=round(sizes[big - 1] * vol, 2),
                    dropped_mm3=[round(o * vol, 2) for o in others])
        mat = labels == big
    mat = np.pad(mat, 1)
    return mat, origin - pitch


# -- skeleton graph -----------------------------------------------------------------------------

_HALF_NEIGHBOURS = np.array(
    [(dx, dy, dz) for dx in (-1, 0, 1) for dy in (-1, 0, 1) for dz in (-1, 0, 1) if (dx, dy, dz) > (0, 0, 0)]
)


def _skeleton_tree(idx: np.ndarray, pts: np.ndarray) -> nx.Graph:
    """26-neighbour graph of skeleton voxels reduced to its minimum spanning tree (forest).

    Diagonal steps make small triangles in the 26-neighbour graph; the spanning tree removes them
    so that degree >= 3 means a real fork.
    """
    dims = idx.max(axis=0) + 2
    code = (idx[:, 0] * dims[1] + idx[:, 1]) * dims[2] + idx[:, 2]
    order = np.argsort(code)
    sorted_code = code[order]
    g = nx.Graph()
    g.add_nodes_from(range(len(idx)))
    for off in _HALF_NEIGHBOURS:
        nb = idx + off
        nb_code = (nb[:, 0] * dims[1] + nb[:, 1]) * dims[2] + nb[:, 2]
        pos = np.searchsorted(sorted_code, nb_code)
        pos = np.clip(pos, 0, len(sorted_code) - 1)
        hit = sorted_code[pos] == nb_code
        a = np.nonzero(hit)[0]
        b = order[pos[hit]]
        w = np.linalg.norm(pts[a] - pts[b], axis=1)
        g.add_weighted_edges_from(zip(a.tolist(), b.tolist(), w.tolist()))
    tree = nx.minimum_spanning_tree(g)
    # keep the largest connected skeleton piece (a thin neck can split the skeleton)
    comps = sorted(nx.connected_components(tree), key=len, reverse=True)
    return tree.subgraph(comps[0]).copy()


def _arm_from_leaf(tree: nx.Graph, leaf: int) -> tuple[list[int], float]:
    """Walk from a leaf to the first node of degree != 2; returns (nodes, length mm)."""
    nodes = [leaf]
    length = 0.0
    prev, cur = None, leaf
    while True:
        nbrs = [n for n in tree.neighbors(cur) if n != prev]
        if len(nbrs) != 1:
            break
        nxt = nbrs[0]
        length += tree[cur][nxt]["weight"]
        prev, cur = cur, nxt
        nodes.append(cur)
        if tree.degree(cur) != 2:
            break
    return nodes, length


def _prune_spurs(tree: nx.Graph, min_len_mm: float) -> None:
    """Remove leaf arms shorter than ``min_len_mm`` that end at a fork, until none is left."""
    changed = True
    while changed:
        changed = False
        for leaf in [n for n in tree.nodes if tree.degree(n) == 1]:
            if leaf not in tree or tree.degree(leaf) != 1:
                continue
            nodes, length = _arm_from_leaf(tree, leaf)
            end = nodes[-1]
            if tree.degree(end) >= 3 and length < min_len_mm:
                tree.remove_nodes_from(nodes[:-1])
                changed = True


def _branch_points(tree: nx.Graph, pts: np.ndarray, merge_mm: float) -> list[np.ndarray]:
    """Fork positions (mm): tree nodes of degree >= 3, merged when closer than ``merge_mm``."""
    forks = [pts[n] for n in tree.nodes if tree.degree(n) >= 3]
    merged: list[list[np.ndarray]] = []
    for f in forks:
        for grp in merged:
            if np.linalg.norm(np.mean(grp, axis=0) - f) < merge_mm:
                grp.append(f)
                break
        else:
            merged.append([f])
    return [np.mean(g, axis=0) for g in merged]


@dataclass
class _SkeletonGraph:
    """Key skeleton nodes merged into tree nodes, and the voxel chains between them."""

    kinds: list[str]                      # "end" | "junction", per node
    positions: list[np.ndarray]           # skeleton position (mm)
    chains: list[tuple[int, int, list[int]]]   # (node a, node b, skeleton voxel ids a -> b)
    pts: np.ndarray                       # (n, 3) skeleton voxel positions (mm)


def _skeleton_graph(tree: nx.Graph, pts: np.ndarray, merge_mm: float) -> _SkeletonGraph:
    """Reduce the pruned skeleton tree to ends, junctions and the chains between them.

    Forks joined by a chain shorter than ``merge_mm`` are one junction (a voxel skeleton splits
    a Y into two close forks, a ladder rung of ~a radius); chains inside one junction go.
    """
    deg = dict(tree.degree())
    if len(tree) == 1:
        raise InputError("the lumen skeleton is a single voxel; expected a tube (check the mesh or use a finer --pitch)")
    keys = [n for n in tree.nodes if deg[n] != 2]
    chains: dict[frozenset, list[int]] = {}
    for k in keys:
        for nb in tree.neighbors(k):
            walk = [k, nb]
            prev, cur = k, nb
            while deg[cur] == 2:
                nxt = next(x for x in tree.neighbors(cur) if x != prev)
                prev, cur = cur, nxt
                walk.append(cur)
            chains.setdefault(frozenset((k, cur)), walk)
    # union-find over forks joined by short chains
    parent = {k: k for k in keys}

    def find(x: int) -> int:
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    def chain_len(w: list[int]) -> float:
        return float(np.linalg.norm(np.diff(pts[w], axis=0), axis=1).sum())

    for w in chains.values():
        a, b = w[0], w[-1]
        if deg[a] >= 3 and deg[b] >= 3 and chain_len(w) < merge_mm:
            parent[find(a)] = find(b)
    roots = sorted({find(k) for k in keys})
    index = {r: i for i, r in enumerate(roots)}
    members: dict[int, list[int]] = {}
    for k in keys:
        members.setdefault(index[find(k)], []).append(k)
    kinds = ["junction" if any(deg[m] >= 3 for m in members[i]) else "end" for i in range(len(roots))]
    positions = [pts[members[i]].mean(axis=0) for i in range(len(roots))]
    out = []
    for w in chains.values():
        a, b = index[find(w[0])], index[find(w[-1])]
        if a != b:
            out.append((a, b, w))
    return _SkeletonGraph(kinds, positions, out, pts)


def _refine_graph(mesh, skel: _SkeletonGraph, radius: float, pitch: float, step_mm: float,
                  warnings: list[str], source: str) -> tuple[TwinGraph, list[dict[str, Any]]]:
    """Every skeleton chain -> a refined, smoothed edge centerline that meets its junctions.

    Per edge: the voxel chain loses the part within ``JUNCTION_TRIM_RADII`` radii of a junction
    (there a normal cut also slices the other branches), the rest moves to the mesh's
    cross-section centroids, leaf ends are extended to the cap (as for a single vessel). Each
    junction is then placed where the incident edges' end lines (fitted over the last
    ``JUNCTION_FIT_RADII`` radii) meet, least squares, which is where the branch centerlines
    meet; the skeleton fork instead sits in the crotch, pulled toward the widest gap. Each edge
    is the smoothing spline through [junction] + centroids + [junction], its ends pinned to the
    junction points (the offset, a few hundredths of a mm, blended out over 2 mm).
    """
    trim = JUNCTION_TRIM_RADII * radius
    refined: list[np.ndarray] = []
    edge_radius: list[float | None] = []
    details: list[dict[str, Any]] = []
    for k, (a, b, w) in enumerate(skel.chains):
        path = _chain_points(w, skel)
        keep = np.ones(len(path), dtype=bool)
        for node, _end in ((a, 0), (b, 1)):
            if skel.kinds[node] == "junction":
                keep &= np.linalg.norm(path - skel.positions[node], axis=1) > trim
        core = path[keep]
        radii = np.array([])
        if len(core) >= 4 and float(np.linalg.norm(np.diff(core, axis=0), axis=1).sum()) > 4 * pitch:
            core, radii = _refine_to_sections(mesh, core, radius, pitch, source)
        elif len(core) < 2:
            core = path[len(path) // 2: len(path) // 2 + 1] if len(path) else path
        ends = (skel.kinds[a] == "end", skel.kinds[b] == "end")
        if any(ends) and len(core) >= 2:
            core = _extend_ends(mesh, core, radius, pitch, warnings, source, ends=ends)
        refined.append(core)
        ok = radii[np.isfinite(radii)] if len(radii) else radii
        edge_radius.append(float(np.median(ok)) if len(ok) else None)
        details.append({"edge": k, "skeleton_voxels": len(w), "trimmed_mm": round(trim, 3) if not all(ends) else 0.0})

    # junction positions: least-squares meeting point of the incident edges' end lines
    node_pos = [np.asarray(p, dtype=float) for p in skel.positions]
    for n, kind in enumerate(skel.kinds):
        if kind != "junction":
            continue
        pts_, dirs, tails = [], [], []
        for k, (a, b, _w) in enumerate(skel.chains):
            if n not in (a, b) or len(refined[k]) < 3:
                continue
            c = refined[k] if b == n else refined[k][::-1]      # ordered toward the junction
            d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c[::-1], axis=0), axis=1))])
            tail = c[::-1][d <= JUNCTION_FIT_RADII * radius]
            if len(tail) < 3:
                tail = c[-3:]
            centre = tail.mean(axis=0)
            _, _, vt = np.linalg.svd(tail - centre)
            pts_.append(centre)
            dirs.append(vt[0])
            tails.append(tail[::-1])                            # ordered toward the junction
        if len(pts_) >= 2:
            p, cond = line_intersection_mm(pts_, dirs)
            if cond > 0.05 and np.linalg.norm(p - node_pos[n]) < 2.0 * trim:
                node_pos[n] = _curves_meeting_point(tails, p, 2.0 * trim)
            else:
                log.info("junction_from_skeleton", source=source, node=n, conditioning=round(cond, 4))

    smoothing = SMOOTHING_PITCH * pitch
    edges = []
    for k, (a, b, _w) in enumerate(skel.chains):
        c = refined[k]
        parts = []
        if skel.kinds[a] == "junction":
            parts.append(node_pos[a][None, :])
        parts.append(c)
        if skel.kinds[b] == "junction":
            parts.append(node_pos[b][None, :])
        full = np.vstack(parts)
        pts, _ = fit_and_resample(full, smoothing_mm=smoothing, step_mm=step_mm, source=source)
        if skel.kinds[a] == "junction":
            pts = _pin(pts, node_pos[a])
        if skel.kinds[b] == "junction":
            pts = _pin(pts[::-1], node_pos[b])[::-1]
        edges.append((a, b, pts, edge_radius[k]))
    # ends sit where their edge ends
    for a, b, pts, _r in edges:
        if skel.kinds[a] == "end":
            node_pos[a] = pts[0]
        if skel.kinds[b] == "end":
            node_pos[b] = pts[-1]
    nodes = tuple(GraphNode(i, skel.kinds[i], node_pos[i]) for i in range(len(skel.kinds)))
    graph = TwinGraph(nodes, tuple(GraphEdge(k, a, b, pts, r) for k, (a, b, pts, r) in enumerate(edges)), inlet=0)
    return graph, details


def _curves_meeting_point(tails: list[np.ndarray], start: np.ndarray, reach_mm: float, iterations: int = 30) -> np.ndarray:
    """The point nearest (least squares) to every tail's quadratic extrapolation.

    Each tail (points ordered toward the junction) is fitted by p(t) = a + b t + c t^2 over its
    arc length t (t = 0 at its junction end); the curve is followed up to ``reach_mm`` past the
    end. A straight-line extrapolation across the trimmed gap misses by kappa d^2 / 2 (0.3 mm
    for a 60 mm bend radius over 6 mm); the quadratic follows the bend. Fixed-point iteration
    from ``start`` (the lines' meeting point): x <- mean of each curve's nearest point to x.
    """
    curves = []
    for tail in tails:
        t = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tail, axis=0), axis=1))])
        t = t - t[-1]
        V = np.stack([np.ones_like(t), t, t * t], axis=1)
        coef, *_ = np.linalg.lstsq(V, tail, rcond=None)
        tt = np.arange(t[0], reach_mm, 0.02)
        curves.append(np.stack([np.ones_like(tt), tt, tt * tt], axis=1) @ coef)
    x = np.asarray(start, dtype=float)
    for _ in range(iterations):
        q = [c[int(np.argmin(np.linalg.norm(c - x, axis=1)))] for c in curves]
        nx_ = np.mean(q, axis=0)
        if np.linalg.norm(nx_ - x) < 1e-4:
            x = nx_
            break
        x = nx_
    return x


def _chain_points(w: list[int], skel: _SkeletonGraph) -> np.ndarray:
    return skel.pts[w]


def _pin(pts: np.ndarray, target: np.ndarray, blend_mm: float = 2.0) -> np.ndarray:
    """Move the first point onto ``target``, blending the offset out over ``blend_mm`` of s."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    w = np.clip(1.0 - s / blend_mm, 0.0, 1.0)
    return pts + w[:, None] * (target - pts[0])[None, :]


def _orient_from_inlet(graph: TwinGraph, inlet: np.ndarray | None) -> tuple[TwinGraph, list[int], str]:
    """Renumber the tree outward from its inlet end and orient every edge away from it.

    The inlet is the end nearest ``inlet`` when given; else the widest end when it is at least
    ``WIDER_END`` times wider than every other end (vessels taper away from the heart's side);
    else, on a tie, the end of the tree's longest path whose (x, y, z) sorts first (a
    deterministic guess, noted for a tree with more than two ends). Returns the new graph, the
    default route (inlet -> the farthest end along the tree) as node ids, and the note.
    """
    ends = graph.ends
    note = ""
    if inlet is not None:
        start = min(ends, key=lambda n: float(np.linalg.norm(n.position_mm - inlet))).id
    else:
        width = {n.id: (graph.incident(n.id)[0].radius_mm or 0.0) for n in ends}
        order = sorted(ends, key=lambda n: -width[n.id])
        if len(order) >= 2 and width[order[0].id] >= WIDER_END * width[order[1].id] > 0:
            start = order[0].id
        else:
            a = graph.farthest_end(ends[0].id)
            b = graph.farthest_end(a)
            pa, pb = graph.node(a).position_mm, graph.node(b).position_mm
            start = b if tuple(pb) < tuple(pa) else a
            if len(ends) > 2:
                note = (f"the {len(ends)} ends are about equally wide; took the end at "
                        f"{[round(float(x), 2) for x in graph.node(start).position_mm]} mm as the inlet; pass --inlet X,Y,Z to choose")
    # breadth-first outward from the inlet, children by distance
    dist = graph.distances_from(start)
    order_ids = [start]
    queue = [start]
    seen = {start}
    while queue:
        cur = queue.pop(0)
        kids = sorted((e.other(cur) for e in graph.incident(cur) if e.other(cur) not in seen), key=lambda n: (dist[n], n))
        for kid in kids:
            seen.add(kid)
            order_ids.append(kid)
            queue.append(kid)
    new_id = {old: i for i, old in enumerate(order_ids)}
    nodes = tuple(GraphNode(new_id[n.id], n.kind, n.position_mm) for n in sorted(graph.nodes, key=lambda n: new_id[n.id]))
    edges = []
    for e in graph.edges:
        a, b = new_id[e.from_node], new_id[e.to_node]
        c = e.centerline_mm
        if a > b:
            a, b, c = b, a, c[::-1]
        edges.append((b, a, c, e.radius_mm))
    edges.sort()
    out = TwinGraph(nodes, tuple(GraphEdge(k, a, b, c, r) for k, (b, a, c, r) in enumerate(edges)), inlet=0)
    route = out.node_path(0, out.farthest_end(0))
    return out, route, note


# -- cross-section centroids -----------------------------------------------------------------

def _refine_to_sections(mesh, path: np.ndarray, radius: float, pitch: float, source: str) -> tuple[np.ndarray, np.ndarray]:
    """Replace the voxel-quantized skeleton by centroids of the mesh's cross-sections.

    A first smoothing spline through the skeleton (generous smoothing: it only has to give
    tangents) is sampled every pitch; at each sample p with tangent t the mesh is cut by the plane
    through p normal to t, and the sample moves to the length-weighted centroid of the cut's
    segments within two radii of p (the section outline of this lumen only). The cut is exact
    (no voxel aliasing, which leaves coherent ~0.1 mm wiggles in voxel centroids), and a normal
    cut through a tube or a bend is centred on the true centerline even when t is a little off
    (an oblique cut of a tube is an ellipse about the axis). Also returns each section's radius
    (the length-weighted mean distance of the cut from its centroid; NaN where no cut was used).
    """
    from scipy.spatial import cKDTree

    coarse, _ = fit_and_resample(path, smoothing_mm=COARSE_SMOOTHING_PITCH * pitch, step_mm=pitch, source=source)
    tang = np.gradient(coarse, axis=0)
    tang /= np.linalg.norm(tang, axis=1, keepdims=True)
    tri = np.asarray(mesh.triangles, dtype=float)
    centres = tri.mean(axis=1)
    longest = float(np.sqrt(np.max(np.sum((tri - centres[:, None, :]) ** 2, axis=2))))
    reach = 2.0 * radius
    kd = cKDTree(centres)
    out = coarse.copy()
    radii = np.full(len(coarse), np.nan)
    for k, nbrs in enumerate(kd.query_ball_point(coarse, reach + longest, workers=1)):
        if len(nbrs) < 3:
            continue
        T = tri[nbrs]
        d = (T - coarse[k]) @ tang[k]                      # (m, 3) signed distances to the plane
        a, b = T, np.roll(T, -1, axis=1)                     # edges 0-1, 1-2, 2-0
        da, db = d, np.roll(d, -1, axis=1)
        crosses = da * db < 0
        two = crosses.sum(axis=1) == 2
        if two.sum() < 6:
            continue
        a, b, da, db, crosses = a[two], b[two], da[two], db[two], crosses[two]
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(crosses, da / (da - db), 0.0)
        hits = a + (b - a) * f[..., None]                    # (m, 3 edges, 3)
        order = np.argsort(~crosses, axis=1, kind="stable")[:, :2]   # the two crossing edges
        p0 = np.take_along_axis(hits, order[:, :1, None], axis=1)[:, 0]
        p1 = np.take_along_axis(hits, order[:, 1:2, None], axis=1)[:, 0]
        mid = 0.5 * (p0 + p1)
        near = np.linalg.norm(mid - coarse[k], axis=1) <= reach
        if near.sum() < 6:
            continue
        seg = np.linalg.norm(p1[near] - p0[near], axis=1)
        if seg.sum() <= 0:
            continue
        out[k] = (mid[near] * seg[:, None]).sum(axis=0) / seg.sum()
        radii[k] = float((np.linalg.norm(mid[near] - out[k], axis=1) * seg).sum() / seg.sum())
    return out, radii


# -- ends ---------------------------------------------------------------------------------------

def _extend_ends(mesh, path: np.ndarray, radius: float, pitch: float, warnings: list[str], source: str,
                 ends: tuple[bool, bool] = (True, True)) -> np.ndarray:
    """Extend the skeleton path at both ends to where its end tangent meets the mesh.

    The skeleton of a capped tube stops about one radius short of each cap (and spur pruning may
    shorten it further). The end tangent comes from a line fit over the last ~3 radii of path;
    the ray from the end point along it hits the cap (trimesh ray test), and straight points every
    pitch fill the gap. Over 1-3 mm the vessel's curvature adds well under 0.1 mm of error.
    """
    out = [path]
    for end in (0, 1):
        if not ends[end]:
            continue  # a junction end: the edge meets the junction node instead
        seg = path if end == 1 else path[::-1]
        d = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(seg[::-1], axis=0), axis=1))])
        tail = seg[::-1][d <= 3.0 * radius][::-1]  # last ~3 radii, ordered toward the end
        if len(tail) < 3:
            tail = seg[-3:]
        c = tail.mean(axis=0)
        _, _, vt = np.linalg.svd(tail - c)
        t = vt[0]
        if np.dot(t, tail[-1] - tail[0]) < 0:
            t = -t
        # start the ray from the fitted line (not the quantized voxel) at the end's projection
        origin = c + np.dot(seg[-1] - c, t) * t
        locs, _, _ = mesh.ray.intersects_location(origin[None, :], t[None, :], multiple_hits=False)
        if len(locs) == 0:
            warnings.append(f"{source}: the end tangent at the {'outlet' if end else 'inlet'} end does not meet the mesh; end not extended")
            log.warning("centerline_end_not_extended", source=source, end="outlet" if end else "inlet")
            continue
        dist = float(np.dot(locs[0] - origin, t))
        if dist <= 0 or dist > 4.0 * radius + 2 * pitch:
            # a hit far away means the ray left through the wall of a bend, not through the cap
            warnings.append(f"{source}: {'outlet' if end else 'inlet'} end extension {dist:.2f} mm is implausible; end not extended")
            log.warning("centerline_end_not_extended", source=source, end="outlet" if end else "inlet", dist_mm=round(dist, 3))
            continue
        n = max(1, int(math.ceil(dist / pitch)))
        ext = origin + np.outer(np.linspace(0.0, dist, n + 1)[1:], t)
        ext = np.vstack([origin, ext])
        if end == 1:
            out = out + [ext]
        else:
            out = [ext[::-1]] + out
    return np.vstack(out)


def _as_point(v: Any, name: str) -> np.ndarray:
    try:
        a = np.asarray(v, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        raise InputError(f"{name} {v!r}: expected three numbers x, y, z in mm") from None
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name} {v!r}: expected three finite numbers x, y, z in mm")
    return a
