"""Generate the simulated bench's controller files for a phantom, as a lab would make them:

1. the lumen mesh of the phantom (what a segmentation would give) → ``vistad twin build``
   (voxels → skeleton → spline → milestones at the 95 % spacing rule → actuator milestones);
2. fiducials seen by the TRUE simulated C-arm with 0.5 px of noise → ``vistad register``.

The controller never sees the phantom's analytic curve or the true camera: only these files.
``etc/phantoms/<name>/`` holds the shipped copies (small JSON; the mesh is not kept), plus
``twin_adaptive.json`` (the same twin with adaptive milestones, ``--adaptive``) and ``plan.json``
(a placement plan for the twin, ``--plan CONFIG``: the config's band, workspace and cell).

    python -m vistad.sim.bench_files etc/phantoms [--phantom helix] [--phantom sinusoid] [--phantom tree] [--adaptive-only] [--plan CONFIG]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from vistad.sim.carm import CArm, default_carm_for, default_fiducials_mm
from vistad.sim.phantoms import TREE_PHANTOMS, get_phantom
from vistad.twin.build import build_twin
from vistad.twin.registration import fiducials_from_json, fiducials_json, register_fiducials, write_registration

FIDUCIAL_NOISE_PX = 0.5


def make_bench_files(phantom_name: str, out_dir: Path, *, seed: int = 0, spacing_mm: float | None = None) -> dict[str, Path]:
    """Write ``twin.json``, ``fiducials.json`` and ``registration.json`` for a phantom (a tree
    phantom: the branched twin of its mesh, and the C-arm framing the whole tree, as the sim
    source images it)."""
    tree = TREE_PHANTOMS.get(phantom_name)
    phantom = tree.scene_phantom() if tree is not None else get_phantom(phantom_name)
    out_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        mesh_path = Path(tmp) / f"{phantom_name}.stl"
        (tree if tree is not None else phantom).mesh().export(mesh_path)
        twin = build_twin(mesh_path, spacing_mm=spacing_mm)
    twin.provenance["phantom"] = phantom_name
    twin.provenance.setdefault("source", {})
    if isinstance(twin.provenance["source"], dict):
        twin.provenance["source"].pop("path", None)  # a temp path means nothing to a reader
    twin.save(out_dir / "twin.json")
    projection = default_carm_for(phantom)
    fid_mm = default_fiducials_mm(phantom)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xF1D]))
    uv = projection.project(fid_mm) + rng.normal(0.0, FIDUCIAL_NOISE_PX, (len(fid_mm), 2))
    carm = CArm()
    raw = fiducials_json([f"F{i + 1}" for i in range(len(fid_mm))], fid_mm, uv, projection.image_size, carm.sid_mm, carm.sid_mm / projection.K[0, 0])
    from vistad.twin.model import write_json_atomic

    write_json_atomic(out_dir / "fiducials.json", raw)
    reg = register_fiducials(fiducials_from_json(raw, source=str(out_dir / "fiducials.json")))
    write_registration(out_dir / "registration.json", reg, {"fiducials": "fiducials.json", "phantom": phantom_name, "noise_px": FIDUCIAL_NOISE_PX})
    return {"twin": out_dir / "twin.json", "fiducials": out_dir / "fiducials.json", "registration": out_dir / "registration.json"}


def make_adaptive_twin(out_dir: Path) -> Path:
    """``twin_adaptive.json`` beside ``twin.json``: the same centerline, adaptive milestones."""
    from vistad.twin.model import Twin
    from vistad.twin.spacing import adaptive_twin

    twin = adaptive_twin(Twin.load(out_dir / "twin.json"))
    twin.save(out_dir / "twin_adaptive.json")
    return out_dir / "twin_adaptive.json"


def make_plan(out_dir: Path, config: Path) -> Path:
    """``plan.json`` for ``out_dir/twin.json`` with ``config``'s band, workspace and cell."""
    from vistad.twin.model import Twin
    from vistad.twin.plan import options_from_config, plan_twin

    plan = plan_twin(Twin.load(out_dir / "twin.json"), options_from_config(config))
    plan.save(out_dir / "plan.json")
    return out_dir / "plan.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--phantom", action="append", default=None)
    ap.add_argument("--adaptive-only", action="store_true", help="keep twin.json; write only twin_adaptive.json")
    ap.add_argument("--plan", type=Path, metavar="CONFIG", help="also write plan.json planned with this config")
    args = ap.parse_args(argv)
    for name in args.phantom or ["helix", "sinusoid"]:
        if not args.adaptive_only:
            paths = make_bench_files(name, args.out / name)
            print(name, *[str(p) for p in paths.values()])
        if name in TREE_PHANTOMS:
            continue   # a branched twin: routes are made at start-up ([navigation] target)
        print(name, make_adaptive_twin(args.out / name))
        if args.plan is not None:
            print(name, make_plan(args.out / name, args.plan))
    return 0


if __name__ == "__main__":
    sys.exit(main())
