"""The dashboard in headless Chromium (Debian's chromium + chromium-driver, through Selenium):
a live frame and changing numbers while a simulated run goes, Pause stops progress, Resume
continues; a screenshot is saved as a test artifact.

The run uses the test plugins in real time: the robot of the 'driven' source moves only while
the rotor spins, so a pause really stops it, as on the bench."""

from __future__ import annotations

import asyncio
import shutil
import tempfile
import time
from pathlib import Path

import pytest

from tests.service.helpers import api_daemon, serve_with, wait_for

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
try:
    import selenium  # noqa: F401

    HAVE_SELENIUM = True
except ImportError:
    HAVE_SELENIUM = False

pytestmark = [
    pytest.mark.realtime,
    pytest.mark.requires_tool("chromium|chromium-browser", "chromedriver", hint="apt-get install -y chromium chromium-driver"),  # fails under CI=true
    pytest.mark.requires_module("selenium", hint="pip install selenium"),
]

FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--window-size=1400,1200")


def _browser(profile: str):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for f in FLAGS:
        opts.add_argument(f)
    opts.add_argument(f"--user-data-dir={profile}")
    opts.set_capability("goog:loggingPrefs", {"browser": "SEVERE"})
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)


class _Wait:
    """WebDriverWait whose timeout says what the page showed (state, reason, numbers), so that a
    failure on a loaded machine can be told apart from a page defect."""

    SHOWN = ("conn", "state", "reason", "msg", "s_mm", "milestone", "elapsed", "frames", "frame-seq", "arm-moves")

    def __init__(self, drv, text, timeout_s: float) -> None:
        from selenium.webdriver.support.ui import WebDriverWait

        self._wait = WebDriverWait(drv, timeout_s, poll_frequency=0.1)
        self._text = text

    def until(self, pred):
        from selenium.common.exceptions import TimeoutException

        try:
            return self._wait.until(pred)
        except TimeoutException:
            shown = {}
            for i in self.SHOWN:
                try:
                    shown[i] = self._text(i)
                except Exception as exc:  # noqa: BLE001 - a diagnostic must not hide the timeout
                    shown[i] = f"<{type(exc).__name__}>"
            raise AssertionError(f"page condition not met in time; the page showed {shown}") from None


