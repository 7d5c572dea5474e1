"""Labelled training frames for the robot detector, rendered by the simulator (scenes only).

:class:`SimFrames` renders scenes with :class:`vistad.sim.carm.CArmRenderer` (and, for
``variant_fraction`` of them, the second image model :mod:`vistad.sim.xray_variants`);
:func:`write_dataset` hands them to the format writer :func:`vistad.detector.dataset.write_dataset`
(crops, YOLO labels, ``data.yaml``, manifest), which knows nothing of the simulator. The
evaluation is :mod:`vistad.detector.evaluate`; :func:`evaluate_detector` here feeds it the
held-out sequences.

Domain randomisation (per scene unless noted; what the renderer lacks is composed here):

* geometry: phantom (the library's and random smooth curves), C-arm magnification and pixel
  pitch (robot ~6-13 px wide), isocentre offset, oblique views up to 30 deg;
* robot: length, diameter, contrast; per frame its arc length and its axis tilted 0-90 deg out of
  the image plane toward the ray (foreshortening: 90 deg is end-on), with some in-plane jitter;
* noise (dose), PSF blur, anatomy (seed, strength, offset), heel gradient, exposure flicker,
  fiducial spheres (default plate and random extra markers), guidewires;
* post-processing per frame: extra instruments (catheters, wires, ECG leads, clips), bone-like
  bands and soft blobs that partially occlude the robot (multiplicative, as X-ray attenuation
  is), motion blur, extra noise, exposure gain/offset, gamma, inversion, and crops of random size
  and aspect (216-1024 px) that contain the whole robot or none of it.

Every frame of one scene goes to the same split. Everything is deterministic in the seed.
:func:`render_sequence` renders the held-out evaluation sequences (a scene family never used
for training: its own phantom curve and seeds above 2**31) for the accuracy test and benches.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any, Callable, Iterator

import cv2
import numpy as np
import structlog

from vistad.detector.dataset import DatasetSpec, LabelledFrame, write_dataset as _write_dataset, yolo_label
from vistad.detector.evaluate import EvalStats, evaluate_detector as _evaluate
from vistad.sim.carm import CArm, CArmRenderer, RenderOptions, default_fiducials_mm, phantom_isocentre_mm
from vistad.sim.phantoms import PHANTOMS, Phantom
from vistad.twin.projection import PerspectiveProjection, look_at_rotation

log = structlog.get_logger(__name__)

#: Training scene seeds are drawn below this; held-out scenes use seeds at or above it.
HELDOUT_SEED_BASE = 2**31

#: The evaluation orientations (deg out of the image plane), as in the VISTA paper.
ORIENTATIONS_DEG = (0, 15, 30, 45, 60, 75, 90)


# -- geometry helpers ----------------------------------------------------------------------------

class TiltedPhantom:
    """A phantom whose robot axis is tilted ``tilt_deg`` out of the image plane toward the ray.

    Delegates everything to ``base`` except :meth:`tangent_at`: the returned axis is
    ``cos(tilt) * t_perp + sin(tilt) * ray`` with ``ray`` the unit direction from the X-ray
    source to c(s) and ``t_perp`` the vessel tangent's component across the ray (rotated by
    ``inplane_deg`` about the ray), so 0 deg is the full projected length and 90 deg is end-on.
    The renderer only uses the axis for the robot capsule; the lumen comes from :meth:`sample`.
    Set ``tilt_deg`` / ``inplane_deg`` between frames (the renderer is stateless per frame).
    """

    def __init__(self, base: Phantom, source_mm: np.ndarray, tilt_deg: float = 0.0, inplane_deg: float = 0.0) -> None:
        self.base = base
        self.source_mm = np.asarray(source_mm, dtype=float)
        self.tilt_deg = float(tilt_deg)
        self.inplane_deg = float(inplane_deg)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.base, name)

    @property
    def length_mm(self) -> float:
        return self.base.length_mm

    @property
    def lumen_radius_mm(self) -> float:
        return self.base.lumen_radius_mm

    def point_at(self, s_mm: Any) -> np.ndarray:
        return self.base.point_at(s_mm)

    def sample(self, step_mm: float = 0.25) -> np.ndarray:
        return self.base.sample(step_mm)

    def tangent_at(self, s_mm: Any) -> np.ndarray:
        t = np.asarray(self.base.tangent_at(s_mm), dtype=float)
        if np.ndim(s_mm) != 0:
            return np.stack([self.tangent_at(float(x)) for x in np.atleast_1d(s_mm)])
        c = np.asarray(self.base.point_at(s_mm), dtype=float)
        ray = c - self.source_mm
        ray /= np.linalg.norm(ray)
        perp = t - (t @ ray) * ray
        n = np.linalg.norm(perp)
        if n < 1e-9:  # the vessel itself runs along the ray: any perpendicular will do
            perp = np.cross(ray, [1.0, 0.0, 0.0] if abs(ray[0]) < 0.9 else [0.0, 1.0, 0.0])
            n = np.linalg.norm(perp)
        perp /= n
        if self.inplane_deg:
            a = math.radians(self.inplane_deg)
            perp = math.cos(a) * perp + math.sin(a) * np.cross(ray, perp)
        a = math.radians(self.tilt_deg)
        axis = math.cos(a) * perp + math.sin(a) * ray
        return axis / np.linalg.norm(axis)


def random_curve_phantom(rng: np.random.Generator, name: str = "random") -> Phantom:
    """A smooth random vessel 60-160 mm long: a few low-frequency Fourier modes, mostly planar."""
    length = rng.uniform(60.0, 160.0)
    k = int(rng.integers(1, 4))
    amp_y = rng.uniform(0.0, 0.25, size=k) * length / (np.arange(k) + 1)
    amp_z = rng.uniform(0.0, 0.08, size=k) * length / (np.arange(k) + 1)
    ph_y = rng.uniform(0, 2 * math.pi, size=k)
    ph_z = rng.uniform(0, 2 * math.pi, size=k)
    rot = rng.uniform(0, 2 * math.pi)

    def curve(u: np.ndarray, length=length, amp_y=amp_y, amp_z=amp_z, ph_y=ph_y, ph_z=ph_z, rot=rot) -> np.ndarray:
        x = length * u
        y = sum(a * np.sin(math.pi * (i + 1) * u + p) for i, (a, p) in enumerate(zip(amp_y, ph_y)))
        z = sum(a * np.sin(math.pi * (i + 1) * u + p) for i, (a, p) in enumerate(zip(amp_z, ph_z)))
        c, s = math.cos(rot), math.sin(rot)
        return np.stack([c * x - s * y, s * x + c * y, z], axis=1)

    return Phantom(name, curve, _dense_n=4001)


def heldout_phantom() -> Phantom:
    """The evaluation vessel: a curve family used nowhere in training (a flattened figure-S)."""

    def curve(u: np.ndarray) -> np.ndarray:
        a = 2.2 * math.pi * u
        return np.stack([110.0 * u - 8.0 * np.sin(a), 16.0 * np.sin(a) + 6.0 * np.sin(3.1 * a), 3.0 * np.cos(a)], axis=1)

    return Phantom("heldout_s", curve, _dense_n=4001)


def carm_view(phantom: Phantom, rng: np.random.Generator | None, image_size: int = 1024) -> tuple[PerspectiveProjection, dict[str, float]]:
    """A C-arm looking at the phantom; random magnification, pitch, offset and obliquity when rng."""
    if rng is None:
        carm, offset, oblique, azim = CArm(image_size=(image_size, image_size)), np.zeros(3), 0.0, 0.0
    else:
        mag = rng.uniform(1.2, 1.8)
        pitch = rng.uniform(0.2, 0.4) * 1024 / image_size
        carm = CArm(pixel_pitch_mm=pitch, image_size=(image_size, image_size), magnification=mag)
        fov_mm = image_size * carm.mm_per_px_at_isocentre
        offset = np.r_[rng.uniform(-0.25, 0.25, 2) * fov_mm, 0.0]
        oblique = rng.uniform(0.0, 30.0) if rng.random() < 0.4 else 0.0
        azim = rng.uniform(0, 360)
    iso = phantom_isocentre_mm(phantom) + offset
    if oblique == 0.0:
        proj = carm.top_down(iso)
    else:
        a, b = math.radians(oblique), math.radians(azim)
        direction = np.array([math.sin(a) * math.cos(b), math.sin(a) * math.sin(b), math.cos(a)])
        source = iso + carm.sod_mm * direction
        R = look_at_rotation(source, iso, up=np.array([0.0, 1.0, 0.0]))
        proj = PerspectiveProjection(K=carm.intrinsics(), R=R, t=-R @ source, image_size=(image_size, image_size))
    mmpp = proj.mm_per_px(phantom_isocentre_mm(phantom))
    return proj, {"magnification": carm.magnification, "pixel_pitch_mm": carm.pixel_pitch_mm,
                  "oblique_deg": round(oblique, 2), "mm_per_px": round(mmpp, 4)}


# -- randomised scenes ---------------------------------------------------------------------------

@dataclass(frozen=True)
class PostFx:
    """Per-frame post-processing of a rendered frame (all applied in float, display units)."""

    gain: float = 1.0
    offset: float = 0.0
    gamma: float = 1.0
    invert: bool = False
    extra_noise: float = 0.0
    motion_blur_px: float = 0.0
    motion_angle_deg: float = 0.0


def random_render_options(rng: np.random.Generator, phantom: Phantom) -> RenderOptions:
    """Scene-level randomisation of the renderer's parameters (robot, dose, blur, anatomy)."""
    fid: list[tuple[float, float, float]] = []
    if rng.random() < 0.6:
        fid += [tuple(map(float, p)) for p in default_fiducials_mm(phantom)]
    return RenderOptions(
        seed=int(rng.integers(0, HELDOUT_SEED_BASE)),
        dose_ugy_per_frame=float(np.exp(rng.uniform(math.log(0.2), math.log(3.0)))),
        electronic_noise_quanta=float(rng.uniform(1.0, 3.5)),
        psf_sigma_px=float(rng.uniform(0.45, 1.4)),
        white_level=float(rng.uniform(150.0, 250.0)),
        robot_diameter_mm=float(rng.uniform(1.4, 2.2)),
        robot_length_mm=float(rng.uniform(3.5, 7.0)),
        robot_contrast=float(rng.uniform(0.3, 0.9)),
        lumen_contrast=float(rng.uniform(0.0, 0.12)),
        background_strength=float(rng.uniform(0.2, 1.0)),
        background_offset=float(rng.uniform(0.05, 0.5)),
        gradient=float(rng.uniform(0.0, 0.3)),
        slow_gradient=float(rng.uniform(0.0, 0.1)) if rng.random() < 0.3 else 0.0,
        flicker=float(rng.uniform(0.0, 0.06)),
        fiducials_mm=tuple(fid),
        fiducial_radius_mm=float(rng.choice([1.0, rng.uniform(1.2, 2.5)])),
        wire=bool(rng.random() < 0.35),
        wire_diameter_mm=float(rng.uniform(0.3, 0.9)),
        blob_distractor=False,  # a robot-identical capsule: only the ROI can reject it
    )


