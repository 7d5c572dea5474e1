"""Regressions for the defects an independent safety review of #10 found (/work/notes/rev10.md,
F1-F18): each test injects the fault and asserts the reaction (HOLD or SAFE_STOP, the rotor
stopped, no command from bad data, the loop still serving). Most run on the fake bench in
virtual time; the races need real threads (real time, ~1 s each)."""
from __future__ import annotations

from tests.core import fakes
from tests.faults import review
from tests.faults import test_faults as suite
from tests.faults.review import bench, daemon, wait_for_state
from tests.faults.scenarios import SCENARIOS
from vistad import bus as topics
from vistad.config import load_config, read_toml, real_hardware
from vistad.errors import ConfigError
from vistad.errors import TransitionError
from vistad.loop import detect_process
from vistad.loop.daemon import Daemon
from vistad.loop.supervisor import State
from vistad.loop.validate import FrameValidator
from vistad.loop.validate import state_problem
from vistad.types import Fault, FaultLevel
from vistad.types import Frame
from vistad.types import NavState
import asyncio
import concurrent.futures
import concurrent.futures.process
import math
import numpy as np
import pytest
import subprocess
import sys
import textwrap
import vistad.loop.pipeline as pipeline


# -- F1 ----------------------------------------------------------------------------------------
# F1: an output whose submit raises puts the supervisor in HOLD in the middle of the fan-out
# (Pipeline._submit -> report_fault -> hold_outputs); Pipeline.dispatch then keeps submitting the
# same rotating command to the outputs after it, so the rotor (last in all_outputs) is handed the
# spin command AFTER hold() stopped it: HOLD with the magnet spinning.
@pytest.mark.looptime
async def test_rotor_not_respun_after_an_output_submit_fails(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 30.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}}, output={"use": ["flaky"]})
    d = daemon(cfg)
    seen = {}

    async def probe():
        await wait_for_state(d, State.HOLD)
        await asyncio.sleep(0.05)
        seen["state"] = d.supervisor.state
        seen["rotor_rotating"] = d.rotor.rotating   # FakeRotor: the spin it was last told
        seen["rotor_holds"] = d.rotor.holds
        seen["reason"] = d.supervisor.reason
        d.stop("probe done")

    t = asyncio.get_running_loop().create_task(probe())
    await d.serve()
    await t
    assert seen["state"] is State.HOLD and "submit raised" in seen["reason"], seen
    assert seen["rotor_holds"] >= 1
    assert seen["rotor_rotating"] is False, f"HOLD ({seen['reason']}), but the rotor was handed the rotating command after hold()"


# -- F2 ----------------------------------------------------------------------------------------
# F2: an exception from the actuation's request() on "stop" / "pause" escapes Daemon.request
# after the supervisor already changed state: hold_outputs() never runs, so the operator's STOP
# leaves the supervisor IDLE with the rotor still spinning (and PAUSED with it spinning).
async def _navigate_then(d, what):
    seen = {}

    async def probe():
        await wait_for_state(d, State.NAVIGATING)
        while not d.rotor.rotating:
            await asyncio.sleep(0.05)
        try:
            d.request(what)
        except Exception as e:  # what the API / ctl would see
            seen["error"] = repr(e)
        await asyncio.sleep(0.3)
        seen["state"] = d.supervisor.state
        seen["rotating"] = d.rotor.rotating
        d.stop("probe done")

    t = asyncio.get_running_loop().create_task(probe())
    await d.serve()
    await t
    return seen


@pytest.mark.looptime
@pytest.mark.parametrize("what,state", [("stop", (State.IDLE,)), ("pause", (State.PAUSED, State.HOLD))])
async def test_stop_and_pause_stop_the_rotor_even_if_the_actuation_raises(tmp_path, what, state):
    cfg = bench(tmp_path, daemon={"max_run_s": 30.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}}, actuation={"use": "raisingstepper"})
    d = daemon(cfg)
    seen = await _navigate_then(d, what)
    print(seen)
    assert seen["state"] in state  # the actuation's bug on pause is a HOLD naming it
    assert seen["rotating"] is False, f"{what} accepted ({seen['state'].value}) but the rotor still spins; request raised {seen.get('error')}"


