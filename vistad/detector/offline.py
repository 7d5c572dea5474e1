"""Run Ultralytics fully offline on a small CPU box: environment, font, settings, threads, shim.

Ultralytics reaches for the network in several places (``is_online()`` DNS probes at import,
a HEAD request for ``Arial.ttf`` on every train/val, pip "AutoUpdate" for missing export
packages, telemetry and integrations). :func:`load_ultralytics` closes every one of them before
``ultralytics`` is imported:

* ``YOLO_OFFLINE=1``, ``YOLO_AUTOINSTALL=0``, ``YOLO_VERBOSE`` as asked;
* a project-owned ``YOLO_CONFIG_DIR`` (default ``./.yolo``, gitignored; or
  ``$VISTAD_YOLO_CONFIG_DIR``) holding the settings file and an ``Arial.ttf`` (matplotlib's
  bundled DejaVuSans, copied) so ``check_font`` never downloads; ``MPLCONFIGDIR`` beside it;
* settings ``sync`` and every integration turned off;
* ``ultralytics.utils.torch_utils.NUM_THREADS`` set to the wanted torch thread count (it would
  otherwise force ``cpu_count - 1`` = 1 thread on a 2-core machine, 1.6x slower training).

:func:`install_torchvision_shim` makes the lean install (torch 2.13.0 CPU + torchvision 0.28.0,
whose compiled ops link against CUDA libraries and fail to load) importable: it first tries to
load torchvision's own compiled ops and registers NOTHING if that works (a second registration
aborts the process), otherwise defines ``torchvision::nms``/``qnms`` with a pure-torch greedy NMS.
"""

from __future__ import annotations

import importlib.util
import os
import shutil
from pathlib import Path
from types import ModuleType
from typing import Any

import structlog

from vistad.errors import InputError

log = structlog.get_logger(__name__)

#: Integrations in Ultralytics' settings that could phone home; all switched off.
_INTEGRATIONS = ("clearml", "comet", "dvc", "hub", "mlflow", "neptune", "raytune", "tensorboard", "wandb")

_shim_state: str | None = None  # "native" | "shim" once install_torchvision_shim ran


def default_config_dir() -> Path:
    """The project's Ultralytics config folder: ``$VISTAD_YOLO_CONFIG_DIR`` or ``./.yolo``."""
    env = os.environ.get("VISTAD_YOLO_CONFIG_DIR")
    return Path(env).expanduser().resolve() if env else (Path.cwd() / ".yolo").resolve()


def configure_environment(config_dir: Path | None = None, *, verbose: bool = True) -> Path:
    """Set the offline environment variables and install the font; returns the config dir.

    Must run before ``ultralytics`` is first imported (it reads the variables at import).
    An already set ``YOLO_CONFIG_DIR`` is respected when ``config_dir`` is None.
    """
    if config_dir is None:
        config_dir = Path(os.environ["YOLO_CONFIG_DIR"]) if os.environ.get("YOLO_CONFIG_DIR") else default_config_dir()
    config_dir = Path(config_dir).expanduser().resolve()
    try:
        (config_dir / "Ultralytics").mkdir(parents=True, exist_ok=True)
        (config_dir / "matplotlib").mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise InputError(f"{config_dir}: cannot create the Ultralytics config folder ({e.strerror}); expected a writable folder") from e
    os.environ["YOLO_OFFLINE"] = "1"
    os.environ["YOLO_AUTOINSTALL"] = "0"
    os.environ["YOLO_CONFIG_DIR"] = str(config_dir)
    os.environ["YOLO_VERBOSE"] = "True" if verbose else "False"
    os.environ.setdefault("MPLCONFIGDIR", str(config_dir / "matplotlib"))
    _install_font(config_dir / "Ultralytics")
    return config_dir


def _install_font(folder: Path) -> None:
    """Copy matplotlib's DejaVuSans as Arial.ttf (and Arial.Unicode.ttf) so no font is fetched."""
    spec = importlib.util.find_spec("matplotlib")
    if spec is None or spec.origin is None:
        return  # no matplotlib means no ultralytics either; nothing will look for the font
    src = Path(spec.origin).parent / "mpl-data" / "fonts" / "ttf" / "DejaVuSans.ttf"
    if not src.is_file():
        log.warning("yolo_font_missing", path=str(src))
        return
    for name in ("Arial.ttf", "Arial.Unicode.ttf"):
        dst = folder / name
        if not dst.exists():
            tmp = dst.with_suffix(".tmp")
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)


