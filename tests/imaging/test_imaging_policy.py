"""The adaptive imaging policy decides from what it hears on the bus and a predictor: unit tests
on a straight twin (milestones every 10 mm, midpoints at 5, 15, 25 ... mm) with a fake predictor."""

from __future__ import annotations

import math

import pytest

from tests.perception.twins import drop_z_projection, make_ctx, straight_twin
from vistad import bus as topics
from vistad.errors import InputError
from vistad.plugins.imaging.adaptive import AdaptiveImaging
from vistad.plugins.imaging.fixed import FixedImaging
from vistad.types import Detection, MagnetCommand, NavState, Sense

PERIOD = 1.0 / 15.0


class FakePredictor:
    """s(t) = s0 + v (t - t0), sigma growing like a random walk from ``std0``."""

    def __init__(self) -> None:
        self.s0, self.v, self.t0, self.std0, self.growth = 0.0, 0.0, 0.0, 0.1, 0.0

    def predict(self, t: float) -> tuple[float, float]:
        dt = max(0.0, t - self.t0)
        return self.s0 + self.v * dt, math.hypot(self.std0, self.growth * dt)


def _state(t: float, s: float, milestone: int, speed: float = 5.0, detected: bool = True, **kw) -> NavState:
    det = Detection(100.0, 100.0, 0.9) if detected else None
    return NavState(seq=int(t * 15), t=t, milestone=milestone, s_mm=s, position_mm=(s, 0.0, 0.0), tangent=(1.0, 0.0, 0.0),
                    detection=det, s_std_mm=0.1, speed_mm_s=speed, **kw)


def _cmd(t: float, milestone: int, sense: Sense = Sense.FORWARD, rotating: bool = True) -> MagnetCommand:
    return MagnetCommand(seq=1, t_issued=t, frame_seq=0, milestone=milestone, position_mm=(0.0, 0.0, 90.0), spin_axis=(1.0, 0.0, 0.0),
                         field_axis=(1.0, 0.0, 0.0), sense=sense, frequency_hz=5.0, rotating=rotating)


@pytest.fixture
def rig():
    ctx = make_ctx(straight_twin(100.0, spacing_mm=10.0), drop_z_projection())
    # explicit options: the tests pin the rules, not the tuned defaults
    opts = AdaptiveImaging.Options(floor_hz=3.0, sigma_mm=0.5, event_sigma=2.0, event_lead_mm=0.3, after_command_pulses=2)
    pol = AdaptiveImaging(opts, ctx)
    pred = FakePredictor()
    pol.bind(pred)
    return ctx, pol, pred


def _navigate(ctx, pol, pred, t: float, s: float, milestone: int, speed: float = 5.0) -> None:
    """NAVIGATING for a while already, last measured at (t, s); recovery and command windows over."""
    ctx.bus.publish(topics.SUPERVISOR, "NAVIGATING")
    ctx.bus.publish(topics.COMMAND, _cmd(t - 5.0, milestone))
    pol._full_until = -math.inf
    pol._command_pulses = 0
    pred.s0, pred.v, pred.t0 = s, speed, t
    pol._t_last_fire = t
    ctx.bus.publish(topics.STATE, _state(t, s, milestone, speed))


def _fires(pol, t0: float, n: int) -> list[bool]:
    return [pol.fire(t0 + k * PERIOD) for k in range(1, n + 1)]


def test_mid_stretch_only_the_floor_rate_fires(rig):
    ctx, pol, pred = rig
    # robot at s = 6 mm in milestone 1's cell [5, 15), moving slowly at 1 mm/s: far from the 15 mm midpoint
    _navigate(ctx, pol, pred, 10.0, 6.0, 1, speed=1.0)
    fired = []
    for k in range(1, 16):  # one second of opportunities; each fired pulse is answered by a measured state
        t = 10.0 + k * PERIOD
        f = pol.fire(t)
        fired.append(f)
        if f:
            ctx.bus.publish(topics.STATE, _state(t, pred.predict(t)[0], 1, 1.0))
    assert sum(fired) == 3, fired  # floor_hz = 3
    assert pol.by_reason["floor"] == 3


def test_an_expected_milestone_change_is_confirmed_by_images(rig):
    ctx, pol, pred = rig
    # at 5 mm/s from s = 13 mm the 15 mm midpoint is 0.4 s away: the opportunities just before
    # and at the crossing must fire, so the change is SEEN within a period of the midpoint
    _navigate(ctx, pol, pred, 10.0, 13.0, 1, speed=5.0)
    times = [10.0 + k * PERIOD for k in range(1, 10)]
    fired = []
    for t in times:
        f = pol.fire(t)
        fired.append(f)
        if f:
            s = pred.predict(t)[0]
            ctx.bus.publish(topics.STATE, _state(t, s, 1 if s < 15.25 else 2, 5.0))
    crossing = next(i for i, t in enumerate(times) if pred.predict(t)[0] >= 15.0)
    assert all(fired[crossing - 1: crossing + 1]), fired
    assert pol.by_reason["event"] >= 2


