"""Actuator milestones: magnet placement and the dipole spin-axis relation."""

from __future__ import annotations

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin.actuator import ActuatorOptions, actuator_milestones
from vistad.twin.magnet import dipole_field_T, field_rotation_axis, perpendicular
from vistad.twin.model import milestone_tangents
from vistad.twin.spacing import milestones_at


@pytest.fixture(scope="module")
def helix_milestones():
    ms, m = milestones_at(get_phantom("helix").sample(0.25), 5.0)
    return ms, m, milestone_tangents(m)


@pytest.mark.parametrize(
    "options",
    [
        ActuatorOptions(),
        ActuatorOptions(lead_mm=25.0),
        ActuatorOptions(approach=(0.3, -1.0, 0.2), distance_mm=120.0),
        ActuatorOptions(approach_mode="radial"),
        ActuatorOptions(approach_mode="radial", smoothing_mm=0.0, max_turn_deg=5.0, lead_mm=-10.0),
    ],
)
def test_field_at_the_robot_turns_about_the_tangent(helix_milestones, options):
    ms, m, t = helix_milestones
    acts, summary = actuator_milestones(m, t, ms, options)
    assert len(acts) == len(m)
    for i, a in enumerate(acts):
        np.testing.assert_allclose(field_rotation_axis(m[i] - a.position_mm, a.spin_axis), t[i], atol=1e-9)
        np.testing.assert_allclose(a.field_axis, t[i], atol=1e-12)
        assert a.motor_sign == 1
    assert summary["field_axis_error"] < 1e-9


def test_field_really_rotates_about_the_tangent(helix_milestones):
    # independent of the linearized relation: the dipole field at m_i over a motor turn stays
    # perpendicular to t_i and turns positively about it
    ms, m, t = helix_milestones
    acts, _ = actuator_milestones(m, t, ms)
    for i in (0, len(m) // 2, len(m) - 1):
        a = acts[i]
        e1 = perpendicular(a.spin_axis)
        e2 = np.cross(a.spin_axis, e1)
        ang = np.linspace(0, 2 * np.pi, 9)
        moments = np.outer(np.cos(ang), e1) + np.outer(np.sin(ang), e2)
        B = dipole_field_T(np.broadcast_to(m[i] - a.position_mm, moments.shape), moments)
        assert np.abs(B @ t[i]).max() < 1e-9 * np.abs(B).max() + 1e-15
        turn = np.cross(B[:-1], B[1:]) @ t[i]
        assert np.all(turn > 0)


def test_fixed_placement_distance_and_lead(helix_milestones):
    ms, m, t = helix_milestones
    acts, _ = actuator_milestones(m, t, ms, ActuatorOptions(distance_mm=90.0))
    for i, a in enumerate(acts):
        np.testing.assert_allclose(a.position_mm - m[i], [0.0, 0.0, 90.0], atol=1e-9)
    acts, _ = actuator_milestones(m, t, ms, ActuatorOptions(lead_mm=25.0))
    for i, a in enumerate(acts):
        np.testing.assert_allclose(a.position_mm - m[i] - 25.0 * t[i], [0.0, 0.0, 90.0], atol=1e-9)


def test_radial_placement_is_perpendicular_and_turn_limited(helix_milestones):
    ms, m, t = helix_milestones
    acts, summary = actuator_milestones(m, t, ms, ActuatorOptions(approach_mode="radial", smoothing_mm=0.0, max_turn_deg=90.0))
    d = np.array([a.position_mm for a in acts]) - m
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 90.0, atol=1e-9)
    assert np.abs(np.einsum("ij,ij->i", d, t)).max() < 1e-6  # radial: perpendicular to t_i
    # radial placement: spin axis antiparallel to t (the dipole's radial relation)
    assert max(np.linalg.norm(a.spin_axis + t[i]) for i, a in enumerate(acts)) < 1e-9
    _, s2 = actuator_milestones(m, t, ms, ActuatorOptions(approach_mode="radial", smoothing_mm=0.0, max_turn_deg=3.0))
    assert s2["max_approach_turn_deg"] <= 3.0 + 1e-6
    assert summary["max_approach_turn_deg"] > 3.0


def test_bad_options(helix_milestones):
    ms, m, t = helix_milestones
    for o, match in (
        (ActuatorOptions(distance_mm=0.0), "distance"),
        (ActuatorOptions(approach=(0.0, 0.0, 0.0)), "approach"),
        (ActuatorOptions(approach_mode="orbit"), "approach_mode"),
        (ActuatorOptions(lead_mm=float("nan")), "lead"),
    ):
        with pytest.raises(InputError, match=match):
            actuator_milestones(m, t, ms, o)
