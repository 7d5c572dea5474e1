"""``vistad report RECORDING -o report.html``: a session report from a recording.

The recording is the ``recording`` output's JSONL (one ``{"frame", "t", "detection", "state",
"command", "latency_ms", "supervisor", ...}`` line per frame plus ``{"event": "command", ...}``
lines). The report is ONE self-contained HTML file (inline CSS and hand-written SVG, nothing
fetched) with:

* a summary table (duration, frames, detections, commands, arm movements, stalls, latency
  percentiles per stage, deadline misses when a budget is given);
* the trajectory along the vessel, s(t), with the simulator's truth when recorded, stall and
  margin-release markers and the supervisor state as a band;
* the milestone index over time; the speed (instantaneous, 1 s, 10 s);
* arm movements over time (command events) and the table of stalls and margins
  (commands with reason ``stall_margin`` / ``margin_released``);
* a latency histogram per stage;
* dose over time when the recording carries it (``dose_mgy`` on a frame line or in its
  truth), else beam-on frames over time (from the frames' sequence numbers);
* the X-ray pulses: one tick per fired pulse and the pulse rate per second, over the supervisor
  state bands (an imaging policy's skipped opportunities and the beam-off stretches show as
  gaps); pulses fired and skipped in the summary table;
* vessel trees (#17): wrong turns — the frames whose state is ``off_route`` (marked on the
  trajectory, one row per episode with its junction, edge and depth), the reverse manoeuvres and
  retries (commands ``off_route_reverse`` / ``off_route_retry``) and, with ``--twin`` (the route
  or branched twin), a top view of the tree (grey, node and edge ids), the route (blue) and the
  robot's estimated path, red where it was off the route.

The run summary (dose, beam-on, navigation time, pulses, hold reasons) is the recording's own
last line (``{"event": "summary"}``, written by the daemon at shutdown); ``--summary FILE``
gives it for an older recording without one.

Times are seconds from the first frame (the daemon's monotonic clock). Written atomically.
"""

from __future__ import annotations

import argparse
import html
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vistad import __version__, jsonio
from vistad.errors import InputError

STAGES = ("queue", "detect", "localize", "actuate", "output", "end_to_end", "wire")
STATE_COLOURS = {
    "IDLE": "#9aa5b1", "ARMED": "#f0b429", "NAVIGATING": "#3ccf6e", "PAUSED": "#f7d070",
    "DONE": "#29a8ff", "HOLD": "#f2545b", "SAFE_STOP": "#8b1e24",
}
PALETTE = ("#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#17becf")


# -- reading -------------------------------------------------------------------------------------
@dataclass
class Recording:
    path: Path
    frames: list[dict[str, Any]] = field(default_factory=list)
    commands: list[dict[str, Any]] = field(default_factory=list)  # {"t", "command"}
    other_events: int = 0
    truncated_last_line: bool = False
    summary: dict[str, Any] | None = None  # the run summary: an {"event": "summary"} line, or --summary
    summary_source: str | None = None


def load_recording(path: str | Path) -> Recording:
    """Read a recording JSONL; InputError (file, line, what was expected) on bad input."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: recording not found") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a folder; expected a recording file (JSONL)") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read recording ({e.strerror})") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file; expected a vistad recording (JSON lines)") from None
    rec = Recording(path)
    lines = text.split("\n")
    last_index = max((i for i, line in enumerate(lines) if line.strip()), default=-1)
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except json.JSONDecodeError as e:
            # a daemon killed mid-write leaves a partial last line without a newline: skip it
            if i == last_index and not text.endswith("\n") and rec.frames:
                rec.truncated_last_line = True
                continue
            raise InputError(f"{path}: line {i + 1}: not JSON ({e.msg}); expected one JSON object per line (a vistad recording)") from None
        if not isinstance(obj, dict):
            raise InputError(f"{path}: line {i + 1}: a JSON {type(obj).__name__}; expected an object per line (a vistad recording)")
        if "frame" in obj:
            t = obj.get("t")
            if not isinstance(obj["frame"], int) or not _is_number(t):
                raise InputError(f"{path}: line {i + 1}: frame record needs an integer 'frame' and a number 't'; got frame={obj.get('frame')!r}, t={t!r}")
            _check_frame_fields(obj, path, i + 1)
            rec.frames.append(obj)
        elif obj.get("event") == "command":
            cmd = obj.get("command")
            if not isinstance(cmd, dict) or not _is_number(obj.get("t")):
                raise InputError(f"{path}: line {i + 1}: command event needs 't' (number) and 'command' (object)")
            rec.commands.append({"t": float(obj["t"]), "command": cmd})
        elif obj.get("event") == "summary":
            summ = obj.get("summary")
            if not isinstance(summ, dict):
                raise InputError(f"{path}: line {i + 1}: summary event needs 'summary' (an object, the run summary)")
            rec.summary, rec.summary_source = check_summary(summ, f"{path}: line {i + 1}"), f"{path.name} (summary line)"
        else:
            rec.other_events += 1
    if not rec.frames:
        raise InputError(f"{path}: no frame records; expected JSON lines like {{\"frame\": 0, \"t\": 12.3, ...}} written by the recording output")
    rec.frames.sort(key=lambda r: r["t"])
    if not rec.commands:  # an older recording without command events: the frames carry them
        rec.commands = [{"t": float(r["t"]), "command": r["command"]} for r in rec.frames if isinstance(r.get("command"), dict)]
    rec.commands.sort(key=lambda c: c["t"])
    return rec


# frame-record fields the report reads, and the JSON types each may have (None: absent/null)
FRAME_FIELDS: dict[str, tuple[type, ...]] = {
    "state": (dict,), "latency_ms": (dict,), "truth": (dict,), "detection": (dict,), "command": (dict,),
    "supervisor": (str,), "dose_mgy": (int, float), "stale": (bool,), "candidates": (int,),
}
_TYPE_WORDS = {dict: "an object", str: "a string", int: "a number", float: "a number", bool: "true or false"}


def _check_frame_fields(obj: dict[str, Any], path: Path, line: int) -> None:
    """One line naming the field when a frame record has a value of the wrong JSON type."""
    for key, types_ in FRAME_FIELDS.items():
        v = obj.get(key)
        if v is None:
            continue
        ok = isinstance(v, types_) and not (isinstance(v, bool) and bool not in types_)
        if ok and isinstance(v, float) and not math.isfinite(v):
            ok = False
        if not ok:
            expected = " or ".join(dict.fromkeys(_TYPE_WORDS[t] for t in types_))
            raise InputError(f"{path}: line {line}: '{key}' = {json.dumps(v)[:60]}: expected {expected} or null (a vistad recording's frame record)")
    lat = obj.get("latency_ms")
    if isinstance(lat, dict):
        for k, v in lat.items():
            if v is not None and not _is_number(v):
                raise InputError(f"{path}: line {line}: 'latency_ms.{k}' = {json.dumps(v)[:60]}: expected a number of milliseconds")


def _vec(v: Any, n: int) -> list[float]:
    if isinstance(v, list) and len(v) == n:
        return [_num(x) for x in v]
    return [math.nan] * n


def _nav_span(t: np.ndarray, sup: list[str]) -> float | None:
    """Navigation time by the run summary's definition: from the first NAVIGATING frame to the
    DONE frame (or the last frame), HOLD and PAUSED included."""
    first = next((i for i, x in enumerate(sup) if x == "NAVIGATING"), None)
    if first is None:
        return None
    done = next((i for i, x in enumerate(sup) if x == "DONE" and i > first), len(sup) - 1)
    return float(t[done] - t[first])


SUMMARY_NUMBERS = ("navigation_time_s", "xray_on_time_s", "dose_mgy")


def check_summary(summ: dict[str, Any], where: str) -> dict[str, Any]:
    """The run summary's fields the report uses, type-checked (one line naming the field)."""
    for k in SUMMARY_NUMBERS:
        v = summ.get(k)
        if v is not None and not _is_number(v):
            raise InputError(f"{where}: summary '{k}' = {json.dumps(v)[:60]}: expected a number or null")
    tr = summ.get("transitions", [])
    if not isinstance(tr, list) or not all(isinstance(x, dict) and _is_number(x.get("t")) and isinstance(x.get("to"), str) for x in tr):
        raise InputError(f"{where}: summary 'transitions': expected a list of {{\"t\": number, \"from\", \"to\", \"reason\"}} objects")
    return summ


