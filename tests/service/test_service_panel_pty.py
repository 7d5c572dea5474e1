"""Acceptance: `vistad run` under a pseudo-terminal shows the live panel: the state, milestone
k/N, and after an injected robot-link fault the HOLD reason in plain words with its action.

Needs the panel wired into loop/run.py (TerminalPanel + panel_logging + drive_panel, see
vistad/panel.py) and fault injection ([[faults]], DESIGN.md); until then it fails, strictly.
"""

from __future__ import annotations

import os
import sys

import pytest


import pexpect  # the test extra

FAULT = """
[[faults]]
at_s = 4.0
stage = "fri"
kind = "drop"
duration_s = 1.0
"""


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="needs panel wiring in loop/run.py (and [[faults]] injection from #10)")
def test_panel_shows_state_milestone_and_a_hold_reason_with_its_action(tmp_path):
    cfg = tmp_path / "fault.toml"
    cfg.write_text(FAULT)
    env = {**os.environ, "COLUMNS": "140", "LINES": "40", "TERM": "xterm"}
    child = pexpect.spawn(
        sys.executable, ["-m", "vistad.cli", "run", "-c", str(cfg), "--set", "api.enabled=false",
                         "--set", f"output.recording.path={tmp_path}/rec.jsonl", "--set", "daemon.max_run_s=40"],
        env=env, encoding="utf-8", timeout=60, dimensions=(40, 140),
    )
    try:
        child.expect(r"NAVIGATING", timeout=40)
        child.expect(r"milestone \d+/\d+", timeout=10)
        child.expect(r"HOLD — robot link lost", timeout=30)
        child.expect(r"vistad ctl resume", timeout=5)
    finally:
        child.kill(2)
        child.expect(pexpect.EOF, timeout=20)
