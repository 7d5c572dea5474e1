"""The "sim" rotor: the simulated bench's magnet motor, with a spin-up ramp.

Same commands, sign convention and telemetry as the null rotor
(:mod:`vistad.plugins.rotors.null`): the motor turns about the command's ``spin_axis``
with sign ``sense * motor_sign`` at ``frequency_hz``. Unlike it, the frequency follows the
command at a bounded angular acceleration (``spin_up_hz_s``; 25 Hz/s spins up to the 5 Hz
drive in 0.2 s, and a reversal passes through zero at the same rate) and a hold runs down
faster (``hold_decel_hz_s``). The simulated world (:mod:`vistad.sim.world`) integrates the
robot against the :class:`~vistad.types.RotorTelemetry` this publishes on
:data:`vistad.bus.ROTOR` at every change and at ``publish_hz``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from vistad.hookspecs import hookimpl
from vistad.plugins.rotors.null import NullRotor
from vistad.protocols import PluginContext
from vistad.sim.world import WorldOptions, get_world


class SimRotor(NullRotor):
    """Simulated magnet motor (kind "rotor", name "sim"): the null rotor with a ramp.

    ``start`` also creates the run's simulated world (``ctx.shared["sim.world"]``) if nobody
    has yet, so the world hears the rotor from its first telemetry on.
    """

    name: ClassVar[str] = "sim"
    kind: ClassVar[str] = "rotor"
    # the simulated bench's [sim] table (robot, phantom, seed), validated by vistad.config
    settings_sections: ClassVar[dict[str, type]] = {"sim": WorldOptions}

    @dataclass(frozen=True)
    class Options(NullRotor.Options):
        spin_up_hz_s: float = field(
            default=25.0, metadata={"min": 0.1, "help": "max angular acceleration, Hz per second"}
        )
        hold_decel_hz_s: float = field(
            default=100.0, metadata={"min": 0.1, "help": "run-down rate on hold, Hz per second"}
        )

    def __init__(self, options: SimRotor.Options, ctx: PluginContext) -> None:
        super().__init__(options, ctx)
        self.options: SimRotor.Options = options

    def _rate_hz_s(self) -> float:
        return self.options.spin_up_hz_s

    def _hold_rate_hz_s(self) -> float:
        return self.options.hold_decel_hz_s

    async def start(self) -> None:
        get_world(self.ctx)
        await super().start()


@hookimpl
def vistad_register_rotors() -> list[type]:
    return [SimRotor]
