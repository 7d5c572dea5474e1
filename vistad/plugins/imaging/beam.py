"""When the C-arm may fire at all: the operator's foot on the pedal, read from the supervisor.

An imaging policy decides per pulse opportunity; before any of its own rules it asks
:meth:`Beam.on`. The beam is

* **on** while localizing before a start (IDLE, ARMED), while NAVIGATING, in a HOLD that images
  can clear by themselves (a stale or uncertain state, deadline misses, a silent source: the
  daemon's auto-recovery needs frames to see the cause go), and while a resume waits for its
  first fresh image;
* **off** while PAUSED, in SAFE_STOP, after DONE, and in a HOLD that only the operator's resume
  ends (a lost robot link, a refused command): nothing seen then could change what happens, so
  a fluoroscopist would have released the pedal. No pulse, no dose, no beam-on time.

A resume after the beam was off finds a stale state: the daemon does not drive from it. It
publishes ``RESUMING`` (its clock time); the beam comes on at the next opportunity, and the first
fresh measured state completes the resume (``vistad.loop.daemon``), so navigation restarts from
what the image shows and its staleness checks start from a fresh frame.

Inputs are the daemon's declared bus topics (``SUPERVISOR``, ``HOLD_WAITS``, ``RESUMING``);
``on()`` is a few attribute reads (it runs on the loop inside the source's pulse schedule).
"""

from __future__ import annotations

from typing import Callable

from vistad import bus as topics
from vistad.bus import Bus

BEAM_ON_STATES = frozenset({"IDLE", "ARMED", "NAVIGATING"})


class Beam:
    """The supervisor's view an imaging policy needs: its state, whether a HOLD waits for the
    operator, whether a resume waits for an image."""

    def __init__(self, bus: Bus, on_mode: Callable[[str, str], None] | None = None) -> None:
        """``on_mode(old, new)`` is called after each supervisor state change."""
        self.mode = "IDLE"
        self.hold_waits = False
        self.resuming: float | None = None
        self._on_mode = on_mode
        self._unsubscribe = [
            bus.subscribe(topics.SUPERVISOR, self._mode),
            bus.subscribe(topics.HOLD_WAITS, self._waits),
            bus.subscribe(topics.RESUMING, self._resuming),
        ]

    def on(self) -> bool:
        """May the C-arm fire now (before the policy's own rules)?"""
        if self.resuming is not None:
            return True
        if self.mode == "HOLD":
            return not self.hold_waits
        return self.mode in BEAM_ON_STATES

    def close(self) -> None:
        for unsub in self._unsubscribe:
            unsub()
        self._unsubscribe = []

    def _mode(self, mode: str) -> None:
        old, self.mode = self.mode, str(mode)
        if self.mode != "HOLD":
            self.hold_waits = False
        if self._on_mode is not None:
            self._on_mode(old, self.mode)

    def _waits(self, value: bool) -> None:
        self.hold_waits = bool(value) and self.mode == "HOLD"

    def _resuming(self, t: float | None) -> None:
        self.resuming = t
