"""The control/status API: the token file, authorization (401 changes nothing), refused
transitions (409), the annotated frame (overlays where the twin projects, encodes rate-limited
and cached), the twin for the 3-D view, the rate-limited stream and the dashboard files.
Real time on loopback, with the test plugins."""

from __future__ import annotations

import asyncio
import concurrent.futures
import os
import stat
import types

import aiohttp
import cv2
import numpy as np
import pytest

from tests.core.fakes import H, W
from tests.service.helpers import api_daemon, serve_with, wait_for
from vistad.bus import FRAME, RECORD, Bus
from vistad.clock import ManualClock
from vistad.errors import InputError
from vistad.io.api import ApiOptions, FrameJpegCache, load_or_create_token
from vistad.service import ApiService, SdNotifyService, make_services
from vistad.types import Detection, Frame, FrameRecord, NavState

DRIVEN = {"source": {"use": "driven", "driven": {"speed_mm_s": 4.0, "start_mm": 50.0}}, "rotor": {"use": "drivenrotor"}}


# -- the token file ----------------------------------------------------------------------------
def test_token_created_0600_then_reused(tmp_path):
    p = tmp_path / "sub" / "api.token"
    tok = load_or_create_token(p)
    assert stat.S_IMODE(p.stat().st_mode) == 0o600
    assert len(tok) >= 32 and p.read_text().strip() == tok
    assert load_or_create_token(p) == tok
    assert [f.name for f in p.parent.iterdir()] == ["api.token"]  # no temp file left


@pytest.mark.parametrize("mode", [0o644, 0o640, 0o604, 0o660])
def test_token_readable_by_others_refused(tmp_path, mode):
    p = tmp_path / "api.token"
    p.write_text("x" * 40 + "\n")
    os.chmod(p, mode)
    with pytest.raises(InputError) as e:
        load_or_create_token(p)
    msg = str(e.value)
    assert str(p) in msg and f"mode {mode:04o}" in msg and "group/others" in msg and f"chmod 600 {p}" in msg


def test_token_empty_or_short_refused(tmp_path):
    p = tmp_path / "api.token"
    p.write_text("\n")
    os.chmod(p, 0o600)
    with pytest.raises(InputError, match="at least 16 characters"):
        load_or_create_token(p)


def test_services_refuse_to_start_with_a_readable_token(tmp_path):
    p = tmp_path / "api.token"
    p.write_text("y" * 40)
    os.chmod(p, 0o644)
    cfg = types.SimpleNamespace(path=tmp_path / "vistad.toml", daemon=types.SimpleNamespace(status_interval_s=1.0),
                                settings={"api": ApiOptions(enabled=True, token_file="api.token")})
    with pytest.raises(InputError, match="readable or writable by group/others"):
        make_services(cfg)
    os.chmod(p, 0o600)
    services = make_services(cfg)
    assert [type(s) for s in services] == [SdNotifyService, ApiService]
    assert services[1].token == "y" * 40 and services[1].token_path == p
    assert services[1].reload == services[0].request_reload  # one reload path for SIGHUP and the API
    cfg.settings = {}
    assert [type(s) for s in make_services(cfg)] == [SdNotifyService]  # [api] disabled by default


