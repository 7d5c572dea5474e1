"""Every fault of the table on the daemon (the fake bench of tests/core), in virtual time, with
real threads and worker processes where the fault is about them. See scenarios.py for what a
scenario must show."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest

from tests.core import fakes
from tests.faults.scenarios import SCENARIOS, WORKER_SCENARIOS, Outcome, Scenario, run_scenario
from vistad.config import load_config, read_toml
from vistad.errors import ConfigError


def config_factory(tmp_path, **extra):
    def config_for(sc: Scenario, faults):
        faults = [dict(f, output=fakes.FakeRotor.name) if f.get("output") == "ROTOR" else f for f in faults]
        path = fakes.write_bench(
            tmp_path,
            daemon={"max_run_s": 60.0, "detector_executor": "process" if sc.executor == "process" else "thread"},
            source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}},
            output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl", "fsync_interval_s": 1.0}},
            **extra,
        )
        raw = read_toml(path)
        raw["faults"] = faults
        return load_config(path, raw=raw, extra_plugins=(fakes,))
    return config_for


async def _run(tmp_path, sc: Scenario, **tables) -> Outcome:
    clock = fakes.SkewClock() if sc.clock_jump_s else None
    shared = {"skew_clock": clock} if clock else {}
    out = await run_scenario(config_factory(tmp_path, **tables), sc, clock=clock, shared=shared, recording=tmp_path / "rec.jsonl")
    print(out.row(), out.reasons)
    return out


def _check(out: Outcome, sc: Scenario) -> None:
    assert out.reaction == sc.reaction, (out.reaction, out.reasons)
    assert out.detected_after_s is not None and out.detected_after_s <= sc.bound_s, (out.detected_after_s, out.reasons)
    assert out.commands_from_bad_data == 0
    assert out.nonfinite_commands == 0
    assert out.frames_after_fault > 0  # the loop kept serving
    assert out.recovered, (out.result, out.reasons)
    assert not out.lines_lost, out.lines_lost


VIRTUAL = [sc for sc in SCENARIOS if not sc.realtime_only]


@pytest.mark.looptime
@pytest.mark.parametrize("sc", VIRTUAL, ids=[sc.name for sc in VIRTUAL])
async def test_fault_scenario_virtual_time(tmp_path, sc):
    _check(await _run(tmp_path, sc), sc)


# the real-time path: uvloop, real threads, wall-clock deadlines
REALTIME = [next(sc for sc in SCENARIOS if sc.name == n) for n in ("detector hang", "output slow", "localizer hang")]
# A loaded CI machine misses a 33 ms frame budget now and then; the deadline policy (tested in
# virtual time) would then HOLD before the fault under test and hide its reaction. The wall-clock
# runs use a wider budget; a "slow" fault is a factor of the budget, so its bound grows with it.
RT_BUDGET_MS = 250.0


def _realtime(sc: Scenario) -> Scenario:
    slow_s = sc.fault.get("factor", 0.0) * (RT_BUDGET_MS - 33.0) / 1000.0 if sc.fault.get("kind") == "slow" else 0.0
    return dataclasses.replace(sc, bound_s=sc.bound_s + 0.3 + slow_s)  # + scheduling slack


@pytest.mark.parametrize("sc", REALTIME, ids=[sc.name for sc in REALTIME])
def test_fault_scenario_real_time_uvloop(tmp_path, sc):
    import uvloop

    sc = _realtime(sc)
    out = uvloop.run(_run(tmp_path, sc, deadline={"budget_ms": RT_BUDGET_MS}))
    _check(out, sc)


@pytest.mark.slow
@pytest.mark.parametrize("sc", WORKER_SCENARIOS, ids=[sc.name for sc in WORKER_SCENARIOS])
def test_worker_process_faults_real_time(tmp_path, sc):
    """A killed / stuck detector worker process is respawned (real processes, real time)."""
    sc = _realtime(sc)
    out = asyncio.run(_run(tmp_path, sc, deadline={"budget_ms": RT_BUDGET_MS}))
    _check(out, sc)


def test_faults_are_refused_unless_the_source_is_simulated(tmp_path):
    path = fakes.write_bench(tmp_path)
    raw = read_toml(path)
    raw["faults"] = [{"at_s": 1.0, "stage": "detector", "kind": "hang", "duration_s": 1.0}]
    raw["source"] = {"use": "video", "video": {"path": "x.avi"}}
    with pytest.raises(ConfigError, match=r"\[\[faults\]\] is accepted only with the simulated source"):
        load_config(path, raw=raw, extra_plugins=(fakes,))


@pytest.mark.parametrize("bad,match", [
    ({"at_s": 1.0, "stage": "brain", "kind": "hang", "duration_s": 1}, "stage = 'brain'"),
    ({"at_s": 1.0, "stage": "output", "kind": "backwards", "duration_s": 1, "output": "null"}, "kind = 'backwards'"),
    ({"at_s": -1.0, "stage": "detector", "kind": "hang", "duration_s": 1}, "at_s = -1.0"),
    ({"at_s": 1.0, "stage": "detector", "kind": "hang"}, "duration_s = 0"),
    ({"at_s": 1.0, "stage": "output", "kind": "raise", "duration_s": 1, "output": "fri"}, "output = 'fri'"),
    ({"at_s": 1.0, "stage": "worker", "kind": "kill"}, "detector_executor"),
    ({"at_s": 1.0, "stage": "detector", "kind": "hang", "duration_s": 1, "when": 3}, "key 'when'"),
])
def test_bad_fault_tables_are_one_line_errors(tmp_path, bad, match):
    path = fakes.write_bench(tmp_path)
    raw = read_toml(path)
    raw["faults"] = [bad]
    with pytest.raises(ConfigError, match=match) as e:
        load_config(path, raw=raw, extra_plugins=(fakes,))
    assert "\n" not in str(e.value) and str(path) in str(e.value)


@pytest.mark.looptime
async def test_acceptance_detector_hang_holds_stops_rotor_and_resumes_to_done(tmp_path):
    """#10's acceptance on the fake bench: a 6 s detector hang 15 s into navigation: HOLD within
    max_stale_s + 0.5 s, rotor off and arm held at once, a resume after it continues to DONE."""
    sc = Scenario("acceptance", {"stage": "detector", "kind": "hang"}, duration_s=6.0, bound_s=1.5)
    out = await run_scenario(lambda s, f: _slow_bench(tmp_path, f), sc, at_s=15.0, recording=tmp_path / "rec.jsonl")
    _check(out, sc)
    assert out.detected_after_s <= 1.0 + 0.5
    assert any("detector has not returned" in r for r in out.reasons)


def _slow_bench(tmp_path, faults):
    path = fakes.write_bench(tmp_path, daemon={"max_run_s": 120.0}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.5}},
                             output={"use": ["null", "recording"], "recording": {"path": "rec.jsonl", "fsync_interval_s": 1.0}})
    raw = read_toml(path)
    raw["faults"] = faults
    return load_config(path, raw=raw, extra_plugins=(fakes,))