def test_uncertainty_above_the_threshold_fires(rig):
    ctx, pol, pred = rig
    # at rest mid-cell (both midpoints 5 mm away: a robot at rest may cross either one next)
    _navigate(ctx, pol, pred, 10.0, 10.0, 1, speed=0.0)
    pred.growth = 3.0  # sigma reaches 0.5 mm after ~0.16 s
    fired = _fires(pol, 10.0, 3)
    assert fired[-1] and pol.by_reason["uncertainty"] >= 1


def test_a_pulse_without_a_measured_state_is_retried_at_the_next_opportunity(rig):
    ctx, pol, pred = rig
    _navigate(ctx, pol, pred, 10.0, 6.0, 1, speed=1.0)
    t = 10.0 + 0.34
    assert pol.fire(t)  # the floor pulse
    # dropped: no state comes (or one without a detection)
    ctx.bus.publish(topics.STATE, _state(t, 6.3, 1, 1.0, detected=False))
    assert pol.fire(t + PERIOD) and pol.by_reason["retry"] == 1
    ctx.bus.publish(topics.STATE, _state(t + PERIOD, 6.4, 1, 1.0))
    assert not pol.fire(t + 2 * PERIOD)


def test_after_a_command_its_response_is_imaged(rig):
    ctx, pol, pred = rig
    _navigate(ctx, pol, pred, 10.0, 6.0, 1, speed=1.0)
    ctx.bus.publish(topics.COMMAND, _cmd(10.01, 1))
    fired = []
    for k in range(1, 4):
        t = 10.0 + k * PERIOD
        f = pol.fire(t)
        fired.append(f)
        if f:
            ctx.bus.publish(topics.STATE, _state(t, 6.0, 1, 1.0))
    assert fired == [True, True, False]
    assert pol.by_reason["command"] == 2


def test_resume_reverse_and_goal_fire_at_full_rate(rig):
    ctx, pol, pred = rig
    _navigate(ctx, pol, pred, 10.0, 6.0, 1, speed=1.0)
    ctx.bus.publish(topics.SUPERVISOR, "HOLD")
    ctx.bus.publish(topics.SUPERVISOR, "NAVIGATING")  # a HOLD that cleared: recovery at full rate
    pol._full_until = 10.0 + 1.0  # the ManualClock did not move: anchor the window at t = 10 s
    assert all(_answered(ctx, pol, pred, 10.0, 14))
    # a reversal: full rate again
    pol._full_until, pol._command_pulses = -math.inf, 0
    ctx.bus.publish(topics.COMMAND, _cmd(12.0, 1, Sense.BACKWARD))
    assert pol._full_until == pytest.approx(ctx.clock.now() + 1.0)
    # near the goal of the backward leg (s = 0): every opportunity
    pol._full_until, pol._command_pulses = -math.inf, 0
    pred.s0, pred.v, pred.t0 = 3.0, 0.0, 20.0
    ctx.bus.publish(topics.STATE, _state(20.0, 3.0, 0, 0.0))
    pol._t_last_fire = 20.0
    assert all(_answered(ctx, pol, pred, 20.0, 4)) and pol.by_reason["goal"] >= 4


def _answered(ctx, pol, pred, t0, n):
    out = []
    for k in range(1, n + 1):
        t = t0 + k * PERIOD
        f = pol.fire(t)
        out.append(f)
        if f:
            st = pol._state
            ctx.bus.publish(topics.STATE, _state(t, pred.predict(t)[0], st.milestone, st.speed_mm_s))
    return out


def test_a_suspected_stall_is_imaged_at_the_stall_rate(rig):
    ctx, pol, pred = rig
    _navigate(ctx, pol, pred, 10.0, 6.0, 1, speed=0.0)
    ctx.bus.publish(topics.STATE, _state(10.0, 6.0, 1, 0.0))
    ctx.bus.publish(topics.STATE, _state(10.6, 6.0, 1, 0.0))  # slow for 0.6 s while rotating
    pred.t0 = 10.6
    pol._t_last_fire = 10.6
    assert pol.fire(10.6 + 2 * PERIOD) and pol.by_reason["stall"] == 1  # 7.5 p/s: every other opportunity


def test_not_navigating_fires_at_the_idle_rate_and_nothing_after_done(rig):
    ctx, pol, pred = rig
    ctx.bus.publish(topics.STATE, _state(1.0, 6.0, 1, 0.0))
    ctx.bus.publish(topics.SUPERVISOR, "ARMED")
    pol._t_last_fire = 1.0
    assert sum(_answered(ctx, pol, pred, 1.0, 16)) == 2  # idle_hz = 2: every 8th opportunity
    ctx.bus.publish(topics.SUPERVISOR, "DONE")
    assert not any(pol.fire(3.0 + k * PERIOD) for k in range(30))


