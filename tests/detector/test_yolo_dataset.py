"""The detector's training-set format writer (vistad.detector.dataset), the simulator's scene source (vistad.sim.dataset) and the CLI handler."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from vistad.detector import commands
from vistad.errors import InputError
from vistad.sim.carm import CArmRenderer, RenderOptions
from vistad.detector.dataset import DatasetSpec, yolo_label
from vistad.sim.dataset import (
    TiltedPhantom,
    apply_postfx,
    PostFx,
    carm_view,
    heldout_phantom,
    render_sequence,
    write_dataset,
)
from vistad.sim.phantoms import get_phantom


@pytest.fixture(scope="module")
def ds(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("ds")
    m = write_dataset(out, DatasetSpec(images=30, seed=5, frames_per_scene=5, val_fraction=0.34, crop_min=128, crop_max=512))
    return out, m


def test_layout_and_yaml(ds):
    out, m = ds
    y = (out / "data.yaml").read_text()
    assert f"path: {out.resolve()}" in y and "train: images/train" in y and "val: images/val" in y and "0: robot" in y
    imgs = sorted((out / "images").rglob("*.png"))
    labels = sorted((out / "labels").rglob("*.txt"))
    assert len(imgs) == 30 == len(labels)
    assert m["counts"]["train"] + m["counts"]["val"] == 30 and m["counts"]["val"] >= 5
    for p in imgs:
        im = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        assert im.dtype == np.uint8 and im.ndim == 2 and 128 <= max(im.shape) <= 512
    n_robot = 0
    for p in labels:
        for line in p.read_text().splitlines():
            c, cx, cy, w, h = line.split()
            assert c == "0" and all(0.0 < float(x) < 1.0 for x in (cx, cy, w, h))
            n_robot += 1
    assert n_robot == m["counts"]["train_robot"] + m["counts"]["val_robot"]
    assert 0 < 30 - n_robot < 15  # some negatives, mostly positives


def test_scenes_never_straddle_splits(ds):
    out, m = ds
    split_of: dict[str, set[str]] = {}
    for p in (out / "images").rglob("*.png"):
        split_of.setdefault(p.stem.split("_")[0], set()).add(p.parent.name)
    assert all(len(s) == 1 for s in split_of.values())
    assert {"train", "val"} == set().union(*split_of.values())
    for sc in m["scenes"]:
        assert all(split_of[f["name"].split("_")[0]] == {sc["split"]} for f in sc["frames"])


def test_deterministic(ds, tmp_path):
    out, _ = ds
    m2 = write_dataset(tmp_path / "again", DatasetSpec(images=30, seed=5, frames_per_scene=5, val_fraction=0.34, crop_min=128, crop_max=512))
    a = sorted((out / "images").rglob("*.png"))[3]
    b = tmp_path / "again" / a.relative_to(out)
    assert np.array_equal(cv2.imread(str(a), 0), cv2.imread(str(b), 0))
    assert (out / "labels" / a.parent.name / f"{a.stem}.txt").read_text() == (tmp_path / "again" / "labels" / a.parent.name / f"{a.stem}.txt").read_text()
    assert m2["counts"] == json.loads((out / "manifest.json").read_text())["counts"]


def test_labels_sit_on_the_robot(ds):
    """The labelled box covers the darkest compact structure (the robot) of its crop."""
    out, _ = ds
    checked = 0
    for p in sorted((out / "labels" / "train").glob("*.txt")):
        line = p.read_text().strip()
        if not line:
            continue
        im = cv2.imread(str(out / "images" / "train" / f"{p.stem}.png"), 0).astype(np.float32)
        H, W = im.shape
        _, cx, cy, w, h = map(float, line.split())
        x0, x1 = int((cx - w / 2) * W), int(math.ceil((cx + w / 2) * W))
        y0, y1 = int((cy - h / 2) * H), int(math.ceil((cy + h / 2) * H))
        inside = im[y0:y1, x0:x1]
        ring = im[max(0, y0 - 6) : y1 + 6, max(0, x0 - 6) : x1 + 6]
        # the robot differs from its surroundings (darker, or brighter when inverted)
        assert abs(float(np.median(inside)) - float(np.median(ring))) > 2.0, p.name
        checked += 1
    assert checked >= 10


def test_label_convention():
    # a robot centred on pixel (10, 20) spanning pixel centres 5..15 x 17..23 in a 100 x 50 crop at (0, 0)
    line = yolo_label([10.0, 20.0], [5.0, 17.0, 15.0, 23.0], (0, 0, 100, 50))
    _, cx, cy, w, h = map(float, line.split())
    assert cx * 100 == pytest.approx(10.5) and cy * 50 == pytest.approx(20.5)  # pixel-edge coordinates
    assert w * 100 == pytest.approx(11.0) and h * 50 == pytest.approx(7.0)


def test_tilt_foreshortens():
    ph = get_phantom("straight")
    proj, _ = carm_view(ph, None)
    tp = TiltedPhantom(ph, proj.source_position_mm)
    r = CArmRenderer(proj, tp, RenderOptions(seed=1, noise=False))  # type: ignore[arg-type]
    lengths = []
    for tilt in (0, 30, 60, 90):
        tp.tilt_deg = tilt
        _, truth = r.render(50.0, 0.0, np.random.default_rng(0))
        u0, v0, u1, v1 = truth["bbox_px"]
        lengths.append(max(u1 - u0, v1 - v0))
    assert lengths[0] > lengths[1] > lengths[2] > lengths[3]
    assert lengths[0] > 2.3 * lengths[3]  # 5 x 1.8 mm: end-on is about as long as wide
    tp.tilt_deg = 90.0
    axis = tp.tangent_at(50.0)
    ray = ph.point_at(50.0) - proj.source_position_mm
    assert abs(float(axis @ ray / np.linalg.norm(ray))) == pytest.approx(1.0, abs=1e-9)


def test_postfx_gamma_and_inversion():
    img = np.tile(np.arange(256, dtype=np.uint8), (4, 1))
    rng = np.random.default_rng(0)
    inv = apply_postfx(img, PostFx(invert=True), rng)
    assert inv[0, 0] == 255 and inv[0, 255] == 0
    g = apply_postfx(img, PostFx(gamma=2.0), rng)
    assert g[0, 128] == pytest.approx(255 * (128 / 255) ** 2, abs=1)


def test_heldout_sequence_is_unseen():
    frames = list(render_sequence(45.0, 3))
    assert len(frames) == 3 and all(f.pixel is not None for f in frames)
    assert frames[0].pixel != frames[2].pixel  # the robot moves
    assert heldout_phantom().name not in {"straight", "arc", "helix", "s_bend", "sinusoid", "flow", "loop", "random"}


def test_cli_dataset_and_errors(tmp_path, capsys):
    ap = argparse.ArgumentParser()
    commands.register(ap.add_subparsers())
    a = ap.parse_args(["detector", "dataset", "--out", str(tmp_path / "d"), "--images", "6", "--seed", "2", "--crop-min", "96", "--crop-max", "256"])
    assert a.func(a) == 0
    printed = capsys.readouterr().out
    assert " train (" in printed and " val (" in printed
    assert len(list((tmp_path / "d" / "images").rglob("*.png"))) == 6
    a = ap.parse_args(["detector", "dataset", "--out", str(tmp_path / "e"), "--images", "1"])
    with pytest.raises(InputError, match="--images"):
        a.func(a)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("mine")
    a = ap.parse_args(["detector", "dataset", "--out", str(tmp_path / "junk"), "--images", "4"])
    with pytest.raises(InputError, match="not a vistad dataset"):
        a.func(a)
    assert (tmp_path / "junk" / "x.txt").read_text() == "mine"


def test_tiny_dataset_has_both_splits(tmp_path):
    m = write_dataset(tmp_path / "t", DatasetSpec(images=4, seed=3, crop_min=96, crop_max=256))
    assert m["counts"]["train"] >= 1 and m["counts"]["val"] >= 1
    assert m["counts"]["train"] + m["counts"]["val"] == 4


def test_variant_scenes_join_the_training_data(tmp_path):
    spec = DatasetSpec(images=12, seed=2, frames_per_scene=3, val_fraction=0.34, crop_min=128, crop_max=512, variant_fraction=1.0)
    m = write_dataset(tmp_path / "v", spec)
    assert all(s.get("model") == "xray_variants" for s in m["scenes"])
    assert m["counts"]["train"] + m["counts"]["val"] == 12
    assert m["counts"]["train_robot"] + m["counts"]["val_robot"] >= 8
    shapes = {f["shape"] for s in m["scenes"] for f in s["frames"]}
    assert shapes <= {"ellipse", "teardrop", "coil", "capsule_caps"} and shapes
    with pytest.raises(InputError, match="variant-fraction"):
        write_dataset(tmp_path / "bad", DatasetSpec(images=4, variant_fraction=1.5))


def test_format_writer_and_evaluation_do_not_import_the_simulator():
    import subprocess
    import sys

    code = ("import sys, vistad.detector.dataset, vistad.detector.evaluate, vistad.plugins.detectors.yolo, "
            "vistad.plugins.detectors.blob, vistad.plugins.detectors.explain; "
            "bad = [m for m in sys.modules if m.startswith('vistad.sim')]; assert not bad, bad")
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])
