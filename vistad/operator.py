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


def headline(status: dict[str, Any]) -> str:
    """One line: the state, and for HOLD/SAFE_STOP the cause in plain words with the action.

    ``HOLD — robot link lost (...) at 12.3 s. Resume when fixed: `vistad ctl resume` or ...``
    """
    state = status.get("state") or "?"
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
        "headline": headline(status),
        "causes": [c.to_json() for c in explain_status(status)],
    }
