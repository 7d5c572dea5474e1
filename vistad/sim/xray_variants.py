"""A second, deliberately different fluoroscopy image model, for testing the detectors under shift.

:mod:`vistad.sim.carm` ray-traces a capsule through a transmission map with a Gaussian-noise
approximation and a Gaussian PSF. This module shares none of that code and makes other choices
everywhere, so that a detector tuned on one is checked on the other:

* **robot silhouettes** (``shape``): ``ellipse`` (an ellipsoid's thickness profile), ``teardrop``
  (a body that tapers from a round head to a thin tail), ``coil`` (a helical spring whose turns
  show as dark bands with gaps), ``capsule_caps`` (a dense body with faint, i.e. bright, end
  caps); the robot's axis follows the vessel, foreshortened by a per-sequence tilt out of the
  image plane (``tilt_deg``), drawn 3x3 supersampled;
* **scale** 0.5-2x of the bench's (the C-arm magnification and pixel pitch change; the detector's
  registration says so), **contrast** down to a quarter of the bench's 0.6;
* **noise**: true Poisson counts at a random quantum level, Gaussian electronic noise, line noise
  (row offsets drifting per frame, a few bad columns) and an anti-scatter grid pattern;
* **motion blur** along the robot's motion (the frame integrates the pulse), exposure flicker;
* **clutter touching the robot**: dark dots (calcifications, markers) and soft blobs placed at the
  vessel wall so that the robot passes over or beside them, and the fiducial plate in the field;
* **vignetting** and a **bright collimator edge** (a half-plane of higher exposure with a glowing
  boundary) crossing the vessel; an optional **sheath** (two faint walls) trailing the robot.

Everything is in pixels of one camera: :func:`make_sequence` picks a camera (top-down, random
magnification, centred on a random stretch of the vessel) and returns the frames with their truth,
plus the projection and the twin a controller would have (a registration with a small error and a
twin from the phantom's centerline) for the detectors' context. Deterministic in the seed.

:data:`VARIANTS` names the sets the bench (``bench/detector_shift.py``) runs; :func:`randomised`
draws parameters from the union of all of them (the domain-randomisation ranges used for the
tests and for YOLO's training data, see :func:`vistad.sim.dataset.write_dataset`).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator

import cv2
import numpy as np

from vistad.sim.phantoms import Phantom, get_phantom
from vistad.twin.model import Twin, milestone_tangents
from vistad.twin.projection import PerspectiveProjection, c_arm_intrinsics

SHAPES = ("ellipse", "teardrop", "coil", "capsule_caps")

#: The bench's robot at the bench's scale (PHYSICS.md 3): 1.8 mm x 5 mm at 0.2 mm/px.
BENCH_MM_PER_PX = 0.2
BENCH_CONTRAST = 0.6


@dataclass(frozen=True)
class VariantParams:
    """One sequence's image model. Lengths in mm unless ``_px``; contrasts are 1 - transmission."""

    shape: str = "ellipse"
    robot_length_mm: float = 5.0
    robot_diameter_mm: float = 1.8
    scale: float = 1.0                 # robot size in px relative to the bench (0.5-2)
    contrast: float = 0.6              # through the robot's thickest chord
    tilt_deg: float = 0.0              # robot axis out of the image plane (foreshortening)
    coil_turns: float = 5.0
    quanta_per_px: float = 400.0       # mean detected quanta of an unattenuated pixel (Poisson)
    electronic_sd: float = 1.5         # grey levels
    line_noise: float = 0.0            # s.d. of per-row offsets (grey levels)
    grid_amp: float = 0.0              # anti-scatter grid modulation (relative)
    grid_period_px: float = 4.0
    motion_blur_px: float = 0.0        # extra blur length along the motion (px per frame)
    flicker: float = 0.02              # relative s.d. of the per-frame exposure
    vignette: float = 0.2              # relative fall-off at the image corners
    collimator: bool = False           # a bright collimator edge crossing the vessel
    collimator_gain: float = 0.5       # relative exposure increase beyond the edge
    touching_dots: int = 0             # dark dots at the vessel wall (the robot passes them)
    touching_blobs: int = 0            # soft blobs over the vessel
    fiducials: bool = True             # the marker plate inside the field of view
    sheath: bool = False               # a faint sheath trailing the robot
    background_strength: float = 0.5
    speed_mm_per_frame: float = 0.5
    psf_px: float = 0.8                # detector blur (box + Gaussian mix, unlike the bench's Gaussian)

    def to_json(self) -> dict[str, Any]:
        return {k: (round(v, 4) if isinstance(v, float) else v) for k, v in asdict(self).items()}


