"""The ``blob`` detector on synthetic frames with a known sub-pixel truth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.errors import InputError
from vistad.plugins.detectors.blob import BlobDetector
from vistad.types import SearchHint

from .synth import Robot, Scene, render
from .twins import drop_z_projection, make_ctx, straight_twin


def blob(roi_px=None, **opts) -> BlobDetector:
    opts.setdefault("mm_per_px", 0.2)
    return BlobDetector(BlobDetector.Options(**opts), make_ctx(roi_px=roi_px))


def err_px(det, r: Robot) -> float:
    return math.hypot(det.u_px - r.u, det.v_px - r.v)


def angle_diff_deg(a: float, b: float) -> float:
    return abs((a - b + 90.0) % 180.0 - 90.0)


@pytest.mark.parametrize("noise", [0.0, 4.0])
def test_centroid_is_subpixel_on_synthetic_frames(noise):
    det = blob()
    rng = np.random.default_rng(7)
    errors = []
    for k in range(24):
        r = Robot(rng.uniform(60, 450), rng.uniform(60, 450), rng.uniform(-90, 90))
        found = det.detect(render(Scene(robots=[r], noise_sigma=noise, gradient=(0.04, -0.03)), seed=k), None)
        assert len(found) == 1
        d = found[0]
        errors.append(err_px(d, r))
        assert angle_diff_deg(d.angle_deg, r.angle_deg) < 3.0
        assert 1.4 < d.width_px * 0.2 < 2.2
        assert d.bbox_px[0] <= d.u_px <= d.bbox_px[2] and d.bbox_px[1] <= d.v_px <= d.bbox_px[3]
        assert 0.5 < d.confidence <= 1.0
    assert max(errors) < 0.5
    assert float(np.mean(errors)) < 0.2


def test_fiducials_and_wire_are_rejected():
    det = blob()
    clutter = dict(
        fiducials=[(100.0, 100.0, 5.0), (200.0, 120.0, 7.5), (330.0, 90.0, 10.0), (420.3, 300.7, 9.0)],
        wires=[(40.0, 420.0, 470.0, 380.0, 2.0), (60.0, 200.0, 180.0, 480.0, 3.0)],
        noise_sigma=4.0,
    )
    assert det.detect(render(Scene(**clutter), seed=1), None) == []
    r = Robot(300.4, 250.6, 35.0)
    found = det.detect(render(Scene(robots=[r], **clutter), seed=2), None)
    assert len(found) == 1
    assert err_px(found[0], r) < 0.5


def test_flicker_and_gradients_make_no_detections():
    det = blob()
    rng = np.random.default_rng(3)
    r = Robot(256.3, 240.8, -20.0)
    confs = []
    for k in range(12):
        sc = dict(
            gain=float(rng.uniform(0.6, 1.35)),
            offset=float(rng.uniform(-20, 20)),
            gradient=(float(rng.uniform(-0.25, 0.25)), float(rng.uniform(-0.25, 0.25))),
            vignette=float(rng.uniform(0.0, 0.35)),
            noise_sigma=4.0,
        )
        assert det.detect(render(Scene(**sc), seed=k), None) == []
        found = det.detect(render(Scene(robots=[r], **sc), seed=100 + k), None)
        assert len(found) == 1
        assert err_px(found[0], r) < 0.5
        confs.append(found[0].confidence)
    assert float(np.std(confs)) < 0.05


def test_roi_is_honoured():
    det = blob(roi_px=(0, 0, 255, 511))
    inside, outside = Robot(120.2, 300.5, 10.0), Robot(400.0, 300.0, 10.0)
    found = det.detect(render(Scene(robots=[inside, outside], noise_sigma=3.0)), None)
    assert len(found) == 1
    assert err_px(found[0], inside) < 0.5  # full-image coordinates, not ROI-relative
    assert det.detect(render(Scene(robots=[outside], noise_sigma=3.0)), None) == []
    # a hint outside the ROI does not widen the search past it
    assert det.detect(render(Scene(robots=[outside], noise_sigma=3.0)), SearchHint(400.0, 300.0, 20.0)) == []


def test_confidence_orders_candidates():
    det = blob()
    good = Robot(120.0, 130.0, 0.0)
    faint = Robot(350.0, 130.0, 0.0, contrast=0.1)  # its mean relative contrast is below contrast_ref (0.1)
    long_ = Robot(120.0, 380.0, 90.0, length_px=42.0, width_px=12.0)
    found = det.detect(render(Scene(robots=[faint, long_, good], noise_sigma=3.0)), None)
    assert len(found) == 3
    confs = [d.confidence for d in found]
    assert confs == sorted(confs, reverse=True)
    assert err_px(found[0], good) < 0.5
    assert found[0].confidence > found[1].confidence + 0.1
    # nothing above the threshold -> empty list
    assert blob(min_confidence=0.99).detect(render(Scene(robots=[faint, long_], noise_sigma=3.0)), None) == []


def test_hint_window_then_fallback_to_roi():
    det = blob()
    a, b = Robot(100.0, 100.0, 0.0), Robot(400.0, 400.0, 45.0)
    img = render(Scene(robots=[a, b], noise_sigma=3.0))
    found = det.detect(img, SearchHint(102.0, 98.0, 15.0, fresh=True))
    assert len(found) == 1 and err_px(found[0], a) < 0.5
    assert det.stats["window_searches"] == 1 and det.stats["fallbacks"] == 0
    # a window with nothing in it falls back to the whole ROI
    found = det.detect(img, SearchHint(250.0, 250.0, 15.0, fresh=True))
    assert len(found) == 2
    assert det.stats["fallbacks"] == 1
    # a stale hint is ignored: full search
    assert len(det.detect(img, SearchHint(100.0, 100.0, 15.0, fresh=False))) == 2
    assert det.stats["window_searches"] == 2
    # the window result equals the full-frame result for the same robot (same background)
    full = [d for d in det.detect(img, None) if err_px(d, a) < 2][0]
    win = det.detect(img, SearchHint(100.0, 100.0, 15.0))[0]
    assert math.hypot(full.u_px - win.u_px, full.v_px - win.v_px) < 0.05


def test_otsu_method():
    det = blob(method="otsu")
    r = Robot(200.5, 210.25, 60.0)
    assert det.detect(render(Scene(noise_sigma=4.0)), None) == []
    found = det.detect(render(Scene(robots=[r], noise_sigma=4.0)), SearchHint(205.0, 205.0, 20.0))
    assert len(found) == 1 and err_px(found[0], r) < 0.5


def test_bright_robot_option():
    det = blob(dark_robot=False)
    r = Robot(200.0, 200.0, 30.0)
    img = 255 - render(Scene(robots=[r], background=200.0, noise_sigma=3.0))
    found = det.detect(img, None)
    assert len(found) == 1 and err_px(found[0], r) < 0.5
    assert blob().detect(img, None) == []


def test_bad_input_raises_value_error():
    det = blob()
    with pytest.raises(ValueError, match="dtype"):
        det.detect(np.zeros((64, 64), np.float32), None)
    with pytest.raises(ValueError, match="2-D"):
        det.detect(np.zeros((64, 64, 3), np.uint8), None)
    with pytest.raises(ValueError, match="empty"):
        det.detect(np.zeros((0, 64), np.uint8), None)
    with pytest.raises(ValueError, match="numpy"):
        det.detect([[0, 1], [2, 3]], None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="ROI"):
        blob(roi_px=(600, 600, 700, 700)).detect(np.zeros((64, 64), np.uint8), None)


@pytest.mark.parametrize("shape", [(1, 1), (2, 600), (7, 13), (513, 257), (31, 1031)])
def test_odd_sizes_do_not_crash(shape):
    rng = np.random.default_rng(0)
    img = rng.integers(150, 200, size=shape, dtype=np.uint8)
    assert isinstance(blob().detect(img, SearchHint(3.0, 3.0, 50.0)), list)
    assert isinstance(blob().detect(np.asfortranarray(img), None), list)


def test_sizes_in_millimetres_follow_the_registration():
    twin = straight_twin()
    # the straight twin projects to the row v = 60 (the band ROI follows it)
    r = Robot(256.0, 60.0, 0.0)
    img = render(Scene(robots=[r], noise_sigma=3.0))
    at_02 = BlobDetector(BlobDetector.Options(), make_ctx(twin, drop_z_projection(5.0)))
    assert at_02.mm_per_px == pytest.approx(0.2)
    assert len(at_02.detect(img, None)) == 1
    # at 0.1 mm/px the same 25 x 9 px blob is 2.5 x 0.9 mm: half the robot's 1.8 mm diameter,
    # which no tilt or blur gives (the limits come from the configured robot size)
    at_01 = BlobDetector(BlobDetector.Options(), make_ctx(twin, drop_z_projection(10.0, offset_px=(60.0, 60.0))))
    assert at_01.limits_mm["min_width_mm"] == pytest.approx(0.55 * 1.8)
    assert at_01.detect(img, None) == []
    with pytest.raises(InputError, match="mm_per_px"):
        BlobDetector(BlobDetector.Options(), make_ctx())


def test_options_cross_checks():
    with pytest.raises(ValueError, match="min_length_mm"):
        BlobDetector.Options(min_length_mm=12.0, max_length_mm=10.0)
    with pytest.raises(InputError, match="roi_px"):
        blob(roi_px=(10, 10, 5, 50))


def test_default_roi_is_the_twins_centerline_band():
    twin = straight_twin()  # projects to v = 60, u = 60..560 at 0.2 mm/px
    on, off = Robot(200.0, 61.0, 5.0), Robot(300.0, 160.0, 5.0)  # off: 20 mm beside the vessel
    img = render(Scene(robots=[on, off], fiducials=[(250.0, 110.0, 10.0)], noise_sigma=3.0))
    det = BlobDetector(BlobDetector.Options(), make_ctx(twin, drop_z_projection(5.0)))
    found = det.detect(img, None)
    assert len(found) == 1 and err_px(found[0], on) < 0.5
    # without the band both robots are found
    assert len(BlobDetector(BlobDetector.Options(roi_band_mm=0.0), make_ctx(twin, drop_z_projection(5.0))).detect(img, None)) == 2
    # and the explanation of the excluded one names the ROI
    rep = det.explain(img, None, truth_px=(off.u, off.v))
    assert rep.stage == "roi"
    assert det.explain(img, None, truth_px=(on.u, on.v)).stage == "detected"


def test_twin_prior_lowers_the_bar_on_the_centerline_near_the_hint():
    twin = straight_twin()
    # a foreshortened, faint robot: 12 x 9 px (elongation 1.3, below min_elongation 1.5)
    r = Robot(300.0, 60.0, 0.0, length_px=12.0, width_px=9.0, contrast=0.35)
    img = render(Scene(robots=[r], noise_sigma=3.0), seed=4)
    det = BlobDetector(BlobDetector.Options(), make_ctx(twin, drop_z_projection(5.0)))
    assert det.detect(img, None) == []
    assert det.explain(img, None, truth_px=(r.u, r.v)).stage == "elongation"
    found = det.detect(img, SearchHint(303.0, 61.0, 15.0, fresh=True))
    assert len(found) == 1 and err_px(found[0], r) < 0.6
    # the same blob far from the hint on the centerline is not accepted on the prior
    assert det.detect(img, SearchHint(480.0, 60.0, 15.0, fresh=True)) == []


def test_after_a_loss_the_search_widens_along_the_centerline_first():
    twin = straight_twin()
    a, b = Robot(200.0, 60.0, 0.0), Robot(520.0, 60.0, 0.0)
    img = render(Scene(robots=[a, b], noise_sigma=3.0))
    det = BlobDetector(BlobDetector.Options(), make_ctx(twin, drop_z_projection(5.0)))
    found = det.detect(img, SearchHint(230.0, 60.0, 20.0, fresh=False))  # stale: the robot was lost
    assert len(found) == 1 and err_px(found[0], a) < 0.5
    assert det.stats["line_searches"] == 1


def test_robot_along_a_collimator_edge_is_found_and_the_edge_is_not():
    """A bright collimator edge (exposure x1.8 beyond it) with the robot lying along it, on either
    side: the closing background keeps the step, so the robot is found where it is and the
    edge makes no candidate. The box mean (the former default) smears the step over its 16 mm
    and fails on some of these (checked, so this test can fail)."""
    edge = (256.0, 256.0, 80.0, 0.8)  # edge through the centre, normal ~ +v: bright below
    n = (math.cos(math.radians(80.0)), math.sin(math.radians(80.0)))
    closing_ok = box_ok = 0
    sides = (-6.5, -3.0, 3.0, 6.5, 9.0)
    for k, side_px in enumerate(sides):
        r = Robot(256.0 + side_px * n[0], 256.0 + side_px * n[1], angle_deg=80.0 - 90.0, contrast=0.45)
        img = render(Scene(robots=[r], edge=edge, background=110.0, noise_sigma=3.0), seed=3 + k)
        found = blob().detect(img, None)
        # < 3 px (0.6 mm): a robot straddling the edge is less dark on its dark-side half
        closing_ok += len(found) == 1 and err_px(found[0], r) < 3.0
        box = blob(background="box").detect(img, None)
        box_ok += len(box) == 1 and err_px(box[0], r) < 3.0
    assert closing_ok == len(sides)
    assert box_ok < len(sides)
    assert blob().detect(render(Scene(edge=edge, background=110.0, noise_sigma=3.0), seed=4), None) == []
