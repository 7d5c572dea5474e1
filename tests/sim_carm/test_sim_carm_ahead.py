"""The renderer's look-ahead (CArmRenderer.prefetch, #18) changes no frame: the robot-free part
prepared on a helper thread is what render() would have computed, and a frame it was not
prepared for (a lost pulse, another generator) renders as ever."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from vistad.sim.carm import CArmRenderer, RenderOptions, default_carm_for, default_fiducials_mm
from vistad.sim.phantoms import get_phantom


def _rng(seq: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([3, seq]))


@pytest.mark.parametrize("opts", [dict(), dict(wire=True, blob_distractor=True, fiducial=True), dict(flicker=0.05), dict(noise=False)])
def test_prefetched_frames_equal_inline_frames(opts):
    ph = get_phantom("helix")
    P = default_carm_for(ph, (256, 256))
    fid = tuple(map(tuple, default_fiducials_mm(ph))) if opts.pop("fiducial", False) else ()
    opt = RenderOptions(seed=3, fiducials_mm=fid, **opts)
    plain, ahead = CArmRenderer(P, ph, opt), CArmRenderer(P, ph, opt)
    where: list[str] = []
    static = ahead._static_frame

    def counted(rng):
        if threading.current_thread().name.startswith("carm-ahead"):
            where.append("carm-ahead")
        return static(rng)

    ahead._static_frame = counted
    lost = {4, 9, 10}   # pulses whose frame never renders: the prefetch for them is not used
    try:
        seq = 0
        for i in range(24):
            s = 5.0 + 3.1 * i
            if seq in lost:
                seq += 1
                continue
            r1, r2 = _rng(seq), _rng(seq)
            img1, truth1 = plain.render(s, 0.1 * i, r1)
            img2, truth2 = ahead.render(s, 0.1 * i, r2)
            assert np.array_equal(img1, img2) and truth1 == truth2
            assert r1.bit_generator.state == r2.bit_generator.state   # the same draws were made
            seq += 1
            ahead.prefetch(_rng(seq))
    finally:
        ahead.close()
    assert ahead._ahead_pool is None
    if opt.noise and opt.flicker <= 0:   # the look-ahead was used (not a vacuous comparison)
        # 21 frames render; all but the first and the two after a lost pulse were prepared ahead
        # (a prefetch for a lost pulse may or may not have started before it was cancelled)
        assert 18 <= len(where) <= 21
    else:
        assert where == []


def test_prefetch_for_another_generator_is_not_used():
    ph = get_phantom("sinusoid")
    P = default_carm_for(ph, (128, 128))
    a, b = CArmRenderer(P, ph, RenderOptions(seed=1)), CArmRenderer(P, ph, RenderOptions(seed=1))
    try:
        b.prefetch(_rng(99))
        img_a, _ = a.render(10.0, 0.0, _rng(0))
        img_b, _ = b.render(10.0, 0.0, _rng(0))
        assert np.array_equal(img_a, img_b)
        assert b._ahead is None
    finally:
        b.close()