def load_summary(path: Path) -> dict[str, Any]:
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: --summary file not found") from None
    except (OSError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: --summary: not a JSON run summary ({e})") from None
    if not isinstance(raw, dict):
        raise InputError(f"{path}: --summary: a JSON {type(raw).__name__}; expected the run summary object (vistad run --summary)")
    return check_summary(raw, str(path))


def holds_table(a: dict[str, Any], summ: dict[str, Any] | None) -> list[dict[str, Any]]:
    """Every HOLD and SAFE_STOP: start, duration, the cause in plain words and how it ended.

    From the summary's transitions when there is one (t from daemon start, with reasons), else
    from the frames' supervisor states (t from the first frame; the reason is not in frames)."""
    from vistad.reasons import explain_transition

    rows: list[dict[str, Any]] = []
    if summ is not None and summ.get("transitions"):
        tr = summ["transitions"]
        for i, x in enumerate(tr):
            if x["to"] not in ("HOLD", "SAFE_STOP"):
                continue
            nxt = tr[i + 1] if i + 1 < len(tr) else None
            e = explain_transition(str(x.get("reason") or ""), x["to"])
            rows.append({"state": x["to"], "t": float(x["t"]), "duration_s": None if nxt is None else float(nxt["t"]) - float(x["t"]),
                         "cause": e.text + (f" ({e.detail})" if e.detail else ""), "code": e.code,
                         "ended": "(still at the end)" if nxt is None else f"→ {nxt['to']} ({nxt.get('reason') or ''})"})
        return rows
    for t0, t1, name in a["segments"]:
        if name in ("HOLD", "SAFE_STOP"):
            rows.append({"state": name, "t": float(t0), "duration_s": float(t1 - t0), "cause": "not in the recording (pass --summary)", "code": "", "ended": ""})
    return rows


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _num(x: Any) -> float:
    return float(x) if _is_number(x) else math.nan


# -- the numbers ---------------------------------------------------------------------------------
@dataclass
class Series:
    name: str
    x: np.ndarray
    y: np.ndarray
    colour: str
    step: bool = False
    width: float = 1.6
    dash: str | None = None


def analyse(rec: Recording, budget_ms: float | None = None) -> dict[str, Any]:
    frames = rec.frames
    t0 = float(frames[0]["t"])
    t = np.array([float(r["t"]) - t0 for r in frames])
    st = [r.get("state") if isinstance(r.get("state"), dict) else None for r in frames]
    s = np.array([_num(x.get("s_mm")) if x else math.nan for x in st])
    milestone = np.array([_num(x.get("milestone")) if x else math.nan for x in st])
    speeds = {k: np.array([_num(x.get(k)) if x else math.nan for x in st]) for k in ("speed_mm_s", "speed_1s_mm_s", "speed_10s_mm_s")}
    truth = [r.get("truth") if isinstance(r.get("truth"), dict) else None for r in frames]
    s_truth = np.array([_num(x.get("s_mm")) if x else math.nan for x in truth])
    detections = sum(1 for r in frames if r.get("detection"))
    lat = {k: np.array([_num((r.get("latency_ms") or {}).get(k)) for r in frames]) for k in STAGES}
    lat = {k: v[np.isfinite(v)] for k, v in lat.items()}
    lat = {k: v for k, v in lat.items() if v.size}
    dose = np.array([_num(r.get("dose_mgy", (tr or {}).get("dose_mgy"))) for r, tr in zip(frames, truth)])
    seq = np.array([int(r["frame"]) for r in frames])
    sup = [str(r.get("supervisor", "")) for r in frames]
    pos = np.array([_vec(x.get("position_mm"), 3) if x else [math.nan] * 3 for x in st])
    pos_truth = np.array([_vec(x.get("position_mm"), 3) if x else [math.nan] * 3 for x in truth])
    det = [r.get("detection") if isinstance(r.get("detection"), dict) else None for r in frames]
    uv = np.array([[_num(d.get("u")), _num(d.get("v"))] if d else [math.nan, math.nan] for d in det])
    uv_truth = np.array([_vec(x.get("pixel"), 2) if x else [math.nan] * 2 for x in truth])
    err_mm = np.linalg.norm(pos - pos_truth, axis=1)
    err_px = np.linalg.norm(uv - uv_truth, axis=1)

    cmds = rec.commands
    ct = np.array([c["t"] - t0 for c in cmds])
    arm = [c for c in cmds if c["command"].get("arm_move", True)]
    stalls = [c for c in cmds if c["command"].get("reason") == "stall_margin"]
    released = [c for c in cmds if c["command"].get("reason") == "margin_released"]

    segments = []  # (t_start, t_end, state)
    for i, name in enumerate(sup):
        if not segments or segments[-1][2] != name:
            if segments:
                segments[-1][1] = t[i]
            segments.append([t[i], t[i], name])
    if segments:
        segments[-1][1] = t[-1]
    duration = float(t[-1]) if len(t) else 0.0
    nav_t = [x for x in segments if x[2] == "NAVIGATING"]
    out = {
        "t0": t0, "t": t, "s": s, "s_truth": s_truth, "milestone": milestone, "speeds": speeds, "latency": lat,
        "dose": dose, "seq": seq, "segments": [tuple(x) for x in segments], "commands": cmds, "command_t": ct,
        "arm": arm, "stalls": stalls, "released": released, "duration_s": duration,
        "navigating_s": float(sum(b - a for a, b, _ in nav_t)),
        "frames": len(frames), "detections": detections,
        "beam_on_frames": int(seq.max() - seq.min() + 1) if seq.size else 0,
        "final_milestone": next((int(m) for m in milestone[::-1] if math.isfinite(m)), None),
        "states": list(dict.fromkeys(sup)),
        "truncated": rec.truncated_last_line,
        "pos": pos, "pos_truth": pos_truth, "uv": uv, "uv_truth": uv_truth, "err_mm": err_mm, "err_px": err_px,
        "nav_span_s": _nav_span(t, sup),
        "off_route": np.array([bool(x.get("off_route")) if x else False for x in st]),
        "off_episodes": _off_episodes(t, st),
        "reverses": [c for c in cmds if c["command"].get("reason") == "off_route_reverse"],
        "retries": [c for c in cmds if c["command"].get("reason") == "off_route_retry"],
    }
    if budget_ms is not None and "end_to_end" in lat:
        out["deadline_misses"] = int((lat["end_to_end"] > budget_ms).sum())
    return out


def _off_episodes(t: np.ndarray, st: list[dict[str, Any] | None]) -> list[dict[str, Any]]:
    """Consecutive off-route states (frames without a state do not end an episode)."""
    out: list[dict[str, Any]] = []
    cur: dict[str, Any] | None = None
    for ti, x in zip(t, st):
        if x is None:
            continue
        if x.get("off_route"):
            key = (x.get("off_route_junction"), x.get("off_route_edge"))
            if cur is None or cur["key"] != key:
                cur = {"key": key, "t0": float(ti), "t1": float(ti), "junction": key[0], "edge": key[1], "frames": 0, "max_mm": 0.0}
                out.append(cur)
            cur["t1"] = float(ti)
            cur["frames"] += 1
            cur["max_mm"] = max(cur["max_mm"], _num(x.get("off_route_mm")) if _is_number(x.get("off_route_mm")) else 0.0)
        else:
            cur = None
    for e in out:
        e.pop("key")
    return out


# -- SVG -----------------------------------------------------------------------------------------
def nice_ticks(lo: float, hi: float, n: int = 6) -> list[float]:
    """Round tick values inside [lo, hi] (steps of 1, 2, 2.5 or 5 times a power of ten)."""
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return []
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / max(1, n)
    mag = 10 ** math.floor(math.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    first = math.ceil(lo / step - 1e-9) * step
    ticks = []
    v = first
    while v <= hi + step * 1e-6:
        ticks.append(round(v, 10))
        v += step
    return ticks


def _fmt_tick(v: float) -> str:
    if v == 0:
        return "0"
    if abs(v) >= 1000 or abs(v) < 0.01:
        return f"{v:.3g}"
    return f"{v:.6g}"


def _decimate(x: np.ndarray, y: np.ndarray, n_max: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """At most ~2 n_max points, keeping each bucket's min and max (spikes stay visible)."""
    if len(x) <= 2 * n_max:
        return x, y
    edges = np.linspace(0, len(x), n_max + 1).astype(int)
    xs, ys = [], []
    for a, b in zip(edges[:-1], edges[1:]):
        seg = y[a:b]
        if not np.isfinite(seg).any():
            xs.append(x[a]); ys.append(math.nan)
            continue
        i, j = a + int(np.nanargmin(seg)), a + int(np.nanargmax(seg))
        for k in sorted({i, j}):
            xs.append(x[k]); ys.append(y[k])
    return np.array(xs), np.array(ys)


class Plot:
    """A chart frame: axes, ticks, grid, labels, and data-to-pixel mapping."""

    W, H = 880, 250
    L, R, T, B = 64, 16, 28, 40

    def __init__(self, title: str, xlim: tuple[float, float], ylim: tuple[float, float], xlabel: str, ylabel: str, height: int | None = None,
                 flip_y: bool = False) -> None:
        """``flip_y``: y grows downward (image rows)."""
        self.title, self.xlabel, self.ylabel = title, xlabel, ylabel
        self.flip_y = flip_y
        self.H = height or self.H
        x0, x1 = xlim
        y0, y1 = ylim
        if not x1 > x0:
            x1 = x0 + 1.0
        if not y1 > y0:
            y0, y1 = y0 - 0.5, y0 + 0.5
        self.xt, self.yt = nice_ticks(x0, x1), nice_ticks(y0, y1, 5)
        self.x0, self.x1 = min([x0, *self.xt[:1]]), max([x1, *self.xt[-1:]])
        self.y0, self.y1 = min([y0, *self.yt[:1]]), max([y1, *self.yt[-1:]])
        self.parts: list[str] = []

    def px(self, x: float) -> float:
        return self.L + (x - self.x0) / (self.x1 - self.x0) * (self.W - self.L - self.R)

    def py(self, y: float) -> float:
        f = (y - self.y0) / (self.y1 - self.y0)
        if self.flip_y:
            f = 1.0 - f
        return self.H - self.B - f * (self.H - self.T - self.B)

    def band(self, x0: float, x1: float, colour: str, label: str) -> None:
        self.parts.append(f'<rect x="{self.px(x0):.1f}" y="{self.T}" width="{max(0.5, self.px(x1) - self.px(x0)):.1f}" '
                          f'height="{self.H - self.T - self.B}" fill="{colour}" opacity="0.13"><title>{html.escape(label)}</title></rect>')

    def line(self, s: Series) -> None:
        x, y = _decimate(s.x, s.y)
        runs: list[list[str]] = [[]]
        prev_y = None
        for xi, yi in zip(x, y):
            if not math.isfinite(yi):
                if runs[-1]:
                    runs.append([])
                prev_y = None
                continue
            X, Y = self.px(float(xi)), self.py(float(yi))
            if s.step and prev_y is not None:
                runs[-1].append(f"{X:.1f},{prev_y:.1f}")
            runs[-1].append(f"{X:.1f},{Y:.1f}")
            prev_y = Y
        dash = f' stroke-dasharray="{s.dash}"' if s.dash else ""
        for run in runs:
            if len(run) == 1:
                X, Y = run[0].split(",")
                self.parts.append(f'<circle cx="{X}" cy="{Y}" r="1.5" fill="{s.colour}"/>')
            elif run:
                self.parts.append(f'<polyline fill="none" stroke="{s.colour}" stroke-width="{s.width}"{dash} '
                                  f'stroke-linejoin="round" points="{" ".join(run)}"><title>{html.escape(s.name)}</title></polyline>')

    def vline(self, x: float, colour: str, label: str) -> None:
        X = self.px(x)
        self.parts.append(f'<line x1="{X:.1f}" x2="{X:.1f}" y1="{self.T}" y2="{self.H - self.B}" stroke="{colour}" stroke-width="1.2" '
                          f'stroke-dasharray="3 2"><title>{html.escape(label)}</title></line>')

    def hline(self, y: float, colour: str, label: str) -> None:
        Y = self.py(y)
        self.parts.append(f'<line x1="{self.L}" x2="{self.W - self.R}" y1="{Y:.1f}" y2="{Y:.1f}" stroke="{colour}" stroke-width="1.2" '
                          f'stroke-dasharray="6 3"><title>{html.escape(label)}</title></line>')

    def bars(self, edges: np.ndarray, counts: np.ndarray, colour: str, name: str) -> None:
        for a, b, c in zip(edges[:-1], edges[1:], counts):
            if c <= 0:
                continue
            X0, X1, Y = self.px(a), self.px(b), self.py(c)
            self.parts.append(f'<rect x="{X0:.1f}" y="{Y:.1f}" width="{max(0.5, X1 - X0 - 0.6):.1f}" height="{self.py(0) - Y:.1f}" '
                              f'fill="{colour}"><title>{html.escape(name)} {a:.3g}-{b:.3g} ms: {int(c)}</title></rect>')

    def svg(self, legend: Sequence[tuple[str, str]] = ()) -> str:
        W, H, L, R, T, B = self.W, self.H, self.L, self.R, self.T, self.B
        g = [(f'<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {W} {H}" width="{W}" height="{H}" role="img" '
              f'aria-label="{html.escape(self.title)}" font-family="sans-serif" font-size="11">'),
             f'<text x="{L}" y="17" font-size="13" font-weight="bold">{html.escape(self.title)}</text>']
        for v in self.yt:
            Y = self.py(v)
            g.append(f'<line x1="{L}" x2="{W - R}" y1="{Y:.1f}" y2="{Y:.1f}" stroke="#e3e6ea"/>')
            g.append(f'<text x="{L - 6}" y="{Y + 3.5:.1f}" text-anchor="end" fill="#555">{_fmt_tick(v)}</text>')
        for v in self.xt:
            X = self.px(v)
            g.append(f'<line x1="{X:.1f}" x2="{X:.1f}" y1="{H - B}" y2="{H - B + 4}" stroke="#555"/>')
            g.append(f'<text x="{X:.1f}" y="{H - B + 16}" text-anchor="middle" fill="#555">{_fmt_tick(v)}</text>')
        g.extend(self.parts)
        g.append(f'<rect x="{L}" y="{T}" width="{W - L - R}" height="{H - T - B}" fill="none" stroke="#888"/>')
        g.append(f'<text x="{(L + W - R) / 2:.0f}" y="{H - 6}" text-anchor="middle" fill="#333">{html.escape(self.xlabel)}</text>')
        g.append(f'<text transform="translate(14 {(T + H - B) / 2:.0f}) rotate(-90)" text-anchor="middle" fill="#333">{html.escape(self.ylabel)}</text>')
        x = W - R - 8
        for name, colour in reversed(list(legend)):
            w = 7 * len(name) + 22
            x -= w
            g.append(f'<rect x="{x}" y="8" width="12" height="8" fill="{colour}"/><text x="{x + 16}" y="16" fill="#333">{html.escape(name)}</text>')
        g.append("</svg>")
        return "\n".join(g)


def _finite_range(*arrays: np.ndarray, pad: float = 0.05) -> tuple[float, float]:
    vals = np.concatenate([np.asarray(a, float)[np.isfinite(a)] for a in arrays if len(a)] or [np.zeros(0)])
    if not vals.size:
        return 0.0, 1.0
    lo, hi = float(vals.min()), float(vals.max())
    span = hi - lo or max(1.0, abs(hi))
    return lo - pad * span, hi + pad * span


def chart_trajectory(a: dict[str, Any]) -> str:
    t = a["t"]
    lo, hi = _finite_range(a["s"], a["s_truth"])
    p = Plot("Trajectory along the vessel", (0.0, a["duration_s"]), (min(0.0, lo), hi), "time (s)", "s (mm)")
    for t0, t1, name in a["segments"]:
        p.band(t0, t1, STATE_COLOURS.get(name, "#cccccc"), name)
    legend = [("s (estimate)", PALETTE[0])]
    if np.isfinite(a["s_truth"]).any():
        p.line(Series("s (truth)", t, a["s_truth"], "#999999", dash="4 3"))
        legend.append(("s (truth)", "#999999"))
    p.line(Series("s (estimate)", t, a["s"], PALETTE[0], width=1.8))
    for c in a["stalls"]:
        p.vline(c["t"] - a["t0"], PALETTE[1], f"stall margin at milestone {c['command'].get('milestone')}")
    for c in a["released"]:
        p.vline(c["t"] - a["t0"], PALETTE[2], f"margin released at milestone {c['command'].get('milestone')}")
    for e in a.get("off_episodes", []):
        p.band(e["t0"], e["t1"] + 1e-3, "#d62728", f"off route after junction {e['junction']} (entered edge {e['edge']})")
    for c in a.get("reverses", []):
        p.vline(c["t"] - a["t0"], "#8b1e24", "off-route reverse")
    if a.get("off_episodes"):
        legend.append(("off route", "#d62728"))
    if a["stalls"]:
        legend.append(("stall margin", PALETTE[1]))
    if a["released"]:
        legend.append(("margin released", PALETTE[2]))
    return p.svg(legend)


def chart_xyz(a: dict[str, Any]) -> str:
    """x, y, z of the estimate (solid) and the truth (dashed) over time, twin frame."""
    lo, hi = _finite_range(a["pos"].ravel(), a["pos_truth"].ravel())
    p = Plot("Position in the twin frame (estimate solid, truth dashed)", (0.0, a["duration_s"]), (lo, hi), "time (s)", "mm", height=280)
    legend = []
    for k, (name, col) in enumerate((("x", PALETTE[1]), ("y", PALETTE[2]), ("z", PALETTE[0]))):
        if np.isfinite(a["pos_truth"][:, k]).any():
            p.line(Series(f"{name} truth", a["t"], a["pos_truth"][:, k], col, dash="4 3", width=1.0))
        p.line(Series(f"{name} estimate", a["t"], a["pos"][:, k], col, width=1.6))
        legend.append((name, col))
    return p.svg(legend)


def chart_tree(a: dict[str, Any], twin: Any) -> str:
    """Top view (twin x, y) of the vessel tree (grey, ids), the route (blue), the robot's
    estimated path (dots; red where off the route) and the truth (dashed)."""
    graph = twin.graph
    parts = [np.asarray(twin.centerline_mm, float)]
    if graph is not None:
        parts += [np.asarray(e.centerline_mm, float) for e in graph.edges]
    allp = np.vstack(parts + [a["pos"][np.isfinite(a["pos"][:, 0])]])
    (x0, y0), (x1, y1) = allp[:, :2].min(axis=0) - 3.0, allp[:, :2].max(axis=0) + 3.0
    height = int(min(520, max(220, (Plot.W - Plot.L - Plot.R) * (y1 - y0) / max(1e-6, x1 - x0) + Plot.T + Plot.B)))
    p = Plot("The tree, the route and the robot (top view, twin frame)", (float(x0), float(x1)), (float(y0), float(y1)), "x (mm)", "y (mm)",
             height=height)
    if graph is not None:
        for e in graph.edges:
            c = np.asarray(e.centerline_mm, float)
            p.line(Series(f"edge e{e.id}", c[:, 0], c[:, 1], "#c3c8cf", width=5.0))
            m = c[len(c) // 2]
            p.parts.append(f'<text x="{p.px(m[0]) + 4:.1f}" y="{p.py(m[1]) - 4:.1f}" fill="#777">e{e.id}</text>')
        for n in graph.nodes:
            X, Y = p.px(float(n.position_mm[0])), p.py(float(n.position_mm[1]))
            shape = (f'<rect x="{X - 4:.1f}" y="{Y - 4:.1f}" width="8" height="8" fill="#555"/>' if n.kind == "junction"
                     else f'<circle cx="{X:.1f}" cy="{Y:.1f}" r="4.5" fill="none" stroke="#555" stroke-width="1.5"/>')
            p.parts.append(f'{shape}<text x="{X + 6:.1f}" y="{Y + 12:.1f}" fill="#333">{n.id}</text>')
    c = np.asarray(twin.centerline_mm, float)
    p.line(Series("route", c[:, 0], c[:, 1], PALETTE[0], width=2.2))
    legend = [("tree", "#c3c8cf"), ("route", PALETTE[0])]
    pt = a["pos_truth"]
    if np.isfinite(pt).any():
        p.line(Series("truth", pt[:, 0], pt[:, 1], "#999999", dash="4 3", width=1.0))
        legend.append(("truth", "#999999"))
    pos, off = a["pos"], a["off_route"]
    for (x, y, _), o in zip(pos[::3], off[::3]):
        if math.isfinite(x) and math.isfinite(y):
            p.parts.append(f'<circle cx="{p.px(x):.1f}" cy="{p.py(y):.1f}" r="1.6" fill="{"#d62728" if o else PALETTE[2]}"/>')
    legend += [("estimate", PALETTE[2]), ("off route", "#d62728")]
    return p.svg(legend)


def chart_image_plane(a: dict[str, Any]) -> str:
    """The detections' path in the image (u right, v down) and the truth's."""
    uv, tr = a["uv"], a["uv_truth"]
    ulo, uhi = _finite_range(uv[:, 0], tr[:, 0])
    vlo, vhi = _finite_range(uv[:, 1], tr[:, 1])
    p = Plot("Image plane: detections (solid) and truth (dashed)", (ulo, uhi), (vlo, vhi), "u (px)", "v (px, down)", height=360, flip_y=True)
    legend = [("detection", PALETTE[0])]
    if np.isfinite(tr).any():
        p.line(Series("truth", tr[:, 0], tr[:, 1], "#999999", dash="4 3"))
        legend.append(("truth", "#999999"))
    p.line(Series("detection", uv[:, 0], uv[:, 1], PALETTE[0], width=1.2))
    return p.svg(legend)


def chart_error(a: dict[str, Any]) -> str | None:
    """Estimate-vs-truth error over time (3-D mm; image px), or None without truth."""
    e, ep = a["err_mm"], a["err_px"]
    if not np.isfinite(e).any() and not np.isfinite(ep).any():
        return None
    lo, hi = _finite_range(e, ep)
    p = Plot("Estimate vs truth: |position - truth| (mm) and |detection - truth| (px)", (0.0, a["duration_s"]), (0.0, hi), "time (s)",
             "error", height=230)
    p.line(Series("position error (mm)", a["t"], e, PALETTE[1], width=1.4))
    p.line(Series("detection error (px)", a["t"], ep, PALETTE[4], width=1.0))
    return p.svg([("position (mm)", PALETTE[1]), ("detection (px)", PALETTE[4])])


def _stats(v: np.ndarray, unit: str) -> str:
    v = v[np.isfinite(v)]
    if not v.size:
        return "—"
    return f"median {np.median(v):.2f} {unit}, p95 {np.percentile(v, 95):.2f} {unit}, max {v.max():.2f} {unit} (n = {v.size})"


def chart_milestone(a: dict[str, Any]) -> str:
    lo, hi = _finite_range(a["milestone"], pad=0.08)
    p = Plot("Milestone index", (0.0, a["duration_s"]), (min(0.0, lo), hi), "time (s)", "milestone", height=210)
    p.line(Series("milestone", a["t"], a["milestone"], PALETTE[4], step=True, width=1.8))
    return p.svg()


def chart_speed(a: dict[str, Any]) -> str:
    sp = a["speeds"]
    lo, hi = _finite_range(*sp.values())
    p = Plot("Speed along the vessel", (0.0, a["duration_s"]), (min(0.0, lo), max(0.0, hi)), "time (s)", "speed (mm/s)")
    names = {"speed_mm_s": "instantaneous", "speed_1s_mm_s": "1 s", "speed_10s_mm_s": "10 s"}
    cols = {"speed_mm_s": "#b9c6d3", "speed_1s_mm_s": PALETTE[0], "speed_10s_mm_s": PALETTE[3]}
    for k in ("speed_mm_s", "speed_1s_mm_s", "speed_10s_mm_s"):
        p.line(Series(names[k], a["t"], sp[k], cols[k], width=1.0 if k == "speed_mm_s" else 1.8))
    return p.svg([(names[k], cols[k]) for k in names])


def chart_arm(a: dict[str, Any]) -> str:
    arm_t = np.array([c["t"] - a["t0"] for c in a["arm"]])
    n = np.arange(1, len(arm_t) + 1, dtype=float)
    x = np.concatenate([[0.0], arm_t, [a["duration_s"]]])
    y = np.concatenate([[0.0], n, [float(len(arm_t))]])
    p = Plot("Arm movements (commands that move the magnet)", (0.0, max(a["duration_s"], float(x.max()))), (0.0, max(1.0, len(arm_t) * 1.05)),
             "time (s)", "arm movements", height=210)
    p.line(Series("arm movements", x, y, PALETTE[3], step=True, width=1.8))
    for c in a["stalls"]:
        p.vline(c["t"] - a["t0"], PALETTE[1], "stall margin")
    return p.svg()


def chart_dose(a: dict[str, Any]) -> str:
    d = a["dose"]
    if np.isfinite(d).sum() >= 2:
        lo, hi = _finite_range(d)
        p = Plot("Dose", (0.0, a["duration_s"]), (min(0.0, lo), hi), "time (s)", "dose (mGy)", height=210)
        p.line(Series("dose", a["t"], d, PALETTE[1], width=1.8))
        return p.svg()
    seq = a["seq"]
    beam = (seq - seq.min() + 1).astype(float)
    p = Plot("Beam-on frames (no dose in the recording)", (0.0, a["duration_s"]), (0.0, max(1.0, float(beam.max()))), "time (s)",
             "X-ray frames", height=210)
    p.line(Series("beam-on frames", a["t"], beam, PALETTE[1], width=1.8))
    return p.svg()


def pulse_times(a: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """(times of the recorded pulses, times of the fired-but-lost ones), s from the first frame.

    Every recorded frame is one fired pulse at its acquisition time; a gap in the sequence
    numbers is pulses fired but never delivered, placed evenly between their neighbours."""
    t, seq = a["t"], a["seq"]
    lost: list[float] = []
    for i in range(1, len(seq)):
        gap = int(seq[i] - seq[i - 1]) - 1
        if gap > 0:
            lost.extend(np.linspace(t[i - 1], t[i], gap + 2)[1:-1].tolist())
    return np.asarray(t, float), np.asarray(lost, float)


def chart_pulses(a: dict[str, Any]) -> str:
    """The pulse rate (1 s bins) over the supervisor state bands, with a tick per pulse."""
    fired, lost = pulse_times(a)
    dur = max(a["duration_s"], 1e-6)
    edges = np.append(np.arange(0.0, dur, 1.0), dur)  # 1 s bins; the last one may be shorter
    if len(edges) > 2 and edges[-1] - edges[-2] < 0.25:
        edges = np.delete(edges, -2)  # too short a last bin would make a noisy rate
    counts, _ = np.histogram(np.concatenate([fired, lost]), bins=edges)
    rate = counts / np.diff(edges)
    top = max(1.0, float(rate.max()) * 1.25)
    p = Plot(f"X-ray pulses: {fired.size + lost.size} fired ({lost.size} not delivered), per second and one tick each",
             (0.0, dur), (0.0, top), "time (s)", "pulses / s", height=220)
    for t0, t1, name in a["segments"]:
        p.band(t0, t1, STATE_COLOURS.get(name, "#cccccc"), name)
    p.line(Series("pulses per second", edges, np.append(rate, rate[-1]), PALETTE[4], step=True, width=1.6))
    y0, y1 = p.py(top), p.py(top * 0.93)
    for ts, colour in ((fired, PALETTE[0]), (lost, PALETTE[1])):
        if ts.size:
            path = " ".join(f"M{p.px(float(v)):.1f} {y0:.1f}V{y1:.1f}" for v in ts)
            p.parts.append(f'<path d="{path}" stroke="{colour}" stroke-width="0.8" fill="none"/>')
    legend = [("pulse", PALETTE[0]), ("pulses / s", PALETTE[4])] + ([("lost", PALETTE[1])] if lost.size else [])
    return p.svg(legend)


def _pulse_rows(summ: dict[str, Any]) -> list[str]:
    """Pulses fired and skipped (the imaging policy's, from the run summary), when it has them."""
    fired, skipped = summ.get("pulses_fired"), summ.get("pulses_skipped")
    if not _is_number(fired):
        return []
    im = summ.get("imaging") if isinstance(summ.get("imaging"), dict) else {}
    total = fired + (skipped if _is_number(skipped) else 0)
    text = f"{int(fired)} fired, {int(skipped or 0)} skipped ({100.0 * fired / max(1, total):.0f} % of {int(total)} opportunities)"
    if _is_number(im.get("beam_off")) and im["beam_off"]:
        text += f"; {int(im['beam_off'])} with the beam off (paused, hold, safe stop)"
    rows = [_row(f"X-ray pulses (imaging: {im.get('policy', '—')})", text)]
    reasons = im.get("by_reason")
    if isinstance(reasons, dict) and any(_is_number(v) and v for v in reasons.values()):
        rows.append(_row("pulses by reason", ", ".join(f"{k} {int(v)}" for k, v in reasons.items() if _is_number(v) and v)))
    return rows


def chart_latency(a: dict[str, Any], stage: str, values: np.ndarray, budget_ms: float | None, colour: str) -> str:
    hi = float(np.percentile(values, 99.5)) if values.size > 10 else float(values.max())
    hi = max(hi, 1e-3)
    if stage == "end_to_end" and budget_ms is not None:
        hi = max(hi, budget_ms * 1.1)
    edges = np.linspace(0.0, hi, 41)
    counts, _ = np.histogram(np.clip(values, 0.0, hi), bins=edges)
    p50, p99 = np.percentile(values, [50, 99])
    p = Plot(f"{stage}: p50 {p50:.3g} ms, p99 {p99:.3g} ms, max {values.max():.3g} ms (n = {values.size})",
             (0.0, hi), (0.0, max(1.0, float(counts.max()) * 1.05)), "latency (ms); the last bin holds everything beyond", "frames", height=200)
    p.bars(edges, counts, colour, stage)
    if stage == "end_to_end" and budget_ms is not None:
        p.vline(budget_ms, PALETTE[1], f"budget {budget_ms} ms")
    return p.svg()


# -- the page ------------------------------------------------------------------------------------
CSS = """
body { font: 14px/1.45 system-ui, sans-serif; margin: 24px auto; max-width: 940px; color: #1d2329; }
h1 { font-size: 22px; margin-bottom: 2px; } h2 { font-size: 17px; margin-top: 28px; border-bottom: 1px solid #dde2e6; }
.meta { color: #667; } table { border-collapse: collapse; margin: 8px 0; }
td, th { padding: 3px 12px 3px 0; text-align: left; font-variant-numeric: tabular-nums; }
th { color: #556; font-weight: normal; } figure { margin: 14px 0; } svg { max-width: 100%; height: auto; }
.warn { color: #a33; } .legend span { display: inline-block; padding: 1px 8px; margin-right: 6px; border-radius: 3px; }
"""


def _row(k: str, v: Any) -> str:
    return f"<tr><th>{html.escape(k)}</th><td>{html.escape(str(v))}</td></tr>"


def build_report(rec: Recording, *, title: str | None = None, budget_ms: float | None = None, twin: Any = None) -> str:
    """The report's HTML; ``twin`` (optional, a route or branched twin) adds the tree map."""
    a = analyse(rec, budget_ms)
    title = title or f"vistad session report — {rec.path.name}"
    summ = rec.summary
    # one source: the run summary's numbers when there is one; the frames' otherwise (same definitions)
    if summ is not None:
        src = f"from the run summary ({rec.summary_source})"
        nav = summ.get("navigation_time_s")
        head = [
            _row("result", summ.get("result", "—")),
            _row("navigation time (first start to done/end; holds and pauses included)", "—" if nav is None else f"{nav:.2f} s"),
            _row("beam-on time", "—" if summ.get("xray_on_time_s") is None else f"{summ['xray_on_time_s']:.2f} s"),
            _row("dose", "not measured by this source" if summ.get("dose_mgy") is None else f"{summ['dose_mgy']:.4g} mGy"),
            _row("holds / safe stops", f"{summ.get('holds', '—')} / {summ.get('safe_stops', '—')}"),
            *_pulse_rows(summ),
        ]
    else:
        src = "from the frames (no run summary: pass --summary FILE for the daemon's own numbers)"
        head = [_row("navigation time (first NAVIGATING frame to DONE/last; holds and pauses included)",
                     "—" if a["nav_span_s"] is None else f"{a['nav_span_s']:.2f} s")]
    rows = [
        *head,
        _row("duration (first to last frame)", f"{a['duration_s']:.2f} s"),
        _row("of which in NAVIGATING", f"{a['navigating_s']:.2f} s"),
        _row("frames recorded", a["frames"]),
        _row("beam-on frames (sequence numbers)", a["beam_on_frames"]),
        _row("frames with a detection", f"{a['detections']} ({100.0 * a['detections'] / max(1, a['frames']):.1f} %)"),
        _row("commands", len(a["commands"])),
        _row("arm movements", len(a["arm"])),
        _row("stall margins applied / released", f"{len(a['stalls'])} / {len(a['released'])}"),
        _row("final milestone", "—" if a["final_milestone"] is None else a["final_milestone"]),
        _row("supervisor states", " → ".join(a["states"])),
        _row("off-route frames / wrong turns / reverses / retries",
             f"{int(a['off_route'].sum())} / {len(a['off_episodes'])} / {len(a['reverses'])} / {len(a['retries'])}"),
    ]
    if "deadline_misses" in a:
        rows.append(_row(f"deadline misses (end to end > {budget_ms} ms)", a["deadline_misses"]))
    lat_rows = "".join(
        f"<tr><td>{k}</td><td>{np.percentile(v, 50):.3f}</td><td>{np.percentile(v, 99):.3f}</td><td>{v.max():.3f}</td><td>{v.size}</td></tr>"
        for k, v in a["latency"].items()
    )
    ev_rows = "".join(
        f"<tr><td>{c['t'] - a['t0']:.2f}</td><td>{html.escape(str(c['command'].get('reason')))}</td>"
        f"<td>{html.escape(str(c['command'].get('milestone')))}</td><td>{_num(c['command'].get('margin_mm')):.1f}</td></tr>"
        for c in sorted(a["stalls"] + a["released"], key=lambda c: c["t"])
    )
    legend = "".join(f'<span style="background:{col}33">{name}</span>' for name, col in STATE_COLOURS.items() if name in a["states"])
    lat_charts = "".join(
        f"<figure>{chart_latency(a, k, v, budget_ms, PALETTE[i % len(PALETTE)])}</figure>" for i, (k, v) in enumerate(a["latency"].items())
    )
    warn = '<p class="warn">The last line of the recording was cut off (the daemon stopped mid-write); it was ignored.</p>' if a["truncated"] else ""
    holds = holds_table(a, summ)
    def _dur(h: dict[str, Any]) -> str:
        return "—" if h["duration_s"] is None else f"{h['duration_s']:.2f}"

    hold_rows = "".join(
        f"<tr><td>{h['state']}</td><td>{h['t']:.2f}</td><td>{_dur(h)}</td>"
        f"<td>{html.escape(h['cause'])}</td><td>{html.escape(h['ended'])}</td></tr>"
        for h in holds
    )
    t_base = "daemon start" if summ is not None and summ.get("transitions") else "the first frame"
    holds_html = (f'<table><tr><th>state</th><th>t (s from {t_base})</th><th>duration (s)</th><th>cause</th><th>ended</th></tr>{hold_rows}</table>'
                  if hold_rows else "<p>No HOLD or SAFE_STOP in this session.</p>")
    err_chart = chart_error(a)
    truth_html = (f"<p>position error {_stats(a['err_mm'], 'mm')}; detection error {_stats(a['err_px'], 'px')}</p><figure>{err_chart}</figure>"
                  if err_chart else "<p>No truth in this recording (only the simulated bench records it).</p>")
    body = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{CSS}</style></head>
<body>
<h1>{html.escape(title)}</h1>
<p class="meta">recording {html.escape(str(rec.path))} · vistad {html.escape(__version__)} · times in seconds from the first frame</p>
{warn}
<h2>Summary</h2>
<p class="meta">numbers {html.escape(src)}</p>
<table>{''.join(rows)}</table>
<h2>Holds and safe stops</h2>
{holds_html}
<h2>Trajectory</h2>
<p class="legend">supervisor state bands: {legend}</p>
<figure>{chart_trajectory(a)}</figure>
<figure>{chart_milestone(a)}</figure>
<figure>{chart_speed(a)}</figure>
<figure>{chart_xyz(a)}</figure>
<figure>{chart_image_plane(a)}</figure>
<h2>Route and wrong turns</h2>
{_route_html(a, twin)}
<h2>Estimate vs truth</h2>
{truth_html}
<h2>Arm movements, stalls and margins</h2>
<figure>{chart_arm(a)}</figure>
{f'<table><tr><th>t (s)</th><th>reason</th><th>milestone</th><th>margin (mm)</th></tr>{ev_rows}</table>' if ev_rows else '<p>No stall margins in this session.</p>'}
<h2>Latency per stage</h2>
<table><tr><th>stage</th><th>p50 (ms)</th><th>p99 (ms)</th><th>max (ms)</th><th>frames</th></tr>{lat_rows}</table>
{lat_charts}
<h2>Dose and X-ray pulses</h2>
<figure>{chart_dose(a)}</figure>
<figure>{chart_pulses(a)}</figure>
</body></html>
"""
    return body


def _route_html(a: dict[str, Any], twin: Any) -> str:
    rows = "".join(
        f"<tr><td>{e['t0']:.2f}</td><td>{e['t1'] - e['t0']:.2f}</td><td>{e['junction']}</td><td>e{e['edge']}</td>"
        f"<td>{e['max_mm']:.1f}</td><td>{e['frames']}</td></tr>" for e in a["off_episodes"])
    table = (f"<table><tr><th>t (s)</th><th>duration (s)</th><th>junction</th><th>entered edge</th><th>deepest (mm)</th><th>frames</th></tr>{rows}</table>"
             if rows else "<p>No wrong turn in this session (no off-route state).</p>")
    acts = "".join(f"<li>{c['t'] - a['t0']:.2f} s: {html.escape(str(c['command'].get('reason')))} (command {c['command'].get('seq')})</li>"
                   for c in sorted(a["reverses"] + a["retries"], key=lambda c: c["t"]))
    out = table + (f"<ul>{acts}</ul>" if acts else "")
    if twin is not None:
        out += f"<figure>{chart_tree(a, twin)}</figure>"
    else:
        out += '<p class="meta">pass --twin ROUTE.json for the map of the tree and the route</p>'
    return out


# -- command ---------------------------------------------------------------------------------------
def register(subparsers) -> None:
    p = subparsers.add_parser("report", help="an HTML session report from a recording (JSONL)",
                              description="A self-contained HTML report (inline SVG charts) from a recording written by the recording output.")
    p.add_argument("recording", type=Path, help="the recording (JSONL, from [output.recording])")
    p.add_argument("-o", "--output", type=Path, default=None, help="report file (default: RECORDING with .html)")
    p.add_argument("--budget-ms", type=float, default=None, help="count and mark frames whose end-to-end latency exceeds this")
    p.add_argument("--title", default=None, help="the report's title")
    p.add_argument("--twin", type=Path, default=None, help="the route or branched twin (TWIN.json): draws the tree, the route and the wrong turns")
    p.add_argument("--summary", type=Path, default=None, help="the run summary (vistad run --summary), for a recording without its own summary line (older versions, a killed daemon)")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    if args.budget_ms is not None and not (math.isfinite(args.budget_ms) and args.budget_ms > 0):
        raise InputError(f"--budget-ms = {args.budget_ms}: expected a positive number of milliseconds")
    rec = load_recording(args.recording)
    summary_path = getattr(args, "summary", None)  # tests build the Namespace by hand
    if summary_path is not None:
        rec.summary, rec.summary_source = load_summary(summary_path), str(summary_path)
    out = args.output or args.recording.with_suffix(".html")
    if out.resolve() == args.recording.resolve():
        raise InputError(f"-o {out}: is the recording itself; choose another output file")
    twin_path = getattr(args, "twin", None)  # tests build the Namespace by hand
    twin = None
    if twin_path is not None:
        from vistad.twin.model import Twin

        twin = Twin.load(twin_path)
    jsonio.write_text(out, build_report(rec, title=args.title, budget_ms=args.budget_ms, twin=twin), what="report")  # atomic
    print(f"{out}: {len(rec.frames)} frames, {len(rec.commands)} commands")
    return 0
