"""Synthetic fluoroscopy frames for the perception tests (and the latency bench's fallback).

Drawn analytically with supersampling so the robot's true centroid is known to far below a
pixel: a dark ellipse (the robot, ~9 x 25 px at 0.2 mm/px), round fiducials (spheres: chord
profile), thin wires, on a smooth background with optional gradient, exposure gain, Gaussian
PSF and Gaussian noise. Image frame: u right, v down, (0, 0) at the centre of the top-left pixel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass
class Robot:
    u: float
    v: float
    angle_deg: float = 0.0
    length_px: float = 25.0
    width_px: float = 9.0
    contrast: float = 0.6


@dataclass
class Scene:
    size: tuple[int, int] = (512, 512)  # (width, height)
    background: float = 180.0
    gradient: tuple[float, float] = (0.0, 0.0)  # levels per px along u and v
    vignette: float = 0.0  # relative fall-off at the corners
    robots: list[Robot] = field(default_factory=list)
    fiducials: list[tuple[float, float, float]] = field(default_factory=list)  # (u, v, diameter_px)
    wires: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # (u0, v0, u1, v1, width_px)
    contrast_fiducial: float = 0.6
    contrast_wire: float = 0.5
    gain: float = 1.0
    offset: float = 0.0
    psf_sigma_px: float = 0.7
    noise_sigma: float = 0.0
    # a collimator edge: (u, v) on the edge, the edge normal's angle (deg), exposure gain beyond it
    edge: tuple[float, float, float, float] | None = None


def ellipse_coverage(shape: tuple[int, int], r: Robot, ss: int = 8) -> np.ndarray:
    """Per-pixel fraction of the pixel inside the robot's ellipse (float32, shape (h, w))."""
    h, w = shape
    out = np.zeros((h, w), np.float32)
    half = 0.5 * max(r.length_px, r.width_px) + 2
    u0, u1 = max(0, int(math.floor(r.u - half))), min(w, int(math.ceil(r.u + half)) + 1)
    v0, v1 = max(0, int(math.floor(r.v - half))), min(h, int(math.ceil(r.v + half)) + 1)
    if u1 <= u0 or v1 <= v0:
        return out
    offs = (np.arange(ss) + 0.5) / ss - 0.5
    xs = (np.arange(u0, u1)[:, None] + offs[None, :]).ravel()
    ys = (np.arange(v0, v1)[:, None] + offs[None, :]).ravel()
    X, Y = np.meshgrid(xs - r.u, ys - r.v)
    c, s = math.cos(math.radians(r.angle_deg)), math.sin(math.radians(r.angle_deg))
    a = X * c + Y * s
    b = -X * s + Y * c
    inside = ((a / (0.5 * r.length_px)) ** 2 + (b / (0.5 * r.width_px)) ** 2) <= 1.0
    cov = inside.reshape(v1 - v0, ss, u1 - u0, ss).mean(axis=(1, 3))
    out[v0:v1, u0:u1] = cov
    return out


def render(scene: Scene, seed: int = 0) -> np.ndarray:
    """The scene as a uint8 frame (dark = radiopaque)."""
    w, h = scene.size
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32)
    img = scene.background + scene.gradient[0] * (uu - w / 2) + scene.gradient[1] * (vv - h / 2)
    if scene.vignette:
        rr = ((uu - w / 2) ** 2 + (vv - h / 2) ** 2) / ((w / 2) ** 2 + (h / 2) ** 2)
        img = img * (1.0 - scene.vignette * rr)
    if scene.edge is not None:
        eu, ev, ang, gain = scene.edge
        sd = (uu - eu) * math.cos(math.radians(ang)) + (vv - ev) * math.sin(math.radians(ang))
        img = img * (1.0 + gain * np.clip(sd + 0.5, 0.0, 1.0))
    trans = np.ones((h, w), np.float32)
    for r in scene.robots:
        trans *= 1.0 - r.contrast * ellipse_coverage((h, w), r)
    for (fu, fv, dia) in scene.fiducials:
        rad = 0.5 * dia
        d = np.sqrt((uu - fu) ** 2 + (vv - fv) ** 2)
        chord = np.sqrt(np.clip(1.0 - (d / rad) ** 2, 0.0, 1.0))
        trans *= 1.0 - scene.contrast_fiducial * chord
    for (a0, b0, a1, b1, wid) in scene.wires:
        d = _segment_distance(uu, vv, a0, b0, a1, b1)
        cov = np.clip(0.5 * wid - d + 0.5, 0.0, 1.0)
        trans *= 1.0 - scene.contrast_wire * cov
    img = img * trans * scene.gain + scene.offset
    if scene.psf_sigma_px > 0:
        img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), scene.psf_sigma_px)
    if scene.noise_sigma > 0:
        img = img + np.random.default_rng(seed).normal(0.0, scene.noise_sigma, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _segment_distance(uu: np.ndarray, vv: np.ndarray, a0: float, b0: float, a1: float, b1: float) -> np.ndarray:
    du, dv = a1 - a0, b1 - b0
    t = np.clip(((uu - a0) * du + (vv - b0) * dv) / (du * du + dv * dv), 0.0, 1.0)
    return np.sqrt((uu - a0 - t * du) ** 2 + (vv - b0 - t * dv) ** 2)
