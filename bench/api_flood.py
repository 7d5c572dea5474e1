"""Does a flood of API requests disturb the loop? (issue 7's acceptance measurement)

Runs the real daemon in this process (uvloop, real time, production clock, detector on its
thread pool) navigating the straight test twin (the test plugins: a robot that moves only while
the rotor spins), with the control/status API on loopback and, with --fri (default), the FRI
output talking to the robot-controller emulator in a second process over UDP on loopback. A
third process floods GET /api/state (1,000 requests by default, as fast as a few concurrent
connections go). Measured per phase, "baseline" (navigating, no flood) against "flood":

* the daemon's event-loop ready lag (daemon.lag.stats: how long a callback that is ready
  waits before the loop runs it), p50/p99/max;
* the end-to-end frame latency (daemon.deadline) p99;
* with --fri, the FRI reply latency as the emulator sees it (request sent -> reply received),
  p50/p99/max, and replies that came late or never.

    .venv/bin/python bench/api_flood.py [--requests 1000] [--concurrency 8] [--baseline-s 5] [--no-fri]

Three busy processes share this machine's cores, so the emulator's own scheduling shows in
its latency; the baseline phase carries the same processes (the flooder idles), so the
difference between the phases is what the flood adds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


# -- the robot-controller emulator (child process) ---------------------------------------------------
def _quiet() -> None:
    import structlog

    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(40))  # errors only


def emulator_main(conn, port: int, period_ms: int) -> None:
    _quiet()
    from vistad.clock import LoopClock
    from vistad.sim.robot import EmulatorConfig, RobotEmulator

    async def main() -> None:
        # the connection-quality window of etc/vistad.toml's emulator: a shared PC stalls now and then
        cfg = EmulatorConfig(version="2.7", period_ms=period_ms, bind_host="127.0.0.2", bind_port=port,
                             client_host="127.0.0.1", client_port=port, quality_window=500,
                             good_miss_frac=0.1, fair_miss_frac=0.2)
        emu = RobotEmulator(cfg, LoopClock())
        await emu.start()
        loop = asyncio.get_running_loop()
        conn.send("ready")
        while True:  # the pipe is read on a thread: a blocking recv never holds the emulator's loop
            msg = await loop.run_in_executor(None, conn.recv)
            if msg == "mark":
                conn.send(len(emu.stats.latencies_s))
            elif msg == "stop":
                break
        s = emu.stats
        lat = list(s.latencies_s)
        state = emu.session_state.name
        await emu.stop()
        conn.send({"latencies_s": lat, "sent": s.sent, "replies": s.replies, "late": s.late, "missing": s.missing,
                   "safety_stops": s.safety_stops, "state": state})

    asyncio.run(main())


# -- the flooder (child process) --------------------------------------------------------------------
def flood_main(conn, url: str, requests: int, concurrency: int) -> None:
    import aiohttp

    async def main() -> None:
        conn.send("ready")
        while conn.recv() != "go":
            pass
        lat: list[float] = []
        codes: dict[int, int] = {}
        left = requests

        async def worker(http: aiohttp.ClientSession) -> None:
            nonlocal left
            while left > 0:
                left -= 1
                t0 = time.perf_counter()
                async with http.get(url) as r:
                    await r.read()
                    codes[r.status] = codes.get(r.status, 0) + 1
                lat.append(time.perf_counter() - t0)

        t0 = time.perf_counter()
        connector = aiohttp.TCPConnector(limit=concurrency)
        async with aiohttp.ClientSession(connector=connector) as http:
            await asyncio.gather(*[worker(http) for _ in range(concurrency)])
        conn.send({"wall_s": time.perf_counter() - t0, "latencies_s": lat, "codes": codes})

    asyncio.run(main())


# -- the daemon (this process) ----------------------------------------------------------------------
def _summary(samples) -> dict[str, float]:
    a = np.asarray(list(samples), dtype=float)
    if not a.size:
        return {"n": 0, "p50": float("nan"), "p99": float("nan"), "max": float("nan")}
    p50, p99 = np.percentile(a, [50, 99])
    return {"n": int(a.size), "p50": float(p50), "p99": float(p99), "max": float(a.max())}


def _samples(stats, start: int, end: int) -> list[float]:
    # LatencyStats keeps every sample in order (up to 200k) for run summaries: slice the phase
    return list(stats._reservoir[start:end])


def write_config(tmp: Path, fri_port: int | None, api_port: int, period_ms: int = 5) -> Path:
    from tests.core import fakes

    tables: dict = {
        "daemon": {"loop": "uvloop", "exit_when_done": False, "max_run_s": 300.0, "status_interval_s": 5.0},
        "navigation": {"start": "on-request", "max_stale_s": 1.0},
        "source": {"use": "driven", "driven": {"speed_mm_s": 3.0, "start_mm": 2.0, "fps": 15.0}},
        "rotor": {"use": "drivenrotor"},
    }
    if fri_port is not None:
        tables["output"] = {"use": ["fri"], "fri": {
            "controller_host": "127.0.0.2", "controller_port": fri_port, "local_host": "127.0.0.1", "local_port": fri_port,
            # T_magnet0_twin: the first actuator milestone (90 mm above the vessel start, spin axis
            # -x) is the magnet's start pose (tool +z), so navigating moves the magnet along its axis
            "base_from_twin": {"position_mm": [-90.0, 0.0, 0.0], "quaternion_wxyz": [0.7071067811865476, 0.0, 0.7071067811865476, 0.0]},
            "timeout_s": 0.2, "send_period_ms": period_ms,   # the emulator's period: another is refused
        }}
    return fakes.write_bench(tmp, **tables)


async def measure(args, ctx) -> dict:
    from tests.core import fakes
    from tests.service import driven
    from vistad.clock import MonotonicClock
    from vistad.config import load_config
    from vistad.io.api import ApiOptions
    from vistad.loop.daemon import Daemon
    from vistad.loop.supervisor import State
    from vistad.service import ApiService, SdNotifyService

    tmp = Path(tempfile.mkdtemp(prefix="vistad-api-flood-"))
    cfg_path = write_config(tmp, args.fri_port if args.fri else None, 0, args.period_ms)
    cfg = load_config(cfg_path, extra_plugins=(fakes, driven))
    notify = SdNotifyService()
    api = ApiService(ApiOptions(enabled=True, port=0, max_requests_hz=args.max_requests_hz), config_path=cfg_path, reload=notify.request_reload)
    d = Daemon(cfg, clock=MonotonicClock(), services=[notify, api], extra_plugins=(fakes, driven))
    loop = asyncio.get_running_loop()

    async def recv(conn, timeout_s: float = 60.0):
        # on a thread: Connection.recv needs a blocking fd (add_reader would make it non-blocking)
        if not await loop.run_in_executor(None, conn.poll, timeout_s):
            raise SystemExit(f"no answer from a child process within {timeout_s} s")
        return await loop.run_in_executor(None, conn.recv)

    serve = loop.create_task(d.serve())
    out: dict = {}
    try:
        # as an operator would: arm and start once the arm output has been ready for a second
        t_end = loop.time() + 30.0
        t_ready = None
        while True:
            if serve.done() or loop.time() > t_end:
                raise SystemExit(f"the daemon did not become ready (state {d.supervisor.state.value}, "
                                 f"result {d.result}); is port {args.fri_port} free?")
            ready = api.server is not None and api.server.port and d.state is not None and d._outputs_ready()
            t_ready = (t_ready or loop.time()) if ready else None
            if t_ready is not None and loop.time() - t_ready >= 1.0:
                break
            await asyncio.sleep(0.05)
        d.request("arm")
        d.request("start")
        assert d.supervisor.state is State.NAVIGATING
        flood_conn = ctx["flood_conn"]
        flood_conn.send(("url", f"{api.url}api/state"))
        assert await recv(flood_conn) == "ready"
        # warm-up; a HOLD (e.g. the controller left commanding) is resumed as an operator would
        resumes = 0
        t_warm = loop.time() + args.warmup_s
        while loop.time() < t_warm:
            if d.supervisor.state is State.HOLD and d._outputs_ready() and resumes < 5:
                d.request("resume")
                resumes += 1
            await asyncio.sleep(0.1)
        out["resumes_in_warmup"] = resumes
        emu = ctx.get("emu_conn")

        async def mark() -> dict:
            m = {"lag": d.lag.stats.count, "e2e": d.deadline.stats["end_to_end"].count, "t": d.clock.now(),
                 "state": d.supervisor.state.value}
            if emu is not None:
                emu.send("mark")
                m["fri"] = await recv(emu)
            return m

        a = await mark()
        await asyncio.sleep(args.baseline_s)
        b = await mark()
        flood_conn.send("go")
        flood = await recv(flood_conn, timeout_s=300.0)
        c = await mark()
        out["flood"] = flood
        out["marks"] = (a, b, c)
        out["lag"] = {name: _summary(_samples(d.lag.stats, x["lag"], y["lag"])) for name, x, y in (("baseline", a, b), ("flood", b, c))}
        e2e = d.deadline.stats["end_to_end"]
        out["e2e"] = {name: _summary(_samples(e2e, x["e2e"], y["e2e"])) for name, x, y in (("baseline", a, b), ("flood", b, c))}
        out["state"] = d.supervisor.state.value
        t0 = d.t_started or 0.0
        out["transitions"] = [(round(t.t - t0, 2), t.new.value, t.reason) for t in d.supervisor.history]
        out["phase_t"] = [round(x["t"] - t0, 2) for x in (a, b, c)]
        out["api_counts"] = dict(api.server.counts)
        if emu is not None:
            emu.send("stop")
            res = await recv(emu)
            lat = np.asarray(res["latencies_s"]) * 1000.0
            out["fri"] = {name: _summary(lat[x["fri"]:y["fri"]]) for name, x, y in (("baseline", a, b), ("flood", b, c))}
            out["fri_totals"] = {k: res[k] for k in ("sent", "replies", "late", "missing", "safety_stops", "state")}
            out["fri_output"] = d.outputs[0].stats() if d.outputs else None
    finally:
        d.stop("bench done")
        await serve
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=1000)
    ap.add_argument("--concurrency", type=int, default=8)
    ap.add_argument("--warmup-s", type=float, default=2.0)
    ap.add_argument("--baseline-s", type=float, default=5.0)
    ap.add_argument("--no-fri", dest="fri", action="store_false", help="without the FRI output and emulator")
    ap.add_argument("--fri-port", type=int, default=30231)
    ap.add_argument("--period-ms", type=int, default=5, help="FRI send period of the emulator")
    ap.add_argument("--max-requests-hz", type=float, default=200.0, help="the API's [api] max_requests_hz (1e6: no pacing)")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    args = ap.parse_args()
    import uvloop

    _quiet()
    mpc = mp.get_context("spawn")
    ctx: dict = {}
    procs = []
    # the child processes start before the daemon: starting one later would itself show as lag
    flood_parent, flood_child = mpc.Pipe()
    fp = mpc.Process(target=_flood_with_url, args=(flood_child, args.requests, args.concurrency), daemon=True)
    fp.start()
    procs.append(fp)
    ctx["flood_conn"] = flood_parent
    if args.fri:
        emu_parent, emu_child = mpc.Pipe()
        ep = mpc.Process(target=emulator_main, args=(emu_child, args.fri_port, args.period_ms), daemon=True)
        ep.start()
        procs.append(ep)
        if emu_parent.recv() != "ready":
            raise SystemExit("the emulator did not start")
        ctx["emu_conn"] = emu_parent
    try:
        with asyncio.Runner(loop_factory=uvloop.new_event_loop) as runner:
            out = runner.run(measure(args, ctx))
    finally:
        for p in procs:
            p.join(timeout=10)
            if p.is_alive():
                p.terminate()
    report(args, out)
    if args.json:
        args.json.write_text(json.dumps(out, indent=1, default=float))
    return 0


def _flood_with_url(conn, requests: int, concurrency: int) -> None:
    kind, url = conn.recv()
    assert kind == "url"
    flood_main(conn, url, requests, concurrency)


def report(args, out: dict) -> None:
    f = out["flood"]
    lat = np.asarray(f["latencies_s"]) * 1000.0
    ok = f["codes"].get(200, 0)
    print(f"API paced at {args.max_requests_hz:g} requests/s")
    print(f"flood: {args.requests} x GET /api/state, {args.concurrency} connections: {f['wall_s']:.2f} s "
          f"({args.requests / f['wall_s']:.0f} req/s), {ok} x 200, others {({k: v for k, v in f['codes'].items() if k != 200})}; "
          f"client latency p50 {np.percentile(lat, 50):.2f} ms, p99 {np.percentile(lat, 99):.2f} ms")
    rows = [("loop ready lag (ms)", out["lag"]), ("frame end-to-end (ms)", out["e2e"])]
    if "fri" in out:
        rows.append(("FRI reply latency (ms)", out["fri"]))
    print(f"\n{'metric':<24} {'phase':<9} {'n':>6} {'p50':>8} {'p99':>8} {'max':>8}")
    for name, phases in rows:
        for phase in ("baseline", "flood"):
            s = phases[phase]
            print(f"{name:<24} {phase:<9} {s['n']:>6} {s['p50']:>8.3f} {s['p99']:>8.3f} {s['max']:>8.3f}")
    if "fri_totals" in out:
        t = out["fri_totals"]
        print(f"\nFRI emulator: sent {t['sent']}, replies {t['replies']}, late {t['late']}, missing {t['missing']}, "
              f"safety stops {t['safety_stops']}, final state {t['state']}")
    a, b, c = out["marks"]
    print(f"daemon state at the phase marks: {a['state']} / {b['state']} / {c['state']} (resumed {out['resumes_in_warmup']} x in warm-up); "
          f"phases start at {out['phase_t']} s; transitions:")
    for t, state, reason in out["transitions"]:
        print(f"  {t:7.2f} s  {state:<11} {reason}")


if __name__ == "__main__":
    sys.exit(main())
