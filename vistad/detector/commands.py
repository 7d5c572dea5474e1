"""``vistad detector ...``: render a training set from the simulator, train and export.

``vistad detector dataset --out DIR --images N`` writes an Ultralytics YOLO dataset;
``vistad detector train DATA --epochs E --imgsz S -o MODEL`` trains offline on CPU and exports
ONNX beside MODEL with a training record ``MODEL.json``. The ``dataset`` handler imports the
simulator lazily (it is the simulator's own tool, like ``vistad sim ...``).
"""

from __future__ import annotations

import argparse
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser("detector", help="robot detector tools: render a training set, train and export")
    sub = p.add_subparsers(dest="detector_command", metavar="DETECTOR_COMMAND")
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    d = sub.add_parser("dataset", help="render labelled frames from the simulated C-arm (YOLO layout)")
    d.add_argument("--out", required=True, type=Path, help="dataset folder (new or a previous vistad dataset)")
    d.add_argument("--images", required=True, type=int, help="number of images to write")
    d.add_argument("--seed", type=int, default=0, help="random seed (the dataset is deterministic in it)")
    d.add_argument("--frames-per-scene", type=int, default=6, help="frames rendered per random scene (one split per scene)")
    d.add_argument("--val-fraction", type=float, default=0.15, help="fraction of scenes used for validation")
    d.add_argument("--image-size", type=int, default=1024, help="rendered frame size (px, square)")
    d.add_argument("--crop-min", type=int, default=216, help="smallest crop side (px)")
    d.add_argument("--crop-max", type=int, default=None, help="largest crop side (px, default: the frame size)")
    d.add_argument("--max-side", type=int, default=None, help="downscale stored crops larger than this (px)")
    d.add_argument("--variant-fraction", type=float, default=0.0,
                   help="fraction of scenes from the second image model (sim/xray_variants: other silhouettes, noise, collimator)")
    d.set_defaults(func=cmd_dataset)

    t = sub.add_parser("train", help="train the YOLO robot detector offline on CPU and export ONNX")
    t.add_argument("data", type=Path, help="data.yaml (or its folder) from `vistad detector dataset`")
    t.add_argument("--epochs", type=int, required=True, help="training epochs (~60 for a usable model)")
    t.add_argument("--imgsz", type=int, default=320, help="training image size (px, multiple of 32)")
    t.add_argument("-o", "--output", type=Path, required=True, help="model path (.onnx or .pt; both are written, plus .json)")
    t.add_argument("--batch", type=int, default=16, help="batch size")
    t.add_argument("--seed", type=int, default=0, help="training seed")
    t.add_argument("--threads", type=int, default=2, help="torch threads")
    t.add_argument("--model", default=None, help="architecture .yaml (default: the packaged robot-yolov8.yaml) or a .pt to fine-tune")
    t.add_argument("--close-mosaic", type=int, default=10, help="last epochs trained without mosaic augmentation")
    t.add_argument("--warmup-epochs", type=float, default=3.0, help="learning-rate warm-up epochs")
    t.add_argument("--optimizer", default="auto", help="Ultralytics optimizer (auto, AdamW, SGD, ...)")
    t.add_argument("--lr0", type=float, default=None, help="initial learning rate (with an explicit --optimizer)")
    t.add_argument("--time", type=float, default=None, dest="time_h", help="wall-time budget in hours (overrides --epochs)")
    t.add_argument("--workdir", type=Path, default=None, help="Ultralytics run folder (default: runs/ beside the model)")
    t.add_argument("--no-export", action="store_true", help="skip the ONNX export")
    t.add_argument("--quiet", action="store_true", help="less Ultralytics output")
    t.set_defaults(func=cmd_train)


def cmd_dataset(args: argparse.Namespace) -> int:
    from vistad.detector.dataset import DatasetSpec, write_dataset

    # the simulator renders the scenes: imported here, lazily, because this command is the
    # simulator's own tool (nothing outside sim plugins, `vistad sim` and this command imports
    # vistad.sim); the format writer in vistad.detector.dataset does not know the simulator
    from vistad.sim.dataset import SimFrames

    spec = DatasetSpec(images=args.images, seed=args.seed, frames_per_scene=max(1, args.frames_per_scene),
                       val_fraction=args.val_fraction, image_size=args.image_size, crop_min=args.crop_min,
                       crop_max=args.crop_max or args.image_size, max_side=args.max_side, variant_fraction=args.variant_fraction)
    spec.check()
    from vistad.progress import progress_bar

    # a bar on a terminal only: no \r sequences in a log or a pipe
    with progress_bar(spec.images, "detector dataset", unit="images") as bar:
        m = write_dataset(args.out, spec, SimFrames(spec), progress=lambda done, total: bar.update(done, total))
    c = m["counts"]
    print(f"{args.out.resolve()}: {c['train']} train ({c['train_robot']} with the robot), "
          f"{c['val']} val ({c['val_robot']}) from {m['scenes_total']} scenes in {m['render_s']} s")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    from vistad.detector.train import DEFAULT_ARCH, TrainSpec, train_detector

    spec = TrainSpec(epochs=args.epochs, imgsz=args.imgsz, batch=args.batch, seed=args.seed, threads=args.threads,
                     model=str(args.model or DEFAULT_ARCH), close_mosaic=args.close_mosaic, time_h=args.time_h,
                     warmup_epochs=args.warmup_epochs, optimizer=args.optimizer, lr0=args.lr0)
    rec = train_detector(args.data, args.output, spec, workdir=args.workdir, export_onnx=not args.no_export,
                         verbose=not args.quiet, command=_train_command(args))
    m = rec["metrics_val_best"]
    print(f"{rec['model']}: {rec['epochs_completed']} epochs in {rec['train_wall_s']} s; "
          f"val mAP50 {m.get('metrics/mAP50(B)')}, mAP50-95 {m.get('metrics/mAP50-95(B)')}; onnx {rec['onnx']}")
    return 0


def _train_command(args: argparse.Namespace) -> list[str]:
    """The canonical command line that reproduces this training run (for the record)."""
    cmd = ["vistad", "detector", "train", str(args.data), "--epochs", str(args.epochs), "--imgsz", str(args.imgsz),
           "-o", str(args.output), "--batch", str(args.batch), "--seed", str(args.seed), "--threads", str(args.threads),
           "--close-mosaic", str(args.close_mosaic), "--warmup-epochs", str(args.warmup_epochs)]
    if args.model:
        cmd += ["--model", str(args.model)]
    if args.optimizer != "auto":
        cmd += ["--optimizer", args.optimizer]
    if args.lr0 is not None:
        cmd += ["--lr0", str(args.lr0)]
    if args.time_h:
        cmd += ["--time", str(args.time_h)]
    if args.workdir:
        cmd += ["--workdir", str(args.workdir)]
    if args.no_export:
        cmd.append("--no-export")
    return cmd
