"""`vistad ctl goal --node ID` (#17): the API's goal by node id of the vessel tree, from the CLI.
A loopback stand-in for the daemon's API records what ctl posts and answers like the daemon
(200 with the milestone, 400 with the API's error for a node off the route)."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from vistad.cli import main


@pytest.fixture
def api(tmp_path):
    seen: list[tuple[str, dict]] = []

    class H(BaseHTTPRequestHandler):
        def do_POST(self):  # noqa: N802 (http.server's name)
            body = json.loads(self.rfile.read(int(self.headers.get("Content-Length", 0))) or b"{}")
            seen.append((self.path, body))
            if body.get("node") == 3:
                code, out = 400, {"error": "goal: node 3 is not on the route (nodes [0, 1, 2, 4])"}
            else:
                code, out = 200, {"request": "goal", "state": "NAVIGATING", "goal": 17}
            raw = json.dumps(out).encode()
            self.send_response(code)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(raw)))
            self.end_headers()
            self.wfile.write(raw)

        def log_message(self, *a):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), H)
    th = threading.Thread(target=srv.serve_forever, daemon=True)
    th.start()
    tok = tmp_path / "token"
    tok.write_text("t" * 40)
    try:
        yield f"http://127.0.0.1:{srv.server_address[1]}", tok, seen
    finally:
        srv.shutdown()
        srv.server_close()


def test_ctl_goal_by_node_posts_the_node(api, capsys):
    url, tok, seen = api
    assert main(["ctl", "goal", "--node", "4", "--url", url, "--token-file", str(tok)]) == 0
    assert seen == [("/api/goal", {"node": 4})]
    assert "vistad ctl: goal node 4: ok; state NAVIGATING" in capsys.readouterr().out
    assert main(["ctl", "goal", "7", "--url", url, "--token-file", str(tok)]) == 0   # a milestone as before
    assert seen[-1] == ("/api/goal", {"milestone": 7})


def test_ctl_goal_node_off_the_route_is_the_apis_error_line(api, capsys):
    url, tok, seen = api
    assert main(["ctl", "goal", "--node", "3", "--url", url, "--token-file", str(tok)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vistad: error: ") and "node 3 is not on the route" in err[0]


@pytest.mark.parametrize("argv, words", [
    (["goal"], "expected a milestone index or --node ID"),
    (["goal", "7", "--node", "4"], "not both"),
    (["resume", "--node", "4"], "takes no milestone or node"),
])
def test_ctl_goal_argument_errors_are_one_line_and_send_nothing(api, capsys, argv, words):
    url, tok, seen = api
    assert main(["ctl", *argv, "--url", url, "--token-file", str(tok)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vistad: error: ") and words in err[0], err
    assert seen == []


def test_ctl_goal_node_not_an_integer_exits_2(api, capsys):
    url, tok, seen = api
    with pytest.raises(SystemExit) as e:
        main(["ctl", "goal", "--node", "E_A", "--url", url, "--token-file", str(tok)])
    assert e.value.code == 2 and "--node: invalid int value: 'E_A'" in capsys.readouterr().err and seen == []
