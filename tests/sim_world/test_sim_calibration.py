"""The one calibration: the paper's flow-phantom speeds (docs/sim-calibration.md)."""

from __future__ import annotations

import pytest

from vistad.sim import endobot
from vistad.sim.world import World, WorldOptions

from .conftest import follow


def test_calibration_constants_follow_from_the_bench_figures():
    assert endobot.PROPULSION_MM_S == pytest.approx(8.195)  # (10.8 + 5.59) / 2
    assert endobot.FLOW_COUPLING == pytest.approx(0.22076, abs=1e-5)  # (10.8 - 5.59) / (2 * 11.8)
    assert endobot.ADVANCE_MM_PER_TURN == pytest.approx(1.639)  # v_p / 5 Hz
    o = WorldOptions()
    assert o.advance_mm_per_turn == endobot.ADVANCE_MM_PER_TURN
    assert o.flow_coupling == endobot.FLOW_COUPLING
    assert o.noise_mm_s == pytest.approx(0.1 * 8.195)


@pytest.mark.parametrize("sign, bench_mm_s", [(1, 10.8), (-1, -5.59)])
def test_flow_phantom_speeds_reproduced(quiet, sign, bench_mm_s):
    # straight phantom with the bench's lumen flow, magnet 90 mm beside the robot with the
    # field axis on the tangent (spin_axis_for), 5 Hz drive: with (+) and against (-) the flow
    w = World(WorldOptions(phantom="straight", flow_mm_s=11.8, start_s_mm=50.0, **quiet))
    w.set_rotor(0.0, 5.0, sign, True)
    s1 = follow(w, 0.0, 1.0)  # let the velocity lag settle
    s4 = follow(w, 1.0, 4.0)
    speed = (s4 - s1) / 3.0
    assert speed == pytest.approx(bench_mm_s, rel=0.05)
    st = w.robot_state(4.0)
    assert st.theta_deg < 0.5 and abs(st.F_parallel_mN) < 0.01  # within the field tolerance


def test_flow_phantom_path_times(quiet):
    # the curved 162 mm flow phantom, magnet following: the paper's 15 s with the flow; back
    # against it at 5.59 mm/s takes 162 / 5.59 = 29 s
    w = World(WorldOptions(phantom="flow", **quiet))
    assert w.flow_mm_s == 11.8
    w.set_rotor(0.0, 5.0, 1, True)
    t = 0.0
    while w.robot_state(t).s_mm < w.length_mm and t < 30.0:
        follow(w, t, t + 0.1)
        t += 0.1
    assert t == pytest.approx(15.0, rel=0.05)
    w.set_rotor(t, 5.0, -1, True)
    t_back = t
    while w.robot_state(t).s_mm > 0.0 and t < t_back + 60.0:
        follow(w, t, t + 0.1)
        t += 0.1
    assert t - t_back == pytest.approx(29.0, rel=0.05)
