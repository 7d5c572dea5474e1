"""The ``yolo`` detector plugin on the shipped ONNX model (onnxruntime; no torch needed)."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("onnxruntime", reason="the yolo plugin's default backend needs onnxruntime")

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.errors import InputError
from vistad.plugins.detectors.yolo import PACKAGED_MODEL, YoloDetector
from vistad.protocols import Detector, PluginContext
from vistad.sim.dataset import heldout_roi_px, render_sequence
from vistad.types import SearchHint

REPO = Path(__file__).resolve().parents[2]


def _ctx(roi=None) -> PluginContext:
    faults: list = []
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=faults.append, roi_px=roi)


@pytest.fixture(scope="module")
def det() -> YoloDetector:
    return YoloDetector(YoloDetector.Options(), _ctx())


@pytest.fixture(scope="module")
def frames() -> list:
    return list(render_sequence(0.0, 3)) + list(render_sequence(60.0, 2))


def test_packaged_model_ships_with_record():
    assert PACKAGED_MODEL.is_file()
    assert PACKAGED_MODEL.stat().st_size < 8_000_000  # the repo stays lean
    rec = json.loads(PACKAGED_MODEL.with_suffix(".json").read_text())
    assert rec["onnx"] == PACKAGED_MODEL.name
    assert rec["epochs_completed"] >= 10
    assert rec["dataset"]["spec"]["seed"] is not None
    # val mAP is on the deliberately hard randomised val split (tiny, faint, occluded, inverted robots)
    assert rec["metrics_val_best"]["metrics/mAP50(B)"] > 0.6
    assert "detector train" in rec["command_line"]


def test_protocol_and_names(det):
    assert isinstance(det, Detector)
    assert YoloDetector.name == "yolo" and YoloDetector.kind == "detector"
    assert det.options.threads == 2


def test_full_frame_finds_robot(det, frames):
    for fr in frames:
        out = det.detect(fr.image, None)
        assert out, "no candidate"
        top = out[0]
        assert math.hypot(top.u_px - fr.pixel[0], top.v_px - fr.pixel[1]) < 4.0
        assert det.options.conf <= top.confidence <= 1.0
        assert [d.confidence for d in out] == sorted((d.confidence for d in out), reverse=True)
        u0, v0, u1, v1 = top.bbox_px
        assert u0 < top.u_px < u1 and v0 < top.v_px < v1


def test_crop_path_is_native_scale_and_accurate(det, frames):
    before = det.stats["crop_searches"]
    errs = []
    for fr in frames:
        hint = SearchHint(fr.pixel[0] + 7.0, fr.pixel[1] - 5.0, 30.0)
        out = det.detect(fr.image, hint)
        errs.append(math.hypot(out[0].u_px - fr.pixel[0], out[0].v_px - fr.pixel[1]))
    assert det.stats["crop_searches"] - before == len(frames)
    assert max(errs) < 2.5 and float(np.mean(errs)) < 1.5


def test_gate_and_fallback(frames):
    fr = frames[0]
    far = SearchHint(fr.pixel[0] + 400.0 if fr.pixel[0] < 500 else fr.pixel[0] - 400.0, fr.pixel[1], 20.0)
    d = YoloDetector(YoloDetector.Options(fallback_full=False, warmup=False), _ctx())
    assert d.detect(fr.image, far) == []  # the crop holds no robot and nothing is searched further
    d2 = YoloDetector(YoloDetector.Options(warmup=False), _ctx())
    out = d2.detect(fr.image, far)  # falls back to the full frame
    assert d2.stats["fallbacks"] == 1
    assert math.hypot(out[0].u_px - fr.pixel[0], out[0].v_px - fr.pixel[1]) < 4.0
    # a stale hint (the robot was lost): its crop is searched first at `conf`, without the gate
    stale = SearchHint(far.u_px, far.v_px, 20.0, fresh=False)
    d2.detect(fr.image, stale)
    assert d2.stats["crop_searches"] == 1 and d2.stats["line_searches"] == 1


def test_roi_excludes_candidates(frames):
    fr = frames[0]
    u, v = fr.pixel
    inside = YoloDetector(YoloDetector.Options(warmup=False), _ctx((u - 100, v - 100, u + 100, v + 100)))
    out = inside.detect(fr.image, None)
    assert out and math.hypot(out[0].u_px - u, out[0].v_px - v) < 4.0
    for d in out:
        assert u - 100 <= d.u_px <= u + 100 and v - 100 <= d.v_px <= v + 100
    outside = YoloDetector(YoloDetector.Options(warmup=False), _ctx((u + 60, 0, 1023, 1023)))
    assert all(d.u_px >= u + 60 for d in outside.detect(fr.image, None))
    assert all(d.u_px >= u + 60 for d in outside.detect(fr.image, SearchHint(u, v, 30.0)))


def test_no_robot_no_candidate():
    fr = next(iter(render_sequence(0.0, 1)))
    d = YoloDetector(YoloDetector.Options(warmup=False), _ctx(heldout_roi_px()))
    blank = fr.image.copy()
    u, v = (int(round(x)) for x in fr.pixel)
    blank[v - 20 : v + 21, u - 20 : u + 21] = fr.image[v - 20 : v + 21, u + 60 : u + 101]  # paint background over it
    assert np.abs(blank.astype(int) - fr.image.astype(int)).max() > 50  # the robot really is gone
    out = d.detect(blank, None)
    assert all(math.hypot(c.u_px - u, c.v_px - v) > 6 for c in out)
    assert all(c.confidence < 0.5 for c in out)
    assert d.detect(fr.image, None)[0].confidence > 0.5  # and the same frame with it is found


def test_bad_input_and_options(det, tmp_path):
    with pytest.raises(ValueError, match="uint8"):
        det.detect(np.zeros((64, 64), np.float32), None)
    with pytest.raises(ValueError, match="2-D"):
        det.detect(np.zeros((64, 64, 3), np.uint8), None)
    with pytest.raises(ValueError, match="multiple of 32"):
        YoloDetector.Options(crop_px=300)
    with pytest.raises(InputError, match="not found"):
        YoloDetector(YoloDetector.Options(model=str(tmp_path / "none.onnx")), _ctx())
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(InputError, match="cannot be loaded"):
        YoloDetector(YoloDetector.Options(model=str(bad)), _ctx())
    with pytest.raises(InputError, match="expected an .onnx"):
        YoloDetector(YoloDetector.Options(model=str(PACKAGED_MODEL.with_suffix(".json"))), _ctx())
    with pytest.raises(InputError, match="roi_px"):
        YoloDetector(YoloDetector.Options(), _ctx((10, 10, 5, 5)))


def test_small_and_odd_images(det, frames):
    fr = frames[0]
    u, v = (int(round(x)) for x in fr.pixel)
    sub = np.ascontiguousarray(fr.image[v - 70 : v + 53, u - 41 : u + 90])  # 123 x 131, not a multiple of 32
    out = det.detect(sub, SearchHint(41.0, 70.0, 20.0))
    assert out and math.hypot(out[0].u_px - 41 - (fr.pixel[0] - u), out[0].v_px - 70 - (fr.pixel[1] - v)) < 3.0
    out = det.detect(sub, None)
    assert out and math.hypot(out[0].u_px - 41 - (fr.pixel[0] - u), out[0].v_px - 70 - (fr.pixel[1] - v)) < 3.0


def test_daemon_backend_imports_no_torch():
    code = (
        "import sys, numpy as np\n"
        "from vistad.plugins.detectors.yolo import YoloDetector\n"
        "from vistad.protocols import PluginContext\n"
        "from vistad.bus import Bus\n"
        "from vistad.clock import ManualClock\n"
        "d = YoloDetector(YoloDetector.Options(), PluginContext(clock=ManualClock(), bus=Bus(), report_fault=print))\n"
        "d.detect(np.zeros((256, 256), np.uint8), None)\n"
        "print('torch' in sys.modules, 'ultralytics' in sys.modules)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "False False"


def test_ultralytics_backend_matches_onnx(frames):
    pytest.importorskip("ultralytics", reason="the ultralytics backend needs the vistad[train] extra")
    pytest.importorskip("torch", reason="the ultralytics backend needs torch")
    pt = PACKAGED_MODEL.with_suffix(".pt")
    if not pt.is_file():
        pytest.skip("no .pt shipped beside the ONNX model")
    ul = YoloDetector(YoloDetector.Options(backend="ultralytics", model=str(pt), warmup=False), _ctx())
    ort_ = YoloDetector(YoloDetector.Options(warmup=False), _ctx())
    for fr in frames[:2]:
        hint = SearchHint(fr.pixel[0], fr.pixel[1], 30.0)
        a, b = ul.detect(fr.image, hint)[0], ort_.detect(fr.image, hint)[0]
        assert math.hypot(a.u_px - b.u_px, a.v_px - b.v_px) < 0.3
        assert abs(a.confidence - b.confidence) < 0.03


def test_hint_gate_has_its_own_threshold(frames):
    fr = frames[0]
    d = YoloDetector(YoloDetector.Options(conf=0.999, hint_conf=0.001, fallback_full=False, warmup=False), _ctx())
    assert d.detect(fr.image, None) == []  # nothing clears 0.999 in a full search
    out = d.detect(fr.image, SearchHint(fr.pixel[0], fr.pixel[1], 30.0))
    assert out and math.hypot(out[0].u_px - fr.pixel[0], out[0].v_px - fr.pixel[1]) < 3.0
    assert all(math.hypot(c.u_px - fr.pixel[0], c.v_px - fr.pixel[1]) <= 30.0 + d.options.hint_margin_px for c in out)


def test_exposure_flattened_retry_finds_a_robot_at_a_collimator_edge():
    """A robot on the bright side of a collimator edge, straddling it: the raw crop scores
    nothing above the floor; the default retries the crop with the exposure flattened and finds
    it within a pixel or so; ``exposure = "raw"`` (the former behaviour) does not."""
    from tests.perception.synth import Robot, Scene, render

    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None)
    ang = 80.0
    n = (math.cos(math.radians(ang)), math.sin(math.radians(ang)))
    r = Robot(256 + 3.0 * n[0], 256 + 3.0 * n[1], angle_deg=ang - 90, contrast=0.45)
    img = render(Scene(size=(512, 512), robots=[r], edge=(256.0, 256.0, ang, 0.8), background=100.0, noise_sigma=3.0), seed=1)
    hint = SearchHint(r.u + 3.0, r.v - 2.0, 20.0)
    raw = YoloDetector(YoloDetector.Options(exposure="raw", warmup=False), ctx)
    assert raw.detect(img, hint) == []
    det = YoloDetector(YoloDetector.Options(warmup=False), ctx)
    found = det.detect(img, hint)
    assert found and math.hypot(found[0].u_px - r.u, found[0].v_px - r.v) < 2.0
    assert det.stats["flattened_retries"] >= 1
    # a frame the raw network handles is not retried (one inference per search)
    plain = render(Scene(size=(512, 512), robots=[Robot(200.0, 300.0, 20.0)], background=150.0, noise_sigma=3.0), seed=2)
    det2 = YoloDetector(YoloDetector.Options(warmup=False), ctx)
    assert det2.detect(plain, SearchHint(201.0, 299.0, 20.0))
    assert det2.stats["flattened_retries"] == 0
