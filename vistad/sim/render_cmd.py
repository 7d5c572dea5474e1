"""``vistad sim render`` and ``vistad sim phantom``: simulated fluoroscopy sequences and meshes.

``vistad sim render TWIN.json [--registration REG.json] --trajectory forward-back -o DIR``
renders a scripted run of the robot through a phantom and writes, each file atomically:

* ``DIR/video.avi`` -- the DELIVERED frames, Motion-JPEG (works in opencv-python-headless);
  ``DIR/frames/NNNNNN.png`` too with ``--png`` (lossless; named by pulse number);
* ``DIR/truth.jsonl`` -- one line per FIRED pulse: ``frame`` (pulse number), ``video_frame``
  (index in video.avi, null when dropped), ``t`` (s from the first pulse), ``s_mm``,
  ``position_mm``, ``pixel``, ``visible``, ``bbox_px``, ``dropped``, ``distractors``;
* ``DIR/fiducials.json`` -- the eight fiducial pairs (twin mm, image px with 0.5 px Gaussian
  noise, seeded) in the format of :mod:`vistad.twin.registration`, for ``vistad register``;
* ``DIR/true_registration.json`` -- the simulator's true camera, for comparisons;
* ``DIR/summary.json`` -- counts, dose, beam-on time, render time.

Camera choice: the renderer always uses the phantom's TRUE geometry and the TRUE C-arm,
:func:`vistad.sim.carm.default_carm_for` (top-down, 1024 x 1024, 0.2 mm/px). REG.json (what the
controller will use) is optional: it is checked for the image size and its error against the
true camera over the twin is reported. The phantom is ``--phantom`` or, by default, the one the
twin matches (the twin's centreline must lie within 3 mm of the phantom's).

``vistad sim phantom NAME -o MESH.stl`` writes a phantom's watertight lumen mesh (STL, OBJ or
PLY by extension), atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from vistad.errors import InputError
from vistad.progress import progress_bar
from vistad.sim.carm import CArm, CArmRenderer, RenderOptions, default_carm_for, default_fiducials_mm, dose_per_frame_ugy
from vistad.sim.phantoms import PHANTOMS, TREE_PHANTOMS, Phantom, get_phantom
from vistad.sim.trajectory import TRAJECTORIES, FrameDropper, make_trajectory
from vistad.twin.model import Twin, write_json_atomic
from vistad.twin.projection import load_registration
from vistad.twin.registration import fiducials_json

MATCH_TOLERANCE_MM = 3.0
FIDUCIAL_NOISE_PX = 0.5
MESH_TYPES = {".stl": "stl", ".obj": "obj", ".ply": "ply"}


def register(sim_subparsers: Any) -> None:
    """Add ``render`` and ``phantom`` to the ``vistad sim`` subcommands."""
    p = sim_subparsers.add_parser("render", help="render a simulated fluoroscopy sequence with ground truth")
    p.add_argument("twin", metavar="TWIN.json", help="the twin the controller will use (built from the phantom's mesh)")
    p.add_argument("--registration", metavar="REG.json", help="the controller's registration (checked, not used to render)")
    p.add_argument("--trajectory", default="forward-back", choices=TRAJECTORIES)
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--phantom", choices=sorted(PHANTOMS), help="phantom to image (default: the one the twin matches)")
    p.add_argument("--fps", type=float, default=15.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--drop", type=float, default=0.0, metavar="RATE", help="fraction of fired frames not delivered")
    p.add_argument("--burst", action="store_true", help="add Gilbert-Elliott burst losses")
    p.add_argument("--distractor", action="store_true", help="a guidewire and a robot-sized object present for some frames")
    p.add_argument("--fiducials", action="store_true", help="show the fiducial spheres in the images")
    p.add_argument("--frames", type=int, default=0, metavar="N", help="stop after N pulses (default: the whole trajectory)")
    p.add_argument("--speed", type=float, default=8.0, metavar="MM_S", help="robot speed along the vessel")
    p.add_argument("--stops", type=int, default=0, metavar="N", help="N random stops on the way")
    p.add_argument("--speed-noise", type=float, default=0.0, metavar="REL", help="relative s.d. of the speed")
    p.add_argument("--png", action="store_true", help="also write lossless PNG frames to DIR/frames/")
    p.set_defaults(func=render_command)

    q = sim_subparsers.add_parser("phantom", help="write a phantom's lumen mesh")
    q.add_argument("name", metavar="NAME", help=f"one of: {', '.join(sorted(PHANTOMS) + sorted(TREE_PHANTOMS))}")
    q.add_argument("-o", "--output", required=True, metavar="MESH.stl")
    q.add_argument("--step", type=float, default=0.5, metavar="MM", help="ring spacing along the centreline")
    q.add_argument("--sides", type=int, default=24, help="vertices per ring")
    q.set_defaults(func=phantom_command)


# -- vistad sim phantom ------------------------------------------------------------------------

def phantom_command(args: argparse.Namespace) -> int:
    out = Path(args.output)
    kind = MESH_TYPES.get(out.suffix.lower())
    if kind is None:
        raise InputError(f"{out}: mesh file type {out.suffix!r} not supported; expected one of: {', '.join(MESH_TYPES)}")
    if args.name in TREE_PHANTOMS:  # a vessel tree (#17): marching cubes of the branch tubes
        tree = TREE_PHANTOMS[args.name]
        mesh = tree.mesh()
        _write_bytes_atomic(out, mesh.export(file_type=kind))
        print(f"{out}: tree phantom {tree.name!r} ({tree.description}), {len(tree.junctions)} junctions, {len(tree.ends)} ends, "
              f"{len(mesh.faces)} faces, watertight={mesh.is_watertight}")
        return 0
    phantom = get_phantom(args.name)
    if not (args.step > 0 and args.sides >= 6):
        raise InputError(f"--step {args.step} / --sides {args.sides}: expected a positive step (mm) and at least 6 sides")
    mesh = phantom.mesh(step_mm=args.step, sides=args.sides)
    _write_bytes_atomic(out, mesh.export(file_type=kind))
    print(f"{out}: phantom {phantom.name!r} ({phantom.description}), {phantom.length_mm:.1f} mm path, "
          f"{len(mesh.faces)} faces, watertight={mesh.is_watertight}")
    return 0


# -- vistad sim render -------------------------------------------------------------------------

def render_command(args: argparse.Namespace) -> int:
    if not (args.fps > 0 and args.fps <= 60):
        raise InputError(f"--fps {args.fps}: expected a pulse rate in (0, 60]")
    if not (0.0 <= args.drop < 1.0):
        raise InputError(f"--drop {args.drop}: expected a fraction in [0, 1)")
    if args.frames < 0 or args.stops < 0 or args.speed <= 0 or args.speed_noise < 0:
        raise InputError("--frames/--stops must be >= 0, --speed > 0 and --speed-noise >= 0")
    twin = Twin.load(args.twin)
    phantom = _phantom_for(twin, args.phantom, args.twin)
    projection = default_carm_for(phantom)
    reg_note = ""
    if args.registration:
        reg = load_registration(args.registration)
        if tuple(reg.image_size) != tuple(projection.image_size):
            raise InputError(
                f"{args.registration}: key 'image_size' = {list(reg.image_size)}, expected {list(projection.image_size)} "
                "(the simulated C-arm's image size)"
            )
        pts = twin.centerline_mm[:: max(1, len(twin.centerline_mm) // 400)]
        err = np.linalg.norm(reg.project(pts) - projection.project(pts), axis=1)
        reg_note = f"registration vs true C-arm over the twin: RMS {np.sqrt(np.mean(err**2)):.2f} px, max {err.max():.2f} px"

    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise InputError(f"{out}: output folder is not writable")
    summary = render_sequence(
        phantom, projection, out,
        fps=args.fps, seed=args.seed, drop_rate=args.drop, burst=args.burst, distractor=args.distractor,
        fiducials=args.fiducials, max_frames=args.frames, png=args.png, trajectory=args.trajectory,
        speed_mm_s=args.speed, n_random_stops=args.stops, speed_noise=args.speed_noise,
        provenance={"twin": str(args.twin), "registration": args.registration},
    )
    print(f"{out}: {summary['frames_fired']} frames fired, {summary['frames_delivered']} delivered, "
          f"{summary['frames_dropped']} dropped; dose {summary['dose_mgy']:.3f} mGy, beam-on {summary['xray_on_time_s']:.1f} s; "
          f"render p50 {summary['render_ms']['p50']:.1f} ms")
    if reg_note:
        print(reg_note)
    return 0


def render_sequence(phantom: Phantom, projection, out: Path, *, fps: float = 15.0, seed: int = 0, drop_rate: float = 0.0,
                    burst: bool = False, distractor: bool = False, fiducials: bool = False, max_frames: int = 0,
                    png: bool = False, trajectory: str = "forward-back", speed_mm_s: float = 8.0,
                    n_random_stops: int = 0, speed_noise: float = 0.0, provenance: dict | None = None) -> dict[str, Any]:
    """Render a scripted run into ``out`` (see the module doc); returns the summary dict."""
    import cv2

    traj = make_trajectory(trajectory, phantom.length_mm, seed=seed, speed_mm_s=speed_mm_s,
                           n_random_stops=n_random_stops, speed_noise=speed_noise)
    n_frames = int(np.floor(traj.duration_s * fps)) + 1
    if max_frames:
        n_frames = min(n_frames, max_frames)
    fid_mm = default_fiducials_mm(phantom)
    dose_ugy = dose_per_frame_ugy(fps)
    renderer = CArmRenderer(projection, phantom, RenderOptions(
        seed=seed, dose_ugy_per_frame=dose_ugy, fiducials_mm=tuple(map(tuple, fid_mm)) if fiducials else (),
        wire=distractor, blob_distractor=distractor))
    dropper = FrameDropper(drop_rate, burst, seed=seed)
    w, h = projection.image_size

    tmp_video = out / f".video.{os.getpid()}.tmp.avi"
    tmp_truth = out / f".truth.{os.getpid()}.tmp.jsonl"
    tmp_frames = out / f".frames.{os.getpid()}.tmp"
    writer = cv2.VideoWriter(str(tmp_video), cv2.VideoWriter_fourcc(*"MJPG"), float(fps), (int(w), int(h)), isColor=False)
    if not writer.isOpened():
        raise InputError(f"{out}: cannot open a Motion-JPEG video writer for video.avi")
    if png:
        tmp_frames.mkdir(exist_ok=True)
    times: list[float] = []
    delivered = dropped = 0
    try:
        with open(tmp_truth, "w") as tf, progress_bar(n_frames, "sim render", unit="frames") as bar:
            for k in range(n_frames):
                bar.advance()
                t = k / fps
                s = float(traj.s_at(t))
                lost = dropper.dropped()
                line: dict[str, Any]
                if lost:
                    dropped += 1
                    c = phantom.point_at(s)
                    uv = projection.project(c)
                    line = {"frame": k, "video_frame": None, "t": round(t, 6), "s_mm": round(s, 4),
                            "position_mm": [round(float(x), 4) for x in c], "pixel": [round(float(x), 3) for x in uv],
                            "visible": bool(0 <= uv[0] <= w - 1 and 0 <= uv[1] <= h - 1), "dropped": True}
                else:
                    rng = np.random.default_rng(np.random.SeedSequence([int(seed), k]))
                    t_start = time.perf_counter()  # bench timing only, not loop time
                    image, truth = renderer.render(s, t, rng)
                    times.append(time.perf_counter() - t_start)
                    writer.write(image)
                    if png:
                        cv2.imwrite(str(tmp_frames / f"{k:06d}.png"), image)
                    line = {"frame": k, "video_frame": delivered, "t": round(t, 6), **truth, "dropped": False}
                    delivered += 1
                tf.write(json.dumps(line) + "\n")
            tf.flush()
            os.fsync(tf.fileno())
        writer.release()
        os.replace(tmp_video, out / "video.avi")
        os.replace(tmp_truth, out / "truth.jsonl")
        if png:
            _replace_dir(tmp_frames, out / "frames")
    except BaseException:
        writer.release()
        for p in (tmp_video, tmp_truth):
            p.unlink(missing_ok=True)
        shutil.rmtree(tmp_frames, ignore_errors=True)
        raise

    rng_fid = np.random.default_rng(np.random.SeedSequence([int(seed), 0xF1D]))
    uv = projection.project(fid_mm) + rng_fid.normal(0.0, FIDUCIAL_NOISE_PX, (len(fid_mm), 2))
    carm = CArm()
    pitch = carm.sid_mm / projection.K[0, 0]
    write_json_atomic(out / "fiducials.json", fiducials_json([f"F{i + 1}" for i in range(len(fid_mm))], fid_mm, uv,
                                                             projection.image_size, carm.sid_mm, pitch))
    write_json_atomic(out / "true_registration.json", {**projection.to_json(), "provenance": {"phantom": phantom.name, "truth": True}})
    ms = np.array(times) * 1e3 if times else np.zeros(1)
    summary = {
        "phantom": phantom.name,
        "trajectory": trajectory,
        "fps": fps,
        "seed": seed,
        "frames_fired": n_frames,
        "frames_delivered": delivered,
        "frames_dropped": dropped,
        "dose_mgy": round(n_frames * dose_ugy / 1000.0, 6),
        "xray_on_time_s": round(n_frames / fps, 4),
        "duration_s": round(traj.duration_s, 4),
        "render_ms": {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3)},
        "provenance": provenance or {},
    }
    write_json_atomic(out / "summary.json", summary)
    return summary


def _phantom_for(twin: Twin, name: str | None, twin_path: str) -> Phantom:
    """The named phantom, checked against the twin, or the phantom the twin matches best."""
    from scipy.spatial import cKDTree

    pts = twin.centerline_mm[:: max(1, len(twin.centerline_mm) // 300)]

    def mismatch(ph: Phantom) -> float:
        d, _ = cKDTree(ph.sample(0.25)).query(pts)
        return float(d.max())

    if name is not None:
        phantom = get_phantom(name)
        d = mismatch(phantom)
        if d > MATCH_TOLERANCE_MM:
            raise InputError(
                f"{twin_path}: the twin does not match phantom {name!r} (its centreline lies up to {d:.1f} mm from the phantom's); "
                f"expected a twin built from `vistad sim phantom {name}`"
            )
        return phantom
    hinted = twin.provenance.get("phantom") if isinstance(twin.provenance, dict) else None
    if isinstance(hinted, str) and hinted in PHANTOMS:
        return _phantom_for(twin, hinted, twin_path)
    scores = {n: mismatch(p) for n, p in PHANTOMS.items()}
    best = min(scores, key=scores.get)
    if scores[best] > MATCH_TOLERANCE_MM:
        raise InputError(
            f"{twin_path}: the twin matches no phantom (closest {best!r}, up to {scores[best]:.1f} mm away); "
            f"expected a twin built from a `vistad sim phantom` mesh, or pass --phantom"
        )
    return PHANTOMS[best]


def _write_bytes_atomic(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _replace_dir(new: Path, target: Path) -> None:
    """Swap a finished folder into place; the old one (if any) is removed afterwards."""
    old = None
    if target.exists():
        old = target.with_name(f".{target.name}.old.{os.getpid()}")
        os.replace(target, old)
    os.replace(new, target)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
