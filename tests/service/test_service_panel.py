"""The terminal panel and the plain-words reasons, without the daemon: snapshots rendered to a
recording rich Console, log events routed around the panel."""

from __future__ import annotations

import io
import json

import pytest
import structlog
from rich.console import Console

from vistad.operator import headline, milestone_label, operator_fields
from vistad.panel import PanelLogRouter, TerminalPanel, panel_logging, render, wants_panel
from vistad.reasons import explain, explain_status, explain_transition

HOLD_SNAPSHOT = {
    "state": "HOLD",
    "reason": "fri: fri_timeout",
    "hold_causes": {"fri": "fri_timeout (resume to continue)"},
    "state_since_s": 12.34,
    "navigation": {"milestone": 7, "s_mm": 41.25, "speed_1s_mm_s": 1.94, "speed_10s_mm_s": 1.71},
    "twin": {"n_milestones": 20, "length_mm": 112.9},
    "leg": {"goal": 19, "sense": "forward", "index": 0, "count": 2},
    "elapsed_s": 21.4, "arm_movements": 7, "xray_on_time_s": 21.1, "dose_mgy": 0.114,
    "latency_ms": {"p50": 6.1, "p99": 11.8}, "deadline_misses": 2, "frames": 322, "frames_dropped": 4,
}


def text_of(renderable, width: int = 120) -> str:
    c = Console(record=True, width=width, file=io.StringIO(), color_system=None)
    c.print(renderable)
    return c.export_text()


def test_hold_panel_names_state_reason_time_action_and_progress():
    out = text_of(render(HOLD_SNAPSHOT))
    assert "HOLD — robot link lost" in out
    assert "at 12.3 s" in out
    assert "vistad ctl resume" in out  # the action, not just the cause
    assert "forward leg 1 of 2 → goal 19" in out
    assert "milestone 7/19" in out
    assert "s 41.2 / 112.9 mm" in out and "speed 1.9 mm/s" in out
    assert "arm movements 7" in out and "beam-on 21.1 s" in out and "dose 0.114 mGy" in out
    assert "latency p50/p99 6.1/11.8 ms" in out and "deadline misses 2" in out and "dropped 4" in out
    assert "fri_timeout" not in out  # the machine code stays in the logs


def test_navigating_panel_has_no_cause_and_missing_fields_read_as_dashes():
    snap = {"state": "NAVIGATING", "navigation": {"milestone": 3}}
    out = text_of(render(snap))
    assert out.splitlines()[0].strip() == "NAVIGATING"
    assert "milestone 3 " in out  # no twin size known: no "/N"
    assert "dose -" in out
    assert text_of(render({}))  # an empty snapshot (before the first status) renders


def test_milestone_numbering_is_the_index_with_the_last_index():
    assert milestone_label(0, 20) == "0/19"
    assert milestone_label(19, 20) == "19/19"
    assert milestone_label(None, 20) == "-"
    assert milestone_label(4, None) == "4"
    assert operator_fields(HOLD_SNAPSHOT)["milestone_label"] == "7/19"


@pytest.mark.parametrize(
    ("source", "reason", "code", "words"),
    [
        ("fri", "fri_timeout (resume to continue)", "fri_timeout", "robot link lost"),
        ("fri", "fri_left_commanding (resume to continue)", "fri_left_commanding", "left commanding mode"),
        ("fri", "fri_quality_low", "fri_quality_low", "link quality"),
        ("fri", "ik_failed", "ik_failed", "cannot reach"),
        ("deadline", "3 consecutive deadline misses (budget 33.0 ms)", "deadline_misses", "deadline was missed"),
        ("stale", "no accepted detection for 1.20 s", "stale_detection", "not been seen"),
        ("stale", "no frame for 1.50 s", "no_frames", "no image"),
        ("localizer", "navigation state uncertain", "position_uncertain", "uncertain"),
        ("safety", "position: outside the workspace", "command_refused", "refused by the safety check"),
        ("actuation.margin", "stalled: no progress after 3 margin attempts at milestone 5", "stalled", "stopped making progress"),
        ("output", "arm output not ready (fri)", "output_not_ready", "not ready"),
        ("detector.blob", "3 consecutive failures (ValueError)", "detector_error", "detector failed"),
    ],
)
def test_every_known_cause_has_plain_words_and_an_action(source, reason, code, words):
    e = explain(source, reason, state="HOLD")
    assert e.code == code
    assert words in e.text
    assert "vistad ctl resume" in e.action
    assert "_" not in e.text  # no machine codes in the sentence the operator reads
    assert e.sentence().endswith(".")


def test_auto_clearing_causes_say_so_and_sticky_ones_need_resume():
    assert "by itself" in explain("deadline", "3 consecutive deadline misses", state="HOLD").action
    assert "Resume when fixed" in explain("stale", "no frame for 1.2 s (resume to continue)", state="HOLD").action
    assert "by itself" not in explain("stale", "no frame", state="HOLD", hold_recovers=False).action
    assert "Resume when fixed" in explain("fri", "fri_timeout", state="HOLD").action


