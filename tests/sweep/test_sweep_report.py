"""The HTML report from a table: per-cell success with its Wilson interval, the side-by-side
comparison, the twins of a spacing study, and every failed run with its error."""

from __future__ import annotations

from pathlib import Path

from vistad.sweep.report import cell_stats, render_report
from vistad.sweep.spec import load_spec

REPO = Path(__file__).resolve().parents[2]


def test_report_counts_rates_and_errors(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text(f'base = "{REPO / "etc/vistad.toml"}"\nseeds = 10\ncompare = "actuation.use"\n'
                 f'[axes]\n"actuation.use" = ["rotation", "margin"]\n"navigation.twin" = ["{REPO / "etc/sweeps/spacing/helix-5mm.twin.json"}"]\n'
                 f'[notes]\n"margin" = "with the 25 mm shift"\n')
    spec = load_spec(p)
    rows = []
    for run in spec.runs():
        cell = dict(run.cell)
        margin = cell["actuation.use"] == "margin"
        done = margin or run.seed < 5            # margin 10/10, rotation 5/10
        failed = margin and run.seed == 9        # one margin run failed to run
        rows.append({**cell, "seed": run.seed, "cell": run.cell_label, "run_key": run.key,
                     "status": "error" if failed else "ok", "error": "WorkerCrashedError: boom" if failed else None,
                     "result": None if failed else ("done" if done else "time_limit"),
                     "navigation_time_s": None if failed else 60.0 + run.seed, "dose_mgy": 0.8, "arm_movements": 30 + run.seed,
                     "xray_on_time_s": 70.0})
    stats = {st["values"]["actuation.use"]: st for st in cell_stats(spec, rows)}
    assert (stats["rotation"]["done"], stats["rotation"]["ran"], stats["rotation"]["errors"]) == (5, 10, 0)
    assert (stats["margin"]["done"], stats["margin"]["ran"], stats["margin"]["errors"]) == (9, 9, 1)
    lo, hi = stats["rotation"]["ci"]
    assert abs(lo - 0.2366) < 1e-3 and abs(hi - 0.7634) < 1e-3
    html = render_report(spec, rows)
    assert "50 % <span class=iqr>[24–76]</span> (5/10)" in html
    assert "100 % <span class=iqr>[70–100]</span> (9/9)" in html
    assert "time_limit: 5" in html and "(1 failed to run)" in html
    assert "WorkerCrashedError: boom" in html and "with the 25 mm shift" in html
    assert "Side by side: actuation.use" in html and "<h2>Twins</h2>" in html and "<td>5.0</td><td>50</td>" in html
    assert html.count("<svg") == 4 and "<script" not in html