@dataclass(frozen=True)
class Variant:
    """A named family: ``draw(rng)`` gives one sequence's parameters."""

    name: str
    ranges: dict[str, Any] = field(default_factory=dict)
    description: str = ""

    def draw(self, rng: np.random.Generator) -> VariantParams:
        return _draw(self.ranges, rng)


def _draw(ranges: dict[str, Any], rng: np.random.Generator) -> VariantParams:
    vals: dict[str, Any] = {}
    for k, r in ranges.items():
        if isinstance(r, tuple) and len(r) == 2 and all(isinstance(x, (int, float)) for x in r) and not isinstance(r[0], bool):
            lo, hi = r
            vals[k] = int(rng.integers(lo, hi + 1)) if isinstance(lo, int) and isinstance(hi, int) else float(rng.uniform(lo, hi))
        elif isinstance(r, list):
            vals[k] = r[int(rng.integers(len(r)))]
        else:
            vals[k] = r
    return VariantParams(**vals)


#: The union of every variant's ranges: the domain randomisation for tests and training data.
RANDOMISATION: dict[str, Any] = {
    "shape": list(SHAPES),
    "robot_length_mm": (3.5, 7.0),
    "robot_diameter_mm": (1.3, 2.3),
    "scale": (0.5, 2.0),
    "contrast": (0.15, 0.75),
    "tilt_deg": (0.0, 60.0),
    "coil_turns": (3.0, 8.0),
    "quanta_per_px": (60.0, 800.0),
    "electronic_sd": (0.5, 4.0),
    "line_noise": [0.0, 0.0, 1.0, 3.0],
    "grid_amp": [0.0, 0.0, 0.03, 0.08],
    "grid_period_px": (3.0, 7.0),
    "motion_blur_px": [0.0, 0.0, 3.0, 8.0],
    "flicker": (0.0, 0.08),
    "vignette": (0.0, 0.6),
    "collimator": [False, True],
    "collimator_gain": (0.3, 1.0),
    "touching_dots": [0, 1, 3, 6],
    "touching_blobs": [0, 1, 3],
    "fiducials": [True, False],
    "sheath": [False, False, True],
    "background_strength": (0.2, 1.0),
    "speed_mm_per_frame": (0.2, 0.9),
    "psf_px": (0.5, 1.5),
}

