"""``vistad cell calibrate | touch | check`` (see docs/cell.md)."""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

from vistad import jsonio
from vistad.errors import InputError


def _vec3(text: str, what: str) -> np.ndarray:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        raise InputError(f"{what} = {text!r}: expected X,Y,Z in mm") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise InputError(f"{what} = {text!r}: expected three finite numbers X,Y,Z in mm")
    return np.array(v)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from vistad.cell.calibrate import calibrate, cell_json, read_pairs

    if not (math.isfinite(args.max_rms_mm) and args.max_rms_mm > 0):
        raise InputError(f"--max-rms-mm = {args.max_rms_mm}: expected a positive number (mm)")
    if not (math.isfinite(args.outlier_mm) and args.outlier_mm > 0):
        raise InputError(f"--outlier-mm = {args.outlier_mm}: expected a positive number (mm)")
    pairs = read_pairs(args.points)
    cal = calibrate(pairs, outlier_mm=args.outlier_mm)
    print(f"{'point':<12} {'residual_mm':>11}  used")
    for name in pairs.names:
        mark = "yes" if name in cal.used else f"REJECTED (left out: {cal.rejected[name]:.2f} mm off)"
        print(f"{name:<12} {cal.residuals_mm[name]:>11.3f}  {mark}")
    rot = cal.fit.rotation
    print(f"RMS {cal.rms_mm:.3f} mm over {len(cal.used)} of {len(pairs.names)} points; "
          f"max {max(cal.residuals_mm[n] for n in cal.used):.3f} mm")
    if cal.rejected:
        print(f"rejected as outliers (> {args.outlier_mm:g} mm): {', '.join(cal.rejected)}")
    print(f"base_from_twin: position_mm {np.round(cal.fit.translation_mm, 3).tolist()}, "
          f"rotation {math.degrees(rot.magnitude()):.3f} deg about {np.round(rot.as_rotvec() / max(rot.magnitude(), 1e-12), 4).tolist()}")
    if cal.rms_mm > args.max_rms_mm:
        raise InputError(f"{args.points}: calibration RMS {cal.rms_mm:.3f} mm exceeds --max-rms-mm {args.max_rms_mm:g}; "
                         f"{args.output} not written (re-touch the worst points)")
    obj = cell_json(cal, args.max_rms_mm, args.outlier_mm)
    jsonio.write_json(args.output, obj, what="cell file")
    print(f"wrote {args.output}")
    return 0


def _load(args: argparse.Namespace):
    from vistad.cli import default_config_path
    from vistad.config import load_config

    path = args.config or default_config_path()
    return load_config(path)


def cmd_touch(args: argparse.Namespace) -> int:
    from vistad.cell.options import CellOptions
    from vistad.cell.touch import append_row, read_flange, touch_point

    if not args.name or "," in args.name or args.name != args.name.strip():
        raise InputError(f"--name = {args.name!r}: expected a point name without commas or surrounding spaces")
    if not (math.isfinite(args.timeout_s) and 0.0 < args.timeout_s <= 600.0):
        raise InputError(f"--timeout-s = {args.timeout_s}: expected seconds to wait for a monitoring message, above 0 and at most 600")
    if (args.twin is None) == (args.fiducials is None):
        raise InputError("give the point's twin coordinates with exactly one of --twin X,Y,Z or --fiducials F.json")
    if args.twin is not None:
        twin = _vec3(args.twin, "--twin")
    else:
        from vistad.twin.registration import load_fiducials

        fid = load_fiducials(args.fiducials)
        if args.name not in fid.names:
            raise InputError(f"{args.fiducials}: no fiducial named {args.name!r}; names: {', '.join(fid.names)}")
        twin = np.asarray(fid.twin_mm[fid.names.index(args.name)], dtype=float)
    cfg = _load(args)
    cell: CellOptions = cfg.settings.get("cell") or CellOptions()
    if args.tool is not None:
        tip = _vec3(args.tool, "--tool")
    elif cell.pointer_tip_mm is not None:
        tip = np.asarray(cell.pointer_tip_mm, dtype=float)
    else:
        raise InputError(f"{cfg.path}: [cell] pointer_tip_mm is not set: the pointer tool's tip in the flange frame (mm), "
                         "e.g. pointer_tip_mm = [0.0, 0.0, 150.0] (or pass --tool X,Y,Z)")
    fri = next((s.options for s in cfg.outputs if s.name == "fri"), None)
    if fri is None:
        raise InputError(f"{cfg.path}: [output] use has no 'fri': touch reads the arm over the fri output's address")
    q, state = read_flange(fri.version, (fri.local_host, fri.local_port), fri.controller_host,
                           fri.controller_port or None, timeout_s=args.timeout_s)
    t = touch_point(q, tip, state)
    append_row(args.points, args.name, twin, t.tip_mm, replace=args.replace)
    print(f"{args.name}: flange {np.round(t.flange[:3, 3], 3).tolist()} mm, tip {np.round(t.tip_mm, 3).tolist()} mm (base), "
          f"twin {np.round(twin, 3).tolist()} mm; q_deg {[round(math.degrees(x), 3) for x in q]} ({state.name})")
    print(f"appended to {args.points}")
    return 0


