"""What the operator sees, defined once: milestone numbering and the state headline.

Milestones are numbered by their index into ``twin.milestones_mm``, 0 to N-1, everywhere: the
logs, the recording, ``replay`` output, the report, the terminal panel and the dashboard. The
label is ``"k/N-1"`` ("milestone 7/19" on a twin of 20 milestones, 0..19), so the last
milestone reads "19/19" and no place shows "1 of 19" for the first.
"""

from __future__ import annotations

from typing import Any

from vistad.reasons import explain_status


def milestone_label(index: int | None, n_milestones: int | None) -> str:
    """``"7/19"`` (index / last index); ``"7"`` without a twin size; ``"-"`` before localization."""
    if index is None:
        return "-"
    if not n_milestones:
        return str(int(index))
    return f"{int(index)}/{int(n_milestones) - 1}"


def leg_label(leg: dict[str, Any] | None) -> str:
    """``"forward leg 1 of 2 → goal 19"`` (legs counted from 1 of the plan; the goal is a
    milestone index); ``"-"`` when no leg is under way. The panel and the dashboard show this."""
    if not leg or leg.get("goal") is None:
        return "-"
    count = f" {leg['index'] + 1} of {leg['count']}" if isinstance(leg.get("index"), int) and leg.get("count") else ""
    return f"{leg.get('sense') or ''} leg{count} → goal {leg['goal']}".strip()


def headline(status: dict[str, Any]) -> str:
    """One line: the state, and for HOLD/SAFE_STOP the cause in plain words with the action.

    ``HOLD — robot link lost (...) at 12.3 s. Resume when fixed: `vistad ctl resume` or ...``
    """
    state = status.get("state") or "?"
    if status.get("resume_pending"):
        return f"{state} — resuming: the C-arm is imaging for a fresh state first"
    causes = explain_status(status)
    if not causes:
        return state
    since = status.get("state_since_s")
    at = f" at {since:.1f} s" if isinstance(since, (int, float)) else ""
    first = causes[0]
    more = f" (+{len(causes) - 1} more)" if len(causes) > 1 else ""
    detail = f" ({first.detail})" if first.detail else ""
    return f"{state} — {first.text}{detail}{at}{more}. {first.action}."


def operator_fields(status: dict[str, Any]) -> dict[str, Any]:
    """Display fields derived from a status snapshot, for clients that render no logic of their
    own (the dashboard): ``milestone_label``, ``headline``, ``causes`` (explanations)."""
    nav = status.get("navigation") or {}
    twin = status.get("twin") or {}
    return {
        "milestone_label": milestone_label(nav.get("milestone"), twin.get("n_milestones")),
        "leg_label": leg_label(status.get("leg")),
        "headline": headline(status),
        "causes": [c.to_json() for c in explain_status(status)],
    }


def final_line(summary: dict[str, Any]) -> str:
    """The one line ``vistad run`` ends with: the result, the numbers, every HOLD and SAFE_STOP
    with its cause in plain words, the recording and the report command for it."""
    from vistad.reasons import explain_transition

    s = summary
    parts = [f"vistad: {s.get('result', '?')}"]
    if isinstance(s.get("navigation_time_s"), (int, float)):
        parts.append(f"navigation {s['navigation_time_s']:.1f} s")
    if s.get("final_milestone") is not None:
        parts.append(f"final milestone {s['final_milestone']}")
    parts.append(f"{s.get('arm_movements', 0)} arm movements")
    if isinstance(s.get("xray_on_time_s"), (int, float)):
        parts.append(f"beam-on {s['xray_on_time_s']:.1f} s")
    if isinstance(s.get("dose_mgy"), (int, float)):
        parts.append(f"{s['dose_mgy']:.2f} mGy")
    e2e = (s.get("latency_ms") or {}).get("end_to_end")
    if e2e:
        parts.append(f"latency p50/p99 {e2e['p50']:.1f}/{e2e['p99']:.1f} ms")
    parts.append(f"{s.get('deadline_misses', 0)} deadline misses")
    stops = [t for t in s.get("transitions") or [] if t.get("to") in ("HOLD", "SAFE_STOP")]
    for kind, label in (("HOLD", "hold"), ("SAFE_STOP", "safe stop")):
        these = [t for t in stops if t["to"] == kind]
        if not these:
            parts.append(f"0 {label}s")
            continue
        why = "; ".join(f"{explain_transition(str(t.get('reason') or ''), kind).text} at {float(t['t']):.1f} s" for t in these[:3])
        more = f"; +{len(these) - 3} more" if len(these) > 3 else ""
        parts.append(f"{len(these)} {label}{'s' if len(these) != 1 else ''} ({why}{more})")
    line = ", ".join(parts)
    rec = ((s.get("outputs") or {}).get("recording") or {}).get("path")
    if rec:
        line += f". Recording: {rec} — report: vistad report {rec} -o {rec.rsplit('.', 1)[0]}.html"
    return line