# -- F3 ----------------------------------------------------------------------------------------
# F3: a command computed by the actuation (on its stage thread) while NAVIGATING is dispatched
# after the operator's PAUSE took effect: Pipeline.dispatch checks gate.driving, which is True in
# PAUSED (it exists so that the pause's own halt can go out). The rotor is spun up again after the
# pause stopped it. Real threads, real time (~2 s).
def test_no_drive_command_after_pause(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 30.0},
                deadline={"budget_ms": 250.0}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}},
                actuation={"use": "gatedstepper"})
    d = daemon(cfg, inline=False)
    G = review.GATE
    G["enter"].clear(); G["release"].clear(); G["armed"] = False
    seen = {}

    async def probe():
        await wait_for_state(d, State.NAVIGATING)
        while not d.rotor.rotating:
            await asyncio.sleep(0.01)
        G["armed"] = True
        while not G["enter"].is_set():      # the actuation is computing on its thread
            await asyncio.sleep(0.002)
        d.request("pause")                  # the operator pauses meanwhile
        seen["after_pause"] = d.rotor.rotating
        await asyncio.sleep(0.05)
        G["release"].set()                  # the actuation returns its (drive) command
        await asyncio.sleep(0.3)
        seen["state"] = d.supervisor.state
        seen["rotating"] = d.rotor.rotating
        d.stop("probe done")

    async def main():
        t = asyncio.get_running_loop().create_task(probe())
        await d.serve()
        await t

    asyncio.run(main())
    print(seen)
    assert seen["after_pause"] is False
    assert seen["state"] is State.PAUSED
    assert seen["rotating"] is False, "PAUSED, but the in-flight drive command was dispatched after the pause"


# -- F3 ----------------------------------------------------------------------------------------
# F3 with the built-in rotation actuation: a drive command computed on the stage thread before
# the operator's PAUSE (or REVERSE) is dispatched after it. Real threads, real time. The request
# waits for the busy actuation (a pause holds the outputs at once); then only the request's own
# command goes out, never the in-flight one.
@pytest.mark.parametrize("what", ["pause", "reverse"])
def test_no_stale_in_flight_command_after_a_request(tmp_path, what):
    cfg = bench(tmp_path, daemon={"max_run_s": 30.0},
                deadline={"budget_ms": 250.0}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}},
                actuation={"use": "gatedrotation"})
    d = daemon(cfg, inline=False)
    G = review.GATE
    G["enter"].clear(); G["release"].clear(); G["armed"] = False
    cmds = []
    d.bus.subscribe(topics.COMMAND, lambda c: cmds.append((c.seq, c.reason, int(c.sense), c.rotating)))
    seen = {}

    async def probe():
        await wait_for_state(d, State.NAVIGATING)
        await asyncio.sleep(1.0)
        G["armed"] = True
        while not G["enter"].is_set():
            await asyncio.sleep(0.002)
        seen["in_flight_seq"] = d.pipeline.actuation._seq  # the command the busy on_state made
        d.request(what)
        seen["n"] = len(cmds)
        seen["rotating_at_once"] = d.rotor.rotating
        await asyncio.sleep(0.05)
        G["release"].set()
        await asyncio.sleep(0.3)
        seen["after"] = cmds[seen["n"]:]
        seen["rotating"] = d.rotor.rotating
        d.stop("probe done")

    async def main():
        t = asyncio.get_running_loop().create_task(probe())
        await d.serve()
        await t

    asyncio.run(main())
    print(what, cmds)
    after = seen["after"]
    assert all(c[0] != seen["in_flight_seq"] for c in after), f"after the {what} request the in-flight command went out: {after}"
    assert [c[1] for c in after] == [what], f"after the {what} request: {after}"
    if what == "pause":
        assert seen["rotating_at_once"] is False and after[0][3] is False and seen["rotating"] is False
    else:
        assert after[0][2] == -1  # the reverse, and nothing after it in the old sense


