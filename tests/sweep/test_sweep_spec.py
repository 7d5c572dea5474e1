"""The sweep spec: every mistake is one clear line naming the file, the key and the value; the
matrix and the run keys (what resume is keyed by)."""

from __future__ import annotations

from pathlib import Path

import pytest

from vistad.cli import main
from vistad.errors import InputError
from vistad.sweep.report import wilson_interval
from vistad.sweep.spec import load_spec

REPO = Path(__file__).resolve().parents[2]


def spec_file(tmp_path: Path, body: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(body)
    return p


def base_line(tmp_path: Path) -> str:
    return f'base = "{REPO / "etc/vistad.toml"}"\n'


def test_matrix_seeds_and_paths_relative_to_the_spec(tmp_path):
    import os

    (tmp_path / "sub").mkdir()
    rel = os.path.relpath(REPO / "etc/vistad.toml", tmp_path / "sub")
    p = spec_file(tmp_path / "sub", f'base = "{rel}"\nseeds = 4\n[set]\n"daemon.max_run_s" = 9.0\n'
                  '[axes]\n"actuation.use" = ["rotation", "margin"]\n[axes.source.sim]\ndrop_rate = [0.0, 0.1, 0.2]\n')
    spec = load_spec(p)
    assert spec.base == (REPO / "etc/vistad.toml").resolve()
    assert spec.seeds == (0, 1, 2, 3)
    assert list(spec.axes) == ["actuation.use", "source.sim.drop_rate"]  # a nested table is the dotted key
    runs = spec.runs()
    assert len(runs) == 2 * 3 * 4 and len({r.key for r in runs}) == len(runs)
    ov = spec.overrides(runs[0].cell)
    assert ov["daemon.max_run_s"] == 9.0 and ov["actuation.use"] == "rotation" and ov["source.sim.drop_rate"] == 0.0
    assert runs[0].cell_label == "actuation.use=rotation, source.sim.drop_rate=0.0"


def test_run_keys_survive_a_growing_spec(tmp_path):
    a = load_spec(spec_file(tmp_path, base_line(tmp_path) + 'seeds = [0, 1]\n[axes]\n"actuation.use" = ["rotation"]\n', "a.toml"))
    b = load_spec(spec_file(tmp_path, base_line(tmp_path) + 'seeds = [1, 0, 7]\n[axes]\n"actuation.use" = ["margin", "rotation"]\n', "b.toml"))
    assert {r.key for r in a.runs()} < {r.key for r in b.runs()}


def test_navigation_paths_resolve_against_the_spec(tmp_path):
    p = spec_file(tmp_path, base_line(tmp_path) + '[axes]\n"navigation.twin" = ["t/one.json"]\n')
    spec = load_spec(p)
    cell = spec.cells()[0]
    assert cell == (("navigation.twin", "t/one.json"),)  # the column keeps it as written
    assert spec.overrides(cell)["navigation.twin"] == str(tmp_path / "t/one.json")


@pytest.mark.parametrize("body, expect", [
    ('seeds = 3\n', "base = None: expected the path of a vistad config"),
    ('base = "nope.toml"\n', "base = 'nope.toml': config file not found"),
    ('{base}seeds = 0\n', "seeds = 0: expected a count from 1"),
    ('{base}seeds = [0, 0]\n', "a seed appears twice"),
    ('{base}seeds = "many"\n', "seeds = 'many': expected a count"),
    ('{base}seeds = [-1]\n', "expected a count (seeds = 20) or a non-empty list of integers >= 0"),
    ('{base}[axes]\n"actuation.use" = "margin"\n', '[axes] "actuation.use" = \'margin\': expected a non-empty list'),
    ('{base}[axes]\n"actuation.use" = []\n', "expected a non-empty list"),
    ('{base}[axes]\n"actuation.use" = ["margin", "margin"]\n', "a value appears twice"),
    ('{base}[axes]\n"sim.seed" = [1, 2]\n', "is a seed key; list seeds in `seeds` instead"),
    ('{base}[axes]\n"a..b" = [1]\n', "expected a dotted config key"),
    ('{base}[axes]\n"x.y" = [[1]]\n', "is not a string, number or boolean"),
    ('{base}axes = 3\n', "expected a table of dotted config keys ([axes])"),
    ('{base}colour = 3\n', "key 'colour' is unknown"),
    ('{base}compare = "sim.phantom"\n', "compare = 'sim.phantom': expected one of the axis keys"),
    ('{base}[set]\n"actuation.use" = "margin"\n[axes]\n"actuation.use" = ["rotation"]\n', "is also an axis"),
    ('{base}seeds = [\n', "not valid TOML"),
])
def test_bad_spec_is_one_clear_line(tmp_path, capsys, body, expect):
    p = spec_file(tmp_path, body.replace("{base}", base_line(tmp_path)))
    rc = main(["sweep", str(p), "-o", str(tmp_path / "out"), "--dry-run"])
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0 and err.startswith("vistad: error: ") and str(p.resolve()) in err
    assert expect in err, err


def test_bad_cell_config_is_caught_before_anything_runs(tmp_path, capsys):
    p = spec_file(tmp_path, base_line(tmp_path) + '[axes]\n"actuation.use" = ["margin", "warp"]\n')
    assert main(["sweep", str(p), "-o", str(tmp_path / "out"), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip()
    assert "cell [actuation.use = 'warp']" in err and "unknown actuation plugin" in err and "\n" not in err
    p = spec_file(tmp_path, base_line(tmp_path) + '[axes]\n"navigation.twin" = ["missing.json"]\n', "t.toml")
    assert main(["sweep", str(p), "-o", str(tmp_path / "out"), "--dry-run"]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_missing_spec_and_dry_run(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "none.toml"), "-o", str(tmp_path / "o")]) == 2
    assert "sweep spec not found" in capsys.readouterr().err
    p = spec_file(tmp_path, base_line(tmp_path) + 'seeds = 3\n[axes]\n"actuation.use" = ["margin", "rotation"]\n')
    assert main(["sweep", str(p), "-o", str(tmp_path / "o"), "--dry-run"]) == 0
    assert "2 cells x 3 seeds = 6 runs, 0 already in" in capsys.readouterr().out


def test_without_the_extra_one_line_how_to_install(tmp_path, capsys, monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    p = spec_file(tmp_path, base_line(tmp_path) + 'seeds = 1\n')
    assert main(["sweep", str(p), "-o", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "vistad: error: vistad sweep needs the [sweep] extra: pip install 'vistad[sweep]' (ray, pyarrow); missing: ray"
    assert not (tmp_path / "o").exists()


def test_wilson_interval_matches_the_textbook_values():
    lo, hi = wilson_interval(5, 10)
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and abs(lo - 0.7225) < 1e-3
    assert wilson_interval(0, 0) == (0.0, 1.0)


def test_bench_raw_sets_seed_ports_and_leaves_recording_out(tmp_path):
    from vistad.config import read_toml
    from vistad.sweep.runner import bench_raw

    base = REPO / "etc/vistad.toml"
    raw = bench_raw(base, {"actuation.use": "rotation", "source.sim.drop_rate": 0.1}, 7, ("sim.seed", "source.sim.seed"))
    assert raw["sim"]["seed"] == 7 and raw["source"]["sim"]["seed"] == 7 and raw["source"]["sim"]["drop_rate"] == 0.1
    assert raw["actuation"]["use"] == "rotation" and raw["daemon"]["loop"] == "asyncio"
    assert "recording" not in raw["output"] and raw["output"]["use"] == ["fri", "sim_robot"]
    fri, emu = raw["output"]["fri"], raw["output"]["sim_robot"]
    assert fri["local_port"] == emu["client_port"] and fri["controller_port"] == emu["bind_port"] != 30201
    assert read_toml(base)["output"]["use"] == ["fri", "recording", "sim_robot"]  # the base file is untouched
    # no render thread, no look-ahead helper thread (a sweep has no free core) unless the spec says so
    assert raw["source"]["sim"]["render_thread"] is False and raw["source"]["sim"]["render_ahead"] is False
    assert bench_raw(base, {"source.sim.render_ahead": True}, 0, ())["source"]["sim"]["render_ahead"] is True
    kept = bench_raw(base, {}, 0, ("sim.seed",), recording=tmp_path / "r.jsonl")
    assert "recording" in kept["output"]["use"] and kept["output"]["recording"]["path"] == str(tmp_path / "r.jsonl")
    # an explicit seed key whose table is missing is still set (and then validated by the config)
    assert bench_raw(base, {}, 3, ("source.synthetic.seed",), seed_keys_explicit=True)["source"]["synthetic"]["seed"] == 3
    with pytest.raises(InputError, match="'daemon.loop' is 'uvloop' in the base config, not a table"):
        bench_raw(base, {"daemon.loop.x": 1}, 0, ())


@pytest.mark.parametrize("name, runs", [("spacing", 50), ("strategies", 120)])
def test_example_specs_are_valid(tmp_path, capsys, name, runs):
    assert main(["sweep", str(REPO / f"etc/sweeps/{name}.toml"), "-o", str(tmp_path / "o"), "--dry-run"]) == 0
    assert f"= {runs} runs" in capsys.readouterr().out
