"""``vistad replay``: a recorded fluoroscopy sequence through the daemon's own perception plugins.

One JSON line per frame (DESIGN.md): ``frame``, ``t``, ``detection`` ({u, v, confidence} or
null), ``milestone``, ``s_mm``, ``position_mm``, ``tangent`` (plus ``s_std_mm``, ``stale_age_s``,
``uncertain`` when known). Frame times are the video's (index / fps) and drive the plugins'
clock, so a replay is deterministic and independent of the machine's speed. With ``--truth``
(a ``truth.jsonl`` from ``vistad sim render``) the summary adds the 2-D error, the false
detections, the 3-D error and milestone agreement.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad import jsonio
from vistad.errors import InputError
from vistad.protocols import PluginContext, capability
from vistad.types import Fault, Frame


def register(subparsers) -> None:
    p = subparsers.add_parser("replay", help="replay a recorded sequence through the perception plugins")
    p.add_argument("video", type=Path, help="video file or folder of images")
    p.add_argument("--twin", type=Path, required=True)
    p.add_argument("--registration", type=Path, required=True)
    p.add_argument("--roi", type=str, default=None, help="u0,v0,u1,v1 in pixels")
    p.add_argument("--detector", default="blob")
    p.add_argument("--localizer", default="milestone")
    p.add_argument("-c", "--config", type=Path, default=None, help="take plugin options from this config's [detector.NAME]/[localizer.NAME] tables")
    p.add_argument("--fps", type=str, default=None, help="frame rate, > 0 (default: the video's, else 15)")
    p.add_argument("--truth", type=Path, default=None, help="truth.jsonl from `vistad sim render`")
    p.add_argument("--summary", action="store_true", help="print the summary as JSON")
    p.add_argument("-o", "--output", type=Path, required=True, help="STATES.jsonl")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_replay)


@dataclass
class ReplayResult:
    lines: list[dict[str, Any]] = field(default_factory=list)
    summary: dict[str, Any] = field(default_factory=dict)


def parse_roi(text: str | None) -> tuple[float, float, float, float] | None:
    if text is None:
        return None
    try:
        vals = [float(x) for x in text.split(",")]
    except ValueError:
        vals = []
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals) or not (vals[0] < vals[2] and vals[1] < vals[3]):
        raise InputError(f"--roi {text!r}: expected u0,v0,u1,v1 (finite pixels) with u0 < u1 and v0 < v1")
    return tuple(vals)  # type: ignore[return-value]


def parse_fps(text: str | float | None) -> float | None:
    """``--fps``: a finite number > 0, or None for the video's own rate."""
    if text is None:
        return None
    try:
        fps = float(text)
    except (TypeError, ValueError):
        fps = math.nan
    if not math.isfinite(fps) or fps <= 0.0:
        raise InputError(f"--fps {text!r}: expected a frame rate in frames per second, a finite number > 0")
    return fps


_TRUTH_FIELDS: dict[str, tuple[type, ...]] = {
    "t": (int, float), "s_mm": (int, float, type(None)), "dropped": (bool,), "visible": (bool,),
    "pixel": (list, type(None)), "position_mm": (list, type(None)), "frame": (int,),
}


