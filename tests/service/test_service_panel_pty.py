"""Acceptance: `vistad run` under a pseudo-terminal shows the live panel: the state, milestone
k/N, and after an injected robot-link fault the HOLD reason in plain words with its action.

The link fault is real: the bench's robot-controller emulator runs in its own process (as a
KUKA controller would), and the test freezes it (SIGSTOP) for 1.5 s, then lets it go on
(SIGCONT): no FRI datagram within the timeout, HOLD; an FRI fault needs an explicit resume.
"""

from __future__ import annotations

import os
import signal
import sys
import time

import pexpect  # the test extra
import psutil
import pytest

from tests.install.test_install_clean_venv import free_fri_ports


def _emulator(pid: int) -> psutil.Process | None:
    for c in psutil.Process(pid).children(recursive=True):
        cmd = " ".join(c.cmdline())
        if "multiprocessing" in cmd and "resource_tracker" not in cmd:
            return c
    return None


@pytest.mark.slow
def test_panel_shows_state_milestone_and_a_hold_reason_with_its_action(tmp_path):
    env = {**os.environ, "COLUMNS": "140", "LINES": "40", "TERM": "xterm"}
    child = pexpect.spawn(
        sys.executable, ["-m", "vistad.cli", "run", "--set", "api.enabled=false", "--set", "output.sim_robot.run_in=process",
                         "--set", f"output.recording.path={tmp_path}/rec.jsonl", "--set", "daemon.max_run_s=60", *free_fri_ports()],
        env=env, encoding="utf-8", timeout=60, dimensions=(40, 140),
    )
    try:
        child.expect(r"NAVIGATING", timeout=60)
        child.expect(r"milestone \d+/\d+", timeout=10)
        emu = _emulator(child.pid)
        assert emu is not None, "the robot emulator's process was not found"
        emu.send_signal(signal.SIGSTOP)
        time.sleep(1.5)
        emu.send_signal(signal.SIGCONT)
        child.expect(r"HOLD — robot link lost", timeout=30)
        child.expect(r"vistad ctl resume", timeout=10)
    finally:
        child.kill(signal.SIGINT)
        child.expect(pexpect.EOF, timeout=30)