# -- F4 ----------------------------------------------------------------------------------------
# F4: the staleness gate (DeadlineMonitor.is_stale) is applied BEFORE the actuation, never after
# it: an actuation that takes 250 ms (under its 0.33 s deadline) turns a frame into a command that
# leaves for the arm and rotor when the frame is 250+ ms old, with a 33 ms budget.
@pytest.mark.looptime
async def test_no_command_from_a_frame_older_than_the_budget(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 4.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}}, actuation={"use": "slowstepper"})
    clock = fakes.SkewClock()
    d = daemon(cfg, clock=clock, shared={"skew_clock": clock})
    t_frame = {}
    ages = []
    d.bus.subscribe(topics.FRAME, lambda f: t_frame.__setitem__(f.seq, f.t_acquired))
    d.bus.subscribe(topics.COMMAND, lambda c: ages.append((c.seq, c.reason, round(clock.now() - t_frame[c.frame_seq], 3))) if c.reason == "milestone" and c.seq > 1 else None)
    s = await d.serve()  # command 1 is the start request's, from the newest state (navigation.max_stale_s)
    budget_s = (cfg.deadline.budget_ms + cfg.deadline.tolerance_ms) / 1000.0
    print(ages, [t.reason for t in d.supervisor.history])
    assert ages, "no per-frame command at all"
    late = [a for a in ages if a[2] > budget_s]
    assert not late, f"commands dispatched from frames older than the {budget_s * 1000:.0f} ms budget: {late}"
    # the late commands were not sent: a HOLD each, cleared by the next frame in budget (re-planned)
    assert s["stale_results"] >= 1 and any("not sent" in r for r in s["hold_reasons"]), s["hold_reasons"]


# -- F5 ----------------------------------------------------------------------------------------
# F5: the per-frame path never commands from an untrusted state (uncertain -> HOLD, off route ->
# HOLD, a prediction without a detection -> no command), but the request path does: a resume (API,
# or the auto-clear in Daemon.clear) checks only initialized/age/stuck stages/outputs
# (Pipeline.drive_refusal) and then on_request() makes and dispatches a drive command from
# whatever Pipeline.state is, here a state the localizer itself flagged uncertain.
@pytest.mark.looptime
async def test_resume_does_not_command_from_an_uncertain_state(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 20.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}}, localizer={"use": "uncertainline"})
    d = daemon(cfg)
    uncertain = set()
    bad = []
    d.bus.subscribe(topics.STATE, lambda s: uncertain.add(s.seq) if s.uncertain else None)
    d.bus.subscribe(topics.COMMAND, lambda c: bad.append((c.seq, c.reason, c.frame_seq, c.rotating)) if c.frame_seq in uncertain else None)

    async def operator():
        await wait_for_state(d, State.HOLD)
        for _ in range(3):   # the operator tries to resume a few times
            await asyncio.sleep(0.5)
            try:
                d.request("resume")
            except TransitionError as e:
                print("refused:", e)
        await asyncio.sleep(0.3)
        d.stop("done")

    t = asyncio.get_running_loop().create_task(operator())
    await d.serve()
    await t
    print([t.reason for t in d.supervisor.history])
    assert not bad, f"drive commands made from uncertain states: {bad}"


# -- F6 ----------------------------------------------------------------------------------------
# F6: validate.state_problem checks s, position, tangent and stale_age_s but not the state's
# time t (nor that stale_age_s >= 0). A state with t = NaN passes, and then every freshness test
# built on it is False for NaN: Pipeline.drive_refusal's `age > max_stale_s` and the daemon's
# resume check let a resume drive from a state that is 8 s old (no frame since).
def test_state_problem_rejects_non_finite_time_and_negative_stale_age():
    twin = fakes.straight_twin()
    good = NavState(1, 1.0, 0, 0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.9, 0.0)
    import dataclasses
    assert state_problem(good, twin) is None
    assert state_problem(dataclasses.replace(good, t=math.nan), twin) is not None
    assert state_problem(dataclasses.replace(good, stale_age_s=-100.0), twin) is not None


