"""WorldOptions validation and get_world()."""

from __future__ import annotations

from pathlib import Path

import pytest

from vistad.bus import Bus
from vistad.clock import ManualClock
from vistad.errors import InputError
from vistad.protocols import PluginContext
from vistad.sim.world import World, WorldOptions, get_world


def ctx_with(settings: dict) -> PluginContext:
    return PluginContext(clock=ManualClock(), bus=Bus(), report_fault=lambda f: None,
                         config_path=Path("/etc/vistad/bench.toml"), settings=settings)


def test_defaults_and_typed_values():
    o = WorldOptions.from_settings({"phantom": "flow", "seed": 3, "start_s_mm": 5, "sticky_spots_mm": [10, 20.5]})
    assert (o.phantom, o.seed, o.start_s_mm, o.sticky_spots_mm) == ("flow", 3, 5.0, (10.0, 20.5))
    assert isinstance(o.start_s_mm, float)
    assert WorldOptions.from_settings({}) == WorldOptions()


@pytest.mark.parametrize(
    "settings, words",
    [
        ({"phantm": "helix"}, ["'phantm'", "unknown", "phantom"]),
        ({"carm": {"fps": 15}}, ["'carm'", "unknown"]),
        ({"phantom": "torus"}, ["phantom", "'torus'", "'helix'"]),
        ({"seed": "one"}, ["seed", "integer"]),
        ({"seed": 1.5}, ["seed", "integer"]),
        ({"step_s": True}, ["step_s", "number"]),
        ({"step_s": 0.5}, ["step_s", "<= 0.05"]),
        ({"stall_efficiency": -0.1}, ["stall_efficiency", ">= 0.0"]),
        ({"chirality": 2}, ["chirality", "one of"]),
        ({"sticky_spots_mm": "10"}, ["sticky_spots_mm", "list"]),
        ({"flow_mm_s": "fast"}, ["flow_mm_s", "number"]),
        ({"noise_mm_s": float("nan")}, ["noise_mm_s", "finite"]),
    ],
)
def test_bad_settings_name_file_key_value(settings, words):
    with pytest.raises(InputError) as e:
        WorldOptions.from_settings(settings, source="/etc/vistad/bench.toml")
    msg = str(e.value)
    assert msg.startswith("/etc/vistad/bench.toml: [sim] ")
    assert isinstance(e.value, InputError)
    assert "\n" not in msg
    for w in words:
        assert w in msg


def test_ready_options_from_the_config_are_used_as_is():
    o = WorldOptions(phantom="arc", seed=4)
    assert WorldOptions.from_settings(o) is o
    ctx = ctx_with({"sim": o})
    assert get_world(ctx).options is o


def test_direct_construction_rejects_values_that_break_the_integrator():
    for bad in ({"step_s": 0.0}, {"velocity_lag_s": 0.0}, {"field_phases": 4}, {"chirality": 0}):
        with pytest.raises(ValueError):
            WorldOptions(**bad)


def test_start_beyond_the_phantom_is_an_input_error():
    with pytest.raises(InputError, match="start_s_mm"):
        World(WorldOptions(phantom="straight", start_s_mm=150.0))


def test_get_world_creates_once_and_shares():
    ctx = ctx_with({"sim": {"phantom": "flow", "seed": 9}})
    w = get_world(ctx)
    assert isinstance(w, World)
    assert ctx.shared["sim.world"] is w
    assert get_world(ctx) is w
    assert w.phantom.name == "flow" and w.options.seed == 9
    assert w.flow_mm_s == pytest.approx(11.8)


def test_get_world_reports_the_config_file():
    with pytest.raises(InputError, match=r"^/etc/vistad/bench.toml: \[sim\] seed"):
        get_world(ctx_with({"sim": {"seed": "x"}}))
