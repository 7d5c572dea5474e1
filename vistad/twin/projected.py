"""The twin's centerline as the C-arm sees it, and the midpoint rule with hysteresis.

Both twin-constrained localizers (milestone, kalman) resample the centerline on a uniform arc
length grid, project it once through the registration and search the resulting 2-D polyline
(image pixels, each vertex tagged with its s in twin millimetres). :class:`ProjectedCenterline`
is that polyline, built once per localizer; :func:`milestone_with_hysteresis` is the one
definition of "which milestone is s in", used by the localizers on measured s and by replay and
the tests on the true s.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, TYPE_CHECKING, NamedTuple

import numpy as np
import structlog

from vistad.errors import InputError

_log = structlog.get_logger(__name__)

if TYPE_CHECKING:
    from vistad.twin.model import Twin
    from vistad.twin.projection import Projection


def milestone_with_hysteresis(milestone_s_mm: np.ndarray, current: int | None, s_mm: float, hysteresis_mm: float) -> int:
    """The paper's midpoint rule with a hysteresis band, as a pure function of the previous index.

    From ``current`` the index rises to j while s > (s_{j-1} + s_j)/2 + h and falls to j while
    s < (s_j + s_{j+1})/2 - h. With ``current`` None (no previous state) it is the plain midpoint
    rule (the milestone whose Voronoi cell along s holds s).
    """
    ms = np.asarray(milestone_s_mm, dtype=float)
    mids = 0.5 * (ms[:-1] + ms[1:])
    if current is None:
        return int(np.searchsorted(mids, s_mm, side="left"))
    up = int(np.searchsorted(mids + hysteresis_mm, s_mm, side="left"))      # highest index reachable upward
    down = int(np.searchsorted(mids - hysteresis_mm, s_mm, side="right"))   # lowest index reachable downward
    if up > current:
        return up
    if down < current:
        return down
    return int(current)


class ProjectedCenterline:
    """The twin centerline every ``step_mm`` of s, in the twin frame (``xyz_mm``) and projected
    to image pixels (``uv_px``), with the segment geometry for nearest-point searches.

    ``s_mm``: (n,) uniform arc lengths 0..L; ``xyz_mm``: (n, 3); ``uv_px``: (n, 2);
    ``seg_a``/``seg_d``/``seg_dd``: segment starts, directions and squared lengths (pixels).
    Raises InputError when the registration maps part of the twin to non-finite pixels (the
    twin behind the source), naming what to check.
    """

    def __init__(self, twin: "Twin", projection: "Projection", step_mm: float) -> None:
        L = float(twin.length_mm)
        n = max(2, int(math.ceil(L / step_mm)) + 1)
        self.length_mm = L
        self.step_mm = L / (n - 1)
        self.s_mm = np.linspace(0.0, L, n)
        self.xyz_mm = np.asarray(twin.point_at(self.s_mm), dtype=float)
        self.uv_px = np.asarray(projection.project(self.xyz_mm), dtype=float)
        if not np.all(np.isfinite(self.uv_px)):
            raise InputError("registration projects part of the twin to non-finite pixels (behind the source?); check the registration file")
        self.seg_a = self.uv_px[:-1]
        self.seg_d = np.diff(self.uv_px, axis=0)
        self.seg_dd = np.maximum((self.seg_d**2).sum(axis=1), 1e-12)
        self._projection = projection

    def __len__(self) -> int:
        return len(self.s_mm)

    def derivative_px_per_mm(self) -> np.ndarray:
        """d(projection)/ds at every vertex, (n, 2) pixels per mm of s: J_Pi(c(s)) c'(s)."""
        dc = np.gradient(self.xyz_mm, self.s_mm, axis=0)
        return np.array([np.asarray(self._projection.jacobian(p), dtype=float) @ d for p, d in zip(self.xyz_mm, dc)])

    def mm_per_px(self) -> np.ndarray:
        """The registration's scale at every vertex (mm per pixel)."""
        return np.array([float(self._projection.mm_per_px(p)) for p in self.xyz_mm])

    def nearest_px(self, u: float, v: float, s_lo: float, s_hi: float) -> tuple[float, float]:
        """(s mm, distance px) of the projected centerline point nearest to (u, v) with s in
        [s_lo, s_hi] (clamped to [0, L])."""
        n = len(self.seg_a)
        j0 = max(0, int(np.searchsorted(self.s_mm, s_lo, side="right")) - 1)
        j1 = min(n, int(np.searchsorted(self.s_mm, s_hi, side="left")) + 1)
        if j1 <= j0:
            j0, j1 = max(0, min(j0, n - 1)), max(1, min(j0, n - 1) + 1)
        a, d = self.seg_a[j0:j1], self.seg_d[j0:j1]
        pu, pv = u - a[:, 0], v - a[:, 1]
        t = np.clip((pu * d[:, 0] + pv * d[:, 1]) / self.seg_dd[j0:j1], 0.0, 1.0)
        du, dv = pu - t * d[:, 0], pv - t * d[:, 1]
        d2 = du * du + dv * dv
        k = int(np.argmin(d2))
        j = j0 + k
        return float(self.s_mm[j] + t[k] * (self.s_mm[j + 1] - self.s_mm[j])), math.sqrt(float(d2[k]))

    def at(self, s_mm: float) -> tuple[float, float]:
        """The projected point at arc length s (pixels), linear between vertices."""
        return (float(np.interp(s_mm, self.s_mm, self.uv_px[:, 0])), float(np.interp(s_mm, self.s_mm, self.uv_px[:, 1])))


