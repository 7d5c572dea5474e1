"""Acceptance: the shipped ONNX detector on held-out rendered sequences (issue 5).

A vessel curve and a scene seed never used in training; the robot at every orientation 0-90 deg
out of the image plane in 15 deg steps, 30 frames each, driven as the loop drives it (first frame
without a hint, then a fresh hint at the previous top candidate) inside the operator's ROI.
Bar: detection rate >= 99 % overall and >= 95 % per orientation, false detections <= 0.5 %,
mean 2D error <= 1.5 px.
"""

from __future__ import annotations

import pytest

pytest.importorskip("onnxruntime", reason="the yolo plugin's default backend needs onnxruntime")

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.plugins.detectors.yolo import YoloDetector
from vistad.protocols import PluginContext
from vistad.detector.evaluate import EvalStats
from vistad.sim.dataset import HELDOUT_SEED_BASE, ORIENTATIONS_DEG, evaluate_detector, heldout_roi_px

FRAMES = 30
# The acceptance scene. The confidence threshold was chosen on seeds BASE+2..+6 (validation);
# BASE+1 was looked at during development (see vistad/data/models/README.md), so the test uses a
# seed examined by nothing else.
TEST_SEED = HELDOUT_SEED_BASE + 11


@pytest.fixture(scope="module")
def results() -> dict[float, EvalStats]:
    ctx = PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None, roi_px=heldout_roi_px())
    det = YoloDetector(YoloDetector.Options(), ctx)
    return evaluate_detector(det.detect, ORIENTATIONS_DEG, FRAMES, seed=TEST_SEED)


def test_every_orientation_detected(results):
    for tilt, st in results.items():
        assert st.visible == FRAMES, tilt
        assert st.detection_rate >= 0.95, (tilt, st.summary())


def test_overall_rate_false_detections_and_error(results):
    tot = EvalStats()
    for st in results.values():
        tot.add(st)
    assert tot.frames == FRAMES * len(ORIENTATIONS_DEG)
    assert tot.detection_rate >= 0.99, tot.summary()
    assert tot.false_rate <= 0.005, tot.summary()
    assert tot.mean_error_px <= 1.5, tot.summary()
