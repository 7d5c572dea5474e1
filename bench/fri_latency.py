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
  joint commands, so vistad runs its full path (decode, trajectory sample, encode; the planner
  and telemetry tasks on the same loop).

  **The stand-in models a hard real-time controller** (changed in this version; the "missed"
  definition is unchanged): it runs SCHED_FIFO (``--peer-fifo``, default 60; 0 = normal
  scheduling, the old stand-in), builds and encodes each message before its tick, sleeps in
  ``select`` until ``--peer-spin-us`` (default 100) before the tick and busy-waits the rest, so
  each datagram leaves on time; its own send lateness is a column ("peer late"). The old
  stand-in, at normal priority and sleeping up to the tick, sent late whenever the scheduler
  woke it late (a CFS wake-up behind the perception thread is milliseconds), and every late
  send shortened vistad's window for that cycle: misses that a KUKA controller would not cause.
  ``--peer-cpus`` pins it (default: the CPUs this script started with, never the loop's
  ``--loop-cpus``): with ``--loop-cpus 0 --peer-cpus 1`` the stand-in's wake-ups never preempt
  vistad's loop, as a controller on its own hardware cannot. The table header says what the
  stand-in ran with.
* **vistad side**: uvloop; the ``fri`` output plugin (measuring receive -> send itself) driven
  back and forth between two targets 40 mm apart; the bare echo; and a 30 fps perception
  stand-in on 1024x1024 frames (GaussianBlur + threshold + connectedComponentsWithStats) in a
  ``ThreadPoolExecutor(1)``, as the daemon runs its detector. The workers are started before
  ``[realtime]`` pins the loop thread (a thread started later from a pinned thread inherits its
  CPUs). The ``[realtime]`` options are the deployment's: ``--fifo-priority``, ``--loop-cpus``,
  ``--gc-freeze``, ``--lock-memory`` (docs/realtime.md).

Each configuration (send period x ``sys.setswitchinterval``) runs ``--duration`` seconds.

How perception is kept from delaying replies: the reply is computed and sent synchronously
inside ``datagram_received`` (no await: decode + one trajectory sample + encode; the IK runs
in the planner task, a knot per 10 ms); the detector runs on a worker thread, and OpenCV
releases the GIL inside GaussianBlur/threshold/connectedComponents, so the loop thread only
waits for the GIL while the worker runs Python bytecode (at most one switch interval);
``cv2.setNumThreads(1)`` keeps OpenCV from occupying every core. ``sys.setswitchinterval`` (the
daemon's ``switch_interval_ms``) bounds that wait.

    .venv/bin/python bench/fri_latency.py [--duration 30] [--periods 1,5] [--versions 1.15,2.7]
        [--switch-ms default] [--no-perception] [--executor thread|process]
        [--fifo-priority N] [--loop-cpus 0] [--gc-freeze] [--lock-memory]
        [--peer-fifo 60] [--peer-spin-us 100] [--peer-cpus 1] [--stages] [--json OUT.json]
    .venv/bin/python bench/fri_latency.py --profile-reply 3000 [--periods 1] [--cprofile]

``--stages`` adds the wall time of each step of the reply (decode, command, encode, sendto) and
of the loop's other FRI work (planner knot, telemetry). ``--profile-reply N`` runs the reply path
in-process instead (virtual clock, no sockets, the datagrams a real controller sends: robotInfo,
five JointValues, timestamp, ipoData) and prints the CPU time (``time.thread_time``) of each
step, which other processes on a loaded machine barely disturb.

The full measurements (quiet machine; the 1 kHz goal is measured with the deployment's
``[realtime]`` options, docs/realtime.md):

    .venv/bin/python bench/fri_latency.py --duration 30 --periods 1,5 --versions 1.15,2.7 \
        --fifo-priority 50 --gc-freeze --loop-cpus 0 --peer-cpus 1
    .venv/bin/python bench/fri_latency.py --duration 600 --periods 1 --versions 2.7 \
        --fifo-priority 50 --gc-freeze --loop-cpus 0 --peer-cpus 1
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


def _peer_realtime(fifo: int, cpus: tuple[int, ...]) -> str:
    """SCHED_FIFO (and CPUs) for the peer process (a real controller is a hard real-time system
    on its own hardware); what it got, in words."""
    where = ""
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            where = f", CPUs {list(cpus)}"
        except (OSError, AttributeError) as e:
            where = f", CPUs {list(cpus)} refused: {getattr(e, 'strerror', None) or e}"
    if fifo <= 0:
        return "normal scheduling" + where
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo))
    except (OSError, AttributeError) as e:
        return f"normal scheduling (SCHED_FIFO {fifo} refused: {getattr(e, 'strerror', None) or e})" + where
    return f"SCHED_FIFO {fifo}" + where