class BranchMatch(NamedTuple):
    """A detection's nearest point on a branch not taken: route junction index ``junction``
    (into ``route.junctions``), graph ``edge``, ``b_mm`` along the branch from the junction,
    ``dist_px`` from the detection."""

    junction: int
    edge: int
    b_mm: float
    dist_px: float


def back_out_reachable(off: BranchMatch, s_junction_mm: float, s_mm: float, dt_s: float, max_speed_mm_s: float, margin_mm: float,
                       max_dt_s: float = math.inf) -> bool:
    """Whether a robot last seen ``off.b_mm`` into a branch not taken (``dt_s`` ago) can be at
    route arc length ``s_mm`` now: the way back runs through the junction (s_junction_mm), so
    the path is b + |s - s_k| and must not exceed max_speed * min(dt, max_dt) + margin.

    Why: a latched wrong turn is cleared only by on-route evidence the robot can have produced.
    A brighter blob on the route (a distractor, a second robot, an instrument) near the
    junction while the robot is still deep in the wrong branch would otherwise end the
    off-route state, and the reverse policy's retry would then drive forward from the branch.
    Why the cap ``max_dt_s``: a robot deeper in a branch than the detector's band is not seen
    at all, so "unseen for a long time" is the usual state of a wrong turn; without the cap any
    blob on the route would become "reachable" after (b + |s - s_k|) / max_speed seconds."""
    return off.b_mm + abs(s_mm - s_junction_mm) <= max_speed_mm_s * min(max(0.0, dt_s), max_dt_s) + margin_mm


class _Track:
    """One static-blob track: first position ``pos_mm``, frames seen ``n``, last frame time
    ``t_last``, whether it was first seen where the robot could not have been
    (``born_unreachable``), and whether it ever served as the robot's own evidence (``robot``:
    such a track is never a parked blob, even if the robot then stops)."""

    __slots__ = ("pos_mm", "n", "t_last", "born_unreachable", "robot", "not_robot", "t_mark_s", "n_mark")

    def __init__(self, pos_mm: float, t: float, born_unreachable: bool) -> None:
        self.pos_mm = pos_mm
        self.n = 1
        self.t_last = t
        self.born_unreachable = born_unreachable
        self.robot = False
        self.not_robot = False   # its latch was withdrawn (LatchWitness): parked for a bounded time (StaticBlobs.mark_not_robot)
        self.t_mark_s = 0.0      # when it was so marked ...
        self.n_mark = 0          # ... and its frame count then