def cmd_check(args: argparse.Namespace) -> int:
    from vistad.cell.check import check_cell, write_plot
    from vistad.cell.options import CellOptions

    cfg = _load(args)
    report = check_cell(cfg)
    if report.skipped:
        print(f"vistad cell check: nothing to check ({report.skipped})")
        return 0
    print(report.table())
    cell = cfg.settings.get("cell") or CellOptions()
    if not args.no_plot:
        out = args.plot or (cfg.resolve(cell.plot) if cell.plot else Path("cell-check.png"))
        write_plot(report, out, cell, cfg.safety)
        print(f"wrote {out}")
    if args.json:
        jsonio.write_json(args.json, report.to_json(), what="cell check report")
        print(f"wrote {args.json}")
    for w in report.warnings:
        print(f"warning: {w}")
    n = len({(f.milestone, f.pose) for f in report.failures})
    if report.failures:
        print(f"vistad: error: cell check failed: {n} pose(s) the plan can ask for are unreachable or unsafe:", file=sys.stderr)
        for f in report.failures:
            print(f"  {f}", file=sys.stderr)
        return 2
    print(f"cell check passed: {len(report.poses)} poses, {len(report.moves)} moves")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("cell", help="the robot cell: arm-to-twin calibration, touching points, reachability check")
    sub = p.add_subparsers(dest="cell_command", metavar="CELL_COMMAND")

    c = sub.add_parser("calibrate", help="fit T_base_twin from point pairs (CSV) and write CELL.json")
    c.add_argument("--points", type=Path, required=True, help="PAIRS.csv: name,x_twin,y_twin,z_twin,x_base,y_base,z_base (mm)")
    c.add_argument("-o", "--output", type=Path, required=True, help="CELL.json to write")
    c.add_argument("--max-rms-mm", type=float, default=1.0, help="refuse a fit worse than this (default 1.0)")
    c.add_argument("--outlier-mm", type=float, default=2.0, help="a point this far off the fit of the others is rejected (default 2.0)")
    c.set_defaults(func=cmd_calibrate)

    t = sub.add_parser("touch", help="append one point pair, the base half read from the arm (one FRI monitoring message)")
    t.add_argument("-c", "--config", type=Path, default=None, help="config with [output.fri] and [cell] pointer_tip_mm")
    t.add_argument("--name", required=True, help="the point's name (e.g. F3)")
    t.add_argument("--points", type=Path, required=True, help="PAIRS.csv to append to (created if absent)")
    t.add_argument("--twin", metavar="X,Y,Z", help="the point in the twin frame (mm)")
    t.add_argument("--fiducials", type=Path, help="take the twin point from this fiducials file, by --name")
    t.add_argument("--tool", metavar="X,Y,Z", help="pointer tip in the flange frame (mm), instead of [cell] pointer_tip_mm")
    t.add_argument("--replace", action="store_true", help="overwrite a row of the same name")
    t.add_argument("--timeout-s", type=float, default=2.0, help="wait this long for a monitoring message (default 2)")
    t.set_defaults(func=cmd_touch)

    k = sub.add_parser("check", help="check every magnet pose the plan can ask for: IK, limits, distance band, clearances")
    k.add_argument("-c", "--config", type=Path, default=None)
    k.add_argument("--plot", type=Path, default=None, help="margins PNG (default: [cell] plot or ./cell-check.png)")
    k.add_argument("--no-plot", action="store_true")
    k.add_argument("--json", type=Path, default=None, help="write the full report as JSON")
    k.set_defaults(func=cmd_check)

    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])
