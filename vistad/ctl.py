"""``vistad ctl``: drive a running daemon from a second terminal through its control API.

    vistad ctl status                 the state, its reason in plain words and the action
    vistad ctl resume                 (arm, start, pause, resume, reverse, stop, acknowledge)
    vistad ctl goal 7                 head for milestone 7
    vistad ctl goal --node 5          head for node 5 of the vessel tree (a route twin; `vistad twin show` numbers them)
    vistad ctl reload                 re-read the config (between navigations only)

The address and the token come from the same config the daemon runs (``-c``/``--set`` as for
``vistad run``; ``[api] host``, ``port``, ``token_file``), or ``--url`` and ``--token-file``.
Exit codes: 0 done, 1 the daemon refused (the reason is printed), 2 a user error (no API
there, wrong token, bad argument). docs/api.md lists every endpoint with its curl equivalent.
"""

from __future__ import annotations

import argparse
import json
import sys
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

from vistad.errors import InputError

REQUESTS = ("arm", "start", "pause", "resume", "reverse", "stop", "acknowledge")
TIMEOUT_S = 5.0


def register(subparsers) -> None:
    from vistad.cli import _add_config_arg

    p = subparsers.add_parser("ctl", help="send a request to a running daemon (status, arm, start, pause, resume, reverse, stop, acknowledge, goal N | goal --node ID, reload)")
    p.add_argument("request", choices=("status", *REQUESTS, "goal", "reload"), help="what to ask")
    p.add_argument("milestone", nargs="?", type=int, help="goal: the milestone index (0..N-1, as the panel shows it)")
    p.add_argument("--node", type=int, default=None, metavar="ID",
                   help="goal: a node id of the vessel tree on the route (a route twin; `vistad twin show` draws the ids) instead of a milestone")
    _add_config_arg(p, layered=True)
    p.add_argument("--url", default=None, help="the API's base URL (default: from [api] host and port)")
    p.add_argument("--token-file", type=Path, default=None, help="the bearer token file (default: [api] token_file)")
    p.add_argument("--json", action="store_true", help="print the daemon's JSON answer")
    p.set_defaults(func=cmd_ctl)


def endpoint(args: argparse.Namespace) -> tuple[str, Path]:
    """(base URL, token file) from the arguments or the layered config."""
    url, token_file = args.url, args.token_file
    if url is None or token_file is None:
        from vistad.cli import load_cli_config

        cfg = load_cli_config(args)
        api = cfg.api
        if url is None:
            host = api.host if api.host not in ("0.0.0.0", "::", "") else "127.0.0.1"
            host = f"[{host}]" if ":" in host else host
            url = f"http://{host}:{api.port}"
            if not api.enabled:
                sys.stderr.write(f"vistad: warning: [api] enabled = false in {' + '.join(cfg.layers)}; trying {url} anyway\n")
        if token_file is None:
            token_file = Path(api.token_file).expanduser()
            if not token_file.is_absolute() and cfg.path is not None:
                token_file = Path(cfg.path).resolve().parent / token_file
    return url.rstrip("/"), Path(token_file)


def read_token(path: Path) -> str:
    try:
        token = path.read_text(encoding="utf-8").strip()
    except FileNotFoundError:
        raise InputError(f"{path}: [api] token_file not found; is the daemon running with [api] enabled = true (it creates the file)?") from None
    except OSError as e:
        raise InputError(f"{path}: [api] token_file: cannot read ({e.strerror})") from None
    if not token:
        raise InputError(f"{path}: [api] token_file is empty")
    return token


def call(url: str, method: str, path: str, token: str | None = None, body: dict[str, Any] | None = None) -> tuple[int, dict[str, Any]]:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url + path, data=data, method=method)
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as resp:  # noqa: S310 (http to the configured API)
            return resp.status, _json(resp.read())
    except urllib.error.HTTPError as e:
        return e.code, _json(e.read())
    except (urllib.error.URLError, OSError) as e:
        reason = getattr(e, "reason", e)
        raise InputError(f"{url}: cannot reach the vistad API ({reason}); is `vistad run` running with [api] enabled = true?") from None


def _json(raw: bytes) -> dict[str, Any]:
    try:
        v = json.loads(raw.decode("utf-8") or "{}")
    except (UnicodeDecodeError, ValueError):
        return {"error": raw[:200].decode("utf-8", "replace")}
    return v if isinstance(v, dict) else {"value": v}


def cmd_ctl(args: argparse.Namespace) -> int:
    url, token_file = endpoint(args)
    what = args.request
    node = getattr(args, "node", None)
    if what == "goal" and args.milestone is None and node is None:
        raise InputError("vistad ctl goal: expected a milestone index or --node ID (e.g. `vistad ctl goal 7`, `vistad ctl goal --node 5`)")
    if what == "goal" and args.milestone is not None and node is not None:
        raise InputError(f"vistad ctl goal: expected a milestone index OR --node ID, not both (got {args.milestone} and --node {node})")
    if what != "goal" and (args.milestone is not None or node is not None):
        raise InputError(f"vistad ctl {what}: takes no milestone or node (only `goal N` / `goal --node ID` do)")
    if what == "status":
        status, body = call(url, "GET", "/api/state")
        if status != 200:
            raise InputError(f"{url}/api/state: HTTP {status}: {body.get('error', body)}")
        print(json.dumps(body, indent=1) if args.json else status_text(body))
        return 0
    token = read_token(token_file)
    path = "/api/reload" if what == "reload" else f"/api/{what}"
    goal_body = ({"node": node} if node is not None else {"milestone": args.milestone}) if what == "goal" else None
    status, body = call(url, "POST", path, token, goal_body)
    if args.json:
        print(json.dumps(body, indent=1))
    if status == 401:
        raise InputError(f"{token_file}: the daemon refused the token (HTTP 401); is this the token file of the running daemon's config?")
    if status in (400, 403, 404, 422, 429) or status >= 500:
        if status in (422,):  # reload rejected: the config's own error line
            print(f"vistad ctl: {what}: {body.get('result', body.get('error'))}", file=sys.stderr)
            return 1
        raise InputError(f"{url}{path}: HTTP {status}: {body.get('error', body)}")
    if status == 409:
        print(f"vistad ctl: {what} refused: {body.get('error') or body.get('result')} (state {body.get('state', '?')})", file=sys.stderr)
        return 1
    if not args.json:
        target = "" if what != "goal" else (f" node {node}" if node is not None else f" {args.milestone}")
        print(f"vistad ctl: {what}{target}: {body.get('result', 'ok')}; state {body.get('state', '?')}")
    return 0


def status_text(s: dict[str, Any]) -> str:
    """The status as a few lines: the panel's headline, progress and counters."""
    from vistad.operator import headline, milestone_label

    nav = s.get("navigation") or {}
    twin = s.get("twin") or {}
    lines = [headline(s)]
    lines.append(f"milestone {milestone_label(nav.get('milestone'), twin.get('n_milestones'))}"
                 + (f", s {nav['s_mm']:.1f} mm" if isinstance(nav.get("s_mm"), (int, float)) else ""))
    keys = [("elapsed_s", "navigating", "s"), ("arm_movements", "arm movements", ""), ("xray_on_time_s", "beam-on", "s"),
            ("dose_mgy", "dose", "mGy"), ("frames", "frames", ""), ("deadline_misses", "deadline misses", "")]
    parts = [f"{label} {s[k]}{(' ' + unit) if unit else ''}" for k, label, unit in keys if s.get(k) is not None]
    if parts:
        lines.append(", ".join(parts))
    return "\n".join(lines)
