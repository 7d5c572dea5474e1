"""``yolo``: the learned robot detector (a YOLOv8-family network trained on simulated fluoroscopy).

Backends:

* ``onnxruntime`` (default): runs the exported ONNX model; imports only onnxruntime, OpenCV and
  numpy (no torch in the daemon). ``SessionOptions`` get a fixed ``intra_op_num_threads``
  (``threads``, default 2) and ``inter_op_num_threads`` = 1 so the detector never fights the
  loop for more cores than it was given, and by default no spin-waiting (``spin``): measured
  with ``bench/detector_cpu.py``, onnxruntime's spinning pool threads doubled the CPU per call
  (320 crop, 2 threads: 42 vs 22 ms) without making a call faster on a busy 2-core machine.
  ``stats()["engine"]`` reads the threads and spinning back from the live session.
* ``ultralytics``: loads a ``.pt`` (or ``.onnx``) through Ultralytics' ``predict`` (needs the
  ``train`` extra; imported at construction, offline, see :mod:`vistad.detector.offline`).

Per frame (a plain blocking method; the daemon runs it on its detector executor):

* with a **fresh** :class:`~vistad.types.SearchHint`: a ``crop_px`` square (default 160, grown
  to cover the hint radius) around the predicted position, clipped to the ROI, goes through the
  network at native scale (1 network px = 1 image px: the most accurate and fastest path);
  candidates farther than ``radius_px + hint_margin_px`` from the hint are dropped
  (``gate_to_hint``), and inside that gate the score threshold is ``hint_conf`` (lower than
  ``conf``: the tracker's prediction already confines the search, and end-on robots score low).
  When nothing is left, the full ROI is searched (``fallback_full``);
* with a **stale** hint (the robot was lost): the ``crop_px`` crop around it first, at ``conf``
  and without the gate (the search widens from where the robot was), then the full ROI;
* otherwise (the full search): coarse to fine where that is less work -- the ROI at
  ``search_scale`` (0.5) proposes, and native-scale ``crop_px`` windows around the ``confirm``
  best proposals decide (a proposal no window confirms is dropped, never returned); else the
  ROI letterboxed to ``full_imgsz`` (long side, padded to a multiple of 32; the model has
  dynamic input size) searched at once (:meth:`YoloDetector._full_plan`).

The ROI: the operator's box (``roi_px``) intersected with, by default, the band of
``lumen_radius + roi_band_mm`` around the twin's projected centerline
(:class:`~vistad.plugins.detectors.roi.CenterlineBand`): fiducials and markers off the vessel
never become candidates, and the full search runs on the band's bounding box (on the helix
bench 1024 x ~250 px instead of 1024 x 1024), which is what fits it in the frame budget.
:meth:`YoloDetector.explain` says which stage dropped the best box of a missed frame.

Exposure (``exposure``, default ``retry``): a search that finds nothing above its floor runs
once more on the same patch with the exposure flattened (divided by its grey-closing envelope of
``flatten_mm``, at the patch's median level). The training scenes never had an exposure step: a
robot at a bright collimator edge scores 0.001-0.02 raw and 0.6-0.8 flattened. Frames the raw
network handles cost nothing extra; ``flatten`` applies it to every search, ``raw`` never.

Decoding: the model outputs (1, 5, N) rows cx, cy, w, h, score in network-input pixels (pixel-edge
coordinates, as Ultralytics labels); rows above ``conf`` go through ``cv2.dnn.NMSBoxes``
(``iou``), are mapped back to image pixels (pixel centres at integers, as vistad's image frame)
and filtered to the ROI (centre inside). ``Detection.confidence`` is the network's score;
``length_px``/``width_px`` are the box's long/short side and ``angle_deg`` 0 or 90 (a box has no
finer angle). Candidates come most confident first, at most ``max_candidates``. ``refine``
(off by default) moves each centre to the darkness centroid inside its box.

Start-up does all heavy work once: the imports, the session (or model) creation and a warm-up
inference at each input size the hot path uses, so the first frame is as fast as the rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.plugins.detectors.explain import Candidate, MissReport, explain_from_trace
from vistad.plugins.detectors.roi import CenterlineBand, check_roi as _check_roi, roi_box as _roi_box
from vistad.protocols import Counters, PluginContext
from vistad.types import Detection, SearchHint

log = structlog.get_logger(__name__)

#: The model that ships with the package (vistad/data/models/robot_yolo.onnx).
PACKAGED_MODEL = Path(__file__).resolve().parents[2] / "data" / "models" / "robot_yolo.onnx"

_PAD_VALUE = 114  # Ultralytics' letterbox grey
_STRIDE = 32
# The fixed cost of one more inference, in input pixels: measured quiet on the 2-core bench
# machine (2 threads, bench/detector_latency.py), a run costs ~2.8 ms + 0.114 ms per 1000 input
# px (160 x 160: 5.7 ms, 640 x 256: ~21 ms), i.e. ~24 000 px of input
_RUN_COST_PX = 24_576


class YoloDetector:
    """YOLO robot detector on an ONNX (onnxruntime) or .pt (Ultralytics) model; image pixels."""

    name = "yolo"
    kind = "detector"

    @dataclass(frozen=True)
    class Options:
        model: str = field(default="", metadata={"help": "model file (.onnx for onnxruntime, .pt for ultralytics); empty = the packaged model"})
        backend: str = field(default="onnxruntime", metadata={"choices": ("onnxruntime", "ultralytics"), "help": "inference engine"})
        conf: float = field(default=0.02, metadata={"min": 0.0, "max": 1.0, "help": "minimum network score of a candidate (small-object scores run low: IoU-aware)"})
        hint_conf: float = field(default=0.005, metadata={"min": 0.0, "max": 1.0, "help": "minimum score inside the gate of a fresh hint (the tracker's prior already confines the search)"})
        iou: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "NMS IoU threshold"})
        crop_px: int = field(default=160, metadata={"min": 64, "help": "side of the crop searched around a fresh hint (px, multiple of 32; grown to cover the hint radius)"})
        full_imgsz: int = field(default=640, metadata={"min": 64, "help": "network size of a full-ROI search (long side, px, multiple of 32)"})
        search_scale: float = field(default=0.5, metadata={"min": 0.1, "max": 1.0, "help": "scale of a full-ROI search's first pass (1 = native scale, one pass); below 1 its best proposals are confirmed at native scale"})
        confirm: int = field(default=2, metadata={"min": 0, "max": 8, "help": "first-pass proposals re-searched at native scale in a crop_px window, best first (0 = return the first pass's boxes)"})
        confirm_ratio: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "a proposal after the best is confirmed only if its first-pass score is at least this fraction of the best's"})
        threads: int = field(default=2, metadata={"min": 1, "help": "onnxruntime intra-op threads (torch threads for ultralytics)"})
        spin: bool = field(default=False, metadata={"help": "onnxruntime worker threads spin-wait for work (off: an idle worker sleeps and leaves its core to the loop and the renderer)"})
        max_candidates: int = field(default=8, metadata={"min": 1, "help": "most candidates returned per frame"})
        use_hint: bool = field(default=True, metadata={"help": "search a crop around a fresh hint"})
        gate_to_hint: bool = field(default=True, metadata={"help": "with a fresh hint, drop candidates beyond its radius plus the margin"})
        hint_margin_px: float = field(default=24.0, metadata={"min": 0.0, "help": "added to the hint radius for the gate (px)"})
        fallback_full: bool = field(default=True, metadata={"help": "search the whole ROI when the hint crop finds nothing"})
        refine: bool = field(default=False, metadata={"help": "move each centre to the background-subtracted darkness centroid in its box (off: a wire beside the robot biases it)"})
        warmup: bool = field(default=True, metadata={"help": "run warm-up inferences at start-up"})
        roi_band_mm: float = field(default=2.0, metadata={"min": 0.0, "help": "default ROI: the twin's projected centerline +- (lumen radius + this); 0 = off"})
        exposure: str = field(default="retry", metadata={"choices": ("raw", "retry", "flatten"), "help": "exposure flattening of the network input: never, on a search that found nothing, always"})
        flatten_mm: float = field(default=8.0, metadata={"min": 0.5, "help": "side of the flattening closing's square (mm; 40 px without a registration); > robot length"})

        def __post_init__(self) -> None:
            for key in ("crop_px", "full_imgsz"):
                v = getattr(self, key)
                if v % _STRIDE:
                    raise ValueError(f"{key} = {v}, expected a multiple of {_STRIDE}")
            # also checked here (not only by the config loader's min/max): TOML allows nan and
            # inf, which pass any range comparison, and code may build Options directly
            s = self.search_scale
            if isinstance(s, bool) or not isinstance(s, (int, float)) or not math.isfinite(s) or not 0.1 <= s <= 1.0:
                raise ValueError(f"search_scale = {s!r}, expected a number from 0.1 to 1 (1 = one native-scale pass)")
            c = self.confirm
            if isinstance(c, bool) or not isinstance(c, int) or not 0 <= c <= 8:
                raise ValueError(f"confirm = {c!r}, expected a whole number from 0 to 8 (0 = no native-scale confirmation)")
            q = self.confirm_ratio
            if isinstance(q, bool) or not isinstance(q, (int, float)) or not math.isfinite(q) or not 0.0 <= q <= 1.0:
                raise ValueError(f"confirm_ratio = {q!r}, expected a number from 0 to 1 (a fraction of the best proposal's score)")

    def __init__(self, options: "YoloDetector.Options", ctx: PluginContext) -> None:
        self.options = o = options
        self.ctx = ctx
        self._roi = _check_roi(ctx.roi_px)
        lumen_mm = float(getattr(ctx.twin, "lumen_radius_mm", None) or 1.0) if ctx.twin is not None else 1.0
        self.band = CenterlineBand.from_context(ctx, lumen_mm + o.roi_band_mm) if o.roi_band_mm > 0 else None
        self._frame = np.zeros((1, 1), np.uint8)
        self._flatten_px = _flatten_side_px(o.flatten_mm, ctx)
        self.model_path = self._model_path(o, ctx)
        if o.backend == "onnxruntime":
            self._engine: _Engine = _OrtEngine(self.model_path, o.threads, o.spin)
        else:
            self._engine = _UltralyticsEngine(self.model_path, o.threads)
        self.stats = _Stats({"frames": 0, "crop_searches": 0, "line_searches": 0, "full_searches": 0, "fallbacks": 0, "detections": 0,
                             "flattened_retries": 0, "confirm_searches": 0, "unconfirmed": 0}, self._engine.settings())
        if o.warmup:
            self._warmup()
        log.info("yolo_ready", model=str(self.model_path), **self._engine.settings())

    @staticmethod
    def _model_path(o: "YoloDetector.Options", ctx: PluginContext) -> Path:
        if not o.model:
            if o.backend != "onnxruntime":
                raise InputError("[detector.yolo] model is empty with backend 'ultralytics'; expected the path of a trained .pt")
            path = PACKAGED_MODEL
        else:
            path = ctx.resolve_path(o.model)
        if not path.is_file():
            raise InputError(f"[detector.yolo] model = {str(path)!r} not found; expected a trained model file (.onnx or .pt)")
        if o.backend == "onnxruntime" and path.suffix != ".onnx":
            raise InputError(f"[detector.yolo] model = {str(path)!r} with backend 'onnxruntime'; expected an .onnx file (export it with `vistad detector train`)")
        return path

    def _warmup(self) -> None:
        """Run each input shape the hot path uses once (allocations, kernel selection)."""
        o = self.options
        w, h = 1024, 1024
        if self.ctx.projection is not None and getattr(self.ctx.projection, "image_size", None):
            w, h = (int(x) for x in self.ctx.projection.image_size)
        img = np.full((h, w), 128, np.uint8)
        self._frame = img
        roi = self._roi_box(w, h)
        self._search_full(img, roi)
        if self._full_plan(roi)[1]:  # the confirmation window's shape (a blank frame proposes nothing)
            self._confirm(img, roi, [Detection(u_px=0.5 * (roi[0] + roi[2]), v_px=0.5 * (roi[1] + roi[3]), confidence=1.0)], False, None)
        if o.use_hint:
            self._search_crop(img, roi, SearchHint(0.5 * (roi[0] + roi[2]), 0.5 * (roi[1] + roi[3]), 0.25 * o.crop_px))
        if o.exposure != "raw":
            _flatten(img, self._flatten_px)
        self.stats.update(frames=0, crop_searches=0, line_searches=0, full_searches=0, fallbacks=0, detections=0, flattened_retries=0,
                          confirm_searches=0, unconfirmed=0)

    # -- the hot path (runs on the detector executor) -----------------------------------------
    def detect(self, image: np.ndarray, hint: SearchHint | None) -> list[Detection]:
        """Robot candidates inside the ROI, most confident first (possibly empty).

        Search order: the crop around a fresh hint (gated, ``hint_conf``); after a loss (a stale
        hint) the crop around that hint with ``conf`` (the search widens along the centerline
        from where the robot was); then the whole ROI (the band around the twin's centerline).

        Raises ValueError for an image that is not a non-empty 2-D uint8 array.
        """
        img = _check_image(image)
        self._frame = img  # the full frame, for the centre refinement of candidates
        self.stats["frames"] += 1
        found, _ = self._detect(img, hint, None)
        self.stats["detections"] += len(found)
        return found

    def explain(self, image: np.ndarray, hint: SearchHint | None, truth_px: tuple[float, float] | None = None) -> MissReport:
        """Why the best candidate was not returned (see :mod:`vistad.plugins.detectors.explain`).

        Runs the same searches with the score floor at 0.001 so that boxes the network did put
        near the robot are seen with the stage (confidence, gate, ROI, NMS) that dropped them.
        """
        img = _check_image(image)
        self._frame = img
        trace: list[Candidate] = []
        found, searched = self._detect(img, hint, trace)
        return explain_from_trace("yolo", found, trace, searched, hint, truth_px, 12.0, img.shape)

    def _roi_box(self, w: int, h: int) -> tuple[int, int, int, int]:
        roi = _roi_box(self._roi, w, h)
        if roi is not None and self.band is not None:
            b = self.band.box(w, h, self.options.hint_margin_px)
            roi = None if b is None else (max(roi[0], b[0]), max(roi[1], b[1]), min(roi[2], b[2]), min(roi[3], b[3]))
            if roi is not None and (roi[2] <= roi[0] or roi[3] <= roi[1]):
                roi = None
        if roi is None:
            raise ValueError(f"yolo: ROI {self._roi} (and the twin's centerline band) does not overlap the {w}x{h} image")
        return roi

    def _detect(self, img: np.ndarray, hint: SearchHint | None, trace: list[Candidate] | None
                ) -> tuple[list[Detection], list[tuple[str, tuple[int, int, int, int]]]]:
        h, w = img.shape
        roi = self._roi_box(w, h)
        o = self.options
        searched: list[tuple[str, tuple[int, int, int, int]]] = []
        if hint is not None and o.use_hint and _finite(hint.u_px, hint.v_px, hint.radius_px):
            found = self._search_crop(img, roi, hint, trace, searched)
            if found is not None:
                if found or not o.fallback_full:
                    return found, searched
                self.stats["fallbacks"] += 1
        return self._search_full(img, roi, trace, searched), searched

    def _search_crop(self, img: np.ndarray, roi: tuple[int, int, int, int], hint: SearchHint, trace: list[Candidate] | None = None,
                     searched: list | None = None) -> list[Detection] | None:
        """Native-scale search in a window around the hint; None when the window is the ROI.

        A fresh hint gates the candidates to its radius (+ margin) at ``hint_conf``; a stale one
        (the robot was lost) keeps ``conf`` and no gate: the window only says where to look first.
        """
        o = self.options
        r_gate = max(0.0, float(hint.radius_px)) + o.hint_margin_px
        side = max(o.crop_px, _ceil_to(2.0 * r_gate, _STRIDE)) if hint.fresh else o.crop_px
        rw, rh = roi[2] - roi[0], roi[3] - roi[1]
        if side >= max(rw, rh):
            return None  # the window would hold the whole ROI: the full search is the same work
        x0, y0, x1, y1 = _window(roi, hint.u_px, hint.v_px, side)
        crop = img[y0:y1, x0:x1]
        if searched is not None:
            searched.append(("hint crop" if hint.fresh else "stale-hint crop", (x0, y0, x1, y1)))
        if not hint.fresh:
            self.stats["line_searches"] += 1
            return self._run(crop, 1.0, (x0, y0), (side, side), roi, trace=trace)
        self.stats["crop_searches"] += 1
        if not o.gate_to_hint:
            return self._run(crop, 1.0, (x0, y0), (side, side), roi, trace=trace)
        return self._run(crop, 1.0, (x0, y0), (side, side), roi, conf=min(o.conf, o.hint_conf), trace=trace,
                         gate=(hint.u_px, hint.v_px, r_gate))

    def _full_plan(self, roi: tuple[int, int, int, int]) -> tuple[float, bool]:
        """(scale of the first pass, whether its proposals are confirmed at native scale).

        One pass at the largest scale ``full_imgsz`` allows (native where it fits) unless the
        two-stage search costs less: a first pass at ``search_scale`` plus one ``crop_px`` window,
        each inference counted as its input pixels plus a fixed per-run cost (a small ROI is
        searched natively at once).
        """
        o = self.options
        w, h = roi[2] - roi[0], roi[3] - roi[1]
        one = min(1.0, o.full_imgsz / max(w, h))
        if o.search_scale >= one:
            return one, False
        r = o.search_scale
        if o.confirm == 0:
            return r, False
        area = lambda s: _ceil_to(w * s, _STRIDE) * _ceil_to(h * s, _STRIDE)  # noqa: E731
        if area(r) + o.crop_px * o.crop_px + _RUN_COST_PX >= area(one):
            return one, False
        return r, True

    def _search_full(self, img: np.ndarray, roi: tuple[int, int, int, int], trace: list[Candidate] | None = None,
                     searched: list | None = None) -> list[Detection]:
        """The whole ROI, coarse to fine (see :meth:`_full_plan`).

        With the twin's band the ROI is the band's bounding box, usually far smaller than the
        frame (the helix bench: 1024 x 250 px). Two-stage (the default where it is less work): the
        ROI at ``search_scale`` proposes, and the ``confirm`` best proposals are each searched
        again in a native-scale ``crop_px`` window around them, gated to the proposal at
        ``hint_conf`` (the first pass already scored it at ``conf``): what is returned is the
        native-scale boxes, as accurate as the tracking crop. A proposal the native window does
        not confirm is dropped, and so are proposals beyond ``confirm`` or scored below
        ``confirm_ratio`` of the best: nothing is returned that only the coarse pass saw.
        Why: the one native pass over the held-out band's box (609 x 250 px) cost p50 23.5 / p99
        41.5 ms here (quiet, 2 threads); the half-scale pass and one window are ~40 % of its
        network input (measured p99 16.5-27 ms, docs/detection.md).
        """
        o = self.options
        r, two_stage = self._full_plan(roi)
        sub = img[roi[1] : roi[3], roi[0] : roi[2]]
        h, w = sub.shape
        if r < 1.0:
            # the two-stage pass downsamples as the training crops were (area averaging); the
            # one-pass letterbox keeps Ultralytics' bilinear
            interp = cv2.INTER_AREA if two_stage else cv2.INTER_LINEAR
            sub = cv2.resize(sub, (max(1, round(w * r)), max(1, round(h * r))), interpolation=interp)
        shape = (_ceil_to(sub.shape[1], _STRIDE), _ceil_to(sub.shape[0], _STRIDE))
        self.stats["full_searches"] += 1
        if searched is not None:
            searched.append(("roi" if not two_stage else f"roi at scale {r:g}", roi))
        # exact per-axis scale (the rounded resize), so boxes map back without a bias
        scale = (sub.shape[1] / w, sub.shape[0] / h)
        if not two_stage:
            return self._run(sub, scale, (roi[0], roi[1]), shape, roi, trace=trace)
        first: list[Candidate] | None = None if trace is None else []
        n_flat = self.stats["flattened_retries"]
        props = self._run(sub, scale, (roi[0], roi[1]), shape, roi, trace=first)
        # a proposal the first pass found only on the exposure-flattened patch is confirmed on a
        # flattened window too (and a raw one raw): at most one inference per confirmation
        flattened = o.exposure == "flatten" or self.stats["flattened_retries"] > n_flat
        found = self._confirm(img, roi, props, flattened, trace, searched)
        if trace is not None and first is not None:
            for c in first:
                if c.stage == "accepted":
                    # the native window's own boxes are in the trace; the coarse box is a proposal
                    trace.append(Candidate("unconfirmed" if not _near_any(c.u_px, c.v_px, found) else "proposal", c.u_px, c.v_px,
                                           {**c.detail, "pass": f"scale {r:g}"}))
                else:
                    trace.append(Candidate(c.stage, c.u_px, c.v_px, {**c.detail, "pass": f"scale {r:g}"}))
        return found

    def _confirm(self, img: np.ndarray, roi: tuple[int, int, int, int], props: list[Detection], flattened: bool,
                 trace: list[Candidate] | None, searched: list | None = None) -> list[Detection]:
        """Native-scale windows around the ``confirm`` best proposals; their boxes, best first."""
        o = self.options
        side = o.crop_px
        out: list[Detection] = []
        # the first pass scores the whole ROI on one footing; each window sees only its own
        # context, so a window's score is not comparable across windows: a proposal far weaker
        # than the best is not confirmed (measured: the robot was the first pass's best proposal
        # in all 880 held-out and variant frames with a two-stage plan, and a dot proposed at
        # 0.14 of its score outscored it in its own window, 0.55 vs 0.46)
        floor = o.confirm_ratio * props[0].confidence if props else 0.0
        todo = [p for p in props[: o.confirm] if p.confidence >= floor]
        for p in todo:
            if _near_any(p.u_px, p.v_px, out):
                continue  # a box already confirmed covers this proposal (the same robot)
            x0, y0, x1, y1 = _window(roi, p.u_px, p.v_px, side)
            if searched is not None:
                searched.append(("confirmation window", (x0, y0, x1, y1)))
            patch = img[y0:y1, x0:x1]
            if flattened:
                patch = _flatten(patch, self._flatten_px)
            self.stats["confirm_searches"] += 1
            gate = (p.u_px, p.v_px, o.hint_margin_px + 0.5 * max(p.length_px, p.width_px, 0.0))
            got = self._decode(patch, 1.0, (x0, y0), (side, side), roi, min(o.conf, o.hint_conf), trace, gate)
            if not got:
                self.stats["unconfirmed"] += 1
            out.extend(d for d in got if not _near_any(d.u_px, d.v_px, out))
        self.stats["unconfirmed"] += len(props) - len(todo)
        out.sort(key=lambda d: -d.confidence)
        return out[: o.max_candidates]

    def _run(self, patch: np.ndarray, scale: float | tuple[float, float], origin: tuple[int, int], shape: tuple[int, int],
             roi: tuple[int, int, int, int], conf: float | None = None, trace: list[Candidate] | None = None,
             gate: tuple[float, float, float] | None = None) -> list[Detection]:
        """Network on ``patch`` padded (right/bottom) to ``shape`` (w, h); boxes in image px.

        Candidates outside the ROI box or the twin's band, or beyond ``gate`` (u, v, radius px),
        are dropped; with ``trace`` every box down to a score of 0.001 is recorded with the stage
        that dropped it. ``exposure`` decides whether the patch is flattened first, or on a
        search that found nothing.
        """
        o = self.options
        conf = o.conf if conf is None else conf
        if o.exposure == "flatten":
            return self._decode(_flatten(patch, self._flatten_px * _min_scale(scale)), scale, origin, shape, roi, conf, trace, gate)
        out = self._decode(patch, scale, origin, shape, roi, conf, trace, gate)
        if not out and o.exposure == "retry":
            # nothing above the floor: the robot may sit at an exposure step (a collimator edge,
            # a wedge) or in a dark corner that the training scenes never had; the same patch with
            # the exposure flattened (divided by its grey-closing envelope) is one more inference
            # only on such frames (measured: a robot at a collimator edge scores 0.001-0.02 raw,
            # 0.6-0.8 flattened)
            self.stats["flattened_retries"] += 1
            out = self._decode(_flatten(patch, self._flatten_px * _min_scale(scale)), scale, origin, shape, roi, conf, trace, gate)
        return out

    def _decode(self, patch: np.ndarray, scale: float | tuple[float, float], origin: tuple[int, int], shape: tuple[int, int],
                roi: tuple[int, int, int, int], conf: float, trace: list[Candidate] | None,
                gate: tuple[float, float, float] | None) -> list[Detection]:
        o = self.options
        floor = min(conf, 1e-3) if trace is not None else conf
        rows = self._engine.infer(patch, shape, floor)  # (K, 5): cx, cy, w, h, score (network px)
        if len(rows) == 0:
            return []
        sx, sy = (scale, scale) if isinstance(scale, float) else scale
        boxes = [[float(cx - bw / 2), float(cy - bh / 2), float(bw), float(bh)] for cx, cy, bw, bh, _ in rows]
        scores = [float(s) for s in rows[:, 4]]
        keep = cv2.dnn.NMSBoxes(boxes, scores, floor, o.iou)
        keep = np.asarray(keep, dtype=int).reshape(-1)
        out: list[Detection] = []
        kept = set(keep.tolist())
        order = sorted(kept, key=lambda k: -scores[k])
        if trace is not None:
            order += sorted(set(range(len(rows))) - kept, key=lambda k: -scores[k])[:50]
        for i in order:
            cx, cy, bw, bh, score = (float(x) for x in rows[i])
            # network edge coordinates -> image pixel-centre coordinates
            u = cx / sx + origin[0] - 0.5
            v = cy / sy + origin[1] - 0.5
            stage = "accepted"
            if not (roi[0] - 0.5 <= u < roi[2] - 0.5 and roi[1] - 0.5 <= v < roi[3] - 0.5):
                stage = "roi"
            elif self.band is not None and not self.band.contains(u, v):
                stage = "roi"
            elif score < conf:
                stage = "confidence"
            elif gate is not None and math.hypot(u - gate[0], v - gate[1]) > gate[2]:
                stage = "gate"
            elif i not in kept:
                stage = "nms"
            elif len(out) >= o.max_candidates:
                stage = "ranking"
            w_px, h_px = bw / sx, bh / sy
            if stage != "accepted":
                if trace is not None:
                    trace.append(Candidate(stage, u, v, {"score": round(score, 4), "conf": conf, "box_px": [round(w_px, 1), round(h_px, 1)]}))
                continue
            if o.refine:
                u, v = _refine_centre(self._frame, u, v, w_px, h_px)
            d = Detection(
                u_px=u, v_px=v, confidence=min(1.0, max(0.0, score)),
                bbox_px=(u - w_px / 2, v - h_px / 2, u + w_px / 2, v + h_px / 2),
                length_px=max(w_px, h_px), width_px=min(w_px, h_px), angle_deg=0.0 if w_px >= h_px else 90.0,
            )
            out.append(d)
            if trace is not None:
                trace.append(Candidate("accepted", u, v, {"score": round(score, 4)}, detection=d))
        return out


# -- engines ------------------------------------------------------------------------------------

class _Stats(Counters):
    """The counters plus the engine's settings as the engine reports them (``engine``: what the
    inference really runs with, e.g. in the detector's worker process)."""

    def __init__(self, counts: dict[str, int], engine: dict[str, Any]) -> None:
        super().__init__(counts)
        self.engine = engine

    def __call__(self) -> dict[str, Any]:  # type: ignore[override]
        return {**self, "engine": dict(self.engine)}


class _Engine:
    def settings(self) -> dict[str, Any]:
        """backend, threads, spinning: read back from the live engine, not from the options."""
        raise NotImplementedError

    def infer(self, patch: np.ndarray, shape: tuple[int, int], conf: float) -> np.ndarray:
        """Rows (cx, cy, w, h, score) above ``conf``, network-input pixels of a (w, h) input."""
        raise NotImplementedError


class _OrtEngine(_Engine):
    """onnxruntime session with fixed threads; one reusable input buffer per input shape."""

    def __init__(self, path: Path, threads: int, spin: bool = False) -> None:
        try:
            import onnxruntime as ort
        except ImportError:
            raise InputError("[detector.yolo] backend 'onnxruntime' needs the onnxruntime package; expected `pip install onnxruntime`") from None
        so = ort.SessionOptions()
        so.intra_op_num_threads = int(threads)
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        so.log_severity_level = 3
        # onnxruntime's pool threads spin-wait for the next op by default: on a 2-core bench that
        # burns the core the renderer, the world physics and the loop need between and after
        # inferences; without spinning a worker sleeps when idle (costs a wake-up per op)
        spin_flag = "1" if spin else "0"
        so.add_session_config_entry("session.intra_op.allow_spinning", spin_flag)
        so.add_session_config_entry("session.inter_op.allow_spinning", spin_flag)
        try:
            self.session = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])
        except Exception as e:  # onnxruntime raises its own exception types for bad files
            raise InputError(f"[detector.yolo] model = {str(path)!r} cannot be loaded by onnxruntime ({type(e).__name__}); expected an exported YOLO .onnx") from e
        inp = self.session.get_inputs()[0]
        self.input_name = inp.name
        self.channels = int(inp.shape[1]) if isinstance(inp.shape[1], int) else 3
        fixed = [d for d in inp.shape[2:] if isinstance(d, int)]
        self.fixed_size = tuple(inp.shape[2:]) if len(fixed) == 2 else None
        out = self.session.get_outputs()[0]
        if len(out.shape) != 3 or (isinstance(out.shape[1], int) and out.shape[1] < 5):
            raise InputError(f"[detector.yolo] model = {str(path)!r} has output shape {out.shape}; expected (1, 4 + classes, N) of a YOLO detector")
        self._buffers: dict[tuple[int, int], np.ndarray] = {}

    def settings(self) -> dict[str, Any]:
        so = self.session.get_session_options()
        return {"backend": "onnxruntime", "threads": int(so.intra_op_num_threads),
                "spinning": so.get_session_config_entry("session.intra_op.allow_spinning") != "0"}

    def infer(self, patch: np.ndarray, shape: tuple[int, int], conf: float) -> np.ndarray:
        if self.fixed_size is not None:
            shape = (int(self.fixed_size[1]), int(self.fixed_size[0]))
        w, h = shape
        buf = self._buffers.get(shape)
        if buf is None:
            buf = self._buffers[shape] = np.empty((1, self.channels, h, w), np.float32)
        ph, pw = min(h, patch.shape[0]), min(w, patch.shape[1])
        plane = buf[0, 0]
        plane[:ph, :pw] = patch[:ph, :pw]
        plane[ph:, :] = _PAD_VALUE
        plane[:ph, pw:] = _PAD_VALUE
        plane *= np.float32(1.0 / 255.0)
        for c in range(1, self.channels):
            buf[0, c] = plane  # grayscale: the 3 input channels are the same image
        y = self.session.run(None, {self.input_name: buf})[0][0]  # (4 + nc, N)
        score = y[4:].max(axis=0) if y.shape[0] > 5 else y[4]
        idx = np.flatnonzero(score > conf)
        if idx.size == 0:
            return np.zeros((0, 5), np.float32)
        return np.column_stack([y[:4, idx].T, score[idx]]).astype(np.float32)


