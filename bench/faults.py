"""Every fault scenario once on the simulated bench (etc/vistad.toml: C-arm renderer, EndoBot
physics, FRI to the in-process controller emulator), in virtual time (looptime) except the ones
that need wall time (worker processes, a slow output on the loop). Prints the table and the
last line ``faults: N injected, N survived, 0 commands from bad data, 0 lines lost``.

    .venv/bin/python bench/faults.py [--only "detector hang,worker kill"] [--at 10]
    .venv/bin/python bench/faults.py --acceptance     # #10's acceptance: a real `vistad run`
    .venv/bin/python bench/faults.py --acceptance --loaded   # the same on an overloaded shared machine

``--acceptance`` runs ``vistad run`` (a subprocess, real time, uvloop) on the bench with
``[[faults]] {at_s = 15, stage = "detector", kind = "hang", duration_s = 6}`` and the API on,
watches /api/stream, resumes through POST /api/resume once the hang has been over for 0.5 s
(and any other HOLD at once: on a loaded machine the FRI link drops), and reports when HOLD
came, when the rotor reached 0 Hz and the arm stopped, and how the run ended.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import json
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from tests.bench.test_closed_loop import bench_config  # noqa: E402
from tests.faults.scenarios import HEADER, SCENARIOS, WORKER_SCENARIOS, Scenario, run_scenario  # noqa: E402
from vistad import logging as vlog  # noqa: E402
from vistad.config import load_config, read_toml  # noqa: E402

BENCH = REPO / "etc" / "vistad.toml"
OUTPUT_FOR = {"ROTOR": "sim", "null": "fri"}  # the fake bench's outputs -> the simulated bench's


def config_for(tmp: Path, forward_only: bool = False, rt_budget_ms: float | None = None):
    def make(sc: Scenario, faults):
        faults = [dict(f, output=OUTPUT_FOR.get(f.get("output"), f.get("output"))) if "output" in f else f for f in faults]
        cfg = bench_config(BENCH, inline=not (sc.executor == "process" or sc.realtime_only),
                           daemon={"max_run_s": 400.0, "detector_executor": "process" if sc.executor == "process" else "thread"})
        raw = read_toml(BENCH)
        # bench_config's overrides, then our faults and a recording we can count
        raw = _raw_of(cfg, raw)
        raw["output"]["recording"] = {"path": str(tmp / f"rec-{sc.name.replace(' ', '_')}.jsonl"), "overwrite": True}
        raw["faults"] = faults
        if rt_budget_ms is not None and (sc.executor == "process" or sc.realtime_only):
            raw["deadline"]["budget_ms"] = rt_budget_ms  # wall-clock runs on a loaded machine
        if forward_only:  # DONE at the far end: about half the navigation (a loaded machine)
            raw["actuation"][raw["actuation"]["use"]]["return_to_start"] = False
        return load_config(BENCH, raw=raw)
    return make


def _raw_of(cfg, raw):
    """The raw tables of a bench_config (ports, loop, render thread) with ours on top."""
    eff = cfg.effective()
    for key in ("daemon", "source", "output"):
        raw[key] = eff[key]
    for out in ("fri", "sim_robot"):
        raw["output"][out] = eff["output"][out]
    return raw


def run_one(sc: Scenario, at_s: float, tmp: Path, forward_only: bool = False, rt_budget_ms: float | None = None):
    rec = tmp / f"rec-{sc.name.replace(' ', '_')}.jsonl"
    if sc.executor == "process" or sc.realtime_only:
        import uvloop

        return uvloop.run(run_scenario(config_for(tmp, forward_only, rt_budget_ms), sc, at_s=at_s, recording=rec))
    if sc.clock_jump_s:
        return None  # the simulated world follows the loop clock: a jump is a test-bench scenario only
    import looptime

    loop = looptime.new_event_loop(start=0.0)
    try:
        return loop.run_until_complete(run_scenario(config_for(tmp, forward_only), sc, at_s=at_s, recording=rec))
    finally:
        loop.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=None, help="comma-separated scenario names")
    ap.add_argument("--at", type=float, default=10.0, help="seconds after navigation start")
    ap.add_argument("--duration", type=float, default=None, help="override every scenario's duration_s")
    ap.add_argument("--acceptance", action="store_true")
    ap.add_argument("--forward-only", action="store_true", help="navigate to the far end only (return_to_start = false): half the time")
    ap.add_argument("--budget-ms", type=float, default=None, help="override [deadline] budget_ms of the wall-clock runs (--acceptance, worker and output-slow scenarios) on a loaded machine")
    ap.add_argument("--max-run-s", type=float, default=400.0, help="--acceptance: daemon.max_run_s of the run")
    ap.add_argument("--loaded", action="store_true",
                    help="--acceptance on an overloaded shared machine: budget_ms 400 (unless given), the FRI emulator on the "
                         "daemon's loop with quality thresholds 0.5/0.8 missed, fri timeout_s 1.0 (say so with the figures)")
    args = ap.parse_args()
    if args.acceptance:
        return acceptance(budget_ms=args.budget_ms, max_run_s=args.max_run_s, loaded=args.loaded)
    vlog.configure("error", "console")
    scenarios = [*SCENARIOS, *WORKER_SCENARIOS]
    if args.only:
        want = {s.strip() for s in args.only.split(",")}
        scenarios = [s for s in scenarios if s.name in want]
    tmp = Path(tempfile.mkdtemp(prefix="vistad-faults-"))
    print(HEADER + f" {'wall s':>6}", flush=True)
    injected = survived = bad = lost = 0
    for sc in scenarios:
        if args.duration is not None and sc.duration_s:
            sc = dataclasses.replace(sc, duration_s=args.duration)
        sc = dataclasses.replace(sc, bound_s=sc.bound_s + 0.5)  # the bench's stages are slower than the fakes'
        if args.budget_ms is not None and (sc.executor == "process" or sc.realtime_only) and sc.fault.get("kind") == "slow":
            sc = dataclasses.replace(sc, bound_s=sc.bound_s + sc.fault.get("factor", 0.0) * (args.budget_ms - 33.0) / 1000.0)
        w0 = time.perf_counter()
        out = run_one(sc, args.at, tmp, args.forward_only, args.budget_ms)
        if out is None:
            continue
        injected += 1
        survived += out.survived(sc)
        bad += out.commands_from_bad_data
        lost += max(0, out.lines_lost or 0)
        print(out.row() + f" {time.perf_counter() - w0:>6.1f}" + f"  rotor 0 Hz +{out.rotor_stopped_after_hold_s}s, arm held +{out.arm_still_after_hold_s}s", ("" if out.survived(sc) else f"  FAILED {out.result} {out.reasons}"), flush=True)
    print(f"faults: {injected} injected, {survived} survived, {bad} commands from bad data, {lost} lines lost")
    return 0 if survived == injected and bad == 0 and lost == 0 else 1


# -- the acceptance run -------------------------------------------------------------------------
def acceptance(at_s: float = 15.0, duration_s: float = 6.0, budget_ms: float | None = None, max_run_s: float = 400.0,
               loaded: bool = False) -> int:
    """#10's acceptance on a real ``vistad run``. The operator (this script, through the API)
    resumes the hang's HOLD once the hang has been over for 0.5 s, and any other HOLD at once
    (on a loaded machine the FRI link's quality drops and the arm output holds: a correct
    reaction, counted and named in the result, not the fault under test). Every time is on the
    daemon's clock: the stream's snapshots carry it, the summary's transitions are relative to
    its start."""
    import aiohttp

    tmp = Path(tempfile.mkdtemp(prefix="vistad-accept-"))
    raw = read_toml(BENCH)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    raw["navigation"]["twin"] = str(BENCH.parent / raw["navigation"]["twin"])
    raw["navigation"]["registration"] = str(BENCH.parent / raw["navigation"]["registration"])
    raw["output"]["recording"]["path"] = str(tmp / "rec.jsonl")
    raw["api"] = {"enabled": True, "port": port, "token_file": str(tmp / "api.token")}
    raw["daemon"]["max_run_s"] = max_run_s
    if loaded:  # a shared, overloaded machine (reported as such): stalls of 100s of ms are normal
        budget_ms = budget_ms or 400.0
        # the emulator on the daemon's loop (a stall then delays both ends alike) and tolerant of late replies
        raw["output"]["sim_robot"].update(run_in="inline", good_miss_frac=0.5, fair_miss_frac=0.8)
        raw["output"]["fri"]["timeout_s"] = 1.0
    if budget_ms is not None:  # a loaded machine: the deadline policy would trip before the fault
        raw["deadline"]["budget_ms"] = budget_ms
    faults = [{"at_s": at_s, "stage": "detector", "kind": "hang", "duration_s": duration_s}]
    cfg_path = tmp / "vistad.toml"
    from vistad.config import dump_toml

    text = dump_toml(raw) + "\n" + "\n".join(
        "[[faults]]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in f.items()) for f in faults) + "\n"
    cfg_path.write_text(text)
    summary_path = tmp / "summary.json"
    log_path = tmp / "vistad.log"  # a file, not a pipe: a full pipe would block the daemon's logging
    cmd = [sys.executable, "-m", "vistad.cli", "run", "-c", str(cfg_path), "--summary", str(summary_path)]
    print("config:", cfg_path, "\ncommand:", " ".join(cmd), flush=True)
    with open(log_path, "w") as logf:
        proc = subprocess.Popen(cmd, stdout=logf, stderr=subprocess.STDOUT, cwd=REPO)
    snaps: list[tuple[float, str, str, float | None, bool | None]] = []  # daemon t, state, reason, rotor Hz, arm moving
    ops = {"resumes": 0, "refusals": 0, "refusal_reasons": {}, "nav_start": None, "end_state": None}
    url = f"http://127.0.0.1:{port}"

    async def watch() -> None:
        async with aiohttp.ClientSession() as http:
            for _ in range(1200):
                if proc.poll() is not None:
                    return
                try:
                    async with http.get(url + "/api/state") as r:
                        if r.status == 200:
                            break
                except aiohttp.ClientError:
                    pass
                await asyncio.sleep(0.1)
            token = (tmp / "api.token").read_text().strip()
            last_try = -1.0
            async with http.ws_connect(url + "/api/stream") as ws:
                async for msg in ws:
                    snap = json.loads(msg.data)
                    st, t = snap["status"], float(snap["t"])
                    rotor, magnet = snap.get("rotor") or {}, snap.get("magnet") or {}
                    snaps.append((t, st["state"], st.get("reason") or "", rotor.get("frequency_hz"), magnet.get("moving")))
                    if st.get("elapsed_s") is not None and ops["nav_start"] is None:
                        ops["nav_start"] = t - st["elapsed_s"]
                    if st["state"] in ("DONE", "SAFE_STOP"):
                        ops["end_state"] = st["state"]
                        break
                    if st["state"] != "HOLD" or ops["nav_start"] is None or t - last_try < 0.3:
                        continue
                    hang0 = ops["nav_start"] + at_s
                    if hang0 - 0.5 <= t < hang0 + duration_s + 0.5:
                        continue  # the operator waits until the hang has been over for 0.5 s
                    last_try = t
                    async with http.post(url + "/api/resume", headers={"Authorization": f"Bearer {token}"}) as r:
                        body = await r.json()
                    if r.status == 200:
                        ops["resumes"] += 1
                    else:
                        ops["refusals"] += 1
                        why = str(body.get("error", body))[:80]
                        ops["refusal_reasons"][why] = ops["refusal_reasons"].get(why, 0) + 1

    try:
        asyncio.run(watch())
    except (aiohttp.ClientError, ConnectionError) as e:
        print("stream ended:", repr(e))
    if ops["end_state"] == "SAFE_STOP":
        proc.terminate()  # a SAFE_STOP never ends by itself; the exit code must then say so (4)
    rc = proc.wait(timeout=max_run_s + 120)
    s = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    out = acceptance_figures(s, snaps, ops, at_s, duration_s)
    print(json.dumps({"exit_code": rc, **out, "operator": ops, "holds": s.get("holds"), "hold_reasons": s.get("hold_reasons"),
                      "safe_stops": s.get("safe_stops"), "navigation_time_s": s.get("navigation_time_s"),
                      "faults_injected": s.get("faults_injected"), "stages": s.get("stages")}, indent=1))
    err = log_path.read_text().strip().splitlines()
    print(err[-1] if err else "")
    bound = 1.0 + 0.5  # navigation.max_stale_s + 0.5 s
    ok = (rc == 0 and s.get("result") == "done" and out["hold_after_hang_s"] is not None and out["hold_after_hang_s"] <= bound
          and out["rotor_0hz_after_hold_s"] is not None and out["rotor_0hz_after_hold_s"] <= 1.0
          and out["arm_still_after_hold_s"] is not None and out["arm_still_after_hold_s"] <= 1.0)
    print("acceptance:", "PASS" if ok else "FAIL", f"(bound: HOLD within {bound} s of the hang, rotor 0 Hz and arm still within 1 s more, DONE)")
    return 0 if ok else 1


def acceptance_figures(s: dict, snaps: list, ops: dict, at_s: float, duration_s: float) -> dict:
    """The hang's HOLD, rotor stop and arm stop on the daemon's clock, from the summary's
    transitions (relative to the daemon's start) and the stream's snapshots (absolute)."""
    out: dict = {"result": s.get("result"), "final_state": s.get("final_state"), "state_at_hang": None,
                 "hold_after_hang_s": None, "hold_reason": None, "rotor_0hz_after_hold_s": None, "arm_still_after_hold_s": None,
                 "resumed_after_hang_end_s": None, "other_holds": []}
    trans = s.get("transitions") or []
    inj = ((s.get("faults_injected") or [{}])[0] or {}).get("injected_at_s")
    nav = next((tr for tr in trans if tr["to"] == "NAVIGATING" and tr["reason"] == "start"), None)
    if nav is None or ops.get("nav_start") is None:
        return out
    t_start_abs = ops["nav_start"] - nav["t"]  # the daemon's t_started on its own clock
    hang_rel = nav["t"] + (inj if inj is not None else at_s)
    out["hang_injected_at_s"] = inj
    before = [tr for tr in trans if tr["t"] <= hang_rel]
    out["state_at_hang"] = before[-1]["to"] if before else None
    hold = next((tr for tr in trans if tr["t"] >= hang_rel - 1e-6 and tr["to"] == "HOLD" and tr["reason"].startswith("detector")), None)
    out["other_holds"] = [tr["reason"] for tr in trans if tr["to"] == "HOLD" and tr is not hold]
    if hold is None:
        return out
    out["hold_after_hang_s"], out["hold_reason"] = round(hold["t"] - hang_rel, 3), hold["reason"]
    hold_abs = t_start_abs + hold["t"]
    r0 = next((t for t, _, _, hz, _ in snaps if t >= hold_abs and hz == 0.0), None)
    a0 = next((t for t, _, _, _, mv in snaps if t >= hold_abs and mv is False), None)
    out["rotor_0hz_after_hold_s"] = None if r0 is None else round(r0 - hold_abs, 3)
    out["arm_still_after_hold_s"] = None if a0 is None else round(a0 - hold_abs, 3)
    res = next((tr for tr in trans if tr["t"] > hold["t"] and tr["from"] == "HOLD" and tr["to"] == "NAVIGATING"), None)
    out["resumed_after_hang_end_s"] = None if res is None else round(res["t"] - (hang_rel + duration_s), 3)
    return out


if __name__ == "__main__":
    sys.exit(main())
