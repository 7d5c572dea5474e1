"""build_twin end to end: milestones, provenance, file round trip, bad choices."""

from __future__ import annotations

import hashlib
import json
import math

import numpy as np
import pytest

import vistad
from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin.build import build_twin, twin_from_mesh, twin_from_points
from vistad.twin.magnet import field_rotation_axis
from vistad.twin.model import Twin, milestone_tangents
from vistad.twin.spacing import RESOLUTION_FLOOR_MM, worst_mismatch_deg

from .conftest import curve_distance_mm, y_mesh


@pytest.fixture(scope="module")
def helix_twin(helix_stl):
    return build_twin(helix_stl)


def test_helix_twin_from_stl(helix_twin, helix_stl):
    tw = helix_twin
    ph = get_phantom("helix")
    assert tw.length_mm == pytest.approx(243.0, rel=0.01)
    n_expected = math.floor(tw.length_mm / tw.spacing_mm) + 1
    assert abs(tw.n_milestones - n_expected) <= 1
    assert tw.milestone_s_mm[0] == 0.0
    np.testing.assert_allclose(np.diff(tw.milestone_s_mm)[:-1], tw.spacing_mm, atol=1e-9)
    np.testing.assert_allclose(tw.tangents, milestone_tangents(tw.milestones_mm), atol=1e-12)
    # milestones lie on the twin's centerline and near the analytic curve
    np.testing.assert_allclose(tw.milestones_mm, tw.point_at(tw.milestone_s_mm), atol=1e-9)
    assert curve_distance_mm(ph, tw.milestones_mm).max() < 0.6
    # default spacing: the rule at 95 % retention, and it holds on this geometry
    prov = tw.provenance
    assert prov["spacing"]["retention"] == 0.95 and prov["spacing"]["tolerance_deg"] == 18.26
    assert prov["worst_mismatch_deg"] <= 18.26
    assert worst_mismatch_deg(tw.centerline_mm, tw.spacing_mm) <= 18.26
    assert tw.spacing_mm >= RESOLUTION_FLOOR_MM
    # provenance: file, hash, version, pitch
    assert prov["source"]["file"] == "helix.stl"
    assert prov["source"]["sha256"] == hashlib.sha256(helix_stl.read_bytes()).hexdigest()
    assert prov["vistad_version"] == vistad.__version__
    assert prov["centerline"]["pitch_mm"] == pytest.approx(tw.lumen_radius_mm / 4, rel=1e-3)
    assert prov["warnings"] == []
    for i, a in enumerate(tw.actuator_milestones):
        np.testing.assert_allclose(field_rotation_axis(tw.milestones_mm[i] - a.position_mm, a.spin_axis), tw.tangents[i], atol=1e-9)


def test_twin_file_round_trip(helix_twin, tmp_path):
    path = tmp_path / "twin.json"
    helix_twin.save(path)
    raw = json.loads(path.read_text())
    for key in ("centerline_mm", "length_mm", "spacing_mm", "milestones_mm", "tangents", "actuator_milestones", "provenance"):
        assert key in raw
    back = Twin.load(path)
    assert back.n_milestones == helix_twin.n_milestones
    np.testing.assert_allclose(back.milestones_mm, helix_twin.milestones_mm, atol=1e-4)
    np.testing.assert_allclose(back.actuator_milestones[3].spin_axis, helix_twin.actuator_milestones[3].spin_axis, atol=1e-6)
    step = np.linalg.norm(np.diff(back.centerline_mm, axis=0), axis=1)
    assert step.max() <= 0.5
    assert not list(tmp_path.glob(".*tmp"))


def test_retention_90_allows_wider_spacing(arc_stl):
    a95 = build_twin(arc_stl)
    a90 = build_twin(arc_stl, retention=0.90)
    assert a90.spacing_mm > a95.spacing_mm
    assert a90.provenance["worst_mismatch_deg"] <= 25.79
    assert a90.provenance["spacing"]["tolerance_deg"] == 25.79


def test_explicit_spacing_and_parameters(arc_stl):
    tw = build_twin(arc_stl, spacing_mm=4.0, magnet_distance_mm=100.0, lead_mm=5.0, approach=(0, 1, 0))
    assert tw.spacing_mm == 4.0
    assert tw.n_milestones == math.floor(tw.length_mm / 4.0) + 1 + (tw.length_mm % 4.0 > 2.0)
    assert tw.provenance["spacing"]["rule"] == "given"
    assert tw.provenance["parameters"]["actuator"]["distance_mm"] == 100.0
    np.testing.assert_allclose(tw.actuator_milestones[2].position_mm - tw.milestones_mm[2] - 5.0 * tw.tangents[2],
                               [0.0, 100.0, 0.0], atol=1e-9)


def test_bad_choices(arc_stl, tmp_path):
    with pytest.raises(InputError, match="both given"):
        build_twin(arc_stl, spacing_mm=5.0, retention=0.95)
    with pytest.raises(InputError, match="below the 0.3 mm resolution floor"):
        build_twin(arc_stl, spacing_mm=0.1)
    with pytest.raises(InputError, match="not shorter than the path"):
        build_twin(arc_stl, spacing_mm=500.0)
    with pytest.raises(InputError, match="0.95 or 0.90"):
        build_twin(arc_stl, retention=0.8)
    with pytest.raises(InputError, match=r"missing\.stl: file not found"):
        build_twin(tmp_path / "missing.stl")


def test_branched_mesh_warns_in_provenance(tmp_path):
    path = tmp_path / "y.stl"
    y_mesh().export(path)
    tw = build_twin(path, inlet_mm=(0, 0, 0))
    assert len(tw.provenance["centerline"]["branch_points_mm"]) == 1
    assert any("branches" in w for w in tw.provenance["warnings"])
    assert np.linalg.norm(tw.milestones_mm[0]) < 0.6


def test_csv_and_markups_build_the_same_twin(tmp_path):
    ph = get_phantom("sinusoid")
    pts = ph.sample(1.0)
    csv = tmp_path / "c.csv"
    csv.write_text("x,y,z\n" + "\n".join(f"{x:.6f},{y:.6f},{z:.6f}" for x, y, z in pts))
    mrk = tmp_path / "c.mrk.json"
    ras = pts * [-1.0, -1.0, 1.0]  # written in RAS, read back as LPS = the original points
    mrk.write_text(json.dumps({"markups": [{"type": "Curve", "coordinateSystem": "RAS",
                                            "controlPoints": [{"position": list(map(float, p))} for p in ras]}]}))
    a = build_twin(csv, spacing_mm=5.0)
    b = build_twin(mrk, spacing_mm=5.0)
    assert a.length_mm == pytest.approx(ph.length_mm, rel=1e-3)
    np.testing.assert_allclose(a.milestones_mm, b.milestones_mm, atol=1e-5)
    assert curve_distance_mm(ph, a.centerline_mm).max() < 0.01
    assert a.provenance["source"]["kind"] == "points" and a.provenance["centerline"]["pitch_mm"] is None


def test_twin_from_points_and_mesh():
    ph = get_phantom("flow")
    tw = twin_from_points(ph.sample(0.5))
    assert tw.length_mm == pytest.approx(162.0, abs=1.0)
    assert tw.provenance["worst_mismatch_deg"] <= 18.26
    tm = twin_from_mesh(get_phantom("straight").mesh(), spacing_mm=10.0)
    assert tm.n_milestones == 11
    np.testing.assert_allclose(tm.tangents, np.tile([1.0, 0.0, 0.0], (11, 1)), atol=1e-3)
