"""Reload through the two ways in: a real SIGHUP to this process (the handler daemon.run()
installs) and POST /api/reload. Both go through SdNotifyService.request_reload: RELOADING/READY
around it, never two at once; a valid config swaps plugins between navigations, a reload while
NAVIGATING is refused with a clear message, an invalid config is rejected and the old one runs on."""

from __future__ import annotations

import asyncio
import os
import signal

import aiohttp
import pytest

from tests.service.helpers import (
    NotifySocket,
    api_daemon,
    make_daemon,
    serve_with,
    set_stepper_frequency,
    wait_for,
)
from vistad.loop.supervisor import State
from vistad.service import SdNotifyService, reload_signal_handler


@pytest.mark.looptime
async def test_sighup_reloads_between_navigations_only(tmp_path, monkeypatch):
    sock = str(tmp_path / "notify.sock")
    rx = NotifySocket(sock)
    rx.attach()
    monkeypatch.setenv("NOTIFY_SOCKET", sock)
    monkeypatch.delenv("WATCHDOG_USEC", raising=False)
    svc = SdNotifyService()
    d = make_daemon(tmp_path, services=[svc], navigation={"start": "on-request"})
    path = d.config.path
    loop = asyncio.get_running_loop()
    loop.add_signal_handler(signal.SIGHUP, reload_signal_handler([svc]))
    seen: dict[str, object] = {}

    async def sighup_and_wait(n: int) -> str:
        os.kill(os.getpid(), signal.SIGHUP)
        await wait_for(lambda: len(svc.reloads) == n)
        return svc.reloads[-1]

    async def operator():
        await wait_for(lambda: d.state is not None)
        # 1. a valid new config while IDLE: swapped
        old_source = d.source
        set_stepper_frequency(path, 7.0)
        seen["valid"] = await sighup_and_wait(1)
        seen["swapped"] = d.source is not old_source and d.actuation.o.frequency_hz == 7.0
        # 2. an invalid one: rejected, the running plugins stay
        good = path.read_text()
        kept = d.source
        path.write_text(good + "\n[detector.argmin]\nbogus = 1\n")
        seen["invalid"] = await sighup_and_wait(2)
        seen["kept_invalid"] = d.source is kept and d.actuation.o.frequency_hz == 7.0
        path.write_text(good)
        # 3. while NAVIGATING: refused, nothing swapped, navigation goes on
        await wait_for(lambda: d.state is not None)
        d.request("arm")
        d.request("start")
        await asyncio.sleep(1.0)
        set_stepper_frequency(path, 9.0)
        seen["navigating"] = await sighup_and_wait(3)
        seen["kept_navigating"] = d.source is kept and d.actuation.o.frequency_hz == 7.0
        seen["state_after"] = d.supervisor.state

    try:
        task = asyncio.ensure_future(operator())
        summary = await d.serve()
        await task
    finally:
        loop.remove_signal_handler(signal.SIGHUP)
    rx.drain()
    rx.close()
    assert seen["valid"] == "reloaded" and seen["swapped"]
    assert seen["invalid"].startswith("reload rejected:") and "bogus" in seen["invalid"] and "detector.argmin" in seen["invalid"]
    assert seen["kept_invalid"]
    assert seen["navigating"] == "reload refused: navigation in progress (NAVIGATING); stop or finish first"
    assert seen["kept_navigating"] and seen["state_after"] is State.NAVIGATING
    assert summary["result"] == "done"
    # each reload bracketed by RELOADING ... READY, whatever its outcome
    kinds = [k for k in rx.kinds() if k in ("READY", "RELOADING", "STOPPING")]
    assert kinds == ["READY", "RELOADING", "READY", "RELOADING", "READY", "RELOADING", "READY", "STOPPING"]
    readies = [m["STATUS"] for _, m in rx.messages if m.get("READY") == "1"][1:]
    assert readies[0].startswith("reloaded;")
    assert readies[1].startswith("reload rejected:")
    assert readies[2].startswith("reload refused: navigation in progress (NAVIGATING)")


@pytest.mark.looptime
async def test_reloads_never_overlap(tmp_path):
    svc = SdNotifyService()
    d = make_daemon(tmp_path, services=[svc], navigation={"start": "on-request"}, daemon={"max_run_s": 3.0})
    results = []

    async def operator():
        await wait_for(lambda: d.state is not None)
        results.extend(await asyncio.gather(svc.request_reload(), svc.request_reload()))

    task = asyncio.ensure_future(operator())
    await d.serve()
    await task
    assert sorted(results) == ["reload refused: a reload is already in progress", "reloaded"]


