"""Adaptive milestones: fewer milestones than the uniform rule at the same tolerance, held axes
centred on their cells, and a sharp kink that costs milestones only at the kink."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

import argparse

from vistad.twin import commands
from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin.build import twin_from_points
from vistad.twin.model import Twin
from vistad.twin.spacing import (
    RESOLUTION_FLOOR_MM,
    adaptive_milestones,
    adaptive_twin,
    choose_spacing,
    held_mismatch_deg,
    milestone_s_mm,
    minimax_axis,
)

TOL_95 = 18.26


def cli_main(argv: list[str]) -> int:
    """The twin commands through argparse (not vistad.cli.main, which configures logging on the
    captured stdout for the rest of the session)."""
    p = argparse.ArgumentParser(prog="vistad")
    commands.register(p.add_subparsers(dest="command"))
    args = p.parse_args(argv)
    return args.func(args)


@pytest.mark.parametrize("name", ["arc", "helix", "sinusoid", "flow"])
def test_adaptive_never_worse_than_uniform(name):
    c = get_phantom(name).sample(0.25)
    a = adaptive_milestones(c)
    u = choose_spacing(c)
    n_uniform = len(milestone_s_mm(float(a.s_mm[-1]), u.spacing_mm))
    assert len(a.s_mm) <= n_uniform
    assert a.worst_mismatch_deg <= TOL_95 + 0.05
    # the reported worst is what holding each axis over its midpoint cell really gives
    _, m = held_mismatch_deg(c, a.s_mm, a.axes)
    assert m.max() <= TOL_95 + 0.2
    assert a.s_mm[0] == 0.0 and a.s_mm[-1] == pytest.approx(get_phantom(name).length_mm, abs=0.3)
    assert np.all(np.diff(a.s_mm) >= RESOLUTION_FLOOR_MM - 1e-9)


def test_helix_needs_about_half_the_uniform_milestones():
    c = get_phantom("helix").sample(0.25)
    a = adaptive_milestones(c)
    assert len(a.s_mm) <= 11  # uniform: 19-20 at 13.1-13.7 mm
    gaps = np.diff(a.s_mm)
    assert gaps.min() > 20.0  # constant curvature: even gaps, not alternating short/long


def test_straight_vessel_needs_two_milestones():
    a = adaptive_milestones(get_phantom("straight").sample(0.5))
    assert len(a.s_mm) == 2 and a.worst_mismatch_deg < 0.1


def _kinked(angle_deg: float = 70.0) -> np.ndarray:
    """60 mm straight, a 70 deg turn within 0.4 mm (a kink), 60 mm straight; 0.1 mm points."""
    a = np.radians(angle_deg)
    first = np.stack([np.arange(0.0, 60.0, 0.1), np.zeros(600), np.zeros(600)], axis=1)
    d = np.array([math.cos(a), math.sin(a), 0.0])
    turn = [first[-1] + 0.1 * np.array([math.cos(a * k / 4), math.sin(a * k / 4), 0.0]) for k in range(1, 5)]
    turn = np.cumsum(np.vstack([first[-1:], np.array(turn) - np.vstack([first[-1:], turn[:-1]])]), axis=0)[1:]
    second = turn[-1] + np.arange(0.1, 60.0, 0.1)[:, None] * d[None, :]
    return np.vstack([first, turn, second])


def test_sharp_kink_keeps_spacing_above_the_floor_away_from_the_kink():
    c = _kinked()
    a = adaptive_milestones(c)
    s_kink = 60.2
    gaps = np.diff(a.s_mm)
    mids = 0.5 * (a.s_mm[1:] + a.s_mm[:-1])
    far = np.abs(mids - s_kink) > 10.0
    assert far.any()
    assert gaps[far].min() > 10.0, (a.s_mm, gaps)   # away from the kink: long gaps, nowhere near the floor
    assert np.all(gaps >= RESOLUTION_FLOOR_MM - 1e-9)
    # the uniform rule collapses everywhere to serve the kink
    u = choose_spacing(c)
    assert u.spacing_mm < 2.0
    assert len(a.s_mm) < len(milestone_s_mm(float(a.s_mm[-1]), u.spacing_mm)) / 5


def test_minimax_axis_centres_an_arc():
    ang = np.radians(np.linspace(0.0, 30.0, 61))
    t = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    axis, worst = minimax_axis(t)
    assert worst == pytest.approx(15.0, abs=0.05)
    assert math.degrees(math.atan2(axis[1], axis[0])) == pytest.approx(15.0, abs=0.1)


def test_adaptive_twin_records_rule_milestones_and_worst(tmp_path):
    twin = twin_from_points(get_phantom("arc").sample(0.5))
    ad = adaptive_twin(twin)
    rule = ad.provenance["spacing"]
    assert rule["rule"].startswith("adaptive")
    assert rule["milestone_s_mm"] == pytest.approx(list(ad.milestone_s_mm), abs=1e-3)
    assert ad.provenance["worst_mismatch_deg"] <= TOL_95 + 0.05
    assert len(ad.actuator_milestones) == ad.n_milestones < twin.n_milestones
    ad.save(tmp_path / "t.json")
    back = Twin.load(tmp_path / "t.json")
    assert np.allclose(back.milestone_s_mm, ad.milestone_s_mm, atol=1e-3)
    assert np.allclose(back.tangents, ad.tangents, atol=1e-5)


def test_cli_build_adaptive_and_show(tmp_path, capsys):
    pts = tmp_path / "arc.csv"
    np.savetxt(pts, get_phantom("arc").sample(0.5), delimiter=",", header="x,y,z", comments="")
    out = tmp_path / "twin.json"
    assert cli_main(["twin", "build", str(pts), "-o", str(out), "--spacing", "adaptive"]) == 0
    text = capsys.readouterr().out
    assert "adaptive" in text
    raw = json.loads(out.read_text())
    assert raw["provenance"]["spacing"]["rule"].startswith("adaptive")
    png = tmp_path / "twin.png"
    assert cli_main(["twin", "show", str(out), "-o", str(png)]) == 0
    assert png.stat().st_size > 1000


def test_cli_rejects_mm_spacing_with_retention(tmp_path, capsys):
    pts = tmp_path / "arc.csv"
    np.savetxt(pts, get_phantom("arc").sample(0.5), delimiter=",", header="x,y,z", comments="")
    with pytest.raises(InputError, match="both given"):
        cli_main(["twin", "build", str(pts), "-o", str(tmp_path / "t.json"), "--spacing", "5", "--retention", "0.95"])
    assert not (tmp_path / "t.json").exists()
