"""``vistad check-config``'s checks beyond the schema: build every plugin as ``vistad run``
would (files opened, models loaded, no hardware started: no socket bound, no capture opened,
no arm moved) and warn about combinations that validate but cannot work.

The same functions serve start-up: :func:`config_warnings` before the daemon starts,
:func:`detector_latency_warning` after the detector's warm-up.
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
from vistad.errors import InputError
from vistad.protocols import PluginContext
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

        twin = Twin.load(cfg.resolve(nav.twin))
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
    )


def build_plugins(cfg: Config) -> Built:
    """Construct every selected plugin in the daemon's order. A plugin's own InputError (a
    missing model file, a bad option combination) propagates as the one-line error ``run``
    would print; constructors never start hardware (that is ``start()``)."""
    ctx = make_context(cfg)
    built = Built(ctx)
    for slot in ("source", "detector", "localizer", "actuation", "rotor"):
        sel = cfg.selection(slot)
        built.plugins[f"{slot}.{sel.name}"] = _create(sel, ctx, slot)
    for sel in cfg.outputs:
        built.plugins[f"output.{sel.name}"] = _create(sel, ctx, "output")
    return built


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
        f"(e.g. [detector.{name}] options, [daemon] detector_executor = \"process\")"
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


__all__ = ["Built", "DetectorLatencyWatch", "build_plugins", "make_context", "config_warnings", "measure_detector", "detector_latency_warning"]
