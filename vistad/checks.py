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

from vistad.bus import Bus
from vistad.clock import MonotonicClock
from vistad.config import Config
from vistad.errors import InputError
from vistad.protocols import PluginContext
from vistad.types import Fault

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


def detector_latency_warning(cfg: Config, detect_ms: float) -> str | None:
    """A warning when the detector alone takes more than the frame budget on this machine."""
    budget = cfg.deadline.budget_ms
    if detect_ms <= budget:
        return None
    name = cfg.selection("detector").name
    return (
        f"[detector] use = {name!r} took {detect_ms:.1f} ms per frame here (median of {DETECT_SAMPLES}), more than "
        f"[deadline] budget_ms = {budget:g}: navigation would HOLD then SAFE_STOP on deadline misses; "
        f"raise [deadline] budget_ms, choose a faster detector ([detector] use = \"blob\"), or lower its cost "
        f"(e.g. [detector.{name}] options, [daemon] detector_executor = \"process\")"
    )


__all__ = ["Built", "build_plugins", "make_context", "config_warnings", "measure_detector", "detector_latency_warning"]
