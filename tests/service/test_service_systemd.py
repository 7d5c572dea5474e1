"""systemd/vistad.service: what the service needs is there (notify, watchdog, reload, the
capture devices, UDP to the controller, state and runtime folders) and `systemd-analyze verify`
accepts the unit."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

UNIT = Path(__file__).resolve().parents[2] / "systemd" / "vistad.service"


def _parse(text: str) -> dict[str, dict[str, list[str]]]:
    """Sections -> key -> every value (systemd keys repeat; '#' lines are comments)."""
    out: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            out[section] = {}
            continue
        key, _, value = line.partition("=")
        out[section].setdefault(key, []).append(value)
    return out


def test_unit_declares_notify_watchdog_reload_devices_and_network():
    u = _parse(UNIT.read_text())
    s = u["Service"]
    assert s["Type"] == ["notify"] and s["NotifyAccess"] == ["main"]
    assert s["WatchdogSec"] == ["5s"]
    assert s["ExecReload"] == ["/bin/kill -HUP $MAINPID"]
    assert s["ExecStart"][0].split()[1:3] == ["run", "-c"] and "/etc/vistad/vistad.toml" in s["ExecStart"][0]
    assert s["Restart"] == ["on-failure"]
    # the capture device and frame grabbers
    assert "char-video4linux rw" in s["DeviceAllow"] and s["DevicePolicy"] == ["closed"]
    assert s["SupplementaryGroups"] == ["video"] and s.get("PrivateDevices", ["no"]) == ["no"]
    # UDP to the controller: the address families it needs and no IP deny list
    assert s["RestrictAddressFamilies"] == ["AF_INET AF_INET6 AF_UNIX"]
    assert "IPAddressDeny" not in s and "PrivateNetwork" not in s
    # recordings and run files
    assert s["StateDirectory"] == ["vistad"] and s["RuntimeDirectory"] == ["vistad"]
    assert "/var/lib/vistad" in s["ReadWritePaths"] and s["WorkingDirectory"] == ["/var/lib/vistad"]
    assert s["ProtectSystem"] == ["strict"] and s["NoNewPrivileges"] == ["yes"] and s["CapabilityBoundingSet"] == [""]
    assert u["Install"]["WantedBy"] == ["multi-user.target"]
    assert u["Unit"]["StartLimitBurst"] == ["3"]


@pytest.mark.requires_tool("systemd-analyze", hint="apt-get install -y systemd")  # fails under CI=true
def test_systemd_analyze_verify_accepts_the_unit(tmp_path):
    # verify checks that ExecStart's program exists: point it at this environment's vistad
    exe = Path(sys.executable).parent / "vistad"
    exe = exe if exe.exists() else Path(sys.executable)
    unit = tmp_path / "vistad.service"
    unit.write_text(UNIT.read_text().replace("ExecStart=/opt/vistad/bin/vistad", f"ExecStart={exe}"))
    p = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True, timeout=60)
    complaints = [line for line in (p.stdout + p.stderr).splitlines() if "vistad.service" in line]
    assert p.returncode == 0 and complaints == [], p.stdout + p.stderr


def test_unit_allows_the_realtime_options_without_capabilities():
    """[realtime] (vistad/rt.py) needs an RT priority limit and a memory-lock limit; the unit gives
    both as rlimits (the capability bounding set stays empty) and documents the systemd-side
    alternative (policy, priority, reset-on-fork, CPU affinity)."""
    text = UNIT.read_text()
    s = _parse(text)["Service"]
    assert s["LimitRTPRIO"] == ["50"] and s["LimitMEMLOCK"] == ["infinity"]
    assert s["CapabilityBoundingSet"] == [""] and "RestrictRealtime" not in s
    for commented in ("#CPUSchedulingPolicy=fifo", "#CPUSchedulingPriority=50", "#CPUSchedulingResetOnFork=yes",
                      "#CPUAffinity="):
        assert commented in text
    from vistad.rt import RealtimeOptions

    assert RealtimeOptions.__dataclass_fields__["fifo_priority"].metadata["max"] == 99
