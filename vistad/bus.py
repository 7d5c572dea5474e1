"""A tiny in-process publish/subscribe bus for telemetry that flows *sideways*.

Commands flow one way (source -> ... -> output). Some facts flow back without a call across
layers: the arm output publishes :class:`~vistad.types.ArmTelemetry` every FRI cycle, the rotor
publishes :class:`~vistad.types.RotorTelemetry`; the supervisor, the status API and the
simulated world subscribe. Publishing never blocks: subscribers are plain callbacks that must
be quick (they run on the event loop), and the bus keeps the latest value per topic.
"""

from __future__ import annotations

from collections import defaultdict
from typing import Any, Callable

import structlog

log = structlog.get_logger("vistad.bus")


class Bus:
    def __init__(self) -> None:
        self._subs: dict[str, list[Callable[[Any], None]]] = defaultdict(list)
        self._latest: dict[str, Any] = {}

    def publish(self, topic: str, value: Any) -> None:
        self._latest[topic] = value
        for cb in tuple(self._subs.get(topic, ())):
            try:
                cb(value)
            except Exception:  # a bad subscriber must not break the publisher's cycle
                log.exception("bus_subscriber_failed", topic=topic)

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> Callable[[], None]:
        """Call ``callback(value)`` on every publish; returns a function that unsubscribes."""
        self._subs[topic].append(callback)

        def unsubscribe() -> None:
            try:
                self._subs[topic].remove(callback)
            except ValueError:
                pass

        return unsubscribe

    def latest(self, topic: str, default: Any = None) -> Any:
        return self._latest.get(topic, default)


# Topic names (one place, so a typo is an AttributeError, not a silent miss).
ARM = "arm"            # ArmTelemetry
ROTOR = "rotor"        # RotorTelemetry
COMMAND = "command"    # MagnetCommand, as handed to the outputs
GOAL = "goal"          # the current leg's goal milestone (int) or None, published before each COMMAND
STATE = "state"        # NavState
FRAME = "frame"        # Frame (latest acquired)
RECORD = "record"      # FrameRecord
SUPERVISOR = "supervisor"  # supervisor state name
WIRE = "wire"          # (command seq, t_sent): the first datagram carrying a command's target left
LIFECYCLE = "lifecycle"  # "ready", "reloading", "reloaded", "stopping"
HOLD_WAITS = "hold_waits"  # True: the current HOLD has a cause that only an operator's resume clears
RESUMING = "resuming"  # clock time of a resume waiting for a fresh image (the beam was off), or None
SUMMARY = "summary"    # the run summary (dict), once at shutdown, before the outputs close