class _UltralyticsEngine(_Engine):
    """Ultralytics ``YOLO(...).predict`` on the same letterboxed patch (for comparison/.pt use)."""

    def __init__(self, path: Path, threads: int) -> None:
        from vistad.detector.offline import load_ultralytics

        load_ultralytics(threads=threads, verbose=False)
        from ultralytics import YOLO

        # load_ultralytics pinned the thread count every new predictor sets to ``threads``
        self.model = YOLO(str(path), task="detect")

    def settings(self) -> dict[str, Any]:
        import torch

        return {"backend": "ultralytics", "threads": int(torch.get_num_threads()), "spinning": False}

    def infer(self, patch: np.ndarray, shape: tuple[int, int], conf: float) -> np.ndarray:
        w, h = shape
        canvas = np.full((h, w), _PAD_VALUE, np.uint8)
        ph, pw = min(h, patch.shape[0]), min(w, patch.shape[1])
        canvas[:ph, :pw] = patch[:ph, :pw]
        r = self.model.predict(canvas, imgsz=(h, w), conf=conf, iou=1.0, verbose=False, device="cpu", max_det=300)[0]
        b = r.boxes
        if b is None or len(b) == 0:
            return np.zeros((0, 5), np.float32)
        xywh = b.xywh.cpu().numpy()
        return np.column_stack([xywh, b.conf.cpu().numpy()]).astype(np.float32)