def retract_if_parked(off: BranchMatch | None, off_track, blobs: "StaticBlobs", stats: dict, seq: int, t: float,
                      witness: "LatchWitness | None" = None) -> bool:
    """True when a latch set by a blob first seen where the robot could not be has since stayed
    put long enough to count as parked (:class:`StaticBlobs`): it was a parked blob, not the
    robot, and the caller withdraws the latch (else the blob, continuous with itself, would hold
    it forever while the robot is seen on the route: tree_v bench seed 204, rev17c follow-up).
    Counts ``off_route_retracted`` and forgets the route blobs; shared by both localizers. Never
    for a (junction, edge) whose latch was already withdrawn once this run (``witness``,
    :attr:`LatchWitness.spent`): a second latch there is taken as real (rev17e item 3)."""
    if off is None or off_track is None or not blobs.parked(off_track):
        return False
    if witness is not None and (off.junction, off.edge) in witness.spent:
        return False
    stats["off_route_retracted"] += 1
    _log.warning("off_route_retracted", seq=seq, t=round(t, 4), junction=off.junction, edge=off.edge, into_mm=round(off.b_mm, 2))
    blobs.reset("route")
    return True


#: the witness's "the robot moves" window (s): the net displacement is measured over the chain's
#: sightings of the last WITNESS_WINDOW_S seconds only, so detector noise cannot accumulate into
#: it however long the latch holds (rev17e item 1: a cumulative min/max of 0.1 mm noise passed
#: 0.5 mm within 1-12 s). 1 s: a robot at >= 2 mm/s shows the 2 mm default within it; a route
#: object breathing +-1 mm at 0.25 Hz moves at most 2 sin(pi/4) = 1.41 mm within it.
WITNESS_WINDOW_S = 1.0
#: how long a withdrawn latch's branch track stays excused (s) while seen only sporadically
#: (StaticBlobs.mark_not_robot): one reverse-and-retry cycle of the off-route policy near the
#: junction (tree_v seed 204 came back within ~3 s); after that it is judged afresh.
NOT_ROBOT_S = 10.0


