"""``vistad check-config``'s checks beyond the schema: build every plugin as ``vistad run``
would (files opened, models loaded, no hardware started: no socket bound, no capture opened,
no arm moved) and warn about combinations that validate but cannot work.

The same functions serve start-up: :func:`config_warnings` before the daemon starts,
:func:`detector_latency_warning` after the detector's warm-up, :func:`check_imaging` when the
pipeline binds the imaging policy (so check-config refuses exactly what ``run`` refuses).
"""

from __future__ import annotations

import statistics
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from vistad.bus import Bus
from vistad.clock import MonotonicClock
from vistad.config import Config
from vistad.errors import ConfigError, InputError
from vistad.options import options_to_dict
from vistad.protocols import PluginContext, Predictor, capability
from vistad.types import Fault

log = structlog.get_logger("vistad.checks")

DETECT_SAMPLES = 5


@dataclass
class Built:
    """The plugins of one config, constructed (not started)."""

    ctx: PluginContext
    plugins: dict[str, Any] = field(default_factory=dict)  # "detector.blob" -> instance
    faults: list[Fault] = field(default_factory=list)


def make_context(cfg: Config, shared: dict[str, Any] | None = None) -> PluginContext:
    """The PluginContext ``vistad run`` builds: the twin and registration loaded and checked."""
    nav = cfg.navigation
    twin = projection = None
    if nav.twin:
        from vistad.twin.model import Twin

        from vistad.twin.route import navigation_twin  # [navigation] target: the route twin, as the daemon builds it (#17)

        twin = navigation_twin(Twin.load(cfg.resolve(nav.twin)), nav.target, source=str(cfg.path), aim_mm=nav.junction_aim_mm)
    if nav.registration:
        from vistad.twin.projection import load_registration, registration_meta

        reg_path = cfg.resolve(nav.registration)
        projection = load_registration(reg_path, twin=twin)  # as the daemon: the twin in front of the source
        rms = registration_meta(reg_path).get("rms_px")
        if isinstance(rms, (int, float)) and rms > nav.max_registration_rms_px:
            raise InputError(
                f"{reg_path}: registration RMS {rms:.2f} px is above navigation.max_registration_rms_px = "
                f"{nav.max_registration_rms_px} px; re-register (vistad register) before navigating"
            )
    faults: list[Fault] = []
    return PluginContext(
        clock=MonotonicClock(), bus=Bus(), report_fault=faults.append, twin=twin, projection=projection,
        roi_px=tuple(nav.roi_px) if nav.roi_px else None,  # type: ignore[arg-type]
        config_path=cfg.path, settings=dict(cfg.settings), shared=shared if shared is not None else {},
        effective_config=cfg.effective(),
    )


def build_plugins(cfg: Config) -> Built:
    """Construct every selected plugin in the daemon's order. A plugin's own InputError (a
    missing model file, a bad option combination) propagates as the one-line error ``run``
    would print; constructors never start hardware (that is ``start()``)."""
    ctx = make_context(cfg)
    built = Built(ctx)
    made: dict[str, Any] = {}
    for slot in ("source", "detector", "localizer", "actuation", "rotor", "imaging"):
        if slot not in cfg.slots:
            continue
        sel = cfg.selection(slot)
        made[slot] = built.plugins[f"{slot}.{sel.name}"] = _create(sel, ctx, slot)
    for sel in cfg.outputs:
        built.plugins[f"output.{sel.name}"] = _create(sel, ctx, "output")
    if made.get("imaging") is not None and made.get("source") is not None:
        check_imaging(cfg, made["imaging"], made["source"], made["localizer"])
    return built


def key_origin(cfg: Config, dotted: str) -> str:
    """Where ``dotted`` (e.g. ``imaging.adaptive.floor_hz``) was set, for an error: the file,
    ``--set``, the built-in default; ``the config`` when the config kept no origins (one file
    loaded directly)."""
    origins = getattr(cfg, "origins", None) or {}
    if not origins:
        return "from the config"
    who = origins.get(dotted)
    if who is None:
        return "the default"
    base = cfg.layers[0] if len(cfg.layers) > 1 else None
    return "from the built-in bench" if who == base else f"from {who}"


