"""One numbering everywhere: the leg ("forward leg 1 of 2 → goal 19") comes from the actuation's
plan and the milestone from its index over the last index ("7/19"); the panel and the dashboard
(through operator_fields) show the same strings."""

from __future__ import annotations

from types import SimpleNamespace

from tests.actuation.helpers import Feed, make_ctx, make_twin
from vistad.loop.summary import _leg_status
from vistad.operator import leg_label, milestone_label, operator_fields
from vistad.plugins.actuation.rotation import RotationActuation


def _status(act, twin, st):
    """The fields of the daemon's status snapshot that the operator views read, from the same
    functions (vistad.loop.summary) over a stand-in pipeline."""
    p = SimpleNamespace(actuation=act, ctx=SimpleNamespace(twin=twin))
    return {"state": "NAVIGATING", "reason": "start", "hold_causes": {}, "navigation": {"milestone": st.milestone, "s_mm": st.s_mm},
            "twin": {"n_milestones": twin.n_milestones}, "leg": _leg_status(p)}


def test_the_leg_counts_the_plan_and_the_milestone_its_index():
    twin = make_twin("helix", spacing_mm=5.0)
    ctx, _ = make_ctx(twin)
    act = RotationActuation(RotationActuation.Options(), ctx)
    feed = Feed(twin)
    last = twin.n_milestones - 1
    assert act.leg is None
    st = feed.at(feed.s_of(3))
    act.request("start", st, st.t)
    assert act.leg == (0, 2) and act.goal == last
    ops = operator_fields(_status(act, twin, st))
    assert ops["leg_label"] == f"forward leg 1 of 2 → goal {last}"
    assert ops["milestone_label"] == f"3/{last}" == milestone_label(3, twin.n_milestones)
    # the far end reached: the second leg, back to milestone 0
    st = feed.at(feed.s_of(last))
    act.on_state(st, st.t)
    assert act.leg == (1, 2) and act.goal == 0
    ops = operator_fields(_status(act, twin, st))
    assert ops["leg_label"] == "backward leg 2 of 2 → goal 0"
    assert ops["milestone_label"] == f"{last}/{last}"
    # on the way back, a reverse is a new plan of one leg (to the far end again)
    st = feed.at(feed.s_of(last - 3))
    act.on_state(st, st.t)
    act.request("reverse", st, st.t)
    assert act.leg == (0, 1) and act.goal == last
    assert operator_fields(_status(act, twin, st))["leg_label"] == f"forward leg 1 of 1 → goal {last}"
    assert leg_label(None) == "-" and milestone_label(None, 20) == "-"


def test_a_resume_waiting_for_its_image_reads_as_such():
    from vistad.operator import headline

    st = {"state": "PAUSED", "reason": "pause", "hold_causes": {}, "resume_pending": True}
    assert headline(st) == "PAUSED — resuming: the C-arm is imaging for a fresh state first"
    assert headline({**st, "resume_pending": False}) == "PAUSED"

