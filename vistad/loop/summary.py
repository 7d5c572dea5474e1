"""What a run tells its operator: the status snapshot (API, dashboard, sd_notify), the status
log line, the run summary (JSON) and the one human line at the end of ``vistad run``."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import structlog

from vistad import __version__
from vistad.protocols import capability, plugin_stats

if TYPE_CHECKING:
    from vistad.loop.daemon import Daemon

log = structlog.get_logger("vistad.daemon")  # the status line is the daemon's


def _arm_movements(p: Any) -> int:
    """The run's arm movements: the actuation's, plus those the off-route policy commanded itself
    (its reverses over the junction, and retries the actuation did not count as a move)."""
    if p is None or p.actuation is None:
        return 0
    return int(p.actuation.arm_movements) + int(p.off_route.arm_moves)


def _round(x: Any, nd: int = 3) -> Any:
    return round(float(x), nd) if isinstance(x, (int, float)) and math.isfinite(x) else None


def _source_value(d: "Daemon", name: str) -> Any:
    p = d.pipeline
    return None if p is None or p.source is None else capability(p.source, "source", name)


def _twin_status(p: Any) -> dict[str, Any] | None:
    twin = None if p is None else p.ctx.twin
    return None if twin is None else {"n_milestones": int(twin.n_milestones), "length_mm": round(float(twin.length_mm), 3)}


def _leg_status(p: Any) -> dict[str, Any] | None:
    """The current leg for the operator's "forward leg 1 of 2 → goal 19" (None: no leg under way
    or an actuation that does not declare one), from the actuation's declared capabilities."""
    act = None if p is None else p.actuation
    if act is None:
        return None
    goal = capability(act, "actuation", "goal")
    if goal is None:
        return None
    sense = capability(act, "actuation", "sense")
    leg: dict[str, Any] = {"goal": int(goal), "sense": None if sense is None else ("forward" if int(sense) > 0 else "backward")}
    at = capability(act, "actuation", "leg")
    if at is not None:
        leg.update(index=int(at[0]), count=int(at[1]))
    return leg


def status_snapshot(d: "Daemon") -> dict[str, Any]:
    """A snapshot for the status API and dashboard (cheap; no percentiles over the run)."""
    p = d.pipeline
    st = d.state
    now = d.clock.now()
    nav_t = None
    if d.t_nav_start is not None:
        nav_t = (d.t_done if d.t_done is not None else now) - d.t_nav_start
    e2e = d.deadline.stats["end_to_end"].window_summary()
    cmd = d.last_command
    return {
        "session": d.session_id,
        "state": d.supervisor.state.value,
        "reason": d.supervisor.reason,
        "hold_causes": dict(d.supervisor.hold_causes),
        "navigation": None if st is None else {**st.to_json(), "seq": st.seq, "t": st.t},
        "elapsed_s": None if nav_t is None else round(nav_t, 3),
        "arm_movements": _arm_movements(p),
        "xray_on_time_s": _round(_source_value(d, "xray_on_time_s")),
        "dose_mgy": _round(_source_value(d, "dose_mgy"), 5),
        "frames": d.counters.frames,
        "frames_processed": d.counters.frames_processed,
        "processed_age_s": None if p is None or p.t_last_processed is None else round(now - p.t_last_processed, 3),
        "frames_dropped": p.mailbox.dropped if p is not None else 0,
        "deadline_misses": d.deadline.misses,
        "latency_ms": e2e,
        "last_command": None if cmd is None else cmd.to_json(),
        "twin": _twin_status(p),
        "leg": _leg_status(p),
        "resume_pending": d.resume_pending_since is not None,
        "state_since_s": (round(d.supervisor.history[-1].t - d.t_started, 3)
                          if d.supervisor.history and d.t_started is not None else None),
        "plugins": {k: v.name for k, v in d.config.slots.items()} | {"output": [o.name for o in d.config.outputs]},
    }


async def status_loop(d: "Daemon") -> None:
    """The daemon's status task: one ``status`` info line every ``daemon.status_interval_s``,
    and each snapshot to the ``status_hooks`` (a hook that fails is logged, never fatal)."""
    interval = d.config.daemon.status_interval_s
    t0, frames0 = d.clock.now(), d.counters.frames
    while True:
        await d.clock.sleep(interval)
        now, frames = d.clock.now(), d.counters.frames
        fps = (frames - frames0) / max(1e-9, now - t0)
        t0, frames0 = now, frames
        log.info("status", **status_line_fields(d, fps))
        if d.status_hooks:
            snap = status_snapshot(d)
            for hook in d.status_hooks:
                try:
                    hook(snap)
                except Exception:
                    log.exception("status_hook_failed")


def status_line_fields(d: "Daemon", fps: float) -> dict[str, Any]:
    """The fields of the periodic ``status`` log event."""
    p = d.pipeline
    st = d.state
    e2e = d.deadline.stats["end_to_end"].window_summary()
    return {
        "state": d.supervisor.state.value, "fps": round(fps, 1), "frames": d.counters.frames,
        "dropped": p.mailbox.dropped, "milestone": st.milestone if st else None,
        "s_mm": round(st.s_mm, 1) if st else None, "e2e_p50_ms": e2e["p50"], "e2e_p99_ms": e2e["p99"],
        "misses": d.deadline.misses, "arm_movements": _arm_movements(p),
    }


