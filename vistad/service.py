"""vistad as a service: the objects the daemon runs beside its loop.

A *service* has ``async start(daemon)`` (called once the loop's tasks run) and ``async stop()``
(called after the daemon's shutdown). Two exist:

* :class:`SdNotifyService` speaks systemd's notify protocol: ``READY=1`` when the daemon is
  ready, ``STATUS=`` with a one-line state, ``WATCHDOG=1`` every half ``WATCHDOG_USEC`` while
  :meth:`Daemon.healthy` holds, ``RELOADING=1`` + ``MONOTONIC_USEC=`` then ``READY=1`` around
  every reload, ``STOPPING=1`` when shutdown begins. It owns :meth:`request_reload`, the one
  reload path that SIGHUP and ``POST /api/reload`` share (reloads never overlap).
* :class:`ApiService` runs the control/status API and dashboard (:mod:`vistad.io.api`).

``make_services(config)`` builds them from a config; the token file is checked there, so a
badly protected token stops the start before anything moves.
"""

from __future__ import annotations

import asyncio
import contextvars
from collections.abc import Callable
from pathlib import Path
from typing import Any

import structlog

from vistad import bus as topics
from vistad.errors import InputError
from vistad.io.api import ApiOptions, ApiServer, load_or_create_token
from vistad.io.sd_notify import Notifier, watchdog_interval_s

log = structlog.get_logger(__name__)


def status_line(status: dict[str, Any], fps: float | None = None) -> str:
    """One line for ``systemctl status``: state, milestone, s, rate, latency, misses, moves."""
    parts = [status.get("state", "?")]
    nav = status.get("navigation") or {}
    if nav.get("milestone") is not None:
        parts.append(f"milestone {nav['milestone']}")
        if nav.get("s_mm") is not None:
            parts.append(f"s {nav['s_mm']:.1f} mm")
    if fps is not None:
        parts.append(f"{fps:.1f} fps")
    lat = status.get("latency_ms") or {}
    if lat.get("n"):
        parts.append(f"e2e p99 {lat['p99']:.1f} ms")
    parts.append(f"misses {status.get('deadline_misses', 0)}")
    parts.append(f"arm moves {status.get('arm_movements', 0)}")
    if status.get("state") in ("HOLD", "SAFE_STOP") and status.get("reason"):
        parts.append(f"({status['reason']})")
    return ", ".join(parts)


class SdNotifyService:
    """systemd notify + watchdog + the shared reload path (a no-op on the socket when
    ``NOTIFY_SOCKET`` is unset; reloads still work)."""

    name = "sd_notify"

    def __init__(self, notifier: Notifier | None = None, *, status_interval_s: float = 1.0, watchdog_s: float | None = None) -> None:
        self.notifier = notifier if notifier is not None else Notifier()
        self.status_interval_s = status_interval_s
        self.watchdog_s = watchdog_s if watchdog_s is not None else watchdog_interval_s()
        self.daemon: Any = None
        self.watchdog_pings = 0
        self.watchdog_skipped = 0
        self.reloads: list[str] = []
        self._tasks: list[asyncio.Task] = []
        self._pending: set[asyncio.Task] = set()
        self._unsubscribe: list[Callable[[], None]] = []
        self._lock = asyncio.Lock()
        self._context: contextvars.Context | None = None
        self._stopping_sent = False
        self._last_status: str | None = None
        self._frames0: int | None = None
        self._t0: float | None = None
        self._fps: float | None = None

    async def start(self, daemon: Any) -> None:
        self.daemon = daemon
        # the daemon's context (its session id for the logs): a reload started by a signal runs
        # in it too, and so do the tasks that reload starts
        self._context = contextvars.copy_context()
        bus = daemon.bus
        self._unsubscribe = [bus.subscribe(topics.LIFECYCLE, self._on_lifecycle), bus.subscribe(topics.SUPERVISOR, self._on_supervisor)]
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._status_task(), name="sd-status")]
        if self.watchdog_s:
            self._tasks.append(loop.create_task(self._watchdog_task(), name="sd-watchdog"))
        log.info("sd_notify_started", socket=self.notifier.enabled, watchdog_s=self.watchdog_s)

    async def stop(self) -> None:
        if self._pending:  # a reload in flight finishes (it restores a running config) before we go
            await asyncio.wait(self._pending, timeout=10.0)
        for u in self._unsubscribe:
            u()
        self._unsubscribe = []
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        if not self._stopping_sent:
            self._stopping()
        self.notifier.close()

    # -- reload ----------------------------------------------------------------------------
    async def request_reload(self, path: str | Path | None = None) -> str:
        """Reload the config (``Daemon.reload``) between ``RELOADING=1`` and ``READY=1``.

        Returns the daemon's result ("reloaded" / "reload rejected: ..." / "reload refused:
        ..."). A reload requested while another runs is refused, not queued.
        """
        d = self.daemon
        if d is None:
            return "reload refused: the daemon is not running yet"
        if self._lock.locked():
            return "reload refused: a reload is already in progress"
        async with self._lock:
            self.notifier.reloading(status="reloading configuration")
            try:
                result = await d.reload(path)
            except Exception as e:  # never leave systemd waiting in 'reloading'
                log.error("reload_failed", error=repr(e))
                result = f"reload rejected: {type(e).__name__}: {e}"
            self.reloads.append(result)
            self._last_status = status_line(d.status(), self._fps)
            self.notifier.ready(status=f"{result.split(';')[0]}; {self._last_status}")
            return result

    def handle_sighup(self) -> None:
        """The SIGHUP handler (``loop.add_signal_handler(signal.SIGHUP, svc.handle_sighup)``)."""
        log.info("sighup_received")
        ctx = self._context.copy() if self._context is not None else None
        task = asyncio.get_running_loop().create_task(self.request_reload(), name="sighup-reload", context=ctx)
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)

    # -- notifications ---------------------------------------------------------------------
    def _on_lifecycle(self, what: str) -> None:
        if what == "ready":
            self._last_status = status_line(self.daemon.status())
            self.notifier.ready(status=self._last_status)
        elif what == "stopping":
            self._stopping()

    def _stopping(self) -> None:
        self._stopping_sent = True
        result = getattr(self.daemon, "result", None)
        self.notifier.stopping(status=f"stopping ({result})" if result else "stopping")

    def _on_supervisor(self, state: str) -> None:
        if not self._stopping_sent:
            self._send_status()

    def _send_status(self) -> None:
        line = status_line(self.daemon.status(), self._fps)
        if line != self._last_status:
            self._last_status = line
            self.notifier.status(line)

    async def _status_task(self) -> None:
        clock = self.daemon.clock
        while True:
            await clock.sleep(self.status_interval_s)
            now, frames = clock.now(), self.daemon.counters.frames
            if self._t0 is not None and now > self._t0:
                self._fps = (frames - self._frames0) / (now - self._t0)
            self._t0, self._frames0 = now, frames
            if not self._stopping_sent:
                self._send_status()

    async def _watchdog_task(self) -> None:
        """Ping at half the interval, and only while healthy: a wedged loop or a dead task
        lets systemd's watchdog fire (and restart us, by the unit's policy)."""
        clock = self.daemon.clock
        half = self.watchdog_s / 2.0
        while True:
            await clock.sleep(half)
            if self.daemon.healthy():
                if self.notifier.watchdog():
                    self.watchdog_pings += 1
            else:
                self.watchdog_skipped += 1
                if self.watchdog_skipped == 1 or self.watchdog_skipped % 10 == 0:
                    log.error("watchdog_withheld", reason="daemon unhealthy", skipped=self.watchdog_skipped)


