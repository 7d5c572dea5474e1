"""Train the robot detector with Ultralytics (offline, on CPU) and export it to ONNX.

:func:`train_detector` builds the network from an architecture definition (the packaged
``robot-yolov8.yaml`` by default; never pretrained weights, nothing is downloaded), trains on a
YOLO dataset (``vistad detector dataset``), copies ``best.pt`` to the requested model path,
exports ONNX beside it (dynamic input size, so the plugin can run 320 px crops and larger full
frames with one file) and writes the training record ``<model>.json``.
"""

from __future__ import annotations

import json
import math
import os
import platform
import shlex
import shutil
import sys
import time
from dataclasses import asdict, dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import structlog

from vistad.detector import MODELS_DIR
from vistad.errors import InputError
from vistad.twin.model import write_json_atomic

log = structlog.get_logger(__name__)

#: The packaged architecture definition (reduced YOLOv8, one class).
DEFAULT_ARCH = MODELS_DIR / "robot-yolov8.yaml"


@dataclass(frozen=True)
class TrainSpec:
    """Ultralytics training settings that vistad fixes or exposes (sizes px, time hours)."""

    epochs: int = 60
    imgsz: int = 320
    batch: int = 16
    seed: int = 0
    threads: int = 2
    model: str = str(DEFAULT_ARCH)
    close_mosaic: int = 10
    patience: int = 100
    time_h: float | None = None
    fliplr: float = 0.5
    flipud: float = 0.5
    degrees: float = 0.0     # rotation inflates axis-aligned boxes: the data has every orientation
    hsv_v: float = 0.4
    mosaic: float = 1.0
    scale: float = 0.5
    warmup_epochs: float = 3.0
    optimizer: str = "auto"               # Ultralytics' "auto" picks AdamW lr 0.002 for short runs
    lr0: float | None = None              # with an explicit optimizer; fine-tune lower (~5e-4)
    # Ultralytics warms the bias learning rate down from 0.1; from trained weights (a .pt) that
    # first step wrecks the calibrated classification bias (cls loss jumps back to its untrained
    # level), so fine-tuning ramps the bias rate up from 0 like every other parameter.
    warmup_bias_lr: float | None = None   # None: 0.1 from an architecture, 0.0 from a .pt


def _check_data(data: Path) -> Path:
    data = Path(data).expanduser().resolve()
    if data.is_dir():
        data = data / "data.yaml"
    if not data.is_file():
        raise InputError(f"{data}: dataset description not found; expected a data.yaml (or its folder) from `vistad detector dataset`")
    text = data.read_text()
    if "path:" not in text or "train:" not in text or "val:" not in text:
        raise InputError(f"{data}: missing 'path', 'train' or 'val'; expected an Ultralytics data.yaml")
    return data


