"""The daemon's configuration: one TOML file, validated completely before anything starts.

Layout::

    [daemon]      loop, exit_when_done, detector_threads, logging, plugin loading
    [navigation]  twin, registration, roi_px, start policy, staleness
    [deadline]    per-frame budget and miss policy
    [safety]      command limits (vistad.safety.SafetyOptions)
    [api]         the control/status HTTP API and dashboard (vistad.io.api.ApiOptions)
    [source]      use = "NAME"      + [source.NAME] options
    [detector]    use = "NAME"      + [detector.NAME]
    [localizer]   use = "NAME"      + [localizer.NAME]
    [actuation]   use = "NAME"      + [actuation.NAME]
    [output]      use = ["NAME", …] + [output.NAME] per output
    [rotor]       use = "NAME"      + [rotor.NAME]

Plugins may declare extra top-level tables they need (``settings_sections`` on the class, e.g.
the simulated bench's ``[sim]``); those are validated only when the plugin is selected.
Every problem is one :class:`~vistad.errors.ConfigError` line naming the file, the key and the
valid choices.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vistad.errors import ConfigError
from vistad.options import build_options, options_to_dict
from vistad.registry import Catalogue, PluginInfo, make_plugin_manager

DEFAULT_CONFIG_PATHS = (Path("/etc/vistad/vistad.toml"),)


@dataclass(frozen=True)
class DaemonOptions:
    loop: str = field(default="uvloop", metadata={"choices": ("uvloop", "asyncio"), "help": "event loop implementation"})
    exit_when_done: bool = field(default=True, metadata={"help": "exit 0 when navigation is DONE"})
    detector_threads: int = field(default=1, metadata={"min": 1, "max": 8, "help": "detector executor workers (thread executor)"})
    detector_executor: str = field(default="thread", metadata={"choices": ("thread", "process"), "help": "thread: a worker thread; process: a worker process (perception never holds the loop's GIL)"})
    autoload_plugins: bool = field(default=True, metadata={"help": "load plugins from the 'vistad' entry-point group"})
    block_plugins: tuple[str, ...] = field(default=(), metadata={"help": "plugin module names not to register"})
    log_level: str = field(default="info", metadata={"choices": ("debug", "info", "warning", "error")})
    log_format: str = field(default="auto", metadata={"choices": ("auto", "json", "console")})
    shutdown_grace_s: float = field(default=5.0, metadata={"min": 0.0})
    status_interval_s: float = field(default=1.0, metadata={"min": 0.05, "help": "period of the one-line status summary"})
    max_run_s: float | None = field(default=None, metadata={"min": 0.0, "help": "stop after this long (None: no limit)"})
    switch_interval_ms: float | None = field(default=None, metadata={"min": 0.05, "help": "sys.setswitchinterval for the GIL"})
    summary: str | None = field(default=None, metadata={"help": "write the run summary JSON here"})


@dataclass(frozen=True)
class NavigationOptions:
    twin: str | None = field(default=None, metadata={"help": "TWIN.json (relative to this file)"})
    registration: str | None = field(default=None, metadata={"help": "REG.json (relative to this file)"})
    roi_px: tuple[float, ...] | None = field(default=None, metadata={"help": "[u0, v0, u1, v1] region of interest"})
    max_registration_rms_px: float = field(default=2.0, metadata={"min": 0.0})
    start: str = field(default="on-request", metadata={"choices": ("on-request", "auto"), "help": "start navigating only on an explicit request, or as soon as localized and the outputs are ready"})
    max_stale_s: float = field(default=1.0, metadata={"min": 0.0, "help": "no accepted detection for this long while navigating -> HOLD"})
    hold_recovers: bool = field(default=True, metadata={"help": "resume after a HOLD once its cause clears (else wait for a request)"})

    def __post_init__(self) -> None:
        if self.roi_px is not None:
            if len(self.roi_px) != 4 or not (self.roi_px[0] < self.roi_px[2] and self.roi_px[1] < self.roi_px[3]):
                raise ValueError(f"roi_px = {list(self.roi_px)}: expected [u0, v0, u1, v1] with u0 < u1 and v0 < v1")


@dataclass(frozen=True)
class DeadlineOptions:
    budget_ms: float = field(default=33.0, metadata={"min": 0.1, "help": "acquisition -> command handed to outputs"})
    tolerance_ms: float = field(default=0.0, metadata={"min": 0.0, "help": "a result later than budget + tolerance is not turned into a command"})
    hold_after_misses: int = field(default=3, metadata={"min": 1})
    safe_stop_after_misses: int = field(default=10, metadata={"min": 1})
    window: int = field(default=1000, metadata={"min": 10, "help": "frames in the sliding statistics window"})
    loop_lag_interval_ms: float = field(default=5.0, metadata={"min": 0.5})
    plugin_errors_hold_after: int = field(default=3, metadata={"min": 1, "help": "consecutive plugin exceptions -> HOLD"})

    def __post_init__(self) -> None:
        if self.safe_stop_after_misses < self.hold_after_misses:
            raise ValueError("safe_stop_after_misses must be >= hold_after_misses")


SINGLE_SLOTS = ("source", "detector", "localizer", "actuation", "rotor", "imaging")
CORE_SECTIONS = {"daemon": DaemonOptions, "navigation": NavigationOptions, "deadline": DeadlineOptions}


@dataclass(frozen=True)
class Selection:
    """One chosen plugin and its validated options."""

    info: PluginInfo
    options: Any

    @property
    def name(self) -> str:
        return self.info.name

    def create(self, ctx: Any) -> Any:
        return self.info.cls(self.options, ctx)


@dataclass
class Config:
    path: Path | None
    daemon: DaemonOptions
    navigation: NavigationOptions
    deadline: DeadlineOptions
    safety: Any
    api: Any
    slots: dict[str, Selection]
    outputs: list[Selection]
    settings: dict[str, Any]
    catalogue: Catalogue

    def selection(self, slot: str) -> Selection:
        return self.slots[slot]

    def resolve(self, p: str | Path) -> Path:
        path = Path(p).expanduser()
        if path.is_absolute() or self.path is None:
            return path
        return (self.path.parent / path).resolve()

    def effective(self) -> dict[str, Any]:
        """The whole effective config (defaults filled in) as TOML-able data."""
        out: dict[str, Any] = {
            "daemon": options_to_dict(self.daemon),
            "navigation": options_to_dict(self.navigation),
            "deadline": options_to_dict(self.deadline),
        }
        if self.safety is not None:
            out["safety"] = options_to_dict(self.safety)
        if self.api is not None:
            out["api"] = options_to_dict(self.api)
        for slot, sel in self.slots.items():
            out[slot] = {"use": sel.name, sel.name: options_to_dict(sel.options)}
        out["output"] = {"use": [s.name for s in self.outputs], **{s.name: options_to_dict(s.options) for s in self.outputs}}
        for name, value in self.settings.items():
            out[name] = options_to_dict(value) if dataclasses.is_dataclass(value) else value
        return out

    def plugin_versions(self) -> dict[str, str]:
        sels = list(self.slots.values()) + self.outputs
        return {f"{s.info.kind}.{s.name}": f"{s.info.origin} {s.info.version}".strip() for s in sels}


def read_toml(path: Path) -> dict[str, Any]:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file ({e.strerror})") from None
    try:
        return tomllib.loads(data.decode("utf-8"))
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a text file (expected TOML)") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None


def load_config(path: str | Path | None, *, extra_plugins: tuple[Any, ...] = (), raw: dict[str, Any] | None = None) -> Config:
    """Read and validate a config file (or ``raw`` data, reported as coming from ``path``)."""
    p = Path(path) if path is not None else None
    if raw is None:
        if p is None:
            raise ConfigError("no config file given")
        raw = read_toml(p)
    file = str(p) if p is not None else "<config>"
    sections = dict(raw)
    daemon = build_options(DaemonOptions, _table(sections.pop("daemon", {}), "daemon", file), where="daemon", file=file)
    pm = make_plugin_manager(autoload=daemon.autoload_plugins, block=daemon.block_plugins, extra=extra_plugins)
    catalogue = Catalogue(pm)
    everywhere: set[str] = set()
    for info in catalogue.all():
        everywhere |= set(getattr(info.cls, "settings_sections", None) or {})
    valid_tables = set(CORE_SECTIONS) | {"safety", "api", "output", *SINGLE_SLOTS} | everywhere
    for name in sections:
        if name not in valid_tables:
            raise ConfigError(f"{file}: table [{name}] is unknown; valid tables: {', '.join(sorted(valid_tables))}")
    navigation = build_options(NavigationOptions, _table(sections.pop("navigation", {}), "navigation", file), where="navigation", file=file)
    deadline = build_options(DeadlineOptions, _table(sections.pop("deadline", {}), "deadline", file), where="deadline", file=file)
    safety_raw = _table(sections.pop("safety", {}), "safety", file)
    from vistad.safety import SafetyOptions

    safety = build_options(SafetyOptions, safety_raw, where="safety", file=file)
    from vistad.io.api import ApiOptions

    api = build_options(ApiOptions, _table(sections.pop("api", {}), "api", file), where="api", file=file)

    slots: dict[str, Selection] = {}
    # what the file names is checked first, so a typo there is reported before a missing slot
    missing = []
    for slot in SINGLE_SLOTS:
        table = _table(sections.pop(slot, None), slot, file)
        if table is None or "use" not in table:
            missing.append((slot, table))
            continue
        slots[slot] = _select(slot, slot, table, catalogue, file)
    out_table = _table(sections.pop("output", None), "output", file) or {"use": ["null"]}
    use = out_table.get("use", ["null"])
    if isinstance(use, str):
        use = [use]
    if not isinstance(use, list) or not all(isinstance(u, str) for u in use) or not use:
        raise ConfigError(f"{file}: [output] use = {use!r}: expected a plugin name or a list of names; choices: {', '.join(catalogue.names('output'))}")
    if len(set(use)) != len(use):
        raise ConfigError(f"{file}: [output] use = {use!r}: a name appears twice")
    extra_keys = set(out_table) - {"use"} - set(use)
    if extra_keys:
        raise ConfigError(f"{file}: [output] key '{sorted(extra_keys)[0]}' is unknown; expected 'use' and one table per used output ({', '.join(use)})")
    outputs = [_select("output", "output", {"use": name, **({name: out_table[name]} if name in out_table else {})}, catalogue, file) for name in use]
    for slot, table in missing:
        default = _default_use(slot, catalogue)
        if default is None:
            raise ConfigError(f"{file}: [{slot}] use is required; choices: {', '.join(catalogue.names(slot)) or '(none installed)'}")
        slots[slot] = _select(slot, slot, {"use": default, **(table or {})}, catalogue, file)

    # tables that the selected plugins declare (e.g. the simulated bench's [sim])
    declared: dict[str, type] = {}
    for sel in list(slots.values()) + outputs:
        for name, cls in (getattr(sel.info.cls, "settings_sections", None) or {}).items():
            declared[name] = cls
    settings: dict[str, Any] = {}
    for name, cls in declared.items():
        settings[name] = build_options(cls, _table(sections.pop(name, {}), name, file), where=name, file=file)
    # what is left belongs to plugins that are installed but not selected: kept, not validated
    slots = {k: slots[k] for k in SINGLE_SLOTS}
    return Config(p, daemon, navigation, deadline, safety, api, slots, outputs, settings, catalogue)


def _default_use(slot: str, catalogue: Catalogue) -> str | None:
    defaults = {"rotor": "null", "actuation": "rotation", "localizer": "milestone", "detector": "blob", "imaging": "fixed"}
    name = defaults.get(slot)
    return name if name is not None and catalogue.get(slot, name) is not None else None


def _table(value: Any, where: str, file: str) -> Any:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ConfigError(f"{file}: '{where}' must be a table ([{where}]), got {value!r}")
    return value


def _select(kind: str, where: str, table: dict[str, Any], catalogue: Catalogue, file: str) -> Selection:
    use = table.get("use")
    choices = ", ".join(catalogue.names(kind)) or "(none installed)"
    if not isinstance(use, str):
        raise ConfigError(f"{file}: [{where}] use = {use!r}: expected a plugin name; choices: {choices}")
    info = catalogue.get(kind, use)
    if info is None:
        raise ConfigError(f"{file}: [{where}] use = {use!r}: unknown {kind} plugin; choices: {choices}")
    for key in table:
        if key != "use" and key != use:
            if catalogue.get(kind, key) is not None:
                continue  # options for a plugin that is not selected: allowed, ignored (lets users keep tables while switching)
            raise ConfigError(f"{file}: [{where}] key '{key}' is unknown; expected 'use' or a {kind} plugin's table ({choices})")
    opts = build_options(info.cls.Options, _table(table.get(use, {}), f"{where}.{use}", file), where=f"{where}.{use}", file=file)
    return Selection(info, opts)


def dump_toml(data: dict[str, Any]) -> str:
    """A small TOML writer for the effective config (tables, scalars, lists, inline tables)."""
    lines: list[str] = []

    def scalar(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(scalar(x) for x in v) + "]"
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {scalar(x)}" for k, x in v.items()) + " }"
        return '"' + str(v) + '"'

    def emit(prefix: str, table: dict[str, Any]) -> None:
        plain = {k: v for k, v in table.items() if not (isinstance(v, dict) and _is_subtable(k, table))}
        subs = {k: v for k, v in table.items() if k not in plain}
        if plain or not subs:
            lines.append(f"[{prefix}]")
            for k, v in plain.items():
                lines.append(f"{k} = {scalar(v)}")
            lines.append("")
        for k, v in subs.items():
            emit(f"{prefix}.{k}", v)

    def _is_subtable(key: str, table: dict[str, Any]) -> bool:
        use = table.get("use")
        return key == use or (isinstance(use, list) and key in use)

    for name, table in data.items():
        emit(name, table)
    return "\n".join(lines)
