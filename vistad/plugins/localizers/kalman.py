"""``kalman``: a twin-constrained Kalman filter on arc length, for sparse and dropping fluoroscopy.

**State** x = [s, v]: s the arc length along the twin centerline (mm, 0 at the inlet, kept in
[0, L]) and v = ds/dt (mm/s, signed, + toward the outlet), with covariance P (2 x 2). The rate
state is a random walk, so it also absorbs unmodelled flow and propulsion efficiency (PHYSICS.md
5's bias b_v); a separate bias needs a commanded-velocity input, which the Localizer protocol
does not carry, so there is none.

**Process model**: constant velocity with white-noise acceleration of spectral density
q = ``accel_psd_mm2_s3`` (mm^2/s^3; the velocity random-walks by sqrt(q) mm/s per sqrt(s)):
F = [[1, dt], [0, 1]], Q = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]. Predictions compose exactly
(F and Q over dt1 + dt2 equal two steps), so the filter keeps only its last posterior and
predicts to whatever time is asked.

**Measurement**: a detection's pixel z = (u, v) = h(s) + n, h(s) = Pi(c(s)) the registration's
projection of the centerline point, n ~ N(0, r I) with r = noise_px^2 / confidence (R inflated
by 1/confidence, PHYSICS.md 5). The centerline is resampled every ``dense_step_mm`` and
projected once at construction, together with its derivative along s, dh/ds = J_Pi(c(s)) c'(s)
(px/mm), so an update costs O(window), never O(L). An update:

1. predicts x and P to the frame's acquisition time t;
2. for each candidate finds s* minimising the MAP cost
   J(s) = |z - h(s)|^2 / r + (s - s_pred)^2 / P_ss over a window s_pred +- max(``window_min_mm``,
   ``window_sigma`` sigma_s) only (the exact minimum on the piecewise-linear projected
   centerline). Since h depends on s alone, v's MAP given s is linear in s, so this 1-D search
   is the converged iterated EKF (IEKF) and J(s*) is the nonlinear form of the innovation's
   squared Mahalanobis distance nu^T S^-1 nu (they are equal for a linear h): chi^2 with 2 dof;
3. gates: a candidate with J(s*) > ``gate_chi2`` (9.21 = 99 % for 2 dof) is rejected (counted,
   logged at debug); among those that pass the smallest J wins (not the most confident);
4. updates with the model linearised at s*: the pixel measurement is then a scalar measurement
   of s with variance r / |dh/ds(s*)|^2, so K, P+ are closed-form scalars (fast, exact).

Where the vessel's projection crosses itself, the window around the prediction decides which
pass a detection belongs to: the other pass is far away along s and never searched.

**Maneuvers**: the robot starts, stops and reverses within a frame when its field does; with
precise detections the constant-velocity gate calls that a many-sigma event and would reject
the robot for frames. When every candidate fails, they are tried once more against a prior
whose speed jumped at the last fix by N(0, ``maneuver_speed_std_mm_s``^2) (counted
``maneuvers``); the window is still centred on the prediction.

**Detection noise** (``adaptive_noise``): across the projected centerline the residual z - h(s*)
is pure detection and registration noise, whatever the error along s, so its running mean
square (times the confidence; a window of ``noise_window`` detections) estimates noise_px^2;
``meas_std_px`` is the floor. The frame's nearest candidate counts whether or not it passed the
gate (only gated ones would truncate the residuals at the gate and keep an underestimate low),
unless it is more than ``max_offset_mm`` from h(s*) (distractors). :attr:`noise_px` is the value
in use. With adaptive_noise off, noise_px = ``meas_std_px`` (the model-matched filter of the NEES
test).

**Re-initialization**: ``reinit_after`` consecutive frames whose candidates were all rejected
start a global, topology-aware search: the whole projected centerline, nearest passes within
``ambiguity_tol_px`` of the best (runs separated by ``ambiguity_gap_mm`` of s), a detection more
than ``max_offset_mm`` from the centerline never counts; of several passes the one nearest to
the prediction wins. s restarts there with v = 0 and sigma_v = ``init_speed_std_mm_s``. The
first initialization works the same (the milestone localizer's rule, confidence >=
``init_min_confidence``): several passes with ``start_near_inlet`` take the lowest s and flag
``ambiguous`` until a detection fits one pass only (which moves the state there if it is
another pass).

**Time stamps, late frames**: each update is applied at the frame's acquisition time. A frame
older than the latest accepted one (out of order, video latency) is applied at its own time:
the filter rolls back to the posterior before it (a history of ``history_s`` seconds) and
re-applies the later measurements; older frames are dropped (counted ``too_late``).

**Dropouts**: with no (accepted) detection the state is the prediction and sigma_s grows
(~ sqrt(q t^3 / 3) for long gaps). Above ``max_std_mm`` the state is ``uncertain`` (the
supervisor holds, as for a stale detection stream); the next good detection brings sigma_s back
to ~0.1-0.3 mm and clears it. Why 1.5 mm (q = 25 mm^2/s^3, confidence 0.5-0.8, 0.2-0.4 mm/px):
sigma_s is 0.1-0.2 mm while tracking at 15 frames/s and reaches 0.6-0.8 mm after a 0.27 s gap
(3 lost frames), 0.8-1.0 mm after a 0.33 s gap (3 frames/s feedback), 1.5 mm after ~0.5 s and
3.2-3.6 mm after 1 s. So a 1 s burst is flagged about halfway through, while 20 % i.i.d. loss
needs 6 losses in a row (p = 6e-5 per frame) and 3 frames/s feedback needs a missed frame. A
robot at 8 mm/s that stops unseen for 1 s is 8 mm off the prediction, ~2.4 sigma_s: the first
detection after the burst still passes the gate (and the maneuver retry covers the rest).
(tests/kalman/test_kalman_rendered.py and test_kalman_filter.py check both sides.)

**Wrong turns** (a route twin): as in the milestone localizer, each frame's candidates are
first tested against the branches not taken at the junctions inside the gate's window; one
that lies ``off_route_min_mm`` into a branch and nearer to it than to the route sets
``off_route``, and the filter restarts at that junction's s with v = 0 (the robot has to come
back there) until a detection fits the route again. While latched, only route candidates the
robot can have reached from where it was last seen in the branch count (b + |s - s_k| <=
``off_route_max_speed_mm_s`` * min(dt, ``off_route_unseen_cap_s``) + ``off_route_clear_margin_mm``)
and that are not a blob sitting still on the route since the latch; the others neither clear
the flag nor move or reinitialize the filter (a bright blob on the route near the junction is
not the robot coming back). A branch candidate is a wrong turn unless it is a *parked* blob,
judged by persistence (twin/projected.py StaticBlobs: unmoved within ``parked_tol_mm`` for
``parked_min_frames`` frames since a sighting the robot could not have made, reach
max(``off_route_max_speed_mm_s``, |v| + 3 sigma_v) * dt + margins), never by its distance from
the state alone; once latched only branch evidence continuous with the latched track holds and
moves the latch (twin/projected.py branch_verdict; docs/trees.md "Distractors").
A latch whose first evidence was unreachable and that is never confirmed in the branch is
withdrawn (``off_route_withdrawn``) once the robot is seen on the route, continuous with the
pre-latch state, for ``parked_min_frames`` frames, having moved ``off_route_travel_mm`` net and one
way within 1 s; at most once per (junction, edge) per run (twin/projected.py
LatchWitness; docs/trees.md, with its limits).

**Output**: the milestone localizer's NavState: ``milestone`` by the midpoint rule with hysteresis
on the filtered s, ``tangent`` = ``twin.tangents[milestone]``, ``position_mm`` = c(s), plus
``s_std_mm``, ``speed_mm_s`` (the filter's v; 1 s / 10 s averages from the accepted filtered s),
``s_predicted_mm`` at ``t_predicted`` = t + ``prediction_horizon_s``. :meth:`predict` gives
(s, sigma_s) at any future time (for uncertainty-triggered imaging).

Frames: s, position and tangent in the twin frame (mm); detections and hints in image pixels.
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.twin.projected import (DECIDE_AHEAD_MM, TRACK_AHEAD_MM, BranchMatch, LatchWitness, ProjectedBranches, ProjectedCenterline, StaticBlobs, back_out_reachable,
                                   branch_reachable, branch_verdict, milestone_with_hysteresis, retract_if_parked, withdraw_unconfirmed)
from vistad.plugins.localizers.speed import SpeedTracker
from vistad.protocols import Counters, PluginContext
from vistad.types import Detection, NavState, SearchHint

log = structlog.get_logger(__name__)


class Estimate(NamedTuple):
    """The filter's state at time ``t``: s (mm), v (mm/s) and the covariance entries
    P_ss (mm^2), P_sv (mm^2/s), P_vv (mm^2/s^2)."""

    t: float
    s_mm: float
    v_mm_s: float
    p_ss: float
    p_sv: float
    p_vv: float

    @property
    def s_std_mm(self) -> float:
        return math.sqrt(max(0.0, self.p_ss))

    @property
    def covariance(self) -> np.ndarray:
        return np.array([[self.p_ss, self.p_sv], [self.p_sv, self.p_vv]])


class _Applied(NamedTuple):
    """An accepted measurement, kept to re-apply it after a late frame."""

    t: float
    seq: int
    u_px: float
    v_px: float
    r_px2: float
    det: Detection
    post: Estimate
    jump: bool = False


class KalmanLocalizer:
    """Extended (iterated) Kalman filter on [s, ds/dt] along the twin centerline, pixel measurements."""

    name = "kalman"
    kind = "localizer"
    predicts: ClassVar[bool] = True  # predict(t) -> (s_mm, std_mm): an imaging policy may use it

    @dataclass(frozen=True)
    class Options:
        accel_psd_mm2_s3: float = field(default=25.0, metadata={"min": 0.0, "help": "white-noise acceleration density q: v random-walks by sqrt(q) mm/s per sqrt(s)"})
        meas_std_px: float = field(default=0.5, metadata={"min": 0.01, "help": "detection noise (px, each axis) at confidence 1; R = std^2 / confidence"})
        min_confidence: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0, "help": "candidates below are ignored"})
        gate_chi2: float = field(default=9.21, metadata={"min": 0.0, "help": "chi-square gate on the innovation (2 dof; 9.21 = 99 %)"})
        window_sigma: float = field(default=4.0, metadata={"min": 0.5, "help": "s is searched within +- this many sigma_s of the prediction"})
        window_min_mm: float = field(default=1.0, metadata={"min": 0.0, "help": "smallest half-width of the searched s window"})
        max_std_mm: float = field(default=1.5, metadata={"min": 0.0, "help": "sigma_s above which the state is flagged uncertain"})
        init_speed_std_mm_s: float = field(default=8.0, metadata={"min": 0.0, "help": "sigma of the speed at (re-)initialization"})
        maneuver_speed_std_mm_s: float = field(default=8.0, metadata={"min": 0.0, "help": "a detection the gate rejects is retried with a speed jump this large at the last fix (start, stop, reversal); 0 = off"})
        reinit_after: int = field(default=5, metadata={"min": 1, "help": "consecutive frames with only rejected candidates before a global search"})
        init_min_confidence: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "confidence needed to (re-)initialize"})
        max_offset_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "global search: largest detection distance from the projected centerline"})
        ambiguity_tol_px: float = field(default=3.0, metadata={"min": 0.0, "help": "passes this close to the best are equally near"})
        ambiguity_gap_mm: float = field(default=3.0, metadata={"min": 0.0, "help": "s gap that separates two passes"})
        start_near_inlet: bool = field(default=True, metadata={"help": "on an ambiguous start take the pass nearest s = 0 (else wait)"})
        hysteresis_mm: float = field(default=0.25, metadata={"min": 0.0, "help": "how far past a midpoint s must go to change milestone"})
        dense_step_mm: float = field(default=0.25, metadata={"min": 0.01, "help": "resampling step of the projected centerline"})
        prediction_horizon_s: float = field(default=0.5, metadata={"min": 0.0, "help": "NavState.s_predicted_mm is for t + this"})
        history_s: float = field(default=1.0, metadata={"min": 0.0, "help": "how late a frame may arrive and still be applied at its time"})
        hint_sigma: float = field(default=3.0, metadata={"min": 0.0, "help": "hint radius in sigmas of the predicted pixel position"})
        hint_min_radius_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "smallest hint radius"})
        adaptive_noise: bool = field(default=True, metadata={"help": "learn the detection noise from the cross-track residuals (meas_std_px is the floor)"})
        noise_window: int = field(default=30, metadata={"min": 2, "help": "detections averaged by the noise estimate (exponential window)"})
        off_route_min_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "route twin: how far into a branch not taken a detection must be to be off route"})
        off_route_margin_mm: float = field(default=0.3, metadata={"min": 0.0, "help": "route twin: how much nearer to that branch than to the route it must be"})
        off_route_max_speed_mm_s: float = field(default=20.0, metadata={"min": 0.0, "help": "route twin: largest believable robot speed for the wrong-turn tests (into a branch from the state; back out of it to clear a latched wrong turn)"})
        off_route_clear_margin_mm: float = field(default=1.0, metadata={"min": 0.0, "help": "route twin: added to off_route_max_speed * dt for that reach"})
        off_route_unseen_cap_s: float = field(default=0.5, metadata={"min": 0.0, "help": "route twin: the time since the robot was last seen in the branch counts at most this for the back-out reach"})
        parked_tol_mm: float = field(default=0.5, metadata={"min": 0.0, "help": "route twin: a blob within this of where it was first seen has not moved (the detection noise)"})
        parked_min_frames: int = field(default=4, metadata={"min": 2, "help": "route twin: frames a branch blob must stay put, first seen where the robot could not be, to count as parked"})
        off_route_travel_mm: float = field(default=2.0, metadata={"min": 1.0, "help": "route twin: the net one-way route travel within 1 s that counts as the robot moving (withdraws an unconfirmed latch), and the distance from a parked route blob, or one first seen where the robot could not be, within which a route candidate is not taken for the robot; several times the detection noise"})

    def __init__(self, options: KalmanLocalizer.Options, ctx: PluginContext) -> None:
        if ctx.twin is None or ctx.projection is None:
            raise InputError("[localizer.kalman] needs a twin and a registration; expected [twin] file and [registration] file in the config")
        self.options = o = options
        self.ctx = ctx
        twin, proj = ctx.twin, ctx.projection
        self.twin = twin
        self._ms = np.asarray(twin.milestone_s_mm, dtype=float)
        if len(self._ms) < 2:
            raise InputError(f"twin has {len(self._ms)} milestone(s); the kalman localizer needs at least 2")
        self._tangents = [tuple(float(x) for x in row) for row in np.asarray(twin.tangents, dtype=float)]
        self._q = float(o.accel_psd_mm2_s3)
        self._r_floor = float(o.meas_std_px) ** 2
        self._jump_var = float(o.maneuver_speed_std_mm_s) ** 2

        # the dense centerline on a uniform s grid, its projection and d(projection)/ds, once
        self.projected = pc = ProjectedCenterline(twin, proj, o.dense_step_mm)
        L = pc.length_mm
        n = len(pc)
        self._L = L
        self._n = n
        self._step = pc.step_mm
        s, xyz, uv = pc.s_mm, pc.xyz_mm, pc.uv_px
        dh = pc.derivative_px_per_mm()
        mmpp = pc.mm_per_px()
        if not (np.all(np.isfinite(dh)) and np.all(mmpp > 0)):
            raise InputError("registration projects part of the twin to non-finite pixels (behind the source?); check the registration file")
        self._s_np, self._u_np, self._v_np = s, uv[:, 0].copy(), uv[:, 1].copy()
        self.centerline_px = uv
        # plain lists for the scalar hot path (indexing numpy scalars costs ~100 ns each)
        self._u, self._v = uv[:, 0].tolist(), uv[:, 1].tolist()
        self._hu, self._hv = dh[:, 0].tolist(), dh[:, 1].tolist()
        self._x, self._y, self._z = xyz[:, 0].tolist(), xyz[:, 1].tolist(), xyz[:, 2].tolist()
        self._mmpp = mmpp.tolist()
        # the largest pixel distance per mm of s bounds how far a window's pixels can be from its centre
        seg_px = np.hypot(np.diff(uv[:, 0]), np.diff(uv[:, 1])) / self._step
        self._hmax = float(max(seg_px.max(), np.hypot(dh[:, 0], dh[:, 1]).max()))
        # segment geometry for the global search
        self._a, self._d, self._dd = pc.seg_a, pc.seg_d, pc.seg_dd

        self.stats = Counters({
            "frames": 0, "accepted": 0, "no_candidates": 0, "rejected": 0, "rejected_frames": 0, "maneuvers": 0, "reinits": 0,
            "ambiguous_inits": 0, "late_applied": 0, "too_late": 0, "milestone_changes": 0, "uncertain_changes": 0,
        })
        self._speed = SpeedTracker()
        # a route twin's branches not taken (empty otherwise): the wrong-turn test
        self.branches = ProjectedBranches(twin, proj, o.dense_step_mm)
        self.stats.update({"off_route_frames": 0, "off_route_entries": 0, "off_route_unconfirmed": 0, "off_route_unreachable": 0,
                           "off_route_parked": 0, "off_route_discontinuous": 0, "off_route_static_route": 0, "off_route_retracted": 0,
                           "off_route_withdrawn": 0, "off_route_not_robot_marks": 0, "off_route_not_robot": 0,
                           "off_route_static_near": 0})
        self._blobs = StaticBlobs(o.parked_tol_mm, o.parked_min_frames)
        self._witness = LatchWitness(o.off_route_max_speed_mm_s, o.off_route_clear_margin_mm, o.off_route_unseen_cap_s,
                                     o.parked_min_frames, o.off_route_travel_mm)
        self.reset()

    # -- Localizer protocol --------------------------------------------------------------------
    @property
    def hysteresis_mm(self) -> float:
        """Declared capability: the band past a midpoint before the milestone changes."""
        return float(self.options.hysteresis_mm)

    def reset(self) -> None:
        self._post: Estimate | None = None        # posterior at the last accepted measurement
        self._anchor: Estimate | None = None      # posterior before the oldest entry of _history
        self._history: deque[_Applied] = deque()
        self._t_head = -math.inf                  # the newest frame time seen
        self._milestone: int | None = None
        self._ambiguous = False
        self._uncertain = False
        self._reject_run = 0
        self._last_det: Detection | None = None
        self._r0 = self._r_floor                  # detection noise variance at confidence 1 (px^2)
        self._noise_px2 = self._r_floor           # its running estimate from the residuals
        self._noise_n = 0
        self._nearest: tuple[Detection, float] | None = None
        self._off: BranchMatch | None = None
        self._t_off = 0.0   # time of the last off-route evidence (the latched branch)
        self._off_track = None   # the static-blob track of that evidence
        self._blobs.reset()
        self._witness.forget()
        self._route_parked: set[int] = set()   # this frame's id(candidate) on or near a parked route blob (_observe_route): not the latch witness's robot
        self._speed.reset()

    @property
    def initialized(self) -> bool:
        return self._post is not None

    @property
    def milestone(self) -> int | None:
        return self._milestone

    @property
    def noise_px(self) -> float:
        """The detection noise (px per axis) at confidence 1 in use: ``meas_std_px`` or, with
        ``adaptive_noise``, the learned value when larger."""
        return math.sqrt(self._r0)

    def update(self, frame_seq: int, t: float, candidates: list[Detection]) -> NavState | None:
        o = self.options
        self.stats["frames"] += 1
        if not (isinstance(t, (int, float)) and math.isfinite(t)):
            log.warning("kalman_bad_time", seq=frame_seq, t=t)
            return None if self._post is None else self._state(frame_seq, self._t_head, None)
        t = float(t)
        cands = [c for c in candidates if _finite(c.u_px, c.v_px, c.confidence) and c.confidence >= o.min_confidence and c.confidence > 0.0]
        if not cands:
            self.stats["no_candidates"] += 1
        if self._post is None:
            self._t_head = max(self._t_head, t)
            return self._initialize(frame_seq, t, cands)

        post = self._post
        if t < post.t:
            # a late frame: apply it at its own acquisition time, then replay what came after
            if cands:
                self._apply_late(frame_seq, t, cands)
            return self._state(frame_seq, self._t_head, None)

        self._t_head = max(self._t_head, t)
        accepted: Detection | None = None
        if cands and self.branches:
            # while latched, every frame's route candidates go into the static-blob tracks first
            # (also the frames the latch is held by branch evidence): a blob sitting on the route
            # since the latch is then known as static when the robot is no longer seen
            self._route_parked.clear()
            route_ok = self._observe_route(post, t, cands) if self._off is not None else {}
            verdict = self._wrong_turn(post, t, cands)
            if verdict is not None:
                if verdict.kind == "hold":
                    self._witness.confirm()   # other branch evidence: the latch is never withdrawn
                    self.stats["off_route_frames"] += 1
                    return self._state(frame_seq, self._t_head, None)
                return self._off_route(frame_seq, t, verdict)
            if retract_if_parked(self._off, self._off_track, self._blobs, self.stats, frame_seq, t, self._witness):
                self._off = self._off_track = None
                self._witness.clear()
            elif self._off is not None and withdraw_unconfirmed(self._off, self._off_track, self._witness, self.projected,
                                                                [c for c in cands if id(c) not in self._route_parked], t,
                                                                self.options.max_offset_mm / self._geom(post.s_mm)[4], self._blobs, self.stats, frame_seq):
                # an unconfirmed latch withdrawn (twin/projected.py LatchWitness): the filter
                # restarts where the robot is seen on the route
                w = self._witness
                self._off = self._off_track = None
                self._start(frame_seq, t, w.det, _clip(w.s_mm, 0.0, self._L))
                det = w.det
                w.clear()
                return self._state(frame_seq, self._t_head, det)
            if self._off is not None:
                # latched: only route evidence the robot can have produced from the branch it
                # was last seen in may clear it (nor move the filter, nor reinitialize it)
                cands = self._back_out_candidates(cands, route_ok)
        if cands:
            res = self._gated(post, t, cands, frame_seq)
            if o.adaptive_noise and self._nearest is not None:
                # gated or not: learning only from accepted detections would truncate the
                # residuals at the gate and keep an underestimated noise underestimated
                near, s_near = self._nearest
                self._learn_noise(float(near.u_px), float(near.v_px), s_near, near.confidence)
            if res is not None:
                det, new, r, jump = res
                self._push(_Applied(t, frame_seq, float(det.u_px), float(det.v_px), r, det, new, jump))
                self._post = new
                self._reject_run = 0
                self.stats["accepted"] += 1
                self._speed.add(t, new.s_mm)
                accepted = det
                if self._off is not None:
                    log.info("back_on_route", seq=frame_seq, t=round(t, 4), junction=self._off.junction, edge=self._off.edge, s_mm=round(new.s_mm, 3))
                    self._off = None
                    self._witness.clear()
                    self._blobs.reset("route")
            else:
                self.stats["rejected_frames"] += 1
                self._reject_run += 1
                if self._reject_run >= o.reinit_after and self._reinitialize(frame_seq, t, cands, self._predict(post, t)):
                    accepted = self._last_det
            if self._ambiguous:
                moved = self._settle_ambiguity(frame_seq, t, accepted or max(cands, key=lambda c: c.confidence))
                if moved is not None:
                    accepted = moved
        return self._state(frame_seq, self._t_head, accepted)

    def hint(self, t: float) -> SearchHint | None:
        """Where to look at time t: the projected predicted s; radius ``hint_sigma`` sigmas of the
        predicted pixel position (>= ``hint_min_radius_mm``); fresh while not uncertain."""
        post = self._post  # one read: hint may run on the detector's thread
        if post is None or not math.isfinite(t):
            return None
        o = self.options
        e = self._predict(post, max(t, post.t))
        s = _clip(e.s_mm, 0.0, self._L)
        u, v, hu, hv, mmpp = self._geom(s)
        var_px = (hu * hu + hv * hv) * e.p_ss + self._r0
        radius = max(o.hint_min_radius_mm / mmpp, o.hint_sigma * math.sqrt(var_px))
        return SearchHint(u_px=u, v_px=v, radius_px=radius, fresh=e.s_std_mm <= o.max_std_mm)

    # -- public extras -----------------------------------------------------------------------------
    def predict(self, t_future: float) -> tuple[float, float]:
        """(s_mm, std_mm) predicted at ``t_future`` (clock seconds) from the latest posterior;
        s is clamped to [0, L]. Raises RuntimeError before the first detection."""
        post = self._post
        if post is None:
            raise RuntimeError("kalman localizer is not initialized yet")
        e = self._predict(post, max(float(t_future), post.t))
        return _clip(e.s_mm, 0.0, self._L), e.s_std_mm

    def estimate(self, t: float | None = None) -> Estimate | None:
        """The posterior (``t`` None) or its prediction to ``t`` (not before the posterior)."""
        post = self._post
        if post is None or t is None:
            return post
        return self._predict(post, max(float(t), post.t))

    # -- filter ----------------------------------------------------------------------------------
    def _predict(self, e: Estimate, t: float) -> Estimate:
        dt = t - e.t
        if dt <= 0.0:
            return e
        q = self._q
        dt2 = dt * dt
        return Estimate(
            t,
            e.s_mm + e.v_mm_s * dt,
            e.v_mm_s,
            e.p_ss + 2.0 * dt * e.p_sv + dt2 * e.p_vv + q * dt2 * dt / 3.0,
            e.p_sv + dt * e.p_vv + 0.5 * q * dt2,
            e.p_vv + q * dt,
        )

    def _correct(self, prior: Estimate, s_star: float, r: float) -> Estimate:
        """The update linearised at the MAP s*: a scalar measurement of s, variance r / |h'(s*)|^2."""
        _, _, hu, hv, _ = self._geom(s_star)
        r_s = r / max(hu * hu + hv * hv, 1e-12)
        pss, psv, pvv = prior.p_ss, prior.p_sv, prior.p_vv
        den = pss + r_s
        ks, kv = pss / den, psv / den
        v = prior.v_mm_s + (psv / pss) * (s_star - prior.s_mm) if pss > 0 else prior.v_mm_s
        s = s_star
        if s <= 0.0 or s >= self._L:
            # the vessel ends: the robot cannot move further out
            s = _clip(s, 0.0, self._L)
            if (s <= 0.0 and v < 0.0) or (s >= self._L and v > 0.0):
                v = 0.0
        return Estimate(prior.t, s, v, pss - ks * pss, psv - ks * psv, pvv - kv * psv)

    def _learn_noise(self, u: float, v: float, s: float, confidence: float) -> None:
        """Covariance matching on the cross-track residual: across the projected centerline the
        residual is pure detection (and registration) noise, whatever the state's error along s.
        A residual farther than ``max_offset_mm`` (a distractor, or s* far from the detection
        when the state is lost) does not count."""
        uc, vc, hu, hv, mmpp = self._geom(s)
        n = math.hypot(hu, hv)
        eu, ev = u - uc, v - vc
        if n < 1e-9 or math.hypot(eu, ev) * mmpp > self.options.max_offset_mm:
            return
        cross = (eu * -hv + ev * hu) / n
        # a running mean over the first detections (the floor counts as one), exponential after
        self._noise_n += 1
        a = 1.0 / min(self._noise_n + 1, self.options.noise_window)
        self._noise_px2 += a * (cross * cross * max(confidence, 1e-3) - self._noise_px2)
        # one dof per detection: the same variance is assumed along the vessel (isotropic R)
        self._r0 = max(self._r_floor, self._noise_px2)

    def _associate(self, prior: Estimate, u: float, v: float, r: float) -> tuple[float, float]:
        """(d2, s*): the smallest MAP cost over the window around the prediction and its s."""
        o = self.options
        pss = max(prior.p_ss, 1e-12)
        sig = math.sqrt(pss)
        half = max(o.window_min_mm, o.window_sigma * sig)
        sp = _clip(prior.s_mm, 0.0, self._L)
        lo, hi = max(0.0, sp - half), min(self._L, sp + half)
        # cheap exact reject: every window pixel is within half * hmax of h(sp), so a detection
        # farther than that plus the gate radius cannot pass
        uc, vc, _, _, _ = self._geom(sp)
        reach = (hi - lo) * self._hmax + math.sqrt(o.gate_chi2 * r)
        if (u - uc) ** 2 + (v - vc) ** 2 > reach * reach:
            return math.inf, sp
        j0 = int(lo / self._step)
        j1 = min(self._n - 1, math.ceil(hi / self._step))
        if j1 - j0 < 1:
            j0 = max(0, j1 - 1)
        sl = slice(j0, j1 + 1)
        ss = self._s_np[sl]
        cost = ((u - self._u_np[sl]) ** 2 + (v - self._v_np[sl]) ** 2) / r + (ss - prior.s_mm) ** 2 / pss
        k = j0 + int(np.argmin(cost))
        best_d2, best_s = math.inf, sp
        # exact minimum on the two segments around the best vertex (the cost is quadratic on each)
        for j in (k - 1, k):
            if j < 0 or j > self._n - 2:
                continue
            d2, s_j = self._segment_min(j, u, v, r, prior.s_mm, pss)
            if d2 < best_d2:
                best_d2, best_s = d2, s_j
        return best_d2, best_s

    def _segment_min(self, j: int, u: float, v: float, r: float, sp: float, pss: float) -> tuple[float, float]:
        au, av = self._u[j], self._v[j]
        du, dv = self._u[j + 1] - au, self._v[j + 1] - av
        sa = j * self._step
        ds = self._step
        eu, ev = u - au, v - av
        A = (du * du + dv * dv) / r + ds * ds / pss
        B = (eu * du + ev * dv) / r - (sa - sp) * ds / pss
        lam = _clip(B / A, 0.0, 1.0) if A > 0 else 0.0
        ru, rv = eu - lam * du, ev - lam * dv
        s = sa + lam * ds
        return (ru * ru + rv * rv) / r + (s - sp) ** 2 / pss, s

    def _gated(self, base: Estimate, t: float, cands: list[Detection], seq: int) -> tuple[Detection, Estimate, float, bool] | None:
        """Predict ``base`` to t, gate, update: (detection, posterior, r, jump) or None.

        When the constant-velocity prior rejects every candidate, they are tried once more
        against a prior whose speed jumped at ``base.t`` by N(0, ``maneuver_speed_std_mm_s``^2):
        the robot starts, stops and reverses abruptly when its field does, which the white-noise
        acceleration model alone calls a many-sigma event. The window stays centred on the
        prediction, so a detection on another pass or far along the vessel is still rejected."""
        prior = self._predict(base, t)
        best, failed = self._associate_best(prior, cands)
        jump = False
        if best is None and self._jump_var > 0.0:
            prior_j = self._predict(self._jumped(base), t)
            best_j, failed_j = self._associate_best(prior_j, cands)
            if best_j is not None:
                prior, best, failed, jump = prior_j, best_j, failed_j, True
                self.stats["maneuvers"] += 1
                log.debug("kalman_maneuver", seq=seq, t=round(t, 4))
        for c, d2 in failed:
            self.stats["rejected"] += 1
            log.debug("kalman_gate_rejected", seq=seq, u=round(c.u_px, 2), v=round(c.v_px, 2), d2=round(d2, 2) if math.isfinite(d2) else None)
        if best is None:
            return None
        det, s_star, r = best
        return det, self._correct(prior, s_star, r), r, jump

    def _jumped(self, e: Estimate) -> Estimate:
        return e._replace(p_vv=e.p_vv + self._jump_var)

    def _associate_best(self, prior: Estimate, cands: list[Detection]) -> tuple[tuple[Detection, float, float] | None, list[tuple[Detection, float]]]:
        """The gated candidate with the smallest Mahalanobis distance, (detection, s*, r) or None,
        and the candidates that failed the gate with their distance.

        Sets ``_nearest`` to (detection, s*) of the smallest distance, gated or not, for the
        noise estimate."""
        gate = self.options.gate_chi2
        best: tuple[float, Detection, float, float] | None = None
        nearest: tuple[float, Detection, float] | None = None
        failed: list[tuple[Detection, float]] = []
        for c in cands:
            r = self._r0 / max(c.confidence, 1e-3)
            d2, s_star = self._associate(prior, float(c.u_px), float(c.v_px), r)
            if d2 < math.inf and (nearest is None or d2 < nearest[0]):
                nearest = (d2, c, s_star)
            if d2 <= gate:
                if best is None or d2 < best[0]:
                    best = (d2, c, s_star, r)
            else:
                failed.append((c, d2))
        self._nearest = None if nearest is None else (nearest[1], nearest[2])
        return (None if best is None else (best[1], best[2], best[3])), failed

    # -- wrong turns (route twins) ----------------------------------------------------------------
    def _wrong_turn(self, post: Estimate, t: float, cands: list[Detection]):
        """The frame's branch verdict (twin/projected.py branch_verdict) over the junctions within
        the gate's window around the prediction (widened by ``off_route_min_mm``), or None. A
        candidate in a branch is a wrong turn unless it is a parked blob: unmoved for
        ``parked_min_frames`` frames since a sighting the robot could not have made (farther from
        the posterior than reach * dt + ``off_route_clear_margin_mm`` + ``off_route_min_mm``,
        reach = max(``off_route_max_speed_mm_s``, |v| + 3 sigma_v): the filter tracks any speed,
        so the wrong-turn reach must cover the speeds it tracks)."""
        o = self.options
        prior = self._predict(post, t)
        half = max(o.window_min_mm, o.window_sigma * prior.s_std_mm)
        lo, hi = prior.s_mm - half, prior.s_mm + half
        latched = None if self._off is None else (self._off.junction, self._off.edge)
        if not self.branches.near(lo - TRACK_AHEAD_MM, hi + TRACK_AHEAD_MM, latched):
            return None  # no junction within reach or tracking distance: nothing to test (most frames)
        mmpp = self._geom(prior.s_mm)[4]
        wide = max(5.0, 2.0 * o.off_route_min_mm)
        # the junctions tested: the reachable window (+ off_route_min_mm), and never less than
        # DECIDE_AHEAD_MM around the state (which may sit on a distractor before the junction)
        s_lo, s_hi = min(lo - o.off_route_min_mm, prior.s_mm - DECIDE_AHEAD_MM), max(hi + o.off_route_min_mm, prior.s_mm + DECIDE_AHEAD_MM)
        here = self._point(post.s_mm)
        dt = t - post.t
        speed = max(o.off_route_max_speed_mm_s, abs(prior.v_mm_s) + 3.0 * math.sqrt(max(0.0, prior.p_vv)))

        def reachable(m: BranchMatch) -> bool:
            return branch_reachable(self.branches, m, here, dt, speed, o.off_route_clear_margin_mm + o.off_route_min_mm)

        return branch_verdict(self.branches, self.projected, self._blobs, sorted(cands, key=lambda c: -c.confidence), t,
                              s_lo=s_lo, s_hi=s_hi, route_lo=s_lo - wide, route_hi=s_hi + wide,
                              gate_px=o.max_offset_mm / mmpp, min_into_mm=o.off_route_min_mm, margin_px=o.off_route_margin_mm / mmpp,
                              off=self._off, t_off=self._t_off, reachable=reachable,
                              latched_reach_mm=o.off_route_max_speed_mm_s * max(0.0, t - self._t_off) + o.off_route_clear_margin_mm,
                              stats=self.stats)

    def _observe_route(self, post: Estimate, t: float, cands: list[Detection]) -> dict[int, bool]:
        """While latched: id(candidate) -> whether it may clear the latch. Its nearest route point
        (over the gate's window) must be reachable for the robot, last seen ``_off.b_mm`` into
        the latched branch at ``_t_off``, through the junction at ``off_route_max_speed_mm_s``
        (twin/projected.py back_out_reachable; the time unseen capped at
        ``off_route_unseen_cap_s``), and it must not be a blob sitting still on the route since
        the latch (the route's StaticBlobs tracks, first seen unreachable)."""
        assert self._off is not None
        o = self.options
        prior = self._predict(post, t)
        # widened like the wrong-turn test's route distance: a candidate beyond the gate's window
        # must not be clamped to its edge (and so look nearer to the junction than it is)
        half = max(o.window_min_mm, o.window_sigma * prior.s_std_mm) + max(5.0, 2.0 * o.off_route_min_mm)
        s_k = self.branches.junction_s_mm(self._off.junction)
        gate_px = o.max_offset_mm / self._geom(prior.s_mm)[4]
        out: dict[int, bool] = {}
        for c in cands:
            s_c, d = self.projected.nearest_px(c.u_px, c.v_px, prior.s_mm - half, prior.s_mm + half)
            ok = back_out_reachable(self._off, s_k, s_c, t - self._t_off, o.off_route_max_speed_mm_s, o.off_route_clear_margin_mm,
                                    max_dt_s=o.off_route_unseen_cap_s)
            if d <= gate_px:
                tr = self._blobs.observe("route", s_c, t, ok)
                static = self._blobs.parked(tr) or self._blobs.near_parked("route", s_c, o.off_route_travel_mm)
                if static:
                    self._route_parked.add(id(c))   # never the latch witness's robot either
                elif self._blobs.near_unreachable("route", s_c, o.off_route_travel_mm):
                    # near a route object first seen where the robot could not be: its noise,
                    # jitter or breathing makes new tracks near its first spot (rev17e item 4)
                    static = True
                    self.stats["off_route_static_near"] += 1
                if static:
                    self.stats["off_route_static_route"] += 1
                    ok = False
            out[id(c)] = ok
        return out

    def _back_out_candidates(self, cands: list[Detection], route_ok: dict[int, bool]) -> list[Detection]:
        """While latched: the candidates that may clear the latch (:meth:`_observe_route`)."""
        keep = []
        for c in cands:
            if route_ok.get(id(c), False):
                keep.append(c)
            else:
                self.stats["off_route_unconfirmed"] += 1
        return keep

    def _off_route(self, seq: int, t: float, verdict) -> NavState:
        """The robot is in a branch not taken: the filter restarts at that junction's s with
        v = 0 (where the robot must come back to), and the state is flagged."""
        det, wrong = verdict.det, verdict.match
        if not verdict.track.born_unreachable:
            self._blobs.mark_robot(verdict.track)   # the robot's own track: never a parked blob, even if it stops
        self._off_track = verdict.track
        if self._off is None and not verdict.reachable and self._post is not None:
            # first evidence the robot could not have produced: withdrawn later if never confirmed
            # while the robot is seen on the route, continuous with this pre-latch posterior, moving
            self._witness.start(self._post.s_mm, self._post.t, t)
        else:
            self._witness.confirm()   # later evidence in a branch (or a reachable first one): never withdrawn
        if self._off is None or (self._off.junction, self._off.edge) != (wrong.junction, wrong.edge):
            self._blobs.reset("route")   # a new latch: route blobs are judged from its first frame
            self.stats["off_route_entries"] += 1
            log.warning("off_route", seq=seq, t=round(t, 4), junction=wrong.junction, edge=wrong.edge, into_mm=round(wrong.b_mm, 2))
        self.stats["off_route_frames"] += 1
        self._off = wrong
        self._t_off = t
        self._start(seq, t, det, _clip(self.branches.junction_s_mm(wrong.junction), 0.0, self._L))
        return self._state(seq, t, det)

    # -- history: late frames --------------------------------------------------------------------
    def _push(self, item: _Applied) -> None:
        self._history.append(item)
        horizon = item.t - self.options.history_s
        while len(self._history) > 1 and self._history[0].t < horizon:
            self._anchor = self._history.popleft().post

    def _apply_late(self, seq: int, t: float, cands: list[Detection]) -> None:
        hist = list(self._history)
        times = [h.t for h in hist]
        i = bisect.bisect_right(times, t)
        base = hist[i - 1].post if i > 0 else self._anchor
        if base is None or t < base.t:
            self.stats["too_late"] += 1
            log.debug("kalman_frame_too_late", seq=seq, t=round(t, 4), oldest=None if base is None else round(base.t, 4))
            return
        res = self._gated(base, t, cands, seq)
        if res is None:
            self.stats["rejected_frames"] += 1
            return
        det, cur, r, jump = res
        redo = [_Applied(t, seq, float(det.u_px), float(det.v_px), r, det, cur, jump)]
        for h in hist[i:]:
            pr = self._predict(self._jumped(cur) if h.jump else cur, h.t)
            d2, s2 = self._associate(pr, h.u_px, h.v_px, h.r_px2)
            if d2 > self.options.gate_chi2:
                continue  # with the late frame in, this one no longer fits: leave it out
            cur = self._correct(pr, s2, h.r_px2)
            redo.append(h._replace(post=cur))
        del hist[i:]
        self._history = deque(hist)
        for h in redo:
            self._history.append(h)
        self._post = cur
        self.stats["accepted"] += 1
        self.stats["late_applied"] += 1
        log.debug("kalman_late_frame_applied", seq=seq, t=round(t, 4), replayed=len(redo) - 1)

    # -- initialization ---------------------------------------------------------------------------
    def _start(self, seq: int, t: float, det: Detection, s_mm: float) -> None:
        o = self.options
        _, _, hu, hv, _ = self._geom(s_mm)
        r = self._r0 / max(det.confidence, 1e-3)
        p_ss = r / max(hu * hu + hv * hv, 1e-12)
        e = Estimate(t, s_mm, 0.0, p_ss, 0.0, o.init_speed_std_mm_s**2)
        self._post = e
        self._anchor = e
        self._history.clear()
        self._reject_run = 0
        self._last_det = det
        self._speed.reset()
        self._speed.add(t, s_mm)
        self.stats["accepted"] += 1

    def _initialize(self, seq: int, t: float, cands: list[Detection]) -> NavState | None:
        o = self.options
        for c in sorted(cands, key=lambda c: -c.confidence):
            if c.confidence < o.init_min_confidence:
                break
            passes = self._global(c)
            if passes is None:
                self.stats["rejected"] += 1
                continue
            ambiguous = len(passes) > 1
            if ambiguous and not o.start_near_inlet:
                log.info("localizer_init_deferred", seq=seq, passes=[round(p, 2) for p in passes])
                return None
            s0 = min(passes)
            if ambiguous:
                self.stats["ambiguous_inits"] += 1
                log.warning("localizer_ambiguous_init", seq=seq, passes=[round(p, 2) for p in passes], chosen_s_mm=round(s0, 3))
            self._ambiguous = ambiguous
            self._start(seq, t, c, s0)
            self._milestone = None
            log.info("localizer_initialized", localizer=self.name, seq=seq, s_mm=round(s0, 3), ambiguous=ambiguous)
            return self._state(seq, t, c)
        return None

    def _reinitialize(self, seq: int, t: float, cands: list[Detection], prior: Estimate) -> bool:
        """After a run of rejections: restart on the pass nearest the prediction (in sigma_s)."""
        o = self.options
        sig = prior.s_std_mm
        for c in sorted(cands, key=lambda c: -c.confidence):
            if c.confidence < o.init_min_confidence:
                break
            passes = self._global(c)
            if passes is None:
                continue
            s0 = min(passes, key=lambda p: abs(p - prior.s_mm))
            log.warning("localizer_reinitialized", localizer=self.name, seq=seq, s_mm=round(s0, 3),
                        predicted_s_mm=round(prior.s_mm, 3), std_mm=round(sig, 3), passes=len(passes), rejected_frames=self._reject_run)
            self._start(seq, t, c, s0)
            self._ambiguous = False
            self.stats["reinits"] += 1
            return True
        return False

    def _settle_ambiguity(self, seq: int, t: float, det: Detection) -> Detection | None:
        """The start was a guess between passes: the first detection that fits one pass only
        settles it (the milestone localizer's rule). Returns the detection when the state moved
        to another pass."""
        passes = self._global(det)
        if passes is None or len(passes) != 1:
            return None
        self._ambiguous = False
        assert self._post is not None
        moved = abs(passes[0] - self._post.s_mm) > self.options.ambiguity_gap_mm + self.options.window_sigma * self._post.s_std_mm
        if moved:
            self._start(seq, t, det, passes[0])
            self._milestone = None
        log.info("localizer_ambiguity_resolved", seq=seq, s_mm=round(passes[0], 3), moved=moved)
        return det if moved else None

    def _global(self, c: Detection) -> list[float] | None:
        """The s of every pass of the projected centerline (about equally) nearest to c, or None
        when none lies within ``max_offset_mm``."""
        o = self.options
        a, d = self._a, self._d
        pu, pv = c.u_px - a[:, 0], c.v_px - a[:, 1]
        lam = np.clip((pu * d[:, 0] + pv * d[:, 1]) / self._dd, 0.0, 1.0)
        dist = np.hypot(pu - lam * d[:, 0], pv - lam * d[:, 1])
        j = int(np.argmin(dist))
        if dist[j] * self._mmpp[j] > o.max_offset_mm:
            return None
        near = np.nonzero(dist <= dist[j] + o.ambiguity_tol_px)[0]
        gap = max(1, math.ceil(o.ambiguity_gap_mm / self._step))
        breaks = np.nonzero(np.diff(near) > gap)[0]
        out = []
        for run in np.split(near, breaks + 1):
            k = int(run[np.argmin(dist[run])])
            out.append(float((k + lam[k]) * self._step))
        return out

    # -- output ------------------------------------------------------------------------------------
    def _state(self, seq: int, t: float, det: Detection | None) -> NavState:
        o = self.options
        post = self._post
        assert post is not None
        e = self._predict(post, t)
        s = _clip(e.s_mm, 0.0, self._L)
        std = e.s_std_mm
        prev = self._milestone
        i = milestone_with_hysteresis(self._ms, prev, s, o.hysteresis_mm)
        if prev is not None and i != prev:
            self.stats["milestone_changes"] += 1
            log.info("milestone_changed", seq=seq, t=round(t, 4), milestone=i, previous=prev, s_mm=round(s, 3), std_mm=round(std, 3))
        self._milestone = i
        uncertain = std > o.max_std_mm
        if uncertain != self._uncertain:
            self.stats["uncertain_changes"] += 1
            log.info("localizer_uncertain" if uncertain else "localizer_certain", seq=seq, t=round(t, 4), std_mm=round(std, 3))
            self._uncertain = uncertain
        t_pred = t + o.prediction_horizon_s
        ep = self._predict(e, t_pred)
        sp = self._speed.speeds()
        return NavState(
            seq=seq,
            t=t,
            milestone=i,
            s_mm=s,
            position_mm=self._point(s),
            tangent=self._tangents[i],  # type: ignore[arg-type]
            confidence=0.0 if det is None else float(det.confidence),
            stale_age_s=max(0.0, t - post.t) if det is None else 0.0,
            detection=det,
            s_std_mm=std,
            speed_mm_s=e.v_mm_s,
            speed_1s_mm_s=sp.avg_1s_mm_s,
            speed_10s_mm_s=sp.avg_10s_mm_s,
            uncertain=uncertain,
            ambiguous=self._ambiguous,
            s_predicted_mm=_clip(ep.s_mm, 0.0, self._L),
            t_predicted=t_pred,
            off_route=self._off is not None,
            off_route_junction=None if self._off is None else self._off.junction,
            off_route_edge=None if self._off is None else self._off.edge,
            off_route_mm=None if self._off is None else self._off.b_mm,
        )

    def _geom(self, s: float) -> tuple[float, float, float, float, float]:
        """(u, v, du/ds, dv/ds, mm_per_px) at s, interpolated on the uniform dense grid."""
        x = _clip(s, 0.0, self._L) / self._step
        j = min(int(x), self._n - 2)
        w = x - j
        u, v, hu, hv = self._u, self._v, self._hu, self._hv
        return (u[j] + w * (u[j + 1] - u[j]), v[j] + w * (v[j + 1] - v[j]),
                hu[j] + w * (hu[j + 1] - hu[j]), hv[j] + w * (hv[j + 1] - hv[j]), self._mmpp[j])

    def _point(self, s: float) -> tuple[float, float, float]:
        x = _clip(s, 0.0, self._L) / self._step
        j = min(int(x), self._n - 2)
        w = x - j
        X, Y, Z = self._x, self._y, self._z
        return (X[j] + w * (X[j + 1] - X[j]), Y[j] + w * (Y[j + 1] - Y[j]), Z[j] + w * (Z[j + 1] - Z[j]))


def _clip(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else min(x, hi)


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@hookimpl
def vistad_register_localizers() -> list[type]:
    return [KalmanLocalizer]
