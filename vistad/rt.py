"""Real-time deployment of the event loop: lock the memory, pin the loop thread, SCHED_FIFO.

The FRI client answers the robot controller every 1-10 ms from the event loop thread. On a
loaded PC the scheduler, page faults and other processes add milliseconds; a real-time
controller (KUKA's own ROS 2 drivers do the same: rt priority, mlockall, core pinning) avoids
them with three optional measures, all off by default and configured in the ``[realtime]`` table:

* ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the process is ever
  swapped out or faulted in lazily during a cycle. Needs ``LimitMEMLOCK=infinity`` (systemd)
  or CAP_IPC_LOCK.
* ``loop_cpus``: the CPUs the loop thread may run on (an isolated core, e.g. with
  ``isolcpus=`` or the unit's ``CPUAffinity=`` keeping everything else off it). Threads and
  processes started later FROM the loop thread inherit the mask, so start workers first or
  give them their own CPUs (the unit's CPUAffinity= covers the whole service).
* ``gc_freeze``: ``gc.freeze()`` once everything is loaded, so the cyclic garbage collector
  never walks the hundreds of thousands of long-lived objects of numpy, OpenCV and the plugins
  again (a full collection of such a heap takes tens of milliseconds, tens of 1 ms cycles);
  collections of the young objects a cycle allocates stay short.
* ``fifo_priority``: SCHED_FIFO at this priority (1-99) for the loop thread, with
  SCHED_RESET_ON_FORK so that threads and processes it starts later (executors, the detector
  worker) run at the normal policy and cannot starve the loop. Needs ``LimitRTPRIO=`` at least
  that priority (systemd) or CAP_SYS_NICE.

:func:`apply` does what is asked or refuses with one :class:`~vistad.errors.ConfigError` line
that names the key, what the system said and how to allow it; it never half-applies silently.
Use it when the FRI period is 1-2 ms, or whenever the PC runs anything else (a GPU detector, a
desktop); at 5-10 ms on a quiet PC it is not needed. See docs/realtime.md.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import os
from dataclasses import dataclass, field

import structlog

from vistad.errors import ConfigError

log = structlog.get_logger(__name__)

_MCL_CURRENT = 1   # <sys/mman.h> on Linux (all architectures vistad runs on)
_MCL_FUTURE = 2


@dataclass(frozen=True)
class RealtimeOptions:
    """The ``[realtime]`` table."""

    lock_memory: bool = field(default=False, metadata={"help": "mlockall the process (needs LimitMEMLOCK=infinity or CAP_IPC_LOCK)"})
    loop_cpus: tuple[int, ...] = field(default=(), metadata={"help": "CPUs for the event-loop thread, e.g. [3]; empty = leave as is"})
    fifo_priority: int = field(default=0, metadata={"min": 0, "max": 99, "help": "SCHED_FIFO priority of the event-loop thread, 1-99; 0 = normal scheduling (needs LimitRTPRIO or CAP_SYS_NICE)"})
    gc_freeze: bool = field(default=False, metadata={"help": "gc.freeze() at start: the garbage collector never walks the long-lived heap again"})

    @property
    def enabled(self) -> bool:
        return self.lock_memory or bool(self.loop_cpus) or self.fifo_priority > 0 or self.gc_freeze


def apply(options: RealtimeOptions | None, where: str = "[realtime]") -> list[str]:
    """Apply ``options`` to the process and the CALLING thread (call it on the loop thread).

    Returns what was done (for the log); raises :class:`ConfigError` naming ``where KEY`` (e.g.
    ``/etc/vistad/vistad.toml: [realtime] fifo_priority``) when the system does not allow one. ``None`` or all-off options do nothing.
    """
    if options is None or not options.enabled:
        return []
    done: list[str] = []
    if options.loop_cpus:
        cpus = set(int(c) for c in options.loop_cpus)
        if not hasattr(os, "sched_setaffinity"):
            raise ConfigError(f"{where} loop_cpus = {sorted(cpus)}: CPU pinning is not supported on this system; remove the key")
        allowed = os.sched_getaffinity(0)
        if not cpus <= allowed:
            raise ConfigError(f"{where} loop_cpus = {sorted(cpus)}: CPU {sorted(cpus - allowed)[0]} is not available "
                              f"to this process (allowed: {sorted(allowed)}); check the unit's CPUAffinity=")
        try:
            os.sched_setaffinity(0, cpus)   # pid 0 = the calling thread on Linux
        except OSError as e:
            raise ConfigError(f"{where} loop_cpus = {sorted(cpus)}: pinning refused ({e.strerror}); remove the key") from None
        done.append(f"loop thread pinned to CPUs {sorted(cpus)}")
    if options.fifo_priority > 0:
        p = int(options.fifo_priority)
        if not hasattr(os, "sched_setscheduler"):
            raise ConfigError(f"{where} fifo_priority = {p}: SCHED_FIFO is not supported on this system; set it to 0")
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(p))
        except OSError as e:
            raise ConfigError(f"{where} fifo_priority = {p}: SCHED_FIFO refused ({e.strerror}); give the service "
                              f"LimitRTPRIO={p} (systemd) or CAP_SYS_NICE, or set fifo_priority = 0") from None
        done.append(f"loop thread SCHED_FIFO priority {p}")
    if options.lock_memory:
        err = _mlockall()
        if err:
            raise ConfigError(f"{where} lock_memory = true: mlockall refused ({os.strerror(err)}); give the service "
                              f"LimitMEMLOCK=infinity (systemd) or CAP_IPC_LOCK, or set lock_memory = false")
        done.append("memory locked (mlockall current+future)")
    if options.gc_freeze:
        gc.collect()
        gc.freeze()
        done.append(f"garbage collector frozen ({gc.get_freeze_count()} objects)")
    log.info("realtime_applied", what=done)
    return done


def _mlockall() -> int:
    """0 on success, else the errno."""
    name = ctypes.util.find_library("c")
    if name is None:
        return 38  # ENOSYS
    libc = ctypes.CDLL(name, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return ctypes.get_errno() or 1
    return 0


def current() -> dict[str, object]:
    """What the calling thread runs with now (for the status and the tests)."""
    out: dict[str, object] = {}
    if hasattr(os, "sched_getscheduler"):
        pol = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        out["policy"] = {getattr(os, "SCHED_OTHER", 0): "other", getattr(os, "SCHED_FIFO", 1): "fifo",
                         getattr(os, "SCHED_RR", 2): "rr"}.get(pol, str(pol))
        out["priority"] = os.sched_getparam(0).sched_priority
    if hasattr(os, "sched_getaffinity"):
        out["cpus"] = sorted(os.sched_getaffinity(0))
    return out


__all__ = ["RealtimeOptions", "apply", "current"]
