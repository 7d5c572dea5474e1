"""The results table: column order, one type per column, no NaN, atomic files, torn records ignored."""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from vistad.sweep import results as res
from vistad.sweep.spec import load_spec

REPO = Path(__file__).resolve().parents[2]


def test_table_types_order_and_no_nan(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(f'base = "{REPO / "etc/vistad.toml"}"\nseeds = 2\n[axes]\n"x.mixed" = [1, "two"]\n"x.num" = [1, 2.5]\n')
    spec = load_spec(p)
    runs = spec.runs()
    records = {}
    for i, run in enumerate(runs):
        summary = {"result": "done", "navigation_time_s": float("nan") if i == 0 else 61.5, "arm_movements": 3,
                   "latency_ms": {"end_to_end": {"p50": 1.0, "p99": 2.0, "max": 3.0}}, "transitions": [1], "session": "s"}
        rec = {"status": "ok", "error": None, "summary": summary, "wall_s": 1.0, "started_at": 0.0, "run_key": run.key}
        res.write_record(tmp_path / "out", run.key, rec)
    (tmp_path / "out" / "runs" / "torn.json").write_text('{"status": "ok", "run_')  # a torn write: ignored
    records = res.read_records(tmp_path / "out")
    assert set(records) == {r.key for r in runs}
    rows = res.rows(spec, runs, records)
    table = res.to_table(spec, rows)
    pq_path, csv_path = res.write_table(tmp_path / "out", table)
    t = pq.read_table(pq_path)
    assert t.column_names[:5] == ["x.mixed", "x.num", "seed", "status", "result"]
    assert t.schema.field("x.mixed").type == "string" and t.schema.field("x.num").type == "double"
    got = t.to_pylist()
    assert got[0]["navigation_time_s"] is None and got[1]["navigation_time_s"] == 61.5  # NaN -> null
    assert got[0]["latency_ms.end_to_end.p99"] == 2.0 and "transitions" not in t.column_names and "session" not in t.column_names
    assert json.loads((tmp_path / "out" / "runs" / f"{runs[0].key}.json").read_text())["summary"]["navigation_time_s"] is None
    assert "nan" not in csv_path.read_text().lower()
    assert not list((tmp_path / "out").glob(".*.tmp"))