@pytest.mark.looptime
async def test_no_resume_from_an_old_state_with_a_nan_time(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 20.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0, "gap_after": 30}},
                localizer={"use": "nantimeline"})
    d = daemon(cfg)
    last_frame = {"t": 0.0}
    late = []
    d.bus.subscribe(topics.FRAME, lambda f: last_frame.__setitem__("t", f.t_acquired))
    d.bus.subscribe(topics.COMMAND, lambda c: late.append((c.seq, c.reason, round(d.clock.now() - last_frame["t"], 2)))
                    if d.clock.now() - last_frame["t"] > cfg.navigation.max_stale_s else None)

    async def operator():
        await wait_for_state(d, State.HOLD)          # the source went silent
        await asyncio.sleep(6.0)
        try:
            d.request("resume")
        except Exception as e:
            print("refused:", e)
        await asyncio.sleep(0.3)
        d.stop("done")

    t = asyncio.get_running_loop().create_task(operator())
    await d.serve()
    await t
    print([t.reason for t in d.supervisor.history])
    assert not late, f"commands made long after the last frame (s since it): {late}"


def test_state_problem_rejects_a_milestone_that_contradicts_s():
    """A localizer bug: milestone 12 (s = 60 mm) while s = 2 mm; the actuation drives from the
    milestone index (magnet 58 mm ahead of the robot: inside the distance and step limits)."""
    twin = fakes.straight_twin()
    st = NavState(1, 1.0, 12, 2.0, tuple(twin.point_at(2.0)), (1.0, 0.0, 0.0), 0.9, 0.0)
    assert state_problem(st, twin) is not None, "milestone 12 accepted for s = 2 mm (milestone 0)"


# -- F7 ----------------------------------------------------------------------------------------
# F7: a reload whose new pipeline fails with anything but InputError (here an output's start()
# raising OSError: its port is taken) escapes Daemon.reload after _swap has cancelled every task
# and closed the old pipeline: the daemon keeps 'serving' with no acquisition, no perception, no
# watchdog, and healthy() (the systemd watchdog ping) still says True.
@pytest.mark.looptime
async def test_reload_with_an_output_that_fails_to_start_keeps_a_running_daemon(tmp_path):
    cfg = bench(tmp_path, navigation={"start": "on-request"}, daemon={"max_run_s": 20.0})
    (tmp_path / "b").mkdir()
    bad = fakes.write_bench(tmp_path / "b", navigation={"start": "on-request"}, output={"use": ["flaky"], "flaky": {"fail_start": True}})
    d = daemon(cfg)
    seen = {}

    async def operator():
        await asyncio.sleep(1.0)
        try:
            seen["result"] = await d.reload(bad)
        except Exception as e:
            seen["result"] = f"raised {e!r}"
        await asyncio.sleep(1.0)
        seen["tasks"] = [t.get_name() for t in d._tasks if not t.done()]
        seen["healthy"] = d.healthy()
        seen["frames_before"] = d.counters.frames
        await asyncio.sleep(1.0)
        seen["frames_after"] = d.counters.frames
        d.stop("done")

    t = asyncio.get_running_loop().create_task(operator())
    await d.serve()
    await t
    print(seen)
    assert seen["frames_after"] > seen["frames_before"] or not seen["healthy"], \
        f"no frame flows after the failed reload, yet healthy() is True: {seen}"
    assert not seen["result"].startswith("raised"), seen["result"]


# -- F8 ----------------------------------------------------------------------------------------
# F8: [[faults]] is refused only by looking at the source: a config with the simulated C-arm but
# a REAL arm (fri to a controller that is not the loopback sim_robot) or a REAL magnet motor
# (rotor = cia402) loads its fault plan, and the wrappers then hang / slow / corrupt the stages
# that drive real hardware. real_hardware(cfg) says so, but parse_faults never asks.
FAULT = [{"at_s": 1.0, "stage": "actuation", "kind": "slow", "duration_s": 5.0}]


