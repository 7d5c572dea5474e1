"""The cell check in the daemon and the cell file in the fri output: the daemon refuses to arm
a config whose plan has an unreachable pose; ``[output.fri] cell`` uses CELL.json's T_base_twin;
the operator's acknowledge resets a device's latched fault from HOLD."""

from __future__ import annotations

import json

import pytest

from tests.bench.test_closed_loop import REPO, bench_config
from tests.cell.test_check import TWIN, _config
from vistad.config import load_config
from vistad.errors import TransitionError
from vistad.loop.daemon import Daemon, InlineExecutor


@pytest.mark.looptime
async def test_the_daemon_refuses_to_arm_when_the_cell_check_fails(tmp_path):
    twin = json.loads(TWIN.read_text())
    twin["actuator_milestones"][3]["position_mm"][1] += 1200.0  # beyond the Med 7's reach
    cfg_path = _config(tmp_path, twin, cell='[cell]\ncheck_before_arm = "always"\n', milestones=6)
    text = cfg_path.read_text().replace("workspace_min_mm = [-150.0, -150.0, -60.0]", "workspace_min_mm = [-2000.0, -2000.0, -2000.0]")
    cfg_path.write_text(text.replace("workspace_max_mm = [340.0, 180.0, 260.0]", "workspace_max_mm = [2000.0, 2000.0, 2000.0]"))
    cfg = bench_config(cfg_path, daemon={"max_run_s": 6.0}, api={"enabled": False})
    d = Daemon(cfg, executor=InlineExecutor())
    refusals: list[str] = []

    def try_arm(what):
        if what == "ready":
            try:
                d.request("arm")
            except TransitionError as e:
                refusals.append(str(e))

    from vistad import bus as topics

    d.bus.subscribe(topics.LIFECYCLE, try_arm)
    s = await d.serve()
    assert d.cell_report is not None and not d.cell_report.ok
    assert refusals and "cell check failed" in refusals[0] and "milestone 3" in refusals[0], refusals
    assert all(t["to"] not in ("ARMED", "NAVIGATING") for t in s["transitions"]), s["transitions"]
    assert s["commands"] == 0


def test_the_bench_runs_no_cell_check_by_default():
    """check_before_arm = "real": the simulated bench (nothing real moves) is not checked."""
    cfg = load_config(REPO / "etc/vistad.toml")
    from vistad.cell.options import CellOptions

    assert (cfg.settings.get("cell") or CellOptions()).check_before_arm == "real"


def test_the_fri_output_takes_base_from_twin_from_a_cell_file(tmp_path):
    from vistad.bus import Bus
    from vistad.clock import ManualClock
    from vistad.protocols import PluginContext

    cal = {"base_from_twin": {"position_mm": [500.0, -80.0, 200.0], "quaternion_wxyz": [0.707107, 0.0, 0.0, 0.707107]},
           "rms_mm": 0.2, "residuals_mm": {"F1": 0.2, "F2": 0.1, "F3": 0.3}}
    (tmp_path / "cell.json").write_text(json.dumps(cal))
    cfg = bench_config(REPO / "etc/vistad.toml", api={"enabled": False})
    sel = next(s for s in cfg.outputs if s.name == "fri")
    import dataclasses

    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, config_path=tmp_path / "vistad.toml")
    out = sel.info.cls(dataclasses.replace(sel.options, cell="cell.json"), ctx)
    import numpy as np

    T = np.asarray(out._T_cfg_twin.matrix)  # Pose.matrix: the 4x4 homogeneous transform
    assert T[:3, 3] == pytest.approx([500.0, -80.0, 200.0], abs=1e-6)
    with pytest.raises(Exception, match="anchor"):
        sel.info.cls(dataclasses.replace(sel.options, cell="cell.json", anchor="connection"), ctx)


@pytest.mark.looptime
async def test_acknowledge_from_hold_resets_a_latched_device_fault():
    cfg = bench_config(REPO / "etc/examples/sinusoid.toml", daemon={"max_run_s": 30.0}, api={"enabled": False})
    d = Daemon(cfg, executor=InlineExecutor())
    calls: list[str] = []

    async def acknowledge():
        calls.append("ack")

    from vistad import bus as topics

    def on_ready(what):
        if what != "ready":
            return
        rotor = d.rotor
        type(rotor).acknowledges_faults = True  # declared capability, as the cia402 rotor does
        rotor.acknowledge = acknowledge

    state_seen: list[str] = []

    def on_sup(state):
        state_seen.append(state)
        if state == "NAVIGATING" and "held" not in calls:
            calls.append("held")
            from vistad.types import Fault, FaultLevel

            d.report_fault(Fault("rotor.sim", "drive fault 0x7500 (test)", FaultLevel.HOLD, d.clock.now(), {"auto_clear": False}))
        elif state == "HOLD" and "acked" not in calls:
            calls.append("acked")
            assert d.request("acknowledge") == "HOLD"  # stays in HOLD: a resume continues
            d.stop("test done")

    d.bus.subscribe(topics.LIFECYCLE, on_ready)
    d.bus.subscribe(topics.SUPERVISOR, on_sup)
    try:
        await d.serve()
    finally:
        type(d.rotor).acknowledges_faults = False
    assert "ack" in calls, (calls, state_seen)
