"""``vistad sweep SPEC.toml -o RESULTS/`` (see docs/sweep.md)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from vistad.errors import InputError


def register(sub) -> None:
    p = sub.add_parser("sweep", help="run a matrix of closed-loop bench runs (virtual time) on Ray; results as Parquet/CSV + HTML")
    p.add_argument("spec", type=Path, help="sweep spec (TOML): base, seeds, [axes] of dotted config keys")
    p.add_argument("-o", "--out", type=Path, required=True, help="results folder (runs already in it are skipped)")
    p.add_argument("--address", default=None, help="Ray cluster address (default: $RAY_ADDRESS, else a local Ray started here)")
    p.add_argument("-j", "--workers", type=int, default=None, help="local Ray: worker processes (default: one per core)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (it is shown on a terminal only anyway)")
    p.add_argument("--recordings", action="store_true", help="keep each run's per-frame recording in RESULTS/recordings/ (off: the recording output is left out)")
    p.add_argument("--dry-run", action="store_true", help="check the spec and every cell's config, list the runs, run nothing")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args: argparse.Namespace) -> int:
    from vistad.sweep.spec import load_spec

    spec = load_spec(args.spec)
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers {args.workers}: expected 1 or more")
    if args.out.exists() and not args.out.is_dir():
        raise InputError(f"-o {args.out}: exists and is not a folder")
    if args.dry_run:
        from vistad.sweep.engine import validate_cells
        from vistad.sweep.results import read_records

        validate_cells(spec)
        recs = read_records(args.out) if args.out.is_dir() else {}
        runs = spec.runs()
        done = sum(1 for r in runs if recs.get(r.key, {}).get("status") == "ok")
        print(f"{spec.path}: OK: {len(spec.cells())} cells x {len(spec.seeds)} seeds = {len(runs)} runs, {done} already in {args.out}")
        return 0
    from vistad.sweep.engine import require_extras, run_sweep

    require_extras()
    outcome = run_sweep(spec, args.out, address=args.address, workers=args.workers, progress=False if args.no_progress else None,
                        recordings=args.recordings)
    ok = sum(1 for r in outcome.rows if r.get("status") == "ok" and r.get("result") == "done")
    print(f"vistad sweep: {outcome.total} runs ({outcome.skipped} already done, {outcome.ran} run, {outcome.failed} failed to run), "
          f"{ok} navigated to done; {outcome.wall_s:.1f} s; {outcome.parquet}, {outcome.csv}, {outcome.report}", file=sys.stderr)
    return 1 if any(r.get("status") != "ok" for r in outcome.rows) else 0