def load_truth(path: Path) -> list[dict[str, Any]]:
    """Truth lines of the frames that reached the video (dropped frames are not in the video).
    Every line must be a JSON object whose known fields have their types (one clear error)."""
    out = []
    try:
        with open(path) as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError as e:
                    raise InputError(f"{path}: line {n} is not JSON ({e.msg})") from None
                if not isinstance(rec, dict):
                    raise InputError(f"{path}: line {n} is {type(rec).__name__}, expected a JSON object (a truth line of `vistad sim render`)")
                for key, types in _TRUTH_FIELDS.items():
                    v = rec.get(key)
                    if key in rec and (not isinstance(v, types) or (isinstance(v, bool) and bool not in types)):
                        raise InputError(f"{path}: line {n}: field {key!r} = {v!r}: expected {' or '.join(t.__name__ for t in types)}")
                    if isinstance(v, float) and not math.isfinite(v):
                        raise InputError(f"{path}: line {n}: field {key!r} = {v!r}: expected a finite number")
                for key, size in (("pixel", 2), ("position_mm", 3)):
                    v = rec.get(key)
                    if v is not None and (len(v) != size or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                        raise InputError(f"{path}: line {n}: field {key!r} = {v!r}: expected {size} finite numbers")
                if not rec.get("dropped", False):
                    out.append(rec)
    except FileNotFoundError:
        raise InputError(f"{path}: truth file not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, expected a truth.jsonl file") from None
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (expected JSON lines)") from None
    return out


def replay_config(detector: str, localizer: str, config_path: Path | None):
    """A Config holding only the perception plugins (options from ``config_path``'s tables)."""
    from vistad.config import load_config, read_toml
    from vistad.registry import Catalogue, make_plugin_manager

    cat = Catalogue(make_plugin_manager())
    raw = read_toml(config_path) if config_path else {}
    data: dict[str, Any] = {"output": {"use": ["null"]}, "source": {"use": "video", "video": {"path": "-"}}}
    for kind, name in (("detector", detector), ("localizer", localizer)):
        if cat.get(kind, name) is None:
            raise InputError(f"--{kind} {name!r}: unknown {kind} plugin; choices: {', '.join(cat.names(kind))}")
        table = raw.get(kind) if isinstance(raw.get(kind), dict) else {}
        data[kind] = {"use": name, **({name: table[name]} if name in table else {})}
    return load_config(config_path or Path("<replay>"), raw=data)


class _Faults:
    """Replay's policy: plugin faults are collected (a replay never holds anything)."""

    def __init__(self) -> None:
        self.faults: list[Fault] = []

    def report_fault(self, fault: Fault) -> None:
        self.faults.append(fault)

    def clear(self, source: str) -> None:
        return None

    def finished(self, now: float) -> None:
        return None

    def recheck(self) -> None:
        return None


def replay(video: Path, twin_path: Path, registration: Path, *, detector: str = "blob", localizer: str = "milestone",
           roi: tuple[float, float, float, float] | None = None, fps: float | None = None, truth: Path | None = None,
           config_path: Path | None = None, progress: bool = False) -> ReplayResult:
    """Every frame through :meth:`Pipeline.step` (no outputs, never navigating)."""
    import asyncio

    return asyncio.run(_replay(video, twin_path, registration, detector=detector, localizer=localizer, roi=roi, fps=fps,
                               truth=truth, config_path=config_path, progress=progress))


async def _replay(video: Path, twin_path: Path, registration: Path, *, detector: str, localizer: str,
                  roi: tuple[float, float, float, float] | None, fps: float | None, truth: Path | None,
                  config_path: Path | None, progress: bool) -> ReplayResult:
    import time as _time  # latency of the plugins themselves (offline tool, not the loop)

    from vistad.executors import InlineExecutor
    from vistad.loop.pipeline import Pipeline
    from vistad.plugins.sources.video import FrameReader
    from vistad.twin.model import Twin
    from vistad.twin.projection import load_registration

    fps = parse_fps(fps)
    twin = Twin.load(twin_path)
    projection = load_registration(registration, twin=twin)  # the twin in front of the source, or one line naming the file
    config = replay_config(detector, localizer, config_path)
    truth_lines = load_truth(truth) if truth else None
    reader = FrameReader(Path(video))
    fps = fps or reader.fps_hint or 15.0
    clock = ManualClock(0.0)
    policy = _Faults()
    ctx = PluginContext(clock=clock, bus=Bus(), report_fault=policy.report_fault, twin=twin, projection=projection, roi_px=roi, config_path=config_path)
    pipeline = Pipeline(config, ctx, policy=policy, executor=InlineExecutor(), outputs=False,
                        slots={"source": None, "actuation": None, "rotor": None}, timer=_time.perf_counter)
    total = _frame_count(reader, Path(video))
    result = ReplayResult()
    lat_detect: list[float] = []
    lat_loc: list[float] = []
    want_w, want_h = (int(x) for x in projection.image_size)
    from vistad.progress import progress_bar

    bar_cm = progress_bar(total, "replay", unit="frames", force=bool(progress))
    bar = bar_cm.__enter__()
    try:
        while True:
            item = reader.read()
            if item is None:
                break
            idx, img = item
            if isinstance(img, np.ndarray) and img.ndim == 2 and (img.shape[1], img.shape[0]) != (want_w, want_h):
                raise InputError(f"{reader.describe(idx)}: frame {idx} is {img.shape[1]}x{img.shape[0]} px but {registration} expects "
                                 f"image_size {want_w}x{want_h}; expected frames of the registered size")
            if roi is not None and idx == 0 and not (roi[0] < img.shape[1] and roi[1] < img.shape[0] and roi[2] > 0 and roi[3] > 0):
                raise InputError(f"--roi {','.join(f'{x:g}' for x in roi)}: does not overlap the {img.shape[1]}x{img.shape[0]} px image of {video}")
            # the recording's own timestamps when known (dropped pulses leave gaps), else index / fps
            t = float(truth_lines[idx]["t"]) if truth_lines and idx < len(truth_lines) and "t" in truth_lines[idx] else idx / fps
            clock.advance(max(0.0, t - clock.now()))
            frame = Frame(seq=idx, t_acquired=t, image=img, source=str(video))
            line: dict[str, Any] = {"frame": idx, "t": round(t, 6), "detection": None, "milestone": None, "s_mm": None, "position_mm": None, "tangent": None}
            record = await pipeline.step(frame)
            if record is None:
                line["rejected"] = True
            else:
                lat_detect.append(record.latency_ms["detect"])
                lat_loc.append(record.latency_ms["localize"])
                state = record.state
                if record.detection is not None:
                    line["detection"] = record.detection.to_json()
                if state is not None:
                    if state.detection is None and state.stale_age_s > 0:
                        line["detection"] = None
                    line.update(state.to_json())
                    line["milestone"] = state.milestone
                    line.pop("confidence", None)
            result.lines.append(line)
            bar.advance()
    finally:
        bar_cm.__exit__(None, None, None)
        reader.close()
        await pipeline.close(1.0)
    hyst = float(capability(pipeline.localizer, "localizer", "hysteresis_mm"))
    result.summary = summarize(result.lines, truth_lines, twin, projection, hysteresis_mm=hyst)
    result.summary["latency_ms"] = {"detect": _pcts(lat_detect), "localize": _pcts(lat_loc)}
    result.summary["detector"], result.summary["localizer"] = detector, localizer
    result.summary["frames_rejected"] = pipeline.validator.total_rejected
    return result


def summarize(lines: list[dict[str, Any]], truth: list[dict[str, Any]] | None, twin, projection, hysteresis_mm: float = 0.25) -> dict[str, Any]:
    """Detection, 2-D, 3-D and milestone figures. The truth's milestone index follows the paper's
    midpoint rule on the TRUE arc length with the same hysteresis band the localizer uses, so a
    frame right at a midpoint is not counted against it."""
    from vistad.twin.projected import milestone_with_hysteresis

    n = len(lines)
    det = [l for l in lines if l.get("detection")]
    out: dict[str, Any] = {"frames": n, "detections": len(det), "detection_rate": round(len(det) / n, 5) if n else 0.0}
    if truth is None:
        return out
    if len(truth) != n:
        raise InputError(f"truth has {len(truth)} delivered frames but the video has {n}; use the truth.jsonl written with this video")
    errs_px, errs_mm, agree, offby = [], [], 0, []
    visible = false = detected_visible = 0
    scale = projection.mm_per_px(np.mean(twin.milestones_mm, axis=0))
    truth_idx: int | None = None
    for l, tr in zip(lines, truth):
        vis = bool(tr.get("visible", True))
        d = l.get("detection")
        if vis:
            visible += 1
        if d is not None:
            px = tr.get("pixel")
            if vis and px is not None:
                e = math.hypot(d["u"] - px[0], d["v"] - px[1])
                if e * scale <= 2.0:
                    detected_visible += 1
                    errs_px.append(e)
                else:
                    false += 1
            else:
                false += 1
        if tr.get("s_mm") is not None:
            truth_idx = milestone_with_hysteresis(twin.milestone_s_mm, truth_idx, float(tr["s_mm"]), hysteresis_mm)
        if l.get("milestone") is not None and truth_idx is not None:
            diff = abs(int(l["milestone"]) - truth_idx)
            agree += diff == 0
            offby.append(diff)
        if l.get("position_mm") is not None and tr.get("position_mm") is not None:
            errs_mm.append(float(np.linalg.norm(np.subtract(l["position_mm"], tr["position_mm"]))))
    out.update(
        {
            "visible_frames": visible,
            "detection_rate_visible": round(detected_visible / visible, 5) if visible else None,
            "false_detections": false,
            "false_detection_rate": round(false / n, 5) if n else 0.0,
            "error_px": _stats(errs_px),
            "error_3d_mm": _stats(errs_mm),
            "milestone_agreement": round(agree / len(offby), 5) if offby else None,
            "milestone_max_off": int(max(offby)) if offby else None,
        }
    )
    return out


def _stats(a: list[float]) -> dict[str, float] | None:
    if not a:
        return None
    x = np.asarray(a)
    return {"mean": round(float(x.mean()), 4), "p95": round(float(np.percentile(x, 95)), 4), "max": round(float(x.max()), 4)}


def _pcts(a: list[float]) -> dict[str, float] | None:
    if not a:
        return None
    x = np.asarray(a)
    return {"p50": round(float(np.percentile(x, 50)), 4), "p99": round(float(np.percentile(x, 99)), 4), "max": round(float(x.max()), 4)}


def _frame_count(reader: Any, video: Path) -> int | None:
    """How many frames the input has, for the progress bar's total and ETA (None: unknown)."""
    files = reader._files  # noqa: SLF001 - an image folder: its listing
    if files is not None:
        return len(files)
    import cv2

    cap = cv2.VideoCapture(str(video))
    try:
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    finally:
        cap.release()
    return n if n > 0 else None


def cmd_replay(args: argparse.Namespace) -> int:
    if args.output.is_dir():  # before the work, not after it
        raise InputError(f"-o {args.output}: is a directory; expected a file name for the JSON lines (e.g. {args.output / 'states.jsonl'})")
    res = replay(
        args.video, args.twin, args.registration, detector=args.detector, localizer=args.localizer,
        roi=parse_roi(args.roi), fps=args.fps, truth=args.truth, config_path=args.config,
        progress=not args.quiet and sys.stderr.isatty(),
    )
    jsonio.write_jsonl(args.output, res.lines, what="states file")  # all or nothing, strict JSON
    s = res.summary
    if args.summary:
        print(json.dumps(s, indent=1, allow_nan=False))
    else:
        msg = f"{s['frames']} frames, detection rate {s['detection_rate']:.3f}"
        if s.get("error_px"):
            msg += f", 2-D error mean {s['error_px']['mean']:.2f} px (p95 {s['error_px']['p95']:.2f})"
        if s.get("milestone_agreement") is not None:
            msg += f", milestone agreement {s['milestone_agreement']:.3f} (max off {s['milestone_max_off']})"
        print(msg)
    return 0
