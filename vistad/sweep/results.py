"""The sweep's store and table.

``RESULTS/runs/<key>.json`` holds one finished run (written atomically as soon as it is back);
it is the store a rerun resumes from. ``RESULTS/runs.parquet`` and ``RESULTS/runs.csv`` are the
table of the spec's runs built from that store, one row per run:

* one column per axis key, named and valued as written in the spec, then ``seed``;
* ``status`` ("ok" or "error") and ``error`` (the exception, for a run that failed to run);
* the run summary's scalar keys as ``vistad run --summary`` writes them (``result``,
  ``navigation_time_s``, ``arm_movements``, ``xray_on_time_s``, ``dose_mgy``, ``deadline_misses``,
  ...), and the end-to-end latency as ``latency_ms.end_to_end.p50`` / ``.p99`` / ``.max``;
* metadata: ``cell``, ``run_key``, ``wall_s``, ``cpu_s`` (the run's own CPU time), ``started_at`` (UTC, ISO 8601), ``host``, ``pid``,
  ``vistad_version``, ``base`` config path and its ``base_sha256``.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from vistad.sweep.spec import Run, SweepSpec

# run-summary keys that are not per-run scalars or are metadata under another name
# (loop_lag_ms / timer_lag_ms: tables when measured, null on a virtual-time run, never a
# per-run scalar: an all-null column would only look like a measurement that is missing)
_SKIP = {"session", "vistad_version", "loop_lag_ms", "timer_lag_ms"}


def record_path(out: Path, key: str) -> Path:
    return out / "runs" / f"{key}.json"


def write_record(out: Path, key: str, rec: dict[str, Any]) -> None:
    from vistad.twin.model import write_json_atomic

    write_json_atomic(record_path(out, key), _finite(rec))


def read_records(out: Path) -> dict[str, dict[str, Any]]:
    """Every readable record under RESULTS/runs (a torn or foreign file is ignored: it reruns)."""
    recs: dict[str, dict[str, Any]] = {}
    folder = out / "runs"
    if not folder.is_dir():
        return recs
    for p in folder.glob("*.json"):
        try:
            rec = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(rec, dict) and rec.get("run_key") == p.stem and rec.get("status") in ("ok", "error"):
            recs[p.stem] = rec
    return recs


def _finite(x: Any) -> Any:
    """NaN/inf never reach an output: they become None (null)."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _finite(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_finite(v) for v in x]
    return x


def summary_scalars(summary: dict[str, Any] | None) -> dict[str, Any]:
    if not summary:
        return {}
    out: dict[str, Any] = {}
    for k, v in summary.items():
        if k in _SKIP:
            continue
        if v is None or isinstance(v, (str, int, float, bool)):
            out[k] = v
    e2e = (summary.get("latency_ms") or {}).get("end_to_end") or {}
    for q in ("p50", "p99", "max"):
        if q in e2e:
            out[f"latency_ms.end_to_end.{q}"] = e2e[q]
    return out


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def rows(spec: SweepSpec, runs: list[Run], records: dict[str, dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per run of the spec that has a record, in the spec's order."""
    out = []
    for run in runs:
        rec = records.get(run.key)
        if rec is None:
            continue
        row: dict[str, Any] = {k: v for k, v in run.cell}
        row["seed"] = run.seed
        row["status"] = rec.get("status")
        row["error"] = rec.get("error")
        for k, v in summary_scalars(rec.get("summary")).items():
            if k not in row:
                row[k] = v
        started = rec.get("started_at")
        row.update(
            cell=run.cell_label,
            run_key=run.key,
            wall_s=rec.get("wall_s"),
            cpu_s=rec.get("cpu_s"),
            started_at=dt.datetime.fromtimestamp(started, dt.UTC).isoformat(timespec="seconds") if isinstance(started, (int, float)) else None,
            host=rec.get("host"),
            pid=rec.get("pid"),
            vistad_version=rec.get("vistad_version"),
            base=rec.get("base"),
            base_sha256=rec.get("base_sha256"),
        )
        out.append(_finite(row))
    return out


def to_table(spec: SweepSpec, table_rows: list[dict[str, Any]]):
    """A pyarrow Table with a stable column order; an axis whose values mix strings and numbers
    becomes a string column (Parquet columns have one type)."""
    import pyarrow as pa

    cols: list[str] = []
    for r in table_rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    first = [*spec.axes, "seed", "status", "result", "error"]
    cols = [c for c in first if c in cols] + [c for c in cols if c not in first]
    arrays = []
    for c in cols:
        values = [r.get(c) for r in table_rows]
        kinds = {type(v) for v in values if v is not None}
        if str in kinds and len(kinds) > 1:
            values = [None if v is None else str(v) for v in values]
        elif kinds and kinds <= {int, float}:
            values = [None if v is None else (float(v) if float in kinds else v) for v in values]
        try:
            arrays.append(pa.array(values))
        except (pa.ArrowInvalid, pa.ArrowTypeError):
            arrays.append(pa.array([None if v is None else json.dumps(v) for v in values]))
    if not table_rows:
        return pa.table({c: pa.array([], pa.string()) for c in cols})
    return pa.Table.from_arrays(arrays, names=cols)


def _atomic(path: Path, write) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_table(out: Path, table) -> tuple[Path, Path]:
    """RESULTS/runs.parquet and RESULTS/runs.csv, each either the old file or the whole new one."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    out.mkdir(parents=True, exist_ok=True)
    pq_path, csv_path = out / "runs.parquet", out / "runs.csv"
    _atomic(pq_path, lambda tmp: pq.write_table(table, tmp))
    _atomic(csv_path, lambda tmp: pacsv.write_csv(table, tmp))
    return pq_path, csv_path