def test_an_uninitialized_or_uncertain_state_fires_every_opportunity(rig):
    ctx, pol, pred = rig
    assert all(pol.fire(k * PERIOD) for k in range(1, 10))  # nothing known yet
    ctx.bus.publish(topics.SUPERVISOR, "NAVIGATING")
    ctx.bus.publish(topics.STATE, _state(2.0, 6.0, 1, uncertain=True))
    assert pol.fire(2.0 + PERIOD) and pol.by_reason["acquire"] >= 10


def test_adaptive_needs_a_predictor_and_a_twin():
    ctx = make_ctx(straight_twin(50.0, 10.0), drop_z_projection())
    with pytest.raises(InputError, match="needs a localizer that predicts"):
        AdaptiveImaging(AdaptiveImaging.Options(), ctx).bind(None)
    with pytest.raises(InputError, match="needs a twin"):
        AdaptiveImaging(AdaptiveImaging.Options(), make_ctx(None, None))


def test_close_unsubscribes_so_a_reload_does_not_leave_a_listener(rig):
    ctx, pol, pred = rig
    pol.close()
    ctx.bus.publish(topics.SUPERVISOR, "DONE")
    assert pol._mode != "DONE"


def test_fixed_fires_every_opportunity():
    ctx = make_ctx(straight_twin(50.0, 10.0), drop_z_projection())
    pol = FixedImaging(FixedImaging.Options(), ctx)
    assert all(pol.fire(k * PERIOD) for k in range(30)) and pol.stats() == {"pulses_fired": 30, "pulses_skipped": 0, "beam_off": 0}
    assert pol.max_interval_s() == 0.0


# -- the safety review of #15 (rev15, items 6, 8-11): each failed before its fix ---------------

def _driving(ctx, pol, pred, t: float, s: float, milestone: int, speed: float, sense: Sense = Sense.FORWARD) -> None:
    """NAVIGATING under a command in ``sense``; no recovery/command window; measured at (t, s)."""
    ctx.bus.publish(topics.SUPERVISOR, "NAVIGATING")
    ctx.bus.publish(topics.COMMAND, _cmd(t - 5.0, milestone, sense))
    pol._full_until = -math.inf
    pol._command_pulses = 0
    pol._period_s = PERIOD
    pred.s0, pred.v, pred.t0 = s, speed, t
    pol._t_last_fire = t
    ctx.bus.publish(topics.STATE, _state(t, s, milestone, speed))


def test_a_backward_midpoint_crossing_against_the_commanded_sense_is_imaged(rig):
    """Commanded forward, but the flow pushes the robot back at 3 mm/s, 0.1 mm above the 15 mm
    midpoint (milestone 2): the predicted backward milestone change must be seen."""
    ctx, pol, pred = rig
    _driving(ctx, pol, pred, 5.0, 15.1, 2, speed=-3.0)
    assert pol.fire(5.0 + PERIOD)
    assert pol.by_reason["event"] == 1


def test_only_the_midpoint_the_robot_moves_toward_is_watched(rig):
    """Just past the 5 mm midpoint and moving forward at 5 mm/s (away from it): no event pulse
    for the midpoint behind (the dose stays where the direction says it is needed)."""
    ctx, pol, pred = rig
    _driving(ctx, pol, pred, 5.0, 5.6, 1, speed=5.0)
    assert not pol.fire(5.0 + PERIOD)


def test_being_pushed_back_while_driving_forward_is_a_suspected_stall(rig):
    """Progress is signed: -3 mm/s under a forward command is no progress at all (|speed| = 3
    mm/s would have looked like driving)."""
    ctx, pol, pred = rig
    _driving(ctx, pol, pred, 10.0, 8.0, 1, speed=-3.0)
    ctx.bus.publish(topics.STATE, _state(10.6, 8.0 - 1.8, 1, -3.0))   # slow for 0.6 s while rotating
    pred.s0, pred.t0 = 6.2, 10.6
    pol._t_last_fire = 10.6
    assert pol.fire(10.6 + 2 * PERIOD) and pol.by_reason["stall"] == 1


class _NanPredictor(FakePredictor):
    def predict(self, t):
        return float("nan"), 0.1


