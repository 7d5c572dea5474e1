"""``vistad sim robot``: run the FRI robot-controller emulator standalone until SIGINT/SIGTERM.

    vistad sim robot [--port 30200] [--version 2.7] [--period-ms 5] [--client HOST:PORT]
                     [--bind HOST:PORT] [--receive-multiplier N] [--q0-deg A1,..,A7]
                     [--command-mode joint|cartesian] [--no-auto-command] [--duration S]

``--port`` is the FRI port. The emulator sends to the client at ``--client`` (default
127.0.0.1:PORT, where a vistad ``fri`` output listens) and sends from ``--bind`` (default
127.0.0.2:PORT: like a real controller it sends from the FRI port on its own address, so the
client can filter on ``controller_host = "127.0.0.2"``, ``controller_port = PORT``).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import signal

from vistad.clock import LoopClock
from vistad.errors import InputError
from vistad.sim.robot import DEFAULT_Q0_DEG, SEND_PERIODS_MS, EmulatorConfig, RobotEmulator


def _host_port(text: str, what: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host:
        raise InputError(f"{what} = {text!r}: expected HOST:PORT, e.g. 127.0.0.1:30200")
    try:
        p = int(port)
    except ValueError:
        raise InputError(f"{what} = {text!r}: the port must be an integer") from None
    if not 0 <= p <= 65535:
        raise InputError(f"{what} = {text!r}: the port must be 0..65535")
    return host, p


def _q0(text: str | None) -> tuple[float, ...]:
    if text is None:
        return DEFAULT_Q0_DEG
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        raise InputError(f"--q0-deg = {text!r}: expected 7 comma-separated numbers (degrees)") from None
    if len(vals) != 7 or not all(math.isfinite(v) for v in vals):
        raise InputError(f"--q0-deg = {text!r}: expected 7 finite comma-separated numbers (degrees)")
    return vals


def config_from_args(args: argparse.Namespace) -> EmulatorConfig:
    client = _host_port(args.client, "--client") if args.client else ("127.0.0.1", args.port)
    bind = _host_port(args.bind, "--bind") if args.bind else ("127.0.0.2", args.port)
    try:
        return EmulatorConfig(
            version=args.version, period_ms=args.period_ms, receive_multiplier=args.receive_multiplier,
            bind_host=bind[0], bind_port=bind[1], client_host=client[0], client_port=client[1],
            q0_deg=_q0(args.q0_deg), auto_command=not args.no_auto_command, command_mode=args.command_mode,
            seed=args.seed)
    except ValueError as e:
        raise InputError(f"vistad sim robot: {e}") from None


async def serve(cfg: EmulatorConfig, duration_s: float | None = None, status_every_s: float = 5.0) -> dict:
    """Run the emulator until SIGINT/SIGTERM (or ``duration_s``); returns its final numbers."""
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    installed = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, stop.set)
            installed.append(sig)
        except (NotImplementedError, RuntimeError):  # not the main thread / not supported
            pass
    clock = LoopClock()
    emu = RobotEmulator(cfg, clock)
    try:
        await emu.start()
    except OSError as e:
        raise InputError(f"vistad sim robot: cannot bind {cfg.bind_host}:{cfg.bind_port}: {e.strerror}") from None
    print(f"vistad sim robot: FRI {cfg.version}, {cfg.period_ms} ms, sending from "
          f"{emu.local_address[0]}:{emu.local_address[1]} to {cfg.client_host}:{cfg.client_port}", flush=True)
    t_end = None if duration_s is None else clock.now() + duration_s
    try:
        while not stop.is_set():
            timeout = status_every_s if t_end is None else max(0.0, min(status_every_s, t_end - clock.now()))
            try:
                await asyncio.wait_for(stop.wait(), timeout)
            except asyncio.TimeoutError:
                pass
            if t_end is not None and clock.now() >= t_end:
                break
            lat = emu.latency_summary_ms()
            print(f"state={emu.session_state.name} quality={emu.quality.name} sent={emu.stats.sent} "
                  f"replies={emu.stats.replies} late={emu.stats.late} missing={emu.stats.missing} "
                  f"p99_ms={lat['p99']:.3f}", flush=True)
    finally:
        await emu.stop()
        for sig in installed:
            loop.remove_signal_handler(sig)
    return {"state": emu.session_state.name, "sent": emu.stats.sent, "replies": emu.stats.replies,
            "late": emu.stats.late, "missing": emu.stats.missing, "safety_stops": emu.stats.safety_stops,
            "latency_ms": emu.latency_summary_ms()}


def run(args: argparse.Namespace) -> int:
    cfg = config_from_args(args)
    summary = asyncio.run(serve(cfg, args.duration))
    print(f"vistad sim robot: stopped after {summary['sent']} messages, {summary['replies']} replies, "
          f"{summary['missing']} missing, {summary['safety_stops']} safety stops", flush=True)
    return 0


def register(sim_subparsers) -> None:
    p = sim_subparsers.add_parser(
        "robot", help="run the FRI robot-controller emulator (the KUKA side) until SIGINT/SIGTERM",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=30200, help="FRI port (default 30200)")
    p.add_argument("--version", choices=("1.15", "2.7"), default="2.7", help="FRI wire version (default 2.7)")
    p.add_argument("--period-ms", type=int, choices=SEND_PERIODS_MS, default=5, help="send period (default 5)")
    p.add_argument("--client", metavar="HOST:PORT", help="where the FRI client listens (default 127.0.0.1:PORT)")
    p.add_argument("--bind", metavar="HOST:PORT", help="the emulator's own address (default 127.0.0.2:PORT)")
    p.add_argument("--receive-multiplier", type=int, default=1, help="client answers every N-th message (default 1)")
    p.add_argument("--q0-deg", metavar="A1,..,A7", help="start joint configuration in degrees")
    p.add_argument("--command-mode", choices=("joint", "cartesian"), default="joint",
                   help="client command mode (cartesian needs 2.7)")
    p.add_argument("--no-auto-command", action="store_true", help="stay in monitoring (no FRI overlay motion)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run until stopped)")
    p.add_argument("--seed", type=int, default=0, help="measurement-noise seed")
    p.set_defaults(func=run)
