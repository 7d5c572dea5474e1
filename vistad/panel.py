"""The live terminal panel of ``vistad run`` on a TTY (rich).

A few lines, redrawn a few times a second from the daemon's status snapshot (a plain dict,
the same one ``/api/state`` serves), never from the hot loop::

    HOLD — robot link lost (no FRI datagram within the timeout) at 12.3 s. Resume when fixed: ...
    forward leg 1 of 2 → goal 19   milestone 7/19  ━━━━━━━━━━━━━━━━╺━━━━━━━━━━━━━━━━━━━━━━━━━━━
    s 41.2 / 112.9 mm   speed 1.9 mm/s (10 s: 1.7)   navigating 21.4 s
    arm movements 7   beam-on 21.1 s   dose 0.114 mGy
    latency p50/p99 6.1/11.8 ms   deadline misses 0   frames 322 (dropped 4)

Warnings and errors scroll above it (:func:`panel_logging` routes structlog there); info
events go only to the JSON log file (and the recording) unless ``verbose``.

Use::

    panel = TerminalPanel(console)          # console: rich.console.Console on the TTY
    with panel:                             # starts/stops the rich Live display
        panel.update(snapshot)              # any time; redraws at refresh_hz

Snapshot keys read (all optional; a missing one shows "-"): ``state``, ``reason``,
``hold_causes``, ``state_since_s`` (s since start when the state began), ``navigation``
{``milestone``, ``s_mm``, ``speed_1s_mm_s``, ``speed_10s_mm_s``}, ``twin`` {``n_milestones``,
``length_mm``}, ``leg`` {``goal``, ``sense`` ("forward"/"backward"), ``index``, ``count``},
``elapsed_s``, ``arm_movements``, ``xray_on_time_s``, ``dose_mgy``, ``latency_ms``
{``p50``, ``p99``}, ``deadline_misses``, ``frames``, ``frames_dropped``.
"""

from __future__ import annotations

import json
import math
import threading
from pathlib import Path
from typing import IO, Any

import structlog
from rich.console import Console, Group
from rich.live import Live
from rich.progress_bar import ProgressBar
from rich.table import Table
from rich.text import Text

from vistad.operator import headline, leg_label, milestone_label

STATE_STYLE = {
    "IDLE": "bold white", "ARMED": "bold cyan", "NAVIGATING": "bold green", "PAUSED": "bold yellow",
    "DONE": "bold green", "HOLD": "bold black on yellow", "SAFE_STOP": "bold white on red",
}
_LEVEL_STYLE = {"warning": "yellow", "error": "bold red", "critical": "bold red", "info": "dim", "debug": "dim"}


def _f(x: Any, fmt: str, unit: str = "") -> str:
    return "-" if not isinstance(x, (int, float)) or isinstance(x, bool) else f"{x:{fmt}}{unit}"


def render(snapshot: dict[str, Any], width: int | None = None) -> Group:
    """The panel for one snapshot (pure: tests render it to a recording Console)."""
    s = snapshot
    state = s.get("state") or "?"
    head = Text(headline(s), style=STATE_STYLE.get(state, "bold"))
    nav = s.get("navigation") or {}
    twin = s.get("twin") or {}
    leg = s.get("leg") or {}
    k, n = nav.get("milestone"), twin.get("n_milestones")
    leg_txt = leg_label(leg)
    row = Table.grid(padding=(0, 2))
    row.add_column(no_wrap=True)
    row.add_column(no_wrap=True)
    row.add_column(ratio=1)
    bar = ProgressBar(total=max(1, (n or 1) - 1), completed=k if isinstance(k, int) else 0, width=None)
    row.add_row(Text(leg_txt, style="bold"), Text(f"milestone {milestone_label(k, n)}"), bar)
    lines = [
        f"s {_f(nav.get('s_mm'), '.1f')} / {_f(twin.get('length_mm'), '.1f')} mm   "
        f"speed {_f(nav.get('speed_1s_mm_s'), '.1f')} mm/s (10 s: {_f(nav.get('speed_10s_mm_s'), '.1f')})   "
        f"navigating {_f(s.get('elapsed_s'), '.1f', ' s')}",
        f"arm movements {_f(s.get('arm_movements'), 'd')}   beam-on {_f(s.get('xray_on_time_s'), '.1f', ' s')}   "
        f"dose {_f(s.get('dose_mgy'), '.3f', ' mGy')}",
        f"latency p50/p99 {_f((s.get('latency_ms') or {}).get('p50'), '.1f')}/{_f((s.get('latency_ms') or {}).get('p99'), '.1f')} ms   "
        f"deadline misses {_f(s.get('deadline_misses'), 'd')}   frames {_f(s.get('frames'), 'd')} (dropped {_f(s.get('frames_dropped'), 'd')})",
    ]
    return Group(head, row, *(Text(x) for x in lines))