# -- control and status ------------------------------------------------------------------------
async def test_state_auth_refusals_and_goal(tmp_path):
    d, _, svc = api_daemon(tmp_path, navigation={"start": "on-request"}, **DRIVEN)
    seen: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        base = svc.url + "api/"
        good = {"Authorization": f"Bearer {svc.token}"}
        async with aiohttp.ClientSession() as http:
            async with http.get(base + "state") as r:
                seen["state"] = (r.status, await r.json())
            for name, headers in [("none", {}), ("wrong", {"Authorization": "Bearer " + "z" * 43}),
                                  ("basic", {"Authorization": f"Basic {svc.token}"})]:
                async with http.post(base + "arm", headers=headers) as r:
                    seen[name] = (r.status, r.headers.get("WWW-Authenticate"), d.supervisor.state.value)
            async with http.post(base + "start", headers=good) as r:
                seen["start_idle"] = (r.status, await r.json())
            async with http.post(base + "arm", headers={**good, "Origin": "http://evil.example"}) as r:
                seen["cross_origin"] = (r.status, d.supervisor.state.value)
            async with http.post(base + "arm", headers={**good, "Origin": svc.url.rstrip("/")}) as r:
                seen["arm"] = (r.status, await r.json())
            async with http.post(base + "start", headers=good) as r:
                seen["start"] = (r.status, await r.json())
            async with http.post(base + "arm", headers=good) as r:
                seen["arm_again"] = (r.status, await r.json())
            bad_goals = [b"not json", b'{"milestone": "3"}', b'{"milestone": true}', b'{"milestone": 21}', b'[3]']
            seen["bad_goals"] = []
            for body in bad_goals:
                async with http.post(base + "goal", headers={**good, "Content-Type": "application/json"}, data=body) as r:
                    seen["bad_goals"].append((r.status, (await r.json())["error"]))
            async with http.post(base + "goal", headers=good, json={"milestone": 3}) as r:
                seen["goal"] = (r.status, await r.json())
            async with http.post(base + "pause", headers=good) as r:
                seen["pause"] = (r.status, await r.json(), d.ctx.shared["drive"]["rotating"])
            async with http.post(base + "teleport", headers=good) as r:
                seen["unknown"] = r.status
            async with http.get(base + "state") as r:
                seen["state_after"] = (await r.json())["state"]

    await serve_with(d, client)
    status, body = seen["state"]
    assert status == 200 and body["state"] == "IDLE"
    assert set(body) == set(d.status())  # exactly the daemon's snapshot
    for name in ("none", "wrong", "basic"):
        assert seen[name] == (401, 'Bearer realm="vistad"', "IDLE")  # 401 and nothing changed
    assert seen["start_idle"] == (409, {"error": "cannot start while IDLE", "request": "start", "state": "IDLE"})
    assert seen["cross_origin"] == (403, "IDLE")
    assert seen["arm"] == (200, {"request": "arm", "state": "ARMED"})
    assert seen["start"] == (200, {"request": "start", "state": "NAVIGATING"})
    assert seen["arm_again"][0] == 409 and seen["arm_again"][1]["error"] == "cannot arm while NAVIGATING"
    codes = [c for c, _ in seen["bad_goals"]]
    assert codes == [400] * 5
    assert "expected 0..20" in seen["bad_goals"][3][1]
    assert seen["goal"] == (200, {"request": "goal", "state": "NAVIGATING", "goal": 3})
    assert seen["pause"] == (200, {"request": "pause", "state": "PAUSED"}, False)  # the rotor stopped
    assert seen["unknown"] in (404, 405)
    assert seen["state_after"] == "PAUSED"
    assert svc.server is not None and svc.server.counts["unauthorized"] == 3


async def test_frame_jpeg_overlays_where_the_twin_projects(tmp_path):
    d, _, svc = api_daemon(tmp_path, api={"frame_jpeg_quality": 95}, navigation={"start": "on-request", "roi_px": [10.0, 20.0, 240.0, 110.0]}, **DRIVEN)
    got: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None and d.state.milestone == 10)
        await asyncio.sleep(0.3)  # a record for the frame the JPEG will show
        async with aiohttp.ClientSession() as http:
            async with http.get(svc.url + "api/frame.jpg") as r:
                got["jpeg"] = (r.status, r.headers["Content-Type"], int(r.headers["X-Frame-Seq"]), await r.read())

    await serve_with(d, client)
    status, ctype, seq, data = got["jpeg"]
    assert status == 200 and ctype == "image/jpeg" and seq >= 1
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (H, W, 3)

    bg = np.array([200.0, 200.0, 200.0])

    def near(u: int, v: int, bgr: tuple[int, int, int], r: int = 1) -> bool:
        """A pixel within r of (u, v) is tinted toward ``bgr`` (antialiased 1-px lines on grey
        are pale, so compare the direction of the change from the background, not the colour)."""
        win = img[v - r : v + r + 1, u - r : u + r + 1].reshape(-1, 3).astype(float) - bg
        want = (np.array(bgr, float) - bg) / np.linalg.norm(np.array(bgr, float) - bg)
        mag = np.linalg.norm(win, axis=1)
        return bool(((mag > 25.0) & (win @ want > 0.9 * mag)).any())

    # the robot at s = 50 mm sits on milestone 10, at u = 2 * 50 + 20 = 120, v = 64
    assert near(120, 64 - 6, (60, 230, 60))            # current milestone: green ring, radius 6 px
    assert not near(170, 64 - 6, (60, 230, 60), r=2)   # ... and no other milestone is green
    assert near(170, 64 - 3, (0, 215, 255))            # milestone 15: yellow ring, radius 3 px
    assert near(145, 64, (255, 200, 0), r=0)           # centerline between milestones
    assert near(120 - 8, 64 + 6, (40, 40, 255))        # detection box around the robot (+-8 px)
    assert near(10, 70, (0, 165, 255))                 # ROI left edge
    assert np.abs(img[95:105, 55:65].astype(float) - bg).max() < 25  # plain background elsewhere