def _standin_monitoring(version: str, seq: int, reflected: int, st: SessionState, q, period_ms: int) -> bytes:
    """The stand-in's datagram: three JointValues (four in 1.15), connectionInfo, ipoData."""
    commanding = st in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
    msg = MonitoringMessage(
        header=Header(MONITOR_MESSAGE_ID, seq, reflected),
        monitor_data=MonitorData(measured_joint_position=q, measured_torque=(0.0,) * 7,
                                 commanded_joint_position=q if version == "1.15" else None,
                                 external_torque=(0.0,) * 7),
        connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, period_ms, 1),
        ipo_data=IpoData(joint_position=q if commanding else None,
                         client_command_mode=ClientCommandMode.JOINT_POSITION, overlay_type=OverlayType.JOINT))
    return codec.encode_monitoring(msg, version)


def peer_main(version: str, period_ms: int, duration_s: float, fri_addr, echo_addr, conn,
              fifo: int = 0, spin_s: float = 0.0, cpus: tuple[int, ...] = ()) -> None:
    sched = _peer_realtime(fifo, cpus)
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
    send_late: list[float] = []   # the peer's own lateness: actual send - scheduled send (s)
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
        # the next FRI message is built and encoded BEFORE its send time (a controller's message
        # is ready at its tick), from the last command received so far
        st = _state_for(cycle)
        data = _standin_monitoring(version, seq + 1, last_client_seq, st, setpoint, period_ms)
        # FRI message at t_next: sleep in select until spin_s before it, then poll (busy-wait)
        # the last spin_s so the datagram leaves on time, as a hard real-time controller sends
        if time.perf_counter() < t_next - spin_s:
            drain(t_next - spin_s)
        while time.perf_counter() < t_next:
            drain(0.0)
        # missed: the reply to the previous message has not arrived before this one goes out
        if seq and answered_seq != seq:
            missed += 1
        seq += 1
        t_send = time.perf_counter()
        sent_fri[seq] = t_send
        fri.sendto(data, fri_addr)
        send_late.append(t_send - t_next)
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
               "active_cycles": active_cycles, "echo_lost": echo_lost, "addr": fri.getsockname(),
               "send_late": send_late, "sched": sched})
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


class _Timed:
    """A callable that records the duration (perf_counter, s) of every call of ``fn`` in ``sink``."""

    def __init__(self, fn, sink: list) -> None:
        self.fn = fn
        self.sink = sink

    def __call__(self, *a, **k):
        t = time.perf_counter()
        try:
            return self.fn(*a, **k)
        finally:
            self.sink.append(time.perf_counter() - t)


class _CpuTimed(_Timed):
    """:class:`_Timed` in CPU time of the calling thread (``time.thread_time``)."""

    def __call__(self, *a, **k):
        t = time.thread_time()
        try:
            return self.fn(*a, **k)
        finally:
            self.sink.append(time.thread_time() - t)


