"""`vistad cell check`: the bench passes; planted unreachable / unsafe poses are named."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from vistad.cell.check import check_cell
from vistad.cli import main
from vistad.config import load_config

ROOT = Path(__file__).resolve().parents[2]
BENCH = ROOT / "etc" / "vistad.toml"
TWIN = ROOT / "etc" / "phantoms" / "helix" / "twin.json"


def _config(tmp_path: Path, twin: dict | None = None, cell: str = "", milestones: int | None = None) -> Path:
    """The bench config, with a (modified / truncated) copy of its twin and an extra [cell] table."""
    raw = json.loads(TWIN.read_text()) if twin is None else twin
    if milestones is not None:
        for key in ("milestones_mm", "milestone_s_mm", "tangents", "actuator_milestones"):
            raw[key] = raw[key][:milestones]
    (tmp_path / "twin.json").write_text(json.dumps(raw))
    text = BENCH.read_text()
    text = text.replace('twin = "phantoms/helix/twin.json"', f'twin = "{tmp_path / "twin.json"}"')
    text = text.replace('registration = "phantoms/helix/registration.json"',
                        f'registration = "{ROOT / "etc" / "phantoms" / "helix" / "registration.json"}"')
    cfg = tmp_path / "vistad.toml"
    cfg.write_text(text + "\n" + cell)
    return cfg


@pytest.mark.slow   # ~12 s of CPU: 80 poses with the IK search
def test_bench_config_passes_prints_table_and_plot(tmp_path, capsys):
    png = tmp_path / "margins.png"
    rep = tmp_path / "report.json"
    assert main(["cell", "check", "-c", str(BENCH), "--plot", str(png), "--json", str(rep)]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0].split()[:3] == ["pose", "reach", "jmargin"]
    assert "m0 fwd" in out and "m19 ret -25mm" in out and "cell check passed: 80 poses" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    report = json.loads(rep.read_text())
    assert report["ok"] is True and report["failures"] == []
    # every milestone, both senses, both shifts; all within the limits minus the margin
    assert len(report["poses"]) == 20 * 4
    assert min(p["joint_margin_deg"] for p in report["poses"]) >= 3.0
    assert all(60.0 <= p["distance_mm"] <= 130.0 for p in report["poses"])
    assert max(m["time_s"] for m in report["moves"]) < 5.0


def test_planted_unreachable_milestone_is_named(tmp_path, capsys):
    twin = json.loads(TWIN.read_text())
    # milestone 3's magnet 1.2 m off to the side: beyond the LBR Med 7's 800 mm reach
    twin["actuator_milestones"][3]["position_mm"][1] += 1200.0
    cfg = _config(tmp_path, twin, cell="[cell]\n", milestones=6)
    text = cfg.read_text().replace("workspace_min_mm = [-150.0, -150.0, -60.0]", "workspace_min_mm = [-2000.0, -2000.0, -2000.0]")
    text = text.replace("workspace_max_mm = [340.0, 180.0, 260.0]", "workspace_max_mm = [2000.0, 2000.0, 2000.0]")
    cfg.write_text(text)
    assert main(["cell", "check", "-c", str(cfg), "--no-plot"]) == 2
    cap = capsys.readouterr()
    assert "vistad: error: cell check failed" in cap.err
    named = [ln for ln in cap.err.splitlines() if "milestone 3 " in ln and "out of reach" in ln]
    assert named, cap.err
    assert "'m3 fwd'" in cap.err and "'m3 ret'" in cap.err
    # milestones that are fine are not listed as unreachable
    assert not any("milestone 0 " in ln and "out of reach" in ln for ln in cap.err.splitlines())


def test_table_plane_and_keep_out_box_are_checked(tmp_path):
    # base frame: the bench magnet rides ~280 mm above the base plane (twin z=90 -> base z~280)
    cell = ('[cell]\ntable_point_mm = [0.0, 0.0, 250.0]\n'
            'keep_out = [ { name = "c-arm detector", min_mm = [500.0, -150.0, 420.0], max_mm = [700.0, 150.0, 600.0] } ]\n')
    report = check_cell(load_config(_config(tmp_path, cell=cell, milestones=3)))
    assert not report.ok
    reasons = " ".join(" ".join(f.reasons) for f in report.failures)
    assert "into the table clearance" in reasons
    assert "into keep-out box 'c-arm detector'" in reasons
    r0 = report.poses[0]
    assert r0.table_clearance_mm is not None and r0.table_clearance_mm < 0.0
    assert r0.keep_out_clearance_mm is not None and r0.keep_out_clearance_mm < 0.0
    # the same cell with the obstacles out of the way passes
    ok_cell = ('[cell]\ntable_point_mm = [0.0, 0.0, 0.0]\n'
               'keep_out = [ { name = "c-arm detector", min_mm = [500.0, -150.0, 1400.0], max_mm = [700.0, 150.0, 1600.0] } ]\n')
    assert check_cell(load_config(_config(tmp_path, cell=ok_cell, milestones=3))).ok


def test_distance_band_and_joint_margin_failures(tmp_path):
    cfg = _config(tmp_path, cell="[cell]\njoint_margin_deg = 40.0\n", milestones=3)
    text = cfg.read_text().replace("max_distance_mm = 130.0", "max_distance_mm = 100.0")
    cfg.write_text(text)
    report = check_cell(load_config(cfg))
    reasons = {f.pose: " ".join(f.reasons) for f in report.failures}
    assert any("outside 60..100 mm" in r for p, r in reasons.items() if "margin shift" in p)   # the shifted magnet
    assert any("from its limit (needs 40" in r for r in reasons.values())


def test_bad_cell_table_is_one_clear_error(tmp_path, capsys):
    cfg = _config(tmp_path, cell='[cell]\nkeep_out = [ { name = "x", min_mm = [1, 2, 3], max_mm = [0, 5, 6] } ]\n', milestones=3)
    assert main(["cell", "check", "-c", str(cfg)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "[cell]" in err[0] and "keep_out[0]" in err[0] and "min_mm" in err[0]


def test_config_without_an_arm_output_is_skipped(tmp_path):
    cfg = load_config(_config(tmp_path, milestones=3))
    cfg.outputs = [s for s in cfg.outputs if s.name != "fri"]
    report = check_cell(cfg)
    assert report.ok and report.skipped and "no arm output" in report.skipped


def test_reads_the_fri_outputs_cell_file_when_it_has_one(tmp_path):
    """With ``[output.fri] cell = "cell.json"`` (the fri output's option for a CELL.json) the check
    uses the file's T_base_twin: a cell file that moves the twin 2 m away makes every pose fail."""
    import dataclasses
    import types

    from vistad.config import Selection

    cfg = load_config(_config(tmp_path, milestones=2))
    fri = next(s for s in cfg.outputs if s.name == "fri")
    far = {"base_from_twin": {"position_mm": [2546.4, -90.5, 190.358], "quaternion_wxyz": [0.707107, 0.0, 0.0, 0.707107]}}
    (tmp_path / "cell.json").write_text(json.dumps(far))
    opts = types.SimpleNamespace(**{**{f.name: getattr(fri.options, f.name) for f in dataclasses.fields(fri.options)},
                                    "cell": str(tmp_path / "cell.json")})
    cfg.outputs = [Selection(fri.info, opts) if s is fri else s for s in cfg.outputs]
    report = check_cell(cfg)
    assert not report.ok and all("out of reach" in " ".join(f.reasons) for f in report.failures)
    assert report.settings["base_from_twin"][0][3] == pytest.approx(2546.4)
