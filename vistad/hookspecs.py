"""Every pluggy hook vistad defines. A plugin module implements some of them with ``@hookimpl``.

The factory hooks return lists of plugin *classes*. Each class carries:

* ``name``: the name a config uses (``[detector] use = "blob"``), unique per kind;
* ``kind``: one of :data:`vistad.protocols.KINDS`;
* ``Options``: a dataclass whose fields (with type hints and defaults) are the plugin's options
  table (``[detector.blob]``), validated by :mod:`vistad.config`;
* ``__init__(self, options, ctx: vistad.protocols.PluginContext)``.

Built-in plugins are modules listed in :data:`vistad.registry.DEFAULT_PLUGINS` and registered
through the same ``register()`` path as third-party modules found through the ``vistad``
entry-point group. The hot loop never calls these hooks; only start-up does.
"""

from __future__ import annotations

import pluggy

PROJECT = "vistad"

hookspec = pluggy.HookspecMarker(PROJECT)
hookimpl = pluggy.HookimplMarker(PROJECT)


@hookspec
def vistad_register_sources() -> list[type]:
    """Frame sources (``FrameSource``): video files, live capture, the simulated C-arm."""


@hookspec
def vistad_register_detectors() -> list[type]:
    """Robot detectors (``Detector``): blob, yolo."""


@hookspec
def vistad_register_localizers() -> list[type]:
    """Twin-constrained localizers (``Localizer``): milestone, kalman."""


@hookspec
def vistad_register_actuations() -> list[type]:
    """Actuation strategies (``Actuation``): rotation, margin."""


@hookspec
def vistad_register_outputs() -> list[type]:
    """Command outputs (``Output``): fri, pose stream, recording, null."""


@hookspec
def vistad_register_rotors() -> list[type]:
    """Magnet spin drivers (``Output`` of kind ``rotor``): sim, null."""


@hookspec
def vistad_register_imaging() -> list[type]:
    """Imaging policies (``Imaging``): fixed, adaptive (fire / skip each X-ray pulse)."""


# Kind name -> hook name, so new kinds only need a spec above and a line here.
FACTORY_HOOKS: dict[str, str] = {
    "source": "vistad_register_sources",
    "detector": "vistad_register_detectors",
    "localizer": "vistad_register_localizers",
    "actuation": "vistad_register_actuations",
    "output": "vistad_register_outputs",
    "rotor": "vistad_register_rotors",
    "imaging": "vistad_register_imaging",
}
