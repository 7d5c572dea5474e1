"""Helpers for the service tests: a daemon on the test plugins (tests/core/fakes.py) with the
services attached, a unix datagram socket that plays systemd's notify socket, and an HTTP client
for the API."""

from __future__ import annotations

import asyncio
import socket
from pathlib import Path
from typing import Any

from tests.core import fakes
from tests.service import driven
from vistad.config import load_config
from vistad.io.api import ApiOptions
from vistad.loop.daemon import Daemon, InlineExecutor
from vistad.service import ApiService, SdNotifyService

PLUGINS = (fakes, driven)


def make_daemon(tmp_path: Path, services: list[Any] | None = None, **tables) -> Daemon:
    cfg = load_config(fakes.write_bench(tmp_path, **tables), extra_plugins=PLUGINS)
    return Daemon(cfg, services=services or [], executor=InlineExecutor(), extra_plugins=PLUGINS)


def api_daemon(tmp_path: Path, api: dict | None = None, **tables) -> tuple[Daemon, SdNotifyService, ApiService]:
    """A daemon with the notify service (no socket) and the API on an ephemeral port."""
    path = fakes.write_bench(tmp_path, **tables)
    cfg = load_config(path, extra_plugins=PLUGINS)
    notify = SdNotifyService()
    svc = ApiService(ApiOptions(enabled=True, port=0, **(api or {})), config_path=path, reload=notify.request_reload)
    d = Daemon(cfg, services=[notify, svc], executor=InlineExecutor(), extra_plugins=PLUGINS)
    return d, notify, svc


async def serve_with(d: Daemon, client) -> dict:
    """Run the daemon while ``client()`` runs; the daemon stops when the client returns or fails."""

    async def wrapped():
        try:
            return await client()
        finally:
            d.stop("test client done")

    task = asyncio.ensure_future(wrapped())
    summary = await d.serve()
    await task  # re-raises the client's assertion errors
    return summary


class NotifySocket:
    """A bound unix datagram socket collecting what the service sends, with the loop time of
    arrival (read through the event loop, so the 10-datagram kernel queue never fills)."""

    def __init__(self, address: str | bytes) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.setblocking(False)
        self.messages: list[tuple[float, dict[str, str]]] = []
        self._loop: asyncio.AbstractEventLoop | None = None

    def attach(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self.sock.fileno(), self._read)

    def _read(self) -> None:
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return
            fields = dict(line.split("=", 1) for line in data.decode().split("\n") if line)
            self.messages.append((self._loop.time() if self._loop else 0.0, fields))

    def drain(self) -> None:
        self._read()

    def close(self) -> None:
        if self._loop is not None:
            self._loop.remove_reader(self.sock.fileno())
        self.sock.close()

    def kinds(self) -> list[str]:
        """One word per message: READY / STATUS / WATCHDOG / RELOADING / STOPPING."""
        out = []
        for _, m in self.messages:
            for k in ("READY", "RELOADING", "STOPPING", "WATCHDOG"):
                if m.get(k) == "1":
                    out.append(k)
                    break
            else:
                out.append("STATUS" if "STATUS" in m else "?")
        return out


async def wait_for(cond, timeout_s: float = 10.0, step_s: float = 0.02) -> None:
    """Poll ``cond()`` on the loop until true (a generous bound; a failure, not a timing assert)."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"condition not met within {timeout_s} s")
        await asyncio.sleep(step_s)


def set_stepper_frequency(path: Path, hz: float) -> None:
    text = path.read_text()
    if "[actuation.stepper]" in text:
        import re

        text = re.sub(r"frequency_hz = [0-9.]+", f"frequency_hz = {hz}", text)
    else:
        text += f"\n[actuation.stepper]\nfrequency_hz = {hz}\n"
    path.write_text(text)
