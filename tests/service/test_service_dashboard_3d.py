"""The dashboard's 3-D view and frame view in headless Chromium: the lumen is drawn as a tube
around the centerline (its pixels counted on the canvas, and gone when the lumen is switched
off), milestones carry the same index label as everywhere, a disabled button says why, and the
frame goes to native resolution (1:1). The canvas screenshot is kept in artifacts/."""

from __future__ import annotations

import asyncio
import os
import tempfile

import pytest

from tests.service.helpers import api_daemon, serve_with, wait_for
from tests.service.test_service_dashboard import CHROMEDRIVER, CHROMIUM, HAVE_SELENIUM, _browser

pytestmark = [pytest.mark.realtime]

# the canvas pixels, and how many differ from a saved copy (what the lumen adds to the view)
SNAP_JS = """
const c = document.getElementById('view3d');
window._px = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
return window._px.length / 4;
"""
DIFF_JS = """
const c = document.getElementById('view3d');
const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data, e = window._px;
let n = 0;
for (let i = 0; i < d.length; i += 4)
  if (Math.abs(d[i] - e[i]) + Math.abs(d[i + 1] - e[i + 1]) + Math.abs(d[i + 2] - e[i + 2]) > 30) n++;
return n;
"""



def _tools_or_skip() -> None:
    if CHROMIUM and CHROMEDRIVER and HAVE_SELENIUM:
        return
    msg = "chromium, chromedriver and selenium are needed (apt-get install -y chromium chromium-driver; pip install selenium)"
    if os.environ.get("CI"):
        pytest.fail(msg)  # a green CI means the browser test ran
    pytest.skip(msg)


def _look(url: str, artifacts, result: dict) -> None:
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    with tempfile.TemporaryDirectory(prefix="vistad-chromium-") as profile:
        drv = _browser(profile)
        try:
            drv.get(url)
            wait = WebDriverWait(drv, 40, poll_frequency=0.1)
            text = lambda i: drv.find_element(By.ID, i).text
            wait.until(lambda _: text("conn") == "live")
            wait.until(lambda _: text("milestone") not in ("—", ""))
            # stop the stream's redraws, then compare the view with and without the lumen
            drv.execute_script("window.vistadFreeze = true; draw3d();")
            drv.execute_script(SNAP_JS)
            drv.execute_script("show.lumen = false; draw3d();")
            result["lumen_px"] = drv.execute_script(DIFF_JS)
            drv.execute_script("show.lumen = true; draw3d();")
            result["lumen_px_again"] = drv.execute_script(DIFF_JS)
            canvas = drv.find_element(By.ID, "view3d")
            drv.execute_script("arguments[0].scrollIntoView()", canvas)
            canvas.screenshot(str(artifacts / "dashboard-3d.png"))
            result["milestone"] = text("milestone")
            result["start_title"] = drv.find_element(By.ID, "btn-start").get_attribute("title")
            result["start_disabled"] = not drv.find_element(By.ID, "btn-start").is_enabled()
            drv.find_element(By.ID, "show-lumen").click()  # the checkbox switches it, too
            result["lumen_px_off"] = drv.execute_script(DIFF_JS)
            drv.find_element(By.ID, "show-lumen").click()
            drv.execute_script("window.vistadFreeze = false;")
            wait.until(lambda _: drv.execute_script("const i = document.getElementById('frame'); return i.complete && i.naturalWidth") > 0)
            drv.find_element(By.ID, "zoom-1").click()
            result["frame"] = drv.execute_script(
                "const i = document.getElementById('frame'); return [i.naturalWidth, i.getBoundingClientRect().width]")
            result["zoom_text"] = text("frame-zoom")
            result["console"] = [e for e in drv.get_log("browser") if e.get("level") == "SEVERE"]
        finally:
            drv.quit()


async def test_3d_view_draws_the_lumen_and_the_frame_goes_native(tmp_path, artifacts_dir):
    _tools_or_skip()
    d, _, svc = api_daemon(tmp_path, api={"stream_hz": 10.0}, navigation={"start": "on-request"}, daemon={"max_run_s": 60.0},
                           source={"use": "driven", "driven": {"speed_mm_s": 4.0, "start_mm": 20.0}}, rotor={"use": "drivenrotor"})
    result: dict = {}

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        await asyncio.to_thread(_look, svc.url, artifacts_dir, result)

    await serve_with(d, client)
    # the tube covers far more than a 1.5 px centerline would, and it is the lumen's own colour
    assert result["lumen_px"] > 1500, result
    assert result["lumen_px_again"] == 0 and result["lumen_px_off"] > 0.9 * result["lumen_px"], result
    assert "/" in result["milestone"]  # "k/N-1": the one numbering
    assert result["start_disabled"] and "only in ARMED" in result["start_title"] and "now IDLE" in result["start_title"]
    natural, shown = result["frame"]
    assert abs(shown - natural) < 1.0 and "(native)" in result["zoom_text"]
    assert (artifacts_dir / "dashboard-3d.png").stat().st_size > 5000
    assert result["console"] == []
