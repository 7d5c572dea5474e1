"""FRI reply latency under a perception load, beside a bare UDP echo on the same uvloop.

Goals (issue #11, on a quiet machine): at a 1 ms period with the 30 fps perception stand-in,
goals missed <= 0.5 % and receive -> send p50 <= 0.1 ms, p99 <= 0.3 ms; at 5 ms missed <= 0.1 %;
both FRI versions. The script prints one compact table row per version x period with PASS/FAIL.

Two processes:

* **peer** (the robot controller's stand-in, its own process so its timing is not disturbed by
  vistad's): every send period it sends one FRI monitoring message to vistad's ``fri`` output
  and, half a period later, one datagram of the same size to a bare echo protocol; it measures
  request-send -> reply-receive for both with ``time.perf_counter`` and counts a FRI cycle as
  *missed* when its reply has not arrived before the next message goes out. It walks the
  session MONITORING_WAIT -> READY -> COMMANDING_WAIT -> COMMANDING_ACTIVE and applies the
  joint commands, so vistad runs its full path (decode, interpolator, IK, encode, telemetry).
* **vistad side**: uvloop; the ``fri`` output plugin (measuring receive -> send itself) driven
  back and forth between two targets 40 mm apart; the bare echo; and a 30 fps perception
  stand-in on 1024x1024 frames (GaussianBlur + threshold + connectedComponentsWithStats) in a
  ``ThreadPoolExecutor(1)``, as the daemon runs its detector.

Each configuration (send period x ``sys.setswitchinterval``) runs ``--duration`` seconds.

How perception is kept from delaying replies: the reply is computed and sent synchronously
inside ``datagram_received`` (no await, ~0.3 ms of decode + interpolator + IK + encode); the
detector runs on a worker thread, and OpenCV releases the GIL inside GaussianBlur/threshold/
connectedComponents, so the loop thread only waits for the GIL while the worker runs Python
bytecode (at most one switch interval); ``cv2.setNumThreads(1)`` keeps OpenCV from occupying
every core. ``sys.setswitchinterval`` (the daemon's ``switch_interval_ms``) bounds that wait.

    .venv/bin/python bench/fri_latency.py [--duration 30] [--periods 1,5] [--versions 1.15,2.7]
        [--switch-ms default] [--no-perception] [--executor thread|process]
        [--fifo-priority N] [--loop-cpus 3] [--gc-freeze] [--json OUT.json]

The full measurements (quiet machine): ``--duration 30`` and the 10-minute 1 ms run
``--duration 600 --periods 1``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import os
import select
import socket
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from vistad.bus import Bus  # noqa: E402
from vistad.io.fri import codec  # noqa: E402
from vistad.io.fri.messages import (  # noqa: E402
    MONITOR_MESSAGE_ID,
    ClientCommandMode,
    ConnectionInfo,
    ConnectionQuality,
    Header,
    IpoData,
    MonitorData,
    MonitoringMessage,
    OverlayType,
    SessionState,
)

LOCAL = "127.0.0.1"
Q0 = tuple(float(x) for x in np.radians([0.0, 30.0, 0.0, -90.0, 0.0, 60.0, 0.0]))


class PerfClock:
    """A Clock on time.perf_counter: uvloop's loop.time() has 1 ms resolution (libuv uv_now),
    too coarse for sub-millisecond reply latencies."""

    def now(self) -> float:
        return time.perf_counter()

    async def sleep(self, delay_s: float) -> None:
        await asyncio.sleep(max(0.0, delay_s))

    async def sleep_until(self, deadline_s: float) -> None:
        await asyncio.sleep(max(0.0, deadline_s - time.perf_counter()))


# -------------------------------------------------------------------------------------------
# the peer process


def _state_for(cycle: int) -> SessionState:
    if cycle < 50:
        return SessionState.MONITORING_WAIT
    if cycle < 100:
        return SessionState.MONITORING_READY
    if cycle < 110:
        return SessionState.COMMANDING_WAIT
    return SessionState.COMMANDING_ACTIVE


def peer_main(version: str, period_ms: int, duration_s: float, fri_addr, echo_addr, conn) -> None:
    period = period_ms / 1000.0
    fri = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fri.bind((LOCAL, 0))
    echo = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    echo.bind((LOCAL, 0))
    for s in (fri, echo):
        s.setblocking(False)
    setpoint = Q0
    sent_fri: dict[int, float] = {}
    sent_echo: dict[int, float] = {}
    lat_fri: list[float] = []
    lat_echo: list[float] = []
    missed = late = echo_lost = 0
    last_client_seq = 0
    answered_seq = 0
    seq = 0
    t0 = time.perf_counter()
    t_next = t0
    cycle = 0
    active_cycles = 0

    def drain(until: float) -> None:
        nonlocal setpoint, last_client_seq, answered_seq, late
        while True:
            now = time.perf_counter()
            timeout = until - now
            if timeout <= 0:
                timeout = 0.0
            r, _, _ = select.select([fri, echo], [], [], timeout)
            if not r:
                if timeout == 0.0:
                    return
                continue
            for s in r:
                try:
                    data, _ = s.recvfrom(2048)
                except BlockingIOError:
                    continue
                t_rx = time.perf_counter()
                if s is fri:
                    try:
                        m = codec.decode_command(data, version)
                    except codec.DecodeError:
                        continue
                    t_s = sent_fri.pop(m.header.reflected_sequence_counter, None)
                    if t_s is None:
                        continue
                    lat_fri.append(t_rx - t_s)
                    if m.header.reflected_sequence_counter == seq:
                        answered_seq = seq
                    else:
                        late += 1
                    last_client_seq = m.header.sequence_counter
                    if m.command_data is not None and m.command_data.joint_position is not None \
                            and _state_for(cycle) == SessionState.COMMANDING_ACTIVE:
                        setpoint = m.command_data.joint_position
                else:
                    k = int.from_bytes(data[:4], "little")
                    t_s = sent_echo.pop(k, None)
                    if t_s is not None:
                        lat_echo.append(t_rx - t_s)

    while t_next - t0 < duration_s:
        # FRI message at t_next
        now = time.perf_counter()
        if now < t_next:
            drain(t_next)
        if seq and answered_seq != seq:
            missed += 1
        seq += 1
        st = _state_for(cycle)
        commanding = st in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
        msg = MonitoringMessage(
            header=Header(MONITOR_MESSAGE_ID, seq, last_client_seq),
            monitor_data=MonitorData(measured_joint_position=setpoint, measured_torque=(0.0,) * 7,
                                     commanded_joint_position=setpoint if version == "1.15" else None,
                                     external_torque=(0.0,) * 7),
            connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, period_ms, 1),
            ipo_data=IpoData(joint_position=setpoint if commanding else None,
                             client_command_mode=ClientCommandMode.JOINT_POSITION, overlay_type=OverlayType.JOINT))
        data = codec.encode_monitoring(msg, version)
        sent_fri[seq] = time.perf_counter()
        fri.sendto(data, fri_addr)
        if st == SessionState.COMMANDING_ACTIVE:
            active_cycles += 1
        # echo ping half a period later, same size
        drain(t_next + 0.5 * period)
        sent_echo[seq] = time.perf_counter()
        echo.sendto(seq.to_bytes(4, "little") + b"\x00" * (len(data) - 4), echo_addr)
        if seq - 50 in sent_echo:
            del sent_echo[seq - 50]
            echo_lost += 1
        for k in [k for k in sent_fri if k < seq - 50]:
            del sent_fri[k]
        cycle += 1
        t_next += period
        if time.perf_counter() > t_next + period:  # the peer itself fell behind: resync
            t_next = time.perf_counter()
    drain(time.perf_counter() + 0.05)
    conn.send({"lat_fri": lat_fri, "lat_echo": lat_echo, "missed": missed, "late": late, "sent": seq,
               "active_cycles": active_cycles, "echo_lost": echo_lost, "addr": fri.getsockname()})
    conn.close()


# -------------------------------------------------------------------------------------------
# the vistad side


class Echo(asyncio.DatagramProtocol):
    def connection_made(self, transport) -> None:
        self.transport = transport

    def datagram_received(self, data, addr) -> None:
        self.transport.sendto(data, addr)


EXECUTOR_KIND = "thread"


def _perception_job(frame: np.ndarray) -> int:
    import cv2

    blur = cv2.GaussianBlur(frame, (0, 0), 3.0)
    _, mask = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    return int(n)


async def _perception(executor, fps: float, size: int, stats: dict) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(90, 200, (size, size), dtype=np.uint8) for _ in range(4)]
    for f in frames:
        f[400:420, 500:540] = 20   # a dark blob
    loop = asyncio.get_running_loop()
    period = 1.0 / fps
    t_next = time.perf_counter()
    i = 0
    while True:
        t = time.perf_counter()
        await loop.run_in_executor(executor, _perception_job, frames[i % len(frames)])
        stats["frames"] += 1
        stats["busy_s"] += time.perf_counter() - t
        i += 1
        t_next += period
        await asyncio.sleep(max(0.0, t_next - time.perf_counter()))


async def _mover(out) -> None:
    """Back and forth between two targets 40 mm apart: the IK works every cycle."""
    from vistad.types import MagnetCommand, Sense

    k = 0
    while True:
        await asyncio.sleep(0.05)
        tel = out.ctx.bus.latest("arm")
        if out.ready() and tel is not None and not tel.moving:
            k += 1
            x = 20.0 if k % 2 else -20.0
            out.submit(MagnetCommand(seq=k, t_issued=0.0, frame_seq=0, milestone=0, position_mm=(x, 0.0, 0.0),
                                     spin_axis=(0.0, 0.0, 1.0), field_axis=(1.0, 0.0, 0.0), sense=Sense.FORWARD,
                                     frequency_hz=5.0, rotating=True))


async def run_config(version: str, period_ms: int, duration_s: float, perception: bool, fps: float, size: int) -> dict:
    from vistad.plugins.outputs.fri import FriOutput
    from vistad.protocols import PluginContext

    faults: list = []
    ctx = PluginContext(clock=PerfClock(), bus=Bus(), report_fault=faults.append,
                        settings={"realtime": REALTIME} if REALTIME is not None else {})
    out = FriOutput(FriOutput.Options(version=version, controller_host=LOCAL, controller_port=0, local_host=LOCAL,
                                      local_port=0, timeout_s=1.0, close_grace_s=0.0, send_period_ms=period_ms), ctx)
    await out.start()
    loop = asyncio.get_running_loop()
    echo_tr, _ = await loop.create_datagram_endpoint(Echo, local_addr=(LOCAL, 0))
    parent, child = mp.get_context("spawn").Pipe(duplex=False)
    peer = mp.get_context("spawn").Process(
        target=peer_main, args=(version, period_ms, duration_s, out.client.local_address,
                                echo_tr.get_extra_info("sockname")[:2], child), daemon=True)
    if EXECUTOR_KIND == "process":  # the daemon's detector_executor = "process"
        from concurrent.futures import ProcessPoolExecutor

        executor = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
    else:
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception")
    pstats = {"frames": 0, "busy_s": 0.0}
    tasks = [loop.create_task(_mover(out))]
    if perception:
        tasks.append(loop.create_task(_perception(executor, fps, size, pstats)))
    t_start = time.perf_counter()
    peer.start()
    result = await loop.run_in_executor(None, parent.recv)
    elapsed = time.perf_counter() - t_start
    for t in tasks:
        t.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    executor.shutdown(wait=True)
    peer.join(5)
    client_lat = np.fromiter(out.client.latencies_s, dtype=float)
    st = out.stats()
    await out.close()
    echo_tr.close()
    return {"peer": result, "client_lat": client_lat, "faults": [f.reason for f in faults], "stats": st,
            "perception_fps": pstats["frames"] / elapsed, "perception_ms": 1e3 * pstats["busy_s"] / max(1, pstats["frames"])}


def _pct(a: np.ndarray) -> dict[str, float]:
    if a.size == 0:
        return {"p50": float("nan"), "p99": float("nan"), "p99.9": float("nan"), "max": float("nan")}
    ms = a * 1e3
    return {"p50": float(np.percentile(ms, 50)), "p99": float(np.percentile(ms, 99)),
            "p99.9": float(np.percentile(ms, 99.9)), "max": float(ms.max())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per configuration (default 30)")
    ap.add_argument("--periods", default="1,5", help="send periods in ms (default 1,5)")
    ap.add_argument("--switch-ms", default="default", help="sys.setswitchinterval values in ms, 'default' = 5")
    ap.add_argument("--versions", default="1.15,2.7", help="FRI versions (default 1.15,2.7)")
    ap.add_argument("--fifo-priority", type=int, default=0, help="run the loop thread SCHED_FIFO at this priority ([realtime])")
    ap.add_argument("--loop-cpus", default="", help="pin the loop thread to these CPUs, e.g. 3 ([realtime])")
    ap.add_argument("--gc-freeze", action="store_true", help="gc.freeze() at start ([realtime] gc_freeze)")
    ap.add_argument("--no-perception", action="store_true")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--json", default=None, help="also write the numbers here")
    ap.add_argument("--executor", choices=("thread", "process"), default="thread", help="where perception runs (the daemon's detector_executor)")
    args = ap.parse_args()
    global EXECUTOR_KIND
    EXECUTOR_KIND = args.executor

    import logging

    import cv2
    import structlog
    import uvloop

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    cv2.setNumThreads(1)   # perception gets one worker thread, not every core
    default_switch = sys.getswitchinterval()
    global REALTIME
    from vistad.rt import RealtimeOptions

    REALTIME = RealtimeOptions(fifo_priority=args.fifo_priority, gc_freeze=args.gc_freeze,
                               loop_cpus=tuple(int(c) for c in args.loop_cpus.split(",") if c.strip()))
    rows = []
    for version in args.versions.split(","):
        for period in (int(p) for p in args.periods.split(",")):
            for sw in args.switch_ms.split(","):
                interval = default_switch if sw == "default" else float(sw) / 1000.0
                sys.setswitchinterval(interval)
                rows.append(_row(version, period, interval, uvloop.run(
                    run_config(version, period, args.duration, not args.no_perception, args.fps, args.size))))
    sys.setswitchinterval(default_switch)
    _print_table(rows, args)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=2)
    return 0


REALTIME = None
GOALS = {1: {"missed_pct": 0.5, "p50_ms": 0.1, "p99_ms": 0.3}, 5: {"missed_pct": 0.1}}


def _row(version: str, period: int, interval: float, r: dict) -> dict:
    peer = r["peer"]
    fri = _pct(np.asarray(peer["lat_fri"]))
    echo = _pct(np.asarray(peer["lat_echo"]))
    c = _pct(r["client_lat"])
    missed_pct = 100.0 * peer["missed"] / max(1, peer["sent"])
    goal = GOALS.get(period, {})
    ok = (missed_pct <= goal.get("missed_pct", 100.0) and c["p50"] <= goal.get("p50_ms", 1e9)
          and c["p99"] <= goal.get("p99_ms", 1e9))
    return {
        "version": version, "period_ms": period, "switch_ms": interval * 1e3, "cycles": peer["sent"],
        "active_cycles": peer["active_cycles"], "missed": peer["missed"], "missed_pct": missed_pct,
        "late": peer["late"], "fri_ms": fri, "echo_ms": echo, "echo_lost": peer["echo_lost"],
        "client_rx_to_tx_ms": c, "perception_fps": r["perception_fps"], "perception_ms": r["perception_ms"],
        "faults": sorted(set(r["faults"])), "movements": r["stats"]["movements_completed"],
        "plan_underruns": r["stats"]["plan_underruns"], "goal": goal, "pass": ok if goal else None,
    }


def _print_table(rows: list, args) -> None:
    perc = "off" if args.no_perception else f"{args.fps:.0f} fps {args.size}x{args.size} ({args.executor})"
    print(f"FRI reply latency, {args.duration:.0f} s per row, perception {perc}; times in ms")
    print(f"{'ver':>4} {'period':>6} {'cycles':>7} {'missed':>7} {'%':>6} | {'rx>tx p50':>9} {'p99':>6} {'max':>6} | "
          f"{'peer p50':>8} {'p99':>6} | {'echo p50':>8} {'p99':>6} | {'moves':>5} {'fps':>4} | goal")
    for r in rows:
        c, f, e = r["client_rx_to_tx_ms"], r["fri_ms"], r["echo_ms"]
        g = r["goal"]
        goal = ("" if not g else ("PASS " if r["pass"] else "FAIL ") + ", ".join(
            f"{k.replace('_pct', ' %').replace('_ms', '')}<={v}" for k, v in g.items()))
        print(f"{r['version']:>4} {r['period_ms']:>6} {r['cycles']:>7} {r['missed']:>7} {r['missed_pct']:>6.2f} | "
              f"{c['p50']:>9.3f} {c['p99']:>6.3f} {c['max']:>6.2f} | {f['p50']:>8.3f} {f['p99']:>6.3f} | "
              f"{e['p50']:>8.3f} {e['p99']:>6.3f} | {r['movements']:>5} {r['perception_fps']:>4.1f} | {goal}"
              + (f"  faults: {','.join(r['faults'])}" if r["faults"] else ""))


if __name__ == "__main__":
    raise SystemExit(main())