@pytest.mark.parametrize("tables", [
    {"rotor": {"use": "cia402"}},
    {"output": {"use": ["fri"], "fri": {"controller_host": "172.31.1.147"}}},
], ids=["real magnet motor", "real KUKA arm"])
def test_faults_are_refused_when_the_config_moves_real_hardware(tmp_path, tables):
    path = fakes.write_bench(tmp_path, navigation={"start": "on-request"}, source={"use": "sim"}, **tables)
    raw = read_toml(path)
    raw["faults"] = FAULT
    try:
        cfg = load_config(path, raw=raw, extra_plugins=(fakes,))
    except ConfigError as e:
        assert "faults" in str(e), str(e)
        return
    assert not (cfg.faults and real_hardware(cfg)), f"fault plan {cfg.faults} loaded although {real_hardware(cfg)}"


# -- F9 ----------------------------------------------------------------------------------------
# F9: shutdown while a stage hangs. The daemon abandons the stuck detector thread and returns
# its summary, but the pipeline's ThreadPoolExecutor threads are joined at interpreter exit
# (concurrent.futures.thread's atexit hook), so `vistad run` never exits after a real hang (the
# fault wrapper hides this: FaultPlan.release() lets its own thread go). Real time, ~10 s.
REPO = __import__("pathlib").Path(__file__).resolve().parents[2]


def test_process_exits_after_shutdown_with_a_hung_detector_thread(tmp_path):
    script = tmp_path / "run.py"
    script.write_text(textwrap.dedent(f"""
        import asyncio, sys
        sys.path.insert(0, {str(REPO)!r})
        from pathlib import Path
        from tests.faults.review import bench
        from vistad.loop.daemon import Daemon
        cfg = bench(Path({str(tmp_path)!r}), daemon={{"max_run_s": 4.0}},
                    detector={{"use": "hangdet"}}, deadline={{"budget_ms": 250.0}})
        s = asyncio.run(Daemon(cfg).serve())
        print("SERVED", s["result"], s["final_state"], flush=True)
    """))
    p = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        out, _ = p.communicate(timeout=25)
        rc = p.returncode
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate()
        rc = None
    assert "SERVED" in out, out
    assert rc is not None, f"the daemon returned ({out.strip()}) but the process never exited: the abandoned detector thread is joined at exit"


# -- F10 ---------------------------------------------------------------------------------------
# F10: one future-stamped frame (a source clock glitch) poisons the FrameValidator: check()
# accepts it and sets _last_t before too_old() rejects it, so every good frame after it is
# rejected as "time goes back" until the clock catches up with the bad stamp (100 s here; 1e9 s:
# until restart). The same for one frame with a huge sequence number (remembered although
# rejected). The robot holds, but no resume can work and the cause is hidden.
def _img():
    a = np.full((128, 256), 200, np.uint8)
    a[60:65, 30:35] = 20
    return a


def _accepts(v, frame, now):
    return v.check(frame, now, 1.0) is None


def test_a_single_future_stamped_frame_does_not_blind_the_pipeline():
    v = FrameValidator((256, 128))
    assert _accepts(v, Frame(0, 10.0, _img(), "t"), 10.0)
    assert not _accepts(v, Frame(1, 110.0, _img(), "t"), 10.05)       # a glitch: 100 s in the future, rejected
    good = [_accepts(v, Frame(2 + i, 10.1 + i / 15, _img(), "t"), 10.1 + i / 15) for i in range(30)]
    assert all(good), f"{good.count(False)} of 30 good frames after one rejected glitch were rejected ({v.rejected})"


def test_a_single_corrupt_sequence_number_does_not_blind_the_pipeline():
    v = FrameValidator((256, 128))
    assert _accepts(v, Frame(0, 10.0, _img(), "t"), 10.0)
    assert not _accepts(v, Frame(2**62, 10.05, np.zeros((64, 256), np.uint8), "t"), 10.05)   # a garbage frame, rejected
    good = [_accepts(v, Frame(2 + i, 10.1 + i / 15, _img(), "t"), 10.1 + i / 15) for i in range(30)]
    assert all(good), f"{good.count(False)} of 30 good frames after one rejected garbage frame were rejected ({v.rejected})"


