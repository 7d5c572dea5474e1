"""Acceptance: blob + milestone on frames from the simulated C-arm (vistad.sim.carm).

Scenario: the ``loop`` phantom (its projection crosses itself; the two passes are ~14 mm apart
in depth), seen top-down by the true perspective C-arm at 0.2 mm/px (512 x 512 px, 102 mm
field), with eight fiducial spheres, a guidewire, a robot-sized distractor blob parked beside
the vessel part of the time, exposure flicker, a drifting gradient and quantum noise. The robot
goes forward with a short reversal, stops, then all the way back, stops again; 5 % of the frames
never arrive. The twin is the phantom's centerline with uniform milestones at the spacing rule's bound for 95 %
retention (7.77 mm, here 7.75 mm) and the registration is the true camera.

Definitions:

* a frame is **visible** when it arrives and the robot's centre projects inside the image;
* **detected**: the detector returned a candidate within 2 mm (10 px) of the true centre;
* **false detection**: the detection the localizer used lies farther than 2 mm from the truth;
* the **true milestone** is the paper's rule applied to the true s with the same hysteresis
  (:func:`milestone_with_hysteresis`), advanced on every time step, arrived or not.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vistad.plugins.detectors.blob import BlobDetector
from vistad.plugins.localizers.milestone import (
    MilestoneLocalizer,
    milestone_with_hysteresis,
)
from vistad.sim.carm import (
    CArm,
    CArmRenderer,
    RenderOptions,
    default_carm_for,
    default_fiducials_mm,
)
from vistad.sim.phantoms import get_phantom

from .twins import make_ctx, twin_from_points

FPS = 15.0
SIZE = 512


def trajectory(length_mm: float, speed_mm_s: float = 8.0) -> np.ndarray:
    """s(t) per frame: forward to 60 %, back 10 mm, forward to the end, stop 1 s, back to the inlet, stop."""
    legs = [(0.6 * length_mm, speed_mm_s), (0.6 * length_mm - 10.0, 5.0), (length_mm - 2.0, speed_mm_s), ("stop", 1.0),
            (2.0, speed_mm_s * 1.2), ("stop", 0.7)]
    s = [2.0]
    for target, v in legs:
        if target == "stop":
            s += [s[-1]] * int(v * FPS)
            continue
        n = int(math.ceil(abs(target - s[-1]) / (v / FPS)))
        s += list(np.linspace(s[-1], target, n + 1)[1:])
    return np.array(s)


def run_scenario(seed: int) -> dict:
    phantom = get_phantom("loop")
    proj = default_carm_for(phantom, image_size=(SIZE, SIZE), carm=CArm(image_size=(SIZE, SIZE)))
    ropt = RenderOptions(
        seed=seed, fiducials_mm=tuple(map(tuple, default_fiducials_mm(phantom))), wire=True, blob_distractor=True,
        blob_on_s=3.0, flicker=0.05, slow_gradient=0.1,
    )
    renderer = CArmRenderer(proj, phantom, ropt)
    # uniform milestones at the spacing rule's 95 % retention bound (7.77 mm), as `twin build` places them
    spacing = phantom.length_mm / math.ceil(phantom.length_mm / 7.77)
    twin = twin_from_points(phantom.sample(0.25), spacing_mm=spacing)
    ctx = make_ctx(twin, proj)
    # the renderer draws the robot as a capsule: a robot_length_mm segment with hemispherical caps
    det = BlobDetector(BlobDetector.Options(robot_length_mm=ropt.robot_length_mm + ropt.robot_diameter_mm), ctx)
    loc = MilestoneLocalizer(MilestoneLocalizer.Options(), ctx)
    mmpp = proj.mm_per_px(twin.centerline_mm.mean(axis=0))
    rng = np.random.default_rng(seed)
    drop_rng = np.random.default_rng(seed + 1000)
    out = dict(visible=0, detected=0, used=0, false=0, states=0, index_equal=0, index_off_gt1=0, max_s_err_mm=0.0,
               distractor_frames=0, crossing_frames=0)
    truth_index = None
    for k, s_true in enumerate(trajectory(phantom.length_mm)):
        t = k / FPS
        truth_index = milestone_with_hysteresis(twin.milestone_s_mm, truth_index, s_true, loc.options.hysteresis_mm)
        if k > 0 and drop_rng.random() < 0.05:
            continue
        image, truth = renderer.render(s_true, t, rng)
        cands = det.detect(image, loc.hint(t))
        state = loc.update(k, t, cands)
        if not truth["visible"]:
            continue
        out["visible"] += 1
        out["distractor_frames"] += any(d["kind"] == "blob" for d in truth["distractors"])
        out["crossing_frames"] += min(abs(s_true - 34.5), abs(s_true - 89.4)) < 3.0
        u, v = truth["pixel"]
        if any(math.hypot(c.u_px - u, c.v_px - v) * mmpp <= 2.0 for c in cands):
            out["detected"] += 1
        if state is None:
            continue
        out["states"] += 1
        if state.detection is not None:
            out["used"] += 1
            out["false"] += math.hypot(state.detection.u_px - u, state.detection.v_px - v) * mmpp > 2.0
        out["index_equal"] += state.milestone == truth_index
        out["index_off_gt1"] += abs(state.milestone - truth_index) > 1
        out["max_s_err_mm"] = max(out["max_s_err_mm"], abs(state.s_mm - s_true))
    out["rejected"] = loc.stats["rejected"]
    return out


@pytest.mark.parametrize("seed", [3, 8])
def test_replay_on_simulated_carm(seed):
    r = run_scenario(seed)
    assert r["visible"] > 400
    assert r["distractor_frames"] > 50 and r["crossing_frames"] > 20  # the hard parts were really there
    assert r["detected"] / r["visible"] >= 0.99, r
    assert r["false"] / max(1, r["used"]) <= 0.005, r
    assert r["used"] / r["visible"] >= 0.98, r
    assert r["states"] >= r["visible"] - 1  # initialized on the first frame or the next
    assert r["index_equal"] / r["states"] >= 0.98, r
    assert r["index_off_gt1"] == 0, r
    assert r["max_s_err_mm"] < 2.0, r  # never on the other pass of the crossing (~55 mm of s away)