def random_postfx(rng: np.random.Generator) -> PostFx:
    return PostFx(
        gain=float(np.exp(rng.uniform(-0.25, 0.25))),
        offset=float(rng.uniform(-25.0, 25.0)),
        gamma=float(np.exp(rng.uniform(math.log(0.6), math.log(1.7)))),
        invert=bool(rng.random() < 0.12),
        extra_noise=float(rng.uniform(0.0, 6.0)) if rng.random() < 0.4 else 0.0,
        motion_blur_px=float(rng.uniform(1.0, 5.0)) if rng.random() < 0.12 else 0.0,
        motion_angle_deg=float(rng.uniform(0, 180)),
    )


def apply_postfx(img_u8: np.ndarray, fx: PostFx, rng: np.random.Generator) -> np.ndarray:
    """Exposure, motion blur, noise, gamma and inversion on a uint8 frame; returns uint8."""
    x = img_u8.astype(np.float32)
    if fx.motion_blur_px > 0:
        n = int(math.ceil(fx.motion_blur_px)) * 2 + 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        a = math.radians(fx.motion_angle_deg)
        d = fx.motion_blur_px / 2
        cv2.line(k, (int(round(c - d * math.cos(a))), int(round(c - d * math.sin(a)))),
                 (int(round(c + d * math.cos(a))), int(round(c + d * math.sin(a)))), 1.0, 1, cv2.LINE_AA)
        x = cv2.filter2D(x, -1, k / max(k.sum(), 1e-6), borderType=cv2.BORDER_REFLECT)
    x = x * fx.gain + fx.offset
    if fx.extra_noise > 0:
        x += rng.normal(0.0, fx.extra_noise, size=x.shape).astype(np.float32)
    x = np.clip(x, 0.0, 255.0) / 255.0
    if fx.gamma != 1.0:
        x = np.power(x, fx.gamma, dtype=np.float32)
    if fx.invert:
        x = 1.0 - x
    return np.clip(x * 255.0 + 0.5, 0, 255).astype(np.uint8)


