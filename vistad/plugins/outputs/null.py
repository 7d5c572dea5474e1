"""``null`` output: accepts every command and does nothing (dry runs, replays, benchmarks).
It counts what it was given, so a dry run still reports arm movements."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from vistad.hookspecs import hookimpl
from vistad.types import FrameRecord, MagnetCommand


class NullOutput:
    """Accepts commands and discards them (counted)."""

    name = "null"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        pass

    def __init__(self, options: "NullOutput.Options", ctx) -> None:
        self.ctx = ctx
        self.commands = 0
        self.holds = 0
        self.last: MagnetCommand | None = None

    async def start(self) -> None:
        return None

    def submit(self, command: MagnetCommand) -> None:
        self.commands += 1
        self.last = command

    def record(self, record: FrameRecord) -> None:
        return None

    def hold(self, reason: str) -> None:
        self.holds += 1

    def ready(self) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        return {"commands": self.commands, "holds": self.holds}

    async def close(self) -> None:
        return None


@hookimpl
def vistad_register_outputs():
    return [NullOutput]