class LatchWitness:
    """Evidence that an unconfirmed latch was not the robot: the robot seen on the route,
    continuous with where it was before the latch, and moving along it. A heuristic
    with stated limits (docs/trees.md), not a proof.

    Why (tree_v bench seed 204, rev17c follow-up): a transient blob (one frame, confidence 0.29)
    3.7 mm into a branch whose junction was 8 mm ahead of the robot was new, so a wrong turn; the
    robot, seen on the route all along, was then never back-out reachable from the blob (3.7 + 8
    mm > the capped reach), and the blob, never seen again, never became parked: a stale
    off-route HOLD until the run's time limit. A latch qualifies for withdrawal only when its
    first evidence was unreachable from the pre-latch state (:meth:`start` is called only then),
    it is never confirmed (:meth:`confirm`: any later non-parked evidence in the latched branch)
    and no latch of the same (junction, edge) was withdrawn before in this run (:attr:`spent`:
    a second latch there is taken as real, rev17e item 3). It is withdrawn once, after >=
    ``min_frames`` frames with a route candidate continuous with the pre-latch state (a chain:
    each within max_speed * min(dt, cap) + margin of the previous sighting; candidates on or
    near a route blob known to be static are not taken: a clip that captured the pre-latch
    state is one after ``min_frames`` frames), when the chain has moved ``travel_mm`` NET and
    one way (:func:`_one_way_travel_mm`) within its sightings of the last
    :data:`WITNESS_WINDOW_S` s (a robot moving along the route; a parked or jittering route
    object stays within its noise, however long the latch holds).

    Limits (docs/trees.md): a robot slower than travel_mm / WITNESS_WINDOW_S (2 mm/s by
    default) on the route keeps a false latch (HOLD side); a route object that moves more than
    travel_mm within the window (a large respiratory excursion, another instrument) while the
    robot is unseen in the branch can still withdraw a real wrong turn first seen unreachable,
    once per (junction, edge) per run."""

    def __init__(self, max_speed_mm_s: float, margin_mm: float, cap_s: float, min_frames: int, travel_mm: float) -> None:
        self.max_speed_mm_s = float(max_speed_mm_s)
        self.margin_mm = float(margin_mm)
        self.cap_s = float(cap_s)
        self.min_frames = int(min_frames)
        self.travel_mm = float(travel_mm)
        self.spent: set[tuple[int, int]] = set()   # (junction, edge) already withdrawn once this run
        self.clear()

    def forget(self) -> None:
        """A full reset (a new run): no branch has been withdrawn yet."""
        self.spent.clear()
        self.clear()

    def clear(self) -> None:
        self.active = False
        self.s_mm = 0.0          # the chain's last route sighting (route s, mm) ...
        self.t_s = 0.0           # ... and its time
        self.det: Any = None     # ... and its detection
        self.frames = 0          # frames after the latch with a continuous route sighting
        self.s_pre_mm = 0.0      # the pre-latch spot (logged)
        self.t_latch_s = 0.0
        self._hist: deque[tuple[float, float, float]] = deque()   # (t_s, s_mm, frame_dt_s) of the chain's sightings
        self._t_frame_s: float | None = None   # the last frame observed (taken or not)

    def start(self, s_pre_mm: float, t_pre_s: float, t_latch_s: float) -> None:
        """A new latch whose first evidence the robot could not have produced; the pre-latch
        state (route s at time t_pre_s) anchors the chain."""
        self.clear()
        self.active = True
        self.s_mm, self.t_s, self.t_latch_s = float(s_pre_mm), float(t_pre_s), float(t_latch_s)
        self.s_pre_mm = float(s_pre_mm)

    def confirm(self) -> None:
        """Later branch evidence: the latch may be the robot's, it is never withdrawn."""
        self.clear()

    def observe(self, projected: ProjectedCenterline, cands: list, t_s: float, gate_px: float) -> bool:
        """One frame after the latch with no non-parked branch evidence: extend the chain with the
        route candidate nearest to its last sighting, if it is within reach (``cands``: the
        frame's candidates, less those on or near a static route blob). True when the latch is
        to be withdrawn (:attr:`s_mm`, :attr:`t_s`, :attr:`det` then say where the robot is)."""
        if not self.active or t_s <= self.t_latch_s:
            return False
        # the time since the previous FRAME (a sighting or not): a step is counted at most what
        # the robot can move in it, so a hop across frames whose candidates were skipped (near a
        # parked track) counts one frame's worth, not the gap's (rev17g: a clip's outlier, its
        # neighbour 1-2 mm away or a breathing clip's next cell, reached after 3 skipped frames,
        # counted 2-2.4 mm in one step and withdrew real wrong turns)
        frame_dt_s = t_s - (self._t_frame_s if self._t_frame_s is not None else self.t_latch_s)
        self._t_frame_s = t_s
        reach = self.max_speed_mm_s * min(max(0.0, t_s - self.t_s), self.cap_s) + self.margin_mm
        best = None
        for c in cands:
            s_c, d = projected.nearest_px(float(c.u_px), float(c.v_px), self.s_mm - reach - 5.0, self.s_mm + reach + 5.0)
            if d <= gate_px and abs(s_c - self.s_mm) <= reach and (best is None or abs(s_c - self.s_mm) < abs(best[0] - self.s_mm)):
                best = (s_c, c)
        if best is None:
            return False
        self.s_mm, self.det = best
        self.t_s = t_s
        self.frames += 1
        h = self._hist
        h.append((t_s, self.s_mm, frame_dt_s))
        while h and h[0][0] < t_s - WITNESS_WINDOW_S:
            h.popleft()
        if self.frames < self.min_frames:
            return False
        return _one_way_travel_mm(list(h), 0.25 * self.travel_mm, self.max_speed_mm_s, self.cap_s) >= self.travel_mm


def _one_way_travel_mm(hist: list[tuple[float, float, float]], back_tol_mm: float, max_speed_mm_s: float, cap_s: float) -> float:
    """The largest net displacement, ending at the last sample, of a run of (t_s, s_mm,
    frame_dt_s) samples that goes one way (no step back by more than ``back_tol_mm``, the
    noise), each step counted at most max_speed * min(dt, frame_dt, cap) (dt: since the previous
    sample; frame_dt: since the frame before this sample): so noise, or a chain that
    hops between two static blobs (each hop within the reach's margin), or across frames whose
    candidates were skipped, is not travel, while a robot reversing through its earlier spot,
    seen frame after frame, is."""
    best = 0.0
    up = down = 0.0              # the run's displacement up (down) from sample i to the last ...
    go_up = go_down = True       # ... while it is still one way
    for i in range(len(hist) - 2, -1, -1):
        t0, s0, _ = hist[i]
        t1, s1, frame_dt_s = hist[i + 1]
        step = s1 - s0
        lim = max_speed_mm_s * min(max(0.0, min(t1 - t0, frame_dt_s)), cap_s)
        go_up = go_up and step >= -back_tol_mm
        go_down = go_down and step <= back_tol_mm
        if not (go_up or go_down):
            break
        up += min(step, lim)
        down += max(step, -lim)
        if go_up:
            best = max(best, up)
        if go_down:
            best = max(best, -down)
    return best