async def test_frame_encodes_rate_limited_and_cached(tmp_path):
    d, _, svc = api_daemon(tmp_path, api={"frame_jpeg_max_hz": 2.0}, navigation={"start": "auto"}, **DRIVEN)
    got: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.counters.frames > 3)
        loop = asyncio.get_running_loop()
        async with aiohttp.ClientSession() as http:
            async def one():
                async with http.get(svc.url + "api/frame.jpg") as r:
                    return r.status, await r.read()

            t0 = loop.time()
            burst = await asyncio.gather(*[one() for _ in range(40)])
            for _ in range(30):  # 20 Hz of requests for 1.5 s while the frames change at 15 fps
                burst.append(await one())
                await asyncio.sleep(0.05)
            got["elapsed"] = loop.time() - t0
        got["burst"] = burst

    await serve_with(d, client)
    jpeg = svc.server.jpeg
    assert all(s == 200 for s, _ in got["burst"]) and jpeg.requests == 70
    # never more than 2 encodes a second (+1 for the first), whatever the request rate
    assert 2 <= jpeg.encodes <= 1 + int(got["elapsed"] * 2.0) + 1
    assert len({b for _, b in got["burst"][:40]}) <= 2  # the concurrent burst shares one or two encodes


async def test_twin_stream_and_dashboard_files(tmp_path):
    d, _, svc = api_daemon(tmp_path, api={"stream_hz": 5.0, "max_stream_clients": 1}, navigation={"start": "auto"}, **DRIVEN)
    got: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        loop = asyncio.get_running_loop()
        async with aiohttp.ClientSession() as http:
            async with http.get(svc.url + "api/twin") as r:
                got["twin"] = (r.status, await r.json())
            async with http.ws_connect(svc.url + "api/stream") as ws:
                try:
                    await http.ws_connect(svc.url + "api/stream")
                    got["second"] = "accepted"
                except aiohttp.WSServerHandshakeError as e:
                    got["second"] = e.status
                msgs, t0 = [], loop.time()
                while loop.time() - t0 < 1.5:
                    msgs.append(await ws.receive_json(timeout=5.0))
                got["elapsed"] = loop.time() - t0
                got["msgs"] = msgs
            for path in ("", "static/app.js", "static/style.css", "static/../service.py", "static/%2e%2e/service.py"):
                async with http.get(svc.url + path) as r:
                    got[path] = (r.status, r.headers.get("Content-Type", ""), r.headers.get("Content-Security-Policy"), await r.text())

    await serve_with(d, client)
    status, twin = got["twin"]
    assert status == 200 and len(twin["milestones_mm"]) == 21 and len(twin["actuator_milestones"]) == 21
    assert twin["milestones_px"][4] == [20.0 + 2 * 20.0, 64.0]  # u = 2x + 20 at x = 20 mm
    assert twin["image_size"] == [W, H] and twin["actuator_milestones"][0]["position_mm"] == [0.0, 0.0, 90.0]
    assert len(twin["centerline_mm"]) == len(twin["centerline_px"]) == 401
    assert got["second"] == 503
    msgs = got["msgs"]
    assert 3 <= len(msgs) <= 5.0 * got["elapsed"] + 2  # at most stream_hz a second
    ts = [m["t"] for m in msgs]
    assert ts == sorted(ts) and len(set(ts)) == len(ts)
    assert {"status", "latency_ms_recent", "magnet", "budget_ms", "healthy", "twin_version"} <= set(msgs[-1])
    assert msgs[-1]["status"]["state"] == "NAVIGATING" and msgs[-1]["magnet"]["source"] == "command"
    s = [m["status"]["navigation"]["s_mm"] for m in msgs]
    assert s[-1] > s[0]  # the robot moves while navigating
    index = got[""]
    assert index[0] == 200 and "text/html" in index[1] and "/static/app.js" in index[3] and "default-src 'self'" in index[2]
    assert got["static/app.js"][0] == 200 and "/api/stream" in got["static/app.js"][3]
    assert got["static/style.css"][0] == 200
    assert got["static/../service.py"][0] in (403, 404) and got["static/%2e%2e/service.py"][0] in (403, 404)


