"""Run a sweep's runs as Ray tasks and keep every result.

By default a local Ray is started in-process with one worker per core (``workers``), no dashboard,
no usage reporting, bound to 127.0.0.1; ``address`` (or ``RAY_ADDRESS``) joins an existing cluster
instead. Each run is one task (:func:`vistad.sweep.runner.execute`); results are written to the
store as they come back, so an interrupted sweep resumes where it stopped: a rerun skips every
run whose record says "ok" and runs again those that failed or never finished.
"""

from __future__ import annotations

import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from vistad.errors import InputError
from vistad.sweep import results as res
from vistad.sweep.runner import bench_raw
from vistad.sweep.spec import Run, SweepSpec

INSTALL_HINT = "vistad sweep needs the [sweep] extra: pip install 'vistad[sweep]' (ray, pyarrow)"


def require_extras() -> None:
    """One clear line (InputError -> exit 2) when ray or pyarrow is missing."""
    missing = []
    for mod in ("ray", "pyarrow"):
        try:
            __import__(mod)
        except ImportError:
            missing.append(mod)
    if missing:
        raise InputError(f"{INSTALL_HINT}; missing: {', '.join(missing)}")


@dataclass
class SweepOutcome:
    total: int
    skipped: int
    ran: int
    failed: int
    wall_s: float
    rows: list[dict[str, Any]] = field(default_factory=list)
    parquet: Path | None = None
    csv: Path | None = None
    report: Path | None = None
    workers: int = 0


def validate_cells(spec: SweepSpec) -> None:
    """Build every cell's config once, before anything runs: a typo in an axis key or value is
    one clear error now, not a column of failed runs later."""
    from vistad.config import load_config

    seed = spec.seeds[0]
    checked: set[Path] = set()  # a twin or registration shared by many cells is read once
    for cell in spec.cells():
        ov = spec.overrides(cell)
        base = Path(str(ov["base"]))
        label = ", ".join(f"{k} = {v!r}" for k, v in cell) or "the base config"
        if not base.is_file():
            raise InputError(f"{spec.path}: base = {ov['base']!r}: config file not found")
        try:
            raw = bench_raw(base, ov, seed, spec.seed_keys, seed_keys_explicit=spec.seed_keys_explicit, where=str(spec.path),
                            recording=Path("/nonexistent/recording.jsonl"))  # validate its table too
            cfg = load_config(base, raw=raw)
            # the files the config names must exist and parse, as `vistad check-config` checks them
            if cfg.navigation.twin and cfg.resolve(cfg.navigation.twin) not in checked:
                from vistad.twin.model import Twin

                Twin.load(cfg.resolve(cfg.navigation.twin))
                checked.add(cfg.resolve(cfg.navigation.twin))
            if cfg.navigation.registration and cfg.resolve(cfg.navigation.registration) not in checked:
                from vistad.twin.projection import load_registration

                load_registration(cfg.resolve(cfg.navigation.registration))
                checked.add(cfg.resolve(cfg.navigation.registration))
        except InputError as e:
            raise InputError(f"{spec.path}: cell [{label}]: {e}") from None


def _init_ray(address: str | None, workers: int | None) -> tuple[Any, int, bool]:
    # no usage reporting, no dashboard: a sweep on a bench PC must not reach the network
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    address = address or os.environ.get("RAY_ADDRESS") or None
    if ray.is_initialized():
        return ray, int(ray.cluster_resources().get("CPU", 1)), False
    if address:
        try:
            ray.init(address=address, log_to_driver=False, logging_level="error")
        except (ConnectionError, ValueError, RuntimeError) as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise InputError(f"Ray address {address!r} (--address or RAY_ADDRESS): cannot connect: {first}") from None
    else:
        n = workers or os.cpu_count() or 1
        ray.init(num_cpus=n, include_dashboard=False, log_to_driver=False, logging_level="error",
                 _node_ip_address="127.0.0.1")
    return ray, int(ray.cluster_resources().get("CPU", 1)), True