def add_clutter(img_u8: np.ndarray, rng: np.random.Generator, robot_px: np.ndarray | None, mm_per_px: float,
                occlude_p: float = 0.35, near_p: float = 0.3) -> np.ndarray:
    """Instruments and anatomy composed onto a frame as extra attenuation (multiplicative).

    Catheters (two dark walls), thin wires and ECG leads, surgical clips, bone-like bands and
    soft blobs; with probability ``near_p`` a wire or catheter passes within 4 mm of the robot (or
    over it) and with probability ``occlude_p`` a band or blob lies across it (partial
    occlusion). Sizes are in mm so they scale with the view.
    """
    h, w = img_u8.shape
    att = np.zeros((h, w), np.float32)  # line integral added (mu * chord, dimensionless)
    px = 1.0 / mm_per_px

    def smooth_path(n_pts: int = 6) -> np.ndarray:
        p0 = rng.uniform([0, 0], [w, h])
        d = rng.normal(size=2)
        d /= np.linalg.norm(d) + 1e-9
        pts = [p0]
        for _ in range(n_pts):
            d = d + rng.normal(scale=0.35, size=2)
            d /= np.linalg.norm(d) + 1e-9
            pts.append(pts[-1] + d * rng.uniform(0.1, 0.3) * max(w, h))
        p = np.array(pts)
        t = np.linspace(0, 1, len(p))
        tt = np.linspace(0, 1, 200)
        return np.stack([np.interp(tt, t, p[:, 0]), np.interp(tt, t, p[:, 1])], axis=1)

    def draw_path(pts: np.ndarray, width_px: float, value: float) -> None:
        layer = np.zeros((h, w), np.float32)
        q = np.round(pts * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(layer, [q], False, 1.0, thickness=max(1, int(round(width_px))), lineType=cv2.LINE_AA, shift=4)
        att[:] += value * layer

    for _ in range(int(rng.poisson(0.5))):  # catheter: two walls 1.5-3 mm apart
        pts = smooth_path()
        width_mm = rng.uniform(1.5, 3.0)
        d = np.gradient(pts, axis=0)
        nrm = np.stack([-d[:, 1], d[:, 0]], axis=1)
        nrm /= np.linalg.norm(nrm, axis=1, keepdims=True) + 1e-9
        wall = rng.uniform(0.15, 0.6)
        for side in (-0.5, 0.5):
            draw_path(pts + side * width_mm * px * nrm, max(1.0, 0.25 * px), wall)
        draw_path(pts, width_mm * px * 0.8, wall * 0.15)
    for _ in range(int(rng.poisson(0.6))):  # wires and ECG leads
        draw_path(smooth_path(), max(1.0, rng.uniform(0.2, 0.8) * px), rng.uniform(0.2, 1.5))
    for _ in range(int(rng.poisson(0.35))):  # surgical clip: a thin V or bar, 4-9 mm long
        c = rng.uniform([0, 0], [w, h])
        a = rng.uniform(0, math.pi)
        L = rng.uniform(4.0, 9.0) * px
        spread = rng.uniform(0.0, 0.5)
        for sgn in (-1, 1):
            e = c + L * np.array([math.cos(a + sgn * spread / 2), math.sin(a + sgn * spread / 2)])
            draw_path(np.stack([c, e]), max(1.0, 0.4 * px), rng.uniform(0.6, 2.0))
    if rng.random() < 0.5:  # extra round markers (off the vessel)
        for _ in range(int(rng.integers(1, 5))):
            c = rng.uniform([0, 0], [w, h])
            r = rng.uniform(1.1, 3.0) * px
            layer = np.zeros((h, w), np.float32)
            cv2.circle(layer, (int(c[0] * 16), int(c[1] * 16)), int(r * 16), 1.0, -1, cv2.LINE_AA, shift=4)
            att[:] += rng.uniform(0.5, 2.5) * cv2.GaussianBlur(layer, (0, 0), 0.8)

    def band(center: np.ndarray, angle: float, width_px: float, value: float) -> None:
        L = 2.0 * max(w, h)
        e = np.array([math.cos(angle), math.sin(angle)]) * L
        layer = np.zeros((h, w), np.float32)
        p0, p1 = center - e, center + e
        cv2.line(layer, (int(p0[0] * 16), int(p0[1] * 16)), (int(p1[0] * 16), int(p1[1] * 16)), 1.0,
                 max(1, int(width_px)), cv2.LINE_AA, shift=4)
        sigma = max(1.0, 0.15 * width_px)
        att[:] += value * cv2.GaussianBlur(layer, (0, 0), sigma)

    def blob(center: np.ndarray, r_px: float, value: float) -> None:
        layer = np.zeros((h, w), np.float32)
        ax = (int(r_px * 16), int(r_px * rng.uniform(0.5, 1.0) * 16))
        cv2.ellipse(layer, (int(center[0] * 16), int(center[1] * 16)), ax, rng.uniform(0, 180), 0, 360, 1.0, -1,
                    cv2.LINE_AA, shift=4)
        att[:] += value * cv2.GaussianBlur(layer, (0, 0), max(1.0, 0.3 * r_px))

    for _ in range(int(rng.poisson(0.7))):  # ribs / bone edges anywhere
        band(rng.uniform([0, 0], [w, h]), rng.uniform(0, math.pi), rng.uniform(5, 25) * px, rng.uniform(0.1, 0.5))
    if robot_px is not None and rng.random() < near_p:  # a wire or catheter passing by or over the robot
        a = rng.uniform(0, math.pi)
        d = np.array([math.cos(a), math.sin(a)])
        n = np.array([-d[1], d[0]])
        tt = np.linspace(-1.0, 1.0, 80)[:, None] * rng.uniform(15.0, 60.0) * px
        bend = rng.uniform(-0.3, 0.3) * (tt / px) ** 2 / 60.0 * px
        path = robot_px + n * rng.uniform(-4.0, 4.0) * px + tt * d + bend * n
        if rng.random() < 0.7:
            draw_path(path, max(1.0, rng.uniform(0.2, 0.9) * px), rng.uniform(0.4, 2.5))
        else:
            width_mm = rng.uniform(1.5, 3.0)
            wall = rng.uniform(0.15, 0.6)
            for side in (-0.5, 0.5):
                draw_path(path + side * width_mm * px * n, max(1.0, 0.25 * px), wall)
    if robot_px is not None and rng.random() < occlude_p:  # something across the robot
        off = rng.normal(scale=3.0 * px, size=2)
        if rng.random() < 0.5:
            band(robot_px + off, rng.uniform(0, math.pi), rng.uniform(2, 12) * px, rng.uniform(0.15, 0.7))
        else:
            blob(robot_px + off, rng.uniform(1.5, 8.0) * px, rng.uniform(0.15, 0.7))
    if not att.any():
        return img_u8
    out = img_u8.astype(np.float32) * np.exp(-att)
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


# -- the frame source of `vistad detector dataset` -----------------------------------------------

class SimFrames:
    """Labelled frames of random scenes for :func:`vistad.detector.dataset.write_dataset`.

    Each scene: a phantom (the library's or a random curve), a random C-arm view and render
    options, then ``frames_per_scene`` frames with random tilt, clutter and post-processing. A
    fraction ``spec.variant_fraction`` of the scenes comes from the second image model
    (:mod:`vistad.sim.xray_variants`, parameters from its full randomisation ranges) instead.
    Deterministic in ``spec.seed``; ``scenes`` holds every scene's parameters.
    """

    generator = "vistad.sim.dataset"

    def __init__(self, spec: DatasetSpec) -> None:
        self.spec = spec
        self.scenes: list[dict[str, Any]] = []

    def __iter__(self) -> Iterator[LabelledFrame]:
        spec = self.spec
        ss = np.random.SeedSequence([int(spec.seed), 0xDA7A])
        # the split is decided per scene (frames of one scene never straddle train and val): every
        # k-th scene, starting with the second, is a validation scene
        every = max(2, int(round(1.0 / spec.val_fraction)))
        # at least two scenes, so that a tiny dataset still has a validation split
        per_scene = max(1, min(spec.frames_per_scene, spec.images // 2))
        lib = sorted(PHANTOMS)
        si = -1
        while True:
            si += 1
            if si > 20 * spec.images + 10:
                raise RuntimeError("dataset generator: no usable frames rendered; check the crop sizes")
            rng = np.random.default_rng(ss.spawn(1)[0])
            split = "val" if si % every == 1 else "train"
            if spec.variant_fraction > 0 and np.random.default_rng([int(spec.seed), si, 0x7A2]).random() < spec.variant_fraction:
                yield from self._variant_scene(si, split, rng, per_scene, lib)
                continue
            base = PHANTOMS[lib[int(rng.integers(len(lib)))]] if rng.random() < 0.5 else random_curve_phantom(rng)
            proj, view = carm_view(base, rng, spec.image_size)
            tilted = TiltedPhantom(base, proj.source_position_mm)
            opts = random_render_options(rng, base)
            renderer = CArmRenderer(proj, tilted, opts)  # type: ignore[arg-type]
            scene = {"index": si, "split": split, "phantom": base.name, **view,
                     "render": {k: v for k, v in asdict(opts).items() if k != "fiducials_mm"},
                     "fiducials": len(opts.fiducials_mm), "frames": []}
            self.scenes.append(scene)
            mmpp = view["mm_per_px"]
            for fi in range(per_scene):
                negative = rng.random() < spec.negative_fraction
                # tilt: uniform 0-90 with extra weight at the ends (end-on and in-plane are common)
                r = rng.random()
                tilt = 0.0 if r < 0.08 else 90.0 if r < 0.16 else float(rng.uniform(0.0, 90.0))
                tilted.tilt_deg = tilt
                tilted.inplane_deg = float(rng.normal(0.0, 25.0)) if rng.random() < 0.5 else 0.0
                frame_rng = np.random.default_rng(rng.integers(0, 2**63))
                s = float(rng.uniform(0.0, base.length_mm))
                robot_off = negative and rng.random() < 0.5  # half the negatives: no robot in the frame
                img, truth = renderer.render(None if robot_off else s, float(rng.uniform(0, 60)), frame_rng)
                bbox = truth["bbox_px"] if truth["visible"] else None
                if bbox is not None and (bbox[0] <= 1 or bbox[1] <= 1 or bbox[2] >= img.shape[1] - 2 or bbox[3] >= img.shape[0] - 2):
                    continue  # cut by the image edge: render another frame instead
                robot_px = np.array(truth["pixel"]) if bbox is not None else None
                img = add_clutter(img, rng, robot_px, mmpp)
                img = apply_postfx(img, random_postfx(rng), rng)
                yield LabelledFrame(img, tuple(truth["pixel"]) if bbox is not None else None, tuple(bbox) if bbox is not None else None,
                                    bbox is not None and not negative, split, f"s{si:05d}_f{fi:02d}", scene, rng,
                                    {"tilt_deg": round(tilt, 2)})

    def _variant_scene(self, si: int, split: str, rng: np.random.Generator, per_scene: int, lib: list[str]) -> Iterator[LabelledFrame]:
        from vistad.sim.xray_variants import make_sequence, randomised

        params = randomised(rng)
        phantom = PHANTOMS[lib[int(rng.integers(len(lib)))]]
        setup, frames = make_sequence("mixed", phantom, int(rng.integers(0, HELDOUT_SEED_BASE)), per_scene * 8,
                                      self.spec.image_size, params=params)
        scene = {"index": si, "split": split, "phantom": phantom.name, "model": "xray_variants", "params": params.to_json(),
                 "mm_per_px": round(setup.mm_per_px, 4), "frames": []}
        self.scenes.append(scene)
        for fi, fr in enumerate(frames):
            if fi % 8:
                continue  # every 8th frame: the robot has moved on, the noise is new
            k = fi // 8
            negative = rng.random() < self.spec.negative_fraction
            bbox = fr.bbox_px
            if bbox is not None and (bbox[0] <= 1 or bbox[1] <= 1 or bbox[2] >= fr.image.shape[1] - 2 or bbox[3] >= fr.image.shape[0] - 2):
                continue
            yield LabelledFrame(fr.image, fr.pixel, bbox, bbox is not None and not negative, split, f"s{si:05d}_f{k:02d}", scene, rng,
                                {"tilt_deg": round(params.tilt_deg, 2), "shape": params.shape})


def write_dataset(out_dir: str | Path, spec: DatasetSpec, progress: Callable[[int, int], None] | None = None) -> dict[str, Any]:
    """Render ``spec.images`` labelled crops of simulated scenes into ``out_dir`` (the manifest)."""
    spec.check()
    return _write_dataset(out_dir, spec, SimFrames(spec), progress)


# -- held-out evaluation sequences -------------------------------------------------------------

@dataclass(frozen=True)
class SequenceFrame:
    image: np.ndarray          # uint8 (H, W)
    pixel: tuple[float, float] | None   # true robot centre (u, v) px, None when not visible
    bbox_px: tuple[float, float, float, float] | None
    tilt_deg: float
    index: int


def heldout_options(seed: int, phantom: Phantom) -> RenderOptions:
    """Nominal bench parameters (PHYSICS.md 3.4) with a guidewire and the fiducial plate."""
    return RenderOptions(seed=seed, fiducials_mm=tuple(tuple(map(float, p)) for p in default_fiducials_mm(phantom)),
                         wire=True, flicker=0.02, slow_gradient=0.03)


def render_sequence(tilt_deg: float, n_frames: int, *, seed: int = HELDOUT_SEED_BASE + 1, image_size: int = 1024,
                    phantom: Phantom | None = None, options: RenderOptions | None = None,
                    s_start_frac: float = 0.1, speed_mm_per_frame: float = 0.6) -> Iterator[SequenceFrame]:
    """A held-out sequence: the robot advancing along the vessel at a fixed out-of-plane tilt.

    Defaults to :func:`heldout_phantom` and :func:`heldout_options` with a seed no training scene
    uses. The robot moves ``speed_mm_per_frame`` along the centerline (~9 mm/s at 15 fps).
    """
    if seed < HELDOUT_SEED_BASE:
        log.warning("heldout_seed_in_training_range", seed=seed)
    base = phantom or heldout_phantom()
    proj, _ = carm_view(base, None, image_size)
    tilted = TiltedPhantom(base, proj.source_position_mm, tilt_deg=tilt_deg)
    opts = options or heldout_options(seed, base)
    if options is not None and options.seed != seed:
        opts = replace(options, seed=seed)
    renderer = CArmRenderer(proj, tilted, opts)  # type: ignore[arg-type]
    rng = np.random.default_rng(np.random.SeedSequence([seed, int(round(tilt_deg * 100)), 0x5E0]))
    s = s_start_frac * base.length_mm
    for i in range(n_frames):
        img, truth = renderer.render(s, i / 15.0, rng)
        vis = bool(truth["visible"] and truth["bbox_px"] is not None)
        yield SequenceFrame(img, tuple(truth["pixel"]) if vis else None,
                            tuple(truth["bbox_px"]) if vis else None, float(tilt_deg), i)
        s = min(base.length_mm, s + speed_mm_per_frame)


__all__ = [
    "DatasetSpec",
    "HELDOUT_SEED_BASE",
    "SimFrames",
    "ORIENTATIONS_DEG",
    "PostFx",
    "SequenceFrame",
    "TiltedPhantom",
    "add_clutter",
    "apply_postfx",
    "carm_view",
    "EvalStats",
    "evaluate_detector",
    "heldout_options",
    "heldout_roi_px",
    "heldout_phantom",
    "yolo_label",
    "random_curve_phantom",
    "random_render_options",
    "render_sequence",
    "write_dataset",
]


# -- evaluation on held-out sequences -----------------------------------------------------------

def heldout_roi_px(margin_px: float = 40.0, image_size: int = 1024, phantom: Phantom | None = None) -> tuple[float, float, float, float]:
    """An operator's ROI for the held-out scene: the vessel's projected bounding box plus a margin."""
    base = phantom or heldout_phantom()
    proj, _ = carm_view(base, None, image_size)
    uv = proj.project(base.sample(1.0))
    u0, v0 = np.maximum(0.0, uv.min(axis=0) - margin_px)
    u1, v1 = np.minimum(image_size - 1.0, uv.max(axis=0) + margin_px)
    return (float(u0), float(v0), float(u1), float(v1))


def evaluate_detector(detect: Callable[[np.ndarray, Any], list[Any]], orientations: tuple[float, ...] = ORIENTATIONS_DEG,
                      n_frames: int = 30, *, seed: int = HELDOUT_SEED_BASE + 1, match_px: float = 6.0,
                      hint_radius_px: float = 40.0, track: bool = True,
                      timer: Callable[[], float] | None = None) -> dict[float, EvalStats]:
    """:func:`vistad.detector.evaluate.evaluate_detector` on the held-out sequences (:func:`render_sequence`)."""
    return _evaluate(detect, lambda tilt: render_sequence(tilt, n_frames, seed=seed), orientations, match_px=match_px,
                     hint_radius_px=hint_radius_px, track=track, timer=timer)
