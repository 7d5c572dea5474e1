"""The simulated C-arm: the simulator's TRUE camera and a fast fluoroscopy renderer.

Geometry (PHYSICS.md 3.2): a single-plane cone-beam C-arm with the source-image distance
``sid_mm`` ~ 1000 mm, a 1024 x 1024 display matrix of ``pixel_pitch_mm`` = 0.28 mm (2x2
binned flat panel) and a magnification SID/SOD = 1.4, so one pixel is 0.2 mm at the object
(the 1.8 mm robot is ~9 px wide). :func:`default_carm_for` points it top-down at a phantom: the
beam runs along twin -z, image +u along twin +x and image +v along twin -y.

Image formation (PHYSICS.md 3.4), per pixel, in detector "exposure" units (1 = unattenuated):

* transmission ``T = exp(-sum mu_i * chord_i)`` through smooth anatomy-like background, the faint
  contrast-free lumen, fiducial spheres, the optional wire, and the robot capsule whose line
  integral is its exact ray chord times ``mu = -ln(1 - C) / d`` (contrast C = 0.6 through the
  full d = 1.8 mm chord, less off the centreline);
* quanta per pixel ``N = q0 * K_det * A_px * DQE`` with the detector air kerma ``K_det`` =
  ``detector_fraction`` (0.0385, i.e. 30 nGy per 0.78 uGy reference dose [E]) times the
  reference dose per frame;
* counts ~ Poisson(N E T) plus electronic noise, then a Gaussian PSF (sigma 0.7 px);
* display: ``uint8 = white_level * g * E * T + noise``, radiopaque = dark, where E is a static
  heel-effect gradient (and optionally a slowly varying one) and g the per-frame exposure flicker.

Speed approximations (the renderer feeds a 15-30 fps loop; goal <= 10 ms per 1024 x 1024 frame):

* everything static (background, lumen, fiducials, wire, PSF) is rendered and blurred once;
* Poisson noise is replaced by its Gaussian approximation ``sqrt(N E T + sigma_e^2) * n`` where
  ``n`` is white N(0, 1) noise already blurred by the PSF, taken from a small bank of
  precomputed fields at a random offset (a view, no copy) and a random sign. Shifts of >= 3 px
  are uncorrelated after the PSF, so consecutive frames get independent-looking noise.
  Blurring the noise and not the signal's sqrt scaling is exact where T is smooth on the PSF
  scale, i.e. everywhere but the sharp edges of the robot and markers;
* the robot (and the blob distractor) is ray-traced only inside a small window around its
  projection (2 x 2 supersampled, PSF-blurred locally) and pasted over the static frame.

The renderer is stateless per frame: ``render(s_mm, t, rng)`` depends only on its arguments and
the scene seed, so frames are deterministic by seed and it may be called from any one thread.
The recursive temporal filter of real units (PHYSICS 3.2) is not modelled.
"""

from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Sequence

import cv2
import numpy as np

from vistad.sim.phantoms import Phantom
from vistad.twin.projection import PerspectiveProjection, c_arm_intrinsics

# -- dose (PHYSICS 3.1 / 3.3) ------------------------------------------------------------------

D15_UGY_PER_FRAME = 0.78  # reference air kerma per frame at 15 pps [B/D]


def dose_per_frame_ugy(fps: float) -> float:
    """Reference air kerma per fired frame (uGy): D15 * (15 / fps)^0.25 (PHYSICS 3.1)."""
    if not (math.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps!r}")
    return D15_UGY_PER_FRAME * (15.0 / fps) ** 0.25


# -- geometry ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class CArm:
    """The true C-arm geometry (mm, px). ``pixel_pitch_mm`` is the detector-plane pixel size."""

    sid_mm: float = 1000.0
    pixel_pitch_mm: float = 0.28
    image_size: tuple[int, int] = (1024, 1024)  # (width, height) px
    magnification: float = 1.4

    @property
    def sod_mm(self) -> float:
        """Source to isocentre (object) distance."""
        return self.sid_mm / self.magnification

    @property
    def mm_per_px_at_isocentre(self) -> float:
        return self.pixel_pitch_mm / self.magnification

    def intrinsics(self) -> np.ndarray:
        return c_arm_intrinsics(self.sid_mm, self.pixel_pitch_mm, self.image_size)

    def top_down(self, isocentre_mm: Sequence[float]) -> PerspectiveProjection:
        """Source on twin +z above ``isocentre_mm``, beam along -z; u = +x, v = -y."""
        R = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        source = np.asarray(isocentre_mm, dtype=float) + np.array([0.0, 0.0, self.sod_mm])
        return PerspectiveProjection(K=self.intrinsics(), R=R, t=-R @ source, image_size=tuple(self.image_size))


def phantom_isocentre_mm(phantom: Phantom) -> np.ndarray:
    """The centre of the phantom centreline's bounding box (twin mm)."""
    p = phantom.sample(1.0)
    return 0.5 * (p.min(axis=0) + p.max(axis=0))