# -- F11 ---------------------------------------------------------------------------------------
# F11: "a stage that has not returned puts the supervisor in HOLD within max_stale_s of the last
# PROCESSED frame". With frames that never get processed (garbage from the source), the HOLD comes
# from the 10 Hz watchdog tick after `age > max_stale_s`, i.e. up to 0.1 s later than the bound.
@pytest.mark.looptime
@pytest.mark.parametrize("at_s", [2.0, 2.03, 2.07])
async def test_hold_within_max_stale_of_the_last_processed_frame(tmp_path, at_s):
    cfg = bench(tmp_path, faults=[{"at_s": at_s, "duration_s": 3.0, "stage": "source", "kind": "garbage"}],
                daemon={"max_run_s": 6.0}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}})
    d = daemon(cfg)
    processed = []

    from vistad import bus as topics
    d.bus.subscribe(topics.RECORD, lambda r: processed.append(d.clock.now()))
    await d.serve()
    hold = next(t for t in d.supervisor.history if t.new is State.HOLD)
    last = max(t for t in processed if t <= hold.t)
    late_s = hold.t - last - cfg.navigation.max_stale_s
    print(hold.reason, round(hold.t - last, 3))
    assert late_s <= 1e-6, f"HOLD {hold.t - last:.3f} s after the last processed frame (max_stale_s = {cfg.navigation.max_stale_s}): {hold.reason}"


# -- F12 ---------------------------------------------------------------------------------------
# F12: two plugin bugs that are not caught in Pipeline.step kill the perception task (the
# daemon stops with result "error" and a traceback) instead of a HOLD with the loop still serving:
# localizer.hint() raising (called outside the stage try blocks), and a MagnetCommand whose
# position is not a 3-vector (CommandValidator raises ValueError from numpy, dispatch catches
# only SafetyError).
@pytest.mark.looptime
@pytest.mark.parametrize("tables", [
    {"localizer": {"use": "hintraisingline"}},
    {"actuation": {"use": "malformedstepper"}},
], ids=["hint raises", "command position is a 2-vector"])
async def test_a_plugin_bug_holds_and_the_loop_keeps_serving(tmp_path, tables):
    cfg = bench(tmp_path, daemon={"max_run_s": 6.0},
                source={"use": "synthetic", "synthetic": {"speed_mm_s": 6.0}}, **tables)
    d = daemon(cfg)
    s = await d.serve()
    print(s["result"], [t.reason for t in d.supervisor.history])
    assert s["result"] != "error", "the perception task died on a plugin bug"
    assert any(t.new is State.HOLD for t in d.supervisor.history)


# -- F13 ---------------------------------------------------------------------------------------
# F13: acquisition.py says a silent source's HOLD "clears when frames come again"
# (navigation.hold_recovers = true, the default). It never does: clear("source") is called once,
# on the FIRST frame after the gap and before that frame is processed, when Pipeline.state is
# still the pre-gap one; drive_refusal says it is too old, Daemon.clear returns early WITHOUT
# removing the cause, and nothing ever calls clear("source") again. The robot holds for good
# until an operator resumes.
@pytest.mark.looptime
async def test_a_source_gap_hold_recovers_when_frames_come_again(tmp_path):
    cfg = bench(tmp_path, faults=[{"at_s": 1.0, "duration_s": 2.0, "stage": "source", "kind": "hang"}],
                daemon={"max_run_s": 8.0}, deadline={"source_timeout_s": 0.5}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}})
    assert cfg.navigation.hold_recovers
    d = daemon(cfg)
    seen = {}

    async def probe():
        await wait_for_state(d, State.HOLD)
        seen["hold"] = d.supervisor.reason
        await asyncio.sleep(4.0)       # the gap ended ~2 s ago: frames flow again
        seen["state"] = d.supervisor.state
        seen["causes"] = dict(d.supervisor.hold_causes)
        seen["frames_processed"] = d.counters.frames_processed
        d.stop("done")

    t = asyncio.get_running_loop().create_task(probe())
    await d.serve()
    await t
    print(seen)
    assert "source" in seen["hold"]
    assert seen["state"] is State.NAVIGATING, f"still {seen['state'].value} with causes {seen['causes']} although frames flow again"