VARIANTS: dict[str, Variant] = {v.name: v for v in (
    Variant("ellipse_faint", {"shape": "ellipse", "contrast": (0.15, 0.22), "quanta_per_px": (300.0, 600.0), "tilt_deg": (0.0, 30.0)},
            "an ellipsoid robot at a quarter to a third of the bench's contrast"),
    Variant("teardrop_small", {"shape": "teardrop", "scale": (0.5, 0.65), "contrast": (0.4, 0.7), "tilt_deg": (0.0, 40.0)},
            "a teardrop at half the bench's size in pixels"),
    Variant("coil_large", {"shape": "coil", "scale": (1.6, 2.0), "coil_turns": (4.0, 8.0), "contrast": (0.35, 0.6)},
            "a coil with visible turns at up to twice the bench's size"),
    Variant("capsule_caps", {"shape": "capsule_caps", "scale": (0.8, 1.3), "contrast": (0.3, 0.6), "tilt_deg": (0.0, 45.0)},
            "a dense capsule with bright (faint) end caps, foreshortened"),
    Variant("noise_structured", {"shape": ["ellipse", "capsule_caps"], "quanta_per_px": (60.0, 120.0), "electronic_sd": (2.5, 4.0),
                                 "line_noise": 3.0, "grid_amp": (0.05, 0.08), "grid_period_px": (3.0, 6.0), "contrast": (0.35, 0.6)},
            "low dose Poisson + electronic + line + grid noise"),
    Variant("motion_blur", {"shape": ["teardrop", "coil"], "motion_blur_px": (4.0, 8.0), "speed_mm_per_frame": (0.6, 0.9),
                            "contrast": (0.35, 0.6)},
            "motion blur of 4-8 px along the robot's motion, fast robot"),
    Variant("touching", {"shape": ["ellipse", "teardrop", "capsule_caps"], "touching_dots": (3, 6), "touching_blobs": (2, 3), "contrast": (0.3, 0.6),
                         "fiducials": True, "sheath": True},
            "dark dots and soft blobs at the vessel wall that the robot touches; a sheath behind it"),
    Variant("collimator_vignette", {"shape": ["coil", "capsule_caps", "ellipse"], "collimator": True, "collimator_gain": (0.5, 1.0),
                                    "vignette": (0.4, 0.6), "flicker": (0.04, 0.08), "contrast": (0.3, 0.6)},
            "a bright collimator edge across the vessel, strong vignetting, exposure flicker"),
    Variant("mixed", dict(RANDOMISATION), "every factor drawn from the full randomisation ranges"),
)}


# -- camera, twin, registration ---------------------------------------------------------------

@dataclass
class SequenceSetup:
    """What a controller would be given for one sequence, plus what only the simulator knows."""

    params: VariantParams
    phantom: Phantom
    camera: PerspectiveProjection          # the TRUE camera
    registration: PerspectiveProjection    # the controller's (slightly wrong) registration
    twin: Twin                             # the controller's twin (from the phantom's centerline)
    s_range_mm: tuple[float, float]        # the stretch of the vessel the robot travels (in view)
    mm_per_px: float                       # at the vessel, true


def twin_from_phantom(phantom: Phantom, spacing_mm: float = 2.0, step_mm: float = 0.5) -> Twin:
    """A twin with milestones every ``spacing_mm`` along the phantom's centerline (no mesh)."""
    c = phantom.sample(step_mm)
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(c, axis=0), axis=1))])
    ms = np.arange(0.0, s[-1] + 1e-9, spacing_mm)
    mp = np.stack([np.interp(ms, s, c[:, k]) for k in range(3)], axis=1)
    return Twin(centerline_mm=c, milestones_mm=mp, milestone_s_mm=ms, tangents=milestone_tangents(mp), spacing_mm=spacing_mm,
                lumen_radius_mm=phantom.lumen_radius_mm, provenance={"phantom": phantom.name, "generator": "vistad.sim.xray_variants"})


def _camera(phantom: Phantom, mm_per_px: float, centre_mm: np.ndarray, size: int, sid_mm: float = 1000.0,
            magnification: float = 1.4) -> PerspectiveProjection:
    pitch = mm_per_px * magnification
    K = c_arm_intrinsics(sid_mm, pitch, (size, size))
    R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
    source = np.asarray(centre_mm, float) + np.array([0.0, 0.0, sid_mm / magnification])
    return PerspectiveProjection(K=K, R=R, t=-R @ source, image_size=(size, size))


