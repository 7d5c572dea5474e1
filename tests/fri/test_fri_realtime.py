"""vistad/rt.py and the [realtime] table: each measure applies or refuses with one line naming the
key and how to allow it; all off does nothing."""

from __future__ import annotations

import errno
import os
import threading
from pathlib import Path

import pytest

from vistad import rt
from vistad.bus import Bus
from vistad.clock import MonotonicClock
from vistad.config import load_config, read_toml
from vistad.errors import ConfigError
from vistad.plugins.outputs.fri import FriOutput
from vistad.protocols import PluginContext

REPO = Path(__file__).resolve().parents[2]


def _forbid(*names):
    def boom(*a, **k):
        raise AssertionError(f"{names} must not be called")
    return boom


def test_all_off_does_nothing(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", _forbid("sched_setscheduler"))
    monkeypatch.setattr(os, "sched_setaffinity", _forbid("sched_setaffinity"))
    monkeypatch.setattr(rt, "_mlockall", _forbid("mlockall"))
    assert rt.apply(None) == [] and rt.apply(rt.RealtimeOptions()) == []
    assert not rt.RealtimeOptions().enabled


def test_sched_fifo_refused_names_the_key_and_the_limit(monkeypatch):
    def refuse(pid, policy, param):
        assert policy & os.SCHED_FIFO and policy & os.SCHED_RESET_ON_FORK   # workers never inherit FIFO
        raise PermissionError(errno.EPERM, os.strerror(errno.EPERM))

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(ConfigError) as e:
        rt.apply(rt.RealtimeOptions(fifo_priority=50))
    msg = str(e.value)
    assert msg.startswith("[realtime] fifo_priority = 50: SCHED_FIFO refused (Operation not permitted)")
    assert "LimitRTPRIO=50" in msg and "\n" not in msg


def test_sched_fifo_applied(monkeypatch):
    calls = []
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, pol, param: calls.append((pid, pol, param.sched_priority)))
    assert rt.apply(rt.RealtimeOptions(fifo_priority=40)) == ["loop thread SCHED_FIFO priority 40"]
    assert calls == [(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, 40)]


def test_mlockall_refused_names_the_key(monkeypatch):
    monkeypatch.setattr(rt, "_mlockall", lambda: errno.ENOMEM)
    with pytest.raises(ConfigError, match=r"\[realtime\] lock_memory = true: mlockall refused \(Cannot allocate memory\).*LimitMEMLOCK=infinity"):
        rt.apply(rt.RealtimeOptions(lock_memory=True))
    monkeypatch.setattr(rt, "_mlockall", lambda: 0)
    assert rt.apply(rt.RealtimeOptions(lock_memory=True)) == ["memory locked (mlockall current+future)"]


def test_pinning_the_calling_thread_for_real():
    cpus = sorted(os.sched_getaffinity(0))
    seen = {}

    def worker():   # in its own thread: the test thread keeps its CPUs
        seen["done"] = rt.apply(rt.RealtimeOptions(loop_cpus=(cpus[-1],)))
        seen["now"] = rt.current()

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen["now"]["cpus"] == [cpus[-1]] and seen["done"] == [f"loop thread pinned to CPUs [{cpus[-1]}]"]
    assert sorted(os.sched_getaffinity(0)) == cpus


def test_an_unavailable_cpu_is_refused():
    with pytest.raises(ConfigError, match=r"\[realtime\] loop_cpus = \[4096\]: CPU 4096 is not available"):
        rt.apply(rt.RealtimeOptions(loop_cpus=(4096,)))


def test_the_realtime_table_is_validated_by_the_config_when_fri_is_used():
    raw = read_toml(REPO / "etc/vistad.toml")
    raw["realtime"] = {"fifo_priority": 200}
    with pytest.raises(ConfigError, match=r"\[realtime\] fifo_priority = 200"):
        load_config(REPO / "etc/vistad.toml", raw=raw)
    raw["realtime"] = {"lock_memroy": True}
    with pytest.raises(ConfigError, match="lock_memroy"):
        load_config(REPO / "etc/vistad.toml", raw=raw)
    raw["realtime"] = {"lock_memory": True, "loop_cpus": [0], "fifo_priority": 20}
    cfg = load_config(REPO / "etc/vistad.toml", raw=raw)
    assert cfg.settings["realtime"] == rt.RealtimeOptions(lock_memory=True, loop_cpus=(0,), fifo_priority=20)


async def test_the_fri_output_applies_it_at_start_and_refuses_before_binding(monkeypatch):
    monkeypatch.setattr(os, "sched_setscheduler", lambda *a: (_ for _ in ()).throw(PermissionError(errno.EPERM, "Operation not permitted")))
    ctx = PluginContext(clock=MonotonicClock(), bus=Bus(), report_fault=lambda f: None,
                        settings={"realtime": rt.RealtimeOptions(fifo_priority=10)})
    out = FriOutput(FriOutput.Options(controller_host="127.0.0.1", local_host="127.0.0.1", local_port=0), ctx)
    with pytest.raises(ConfigError, match=r"config: \[realtime\] fifo_priority = 10: SCHED_FIFO refused"):
        await out.start()
    assert out.client.local_address is None      # refused before anything was bound


def test_gc_freeze(monkeypatch):
    calls = []
    monkeypatch.setattr(rt.gc, "freeze", lambda: calls.append("freeze"))
    done = rt.apply(rt.RealtimeOptions(gc_freeze=True))
    assert calls == ["freeze"] and done[0].startswith("garbage collector frozen")
