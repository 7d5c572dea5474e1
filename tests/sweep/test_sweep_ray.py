"""`vistad sweep` end to end on a local Ray: a 2 x 2 x 3 matrix of short closed-loop bench runs
(7 s of virtual time each: the FRI link comes up, the supervisor arms, navigation starts), the
table's rows and columns, every run succeeded or carries its error, and a rerun skips what is done.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import pytest

if not os.environ.get("CI"):
    pytest.importorskip("ray")  # without the sweep extra, locally: skip; in CI (make test installs it) never
import pyarrow.csv as pacsv  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import ray  # noqa: E402

from vistad.sweep.engine import run_sweep  # noqa: E402
from vistad.sweep.runner import execute  # noqa: E402
from vistad.sweep.spec import load_spec  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SUMMARY_KEYS = {"result", "navigation_time_s", "arm_movements", "xray_on_time_s", "dose_mgy", "deadline_misses",
                "frames", "frames_dropped", "holds", "safe_stops", "final_state", "latency_ms.end_to_end.p99"}


@pytest.fixture(scope="module")
def local_ray():
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="error", _node_ip_address="127.0.0.1")
    # the crashing task below lives in this test module: ship it by value to the workers
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield ray
    ray.shutdown()


def write_spec(tmp_path: Path, seeds: str = "3", axes: str = '"actuation.use" = ["rotation", "margin"]\n"source.sim.drop_rate" = [0.0, 0.1]\n') -> Path:
    p = tmp_path / "spec.toml"
    p.write_text(f'base = "{REPO / "etc/vistad.toml"}"\nseeds = {seeds}\n[set]\n"daemon.max_run_s" = 7.0\n[axes]\n{axes}')
    return p


def test_matrix_on_local_ray_then_rerun_skips(tmp_path, local_ray):
    spec = load_spec(write_spec(tmp_path))
    out = tmp_path / "results"
    first = run_sweep(spec, out, progress=False)
    assert (first.total, first.skipped, first.ran) == (12, 0, 12)
    table = pq.read_table(out / "runs.parquet")
    rows = table.to_pylist()
    assert len(rows) == 12
    cols = table.column_names
    assert cols[:4] == ["actuation.use", "source.sim.drop_rate", "seed", "status"]
    assert SUMMARY_KEYS <= set(cols), SUMMARY_KEYS - set(cols)
    assert {"cell", "run_key", "wall_s", "started_at", "host", "vistad_version", "base", "base_sha256", "error"} <= set(cols)
    # every cell x seed exactly once
    assert sorted((r["actuation.use"], r["source.sim.drop_rate"], r["seed"]) for r in rows) == sorted(
        (a, d, s) for a in ("rotation", "margin") for d in (0.0, 0.1) for s in (0, 1, 2))
    for r in rows:
        assert (r["status"] == "ok" and r["error"] is None) or (r["status"] == "error" and r["error"]), r
    ok = [r for r in rows if r["status"] == "ok"]
    assert len(ok) == 12, [r["error"] for r in rows if r["error"]]
    for r in ok:
        # 7 virtual seconds: the bench armed and started navigating, then the time limit ended it
        assert r["result"] == "time_limit" and r["frames"] > 80 and r["dose_mgy"] > 0 and r["safe_stops"] == 0
    # a different seed is a different run; the same seed in the two drop-rate cells differs only by drops
    assert len({r["run_key"] for r in rows}) == 12
    # the CSV is the same table
    assert pacsv.read_csv(out / "runs.csv").num_rows == 12
    html = (out / "report.html").read_text()
    assert "Wilson" in html and "actuation.use=margin, source.sim.drop_rate=0.1" in html and "<svg" in html
    assert "http://" not in html.replace('xmlns="http://www.w3.org/2000/svg"', "") and "<script" not in html

    stamps = {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()}
    again = run_sweep(spec, out, progress=False)
    assert (again.skipped, again.ran, again.failed) == (12, 0, 0)
    assert {p.name: p.stat().st_mtime_ns for p in (out / "runs").iterdir()} == stamps
    assert pq.read_table(out / "runs.parquet").to_pylist() == rows


def crash_on_seed_1(base, overrides, seed, seed_keys, explicit=False, recording=None):
    if seed == 1:
        os._exit(3)  # the worker process dies mid-run
    return execute(base, overrides, seed, seed_keys, explicit, recording)


def test_a_run_whose_worker_dies_is_recorded_and_rerun(tmp_path, local_ray):
    spec = load_spec(write_spec(tmp_path, seeds="[0, 1]", axes='"actuation.use" = ["margin"]\n'))
    out = tmp_path / "results"
    outcome = run_sweep(spec, out, progress=False, task=crash_on_seed_1, report=True)
    assert (outcome.ran, outcome.failed) == (2, 1)
    rows = {r["seed"]: r for r in pq.read_table(out / "runs.parquet").to_pylist()}
    assert rows[0]["status"] == "ok" and rows[0]["result"] == "time_limit"
    assert rows[1]["status"] == "error" and "Error" in rows[1]["error"] and rows[1]["result"] is None
    assert "failed to run" in (out / "report.html").read_text()
    # the rerun keeps the good run and tries the failed one again (now with the real task)
    again = run_sweep(spec, out, progress=False)
    assert (again.skipped, again.ran, again.failed) == (1, 1, 0)
    rows = {r["seed"]: r for r in pq.read_table(out / "runs.parquet").to_pylist()}
    assert rows[1]["status"] == "ok" and rows[1]["error"] is None
