"""``milestone``: VISTA's twin-constrained localizer (steps 4-5), with a topology constraint.

State: the milestone index i (into ``twin.milestones_mm``), the arc length s (mm, twin
centerline, 0 at the inlet) and the held direction t_i = ``twin.tangents[i]``.

**How s and i are found.** The twin's centerline is resampled every ``dense_step_mm`` and
projected once through the registration (a 2-D polyline in image pixels, each vertex tagged
with its s). A detection's s is the s of the nearest point on that polyline, searched only over
the part the robot can have reached (below). The milestone follows the paper's midpoint rule
applied to s with hysteresis: the index moves from i to i+1 only once s passes the midpoint
(s_i + s_{i+1})/2 by ``hysteresis_mm`` (and back symmetrically), so jitter at a midpoint gives
exactly one change per crossing (:func:`milestone_with_hysteresis`).

Why s on the dense centerline rather than the paper's nearest projected milestone
(argmin_i |u - Pi(m_i)|): both give the same index where the vessel lies in the image plane,
but the nearest-milestone rule breaks down where the projection is foreshortened (milestones
bunch up, pixel noise hops between them) and where the vessel crosses or overlaps itself (two
far-apart milestones project to the same pixels). Locating s first and restricting the search
along s makes the midpoint well defined in millimetres and keeps the state on its own pass.

**Topology constraint.** With dt the time since the last accepted detection, the robot can have
moved at most ``max_speed_mm_s * dt`` along the vessel. The search covers
s_last +- (max_speed_mm_s * dt + ``reach_margin_mm``) (the margin absorbs detection and
registration noise), and the index may move by at most k = floor(max_speed_mm_s * dt / spacing) + 1
milestones per frame; a larger move is clamped (counted), and s is then held at the edge of the
clamped milestone's band so that s and the index stay consistent. Among the frame's candidates the most confident one whose distance to that part of
the projected centerline is within ``max_offset_mm`` (converted to pixels with the local
scale) wins; candidates outside are counted as rejected (distractors, instruments).

**Initialization** uses the first candidate with confidence >= ``init_min_confidence`` near
the projected centerline anywhere (a global search). The parts of the centerline within
``ambiguity_tol_px`` of the best distance are grouped into passes (runs separated by more than
``ambiguity_gap_mm`` of s). One pass: initialize there. Several (a crossing of the projection):
with ``start_near_inlet`` (default) take the pass with the lowest s, since navigation starts at
the inlet, and flag the state ``ambiguous`` (logged) until a detection is unambiguous; a
detection that later fits only another pass (and not the tracked one) moves the state there.
Without ``start_near_inlet`` the localizer stays uninitialized until a detection is unambiguous.

**Wrong turns** (a route twin from ``vistad twin route``, whose ``route.junctions`` list the
first centimetres of every branch not taken): each candidate is also tested against those
branches (at junctions within the reachable part of s). One that lies at least
``off_route_min_mm`` into a branch and nearer to it than to the route by
``off_route_margin_mm`` sets ``off_route`` (with the junction index, the edge and how far in);
the state then holds s at that junction (the robot's way back to the route) until a detection
fits the route again. Every candidate of a frame is tested against the branches before one is
chosen on the route (a brighter blob on the route must not hide the robot in a branch), and a
latched wrong turn clears only on a route detection the robot can have reached from where it was
last seen in the branch: b + |s - s_k| <= max_speed_mm_s * min(dt, fresh_age_s) + reach_margin_mm
(the way back runs through the junction) and that is not a blob sitting still on the route since
the latch; other route candidates are counted ``off_route_unconfirmed``. A branch candidate is a
wrong turn unless it is a *parked* blob, judged by persistence (twin/projected.py StaticBlobs:
unmoved within ``parked_tol_mm`` for ``parked_min_frames`` frames since a sighting the robot could
not have made), never by its distance from the state alone (the state may sit on a distractor).
Once latched, only branch evidence continuous with the latched track holds and moves the latch
(twin/projected.py branch_verdict; docs/trees.md "Distractors").
A latch whose first evidence was unreachable and that is never confirmed in the branch is
withdrawn (``off_route_withdrawn``) once the robot is seen on the route, continuous with the
pre-latch state, for ``parked_min_frames`` frames, having moved ``off_route_travel_mm`` net and one
way within 1 s; at most once per (junction, edge) per run (twin/projected.py
LatchWitness; docs/trees.md, with its limits).
The daemon holds on an off-route state and never commands from one.

**No detection** keeps the state; ``stale_age_s`` tells its age, ``confidence`` is 0 and
``uncertain`` is set once the age exceeds ``fresh_age_s``. Speeds come from
:mod:`vistad.plugins.localizers.speed` over the accepted (t, s) samples.

Frames: s, position and tangent in the twin frame (mm); detections and hints in image pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from typing import ClassVar

import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.localizers.speed import SpeedTracker
from vistad.protocols import Counters, PluginContext
from vistad.twin.projected import (DECIDE_AHEAD_MM, TRACK_AHEAD_MM, BranchMatch, LatchWitness, ProjectedBranches, ProjectedCenterline, StaticBlobs, back_out_reachable,  # noqa: F401  (re-exported)
                                   branch_reachable, branch_verdict, milestone_with_hysteresis, retract_if_parked, withdraw_unconfirmed)
from vistad.types import Detection, NavState, SearchHint, as_vec3

log = structlog.get_logger(__name__)


@dataclass(frozen=True, slots=True)
class _Match:
    s_mm: float
    dist_px: float


class MilestoneLocalizer:
    """Nearest milestone by the midpoint rule on s, constrained to the reachable part of the twin."""

    name = "milestone"
    kind = "localizer"
    predicts: ClassVar[bool] = False  # no predict(t): adaptive imaging is refused with it

    @dataclass(frozen=True)
    class Options:
        max_speed_mm_s: float = field(default=20.0, metadata={"min": 0.0, "help": "largest believable robot speed along the vessel"})
        hysteresis_mm: float = field(default=0.25, metadata={"min": 0.0, "help": "how far past a midpoint s must go to change milestone"})
        reach_margin_mm: float = field(default=1.0, metadata={"min": 0.0, "help": "added to max_speed * dt for the searched part of s"})
        max_offset_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "largest detection distance from the projected centerline"})
        min_confidence: float = field(default=0.0, metadata={"min": 0.0, "max": 1.0, "help": "candidates below are ignored"})
        init_min_confidence: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "confidence needed to initialize"})
        ambiguity_tol_px: float = field(default=3.0, metadata={"min": 0.0, "help": "passes this close to the best are equally near"})
        ambiguity_gap_mm: float = field(default=3.0, metadata={"min": 0.0, "help": "s gap that separates two passes"})
        start_near_inlet: bool = field(default=True, metadata={"help": "on an ambiguous start take the pass nearest s = 0 (else wait)"})
        dense_step_mm: float = field(default=0.25, metadata={"min": 0.01, "help": "resampling step of the projected centerline"})
        fresh_age_s: float = field(default=0.5, metadata={"min": 0.0, "help": "a state older than this is stale for hints and 'uncertain'"})
        hint_margin_mm: float = field(default=3.0, metadata={"min": 0.0, "help": "added to max_speed * age for the hint radius"})
        speed_window_s: float = field(default=0.25, metadata={"min": 0.01, "help": "fit window of the instantaneous speed"})
        off_route_min_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "route twin: how far into a branch not taken a detection must be to be off route"})
        off_route_margin_mm: float = field(default=0.3, metadata={"min": 0.0, "help": "route twin: how much nearer to that branch than to the route it must be"})
        parked_tol_mm: float = field(default=0.5, metadata={"min": 0.0, "help": "route twin: a blob within this of where it was first seen has not moved (the detection noise)"})
        parked_min_frames: int = field(default=4, metadata={"min": 2, "help": "route twin: frames a branch blob must stay put, first seen where the robot could not be, to count as parked"})
        off_route_travel_mm: float = field(default=2.0, metadata={"min": 1.0, "help": "route twin: the net one-way route travel within 1 s that counts as the robot moving (withdraws an unconfirmed latch), and the distance from a parked route blob, or one first seen where the robot could not be, within which a route candidate is not taken for the robot; several times the detection noise"})

    def __init__(self, options: "MilestoneLocalizer.Options", ctx: PluginContext) -> None:
        if ctx.twin is None or ctx.projection is None:
            raise InputError("[localizer.milestone] needs a twin and a registration; expected [twin] file and [registration] file in the config")
        self.options = o = options
        self.ctx = ctx
        twin, proj = ctx.twin, ctx.projection
        self.twin = twin
        self._ms = np.asarray(twin.milestone_s_mm, dtype=float)
        if len(self._ms) < 2:
            raise InputError(f"twin has {len(self._ms)} milestone(s); the milestone localizer needs at least 2")
        self._spacing_mm = float(np.median(np.diff(self._ms)))
        self.milestones_px = np.asarray(proj.project(twin.milestones_mm), dtype=float)
        self.projected = pc = ProjectedCenterline(twin, proj, o.dense_step_mm)
        if not np.all(np.isfinite(self.milestones_px)):
            raise InputError("registration projects part of the twin to non-finite pixels (behind the source?); check the registration file")
        self._s, self.centerline_px = pc.s_mm, pc.uv_px
        self._a, self._d, self._dd = pc.seg_a, pc.seg_d, pc.seg_dd
        self._mmpp = np.array([float(proj.mm_per_px(m)) for m in twin.milestones_mm])
        self.stats = Counters({
            "frames": 0, "accepted": 0, "no_candidates": 0, "rejected": 0, "clamped": 0, "ambiguous_inits": 0, "milestone_changes": 0,
        })
        self._speed = SpeedTracker(instant_window_s=o.speed_window_s)
        # a route twin's branches not taken (empty otherwise): the wrong-turn test
        self.branches = ProjectedBranches(twin, proj, o.dense_step_mm)
        self.stats.update({"off_route_frames": 0, "off_route_entries": 0, "off_route_unconfirmed": 0, "off_route_unreachable": 0,
                           "off_route_parked": 0, "off_route_discontinuous": 0, "off_route_static_route": 0, "off_route_retracted": 0,
                           "off_route_withdrawn": 0, "off_route_not_robot_marks": 0, "off_route_not_robot": 0,
                           "off_route_static_near": 0})
        self._blobs = StaticBlobs(o.parked_tol_mm, o.parked_min_frames)
        self._witness = LatchWitness(o.max_speed_mm_s, o.reach_margin_mm, o.fresh_age_s, o.parked_min_frames, o.off_route_travel_mm)
        self.reset()

    # -- Localizer protocol --------------------------------------------------------------------
    @property
    def hysteresis_mm(self) -> float:
        """Declared capability: the band past a midpoint before the milestone changes."""
        return float(self.options.hysteresis_mm)

    def reset(self) -> None:
        self._milestone: int | None = None
        self._s_mm = 0.0
        self._t_last = 0.0
        self._ambiguous = False
        self._off: BranchMatch | None = None
        self._t_off = 0.0   # time of the last off-route evidence (the latched branch)
        self._off_track = None   # the static-blob track of that evidence
        self._blobs.reset()
        self._witness.forget()
        self._route_parked: set[int] = set()   # this frame's id(candidate) on or near a parked route blob (_observe_route)
        self._speed.reset()

    @property
    def milestone(self) -> int | None:
        return self._milestone

    def update(self, frame_seq: int, t: float, candidates: list[Detection]) -> NavState | None:
        o = self.options
        self.stats["frames"] += 1
        cands = sorted(
            (c for c in candidates if _finite(c.u_px, c.v_px, c.confidence) and c.confidence >= o.min_confidence),
            key=lambda c: -c.confidence,
        )
        if not cands:
            self.stats["no_candidates"] += 1
        if self._milestone is None:
            return self._initialize(frame_seq, t, cands)

        dt = max(0.0, t - self._t_last)
        travel = o.max_speed_mm_s * dt
        reach = travel + o.reach_margin_mm
        lo, hi = self._s_mm - reach, self._s_mm + reach
        gate_px = o.max_offset_mm / self._mmpp[self._milestone]
        route_tracks: dict[int, bool] = {}
        self._route_parked.clear()
        if self._off is not None and cands:
            route_tracks = self._observe_route(cands, lo, hi, gate_px, t)
        if self.branches and cands:
            # every candidate is tested against the branches BEFORE one is chosen on the route:
            # a brighter on-route blob (a distractor) must not hide the robot in a wrong branch
            verdict = self._wrong_turn(cands, lo, hi, gate_px, t)
            if verdict is not None:
                if verdict.kind == "hold":
                    self._witness.confirm()   # other branch evidence: the latch is never withdrawn
                    self.stats["off_route_frames"] += 1
                    return self._state(frame_seq, t, None)
                return self._off_route(frame_seq, t, verdict)
            if retract_if_parked(self._off, self._off_track, self._blobs, self.stats, frame_seq, t, self._witness):
                self._off = self._off_track = None
                self._witness.clear()
            elif self._off is not None and withdraw_unconfirmed(self._off, self._off_track, self._witness, self.projected,
                                                                [c for c in cands if id(c) not in self._route_parked], t, gate_px,
                                                                self._blobs, self.stats, frame_seq):
                return self._withdrawn(frame_seq, t)
        chosen: Detection | None = None
        match: _Match | None = None
        for c in cands:
            m = self._nearest(c.u_px, c.v_px, lo, hi)
            if m.dist_px <= gate_px:
                if self._off is not None:
                    if route_tracks.get(id(c), False):
                        # on or near a blob that sat on the route where the robot, last seen in
                        # the branch, could not be (a clip, a calcification, jittering or
                        # breathing): not the robot coming back
                        self.stats["off_route_static_route"] += 1
                        self.stats["off_route_unconfirmed"] += 1
                        continue
                    if not self._back_out_reachable(m.s_mm, t):
                        # on the route, but not where the robot can be from the branch it was last
                        # seen in: no evidence that it came back (the state stays off route)
                        self.stats["off_route_unconfirmed"] += 1
                        continue
                chosen, match = c, m
                break
            self.stats["rejected"] += 1
        jumped = False
        if self._ambiguous and cands and self._off is None:
            # the start was a guess between passes; the first detection that fits one pass only
            # settles it: keep the track if that pass is the tracked one, move there otherwise
            c0 = chosen if chosen is not None else cands[0]
            hits = self._global(c0)
            if hits is not None and len(hits) == 1:
                self._ambiguous = False
                if match is None or abs(hits[0].s_mm - match.s_mm) > o.ambiguity_gap_mm:
                    chosen, match, jumped = c0, hits[0], True
                log.info("localizer_ambiguity_resolved", seq=frame_seq, s_mm=round(hits[0].s_mm, 3), moved=jumped)
        if match is None or chosen is None:
            return self._state(frame_seq, t, None)
        if self._off is not None:
            log.info("back_on_route", seq=frame_seq, t=round(t, 4), junction=self._off.junction, edge=self._off.edge, s_mm=round(match.s_mm, 3))
            self._off = None
            self._witness.clear()
            self._blobs.reset("route")

        prev = self._milestone
        s_new = match.s_mm
        if jumped:
            new = milestone_with_hysteresis(self._ms, None, s_new, o.hysteresis_mm)
            self._speed.reset()
        else:
            k = int(math.floor(travel / self._spacing_mm)) + 1
            new = milestone_with_hysteresis(self._ms, prev, s_new, o.hysteresis_mm)
            if abs(new - prev) > k:
                self.stats["clamped"] += 1
                if new > prev:
                    new = prev + k
                    s_new = min(s_new, 0.5 * (self._ms[new] + self._ms[new + 1]) + o.hysteresis_mm)
                else:
                    new = prev - k
                    s_new = max(s_new, 0.5 * (self._ms[new - 1] + self._ms[new]) - o.hysteresis_mm)
        self._place(frame_seq, t, new, s_new)
        self._speed.add(t, s_new)
        self.stats["accepted"] += 1
        return self._state(frame_seq, t, chosen)

    def hint(self, t: float) -> SearchHint | None:
        """Where to look at time t: the projected current position, radius max_speed * age + margin."""
        if self._milestone is None:
            return None
        o = self.options
        age = max(0.0, t - self._t_last)
        radius_mm = o.max_speed_mm_s * age + o.hint_margin_mm
        u, v = self._uv_at(self._s_mm)
        return SearchHint(u_px=u, v_px=v, radius_px=radius_mm / self._mmpp[self._milestone], fresh=age <= o.fresh_age_s)

    # -- internals -------------------------------------------------------------------------------
    def _wrong_turn(self, cands: list[Detection], lo: float, hi: float, gate_px: float, t: float):
        """The frame's branch verdict (twin/projected.py branch_verdict), or None. ALL candidates
        (``cands`` is sorted, most confident first) are tested, whatever fits the route; one in a
        branch is a wrong turn unless it is a parked blob (unmoved for ``parked_min_frames``
        frames since a sighting the robot could not have made: farther from the state than
        max_speed_mm_s * dt + reach_margin_mm + off_route_min_mm). The route distance is taken
        over the reachable part widened by 5 mm, so a robot on the route just outside the window
        never looks nearer to a branch than to the route."""
        o = self.options
        assert self._milestone is not None
        latched = None if self._off is None else (self._off.junction, self._off.edge)
        if not self.branches.near(lo - TRACK_AHEAD_MM, hi + TRACK_AHEAD_MM, latched):
            return None  # no junction within reach or tracking distance: nothing to test (most frames)
        mmpp = self._mmpp[self._milestone]
        wide = max(5.0, 2.0 * o.off_route_min_mm)
        # the junctions tested: the reachable window (+ off_route_min_mm), and never less than
        # DECIDE_AHEAD_MM around the state (which may sit on a distractor before the junction)
        s_lo, s_hi = min(lo - o.off_route_min_mm, self._s_mm - DECIDE_AHEAD_MM), max(hi + o.off_route_min_mm, self._s_mm + DECIDE_AHEAD_MM)
        here = self.twin.point_at(self._s_mm)
        dt = t - self._t_last

        def reachable(m: BranchMatch) -> bool:
            return branch_reachable(self.branches, m, here, dt, o.max_speed_mm_s, o.reach_margin_mm + o.off_route_min_mm)

        return branch_verdict(self.branches, self.projected, self._blobs, cands, t,
                              s_lo=s_lo, s_hi=s_hi, route_lo=s_lo - wide, route_hi=s_hi + wide,
                              gate_px=gate_px, min_into_mm=o.off_route_min_mm, margin_px=o.off_route_margin_mm / mmpp,
                              off=self._off, t_off=self._t_off, reachable=reachable,
                              latched_reach_mm=o.max_speed_mm_s * max(0.0, t - self._t_off) + o.reach_margin_mm, stats=self.stats)

    def _observe_route(self, cands: list[Detection], lo: float, hi: float, gate_px: float, t: float) -> dict[int, bool]:
        """While latched: every candidate near the route goes into the route's static-blob tracks
        (first seen where the robot, last seen in the branch, could not be = unreachable), so a
        blob on the route never clears the latch however long the robot is unseen. Returns
        id(candidate) -> whether it is static: on a parked track, or within
        ``off_route_travel_mm`` of a track first seen unreachable (a route object's detection
        noise, jitter or breathing makes new tracks near its first spot; rev17e item 4: the old
        "> parked_tol_mm from the first position" cleared real wrong turns)."""
        o = self.options
        wide = max(5.0, 2.0 * o.off_route_min_mm)
        out: dict[int, bool] = {}
        for c in cands:
            s_c, d = self.projected.nearest_px(c.u_px, c.v_px, lo - wide, hi + wide)
            if d <= gate_px:
                tr = self._blobs.observe("route", s_c, t, self._back_out_reachable(s_c, t))
                parked = self._blobs.parked(tr) or self._blobs.near_parked("route", s_c, o.off_route_travel_mm)
                static = parked or self._blobs.near_unreachable("route", s_c, o.off_route_travel_mm)
                if static and not parked:
                    self.stats["off_route_static_near"] += 1
                if parked:
                    self._route_parked.add(id(c))   # never the latch witness's robot either
                out[id(c)] = static
        return out

    def _back_out_reachable(self, s_mm: float, t: float) -> bool:
        """While latched off route: can the robot, last seen ``_off.b_mm`` into the branch at
        ``_t_off``, be on the route at s now (max_speed_mm_s, through the junction)? The time
        since it was last seen is capped at ``fresh_age_s`` (twin/projected.py back_out_reachable)."""
        assert self._off is not None
        o = self.options
        return back_out_reachable(self._off, self.branches.junction_s_mm(self._off.junction), s_mm, t - self._t_off,
                                  o.max_speed_mm_s, o.reach_margin_mm, max_dt_s=o.fresh_age_s)

    def _withdrawn(self, seq: int, t: float) -> NavState:
        """An unconfirmed latch was withdrawn (twin/projected.py LatchWitness): the state restarts
        where the robot is seen on the route."""
        w = self._witness
        det, s_w = w.det, w.s_mm
        self._off = self._off_track = None
        w.clear()
        self._place(seq, t, milestone_with_hysteresis(self._ms, None, s_w, self.options.hysteresis_mm), s_w)
        self._speed.reset()
        self._speed.add(t, s_w)
        self.stats["accepted"] += 1
        return self._state(seq, t, det)

    def _off_route(self, seq: int, t: float, verdict) -> NavState:
        """The robot is in a branch not taken: the state holds at that junction's s, flagged."""
        det, wrong = verdict.det, verdict.match
        if not verdict.track.born_unreachable:
            self._blobs.mark_robot(verdict.track)   # the robot's own track: never a parked blob, even if it stops
        self._off_track = verdict.track
        if self._off is None and not verdict.reachable:
            # first evidence the robot could not have produced: withdrawn later if never confirmed
            # while the robot is seen on the route, continuous with this pre-latch state, moving
            self._witness.start(self._s_mm, self._t_last, t)
        else:
            self._witness.confirm()   # later evidence in a branch (or a reachable first one): never withdrawn
        if self._off is None or (self._off.junction, self._off.edge) != (wrong.junction, wrong.edge):
            self._blobs.reset("route")   # a new latch: route blobs are judged from its first frame
            self.stats["off_route_entries"] += 1
            log.warning("off_route", seq=seq, t=round(t, 4), junction=wrong.junction, edge=wrong.edge, into_mm=round(wrong.b_mm, 2))
        self.stats["off_route_frames"] += 1
        self._off = wrong
        self._t_off = t
        s_k = self.branches.junction_s_mm(wrong.junction)
        self._place(seq, t, milestone_with_hysteresis(self._ms, self._milestone, s_k, self.options.hysteresis_mm), s_k)
        return self._state(seq, t, det)

    def _place(self, seq: int, t: float, milestone: int, s_mm: float) -> None:
        """The state moves to (milestone, s) at time t; a milestone change is counted and logged."""
        prev = self._milestone
        if milestone != prev:
            self.stats["milestone_changes"] += 1
            log.info("milestone_changed", seq=seq, t=round(t, 4), milestone=milestone, previous=prev, s_mm=round(s_mm, 3))
        self._milestone = milestone
        self._s_mm = s_mm
        self._t_last = t

    def _state(self, seq: int, t: float, det: Detection | None) -> NavState:
        i = self._milestone
        assert i is not None
        age = max(0.0, t - self._t_last)
        sp = self._speed.speeds()
        return NavState(
            seq=seq,
            t=t,
            milestone=i,
            s_mm=self._s_mm,
            position_mm=as_vec3(self.twin.point_at(self._s_mm)),
            tangent=as_vec3(self.twin.tangents[i]),
            confidence=0.0 if det is None else float(det.confidence),
            stale_age_s=0.0 if det is not None else age,
            detection=det,
            speed_mm_s=sp.instant_mm_s,
            speed_1s_mm_s=sp.avg_1s_mm_s,
            speed_10s_mm_s=sp.avg_10s_mm_s,
            uncertain=det is None and age > self.options.fresh_age_s,
            ambiguous=self._ambiguous,
            off_route=self._off is not None,
            off_route_junction=None if self._off is None else self._off.junction,
            off_route_edge=None if self._off is None else self._off.edge,
            off_route_mm=None if self._off is None else self._off.b_mm,
        )

    def _initialize(self, seq: int, t: float, cands: list[Detection]) -> NavState | None:
        o = self.options
        for c in cands:
            if c.confidence < o.init_min_confidence:
                break
            hits = self._global(c)
            if hits is None:
                self.stats["rejected"] += 1
                continue
            ambiguous = len(hits) > 1
            if ambiguous and not o.start_near_inlet:
                log.info("localizer_init_deferred", seq=seq, passes=[round(h.s_mm, 2) for h in hits])
                return None
            best = min(hits, key=lambda h: h.s_mm)
            if ambiguous:
                self.stats["ambiguous_inits"] += 1
                log.warning("localizer_ambiguous_init", seq=seq, passes=[round(h.s_mm, 2) for h in hits], chosen_s_mm=round(best.s_mm, 3))
            self._ambiguous = ambiguous
            self._milestone = milestone_with_hysteresis(self._ms, None, best.s_mm, o.hysteresis_mm)
            self._s_mm = best.s_mm
            self._t_last = t
            self._speed.add(t, best.s_mm)
            self.stats["accepted"] += 1
            log.info("localizer_initialized", seq=seq, milestone=self._milestone, s_mm=round(best.s_mm, 3), ambiguous=ambiguous)
            return self._state(seq, t, c)
        return None

    def _global(self, c: Detection) -> list[_Match] | None:
        """Every pass of the projected centerline that is (about equally) nearest to c, or None
        when no part of it lies within the offset gate."""
        o = self.options
        d2, t = self._seg_dist2(c.u_px, c.v_px, 0, len(self._a))
        d = np.sqrt(d2)
        j = int(np.argmin(d))
        s_best = self._s[j] + t[j] * (self._s[j + 1] - self._s[j])
        gate_px = o.max_offset_mm / self._mmpp[min(len(self._ms) - 1, int(np.searchsorted(self._ms, s_best)))]
        if d[j] > gate_px:
            return None
        near = np.nonzero(d <= d[j] + o.ambiguity_tol_px)[0]
        gap = max(1, int(math.ceil(o.ambiguity_gap_mm / (self._s[1] - self._s[0]))))
        breaks = np.nonzero(np.diff(near) > gap)[0]
        out = []
        for run in np.split(near, breaks + 1):
            k = int(run[np.argmin(d[run])])
            out.append(_Match(float(self._s[k] + t[k] * (self._s[k + 1] - self._s[k])), float(d[k])))
        return out

    def _nearest(self, u: float, v: float, s_lo: float, s_hi: float) -> _Match:
        """Nearest point of the projected centerline restricted to s in [s_lo, s_hi]."""
        n = len(self._a)
        j0 = max(0, int(np.searchsorted(self._s, s_lo, side="right")) - 1)
        j1 = min(n, int(np.searchsorted(self._s, s_hi, side="left")) + 1)
        if j1 <= j0:
            j1 = min(n, j0 + 1)
        d2, t = self._seg_dist2(u, v, j0, j1)
        k = int(np.argmin(d2))
        j = j0 + k
        s = self._s[j] + t[k] * (self._s[j + 1] - self._s[j])
        s = min(max(s, s_lo, 0.0), s_hi, self.twin.length_mm)
        return _Match(float(s), float(math.sqrt(d2[k])))

    def _seg_dist2(self, u: float, v: float, j0: int, j1: int) -> tuple[np.ndarray, np.ndarray]:
        a = self._a[j0:j1]
        d = self._d[j0:j1]
        pu, pv = u - a[:, 0], v - a[:, 1]
        t = np.clip((pu * d[:, 0] + pv * d[:, 1]) / self._dd[j0:j1], 0.0, 1.0)
        du, dv = pu - t * d[:, 0], pv - t * d[:, 1]
        return du * du + dv * dv, t

    def _uv_at(self, s_mm: float) -> tuple[float, float]:
        return (float(np.interp(s_mm, self._s, self.centerline_px[:, 0])), float(np.interp(s_mm, self._s, self.centerline_px[:, 1])))


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@hookimpl
def vistad_register_localizers() -> list[type]:
    return [MilestoneLocalizer]