def run_sweep(spec: SweepSpec, out: Path, *, address: str | None = None, workers: int | None = None,
              progress: bool | None = None, report: bool = True,
              on_record: Callable[[Run, dict[str, Any]], None] | None = None,
              task: Callable[..., dict[str, Any]] | None = None, recordings: bool = False) -> SweepOutcome:
    """Run every run of ``spec`` not yet in ``out``; write the table (and the HTML report).
    ``task`` replaces :func:`vistad.sweep.runner.execute` (same arguments, same record);
    ``recordings`` keeps each run's per-frame recording as RESULTS/recordings/<run key>.jsonl
    (when the base config has the recording output)."""
    require_extras()
    validate_cells(spec)
    out.mkdir(parents=True, exist_ok=True)
    runs = spec.runs()
    records = res.read_records(out)
    todo = [r for r in runs if records.get(r.key, {}).get("status") != "ok"]
    # the same run twice in one spec (two cells that resolve alike) runs once
    seen: set[str] = set()
    todo = [r for r in todo if not (r.key in seen or seen.add(r.key))]
    base_hashes: dict[str, str] = {}
    t0 = time.perf_counter()
    failed = 0
    n_workers = 0
    if todo:
        ray, n_workers, started = _init_ray(address, workers)
        try:
            failed = _run_all(ray, spec, out, todo, records, base_hashes, n_workers, progress, on_record, task,
                              (out / "recordings").resolve() if recordings else None)
        except KeyboardInterrupt:
            # what finished is kept: the table shows it, a rerun goes on from there
            res.write_table(out, res.to_table(spec, res.rows(spec, runs, records)))
            raise
        finally:
            if started:
                ray.shutdown()
    table_rows = res.rows(spec, runs, records)
    pq_path, csv_path = res.write_table(out, res.to_table(spec, table_rows))
    outcome = SweepOutcome(total=len(runs), skipped=len(runs) - len(todo), ran=len(todo), failed=failed,
                           wall_s=time.perf_counter() - t0, rows=table_rows, parquet=pq_path, csv=csv_path, workers=n_workers)
    if report:
        from vistad.sweep.report import write_report

        outcome.report = write_report(spec, table_rows, out / "report.html")
    return outcome


def _run_all(ray, spec, out, todo, records, base_hashes, n_workers, progress, on_record, fn, rec_dir) -> int:
    from vistad.sweep.runner import execute_task

    # max_retries=1: a worker that died is given one more try, then the run is recorded as failed.
    # Ray keeps its worker processes between tasks: imports and per-process caches (the renderer's
    # static scenes) are paid once per worker, not once per run.
    task = ray.remote(num_cpus=1, max_retries=1)(fn or execute_task)
    bar = _progress_bar(len(todo), progress)
    # a bounded window of tasks in flight: results stream back and are written as they come
    window = max(2, 2 * n_workers)
    pending: dict[Any, Run] = {}
    queue = list(todo)
    failed = 0
    try:
        while queue or pending:
            while queue and len(pending) < window:
                run = queue.pop(0)
                ov = spec.overrides(run.cell)
                rec_path = str(rec_dir / f"{run.key}.jsonl") if rec_dir is not None else None
                ref = task.remote(str(ov["base"]), ov, run.seed, spec.seed_keys, spec.seed_keys_explicit, rec_path)
                pending[ref] = run
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                run = pending.pop(ref)
                try:
                    rec = ray.get(ref)
                except Exception as e:  # the task itself died (worker crash, lost node): recorded
                    rec = {"status": "error", "error": f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}".strip(), "summary": None}
                base = str(spec.overrides(run.cell)["base"])
                if base not in base_hashes:
                    base_hashes[base] = res.file_sha256(Path(base))
                rec.update(run_key=run.key, seed=run.seed, cell={k: v for k, v in run.cell}, base=base, base_sha256=base_hashes[base])
                res.write_record(out, run.key, rec)
                records[run.key] = rec
                if rec["status"] != "ok":
                    failed += 1
                if on_record is not None:
                    on_record(run, rec)
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"{failed} failed" if failed else "", refresh=False)
    finally:
        if bar is not None:
            bar.close()
    return failed


def _progress_bar(total: int, progress: bool | None):
    """A tqdm bar on a terminal only (``progress`` None: when stderr is a TTY)."""
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, unit="run", desc="vistad sweep", file=sys.stderr, dynamic_ncols=True)