class _Proxy:
    """``obj`` with its method ``name`` timed (for objects with __slots__ and C types)."""

    def __init__(self, obj, name: str, sink: list, timer: type = _Timed) -> None:
        self._obj = obj
        setattr(self, name, timer(getattr(obj, name), sink))

    def __getattr__(self, k):
        return getattr(self._obj, k)


STAGES = ("handler", "decode", "command_data", "app.command", "encode", "sendto", "on_cycle", "plan_knot", "telemetry")


def _instrument(out) -> dict[str, list]:
    """--stages: time each step of the reply (and the loop's other FRI work) per call."""
    c = out.client
    st: dict[str, list] = {k: [] for k in STAGES}
    c.datagram_received = _Timed(c.datagram_received, st["handler"])   # the protocol calls the attribute
    c._decoder = _Proxy(c._decoder, "decode", st["decode"])
    c._command_data = _Timed(c._command_data, st["command_data"])
    out.command = _Timed(out.command, st["app.command"])
    c._encoder = _Proxy(c._encoder, "encode", st["encode"])
    c._transport = _Proxy(c._transport, "sendto", st["sendto"])
    out.on_cycle = _Timed(out.on_cycle, st["on_cycle"])
    out._plan_guarded = _Timed(out._plan_guarded, st["plan_knot"])
    out._publish_telemetry = _Timed(out._publish_telemetry, st["telemetry"])
    return st


async def run_config(version: str, period_ms: int, duration_s: float, perception: bool, fps: float, size: int) -> dict:
    from vistad.plugins.outputs.fri import FriOutput
    from vistad.protocols import PluginContext

    faults: list = []
    ctx = PluginContext(clock=PerfClock(), bus=Bus(), report_fault=faults.append,
                        settings={"realtime": REALTIME} if REALTIME is not None else {})
    out = FriOutput(FriOutput.Options(version=version, controller_host=LOCAL, controller_port=0, local_host=LOCAL,
                                      local_port=0, timeout_s=1.0, close_grace_s=0.0, send_period_ms=period_ms), ctx)
    loop = asyncio.get_running_loop()
    if EXECUTOR_KIND == "process":  # the daemon's detector_executor = "process"
        from concurrent.futures import ProcessPoolExecutor

        executor = ProcessPoolExecutor(max_workers=1, mp_context=mp.get_context("spawn"))
    else:
        executor = ThreadPoolExecutor(max_workers=1, thread_name_prefix="perception")
    # the workers exist BEFORE [realtime] pins the loop thread (what the daemon does too): a thread
    # or process started later from a pinned thread inherits its CPUs (docs/realtime.md)
    await loop.run_in_executor(executor, int)
    await loop.run_in_executor(None, int)
    await out.start()
    stages = _instrument(out) if STAGES_ON else None
    echo_tr, _ = await loop.create_datagram_endpoint(Echo, local_addr=(LOCAL, 0))
    parent, child = mp.get_context("spawn").Pipe(duplex=False)
    peer = mp.get_context("spawn").Process(
        target=peer_main, args=(version, period_ms, duration_s, out.client.local_address,
                                echo_tr.get_extra_info("sockname")[:2], child,
                                PEER_FIFO, PEER_SPIN_S, PEER_CPUS), daemon=True)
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
    return {"peer": result, "client_lat": client_lat, "faults": [f.reason for f in faults], "stats": st, "stages": stages,
            "perception_fps": pstats["frames"] / elapsed, "perception_ms": 1e3 * pstats["busy_s"] / max(1, pstats["frames"])}


class _StepClock:
    """--profile-reply: virtual time, one send period per datagram (so the client's rate check
    sees the configured period), sleeps only yield to the loop."""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    async def sleep(self, delay_s: float) -> None:
        await asyncio.sleep(0)

    async def sleep_until(self, deadline_s: float) -> None:
        await asyncio.sleep(0)


class _SinkTransport:
    def __init__(self) -> None:
        self.last = b""

    def sendto(self, data, addr) -> None:
        self.last = data

    def get_extra_info(self, key):
        return (LOCAL, 0)

    def close(self) -> None:
        pass