class ApiService:
    """The control/status API and dashboard as a daemon service."""

    name = "api"

    def __init__(self, options: ApiOptions, *, config_path: Path | None = None, reload: Callable[[], Any] | None = None) -> None:
        self.options = options
        path = Path(options.token_file).expanduser()
        if not path.is_absolute() and config_path is not None:
            path = Path(config_path).resolve().parent / path  # relative to the config file, like every path in it
        self.token_path = path
        self.token = load_or_create_token(self.token_path)  # refuses a group/other-readable file now
        self.reload = reload
        self.server: ApiServer | None = None

    async def start(self, daemon: Any) -> None:
        """Bind and serve; any failure to open the configured address is one line naming the
        ``[api]`` keys and the address (ApiServer words the common bind error itself)."""
        self.server = ApiServer(self.options, self.token, daemon, reload=self.reload)
        try:
            await self.server.start()
        except OSError as e:
            self.server = None
            o = self.options
            raise InputError(f"[api] host = {o.host!r}, port = {o.port}: cannot serve the API ({e.strerror or e}); "
                             "choose another [api] host or port") from None

    async def stop(self) -> None:
        if self.server is not None:
            await self.server.stop()

    @property
    def url(self) -> str | None:
        return None if self.server is None else self.server.url


def api_options(config: Any) -> ApiOptions:
    """The ``[api]`` options of a config: ``config.api`` or ``config.settings["api"]``, else
    the defaults (disabled)."""
    opts = getattr(config, "api", None)
    if opts is None:
        opts = (getattr(config, "settings", None) or {}).get("api")
    return opts if isinstance(opts, ApiOptions) else ApiOptions()


def make_services(config: Any, *, notifier: Notifier | None = None) -> list[Any]:
    """The services for ``Daemon(config, services=...)``: always an :class:`SdNotifyService`
    (first; harmless outside systemd), plus an :class:`ApiService` when ``[api] enabled``."""
    status_s = max(1.0, float(getattr(getattr(config, "daemon", None), "status_interval_s", 1.0)))
    notify = SdNotifyService(notifier, status_interval_s=status_s)
    services: list[Any] = [notify]
    opts = api_options(config)
    if opts.enabled:
        services.append(ApiService(opts, config_path=getattr(config, "path", None), reload=notify.request_reload))
    return services


def reload_signal_handler(services: list[Any]) -> Callable[[], None]:
    """The SIGHUP callback for ``loop.add_signal_handler``: the SdNotifyService's reload path."""
    for s in services:
        if isinstance(s, SdNotifyService):
            return s.handle_sighup
    raise ValueError("no SdNotifyService among the services (build them with make_services)")