def _drive_page(url: str, token: str, artifacts, result: dict, *, width: int = 256, advance_mm: float = 3.0,
                name: str = "dashboard", settle_s: float = 0.5, beam_gated: bool = False) -> None:
    """Blocking Selenium session (runs in a thread while the daemon serves on the loop).
    ``beam_gated``: the source is a C-arm whose beam is off while paused (no frames, no dose)."""
    from selenium.webdriver.common.by import By

    with tempfile.TemporaryDirectory(prefix="vistad-chromium-") as profile:
        drv = _browser(profile)
        try:
            drv.get(url)
            text = lambda i: drv.find_element(By.ID, i).text
            wait = _Wait(drv, text, 40.0)
            wait.until(lambda _: text("conn") == "live")
            wait.until(lambda _: text("state") in ("IDLE", "ARMED", "NAVIGATING"))
            drv.find_element(By.ID, "token").send_keys(token)
            # the token survives a reload of the page (sessionStorage), and only there
            drv.refresh()
            wait.until(lambda _: drv.find_element(By.ID, "token").get_attribute("value") == token)
            wait.until(lambda _: text("conn") == "live")
            wait.until(lambda _: text("s_mm") not in ("—", ""))
            for button, state in (("btn-arm", "ARMED"), ("btn-start", "NAVIGATING")):
                if text("state") == "NAVIGATING":
                    break  # navigation.start = "auto" (the simulated bench) got there first
                wait.until(lambda _, b=button: drv.find_element(By.ID, b).is_enabled() or text("state") == "NAVIGATING")
                drv.find_element(By.ID, button).click()
                wait.until(lambda _, s=state: text("state") in (s, "NAVIGATING"))
            # a live frame: decoded, the size of the source image
            wait.until(lambda _: drv.execute_script("const i = document.getElementById('frame'); return i.complete && i.naturalWidth") == width)
            seq0 = int(wait.until(lambda _: text("frame-seq") if text("frame-seq").isdigit() else None))
            # changing numbers while navigating
            s0, m0, e0 = float(text("s_mm")), int(text("milestone").split("/")[0]), float(text("elapsed"))
            wait.until(lambda _: abs(float(text("s_mm")) - s0) >= advance_mm and int(text("milestone").split("/")[0]) != m0)
            wait.until(lambda _: int(text("frame-seq")) > seq0)
            result["moving"] = (s0, float(text("s_mm")), m0, int(text("milestone").split("/")[0]), e0, float(text("elapsed")))
            result["speed_text"] = text("speed1")
            result["arm_moves"] = int(text("arm-moves"))
            # the 3-D view drew the twin, the robot and the magnet
            result["drawn_px"] = drv.execute_script(
                "const c = document.getElementById('view3d'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
                "let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n;")
            result["robot_px"] = drv.execute_script(
                "const c = document.getElementById('view3d'); const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;"
                "let n = 0; for (let i = 0; i < d.length; i += 4) if (d[i] > 240 && d[i+1] < 80 && d[i+2] < 80) n++; return n;")
            # Pause: progress stops
            drv.find_element(By.ID, "btn-pause").click()
            wait.until(lambda _: text("state") == "PAUSED")
            wait.until(lambda _: text("msg") == "pause: PAUSED")
            time.sleep(settle_s)  # let the last in-flight frame land (and a real robot coast to rest)
            p0, pm0, pe0, pa0 = float(text("s_mm")), int(text("milestone").split("/")[0]), float(text("elapsed")), int(text("arm-moves"))
            f0, d0 = int(text("frames")), text("dose")
            if beam_gated:  # the C-arm is off while paused: the counts stand still for 1.5 s
                time.sleep(1.5)
                result["paused_beam"] = ((f0, d0), (int(text("frames")), text("dose")))
            else:
                wait.until(lambda _: int(text("frames")) >= f0 + 20)  # >1 s of frames while paused
            result["paused"] = (p0, float(text("s_mm")), text("state"), pm0, int(text("milestone").split("/")[0]))
            result["paused_rate"] = abs(float(text("s_mm")) - p0) / max(1e-3, float(text("elapsed")) - pe0)
            result["paused_arm_moves"] = (pa0, int(text("arm-moves")))
            result["paused_rotor"] = text("rotor")
            # Resume: it moves on
            drv.find_element(By.ID, "btn-resume").click()
            wait.until(lambda _: text("state") == "NAVIGATING")
            wait.until(lambda _: abs(float(text("s_mm")) - p0) >= 2.0)
            result["resumed"] = (p0, float(text("s_mm")))
            # no script errors (a refused request is logged by the browser as a network error: not ours)
            result["console"] = [e for e in drv.get_log("browser") if e.get("level") == "SEVERE" and e.get("source") != "network"]
            # a wrong token: refused, nothing changes
            tok = drv.find_element(By.ID, "token")
            tok.clear()
            tok.send_keys("wrong-token-wrong-token")
            drv.find_element(By.ID, "btn-pause").click()
            wait.until(lambda _: text("msg").startswith("401"))
            result["after_wrong_token"] = text("state")
            drv.execute_script("window.scrollTo(0, 0)")
            drv.save_screenshot(str(artifacts / f"{name}.png"))
            result["screenshot"] = artifacts / f"{name}.png"
        finally:
            drv.quit()


