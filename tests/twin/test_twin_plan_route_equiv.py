"""twin.plan.route (lazy vessel checks, the csr graph built once with blocked edges set to inf
in place, a k-d tree for the nearest-centerline distances; rev16c F2) finds the same routes as
the eager search it replaced (every edge checked against the centerline, a dense distance matrix,
as at 3aad9be): the same found / not-found answer and the same length, on random moves of the
shipped flow plan with the robot at random s."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.twin import plan as P

REPO = Path(__file__).resolve().parents[2]


def _dense_vessel_distance(centerline: np.ndarray, X: np.ndarray) -> np.ndarray:
    X = np.atleast_2d(X)
    return np.sqrt(((X[:, None, :] - centerline[None, :, :]) ** 2).sum(-1).min(axis=1))


def _eager_route(a, b, r, lim, start_commanded=True, n_dirs=64):
    """The 3aad9be search: every edge's vessel and robot check before one Dijkstra."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import dijkstra

    if lim.segment_problem(a, b, r, check_step=start_commanded) is None:
        return []
    vdist = lambda X: _dense_vessel_distance(lim.centerline_mm, X)   # noqa: E731
    lo, hi = lim.min_distance_mm, lim.max_distance_mm
    m = min(lim.band_margin_mm, 0.25 * (hi - lo))
    radii = np.unique(np.array([lo + m, 0.5 * (lo + hi), hi - m]))
    dirs = P._fib_sphere(n_dirs)
    N = np.concatenate([r + R * dirs for R in radii])
    ok = np.all(N >= lim.workspace_min_mm, axis=1) & np.all(N <= lim.workspace_max_mm, axis=1)
    N = N[ok & (vdist(N) >= lim.clearance_mm)]
    nodes = np.concatenate([a[None], b[None], N])
    K = len(nodes)
    vd, rd = vdist(nodes), np.linalg.norm(nodes - r, axis=1)
    ii, jj = np.triu_indices(K, 1)
    L = np.linalg.norm(nodes[jj] - nodes[ii], axis=1)
    keep = ((L <= lim.max_step_mm + 1e-6) | ((ii == 0) & (not start_commanded))) & ~((ii == 0) & (jj == 1))
    ii, jj, L = ii[keep], jj[keep], L[keep]
    C = lim.centerline_mm[:: max(1, len(lim.centerline_mm) // 120)]
    A, B = nodes[ii], nodes[jj]
    dv = P._seg_point_distance(A, B, C).min(axis=1)
    need_v = np.minimum(lim.clearance_mm, np.minimum(vd[ii], vd[jj])) + 0.2 - P._TOL_MM
    dr = P._seg_point_distance(A, B, r[None])[:, 0]
    need_r = np.minimum(lo, np.minimum(rd[ii], rd[jj])) - P._TOL_MM
    good = (dv >= need_v) & (dr >= need_r)
    ii, jj, L = ii[good], jj[good], L[good]
    w = L * (1.0 + (lo / np.minimum(rd[ii], rd[jj])) ** 4)
    G = csr_matrix((np.concatenate([w, w]), (np.concatenate([ii, jj]), np.concatenate([jj, ii]))), shape=(K, K))
    dist, pred = dijkstra(G, indices=0, return_predecessors=True)
    if not np.isfinite(dist[1]):
        return None
    path, k = [], int(pred[1])
    while k > 0:
        path.append(k)
        k = int(pred[k])
    pts = [nodes[k] for k in reversed(path)]
    chain = [a] + pts + [b]
    if any(lim.waypoint_problem(p, r) for p in pts) or any(
            lim.segment_problem(p, q, r, check_step=start_commanded or n > 0) for n, (p, q) in enumerate(zip(chain[:-1], chain[1:]))):
        return None
    return pts


def _length(a, W, b):
    c = [a] + list(W) + [b]
    return sum(float(np.linalg.norm(q - p)) for p, q in zip(c[:-1], c[1:]))


def test_the_vessel_distance_is_the_dense_one():
    rng = np.random.default_rng(1)
    cl = np.cumsum(rng.normal(0, 2, (300, 3)), axis=0)
    lim = P.RouteLimits(cl, 40.0, 120.0, np.full(3, -1e3), np.full(3, 1e3), 60.0, 40.0)
    X = rng.normal(0, 50, (500, 3))
    assert np.allclose(lim.vessel_distance(X), _dense_vessel_distance(cl, X), rtol=0, atol=1e-9)


@pytest.mark.parametrize("files, plan", [("etc/examples/flow.toml", "flow"), ("etc/examples/sinusoid.toml", "sinusoid")])
def test_the_route_is_the_eager_searchs_on_random_moves(files, plan):
    from tests.actuation.test_planned_session5 import _effective

    cfg, ctx, faults = _effective([files], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/{plan}/plan.json"'])
    act = cfg.selection("actuation").create(ctx)
    lim, tw = act._limits, act.twin
    rng = np.random.default_rng(0)
    poses = [np.asarray(p.position_mm, float) for p in act.plan.poses]
    diffs, searched = [], 0
    for _ in range(8):
        a, b = rng.choice(len(poses), 2, replace=False)
        P0 = poses[a] + rng.normal(0, 15, 3)
        robot = np.asarray(tw.point_at(rng.uniform(0, tw.length_mm)), float)
        for sc in (False, True):
            try:
                W = P.route(P0, poses[b], robot, lim, start_commanded=sc)
            except InputError:
                W = None
            E = _eager_route(P0, poses[b], robot, lim, start_commanded=sc)
            searched += W is None or len(W) > 0
            if (W is None) != (E is None):
                diffs.append(("found/not", a, b, sc, W is None, E is None))
            elif W is not None and abs(_length(P0, W, poses[b]) - _length(P0, E, poses[b])) > 1e-6:
                diffs.append(("length", a, b, sc, _length(P0, W, poses[b]), _length(P0, E, poses[b])))
    assert searched >= 4, "too few moves needed a search to compare anything"
    assert not diffs, diffs


def test_the_search_builds_its_graph_once_however_many_lazy_passes(monkeypatch):
    """rev16c F2: a lazy pass blocks edges in place (inf weights); rebuilding the csr matrix on
    every pass was a quarter of a search. This move needs several passes (edges along the
    vessel are blocked one path at a time)."""
    import scipy.sparse
    import scipy.sparse.csgraph as csgraph

    from tests.actuation.test_planned_session5 import _effective

    cfg, ctx, faults = _effective(["etc/examples/flow.toml"], ['actuation.use="planned"', f'actuation.planned.plan="{REPO}/etc/phantoms/flow/plan.json"'])
    act = cfg.selection("actuation").create(ctx)
    lim, tw = act._limits, act.twin
    builds, passes = [0], [0]
    real_csr, real_dijkstra = scipy.sparse.csr_matrix, csgraph.dijkstra

    def csr(*a, **k):
        builds[0] += 1
        return real_csr(*a, **k)

    def dijkstra(*a, **k):
        passes[0] += 1
        return real_dijkstra(*a, **k)

    monkeypatch.setattr(scipy.sparse, "csr_matrix", csr)
    monkeypatch.setattr(csgraph, "dijkstra", dijkstra)
    rng = np.random.default_rng(0)
    poses = [np.asarray(p.position_mm, float) for p in act.plan.poses]
    most = (0, 0)
    for _ in range(8):
        a, b = rng.choice(len(poses), 2, replace=False)
        robot = np.asarray(tw.point_at(rng.uniform(0, tw.length_mm)), float)
        builds[0] = passes[0] = 0
        try:
            P.route(poses[a] + rng.normal(0, 15, 3), poses[b], robot, lim, start_commanded=False)
        except InputError:
            pass
        assert builds[0] <= 1, f"{builds[0]} graph builds for {passes[0]} passes"
        most = max(most, (passes[0], builds[0]))
    assert most[0] >= 2, "no move needed more than one pass: nothing compared"