def setup_sequence(params: VariantParams, phantom: Phantom | str, rng: np.random.Generator, image_size: int = 1024,
                   registration_error_px: float = 0.7) -> SequenceSetup:
    """A camera for the variant's scale, centred on a random stretch of the vessel."""
    ph = get_phantom(phantom) if isinstance(phantom, str) else phantom
    mmpp = BENCH_MM_PER_PX / params.scale * (1024.0 / image_size)
    pts = ph.sample(0.5)
    s_all = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    fov = image_size * mmpp
    if np.all(hi[:2] - lo[:2] < 0.8 * fov):
        centre = 0.5 * (lo + hi)  # the whole vessel fits: frame it
    else:
        centre = pts[int(rng.integers(len(pts) // 4, 3 * len(pts) // 4))].copy()
    centre[2] = 0.5 * (lo[2] + hi[2])
    cam = _camera(ph, mmpp, centre, image_size, magnification=float(rng.uniform(1.2, 1.8)))
    uv = cam.project(pts)
    m = 0.08 * image_size
    inside = (uv[:, 0] > m) & (uv[:, 0] < image_size - 1 - m) & (uv[:, 1] > m) & (uv[:, 1] < image_size - 1 - m)
    # the longest run of centerline inside the view: the robot's travel
    best, run_start, best_rng = 0, None, (0, 1)
    for i, ok in enumerate(np.append(inside, False)):
        if ok and run_start is None:
            run_start = i
        elif not ok and run_start is not None:
            if i - run_start > best:
                best, best_rng = i - run_start, (run_start, i - 1)
            run_start = None
    s_range = (float(s_all[best_rng[0]]) + 3.0, float(s_all[best_rng[1]]) - 3.0)
    if s_range[1] <= s_range[0]:
        s_range = (float(s_all[best_rng[0]]), float(s_all[best_rng[1]]))
    # the controller's registration: the true camera shifted by a fraction of a pixel or so (the
    # residual of a fiducial registration), in a random direction
    d = rng.normal(size=2)
    d = d / (np.linalg.norm(d) + 1e-12) * registration_error_px * mmpp
    R = cam.R
    t_reg = cam.t + R @ np.array([d[0], -d[1], 0.0])
    reg = PerspectiveProjection(K=cam.K.copy(), R=R.copy(), t=t_reg, image_size=cam.image_size)
    return SequenceSetup(params, ph, cam, reg, twin_from_phantom(ph), s_range, float(cam.mm_per_px(centre)))


# -- robot silhouettes ------------------------------------------------------------------------

def robot_attenuation(shape: str, a: np.ndarray, b: np.ndarray, half_len_px: float, half_wid_px: float,
                      turns: float, along_scale: float) -> np.ndarray:
    """Line integral (relative to the thickest chord = 1) at axis coordinates (a along, b across, px).

    ``along_scale`` = cos(tilt): the silhouette's along-axis features (coil turns, caps) compress
    with the foreshortening.
    """
    A = a / max(half_len_px, 1e-6)
    B = b / max(half_wid_px, 1e-6)
    if shape == "ellipse":
        r2 = A * A + B * B
        return np.sqrt(np.clip(1.0 - r2, 0.0, None))
    if shape == "teardrop":
        # head (A < 0) round, tail (A > 0) tapering to 25 % width
        w = np.where(A < 0, np.sqrt(np.clip(1.0 - A * A, 0.0, None)), 1.0 - 0.75 * np.clip(A, 0.0, 1.0) ** 1.3)
        w = np.maximum(w, 1e-6)
        inside = (np.abs(A) <= 1.0) & (np.abs(B) < w)
        return np.where(inside, w * np.sqrt(np.clip(1.0 - (B / w) ** 2, 0.0, None)), 0.0)
    # capsule-like: a cylinder with hemispherical ends of radius half_wid (in px, foreshortened)
    cap = min(half_wid_px * max(along_scale, 0.3), half_len_px)
    body_half = max(half_len_px - cap, 0.0)
    excess = np.clip(np.abs(a) - body_half, 0.0, None) / max(cap, 1e-6)
    rr = np.clip(1.0 - B * B - excess * excess, 0.0, None)
    chord = np.sqrt(rr)
    if shape == "capsule_caps":
        in_cap = np.abs(a) > body_half
        return np.where(in_cap, 0.3 * chord, chord)  # the caps attenuate less: bright ends
    if shape == "coil":
        # a wound spring: wire turns cross the body; between turns a thin core only
        phase = (a + half_len_px) / max(2.0 * half_len_px, 1e-6) * turns
        band = 0.5 + 0.5 * np.cos(2.0 * math.pi * (phase + 0.35 * B))
        return chord * (0.35 + 0.65 * band**2)
    raise ValueError(f"unknown robot shape {shape!r}; expected one of {', '.join(SHAPES)}")


# -- the renderer -----------------------------------------------------------------------------

@dataclass(frozen=True)
class VariantFrame:
    image: np.ndarray                      # uint8 (H, W), radiopaque dark
    pixel: tuple[float, float] | None      # true robot centre (u, v) px; None when not in view
    bbox_px: tuple[float, float, float, float] | None
    s_mm: float
    index: int


class VariantRenderer:
    """Renders one sequence of the variant image model (static parts once, robot + noise per frame)."""

    def __init__(self, setup: SequenceSetup, seed: int) -> None:
        self.setup = st = setup
        p = st.params
        if p.shape not in SHAPES:
            raise ValueError(f"unknown robot shape {p.shape!r}; expected one of {', '.join(SHAPES)}")
        self.p = p
        self.size = w = h = int(st.camera.image_size[0])
        self.rng_scene = np.random.default_rng(np.random.SeedSequence([seed, 0xC0A7]))
        rng = self.rng_scene
        self.mmpp = st.mm_per_px
        px = 1.0 / self.mmpp
        self.centerline_px = st.camera.project(st.phantom.sample(0.25))
        self.centerline_s = np.arange(len(self.centerline_px)) * (st.phantom.length_mm / max(1, len(self.centerline_px) - 1))

        # background anatomy: a sum of random smooth bumps and two random sinusoid sheets (not a
        # blurred noise field as the bench)
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        att = np.zeros((h, w), np.float32)
        for _ in range(int(rng.integers(6, 14))):
            c = rng.uniform(0, w, 2)
            r = rng.uniform(0.05, 0.35) * w
            att += np.float32(rng.uniform(-0.5, 1.0) * p.background_strength * 0.5) * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / np.float32(2 * r * r))
        for _ in range(2):
            k = rng.uniform(0.5, 3.0) * 2 * math.pi / w
            ang = rng.uniform(0, math.pi)
            att += np.float32(0.15 * p.background_strength) * np.sin(np.float32(k) * (xx * np.float32(math.cos(ang)) + yy * np.float32(math.sin(ang))) + np.float32(rng.uniform(0, 6.3)))
        att -= att.min()
        att += np.float32(0.3)
        # soft tissue texture at ~2-4 mm (a coarse random field, upsampled nearest + box blur: blocky, unlike the bench)
        n = max(4, int(w * self.mmpp / 3.0))
        tex = cv2.resize(rng.normal(0, 1, (n, n)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        att += np.float32(0.04 * p.background_strength) * tex
        # faint lumen
        d = _dist_to_polyline(self.centerline_px, w, h)
        r_l = st.phantom.lumen_radius_mm * px
        att += np.float32(0.03) * np.sqrt(np.clip(1.0 - (d / r_l) ** 2, 0.0, None)).astype(np.float32)
        # fiducials (the plate around the vessel) and dots at the vessel wall, and soft blobs
        layer = np.zeros((h, w), np.float32)
        self.dots_px: list[tuple[float, float, float]] = []
        if p.fiducials:
            lo, hi = st.phantom.sample(1.0).min(axis=0), st.phantom.sample(1.0).max(axis=0)
            for row, y in enumerate((lo[1] - 8.0, hi[1] + 8.0)):
                for x in np.linspace(lo[0], hi[0], 4):
                    uv = st.camera.project(np.array([x, y, 0.5 * (lo[2] + hi[2])]))
                    self.dots_px.append((float(uv[0]), float(uv[1]), 1.0 * px))
        s_lo, s_hi = st.s_range_mm
        for _ in range(p.touching_dots):
            s = rng.uniform(s_lo, s_hi)
            c = st.camera.project(st.phantom.point_at(s))
            tng = self._tangent_px(s)
            nrm = np.array([-tng[1], tng[0]])
            r = rng.uniform(0.4, 1.0) * 0.5 * p.robot_diameter_mm * px
            off = (0.5 * p.robot_diameter_mm * px + r * rng.uniform(0.3, 1.0)) * (1 if rng.random() < 0.5 else -1)
            self.dots_px.append((float(c[0] + off * nrm[0]), float(c[1] + off * nrm[1]), float(r)))
        for (u, v, r) in self.dots_px:
            _disc_chord(layer, u, v, r, 1.5 if r > 0.9 * px else 1.0)
        att += layer
        for _ in range(p.touching_blobs):
            s = rng.uniform(s_lo, s_hi)
            c = st.camera.project(st.phantom.point_at(s)) + rng.normal(0, 1.0 * px, 2)
            r = rng.uniform(2.0, 5.0) * px
            att += np.float32(rng.uniform(0.1, 0.3)) * np.exp(-((xx - c[0]) ** 2 + (yy - c[1]) ** 2) / np.float32(2 * r * r))
        # exposure: vignetting and the collimator edge
        rr = ((xx - w / 2) ** 2 + (yy - h / 2) ** 2) / np.float32((w / 2) ** 2 * 2)
        E = (1.0 - p.vignette * rr**1.5).astype(np.float32)
        self.collimator_line: tuple[np.ndarray, np.ndarray] | None = None
        if p.collimator:
            s = rng.uniform(s_lo + 0.3 * (s_hi - s_lo), s_hi - 0.3 * (s_hi - s_lo))
            c = st.camera.project(st.phantom.point_at(s))
            ang = rng.uniform(0, math.pi)
            nrm = np.array([math.cos(ang), math.sin(ang)], np.float32)
            sd = (xx - c[0]) * nrm[0] + (yy - c[1]) * nrm[1]
            edge = np.clip(sd / 2.0, 0.0, 1.0)
            glow = np.exp(-(sd**2) / 8.0)
            E = E * (1.0 + np.float32(p.collimator_gain) * edge) + np.float32(0.4) * glow.astype(np.float32)
            self.collimator_line = (c, nrm)
        self.sheath_px = None
        self.static_T = (E * np.exp(-att)).astype(np.float32)
        # the anti-scatter grid: a fixed fine sinusoid (relative modulation)
        if p.grid_amp > 0:
            ang = rng.uniform(0, math.pi)
            g = 1.0 + p.grid_amp * np.sin(2 * math.pi / p.grid_period_px * (xx * math.cos(ang) + yy * math.sin(ang)))
            self.static_T *= g.astype(np.float32)
        self.bad_cols = rng.integers(0, w, size=int(rng.integers(0, 4))) if p.line_noise > 0 else np.zeros(0, int)
        # the display white: random, but the brightest 0.5 % of the field (a collimator's glow)
        # stays just below saturation, as an auto-exposure would keep it
        self.white = min(float(rng.uniform(170.0, 230.0)), 245.0 / max(1e-3, float(np.percentile(self.static_T[::4, ::4], 99.5))))
        self._row_offsets = np.zeros(h, np.float32)
        brng = np.random.default_rng(rng.integers(0, 2**63))
        self._bank = [brng.standard_normal((h + 64, w + 64), dtype=np.float32) for _ in range(3)]

    def _bank_view(self, rng: np.random.Generator) -> np.ndarray:
        """A random view of a precomputed white N(0, 1) field (no per-frame 1024^2 normal draw)."""
        f = self._bank[int(rng.integers(len(self._bank)))]
        oy, ox = (int(x) for x in rng.integers(0, 65, size=2))
        return f[oy : oy + self.size, ox : ox + self.size]

    def _tangent_px(self, s: float) -> np.ndarray:
        ph, cam = self.setup.phantom, self.setup.camera
        a, b = cam.project(np.vstack([ph.point_at(max(0.0, s - 0.5)), ph.point_at(min(ph.length_mm, s + 0.5))]))
        d = b - a
        return d / (np.linalg.norm(d) + 1e-12)

    def render(self, s_mm: float, prev_s_mm: float | None, rng: np.random.Generator) -> tuple[np.ndarray, tuple[float, float], tuple[float, float, float, float]]:
        p, h, w = self.p, self.size, self.size
        px = 1.0 / self.mmpp
        T = self.static_T.copy()
        ph, cam = self.setup.phantom, self.setup.camera
        c = cam.project(ph.point_at(s_mm))
        tng = self._tangent_px(s_mm)
        cos_t = math.cos(math.radians(p.tilt_deg))
        half_len = 0.5 * (p.robot_length_mm * cos_t + p.robot_diameter_mm * math.sin(math.radians(p.tilt_deg))) * px
        half_wid = 0.5 * p.robot_diameter_mm * px
        # sheath: two faint walls along the vessel behind the robot
        if p.sheath:
            s_end = s_mm - 0.5 * p.robot_length_mm - 1.5
            sel = self.centerline_s < s_end
            if sel.sum() > 3:
                pts = self.centerline_px[sel][-160:]  # the last 40 mm (0.25 mm steps)
                layer = np.zeros((h, w), np.float32)
                q = np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)
                cv2.polylines(layer, [q], False, 1.0, thickness=max(1, int(round(1.6 * half_wid))), lineType=cv2.LINE_AA, shift=4)
                T *= np.exp(-0.08 * layer)
        # the robot, 3x3 supersampled in a window; motion blur = the average over the pulse's path
        mot = np.zeros(2)
        if prev_s_mm is not None:
            mot = c - cam.project(ph.point_at(prev_s_mm))
        blur_dir = mot / (np.linalg.norm(mot) + 1e-9) if np.linalg.norm(mot) > 1e-6 else tng
        blur_len = p.motion_blur_px
        R = half_len + half_wid + blur_len + 4
        u0, u1 = max(0, int(c[0] - R)), min(w, int(c[0] + R) + 1)
        v0, v1 = max(0, int(c[1] - R)), min(h, int(c[1] + R) + 1)
        ss = 3
        offs = (np.arange(ss) + 0.5) / ss - 0.5
        X = (np.arange(u0, u1)[:, None] + offs[None, :]).ravel()
        Y = (np.arange(v0, v1)[:, None] + offs[None, :]).ravel()
        XX, YY = np.meshgrid(X, Y)
        mu = -math.log(max(1e-6, 1.0 - p.contrast))
        n_steps = 1 + int(math.ceil(blur_len))
        line = np.zeros_like(XX)
        for k in range(n_steps):
            f = (k / max(1, n_steps - 1) - 0.5) * blur_len if n_steps > 1 else 0.0
            cx, cy = c[0] + f * blur_dir[0], c[1] + f * blur_dir[1]
            a = (XX - cx) * tng[0] + (YY - cy) * tng[1]
            b = -(XX - cx) * tng[1] + (YY - cy) * tng[0]
            line += robot_attenuation(p.shape, a, b, half_len, half_wid, p.coil_turns, cos_t)
        line /= n_steps
        t_rob = np.exp(-mu * line).reshape(v1 - v0, ss, u1 - u0, ss).mean(axis=(1, 3)).astype(np.float32)
        T[v0:v1, u0:u1] *= t_rob
        mask = t_rob < 1.0 - 0.5 * (1.0 - float(t_rob.min())) if t_rob.size else None
        if mask is not None and mask.any():
            ys, xs = np.nonzero(mask)
            bbox = (float(u0 + xs.min()), float(v0 + ys.min()), float(u0 + xs.max()), float(v0 + ys.max()))
        else:
            bbox = (float(c[0]), float(c[1]), float(c[0]), float(c[1]))
        # detector blur: a 3x3 box then a small Gaussian (the bench uses one Gaussian)
        if p.psf_px > 0:
            T = cv2.blur(T, (3, 3))
            T = cv2.GaussianBlur(T, (0, 0), max(0.3, p.psf_px - 0.5))
        gain = max(0.3, 1.0 + p.flicker * float(rng.standard_normal()))
        lam = T * np.float32(p.quanta_per_px * gain)
        np.maximum(lam, 0.0, out=lam)
        # shot noise: exact Poisson counts in a window around the robot (where the detectors look
        # hardest); elsewhere the normal approximation from a bank of white fields at a random
        # offset (numpy's Poisson costs ~130 ms for a 1024^2 frame here, the bank ~5 ms)
        n1 = self._bank_view(rng)
        counts = lam + np.sqrt(lam) * n1
        W = 160
        pu0, pu1 = max(0, int(c[0]) - W), min(w, int(c[0]) + W)
        pv0, pv1 = max(0, int(c[1]) - W), min(h, int(c[1]) + W)
        counts[pv0:pv1, pu0:pu1] = rng.poisson(lam[pv0:pv1, pu0:pu1])
        img = counts * np.float32(self.white / p.quanta_per_px)
        img += np.float32(p.electronic_sd) * self._bank_view(rng)
        if p.line_noise > 0:
            self._row_offsets = (0.7 * self._row_offsets + rng.normal(0.0, p.line_noise, h).astype(np.float32))
            img += self._row_offsets[:, None]
            if len(self.bad_cols):
                img[:, self.bad_cols] += np.float32(3.0 * p.line_noise)
        return np.clip(img + 0.5, 0, 255).astype(np.uint8), (float(c[0]), float(c[1])), bbox


def make_sequence(variant: Variant | str, phantom: Phantom | str, seed: int, n_frames: int, image_size: int = 1024,
                  params: VariantParams | None = None) -> tuple[SequenceSetup, Iterator[VariantFrame]]:
    """One variant sequence: the setup (camera, registration, twin) and a lazy frame iterator.

    The robot travels along the in-view stretch of the vessel, reversing at its ends, with a
    speed that varies smoothly (and stops now and then) around ``speed_mm_per_frame``.
    """
    v = VARIANTS[variant] if isinstance(variant, str) else variant
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5A1F7]))
    p = params or v.draw(rng)
    st = setup_sequence(p, phantom, rng, image_size)
    ren = VariantRenderer(st, int(rng.integers(0, 2**31)))
    frame_rng = np.random.default_rng(rng.integers(0, 2**63))

    def frames() -> Iterator[VariantFrame]:
        s_lo, s_hi = st.s_range_mm
        s = float(frame_rng.uniform(s_lo, s_hi))
        direction = 1.0 if frame_rng.random() < 0.5 else -1.0
        prev = None
        phase = frame_rng.uniform(0, 6.3)
        for i in range(n_frames):
            img, uv, bbox = ren.render(s, prev, frame_rng)
            inside = 0 <= uv[0] <= image_size - 1 and 0 <= uv[1] <= image_size - 1
            yield VariantFrame(img, uv if inside else None, bbox if inside else None, s, i)
            prev = s
            speed = p.speed_mm_per_frame * max(0.0, 0.6 + 0.8 * math.sin(0.05 * i + phase))
            s += direction * speed
            if s > s_hi or s < s_lo:
                direction = -direction
                s = min(max(s, s_lo), s_hi)

    return st, frames()