# -- helpers ------------------------------------------------------------------------------------

def _refine_centre(img: np.ndarray, u: float, v: float, w_px: float, h_px: float) -> tuple[float, float]:
    """The darkness-weighted centroid of the object in a detected box (image px).

    Why: the network's box centre carries a pixel or so of regression noise; the robot is a
    compact dark object, so the centroid of its background-subtracted darkness (above a third of
    its peak, to leave noise and faint clutter out) inside the box grown by 3 px is unbiased for
    any orientation. The background is the median of a 3 px ring around that window. Falls back
    to the network centre when the window holds no clear dark object or the centroid would move
    by more than a quarter of the box.
    """
    H, W = img.shape
    pad, ring = 3.0, 3
    x0 = max(0, int(math.floor(u - w_px / 2 - pad)))
    x1 = min(W, int(math.ceil(u + w_px / 2 + pad)) + 1)
    y0 = max(0, int(math.floor(v - h_px / 2 - pad)))
    y1 = min(H, int(math.ceil(v + h_px / 2 + pad)) + 1)
    X0, X1, Y0, Y1 = max(0, x0 - ring), min(W, x1 + ring), max(0, y0 - ring), min(H, y1 + ring)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return u, v
    outer = img[Y0:Y1, X0:X1].astype(np.float32)
    mask = np.ones(outer.shape, bool)
    mask[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0] = False
    if not mask.any():
        return u, v
    bg = float(np.median(outer[mask]))
    patch = cv2.GaussianBlur(outer[y0 - Y0 : y1 - Y0, x0 - X0 : x1 - X0], (0, 0), 1.0)
    dark = bg - patch
    peak = float(dark.max())
    if peak <= 4.0:  # grey levels: no clear dark object here
        return u, v
    wgt = np.maximum(dark - peak / 3.0, 0.0)
    tot = float(wgt.sum())
    if tot <= 0.0:
        return u, v
    ys, xs = np.mgrid[y0:y1, x0:x1]
    cu, cv = float((wgt * xs).sum() / tot), float((wgt * ys).sum() / tot)
    if abs(cu - u) > 0.25 * w_px + 1.0 or abs(cv - v) > 0.25 * h_px + 1.0:
        return u, v
    return cu, cv


