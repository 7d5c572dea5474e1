"""The YOLO training-set format: labelled frames in, an Ultralytics dataset folder out.

Nothing here knows how the frames were made (the simulated C-arm, the second image model, or a
lab's own annotated recordings): a *frame source* yields :class:`LabelledFrame` objects and keeps
a list of per-scene metadata; :func:`write_dataset` crops, labels and writes them::

    DIR/images/{train,val}/*.png   8-bit grayscale crops (radiopaque dark, or inverted)
    DIR/labels/{train,val}/*.txt   "0 cx cy w h" (normalised), one line per visible robot
    DIR/data.yaml                  absolute ``path:``, one class "robot"
    DIR/manifest.json              spec, counts and the metadata of every scene

Crops have a random size and aspect (``crop_min``-``crop_max`` px) and contain the whole robot
or none of it; larger crops are downscaled to ``max_side``. Every file is written atomically.
The simulator's frame source is :func:`vistad.sim.dataset.labelled_frames` (imported only by
``vistad detector dataset``, lazily: nothing outside the simulator imports it).
"""

from __future__ import annotations

import json
import math
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Protocol

import cv2
import numpy as np
import structlog

from vistad.errors import InputError

log = structlog.get_logger(__name__)


@dataclass(frozen=True)
class DatasetSpec:
    """What ``vistad detector dataset`` writes. Sizes in px."""

    images: int = 600
    seed: int = 0
    frames_per_scene: int = 6
    val_fraction: float = 0.15
    negative_fraction: float = 0.1      # crops (or frames) without the robot
    image_size: int = 1024              # rendered frame (square)
    crop_min: int = 216
    crop_max: int = 1024
    max_side: int | None = None         # downscale stored crops whose long side exceeds this
    variant_fraction: float = 0.0       # scenes drawn from the second image model (sim/xray_variants)

    def check(self) -> None:
        if self.images < 2:
            raise InputError(f"--images: {self.images} is too few; expected at least 2 (one train and one val image)")
        if not (0.0 < self.val_fraction < 1.0):
            raise InputError(f"val_fraction: {self.val_fraction} is not allowed; expected a number in (0, 1)")
        if not (32 <= self.crop_min <= self.crop_max <= self.image_size):
            raise InputError(f"crop sizes: min {self.crop_min}, max {self.crop_max}; expected 32 <= min <= max <= image size {self.image_size}")
        if not (0.0 <= self.variant_fraction <= 1.0):
            raise InputError(f"--variant-fraction: {self.variant_fraction} is not allowed; expected a number in [0, 1]")


@dataclass
class LabelledFrame:
    """One rendered (or recorded) frame and its label, image pixels (pixel centres at integers).

    ``bbox_px`` is the robot's inclusive pixel-centre extent and ``pixel`` its true centre, both
    None without a robot; ``want_robot`` False asks for a crop that excludes it (a negative).
    ``scene`` is the scene's metadata dict (the writer appends the frame's entry to its
    ``frames``); ``rng`` draws the crop, so the dataset stays deterministic in the source's seed.
    """

    image: np.ndarray
    pixel: tuple[float, float] | None
    bbox_px: tuple[float, float, float, float] | None
    want_robot: bool
    split: str
    name: str
    scene: dict[str, Any]
    rng: np.random.Generator
    meta: dict[str, Any] = field(default_factory=dict)


class FrameSource(Protocol):
    """Yields labelled frames until the writer stops asking; ``scenes`` lists every scene made."""

    scenes: list[dict[str, Any]]
    generator: str

    def __iter__(self) -> Iterator[LabelledFrame]: ...


def crop_box(rng: np.random.Generator, W: int, H: int, spec: DatasetSpec, bbox: Any, want_robot: bool) -> tuple[int, int, int, int] | None:
    """A random crop (x0, y0, x1, y1) holding the whole robot bbox (want_robot) or none of it."""
    for _ in range(50):
        side = math.exp(rng.uniform(math.log(spec.crop_min), math.log(spec.crop_max)))
        aspect = math.exp(rng.uniform(-0.3, 0.3)) if rng.random() < 0.4 else 1.0
        cw, ch = int(min(W, side * math.sqrt(aspect))), int(min(H, side / math.sqrt(aspect)))
        if want_robot and bbox is not None:
            u0, v0, u1, v1 = bbox
            m = 4
            lo_x, hi_x = max(0, int(math.ceil(u1 + m - cw))), min(W - cw, int(math.floor(u0 - m)))
            lo_y, hi_y = max(0, int(math.ceil(v1 + m - ch))), min(H - ch, int(math.floor(v0 - m)))
            if lo_x > hi_x or lo_y > hi_y:
                continue
            x0, y0 = int(rng.integers(lo_x, hi_x + 1)), int(rng.integers(lo_y, hi_y + 1))
        else:
            x0, y0 = int(rng.integers(0, W - cw + 1)), int(rng.integers(0, H - ch + 1))
            if bbox is not None:
                u0, v0, u1, v1 = bbox
                if not (u1 + 3 < x0 or u0 - 3 > x0 + cw or v1 + 3 < y0 or v0 - 3 > y0 + ch):
                    continue
        return x0, y0, x0 + cw, y0 + ch
    return None


