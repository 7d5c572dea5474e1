"""Field at the robot against the numbers in PHYSICS.md (50 mm N52 cube, M = 143 A m^2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.sim.field import field_at_robot, relate_to_tangent, sample_field
from vistad.twin.magnet import dipole_field_T, field_rotation_axis, spin_axis_for

X = np.array([1.0, 0.0, 0.0])
M = 143.0


def test_dipole_magnitudes_at_90_mm():
    # equatorial (moment perpendicular to the offset) and axial (moment along it)
    eq = np.linalg.norm(dipole_field_T(np.array([0.0, 90.0, 0.0]), M * X)) * 1e3
    ax = np.linalg.norm(dipole_field_T(np.array([90.0, 0.0, 0.0]), M * X)) * 1e3
    assert 19.3 <= eq <= 19.7
    assert ax == pytest.approx(39.0, abs=0.5)
    assert ax / eq == pytest.approx(2.0, rel=1e-9)


def test_axial_placement_circular_same_sense_and_pull():
    # robot 90 mm along the magnet's spin axis (twin x), robot minus magnet = +90 x
    s = sample_field(np.array([90.0, 0.0, 0.0]), X)
    assert np.allclose(s.rotation_axis, X, atol=1e-9)  # same sense
    assert s.B_min_T * 1e3 == pytest.approx(19.6, abs=0.1)
    assert s.B_max_T / s.B_min_T == pytest.approx(1.0, abs=1e-6)
    # pull toward the magnet (-x), 3 mu0 m_r M / (4 pi r^4) = 0.39 mN
    f = np.array(s.force_N) * 1e3
    assert f[0] == pytest.approx(-0.39, abs=0.01)
    assert np.hypot(f[1], f[2]) < 1e-6


def test_radial_placement_opposite_sense_two_to_one():
    # magnet 90 mm beside the robot (robot minus magnet = -90 y), spinning about the vessel x
    s = sample_field(np.array([0.0, -90.0, 0.0]), X)
    assert np.allclose(s.rotation_axis, -X, atol=1e-9)  # opposite sense
    assert s.B_min_T * 1e3 == pytest.approx(19.6, abs=0.1)
    assert s.B_max_T / s.B_min_T == pytest.approx(2.0, rel=1e-6)
    f = np.array(s.force_N) * 1e3
    # into the wall, toward the magnet: 1.542 x the axial value; nothing along the vessel
    assert f[1] == pytest.approx(0.61, abs=0.01)
    assert abs(f[0]) < 1e-6


def test_radial_lead_25_mm_gives_23_deg_and_forward_pull():
    # magnet 25 mm ahead of the robot along the tangent (+x), 90 mm beside, Omega along the vessel
    fa = field_at_robot(np.zeros(3), X, np.array([25.0, 90.0, 0.0]), -X)
    assert fa.theta_deg == pytest.approx(1.5 * math.degrees(math.atan(25.0 / 90.0)), abs=0.5)  # ~23 deg
    assert fa.sense == 1
    assert fa.F_parallel_N * 1e3 == pytest.approx(0.16, abs=0.01)
    assert fa.F_perp_N * 1e3 == pytest.approx(0.49, abs=0.01)
    assert fa.sample.B_min_T * 1e3 == pytest.approx(17.6, abs=0.1)  # PHYSICS 2.2: 17.6-34.2 mT
    assert fa.sample.B_max_T * 1e3 == pytest.approx(34.2, abs=0.1)


@pytest.mark.parametrize("lead_mm, pull_mN", [(10.0, 0.08), (20.0, 0.14), (40.0, 0.19)])
def test_lead_table(lead_mm, pull_mN):
    fa = field_at_robot(np.zeros(3), X, np.array([lead_mm, 90.0, 0.0]), -X)
    assert fa.F_parallel_N * 1e3 == pytest.approx(pull_mN, abs=0.01)


def test_spin_axis_for_puts_field_axis_on_tangent():
    rng = np.random.default_rng(7)
    for _ in range(20):
        rel = rng.normal(size=3)
        rel *= rng.uniform(70.0, 120.0) / np.linalg.norm(rel)
        t = rng.normal(size=3)
        t /= np.linalg.norm(t)
        fa = relate_to_tangent(sample_field(rel, spin_axis_for(rel, t)), tuple(t))
        assert fa.theta_deg < 1e-4
        assert fa.sense == 1


def test_sampled_axis_matches_closed_form_for_any_spin_axis():
    rng = np.random.default_rng(3)
    for _ in range(20):
        rel = rng.normal(size=3) * 60.0
        omega = rng.normal(size=3)
        omega /= np.linalg.norm(omega)
        s = sample_field(rel, omega)
        assert np.allclose(s.rotation_axis, field_rotation_axis(rel, omega), atol=1e-9)


@pytest.mark.parametrize("phases", [8, 16])
def test_phase_count_converges(phases):
    rel = np.array([-25.0, -90.0, 10.0])
    ref = sample_field(rel, -X, phases=12)
    s = sample_field(rel, -X, phases=phases)
    # within 0.2 % of the force's magnitude (the |B| harmonics alias slowly at 8 phases)
    err = np.linalg.norm(np.subtract(s.force_N, ref.force_N)) / np.linalg.norm(ref.force_N)
    assert err < 2e-3
    assert s.B_min_T == pytest.approx(ref.B_min_T, rel=1e-9)


def test_force_scales_with_moments_and_inverse_fourth_power():
    rel = np.array([90.0, 0.0, 0.0])
    f90 = sample_field(rel, X).force_N[0]
    f180 = sample_field(2 * rel, X).force_N[0]
    assert f90 / f180 == pytest.approx(16.0, rel=1e-3)
    f_half = sample_field(rel, X, magnet_moment_Am2=71.5, robot_moment_Am2=3e-4).force_N[0]
    assert f90 / f_half == pytest.approx(4.0, rel=1e-9)


def _reference_sample(p, spin_axis, M=143.0, m_r=6e-4, phases=12, h=0.05):
    """The field sample as first written, on arrays: every phase at every stencil point from
    dipole_field_T, omega_h from sum_k B_k x B_k+1. The reference of the float version."""
    from vistad.sim.field import _rotation_basis

    e1, e2 = _rotation_basis(spin_axis)
    stencil = np.vstack([np.zeros(3), np.eye(3), -np.eye(3)])
    ab = dipole_field_T((np.asarray(p, float)[None, :] + h * stencil)[:, None, :], (M * np.array([e1, e2]))[None, :, :])
    phi = 2.0 * np.pi / phases * np.arange(phases)
    B = np.stack([np.cos(phi), np.sin(phi)], axis=1) @ ab   # (7, K, 3)
    norm = np.linalg.norm(B, axis=-1)
    w = np.cross(B[0], np.roll(B[0], -1, axis=0)).sum(axis=0)
    force = m_r * ((norm[1:4] - norm[4:7]) / (2.0 * h * 1e-3)).mean(axis=1)
    a, b = ab[0, 0], ab[0, 1]
    ev = np.linalg.eigvalsh(np.array([[a @ a, a @ b], [a @ b, b @ b]]))
    return w / np.linalg.norm(w), math.sqrt(ev[0]), math.sqrt(ev[1]), force


@pytest.mark.parametrize("phases", [8, 12, 16])
def test_float_field_sample_matches_the_array_reference(phases):
    rng = np.random.default_rng(phases)
    for _ in range(200):
        p = rng.normal(size=3)
        p *= rng.uniform(30.0, 220.0) / np.linalg.norm(p)
        omega = rng.normal(size=3)
        s = sample_field(p, omega, phases=phases)
        w, bmin, bmax, f = _reference_sample(p, omega, phases=phases)
        assert np.allclose(s.rotation_axis, w, rtol=0, atol=1e-12)
        assert s.B_min_T == pytest.approx(bmin, rel=1e-9) and s.B_max_T == pytest.approx(bmax, rel=1e-12)
        # the force is a difference of nearly equal norms: agreement to ~1e-12 of its size
        assert np.allclose(s.force_N, f, rtol=0, atol=1e-10 * np.abs(f).max())
        assert s.distance_mm == pytest.approx(float(np.linalg.norm(p)), rel=1e-15)