# -- F14 ---------------------------------------------------------------------------------------
# F14: the fault suite's "zero commands derived from bad data" cannot fail for detector (and
# worker) faults: FaultyDetector.detect marks the fault without a frame number (the detector never
# sees one), so plan.tainted_frames stays empty and commands_from_bad_data counts nothing. Shown by
# a mutation: remove the detection validator (usable_detections accepts everything), run the
# suite's own "detector nan" scenario: a detection at (-1280, 2560) px becomes a command back to
# milestone 0, and the suite counts 0 commands from bad data.
@pytest.mark.looptime
async def test_suite_catches_commands_from_bad_detections(tmp_path, monkeypatch):
    monkeypatch.setattr(pipeline, "usable_detections", lambda cands, shape: (list(cands) if isinstance(cands, list) else [], 0))
    sc = next(s for s in SCENARIOS if s.name == "detector nan")
    out = await suite._run(tmp_path, sc)
    # with the validator gone, detections at (-5w, 20h) px turn into commands back to milestone 0
    # (seen in the log: milestone 11 -> 0 -> 11 -> 0 ...); the suite's counter must see them
    assert out.commands_from_bad_data > 0, (
        "detection validation removed and commands made from injected bad detections, yet the suite counts "
        f"commands_from_bad_data = {out.commands_from_bad_data} (FaultyDetector taints no frame)")


# -- F15 ---------------------------------------------------------------------------------------
# F15: a detector worker process that dies on every call is respawned on every frame, forever,
# with no backoff and no escalation: Pipeline._detector_failed (BrokenProcessPool) reports a HOLD
# and respawns, but neither counts toward stage_timeouts_safe_stop_after nor toward
# plugin_errors_hold_after. #10: "counted; repeated -> SAFE_STOP by policy". (The process pool
# is faked so that the test needs no real spawns: every detect call finds the worker dead.)
class DeadWorkerPool(concurrent.futures.Executor):
    made = 0

    def __init__(self, *a, **k):
        DeadWorkerPool.made += 1

    def submit(self, fn, /, *args, **kwargs):
        f = concurrent.futures.Future()
        if fn is detect_process.ping:
            f.set_result(None)
        else:
            f.set_exception(concurrent.futures.process.BrokenProcessPool("A process in the process pool was terminated abruptly"))
        return f

    def shutdown(self, wait=True, *, cancel_futures=False):
        return None


@pytest.mark.looptime
async def test_a_crash_looping_worker_escalates_to_safe_stop(tmp_path, monkeypatch):
    monkeypatch.setattr(detect_process, "make_executor", lambda *a, **k: DeadWorkerPool())
    cfg = bench(tmp_path, daemon={"max_run_s": 8.0, "detector_executor": "process"})
    d = Daemon(cfg)
    s = await d.serve()
    states = [t.new for t in d.supervisor.history]
    print(DeadWorkerPool.made, "worker pools made;", [t.reason for t in d.supervisor.history][:6])
    assert State.SAFE_STOP in states or DeadWorkerPool.made <= 5, \
        f"{DeadWorkerPool.made} workers spawned in 8 s, never SAFE_STOP (states {[x.value for x in states]})"


