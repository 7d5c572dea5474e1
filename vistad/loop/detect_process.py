"""Detection in a separate process, so that perception never holds the daemon's GIL.

Python threads share one interpreter lock: a detector thread that spends milliseconds in Python
code delays the FRI reply on the loop thread by up to the switch interval. With
``daemon.detector_executor = "process"`` the daemon runs the detector in one worker process
(spawned, not forked: the parent runs threads and an event loop) built from the same plugin
class and options, with the parts of the plugin context a detector may read (twin, projection,
ROI, config path). Frames cross as pickled arrays (about 1 MB each, well under a millisecond);
the localizer's search hint is computed on the loop and sent with the frame.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from pathlib import Path
from typing import Any

_DETECTOR: Any = None


def _init(cls: type, options: Any, twin: Any, projection: Any, roi_px: Any, config_path: Path | None, settings: dict[str, Any]) -> None:
    global _DETECTOR
    from vistad.bus import Bus
    from vistad.clock import MonotonicClock
    from vistad.protocols import PluginContext

    ctx = PluginContext(clock=MonotonicClock(), bus=Bus(), report_fault=lambda f: None, twin=twin, projection=projection,
                        roi_px=roi_px, config_path=config_path, settings=settings)
    _DETECTOR = cls(options, ctx)  # detectors warm up in __init__ (yolo runs one inference there)


def detect(image: Any, hint: Any, directive: Any = None) -> Any:
    """Runs in the worker: the detector's own ``detect``; ``directive`` is an injected fault
    (simulated bench only, :mod:`vistad.faults`) applied here, inside the worker."""
    if directive is not None:
        from vistad.faults.inject import apply_in_worker

        return apply_in_worker(directive, _DETECTOR.detect, image, hint)
    return _DETECTOR.detect(image, hint)


def stats() -> dict[str, Any]:
    """The worker's detector's ``stats()`` (its counters live in the worker, not in the daemon)."""
    from vistad.protocols import plugin_stats

    return plugin_stats(_DETECTOR, "detector")


def describe() -> dict[str, Any]:
    """Which process holds the detector, and which plugin with which options (a config check)."""
    import os

    return {"pid": os.getpid(), "plugin": _DETECTOR.name, "options": _DETECTOR.options}


def ping() -> None:
    """A no-op round trip: the worker is up (the detector was built, and warmed up, in its initializer)."""
    return None


def make_executor(cls: type, options: Any, ctx: Any) -> concurrent.futures.ProcessPoolExecutor:
    """One worker process holding its own instance of the detector."""
    return concurrent.futures.ProcessPoolExecutor(
        max_workers=1,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=_init,
        initargs=(cls, options, ctx.twin, ctx.projection, ctx.roi_px, ctx.config_path, {}),
    )


def kill_workers(executor: concurrent.futures.Executor) -> list[int]:
    """SIGKILL the executor's worker processes (a stuck worker cannot be interrupted any other
    way); returns their pids. The pool is broken afterwards: make a new one."""
    # ProcessPoolExecutor keeps its workers in ``_processes`` (pid -> Process); no public API
    procs = dict(getattr(executor, "_processes", None) or {})
    for p in procs.values():
        try:
            p.kill()
        except Exception:  # already gone
            pass
    return list(procs)
