"""The sweep's HTML report: one self-contained file (inline CSS and SVG, no scripts, no network).

* per cell: runs, failures to run, successes (``result == "done"``), the success rate with its
  95 % Wilson score interval (scipy), and median / IQR of navigation time, dose, arm movements and
  beam-on time;
* distributions: one strip plot per metric, a row per cell, every run a dot (filled when done),
  the median of the successful runs a bar;
* side by side: the ``compare`` axis (or the first axis) as columns, the other axes' cells as rows;
* every run that failed to run, with its error.
"""

from __future__ import annotations

import datetime as dt
import html
import math
from pathlib import Path
from typing import Any

import numpy as np

from vistad.sweep.spec import SweepSpec

METRICS = (
    ("navigation_time_s", "navigation time", "s"),
    ("dose_mgy", "dose", "mGy"),
    ("arm_movements", "arm movements", ""),
    ("xray_on_time_s", "beam-on time", "s"),
)
CONFIDENCE = 0.95


def wilson_interval(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (scipy.stats.binomtest)."""
    if n == 0:
        return (0.0, 1.0)
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return (float(ci.low), float(ci.high))


def cell_stats(spec: SweepSpec, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per cell in spec order: counts, success rate + CI, per-metric values of the successful runs."""
    by_cell: dict[str, list[dict[str, Any]]] = {}
    order: list[tuple[str, tuple]] = []
    for cell in spec.cells():
        label = ", ".join(f"{k}={v}" for k, v in cell) or "(base)"
        by_cell[label] = []
        order.append((label, cell))
    for r in rows:
        by_cell.setdefault(r["cell"], []).append(r)
    out = []
    for label, cell in order:
        rs = by_cell[label]
        ran = [r for r in rs if r.get("status") == "ok"]
        ok = [r for r in ran if r.get("result") == "done"]
        lo, hi = wilson_interval(len(ok), len(ran))
        st: dict[str, Any] = {"cell": label, "values": dict(cell), "runs": len(rs), "errors": len(rs) - len(ran),
                              "ran": len(ran), "done": len(ok), "rate": (len(ok) / len(ran)) if ran else None,
                              "ci": (lo, hi), "results": {}}
        for r in ran:
            st["results"][r.get("result")] = st["results"].get(r.get("result"), 0) + 1
        for key, _, _ in METRICS:
            st[key] = _values(ok, key)
            st[key + ".all"] = [(v, r.get("result") == "done") for r in ran for v in _values([r], key)]
        out.append(st)
    return out


def _values(rows: list[dict[str, Any]], key: str) -> list[float]:
    return [float(r[key]) for r in rows if isinstance(r.get(key), (int, float)) and math.isfinite(r[key])]


def _q(vals: list[float]) -> str:
    if not vals:
        return "–"
    a = np.asarray(vals)
    med, q1, q3 = np.percentile(a, [50, 25, 75])
    return f"{med:.3g} <span class=iqr>[{q1:.3g}–{q3:.3g}]</span>"


def _rate(st: dict[str, Any]) -> str:
    if st["rate"] is None:
        return "–"
    lo, hi = st["ci"]
    return f"{100 * st['rate']:.0f} % <span class=iqr>[{100 * lo:.0f}–{100 * hi:.0f}]</span> ({st['done']}/{st['ran']})"


def _strip_svg(stats: list[dict[str, Any]], key: str, unit: str) -> str:
    """A strip plot: a row per cell, a dot per run that ran (filled: done, hollow: another
    result), a bar at the median of the successful runs (plain SVG)."""
    allv = [v for st in stats for v, _ in st[key + ".all"]]
    row_h, left, width, pad = 22, 260, 420, 10
    h = row_h * len(stats) + 34
    if not allv:
        return "<p class=none>no run has this value</p>"
    lo, hi = min(allv), max(allv)
    if hi - lo < 1e-9:
        lo, hi = lo - 1.0, hi + 1.0
    span = hi - lo
    lo, hi = lo - 0.05 * span, hi + 0.05 * span

    def x(v: float) -> float:
        return left + (v - lo) / (hi - lo) * width

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{left + width + pad}" height="{h}" role="img">']
    for i, st in enumerate(stats):
        y = 10 + i * row_h + row_h / 2
        parts.append(f'<text x="{left - 8}" y="{y + 4:.1f}" text-anchor="end" class=lab>{html.escape(st["cell"])}</text>')
        parts.append(f'<line x1="{left}" x2="{left + width}" y1="{y:.1f}" y2="{y:.1f}" class=grid />')
        for j, (v, done) in enumerate(st[key + ".all"]):
            jitter = ((j * 7919) % 11 - 5) * 0.9  # deterministic jitter, so the file is reproducible
            cls = "dot" if done else "dot other"
            parts.append(f'<circle cx="{x(v):.1f}" cy="{y + jitter:.1f}" r="3" class="{cls}"><title>{v:.4g}</title></circle>')
        if st[key]:
            m = float(np.median(st[key]))
            parts.append(f'<line x1="{x(m):.1f}" x2="{x(m):.1f}" y1="{y - 8:.1f}" y2="{y + 8:.1f}" class=med />')
    yb = 10 + len(stats) * row_h + 4
    parts.append(f'<line x1="{left}" x2="{left + width}" y1="{yb}" y2="{yb}" class=axis />')
    for t in np.linspace(lo, hi, 5):
        parts.append(f'<text x="{x(t):.1f}" y="{yb + 14}" text-anchor="middle" class=tick>{t:.3g}</text>')
    parts.append(f'<text x="{left + width}" y="{yb + 28}" text-anchor="end" class=tick>{html.escape(unit)}</text>')
    parts.append("</svg>")
    return "".join(parts)


def _compare_table(spec: SweepSpec, stats: list[dict[str, Any]]) -> str:
    if not spec.axes:
        return ""
    axis = spec.compare or next(iter(spec.axes))
    others = [k for k in spec.axes if k != axis]
    cols = list(spec.axes[axis])
    grid: dict[tuple, dict[Any, dict[str, Any]]] = {}
    for st in stats:
        rowkey = tuple((k, st["values"][k]) for k in others)
        grid.setdefault(rowkey, {})[st["values"][axis]] = st
    def head_cell(c: Any) -> str:
        note = spec.notes.get(str(c))
        return f"<th>{html.escape(str(c))}" + (f"<br><span class=iqr>{html.escape(note)}</span>" if note else "") + "</th>"

    head = "".join(head_cell(c) for c in cols)
    lines = [f"<h2>Side by side: {html.escape(axis)}</h2>",
             "<p>Each column is one value of the compared axis; each row the same other settings and seeds. "
             "Cells show the success rate [95 % Wilson interval] and the median navigation time [IQR] of the successful runs.</p>",
             f"<table><tr><th>{html.escape(', '.join(others) or 'cell')}</th>{head}</tr>"]
    for rowkey, by_val in grid.items():
        label = ", ".join(f"{k}={v}" for k, v in rowkey) or "all"
        tds = []
        for c in cols:
            st = by_val.get(c)
            tds.append("<td>–</td>" if st is None else f"<td>{_rate(st)}<br>{_q(st['navigation_time_s'])} s</td>")
        lines.append(f"<tr><th>{html.escape(label)}</th>{''.join(tds)}</tr>")
    lines.append("</table>")
    return "\n".join(lines)


def _twins_table(spec: SweepSpec) -> str:
    """When the twin is an axis: each twin's spacing, milestones and worst axis mismatch."""
    if "navigation.twin" not in spec.axes:
        return ""
    import json

    lines = ["<h2>Twins</h2><table><tr><th>navigation.twin</th><th>spacing (mm)</th><th>milestones</th>"
             "<th>worst axis mismatch (deg)</th><th>note</th></tr>"]
    for v in spec.axes["navigation.twin"]:
        try:
            d = json.loads(Path(str(spec.resolve_value("navigation.twin", v))).read_text())
            sp, n = d.get("spacing_mm"), len(d.get("milestones_mm") or [])
            wm = (d.get("provenance") or {}).get("worst_mismatch_deg")
        except (OSError, ValueError, AttributeError):
            sp = n = wm = None
        note = spec.notes.get(str(v), "")
        lines.append(f"<tr><th>{html.escape(str(v))}</th><td>{sp if sp is not None else '–'}</td><td>{n if n else '–'}</td>"
                     f"<td>{wm if wm is not None else '–'}</td><td>{html.escape(note)}</td></tr>")
    lines.append("</table>")
    return "\n".join(lines)


CSS = """
body{font:14px/1.4 system-ui,sans-serif;margin:24px;color:#222;max-width:1200px}
table{border-collapse:collapse;margin:8px 0 20px}th,td{border:1px solid #ccc;padding:4px 8px;text-align:left;vertical-align:top}
th{background:#f3f3f3}.iqr{color:#777;font-size:12px}.err{color:#a00}.none{color:#777}
svg .lab,svg .tick{font:11px system-ui,sans-serif;fill:#333}svg .grid{stroke:#eee}svg .axis{stroke:#999}
svg .dot{fill:#2b6cb0;fill-opacity:.6}svg .other{fill:none;stroke:#2b6cb0}svg .med{stroke:#c05621;stroke-width:3}
"""


def render_report(spec: SweepSpec, rows: list[dict[str, Any]]) -> str:
    stats = cell_stats(spec, rows)
    n_err = sum(st["errors"] for st in stats)
    n_runs = sum(st["runs"] for st in stats)
    expected = len(spec.cells()) * len(spec.seeds)
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset=utf-8>",
        f"<title>vistad sweep: {e(spec.name)}</title><style>{CSS}</style></head><body>",
        f"<h1>vistad sweep: {e(spec.name)}</h1>",
        f"<p>{e(spec.description)}</p>" if spec.description else "",
        f"<p>Spec <code>{e(str(spec.path))}</code>, base <code>{e(str(spec.base))}</code>; "
        f"{len(spec.cells())} cells × {len(spec.seeds)} seeds = {expected} runs; {n_runs} recorded, "
        f"{n_err} failed to run. Written {dt.datetime.now(dt.UTC).isoformat(timespec='seconds')}.</p>",
        "<h2>Per cell</h2><p>Success = the run ended <code>done</code> (forward and back). Rates are over the runs that ran; "
        "the interval is the 95 % Wilson score interval. Metrics: median [IQR] over the successful runs.</p>",
        "<table><tr><th>cell</th><th>runs</th><th>success [95 % CI]</th><th>other results</th>"
        + "".join(f"<th>{e(label)}{' (' + e(unit) + ')' if unit else ''}</th>" for _, label, unit in METRICS) + "</tr>",
    ]
    for st in stats:
        others = ", ".join(f"{e(str(k))}: {v}" for k, v in st["results"].items() if k != "done") or "–"
        errs = f" <span class=err>({st['errors']} failed to run)</span>" if st["errors"] else ""
        parts.append(f"<tr><th>{e(st['cell'])}</th><td>{st['runs']}{errs}</td><td>{_rate(st)}</td><td>{others}</td>"
                     + "".join(f"<td>{_q(st[k])}</td>" for k, _, _ in METRICS) + "</tr>")
    parts.append("</table>")
    parts.append(_compare_table(spec, stats))
    parts.append(_twins_table(spec))
    parts.append("<h2>Distributions</h2><p>Every run that ran is a dot (filled: done; hollow: another result); "
                 "the bar is the median of the successful runs.</p>")
    for key, label, unit in METRICS:
        parts.append(f"<h3>{e(label)}</h3>{_strip_svg(stats, key, unit)}")
    errs = [r for r in rows if r.get("status") != "ok"]
    parts.append("<h2>Runs that failed to run</h2>")
    if errs:
        parts.append("<table><tr><th>cell</th><th>seed</th><th>run key</th><th>error</th></tr>")
        for r in errs:
            parts.append(f"<tr><td>{e(r['cell'])}</td><td>{r['seed']}</td><td><code>{e(r['run_key'])}</code></td><td class=err>{e(str(r.get('error')))}</td></tr>")
        parts.append("</table>")
    else:
        parts.append("<p class=none>none</p>")
    parts.append("</body></html>")
    return "\n".join(p for p in parts if p)


def write_report(spec: SweepSpec, rows: list[dict[str, Any]], path: Path) -> Path:
    import os
    import tempfile

    text = render_report(spec, rows)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