def install_torchvision_shim() -> str:
    """Make ``import torchvision`` work on the lean install; returns "native" or "shim".

    Idempotent. Registers nothing when torchvision's compiled ops load (the clean install).
    """
    global _shim_state
    if _shim_state is not None:
        return _shim_state
    import torch

    spec = importlib.util.find_spec("torchvision")
    if spec is None or spec.origin is None:
        raise InputError("torchvision: not installed; expected the vistad[train] extra (torch, torchvision, ultralytics)")
    pkg = Path(spec.origin).parent
    libs = sorted(p for p in pkg.glob("_C*") if p.suffix in (".so", ".pyd"))
    for lib in libs:
        try:
            torch.ops.load_library(str(lib))
        except (OSError, RuntimeError):
            continue
        if _has_native_nms(torch):
            _shim_state = "native"
            return _shim_state
    _register_nms_ops(torch)
    import torchvision.extension as tv_ext

    # torchvision's box ops assert the compiled library loaded; our ops stand in for it.
    tv_ext._has_ops = lambda: True
    _shim_state = "shim"
    log.info("torchvision_shim_installed", reason="compiled ops failed to load", tried=[p.name for p in libs])
    return _shim_state


def _has_native_nms(torch: Any) -> bool:
    try:
        torch.ops.torchvision.nms  # noqa: B018 - resolving the op is the test
    except (AttributeError, RuntimeError):
        return False
    return True


def greedy_nms(dets: Any, scores: Any, iou_threshold: float) -> Any:
    """Pure-torch greedy NMS with torchvision's semantics: kept indices, by descending score.

    ``dets`` is (N, 4) x1, y1, x2, y2; a box is dropped when its IoU with a kept box exceeds
    ``iou_threshold``.
    """
    import torch

    if dets.numel() == 0:
        return torch.empty((0,), dtype=torch.int64, device=dets.device)
    boxes = dets.float()
    order = torch.argsort(scores.float(), descending=True)
    boxes = boxes[order]
    x1, y1, x2, y2 = boxes.unbind(1)
    areas = (x2 - x1).clamp(min=0) * (y2 - y1).clamp(min=0)
    alive = torch.ones(boxes.shape[0], dtype=torch.bool, device=dets.device)
    keep = []
    for i in range(boxes.shape[0]):
        if not bool(alive[i]):
            continue
        keep.append(i)
        xx1 = torch.maximum(x1[i], x1[i + 1 :])
        yy1 = torch.maximum(y1[i], y1[i + 1 :])
        xx2 = torch.minimum(x2[i], x2[i + 1 :])
        yy2 = torch.minimum(y2[i], y2[i + 1 :])
        inter = (xx2 - xx1).clamp(min=0) * (yy2 - yy1).clamp(min=0)
        iou = inter / (areas[i] + areas[i + 1 :] - inter).clamp(min=1e-12)
        alive[i + 1 :] &= iou <= iou_threshold
    return order[torch.tensor(keep, dtype=torch.int64, device=dets.device)]


_shim_lib: Any = None  # keeps the torch.library.Library alive (dropping it unregisters the ops)


def _register_nms_ops(torch: Any) -> None:
    global _shim_lib
    lib = torch.library.Library("torchvision", "DEF")
    lib.define("nms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.define("qnms(Tensor dets, Tensor scores, float iou_threshold) -> Tensor")
    lib.impl("nms", greedy_nms, "CPU")
    lib.impl("qnms", lambda d, s, t: greedy_nms(d.dequantize(), s.dequantize(), t), "CPU")
    _shim_lib = lib


def load_ultralytics(*, threads: int = 2, config_dir: Path | None = None, verbose: bool = True) -> ModuleType:
    """Import ``ultralytics`` offline, with ``threads`` torch threads; returns the module.

    Raises InputError when the training extra is missing.
    """
    if threads < 1:
        raise InputError(f"threads: {threads} is not allowed; expected an integer >= 1")
    configure_environment(config_dir, verbose=verbose)
    for pkg in ("torch", "torchvision", "ultralytics"):
        if importlib.util.find_spec(pkg) is None:
            raise InputError(f"{pkg}: not installed; expected the vistad[train] extra (pip install 'vistad[train]')")
    import torch

    install_torchvision_shim()
    torch.set_num_threads(threads)
    import ultralytics
    import ultralytics.utils as uu
    import ultralytics.utils.torch_utils as tu

    # select_device() calls torch.set_num_threads(NUM_THREADS) for every trainer/predictor.
    tu.NUM_THREADS = threads
    uu.NUM_THREADS = threads
    updates: dict[str, Any] = {"sync": False}
    for key in _INTEGRATIONS:
        if key in uu.SETTINGS:
            updates[key] = False
    if any(uu.SETTINGS.get(k) != v for k, v in updates.items()):
        uu.SETTINGS.update(updates)
    return ultralytics