def withdraw_unconfirmed(off: BranchMatch | None, off_track: Any, witness: LatchWitness, projected: ProjectedCenterline, cands: list,
                         t: float, gate_px: float, blobs: "StaticBlobs", stats: dict, seq: int) -> bool:
    """True when an unconfirmed latch (first evidence unreachable) is withdrawn this frame: the
    robot is seen on the route, continuous with its pre-latch track, and moving
    (:class:`LatchWitness`; ``cands`` already less the candidates on or near static route
    blobs). Once per (junction, edge) per run (:attr:`LatchWitness.spent`). Counts
    ``off_route_withdrawn``, logs it (junction, edge), marks the latch's blob track as excused
    for a bounded time (:meth:`StaticBlobs.mark_not_robot`) and forgets the route blobs; the
    caller re-anchors its state at ``witness.s_mm``. Shared by both localizers."""
    if off is None or not witness.active or (off.junction, off.edge) in witness.spent:
        return False
    if not witness.observe(projected, cands, t, gate_px):
        return False
    witness.spent.add((off.junction, off.edge))
    if off_track is not None:
        blobs.mark_not_robot(off_track, t)
        stats["off_route_not_robot_marks"] += 1
    stats["off_route_withdrawn"] += 1
    _log.warning("off_route_withdrawn", seq=seq, t=round(t, 4), junction=off.junction, edge=off.edge, into_mm=round(off.b_mm, 2),
                 s_mm=round(witness.s_mm, 3), s_pre_mm=round(witness.s_pre_mm, 3), frames=witness.frames)
    blobs.reset("route")
    return True


