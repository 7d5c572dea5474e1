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

Layers (``vistad run -c base.toml -c site.toml --set section.key=value``, :func:`load_layered`):
the built-in simulated bench first (unless ``[daemon] base = "none"``), then each file, then each
``--set``; tables merge key by key, any other value replaces. A path value (keys in
:data:`PATH_KEYS`) is resolved against the folder of the file that wrote it (``--set``: the
working folder), so a layer can be moved with its files; an error names the layer that set the
key. :func:`load_config` reads one file alone (tests, reload of a single file).

Plugins may declare extra top-level tables they need (``settings_sections`` on the class, e.g.
the simulated bench's ``[sim]``); those are validated only when the plugin is selected.
Every problem is one :class:`~vistad.errors.ConfigError` line naming the file, the key and the
valid choices.
"""

from __future__ import annotations

import dataclasses
import ipaddress
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vistad.errors import ConfigError
from vistad.options import build_options, option_fields, options_to_dict, shown
from vistad.protocols import capability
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
    summary: str | None = field(default=None, metadata={"help": "write the run summary JSON here (relative to the file that names it)", "path": True})
    base: str = field(default="bench", metadata={"choices": ("bench", "none"), "help": "the layer under the command line's -c files: the built-in simulated bench, or none (every table in your files)"})


@dataclass(frozen=True)
class NavigationOptions:
    twin: str | None = field(default=None, metadata={"help": "TWIN.json (relative to the file that names it)", "path": True, "must_exist": True})
    registration: str | None = field(default=None, metadata={"help": "REG.json (relative to the file that names it)", "path": True, "must_exist": True})
    roi_px: tuple[float, ...] | None = field(default=None, metadata={"help": "[u0, v0, u1, v1] region of interest"})
    max_registration_rms_px: float = field(default=2.0, metadata={"min": 0.0})
    start: str = field(default="on-request", metadata={"choices": ("on-request", "auto"), "help": "start navigating only on an explicit request, or as soon as localized and the outputs are ready"})
    max_stale_s: float = field(default=1.0, metadata={"min": 0.0, "help": "no accepted detection for this long while navigating -> HOLD"})
    hold_recovers: bool = field(default=True, metadata={"help": "resume after a HOLD once its cause clears (else wait for a request)"})
    # vessel trees (#17, docs/trees.md): with a branched twin, the route to navigate
    target: int | str | None = field(default=None, metadata={"help": 'route target in a branched twin: a node id or "X,Y,Z" (twin mm); the route from the inlet is built at start-up'})
    junction_aim_mm: float = field(default=5.0, metadata={"min": 0.0, "max": 50.0, "help": "on a route: aim the field along the taken branch over this stretch before each junction (0: off)"})
    off_route: str = field(default="hold", metadata={"choices": ("hold", "reverse"), "help": "a wrong turn at a junction: HOLD, or back the robot to the junction and retry"})
    off_route_retries: int = field(default=3, metadata={"min": 0, "max": 20, "help": "with off_route = reverse: wrong turns recovered at most this often, then SAFE_STOP"})

    def __post_init__(self) -> None:
        if self.target is not None:
            from vistad.errors import InputError
            from vistad.twin.route import parse_target

            try:
                parse_target(self.target, "", "target")
            except InputError as e:
                raise ValueError(str(e).removeprefix(": ")) from None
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
    # every wait has a deadline (vistad.loop.pipeline.Timeouts); unset = derived from budget_ms and max_stale_s
    source_timeout_s: float | None = field(default=None, metadata={"min": 0.001, "help": "no frame from the source for this long -> HOLD (default navigation.max_stale_s)"})
    detect_timeout_s: float | None = field(default=None, metadata={"min": 0.001, "help": "a detector call not back by then is abandoned -> HOLD (default 10 budgets, at most max_stale_s / 2)"})
    localize_timeout_s: float | None = field(default=None, metadata={"min": 0.001, "help": "the same for a localizer update"})
    actuate_timeout_s: float | None = field(default=None, metadata={"min": 0.001, "help": "the same for an actuation decision"})
    output_timeout_s: float | None = field(default=None, metadata={"min": 0.0001, "help": "an output's submit taking longer -> HOLD (default one budget)"})
    stage_timeouts_safe_stop_after: int = field(default=3, metadata={"min": 1, "help": "consecutive timeouts of one stage -> SAFE_STOP"})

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
    layers: list[str] = field(default_factory=list)      # the files (and "--set") merged, base first
    origins: dict[str, str] = field(default_factory=dict)  # dotted key -> the layer that set it last
    # what load_layered was given (files, --set items, base), so a reload reads the same layers
    layer_args: tuple[tuple[Path, ...], tuple[str, ...], bool] | None = None
    faults: list[Any] = field(default_factory=list)  # vistad.faults.FaultSpec, simulated bench only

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
        everywhere |= set(capability(info.cls, info.kind, "settings_sections") or {})
    valid_tables = set(CORE_SECTIONS) | {"safety", "api", "output", "cell", "faults", *SINGLE_SLOTS} | everywhere
    for name in sections:
        if name not in valid_tables:
            raise ConfigError(f"{file}: table {_bracket(name)} is unknown; valid tables: {', '.join(sorted(valid_tables))}")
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
    # tables for outputs that are installed but not used are kept, not validated (as for the
    # single slots): a site layer may drop "sim_robot" from use and keep the base's table
    extra_keys = {k for k in set(out_table) - {"use"} - set(use) if catalogue.get("output", k) is None}
    if extra_keys:
        raise ConfigError(f"{file}: [output] key {shown(sorted(extra_keys)[0])} is unknown; expected 'use' and one table per used output ({', '.join(use)})")
    outputs = [_select("output", "output", {"use": name, **({name: out_table[name]} if name in out_table else {})}, catalogue, file) for name in use]
    for slot, table in missing:
        default = _default_use(slot, catalogue)
        if default is None:
            raise ConfigError(f"{file}: [{slot}] use is required; choices: {', '.join(catalogue.names(slot)) or '(none installed)'}")
        slots[slot] = _select(slot, slot, {"use": default, **(table or {})}, catalogue, file)

    # tables that the selected plugins declare (e.g. the simulated bench's [sim])
    declared: dict[str, type] = {}
    for sel in list(slots.values()) + outputs:
        for name, cls in (capability(sel.info.cls, sel.info.kind, "settings_sections") or {}).items():
            declared[name] = cls
    settings: dict[str, Any] = {}
    from vistad.cell.options import CellOptions  # [cell]: the physical cell (vistad cell check / touch)

    settings["cell"] = build_options(CellOptions, _table(sections.pop("cell", {}), "cell", file), where="cell", file=file)
    for name, cls in declared.items():
        settings[name] = build_options(cls, _table(sections.pop(name, {}), name, file), where=name, file=file)
    # what is left belongs to plugins that are installed but not selected: kept, not validated
    slots = {k: slots[k] for k in SINGLE_SLOTS}
    from vistad.faults.spec import parse_faults

    faults = parse_faults(sections.pop("faults", None), file, source=slots["source"].info, outputs=[o.name for o in outputs] + [slots["rotor"].name],
                          detector_executor=daemon.detector_executor)
    cfg = Config(p, daemon, navigation, deadline, safety, api, slots, outputs, settings, catalogue, faults=faults)
    if faults and real_hardware(cfg):  # a simulated C-arm in front of a real arm or motor: no faults
        raise ConfigError(f"{file}: [[faults]] refused: this config moves real hardware ({real_hardware(cfg)[0]}); "
                          "faults are injected only on the simulated bench; remove the [[faults]] tables")
    _check_start(cfg, file)
    return cfg


# -- real hardware ------------------------------------------------------------------------------
def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def real_arm(cfg: Config) -> list[str]:
    """Why this config moves a real arm (each reason names the key); empty when every arm
    output is simulated. ``fri`` is simulated only beside ``sim_robot`` with a loopback
    ``controller_host``; any other arm output (``controls_arm``) only if its class declares
    ``simulated = True``."""
    names = [o.name for o in cfg.outputs]
    out: list[str] = []
    for sel in cfg.outputs:
        if not capability(sel.info.cls, "output", "controls_arm"):
            continue
        if sel.name == "fri":
            host = str(sel.options.controller_host)
            if "sim_robot" not in names:
                out.append(f"[output] use = {names!r} has 'fri' without 'sim_robot': a real controller at [output.fri] controller_host = {host!r}")
            elif not _is_loopback(host):
                out.append(f"[output.fri] controller_host = {host!r} is not the loopback 'sim_robot'")
        elif not capability(sel.info.cls, "output", "simulated"):
            out.append(f"[output] use has {sel.name!r}, an arm output not declared simulated")
    return out


def real_hardware(cfg: Config) -> list[str]:
    """Why this config moves real hardware: :func:`real_arm`, or a rotor whose class does not
    declare ``simulated = True`` (a motor spinning the magnet)."""
    out = real_arm(cfg)
    rotor = cfg.slots.get("rotor")
    if rotor is not None and not capability(rotor.info.cls, "rotor", "simulated"):
        out.append(f"[rotor] use = {rotor.name!r} drives a real motor")
    return out


def _check_start(cfg: Config, file: str) -> None:
    """The arm never moves on start-up without an explicit request: ``start = "auto"`` (the
    simulated bench's own start request) is refused whenever something real would move."""
    if cfg.navigation.start != "auto":
        return
    real = real_hardware(cfg)
    if real:
        raise ConfigError(
            f"{file}: [navigation] start = 'auto': refused, this config moves real hardware ({real[0]}) and the arm "
            f"must not move without an explicit request; set [navigation] start = \"on-request\" in your config "
            f"(then `vistad ctl arm` and `vistad ctl start`, or the dashboard)"
        )


# -- layers ------------------------------------------------------------------------------------------
# Keys whose string values are paths, resolved against the folder of the file that names them
# (a plugin marks its own with metadata={"path": True}; these names cover the built-ins).
PATH_KEYS = frozenset({"twin", "registration", "path", "model", "token_file", "summary", "fiducials_file", "cell", "plan"})
SET_LAYER = "--set"
# Inline tables that are ONE value (a pose: position + quaternion OR rpy): a later layer replaces
# them whole; merged key by key, an rpy_deg over the base's quaternion_wxyz would give both.
VALUE_TABLES = frozenset({"base_from_twin", "flange_to_magnet"})


def builtin_etc() -> Path:
    """The folder holding the built-in bench (vistad.toml, examples/, phantoms/): ``etc/`` beside
    the package in a source checkout, ``vistad/etc/`` inside an installed wheel."""
    pkg = Path(__file__).resolve().parent
    for d in (pkg / "etc", pkg.parent / "etc"):
        if (d / "vistad.toml").is_file():
            return d
    raise ConfigError(f"the built-in bench config is missing (looked in {pkg / 'etc'} and {pkg.parent / 'etc'}); reinstall vistad")


def builtin_bench() -> Path:
    return builtin_etc() / "vistad.toml"


# what the bench WRITES: (table path, key). In a source checkout its `../out/...` is the repo's
# out/; inside an installed package that would be site-packages (read-only on a system install)
BENCH_WRITES = ((("output", "recording"), "path"), (("daemon",), "summary"))


def bench_layer(bench: Path, written: dict[str, str] | None = None) -> dict[str, Any]:
    """The built-in bench as a layer, paths resolved; run from an installed package (no
    checkout), the files it writes go to ``out/`` in the working folder instead."""
    layer = resolve_layer_paths(read_toml(bench), bench.parent, written)
    if bench.parent != Path(__file__).resolve().parent / "etc":
        return layer  # a source checkout: etc/../out is the repository's out/
    for tables, key in BENCH_WRITES:
        t: Any = layer
        for name in tables:
            t = t.get(name) if isinstance(t, dict) else None
        if isinstance(t, dict) and isinstance(t.get(key), str) and t[key]:
            t[key] = str(Path.cwd() / "out" / Path(t[key]).name)
    return layer


def merge_into(base: dict[str, Any], layer: dict[str, Any], origin: str, origins: dict[str, str], prefix: str = "") -> None:
    """Deep-merge ``layer`` into ``base``: tables merge key by key, everything else (values,
    lists, arrays of tables, the one-value tables of :data:`VALUE_TABLES`) replaces. ``origins``
    records which layer set each leaf."""
    for k, v in layer.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and isinstance(base.get(k), dict) and k not in VALUE_TABLES:
            merge_into(base[k], v, origin, origins, key + ".")
        else:
            for stale in [o for o in origins if o.startswith(key + ".")]:
                del origins[stale]
            base[k] = _deepcopy(v)
            for sub in _leaf_keys(v, key):
                origins[sub] = origin
            origins[key] = origin


def _leaf_keys(v: Any, key: str) -> list[str]:
    if isinstance(v, dict) and key.rpartition(".")[2] not in VALUE_TABLES:
        return [x for k, sub in v.items() for x in _leaf_keys(sub, f"{key}.{k}")]
    return [key]


def _deepcopy(v: Any) -> Any:
    if isinstance(v, dict):
        return {k: _deepcopy(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_deepcopy(x) for x in v]
    return v


def resolve_layer_paths(table: dict[str, Any], folder: Path, written: dict[str, str] | None = None, prefix: str = "") -> dict[str, Any]:
    """A copy of ``table`` with relative path values made absolute against ``folder``;
    ``written`` collects what the file said (dotted key -> value) for error messages."""
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out[k] = resolve_layer_paths(v, folder, written, f"{prefix}{k}.")
        elif isinstance(v, list):
            out[k] = [resolve_layer_paths(x, folder, written, f"{prefix}{k}.") if isinstance(x, dict) else x for x in v]
        elif k in PATH_KEYS and isinstance(v, str) and v.startswith("~"):
            out[k] = str(Path(v).expanduser())
        elif k in PATH_KEYS and isinstance(v, str) and v and not Path(v).is_absolute():
            out[k] = os.path.normpath(os.path.join(str(folder), v))
            if written is not None:
                written[prefix + k] = v
        else:
            if written is not None and k in PATH_KEYS:
                written.pop(prefix + k, None)
            out[k] = v
    return out


def parse_set(item: str) -> dict[str, Any]:
    """``section.key=value`` -> nested table; the value is TOML (``3``, ``true``, ``"x"``,
    ``[1, 2]``), or a bare word taken as a string."""
    key, sep, value = item.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not sep or len(parts) < 2 or not all(p.strip() for p in parts):
        raise ConfigError(f"--set {item!r}: expected section.key=value (e.g. --set detector.use=yolo)")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    out: dict[str, Any] = {}
    cur = out
    for p in parts[:-1]:
        cur = cur.setdefault(p.strip(), {})
    cur[parts[-1].strip()] = parsed
    return out


def load_layers(files: list[Path] | tuple[Path, ...], sets: list[str] | tuple[str, ...] = (), *, base: bool = True,
                written: dict[str, str] | None = None) -> tuple[dict[str, Any], dict[str, str], list[str]]:
    """Merge the built-in bench (when ``base`` and the files do not say ``[daemon] base =
    "none"``), each file in order, then each ``--set``. Returns (raw, origins, layers);
    ``written`` collects the relative path values as the user wrote them (for messages)."""
    user: list[tuple[str, dict[str, Any]]] = []
    for f in files:
        f = Path(f)
        is_bench = f.is_file() and f.resolve() == builtin_bench().resolve()
        user.append((str(f), bench_layer(f.resolve(), written) if is_bench else resolve_layer_paths(read_toml(f), f.resolve().parent, written)))
    cwd = Path.cwd()
    for item in sets:
        user.append((SET_LAYER, resolve_layer_paths(parse_set(item), cwd, written)))
    want_base = base
    for name, layer in user:
        b = (layer.get("daemon") or {}).get("base") if isinstance(layer.get("daemon"), dict) else None
        if b is not None:
            if b not in ("bench", "none"):
                raise ConfigError(f"{name}: [daemon] base = {b!r}: expected one of 'bench', 'none'")
            want_base = b == "bench" and base
    raw: dict[str, Any] = {}
    origins: dict[str, str] = {}
    layers: list[str] = []
    if want_base:
        bench = builtin_bench()
        if not any(Path(n).resolve() == bench.resolve() for n, _ in user if n != SET_LAYER):
            merge_into(raw, bench_layer(bench), str(bench), origins)
            layers.append(str(bench))
    for name, layer in user:
        for t, v in layer.items():
            if not isinstance(v, dict) and not (isinstance(v, list) and all(isinstance(x, dict) for x in v)):
                raise ConfigError(f"{name}: top-level key {shown(t)} = {v!r}: expected a table ({_bracket(t)})")
        merge_into(raw, layer, name, origins)
        layers.append(name)
    return raw, origins, layers


_KEY_IN_ERROR = re.compile(r"^<layers>: \[([\w.]+)\](?: key '(\w+)'| (\w+)(?:\[\d+\])? =| use)?")


def load_layered(files: list[Path] | tuple[Path, ...], sets: list[str] | tuple[str, ...] = (), *, base: bool = True,
                 extra_plugins: tuple[Any, ...] = ()) -> Config:
    """The config of ``vistad run -c A -c B --set k=v``: layers merged (later wins), paths
    resolved against the file naming them, validated once; an error names the layer that set
    the offending key."""
    written: dict[str, str] = {}
    raw, origins, layers = load_layers(files, sets, base=base, written=written)
    try:
        cfg = load_config("<layers>", extra_plugins=extra_plugins, raw=raw)
    except ConfigError as e:
        raise ConfigError(_attribute(str(e), origins, layers)) from None
    last_file = next((Path(n) for n in reversed(layers) if n != SET_LAYER), None)
    cfg.path = last_file
    cfg.layers = layers
    cfg.origins = origins
    cfg.layer_args = (tuple(Path(f) for f in files), tuple(sets), base)
    _check_paths(cfg, origins, written)
    _check_base_source(cfg, origins, layers)
    return cfg


def reload_config(cfg: Config, *, extra_plugins: tuple[Any, ...] = ()) -> Config:
    """The same layers read again (``systemctl reload``, POST /api/reload); a config built by
    :func:`load_config` from one file reads that file again."""
    if cfg.layer_args is None:
        return load_config(cfg.path, extra_plugins=extra_plugins)
    files, sets, base = cfg.layer_args
    return load_layered(files, sets, base=base, extra_plugins=extra_plugins)


def _attribute(msg: str, origins: dict[str, str], layers: list[str]) -> str:
    m = _KEY_IN_ERROR.match(msg)
    where = layers[-1] if layers else "<config>"
    if m:
        section, key = m.group(1), m.group(2) or m.group(3) or "use"
        dotted = f"{section}.{key}"
        # a cross-field error ("safe_stop_after_misses must be >= ...") names no one key: blame
        # the LAST layer that set something in the section, the one that broke it
        in_section = {o for k, o in origins.items() if k.startswith(section + ".") or k == section}
        rank = {name: i for i, name in enumerate(layers)}
        where = origins.get(dotted) or max(in_section, key=lambda o: rank.get(o, -1), default=where)
    return msg.replace("<layers>", where, 1)


def _check_paths(cfg: Config, origins: dict[str, str], written: dict[str, str]) -> None:
    for f, _hint in option_fields(NavigationOptions):
        if not (f.metadata or {}).get("must_exist"):
            continue
        value = getattr(cfg.navigation, f.name)
        if not value:
            continue
        p = cfg.resolve(value)
        if not p.is_file():
            origin = origins.get(f"navigation.{f.name}", "<config>")
            said = written.get(f"navigation.{f.name}", value)
            raise ConfigError(f"{origin}: [navigation] {f.name} = {said!r}: file not found: {p} (relative paths are resolved against the folder of the file that names them)")


# What a real arm's config must say itself when its first layer is a simulated bench (the built-in
# one, or a `vistad init` copy of it): the bench's values describe the simulated cell (its C-arm,
# phantom and registration, the emulator's addresses, the simulated robot's pose and workspace,
# a timeout loosened for a loaded PC) and would be wrong, or dangerous, on a real arm.
SIM_BASE_KEYS = (
    "source.use", "rotor.use", "navigation.twin", "navigation.registration",
    "safety.workspace_min_mm", "safety.workspace_max_mm",
    "output.fri.controller_host", "output.fri.controller_port", "output.fri.local_host",
    "output.fri.anchor", "output.fri.base_from_twin", "output.fri.free_twist", "output.fri.timeout_s",
)


def _is_simulated_layer(raw: dict[str, Any]) -> bool:
    """A layer that sets up the simulated bench: the simulated C-arm or the robot emulator."""
    src = raw.get("source")
    out = raw.get("output")
    use = out.get("use") if isinstance(out, dict) else None
    uses = [use] if isinstance(use, str) else (use if isinstance(use, list) else [])
    return (isinstance(src, dict) and src.get("use") == "sim") or "sim_robot" in uses


def _check_base_source(cfg: Config, origins: dict[str, str], layers: list[str]) -> None:
    """Never drive a real arm with the simulated bench's settings by omission: when a later
    layer makes the config drive a real arm, every key of :data:`SIM_BASE_KEYS` that the
    simulated first layer sets must be set again by a later layer."""
    if len(layers) < 2 or layers[0] == SET_LAYER:
        return
    real = real_arm(cfg)
    if not real:
        return
    base = layers[0]
    if not _is_simulated_layer(read_toml(Path(base))):
        return  # a real cell's own file under a small change: its values are the cell's
    inherited = [k for k in SIM_BASE_KEYS if origins.get(k) == base]
    if not inherited:
        return
    later = [n for n in layers[1:] if n != SET_LAYER]
    where = origins.get("output.use") if origins.get("output.use") not in (None, base) else (later[-1] if later else SET_LAYER)
    raise ConfigError(
        f"{where}: drives a real arm ({real[0]}) but takes {', '.join(inherited)} from the simulated bench layer "
        f"{base}; set each for the real cell in {where} (e.g. [source] use = \"capture\")"
    )


def _bracket(name: str) -> str:
    """``[name]`` for a table name in a message; escaped when it holds a newline (one line)."""
    return f"[{name}]" if name.isprintable() else f"[{shown(name)}]"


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
            raise ConfigError(f"{file}: [{where}] key {shown(key)} is unknown; expected 'use' or a {kind} plugin's table ({choices})")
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