async def test_dashboard_live_pause_resume_in_chromium(tmp_path, artifacts_dir):
    d, _, svc = api_daemon(
        tmp_path, api={"stream_hz": 10.0, "frame_jpeg_max_hz": 5.0},
        navigation={"start": "on-request"}, daemon={"max_run_s": 120.0},
        source={"use": "driven", "driven": {"speed_mm_s": 4.0, "start_mm": 2.0}}, rotor={"use": "drivenrotor"},
    )
    result: dict = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port)
        await asyncio.to_thread(_drive_page, svc.url, svc.token, artifacts_dir, result)

    summary = await serve_with(d, client)
    s0, s1, m0, m1, e0, e1 = result["moving"]
    assert s1 >= s0 + 3.0 and m1 > m0 and e1 > e0
    assert result["arm_moves"] >= 1 and result["speed_text"] not in ("", "—")
    assert result["drawn_px"] > 1000 and result["robot_px"] > 20
    p0, p1, state, pm0, pm1 = result["paused"]
    assert state == "PAUSED" and p1 == p0 and pm1 == pm0  # no progress at all while paused
    assert result["paused_arm_moves"][0] == result["paused_arm_moves"][1]
    r0, r1 = result["resumed"]
    assert r1 >= r0 + 2.0
    assert result["after_wrong_token"] == "NAVIGATING"
    assert result["screenshot"].stat().st_size > 10_000
    assert result["console"] == []
    assert [t["to"] for t in summary["transitions"]][:4] == ["ARMED", "NAVIGATING", "PAUSED", "NAVIGATING"]


BENCH = Path(__file__).resolve().parents[2] / "etc" / "vistad.toml"


@pytest.mark.slow
@pytest.mark.skipif(not BENCH.exists(), reason="etc/vistad.toml (the simulated bench) not in this checkout")
async def test_dashboard_on_the_simulated_bench(tmp_path, artifacts_dir):
    """The same page on the embedded simulated bench (C-arm renderer, EndoBot physics, FRI to the
    in-process controller emulator): 1024 px frames, real physics, pause and resume."""
    from vistad.io.api import ApiOptions
    from vistad.loop.daemon import Daemon
    from vistad.service import ApiService, SdNotifyService

    from tests.bench.test_closed_loop import bench_config

    # Free FRI ports, recording in a temp folder. This test is about the page on the real bench in
    # wall-clock time. On a loaded 2-core CI machine (Chromium decoding 1024 px frames beside the
    # renderer) the emulated controller saw more than 20 % late replies and left COMMANDING, and
    # the daemon held: the right reactions (tests/fri and tests/faults inject them), but not this
    # test's subject. So here the emulator tolerates late replies and the deadline budget is wide.
    cfg = bench_config(BENCH, inline=False, deadline={"budget_ms": 500.0},
                       output={"sim_robot": {"good_miss_frac": 0.6, "fair_miss_frac": 0.8, "good_latency_frac": 1.0}})
    notify = SdNotifyService()
    svc = ApiService(ApiOptions(enabled=True, port=0, token_file=str(tmp_path / "api.token")), config_path=BENCH, reload=notify.request_reload)
    d = Daemon(cfg, services=[notify, svc])
    result: dict = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port, timeout_s=60.0)
        await asyncio.to_thread(_drive_page, svc.url, svc.token, artifacts_dir, result, width=1024, advance_mm=2.0,
                                name="dashboard-sim-bench", settle_s=0.5, beam_gated=True)

    summary = await serve_with(d, client)
    s0, s1, m0, m1, e0, e1 = result["moving"]
    assert abs(s1 - s0) >= 2.0 and m1 != m0 and e1 > e0
    _, _, state, pm0, pm1 = result["paused"]
    # paused: the magnet stops spinning and the arm stays, so the navigation makes no progress:
    # no milestone change, no arm movement. The robot itself may still creep (~1 mm/s, the
    # magnet's gradient pull when paused just after a milestone change), far slower than driven.
    assert state == "PAUSED" and pm1 == pm0
    assert result["paused_arm_moves"][0] == result["paused_arm_moves"][1] and result["paused_rotor"] == "off"
    moving_rate = abs(s1 - s0) / (e1 - e0)
    assert result["paused_rate"] < 0.5 * moving_rate, (result["paused_rate"], moving_rate)
    before, after = result["paused_beam"]
    assert before == after, result["paused_beam"]  # no frame and no dose with the beam off
    r0, r1 = result["resumed"]
    assert abs(r1 - r0) >= 2.0
    assert result["console"] == []
    assert "PAUSED" in [t["to"] for t in summary["transitions"]]
