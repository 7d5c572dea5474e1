"""The Protocols the hot loop calls, one per plugin kind, and the context every plugin receives.

A plugin is a class with a ``name`` (its config name), a ``kind``, an ``Options`` dataclass (its
validated config table) and a constructor ``__init__(self, options, ctx: PluginContext)``. The
registry finds classes through pluggy factory hooks (``vistad/hookspecs.py``); the loop then
calls only the plain methods below, never pluggy.

Blocking work: ``Detector.detect`` runs on the daemon's bounded executor, never on the loop;
``Localizer.update`` and ``Actuation.on_state`` run on the pipeline's stage executor (one thread),
so that a stage that never returns cannot wedge the loop (it is abandoned at its deadline).
Every other method here runs on the event loop and must return within a fraction of a
millisecond (the FRI link needs a reply every 1-10 ms).

**Optional capabilities.** A plugin may declare the members in :data:`OPTIONAL` (as a class
attribute or an attribute set in ``__init__``); a plugin that does not gets the default listed
there. The loop reads them only through :func:`capability`, so each is declared once, here, with
its meaning and default, and a misspelled name is an error rather than a silent default.
:func:`missing_members` is what registration checks: every required method of the kind's
Protocol must exist on the class.

**Stats, one shape.** Every ``stats()`` (required of actuations, outputs, rotors and imaging
policies; optional for sources, detectors and localizers) returns :data:`Stats`: counters and
figures by name. Plugins that bump counters in their hot path keep them in a :class:`Counters`
(``self.stats = Counters(frames=0, ...)``; ``self.stats["frames"] += 1``), which is itself the
``stats()`` callable. The loop reads them only through :func:`plugin_stats`.

There is no warm-up hook: heavy start-up work (imports, a model session, a warm-up inference)
belongs in the plugin's ``__init__``, which runs before the daemon is ready (and in the worker
process when ``daemon.detector_executor = "process"``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, AsyncIterator, Callable, ClassVar, Mapping, Protocol, Union, runtime_checkable

import numpy as np

from vistad.bus import Bus
from vistad.clock import Clock
from vistad.types import Detection, Fault, FrameRecord, Frame, MagnetCommand, NavState, SearchHint

if TYPE_CHECKING:
    from vistad.twin.model import Twin
    from vistad.twin.projection import Projection

KINDS: tuple[str, ...] = ("source", "detector", "localizer", "actuation", "output", "rotor", "imaging")

StatValue = Union[int, float, str, bool, None, Mapping[str, "StatValue"], list]
Stats = Mapping[str, StatValue]
"""What every ``stats()`` returns: names (snake_case, units in the name) to JSON values: a
finite number, a string, a bool, None, a list, or a nested mapping (e.g. a latency summary)."""


class Counters(dict[str, int]):
    """A plugin's named counters, bumped in its hot path (``self.stats["fallbacks"] += 1``).
    Calling it returns the :data:`Stats` snapshot, so a plugin that keeps its counters as
    ``self.stats = Counters(...)`` has the same ``stats()`` as every other plugin."""

    def __call__(self) -> dict[str, int]:
        return dict(self)


def _no_stats() -> dict[str, Any]:
    return {}


@dataclass
class PluginContext:
    """What a plugin may use. Built once by the daemon (or by ``vistad replay``) per run.

    ``twin`` and ``projection`` are None only when the config names no twin/registration.
    ``roi_px`` = (u0, v0, u1, v1) in image pixels, or None for the whole image.
    ``shared`` lets cooperating plugins (e.g. the simulated bench's source, rotor and arm
    emulator) find one object by key without importing each other's modules.
    ``config_path`` is the file the options came from, for resolving relative paths.
    ``effective_config`` is the whole effective config (every layer and ``--set`` merged, defaults
    filled in; :meth:`vistad.config.Config.effective`), for a plugin that plans from the cell and
    the safety limits (the planned actuation); None where no Config exists (replay, tests).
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
    effective_config: dict[str, Any] | None = None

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
    # optional (see OPTIONAL): paced, xray_on_time_s, dose_mgy, frames_dropped, settings_sections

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

    def stats(self) -> Stats: ...


@runtime_checkable
class Output(Protocol):
    """Receives commands (arm outputs, rotors, streams, recorders).

    ``submit`` and ``record`` never block. ``hold`` stops motion at once (arm holds its
    position, rotor stops). ``ready`` tells whether commands would take effect now (for FRI:
    COMMANDING_ACTIVE with good quality).
    """

    name: ClassVar[str]
    # optional (see OPTIONAL): controls_arm, settings_sections

    async def start(self) -> None: ...

    def submit(self, command: MagnetCommand) -> None: ...

    def record(self, record: FrameRecord) -> None: ...

    def hold(self, reason: str) -> None: ...

    def ready(self) -> bool: ...

    def stats(self) -> Stats: ...

    async def close(self) -> None: ...


@runtime_checkable
class Predictor(Protocol):
    """A localizer that predicts: ``predict(t)`` = (s_mm, std_mm) at clock time t from its latest
    posterior (raises RuntimeError before it is initialized). Localizers declare the capability
    with ``predicts = True``; only those are handed to an imaging policy that needs predictions."""

    def predict(self, t_future: float) -> tuple[float, float]: ...


@dataclass(frozen=True)
class CommandedPose:
    """One magnet pose an actuation can command (twin frame, mm; ``spin_axis`` a unit vector),
    with where the robot is when it is commanded (``robot_mm``, ``s_mm``, ``milestone``), for the
    cell check. ``leg``: "forward" | "return"; ``kind``: "milestone" | "pose" | "shift" | "via"
    (a waypoint of a routed move)."""

    label: str
    milestone: int
    s_mm: float
    leg: str
    kind: str
    magnet_mm: np.ndarray
    spin_axis: np.ndarray
    robot_mm: np.ndarray