def check_imaging(cfg: Config, imaging: Any, source: Any, localizer: Any) -> None:
    """Refuse an imaging policy the rest of the config cannot serve (a ConfigError naming each
    key and where it came from). The one check of ``check-config`` (:func:`build_plugins`) and
    of ``run`` (the pipeline, before it hands the policy's gate to the source)."""
    im_name = imaging.name
    im_use = f'[imaging] use = "{im_name}" ({key_origin(cfg, "imaging.use")})'
    predicts = bool(capability(localizer, "localizer", "predicts"))
    if imaging.requires_prediction:
        if not predicts:
            raise ConfigError(f'{im_use} needs a localizer that predicts (kalman); [localizer] use = "{localizer.name}" '
                              f'({key_origin(cfg, "localizer.use")}) does not')
        if not isinstance(localizer, Predictor):
            raise ConfigError(f'{im_use}: [localizer] use = "{localizer.name}" declares predicts = True but has no predict(t) '
                              "(a plugin bug: report it to the plugin's author)")
    if imaging.requires_pulse_requests and not capability(source, "source", "accepts_pulse_requests"):
        raise ConfigError(
            f'{im_use} needs a source that accepts pulse requests (sim, or a C-arm on an external exposure trigger: '
            f'docs/imaging.md); [source] use = "{source.name}" ({key_origin(cfg, "source.use")}) does not'
        )
    gap = float(imaging.max_interval_s())
    stale = cfg.navigation.max_stale_s
    if not gap <= stale / 2.0:
        # name the rates that leave the gap (adaptive: floor_hz navigating, idle_hz waiting)
        opts = options_to_dict(cfg.selection("imaging").options)  # the validated [imaging.<name>] table
        rates = [(k, float(opts[k])) for k in ("floor_hz", "idle_hz") if isinstance(opts.get(k), (int, float))]
        slow = [(k, v) for k, v in rates if not (v > 0 and 1.0 / v <= stale / 2.0)]
        named = ", ".join(f"{k} = {v:g} ({key_origin(cfg, f'imaging.{im_name}.{k}')})" for k, v in slow)
        raise ConfigError(
            f"[imaging.{im_name}] {named + ' ' if named else ''}leaves up to {gap:.2f} s between pulses while the beam is on; "
            f"expected at most half of navigation.max_stale_s = {stale:g} s ({key_origin(cfg, 'navigation.max_stale_s')}), "
            f"or the state goes stale and start, resume or navigation cannot go on: raise "
            f"{' and '.join(k for k, _ in slow) or 'its pulse rates'} to at least {2.0 / stale:g} Hz"
        )


def _create(sel: Any, ctx: PluginContext, slot: str) -> Any:
    try:
        return sel.create(ctx)
    except InputError:
        raise
    except (ValueError, TypeError, OSError) as e:  # a plugin's complaint about its inputs
        where = f"{ctx.config_path or 'config'}: [{slot}.{sel.name}]" if slot != "output" else f"{ctx.config_path or 'config'}: [output.{sel.name}]"
        raise InputError(f"{where}: {e}") from None


def config_warnings(cfg: Config) -> list[str]:
    """Combinations that validate but cannot work (each a sentence naming the option)."""
    out: list[str] = []
    api = cfg.api
    if cfg.navigation.start == "on-request" and (api is None or not api.enabled):
        out.append(
            "[navigation] start = \"on-request\" waits for an arm + start request, but [api] enabled = false: "
            "nothing can send one (set [api] enabled = true and use `vistad ctl start`, or start = \"auto\" on a bench)"
        )
    return out


def measure_detector(detector: Any, ctx: PluginContext, samples: int = DETECT_SAMPLES) -> float:
    """Median ms of ``detect`` on a blank frame of the registration's size (a built detector is warm)."""
    w, h = 1024, 1024
    if ctx.projection is not None and getattr(ctx.projection, "image_size", None):
        w, h = (int(x) for x in ctx.projection.image_size)
    img = np.full((h, w), 128, np.uint8)  # detectors warm up in __init__ (there is no warm-up hook)
    clock = ctx.clock
    times = []
    for _ in range(samples):
        t0 = clock.now()
        detector.detect(img, None)
        times.append((clock.now() - t0) * 1000.0)
    return float(statistics.median(times))


def detector_latency_warning(cfg: Config, detect_ms: float, measured: str = f"median of {DETECT_SAMPLES}") -> str | None:
    """A warning when the detector alone takes more than the frame budget on this machine."""
    budget = cfg.deadline.budget_ms
    if detect_ms <= budget:
        return None
    name = cfg.selection("detector").name
    return (
        f"[detector] use = {name!r} took {detect_ms:.1f} ms per frame here ({measured}), more than "
        f"[deadline] budget_ms = {budget:g}: navigation would HOLD then SAFE_STOP on deadline misses; "
        f"raise [deadline] budget_ms, choose a faster detector ([detector] use = \"blob\"), or lower its cost "
        f"with its [detector.{name}] options (for yolo: a smaller crop_px, spin = false; docs/detection.md)"
    )


class DetectorLatencyWatch:
    """Start-up's half of the detector check (``vistad run``): a status hook that, once this
    run's detector has answered ``samples`` frames, logs :func:`detector_latency_warning` once
    with their median (the real frames on this machine, after the warm-up), before the deadline
    monitor's HOLD and SAFE_STOP say it less plainly."""

    def __init__(self, daemon: Any, samples: int = DETECT_SAMPLES) -> None:
        self.daemon = daemon
        self.samples = samples
        self.warning: str | None = None
        self.done = False

    def __call__(self, _snapshot: dict[str, Any]) -> None:
        if self.done:
            return
        stats = self.daemon.deadline.stats.get("detect")
        if stats is None or stats.count < self.samples:
            return
        self.done = True
        p50 = stats.run_summary()["p50"]
        self.warning = detector_latency_warning(self.daemon.config, p50, f"median of this run's first {stats.count} frames")
        if self.warning:
            log.warning("detector_too_slow", warning=self.warning)


__all__ = ["Built", "DetectorLatencyWatch", "build_plugins", "check_imaging", "key_origin", "make_context", "config_warnings", "measure_detector", "detector_latency_warning"]
