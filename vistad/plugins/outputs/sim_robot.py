"""``sim_robot`` output: the simulated bench's KUKA controller, started by the daemon.

It is not a command sink: it starts the FRI robot-controller emulator
(:class:`vistad.sim.robot.RobotEmulator`) on a UDP socket on loopback when the daemon starts, so
the ``fri`` output talks to it over a real FRI link, exactly as it would to a KUKA controller.

``run_in``: ``"process"`` runs the emulator in its own process
(:class:`vistad.sim.robot.EmulatorProcess`), like a real controller: a stall of the daemon's
loop delays vistad's replies but never silences the "robot", and the emulator's own work costs
nothing on vistad's loop. ``"inline"`` runs it on the daemon's loop (one process, one
timeline): what virtual-time tests and the closed-loop and sweep benches need. ``"auto"``
(default) is inline on a virtual-time loop (looptime) and a process otherwise. Its
``period_ms`` must equal the fri output's ``send_period_ms`` (the fri output refuses a
controller that reports another period).
List it AFTER ``fri`` in ``[output] use`` so that it stops after the client has closed (the
client mirrors the IPO position until the robot leaves commanding). Any FRI peer can replace it
(``vistad sim robot`` standalone, another emulator, or a real arm moving an empty holder):
just drop it from the list and point ``[output.fri]`` at that peer.
"""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

from vistad.errors import ConfigError
from vistad.hookspecs import hookimpl
from vistad.io.fri.client import bind_error_reason
from vistad.sim.robot import DEFAULT_Q0_DEG, EmulatorConfig, EmulatorProcess, EmulatorStartError, RobotEmulator
from vistad.types import FrameRecord, MagnetCommand


class SimRobotOutput:
    """Runs the FRI robot-controller emulator in-process (simulated bench)."""

    name = "sim_robot"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        version: str = field(default="2.7", metadata={"choices": ("1.15", "2.7")})
        run_in: str = field(default="auto", metadata={"choices": ("auto", "process", "inline"), "help": "the emulator's own process (like a real controller) or the daemon's loop; auto = inline on a virtual-time loop"})
        period_ms: int = field(default=10, metadata={"choices": (1, 2, 5, 10), "help": "FRI send period (the fri output's send_period_ms)"})
        bind_host: str = "127.0.0.1"
        bind_port: int = field(default=30201, metadata={"min": 0, "max": 65535, "help": "the controller's own port (the fri output's controller_port)"})
        client_host: str = "127.0.0.1"
        client_port: int = field(default=30200, metadata={"min": 1, "max": 65535, "help": "the fri output's local_port"})
        q0_deg: tuple[float, ...] = field(default=DEFAULT_Q0_DEG, metadata={"help": "start joint configuration (deg)"})
        command_mode: str = field(default="joint", metadata={"choices": ("joint", "cartesian")})
        seed: int = 0
        quality_window: int = field(default=200, metadata={"min": 10, "help": "replies in the emulator's quality window"})
        good_miss_frac: float = field(default=0.05, metadata={"min": 0.0, "max": 1.0, "help": "late/missing replies tolerated for GOOD (KUKA's own thresholds are not public)"})
        fair_miss_frac: float = field(default=0.15, metadata={"min": 0.0, "max": 1.0})
        good_latency_frac: float = field(default=0.5, metadata={"min": 0.0, "max": 1.0, "help": "mean reply latency tolerated for GOOD, as a fraction of the period"})

    def __init__(self, options: "SimRobotOutput.Options", ctx) -> None:
        o = options
        self.options = o
        self.ctx = ctx
        self.config = (
            EmulatorConfig(
                version=o.version, period_ms=o.period_ms, bind_host=o.bind_host, bind_port=o.bind_port,
                client_host=o.client_host, client_port=o.client_port, q0_deg=tuple(o.q0_deg),
                command_mode=o.command_mode, seed=o.seed, quality_window=o.quality_window,
                good_miss_frac=o.good_miss_frac, fair_miss_frac=max(o.fair_miss_frac, o.good_miss_frac),
                good_latency_frac=o.good_latency_frac,
            )
        )
        self.emulator: RobotEmulator | EmulatorProcess = RobotEmulator(self.config, ctx.clock)
        ctx.shared["sim.robot"] = self.emulator

    async def start(self) -> None:
        mode = self.options.run_in
        if mode == "auto":
            mode = "inline" if _virtual_time_loop() else "process"
        if mode == "process":
            self.emulator = EmulatorProcess(self.config)
            self.ctx.shared["sim.robot"] = self.emulator
        try:
            await self.emulator.start()
        except EmulatorStartError as e:
            if not e.bind:
                raise ConfigError(f"{self.ctx.config_path or 'config'}: output.sim_robot.run_in = 'process': the robot "
                                  f"emulator process did not start ({e}); set run_in = 'inline' to run it on the loop") from None
            raise ConfigError(f"{self.ctx.config_path or 'config'}: output.sim_robot.bind_port = {self.options.bind_port}: "
                              f"the robot emulator cannot bind {self.options.bind_host}:{self.options.bind_port} "
                              f"({e}); pick a free port (it is the fri output's controller_port)") from None
        except OSError as e:   # the inline bind
            o = self.options
            why = bind_error_reason(o.bind_host, o.bind_port, e)
            raise ConfigError(f"{self.ctx.config_path or 'config'}: output.sim_robot.bind_port = {self.options.bind_port}: "
                              f"the robot emulator cannot bind {self.options.bind_host}:{self.options.bind_port} "
                              f"({why}); pick a free port (it is the fri output's controller_port)") from None

    def submit(self, command: MagnetCommand) -> None:
        return None

    def record(self, record: FrameRecord) -> None:
        return None

    def hold(self, reason: str) -> None:
        return None

    def ready(self) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        s = getattr(self.emulator, "stats", None)
        out: dict[str, Any] = {"reply_latency_ms": self.emulator.latency_summary_ms()}
        if s is not None:
            out.update({k: v for k, v in vars(s).items() if isinstance(v, (int, float, str))})
        return out

    async def close(self) -> None:
        await self.emulator.stop()


def _virtual_time_loop() -> bool:
    """True on a looptime (virtual-time) loop, where a real-time process would run on another timeline."""
    return bool(getattr(asyncio.get_running_loop(), "looptime_on", False))


@hookimpl
def vistad_register_outputs():
    return [SimRobotOutput]
