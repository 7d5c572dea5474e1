"""Regressions for the defects an independent safety review of #17 found in the off-route
policy (vistad/loop/offroute.py; notes/rev17.md): no forward command from a wrong branch, no
reverse after its timeout, a HOLD when no reverse can be built, a retry that ends the episode
only with a command, and the operator's requests refused while the robot backs out."""
from tests.tree.test_tree_offroute_policy import route, _state, FakeActuation, _run  # noqa: F401
from vistad.loop.offroute import BACK_MM, REVERSE_TIMEOUT_S, OffRoutePolicy
from vistad.types import Sense


def _reversing(route):
    p, act = OffRoutePolicy("reverse", 3, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    _run(p.command(_state(route, 1, 30.0), 0.1, act.actuate, act))
    rev = _run(p.command(_state(route, 2, s_j, True, 1, 2.5), 0.2, act.actuate, act))
    assert rev.reason == "off_route_reverse" and p.active
    return p, act, s_j, rev


def test_goal_request_mid_reverse_must_not_give_a_forward_command(route):
    p, act, s_j, rev = _reversing(route)
    cmd = p.request(act, "goal", _state(route, 3, s_j, True, 1, 3.0), 0.5, goal=8)
    assert cmd is None or cmd.reason == "off_route_reverse", f"forward {cmd.reason!r} {cmd.sense} from an off-route state"


def test_start_request_while_reverse_episode_open_must_not_drive_forward(route):
    # stop mid-reverse -> IDLE -> arm -> start: the policy still thinks it is reversing,
    # Pipeline.drive_problem exempts off-route states while policy.active, and request('start') is not remapped
    p, act, s_j, rev = _reversing(route)
    cmd = p.request(act, "start", _state(route, 3, s_j, True, 1, 3.0), 5.0)
    assert cmd is None or cmd.sense is not Sense.FORWARD, "start from an off-route state drives forward"


def test_operator_reverse_mid_reverse_replaces_the_policy_reverse(route):
    p, act, s_j, rev = _reversing(route)
    cmd = p.request(act, "reverse", _state(route, 3, s_j, True, 1, 3.0), 0.5)
    assert cmd is None or cmd.reason == "off_route_reverse", f"actuation's {cmd.reason!r} (route-tangent axis) replaces the deliberate reverse"


def test_resume_after_reverse_timeout_must_not_reissue_the_reverse(route):
    p, act, s_j, rev = _reversing(route)
    late = 0.2 + REVERSE_TIMEOUT_S + 5.0
    # (during a HOLD the pipeline does not report the SAFE_STOP: _check_state_health reports only while navigating)
    again = p.request(act, "resume", _state(route, 3, s_j, True, 1, 3.0), late)
    assert again is None, "the reverse is re-issued after its timeout expired"


def test_reverse_that_cannot_be_built_must_fault(route):
    # an off-route state whose edge is not among the junction's other_edges (or junction None/out of range):
    # no reverse, no HOLD, no timeout -> the last forward command keeps driving into the wrong branch
    p, act = OffRoutePolicy("reverse", 3, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    _run(p.command(_state(route, 1, 30.0), 0.1, act.actuate, act))
    for k in range(2, 40):
        st = _state(route, k, s_j, True, 99, 2.5)
        f = p.fault(st, k * 1.0)
        c = _run(p.command(st, k * 1.0, act.actuate, act))
        if f is not None or c is not None:
            return
    raise AssertionError(f"38 s off route: no fault, no command (wrong_turns={p.wrong_turns}, active={p.active})")


def test_drive_problem_lets_goal_and_start_through_off_route_while_reversing(route):
    """The gate in loop/requests.py for goal (and drive_refusal for start) is Pipeline.drive_problem:
    while the policy is reversing it accepts an off-route state for EVERY request, not just resume."""
    from types import SimpleNamespace
    from vistad.loop.pipeline import Pipeline
    p, act, s_j, rev = _reversing(route)
    st = _state(route, 3, s_j, True, 1, 3.0)
    fake = SimpleNamespace(state=st, off_route=p, config=SimpleNamespace(navigation=SimpleNamespace(max_stale_s=1.0)))
    for what in ("goal", "start"):
        assert Pipeline.drive_problem(fake, st.t, what) is not None, f"an off-route state may drive a {what} while the reverse is active"
        assert p.refusal(what) is not None
    assert Pipeline.drive_problem(fake, st.t, "resume") is None  # a resume re-issues the reverse
    assert p.refusal("resume") is None and p.refusal("stop") is None
    # a stop ends the episode: the next start is judged like any other, from an on-route state
    p.request(act, "stop", st, 1.0)
    assert not p.active and Pipeline.drive_problem(fake, st.t, "start") is not None


def test_retry_without_a_command_must_not_leave_the_reverse_spinning(route):
    """offroute.py:120-128: the episode is closed (recovered += 1) BEFORE the actuation's resume
    is known to give a command; if it gives None (refused/finished) the reverse stands on the
    outputs, nobody owns it and nothing faults: the robot keeps backing along the route."""
    p, act, s_j, rev = _reversing(route)
    act.request = lambda what, state, now, goal=None: None   # e.g. the actuation refuses the resume
    st = _state(route, 9, s_j - BACK_MM - 1.0)
    c = _run(p.command(st, 3.0, act.actuate, act))
    assert c is not None or p.active or p.fault(st, 3.0) is not None, \
        "retry gave no command, the policy left the reverse state and raised nothing: the backward spin stands"
