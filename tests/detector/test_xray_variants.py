"""The second image model (vistad.sim.xray_variants) and both detectors on it (few, small sequences).

The full per-variant table (>= 8 variants x 2 phantoms x 400 frames, held-out seeds) is
``bench/detector_shift.py``; these tests check the image model itself and run each detector on a
short sequence of a few variants with seeds the bench does not report.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.detectors.blob import BlobDetector
from vistad.plugins.localizers.milestone import MilestoneLocalizer
from vistad.protocols import PluginContext
from vistad.sim.xray_variants import RANDOMISATION, SHAPES, VARIANTS, VariantParams, make_sequence, randomised, robot_attenuation


def _ctx(setup) -> PluginContext:
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, twin=setup.twin, projection=setup.registration)


def test_at_least_eight_variants_and_the_randomisation_covers_them():
    assert len(VARIANTS) >= 8
    for v in VARIANTS.values():
        for key, r in v.ranges.items():
            full = RANDOMISATION[key]
            vals = r if isinstance(r, list) else (list(r) if isinstance(r, tuple) else [r])
            for x in vals:
                if isinstance(full, list):
                    assert x in full or (isinstance(x, (int, float)) and not isinstance(x, bool) and min(full) <= x <= max(full)), (v.name, key, x)
                else:
                    assert full[0] <= x <= full[1], (v.name, key, x)
    rng = np.random.default_rng(0)
    drawn = [randomised(rng) for _ in range(200)]
    assert {p.shape for p in drawn} == set(SHAPES)
    assert min(p.scale for p in drawn) < 0.6 and max(p.scale for p in drawn) > 1.9
    assert min(p.contrast for p in drawn) < 0.2  # down to a quarter of the bench's 0.6


@pytest.mark.parametrize("shape", SHAPES)
def test_silhouettes_differ(shape):
    a, b = np.meshgrid(np.linspace(-15, 15, 61), np.linspace(-6, 6, 25))
    t = robot_attenuation(shape, a, b, 12.5, 4.5, 5.0, 1.0)
    assert t.max() == pytest.approx(1.0, abs=0.05) and t.min() == 0.0
    prof = t[12]  # along the axis
    if shape == "coil":
        # visible turns: the along-axis profile goes up and down several times
        inside = prof[np.abs(a[12]) < 10]
        assert np.sum(np.abs(np.diff(np.sign(np.diff(inside)))) > 0) >= 6
    if shape == "capsule_caps":
        assert prof[np.argmin(np.abs(a[12] - 11.5))] < 0.5 * prof[30]  # faint (bright) end caps
    if shape == "teardrop":
        assert t[:, 10].sum() > 2 * t[:, 52].sum()  # round head, thin tail


def test_sequences_are_deterministic_and_true_to_the_camera():
    st1, f1 = make_sequence("mixed", "sinusoid", 3, 4)
    st2, f2 = make_sequence("mixed", "sinusoid", 3, 4)
    a, b = list(f1), list(f2)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a, b))
    assert st1.params == st2.params
    for fr in a:
        assert fr.image.dtype == np.uint8 and fr.image.shape == (1024, 1024)
        u, v = fr.pixel
        assert fr.bbox_px[0] - 1 <= u <= fr.bbox_px[2] + 1 and fr.bbox_px[1] - 1 <= v <= fr.bbox_px[3] + 1
        # the robot is darker than its surroundings
        patch = fr.image[int(v) - 2:int(v) + 3, int(u) - 2:int(u) + 3].astype(float)
        ring = fr.image[int(v) - 30:int(v) + 31, int(u) - 30:int(u) + 31].astype(float)
        assert patch.mean() < np.median(ring)
    # the registration is slightly wrong (as a fiducial registration is), the scale is the variant's
    uv_true = st1.camera.project(st1.twin.point_at(50.0))
    uv_reg = st1.registration.project(st1.twin.point_at(50.0))
    assert 0.1 < math.hypot(*(uv_true - uv_reg)) < 2.0
    assert st1.mm_per_px == pytest.approx(0.2 / st1.params.scale, rel=0.05)


def test_scale_changes_the_robot_size_in_pixels():
    small = make_sequence("mixed", "helix", 1, 1, params=VariantParams(shape="ellipse", scale=0.5, tilt_deg=0.0))
    large = make_sequence("mixed", "helix", 1, 1, params=VariantParams(shape="ellipse", scale=2.0, tilt_deg=0.0))
    (fs,), (fl,) = list(small[1]), list(large[1])
    ls = max(fs.bbox_px[2] - fs.bbox_px[0], fs.bbox_px[3] - fs.bbox_px[1])
    ll = max(fl.bbox_px[2] - fl.bbox_px[0], fl.bbox_px[3] - fl.bbox_px[1])
    assert 3.0 < ll / ls < 5.0


def _track(det, setup, frames):
    loc = MilestoneLocalizer(MilestoneLocalizer.Options(), _ctx(setup))
    ok = visible = false = 0
    for fr in frames:
        t = fr.index / 15.0
        cands = det.detect(fr.image, loc.hint(t))
        state = loc.update(fr.index, t, cands)
        chosen = state.detection if state is not None else (cands[0] if cands else None)
        visible += fr.pixel is not None
        if chosen is not None:
            good = fr.pixel is not None and math.hypot(chosen.u_px - fr.pixel[0], chosen.v_px - fr.pixel[1]) * setup.mm_per_px <= 2.0
            ok += good
            false += not good
    return ok, visible, false


@pytest.mark.parametrize("variant", ["ellipse_faint", "coil_large", "touching", "collimator_vignette"])
def test_blob_on_variants(variant):
    setup, frames = make_sequence(variant, "helix", 77, 30)
    p = setup.params
    det = BlobDetector(BlobDetector.Options(robot_length_mm=p.robot_length_mm, robot_diameter_mm=p.robot_diameter_mm), _ctx(setup))
    ok, visible, false = _track(det, setup, frames)
    assert ok >= visible - 1 and false == 0, (variant, ok, visible, false, p)


@pytest.mark.parametrize("variant", ["teardrop_small", "noise_structured"])
def test_yolo_on_variants_without_an_roi(variant):
    pytest.importorskip("onnxruntime")
    from vistad.plugins.detectors.yolo import YoloDetector

    setup, frames = make_sequence(variant, "sinusoid", 78, 20)
    det = YoloDetector(YoloDetector.Options(), _ctx(setup))
    ok, visible, false = _track(det, setup, frames)
    assert ok >= visible - 1 and false == 0, (variant, ok, visible, false, setup.params)


def test_yolo_explains_a_miss_and_the_band_rejects_fiducials():
    pytest.importorskip("onnxruntime")
    from vistad.plugins.detectors.yolo import YoloDetector

    setup, frames = make_sequence("touching", "sinusoid", 79, 2)
    fr = list(frames)[1]
    det = YoloDetector(YoloDetector.Options(warmup=False), _ctx(setup))
    assert det.explain(fr.image, None, fr.pixel).stage == "detected"
    # the fiducial plate is in the field of view but off the vessel: only the band keeps it out
    pts = setup.phantom.sample(1.0)
    fid_mm = np.array([pts[:, 0].mean(), pts[:, 1].min() - 8.0, pts[:, 2].mean()])
    assert not det.band.contains(*setup.registration.project(fid_mm))
    assert det.band.contains(*setup.registration.project(setup.twin.point_at(30.0)))
    assert YoloDetector(YoloDetector.Options(warmup=False, roi_band_mm=0.0), _ctx(setup)).band is None
    # a deliberately impossible floor: the robot is there, the stage is the confidence floor
    strict = YoloDetector(YoloDetector.Options(warmup=False, conf=0.999, hint_conf=0.999), _ctx(setup))
    assert strict.detect(fr.image, None) == []
    rep = strict.explain(fr.image, None, fr.pixel)
    assert rep.stage == "confidence" and rep.detail["score"] < 0.999
    assert rep.crop_box is not None
