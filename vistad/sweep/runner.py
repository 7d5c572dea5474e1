"""One sweep run: a base config plus dotted-key overrides and a seed, run on the simulated bench
in virtual time through the same daemon as ``vistad run``, returning its summary.

The daemon is reached through one narrow entry, :func:`run_bench_virtual` (config -> summary
dict), so that a redesign of ``vistad.loop`` only needs this function re-pointed.

What differs from ``vistad run`` and why (everything else is the config as written):
* the event loop is a virtual-time loop (looptime): a minute of navigation takes seconds and the
  timeline depends on the seed, not on this machine's load;
* the detector runs inline on the loop (an inline executor, no render thread) for the same reason,
  and the C-arm's look-ahead helper thread is off (``source.sim.render_ahead``, unless the spec
  sets it): it only helps a run that has a free core, and a sweep has none;
* the FRI link and the controller emulator use free UDP ports on loopback, so that runs in
  parallel never share a port;
* the recording output (a per-frame JSONL sink; it changes no decision and no summary scalar) is
  left out unless the sweep keeps recordings, then it writes ``RESULTS/recordings/<run key>.jsonl``.
  It is ~10 % of a bench run's time, and a sweep keeps summaries.
"""

from __future__ import annotations

import copy
import os
import platform
import socket
import time
import traceback
from pathlib import Path
from typing import Any

from vistad import __version__
from vistad.errors import InputError
from vistad.sweep.spec import Scalar

# looptime's default (42) spins the loop 42 times before every jump of virtual time. A bench run
# has ~23,000 jumps (the FRI link's 10 ms cycle), so that is ~0.8 M empty loop iterations, a
# third of a run's wall time. Results with the smaller count are identical (tests/sweep).
NOOP_CYCLES = 1

# The daemon's event-loop lag monitor is not started on a virtual-time loop (session 6: every
# lag there is 0 by construction, and at its 5 ms default it was a third of a bench run's loop
# iterations); the summary's loop_lag_ms / timer_lag_ms are then null (not measured). Before,
# its timers also changed how asyncio's timer heap broke ties between callbacks due at the same
# virtual instant (a run ending at daemon.max_run_s could count one FRI cycle more or less in
# its shutdown tail); without them a run's timeline no longer depends on the interval. A value
# here still sets the config key (for a real-time use of bench_raw); None keeps the config's.
LOOP_LAG_INTERVAL_MS: float | None = None


def free_udp_ports(n: int) -> list[int]:
    """``n`` distinct UDP ports on 127.0.0.1 that were free a moment ago."""
    socks, ports = [], []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
            ports.append(s.getsockname()[1])
    finally:
        for s in socks:
            s.close()
    return ports


def set_dotted(raw: dict[str, Any], key: str, value: Any, *, where: str) -> None:
    """``raw["a"]["b"]["c"] = value`` for ``key = "a.b.c"``; a non-table on the way is an error."""
    parts = key.split(".")
    node = raw
    for i, p in enumerate(parts[:-1]):
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise InputError(f"{where}: \"{key}\": '{'.'.join(parts[: i + 1])}' is {nxt!r} in the base config, not a table")
        node = nxt
    node[parts[-1]] = value


def has_table(raw: dict[str, Any], key: str) -> bool:
    """Whether the table that would hold dotted ``key`` is in the config (its last part need not be)."""
    node: Any = raw
    for p in key.split(".")[:-1]:
        if not isinstance(node, dict) or p not in node:
            return False
        node = node[p]
    return isinstance(node, dict)


