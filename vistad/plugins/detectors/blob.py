"""``blob``: a classical (no learning) robot detector for fluoroscopy frames.

The robot is a radiopaque cylinder (1.8 mm x ~5 mm; ~9 x 25 px at 0.2 mm/px) that shows as a dark,
elongated blob with ~0.6 contrast (PHYSICS.md section 3). Per frame, inside the ROI only:

1. **Smooth** with a small Gaussian (``smooth_px``): a matched-filter-like gain for a 9 px wide
   object against per-pixel quantum noise.
2. **Flatten the background**: ``flat = background(img) - img`` (dark objects become positive).
   The default background is a grey **closing** (``background = "closing"``: max then min over a
   square of ``closing_mm``, default 1.25 x robot length + 6 blur sigmas), the image's upper
   envelope with every dark object smaller than the square filled in. A closing keeps a step in
   exposure exactly (a collimator blade, a wedge), so a robot beside a bright collimator edge is
   measured against its own side of the edge and the dark side makes no false band; ramps,
   vignetting and additive offsets vanish as with a mean. Its bias above the noise mean (about a
   noise sigma) is measured in the frame and subtracted. ``background = "box"`` is the former
   box mean of ``background_mm`` (it smears an exposure step over its whole width: 96.4 % detected
   and a 46-frame miss streak on the collimator variant, ``bench/detector_shift.py``).
   Multiplicative exposure flicker scales ``flat`` and the noise together, and the threshold
   below scales with them. A grey opening with a disc of ``open_mm`` then removes structures
   thinner than the robot (a wire touching or crossing it would otherwise merge with it and pull
   its centroid).
3. **Threshold** (``method``): ``adaptive`` = ``max(k_sigma * sigma, min_contrast * background)``
   with ``sigma`` the robust (MAD) noise of ``flat`` in this frame; ``otsu`` = Otsu's threshold on
   ``flat``, never below that same floor (Otsu alone always splits pure noise).
4. **Connected components** (``cv2.connectedComponentsWithStats``, run per band of non-empty
   rows, which is exact and much cheaper on a sparse mask), then per component the
   intensity-weighted moments of ``flat`` over the component grown by one pixel: sub-pixel
   centroid, principal axes and angle.
5. **Reject in millimetres** (scale from the registration at the twin's centre, or
   ``mm_per_px``): length, width, elongation and area limits remove noise specks, round fiducials
   (spheres of 1-2 mm: elongation ~1) and long instruments (a wire: width < 1 mm, length > 10 mm).
6. **Confidence** in [0, 1], the product of three factors::

       c_signal = min(1, C / contrast_ref) * (1 - exp(-(R - R0) / R0))      (0 if R <= R0)
       c_size   = exp(-(max(0, L - L0) / (tol * L0))**2 / 2 - ((W - W0) / (tol * W0))**2 / 2)
       c_elong  = exp(-(ln(e / e0) / tol_e)**2 / 2),   e = L / W, e0 = L0 / W0,
                  tol_e = elongation_tolerance (e > e0) or twice it (e <= e0)

   with ``C`` = mean(flat) / background over the component (relative contrast, exposure
   invariant), ``R`` the Rose SNR = mean(flat) / sigma * sqrt(area / A_corr) with A_corr =
   4 pi (smooth_px^2 + psf_sigma_px^2) the noise correlation area, ``R0`` = ``rose_snr_min``
   (Rose's visibility limit, 5), ``L``/``W`` the measured length/width in mm and
   ``L0``/``W0`` the expected robot (``robot_length_mm`` x ``robot_diameter_mm``). A robot tilted
   out of the image plane projects shorter (length ~ W0 + (L0 - W0) cos tilt), so only a too
   long blob costs size confidence and a too short one costs half as much elongation. Candidates
   below ``min_confidence`` are dropped; the rest come most confident first.

Lengths come from second moments with the blur (``smooth_px``, ``psf_sigma_px``) removed:
along the axis a side-on cylinder projects to a uniform bar (``L = sqrt(12 lambda1)``), across it
to a chord profile (``W = 4 sqrt(lambda2)``). An end-on robot (tilted > ~75 deg out of the image
plane) looks round and is rejected with the fiducials unless ``min_elongation`` is lowered.

With a fresh :class:`~vistad.types.SearchHint` the search runs in a window around it first (for
speed) and falls back to the whole ROI when the window yields nothing.

Frames of reference: image pixels (u right, v down, (0, 0) at the centre of the top-left
pixel); ``bbox_px`` holds the inclusive pixel-centre extent of the component.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.detectors.explain import Candidate, MissReport, explain_from_trace
from vistad.plugins.detectors.roi import CenterlineBand, check_roi, roi_box
from vistad.protocols import Counters, PluginContext
from vistad.types import Detection, SearchHint

log = structlog.get_logger(__name__)

_GROW = np.ones((3, 3), np.uint8)
_MAX_COMPONENTS = 64  # components measured per search (largest first); bounds the time on junk frames
_SPLIT_STAGES = ("length", "width", "elongation", "confidence")
_SPLIT_LEVELS = (0.2, 0.35, 0.5, 0.65, 0.8)  # re-threshold levels between the threshold and the component's peak


class BlobDetector:
    """Dark elongated blob detector: background flattening, threshold, components, mm filters."""

    name = "blob"
    kind = "detector"

    @dataclass(frozen=True)
    class Options:
        method: str = field(default="adaptive", metadata={"choices": ("adaptive", "otsu"), "help": "threshold: noise-adaptive k*sigma, or Otsu floored by it"})
        k_sigma: float = field(default=4.0, metadata={"min": 1.0, "help": "threshold in units of the frame's robust noise sigma"})
        min_contrast: float = field(default=0.08, metadata={"min": 0.0, "max": 1.0, "help": "threshold floor as a fraction of the local background"})
        smooth_px: float = field(default=1.0, metadata={"min": 0.0, "help": "Gaussian pre-smoothing sigma (px); 0 = none"})
        psf_sigma_px: float = field(default=0.7, metadata={"min": 0.0, "help": "imaging blur sigma removed from the measured size (px)"})
        background: str = field(default="closing", metadata={"choices": ("closing", "box"), "help": "background estimate: a grey closing (keeps exposure edges) or a box mean"})
        closing_mm: float | None = field(default=None, metadata={"min": 0.0, "help": "side of the closing's square (mm); default 1.25 x robot_length_mm + 6 blur sigmas"})
        background_mm: float = field(default=16.0, metadata={"min": 1.0, "help": "box size of the box background estimate (mm); >> robot length"})
        mm_per_px: float | None = field(default=None, metadata={"min": 0.0, "help": "image scale; default: the registration's at the twin centre"})
        dark_robot: bool = field(default=True, metadata={"help": "robot darker than the background (radiopaque, the X-ray convention)"})
        robot_length_mm: float = field(default=5.0, metadata={"min": 0.1, "help": "expected robot length"})
        robot_diameter_mm: float = field(default=1.8, metadata={"min": 0.1, "help": "expected robot diameter"})
        min_length_mm: float | None = field(default=None, metadata={"min": 0.0, "help": "default 0.6 x robot_diameter_mm (an end-on robot projects to its diameter)"})
        max_length_mm: float | None = field(default=None, metadata={"min": 0.0, "help": "default 1.5 x robot_length_mm + 1 mm (blur and motion lengthen it)"})
        min_width_mm: float | None = field(default=None, metadata={"min": 0.0, "help": "default 0.55 x robot_diameter_mm (wires are thinner)"})
        max_width_mm: float | None = field(default=None, metadata={"min": 0.0, "help": "default 2 x robot_diameter_mm"})
        min_elongation: float = field(default=1.5, metadata={"min": 1.0, "help": "length/width off the twin's prior; fiducial spheres are ~1"})
        max_elongation: float = field(default=6.0, metadata={"min": 1.0, "help": "length/width; wire fragments are longer"})
        min_area_mm2: float | None = field(default=None, metadata={"min": 0.0, "help": "smaller thresholded specks are noise; default 0.3 x robot_diameter_mm^2"})
        size_tolerance: float = field(default=0.35, metadata={"min": 0.01, "help": "relative sigma of the size match in the confidence"})
        elongation_tolerance: float = field(default=0.5, metadata={"min": 0.01, "help": "sigma of ln(elongation ratio) in the confidence"})
        rose_snr_min: float = field(default=5.0, metadata={"min": 0.1, "help": "Rose SNR of a barely visible object (signal confidence 0 below)"})
        open_mm: float = field(default=1.4, metadata={"min": 0.0, "help": "grey opening disc (mm): removes thinner structures (wires); 0 = off"})
        contrast_ref: float = field(default=0.1, metadata={"min": 0.01, "max": 1.0, "help": "mean relative contrast that earns full signal confidence"})
        min_confidence: float = field(default=0.25, metadata={"min": 0.0, "max": 1.0})
        split_below: float = field(default=0.6, metadata={"min": 0.0, "max": 1.0, "help": "an accepted candidate below this confidence is also tried split (it may be the robot merged with a soft blob)"})
        max_candidates: int = field(default=8, metadata={"min": 1})
        use_hint: bool = field(default=True, metadata={"help": "search a window around a fresh hint first"})
        hint_margin_mm: float = field(default=4.0, metadata={"min": 0.0, "help": "added to the hint radius for the search window"})
        roi_band_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "default ROI: the twin's projected centerline +- (lumen radius + this); 0 = off"})
        prior_offset_mm: float = field(default=0.6, metadata={"min": 0.0, "help": "a candidate within lumen radius + this of the projected centerline is ON it"})
        prior_confidence: float = field(default=0.08, metadata={"min": 0.0, "max": 1.0, "help": "confidence floor on the centerline near a fresh hint (the twin's prior)"})
        prior_min_elongation: float = field(default=1.0, metadata={"min": 1.0, "help": "length/width floor on the centerline near a fresh hint (foreshortened, blurred robots look round)"})
        off_line_confidence: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "confidence floor for a candidate in the band but off the centerline"})

        def __post_init__(self) -> None:
            lim = self.limits_mm()
            if lim["min_length_mm"] >= lim["max_length_mm"]:
                raise ValueError(f"min_length_mm ({lim['min_length_mm']}) must be below max_length_mm ({lim['max_length_mm']})")
            if lim["min_width_mm"] >= lim["max_width_mm"]:
                raise ValueError(f"min_width_mm ({lim['min_width_mm']}) must be below max_width_mm ({lim['max_width_mm']})")
            if self.min_elongation >= self.max_elongation:
                raise ValueError(f"min_elongation ({self.min_elongation}) must be below max_elongation ({self.max_elongation})")
            if self.mm_per_px is not None and not (math.isfinite(self.mm_per_px) and self.mm_per_px > 0):
                raise ValueError(f"mm_per_px = {self.mm_per_px!r}, expected a positive number")

        def limits_mm(self) -> dict[str, float]:
            """The rejection limits: as configured, else from the robot's configured size.

            Wide on purpose: a robot tilted out of the image plane projects as short as its
            diameter, blur and motion lengthen and widen it, a teardrop or coil is thinner on
            average than its diameter.
            """
            L, D = self.robot_length_mm, self.robot_diameter_mm
            pick = lambda v, d: float(d if v is None else v)  # noqa: E731
            return {
                "min_length_mm": pick(self.min_length_mm, 0.6 * D),
                "max_length_mm": pick(self.max_length_mm, 1.5 * L + 1.0),
                "min_width_mm": pick(self.min_width_mm, 0.55 * D),
                "max_width_mm": pick(self.max_width_mm, 2.0 * D),
                "min_area_mm2": pick(self.min_area_mm2, 0.3 * D * D),
            }

    def __init__(self, options: "BlobDetector.Options", ctx: PluginContext) -> None:
        self.options = o = options
        self.ctx = ctx
        self.mm_per_px = self._scale(o, ctx)
        self.limits_mm = lim = o.limits_mm()
        px = 1.0 / self.mm_per_px
        k = int(round(o.background_mm * px)) | 1
        self._bg_kernel_px = max(k, 3)
        # the closing's square must not fit inside the robot (then the closing fills the robot
        # in and it is background-free in ``flat``), nor inside the robot joined to a darker
        # region it touches lengthwise (a robot lying along a collimator edge): longer than the
        # blurred robot
        blur_px = math.sqrt(o.smooth_px**2 + o.psf_sigma_px**2)
        kc = o.closing_mm * px if o.closing_mm is not None else 1.25 * o.robot_length_mm * px + 6.0 * blur_px
        self._close_px = max(5, int(math.ceil(kc)) | 1)
        self._close = cv2.getStructuringElement(cv2.MORPH_RECT, (self._close_px, self._close_px))
        # pixels outside the search box the background estimate needs (never detections there)
        self._bg_margin_px = (self._close_px if o.background == "closing" else self._bg_kernel_px // 2) + 2
        self._min_area_px = lim["min_area_mm2"] * px * px
        self._max_area_px = lim["max_length_mm"] * lim["max_width_mm"] * px * px
        self._blur_var_px2 = o.smooth_px**2 + o.psf_sigma_px**2
        self._smooth_k = 2 * int(math.ceil(2.0 * o.smooth_px)) + 1  # +-2 sigma: OpenCV's default +-4 sigma costs twice
        # area over which the blurred noise is correlated: the number of independent noise
        # samples in a component is its area over this
        self._corr_area_px2 = max(1.0, 4.0 * math.pi * self._blur_var_px2)
        self._min_side_px = max(3, int(lim["min_width_mm"] * px))
        self._margin_px = o.hint_margin_mm * px + 0.5 * o.robot_length_mm * px
        self._elong0 = o.robot_length_mm / o.robot_diameter_mm
        n_open = int(round(o.open_mm * px))
        self._open = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (n_open | 1, n_open | 1)) if n_open >= 2 else None
        self._roi = check_roi(ctx.roi_px)
        lumen_mm = float(getattr(ctx.twin, "lumen_radius_mm", None) or 1.0) if ctx.twin is not None else 1.0
        self.band = CenterlineBand.from_context(ctx, lumen_mm + o.roi_band_mm) if o.roi_band_mm > 0 else None
        self._on_line_px = (lumen_mm + o.prior_offset_mm) * px
        self.stats = Counters({"frames": 0, "window_searches": 0, "line_searches": 0, "fallbacks": 0, "detections": 0,
                                      "prior_accepts": 0})

    # -- construction helpers ------------------------------------------------------------------
    @staticmethod
    def _scale(o: "BlobDetector.Options", ctx: PluginContext) -> float:
        if o.mm_per_px is not None:
            return float(o.mm_per_px)
        if ctx.projection is None:
            raise InputError(
                "[detector.blob] mm_per_px is not set and no registration is configured; "
                "expected a registration or mm_per_px (e.g. 0.2) to size candidates in millimetres"
            )
        centre = None if ctx.twin is None else np.asarray(ctx.twin.centerline_mm, float).mean(axis=0)
        s = float(ctx.projection.mm_per_px(centre))
        if not (math.isfinite(s) and s > 0):
            raise InputError(f"registration gives mm_per_px = {s!r} at the twin centre; expected a positive number")
        return s

    def _roi_box(self, w: int, h: int) -> tuple[int, int, int, int]:
        roi = roi_box(self._roi, w, h)
        if roi is not None and self.band is not None:
            b = self.band.box(w, h, 0.5 * self.options.robot_length_mm / self.mm_per_px)
            roi = None if b is None else (max(roi[0], b[0]), max(roi[1], b[1]), min(roi[2], b[2]), min(roi[3], b[3]))
            if roi is not None and (roi[2] <= roi[0] or roi[3] <= roi[1]):
                roi = None
        if roi is None:
            raise ValueError(f"blob: ROI {self._roi} (and the twin's centerline band) does not overlap the {w}x{h} image")
        return roi

    # -- the hot path (runs on the detector executor) --------------------------------------------
    def detect(self, image: np.ndarray, hint: SearchHint | None) -> list[Detection]:
        """Robot candidates inside the ROI, most confident first (possibly empty).

        Search order: a window around a fresh hint; after a loss (a stale hint) or an empty
        window, the stretch of the projected centerline around the hint (the robot is in the
        vessel, so the search widens along it first); then the whole ROI.

        Raises ValueError for an image that is not a non-empty 2-D uint8 array.
        """
        img = _check_image(image)
        self.stats["frames"] += 1
        found, _ = self._detect(img, hint, trace=None)
        self.stats["detections"] += len(found)
        return found

    def explain(self, image: np.ndarray, hint: SearchHint | None, truth_px: tuple[float, float] | None = None) -> MissReport:
        """Why the best candidate was not returned (see :mod:`vistad.plugins.detectors.explain`).

        The best candidate is the component nearest ``truth_px`` when given (a bench knows the
        truth), else the rejected one with the highest confidence, nearest the hint on ties.
        """
        img = _check_image(image)
        trace: list[Candidate] = []
        found, boxes = self._detect(img, hint, trace=trace)
        return explain_from_trace("blob", found, trace, boxes, hint, truth_px, self._match_px(), img.shape)

    def _match_px(self) -> float:
        return max(3.0, 0.5 * self.options.robot_length_mm / self.mm_per_px)

    def _detect(self, img: np.ndarray, hint: SearchHint | None, trace: list[Candidate] | None
                ) -> tuple[list[Detection], list[tuple[str, tuple[int, int, int, int]]]]:
        h, w = img.shape
        roi = self._roi_box(w, h)
        searched: list[tuple[str, tuple[int, int, int, int]]] = []
        usable = hint is not None and self.options.use_hint and _finite(hint.u_px, hint.v_px, hint.radius_px)
        if usable and hint.fresh:
            r = hint.radius_px + self._margin_px
            win = _clip_box((hint.u_px - r, hint.v_px - r, hint.u_px + r, hint.v_px + r), roi)
            if win is not None and win != roi:
                self.stats["window_searches"] += 1
                searched.append(("hint window", win))
                found = self._search(img, win, hint, trace)
                if found:
                    return found, searched
                self.stats["fallbacks"] += 1
        if usable and self.band is not None:
            # widen along the centerline: the band's boxes within the hint's reach in arc length
            reach_mm = 2.0 * (hint.radius_px * self.mm_per_px) + self.options.hint_margin_mm
            box = self._line_box(hint, reach_mm, roi)
            if box is not None and box != roi:
                self.stats["line_searches"] += 1
                searched.append(("centerline stretch", box))
                found = self._search(img, box, hint, trace)
                if found:
                    return found, searched
        searched.append(("roi", roi))
        return self._search(img, roi, hint, trace), searched

    def _line_box(self, hint: SearchHint, reach_mm: float, roi: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
        band = self.band
        assert band is not None
        _, s0 = band.nearest(hint.u_px, hint.v_px)
        sel = np.abs(band.s_mm - s0) <= reach_mm
        if not sel.any():
            return None
        pts = band.points_px[sel]
        r = band.half_width_px + 0.5 * self.options.robot_length_mm / self.mm_per_px
        lo, hi = pts.min(axis=0) - r, pts.max(axis=0) + r
        return _clip_box((lo[0], lo[1], hi[0], hi[1]), roi)

    def _search(self, img: np.ndarray, box: tuple[int, int, int, int], hint: SearchHint | None,
                trace: list[Candidate] | None) -> list[Detection]:
        o = self.options
        u0, v0, u1, v1 = box
        if (u1 - u0) < self._min_side_px or (v1 - v0) < self._min_side_px:
            return []
        h, w = img.shape
        # the background estimate may use pixels outside the search box (never detections there),
        # so a small window sees the same background as the full frame
        m = self._bg_margin_px
        eu0, ev0, eu1, ev1 = max(0, u0 - m), max(0, v0 - m), min(w, u1 + m), min(h, v1 + m)
        crop = img[ev0:ev1, eu0:eu1]
        if not o.dark_robot:
            crop = cv2.bitwise_not(crop)
        sm = cv2.GaussianBlur(crop, (self._smooth_k, self._smooth_k), o.smooth_px, borderType=cv2.BORDER_REFLECT) if o.smooth_px > 0 else crop
        if o.background == "closing":
            # grey closing (max then min over a square wider than the robot): the upper envelope
            # of the image with every dark object narrower than the square filled in. A step in
            # exposure (a collimator blade, a wedge filter) survives a closing exactly, so the
            # background stays on the right side of the edge; a box mean smears the step over
            # its whole width, swamping the robot on the bright side and making a dark false
            # band on the other (measured: collimator_vignette 96.4 %, streak 46, with the box).
            # The envelope sits above the noise mean by about a noise sigma: subtracted below.
            bg = cv2.morphologyEx(sm, cv2.MORPH_CLOSE, self._close)
        else:
            side = min(sm.shape)
            k = max(1, min(self._bg_kernel_px, side if side % 2 else side - 1))
            bg = cv2.blur(sm, (k, k), borderType=cv2.BORDER_REFLECT)
        flat_full = cv2.subtract(bg, sm)  # dark object -> positive, saturating at 0
        if self._open is not None:
            # grey opening: structures narrower than the disc (wires) vanish, so a wire crossing
            # the robot neither merges with it nor pulls its centroid
            flat_full = cv2.morphologyEx(flat_full, cv2.MORPH_OPEN, self._open)
        iu0, iv0 = u0 - eu0, v0 - ev0
        sl = (slice(iv0, iv0 + (v1 - v0)), slice(iu0, iu0 + (u1 - u0)))
        flat = flat_full[sl]
        bg_in = bg[sl]

        # robust noise and background level from a subsample (~16k pixels)
        step = max(1, int(math.sqrt(flat.size / 16384.0)))
        bg_s = bg_in[::step, ::step]
        d = (sm[sl][::step, ::step].astype(np.int16) - bg_s).ravel()
        # the noise from the half of the pixels where the background is flattest: near a sharp
        # exposure edge (a collimator blade) the box background lags the image and |d| there is
        # structure, not noise (it inflated sigma 5x and hid the robot at the edge)
        # The medians are of small integers (8-bit differences, and twice the gradient
        # |gx| + |gy| of np.gradient, whose values are half-integers): counted, not sorted. The
        # same values as np.median (tests/sweep/test_sweep_exact.py); np.median's partitions were
        # ~4 % of a bench run (issue #18).
        if bg_s.shape[0] > 2 and bg_s.shape[1] > 2:
            g2 = _gradient_l1_x2(bg_s).ravel()
            d = d[g2 <= _median_small_int(g2, 0, 1020)]
        med = _median_small_int(d, -255, 255) if d.size else 0.0
        if d.size:
            # |d - med| is a multiple of 0.5: its median is half that of the integers |2 d - 2 med|
            dev2 = np.abs(2 * d.astype(np.int32) - int(2 * med))
            sigma = max(0.5, 1.4826 * (0.5 * _median_small_int(dev2, 0, 1020)))
        else:
            sigma = 0.5
        bias = int(round(-med))
        if bias > 0:
            # the closing's envelope bias: the noise floor of ``flat`` back to zero (in place on
            # the crop's own buffer)
            cv2.subtract(flat_full, bias, dst=flat_full)
        bg_level = _median_small_int(bg_in[::step, ::step], 0, 255)
        thr = max(o.k_sigma * sigma, o.min_contrast * bg_level, 1.0)
        if o.method == "otsu":
            t_otsu, _ = cv2.threshold(flat, 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
            thr = max(thr, float(t_otsu))
        if trace is not None:
            trace.append(Candidate(stage="threshold", u_px=float("nan"), v_px=float("nan"), box=box,
                                   detail={"threshold": round(thr, 2), "sigma": round(sigma, 2), "background": round(bg_level, 1),
                                           "flat": flat, "origin": (u0, v0)}))
        _, mask = cv2.threshold(flat, thr, 255, cv2.THRESH_BINARY)
        out = []
        measured = 0
        # components never span an empty row, so labelling each band of non-empty rows (cropped
        # to its columns) separately is exact and far cheaper than labelling the whole frame
        for r0, r1 in _bands(mask.max(axis=1)):
            band = mask[r0:r1]
            cols = np.flatnonzero(band.max(axis=0))
            c0, c1 = int(cols[0]), int(cols[-1]) + 1
            n, labels, stats, _ = cv2.connectedComponentsWithStatsWithAlgorithm(
                np.ascontiguousarray(band[:, c0:c1]), 8, cv2.CV_32S, cv2.CCL_GRANA
            )
            if n <= 1:
                continue
            areas = stats[1:, cv2.CC_STAT_AREA]
            ok = (areas >= self._min_area_px) & (areas <= self._max_area_px)
            view = (slice(r0, r1), slice(c0, c1))
            for i in np.nonzero(areas > self._max_area_px)[0] + 1:
                # too big: perhaps the robot touching something dark; try to split it off
                for cand in self._split(int(i), labels, stats[i], flat[view], bg_in[view], sigma, thr, u0 + c0, v0 + r0, hint):
                    if cand.stage == "accepted":
                        out.append(cand.detection)
                    if trace is not None:
                        cand.box = box
                        trace.append(cand)
            if trace is not None:
                for i in np.nonzero(~ok)[0] + 1:
                    x, y, bw, bh = (int(a) for a in stats[i, :4])
                    trace.append(Candidate(stage="area", u_px=u0 + c0 + x + 0.5 * (bw - 1), v_px=v0 + r0 + y + 0.5 * (bh - 1), box=box,
                                           detail={"area_px": int(stats[i, cv2.CC_STAT_AREA]),
                                                   "limits_px": [round(self._min_area_px, 1), round(self._max_area_px, 1)]}))
            idx = np.nonzero(ok)[0] + 1
            if len(idx) > _MAX_COMPONENTS - measured:
                idx = idx[np.argsort(areas[idx - 1])[::-1][: max(0, _MAX_COMPONENTS - measured)]]
            measured += len(idx)
            for i in idx:
                cand = self._measure(int(i), labels, stats[i], flat[view], bg_in[view], sigma, u0 + c0, v0 + r0, hint)
                if cand is None:
                    continue
                found = [cand]
                if cand.stage in _SPLIT_STAGES or (cand.stage == "accepted" and cand.detection.confidence < max(o.min_confidence, o.split_below)):
                    # rejected for its shape, or accepted only on the prior or with a mediocre
                    # score: the robot may touch another dark object (a dot, or a soft blob
                    # smaller than the closing's square, which the background leaves in ``flat``);
                    # a split that scores higher replaces the merged blob
                    parts = self._split(int(i), labels, stats[i], flat[view], bg_in[view], sigma, thr, u0 + c0, v0 + r0, hint)
                    best = max((c.detection.confidence for c in parts if c.stage == "accepted"), default=-1.0)
                    if best > (cand.detection.confidence if cand.stage == "accepted" else -1.0):
                        found = parts
                        if trace is not None and cand.stage == "accepted":
                            cand.stage = "ranking"
                            trace.append(cand)
                for c in found:
                    if c.stage == "accepted":
                        out.append(c.detection)
                    if trace is not None:
                        c.box = box
                        trace.append(c)
        out.sort(key=lambda d: -d.confidence)
        return out[: o.max_candidates]

    def _split(self, i: int, labels: np.ndarray, st: np.ndarray, flat: np.ndarray, bg: np.ndarray, sigma: float, thr: float,
               u_off: int, v_off: int, hint: SearchHint | None) -> list[Candidate]:
        """Re-threshold one component at rising levels (as MSER does) until it falls apart.

        Why: a robot touching a dot, a marker or a second dark object makes one component that
        fails the size and shape limits; the neck between two touching objects is fainter than
        either (the PSF blurs the junction), so a higher level separates them. Returns the
        candidates of the first level that yields an accepted one (else of the last level).
        """
        x, y, bw, bh = (int(a) for a in st[:4])
        hh, ww = labels.shape
        x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(ww, x + bw + 1), min(hh, y + bh + 1)
        own = labels[y0:y1, x0:x1] == i
        f = flat[y0:y1, x0:x1]
        peak = float(f[own].max()) if own.any() else 0.0
        last: list[Candidate] = []
        for k in _SPLIT_LEVELS:
            level = thr + k * (peak - thr)
            sub = ((f > level) & own).astype(np.uint8)
            n, lab, sst, _ = cv2.connectedComponentsWithStatsWithAlgorithm(sub, 8, cv2.CV_32S, cv2.CCL_GRANA)
            if n <= 2 and k < _SPLIT_LEVELS[-1]:
                continue  # still one piece: go higher
            cands = []
            for j in range(1, n):
                if sst[j, cv2.CC_STAT_AREA] < self._min_area_px:
                    continue
                c = self._measure(j, lab, sst[j], f, bg[y0:y1, x0:x1], sigma, u_off + x0, v_off + y0, hint)
                if c is not None:
                    c.detail["split_level"] = round(k, 2)
                    cands.append(c)
            if any(c.stage == "accepted" for c in cands):
                return cands
            last = cands
        return last

    def _measure(
        self, i: int, labels: np.ndarray, st: np.ndarray, flat: np.ndarray, bg: np.ndarray, sigma: float, u_off: int, v_off: int,
        hint: SearchHint | None,
    ) -> Candidate | None:
        """Moments, mm filters, the twin's prior and confidence of component ``i``.

        Returns the candidate with the stage that rejected it ("length", "width", "elongation",
        "roi", "confidence") or "accepted" with its detection; None when it has no mass.
        """
        o = self.options
        lim = self.limits_mm
        x, y, bw, bh, area = (int(a) for a in st[:5])
        hh, ww = labels.shape
        x0, y0, x1, y1 = max(0, x - 1), max(0, y - 1), min(ww, x + bw + 1), min(hh, y + bh + 1)
        own = (labels[y0:y1, x0:x1] == i).astype(np.uint8)
        f = flat[y0:y1, x0:x1].astype(np.float32)
        mean_flat = float((f * own).sum()) / max(area, 1)
        # grow by one pixel so the blurred edge enters the centroid symmetrically
        wgt = f * cv2.dilate(own, _GROW)
        mo = cv2.moments(wgt, binaryImage=False)
        m00 = mo["m00"]
        if m00 <= 0:
            return None
        cx, cy = mo["m10"] / m00, mo["m01"] / m00
        a, b, c = mo["mu20"] / m00, mo["mu11"] / m00, mo["mu02"] / m00
        half_tr, det = 0.5 * (a + c), a * c - b * b
        disc = math.sqrt(max(half_tr * half_tr - det, 0.0))
        lam1 = max(half_tr + disc - self._blur_var_px2, 0.25)
        lam2 = max(half_tr - disc - self._blur_var_px2, 0.25)
        length_px = math.sqrt(12.0 * lam1)
        width_px = 4.0 * math.sqrt(lam2)
        mmpp = self.mm_per_px
        length_mm, width_mm = length_px * mmpp, width_px * mmpp
        elong = length_px / width_px
        u, v = u_off + x0 + cx, v_off + y0 + cy
        metrics = {"length_mm": round(length_mm, 3), "width_mm": round(width_mm, 3), "elongation": round(elong, 3), "area_px": area}

        def reject(stage: str, **more: Any) -> Candidate:
            return Candidate(stage=stage, u_px=u, v_px=v, detail={**metrics, **more})

        # the twin's prior: on the projected centerline near a fresh hint -> a lower shape bar;
        # in the band but off the centerline -> a higher one
        prior = "none"
        if self.band is not None:
            d_line, _s = self.band.nearest(u, v)
            metrics["from_centerline_px"] = round(d_line, 2)
            if d_line > self.band.half_width_px:
                return reject("roi", band_half_width_px=round(self.band.half_width_px, 2))
            prior = "on_line" if d_line <= self._on_line_px else "off_line"
            if prior == "on_line" and hint is not None and hint.fresh and math.hypot(u - hint.u_px, v - hint.v_px) <= hint.radius_px + self._margin_px:
                prior = "predicted"
        if not lim["min_length_mm"] <= length_mm <= lim["max_length_mm"]:
            return reject("length", limits_mm=[round(lim["min_length_mm"], 3), round(lim["max_length_mm"], 3)])
        if not lim["min_width_mm"] <= width_mm <= lim["max_width_mm"]:
            return reject("width", limits_mm=[round(lim["min_width_mm"], 3), round(lim["max_width_mm"], 3)])
        e_min = o.prior_min_elongation if prior == "predicted" else o.min_elongation
        if not (e_min <= elong <= o.max_elongation):
            return reject("elongation", limits=[e_min, o.max_elongation], prior=prior)
        bg_here = float(bg[min(hh - 1, max(0, int(round(y0 + cy)))), min(ww - 1, max(0, int(round(x0 + cx))))])
        rel_contrast = mean_flat / max(bg_here, 1.0)
        rose = mean_flat / sigma * math.sqrt(area / self._corr_area_px2)
        r0 = o.rose_snr_min
        c_signal = min(1.0, rel_contrast / o.contrast_ref) * (1.0 - math.exp(-(rose - r0) / r0)) if rose > r0 else 0.0
        L0, W0, tol = o.robot_length_mm, o.robot_diameter_mm, o.size_tolerance
        c_size = math.exp(-0.5 * ((max(0.0, length_mm - L0) / (tol * L0)) ** 2 + ((width_mm - W0) / (tol * W0)) ** 2))
        tol_e = o.elongation_tolerance * (1.0 if elong > self._elong0 else 2.0)  # shorter: foreshortened
        c_elong = math.exp(-0.5 * (math.log(elong / self._elong0) / tol_e) ** 2)
        conf = max(0.0, min(1.0, c_signal * c_size * c_elong))
        floor = {"predicted": o.prior_confidence, "off_line": max(o.min_confidence, o.off_line_confidence)}.get(prior, o.min_confidence)
        if conf < floor:
            return reject("confidence", confidence=round(conf, 4), floor=floor, prior=prior,
                          c_signal=round(c_signal, 3), c_size=round(c_size, 3), c_elong=round(c_elong, 3), rose_snr=round(rose, 2))
        if prior == "predicted" and conf < o.min_confidence:
            self.stats["prior_accepts"] += 1
        angle = math.degrees(0.5 * math.atan2(2.0 * b, a - c))
        det_ = Detection(
            u_px=u,
            v_px=v,
            confidence=conf,
            bbox_px=(float(u_off + x), float(v_off + y), float(u_off + x + bw - 1), float(v_off + y + bh - 1)),
            length_px=length_px,
            width_px=width_px,
            angle_deg=angle,
        )
        return Candidate(stage="accepted", u_px=u, v_px=v, detail={**metrics, "confidence": round(conf, 4), "prior": prior}, detection=det_)


def _clip_box(b: tuple[float, float, float, float], roi: tuple[int, int, int, int]) -> tuple[int, int, int, int] | None:
    box = (max(roi[0], int(math.floor(b[0]))), max(roi[1], int(math.floor(b[1]))),
           min(roi[2], int(math.ceil(b[2])) + 1), min(roi[3], int(math.ceil(b[3])) + 1))
    return box if box[2] > box[0] and box[3] > box[1] else None


def _check_image(image: Any) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"blob: image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"blob: image must be 2-D (rows, columns), got shape {tuple(image.shape)}")
    if image.dtype != np.uint8:
        raise ValueError(f"blob: image dtype is {image.dtype}, expected uint8")
    if image.size == 0:
        raise ValueError(f"blob: image is empty (shape {tuple(image.shape)})")
    if image.strides[1] != 1:
        image = np.ascontiguousarray(image)
    return image


def _median_small_int(a: np.ndarray, lo: int, hi: int) -> float:
    """``float(np.median(a))`` of a non-empty integer array with values in [lo, hi], from a
    histogram (np.bincount) instead of a partition: the middle value, or the mean of the two
    middle values (exact: integers and halves)."""
    flat = a.ravel()
    counts = np.bincount(flat - lo if lo else flat, minlength=hi - lo + 1)
    cum = np.cumsum(counts)
    n = int(cum[-1])
    k1, k2 = np.searchsorted(cum, ((n - 1) // 2 + 1, n // 2 + 1)).tolist()
    return 0.5 * (k1 + k2) + lo if k1 != k2 else float(k1 + lo)


def _gradient_l1_x2(a: np.ndarray) -> np.ndarray:
    """``2 * (|gx| + |gy|)`` of ``np.gradient(a.astype(np.float32))`` (a 2-D uint8 array with at
    least 2 rows and columns) as exact integers: np.gradient's central differences are
    (f[i+1] - f[i-1]) / 2 and its one-sided edges f[1] - f[0], f[-1] - f[-2]."""
    f = a.astype(np.int16)
    gx = np.empty_like(f)
    gy = np.empty_like(f)
    gx[:, 1:-1] = f[:, 2:] - f[:, :-2]
    gx[:, 0] = 2 * (f[:, 1] - f[:, 0])
    gx[:, -1] = 2 * (f[:, -1] - f[:, -2])
    gy[1:-1] = f[2:] - f[:-2]
    gy[0] = 2 * (f[1] - f[0])
    gy[-1] = 2 * (f[-1] - f[-2])
    np.abs(gx, out=gx)
    np.abs(gy, out=gy)
    gx += gy
    return gx


def _bands(rows: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) runs of non-zero entries."""
    nz = np.flatnonzero(rows)
    if nz.size == 0:
        return []
    cut = np.flatnonzero(np.diff(nz) > 1)
    starts = np.concatenate([nz[:1], nz[cut + 1]])
    ends = np.concatenate([nz[cut], nz[-1:]]) + 1
    return list(zip(starts.tolist(), ends.tolist()))


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@hookimpl
def vistad_register_detectors() -> list[type]:
    return [BlobDetector]
