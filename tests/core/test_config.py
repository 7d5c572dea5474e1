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
