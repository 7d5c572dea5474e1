"""Config validation: every mistake is one clear line naming the file, the key and the choices."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.core import fakes
from vistad.config import load_config, dump_toml, read_toml
from vistad.errors import ConfigError


def cfg_from(tmp_path: Path, text: str):
    p = tmp_path / "c.toml"
    p.write_text(text)
    return p


def test_default_config_runs_as_is_and_validates():
    repo = Path(__file__).resolve().parents[2]
    cfg = load_config(repo / "etc" / "vistad.toml")
    assert cfg.slots["source"].name
    assert cfg.effective()["daemon"]["loop"] in ("uvloop", "asyncio")


def test_fake_bench_config_loads(tmp_path):
    path = fakes.write_bench(tmp_path)
    cfg = load_config(path, extra_plugins=(fakes,))
    assert cfg.slots["detector"].name == "argmin"
    assert cfg.slots["detector"].info.origin == "tests.core.fakes"
    assert [o.name for o in cfg.outputs] == ["null"]


@pytest.mark.parametrize(
    "text, expected",
    [
        ("[detector]\nuse = 'blobb'\n", ["[detector] use = 'blobb'", "unknown detector plugin", "choices:", "blob"]),
        ("[detector]\nuse = 'blob'\n[detector.blob]\nno_such_key = 1\n", ["[detector.blob] key 'no_such_key' is unknown", "valid keys:"]),
        ("[daemon]\nloop = 'tokio'\n", ["[daemon] loop = 'tokio'", "expected one of 'uvloop', 'asyncio'"]),
        ("[daemon]\ndetector_threads = 'two'\n", ["[daemon] detector_threads = 'two'", "expected an integer"]),
        ("[deadline]\nbudget_ms = true\n", ["[deadline] budget_ms = True", "expected a number"]),
        ("[nonsense]\nx = 1\n", ["table [nonsense] is unknown", "valid tables:"]),
        ("[output]\nuse = ['null', 'nope']\n", ["[output] use = 'nope'", "unknown output plugin"]),
        ("[navigation]\nroi_px = [10, 10, 5, 5]\n", ["roi_px", "u0 < u1"]),
    ],
)
def test_config_errors_name_file_key_and_choices(tmp_path, text, expected):
    p = cfg_from(tmp_path, text)
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msg = str(ei.value)
    assert msg.startswith(str(p))
    assert "\n" not in msg
    for e in expected:
        assert e in msg, msg


def test_not_toml_and_missing_file(tmp_path):
    p = cfg_from(tmp_path, "this is [not toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(p)
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "absent.toml")
    b = tmp_path / "bin.toml"
    b.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(ConfigError, match="not a text file"):
        load_config(b)


def test_effective_config_round_trips_through_toml(tmp_path):
    path = fakes.write_bench(tmp_path)
    cfg = load_config(path, extra_plugins=(fakes,))
    text = dump_toml(cfg.effective())
    again = tmp_path / "again.toml"
    again.write_text(text)
    cfg2 = load_config(again, extra_plugins=(fakes,))
    assert cfg2.effective() == cfg.effective()


def _vistad(*args, cwd=None, env=None):
    return subprocess.run([sys.executable, "-m", "vistad.cli", *args], capture_output=True, text=True, cwd=cwd, env=env, timeout=120)


def test_cli_user_mistakes_exit_2_without_traceback(tmp_path):
    p = cfg_from(tmp_path, "[detector]\nuse = 'blobb'\n")
    r = _vistad("check-config", "-c", str(p))
    assert r.returncode == 2
    assert "Traceback" not in r.stderr
    assert r.stderr.startswith("vistad: error: ")
    assert len(r.stderr.strip().splitlines()) == 1
    r = _vistad("run", "-c", str(tmp_path / "missing.toml"))
    assert r.returncode == 2 and "config file not found" in r.stderr and "Traceback" not in r.stderr


def test_check_config_prints_effective_config():
    repo = Path(__file__).resolve().parents[2]
    r = _vistad("check-config", "-c", str(repo / "etc" / "vistad.toml"))
    assert r.returncode == 0, r.stderr
    assert "[daemon]" in r.stdout and "OK" in r.stdout


# -- layers, --set, paths, warnings (vistad run/check-config -c A -c B --set k=v) ----------------
from vistad.config import builtin_bench, load_layered, parse_set  # noqa: E402


def test_a_file_with_one_table_runs_the_bench_with_that_choice(tmp_path):
    only = cfg_from(tmp_path, '[detector]\nuse = "yolo"\n')
    cfg = load_layered([only])
    assert cfg.selection("detector").name == "yolo"
    assert cfg.selection("source").name == "sim"  # from the built-in bench below it
    assert cfg.layers == [str(builtin_bench()), str(only)]
    assert cfg.origins["detector.use"] == str(only)
    assert Path(cfg.navigation.twin).is_absolute() and Path(cfg.navigation.twin).is_file()


def test_later_layers_and_set_win_and_paths_resolve_against_the_file_naming_them(tmp_path):
    (tmp_path / "site").mkdir()
    (tmp_path / "site" / "twin.json").write_text(builtin_bench().parent.joinpath("phantoms/helix/twin.json").read_text())
    a = tmp_path / "a.toml"
    a.write_text("[deadline]\nbudget_ms = 40.0\nhold_after_misses = 4\n")
    b = tmp_path / "site" / "b.toml"
    b.write_text('[deadline]\nbudget_ms = 50.0\n[navigation]\ntwin = "twin.json"\n')
    cfg = load_layered([a, b], ["deadline.safe_stop_after_misses=20", "output.recording.path=rec/x.jsonl"])
    assert cfg.deadline.budget_ms == 50.0 and cfg.deadline.hold_after_misses == 4 and cfg.deadline.safe_stop_after_misses == 20
    assert cfg.navigation.twin == str(tmp_path / "site" / "twin.json")
    rec = next(o for o in cfg.outputs if o.name == "recording")
    assert rec.options.path == str(Path.cwd() / "rec" / "x.jsonl")  # --set: relative to the working folder
    assert cfg.origins["deadline.safe_stop_after_misses"] == "--set"


def test_a_missing_path_names_the_key_and_the_file_that_set_it(tmp_path):
    p = cfg_from(tmp_path, '[navigation]\ntwin = "nowhere/twin.json"\n')
    with pytest.raises(ConfigError) as e:
        load_layered([p])
    msg = str(e.value)
    assert msg.startswith(f"{p}: [navigation] twin = 'nowhere/twin.json': file not found")


def test_an_error_names_the_layer_that_set_the_bad_value(tmp_path):
    a = tmp_path / "a.toml"
    a.write_text("[detector.blob]\nrobot_length_mm = 5.0\n")
    b = tmp_path / "b.toml"
    b.write_text("[deadline]\nbudget_ms = -1.0\n")
    with pytest.raises(ConfigError, match=rf"^{b}: \[deadline\] budget_ms = -1.0: must be >= 0.1"):
        load_layered([a, b])
    with pytest.raises(ConfigError, match=r"^--set: \[deadline\] hold_after_misses = 'x'"):
        load_layered([a], ["deadline.hold_after_misses=x"])


@pytest.mark.parametrize("bad", ["nodot=1", "deadline.budget_ms", ".x=1", "a..b=1"])
def test_set_syntax_errors_are_one_line(bad):
    with pytest.raises(ConfigError, match=r"^--set .*expected section.key=value"):
        parse_set(bad)


def test_a_real_arm_never_gets_the_simulated_source_by_omission(tmp_path):
    # (every other sim-only key and the auto start: tests/core/test_real_cell_config.py)
    p = cfg_from(tmp_path, '[navigation]\nstart = "on-request"\n[output]\nuse = ["fri", "recording"]\n')
    with pytest.raises(ConfigError, match=rf"^{p}: drives a real arm .* takes source.use, .* from the simulated bench layer"):
        load_layered([p])


def test_base_none_drops_the_bench_layer(tmp_path):
    p = cfg_from(tmp_path, '[daemon]\nbase = "none"\n[detector]\nuse = "blob"\n')
    with pytest.raises(ConfigError, match=r"\[source\] use is required"):
        load_layered([p])


def test_on_request_without_the_api_is_warned_about(tmp_path):
    from vistad.checks import config_warnings, detector_latency_warning

    p = cfg_from(tmp_path, '[navigation]\nstart = "on-request"\n[api]\nenabled = false\n')
    (w,) = config_warnings(load_layered([p]))
    assert 'start = "on-request"' in w and "[api] enabled = false" in w and "vistad ctl start" in w
    assert config_warnings(load_layered([])) == []  # the bench: auto start, API on
    slow = detector_latency_warning(load_layered([]), 80.0)
    assert "took 80.0 ms" in slow and "[deadline] budget_ms = 33" in slow and '[detector] use = "blob"' in slow
    assert detector_latency_warning(load_layered([]), 5.0) is None


def test_start_up_warns_once_when_this_runs_detector_misses_the_budget():
    from types import SimpleNamespace

    from structlog.testing import capture_logs

    from vistad.checks import DetectorLatencyWatch
    from vistad.loop.deadline import LatencyStats

    detect = LatencyStats()
    d = SimpleNamespace(config=load_layered([]), deadline=SimpleNamespace(stats={"detect": detect}))
    watch = DetectorLatencyWatch(d, samples=10)
    with capture_logs() as logs:
        for k in range(30):
            detect.add(85.0)
            watch({})
    (w,) = [e for e in logs if e["event"] == "detector_too_slow"]
    assert "took 85.0 ms per frame here (median of this run's first 10 frames)" in w["warning"] and "budget_ms = 33" in w["warning"]
    fast = DetectorLatencyWatch(SimpleNamespace(config=d.config, deadline=SimpleNamespace(stats={"detect": LatencyStats()})), samples=3)
    for _ in range(5):
        fast.daemon.deadline.stats["detect"].add(4.0)
        fast({})
    assert fast.done and fast.warning is None


def run_cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "vistad.cli", *argv], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_check_config_builds_plugins_and_reports_a_missing_model(tmp_path):
    p = cfg_from(tmp_path, '[detector]\nuse = "yolo"\n[detector.yolo]\nmodel = "models/none.onnx"\n')
    r = run_cli("check-config", "-c", str(p))
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vistad: error:") and "none.onnx" in lines[0] and "[detector.yolo] model" in lines[0]
    r = run_cli("check-config", "--explain", "--set", "deadline.budget_ms=20")
    assert r.returncode == 0, r.stderr
    assert "budget_ms = 20.0    # CHANGED by --set (default 33.0)" in r.stdout
    assert "(a number; unit ms" in r.stdout and "tolerance_ms = 0.0    # default" in r.stdout


@pytest.mark.slow
def test_vistad_run_with_a_one_table_file_runs_the_bench_with_that_detector(tmp_path):
    from tests.install.test_install_clean_venv import free_fri_ports

    only = cfg_from(tmp_path, '[detector]\nuse = "yolo"\n')
    summary = tmp_path / "summary.json"
    from tests.bad_input.corpus import free_udp_port

    fri, robot = free_udp_port(), free_udp_port()  # never the bench's fixed ports: others may run a bench here
    ports = [f"output.fri.local_port={fri}", f"output.fri.controller_port={robot}",
             f"output.sim_robot.bind_port={robot}", f"output.sim_robot.client_port={fri}"]
    r = run_cli("run", "-c", str(only), "--summary", str(summary), "--log-format", "json",
                *[a for item in ports for a in ("--set", item)],
                "--set", "daemon.max_run_s=5", "--set", "daemon.exit_when_done=false", "--set", "api.enabled=false",
                "--set", f"output.recording.path={tmp_path}/rec.jsonl", *free_fri_ports(), cwd=tmp_path)
    assert "Traceback" not in r.stderr and r.returncode != 2, r.stderr[-2000:]
    import json

    s = json.loads(summary.read_text())
    assert "detector.yolo" in s["plugins"] and "detector.blob" not in s["plugins"]
    assert s["plugins"]["source.sim"] and s["frames"] > 0


def test_reload_reads_the_same_layers_again(tmp_path):
    from vistad.config import reload_config

    only = cfg_from(tmp_path, '[detector]\nuse = "blob"\n[deadline]\nbudget_ms = 40.0\n')
    cfg = load_layered([only], ["deadline.hold_after_misses=5"])
    only.write_text('[detector]\nuse = "blob"\n[deadline]\nbudget_ms = 45.0\n')
    new = reload_config(cfg)
    assert new.deadline.budget_ms == 45.0 and new.deadline.hold_after_misses == 5
    assert new.selection("source").name == "sim"  # the bench layer is still under it
    single = load_config(builtin_bench())
    assert reload_config(single).layer_args is None