def _output_paths(out: Path) -> tuple[Path, Path, Path]:
    out = Path(out).expanduser().resolve()
    if out.suffix not in (".onnx", ".pt"):
        raise InputError(f"-o {out}: unknown model file type {out.suffix!r}; expected a path ending in .onnx or .pt")
    return out.with_suffix(".pt"), out.with_suffix(".onnx"), out.with_suffix(".json")


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("ultralytics", "torch", "torchvision", "onnx", "onnxslim", "onnxruntime", "numpy", "opencv-python-headless"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            pass
    return out


def _dataset_info(data_yaml: Path) -> dict[str, Any]:
    manifest = data_yaml.parent / "manifest.json"
    if not manifest.is_file():
        return {"data": str(data_yaml)}
    m = json.loads(manifest.read_text())
    return {"data": str(data_yaml), "generator": m.get("generator"), "spec": m.get("spec"), "counts": m.get("counts")}


def train_detector(data: str | Path, out_model: str | Path, spec: TrainSpec, *, workdir: str | Path | None = None,
                   export_onnx: bool = True, verbose: bool = True, command: list[str] | None = None) -> dict[str, Any]:
    """Train, export and record; returns the training record (also written as ``<model>.json``).

    ``workdir`` holds Ultralytics' run folder (default: a ``runs`` folder beside the model).
    """
    if spec.epochs < 1 or spec.imgsz < 32 or spec.imgsz % 32:
        raise InputError(f"--epochs {spec.epochs} / --imgsz {spec.imgsz}: expected epochs >= 1 and imgsz a multiple of 32 (>= 32)")
    if spec.batch < 1:
        raise InputError(f"--batch: {spec.batch} is not allowed; expected an integer >= 1")
    data_yaml = _check_data(Path(data))
    pt_path, onnx_path, record_path = _output_paths(Path(out_model))
    arch = Path(spec.model).expanduser()
    if arch.suffix not in (".yaml", ".yml", ".pt") or not arch.is_file():
        raise InputError(f"--model {spec.model}: not found; expected an architecture .yaml (or a local .pt to fine-tune)")
    run_root = Path(workdir).expanduser().resolve() if workdir else pt_path.parent / "runs"
    run_root.mkdir(parents=True, exist_ok=True)

    from vistad.detector.offline import load_ultralytics

    load_ultralytics(threads=spec.threads, verbose=verbose)
    from ultralytics import YOLO

    t0 = time.perf_counter()
    model = YOLO(str(arch), task="detect")
    n_params = int(sum(p.numel() for p in model.model.parameters()))
    results = model.train(
        data=str(data_yaml), imgsz=spec.imgsz, epochs=spec.epochs, batch=spec.batch, device="cpu", workers=0,
        # pretrained=False would make Ultralytics rebuild a .pt from its architecture (random weights)
        seed=spec.seed, deterministic=True, pretrained=arch.suffix == ".pt", amp=False, plots=False, val=True,
        project=str(run_root), name="train", exist_ok=True, verbose=verbose, close_mosaic=spec.close_mosaic,
        patience=spec.patience, fliplr=spec.fliplr, flipud=spec.flipud, degrees=spec.degrees, hsv_h=0.0,
        hsv_s=0.0, hsv_v=spec.hsv_v, mosaic=spec.mosaic, scale=spec.scale, warmup_epochs=spec.warmup_epochs,
        optimizer=spec.optimizer, **({"lr0": spec.lr0} if spec.lr0 is not None else {}),
        warmup_bias_lr=spec.warmup_bias_lr if spec.warmup_bias_lr is not None else (0.0 if arch.suffix == ".pt" else 0.1),
        **({"time": spec.time_h} if spec.time_h else {}),
    )
    train_s = time.perf_counter() - t0
    trainer = model.trainer
    best = Path(trainer.best) if Path(trainer.best).is_file() else Path(trainer.last)
    metrics = {k: _num(v) for k, v in (getattr(results, "results_dict", None) or {}).items()}
    epochs_done = int(getattr(trainer, "epoch", spec.epochs - 1)) + 1

    pt_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = pt_path.with_name(pt_path.name + ".tmp")
    shutil.copyfile(best, tmp)
    os.replace(tmp, pt_path)
    onnx_info: dict[str, Any] | None = None
    if export_onnx:
        onnx_info = export_onnx_model(pt_path, onnx_path, imgsz=spec.imgsz, verbose=verbose)

    record = {
        "model": pt_path.name,
        "onnx": onnx_path.name if onnx_info else None,
        "command": command if command is not None else [Path(sys.argv[0]).name, *sys.argv[1:]],
        "command_line": shlex.join(command if command is not None else [Path(sys.argv[0]).name, *sys.argv[1:]]),
        "architecture": arch.name,
        "parameters": n_params,
        "train": asdict(spec) | {"model": arch.name},
        "epochs_completed": epochs_done,
        "dataset": _dataset_info(data_yaml),
        "metrics_val_best": metrics,
        "history": _results_csv(Path(trainer.save_dir) / "results.csv"),
        "train_wall_s": round(train_s, 1),
        "onnx_export": onnx_info,
        "versions": _versions(),
        "run_dir": str(trainer.save_dir),
    }
    parent = arch.with_suffix(".json")
    if arch.suffix == ".pt" and parent.is_file():
        # fine-tuned from an earlier vistad model: keep that run's record (minus its history)
        try:
            prev = json.loads(parent.read_text())
            prev.pop("history", None)
            record["init_from"] = prev
        except (OSError, ValueError):
            record["init_from"] = {"model": arch.name, "record": "unreadable"}
    write_json_atomic(record_path, record)
    log.info("detector_trained", model=str(pt_path), onnx=str(onnx_path) if onnx_info else None,
             epochs=epochs_done, wall_s=round(train_s, 1), **{k.split("/")[-1]: v for k, v in metrics.items()})
    return record


def export_onnx_model(pt_path: str | Path, onnx_path: str | Path, *, imgsz: int = 320, verbose: bool = True) -> dict[str, Any]:
    """Export a trained .pt to ONNX (fp32, dynamic H/W, onnxslim-simplified) at ``onnx_path``."""
    from vistad.detector.offline import load_ultralytics

    load_ultralytics(verbose=verbose)
    for pkg in ("onnx", "onnxslim", "onnxruntime"):
        try:
            metadata.version(pkg)
        except metadata.PackageNotFoundError:
            raise InputError(f"{pkg}: not installed; expected the vistad[train] extra (ONNX export needs onnx, onnxslim, onnxruntime)") from None
    from ultralytics import YOLO

    pt_path, onnx_path = Path(pt_path), Path(onnx_path)
    t0 = time.perf_counter()
    f = YOLO(str(pt_path), task="detect").export(format="onnx", imgsz=imgsz, dynamic=True, simplify=True, device="cpu",
                                                   verbose=verbose)
    src = Path(f)  # Ultralytics writes <pt stem>.onnx beside the .pt
    if src.resolve() != onnx_path.resolve():
        tmp = onnx_path.with_name(onnx_path.name + ".tmp")
        shutil.copyfile(src, tmp)
        os.replace(tmp, onnx_path)
    return {"imgsz": imgsz, "dynamic": True, "bytes": onnx_path.stat().st_size, "export_s": round(time.perf_counter() - t0, 2)}


def _results_csv(path: Path) -> list[dict[str, float]]:
    """Per-epoch metrics from Ultralytics' results.csv (epoch, losses, P, R, mAP)."""
    if not path.is_file():
        return []
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines:
        return []
    keys = [k.strip() for k in lines[0].split(",")]
    keep = ("epoch", "train/box_loss", "metrics/precision(B)", "metrics/recall(B)", "metrics/mAP50(B)", "metrics/mAP50-95(B)")
    out = []
    for ln in lines[1:]:
        vals = ln.split(",")
        row = {}
        for k, v in zip(keys, vals):
            if k in keep:
                try:
                    row[k] = _num(float(v))
                except ValueError:
                    pass
        out.append(row)
    return out


def _num(v: Any) -> float | None:
    """A JSON-safe rounded float (None for NaN/inf)."""
    x = float(v)
    return round(x, 5) if math.isfinite(x) else None