@runtime_checkable
class DeclaresPoses(Protocol):
    """An actuation that declares every magnet pose it can command, in the order a trip visits
    them (both senses, stall shifts, waypoints), so that the cell check (``vistad cell check``
    and the start-up check) checks what the arm will really be asked for. Declared with
    ``declares_poses = True``. A classmethod: the check runs from the validated config, without
    (and before) the plugin; ``config`` is the :class:`vistad.config.Config`, ``twin`` its twin.
    Raises InputError/ConfigError for a plan that cannot be made or read."""

    @classmethod
    def commanded_poses(cls, options: Any, twin: "Twin", config: Any) -> list[CommandedPose]: ...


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

    def stats(self) -> Stats: ...

    def close(self) -> None: ...


# -- optional capabilities -------------------------------------------------------------------
_COMMON: dict[str, Any] = {
    # extra top-level config tables the plugin needs, {table: Options dataclass} (e.g. [sim])
    "settings_sections": {},
}

OPTIONAL: dict[str, dict[str, Any]] = {
    "source": {
        **_COMMON,
        # True: frames come at the source's own pace (a C-arm, a camera, a real-time video);
        # False: as fast as consumed (a video read offline), so acquisition waits for perception.
        "paced": True,
        # beam-on time (s) and dose (mGy) so far, when the source knows them (the simulated C-arm)
        "xray_on_time_s": None,
        "dose_mgy": None,
        # frames lost before they reached vistad (dropped pulses, decoder gaps)
        "frames_dropped": 0,
        # True only for a simulated source (no patient, no beam): [[faults]] may be injected
        "simulated": False,
        # True: the source asks an imaging policy before each X-ray pulse (set_pulse_gate)
        "accepts_pulse_requests": False,
        "stats": _no_stats,  # stats() -> Stats (see Counters)
    },
    "detector": {**_COMMON, "stats": _no_stats},
    # True: predict(t) -> (s_mm, std_mm) exists (a Predictor), for imaging policies
    # hysteresis_mm: how far past a midpoint s must go before the milestone changes (replay
    # scores the truth's milestone with the same band)
    "localizer": {**_COMMON, "predicts": False, "hysteresis_mm": 0.0, "stats": _no_stats},
    # goal: the current leg's goal milestone index (None: none under way, or not known);
    # sense: its travel sense (+1 forward, -1 backward, None); leg: (index from 0, count) of the
    # current leg in the plan of the last start, reverse or goal (None: no legs, or not known);
    # declares_poses, True: the class has commanded_poses (a DeclaresPoses), which the cell check
    # checks; an actuation that does not declare them fails the cell check (its poses are unknown)
    "actuation": {**_COMMON, "goal": None, "sense": None, "leg": None, "declares_poses": False},
    # controls_arm, True for an output that moves the arm: navigation needs it ready() to start
    # or resume; simulated, True for an arm output or rotor that moves nothing real (the bench's
    # emulators): a config with any other one is real hardware (vistad.config.real_hardware)
    "output": {**_COMMON, "controls_arm": False, "acknowledges_faults": False, "simulated": False},
    # acknowledges_faults, True: ``async acknowledge()`` resets the device's own latched fault (a
    # drive fault); the operator's acknowledge calls it (from HOLD or SAFE_STOP)
    "rotor": {**_COMMON, "controls_arm": False, "acknowledges_faults": False, "simulated": False},
    "imaging": {**_COMMON},
}

PROTOCOLS: dict[str, type] = {
    "source": FrameSource,
    "detector": Detector,
    "localizer": Localizer,
    "actuation": Actuation,
    "output": Output,
    "rotor": Output,
    "imaging": Imaging,
}

_REQUIRED_METHODS: dict[str, tuple[str, ...]] = {
    kind: tuple(
        n for n, v in vars(proto).items()
        if callable(v) and not n.startswith("_") and n not in ("name", "kind")
    )
    for kind, proto in PROTOCOLS.items()
}


def capability(plugin: Any, kind: str, name: str) -> Any:
    """The plugin's value of a declared optional capability, or its documented default."""
    default = OPTIONAL[kind][name]  # KeyError: not a declared capability of this kind
    return getattr(plugin, name, default)


def plugin_stats(plugin: Any, kind: str) -> dict[str, Any]:
    """``plugin.stats()`` (declared or required for ``kind``) as a plain JSON-able dict: a
    mapping is required (TypeError otherwise: a plugin bug, not silently dropped), non-finite
    numbers become None (a summary never holds NaN)."""
    stats = capability(plugin, kind, "stats") if "stats" in OPTIONAL[kind] else plugin.stats
    value = stats()
    if not isinstance(value, Mapping):
        raise TypeError(f"{kind} '{plugin.name}': stats() returned {type(value).__name__}, expected a mapping (vistad.protocols.Stats)")
    return {str(k): _json_value(v) for k, v in value.items()}


def _json_value(v: Any) -> Any:
    if isinstance(v, bool) or v is None or isinstance(v, str):
        return v
    if isinstance(v, (int, float)):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_json_value(x) for x in v]
    if isinstance(v, np.generic):  # a numpy scalar
        return _json_value(v.item())
    return str(v)


def missing_members(kind: str, cls: type) -> list[str]:
    """The required methods of ``kind``'s Protocol that ``cls`` lacks (empty when it conforms)."""
    return [m for m in _REQUIRED_METHODS.get(kind, ()) if not callable(getattr(cls, m, None))]
