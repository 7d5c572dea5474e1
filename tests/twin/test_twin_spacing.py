"""The milestone spacing rule: the paper's table, the held-axis mismatch, the chosen spacing."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.sim.phantoms import get_phantom
from vistad.twin import spacing as S


def test_paper_table_reproduces_the_papers_spacings():
    assert S.spacing_from_table(S.PAPER_TABLE, S.tolerance_for_retention(0.95)) == pytest.approx(7.77, abs=0.01)
    assert S.spacing_from_table(S.PAPER_TABLE, S.tolerance_for_retention(0.90)) == pytest.approx(12.93, abs=0.01)


def test_table_edges():
    assert S.spacing_from_table(S.PAPER_TABLE, 40.0) == 20.0
    assert S.spacing_from_table(list(reversed(S.PAPER_TABLE)), 8.25) == pytest.approx(1.5)
    with pytest.raises(InputError, match="below the table"):
        S.spacing_from_table(S.PAPER_TABLE, 5.0)


def test_tolerances():
    assert S.tolerance_for_retention(0.95) == 18.26
    assert S.tolerance_for_retention(0.90) == 25.79
    assert S.tolerance_for_retention(0.95, model="cos") == pytest.approx(math.degrees(math.acos(0.95)))
    with pytest.raises(InputError, match="0.95 or 0.90"):
        S.tolerance_for_retention(0.8)
    with pytest.raises(InputError, match="model"):
        S.tolerance_for_retention(0.95, model="sin")


def test_milestone_positions():
    # L = 20, Δ = 3: 0..18 (7 milestones), tail 2 > 1.5 -> one more at L
    assert S.milestone_s_mm(20.0, 3.0).tolist() == [0, 3, 6, 9, 12, 15, 18, 20]
    # L = 19, Δ = 3: tail 1 <= 1.5 -> floor(L/Δ) + 1
    assert len(S.milestone_s_mm(19.0, 3.0)) == 7
    assert len(S.milestone_s_mm(18.0, 3.0)) == 7


def _circle_arc(radius, sweep_deg, step=0.05):
    a = np.linspace(0, math.radians(sweep_deg), int(radius * math.radians(sweep_deg) / step) + 1)
    return np.stack([radius * np.sin(a), radius * (1 - np.cos(a)), 0 * a], axis=1)


@pytest.mark.parametrize("spacing", [2.0, 5.0, 8.0])
def test_worst_mismatch_on_a_circle_is_spacing_over_radius(spacing):
    # the chord tangent t_i is the tangent at s_i - Δ/2; held until s_i + Δ/2: a turn of Δ/R
    c = _circle_arc(40.0, 120.0)
    assert S.worst_mismatch_deg(c, spacing) == pytest.approx(math.degrees(spacing / 40.0), rel=0.01)


def test_choose_spacing_on_a_circle():
    c = _circle_arc(40.0, 120.0)
    ch = S.choose_spacing(c, retention=0.95)
    # analytic: Δ/R = 18.26 deg -> Δ = 12.75 mm, on the 0.05 mm grid
    assert ch.limited_by == "tolerance"
    assert ch.spacing_mm == pytest.approx(40.0 * math.radians(18.26), abs=0.06)
    assert ch.worst_mismatch_deg <= 18.26
    assert S.worst_mismatch_deg(c, ch.spacing_mm + S.GRID_STEP_MM) > 18.26
    ch90 = S.choose_spacing(c, retention=0.90)
    assert ch90.spacing_mm == pytest.approx(40.0 * math.radians(25.79), abs=0.06)


@pytest.mark.parametrize("name", ["arc", "helix", "sinusoid"])
def test_rule_holds_for_every_smaller_spacing(name):
    c = get_phantom(name).sample(0.25)
    ch = S.choose_spacing(c)
    grid = np.arange(S.RESOLUTION_FLOOR_MM, ch.spacing_mm + 1e-9, S.GRID_STEP_MM)
    assert max(S.worst_mismatch_deg(c, d) for d in grid) <= 18.26
    assert S.worst_mismatch_deg(c, ch.spacing_mm + S.GRID_STEP_MM) > 18.26


def test_straight_is_limited_by_the_maximum():
    c = get_phantom("straight").sample(0.25)
    ch = S.choose_spacing(c)
    assert ch.limited_by == "max" and ch.spacing_mm == pytest.approx(S.MAX_SPACING_MM)
    assert ch.worst_mismatch_deg < 1e-6


def test_tight_coil_falls_to_the_floor_with_a_warning():
    c = _circle_arc(0.5, 720.0, step=0.01)  # radius 0.5 mm: 0.3 mm already turns 34 deg
    ch = S.choose_spacing(c)
    assert ch.limited_by == "floor" and ch.spacing_mm == S.RESOLUTION_FLOOR_MM
    assert ch.worst_mismatch_deg > 18.26
    assert "resolution floor" in ch.warnings[0]


def test_choice_to_json_names_the_interval():
    ch = S.choose_spacing(_circle_arc(40.0, 120.0))
    j = ch.to_json()
    assert j["held_interval"].startswith("midpoint before")
    assert j["tolerance_deg"] == 18.26 and j["floor_mm"] == 0.3
    assert [s for s, _ in j["worst_by_spacing"]] == [1.0, 2.0, 5.0, 10.0, 20.0]
