"""The off-route policy (vistad/loop/offroute.py) on the shipped tree bench's route twin: HOLD,
or the one deliberate reverse command, nothing else from an off-route state, the retry behind
the junction, SAFE_STOP when the retries are spent or the reverse does not bring the robot back."""

from __future__ import annotations

import asyncio
import dataclasses

import numpy as np
import pytest

from tests.bench.test_closed_loop import REPO
from vistad.loop.offroute import BACK_MM, REVERSE_TIMEOUT_S, OffRoutePolicy
from vistad.twin.magnet import field_rotation_axis
from vistad.twin.model import Twin
from vistad.twin.route import navigation_twin
from vistad.types import FaultLevel, MagnetCommand, NavState, Sense


@pytest.fixture(scope="module")
def route():
    return navigation_twin(Twin.load(REPO / "etc/phantoms/tree/twin.json"), 3, source="test")


def _state(twin, seq, s_mm, off=False, edge=None, into=None):
    i = twin.milestone_of_s(s_mm)
    return NavState(seq=seq, t=seq / 15.0, milestone=i, s_mm=s_mm, position_mm=tuple(twin.point_at(s_mm)),
                    tangent=tuple(twin.tangent_at(s_mm)), confidence=1.0, detection=object(),  # type: ignore[arg-type]
                    off_route=off, off_route_junction=0 if off else None, off_route_edge=edge if off else None,
                    off_route_mm=into if off else None)


class FakeActuation:
    """Counts calls; its commands come numbered 1, 2, ... as an EventActuation's do."""

    def __init__(self, twin):
        self.twin, self.calls, self.requests, self._seq = twin, 0, [], 0
        self.last_command = None

    def _cmd(self, state, now, reason):
        self._seq += 1
        a = self.twin.actuator_milestones[state.milestone]
        self.last_command = MagnetCommand(self._seq, now, state.seq, state.milestone, tuple(a.position_mm), tuple(a.spin_axis),
                                          tuple(a.field_axis), Sense.FORWARD, 5.0, True, 1, 0.0, True, reason)
        return self.last_command

    async def actuate(self, state, now):
        self.calls += 1
        return self._cmd(state, now, "milestone")

    def request(self, what, state, now, goal=None):
        self.requests.append(what)
        return self._cmd(state, now, what)


def _run(coro):
    return asyncio.new_event_loop().run_until_complete(coro)


def test_hold_policy_holds_and_never_commands_off_route(route):
    p, act = OffRoutePolicy("hold", 3, route), FakeActuation(route)
    on = _state(route, 1, 30.0)
    assert _run(p.command(on, 1.0, act.actuate, act)).reason == "milestone" and p.fault(on, 1.0) is None
    off = _state(route, 2, 45.0, off=True, edge=1, into=2.5)
    f = p.fault(off, 2.0)
    assert f.level is FaultLevel.HOLD and f.reason == "off route after junction 0 (entered edge 1)"
    assert _run(p.command(off, 2.0, act.actuate, act)) is None and act.calls == 1