def run_summary(d: "Daemon") -> dict[str, Any]:
    """The run summary (DESIGN.md: the stable keys, plus what a lab needs to judge the run)."""
    p = d.pipeline
    lat = d.deadline.run_summary()
    end = d.t_done if d.t_done is not None else d.clock.now()
    nav_time = None if d.t_nav_start is None else round(end - d.t_nav_start, 3)
    c = d.counters
    history = d.supervisor.history
    return {
        "result": d.result,
        "navigation_time_s": nav_time,
        "arm_movements": _arm_movements(p),
        "xray_on_time_s": _round(_source_value(d, "xray_on_time_s")),
        "dose_mgy": _round(_source_value(d, "dose_mgy"), 5),
        "frames": c.frames,
        "frames_dropped": (p.mailbox.dropped if p else 0) + int(_source_value(d, "frames_dropped") or 0),
        "frames_rejected": c.frames_rejected,
        "frames_processed": c.frames_processed,
        "frames_skipped": c.frames_skipped,
        **_imaging(p),
        "detections": c.detections,
        "detections_rejected": c.detections_rejected,
        "latency_ms": {k: {"p50": v["p50"], "p99": v["p99"], "max": v["max"]} for k, v in lat.items()},
        "loop_lag_ms": d.lag.stats.run_summary() if d.lag else None,
        "timer_lag_ms": d.lag.timer_stats.run_summary() if d.lag else None,
        "deadline_misses": d.deadline.misses,
        "stale_results": c.stale_results,
        "commands": c.commands,
        "commands_rejected": c.commands_rejected,
        "holds": d.supervisor.holds,
        "safe_stops": d.supervisor.safe_stops,
        "hold_reasons": [t.reason for t in history if t.new.value == "HOLD"],
        "safe_stop_reasons": [t.reason for t in history if t.new.value == "SAFE_STOP"],
        "faults": dict(d.faults_seen),
        "stages": p.stats() if p is not None else {},
        # wrong turns at junctions (route twins): seen, reversed, recovered, with their events
        "off_route": p.off_route.stats() if p is not None and p.ctx.twin is not None and p.ctx.twin.route is not None else None,
        "faults_injected": d.faults.report() if d.faults is not None else None,
        "final_state": d.supervisor.state.value,
        "final_milestone": d.state.milestone if d.state else None,
        "transitions": [{"t": round(t.t - (d.t_started or 0), 3), "from": t.old.value, "to": t.new.value, "reason": t.reason} for t in history],
        "actuation": plugin_stats(p.actuation, "actuation") if p is not None and p.actuation is not None else {},
        # the detector's counters live in the worker process when it runs in one (not fetched)
        "detector": plugin_stats(p.detector, "detector") if p is not None and not p.in_process else None,
        "localizer": plugin_stats(p.localizer, "localizer") if p is not None else None,
        "outputs": {o.name: plugin_stats(o, "rotor" if o is p.rotor else "output") for o in d.all_outputs},
        "plugins": d.config.plugin_versions(),
        "session": d.session_id,
        "vistad_version": __version__,
    }


def _imaging(p: Any) -> dict[str, Any]:
    """Pulses fired and skipped by the imaging policy (fixed: every opportunity fires)."""
    im = p.imaging if p is not None else None
    if im is None:
        return {"pulses_fired": None, "pulses_skipped": None, "imaging": None}
    st = plugin_stats(im, "imaging")
    return {"pulses_fired": int(st.get("pulses_fired", 0)), "pulses_skipped": int(st.get("pulses_skipped", 0)),
            "imaging": {"policy": im.name, **st}}


def summary_line(s: dict[str, Any]) -> str:
    """One human line for the end of a run; names every hold and safe stop with its reason."""
    parts = [f"vistad: {s['result']}"]
    if s.get("final_state") and s["final_state"] not in ("DONE",):
        parts[0] += f" ({s['final_state']})"
    if s.get("navigation_time_s") is not None:
        parts.append(f"navigation {s['navigation_time_s']:.1f} s")
    parts.append(f"{s['arm_movements']} arm movements")
    if s.get("xray_on_time_s") is not None:
        parts.append(f"beam-on {s['xray_on_time_s']:.1f} s")
    if s.get("dose_mgy") is not None:
        parts.append(f"{s['dose_mgy']:.2f} mGy")
    e2e = s.get("latency_ms", {}).get("end_to_end")
    if e2e:
        parts.append(f"latency p50/p99 {e2e['p50']:.1f}/{e2e['p99']:.1f} ms")
    parts.append(f"{s['frames']} frames ({s['frames_dropped']} dropped), {s['deadline_misses']} deadline misses")
    parts.append(_counted(s.get("holds", 0), "hold", s.get("hold_reasons") or []))
    if s.get("safe_stops"):
        parts.append(_counted(s["safe_stops"], "safe stop", s.get("safe_stop_reasons") or []))
    return ", ".join(parts)


def _counted(n: int, what: str, reasons: list[str]) -> str:
    text = f"{n} {what}{'' if n == 1 else 's'}"
    if reasons:
        shown = "; ".join(reasons[:3]) + (f"; +{len(reasons) - 3} more" if len(reasons) > 3 else "")
        text += f" ({shown})"
    return text
