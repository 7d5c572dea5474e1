"""Why did a detector miss? One report per frame without a (correct) detection.

Both detectors implement ``explain(image, hint, truth_px=None) -> MissReport``: they run their
search again with a trace of every candidate and the stage that rejected it, then name the stage
that rejected the *best* candidate:

* ``threshold`` -- nothing near the robot rose above the detection threshold (blob), or the
  network put no box there at all (yolo: ``network``);
* ``area`` / ``length`` / ``width`` / ``elongation`` -- a blob was there, but its size or shape in
  millimetres was outside the limits (the limits come from the robot's configured size);
* ``confidence`` -- it passed the shape limits but scored below the confidence floor (blob: the
  floor of its prior tier; yolo: ``conf`` or ``hint_conf``);
* ``gate`` -- it lay beyond the fresh hint's gate (yolo);
* ``roi`` -- outside the operator's box or the band around the twin's projected centerline;
* ``unconfirmed`` -- the full search's half-scale pass proposed it, but the native-scale window
  around it found nothing there (yolo), or it ranked beyond ``confirm`` or scored under
  ``confirm_ratio`` of the best proposal;
* ``ranking`` -- it was returned, but another candidate scored higher;
* ``detected`` -- nothing was missed (the report says so).

The best candidate is the one nearest the true position when the caller knows it (a bench, a
replay with truth), else the rejected candidate that came closest to acceptance. Frames of
reference: image pixels (u right, v down). Offline/debug only: never on the hot path.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from vistad.types import Detection, SearchHint

#: How close each stage comes to acceptance (higher = later in the pipeline).
_STAGE_ORDER = {"threshold": 0, "network": 0, "area": 1, "roi": 2, "length": 3, "width": 3, "elongation": 4, "gate": 5,
                "confidence": 6, "nms": 7, "unconfirmed": 7, "proposal": 1, "accepted": 8}

_REASONS = {
    "threshold": "no blob near the robot rose above the detection threshold",
    "network": "the network put no box near the robot",
    "area": "its thresholded area was outside the limits",
    "length": "its length was outside the limits",
    "width": "its width was outside the limits",
    "elongation": "its length/width was outside the limits",
    "confidence": "it scored below the confidence floor",
    "gate": "it lay outside the fresh hint's gate",
    "roi": "it lay outside the ROI (operator box or the twin's centerline band)",
    "nms": "a higher-scoring overlapping box suppressed it",
    "unconfirmed": "the full search's coarse pass proposed it, but the native-scale window did not confirm it (or it ranked beyond `confirm`, or under `confirm_ratio` of the best)",
    "proposal": "a coarse-pass proposal (its native-scale box is reported separately)",
    "ranking": "it was returned, but another candidate ranked first",
    "detected": "detected",
}


@dataclass
class Candidate:
    """One candidate of a traced search and the stage that rejected it ("accepted" if none)."""

    stage: str
    u_px: float
    v_px: float
    detail: dict[str, Any] = field(default_factory=dict)
    box: tuple[int, int, int, int] | None = None
    detection: Detection | None = None


@dataclass
class MissReport:
    """The stage that rejected the best candidate of one frame, in words and numbers."""

    detector: str
    stage: str
    reason: str
    u_px: float | None
    v_px: float | None
    detail: dict[str, Any]
    searched: list[dict[str, Any]]
    crop_box: tuple[int, int, int, int] | None

    def to_json(self) -> dict[str, Any]:
        return {"detector": self.detector, "stage": self.stage, "reason": self.reason,
                "u_px": _r(self.u_px), "v_px": _r(self.v_px), "detail": _json_safe(self.detail), "searched": self.searched,
                "crop_box": list(self.crop_box) if self.crop_box else None}

    def write(self, out_dir: str | Path, name: str, image: np.ndarray, extra: dict[str, Any] | None = None) -> Path:
        """``DIR/NAME.png`` (the crop, 3x, the candidate marked) and one line in ``DIR/misses.jsonl``."""
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        png = out / f"{name}.png"
        if self.crop_box is not None:
            x0, y0, x1, y1 = self.crop_box
            crop = cv2.cvtColor(np.ascontiguousarray(image[y0:y1, x0:x1]), cv2.COLOR_GRAY2BGR)
            crop = cv2.resize(crop, (3 * crop.shape[1], 3 * crop.shape[0]), interpolation=cv2.INTER_NEAREST)
            if self.u_px is not None and self.v_px is not None and math.isfinite(self.u_px) and math.isfinite(self.v_px):
                cv2.circle(crop, (int(round(3 * (self.u_px - x0))), int(round(3 * (self.v_px - y0)))), 12, (0, 0, 255), 1)
            if extra and extra.get("truth_px"):
                tu, tv = extra["truth_px"]
                cv2.drawMarker(crop, (int(round(3 * (tu - x0))), int(round(3 * (tv - y0)))), (0, 255, 0), cv2.MARKER_CROSS, 10, 1)
            tmp = png.with_name(png.name + ".tmp.png")
            cv2.imwrite(str(tmp), crop)
            os.replace(tmp, png)
        line = {"name": name, **self.to_json(), **_json_safe(extra or {})}
        with open(out / "misses.jsonl", "a") as f:
            f.write(json.dumps(line, allow_nan=False) + "\n")
        return png


@runtime_checkable
class Explains(Protocol):
    """A detector that can say why it missed (both built-ins)."""

    def explain(self, image: np.ndarray, hint: SearchHint | None, truth_px: tuple[float, float] | None = None) -> MissReport: ...


def explain_from_trace(detector: str, found: list[Detection], trace: list[Candidate], searched: list[tuple[str, tuple[int, int, int, int]]],
                       hint: SearchHint | None, truth_px: tuple[float, float] | None, match_px: float,
                       shape: tuple[int, int], crop_px: int = 96) -> MissReport:
    """Pick the best candidate of a traced search and name the stage that rejected it."""
    h, w = shape
    boxes = [{"what": what, "box": list(b)} for what, b in searched]
    cands = [c for c in trace if c.stage != "threshold" and math.isfinite(c.u_px) and math.isfinite(c.v_px)]

    def crop_at(u: float, v: float) -> tuple[int, int, int, int]:
        x0 = int(min(max(0, round(u - crop_px / 2)), max(0, w - crop_px)))
        y0 = int(min(max(0, round(v - crop_px / 2)), max(0, h - crop_px)))
        return (x0, y0, min(w, x0 + crop_px), min(h, y0 + crop_px))

    def report(stage: str, c: Candidate | None, u: float | None, v: float | None, detail: dict[str, Any]) -> MissReport:
        cu, cv_ = (c.u_px, c.v_px) if c is not None else (u, v)
        where = (cu, cv_) if cu is not None else (truth_px or ((hint.u_px, hint.v_px) if hint else (w / 2, h / 2)))
        return MissReport(detector, stage, _REASONS.get(stage, stage), cu, cv_, detail, boxes, crop_at(*where))

    if truth_px is not None:
        tu, tv = truth_px
        if found and math.hypot(found[0].u_px - tu, found[0].v_px - tv) <= match_px:
            return report("detected", None, found[0].u_px, found[0].v_px, {"confidence": found[0].confidence})
        near = [c for c in cands if math.hypot(c.u_px - tu, c.v_px - tv) <= match_px]
        if near:
            best = max(near, key=lambda c: (_STAGE_ORDER.get(c.stage, 0), -math.hypot(c.u_px - tu, c.v_px - tv)))
            if best.stage == "accepted":
                top = found[0] if found else None
                more = {"top_u_px": _r(top.u_px), "top_v_px": _r(top.v_px), "top_confidence": _r(top.confidence)} if top else {}
                return report("ranking" if top is not None else "accepted", best, None, None, {**best.detail, **more})
            return report(best.stage, best, None, None, best.detail)
        inside = [b for what, b in searched if b[0] <= tu < b[2] and b[1] <= tv < b[3]]
        if not inside:
            return report("roi", None, tu, tv, {"note": "the robot lies outside every searched region"})
        return report("network" if detector == "yolo" else "threshold", None, tu, tv, _threshold_detail(trace, tu, tv))
    rejected = [c for c in cands if c.stage != "accepted"]
    if found:
        return report("detected", None, found[0].u_px, found[0].v_px, {"confidence": found[0].confidence})
    if not rejected:
        u = hint.u_px if hint else None
        v = hint.v_px if hint else None
        return report("network" if detector == "yolo" else "threshold", None, u, v, _threshold_detail(trace, u, v))

    def key(c: Candidate) -> tuple[float, float]:
        d = math.hypot(c.u_px - hint.u_px, c.v_px - hint.v_px) if hint is not None else 0.0
        return (_STAGE_ORDER.get(c.stage, 0) + float(c.detail.get("confidence", 0.0) or 0.0), -d)

    best = max(rejected, key=key)
    return report(best.stage, best, None, None, best.detail)


def _threshold_detail(trace: list[Candidate], u: float | None, v: float | None) -> dict[str, Any]:
    """The threshold of the searches and the background-flattened signal peak near (u, v)."""
    out: dict[str, Any] = {}
    for c in trace:
        if c.stage != "threshold":
            continue
        flat, (ox, oy) = c.detail.get("flat"), c.detail.get("origin", (0, 0))
        out = {k: c.detail[k] for k in ("threshold", "sigma", "background") if k in c.detail}
        if flat is not None and u is not None and v is not None:
            x, y = int(round(u)) - ox, int(round(v)) - oy
            if 0 <= x < flat.shape[1] and 0 <= y < flat.shape[0]:
                r = 4
                patch = flat[max(0, y - r): y + r + 1, max(0, x - r): x + r + 1]
                out["signal_peak"] = int(patch.max()) if patch.size else None
                break
    return out


def _r(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 3)


def _json_safe(d: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, np.ndarray):
            continue
        if isinstance(v, (np.floating, float)):
            out[k] = _r(float(v))
        elif isinstance(v, (np.integer,)):
            out[k] = int(v)
        elif isinstance(v, dict):
            out[k] = _json_safe(v)
        elif isinstance(v, (list, tuple)):
            out[k] = [(_r(float(x)) if isinstance(x, (float, np.floating)) else x) for x in v]
        else:
            out[k] = v
    return out
