"""Vessel phantoms with analytic centerlines: the simulated bench's ground truth.

Each phantom is a smooth 3-D curve (twin/world frame, millimetres) with a lumen radius. The
controller never sees these curves: it sees a twin built from the phantom's *mesh* (as a lab
would from a segmentation). Tests compare the twin against the analytic curve.

Names: ``straight``, ``arc``, ``helix`` (the paper's helical phantom: about 183 x 40 x 40 mm,
243 mm of path), ``s_bend`` (tight 6 mm radius), ``sinusoid`` (the paper's sinusoidal test
trajectory), ``flow`` (the 162 mm flow-phantom path) and ``loop`` (a curve whose projection
along z crosses itself, with a 12 mm depth separation at the crossing).

Vessel trees (#17): :class:`TreePhantom` (``tree``: a trunk, two bifurcations, four ends), with
analytic branch curves, the true path to each end (:meth:`TreePhantom.path_phantom`, a linear
Phantom the C-arm renderer can draw) and a union-of-tubes mesh by marching cubes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from typing import Callable

import numpy as np

LUMEN_RADIUS_MM = 1.05  # 2.1 mm inner diameter


@dataclass(frozen=True)
class Phantom:
    name: str
    curve: Callable[[np.ndarray], np.ndarray]  # u in [0, 1] (array) -> (K, 3) mm
    lumen_radius_mm: float = LUMEN_RADIUS_MM
    description: str = ""
    flow_mm_s: float = 0.0  # mean lumen velocity, + toward increasing s
    _dense_n: int = field(default=20001, repr=False)

    # -- arc-length parameterization -------------------------------------------------------
    @cached_property
    def _table(self) -> tuple[np.ndarray, np.ndarray]:
        u = np.linspace(0.0, 1.0, self._dense_n)
        p = self.curve(u)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        return u, s

    @property
    def length_mm(self) -> float:
        return float(self._table[1][-1])

    def u_of_s(self, s_mm: np.ndarray | float) -> np.ndarray:
        u, s = self._table
        return np.interp(np.clip(s_mm, 0.0, s[-1]), s, u)

    def point_at(self, s_mm: np.ndarray | float) -> np.ndarray:
        """c(s) in mm; (3,) for a scalar s, (K, 3) for an array."""
        scalar = np.ndim(s_mm) == 0
        p = self.curve(np.atleast_1d(self.u_of_s(s_mm)))
        return p[0] if scalar else p

    def tangent_at(self, s_mm: np.ndarray | float) -> np.ndarray:
        """Unit dc/ds (analytic up to a 1e-4 mm central difference)."""
        scalar = np.ndim(s_mm) == 0
        s = np.atleast_1d(np.asarray(s_mm, dtype=float))
        h = 1e-3
        a = self.point_at(np.clip(s - h, 0, self.length_mm))
        b = self.point_at(np.clip(s + h, 0, self.length_mm))
        d = b - a
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        return d[0] if scalar else d

    def sample(self, step_mm: float = 0.25) -> np.ndarray:
        """Points every ``step_mm`` of arc length (first and last included): (K, 3)."""
        n = max(2, int(math.ceil(self.length_mm / step_mm)) + 1)
        return self.point_at(np.linspace(0.0, self.length_mm, n))

    # -- surface ---------------------------------------------------------------------------
    def mesh(self, step_mm: float = 0.5, sides: int = 24):
        """A watertight tube (trimesh.Trimesh) of the lumen, capped at both ends."""
        return tube_mesh(self.sample(step_mm), self.lumen_radius_mm, sides=sides)


def tube_mesh(points_mm: np.ndarray, radius_mm: float, sides: int = 24):
    """A closed tube of ``radius_mm`` around a polyline, with flat caps (watertight)."""
    import trimesh

    p = np.asarray(points_mm, dtype=float)
    n = len(p)
    t = np.gradient(p, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    # rotation-minimizing frames (double reflection, Wang et al. 2008)
    ref = np.array([0.0, 0.0, 1.0]) if abs(t[0, 2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    r = np.cross(t[0], ref)
    r /= np.linalg.norm(r)
    frames = [r]
    for i in range(n - 1):
        v1 = p[i + 1] - p[i]
        c1 = v1 @ v1
        rl = frames[-1] - (2.0 / c1) * (v1 @ frames[-1]) * v1
        tl = t[i] - (2.0 / c1) * (v1 @ t[i]) * v1
        v2 = t[i + 1] - tl
        c2 = v2 @ v2
        ri = rl - (2.0 / c2) * (v2 @ rl) * v2 if c2 > 1e-18 else rl
        ri -= (ri @ t[i + 1]) * t[i + 1]
        frames.append(ri / np.linalg.norm(ri))
    R = np.array(frames)
    B = np.cross(t, R)
    ang = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = (np.cos(ang)[None, :, None] * R[:, None, :] + np.sin(ang)[None, :, None] * B[:, None, :]) * radius_mm
    verts = (p[:, None, :] + ring).reshape(-1, 3)
    faces = []
    for i in range(n - 1):
        a0 = i * sides
        b0 = (i + 1) * sides
        for k in range(sides):
            k1 = (k + 1) % sides
            faces.append([a0 + k, b0 + k, b0 + k1])
            faces.append([a0 + k, b0 + k1, a0 + k1])
    c0 = len(verts)
    c1 = c0 + 1
    verts = np.vstack([verts, p[0], p[-1]])
    last = (n - 1) * sides
    for k in range(sides):
        k1 = (k + 1) % sides
        faces.append([c0, k1, k])
        faces.append([c1, last + k, last + k1])
    mesh = trimesh.Trimesh(vertices=verts, faces=np.array(faces), process=True)
    trimesh.repair.fix_normals(mesh)
    return mesh


# -- the phantoms ----------------------------------------------------------------------------

def _straight(u: np.ndarray) -> np.ndarray:
    return np.stack([100.0 * u, np.zeros_like(u), np.zeros_like(u)], axis=1)


def _arc(u: np.ndarray) -> np.ndarray:
    r, sweep = 40.0, math.radians(120.0)
    a = u * sweep
    return np.stack([r * np.sin(a), r * (1 - np.cos(a)), np.zeros_like(u)], axis=1)


# Helix along +x: x = c*theta, y = r*cos(theta), z = r*sin(theta). r = 19 mm and 181 mm of axial
# travel give a 40 x 40 mm cross-section and 183 mm overall with the lumen; 243 mm of path.
_HELIX_R = 19.0
_HELIX_X = 181.0
_HELIX_L = 243.0
_HELIX_THETA = math.sqrt(_HELIX_L**2 - _HELIX_X**2) / _HELIX_R


def _helix(u: np.ndarray) -> np.ndarray:
    th = u * _HELIX_THETA
    return np.stack([_HELIX_X * u, _HELIX_R * np.cos(th), _HELIX_R * np.sin(th)], axis=1)


def _s_bend(u: np.ndarray) -> np.ndarray:
    # straight 20 mm, 90 deg left bend of radius 6, 90 deg right bend of radius 6, straight 20 mm
    r = 6.0
    seg = np.array([20.0, r * math.pi / 2, r * math.pi / 2, 20.0])
    total = seg.sum()
    s = u * total
    out = np.zeros((len(u), 3))
    e = np.cumsum(seg)
    for i, si in enumerate(s):
        if si <= e[0]:
            out[i] = [si, 0, 0]
        elif si <= e[1]:
            a = (si - e[0]) / r
            out[i] = [20 + r * math.sin(a), r * (1 - math.cos(a)), 0]
        elif si <= e[2]:
            a = (si - e[1]) / r
            # centre of the second bend at (20 + r + r, r); start point (20 + r, r)
            cx, cy = 20 + 2 * r, r
            out[i] = [cx - r * math.cos(a), cy + r * math.sin(a), 0]
        else:
            out[i] = [20 + 2 * r + (si - e[2]), 2 * r, 0]
    return out


def _sinusoid(u: np.ndarray) -> np.ndarray:
    # one and a half periods of a 12 mm-amplitude sine over 120 mm
    x = 120.0 * u
    return np.stack([x, 12.0 * np.sin(2 * math.pi * x / 80.0), np.zeros_like(u)], axis=1)


def _flow(u: np.ndarray) -> np.ndarray:
    # the flow phantom's 162 mm path: a gentle S in the x-y plane
    x = 150.0 * u
    return np.stack([x, 14.0 * np.sin(2 * math.pi * u), np.zeros_like(u)], axis=1)


def _loop(u: np.ndarray) -> np.ndarray:
    # an in-plane loop (projection along z crosses itself) lifted 12 mm in z where it crosses
    a = 2 * math.pi * u
    x = 60.0 * u + 18.0 * np.sin(a)
    y = 18.0 * (1 - np.cos(a))
    z = 24.0 * u
    return np.stack([x, y, z], axis=1)


PHANTOMS: dict[str, Phantom] = {
    p.name: p
    for p in (
        Phantom("straight", _straight, description="100 mm straight tube"),
        Phantom("arc", _arc, description="120 deg arc of radius 40 mm"),
        Phantom("helix", _helix, description="helical phantom, ~183 x 40 x 40 mm, 243 mm path (paper's Fig. 4)"),
        Phantom("s_bend", _s_bend, description="S-bend with two 6 mm-radius 90 deg turns"),
        Phantom("sinusoid", _sinusoid, description="sinusoidal test trajectory, 12 mm amplitude"),
        Phantom("flow", _flow, flow_mm_s=11.8, description="flow phantom path, 162 mm; blood at 11.8 mm/s"),
        Phantom("loop", _loop, description="loop whose projection along z crosses itself"),
    )
}


def get_phantom(name: str) -> Phantom:
    try:
        return PHANTOMS[name]
    except KeyError:
        from vistad.errors import InputError

        raise InputError(f"unknown phantom {name!r}; choices: {', '.join(sorted(PHANTOMS))}") from None


# -- branched phantoms (vessel trees) ------------------------------------------------------------

@dataclass(frozen=True)
class TreeBranch:
    """One vessel segment of a tree phantom: a planar arc (heading, curvature in the x-y plane)
    with a constant z slope, from node ``start`` to node ``end`` (twin frame, mm)."""

    name: str
    start: str
    end: str
    origin_mm: tuple[float, float, float]
    heading_deg: float                  # in the x-y plane, from +x toward +y
    length_mm: float                    # in-plane arc length
    curvature_per_mm: float = 0.0       # signed, + turns toward +y
    z_slope: float = 0.0                # dz per mm of in-plane arc
    radius_mm: float = LUMEN_RADIUS_MM

    def curve(self, u: np.ndarray) -> np.ndarray:
        s = np.asarray(u, dtype=float) * self.length_mm
        h0 = math.radians(self.heading_deg)
        k = self.curvature_per_mm
        if abs(k) < 1e-12:
            x, y = s * math.cos(h0), s * math.sin(h0)
        else:
            x = (np.sin(h0 + k * s) - math.sin(h0)) / k
            y = (math.cos(h0) - np.cos(h0 + k * s)) / k
        x0, y0, z0 = self.origin_mm
        return np.stack([x0 + x, y0 + y, z0 + self.z_slope * s], axis=1)

    def end_point(self) -> tuple[float, float, float]:
        return tuple(float(v) for v in self.curve(np.array([1.0]))[0])  # type: ignore[return-value]

    def end_heading_deg(self) -> float:
        return self.heading_deg + math.degrees(self.curvature_per_mm * self.length_mm)

    def phantom(self) -> Phantom:
        return Phantom(self.name, self.curve, lumen_radius_mm=self.radius_mm, description=f"branch {self.name}")


@dataclass(frozen=True)
class TreePhantom:
    """A vessel tree with analytic branch centerlines: the ground truth for branched twins.

    ``branches`` run away from the inlet (each starts where its parent ends). The lumen mesh is
    the union of the tubes as a segmentation would give it: marching cubes of the signed
    distance to the branch curves (flat caps at the ends), so junctions are one clean surface.
    """

    name: str
    branches: tuple[TreeBranch, ...]
    description: str = ""

    @property
    def nodes_mm(self) -> dict[str, np.ndarray]:
        out: dict[str, np.ndarray] = {}
        for b in self.branches:
            out.setdefault(b.start, np.asarray(b.origin_mm, dtype=float))
            out.setdefault(b.end, np.asarray(b.end_point(), dtype=float))
        return out

    def degree(self, node: str) -> int:
        return sum((b.start == node) + (b.end == node) for b in self.branches)

    @property
    def ends(self) -> list[str]:
        return [n for n in self.nodes_mm if self.degree(n) == 1]

    @property
    def junctions(self) -> list[str]:
        return [n for n in self.nodes_mm if self.degree(n) >= 3]

    @property
    def inlet(self) -> str:
        return self.branches[0].start

    def branch(self, name: str) -> TreeBranch:
        for b in self.branches:
            if b.name == name:
                return b
        raise KeyError(name)

    def path_to(self, end: str) -> list[TreeBranch]:
        """The branches from the inlet to node ``end``, in order."""
        by_end = {b.end: b for b in self.branches}
        chain = []
        node = end
        while node in by_end:
            b = by_end[node]
            chain.append(b)
            node = b.start
        return chain[::-1]

    def path_phantom(self, end: str, step_mm: float = 0.05) -> Phantom:
        """The true path from the inlet to ``end`` as one (linear) Phantom: the concatenated
        branch curves, sampled every ``step_mm`` (it has kinks at the junctions)."""
        chain = self.path_to(end)
        pts = [chain[0].phantom().sample(step_mm)]
        for b in chain[1:]:
            pts.append(b.phantom().sample(step_mm)[1:])
        poly = np.vstack(pts)
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
        u_nodes = s / s[-1]

        def curve(u: np.ndarray) -> np.ndarray:
            u = np.asarray(u, dtype=float)
            return np.stack([np.interp(u, u_nodes, poly[:, k]) for k in range(3)], axis=1)

        return Phantom(f"{self.name}:{end}", curve, lumen_radius_mm=chain[-1].radius_mm,
                       description=f"path {self.inlet} -> {end} of {self.name}", _dense_n=len(poly))

    def scene_phantom(self, step_mm: float = 0.05) -> Phantom:
        """The whole tree as ONE polyline for what images it (the C-arm's lumen and framing):
        a depth-first walk from the inlet that runs out along every branch and back along it,
        so the retraced halves lie exactly on the branches and every point of the polyline is
        on the tree (a distance map to it is the distance to the tree). Its arc length is NOT
        a path's: the robot's position comes from :meth:`path_phantom`. Radius: the widest
        branch's (the lumen is nearly invisible; framing only needs the extent)."""
        kids: dict[str, list[TreeBranch]] = {}
        for b in self.branches:
            kids.setdefault(b.start, []).append(b)
        pts: list[np.ndarray] = []

        def walk(node: str) -> None:
            for b in kids.get(node, []):
                c = b.phantom().sample(step_mm)
                pts.append(c)
                walk(b.end)
                pts.append(c[::-1])

        walk(self.inlet)
        poly = np.vstack(pts)
        seg = np.linalg.norm(np.diff(poly, axis=0), axis=1)
        poly = poly[np.concatenate([[True], seg > 1e-9])]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
        u_nodes = s / s[-1]

        def curve(u: np.ndarray) -> np.ndarray:
            u = np.asarray(u, dtype=float)
            return np.stack([np.interp(u, u_nodes, poly[:, k]) for k in range(3)], axis=1)

        return Phantom(f"{self.name}:scene", curve, lumen_radius_mm=max(b.radius_mm for b in self.branches),
                       description=f"every branch of {self.name} (out and back)", _dense_n=len(poly))

    def mesh(self, pitch_mm: float = 0.2):
        """The watertight lumen surface (trimesh.Trimesh, mm): marching cubes of the signed
        distance min_b(|p - c_b| - r_b), each tube closed by a flat cap where it ends at a leaf."""
        import trimesh
        from scipy.spatial import cKDTree
        from skimage.measure import marching_cubes

        allp = np.vstack([b.phantom().sample(1.0) for b in self.branches])
        rmax = max(b.radius_mm for b in self.branches)
        lo = allp.min(axis=0) - rmax - 3 * pitch_mm
        hi = allp.max(axis=0) + rmax + 3 * pitch_mm
        shape = np.ceil((hi - lo) / pitch_mm).astype(int) + 1
        sdf = np.full(tuple(shape), 10.0, dtype=np.float32)
        leaves = set(self.ends)
        for b in self.branches:
            ph = b.phantom()
            dense = ph.sample(0.02)
            band = b.radius_mm + 2 * pitch_mm
            blo = np.maximum(((dense.min(axis=0) - band - lo) / pitch_mm).astype(int), 0)
            bhi = np.minimum(((dense.max(axis=0) + band - lo) / pitch_mm).astype(int) + 2, shape)
            ax = [lo[k] + pitch_mm * np.arange(blo[k], bhi[k]) for k in range(3)]
            grid = np.stack(np.meshgrid(*ax, indexing="ij"), axis=-1).reshape(-1, 3)
            d, _ = cKDTree(dense).query(grid, distance_upper_bound=band + 1.0, workers=1)
            f = np.minimum(d, band + 1.0) - b.radius_mm
            for node, p, t in ((b.start, dense[0], -ph.tangent_at(0.0)), (b.end, dense[-1], ph.tangent_at(ph.length_mm))):
                if node in leaves:
                    f = np.maximum(f, (grid - p) @ t)   # the flat cap: nothing beyond the end plane
            block = sdf[blo[0]:bhi[0], blo[1]:bhi[1], blo[2]:bhi[2]]
            np.minimum(block, f.reshape(block.shape).astype(np.float32), out=block)
        verts, faces, _, _ = marching_cubes(sdf, level=0.0, spacing=(pitch_mm,) * 3)
        mesh = trimesh.Trimesh(vertices=verts + lo, faces=faces[:, ::-1], process=True)
        trimesh.repair.fix_normals(mesh)
        return mesh


def _tree_y2() -> TreePhantom:
    # a trunk along +x (the inlet at the origin, wider), a first bifurcation at its end into A
    # (up-left, bending back) and B, and a second bifurcation at B's end into C and D, which
    # leave the x-y plane a little (so the twin is 3-D); branches 30-45 mm, deflections 25-35 deg
    trunk = TreeBranch("T", "inlet", "J1", (0.0, 0.0, 0.0), 0.0, 45.0, 1.0 / 150.0, radius_mm=1.25)
    j1, h1 = trunk.end_point(), trunk.end_heading_deg()
    a = TreeBranch("A", "J1", "E_A", j1, h1 + 35.0, 40.0, -1.0 / 60.0, z_slope=0.03, radius_mm=1.05)
    b = TreeBranch("B", "J1", "J2", j1, h1 - 30.0, 30.0, 1.0 / 100.0, radius_mm=1.15)
    j2, h2 = b.end_point(), b.end_heading_deg()
    c = TreeBranch("C", "J2", "E_C", j2, h2 + 30.0, 35.0, 0.0, z_slope=0.08, radius_mm=1.05)
    d = TreeBranch("D", "J2", "E_D", j2, h2 - 35.0, 35.0, 1.0 / 80.0, z_slope=-0.08, radius_mm=1.05)
    return TreePhantom("tree", (trunk, a, b, c, d), description="trunk, two bifurcations, four ends (~110 x 35 x 6 mm)")


def _tree_v() -> TreePhantom:
    # HELD OUT (docs/trees.md "Variants"): not used to develop anything, only to check it. Other
    # lengths, radii and split angles than "tree", asymmetric splits (22/42 and 24/40 deg),
    # the second bifurcation on the branch that turns the other way (toward -y), a trunk that
    # curves down and a leaf (B) that bends back hard
    trunk = TreeBranch("T", "inlet", "J1", (0.0, 0.0, 0.0), 5.0, 38.0, -1.0 / 120.0, radius_mm=1.35)
    j1, h1 = trunk.end_point(), trunk.end_heading_deg()
    a = TreeBranch("A", "J1", "J2", j1, h1 - 22.0, 42.0, 1.0 / 90.0, z_slope=-0.04, radius_mm=1.1)
    b = TreeBranch("B", "J1", "E_B", j1, h1 + 42.0, 32.0, -1.0 / 45.0, z_slope=0.05, radius_mm=1.0)
    j2, h2 = a.end_point(), a.end_heading_deg()
    c = TreeBranch("C", "J2", "E_C", j2, h2 + 24.0, 30.0, 0.0, z_slope=0.06, radius_mm=0.95)
    d = TreeBranch("D", "J2", "E_D", j2, h2 - 40.0, 28.0, 1.0 / 60.0, z_slope=-0.06, radius_mm=0.95)
    return TreePhantom("tree_v", (trunk, a, b, c, d), description="held-out variant: asymmetric splits, second bifurcation on the -y branch")


TREE_PHANTOMS: dict[str, TreePhantom] = {t.name: t for t in (_tree_y2(), _tree_v())}


def get_tree_phantom(name: str) -> TreePhantom:
    try:
        return TREE_PHANTOMS[name]
    except KeyError:
        from vistad.errors import InputError

        raise InputError(f"unknown tree phantom {name!r}; choices: {', '.join(sorted(TREE_PHANTOMS))}") from None