def _full_monitoring(version: str, seq: int, st: SessionState, q, period_ms: int, t_s: float) -> bytes:
    """What a real controller sends every cycle (robotInfo, five JointValues, timestamp, ipoData)."""
    from vistad.io.fri.messages import ControlMode, DriveState, OperationMode, RobotInfo, SafetyState, TimeStamp

    commanding = st in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
    tau = tuple(0.5 + 0.01 * ((seq * 7 + j) % 13) for j in range(7))   # torques change every cycle
    msg = MonitoringMessage(
        header=Header(MONITOR_MESSAGE_ID, seq, max(0, seq - 1)),
        robot_info=RobotInfo(7, SafetyState.NORMAL_OPERATION, (DriveState.ACTIVE,) * 7, OperationMode.AUTOMATIC_MODE,
                             ControlMode.POSITION_CONTROLMODE),
        monitor_data=MonitorData(measured_joint_position=q, measured_torque=tau,
                                 commanded_joint_position=q if version == "1.15" else None, commanded_torque=tau,
                                 external_torque=tau, timestamp=TimeStamp(1_700_000_000 + int(t_s), int((t_s % 1.0) * 1e9))),
        connection_info=ConnectionInfo(st, ConnectionQuality.EXCELLENT, period_ms, 1),
        ipo_data=IpoData(joint_position=q if commanding else None, client_command_mode=ClientCommandMode.JOINT_POSITION,
                         overlay_type=OverlayType.JOINT, tracking_performance=1.0 if st == SessionState.COMMANDING_ACTIVE else 0.0))
    return codec.encode_monitoring(msg, version)


