"""`vistad ctl` against a live daemon's API (real time on loopback, the test plugins): status
in plain words, arm/start/pause/resume/goal/stop, a refused request exits 1 with the reason,
a wrong token or no API is one error line, exit 2."""

from __future__ import annotations

import asyncio

from tests.service.helpers import api_daemon, serve_with, wait_for
from vistad.cli import main

DRIVEN = {"source": {"use": "driven", "driven": {"speed_mm_s": 4.0, "start_mm": 50.0}}, "rotor": {"use": "drivenrotor"}}


async def test_ctl_drives_the_daemon_and_reports_refusals(tmp_path, capsys):
    d, _, svc = api_daemon(tmp_path, navigation={"start": "on-request"}, **DRIVEN)
    seen: dict[str, object] = {}

    async def ctl(*argv: str) -> int:
        return await asyncio.to_thread(main, ["ctl", *argv, "--url", svc.url, "--token-file", str(svc.token_path)])

    async def client():
        await wait_for(lambda: svc.server is not None and svc.server.port and d.state is not None)
        seen["status"] = await ctl("status")
        seen["start_idle"] = await ctl("start")
        for what in ("arm", "start"):
            seen[what] = await ctl(what)
        seen["state_nav"] = d.supervisor.state.value
        seen["goal"] = await ctl("goal", "3", "--json")
        seen["status_json"] = await ctl("status", "--json")
        seen["pause"] = await ctl("pause")
        seen["state_paused"] = d.supervisor.state.value
        seen["resume"] = await ctl("resume")
        seen["stop"] = await ctl("stop")
        seen["state_end"] = d.supervisor.state.value
        wrong = tmp_path / "wrong.token"
        wrong.write_text("w" * 40)
        seen["wrong_token"] = await asyncio.to_thread(main, ["ctl", "arm", "--url", svc.url, "--token-file", str(wrong)])
        seen["state_after_wrong"] = d.supervisor.state.value

    await serve_with(d, client)
    out, err = capsys.readouterr()
    assert seen["status"] == 0 and out.splitlines()[0] == "IDLE"
    assert "milestone" in out
    assert seen["start_idle"] == 1 and "start refused: cannot start while IDLE" in err
    assert seen["arm"] == seen["start"] == 0 and seen["state_nav"] == "NAVIGATING"
    assert "vistad ctl: start: ok; state NAVIGATING" in out
    assert seen["goal"] == 0 and seen["pause"] == 0 and seen["state_paused"] == "PAUSED"
    assert seen["resume"] == 0 and seen["stop"] == 0 and seen["state_end"] == "IDLE"
    assert seen["wrong_token"] == 2 and seen["state_after_wrong"] == "IDLE"
    assert "refused the token (HTTP 401)" in err
    token = svc.token_path.read_text().strip()
    assert len(token) >= 16 and token not in out and token not in err  # never printed, --json included
    assert seen["status_json"] == 0 and '"state"' in out


def test_ctl_without_a_daemon_is_one_line_exit_2(tmp_path, capsys):
    tok = tmp_path / "t"
    tok.write_text("x" * 40)
    rc = main(["ctl", "resume", "--url", "http://127.0.0.1:9", "--token-file", str(tok)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("vistad: error: http://127.0.0.1:9: cannot reach the vistad API")
    rc = main(["ctl", "resume", "--url", "http://127.0.0.1:9", "--token-file", str(tmp_path / "missing")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "token_file not found" in err[0]
    assert main(["ctl", "goal", "--url", "http://127.0.0.1:9", "--token-file", str(tok)]) == 2
    assert "expected a milestone index" in capsys.readouterr().err
