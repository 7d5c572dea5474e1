"""The README's install, followed outside the repository: build the wheel, install it into a
fresh venv (its dependencies seen through a .pth file pointing at the test venv's
site-packages, so nothing is downloaded), `vistad init`, `check-config`, a short bench run of
the init tree, a bench run with no config at all from an empty folder, and its report. Runs in
CI (about 30 s)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import sysconfig
import venv
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]


def free_fri_ports() -> list[str]:
    """--set options that put the bench's FRI link on free loopback ports (no collision with
    another bench on this machine)."""
    from tests.bench.test_closed_loop import free_udp_ports

    client, controller = free_udp_ports(2)
    return ["--set", f"output.fri.local_port={client}", "--set", f"output.fri.controller_port={controller}",
            "--set", f"output.sim_robot.bind_port={controller}", "--set", f"output.sim_robot.client_port={client}"]


def run(cmd, cwd, env, timeout=120):
    return subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.mark.slow
def test_wheel_installs_outside_the_repo_and_runs_the_bench(tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VISTAD_CONFIG", "VIRTUAL_ENV")}
    wheels = tmp_path / "wheels"
    r = run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", wheels, REPO], tmp_path, env, 300)
    assert r.returncode == 0, r.stderr
    (wheel,) = wheels.glob("vistad-*.whl")

    root = tmp_path / "venv"
    venv.EnvBuilder(with_pip=False).create(root)
    py = root / "bin" / "python"
    purelib = Path(run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], tmp_path, env).stdout.strip())
    (purelib / "shared-deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    r = run([sys.executable, "-m", "pip", "--python", py, "install", "-q", "--no-deps", "--no-index", wheel], tmp_path, env, 300)
    assert r.returncode == 0, r.stderr
    vistad = root / "bin" / "vistad"

    where = run([py, "-c", "import vistad; print(vistad.__file__)"], tmp_path, env).stdout.strip()
    assert where.startswith(str(purelib)), where  # the wheel, not the checkout

    cell = tmp_path / "cell"
    r = run([vistad, "init", cell], tmp_path, env)
    assert r.returncode == 0, r.stderr
    assert (cell / "vistad.toml").is_file() and (cell / "phantoms" / "helix" / "twin.json").is_file()

    r = run([vistad, "check-config", "-c", cell / "vistad.toml"], tmp_path, env)
    assert r.returncode == 0, r.stderr
    assert "plugins built" in r.stdout and "Traceback" not in r.stderr

    # the tree moved as a whole keeps working (relative paths)
    moved = tmp_path / "etc-vistad"
    cell.rename(moved)
    summary = tmp_path / "summary.json"
    r = run([vistad, "run", "-c", moved / "vistad.toml", "--summary", summary, "--log-format", "json",
             "--set", "daemon.max_run_s=6", "--set", "daemon.exit_when_done=false", "--set", "api.enabled=false", *free_fri_ports()], tmp_path, env, 120)
    assert "Traceback" not in r.stderr, r.stderr[-3000:]
    assert r.returncode != 2, r.stderr[-2000:]
    s = json.loads(summary.read_text())
    assert s["frames"] >= 1, s  # it ran (how many frames a loaded machine renders in 6 s is not the point)
    assert s["result"] in ("time_limit", "done"), s
    recordings = list((moved / "out").glob("vistad-*.jsonl"))
    assert [p.name for p in recordings] == [f"vistad-{s['session']}.jsonl"]  # named by the session id of the logs
    assert recordings[0].stat().st_size > 0

    # the report takes its numbers from the recording's own summary line (no --summary)
    r = run([vistad, "report", recordings[0], "-o", tmp_path / "report.html"], tmp_path, env)
    assert r.returncode == 0, r.stderr
    assert "summary line" in (tmp_path / "report.html").read_text()

    # no -c at all: the packaged bench; what it writes lands in ./out of the working folder, not
    # in site-packages
    work = tmp_path / "work"
    work.mkdir()
    r = run([vistad, "run", "--log-format", "json", "--set", "daemon.max_run_s=3", "--set", "daemon.exit_when_done=false",
             "--set", "api.enabled=false", *free_fri_ports()], work, env, 120)
    assert "Traceback" not in r.stderr and r.returncode != 2, r.stderr[-3000:]
    (rec,) = (work / "out").glob("vistad-*.jsonl")
    assert json.loads(rec.read_text().splitlines()[-1])["event"] == "summary"
    assert not list(purelib.glob("vistad/out")) and not list(purelib.glob("out"))


def test_packaged_bench_is_found_from_the_package():
    from vistad.config import builtin_bench, builtin_etc

    assert builtin_bench().is_file()
    assert (builtin_etc() / "phantoms" / "helix" / "twin.json").is_file()