class StaticBlobs:
    """Blobs that stay put: the persistence rule that tells a parked distractor from the robot.

    Keys are a branch not taken ``(junction, edge)`` (position b, mm from the junction) or
    ``"route"`` (position s, route arc length). A detection joins the track of its key whose
    first position is within ``tol_mm`` (the detection noise); otherwise it starts a new one. A
    track is *parked* once it has been seen in >= ``min_frames`` frames, all within ``tol_mm``
    of its first position, that first sighting being where the robot could not have been
    (``reachable`` False when it was observed) and the track never having been taken as the
    robot's own evidence (:meth:`mark_robot`).

    Why persistence and not the distance from the state alone: the state can itself sit on a
    distractor (a brighter blob on the route captures it as the robot passes), and every real
    branch detection then looks "far" from it. A robot moving at v covers tol in tol / v, so it
    never stays ``min_frames`` frames within tol unless it (nearly) stops; and a robot that
    stops right after being flagged is on a track already marked as the robot's. Residual (see
    docs/trees.md): a robot that stops exactly (within tol) on a parked blob's position is
    taken for the blob while it stays there.
    """

    def __init__(self, tol_mm: float, min_frames: int, max_tracks: int = 64) -> None:
        self.tol_mm = float(tol_mm)
        self.min_frames = int(min_frames)
        self.max_tracks = int(max_tracks)
        self._tracks: dict[Any, list[_Track]] = {}

    def reset(self, key: Any = None) -> None:
        """Forget every track (``key`` None) or those of one key."""
        if key is None:
            self._tracks.clear()
        else:
            self._tracks.pop(key, None)

    def _find(self, key: Any, pos_mm: float) -> _Track | None:
        best = None
        for tr in self._tracks.get(key, ()):
            d = abs(pos_mm - tr.pos_mm)
            if d <= self.tol_mm and (best is None or d < abs(pos_mm - best.pos_mm)):
                best = tr
        return best

    def observe(self, key: Any, pos_mm: float, t: float, reachable: bool) -> _Track:
        """Record one detection of this frame (time t) at ``pos_mm`` on ``key``; its track."""
        tr = self._find(key, pos_mm)
        if tr is not None and tr.not_robot and (t - tr.t_mark_s > NOT_ROBOT_S or tr.n - tr.n_mark >= self.min_frames):
            # an excused track (a withdrawn latch's) seen again for min_frames frames, or after
            # NOT_ROBOT_S: no longer excused; it is forgotten, and this sighting judged afresh
            # (rev17e item 2: a robot stuck at that spot must not be ignored for good)
            self._tracks[key].remove(tr)
            tr = None
        if tr is None:
            tr = _Track(float(pos_mm), t, not reachable)
            lst = self._tracks.setdefault(key, [])
            lst.append(tr)
            if sum(len(v) for v in self._tracks.values()) > self.max_tracks:
                # the least recently seen track goes (a robot moving in a branch leaves one per frame)
                k_old, i_old = min(((k, i) for k, v in self._tracks.items() for i in range(len(v))),
                                   key=lambda ki: self._tracks[ki[0]][ki[1]].t_last)
                del self._tracks[k_old][i_old]
        elif t > tr.t_last:
            tr.n += 1
            tr.t_last = t
        return tr

    def parked(self, tr: _Track) -> bool:
        return tr.not_robot or (tr.born_unreachable and not tr.robot and tr.n >= self.min_frames)   # not_robot: expired in observe()

    def mark_not_robot(self, tr: _Track, t_s: float) -> None:
        """The track set a latch that was withdrawn because the robot was seen elsewhere, on the
        route, moving (:func:`withdraw_unconfirmed`): excused (parked) while it comes back only
        sporadically, for at most :data:`NOT_ROBOT_S` s and fewer than ``min_frames`` more
        frames; then forgotten (:meth:`observe`), so that a blob that keeps being seen there
        (a robot stuck in that branch) is judged afresh and latches again, and that second
        latch is not withdrawn (LatchWitness.spent). Why excused at all: tree_v seed 204, the
        same faint blob came back each time the retry brought the robot 8 mm before the
        junction and each time it latched and spent a retry. Also a track once taken for the
        robot (seed 208: the robot's own earlier wrong turn passed that spot)."""
        tr.not_robot = True
        tr.t_mark_s = float(t_s)
        tr.n_mark = tr.n

    def near_parked(self, key: Any, pos_mm: float, dist_mm: float) -> bool:
        """Whether a parked track of ``key`` lies within ``dist_mm`` of ``pos_mm``."""
        return any(abs(pos_mm - tr.pos_mm) <= dist_mm and self.parked(tr) for tr in self._tracks.get(key, ()))

    def near_unreachable(self, key: Any, pos_mm: float, dist_mm: float) -> bool:
        """Whether a track of ``key`` first seen where the robot could not be lies within
        ``dist_mm`` of ``pos_mm``: a candidate there may be that object, jittering or breathing,
        not the robot (rev17e item 4), until it is ``dist_mm`` away from every such spot."""
        return any(tr.born_unreachable and abs(pos_mm - tr.pos_mm) <= dist_mm for tr in self._tracks.get(key, ()))

    def mark_robot(self, tr: _Track) -> None:
        tr.robot = True


def branch_reachable(branches: "ProjectedBranches", m: BranchMatch, from_mm: Any, dt_s: float, max_speed_mm_s: float, margin_mm: float) -> bool:
    """Whether a robot last at ``from_mm`` (twin mm: the state's position on the route) ``dt_s``
    ago can be where branch match ``m`` puts it now: the straight distance (never more than the
    way there, so the robot's own entry always passes) within max_speed * dt + margin.

    Why: every candidate is tested against the branches (a brighter blob on the route must not
    hide a wrong turn), so a blob parked in a branch not taken (a distractor, an instrument) would
    otherwise be a wrong turn whenever the robot nears that junction, and with the reverse policy
    spend its retries."""
    q = branches.point_mm(m.junction, m.edge, m.b_mm)
    return float(np.linalg.norm(q - np.asarray(from_mm, dtype=float))) <= max_speed_mm_s * max(0.0, dt_s) + margin_mm


