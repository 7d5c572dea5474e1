"""Every fault scenario once on the simulated bench (etc/vistad.toml: C-arm renderer, EndoBot
physics, FRI to the in-process controller emulator), in virtual time (looptime) except the ones
that need wall time (worker processes, a slow output on the loop). Prints the table and the
last line ``faults: N injected, N survived, 0 commands from bad data, 0 lines lost``.

    .venv/bin/python bench/faults.py [--only "detector hang,worker kill"] [--at 10]
    .venv/bin/python bench/faults.py --acceptance     # #10's acceptance: a real `vistad run`

``--acceptance`` runs ``vistad run`` (a subprocess, real time, uvloop) on the bench with
``[[faults]] {at_s = 15, stage = "detector", kind = "hang", duration_s = 6}`` and the API on,
watches /api/stream, resumes through POST /api/resume once the hang is over, and reports when
HOLD came, when the rotor reached 0 Hz and the arm stopped, and how the run ended.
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


def config_for(tmp: Path):
    def make(sc: Scenario, faults):
        faults = [dict(f, output=OUTPUT_FOR.get(f.get("output"), f.get("output"))) if "output" in f else f for f in faults]
        cfg = bench_config(BENCH, inline=not (sc.executor == "process" or sc.realtime_only),
                           daemon={"max_run_s": 400.0, "detector_executor": "process" if sc.executor == "process" else "thread"})
        raw = read_toml(BENCH)
        # bench_config's overrides, then our faults and a recording we can count
        raw = _raw_of(cfg, raw)
        raw["output"]["recording"] = {"path": str(tmp / f"rec-{sc.name.replace(' ', '_')}.jsonl"), "overwrite": True}
        raw["faults"] = faults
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


def run_one(sc: Scenario, at_s: float, tmp: Path):
    rec = tmp / f"rec-{sc.name.replace(' ', '_')}.jsonl"
    if sc.executor == "process" or sc.realtime_only:
        import uvloop

        return uvloop.run(run_scenario(config_for(tmp), sc, at_s=at_s, recording=rec))
    if sc.clock_jump_s:
        return None  # the simulated world follows the loop clock: a jump is a test-bench scenario only
    import looptime

    loop = looptime.new_event_loop(start=0.0)
    try:
        return loop.run_until_complete(run_scenario(config_for(tmp), sc, at_s=at_s, recording=rec))
    finally:
        loop.close()


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--only", default=None, help="comma-separated scenario names")
    ap.add_argument("--at", type=float, default=10.0, help="seconds after navigation start")
    ap.add_argument("--duration", type=float, default=None, help="override every scenario's duration_s")
    ap.add_argument("--acceptance", action="store_true")
    ap.add_argument("--budget-ms", type=float, default=None, help="--acceptance: override [deadline] budget_ms (a loaded machine)")
    args = ap.parse_args()
    if args.acceptance:
        return acceptance(budget_ms=args.budget_ms)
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
        w0 = time.perf_counter()
        out = run_one(sc, args.at, tmp)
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
def acceptance(at_s: float = 15.0, duration_s: float = 6.0, budget_ms: float | None = None) -> int:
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
    if budget_ms is not None:  # a loaded machine: the deadline policy would trip before the fault
        raw["deadline"]["budget_ms"] = budget_ms
    raw["faults"] = [{"at_s": at_s, "stage": "detector", "kind": "hang", "duration_s": duration_s}]
    cfg_path = tmp / "vistad.toml"
    from vistad.config import dump_toml

    faults = raw.pop("faults")
    text = dump_toml(raw) + "\n" + "\n".join(
        "[[faults]]\n" + "\n".join(f"{k} = {json.dumps(v)}" for k, v in f.items()) for f in faults) + "\n"
    cfg_path.write_text(text)
    summary_path = tmp / "summary.json"
    log_path = tmp / "vistad.log"  # a file, not a pipe: a full pipe would block the daemon's logging
    with open(log_path, "w") as logf:
        proc = subprocess.Popen([sys.executable, "-m", "vistad.cli", "run", "-c", str(cfg_path), "--summary", str(summary_path)],
                                stdout=logf, stderr=subprocess.STDOUT, cwd=REPO)
    events: dict[str, float] = {}
    url = f"http://127.0.0.1:{port}"

    async def watch() -> None:
        async with aiohttp.ClientSession() as http:
            for _ in range(600):
                try:
                    async with http.get(url + "/api/state") as r:
                        if r.status == 200:
                            break
                except aiohttp.ClientError:
                    pass
                await asyncio.sleep(0.1)
            token = (tmp / "api.token").read_text().strip()
            async with http.ws_connect(url + "/api/stream") as ws:
                async for msg in ws:
                    snap = json.loads(msg.data)
                    st = snap["status"]
                    t = time.monotonic()
                    el = st.get("elapsed_s")
                    if el is not None and "nav_start" not in events:
                        events["nav_start"] = t - el
                    if "nav_start" in events and "hang" not in events and t - events["nav_start"] >= at_s:
                        events["hang"] = events["nav_start"] + at_s
                    if st["state"] == "HOLD" and "hold" not in events and "hang" in events:
                        events["hold"] = t
                        events["hold_reason"] = st["reason"]
                    rotor = snap.get("rotor") or {}
                    if "hold" in events and "rotor_zero" not in events and rotor.get("frequency_hz", 1.0) == 0.0:
                        events["rotor_zero"] = t
                    magnet = snap.get("magnet") or {}
                    if "hold" in events and "arm_still" not in events and not magnet.get("moving", True):
                        events["arm_still"] = t
                    if st["state"] == "HOLD" and "hang" in events and t >= events["hang"] + duration_s + 0.5 and "resumed" not in events:
                        async with http.post(url + "/api/resume", headers={"Authorization": f"Bearer {token}"}) as r:
                            body = await r.json()
                        if r.status == 200:
                            events["resumed"] = t
                        else:
                            events.setdefault("resume_refusals", 0)
                            events["resume_refusals"] += 1
                    if st["state"] in ("DONE", "SAFE_STOP"):
                        events["end_state"] = st["state"]
                        break

    try:
        asyncio.run(watch())
    except (aiohttp.ClientError, ConnectionError) as e:
        print("stream ended:", repr(e))
    if events.get("end_state") == "SAFE_STOP":
        proc.terminate()  # a SAFE_STOP never ends by itself; the exit code must then say so (4)
    rc = proc.wait(timeout=600)
    err = log_path.read_text()
    s = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    rel = lambda k: None if k not in events or "hang" not in events else round(events[k] - events["hang"], 3)  # noqa: E731
    print(json.dumps({
        "exit_code": rc, "result": s.get("result"), "final_state": s.get("final_state"),
        "hold_after_hang_s": rel("hold"), "hold_reason": events.get("hold_reason"),
        "rotor_0hz_after_hang_s": rel("rotor_zero"), "arm_still_after_hang_s": rel("arm_still"),
        "resumed_after_hang_s": rel("resumed"), "resume_refusals": events.get("resume_refusals", 0),
        "holds": s.get("holds"), "hold_reasons": s.get("hold_reasons"), "safe_stops": s.get("safe_stops"),
        "navigation_time_s": s.get("navigation_time_s"), "faults_injected": s.get("faults_injected"),
        "stages": s.get("stages"),
    }, indent=1))
    print(err.strip().splitlines()[-1] if err.strip() else "")
    ok = rc == 0 and s.get("result") == "done" and rel("hold") is not None and rel("hold") <= 1.0 + 0.5
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