# -- F16 ---------------------------------------------------------------------------------------
# F16: a HOLD that arrives while PAUSED remembers PAUSED as where "resume" returns to
# (Supervisor._resume_to). The operator's resume then puts the supervisor back in PAUSED, but
# Daemon.request still calls on_request("resume"): the actuation resumes (drive command, rotating)
# and dispatch() lets it out because PAUSED counts as driving. Supervisor PAUSED, magnet spinning,
# and no per-frame path will ever stop it (nothing navigates in PAUSED).
@pytest.mark.looptime
@pytest.mark.parametrize("actuation", ["stepper", "rotation"])
async def test_resume_from_a_hold_that_came_in_paused_does_not_spin_the_rotor(tmp_path, actuation):
    cfg = bench(tmp_path, daemon={"max_run_s": 20.0}, source={"use": "synthetic", "synthetic": {"speed_mm_s": 2.0}},
                actuation={"use": actuation})
    d = daemon(cfg)
    seen = {}

    async def operator():
        await wait_for_state(d, State.NAVIGATING)
        await asyncio.sleep(1.0)
        d.request("pause")
        assert d.rotor.rotating is False
        await asyncio.sleep(0.5)
        # any HOLD while paused: a stage timeout, an output fault, a safety rejection ...
        d.report_fault(Fault("output.null", "submit took 80 ms (deadline 33 ms)", FaultLevel.HOLD, d.clock.now(), {"auto_clear": False}))
        assert d.supervisor.state is State.HOLD
        await asyncio.sleep(0.5)
        seen["resume"] = d.request("resume")
        await asyncio.sleep(1.0)
        seen["state"] = d.supervisor.state
        seen["rotating"] = d.rotor.rotating
        d.stop("done")

    t = asyncio.get_running_loop().create_task(operator())
    await d.serve()
    await t
    print(seen)
    assert not (seen["state"] is State.PAUSED and seen["rotating"]), f"supervisor {seen['state'].value} with the rotor spinning after the resume"


# -- F17 ---------------------------------------------------------------------------------------
# F17: Daemon._shutdown builds the run summary (every plugin's stats()) BEFORE it closes the
# outputs, the source and the executors, with nothing around it: one plugin whose stats() is
# buggy (plugin_stats raises TypeError on purpose) aborts the shutdown -- outputs never closed,
# detector worker never killed, services never stopped, no summary, and serve() raises (vistad run:
# traceback, exit 1).
@pytest.mark.looptime
async def test_shutdown_closes_everything_even_if_a_stats_call_fails(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 2.0}, output={"use": ["null", "badstats"]})
    d = daemon(cfg)
    review.BadStatsOutput.closed.clear()
    try:
        s = await d.serve()
        err = None
    except Exception as e:
        s, err = None, repr(e)
    assert review.BadStatsOutput.closed, f"the output was never closed (serve raised {err})"
    assert err is None, f"serve() raised {err} at shutdown"


# -- F18 ---------------------------------------------------------------------------------------
# F18: Pipeline.hold_outputs() swallows an output's hold() failure with a log line: a rotor that
# cannot be stopped (its quick stop fails) leaves the supervisor in plain HOLD -- no fault, no
# SAFE_STOP, nothing in hold_causes or the status -- while the magnet keeps spinning.
@pytest.mark.looptime
async def test_a_failed_hold_escalates(tmp_path):
    cfg = bench(tmp_path, daemon={"max_run_s": 10.0}, rotor={"use": "badholdrotor"})
    d = daemon(cfg)
    seen = {}

    async def probe():
        await wait_for_state(d, State.NAVIGATING)
        await asyncio.sleep(0.5)
        d.report_fault(Fault("detector", "detector has not returned for 0.33 s", FaultLevel.HOLD, d.clock.now(), {"auto_clear": False}))
        await asyncio.sleep(0.3)
        seen.update(state=d.supervisor.state, rotating=d.rotor.rotating, causes=dict(d.supervisor.hold_causes), faults=dict(d.faults_seen))
        d.stop("done")

    t = asyncio.get_running_loop().create_task(probe())
    await d.serve()
    await t
    print(seen)
    assert seen["rotating"] is True  # the premise: the rotor could not be stopped
    assert seen["state"] is State.SAFE_STOP or any("rotor" in k for k in seen["causes"]), \
        f"the rotor could not be held and is spinning, yet the daemon shows {seen['state'].value} {seen['causes']}"
