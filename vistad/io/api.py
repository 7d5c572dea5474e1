"""The control and status web API (aiohttp), and the dashboard it serves at ``/``.

Routes::

    GET  /                      the dashboard (vistad/io/dashboard/)
    GET  /api/state             JSON: Daemon.status()
    GET  /api/stream            WebSocket: a snapshot (status + latency history + magnet + rotor)
                                at most ``stream_hz`` times a second; a slow client gets fewer,
                                never a backlog
    GET  /api/frame.jpg         the latest frame with overlays (ROI, detection box, projected
                                centerline, milestones with the current one highlighted)
    GET  /api/twin              centerline, milestones, tangents, actuator milestones (twin mm);
                                a branched twin adds "graph" (nodes, edges) and "route" (junctions)
                                and their projections (image px), for the 3-D view
    POST /api/{arm,start,pause,resume,reverse,stop,acknowledge,goal}   (goal: {"milestone": k} or, on a route twin, {"node": id})
    POST /api/reload            re-read and validate the config; swap plugins between navigations

Every POST needs ``Authorization: Bearer <token>``; the token lives in ``token_file`` (created
with mode 0600 when missing; a file that group or others can read is refused). A missing or
wrong token is 401 and changes nothing; a transition the supervisor refuses is 409 with the
reason; a malformed body is 400. A request whose ``Origin`` is another site is 403 (a page
elsewhere cannot drive the arm through the operator's browser).

The API never blocks the event loop (which also answers the robot controller every FRI
cycle): JPEG drawing and encoding and the twin's JSON run on a single-thread executor owned
here, results are cached, and encodes are rate-limited to ``frame_jpeg_max_hz`` (requests in
between get the cached JPEG). Everything on the loop is a dictionary snapshot and a small
``json.dumps`` (the /api/state JSON is reused for 50 ms). Requests take turns at
``max_requests_hz`` (:class:`RequestThrottle`): a flood of polls is slowed down, not served at
the loop's expense; authorized POSTs (Pause, Stop) skip the queue.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import hmac
import json
import math
import os
import secrets
import stat
import tempfile
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import structlog
from aiohttp import WSMsgType, web

from vistad import bus as topics
from vistad.errors import InputError
from vistad.errors import TransitionError
from vistad.operator import operator_fields
from vistad.types import FrameRecord

log = structlog.get_logger(__name__)

DASHBOARD_DIR = Path(__file__).resolve().parent / "dashboard"
CONTROL_REQUESTS = ("arm", "start", "pause", "resume", "reverse", "stop", "acknowledge", "goal")
LATENCY_HISTORY = 300  # end-to-end samples kept for the dashboard's sparkline
MAX_TWIN_POINTS = 2000  # centerline points sent to the 3-D view (downsampled beyond)


@dataclass(frozen=True)
class ApiOptions:
    """The ``[api]`` table."""

    enabled: bool = field(default=False, metadata={"help": "serve the control/status API and the dashboard"})
    host: str = field(default="127.0.0.1", metadata={"help": "address to bind (loopback by default; the lab net only behind a firewall)"})
    port: int = field(default=8470, metadata={"min": 0, "max": 65535, "help": "TCP port (0: any free port)"})
    token_file: str = field(default="api.token", metadata={"help": "bearer token for POST requests (relative to the config file); created 0600 if missing"})
    stream_hz: float = field(default=10.0, metadata={"min": 0.1, "max": 50.0, "help": "state updates per second on /api/stream"})
    frame_jpeg_max_hz: float = field(default=5.0, metadata={"min": 0.1, "max": 60.0, "help": "at most this many JPEG encodes per second for /api/frame.jpg"})
    frame_jpeg_quality: int = field(default=80, metadata={"min": 10, "max": 100, "help": "JPEG quality of /api/frame.jpg"})
    max_stream_clients: int = field(default=16, metadata={"min": 1, "max": 256, "help": "concurrent /api/stream clients"})
    max_requests_hz: float = field(default=200.0, metadata={"min": 1.0, "help": "requests answered per second (more wait their turn; authorized POSTs never wait)"})
    max_waiting_requests: int = field(default=64, metadata={"min": 0, "help": "requests waiting for their turn; beyond that 429"})


# -- the token ---------------------------------------------------------------------------------
def load_or_create_token(path: Path) -> str:
    """The bearer token in ``path``; a new random one written with mode 0600 when missing.

    Raises InputError when the file is readable or writable by group or others, empty, or
    cannot be read or created.
    """
    path = Path(path)
    try:
        st = path.stat()
    except FileNotFoundError:
        return _create_token(path)
    except OSError as e:
        raise InputError(f"{path}: [api] token_file: cannot read ({e.strerror})") from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f"{path}: [api] token_file is not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise InputError(
            f"{path}: [api] token_file has mode {mode:04o}: readable or writable by group/others; "
            f"expected 0600 (chmod 600 {path})"
        )
    try:
        token = path.read_text(encoding="utf-8").strip()
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: [api] token_file: cannot read ({getattr(e, 'strerror', None) or e})") from None
    if len(token) < 16 or any(c.isspace() for c in token):
        raise InputError(f"{path}: [api] token_file holds {len(token)} characters; expected one token of at least 16 characters without spaces")
    return token


def _create_token(path: Path) -> str:
    token = secrets.token_urlsafe(32)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        # temp + link: the token file appears complete and 0600 from its first instant, and a
        # file created meanwhile by someone else is never overwritten
        fd, tmp = tempfile.mkstemp(prefix=".api-token-", dir=path.parent)  # mkstemp: mode 0600
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write(token + "\n")
                f.flush()
                os.fsync(f.fileno())
            os.link(tmp, path)
        finally:
            os.unlink(tmp)
    except FileExistsError:
        return load_or_create_token(path)
    except OSError as e:
        raise InputError(f"{path}: [api] token_file: cannot create ({e.strerror}); create it (mode 0600) or choose a writable path") from None
    log.info("api_token_created", path=str(path))
    return token


# -- JSON ----------------------------------------------------------------------------------------
def dumps(obj: Any) -> str:
    """Strict JSON (NaN and infinities become null; numpy scalars become numbers)."""
    try:
        return json.dumps(obj, allow_nan=False, default=_default, separators=(",", ":"))
    except ValueError:
        return json.dumps(_no_nan(obj), allow_nan=False, default=_default, separators=(",", ":"))


def _default(o: Any) -> Any:
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (set, frozenset, tuple)):
        return list(o)
    return str(o)


def _no_nan(o: Any) -> Any:
    if isinstance(o, (float, np.floating)):
        return float(o) if math.isfinite(o) else None
    if isinstance(o, np.ndarray):
        return _no_nan(o.tolist())
    if isinstance(o, dict):
        return {k: _no_nan(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_no_nan(v) for v in o]
    return o


def _json_response(obj: Any, status: int = 200) -> web.Response:
    return web.Response(text=dumps(obj), status=status, content_type="application/json", headers={"Cache-Control": "no-store"})


# -- the frame overlay ---------------------------------------------------------------------------
@dataclass(frozen=True)
class OverlayGeometry:
    """The twin drawn into the image: projected centerline and milestones (image px)."""

    centerline_px: np.ndarray  # (N, 2)
    milestones_px: np.ndarray  # (M, 2)


def overlay_geometry(ctx: Any) -> OverlayGeometry | None:
    twin = getattr(ctx, "twin", None)
    proj = getattr(ctx, "projection", None)
    if twin is None or proj is None:
        return None
    c = np.asarray(proj.project(_downsample(twin.centerline_mm, 4000)), dtype=float).reshape(-1, 2)
    m = np.asarray(proj.project(twin.milestones_mm), dtype=float).reshape(-1, 2)
    return OverlayGeometry(c, m)


def _downsample(points: np.ndarray, n_max: int) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if len(p) <= n_max:
        return p
    idx = np.unique(np.linspace(0, len(p) - 1, n_max).round().astype(int))
    return p[idx]


# BGR colours
_ROI = (0, 165, 255)
_CENTERLINE = (255, 200, 0)
_MILESTONE = (0, 215, 255)
_CURRENT = (60, 230, 60)
_DETECTION = (40, 40, 255)


def render_frame_jpeg(
    image: np.ndarray,
    geometry: OverlayGeometry | None,
    roi_px: tuple[float, float, float, float] | None,
    detection: Any | None,
    milestone: int | None,
    quality: int = 80,
) -> bytes:
    """Draw the overlays onto a copy of ``image`` (image px) and encode it as JPEG.

    Blocking (tens of ms for a large frame): run it on an executor, never on the loop.
    """
    import cv2

    img = np.asarray(image)
    if img.dtype != np.uint8:
        img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR) if img.ndim == 2 else img.copy()
    h, w = bgr.shape[:2]
    scale = max(1, int(round(max(h, w) / 512)))  # line widths that stay visible on big frames
    shift = 4  # sub-pixel drawing: coordinates times 16

    def fixed(p: np.ndarray) -> np.ndarray:
        return np.round(np.asarray(p, dtype=float) * (1 << shift)).astype(np.int32)

    if roi_px is not None:
        u0, v0, u1, v1 = (float(x) for x in roi_px)
        cv2.rectangle(bgr, tuple(fixed((u0, v0))), tuple(fixed((u1, v1))), _ROI, scale, cv2.LINE_AA, shift)
    if geometry is not None:
        c = geometry.centerline_px
        ok = np.all(np.isfinite(c), axis=1)
        if ok.sum() >= 2:
            cv2.polylines(bgr, [fixed(c[ok]).reshape(-1, 1, 2)], False, _CENTERLINE, scale, cv2.LINE_AA, shift)
        r = 3 * scale
        for i, p in enumerate(geometry.milestones_px):
            if not np.all(np.isfinite(p)):
                continue
            if i == milestone:
                continue
            cv2.circle(bgr, tuple(fixed(p)), r << shift, _MILESTONE, scale, cv2.LINE_AA, shift)
        if milestone is not None and 0 <= milestone < len(geometry.milestones_px):
            p = geometry.milestones_px[milestone]
            if np.all(np.isfinite(p)):
                # a thick ring, not a disc: the robot under it stays visible
                cv2.circle(bgr, tuple(fixed(p)), (2 * r) << shift, _CURRENT, 2 * scale, cv2.LINE_AA, shift)
                cv2.putText(bgr, str(milestone), (int(p[0]) + 3 * r, int(p[1]) - 2 * r), cv2.FONT_HERSHEY_SIMPLEX,
                            0.45 * scale, _CURRENT, scale, cv2.LINE_AA)
    if detection is not None:
        u, v = float(detection.u_px), float(detection.v_px)
        if math.isfinite(u) and math.isfinite(v):
            u0, v0, u1, v1 = (float(x) for x in getattr(detection, "bbox_px", (0.0, 0.0, 0.0, 0.0)))
            if not (u1 > u0 and v1 > v0):
                half = 8.0 * scale  # no box known: a fixed box around the centroid
                u0, v0, u1, v1 = u - half, v - half, u + half, v + half
            cv2.rectangle(bgr, tuple(fixed((u0, v0))), tuple(fixed((u1, v1))), _DETECTION, scale, cv2.LINE_AA, shift)
            cv2.putText(bgr, f"{float(detection.confidence):.2f}", (int(u0), max(12, int(v0) - 4)), cv2.FONT_HERSHEY_SIMPLEX,
                        0.45 * scale, _DETECTION, scale, cv2.LINE_AA)
    # 4:4:4: chroma subsampling would wash the 1-px coloured overlays out into grey
    params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    if hasattr(cv2, "IMWRITE_JPEG_SAMPLING_FACTOR"):
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    ok, buf = cv2.imencode(".jpg", bgr, params)
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class ContextGeneration:
    """A number that changes whenever the daemon's plugin context is a new object (a reload
    rebuilds it): cache keys compare it, never ``id()``, which a later object may reuse."""

    def __init__(self) -> None:
        self._ctx: Any = None
        self.value = 0

    def of(self, ctx: Any) -> int:
        if ctx is not self._ctx:
            self._ctx = ctx
            self.value += 1
        return self.value


class FrameJpegCache:
    """The latest frame as JPEG, encoded off the loop, at most ``max_hz`` encodes a second.

    A request finds the cached JPEG when nothing changed or when the last encode started less
    than ``1 / max_hz`` ago; while an encode runs, every request waits on that one. The frame
    drawn is the one the latest FrameRecord describes when it is still held (so box and image
    agree), else the latest acquired frame.
    """

    def __init__(self, daemon: Any, executor: concurrent.futures.Executor, max_hz: float, quality: int) -> None:
        self.daemon = daemon
        self.executor = executor
        self.min_interval_s = 1.0 / max_hz
        self.quality = quality
        self.encodes = 0
        self.requests = 0
        self._frames: deque = deque(maxlen=4)
        self._record: FrameRecord | None = None
        self._cached: tuple[bytes, int] | None = None
        self._cached_key: tuple | None = None
        self._t_encode: float | None = None
        self._inflight: asyncio.Future | None = None
        self._geometry: tuple[int, OverlayGeometry | None] | None = None
        self._generation = ContextGeneration()
        self._unsubscribe: list[Callable[[], None]] = []

    def attach(self) -> None:
        bus = self.daemon.bus
        self._unsubscribe = [bus.subscribe(topics.FRAME, self._frames.append), bus.subscribe(topics.RECORD, self._on_record)]

    def detach(self) -> None:
        for u in self._unsubscribe:
            u()
        self._unsubscribe = []

    def _on_record(self, record: FrameRecord) -> None:
        self._record = record

    def _pick(self) -> tuple[Any, FrameRecord | None]:
        rec = self._record
        frame = None
        if rec is not None:
            frame = next((f for f in reversed(self._frames) if f.seq == rec.seq), None)
        if frame is None:
            frame = self._frames[-1] if self._frames else self.daemon.bus.latest(topics.FRAME)
            rec = rec if rec is not None and frame is not None and rec.seq == frame.seq else None
        return frame, rec

    async def get(self) -> tuple[bytes, int] | None:
        """(JPEG bytes, frame seq), or None before the first frame."""
        self.requests += 1
        if self._inflight is not None:
            return await asyncio.shield(self._inflight)
        frame, rec = self._pick()
        if frame is None:
            return None
        state = rec.state if rec is not None else None
        det = rec.detection if rec is not None else None
        milestone = state.milestone if state is not None else None
        ctx = self.daemon.ctx
        gen = self._generation.of(ctx)
        key = (frame.seq, gen, milestone, None if det is None else (det.u_px, det.v_px))
        now = self.daemon.clock.now()
        if self._cached is not None and (key == self._cached_key or (self._t_encode is not None and now - self._t_encode < self.min_interval_s)):
            return self._cached
        self._t_encode = now
        self.encodes += 1
        loop = asyncio.get_running_loop()
        need_geometry = self._geometry is None or self._geometry[0] != gen
        geometry = None if need_geometry else self._geometry[1]
        roi = getattr(ctx, "roi_px", None)
        image, seq, quality = frame.image, frame.seq, self.quality

        def work() -> tuple[bytes, OverlayGeometry | None]:
            g = overlay_geometry(ctx) if need_geometry else geometry
            return render_frame_jpeg(image, g, roi, det, milestone, quality), g

        fut = loop.run_in_executor(self.executor, work)
        self._inflight = result = loop.create_future()
        try:
            jpeg, g = await fut
        except BaseException as e:
            self._inflight = None
            if not result.done():
                result.set_exception(e if isinstance(e, Exception) else RuntimeError("cancelled"))
                result.exception()  # retrieved: waiters see it, nobody else is warned
            raise
        if need_geometry:
            self._geometry = (gen, g)
        self._cached, self._cached_key = (jpeg, seq), key
        self._inflight = None
        result.set_result(self._cached)
        return self._cached


# -- the twin for the 3-D view --------------------------------------------------------------------
def twin_json(ctx: Any) -> dict[str, Any] | None:
    """The twin (twin mm) and, when registered, its projection (image px); None without a twin."""
    twin = getattr(ctx, "twin", None)
    if twin is None:
        return None
    proj = getattr(ctx, "projection", None)
    c = _downsample(twin.centerline_mm, MAX_TWIN_POINTS)
    out: dict[str, Any] = {
        "length_mm": round(float(twin.length_mm), 4),
        "spacing_mm": round(float(twin.spacing_mm), 4),
        "lumen_radius_mm": None if twin.lumen_radius_mm is None else round(float(twin.lumen_radius_mm), 4),
        "centerline_mm": np.round(c, 3).tolist(),
        "milestones_mm": np.round(np.asarray(twin.milestones_mm, dtype=float), 3).tolist(),
        "milestone_s_mm": np.round(np.asarray(twin.milestone_s_mm, dtype=float), 3).tolist(),
        "tangents": np.round(np.asarray(twin.tangents, dtype=float), 5).tolist(),
        "actuator_milestones": [
            {"position_mm": np.round(np.asarray(a.position_mm, float), 3).tolist(),
             "spin_axis": np.round(np.asarray(a.spin_axis, float), 5).tolist(),
             "field_axis": np.round(np.asarray(a.field_axis, float), 5).tolist(),
             "motor_sign": int(a.motor_sign)}
            for a in twin.actuator_milestones
        ],
        "roi_px": None if getattr(ctx, "roi_px", None) is None else [float(x) for x in ctx.roi_px],
        "image_size": None,
        "centerline_px": None,
        "milestones_px": None,
    }
    graph = getattr(twin, "graph", None)
    if graph is not None:   # a vessel tree (#17): every edge and node, for the dashboard's tree
        out["graph"] = {
            "inlet": int(graph.inlet),
            "nodes": [{"id": int(n.id), "kind": n.kind, "position_mm": np.round(np.asarray(n.position_mm, float), 3).tolist()}
                      for n in graph.nodes],
            "edges": [{"id": int(e.id), "from": int(e.from_node), "to": int(e.to_node),
                       "centerline_mm": np.round(_downsample(e.centerline_mm, 200), 3).tolist()} for e in graph.edges],
        }
    route = getattr(twin, "route", None)
    if route is not None:
        out["route"] = {"edges": list(route.get("edges", [])), "nodes": list(route.get("nodes", [])),
                        "junctions": [{"s_mm": j["s_mm"], "node": j.get("node"), "position_mm": j["position_mm"],
                                       "taken_edge": j.get("taken_edge"), "other_edges": [o["edge"] for o in j.get("other_edges", [])]}
                                      for j in route.get("junctions", [])]}
    if proj is not None:
        out["image_size"] = [int(x) for x in proj.image_size]
        out["centerline_px"] = np.round(np.asarray(proj.project(c), float).reshape(-1, 2), 2).tolist()
        out["milestones_px"] = np.round(np.asarray(proj.project(twin.milestones_mm), float).reshape(-1, 2), 2).tolist()
    return out


# -- the arm for the 3-D view ------------------------------------------------------------------------
class ArmGeometry:
    """The arm's joint origins and flange in the twin frame, from the MEASURED joints of the
    arm telemetry and the FRI output's ``base_from_twin`` (anchor "base" only; None otherwise).
    Forward kinematics of 7 joints is ~30 us; the result is cached per joint vector."""

    def __init__(self) -> None:
        self._key: tuple[Any, ...] | None = None
        self._links: list[list[float]] | None = None
        self._twin_from_base: tuple[int, np.ndarray | None] | None = None

    def _M_twin_base(self, daemon: Any) -> np.ndarray | None:
        cfg = daemon.config
        key = id(cfg)
        if self._twin_from_base is None or self._twin_from_base[0] != key:
            M = None
            fri = next((s for s in cfg.outputs if s.name == "fri"), None)
            o = None if fri is None else fri.options
            if o is not None and getattr(o, "anchor", "base") == "base" and getattr(o, "base_from_twin", None):
                from vistad.io.transforms import pose_from_config

                try:
                    M = np.linalg.inv(np.array(pose_from_config(o.base_from_twin, "[output.fri] base_from_twin").matrix))
                except (InputError, ValueError, np.linalg.LinAlgError):
                    M = None
            self._twin_from_base = (key, M)
        return self._twin_from_base[1]

    def links_twin(self, daemon: Any, arm: Any) -> list[list[float]] | None:
        q = getattr(arm, "measured_joints_rad", None) if arm is not None else None
        if not q or len(q) != 7 or not all(math.isfinite(float(x)) for x in q):
            return None
        M = self._M_twin_base(daemon)
        if M is None:
            return None
        key = (id(M), *q)
        if key != self._key:
            from vistad.io.kinematics import fk_all

            frames = M @ fk_all(q)
            self._links = np.round(frames[:, :3, 3], 2).tolist()
            self._key = key
        return self._links


# -- the server ------------------------------------------------------------------------------------
class RequestThrottle:
    """Paces requests to ``rate_hz`` (a burst of ``burst`` passes at once) so that a flood of
    requests cannot crowd the loop: each request gets a turn; one that would wait while
    ``max_waiting`` others already wait is turned away (429). Times from the injected clock."""

    def __init__(self, clock: Any, rate_hz: float, burst: int, max_waiting: int) -> None:
        self.clock = clock
        self.interval_s = 1.0 / rate_hz
        self.burst = burst
        self.max_waiting = max_waiting
        self.waiting = 0
        self.delayed = 0
        self.rejected = 0
        self._t_free: float | None = None  # when the next turn is free

    def reserve(self) -> float | None:
        """Seconds to wait for a turn (0: now), or None when the queue is full."""
        now = self.clock.now()
        earliest = now - (self.burst - 1) * self.interval_s  # idle time banks at most `burst` turns
        t = earliest if self._t_free is None else max(self._t_free, earliest)
        delay = t - now
        if delay > 0 and self.waiting >= self.max_waiting:
            self.rejected += 1
            return None
        self._t_free = t + self.interval_s
        return max(0.0, delay)

    async def wait(self, delay: float) -> None:
        self.delayed += 1
        self.waiting += 1
        try:
            await self.clock.sleep(delay)
        finally:
            self.waiting -= 1


class _StreamClient:
    """One WebSocket client: a one-slot mailbox, so a slow reader skips snapshots."""

    def __init__(self, ws: web.WebSocketResponse) -> None:
        self.ws = ws
        self.latest: str | None = None
        self.event = asyncio.Event()
        self.sent = 0

    def offer(self, payload: str) -> None:
        self.latest = payload
        self.event.set()

    async def run(self) -> None:
        while not self.ws.closed:
            await self.event.wait()
            self.event.clear()
            payload, self.latest = self.latest, None
            if payload is None:
                continue
            try:
                await self.ws.send_str(payload)
            except (ConnectionError, RuntimeError):
                return
            self.sent += 1


ReloadFn = Callable[[], Awaitable[str]]


class ApiServer:
    """The aiohttp application bound to one daemon (see the module docstring for the routes)."""

    def __init__(self, options: ApiOptions, token: str, daemon: Any, *, reload: ReloadFn | None = None) -> None:
        self.options = options
        self.daemon = daemon
        self._token = token.encode()
        self._reload = reload or (lambda: daemon.reload())
        self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="vistad-api")
        self.jpeg = FrameJpegCache(daemon, self.executor, options.frame_jpeg_max_hz, options.frame_jpeg_quality)
        self._latency: deque[float] = deque(maxlen=LATENCY_HISTORY)
        self._clients: set[_StreamClient] = set()
        self._clients_changed = asyncio.Event()
        self._twin_cache: tuple[int, bytes | None] | None = None
        self._generation = ContextGeneration()
        self._runner: web.AppRunner | None = None
        self._broadcaster: asyncio.Task | None = None
        self._unsubscribe: list[Callable[[], None]] = []
        self.port: int | None = None
        self.throttle = RequestThrottle(daemon.clock, options.max_requests_hz, max(4, int(options.max_requests_hz / 10)), options.max_waiting_requests)
        self._state_cache: tuple[float, str] | None = None
        self._arm = ArmGeometry()
        self.counts = {"requests": 0, "unauthorized": 0, "refused": 0, "controls": 0, "snapshots": 0, "throttled": 0}

    # -- life cycle --------------------------------------------------------------------------
    def make_app(self) -> web.Application:
        app = web.Application(client_max_size=64 * 1024, middlewares=[self._middleware])
        r = app.router
        r.add_get("/", self._index)
        r.add_static("/static/", DASHBOARD_DIR, follow_symlinks=False)
        r.add_get("/api/state", self._state)
        r.add_get("/api/stream", self._stream)
        r.add_get("/api/frame.jpg", self._frame)
        r.add_get("/api/twin", self._twin)
        r.add_post("/api/reload", self._reload_handler)
        r.add_post("/api/{what:" + "|".join(CONTROL_REQUESTS) + "}", self._control)
        return app

    async def start(self) -> None:
        o = self.options
        bus = self.daemon.bus
        self._unsubscribe = [bus.subscribe(topics.RECORD, self._on_record), bus.subscribe(topics.SUPERVISOR, self._invalidate)]
        self.jpeg.attach()
        self._runner = web.AppRunner(self.make_app(), access_log=None, handle_signals=False, shutdown_timeout=1.0)
        await self._runner.setup()
        site = web.TCPSite(self._runner, o.host, o.port, backlog=128, reuse_address=True)
        try:
            await site.start()
        except OSError as e:
            await self._runner.cleanup()
            self._runner = None
            raise InputError(f"[api] host = {o.host!r}, port = {o.port}: cannot listen ({e.strerror}); choose another [api] port or host") from None
        server = getattr(site, "_server", None)
        socks = getattr(server, "sockets", None) or ()
        self.port = socks[0].getsockname()[1] if socks else o.port
        self._broadcaster = asyncio.get_running_loop().create_task(self._broadcast(), name="api-stream")
        log.info("api_listening", url=self.url)

    @property
    def url(self) -> str:
        host = self.options.host
        host = f"[{host}]" if ":" in host else host
        return f"http://{host}:{self.port}/"

    async def stop(self) -> None:
        for u in self._unsubscribe:
            u()
        self._unsubscribe = []
        self.jpeg.detach()
        if self._broadcaster is not None:
            self._broadcaster.cancel()
            await asyncio.gather(self._broadcaster, return_exceptions=True)
            self._broadcaster = None
        for c in list(self._clients):
            await c.ws.close(code=1001, message=b"vistad stopping")
        if self._runner is not None:
            await self._runner.cleanup()
            self._runner = None
        self.executor.shutdown(wait=False, cancel_futures=True)
        log.info("api_stopped", **self.counts)

    # -- data -------------------------------------------------------------------------------
    def _on_record(self, record: FrameRecord) -> None:
        e2e = record.latency_ms.get("end_to_end")
        if e2e is not None:
            self._latency.append(float(e2e))

    def _invalidate(self, _: Any = None) -> None:
        self._state_cache = None

    def state_json(self) -> str:
        """daemon.status() as JSON, reused for up to 50 ms (a flood of polls costs one snapshot
        per 50 ms); a supervisor transition or a control request makes it fresh at once."""
        now = self.daemon.clock.now()
        c = self._state_cache
        if c is None or now - c[0] >= 0.05:
            c = self._state_cache = (now, dumps(self.daemon.status()))
        return c[1]

    def snapshot(self) -> dict[str, Any]:
        """What the dashboard shows: the status plus latency history, magnet and rotor."""
        d = self.daemon
        status = d.status()
        arm = d.bus.latest(topics.ARM)
        magnet = None
        if arm is not None and getattr(arm, "magnet_position_mm", None) is not None:
            magnet = {"position_mm": list(arm.magnet_position_mm), "spin_axis": list(arm.magnet_spin_axis or (0.0, 0.0, 1.0)),
                      "source": "arm", "moving": bool(arm.moving)}
        elif status.get("last_command"):
            cmd = status["last_command"]
            magnet = {"position_mm": cmd["position_mm"], "spin_axis": cmd["spin_axis"], "source": "command", "moving": False}
        rotor = d.bus.latest(topics.ROTOR)
        arm_links = self._arm.links_twin(d, arm)
        if magnet is not None and arm_links:
            magnet["flange_mm"] = arm_links[-1]
        return {
            "t": round(d.clock.now(), 4),
            "status": status,
            "healthy": d.healthy(),
            "budget_ms": d.config.deadline.budget_ms,
            "latency_ms_recent": [round(x, 3) for x in list(self._latency)[-150:]],
            "magnet": magnet,
            "rotor": None if rotor is None else {"frequency_hz": rotor.frequency_hz, "sign": rotor.sign, "on": rotor.on},
            "twin_version": self._generation.of(d.ctx),
            "operator": operator_fields(status),  # plain-words headline, milestone label: vistad/operator.py
            "arm_links_mm": arm_links,  # base, joint origins, flange (twin mm): the arm in the 3-D view
        }

    async def _broadcast(self) -> None:
        period = 1.0 / self.options.stream_hz
        clock = self.daemon.clock
        while True:
            if not self._clients:
                self._clients_changed.clear()
                await self._clients_changed.wait()
            payload = dumps(self.snapshot())
            self.counts["snapshots"] += 1
            for c in tuple(self._clients):
                c.offer(payload)
            await clock.sleep(period)

    # -- handlers ---------------------------------------------------------------------------
    @web.middleware
    async def _middleware(self, request: web.Request, handler):
        self.counts["requests"] += 1
        if request.method != "GET" or request.path == "/api/stream":
            origin = request.headers.get("Origin")
            if origin and origin != "null" and urlsplit(origin).netloc != request.host:
                log.warning("api_cross_origin_refused", origin=origin, path=request.path)
                return _json_response({"error": f"cross-origin request from {origin} refused"}, 403)
        # an operator's Pause or Stop never waits behind a flood of polls; everything else takes turns
        if not (request.method == "POST" and self._authorized(request)):
            delay = self.throttle.reserve()
            if delay is None:
                self.counts["throttled"] += 1
                resp = _json_response({"error": f"too many requests (more than {self.options.max_requests_hz:g} per second)"}, 429)
                resp.headers["Retry-After"] = "1"
                return resp
            if delay > 0:
                await self.throttle.wait(delay)
        return await handler(request)

    def _authorized(self, request: web.Request) -> bool:
        auth = request.headers.get("Authorization", "")
        scheme, _, token = auth.partition(" ")
        if scheme.lower() != "bearer" or not token:
            return False
        return hmac.compare_digest(token.strip().encode(), self._token)

    def _unauthorized(self, request: web.Request) -> web.Response:
        self.counts["unauthorized"] += 1
        log.warning("api_unauthorized", path=request.path, peer=request.remote)
        resp = _json_response({"error": "missing or wrong token (Authorization: Bearer <token from the token file>)"}, 401)
        resp.headers["WWW-Authenticate"] = 'Bearer realm="vistad"'
        return resp

    async def _index(self, request: web.Request) -> web.StreamResponse:
        resp = web.FileResponse(DASHBOARD_DIR / "index.html")
        resp.headers["Cache-Control"] = "no-cache"
        resp.headers["Content-Security-Policy"] = (
            "default-src 'self'; img-src 'self' blob: data:; connect-src 'self'; style-src 'self'; script-src 'self'; frame-ancestors 'none'"
        )
        return resp

    async def _state(self, request: web.Request) -> web.Response:
        return web.Response(text=self.state_json(), content_type="application/json", headers={"Cache-Control": "no-store"})

    async def _stream(self, request: web.Request) -> web.StreamResponse:
        if len(self._clients) >= self.options.max_stream_clients:
            return _json_response({"error": f"too many stream clients (max {self.options.max_stream_clients})"}, 503)
        ws = web.WebSocketResponse(heartbeat=10.0, max_msg_size=4096)
        await ws.prepare(request)
        client = _StreamClient(ws)
        client.offer(dumps(self.snapshot()))  # the first picture at once, not at the next tick
        self._clients.add(client)
        self._clients_changed.set()
        sender = asyncio.get_running_loop().create_task(client.run(), name="api-stream-client")
        try:
            async for msg in ws:  # the dashboard sends nothing; reading keeps close/ping handling alive
                if msg.type == WSMsgType.ERROR:
                    break
        finally:
            self._clients.discard(client)
            sender.cancel()
            await asyncio.gather(sender, return_exceptions=True)
        return ws

    async def _frame(self, request: web.Request) -> web.Response:
        try:
            got = await self.jpeg.get()
        except Exception as e:
            log.error("api_frame_failed", error=repr(e))
            return _json_response({"error": f"frame encoding failed: {e}"}, 500)
        if got is None:
            return _json_response({"error": "no frame yet"}, 503)
        jpeg, seq = got
        return web.Response(body=jpeg, content_type="image/jpeg", headers={"Cache-Control": "no-store", "X-Frame-Seq": str(seq)})

    async def _twin(self, request: web.Request) -> web.Response:
        ctx = self.daemon.ctx
        gen = self._generation.of(ctx)
        if self._twin_cache is None or self._twin_cache[0] != gen:
            loop = asyncio.get_running_loop()

            def work() -> bytes | None:
                data = twin_json(ctx)
                return None if data is None else dumps(data).encode()

            self._twin_cache = (gen, await loop.run_in_executor(self.executor, work))
        body = self._twin_cache[1]
        if body is None:
            return _json_response({"error": "no twin configured ([navigation] twin)"}, 404)
        return web.Response(body=body, content_type="application/json", headers={"Cache-Control": "no-cache"})

    async def _control(self, request: web.Request) -> web.Response:
        what = request.match_info["what"]
        if not self._authorized(request):
            return self._unauthorized(request)
        goal = None
        if what == "goal":
            goal = await self._goal_from(request)
            if isinstance(goal, web.Response):
                return goal
        d = self.daemon
        try:
            new = d.request(what, goal=goal)
            if what == "resume" and d.resume_pending_since is not None:
                new = await await_resume(d)
        except TransitionError as e:
            self.counts["refused"] += 1
            log.info("api_request_refused", request=what, reason=str(e), peer=request.remote)
            return _json_response({"error": str(e), "request": what, "state": d.supervisor.state.value}, 409)
        except (InputError, ValueError) as e:
            log.info("api_request_invalid", request=what, reason=str(e), peer=request.remote)
            return _json_response({"error": str(e), "request": what}, 400)
        self.counts["controls"] += 1
        self._invalidate()
        log.info("api_request", request=what, goal=goal, state=new, peer=request.remote)
        return _json_response({"request": what, "state": new, **({"goal": goal} if goal is not None else {})})

    async def _goal_from(self, request: web.Request) -> int | web.Response:
        try:
            body = await request.json()
        except (ValueError, UnicodeDecodeError):
            return _json_response({"error": 'goal: body must be JSON {"milestone": k} or {"node": id}'}, 400)
        twin = getattr(self.daemon.ctx, "twin", None)
        if isinstance(body, dict) and "node" in body and "milestone" not in body:
            # a route twin (#17): a node of the vessel tree on the route, as `vistad twin show` numbers them
            from vistad.twin.route import milestone_of_node

            k = milestone_of_node(twin, body["node"]) if twin is not None else "no twin loaded"
            if isinstance(k, str):
                return _json_response({"error": f"goal: {k}"}, 400)
            return k
        k = body.get("milestone") if isinstance(body, dict) else None
        if isinstance(k, bool) or not isinstance(k, int):
            return _json_response({"error": f'goal: "milestone" = {k!r}: expected an integer milestone index (or {{"node": id}} on a route twin)'}, 400)
        if twin is not None and not 0 <= k < twin.n_milestones:
            return _json_response({"error": f'goal: "milestone" = {k}: expected 0..{twin.n_milestones - 1}'}, 400)
        return k

    async def _reload_handler(self, request: web.Request) -> web.Response:
        if not self._authorized(request):
            return self._unauthorized(request)
        result = await self._reload()
        status = 200 if result == "reloaded" else 409 if result.startswith("reload refused") else 422
        log.info("api_reload", result=result, peer=request.remote)
        return _json_response({"result": result, "state": self.daemon.supervisor.state.value}, status)


async def await_resume(d: Any) -> str:
    """A resume after the C-arm was off completes on the first fresh image (the daemon images
    first); wait for it, at most ``navigation.max_stale_s`` and a little, so that the reply says
    how it ended: the new state, or TransitionError naming why not."""
    limit_s = d.config.navigation.max_stale_s + 0.5
    t0 = d.clock.now()
    while d.resume_pending_since is not None and d.clock.now() - t0 < limit_s:
        await d.clock.sleep(0.02)
    state = d.supervisor.state.value
    if state in ("PAUSED", "HOLD"):
        raise TransitionError(f"cannot resume: no fresh navigation state within navigation.max_stale_s = "
                              f"{d.config.navigation.max_stale_s} s of the beam coming on (is the robot in view?)")
    return state
