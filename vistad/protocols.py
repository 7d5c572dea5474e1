"""The Protocols the hot loop calls, one per plugin kind, and the context every plugin receives.

A plugin is a class with a ``name`` (its config name), a ``kind``, an ``Options`` dataclass (its
validated config table) and a constructor ``__init__(self, options, ctx: PluginContext)``. The
registry finds classes through pluggy factory hooks (``vistad/hookspecs.py``); the loop then
calls only the plain methods below, never pluggy.

Blocking work: ``Detector.detect`` runs on the daemon's bounded executor, never on the loop.
Every other method here runs on the event loop and must return within a fraction of a
millisecond (the FRI link needs a reply every 1-10 ms).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, AsyncIterator, Callable, ClassVar, Protocol, runtime_checkable

import numpy as np

from vistad.bus import Bus
from vistad.clock import Clock
from vistad.types import Detection, Fault, FrameRecord, Frame, MagnetCommand, NavState, SearchHint

if TYPE_CHECKING:
    from vistad.twin.model import Twin
    from vistad.twin.projection import Projection

KINDS: tuple[str, ...] = ("source", "detector", "localizer", "actuation", "output", "rotor", "imaging")


@dataclass
class PluginContext:
    """What a plugin may use. Built once by the daemon (or by ``vistad replay``) per run.

    ``twin`` and ``projection`` are None only when the config names no twin/registration.
    ``roi_px`` = (u0, v0, u1, v1) in image pixels, or None for the whole image.
    ``shared`` lets cooperating plugins (e.g. the simulated bench's source, rotor and arm
    emulator) find one object by key without importing each other's modules.
    ``config_path`` is the file the options came from, for resolving relative paths.
    """

    clock: Clock
    bus: Bus
    report_fault: Callable[[Fault], None]
    twin: "Twin | None" = None
    projection: "Projection | None" = None
    roi_px: tuple[float, float, float, float] | None = None
    config_path: Path | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    shared: dict[str, Any] = field(default_factory=dict)

    def resolve_path(self, p: str | Path) -> Path:
        """A path from config: absolute as given, relative to the config file's folder otherwise."""
        path = Path(p).expanduser()
        if path.is_absolute() or self.config_path is None:
            return path
        return (self.config_path.parent / path).resolve()


class Plugin(Protocol):
    name: ClassVar[str]
    kind: ClassVar[str]
    Options: ClassVar[type]


@runtime_checkable
class FrameSource(Protocol):
    """Produces frames. ``frames()`` is an async generator; it ends when the input ends."""

    name: ClassVar[str]

    def frames(self) -> AsyncIterator[Frame]: ...

    async def close(self) -> None: ...


@runtime_checkable
class Detector(Protocol):
    """Finds robot candidates in one image (blocking; runs on the detector executor).

    Returns candidates inside the ROI, most confident first (may be empty).
    """

    name: ClassVar[str]

    def detect(self, image: np.ndarray, hint: SearchHint | None) -> list[Detection]: ...


@runtime_checkable
class Localizer(Protocol):
    """Turns detections into a navigation state on the twin (on the loop, fast).

    ``update`` receives every candidate of one frame (possibly none) with the frame's
    acquisition time and returns the state, or None while not yet initialized.
    ``hint`` says where to look in a frame taken at time ``t``.
    """

    name: ClassVar[str]

    def update(self, frame_seq: int, t: float, candidates: list[Detection]) -> NavState | None: ...

    def hint(self, t: float) -> SearchHint | None: ...

    def reset(self) -> None: ...


@runtime_checkable
class Actuation(Protocol):
    """Decides when the magnet moves or its spin changes (on the loop, fast).

    ``on_state`` is called for every fresh navigation state while navigating and returns a
    command only on an EVENT (milestone change, stall, ...). ``request`` handles operator
    requests: "start", "pause", "resume", "reverse", "stop", and "goal" (with ``goal``
    = a milestone index). ``done`` is true once the final goal is reached.
    """

    name: ClassVar[str]
    arm_movements: int
    done: bool

    def on_state(self, state: NavState, now: float) -> MagnetCommand | None: ...

    def request(self, what: str, state: NavState | None, now: float, goal: int | None = None) -> MagnetCommand | None: ...


@runtime_checkable
class Output(Protocol):
    """Receives commands (arm outputs, rotors, streams, recorders).

    ``submit`` and ``record`` never block. ``hold`` stops motion at once (arm holds its
    position, rotor stops). ``ready`` tells whether commands would take effect now (for FRI:
    COMMANDING_ACTIVE with good quality).
    """

    name: ClassVar[str]

    async def start(self) -> None: ...

    def submit(self, command: MagnetCommand) -> None: ...

    def record(self, record: FrameRecord) -> None: ...

    def hold(self, reason: str) -> None: ...

    def ready(self) -> bool: ...

    def stats(self) -> dict[str, Any]: ...

    async def close(self) -> None: ...


@runtime_checkable
class Predictor(Protocol):
    """A localizer that predicts: ``predict(t)`` = (s_mm, std_mm) at clock time t from its latest
    posterior (raises RuntimeError before it is initialized). Localizers declare the capability
    with ``predicts = True``; only those are handed to an imaging policy that needs predictions."""

    def predict(self, t_future: float) -> tuple[float, float]: ...


PulseGate = Callable[[float], bool]
"""What a source that accepts pulse requests asks at each pulse opportunity (clock time t):
fire (True) or skip (False). Sources declare ``accepts_pulse_requests = True`` and take the gate
through ``set_pulse_gate(gate)``; sources that cannot (video files, live capture) declare False."""


@runtime_checkable
class Imaging(Protocol):
    """Decides at each pulse opportunity whether the X-ray fires (on the loop, microseconds).

    ``requires_prediction``: needs a localizer with ``predicts = True`` (bound through ``bind``).
    ``requires_pulse_requests``: needs a source with ``accepts_pulse_requests = True``.
    ``fire(t)`` is the source's :data:`PulseGate`. ``stats()`` has ``pulses_fired`` and
    ``pulses_skipped``. ``close()`` releases what ``__init__`` subscribed to.
    """

    name: ClassVar[str]
    requires_prediction: ClassVar[bool]
    requires_pulse_requests: ClassVar[bool]

    def bind(self, predictor: Predictor | None) -> None: ...

    def fire(self, t: float) -> bool: ...

    def max_interval_s(self) -> float:
        """The longest gap the policy leaves between pulses while navigating (0: every one)."""
        ...

    def stats(self) -> dict[str, Any]: ...

    def close(self) -> None: ...
