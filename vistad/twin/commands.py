"""``vistad twin build`` and ``vistad twin show``.

    vistad twin build MESH -o TWIN.json [--spacing MM|uniform|adaptive] [--retention 0.95|0.90]
                      [--pitch MM] [--inlet X,Y,Z] [--magnet-distance MM] [--approach X,Y,Z] [--lead MM]
    vistad twin show TWIN.json [--registration REG.json] -o twin.png
    vistad twin route TWIN.json [--from X,Y,Z] (--to X,Y,Z | --to-node ID) [--aim MM] -o ROUTE.json
    vistad twin plan TWIN.json [-c CONFIG] -o PLAN.json [--png mismatch.png]

Handlers return the exit code; user mistakes raise InputError (the CLI prints one line, exit 2).
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

from vistad.errors import InputError


def register(subparsers) -> None:
    twin = subparsers.add_parser("twin", help="build or show a digital twin of the vessel",
                                 description="Build a digital twin from a lumen mesh or centerline, or draw one.")
    sub = twin.add_subparsers(dest="twin_command", metavar="{build,show,route,plan}")
    sub.required = True

    b = sub.add_parser("build", help="lumen mesh / points CSV / Slicer curve -> TWIN.json",
                       description="Build TWIN.json from an STL/OBJ/PLY lumen mesh (mm), a points CSV (x,y,z rows) "
                                   "or a 3D Slicer markups curve (.mrk.json, converted to LPS).")
    b.add_argument("mesh", metavar="MESH", help="STL/OBJ/PLY mesh, points CSV or .mrk.json curve (millimetres)")
    b.add_argument("-o", "--output", required=True, metavar="TWIN.json", help="twin file to write (atomically)")
    b.add_argument("--spacing", type=_spacing, default=None, metavar="MM|uniform|adaptive",
                   help="milestone spacing: a number of mm, 'uniform' (the VISTA rule: one spacing, set by the most "
                        "curved part; the default for one vessel) or 'adaptive' (a milestone only where the held axis would "
                        "leave the tolerance; the default when the route of a branched lumen passes a junction)")
    b.add_argument("--retention", type=float, choices=(0.95, 0.90), metavar="0.95|0.90",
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

    r = sub.add_parser("route", help="a route through a vessel tree -> a linear twin ROUTE.json",
                       description="Route through the tree of a branched twin (from `vistad twin build` on a lumen mesh): "
                                   "places --from and --to on the nearest points of the tree (or --to-node, a node id from "
                                   "`vistad twin show`), follows the shortest way and writes a linear twin along it, with the "
                                   "branches not taken at each junction (for the localizers' off-route test).")
    r.add_argument("twin", metavar="TWIN.json", help="a tree twin")
    r.add_argument("--from", dest="from_", type=_point, metavar="X,Y,Z", help="start point, mm (default: the tree's inlet)")
    r.add_argument("--to", type=_point, metavar="X,Y,Z", help="target point, mm")
    r.add_argument("--to-node", type=int, metavar="ID", help="target node id")
    r.add_argument("--spacing", type=_spacing, default=None, metavar="MM|uniform|adaptive",
                   help="milestone spacing (default: adaptive when the route passes a junction, else uniform)")
    r.add_argument("--branch", type=_positive, default=30.0, metavar="MM",
                   help="how much of each branch not taken the route keeps (default 30)")
    r.add_argument("--aim", type=_non_negative, default=5.0, metavar="MM",
                   help="aim the field along the taken branch over this stretch before each junction (default 5; 0: off)")
    r.add_argument("-o", "--output", required=True, metavar="ROUTE.json", help="route twin to write (atomically)")
    r.set_defaults(func=cmd_route)

    p = sub.add_parser("plan", help="field-aware magnet placement: fewest arm poses for the path -> PLAN.json",
                       description="Plan the fewest magnet poses that keep the field's rotation axis at the robot within "
                                   "the retention tolerance of the vessel tangent (distance band, workspace and reach from "
                                   "the config's [safety] and [output.fri]).")
    p.add_argument("twin", metavar="TWIN.json")
    p.add_argument("-c", "--config", metavar="CONFIG", help="vistad config: [safety] band/workspace/max_step_mm and the "
                                                            "[output.fri] cell (base_from_twin, flange_to_magnet)")
    p.add_argument("-o", "--output", required=True, metavar="PLAN.json", help="plan file to write (atomically)")
    p.add_argument("--png", metavar="PNG", help="also draw mismatch(s) for uniform, adaptive and planned")
    p.add_argument("--retention", type=float, default=0.95, metavar="R", help="field retention to keep (default 0.95)")
    p.set_defaults(func=cmd_plan)


def cmd_build(args: argparse.Namespace) -> int:
    from vistad.twin.build import build_twin

    t0 = time.perf_counter()
    mode = args.spacing if (args.spacing is None or isinstance(args.spacing, str)) else "given"
    if mode == "given" and args.retention is not None:
        raise InputError(f"--spacing {args.spacing} and --retention {args.retention} both given; expected one of them "
                         "(or --spacing uniform|adaptive with --retention)")
    twin = build_twin(
        args.mesh,
        spacing_mm=None if mode != "given" else args.spacing,
        retention=args.retention if mode != "given" else None,
        pitch_mm=args.pitch,
        inlet_mm=args.inlet,
        magnet_distance_mm=args.magnet_distance,
        approach=args.approach,
        lead_mm=args.lead,
        adaptive={None: None, "uniform": False, "adaptive": True}.get(mode, False),
    )
    if str((twin.provenance.get("spacing") or {}).get("rule", "")).startswith("adaptive"):
        mode = "adaptive"
    twin.save(args.output)
    elapsed = time.perf_counter() - t0
    prov = twin.provenance
    rule = prov.get("spacing", {})
    if mode == "adaptive":
        how = (f"adaptive, {rule.get('retention', 0.95):.0%} retention, gaps {rule['spacing_min_mm']:.2f}..{rule['spacing_max_mm']:.2f} mm")
    elif rule.get("rule") == "given":
        how = "given"
    else:
        how = f"rule, {rule.get('retention', 0.95):.0%} retention, limited by {rule.get('limited_by')}"
    print(f"twin: {args.output}")
    print(f"  length     {twin.length_mm:.2f} mm")
    print(f"  spacing    {twin.spacing_mm:.2f} mm{' mean' if mode == 'adaptive' else ''} ({how})")
    print(f"  milestones {twin.n_milestones}")
    print(f"  worst      {prov['worst_mismatch_deg']:.2f} deg held-axis mismatch")
    if prov["centerline"].get("pitch_mm") is not None:
        print(f"  pitch      {prov['centerline']['pitch_mm']:.3f} mm (lumen radius {twin.lumen_radius_mm:.3f} mm)")
    if twin.graph is not None and twin.graph.junctions:
        _print_tree(twin)
    print(f"  time       {elapsed:.2f} s")
    for w in prov.get("warnings", []):
        print(f"  warning: {w}")
    return 0


def _print_tree(twin) -> None:
    g = twin.graph
    print(f"  tree       {len(g.nodes)} nodes ({len(g.junctions)} junctions, {len(g.ends)} ends), {len(g.edges)} edges")
    for n in g.nodes:
        print(f"    node {n.id:2d} {n.kind:8s} {_xyz(n.position_mm)} mm")
    for e in g.edges:
        r = "-" if e.radius_mm is None else f"{e.radius_mm:.2f}"
        print(f"    edge {e.id:2d} {e.from_node:2d} -> {e.to_node:2d}  {e.length_mm:7.2f} mm  radius {r} mm")
    route = twin.route or {}
    print(f"  route      nodes {route.get('nodes')} (edges {route.get('edges')}), "
          f"{len(route.get('junctions') or [])} junction(s) on the way")


def cmd_route(args: argparse.Namespace) -> int:
    from vistad.twin.model import Twin
    from vistad.twin.route import place_node, place_point, route_twin

    twin = Twin.load(args.twin)
    if twin.graph is None:
        raise InputError(f"{args.twin}: no key 'graph': not a tree twin; expected a twin built from a lumen mesh by "
                         "`vistad twin build` (this vistad keeps the vessel tree)")
    if (args.to is None) == (args.to_node is None):
        raise InputError("expected exactly one of --to X,Y,Z and --to-node ID")
    g = twin.graph
    start = place_point(g, args.from_, "--from", twin.lumen_radius_mm, str(args.twin)) if args.from_ is not None \
        else place_node(g, g.inlet, str(args.twin))
    goal = place_node(g, args.to_node, str(args.twin)) if args.to_node is not None \
        else place_point(g, args.to, "--to", twin.lumen_radius_mm, str(args.twin))
    mode = None if args.spacing is None else (args.spacing if isinstance(args.spacing, str) else None)
    rt = route_twin(twin, start, goal, spacing_mm=None if isinstance(args.spacing, str) or args.spacing is None else args.spacing,
                    spacing=mode, branch_mm=args.branch, aim_mm=getattr(args, "aim", 5.0), source=str(args.twin))
    rt.save(args.output)
    r = rt.route
    print(f"route: {args.output}")
    print(f"  from       {_place(r['from'])}")
    print(f"  to         {_place(r['to'])}")
    print(f"  edges      {r['edges']}  ({rt.length_mm:.2f} mm)")
    print(f"  milestones {rt.n_milestones} ({rt.provenance['route']['spacing']} spacing, worst "
          f"{rt.provenance['worst_mismatch_deg']:.2f} deg held-axis mismatch)")
    for k, j in enumerate(r["junctions"]):
        others = ", ".join(f"e{o['edge']}" for o in j["other_edges"]) or "-"
        print(f"  junction {k}: node {j['node']} at s = {j['s_mm']:.2f} mm, take e{j['taken_edge']}, not {others}")
    aimed = rt.provenance["route"].get("aimed_milestones") or []
    if aimed:
        print(f"  aimed      milestones {aimed} steer along the taken branch ({rt.provenance['route']['aim_mm']:g} mm before each junction)")
    for w in rt.provenance.get("warnings", []) or []:
        if "branches at" not in w:
            print(f"  warning: {w}")
    return 0


def _place(p: dict) -> str:
    where = f"node {p['node']}" if "node" in p else f"edge {p['edge']} at {p['s_on_edge_mm']:.2f} mm"
    off = f", {p['distance_mm']:.2f} mm from {_xyz(p['query_mm'])}" if "query_mm" in p else ""
    return f"{where} {_xyz(p['position_mm'])} mm{off}"


def cmd_show(args: argparse.Namespace) -> int:
    from vistad.twin.show import show_twin

    if args.panel < 160 or args.panel > 4000:
        raise InputError(f"--panel {args.panel}: expected 160..4000 pixels")
    img = show_twin(args.twin, args.output, registration_path=args.registration, panel_px=args.panel)
    print(f"wrote {args.output} ({img.shape[1]}x{img.shape[0]} px)")
    return 0


def cmd_plan(args: argparse.Namespace) -> int:
    from vistad.twin.model import Twin
    from vistad.twin.plan import PlanOptions, options_from_config, plan_twin

    if not 0.5 <= args.retention < 1.0:
        raise InputError(f"--retention {args.retention}: expected a fraction in [0.5, 1)")
    twin = Twin.load(args.twin)
    base = PlanOptions(retention=args.retention)
    options = options_from_config(args.config, base) if args.config else base
    if options.base_from_twin is None:
        print("  note: no cell transform ([output.fri] anchor = 'base' with base_from_twin): reach is not checked")
    plan = plan_twin(twin, options)
    plan.save(args.output)
    print(f"plan: {args.output} ({len(plan.poses)} poses for {plan.length_mm:.1f} mm, {plan.plan_s:.1f} s)")
    for j, p in enumerate(plan.poses):
        print(f"  pose {j}: s {p.s_from_mm:6.1f}..{p.s_to_mm:6.1f} mm  magnet {_xyz(p.position_mm)} mm  "
              f"worst {p.worst_mismatch_deg:5.2f} deg  field >= {p.min_field_mT:5.1f} mT  "
              f"distance {p.distance_mm[0]:.0f}..{p.distance_mm[1]:.0f} mm")
    print(f"  worst mismatch {plan.worst_mismatch_deg:.2f} deg, lowest retention {plan.min_retention:.1%} "
          f"(tolerance {options.tolerance_deg:.2f} deg)")
    print(f"  arm movements: {len(plan.poses)} forward, {len(plan.poses) - 1} back (plus stall margins)")
    if args.png:
        from vistad.twin.plan import comparison_series
        from vistad.twin.show import render_mismatch, write_image_atomic

        series = comparison_series(twin, plan)
        write_image_atomic(args.png, render_mismatch(series, options.tolerance_deg + options.margin_deg,
                                                     title=f"held-axis mismatch along {Path(args.twin).name}"))
        print(f"  wrote {args.png}")
    return 0


def _xyz(p) -> str:
    return "(" + ", ".join(f"{float(x):.1f}" for x in p) + ")"


def _spacing(text: str) -> float | str:
    if text in ("uniform", "adaptive"):
        return text
    try:
        return _positive(text)
    except argparse.ArgumentTypeError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected a positive number of mm, 'uniform' or 'adaptive'") from None


def _non_negative(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not (math.isfinite(v) and v >= 0):
        raise argparse.ArgumentTypeError(f"{text!r}: expected a number >= 0")
    return v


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