def yolo_label(pixel: Any, bbox: Any, crop: tuple[int, int, int, int]) -> str:
    """The YOLO label line of a robot in a crop.

    Ultralytics boxes are in pixel-EDGE coordinates (pixel k spans [k, k+1)); vistad's image
    frame puts pixel centres at integers. The box is centred on the true projected robot centre
    (``pixel``, pixel-centre coordinates, so +0.5) rather than on the quantised half-contrast
    outline, and spans that outline (inclusive pixel-centre extent ``bbox``, so +1).
    """
    x0, y0, x1, y1 = crop
    cw, ch = x1 - x0, y1 - y0
    u0, v0, u1, v1 = bbox
    cx, cy = float(pixel[0]) + 0.5 - x0, float(pixel[1]) + 0.5 - y0
    bw, bh = u1 - u0 + 1.0, v1 - v0 + 1.0
    return f"0 {cx / cw:.6f} {cy / ch:.6f} {bw / cw:.6f} {bh / ch:.6f}\n"


def prepare_folder(out_dir: str | Path) -> Path:
    """A new or emptied dataset folder (refuses a non-empty folder that is not a vistad dataset)."""
    out = Path(out_dir).expanduser().resolve()
    if out.exists() and any(out.iterdir()):
        if not (out / "manifest.json").exists():
            raise InputError(f"{out}: folder exists, is not empty and is not a vistad dataset; expected a new or empty folder")
        for split in ("train", "val"):
            for sub in ("images", "labels"):
                for f in (out / sub / split).glob("*"):
                    f.unlink()
        for f in (out / "labels").glob("*.cache"):
            f.unlink()
    for split in ("train", "val"):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        (out / "labels" / split).mkdir(parents=True, exist_ok=True)
    return out


def write_dataset(out_dir: str | Path, spec: DatasetSpec, source: FrameSource,
                  progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Write ``spec.images`` labelled crops from ``source`` into ``out_dir``; returns the manifest."""
    spec.check()
    out = prepare_folder(out_dir)
    counts = {"train": 0, "val": 0, "train_robot": 0, "val_robot": 0}
    written = 0
    t0 = time.perf_counter()
    frames: Iterable[LabelledFrame] = source
    for fr in frames:
        if written >= spec.images:
            break
        img = fr.image
        want_robot = fr.want_robot and fr.bbox_px is not None
        box = crop_box(fr.rng, img.shape[1], img.shape[0], spec, fr.bbox_px, want_robot)
        if box is None:
            continue
        x0, y0, x1, y1 = box
        crop = img[y0:y1, x0:x1]
        label = yolo_label(fr.pixel, fr.bbox_px, box) if want_robot else ""
        scale = 1.0
        if spec.max_side and max(crop.shape) > spec.max_side:
            scale = spec.max_side / max(crop.shape)
            crop = cv2.resize(crop, (max(1, round(crop.shape[1] * scale)), max(1, round(crop.shape[0] * scale))),
                              interpolation=cv2.INTER_AREA)
        _write_png(out / "images" / fr.split / f"{fr.name}.png", crop)
        _write_text(out / "labels" / fr.split / f"{fr.name}.txt", label)
        counts[fr.split] += 1
        counts[f"{fr.split}_robot"] += int(bool(label))
        written += 1
        fr.scene.setdefault("frames", []).append({"name": fr.name, **fr.meta, "robot": bool(label), "crop": [x0, y0, x1, y1],
                                                  "scale": round(scale, 4)})
        if progress:
            progress(written, spec.images)
    data_yaml = (f"# vistad robot detector dataset (seed {spec.seed}); written by `vistad detector dataset`\n"
                 f"path: {out}\ntrain: images/train\nval: images/val\nnames:\n  0: robot\n")
    _write_text(out / "data.yaml", data_yaml)
    manifest = {"generator": source.generator, "spec": asdict(spec), "counts": counts, "scenes_total": len(source.scenes),
                "render_s": round(time.perf_counter() - t0, 2), "scenes": source.scenes}
    _write_text(out / "manifest.json", json.dumps(manifest, indent=1, allow_nan=False))
    log.info("dataset_written", out=str(out), **counts)
    return manifest


def _write_png(path: Path, img: np.ndarray) -> None:
    tmp = path.with_name(path.name + ".tmp.png")
    if not cv2.imwrite(str(tmp), img):
        raise InputError(f"{path}: cannot write the image; expected a writable dataset folder")
    os.replace(tmp, path)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


__all__ = ["DatasetSpec", "FrameSource", "LabelledFrame", "crop_box", "prepare_folder", "write_dataset", "yolo_label"]
