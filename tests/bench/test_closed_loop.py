"""The embedded simulated bench end to end: the default config (helical phantom) and the
sinusoidal example navigate forward and back to DONE with no safety trip, every command over a
real FRI link on loopback — in virtual time (looptime), so a minute of navigation takes seconds.
"""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from vistad.config import load_config, merge_into, read_toml
from vistad.loop.daemon import Daemon, InlineExecutor

REPO = Path(__file__).resolve().parents[2]


def free_udp_ports(n: int) -> list[int]:
    socks, ports = [], []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
        ports.append(s.getsockname()[1])
    for s in socks:
        s.close()
    return ports


def bench_config(path: Path, inline: bool = True, **overrides):
    """A bench config on free UDP ports, recording into a temp folder; ``inline`` renders on the
    loop so that a virtual timeline does not depend on this machine's load."""
    import tempfile

    raw = read_toml(path)
    client, controller = free_udp_ports(2)
    raw["output"]["fri"].update(local_port=client, controller_port=controller)
    raw["output"]["sim_robot"].update(bind_port=controller, client_port=client)
    if "recording" in raw["output"]:
        raw["output"]["recording"]["path"] = str(Path(tempfile.mkdtemp(prefix="vistad-rec-")) / "rec-{session}.jsonl")
    raw["daemon"]["loop"] = "asyncio"
    if inline:
        raw["source"]["sim"]["render_thread"] = False
    # nested tables merge key by key, as config layers do (output={"sim_robot": {...}} keeps the ports set above)
    merge_into(raw, overrides, "test", {})
    return load_config(path, raw=raw)


@pytest.mark.looptime
@pytest.mark.parametrize("config", ["etc/vistad.toml", "etc/examples/sinusoid.toml"])
async def test_bench_navigates_forward_and_back_to_done(config):
    cfg = bench_config(REPO / config, daemon={"max_run_s": 400.0})
    d = Daemon(cfg, executor=InlineExecutor())
    s = await d.serve()
    assert s["result"] == "done", s["transitions"]
    assert s["safe_stops"] == 0 and s["holds"] == 0
    assert s["final_milestone"] == 0  # back at the start
    fri = s["outputs"]["fri"]
    assert fri.get("ik_failures", 0) == 0
    emu = d.ctx.shared["sim.robot"]
    assert emu.stats.safety_stops == 0
    # event-driven: a handful of arm movements per milestone passed, not one per frame
    n = d.ctx.twin.n_milestones
    assert 2 * (n - 1) - 4 <= s["arm_movements"] <= 4 * n
    assert 20.0 < s["navigation_time_s"] < 300.0
    assert s["dose_mgy"] > 0 and s["xray_on_time_s"] > 0
    # every plugin's stats in the one shape (protocols.Stats), the detector's and localizer's too
    assert s["detector"]["frames"] > 0 and s["localizer"]["frames"] > 0
    assert s["localizer"]["accepted"] > 0 and s["actuation"]["arm_movements"] == s["arm_movements"]


@pytest.mark.looptime
async def test_event_driven_moves_the_arm_10x_less_than_continuous_reaiming():
    """The paper's point (VISTA step 7) on the helical phantom: at equal success, re-aiming the
    magnet every frame moves the arm at least ten times as often as event-driven commands.
    The forward leg only (the way back is the same comparison again; it halves the test)."""
    results = {}
    for strategy in ("margin", "continuous"):
        cfg = bench_config(REPO / "etc/vistad.toml", daemon={"max_run_s": 400.0},
                           actuation={"use": strategy, strategy: {"return_to_start": False}})
        s = await Daemon(cfg, executor=InlineExecutor()).serve()
        assert s["result"] == "done", (strategy, s["transitions"])
        results[strategy] = s["arm_movements"]
    assert results["continuous"] >= 10 * results["margin"], results
