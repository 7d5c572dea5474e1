"""A real cell's config never inherits the simulated bench's start request or its sim-only
settings: the arm never moves on start-up without an explicit request (start = "auto" is
refused whenever real hardware would move), and a site layer over the bench (or over a
`vistad init` copy of it) that drives a real arm must set the cell's own values."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from vistad.config import SIM_BASE_KEYS, builtin_bench, load_config, load_layered, read_toml
from vistad.errors import ConfigError

PHANTOM = builtin_bench().parent / "phantoms" / "helix"

# a complete real cell over the bench: every SIM_BASE_KEYS key set (the quickstart's site file)
SITE = {
    "navigation": {"twin": '"twin.json"', "registration": '"registration.json"', "start": '"on-request"'},
    "source": {"use": '"capture"'},
    "output": {"use": '["fri", "recording"]'},
    "output.fri": {
        "controller_host": '"192.170.10.2"', "controller_port": "30200", "local_host": '"0.0.0.0"',
        "anchor": '"base"', "base_from_twin": "{ position_mm = [500.0, 0.0, 200.0], rpy_deg = [0.0, 0.0, 90.0] }",
        "free_twist": "false", "timeout_s": "0.1",
    },
    "safety": {"workspace_min_mm": "[-100.0, -100.0, -50.0]", "workspace_max_mm": "[300.0, 150.0, 200.0]"},
    "rotor": {"use": '"null"'},
}


def site_text(drop: str | None = None, **override: dict[str, str]) -> str:
    tables = {t: dict(kv) for t, kv in SITE.items()}
    for t, kv in override.items():
        tables.setdefault(t.replace("__", "."), {}).update(kv)
    if drop:
        table, key = drop.rsplit(".", 1)
        del tables[table][key]
    return "".join(f"[{t}]\n" + "".join(f"{k} = {v}\n" for k, v in kv.items()) for t, kv in tables.items())


def cell(tmp_path: Path, text: str) -> Path:
    for name in ("twin.json", "registration.json"):
        (tmp_path / name).write_bytes((PHANTOM / name).read_bytes())
    p = tmp_path / "site.toml"
    p.write_text(text)
    return p


def one_line(e: pytest.ExceptionInfo) -> str:
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_a_complete_real_cell_over_the_bench_loads_with_its_own_values(tmp_path):
    cfg = load_layered([cell(tmp_path, site_text())])
    fri = next(o for o in cfg.outputs if o.name == "fri")
    assert cfg.navigation.start == "on-request" and cfg.selection("source").name == "capture"
    assert fri.options.controller_host == "192.170.10.2" and fri.options.timeout_s == 0.1
    # a pose is one value: the site's rpy_deg replaces the bench's quaternion, not merged beside it
    assert fri.options.base_from_twin == {"position_mm": [500.0, 0.0, 200.0], "rpy_deg": [0.0, 0.0, 90.0]}
    assert cfg.origins["output.fri.base_from_twin"] == str(tmp_path / "site.toml")
    assert not any(k.startswith("output.fri.base_from_twin.quaternion") for k in cfg.origins)


def test_the_bench_s_auto_start_is_never_inherited_by_a_real_arm(tmp_path):
    p = cell(tmp_path, site_text(drop="navigation.start"))
    with pytest.raises(ConfigError) as e:
        load_layered([p])
    msg = one_line(e)
    assert msg.startswith(f"{builtin_bench()}: [navigation] start = 'auto': refused")
    assert "'fri' without 'sim_robot'" in msg and 'start = "on-request"' in msg


def test_auto_start_is_refused_with_real_hardware_whoever_writes_it(tmp_path):
    p = cell(tmp_path, site_text())
    with pytest.raises(ConfigError, match=r"^--set: \[navigation\] start = 'auto': refused"):
        load_layered([p], ["navigation.start=auto"])
    # one complete file, no bench under it
    alone = tmp_path / "alone.toml"
    alone.write_text('[daemon]\nbase = "none"\n' + site_text(navigation={"start": '"auto"'}) + '[detector]\nuse = "blob"\n')
    with pytest.raises(ConfigError, match=rf"^{re.escape(str(alone))}: \[navigation\] start = 'auto': refused"):
        load_layered([alone])
    with pytest.raises(ConfigError, match=r"\[navigation\] start = 'auto': refused"):
        load_config(alone)


@pytest.mark.parametrize("sets, reason", [
    (["output.fri.controller_host=192.170.10.2"], "controller_host = '192.170.10.2' is not the loopback 'sim_robot'"),
    (["rotor.use=cia402"], "[rotor] use = 'cia402' drives a real motor"),
])
def test_auto_start_is_refused_for_a_real_controller_or_motor_on_the_bench(sets, reason):
    with pytest.raises(ConfigError) as e:
        load_layered([], sets)
    assert "[navigation] start = 'auto': refused" in one_line(e) and reason in str(e.value)


def test_the_simulated_bench_itself_still_starts_on_its_own():
    cfg = load_layered([])
    assert cfg.navigation.start == "auto"
    assert load_config(builtin_bench()).navigation.start == "auto"


@pytest.mark.parametrize("key", SIM_BASE_KEYS)
def test_a_real_arm_never_takes_a_sim_only_setting_from_the_bench(tmp_path, key):
    p = cell(tmp_path, site_text(drop=key))
    with pytest.raises(ConfigError) as e:
        load_layered([p])
    msg = one_line(e)
    assert msg.startswith(f"{p}: drives a real arm"), msg
    assert f"takes {key} from the simulated bench layer {builtin_bench()}" in msg


def test_a_vistad_init_copy_of_the_bench_counts_as_the_simulated_base(tmp_path):
    from vistad.init_cmd import write_tree

    write_tree(tmp_path / "cell")
    base = tmp_path / "cell" / "vistad.toml"
    site = cell(tmp_path / "cell", site_text(drop="output.fri.base_from_twin"))
    with pytest.raises(ConfigError) as e:
        load_layered([base, site])
    assert f"takes output.fri.base_from_twin from the simulated bench layer {base}" in one_line(e)
    with pytest.raises(ConfigError, match=r"\[navigation\] start = 'auto': refused"):
        load_layered([base, cell(tmp_path / "cell", site_text(drop="navigation.start"))])


def test_a_real_cell_s_own_base_file_may_be_layered_under_small_changes(tmp_path):
    own = tmp_path / "cell.toml"
    own.write_text('[daemon]\nbase = "none"\n' + site_text() + '[detector]\nuse = "blob"\n')
    cell(tmp_path, "")
    tweak = tmp_path / "today.toml"
    tweak.write_text("[deadline]\nbudget_ms = 40.0\n")
    cfg = load_layered([own, tweak])
    assert cfg.deadline.budget_ms == 40.0 and cfg.selection("source").name == "capture"


def test_the_quickstart_site_file_is_a_valid_real_cell_over_the_init_tree(tmp_path):
    from vistad.init_cmd import write_tree

    doc = (Path(__file__).resolve().parents[2] / "docs" / "quickstart.md").read_text()
    block = re.search(r"```toml\n(# ~/cell/site.toml\n.*?)```", doc, re.S)
    assert block, "docs/quickstart.md: the site.toml example"
    write_tree(tmp_path / "cell")
    site = cell(tmp_path / "cell", block.group(1))
    cfg = load_layered([tmp_path / "cell" / "vistad.toml", site])
    assert cfg.navigation.start == "on-request" and not [o for o in cfg.outputs if o.name == "sim_robot"]
    assert read_toml(site)["output"]["fri"]["controller_host"] == next(o for o in cfg.outputs if o.name == "fri").options.controller_host


def test_a_cross_field_error_names_the_layer_that_broke_it():
    # the bench sets safe_stop_after_misses = 15; --set makes hold_after_misses larger
    with pytest.raises(ConfigError, match=r"^--set: \[deadline\] safe_stop_after_misses must be >= hold_after_misses"):
        load_layered([], ["deadline.hold_after_misses=20"])


def test_check_config_refuses_an_inherited_auto_start_in_one_line(tmp_path):
    p = cell(tmp_path, site_text(drop="navigation.start"))
    r = subprocess.run([sys.executable, "-m", "vistad.cli", "check-config", "--no-build", "-c", str(p)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vistad: error:") and "[navigation] start = 'auto'" in lines[0]
    assert "Traceback" not in r.stderr


@pytest.mark.parametrize("item", ["navigation.twin=", 'navigation.registration=""'])
def test_an_empty_path_is_an_error_not_no_file(item):
    with pytest.raises(ConfigError, match=r"^--set: \[navigation\] (twin|registration) = '\s*': expected a file path"):
        load_layered([], [item])