class TerminalPanel:
    """A rich Live display of the latest snapshot; ``print`` scrolls lines above it.

    Thread-safe: ``update`` and ``print`` may come from any thread (rich's Live serializes
    its own redraws); redraws happen at ``refresh_hz`` on rich's refresh thread, so the event
    loop only stores a dict.
    """

    def __init__(self, console: Console | None = None, *, refresh_hz: float = 4.0) -> None:
        self.console = console or Console(stderr=True)
        self._snapshot: dict[str, Any] = {}
        self._lock = threading.Lock()
        self._live = Live(console=self.console, refresh_per_second=refresh_hz, transient=False,
                          get_renderable=self._renderable, redirect_stdout=False, redirect_stderr=False)
        self.started = False

    def _renderable(self) -> Group:
        with self._lock:
            snap = dict(self._snapshot)
        return render(snap)

    def update(self, snapshot: dict[str, Any]) -> None:
        with self._lock:
            self._snapshot = snapshot

    def print(self, line: Text | str) -> None:
        """A line above the panel (scrolls; the panel stays at the bottom)."""
        self.console.print(line, soft_wrap=True)

    def start(self) -> None:
        if not self.started:
            self._live.start(refresh=True)
            self.started = True

    def stop(self) -> None:
        if self.started:
            self._live.refresh()
            self._live.stop()
            self.started = False

    def __enter__(self) -> "TerminalPanel":
        self.start()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


# -- logging around the panel ---------------------------------------------------------------------
_LEVELS = {"debug": 10, "info": 20, "warning": 30, "error": 40, "critical": 50}
_SHOWN_KEYS_SKIP = {"event", "level", "timestamp", "session", "frame", "logger"}


class PanelLogRouter:
    """The last processor of the structlog chain while the panel is shown.

    Every event (at the configured level) goes as one JSON line to ``json_log`` when given;
    warnings and errors (everything with ``verbose``) are printed above the panel as one
    short line, ``HH:MM:SS LEVEL event key=value ...``. Returns "" so nothing else prints.
    """

    def __init__(self, panel: TerminalPanel, *, verbose: bool = False, json_log: IO[str] | None = None) -> None:
        self.panel = panel
        self.verbose = verbose
        self.json_log = json_log
        self._lock = threading.Lock()

    def __call__(self, logger: Any, method: str, event: dict[str, Any]) -> str:
        level = str(event.get("level", method)).lower()
        if self.json_log is not None and not self.json_log.closed:
            line = json.dumps(_nan_free(event), default=str, allow_nan=False)
            with self._lock:
                self.json_log.write(line + "\n")
                self.json_log.flush()
        if self.verbose or _LEVELS.get(level, 20) >= 30:
            self.panel.print(format_event(event))
        raise structlog.DropEvent


def format_event(event: dict[str, Any]) -> Text:
    level = str(event.get("level", "info")).lower()
    ts = str(event.get("timestamp", ""))[11:19]
    t = Text()
    if ts:
        t.append(ts + " ", style="dim")
    t.append(f"{level.upper():<7} ", style=_LEVEL_STYLE.get(level, ""))
    t.append(str(event.get("event", "")), style="bold")
    for k, v in event.items():
        if k in _SHOWN_KEYS_SKIP or k == "exc_info":
            continue
        t.append(f" {k}={v}")
    return t


