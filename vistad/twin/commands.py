"""``vistad twin build`` and ``vistad twin show``.

    vistad twin build MESH -o TWIN.json [--spacing MM | --retention 0.95|0.90] [--pitch MM]
                      [--inlet X,Y,Z] [--magnet-distance MM] [--approach X,Y,Z] [--lead MM]
    vistad twin show TWIN.json [--registration REG.json] -o twin.png

Handlers return the exit code; user mistakes raise InputError (the CLI prints one line, exit 2).
"""

from __future__ import annotations

import argparse
import math
import time

from vistad.errors import InputError


def register(subparsers) -> None:
    twin = subparsers.add_parser("twin", help="build or show a digital twin of the vessel",
                                 description="Build a digital twin from a lumen mesh or centerline, or draw one.")
    sub = twin.add_subparsers(dest="twin_command", metavar="{build,show}")
    sub.required = True

    b = sub.add_parser("build", help="lumen mesh / points CSV / Slicer curve -> TWIN.json",
                       description="Build TWIN.json from an STL/OBJ/PLY lumen mesh (mm), a points CSV (x,y,z rows) "
                                   "or a 3D Slicer markups curve (.mrk.json, converted to LPS).")
    b.add_argument("mesh", metavar="MESH", help="STL/OBJ/PLY mesh, points CSV or .mrk.json curve (millimetres)")
    b.add_argument("-o", "--output", required=True, metavar="TWIN.json", help="twin file to write (atomically)")
    g = b.add_mutually_exclusive_group()
    g.add_argument("--spacing", type=_positive, metavar="MM", help="milestone spacing in mm (default: the VISTA rule)")
    g.add_argument("--retention", type=float, choices=(0.95, 0.90), metavar="0.95|0.90",
                   help="field retention the spacing rule keeps (default 0.95)")
    b.add_argument("--pitch", type=_positive, metavar="MM", help="voxel pitch in mm (default: lumen radius / 4)")
    b.add_argument("--inlet", type=_point, metavar="X,Y,Z", help="a point near the inlet end (mm); the path starts there")
    b.add_argument("--magnet-distance", type=_positive, default=90.0, metavar="MM", help="magnet centre to milestone (default 90)")
    b.add_argument("--approach", type=_point, default=(0.0, 0.0, 1.0), metavar="X,Y,Z",
                   help="direction from milestone to magnet (default 0,0,1)")
    b.add_argument("--lead", type=float, default=0.0, metavar="MM", help="magnet lead along the tangent (default 0)")
    b.set_defaults(func=cmd_build)

    s = sub.add_parser("show", help="draw a twin (three views, and projected with a registration)",
                       description="Draw a twin: top/front/side views and, with --registration, the projected view.")
    s.add_argument("twin", metavar="TWIN.json")
    s.add_argument("--registration", metavar="REG.json", help="registration file: adds the projected view")
    s.add_argument("-o", "--output", required=True, metavar="twin.png", help="image to write (png/jpg)")
    s.add_argument("--panel", type=int, default=480, metavar="PX", help="panel size in pixels (default 480)")
    s.set_defaults(func=cmd_show)


def cmd_build(args: argparse.Namespace) -> int:
    from vistad.twin.build import build_twin

    t0 = time.perf_counter()
    twin = build_twin(
        args.mesh,
        spacing_mm=args.spacing,
        retention=args.retention,
        pitch_mm=args.pitch,
        inlet_mm=args.inlet,
        magnet_distance_mm=args.magnet_distance,
        approach=args.approach,
        lead_mm=args.lead,
    )
    twin.save(args.output)
    elapsed = time.perf_counter() - t0
    prov = twin.provenance
    rule = prov.get("spacing", {})
    how = "given" if rule.get("rule") == "given" else f"rule, {rule.get('retention', 0.95):.0%} retention, limited by {rule.get('limited_by')}"
    print(f"twin: {args.output}")
    print(f"  length     {twin.length_mm:.2f} mm")
    print(f"  spacing    {twin.spacing_mm:.2f} mm ({how})")
    print(f"  milestones {twin.n_milestones}")
    print(f"  worst      {prov['worst_mismatch_deg']:.2f} deg held-axis mismatch")
    if prov["centerline"].get("pitch_mm") is not None:
        print(f"  pitch      {prov['centerline']['pitch_mm']:.3f} mm (lumen radius {twin.lumen_radius_mm:.3f} mm)")
    print(f"  time       {elapsed:.2f} s")
    for w in prov.get("warnings", []):
        print(f"  warning: {w}")
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from vistad.twin.show import show_twin

    if args.panel < 160 or args.panel > 4000:
        raise InputError(f"--panel {args.panel}: expected 160..4000 pixels")
    img = show_twin(args.twin, args.output, registration_path=args.registration, panel_px=args.panel)
    print(f"wrote {args.output} ({img.shape[1]}x{img.shape[0]} px)")
    return 0


def _positive(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive number")
    return v


def _point(text: str) -> tuple[float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z (three numbers separated by commas)") from None
    if len(vals) != 3 or not all(math.isfinite(v) for v in vals):
        raise argparse.ArgumentTypeError(f"{text!r}: expected X,Y,Z (three finite numbers)")
    return vals  # type: ignore[return-value]