class ProjectedBranches:
    """The branches a route twin does NOT take, projected once like the route (pixels).

    A route twin (:mod:`vistad.twin.route`) lists, per junction k at route arc length s_k, the
    first centimetres of every other branch there (twin mm, from the junction outward). Each is
    resampled every ``step_mm`` and projected; :meth:`test` says whether a detection fits one of
    them clearly better than the route (a wrong turn). Empty (falsy) for a twin without a route.
    """

    def __init__(self, twin: "Twin", projection: "Projection", step_mm: float) -> None:
        self._items: list[tuple[int, int, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._xyz: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}   # (junction, edge) -> (b mm, twin mm points)
        route = getattr(twin, "route", None) or {}
        for k, j in enumerate(route.get("junctions") or []):
            for o in j.get("other_edges") or []:
                c = np.asarray(o["centerline_mm"], dtype=float)
                sc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
                if sc[-1] <= 0:
                    continue
                n = max(2, int(math.ceil(sc[-1] / step_mm)) + 1)
                b = np.linspace(0.0, sc[-1], n)
                xyz = np.stack([np.interp(b, sc, c[:, i]) for i in range(3)], axis=1)
                uv = np.asarray(projection.project(xyz), dtype=float)
                if not np.all(np.isfinite(uv)):
                    raise InputError("registration projects part of a branch of the route twin to non-finite pixels; check the registration file")
                d = np.diff(uv, axis=0)
                self._items.append((k, int(o["edge"]), float(j["s_mm"]), b, uv, uv[:-1], d, np.maximum((d**2).sum(axis=1), 1e-12)))
                self._xyz[(k, int(o["edge"]))] = (b, xyz)

    def __bool__(self) -> bool:
        return bool(self._items)

    def nearest(self, u: float, v: float, s_lo: float, s_hi: float, latched: tuple[int, int] | None = None) -> BranchMatch | None:
        """The nearest point over the branches whose junction lies in [s_lo, s_hi] of route s
        (the robot can only have turned into a branch at a junction it can have reached), plus
        the ``latched`` (junction, edge) branch whatever s."""
        best: BranchMatch | None = None
        for k, edge, s_k, b, _uv, a, d, dd in self._items:
            if not (s_lo <= s_k <= s_hi or latched == (k, edge)):
                continue
            pu, pv = u - a[:, 0], v - a[:, 1]
            t = np.clip((pu * d[:, 0] + pv * d[:, 1]) / dd, 0.0, 1.0)
            du, dv = pu - t * d[:, 0], pv - t * d[:, 1]
            d2 = du * du + dv * dv
            i = int(np.argmin(d2))
            dist = math.sqrt(float(d2[i]))
            if best is None or dist < best.dist_px:
                best = BranchMatch(k, edge, float(b[i] + t[i] * (b[i + 1] - b[i])), dist)
        return best

    def near(self, s_lo: float, s_hi: float, latched: tuple[int, int] | None = None) -> bool:
        """Whether any branch is worth testing: a junction in [s_lo, s_hi], or a latched branch.
        Plain Python over a few junctions, so a frame far from every junction costs ~1 us."""
        if latched is not None:
            return True
        return any(s_lo <= item[2] <= s_hi for item in self._items)

    def point_mm(self, junction: int, edge: int, b_mm: float) -> np.ndarray:
        """The twin-frame point ``b_mm`` along branch ``edge`` of route junction ``junction``."""
        b, xyz = self._xyz[(junction, edge)]
        return np.array([np.interp(b_mm, b, xyz[:, q]) for q in range(3)])

    def junction_s_mm(self, k: int) -> float:
        for kk, _e, s_k, *_ in self._items:
            if kk == k:
                return s_k
        raise KeyError(k)

    def test(self, u: float, v: float, route_dist_px: float, s_lo: float, s_hi: float, *, gate_px: float,
             min_into_mm: float, margin_px: float, latched: tuple[int, int] | None = None) -> BranchMatch | None:
        """The wrong turn a detection at (u, v) shows, or None.

        Off route when the detection lies within ``gate_px`` of a branch not taken, at least
        ``min_into_mm`` into it (near the junction the branch and the route overlap in the
        image) and nearer to it than to the route by ``margin_px``. Once latched on a branch
        the margin is dropped (hysteresis: the same evidence keeps the state off route)."""
        m = self.nearest(u, v, s_lo, s_hi, latched)
        if m is None or m.dist_px > gate_px:
            return None
        held = latched == (m.junction, m.edge)
        if m.b_mm < (0.5 * min_into_mm if held else min_into_mm):
            return None
        if m.dist_px + (0.0 if held else margin_px) >= route_dist_px:
            return None
        return m


# How far around the searched window (route s, mm) branch blobs are tracked for the persistence
# rule: a blob parked in a branch must be known as parked before the robot nears its junction,
# and at 20 mm/s, 3 frames/s the robot covers 30 mm in 4.5 frames (>= StaticBlobs.min_frames).
TRACK_AHEAD_MM = 30.0


# How far around the searched window (route s, mm) a junction's branches are tested for a wrong
# turn. Not the searched window alone: the state may sit on a distractor on the route (a clip
# 3.5 mm before the junction captures it as the robot passes), and from there the junction the
# robot really turned at lies outside the window (rev17c). Blobs parked there are excused by
# persistence, not by distance.
DECIDE_AHEAD_MM = 10.0


class Verdict(NamedTuple):
    """What a frame's branch evidence says: ``kind`` "wrong" (a wrong turn, or the latched one
    held: candidate ``det`` with ``match``, its static-blob ``track``) or "hold" (latched, and the
    only branch evidence in the latched branch is not continuous with the latched track: the
    state stays off route, the latch is neither moved nor refreshed)."""

    kind: str
    det: Any
    match: BranchMatch
    track: _Track
    reachable: bool = True   # whether THIS sighting is one the robot can have made (from the state, or continuous with the latch)


def branch_verdict(branches: ProjectedBranches, projected: ProjectedCenterline, blobs: StaticBlobs, cands: list, t: float, *,
                   s_lo: float, s_hi: float, route_lo: float, route_hi: float, gate_px: float, min_into_mm: float, margin_px: float,
                   off: BranchMatch | None, t_off: float, reachable: Any, latched_reach_mm: float, stats: Any) -> Verdict | None:
    """The wrong-turn decision over a frame's candidates (sorted most confident first), shared by
    the milestone and kalman localizers.

    A candidate that lies in a branch not taken (ProjectedBranches.test over the junctions in
    [s_lo, s_hi], route distance over [route_lo, route_hi]) is a wrong turn unless it is a parked
    blob (StaticBlobs: unmoved over several frames since a sighting where the robot could not
    have been; ``reachable(match)`` says whether the robot can have got there from the state).
    In the latched branch only evidence continuous with the latched track (|b - b_off| <=
    ``latched_reach_mm``) holds and moves the latch; other non-parked blobs there give "hold".
    Candidates that fit no branch near the window are still tracked over every branch, so that a
    blob parked in a branch is known before the robot nears its junction.

    Why not "unreachable from the state" alone (the rule before rev17c): the state may sit on a
    distractor on the route, from which the robot's real wrong turn looks unreachable; a missed
    wrong turn lets forward commands drive the robot down the wrong vessel, while a false flag
    only holds or reverses."""
    latched = None if off is None else (off.junction, off.edge)
    hold: Verdict | None = None
    for c in cands:
        u, v = float(c.u_px), float(c.v_px)
        _, d_route = projected.nearest_px(u, v, route_lo, route_hi)
        m = branches.test(u, v, d_route, s_lo, s_hi, gate_px=gate_px, min_into_mm=min_into_mm, margin_px=margin_px, latched=latched)
        if m is None:
            _, d_full = projected.nearest_px(u, v, 0.0, projected.length_mm)
            mw = branches.test(u, v, d_full, -math.inf, math.inf, gate_px=gate_px, min_into_mm=min_into_mm, margin_px=margin_px, latched=latched)
            if mw is not None:
                ok = (abs(mw.b_mm - off.b_mm) <= latched_reach_mm) if latched == (mw.junction, mw.edge) and off is not None else bool(reachable(mw))
                blobs.observe((mw.junction, mw.edge), mw.b_mm, t, ok)
            continue
        key = (m.junction, m.edge)
        held = key == latched and off is not None
        ok = abs(m.b_mm - off.b_mm) <= latched_reach_mm if held else bool(reachable(m))
        if not ok:
            stats["off_route_unreachable"] += 1
        tr = blobs.observe(key, m.b_mm, t, ok)
        if blobs.parked(tr):
            stats["off_route_parked"] += 1   # a blob parked in a branch (a clip, a calcification), not the robot
            if tr.not_robot:
                stats["off_route_not_robot"] += 1   # of those: excused as a withdrawn latch's blob
            continue
        if held and not ok:
            stats["off_route_discontinuous"] += 1
            if hold is None:
                hold = Verdict("hold", c, m, tr, ok)
            continue
        return Verdict("wrong", c, m, tr, ok)
    return hold
