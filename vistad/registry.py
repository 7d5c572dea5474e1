"""The plugin manager and the catalogue of plugin classes by kind and name.

Built-ins are ordinary modules listed in :data:`DEFAULT_PLUGINS`, registered through the same
``pm.register(module)`` path as third-party modules found through the ``vistad`` entry-point
group. Entry-point autoload can be switched off (``autoload=False``, config
``daemon.autoload_plugins = false`` or env ``VISTAD_DISABLE_PLUGIN_AUTOLOAD=1``) and plugins can
be blocked by name. Duplicate names within a kind fail at start-up. The plugin manager comes
from a factory, never an import-time global.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from dataclasses import dataclass
from importlib import metadata
from typing import Any, Iterable

import pluggy

from vistad import __version__, hookspecs
from vistad.errors import ConfigError
from vistad.protocols import KINDS, missing_members

ENTRY_POINT_GROUP = "vistad"
AUTOLOAD_ENV = "VISTAD_DISABLE_PLUGIN_AUTOLOAD"

DEFAULT_PLUGINS: tuple[str, ...] = (
    "vistad.plugins.sources.video",
    "vistad.plugins.sources.capture",
    "vistad.plugins.sources.sim_carm",
    "vistad.plugins.detectors.blob",
    "vistad.plugins.detectors.yolo",
    "vistad.plugins.localizers.milestone",
    "vistad.plugins.localizers.kalman",
    "vistad.plugins.actuation.rotation",
    "vistad.plugins.actuation.margin",
    "vistad.plugins.actuation.continuous",
    "vistad.plugins.actuation.planned",
    "vistad.plugins.outputs.null",
    "vistad.plugins.outputs.recording",
    "vistad.plugins.outputs.fri",
    "vistad.plugins.rotors.null",
    "vistad.plugins.rotors.sim",
    "vistad.plugins.outputs.sim_robot",
    "vistad.plugins.rotors.cia402",
    "vistad.plugins.imaging.fixed",
    "vistad.plugins.imaging.adaptive",
)


@dataclass(frozen=True)
class PluginInfo:
    kind: str
    name: str
    cls: type
    origin: str    # "builtin" or the distribution / module that provided it
    version: str

    def summary(self) -> str:
        doc = (self.cls.__doc__ or "").strip().splitlines()
        return doc[0] if doc else ""


class Catalogue:
    """Plugin classes by kind and name, built once at start-up from a plugin manager."""

    def __init__(self, pm: pluggy.PluginManager) -> None:
        self.pm = pm
        self._by_kind: dict[str, dict[str, PluginInfo]] = {k: {} for k in KINDS}
        dist_of = {id(p): d for p, d in pm.list_plugin_distinfo()}
        for kind, hook_name in hookspecs.FACTORY_HOOKS.items():
            hook = getattr(pm.hook, hook_name)
            for impl in hook.get_hookimpls():
                plugin_obj = impl.plugin
                result = impl.function()
                if not result:
                    continue
                for cls in result:
                    self._add(kind, cls, plugin_obj, dist_of.get(id(plugin_obj)))

    def _add(self, kind: str, cls: type, plugin_obj: Any, dist: Any) -> None:
        name = getattr(cls, "name", None)
        if not isinstance(name, str) or not name:
            raise ConfigError(f"plugin class {cls.__module__}.{cls.__qualname__} has no 'name'")
        if not dataclasses.is_dataclass(getattr(cls, "Options", None)):
            raise ConfigError(f"plugin {kind} '{name}' ({cls.__module__}) has no Options dataclass")
        missing = missing_members(kind, cls)
        if missing:
            raise ConfigError(
                f"plugin {kind} '{name}' ({cls.__module__}.{cls.__qualname__}) does not implement the {kind} protocol: "
                f"missing {', '.join(missing)} (see vistad.protocols)"
            )
        module = getattr(plugin_obj, "__name__", cls.__module__)
        if dist is not None:
            origin, version = dist.project_name, dist.version
        elif module in DEFAULT_PLUGINS:
            origin, version = "builtin", __version__
        else:
            origin, version = module, getattr(plugin_obj, "__version__", "")
        info = PluginInfo(kind, name, cls, origin, version)
        prev = self._by_kind[kind].get(name)
        if prev is not None and prev.cls is not cls:
            raise ConfigError(
                f"duplicate {kind} plugin name '{name}': {prev.cls.__module__} ({prev.origin}) and "
                f"{cls.__module__} ({origin}); block one with daemon.block_plugins"
            )
        self._by_kind[kind][name] = info

    def names(self, kind: str) -> list[str]:
        return sorted(self._by_kind[kind])

    def get(self, kind: str, name: str) -> PluginInfo | None:
        return self._by_kind[kind].get(name)

    def all(self) -> Iterable[PluginInfo]:
        for kind in KINDS:
            for name in sorted(self._by_kind[kind]):
                yield self._by_kind[kind][name]


def make_plugin_manager(
    *, autoload: bool = True, block: Iterable[str] = (), extra: Iterable[Any] = ()
) -> pluggy.PluginManager:
    """A fresh plugin manager with the built-ins, entry-point plugins (unless disabled) and
    ``extra`` plugin objects (modules or instances; tests use this)."""
    pm = pluggy.PluginManager(hookspecs.PROJECT)
    pm.add_hookspecs(hookspecs)
    blocked = set(block)
    for name in blocked:
        pm.set_blocked(name)
    for modname in DEFAULT_PLUGINS:
        if modname in blocked:
            continue
        pm.register(importlib.import_module(modname), name=modname)
    if autoload and not os.environ.get(AUTOLOAD_ENV):
        try:
            pm.load_setuptools_entrypoints(ENTRY_POINT_GROUP)
        except Exception as e:  # a broken third-party plugin is a clear start-up error
            raise ConfigError(f"loading plugins from entry-point group '{ENTRY_POINT_GROUP}' failed: {e}") from None
    for obj in extra:
        pm.register(obj)
    try:
        pm.check_pending()  # a hookimpl whose name matches no spec (a typo) is an error, not ignored
    except pluggy.PluginValidationError as e:
        raise ConfigError(f"plugin {e.plugin!r}: {e}; the hooks are in vistad.hookspecs ({', '.join(hookspecs.FACTORY_HOOKS.values())})") from None
    return pm


def entry_point_names() -> list[str]:
    return [ep.name for ep in metadata.entry_points(group=ENTRY_POINT_GROUP)]
