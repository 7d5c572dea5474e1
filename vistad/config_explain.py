"""``vistad check-config --explain``: every option of the effective config with its help,
unit, default, and whether (and by which layer) this config changed it."""

from __future__ import annotations

import dataclasses
from typing import Any

from vistad.config import Config
from vistad.options import _describe, _plain, option_fields

_UNITS = (("_mm_s", "mm/s"), ("_hz_s", "Hz/s"), ("_mgy", "mGy"), ("_mm", "mm"), ("_ms", "ms"), ("_hz", "Hz"),
          ("_deg", "deg"), ("_rad", "rad"), ("_px", "px"), ("_s", "s"))


def unit_of(name: str) -> str:
    """The unit a name declares by its suffix (``budget_ms`` -> ms), or ""."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


def _fmt(v: Any) -> str:
    from vistad.config import dump_toml

    return dump_toml({"x": {"v": _plain(v)}}).splitlines()[1][4:] if v is not None else "(none)"


def explain_options(obj: Any, where: str, cfg: Config) -> list[str]:
    lines = [f"[{where}]"]
    for f, hint in option_fields(type(obj)):
        value = getattr(obj, f.name)
        if f.default is not dataclasses.MISSING:
            default: Any = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            default = dataclasses.MISSING
        meta = f.metadata or {}
        origin = cfg.origins.get(f"{where}.{f.name}")
        base = cfg.layers[0] if len(cfg.layers) > 1 else None
        dflt = _fmt(default) if default is not dataclasses.MISSING else "(required)"
        if default is dataclasses.MISSING:
            changed = f"set by {origin}" if origin else "required"
        elif value != default:
            who = "the built-in bench" if origin == base else origin
            changed = f"CHANGED by {who} (default {dflt})" if origin != base else f"set by {who} (default {dflt})"
        else:
            changed = "default"
        unit = unit_of(f.name)
        bits = [_describe(hint)]
        if unit:
            bits.append(f"unit {unit}")
        if "choices" in meta:
            bits.append("one of " + ", ".join(repr(c) for c in meta["choices"]))
        if "min" in meta or "max" in meta:
            bits.append(f"range [{meta.get('min', '')}, {meta.get('max', '')}]")
        lines.append(f"{f.name} = {_fmt(value)}    # {changed}")
        if meta.get("help"):
            lines.append(f"    {meta['help']}")
        lines.append(f"    ({'; '.join(bits)})")
    lines.append("")
    return lines


def explain(cfg: Config) -> str:
    out: list[str] = [f"# layers (later wins): {' + '.join(cfg.layers) or str(cfg.path)}", ""]
    out += explain_options(cfg.daemon, "daemon", cfg)
    out += explain_options(cfg.navigation, "navigation", cfg)
    out += explain_options(cfg.deadline, "deadline", cfg)
    if cfg.safety is not None:
        out += explain_options(cfg.safety, "safety", cfg)
    if cfg.api is not None:
        out += explain_options(cfg.api, "api", cfg)
    for slot, sel in cfg.slots.items():
        out.append(f"[{slot}] use = {sel.name!r}    # {sel.info.summary() if hasattr(sel.info, 'summary') else ''}")
        out += explain_options(sel.options, f"{slot}.{sel.name}", cfg)
    out.append(f"[output] use = {[s.name for s in cfg.outputs]!r}")
    for sel in cfg.outputs:
        out += explain_options(sel.options, f"output.{sel.name}", cfg)
    for name, value in cfg.settings.items():
        if dataclasses.is_dataclass(value):
            out += explain_options(value, name, cfg)
    return "\n".join(out)