async def test_flood_of_state_requests_all_answered_while_the_loop_runs(tmp_path):
    """1,000 GET /api/state on loopback: every one answered and frames keep flowing (the
    latency numbers under load are measured by bench/api_flood.py, not asserted here)."""
    d, _, svc = api_daemon(tmp_path, api={"max_requests_hz": 500.0}, navigation={"start": "auto"}, **DRIVEN)
    got: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        frames0 = d.counters.frames_processed
        sem = asyncio.Semaphore(16)
        async with aiohttp.ClientSession() as http:
            async def one():
                async with sem, http.get(svc.url + "api/state") as r:
                    return r.status
            got["codes"] = await asyncio.gather(*[one() for _ in range(1000)])
        got["frames"] = d.counters.frames_processed - frames0

    await serve_with(d, client)
    assert got["codes"].count(200) == 1000
    assert got["frames"] > 0
    assert svc.server.counts["requests"] >= 1000
    assert svc.server.throttle.delayed > 0  # paced: the flood waited its turns instead of crowding the loop


async def test_polls_are_paced_and_turned_away_but_an_operator_post_skips_the_queue(tmp_path):
    d, _, svc = api_daemon(tmp_path, api={"max_requests_hz": 2.0, "max_waiting_requests": 3}, navigation={"start": "on-request"}, **DRIVEN)
    got: dict[str, object] = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        async with aiohttp.ClientSession() as http:
            async def poll():
                async with http.get(svc.url + "api/state") as r:
                    return r.status, r.headers.get("Retry-After")

            polls = [asyncio.ensure_future(poll()) for _ in range(10)]
            await wait_for(lambda: svc.server.throttle.waiting == 3)
            async with http.post(svc.url + "api/arm", headers={"Authorization": f"Bearer {svc.token}"}) as r:
                got["arm"] = (r.status, svc.server.throttle.waiting)  # answered while polls still wait
            got["polls"] = await asyncio.gather(*polls)

    await serve_with(d, client)
    assert got["arm"] == (200, 3)
    codes = sorted(c for c, _ in got["polls"])
    assert codes == [200] * 7 + [429] * 3  # a burst of 4, 3 waiting their turn, 3 turned away
    assert all(ra == "1" for c, ra in got["polls"] if c == 429)
    assert svc.server.throttle.rejected == 3 and svc.server.counts["throttled"] == 3


def test_request_throttle_on_a_manual_clock():
    from vistad.io.api import RequestThrottle

    clock = ManualClock(100.0)
    th = RequestThrottle(clock, rate_hz=10.0, burst=3, max_waiting=2)
    assert [th.reserve() for _ in range(3)] == [0.0, 0.0, 0.0]  # the burst passes at once
    assert th.reserve() == pytest.approx(0.1)  # then one turn every 0.1 s
    assert th.reserve() == pytest.approx(0.2)
    th.waiting = 2  # two requests already waiting
    assert th.reserve() is None and th.rejected == 1
    th.waiting = 0
    clock.advance(1.0)  # idle time refills the burst, but never more than the burst
    assert [th.reserve() for _ in range(3)] == [0.0, 0.0, 0.0]
    assert th.reserve() == pytest.approx(0.1)


# -- the JPEG cache in isolation (deterministic, manual clock) ----------------------------------------
async def test_jpeg_cache_rate_limit_on_a_manual_clock():
    clock = ManualClock()
    bus = Bus()
    ctx = types.SimpleNamespace(twin=None, projection=None, roi_px=None)
    daemon = types.SimpleNamespace(bus=bus, clock=clock, ctx=ctx)
    ex = concurrent.futures.ThreadPoolExecutor(1)
    cache = FrameJpegCache(daemon, ex, max_hz=2.0, quality=80)
    cache.attach()
    try:
        assert await cache.get() is None

        def publish(seq: int, u: float) -> None:
            img = np.full((32, 64), 180, np.uint8)
            bus.publish(FRAME, Frame(seq, clock.now(), img))
            st = NavState(seq, clock.now(), 0, 0.0, (0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.9, 0.0, Detection(u, 16.0, 0.9))
            bus.publish(RECORD, FrameRecord(seq, clock.now(), st.detection, st, None, {"end_to_end": 1.0}, "IDLE"))

        publish(0, 10.0)
        a = await cache.get()
        assert a[1] == 0 and cache.encodes == 1
        clock.advance(0.1)
        publish(1, 12.0)
        b = await cache.get()
        assert b == a and cache.encodes == 1  # changed, but within 1 / max_hz: the cached one
        clock.advance(0.45)
        c = await cache.get()
        assert c[1] == 1 and cache.encodes == 2
        clock.advance(1.0)
        assert await cache.get() == c and cache.encodes == 2  # nothing changed: no encode at all
        publish(2, 14.0)
        r = await asyncio.gather(*[cache.get() for _ in range(5)])  # concurrent: one encode shared
        assert cache.encodes == 3 and all(x == r[0] for x in r) and r[0][1] == 2
    finally:
        cache.detach()
        ex.shutdown()