def default_carm_for(phantom: Phantom, image_size: tuple[int, int] = (1024, 1024), carm: CArm | None = None) -> PerspectiveProjection:
    """The true camera for a phantom: top-down (along twin -z) at its bounding-box centre.

    A non-default ``image_size`` keeps the field of view (the pixel pitch scales, as binning
    would), so a phantom framed at 1024 px is framed the same at 512 px.
    """
    carm = carm or CArm()
    w, h = int(image_size[0]), int(image_size[1])
    if (w, h) != tuple(carm.image_size):
        carm = CArm(carm.sid_mm, carm.pixel_pitch_mm * carm.image_size[0] / w, (w, h), carm.magnification)
    return carm.top_down(phantom_isocentre_mm(phantom))


def default_fiducials_mm(phantom: Phantom) -> np.ndarray:
    """Eight marker positions around a phantom (twin mm), off the vessel and not coplanar.

    Two rows of four beside the phantom's y extent, alternating 5 mm below / above its z extent
    (a marker plate with risers), so both the perspective and the affine fit are well posed.
    """
    p = phantom.sample(1.0)
    lo, hi = p.min(axis=0), p.max(axis=0)
    xs = np.linspace(lo[0], hi[0], 4)
    zl, zh = lo[2] - 5.0, hi[2] + 5.0
    pts = []
    for row, y in enumerate((lo[1] - 10.0, hi[1] + 10.0)):
        for k, x in enumerate(xs):
            pts.append([x, y, zl if (k + row) % 2 == 0 else zh])
    return np.array(pts)


# -- renderer ----------------------------------------------------------------------------------

# static scenes by (projection, options), with the phantom they were built for; a few kept
_RAY_TILE_PX = 32     # capsule rays are traced in blocks of whole tiles (CArmRenderer._ray_block)
_SCENES: dict[tuple, tuple[Phantom, dict[str, Any]]] = {}
_SCENES_KEPT = 2

@dataclass(frozen=True)
class RenderOptions:
    """Scene and detector parameters. Lengths in mm unless ``_px``; contrasts are 1 - T."""

    seed: int = 0                        # the static scene (background, wire, distractor track)
    sid_mm: float = 1000.0               # source-image distance of the projection's K (for the pitch)
    dose_ugy_per_frame: float = D15_UGY_PER_FRAME   # reference air kerma per frame
    detector_fraction: float = 30.0 / 780.0         # detector kerma / reference kerma [E]
    q0_per_mm2_ugy: float = 30174.0      # quanta per mm^2 per uGy, RQA5 [E]
    dqe: float = 0.6
    electronic_noise_quanta: float = 2.0
    noise: bool = True
    psf_sigma_px: float = 0.7
    white_level: float = 235.0           # display value of an unattenuated, unflickered pixel
    robot_diameter_mm: float = 1.8
    robot_length_mm: float = 5.0
    robot_contrast: float = 0.6          # through the full diameter chord
    lumen_contrast: float = 0.03         # contrast-free lumen: nearly invisible
    background_strength: float = 0.6     # peak-to-peak line integral of the anatomy field
    background_offset: float = 0.25
    gradient: float = 0.12               # static heel-effect ramp (relative, across the image)
    slow_gradient: float = 0.0           # amplitude of a slowly drifting ramp (0 = off)
    slow_gradient_period_s: float = 20.0
    flicker: float = 0.0                 # relative s.d. of the per-frame exposure (0 = off)
    fiducials_mm: tuple[tuple[float, float, float], ...] = ()
    fiducial_radius_mm: float = 1.0
    fiducial_mu_per_mm: float = 1.5      # steel ball, ~0.95 contrast through the centre
    wire: bool = False                   # a long thin guidewire across the field
    wire_diameter_mm: float = 0.46       # 0.018" guidewire
    wire_mu_per_mm: float = 3.0          # steel/platinum-tipped: dark where it is thick enough
    blob_distractor: bool = False        # a robot-sized dark object present for some frames
    blob_on_s: float = 2.0
    blob_period_s: float = 7.0
    noise_bank: int = 4
    noise_pad_px: int = 48