def test_reverse_backs_out_along_the_wrong_branch_then_retries_behind_the_junction(route):
    p, act = OffRoutePolicy("reverse", 3, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    cmds = [_run(p.command(_state(route, k, 20.0 + k), k / 15, act.actuate, act)) for k in range(1, 4)]
    assert [c.seq for c in cmds] == [1, 2, 3]
    off = _state(route, 10, s_j, off=True, edge=1, into=2.2)
    assert p.fault(off, 1.0) is None                    # reverse: no HOLD while retries are left
    rev = _run(p.command(off, 1.0, act.actuate, act))
    assert rev.reason == "off_route_reverse" and rev.sense is Sense.BACKWARD and rev.seq == 4 and rev.rotating
    # the field at the junction rotates about the wrong branch's direction (edge 1, away from the junction)
    j = route.route["junctions"][0]
    branch = np.asarray(next(o for o in j["other_edges"] if o["edge"] == 1)["centerline_mm"])
    d = branch[8] - branch[0]
    d /= np.linalg.norm(d)
    w = rev.motor_sign * field_rotation_axis(np.asarray(j["position_mm"]) - np.asarray(rev.position_mm), np.asarray(rev.spin_axis))
    assert float(np.degrees(np.arccos(np.clip(np.dot(w, rev.field_axis), -1, 1)))) < 2.0
    assert float(np.dot(rev.field_axis, d)) > 0.98
    calls = act.calls
    # nothing more while off route, nor on the route but not yet BACK_MM behind the junction
    for k, st in enumerate([_state(route, 11, s_j, True, 1, 3.0), _state(route, 12, s_j, True, 1, 1.0),
                            _state(route, 13, s_j - 0.5 * BACK_MM)]):
        assert _run(p.command(st, 2.0 + k, act.actuate, act)) is None
    assert act.calls == calls and act.requests == []
    retry = _run(p.command(_state(route, 14, s_j - BACK_MM - 0.5), 6.0, act.actuate, act))
    assert act.requests == ["resume"] and retry.reason == "off_route_retry" and retry.seq == 5   # shifted past the reverse
    nxt = _run(p.command(_state(route, 15, s_j - 1.0), 6.1, act.actuate, act))
    assert nxt.seq == 6 and p.numbered(act.request("pause", _state(route, 16, s_j - 1.0), 6.2)).seq == 7   # requests too
    assert p.stats()["wrong_turns"] == 1 and p.recovered == 1 and [e["event"] for e in p.events] == ["reverse", "retry"]


def test_no_command_from_any_off_route_state_but_the_one_reverse(route):
    rng = np.random.default_rng(3)
    p, act = OffRoutePolicy("reverse", 5, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    issued = []
    for k in range(400):
        off = bool(rng.random() < 0.4)
        st = _state(route, k, s_j if off else float(rng.uniform(0, route.length_mm)), off, 1, 2.5)
        if p.fault(st, k) is not None:
            continue
        c = _run(p.command(st, k, act.actuate, act))
        if c is not None:
            issued.append((st.off_route, c.reason, c.seq))
    assert all(reason == "off_route_reverse" for off, reason, _ in issued if off)
    # one reverse per episode: never two in a row without a retry between them
    reasons = [r for _, r, _ in issued if r.startswith("off_route")]
    assert all(a != b for a, b in zip(reasons, reasons[1:])) and reasons
    seqs = [s for _, _, s in issued]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)


def test_retries_spent_and_reverse_timeout_are_safe_stops(route):
    p, act = OffRoutePolicy("reverse", 1, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    off = _state(route, 1, s_j, True, 1, 2.5)
    assert _run(p.command(off, 1.0, act.actuate, act)).reason == "off_route_reverse"
    late = p.fault(_state(route, 2, s_j, True, 1, 4.0), 1.0 + REVERSE_TIMEOUT_S + 0.1)
    assert late.level is FaultLevel.SAFE_STOP and "did not bring the robot back" in late.reason
    _run(p.command(_state(route, 3, s_j - BACK_MM - 1.0), 2.0, act.actuate, act))   # recovered once
    f = p.fault(_state(route, 4, s_j, True, 1, 2.5), 3.0)
    assert f.level is FaultLevel.SAFE_STOP and f.reason.endswith("1 reverse attempts spent")
    p.fault(_state(route, 5, s_j, True, 1, 3.0), 3.1)
    assert p.wrong_turns == 2 and [e["event"] for e in p.events] == ["reverse", "retry", "spent"]   # flagged, once
    assert _run(p.command(_state(route, 4, s_j, True, 1, 2.5), 3.0, act.actuate, act)) is None


def test_unknown_mode_is_refused(route):
    with pytest.raises(ValueError, match="expected 'hold' or 'reverse'"):
        OffRoutePolicy("ignore", 1, route)


def test_a_resume_during_the_reverse_reissues_the_reverse_not_the_forward_drive(route):
    p, act = OffRoutePolicy("reverse", 3, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    _run(p.command(_state(route, 1, 30.0), 0.1, act.actuate, act))
    off = _state(route, 2, s_j, True, 1, 2.5)
    rev = _run(p.command(off, 0.2, act.actuate, act))
    again = p.request(act, "resume", _state(route, 3, s_j, True, 1, 3.0), 0.5)   # e.g. after a stale HOLD cleared
    assert act.requests == ["resume"]                       # the actuation saw it (its phase follows)
    assert again.reason == "off_route_reverse" and again.sense is Sense.BACKWARD and again.seq == rev.seq + 1
    assert again.position_mm == rev.position_mm and again.field_axis == rev.field_axis
    # outside a reverse, requests pass through, numbered past the policy's commands
    _run(p.command(_state(route, 4, s_j - BACK_MM - 1.0), 1.0, act.actuate, act))
    pause = p.request(act, "pause", _state(route, 5, s_j - 4.0), 1.1)
    assert pause.reason == "pause" and pause.seq > again.seq


def test_the_retry_moves_the_arm_back_from_the_reverse_pose(route):
    """The actuation's resume at the milestone it last commanded says arm_move False (the same
    pose as ITS last command), but the arm is at the reverse's pose: the FRI output keeps its
    target for a non-move, so the retry would drive forward with the field still rotating about
    the wrong branch (seen on tree_v seeds 204-206). The retry always moves the arm."""
    class SamePose(FakeActuation):
        def request(self, what, state, now, goal=None):
            import dataclasses
            return dataclasses.replace(super().request(what, state, now, goal), arm_move=False)

    p, act = OffRoutePolicy("reverse", 3, route), SamePose(route)
    s_j = route.route["junctions"][0]["s_mm"]
    _run(p.command(_state(route, 1, s_j - 5.0), 0.1, act.actuate, act))
    rev = _run(p.command(_state(route, 2, s_j, off=True, edge=1, into=2.2), 0.2, act.actuate, act))
    assert rev.reason == "off_route_reverse" and rev.arm_move
    retry = _run(p.command(_state(route, 3, s_j - BACK_MM - 0.5), 0.8, act.actuate, act))
    assert retry.reason == "off_route_retry" and retry.arm_move, retry


def test_the_policy_s_own_arm_moves_are_counted(route):
    """rev17e item 9: the run's arm_movements is the actuation's count, which never saw the
    reverse (the arm over the junction) nor a retry forced to move; the policy counts both."""
    p, act = OffRoutePolicy("reverse", 3, route), FakeActuation(route)
    s_j = route.route["junctions"][0]["s_mm"]
    act.request = lambda what, state, now, goal=None: dataclasses.replace(act._cmd(state, now, what), arm_move=False)
    assert _run(p.command(_state(route, 1, s_j, True, 1, 2.5), 1.0, act.actuate, act)).reason == "off_route_reverse"
    assert p.arm_moves == 1
    retry = _run(p.command(_state(route, 2, s_j - BACK_MM - 1.0), 2.0, act.actuate, act))
    assert retry.reason == "off_route_retry" and retry.arm_move
    assert p.arm_moves == 2 and p.stats()["arm_moves"] == 2
    act.request = lambda what, state, now, goal=None: act._cmd(state, now, what)   # a retry the actuation counted itself
    _run(p.command(_state(route, 3, s_j, True, 1, 2.5), 3.0, act.actuate, act))
    _run(p.command(_state(route, 4, s_j - BACK_MM - 1.0), 4.0, act.actuate, act))
    assert p.arm_moves == 3   # the second reverse only
