"""A rendered forward / stop / back sequence (512 x 512, 15 pulses/s), rendered once per session."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from vistad.sim.carm import CArmRenderer, RenderOptions, default_carm_for
from vistad.sim.phantoms import get_phantom
from vistad.sim.trajectory import forward_back

from .helpers import twin_from_phantom

FPS = 15.0


@dataclass
class Rendered:
    twin: object
    projection: object
    times: list[float]
    images: list[np.ndarray]
    truths: list[dict]


@pytest.fixture(scope="session")
def rendered_sinusoid() -> Rendered:
    """sinusoid phantom, s 10 -> 70 mm at 8 mm/s, a 1 s stop at 40 mm, a 1 s pause, back."""
    phantom = get_phantom("sinusoid")
    proj = default_carm_for(phantom, (512, 512))
    traj = forward_back(phantom.length_mm, speed_mm_s=8.0, s_start_mm=10.0, s_end_mm=70.0, stops=[(40.0, 1.0)], seed=2)
    renderer = CArmRenderer(proj, phantom, RenderOptions(seed=4))
    rng = np.random.default_rng(11)
    times, images, truths = [], [], []
    for k in range(int(traj.duration_s * FPS) + 1):
        t = k / FPS
        img, truth = renderer.render(float(traj.s_at(t)), t, rng)
        times.append(t)
        images.append(img)
        truths.append(truth)
    return Rendered(twin_from_phantom(phantom), proj, times, images, truths)
