"""``sim_robot`` output: the simulated bench's KUKA controller, run inside the daemon.

It is not a command sink: it starts the FRI robot-controller emulator
(:class:`vistad.sim.robot.RobotEmulator`) on a UDP socket on loopback when the daemon starts, so
the ``fri`` output talks to it over a real FRI link, exactly as it would to a KUKA controller.
List it AFTER ``fri`` in ``[output] use`` so that it stops after the client has closed (the
client mirrors the IPO position until the robot leaves commanding). Any FRI peer can replace it
(``vistad sim robot`` standalone, another emulator, or a real arm moving an empty holder):
just drop it from the list and point ``[output.fri]`` at that peer.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from vistad.hookspecs import hookimpl
from vistad.sim.robot import DEFAULT_Q0_DEG, EmulatorConfig, RobotEmulator
from vistad.types import FrameRecord, MagnetCommand


class SimRobotOutput:
    """Runs the FRI robot-controller emulator in-process (simulated bench)."""

    name = "sim_robot"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        version: str = field(default="2.7", metadata={"choices": ("1.15", "2.7")})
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

    def __init__(self, options: "SimRobotOutput.Options", ctx) -> None:
        o = options
        self.options = o
        self.emulator = RobotEmulator(
            EmulatorConfig(
                version=o.version, period_ms=o.period_ms, bind_host=o.bind_host, bind_port=o.bind_port,
                client_host=o.client_host, client_port=o.client_port, q0_deg=tuple(o.q0_deg),
                command_mode=o.command_mode, seed=o.seed, quality_window=o.quality_window,
                good_miss_frac=o.good_miss_frac, fair_miss_frac=max(o.fair_miss_frac, o.good_miss_frac),
            ),
            ctx.clock,
        )
        ctx.shared["sim.robot"] = self.emulator

    async def start(self) -> None:
        await self.emulator.start()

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


@hookimpl
def vistad_register_outputs():
    return [SimRobotOutput]
