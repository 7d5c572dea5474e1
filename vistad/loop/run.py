"""``vistad run``: own the event loop, the signals and the exit code.

Exit codes (README "Exit codes"): 0 navigation done; 1 internal error; 2 a user error
(config, file, option: raised as InputError before the loop starts); 3 stopped by the operator
(SIGINT/SIGTERM) before done; 4 ended in, or after, a SAFE_STOP; 5 ``daemon.max_run_s``
reached before done; 6 the source ended before navigation was done.
"""

from __future__ import annotations

import asyncio
import enum
import os
import signal
import sys
from pathlib import Path
from typing import Any, Callable

import structlog

from vistad.clock import MonotonicClock
from vistad.config import Config
from vistad.errors import ConfigError

log = structlog.get_logger("vistad.run")


class ExitCode(enum.IntEnum):
    DONE = 0
    INTERNAL_ERROR = 1
    USER_ERROR = 2
    STOPPED = 3
    SAFE_STOP = 4
    TIME_LIMIT = 5
    SOURCE_ENDED = 6


def exit_code(summary: dict[str, Any], *, exit_when_done: bool = True) -> ExitCode:
    """The exit code a run summary means (worst first: an error, then a safe stop)."""
    result = summary.get("result")
    if result == "error":
        return ExitCode.INTERNAL_ERROR
    if summary.get("final_state") == "SAFE_STOP":
        return ExitCode.SAFE_STOP
    if result == "done":
        return ExitCode.DONE
    if result == "time_limit":
        # a service run (exit_when_done = false) that is meant to run for max_run_s
        return ExitCode.TIME_LIMIT if exit_when_done else ExitCode.DONE
    if result == "stopped":
        return ExitCode.STOPPED
    if result == "source_ended":
        return ExitCode.SOURCE_ENDED
    return ExitCode.INTERNAL_ERROR


def loop_factory(name: str) -> Callable[[], asyncio.AbstractEventLoop]:
    if name == "uvloop":
        try:
            import uvloop
        except ImportError:
            raise ConfigError("daemon.loop = 'uvloop' but uvloop is not installed; install it or set loop = 'asyncio'") from None
        return uvloop.new_event_loop
    return asyncio.new_event_loop


# Called with the daemon before serve(): e.g. a real-time setup, a terminal panel
# (``daemon.status_hooks``) or a pre-arm check (``daemon.arm_checks``). Keep them quick.
SETUP_HOOKS: list[Callable[[Any], None]] = []


def run(config: Config, summary_path: Path | None = None, *, panel: Any = None) -> int:
    """Run the daemon until it ends; SIGINT/SIGTERM stop it in order, a second SIGINT forces
    exit (130). Returns the process exit code (:class:`ExitCode`).

    ``panel``: a :class:`vistad.panel.PanelService` (``vistad run`` on a terminal) shown while the
    daemon serves; the run then ends with :func:`vistad.operator.final_line`."""
    from vistad.loop.daemon import Daemon
    from vistad.loop.summary import summary_line
    from vistad.service import make_services, reload_signal_handler
    from vistad.twin.model import write_json_atomic

    interrupts = {"n": 0}
    box: dict[str, Any] = {}

    async def main() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        services = make_services(config)  # InputError (e.g. a token file others can read) stops here
        if panel is not None:
            services = [*services, panel]
        d = box["daemon"] = Daemon(config, clock=MonotonicClock(), services=services)
        for hook in SETUP_HOOKS:
            hook(d)

        def on_signal(signum: int) -> None:
            if signum == signal.SIGINT:
                interrupts["n"] += 1
                if interrupts["n"] >= 2:
                    log.error("forced_exit", signal="SIGINT")
                    sys.stderr.flush()
                    os._exit(130)
            d.stop(f"signal {signal.Signals(signum).name}")

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal, sig)
        loop.add_signal_handler(signal.SIGHUP, reload_signal_handler(services))
        try:
            return await d.serve()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                loop.remove_signal_handler(sig)

    with asyncio.Runner(loop_factory=loop_factory(config.daemon.loop)) as runner:
        summary = runner.run(main())
    path = summary_path or (config.resolve(config.daemon.summary) if config.daemon.summary else None)
    if path is not None:
        write_json_atomic(path, summary)
    if panel is not None:
        from vistad.operator import final_line

        panel.close()
        print(final_line(summary), file=sys.stderr)
    else:
        print(summary_line(summary), file=sys.stderr)
    code = int(exit_code(summary, exit_when_done=config.daemon.exit_when_done))
    d = box.get("daemon")
    stuck = d.pipeline.stuck_calls() if d is not None and d.pipeline is not None else 0
    if stuck:
        # a stage call that never returned (a C call, a socket without timeout) holds a pool
        # thread that the interpreter would join at exit, for ever: the arm is held and
        # everything is closed and written, so leave without waiting for it
        log.warning("abandoning_stuck_threads", count=stuck)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    return code
