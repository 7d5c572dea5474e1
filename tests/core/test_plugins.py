"""Plugin registry: built-ins through the same path as third parties, entry points, duplicates."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from vistad.config import load_config
from vistad.errors import ConfigError
from vistad.registry import DEFAULT_PLUGINS, Catalogue, make_plugin_manager


def test_builtins_registered_through_register():
    pm = make_plugin_manager(autoload=False)
    names = {pm.get_name(p) for p in pm.get_plugins()}
    assert set(DEFAULT_PLUGINS) <= names
    cat = Catalogue(pm)
    assert "video" in cat.names("source")
    assert cat.get("output", "null").origin == "builtin"


EXTERNAL = textwrap.dedent(
    '''
    from dataclasses import dataclass
    import numpy as np
    from vistad.hookspecs import hookimpl
    from vistad.types import Detection

    __version__ = "9.9"

    class CenterDetector:
        """Always sees the robot in the image centre (an external test plugin)."""
        name = "center"
        kind = "detector"

        @dataclass(frozen=True)
        class Options:
            confidence: float = 0.5

        def __init__(self, options, ctx):
            self.o = options

        def detect(self, image, hint):
            h, w = image.shape
            return [Detection(w / 2, h / 2, self.o.confidence)]

    @hookimpl
    def vistad_register_detectors():
        return [CenterDetector]
    '''
)


@pytest.fixture
def installed_plugin(tmp_path, monkeypatch):
    """An external plugin 'installed' as a distribution with a vistad entry point."""
    (tmp_path / "vistad_center_plugin.py").write_text(EXTERNAL)
    dist = tmp_path / "vistad_center_plugin-9.9.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: vistad-center-plugin\nVersion: 9.9\n")
    (dist / "entry_points.txt").write_text("[vistad]\ncenter = vistad_center_plugin\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delenv("VISTAD_DISABLE_PLUGIN_AUTOLOAD", raising=False)
    yield tmp_path
    sys.modules.pop("vistad_center_plugin", None)


def test_external_plugin_selected_from_config_without_code_change(installed_plugin, tmp_path):
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text("[source]\nuse = 'capture'\n[detector]\nuse = 'center'\n[detector.center]\nconfidence = 0.75\n")
    cfg = load_config(cfg_path)
    sel = cfg.slots["detector"]
    assert sel.name == "center"
    assert sel.info.origin == "vistad-center-plugin" and sel.info.version == "9.9"
    det = sel.create(None)
    import numpy as np

    (d,) = det.detect(np.zeros((10, 20), np.uint8), None)
    assert (d.u_px, d.v_px, d.confidence) == (10.0, 5.0, 0.75)


def test_autoload_switch(installed_plugin, tmp_path, monkeypatch):
    assert Catalogue(make_plugin_manager(autoload=True)).get("detector", "center") is not None
    assert Catalogue(make_plugin_manager(autoload=False)).get("detector", "center") is None
    monkeypatch.setenv("VISTAD_DISABLE_PLUGIN_AUTOLOAD", "1")
    assert Catalogue(make_plugin_manager(autoload=True)).get("detector", "center") is None
    cfg_path = tmp_path / "c.toml"
    cfg_path.write_text("[daemon]\nautoload_plugins = false\n[source]\nuse = 'capture'\n[detector]\nuse = 'center'\n")
    monkeypatch.delenv("VISTAD_DISABLE_PLUGIN_AUTOLOAD")
    with pytest.raises(ConfigError, match="unknown detector plugin"):
        load_config(cfg_path)


def test_duplicate_names_fail_at_startup():
    from tests.core import fakes

    class Dup:
        from vistad.hookspecs import hookimpl as _h

        @staticmethod
        @_h
        def vistad_register_outputs():
            from vistad.plugins.outputs.null import NullOutput

            class OtherNull(NullOutput):
                pass

            return [OtherNull]

    with pytest.raises(ConfigError, match="duplicate output plugin name 'null'"):
        Catalogue(make_plugin_manager(autoload=False, extra=(Dup(),)))


def test_block_plugins():
    cat = Catalogue(make_plugin_manager(autoload=False, block=("vistad.plugins.sources.capture",)))
    assert cat.get("source", "capture") is None and cat.get("source", "video") is not None


def test_plugins_command_lists_kind_name_origin_version():
    r = subprocess.run([sys.executable, "-m", "vistad.cli", "plugins"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    header = r.stdout.splitlines()[0]
    for col in ("KIND", "NAME", "ORIGIN", "VERSION"):
        assert col in header
    assert any(line.split()[:3] == ["source", "video", "builtin"] for line in r.stdout.splitlines()[1:])


# -- registration checks, declared capabilities, one stats shape -------------------------------


def _detector_class(**members):
    from dataclasses import dataclass

    @dataclass(frozen=True)
    class Options:
        pass

    return type("Det", (), {"name": "det", "kind": "detector", "Options": Options, "__init__": lambda self, o, c: None, **members})


def test_a_misspelled_hookimpl_is_an_error_not_ignored():
    import types

    from vistad.hookspecs import hookimpl

    mod = types.ModuleType("typo_plugin")
    mod.vistad_register_detectrs = hookimpl(lambda: [])  # one letter off vistad_register_detectors
    with pytest.raises(ConfigError, match="vistad_register_detectrs") as e:
        make_plugin_manager(autoload=False, extra=(mod,))
    assert "vistad_register_detectors" in str(e.value)  # names the hooks there are


def test_a_class_missing_its_kinds_protocol_fails_at_registration():
    import types

    from vistad.hookspecs import hookimpl

    mod = types.ModuleType("no_detect_plugin")
    mod.vistad_register_detectors = hookimpl(lambda: [_detector_class()])  # no detect()
    with pytest.raises(ConfigError, match=r"does not implement the detector protocol: missing detect"):
        Catalogue(make_plugin_manager(autoload=False, extra=(mod,)))
    ok = types.ModuleType("detect_plugin")
    ok.vistad_register_detectors = hookimpl(lambda: [_detector_class(detect=lambda self, image, hint: [])])
    assert Catalogue(make_plugin_manager(autoload=False, extra=(ok,))).get("detector", "det") is not None


def test_capabilities_are_declared_once_and_a_misspelled_one_is_an_error():
    from vistad.protocols import OPTIONAL, capability

    class Source:
        paced = False

    assert capability(Source(), "source", "paced") is False
    assert capability(object(), "source", "paced") is OPTIONAL["source"]["paced"] is True  # the declared default
    with pytest.raises(KeyError):
        capability(Source(), "source", "pacd")
    with pytest.raises(KeyError):  # a capability of another kind
        capability(Source(), "detector", "paced")


def test_stats_have_one_shape():
    import math

    from vistad.protocols import Counters, plugin_stats

    class Det:
        name = "det"

        def __init__(self):
            self.stats = Counters(frames=0, fallbacks=0)

    d = Det()
    d.stats["frames"] += 2  # the hot path bumps counters like a dict ...
    assert plugin_stats(d, "detector") == {"frames": 2, "fallbacks": 0}  # ... and stats() is the snapshot
    snap = d.stats()
    d.stats["frames"] += 1
    assert snap == {"frames": 2, "fallbacks": 0} and type(snap) is dict  # a copy, not a live view
    assert plugin_stats(object(), "localizer") == {}  # optional for detectors, localizers, sources

    class Out:
        name = "o"

        def stats(self):
            import numpy as np

            return {"lat_ms": {"p50": float("nan"), "max": np.float64(2.5)}, "n": np.int64(3), "ok": True, "path": None}

    assert plugin_stats(Out(), "output") == {"lat_ms": {"p50": None, "max": 2.5}, "n": 3, "ok": True, "path": None}
    assert not any(isinstance(v, float) and math.isnan(v) for v in plugin_stats(Out(), "output")["lat_ms"].values())

    class Bad:
        name = "bad"

        def stats(self):
            return [1, 2]

    with pytest.raises(TypeError, match="expected a mapping"):
        plugin_stats(Bad(), "actuation")


def test_every_builtin_plugin_with_stats_has_the_one_shape():
    """By reading the classes: a plugin's stats is a method, or a Counters set in __init__."""
    import inspect

    from vistad.protocols import OPTIONAL

    cat = Catalogue(make_plugin_manager(autoload=False))
    for info in cat.all():
        src = inspect.getsource(info.cls)
        if "stats" not in OPTIONAL.get(info.kind, {}) or callable(getattr(info.cls, "stats", None)):
            continue  # required of the kind (checked at registration) or a method
        if "self.stats" in src:
            import re
            import sys

            from vistad.protocols import Counters

            made = re.search(r"self\.stats = (\w+)\(", src)
            cls = made and getattr(sys.modules[info.cls.__module__], made.group(1), None)
            assert isinstance(cls, type) and issubclass(cls, Counters), f"{info.kind} '{info.name}': self.stats must be a vistad.protocols.Counters"