def test_safe_stop_asks_for_acknowledge_and_unknown_causes_keep_their_words():
    e = explain_transition("deadline: 15 consecutive deadline misses (budget 33.0 ms)", "SAFE_STOP")
    assert e.code == "deadline_misses" and "vistad ctl acknowledge" in e.action
    assert "15 consecutive" in e.detail
    odd = explain("cell.touch", "probe out of range", state="HOLD")
    assert "probe out of range" in odd.text and odd.code == "cell_touch"
    assert explain_status({"state": "NAVIGATING", "reason": "start"}) == []
    assert headline({"state": "SAFE_STOP", "reason": "deadline: 15 consecutive deadline misses"}).startswith("SAFE_STOP — the frame-to-command")


def test_log_router_scrolls_warnings_above_the_panel_and_keeps_info_for_the_json_log(tmp_path):
    out = io.StringIO()
    console = Console(file=out, width=120, color_system=None, force_terminal=False)
    panel = TerminalPanel(console)
    log_path = tmp_path / "vistad.log.jsonl"
    f = panel_logging(panel, level="info", json_log_path=log_path)
    try:
        log = structlog.get_logger("t")
        log.info("status", state="NAVIGATING", fps=15.0)
        log.warning("fri_fault", reason="fri_timeout")
        log.error("safe_stop", source="deadline", value=float("nan"))
        log.debug("frame", seq=1)  # below the level: nowhere
    finally:
        f.close()
    shown = out.getvalue()
    assert "fri_fault" in shown and "reason=fri_timeout" in shown and "safe_stop" in shown
    assert "status" not in shown  # info: not on the terminal
    events = [json.loads(line) for line in log_path.read_text().splitlines()]
    assert [e["event"] for e in events] == ["status", "fri_fault", "safe_stop"]
    assert events[2]["value"] is None  # strict JSON: NaN became null


def test_verbose_shows_info_too():
    out = io.StringIO()
    panel = TerminalPanel(Console(file=out, width=100, color_system=None))
    router = PanelLogRouter(panel, verbose=True)
    with pytest.raises(structlog.DropEvent):
        router(None, "info", {"event": "milestone_changed", "level": "info", "milestone": 4})
    assert "milestone_changed milestone=4" in out.getvalue()


def test_live_panel_redraws_the_latest_snapshot_on_a_terminal():
    out = io.StringIO()
    console = Console(file=out, width=120, force_terminal=True, color_system=None)
    with TerminalPanel(console, refresh_hz=20) as panel:
        panel.update(HOLD_SNAPSHOT)
        panel.print("12:00:00 WARNING fri_fault")
    text = out.getvalue()
    assert "robot link lost" in text and "fri_fault" in text


def test_panel_only_on_a_tty():
    class Tty(io.StringIO):
        def isatty(self):
            return True

    assert wants_panel("auto", Tty()) and wants_panel("console", Tty())
    assert not wants_panel("auto", io.StringIO())
    assert not wants_panel("json", Tty())


def test_final_line_names_holds_and_safe_stops_with_reasons_and_the_report_command():
    from vistad.operator import final_line

    s = {"result": "safe_stop", "navigation_time_s": 64.44, "final_milestone": 12, "arm_movements": 9, "xray_on_time_s": 60.1,
         "dose_mgy": 0.834, "latency_ms": {"end_to_end": {"p50": 6.12, "p99": 14.9, "max": 30}}, "deadline_misses": 15,
         "transitions": [{"t": 12.34, "from": "NAVIGATING", "to": "HOLD", "reason": "fri: fri_timeout"},
                         {"t": 20.0, "from": "HOLD", "to": "NAVIGATING", "reason": "resume"},
                         {"t": 50.0, "from": "NAVIGATING", "to": "SAFE_STOP", "reason": "deadline: 15 consecutive deadline misses (budget 33.0 ms)"}],
         "outputs": {"recording": {"path": "/data/out/vistad-abc123.jsonl"}}}
    line = final_line(s)
    assert "\n" not in line
    assert line.startswith("vistad: safe_stop, navigation 64.4 s, final milestone 12, 9 arm movements, beam-on 60.1 s, 0.83 mGy")
    assert "1 hold (robot link lost (no FRI datagram within the timeout) at 12.3 s)" in line
    assert "1 safe stop (the frame-to-command deadline was missed repeatedly at 50.0 s)" in line
    assert line.endswith("Recording: /data/out/vistad-abc123.jsonl — report: vistad report /data/out/vistad-abc123.jsonl -o /data/out/vistad-abc123.html")
    assert "0 holds" in final_line({"result": "done", "transitions": []})


async def test_panel_service_follows_a_daemon_and_keeps_the_last_picture():
    import asyncio
    import types

    from vistad.clock import LoopClock
    from vistad.panel import PanelService

    snap = dict(HOLD_SNAPSHOT)
    daemon = types.SimpleNamespace(clock=LoopClock(), status=lambda: dict(snap))
    out = io.StringIO()
    console = Console(file=out, width=140, force_terminal=True, color_system=None)
    svc = PanelService(TerminalPanel(console, refresh_hz=50), period_s=0.01)
    await svc.start(daemon)
    await asyncio.sleep(0.05)
    snap.update(state="SAFE_STOP", reason="deadline: 15 consecutive deadline misses (budget 33.0 ms)")
    await asyncio.sleep(0.05)
    await svc.stop()
    text = out.getvalue()
    assert "robot link lost" in text and "SAFE_STOP — the frame-to-command deadline" in text
    assert not svc.panel.started
