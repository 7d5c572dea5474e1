"""``[imaging] use = "fixed"``: fire at every pulse opportunity while the beam is on (the default).

The source's pulse rate decides the dose while the beam is on; the beam is off while PAUSED,
in SAFE_STOP, after DONE and in a HOLD that waits for the operator (:mod:`.beam`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from vistad.hookspecs import hookimpl
from vistad.plugins.imaging.beam import Beam
from vistad.protocols import PluginContext, Predictor


class FixedImaging:
    """Every opportunity fires while the beam is on."""

    name = "fixed"
    kind = "imaging"
    requires_prediction: ClassVar[bool] = False
    requires_pulse_requests: ClassVar[bool] = False

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, options: "FixedImaging.Options", ctx: PluginContext) -> None:
        self.options = options
        self.fired = 0
        self.beam_off = 0
        self.beam = Beam(ctx.bus)

    def bind(self, predictor: Predictor | None) -> None:
        pass

    def fire(self, t: float) -> bool:
        if not self.beam.on():
            self.beam_off += 1
            return False
        self.fired += 1
        return True

    def max_interval_s(self) -> float:
        return 0.0

    def stats(self) -> dict[str, Any]:
        return {"pulses_fired": self.fired, "pulses_skipped": self.beam_off, "beam_off": self.beam_off}

    def close(self) -> None:
        self.beam.close()


@hookimpl
def vistad_register_imaging() -> list[type]:
    return [FixedImaging]