@pytest.mark.parametrize("bad", ["speed_nan", "speed_inf", "s_std_nan", "predict_nan", "s_nan"])
def test_any_non_finite_input_to_the_decision_fires(bad):
    """A NaN compares False everywhere: unguarded it silently disabled the event rule. Any
    non-finite number in the decision now means look (uncertainty)."""
    ctx = make_ctx(straight_twin(100.0, spacing_mm=10.0), drop_z_projection())
    pol = AdaptiveImaging(AdaptiveImaging.Options(floor_hz=3.0, sigma_mm=0.5, event_sigma=2.0, event_lead_mm=0.3,
                                                  after_command_pulses=0, full_rate_after_resume_s=0.0), ctx)
    pred = _NanPredictor() if bad == "predict_nan" else FakePredictor()
    pol.bind(pred)
    _driving(ctx, pol, pred, 5.0, 8.0, 1, speed=1.0)   # mid-stretch: nothing else would fire
    kw = {"speed_nan": {"speed": float("nan")}, "speed_inf": {"speed": float("inf")}}.get(bad, {})
    st = _state(5.0, float("nan") if bad == "s_nan" else 8.0, 1, **({"speed": 1.0} | kw))
    if bad == "s_std_nan":
        st = NavState(**{**{f: getattr(st, f) for f in st.__dataclass_fields__}, "s_std_mm": float("nan")})
    ctx.bus.publish(topics.STATE, st)
    assert pol.fire(5.0 + PERIOD), "a non-finite number in the decision must mean fire, not skip"
    assert pol.by_reason["uncertainty"] == 1


def test_near_the_goal_is_the_actuations_goal_milestone_not_only_the_vessel_end(rig):
    ctx, pol, pred = rig
    _driving(ctx, pol, pred, 5.0, 50.0, 5, speed=0.2)
    assert not pol.fire(5.0 + PERIOD)         # no goal declared: the far end (100 mm) is the goal
    ctx.bus.publish(topics.GOAL, 5)           # the operator's goal: milestone 5, at s = 50 mm
    pol._t_last_fire = 5.0 + PERIOD
    assert pol.fire(5.0 + 2 * PERIOD) and pol.by_reason["goal"] == 1
    for bad in (None, -1, 99, True, 2.5):     # no goal, or a malformed one: back to the vessel end
        ctx.bus.publish(topics.GOAL, bad)
        ctx.bus.publish(topics.STATE, _state(6.0, 50.0, 5, 0.2))  # the last pulse answered
        pred.t0 = pol._t_last_fire = 6.0
        assert not pol.fire(6.0 + PERIOD), bad


class _Exploding(FakePredictor):
    def predict(self, t):
        raise ValueError("solver diverged")


class _NoPredict:
    """Declares predicts but has no predict(): the binding is refused (check_imaging); if it
    got through anyway the decision's AttributeError fires, it does not reach the source."""


@pytest.mark.parametrize("pred", [_Exploding(), _NoPredict()], ids=["predict_raises", "no_predict"])
def test_an_exception_in_the_decision_fires_and_reports_one_imaging_fault(pred):
    from vistad.types import FaultLevel

    ctx = make_ctx(straight_twin(100.0, spacing_mm=10.0), drop_z_projection())
    pol = AdaptiveImaging(AdaptiveImaging.Options(floor_hz=3.0, after_command_pulses=0, full_rate_after_resume_s=0.0), ctx)
    pol.bind(pred)
    ctx.bus.publish(topics.SUPERVISOR, "NAVIGATING")
    ctx.bus.publish(topics.COMMAND, _cmd(0.0, 1))
    pol._full_until = -math.inf
    fired = []
    for k in range(1, 6):
        t = 5.0 + k * PERIOD
        ctx.bus.publish(topics.STATE, _state(t - 0.01, 8.0, 1, 1.0))
        pol._t_last_fire = t - 0.01
        fired.append(pol.fire(t))
    assert all(fired) and pol.by_reason["fault"] == 5 and pol.stats()["errors"] == 5
    faults = ctx.shared["faults"]
    assert len(faults) == 1 and faults[0].source == "imaging" and faults[0].level is FaultLevel.WARN, faults


def test_idle_hz_must_be_positive_and_counts_in_the_longest_gap():
    """idle_hz = 0 left ARMED/HOLD without images: the state went stale and start or resume was
    refused for good. It must be > 0, and its interval is part of the gap the binding checks."""
    ctx = make_ctx(straight_twin(100.0, spacing_mm=10.0), drop_z_projection())
    with pytest.raises(InputError, match=r"idle_hz = 0.0, expected a positive number"):
        AdaptiveImaging(AdaptiveImaging.Options(idle_hz=0.0), ctx)
    assert AdaptiveImaging(AdaptiveImaging.Options(floor_hz=3.0, idle_hz=0.5), ctx).max_interval_s() == pytest.approx(2.0)
    assert AdaptiveImaging(AdaptiveImaging.Options(floor_hz=3.0, idle_hz=4.0), ctx).max_interval_s() == pytest.approx(1 / 3)
    meta = {f.name: f.metadata for f in AdaptiveImaging.Options.__dataclass_fields__.values()}
    assert meta["idle_hz"]["min"] > 0