def randomised(rng: np.random.Generator) -> VariantParams:
    """Parameters drawn from :data:`RANDOMISATION` (all variants' ranges together)."""
    return _draw(RANDOMISATION, rng)


# -- small drawing helpers --------------------------------------------------------------------

def _dist_to_polyline(pts: np.ndarray, w: int, h: int) -> np.ndarray:
    mask = np.full((h, w), 255, np.uint8)
    q = np.round(pts).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [q], False, 0, 1)
    return cv2.distanceTransform(mask, cv2.DIST_L2, 5)


def _disc_chord(layer: np.ndarray, u: float, v: float, r: float, value: float) -> None:
    h, w = layer.shape
    R = int(math.ceil(r)) + 2
    x0, x1, y0, y1 = max(0, int(u) - R), min(w, int(u) + R + 1), max(0, int(v) - R), min(h, int(v) + R + 1)
    if x1 <= x0 or y1 <= y0:
        return
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
    d2 = ((xx - u) ** 2 + (yy - v) ** 2) / max(r * r, 1e-6)
    layer[y0:y1, x0:x1] += np.float32(value) * np.sqrt(np.clip(1.0 - d2, 0.0, None))


__all__ = ["RANDOMISATION", "SHAPES", "VARIANTS", "SequenceSetup", "Variant", "VariantFrame", "VariantParams", "VariantRenderer",
           "make_sequence", "randomised", "robot_attenuation", "setup_sequence", "twin_from_phantom"]