async def profile_reply(version: str, period_ms: int, cycles: int, use_cprofile: bool, inner: bool = True,
                        shape: str = "controller") -> dict:
    """The reply path in-process on a virtual clock and a sink transport, driven through the
    session by the datagrams a real controller sends (the arm moving back and forth 40 mm):
    the CPU time (time.thread_time, so other processes on a loaded machine do not count) of
    each step per call, and optionally a cProfile of the handler."""
    from vistad.plugins.outputs.fri import FriOutput
    from vistad.protocols import PluginContext
    from vistad.types import MagnetCommand, Sense

    clock = _StepClock()
    faults: list = []
    ctx = PluginContext(clock=clock, bus=Bus(), report_fault=faults.append, settings={})
    out = FriOutput(FriOutput.Options(version=version, controller_host=LOCAL, controller_port=0, local_host=LOCAL,
                                      local_port=0, timeout_s=1.0, close_grace_s=0.0, send_period_ms=period_ms), ctx)
    await out.start()
    c = out.client
    c._transport.close()
    sink = c._transport = _SinkTransport()
    if inner:
        stages = {k: [] for k in ("handler", "decode", "command_data", "app.command", "encode", "sendto", "on_cycle",
                                  "planner knot", "telemetry")}
        # off the reply path, on the same loop: one knot (interpolator + IK + checks) per plan_step_ms,
        # and the arm telemetry (forward kinematics of the measured joints) per datagram
        out._plan_one = _CpuTimed(out._plan_one, stages["planner knot"])
        out._publish_telemetry = _CpuTimed(out._publish_telemetry, stages["telemetry"])
        handler = _CpuTimed(c.datagram_received, stages["handler"])
        if hasattr(c, "_decoder"):
            c._decoder = _Proxy(c._decoder, "decode", stages["decode"], _CpuTimed)
        else:   # before the per-link decoder (for a baseline run of an older tree)
            import vistad.io.fri.client as client_mod

            client_mod.decode_monitoring = _CpuTimed(client_mod.decode_monitoring, stages["decode"])
        c._command_data = _CpuTimed(c._command_data, stages["command_data"])
        out.command = _CpuTimed(out.command, stages["app.command"])
        c._encoder = _Proxy(c._encoder, "encode", stages["encode"], _CpuTimed)
        c._transport = _Proxy(sink, "sendto", stages["sendto"], _CpuTimed)
        out.on_cycle = _CpuTimed(out.on_cycle, stages["on_cycle"])
    else:   # the handler alone: no inner timers (each costs ~1 us of thread_time calls)
        stages = {"handler (alone)": []}
        handler = _CpuTimed(c.datagram_received, stages["handler (alone)"])
    addr = (LOCAL, 40000)
    q = Q0
    prof = None
    if use_cprofile:
        import cProfile

        prof = cProfile.Profile()
    k = 0
    warm = 120
    for i in range(warm + cycles):
        clock.t += period_ms * 1e-3
        st = _state_for(i)
        if shape == "stand-in":
            data = _standin_monitoring(version, i + 1, max(0, i - 1), st, q, period_ms)
        else:
            data = _full_monitoring(version, i + 1, st, q, period_ms, clock.t)
        if i == warm:
            for v in stages.values():
                v.clear()
        if prof is not None and i >= warm:
            prof.enable()
        handler(data, addr)
        if prof is not None and i >= warm:
            prof.disable()
        if st == SessionState.COMMANDING_ACTIVE:
            reply = codec.decode_command(sink.last, version)
            if reply.command_data is not None and reply.command_data.joint_position is not None:
                q = reply.command_data.joint_position
            if out.ready() and not out._moving:
                k += 1
                out.submit(MagnetCommand(seq=k, t_issued=0.0, frame_seq=0, milestone=0,
                                         position_mm=(20.0 if k % 2 else -20.0, 0.0, 0.0), spin_axis=(0.0, 0.0, 1.0),
                                         field_axis=(1.0, 0.0, 0.0), sense=Sense.FORWARD, frequency_hz=5.0, rotating=True))
        for _ in range(3):   # the planner and telemetry tasks run between datagrams, as on the loop
            await asyncio.sleep(0)
    res = {"stages_us": {k2: {**_pct(np.asarray(v) * 1e3), "n": len(v)} for k2, v in stages.items() if v},
           "moves": out.counts["movements_completed"], "underruns": out.counts["plan_underruns"],
           "faults": sorted({f.reason for f in faults}), "bytes": len(data)}
    c._transport = None
    await out.close()
    if prof is not None:
        import io
        import pstats

        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(18)
        res["cprofile"] = buf.getvalue()
    return res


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
    ap.add_argument("--lock-memory", action="store_true", help="mlockall the process ([realtime] lock_memory)")
    ap.add_argument("--no-perception", action="store_true")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--size", type=int, default=1024)
    ap.add_argument("--json", default=None, help="also write the numbers here")
    ap.add_argument("--executor", choices=("thread", "process"), default="thread", help="where perception runs (the daemon's detector_executor)")
    ap.add_argument("--peer-fifo", type=int, default=60,
                    help="SCHED_FIFO priority of the controller stand-in (a real KUKA controller is hard real-time); 0 = normal scheduling")
    ap.add_argument("--peer-spin-us", type=float, default=100.0,
                    help="the stand-in busy-waits this long before each send so it sends on its tick (0 = sleep in select only)")
    ap.add_argument("--peer-cpus", default="", help="pin the controller stand-in to these CPUs, e.g. 1 (with --loop-cpus 0: "
                    "the stand-in then never preempts vistad's loop, as a controller on its own hardware cannot)")
    ap.add_argument("--stages", action="store_true", help="also time each step of the reply path (adds ~0.3 us per step)")
    ap.add_argument("--profile-reply", type=int, default=0, metavar="CYCLES",
                    help="instead: the reply path in-process (virtual clock, no sockets, a real controller's datagrams), "
                         "CPU time per step over CYCLES commanding cycles, per version and period")
    ap.add_argument("--cprofile", action="store_true", help="with --profile-reply: also print a cProfile of the handler")
    ap.add_argument("--profile-shape", choices=("controller", "stand-in"), default="controller",
                    help="with --profile-reply: a real controller's datagrams (default) or the latency run's stand-in's")
    args = ap.parse_args()
    global EXECUTOR_KIND, PEER_FIFO, PEER_SPIN_S, STAGES_ON, PEER_CPUS
    EXECUTOR_KIND = args.executor
    PEER_FIFO = args.peer_fifo
    PEER_SPIN_S = max(0.0, args.peer_spin_us) * 1e-6
    STAGES_ON = args.stages
    # the stand-in is spawned from the loop thread: without --peer-cpus it gets the CPUs this
    # process started with, never the loop's --loop-cpus
    PEER_CPUS = tuple(int(c) for c in args.peer_cpus.split(",") if c.strip()) or tuple(sorted(os.sched_getaffinity(0)))

    import logging

    import structlog
    import uvloop

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))
    if args.profile_reply:
        print(f"FRI reply path, CPU time per call (us, time.thread_time), {args.profile_reply} commanding cycles, "
              + ("in-process with the latency run's stand-in datagrams (3 JointValues, 4 in 1.15, connectionInfo, ipoData)"
                 if args.profile_shape == "stand-in" else
                 "in-process with a real controller's datagrams (robotInfo, 5 JointValues, timestamp, ipoData)"))
        print(f"{'ver':>4} {'period':>6} {'stage':>13} {'n':>7} {'p50':>8} {'p99':>8} {'max':>9}")
        for version in args.versions.split(","):
            for period in (int(p) for p in args.periods.split(",")):
                # the handler alone first (a baseline run of an older tree wraps a module function)
                alone = uvloop.run(profile_reply(version, period, args.profile_reply, False, inner=False,
                                                 shape=args.profile_shape))
                r = uvloop.run(profile_reply(version, period, args.profile_reply, args.cprofile, shape=args.profile_shape))
                for k, v in {**alone["stages_us"], **r["stages_us"]}.items():
                    print(f"{version:>4} {period:>6} {k:>13} {v['n']:>7} {v['p50']:>8.1f} {v['p99']:>8.1f} {v['max']:>9.1f}")
                print(f"{version:>4} {period:>6} datagram {r['bytes']} B, moves {r['moves']}, plan underruns {r['underruns']}"
                      + (f", faults {r['faults']}" if r["faults"] else ""))
                if "cprofile" in r:
                    print(r["cprofile"])
        return 0
    import cv2

    cv2.setNumThreads(1)   # perception gets one worker thread, not every core
    default_switch = sys.getswitchinterval()
    global REALTIME
    from vistad.rt import RealtimeOptions

    REALTIME = RealtimeOptions(fifo_priority=args.fifo_priority, gc_freeze=args.gc_freeze, lock_memory=args.lock_memory,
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
PEER_FIFO = 60
PEER_SPIN_S = 100e-6
PEER_CPUS: tuple[int, ...] = ()
STAGES_ON = False
GOALS = {1: {"missed_pct": 0.5, "p50_ms": 0.1, "p99_ms": 0.3}, 5: {"missed_pct": 0.1}}


def _row(version: str, period: int, interval: float, r: dict) -> dict:
    peer = r["peer"]
    fri = _pct(np.asarray(peer["lat_fri"]))
    echo = _pct(np.asarray(peer["lat_echo"]))
    c = _pct(r["client_lat"])
    send_late = _pct(np.asarray(peer["send_late"]))
    stages = None
    if r.get("stages"):
        stages = {k: {**_pct(np.asarray(v) * 1e3), "n": len(v)} for k, v in r["stages"].items() if v}  # in us
    missed_pct = 100.0 * peer["missed"] / max(1, peer["sent"])
    goal = GOALS.get(period, {})
    ok = (missed_pct <= goal.get("missed_pct", 100.0) and c["p50"] <= goal.get("p50_ms", 1e9)
          and c["p99"] <= goal.get("p99_ms", 1e9))
    return {
        "version": version, "period_ms": period, "switch_ms": interval * 1e3, "cycles": peer["sent"],
        "active_cycles": peer["active_cycles"], "missed": peer["missed"], "missed_pct": missed_pct,
        "late": peer["late"], "fri_ms": fri, "echo_ms": echo, "echo_lost": peer["echo_lost"],
        "peer_sched": peer["sched"], "peer_send_late_ms": send_late, "stages_us": stages,
        "client_rx_to_tx_ms": c, "perception_fps": r["perception_fps"], "perception_ms": r["perception_ms"],
        "faults": sorted(set(r["faults"])), "movements": r["stats"]["movements_completed"],
        "plan_underruns": r["stats"]["plan_underruns"], "goal": goal, "pass": ok if goal else None,
    }


def _print_table(rows: list, args) -> None:
    perc = "off" if args.no_perception else f"{args.fps:.0f} fps {args.size}x{args.size} ({args.executor})"
    rt = [f"fifo {args.fifo_priority}" if args.fifo_priority else "", f"cpus {args.loop_cpus}" if args.loop_cpus else "",
          "gc-freeze" if args.gc_freeze else "", "lock-memory" if args.lock_memory else ""]
    rt_s = ", ".join(x for x in rt if x) or "none"
    scheds = sorted({r["peer_sched"] for r in rows})
    print(f"FRI reply latency, {args.duration:.0f} s per row, perception {perc}; vistad [realtime]: {rt_s}; times in ms")
    print(f"controller stand-in: {'; '.join(scheds)}, busy-waits the last {args.peer_spin_us:.0f} us before each send; "
          f"'peer late' = its own send lateness")
    print(f"{'ver':>4} {'period':>6} {'cycles':>7} {'missed':>7} {'%':>6} | {'rx>tx p50':>9} {'p99':>6} {'max':>6} | "
          f"{'peer p50':>8} {'p99':>6} | {'echo p50':>8} {'p99':>6} | {'peer late p99':>13} {'max':>6} | {'moves':>5} {'fps':>4} | goal")
    for r in rows:
        c, f, e, pl = r["client_rx_to_tx_ms"], r["fri_ms"], r["echo_ms"], r["peer_send_late_ms"]
        g = r["goal"]
        goal = ("" if not g else ("PASS " if r["pass"] else "FAIL ") + ", ".join(
            f"{k.replace('_pct', ' %').replace('_ms', '')}<={v}" for k, v in g.items()))
        print(f"{r['version']:>4} {r['period_ms']:>6} {r['cycles']:>7} {r['missed']:>7} {r['missed_pct']:>6.2f} | "
              f"{c['p50']:>9.3f} {c['p99']:>6.3f} {c['max']:>6.2f} | {f['p50']:>8.3f} {f['p99']:>6.3f} | "
              f"{e['p50']:>8.3f} {e['p99']:>6.3f} | {pl['p99']:>13.3f} {pl['max']:>6.2f} | "
              f"{r['movements']:>5} {r['perception_fps']:>4.1f} | {goal}"
              + (f"  faults: {','.join(r['faults'])}" if r["faults"] else ""))
    if any(r["stages_us"] for r in rows):
        print("stages (us per call; the reply path is handler = decode + command_data (with app.command) + encode + "
              "sendto + bookkeeping; on_cycle, plan_knot and telemetry run on the loop, off the reply)")
        print(f"{'ver':>4} {'period':>6} {'stage':>13} {'n':>7} {'p50':>8} {'p99':>8} {'max':>9}")
        for r in rows:
            for k, v in (r["stages_us"] or {}).items():
                print(f"{r['version']:>4} {r['period_ms']:>6} {k:>13} {v['n']:>7} {v['p50']:>8.1f} {v['p99']:>8.1f} {v['max']:>9.1f}")


if __name__ == "__main__":
    raise SystemExit(main())