def _nan_free(o: Any) -> Any:
    """The log's JSON stays strict: a non-finite number becomes null."""
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, dict):
        return {k: _nan_free(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_nan_free(v) for v in o]
    return o


def panel_logging(panel: TerminalPanel, *, level: str = "info", verbose: bool = False, json_log_path: Path | None = None) -> IO[str] | None:
    """Configure structlog to log around ``panel`` (see :class:`PanelLogRouter`). Returns the
    opened JSON log file (the caller closes it) or None."""
    json_log = open(json_log_path, "a", encoding="utf-8") if json_log_path is not None else None  # noqa: SIM115
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            PanelLogRouter(panel, verbose=verbose, json_log=json_log),
        ],
        wrapper_class=structlog.make_filtering_bound_logger(_LEVELS.get(level, 20)),
        logger_factory=structlog.PrintLoggerFactory(),
        cache_logger_on_first_use=False,
    )
    return json_log


def status_for_panel(daemon: Any) -> dict[str, Any]:
    """``daemon.status()``: the snapshot carries every field the panel shows (twin, leg,
    resume_pending, state_since_s; vistad.loop.summary.status_snapshot)."""
    return daemon.status()


def wants_panel(log_format: str, stream: Any) -> bool:
    """The panel replaces the console log on a TTY (``log_format`` "auto" or "console");
    off a TTY (systemd, pipes) the JSON lines stay as they are."""
    isatty = getattr(stream, "isatty", None)
    return log_format in ("auto", "console") and bool(isatty and isatty())


async def drive_panel(panel: TerminalPanel, daemon: Any, period_s: float = 0.25) -> None:
    """Feed ``panel`` from ``daemon`` every ``period_s`` on the daemon's clock until cancelled
    (a dict copy per tick: nothing heavy on the loop; rich draws on its own thread)."""
    while True:
        panel.update(status_for_panel(daemon))
        await daemon.clock.sleep(period_s)

class PanelService:
    """The panel as a daemon service (``async start(daemon)`` / ``stop()``, like the API and
    sd_notify services): shows the panel while the daemon serves, feeds it at ``period_s``,
    and leaves the last snapshot on screen when the daemon stops.

    ``vistad run`` on a terminal: ``svc = PanelService.for_terminal(level, verbose, log_file)``
    (it routes structlog around the panel) and ``Daemon(..., services=[*services, svc])``.
    """

    name = "panel"

    def __init__(self, panel: TerminalPanel, *, period_s: float = 0.25, json_log: IO[str] | None = None) -> None:
        self.panel = panel
        self.period_s = period_s
        self._json_log = json_log
        self._task: Any = None
        self._daemon: Any = None

    @classmethod
    def for_terminal(cls, *, level: str = "info", verbose: bool = False, log_file: Path | None = None,
                     console: Console | None = None) -> "PanelService":
        panel = TerminalPanel(console)
        json_log = panel_logging(panel, level=level, verbose=verbose, json_log_path=log_file)
        return cls(panel, json_log=json_log)

    async def start(self, daemon: Any) -> None:
        import asyncio

        self._daemon = daemon
        self.panel.update(status_for_panel(daemon))
        self.panel.start()
        self._task = asyncio.get_running_loop().create_task(drive_panel(self.panel, daemon, self.period_s), name="panel")

    async def stop(self) -> None:
        import asyncio

        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
        if self._daemon is not None:
            self.panel.update(status_for_panel(self._daemon))
        self.panel.stop()  # later events (other services stopping) print as plain lines

    def close(self) -> None:
        """Close the JSON log file (after the daemon and every service have stopped)."""
        if self._json_log is not None:
            self._json_log.close()
            self._json_log = None


__all__ = ["PanelService", "TerminalPanel", "render", "PanelLogRouter", "panel_logging", "status_for_panel", "format_event", "wants_panel", "drive_panel"]