async def test_api_reload_valid_invalid_refused_and_unauthorized(tmp_path):
    d, notify, svc = api_daemon(tmp_path, navigation={"start": "on-request"},
                                source={"use": "driven", "driven": {"speed_mm_s": 4.0}}, rotor={"use": "drivenrotor"})
    path = d.config.path
    out: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        url = svc.url + "api/reload"
        auth = {"Authorization": f"Bearer {svc.token}"}
        async with aiohttp.ClientSession() as http:
            async with http.get(svc.url + "api/twin") as r:
                out["roi_before"] = (await r.json())["roi_px"]
            set_stepper_frequency(path, 7.0)
            path.write_text(path.read_text().replace("[navigation]\n", "[navigation]\nroi_px = [10.0, 20.0, 240.0, 110.0]\n"))
            async with http.post(url) as r:
                out["noauth"] = (r.status, len(notify.reloads), d.actuation.o.frequency_hz)
            old = d.source
            async with http.post(url, headers=auth) as r:
                out["valid"] = (r.status, (await r.json())["result"], d.source is not old, d.actuation.o.frequency_hz)
            async with http.get(svc.url + "api/twin") as r:
                out["roi_after"] = (await r.json())["roi_px"]  # the API serves the new context
            good = path.read_text()
            path.write_text(good.replace('use = "stepper"', 'use = "no-such-plugin"'))
            kept = d.source
            async with http.post(url, headers=auth) as r:
                out["invalid"] = (r.status, (await r.json())["result"], d.source is kept)
            path.write_text(good)
            await wait_for(lambda: d.state is not None)
            for what in ("arm", "start"):
                async with http.post(svc.url + f"api/{what}", headers=auth) as r:
                    assert r.status == 200, await r.text()
            set_stepper_frequency(path, 9.0)
            async with http.post(url, headers=auth) as r:
                out["navigating"] = (r.status, await r.json(), d.source is kept, d.actuation.o.frequency_hz)

    await serve_with(d, client)
    assert out["noauth"] == (401, 0, 5.0)  # nothing reloaded
    assert out["valid"] == (200, "reloaded", True, 7.0)
    assert out["roi_before"] is None and out["roi_after"] == [10.0, 20.0, 240.0, 110.0]
    status, result, kept = out["invalid"]
    assert status == 422 and kept
    assert result.startswith("reload rejected:") and "no-such-plugin" in result and "choices" in result
    status, body, kept, hz = out["navigating"]
    assert status == 409 and kept and hz == 7.0
    assert body == {"result": "reload refused: navigation in progress (NAVIGATING); stop or finish first", "state": "NAVIGATING"}
    assert notify.reloads[0] == "reloaded" and len(notify.reloads) == 3


def test_reload_signal_handler_needs_the_notify_service():
    with pytest.raises(ValueError, match="SdNotifyService"):
        reload_signal_handler([object()])


@pytest.mark.looptime
async def test_a_layered_run_reloads_every_layer(tmp_path):
    """`vistad run -c only-detector.toml` (the bench under one table) reloads the bench AND the
    file, not the file alone (which would fail: "[source] use is required")."""
    from vistad.config import load_layered
    from vistad.loop.daemon import Daemon, InlineExecutor
    from tests.install.test_install_clean_venv import free_fri_ports

    only = tmp_path / "only.toml"
    only.write_text('[detector]\nuse = "blob"\n[daemon]\nexit_when_done = false\nmax_run_s = 3.0\n[navigation]\nstart = "on-request"\n')
    ports = free_fri_ports()
    sets = [ports[i + 1] for i in range(0, len(ports), 2)] + ["api.enabled=false", "daemon.loop=asyncio", f"output.recording.path={tmp_path}/r.jsonl",
                                                            "source.sim.render_thread=false"]
    cfg = load_layered([only], sets)
    d = Daemon(cfg, executor=InlineExecutor())
    results = []

    async def reload_when_ready():
        import asyncio

        while d.pipeline is None or d.supervisor.state.value != "IDLE":
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.2)
        only.write_text(only.read_text().replace("max_run_s = 3.0", "max_run_s = 2.5"))
        results.append(await d.reload())
        d.stop("test done")

    import asyncio

    task = asyncio.get_running_loop().create_task(reload_when_ready())
    await d.serve()
    await task
    assert results == ["reloaded"], results
    assert d.config.daemon.max_run_s == 2.5 and d.config.selection("source").name == "sim"


@pytest.mark.looptime
async def test_a_reload_whose_restore_also_fails_safe_stops_and_ends_the_run(tmp_path, monkeypatch):
    """Neither the new nor the running config can be started again (the pipeline refuses after
    the first start): the daemon does not hang without a pipeline; it SAFE_STOPs and stops."""
    from vistad.config import load_layered
    from vistad.errors import InputError
    from vistad.loop import pipeline as pl
    from vistad.loop.daemon import Daemon, InlineExecutor
    from tests.install.test_install_clean_venv import free_fri_ports

    only = tmp_path / "only.toml"
    only.write_text('[daemon]\nexit_when_done = false\nmax_run_s = 30.0\n[navigation]\nstart = "on-request"\n')
    ports = free_fri_ports()
    sets = [ports[i + 1] for i in range(0, len(ports), 2)] + ["api.enabled=false", "daemon.loop=asyncio", f"output.recording.path={tmp_path}/r.jsonl",
                                                            "source.sim.render_thread=false"]
    d = Daemon(load_layered([only], sets), executor=InlineExecutor())
    started = {"n": 0}
    real_start = pl.Pipeline.start

    async def start_once(self):
        started["n"] += 1
        if started["n"] > 1:
            raise InputError("the device is gone (test)")
        await real_start(self)

    monkeypatch.setattr(pl.Pipeline, "start", start_once)
    results = []

    async def reload_when_ready():
        while d.pipeline is None or d.supervisor.state.value != "IDLE":
            await asyncio.sleep(0.05)
        results.append(await d.reload())

    task = asyncio.get_running_loop().create_task(reload_when_ready())
    s = await asyncio.wait_for(d.serve(), timeout=60)
    await task
    assert "restoring the running config failed too" in results[0], results
    assert s["final_state"] == "SAFE_STOP" and s["result"] == "error"