class CArmRenderer:
    """Renders fluoroscopy frames of a phantom with the robot at arc length s.

    ``projection`` is the TRUE camera (twin mm -> px); ``phantom`` gives the true centreline.
    Construction precomputes the static scene (~0.1-0.3 s); :meth:`render` is the fast path.
    """

    def __init__(self, projection: PerspectiveProjection, phantom: Phantom, options: RenderOptions | None = None) -> None:
        self.projection = projection
        self.phantom = phantom
        self.options = opt = options or RenderOptions()
        self.width, self.height = int(projection.image_size[0]), int(projection.image_size[1])
        self._Kinv = np.linalg.inv(projection.K)
        self._source = projection.source_position_mm
        self._rng_scene = np.random.default_rng(np.random.SeedSequence([int(opt.seed), 0x5CA7]))
        self._iso = phantom_isocentre_mm(phantom)
        # detector pixel pitch from K (f = SID / pitch): quanta scale with the detector pixel area
        self.pixel_pitch_mm = opt.sid_mm / (0.5 * (projection.K[0, 0] + projection.K[1, 1]))
        k_det = opt.dose_ugy_per_frame * opt.detector_fraction
        self.quanta_per_px = opt.q0_per_mm2_ugy * k_det * self.pixel_pitch_mm**2 * opt.dqe
        self.robot_mu_per_mm = -math.log(max(1e-6, 1.0 - opt.robot_contrast)) / opt.robot_diameter_mm
        self._ray_tiles: dict[tuple[int, int, int, int, int], tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self._ahead: tuple[dict, Any] | None = None        # (generator state, future) of prefetch()
        self._ahead_pool: ThreadPoolExecutor | None = None
        # The static scene depends only on these: a process that renders run after run (a sweep
        # worker, the closed-loop bench) builds it once (~2 % of a bench run each time).
        key = (projection.K.tobytes(), projection.R.tobytes(), np.asarray(projection.t, dtype=float).tobytes(),
               tuple(projection.image_size), projection.model, opt)
        cached = _SCENES.get(key)
        if cached is not None and cached[0] is phantom:
            vars(self).update(cached[1])
        else:
            before = set(vars(self))
            self._build_static()
            self._build_noise_bank()
            self._build_distractors()
            scene = {k: v for k, v in vars(self).items() if k not in before}
            for v in [*scene.values(), *scene.get("_bank", ())]:
                if isinstance(v, np.ndarray):
                    v.setflags(write=False)   # shared by every renderer of this scene
            _SCENES[key] = (phantom, scene)
            while len(_SCENES) > _SCENES_KEPT:
                _SCENES.pop(next(iter(_SCENES)))
        self._tls = threading.local()

    # -- static scene ------------------------------------------------------------------------
    def _build_static(self) -> None:
        opt, w, h = self.options, self.width, self.height
        rng = self._rng_scene
        # anatomy: a multi-scale smooth random field at quarter resolution, upsampled
        sw, sh = max(8, w // 4), max(8, h // 4)
        field_lo = np.zeros((sh, sw), np.float32)
        for sigma, weight in ((2.0, 0.25), (8.0, 0.45), (24.0, 0.9)):
            n = rng.standard_normal((sh, sw)).astype(np.float32)
            n = cv2.GaussianBlur(n, (0, 0), sigma, borderType=cv2.BORDER_REFLECT)
            n /= max(1e-6, float(n.std()))
            field_lo += weight * n
        field_lo -= field_lo.min()
        field_lo /= max(1e-6, float(field_lo.max()))
        anatomy = cv2.resize(field_lo, (w, h), interpolation=cv2.INTER_CUBIC)
        line_integral = opt.background_offset + opt.background_strength * anatomy

        # the faint lumen: chord of the tube from the projected centreline's distance map
        if opt.lumen_contrast > 0:
            pts = self.projection.project(self.phantom.sample(0.5))
            r_px = self.phantom.lumen_radius_mm / self.projection.mm_per_px(self._iso)
            d = _distance_to_polyline_px(pts, w, h)
            chord_mm = 2.0 * np.sqrt(np.maximum(0.0, r_px**2 - d**2)) * (self.phantom.lumen_radius_mm / r_px)
            mu = -math.log(1.0 - opt.lumen_contrast) / (2.0 * self.phantom.lumen_radius_mm)
            line_integral += (mu * chord_mm).astype(np.float32)

        # the guidewire: a smooth random curve crossing part of the field
        self.wire_px = np.zeros((0, 2))
        if opt.wire:
            self.wire_px = self._wire_polyline(rng)
            mmpp = self.projection.mm_per_px(self._iso)
            r_px = 0.5 * opt.wire_diameter_mm / mmpp
            d = _distance_to_polyline_px(self.wire_px, w, h)
            chord_mm = 2.0 * np.sqrt(np.maximum(0.0, r_px**2 - d**2)) * mmpp
            line_integral += (opt.wire_mu_per_mm * chord_mm).astype(np.float32)

        T = np.exp(-line_integral).astype(np.float32)
        # fiducial spheres: exact ray chords, 4x4 supersampled in a small window each
        self.fiducials_mm = np.asarray(opt.fiducials_mm, dtype=float).reshape(-1, 3)
        self.fiducials_px = self.projection.project(self.fiducials_mm) if len(self.fiducials_mm) else np.zeros((0, 2))
        for c in self.fiducials_mm:
            self._paste_sphere(T, c, opt.fiducial_radius_mm, opt.fiducial_mu_per_mm)
        if opt.psf_sigma_px > 0:
            T = cv2.GaussianBlur(T, (0, 0), opt.psf_sigma_px, borderType=cv2.BORDER_REFLECT)

        # exposure: a static heel-effect ramp along u and a faint vignette
        uu = (np.arange(w, dtype=np.float32) - (w - 1) / 2) / w
        vv = (np.arange(h, dtype=np.float32) - (h - 1) / 2) / h
        E = (1.0 + opt.gradient * uu[None, :]) * (1.0 - 0.5 * opt.gradient * (vv[:, None] ** 2 * 4 + uu[None, :] ** 2 * 4))
        if opt.slow_gradient > 0:
            self._ramp_u = np.ascontiguousarray(np.broadcast_to(uu[None, :], (h, w)), dtype=np.float32)
            self._ramp_v = np.ascontiguousarray(np.broadcast_to(vv[:, None], (h, w)), dtype=np.float32)
        self.exposure = (E * T).astype(np.float32)  # E * T, in units of the unattenuated exposure
        N = self.quanta_per_px
        self._base = (opt.white_level * self.exposure).astype(np.float32)
        self._sd = (opt.white_level * np.sqrt(self.exposure * N + opt.electronic_noise_quanta**2) / N).astype(np.float32)
        self._base_u8 = _to_display(self._base.copy(), 1.0)   # the frame without noise and robot

    def _wire_polyline(self, rng: np.random.Generator) -> np.ndarray:
        w, h = self.width, self.height
        # enters from a random edge, meanders through the middle third
        a = rng.uniform(0, 2 * math.pi)
        c = np.array([w / 2, h / 2]) + rng.uniform(-0.2, 0.2, 2) * np.array([w, h])
        d = np.array([math.cos(a), math.sin(a)])
        n = np.array([-d[1], d[0]])
        tt = np.linspace(-0.45, 0.25, 200) * max(w, h)
        bend = rng.uniform(-0.15, 0.15) * max(w, h)
        pts = c + tt[:, None] * d + (bend * (tt / max(w, h)) ** 2 * 4)[:, None] * n
        return pts

    def _paste_sphere(self, T: np.ndarray, centre_mm: np.ndarray, radius_mm: float, mu: float) -> None:
        uv = self.projection.project(centre_mm)
        r_px = radius_mm / self.projection.mm_per_px(centre_mm)
        u0, u1 = int(math.floor(uv[0] - r_px - 2)), int(math.ceil(uv[0] + r_px + 2))
        v0, v1 = int(math.floor(uv[1] - r_px - 2)), int(math.ceil(uv[1] + r_px + 2))
        u0, v0 = max(0, u0), max(0, v0)
        u1, v1 = min(self.width - 1, u1), min(self.height - 1, v1)
        if u1 < u0 or v1 < v0:
            return
        ss = 4
        o, d = self._trace_rays(u0, v0, u1, v1, ss)
        w_ = o - centre_mm  # the rays share the source as origin
        b = d @ w_
        cc = float(w_ @ w_) - radius_mm**2
        disc = np.maximum(0.0, b * b - cc)
        chord = 2.0 * np.sqrt(disc)
        t = np.exp(-mu * chord)
        t = t.reshape(v1 - v0 + 1, ss, u1 - u0 + 1, ss).mean(axis=(1, 3))
        T[v0 : v1 + 1, u0 : u1 + 1] *= t.astype(np.float32)

    def _ray_block(self, u0: int, v0: int, u1: int, v1: int, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Unit ray directions (twin frame x, y, z components; rows along v) through the ss x ss
        sub-pixel centres of pixels u0..u1, v0..v1: read-only views into a cached block of whole
        _RAY_TILE_PX tiles. The robot's window moves by a pixel every few frames: tracing its rays
        afresh each frame was ~10 % of a render; a tile is traced once per ~30 frames. The
        directions are elementwise in (u, v), so a view equals a fresh trace exactly."""
        t = _RAY_TILE_PX
        tu0, tv0 = (u0 // t) * t, (v0 // t) * t
        tu1, tv1 = min(self.width - 1, (u1 // t + 1) * t - 1), min(self.height - 1, (v1 // t + 1) * t - 1)
        key = (tu0, tv0, tu1, tv1, ss)
        tile = self._ray_tiles.get(key)
        if tile is None:
            tile = self._trace_ray_components(tu0, tv0, tu1, tv1, ss)
            if len(self._ray_tiles) >= 8:
                self._ray_tiles.pop(next(iter(self._ray_tiles)))
            self._ray_tiles[key] = tile
        rows = slice((v0 - tv0) * ss, (v1 - tv0 + 1) * ss)
        cols = slice((u0 - tu0) * ss, (u1 - tu0 + 1) * ss)
        return tile[0][rows, cols], tile[1][rows, cols], tile[2][rows, cols]

    def _trace_ray_components(self, u0: int, v0: int, u1: int, v1: int, ss: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`_trace_rays`, as three (rows = v, cols = u) component arrays; the same
        values (the 3 x 3 products written out term by term, in the order the matrix product
        sums them)."""
        off = (np.arange(ss) + 0.5) / ss - 0.5
        U = (np.arange(u0, u1 + 1)[:, None] + off[None, :]).reshape(1, -1)
        V = (np.arange(v0, v1 + 1)[:, None] + off[None, :]).reshape(-1, 1)
        k = self._Kinv.tolist()
        R = self.projection.R.tolist()
        cx = k[0][0] * U + k[0][1] * V + k[0][2]
        cy = k[1][0] * U + k[1][1] * V + k[1][2]
        cz = k[2][0] * U + k[2][1] * V + k[2][2]
        d = [R[0][j] * cx + R[1][j] * cy + R[2][j] * cz for j in range(3)]
        n = np.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        out = []
        for c in d:
            c /= n
            c.setflags(write=False)
            out.append(c)
        return out[0], out[1], out[2]

    def _trace_rays(self, u0: int, v0: int, u1: int, v1: int, ss: int) -> tuple[np.ndarray, np.ndarray]:
        off = (np.arange(ss) + 0.5) / ss - 0.5
        us = (np.arange(u0, u1 + 1)[:, None] + off[None, :]).ravel()
        vs = (np.arange(v0, v1 + 1)[:, None] + off[None, :]).ravel()
        U, V = np.meshgrid(us, vs)
        pix = np.stack([U, V, np.ones_like(U)], axis=-1)
        dc = pix @ self._Kinv.T
        d = dc @ self.projection.R  # (R^T dc) row-wise
        d /= np.linalg.norm(d, axis=-1, keepdims=True)
        return self._source, d

    def _build_noise_bank(self) -> None:
        opt = self.options
        rng = np.random.default_rng(np.random.SeedSequence([int(opt.seed), 0xB0A7]))
        p = opt.noise_pad_px
        self._bank = []
        if not opt.noise:
            return
        for _ in range(max(1, opt.noise_bank)):
            n = rng.standard_normal((self.height + p, self.width + p), dtype=np.float32)
            if opt.psf_sigma_px > 0:
                n = cv2.GaussianBlur(n, (0, 0), opt.psf_sigma_px, borderType=cv2.BORDER_REFLECT)
            self._bank.append(n)

    def _build_distractors(self) -> None:
        """A robot-sized capsule parked 8-20 mm beside a random point of the vessel."""
        rng = np.random.default_rng(np.random.SeedSequence([int(self.options.seed), 0xD15]))
        s = rng.uniform(0.2, 0.8) * self.phantom.length_mm
        c = self.phantom.point_at(s)
        ang = rng.uniform(0, 2 * math.pi)
        off = rng.uniform(8.0, 20.0)
        self.blob_centre_mm = c + off * np.array([math.cos(ang), math.sin(ang), 0.0])
        a = rng.uniform(0, math.pi)
        self.blob_axis = np.array([math.cos(a), math.sin(a), 0.0])
        self.blob_phase_s = rng.uniform(0, self.options.blob_period_s)

    # -- per frame ---------------------------------------------------------------------------
    def blob_visible(self, t: float) -> bool:
        opt = self.options
        return bool(opt.blob_distractor and ((t + self.blob_phase_s) % opt.blob_period_s) < opt.blob_on_s)

    def render(self, s_mm: float | None, t: float, rng: np.random.Generator) -> tuple[np.ndarray, dict[str, Any]]:
        """One frame with the robot centred at c(s) along the tangent (None: no robot).

        Returns ``(image, truth)``: ``image`` uint8 (H, W), radiopaque dark; ``truth`` =
        ``s_mm``, ``position_mm`` (twin), ``pixel`` [u, v] of the robot centre, ``visible``
        (the centre projects inside the image), ``bbox_px`` [u0, v0, u1, v1] of the capsule's
        half-contrast outline (None if not visible), ``angle_deg`` (projected axis, from +u
        toward +v), ``length_px``, ``distractors`` (a list of {"kind", "pixel" or
        "polyline_px"}). Deterministic in (s_mm, t, rng state) for a given scene seed.
        """
        opt = self.options
        gain = 1.0
        if opt.flicker > 0:
            gain = float(max(0.2, 1.0 + opt.flicker * rng.standard_normal()))
        # At gain 1 without the slow ramp the frame is converted to 8 bits in the same pass that
        # adds the static signal, and the capsule windows are converted on their own: one 4 MB
        # float pass per frame less (bit-identical: tests/sim_carm/test_sim_carm_renderer.py).
        direct = gain == 1.0 and opt.slow_gradient <= 0
        out = self._buffer()
        noise = None
        k = 0.0
        image = None
        if self._bank and direct and opt.flicker <= 0:
            image, noise, k = self._robot_free_frame(rng)
        elif self._bank:
            # a random shifted, sign-flipped view of a precomputed PSF-blurred white field
            field_ = self._bank[int(rng.integers(len(self._bank)))]
            oy, ox = (int(x) for x in rng.integers(0, opt.noise_pad_px + 1, size=2))
            noise = field_[oy : oy + self.height, ox : ox + self.width]
            k = (1.0 if rng.random() < 0.5 else -1.0) / math.sqrt(gain)
            cv2.multiply(self._sd, noise, dst=out, scale=k)
            if direct:
                image = cv2.add(out, self._base, dtype=cv2.CV_8U)
            else:
                cv2.add(out, self._base, dst=out)
        elif direct:
            image = self._base_u8.copy()
        else:
            np.copyto(out, self._base)

        truth: dict[str, Any] = {"s_mm": None, "position_mm": None, "pixel": None, "visible": False,
                                 "bbox_px": None, "angle_deg": None, "length_px": None, "distractors": []}
        capsules: list[tuple[np.ndarray, np.ndarray]] = []
        if s_mm is not None:
            if not math.isfinite(float(s_mm)):
                raise ValueError(f"s_mm must be finite, got {s_mm!r}")
            s = float(np.clip(s_mm, 0.0, self.phantom.length_mm))
            c = self.phantom.point_at(s)
            tau = self.phantom.tangent_at(s)
            capsules.append((c, tau))
            uv = self.projection.project(c)
            a, b = self.projection.project(np.vstack([c - 0.5 * opt.robot_length_mm * tau, c + 0.5 * opt.robot_length_mm * tau]))
            inside = bool(0.0 <= uv[0] <= self.width - 1 and 0.0 <= uv[1] <= self.height - 1)
            truth.update(
                s_mm=round(s, 4),
                position_mm=[round(float(x), 4) for x in c],
                pixel=[round(float(uv[0]), 3), round(float(uv[1]), 3)],
                visible=inside,
                angle_deg=round(math.degrees(math.atan2(b[1] - a[1], b[0] - a[0])), 2),
                length_px=round(float(np.hypot(*(b - a))), 2),
            )
        if len(self.wire_px):
            truth["distractors"].append({"kind": "wire", "polyline_px": [[round(float(u), 1), round(float(v), 1)] for u, v in self.wire_px[::25]]})
        if self.blob_visible(t):
            capsules.append((self.blob_centre_mm, self.blob_axis))
            buv = self.projection.project(self.blob_centre_mm)
            truth["distractors"].append({"kind": "blob", "pixel": [round(float(buv[0]), 3), round(float(buv[1]), 3)]})
        boxes = self._paste_capsules(out if image is None else None, noise, k, capsules, image)
        if s_mm is not None and truth["visible"]:
            truth["bbox_px"] = boxes[0]
        if image is not None:
            return image, truth

        if opt.slow_gradient > 0:
            ph = 2 * math.pi * t / opt.slow_gradient_period_s
            g = cv2.addWeighted(self._ramp_u, opt.slow_gradient * math.sin(ph), self._ramp_v, opt.slow_gradient * math.cos(0.7 * ph), 1.0)
            cv2.multiply(out, g, dst=out)
        return _to_display(out, gain), truth

    # -- the robot-free part of a frame, optionally one frame ahead ---------------------------
    def prefetch(self, rng: np.random.Generator) -> None:
        """Start the robot-free part of the next frame on a helper thread: the noise field times
        its s.d. plus the static signal, in 8 bits (two full-frame passes, ~1 ms). ``rng`` is a
        twin of the generator :meth:`render` will be given for that frame (built from the same
        seed sequence; this consumes it). render() takes the result when its generator is in the
        state ``rng`` had here, and otherwise renders as ever: the frames are the same either
        way (tests/sim_carm/test_sim_carm_ahead.py). OpenCV releases the GIL, so these passes run
        beside the loop's Python work (the detector, the FRI cycles) on a second core (#18).
        Only frames converted in one pass (noise on, no flicker, no slow ramp) are prepared."""
        opt = self.options
        if not (self._bank and opt.flicker <= 0 and opt.slow_gradient <= 0):
            return
        if self._ahead is not None:
            self._ahead[1].cancel()
        if self._ahead_pool is None:
            self._ahead_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="carm-ahead")
        self._ahead = (rng.bit_generator.state, self._ahead_pool.submit(self._static_frame, rng))

    def close(self) -> None:
        """Stop the helper thread of :meth:`prefetch` (the renderer still renders, inline)."""
        self._ahead = None
        pool, self._ahead_pool = self._ahead_pool, None
        if pool is not None:
            pool.shutdown(wait=False, cancel_futures=True)

    def _robot_free_frame(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        """(8-bit frame without the robot, the noise view, its sign) of the one-pass path: the
        prefetched one when it was made for ``rng``'s state (then ``rng`` makes the same draws,
        to end where the inline path leaves it), else computed here."""
        ahead, self._ahead = self._ahead, None
        if ahead is not None:
            state, fut = ahead
            if state == rng.bit_generator.state:
                result = fut.result()
                rng.integers(len(self._bank))
                rng.integers(0, self.options.noise_pad_px + 1, size=2)
                rng.random()
                return result
            fut.cancel()
        return self._static_frame(rng)

    def _static_frame(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, float]:
        # a random shifted, sign-flipped view of a precomputed PSF-blurred white field (gain 1)
        opt = self.options
        field_ = self._bank[int(rng.integers(len(self._bank)))]
        oy, ox = (int(x) for x in rng.integers(0, opt.noise_pad_px + 1, size=2))
        noise = field_[oy : oy + self.height, ox : ox + self.width]
        k = (1.0 if rng.random() < 0.5 else -1.0) / math.sqrt(1.0)
        out = self._buffer()   # this thread's own
        cv2.multiply(self._sd, noise, dst=out, scale=k)
        return cv2.add(out, self._base, dtype=cv2.CV_8U), noise, k

    def _buffer(self) -> np.ndarray:
        # one float32 frame buffer per thread: no 4 MB allocation (and page faults) per frame
        buf = getattr(self._tls, "buf", None)
        if buf is None:
            buf = self._tls.buf = np.empty((self.height, self.width), np.float32)
        return buf

    def _capsule_window(self, A: np.ndarray, B: np.ndarray, radius_mm: float
                        ) -> tuple[tuple[int, int, int, int], tuple[int, int, int, int] | None] | None:
        """The pixel window a capsule (segment AB, radius) is pasted into (its outline, the PSF's
        reach and 2 px), and inside it the pixels whose rays can meet the capsule (None: none):
        its projected outline grown by 5 % (the end nearer the source is magnified ~0.5 % more
        than the centre) and a pixel. Every other ray's chord is exactly 0, so it is not traced."""
        ends = self.projection.project(np.vstack([A, B]))
        r_px = radius_mm / self.projection.mm_per_px(0.5 * (A + B))
        margin = r_px + 3.0 * max(self.options.psf_sigma_px, 0.3) + 2.0
        lo_u, hi_u = float(ends[:, 0].min()), float(ends[:, 0].max())
        lo_v, hi_v = float(ends[:, 1].min()), float(ends[:, 1].max())
        u0 = max(0, int(math.floor(lo_u - margin)))
        u1 = min(self.width - 1, int(math.ceil(hi_u + margin)))
        v0 = max(0, int(math.floor(lo_v - margin)))
        v1 = min(self.height - 1, int(math.ceil(hi_v + margin)))
        if u1 < u0 or v1 < v0:
            return None
        reach = 1.05 * r_px + 1.0
        iu0, iu1 = max(u0, int(math.floor(lo_u - reach))), min(u1, int(math.ceil(hi_u + reach)))
        iv0, iv1 = max(v0, int(math.floor(lo_v - reach))), min(v1, int(math.ceil(hi_v + reach)))
        inner = (iu0, iv0, iu1, iv1) if iu0 <= iu1 and iv0 <= iv1 else None
        return (u0, v0, u1, v1), inner

    def _paste_capsules(self, out: np.ndarray | None, noise: np.ndarray | None, k: float,
                        capsules: list[tuple[np.ndarray, np.ndarray]], image: np.ndarray | None = None) -> list[list[float] | None]:
        """Ray-trace robot-sized capsules (centre, unit axis) inside small windows: into the
        float frame ``out``, or (``out`` None) straight into the 8-bit ``image`` whose static
        part is already converted.

        Overlapping windows are merged so that two objects multiply their transmissions. Returns
        each capsule's half-contrast bbox (px) or None when it is outside the image.
        """
        opt = self.options
        r = 0.5 * opt.robot_diameter_mm
        mu = self.robot_mu_per_mm
        segs = [(c - 0.5 * opt.robot_length_mm * a, c + 0.5 * opt.robot_length_mm * a) for c, a in capsules]
        found = [self._capsule_window(A, B, r) for A, B in segs]
        wins = [None if f is None else f[0] for f in found]
        groups: list[tuple[list[int], tuple[int, int, int, int]]] = []
        for i, w in enumerate(wins):
            if w is None:
                continue
            for g in groups:
                gw = g[1]
                if not (w[2] < gw[0] or gw[2] < w[0] or w[3] < gw[1] or gw[3] < w[1]):
                    g[0].append(i)
                    groups[groups.index(g)] = (g[0], (min(w[0], gw[0]), min(w[1], gw[1]), max(w[2], gw[2]), max(w[3], gw[3])))
                    break
            else:
                groups.append(([i], w))
        boxes: list[list[float] | None] = [None] * len(capsules)
        full = 1.0 - math.exp(-mu * 2 * r)
        ss = 2
        for members, (u0, v0, u1, v1) in groups:
            tr = np.ones((v1 - v0 + 1, u1 - u0 + 1), np.float32)
            for i in members:
                ti = np.ones_like(tr)
                inner = found[i][1]
                if inner is not None:
                    iu0, iv0, iu1, iv1 = inner
                    dx, dy, dz = self._ray_block(iu0, iv0, iu1, iv1, ss)
                    chord = _capsule_chord(self._source, dx, dy, dz, *segs[i], r)
                    shape = (iv1 - iv0 + 1, ss, iu1 - iu0 + 1, ss)
                    ti[iv0 - v0 : iv1 - v0 + 1, iu0 - u0 : iu1 - u0 + 1] = np.exp(-mu * chord).reshape(shape).mean(axis=(1, 3))
                if opt.psf_sigma_px > 0:
                    ti = cv2.GaussianBlur(ti, (0, 0), opt.psf_sigma_px, borderType=cv2.BORDER_REPLICATE)
                ys, xs = np.nonzero(ti < 1.0 - 0.5 * full)
                if len(xs):
                    boxes[i] = [float(u0 + xs.min()), float(v0 + ys.min()), float(u0 + xs.max()), float(v0 + ys.max())]
                tr *= ti
            win = (slice(v0, v1 + 1), slice(u0, u1 + 1))
            val = self._base[win] * tr
            if noise is not None:
                # the frame's own noise realisation, rescaled to the darker (fewer quanta) signal
                e = self.exposure[win] * tr
                N = self.quanta_per_px
                sd = opt.white_level * np.sqrt(e * N + opt.electronic_noise_quanta**2) / N
                val += (k * sd) * noise[win]
            if out is not None:
                out[win] = val
            else:
                image[win] = cv2.add(val, 0.0, dtype=cv2.CV_8U)   # as _to_display at gain 1
        return boxes


def _to_display(out: np.ndarray, gain: float) -> np.ndarray:
    """uint8 display frame of the float frame ``out`` times ``gain``: rounded to nearest,
    negative values to 0, above 255 to 255 (``out`` may be overwritten)."""
    if gain == 1.0:
        # one pass: the 8-bit add saturates and rounds exactly as the two passes below do
        # (tests/sim_carm/test_sim_carm_renderer.py), a full-frame pass less per frame
        return cv2.add(out, 0.0, dtype=cv2.CV_8U)
    cv2.max(out, 0.0, dst=out)  # convertScaleAbs would fold negative values up
    return cv2.convertScaleAbs(out, alpha=gain)


def _distance_to_polyline_px(pts_px: np.ndarray, w: int, h: int) -> np.ndarray:
    """Euclidean distance (px) of every pixel to a polyline, sub-pixel accurate near the line."""
    mask = np.full((h, w), 255, np.uint8)
    shift = 4  # draw with 1/16 px precision
    p = np.round(np.asarray(pts_px) * (1 << shift)).astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(mask, [p], False, 0, thickness=1, lineType=cv2.LINE_8, shift=shift)
    d = cv2.distanceTransform(mask, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return d.astype(np.float32)


def _capsule_chord(o: np.ndarray, dx: np.ndarray, dy: np.ndarray, dz: np.ndarray, A: np.ndarray, B: np.ndarray,
                   r: float) -> np.ndarray:
    """Chord length (mm) of the rays o + lam*d (|d| = 1; components ``dx``, ``dy``, ``dz``, any
    shape) through the capsule of segment AB, radius r.

    The capsule is convex and equals the union of its finite cylinder and two end spheres, so
    the ray's interval is [min entries, max exits] over the parts it hits. With a the unit axis,
    w = o - A and p its part across the axis, each ray needs three dot products (d.a, d.p, and
    d.w = d.p + (w.a)(d.a)); the rest is per-ray arithmetic. Written for few array passes: this
    runs for every frame's robot (it was ~15 % of a render as 3-vector matrix products).
    """
    e = np.asarray(B, dtype=float) - np.asarray(A, dtype=float)
    L = math.sqrt(float(e @ e))
    ax, ay, az = (e / L).tolist()
    wx, wy, wz = (np.asarray(o, dtype=float) - np.asarray(A, dtype=float)).tolist()
    wa = wx * ax + wy * ay + wz * az
    px, py, pz = wx - wa * ax, wy - wa * ay, wz - wa * az
    rr = r * r
    qc = px * px + py * py + pz * pz - rr          # > 0: the source is outside the cylinder
    da = dx * ax + dy * ay + dz * az
    dp = dx * px + dy * py + dz * pz
    # the infinite cylinder |p + lam d_perp| = r: qa lam^2 + 2 dp lam + qc = 0, qa = |d_perp|^2
    qa = 1.0 - da * da
    disc = dp * dp - qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = (disc > 0.0) & (qa > 1e-12)
        sq = np.sqrt(np.where(ok, disc, 0.0))
        l1 = (-dp - sq) / qa
        l2 = (-dp + sq) / qa
        # the slab 0 <= (w + lam d).a <= L
        s1 = -wa / da
        s2 = (L - wa) / da
        par = np.abs(da) > 1e-12
        enter = np.maximum(l1, np.where(par, np.minimum(s1, s2), -np.inf))
        exit_ = np.minimum(l2, np.where(par, np.maximum(s1, s2), np.inf))
        hit = ok & (exit_ > enter)
        enter[~hit] = np.inf
        exit_[~hit] = -np.inf
    # the end spheres: |w - k a + lam d| = r for k = 0 (A) and L (B)
    bA = dp + wa * da                              # d.w
    for b, cc in ((bA, wx * wx + wy * wy + wz * wz - rr),
                  (bA - L * da, (wx - L * ax) ** 2 + (wy - L * ay) ** 2 + (wz - L * az) ** 2 - rr)):
        disc_s = b * b - cc
        hit = disc_s > 0.0
        if hit.any():
            sq = np.sqrt(disc_s[hit])
            bh = b[hit]
            enter[hit] = np.minimum(enter[hit], -bh - sq)
            exit_[hit] = np.maximum(exit_[hit], -bh + sq)
    chord = exit_ - enter
    chord[~np.isfinite(enter)] = 0.0
    return np.maximum(chord, 0.0, out=chord)


__all__ = [
    "CArm",
    "CArmRenderer",
    "RenderOptions",
    "D15_UGY_PER_FRAME",
    "default_carm_for",
    "default_fiducials_mm",
    "dose_per_frame_ugy",
    "phantom_isocentre_mm",
]