def bench_raw(base: Path, overrides: dict[str, Scalar], seed: int, seed_keys: tuple[str, ...], *, seed_keys_explicit: bool = False,
              where: str = "sweep spec", recording: Path | None = None) -> dict[str, Any]:
    """The raw config of one run: the base TOML, then the overrides, the seed and the bench
    settings (free ports, virtual-time-friendly options; the recording output only when
    ``recording`` names its file)."""
    from vistad.config import read_toml

    raw = copy.deepcopy(read_toml(base))
    for key, value in overrides.items():
        if key == "base":
            continue
        set_dotted(raw, key, value, where=where)
    for key in seed_keys:
        # default seed keys go only where their table exists (a synthetic source has no seed)
        if seed_keys_explicit or has_table(raw, key):
            set_dotted(raw, key, seed, where=where)
    raw.setdefault("daemon", {})["loop"] = "asyncio"
    if LOOP_LAG_INTERVAL_MS and "deadline.loop_lag_interval_ms" not in overrides:
        deadline = raw.setdefault("deadline", {})
        if isinstance(deadline, dict):
            deadline["loop_lag_interval_ms"] = LOOP_LAG_INTERVAL_MS
    raw["daemon"]["exit_when_done"] = True
    raw["daemon"].pop("summary", None)
    out = raw.get("output", {})
    if isinstance(out, dict):
        use = out.get("use", [])
        use = [use] if isinstance(use, str) else list(use or [])
        if "fri" in use or "sim_robot" in use:
            client, controller = free_udp_ports(2)
            if "fri" in use:
                out.setdefault("fri", {}).update(local_port=client, controller_port=controller, local_host="127.0.0.1", controller_host="127.0.0.1")
            if "sim_robot" in use:
                out.setdefault("sim_robot", {}).update(bind_port=controller, client_port=client)
        if "recording" in use:
            if recording is None:
                use.remove("recording")
                out["use"] = use
                out.pop("recording", None)
            else:
                # a rerun of a failed run replaces its partial recording
                out.setdefault("recording", {}).update(path=str(recording), overwrite=True)
    src = raw.get("source", {})
    if isinstance(src, dict) and src.get("use") == "sim" and isinstance(src.get("sim"), dict | None):
        sim = src.setdefault("sim", {})
        sim["render_thread"] = False
        if "source.sim.render_ahead" not in overrides:
            # a sweep keeps every core busy with a run of its own: the look-ahead's helper thread
            # then has no free core and only fights its own run for the GIL (two runs at once on
            # 2 cores: ~10 % more wall each, ~4,000 voluntary context switches against ~20;
            # docs/sweep.md). The frames are the same either way (tests/sim_carm).
            sim["render_ahead"] = False
    return raw


def run_bench_virtual(config: Any) -> dict[str, Any]:
    """Run one validated :class:`vistad.config.Config` on a virtual-time loop to its end; return
    the summary dict that ``vistad run --summary`` writes. The one entry into the daemon."""
    import asyncio

    import looptime

    from vistad.loop.daemon import Daemon
    from vistad.executors import InlineExecutor

    # a plain selector loop whatever the process's policy (a Ray worker's may be another kind)
    loop = looptime.patch_event_loop(asyncio.SelectorEventLoop(), start=0.0, noop_cycles=NOOP_CYCLES)
    try:
        return loop.run_until_complete(Daemon(config, executor=InlineExecutor()).serve())
    finally:
        loop.close()


def execute(base: str, overrides: dict[str, Scalar], seed: int, seed_keys: tuple[str, ...], seed_keys_explicit: bool = False,
            recording: str | None = None) -> dict[str, Any]:
    """One run as a record: ``status`` "ok" with the summary, or "error" with the error; never raises
    (a sweep records a failed run, it never drops it). ``recording``: keep the per-frame
    recording in this file (None: no recording output)."""
    from vistad import logging as vlog
    from vistad.config import load_config

    t0 = time.time()
    w0 = time.perf_counter()
    c0 = time.process_time()
    rec: dict[str, Any] = {"status": "error", "error": None, "summary": None, "started_at": t0,
                           "host": platform.node(), "pid": os.getpid(), "vistad_version": __version__}
    try:
        vlog.configure("error", "json")
        raw = bench_raw(Path(base), overrides, seed, seed_keys, seed_keys_explicit=seed_keys_explicit,
                        recording=Path(recording) if recording else None)
        cfg = load_config(Path(base), raw=raw)
        rec["setup_s"] = round(time.perf_counter() - w0, 3)   # imports (first run of a process) + config
        rec["summary"] = run_bench_virtual(cfg)
        rec["status"] = "ok"
    except BaseException as e:  # noqa: BLE001 - a run's failure is data; KeyboardInterrupt included would be wrong:
        if isinstance(e, KeyboardInterrupt):
            raise
        tb = traceback.format_exception(type(e), e, e.__traceback__)
        rec["error"] = f"{type(e).__name__}: {e}".strip()
        rec["traceback"] = "".join(tb[-6:])[-4000:]
    rec["wall_s"] = round(time.perf_counter() - w0, 3)
    rec["cpu_s"] = round(time.process_time() - c0, 3)  # this process's CPU time: load-independent
    return rec


def execute_task(*args: Any, **kwargs: Any) -> dict[str, Any]:
    """:func:`execute` as a Ray task. A task holds one CPU (``num_cpus=1``), so OpenCV's thread
    pool is held to one thread in it: with its default (a thread per core) every run of a
    2-worker sweep on 2 cores also spread its full-frame image passes over both cores, and the
    workers fought over them (a bench run uses ~1.3 cores that way). Results do not depend on
    the thread count (bench/closed_loop.py --check with one thread)."""
    import cv2

    cv2.setNumThreads(1)
    return execute(*args, **kwargs)