def _flatten_side_px(flatten_mm: float, ctx: PluginContext) -> float:
    """The flattening closing's side in image px: ``flatten_mm`` at the registration's scale."""
    if ctx.projection is None:
        return 40.0
    centre = None if ctx.twin is None else np.asarray(ctx.twin.centerline_mm, float).mean(axis=0)
    try:
        s = float(ctx.projection.mm_per_px(centre))
    except Exception:  # a registration without a usable scale here: the bench's size
        return 40.0
    return flatten_mm / s if math.isfinite(s) and s > 0 else 40.0


def _min_scale(scale: float | tuple[float, float]) -> float:
    return float(scale) if isinstance(scale, float) else float(min(scale))


def _flatten(patch: np.ndarray, side_px: float) -> np.ndarray:
    """``patch`` (uint8, dark robot) divided by its exposure envelope, at its median level.

    The envelope is a grey closing (max then min over a square wider than the robot: every
    dark object narrower than it is filled in) of the lightly smoothed patch, smoothed 5x5: a
    step in exposure (a collimator blade) survives a closing exactly, so dividing by it levels
    both sides of the edge while the robot keeps its relative contrast.
    """
    k = max(5, int(math.ceil(side_px)) | 1)
    sm = cv2.GaussianBlur(patch, (5, 5), 1.0)
    env = cv2.morphologyEx(sm, cv2.MORPH_CLOSE, cv2.getStructuringElement(cv2.MORPH_RECT, (k, k)))
    env = cv2.blur(env, (5, 5)).astype(np.float32)
    level = float(np.median(env[:: 4, :: 4]))
    out = patch.astype(np.float32) * (np.float32(level) / np.maximum(env, np.float32(1.0)))
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _window(roi: tuple[int, int, int, int], u: float, v: float, side: int) -> tuple[int, int, int, int]:
    """A ``side`` square centred on (u, v), shifted (not shrunk: one input shape, one fast path)
    to lie inside the ROI, clipped where the ROI is smaller; [x0, x1) x [y0, y1) image px."""
    x0 = int(round(u - side / 2))
    y0 = int(round(v - side / 2))
    x0 = min(max(x0, roi[0]), max(roi[0], roi[2] - side))
    y0 = min(max(y0, roi[1]), max(roi[1], roi[3] - side))
    return x0, y0, min(x0 + side, roi[2]), min(y0 + side, roi[3])


def _near_any(u: float, v: float, dets: list[Detection]) -> bool:
    """(u, v) lies within half the long side (at least 4 px) of a detection's centre."""
    return any(math.hypot(u - d.u_px, v - d.v_px) <= max(4.0, 0.5 * d.length_px) for d in dets)


def _ceil_to(x: float, k: int) -> int:
    return int(math.ceil(x / k) * k)


def _check_image(image: Any) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise ValueError(f"yolo: image must be a numpy array, got {type(image).__name__}")
    if image.ndim != 2:
        raise ValueError(f"yolo: image must be 2-D (rows, columns), got shape {tuple(image.shape)}")
    if image.dtype != np.uint8:
        raise ValueError(f"yolo: image dtype is {image.dtype}, expected uint8")
    if image.size == 0:
        raise ValueError(f"yolo: image is empty (shape {tuple(image.shape)})")
    return image


def _finite(*xs: float) -> bool:
    return all(isinstance(x, (int, float)) and math.isfinite(x) for x in xs)


@hookimpl
def vistad_register_detectors() -> list[type]:
    return [YoloDetector]
