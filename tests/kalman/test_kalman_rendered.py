"""Acceptance on rendered fluoroscopy (512 x 512, 15 pulses/s) with the blob detector:
clean, 20 % random loss + a 1 s burst, and 3 frames/s with 2 px added noise."""

from __future__ import annotations

import numpy as np

from vistad.plugins.detectors.blob import BlobDetector
from vistad.sim.trajectory import FrameDropper
from vistad.types import Detection

from .helpers import Track, kalman, make_ctx


def _detector(r) -> BlobDetector:
    return BlobDetector(BlobDetector.Options(), make_ctx(r.twin, r.projection))


def test_clean_sequence_accuracy(rendered_sinusoid):
    r = rendered_sinusoid
    det, loc = _detector(r), kalman(r.twin, r.projection)
    track = Track()
    for k, (t, img, truth) in enumerate(zip(r.times, r.images, r.truths)):
        st = loc.update(k, t, det.detect(img, loc.hint(t)))
        if st is not None:
            track.add(t, truth["s_mm"], truth["position_mm"], st)
    # blob confidences at 512 px are 0.3-0.6; the first one >= init_min_confidence (0.5) starts it
    assert track.t[0] <= 1.5 and len(track.t) >= len(r.times) - 1.5 * 15
    assert track.mean_mm <= 0.8
    assert track.p95_mm <= 2.0
    assert not any(track.uncertain)
    assert track.max_s_error() < 2.0
    assert loc.stats["reinits"] == 0
    # the filtered s follows the truth through the stop and the reversal: milestone index agrees
    # with the midpoint rule on the true s almost everywhere, never more than one off
    truth_idx = [r.twin.milestone_of_s(s) for s in track.s_true]
    est_idx = [r.twin.milestone_of_s(s) for s in track.s_est]
    agree = np.mean(np.equal(truth_idx, est_idx))
    assert agree >= 0.9
    assert max(abs(a - b) for a, b in zip(truth_idx, est_idx)) <= 1


def test_random_loss_and_a_one_second_burst(rendered_sinusoid):
    r = rendered_sinusoid
    det, loc = _detector(r), kalman(r.twin, r.projection)
    dropper = FrameDropper(drop_rate=0.2, seed=7)
    burst = (3.0, 4.0)  # the robot moves at 8 mm/s through it
    track = Track()
    in_burst, after_burst = [], []
    dropped = 0
    for k, (t, img, truth) in enumerate(zip(r.times, r.images, r.truths)):
        if burst[0] <= t < burst[1]:
            cands: list[Detection] = []       # delivered, but nothing detected (e.g. occluded)
        elif dropper.dropped():
            dropped += 1
            continue                          # never delivered
        else:
            cands = det.detect(img, loc.hint(t))
        st = loc.update(k, t, cands)
        if st is None:
            continue
        track.add(t, truth["s_mm"], truth["position_mm"], st)
        if burst[0] <= t < burst[1]:
            in_burst.append(st.uncertain)
        elif t >= burst[1]:
            after_burst.append(st.uncertain)
    assert 0.15 * len(r.times) < dropped < 0.25 * len(r.times)
    assert track.max_s_error() < 5.0              # no pass jumps (nor any large excursion)
    assert track.mean_mm <= 1.5
    assert any(in_burst) and in_burst[-1]         # raised during the burst ...
    assert not any(after_burst[2:])               # ... and cleared right after it
    outside = [u for t, u in zip(track.t, track.uncertain) if not (burst[0] <= t < burst[1])]
    assert not any(outside)                       # 20 % random loss alone never flags it
    assert loc.stats["reinits"] == 0


def test_three_hz_feedback_with_two_px_noise(rendered_sinusoid):
    r = rendered_sinusoid
    det, loc = _detector(r), kalman(r.twin, r.projection)
    rng = np.random.default_rng(3)
    track = Track()
    confs = []
    for k in range(0, len(r.times), 5):  # every 5th of 15 pulses/s
        t, img, truth = r.times[k], r.images[k], r.truths[k]
        cands = [Detection(c.u_px + rng.normal(0, 2.0), c.v_px + rng.normal(0, 2.0), c.confidence) for c in det.detect(img, loc.hint(t))]
        confs += [c.confidence for c in cands]
        st = loc.update(k, t, cands)
        if st is not None:
            track.add(t, truth["s_mm"], truth["position_mm"], st)
    assert track.t[0] <= 2.0
    assert track.mean_mm <= 2.0
    assert track.max_s_error() < 8.0
    # the noise estimate learned the added noise (2 px per axis, plus the detector's own):
    # R = noise_px^2 / confidence, far above the 0.5 px floor
    assert 1.5 <= loc.noise_px / np.sqrt(np.mean(confs)) <= 3.0
