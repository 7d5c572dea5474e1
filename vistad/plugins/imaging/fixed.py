"""``[imaging] use = "fixed"``: fire at every pulse opportunity (the default; today's behaviour)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

from vistad.hookspecs import hookimpl
from vistad.protocols import PluginContext, Predictor


class FixedImaging:
    """Every opportunity fires: the source's own pulse rate decides the dose."""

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

    def bind(self, predictor: Predictor | None) -> None:
        pass

    def fire(self, t: float) -> bool:
        self.fired += 1
        return True

    def max_interval_s(self) -> float:
        return 0.0

    def stats(self) -> dict[str, Any]:
        return {"pulses_fired": self.fired, "pulses_skipped": 0}

    def close(self) -> None:
        pass


@hookimpl
def vistad_register_imaging() -> list[type]:
    return [FixedImaging]
