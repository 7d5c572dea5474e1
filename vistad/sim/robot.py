"""A KUKA robot-controller emulator: the controller side of FRI, on a UDP socket.

:class:`RobotEmulator` sends one monitoring message every send period (1, 2, 5 or 10 ms) to the
client address and reads the client's replies. It runs in the same process as vistad (the
simulated bench, tests) or standalone (``vistad sim robot``). Time comes only from the injected
clock, so it runs in virtual time under ``looptime`` as well as in real time.

Session progression (driven by the timeliness of the replies)::

    MONITORING_WAIT --quality>=GOOD--> MONITORING_READY --overlay requested--> COMMANDING_WAIT
        --N consistent replies (jointPosition == ipo)--> COMMANDING_ACTIVE
    any commanding state --quality<GOOD--> MONITORING_WAIT (overlay aborted)
    COMMANDING_ACTIVE --commanded step too fast / outside the joint limits / NaN--> safety stop:
        MONITORING_READY (or _WAIT), robotInfo.safetyState = SAFETY_STOP_LEVEL_0, latched until
        :meth:`RobotEmulator.acknowledge`.
    stop() / end_session() -> IDLE (a few IDLE messages, then silence)

"Overlay requested" is ``auto_command`` (the robot application retries its FRI motion whenever
the session is ready, like LBRServer's loop) or an explicit :meth:`start_commanding`.

Connection quality (KUKA's thresholds are not public, FRI.md section 4; these are ours): a
sliding window of the last ``quality_window`` expected replies. A reply is *on time* when it
reflects a message and arrives before the next message is sent; a late or missing reply is a
*miss*. With m = miss fraction and L = mean latency of the on-time replies, P = send period:

    EXCELLENT  m == 0     and L <= 0.25 P
    GOOD       m <= 2 %   and L <= 0.5 P
    FAIR       m <= 10 %
    POOR       otherwise, and until the window has filled once after start

With a receive multiplier k, one reply is expected per k messages.

Arm model: joint space, first-order lag toward the setpoint (``lag_tau_s``) plus Gaussian
measurement noise (``noise_std_rad``) on ``measuredJointPosition``. The setpoint is the last
accepted command (joint mode) or the IK of the commanded pose (2.7 CARTESIAN_POSE mode, seeded
with the setpoint). ``ipoData.jointPosition`` is that setpoint: before any command it is the
position-hold pose, so a client that mirrors the IPO holds the arm still. Velocity check (as
the real controller does, FRI.md section 8 limits): a commanded step larger than
``velocity_tolerance * v_max * k * P`` on any joint is a safety stop.

Default start pose: q0 = (0, 30, 0, -90, 0, 60, 0) deg. A2, A4 (axis -y) and A6 add up to a
half turn, so the flange points straight down at about 360 mm above the base, 546 mm in front;
A4 = -90 and A6 = 60 keep it away from the stretched-arm and wrist singularities.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import structlog
from scipy.spatial.transform import Rotation

from vistad.clock import Clock
from vistad.io import kinematics
from vistad.io.fri.codec import DecodeError, EncodeError, decode_command, encode_monitoring, get_version
from vistad.io.fri.messages import (
    MONITOR_MESSAGE_ID,
    COMMAND_MESSAGE_ID,
    NUM_JOINTS,
    ClientCommandMode,
    CommandMessage,
    ConnectionInfo,
    ConnectionQuality,
    ControlMode,
    DriveState,
    Header,
    IpoData,
    MonitorData,
    MonitoringMessage,
    OperationMode,
    OverlayType,
    QuaternionTransformation,
    RedundancyInformation,
    RedundancyStrategy,
    RobotInfo,
    SafetyState,
    SessionState,
    TimeStamp,
)

log = structlog.get_logger(__name__)

DEFAULT_Q0_DEG = (0.0, 30.0, 0.0, -90.0, 0.0, 60.0, 0.0)
SEND_PERIODS_MS = (1, 2, 5, 10)
_COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
_ZERO7 = (0.0,) * NUM_JOINTS
_ZERO6 = (0.0,) * 6
_ROBOT_INFO: dict[SafetyState, RobotInfo] = {}   # immutable messages, one per safety state


@dataclass(frozen=True)
class EmulatorConfig:
    """Everything the emulator needs. ``bind_port`` 0 picks an ephemeral port (tests)."""

    version: str = "2.7"
    period_ms: int = 5
    receive_multiplier: int = 1
    bind_host: str = "127.0.0.1"
    bind_port: int = 0
    client_host: str = "127.0.0.1"
    client_port: int = 30200
    q0_deg: tuple[float, ...] = DEFAULT_Q0_DEG
    lag_tau_s: float = 0.01
    noise_std_rad: float = 2e-5
    seed: int = 0
    auto_command: bool = True
    command_mode: str = "joint"               # "joint" | "cartesian" (2.7 CARTESIAN_POSE)
    commanding_wait_cycles: int = 10
    quality_window: int = 50
    velocity_tolerance: float = 1.0
    ipo_in_monitoring: bool = False
    cartesian_pose_in_monitoring: bool = True  # 2.7: measuredCartesianPose (flange) from FK
    idle_messages_on_stop: int = 3
    record_replies: int = 0                   # keep the last N (state, CommandMessage) for tests
    claimed_period_ms: int | None = None      # fault injection: report this sendPeriod instead of the real one
    excellent_latency_frac: float = 0.25
    good_latency_frac: float = 0.5
    good_miss_frac: float = 0.02
    fair_miss_frac: float = 0.10

    def __post_init__(self) -> None:
        get_version(self.version)
        if self.period_ms not in SEND_PERIODS_MS:
            raise ValueError(f"period_ms = {self.period_ms}: expected one of {SEND_PERIODS_MS}")
        if len(self.q0_deg) != NUM_JOINTS:
            raise ValueError(f"q0_deg must have {NUM_JOINTS} values, got {len(self.q0_deg)}")
        if self.command_mode not in ("joint", "cartesian"):
            raise ValueError(f"command_mode = {self.command_mode!r}: expected 'joint' or 'cartesian'")
        if self.command_mode == "cartesian" and get_version(self.version).schema != 2:
            raise ValueError("command_mode 'cartesian' needs FRI 2.x (version '2.7')")
        if self.receive_multiplier < 0:
            raise ValueError("receive_multiplier must be >= 0")


@dataclass
class EmulatorStats:
    sent: int = 0
    replies: int = 0
    on_time: int = 0
    late: int = 0               # replies that arrived after the next message went out
    missing: int = 0            # expected replies that never arrived in time
    unmatched: int = 0          # replies reflecting a counter we never sent / already expired
    decode_errors: int = 0
    bad_id: int = 0
    ignored: int = 0            # datagrams from other addresses
    commands_applied: int = 0
    commands_missing: int = 0   # COMMANDING_ACTIVE replies without a usable command
    safety_stops: int = 0
    tick_overruns: int = 0
    state_changes: int = 0
    latencies_s: deque = field(default_factory=lambda: deque(maxlen=100000))


class RobotEmulator:
    """The controller side of FRI (see the module docstring).

    Attributes the simulated world and tests read (numpy arrays are copies-on-read):
    ``session_state``, ``quality``, ``safety_state``, ``measured_joints`` (last sent, with
    noise, rad), ``true_joints`` (noise-free), ``setpoint_joints`` (= ipo), ``stats``,
    ``max_step_ratio`` (per joint, max |commanded step| / (v_max * dt) seen),
    ``last_safety_reason``, ``client_address``, ``local_address``.
    """

    def __init__(self, config: EmulatorConfig, clock: Clock) -> None:
        self.config = config
        self.clock = clock
        self.version = get_version(config.version)
        self.period_s = config.period_ms / 1000.0
        self.stats = EmulatorStats()
        self._rng = np.random.default_rng(config.seed)
        self._normals: list[float] = []   # standard normal draws, in blocks (see _integrate)
        # Joint vectors (rad) as tuples of floats: the tick and the reply handler do a few
        # operations on 7 numbers each 10 ms, and numpy's per-call cost on arrays that small was
        # ~3 % of a bench run. The same values as the array arithmetic (elementwise, same order).
        q0 = tuple(np.radians(np.asarray(config.q0_deg, dtype=float)).tolist())
        self._q_true = q0
        self._q_meas = q0
        self._setpoint = q0
        self._alpha_dt: tuple[float, float, float] | None = None   # (dt, tau, 1 - exp(-dt / tau))
        self._allowed_dt: tuple[float, list[float]] | None = None  # (dt, v_max * dt per joint)
        _lo, _hi = kinematics.JOINT_LIMITS_RAD[:, 0].tolist(), kinematics.JOINT_LIMITS_RAD[:, 1].tolist()
        self._limits = tuple(zip(_lo, _hi))
        self.session_state = SessionState.IDLE
        self.quality = ConnectionQuality.POOR
        self.safety_state = SafetyState.NORMAL_OPERATION
        self.last_safety_reason: str | None = None
        self._max_step_ratio = [0.0] * NUM_JOINTS
        self._window: deque[tuple[bool, float]] = deque(maxlen=config.quality_window)
        self._window_filled = False
        # running tallies of the window (see _push_window): misses, on-time count, latency sum
        self._w_misses = 0
        self._w_ok = 0
        self._w_lat_sum = 0.0
        self._w_pushes = 0
        self._seq = 0
        self._sent_t: dict[int, float] = {}
        self._last_seq_replied: int | None = None
        self._unanswered_run = 0
        self._sync_count = 0
        self._want_commanding = False
        self._last_applied_reflected = -1
        self._last_client_seq = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task | None = None
        self._client_ip: str | None = None
        self._cmd_mode = (ClientCommandMode.CARTESIAN_POSE if config.command_mode == "cartesian"
                          else ClientCommandMode.JOINT_POSITION)
        self._overlay = OverlayType.CARTESIAN if config.command_mode == "cartesian" else OverlayType.JOINT
        #: False = the cable is pulled: nothing is sent, replies are lost (the arm keeps holding)
        self.link_up = True
        #: (session state when received, decoded reply) for the last ``record_replies`` replies
        self.replies: deque[tuple[SessionState, CommandMessage]] = deque(maxlen=max(0, config.record_replies))
        self._conn_info: dict[tuple, ConnectionInfo] = {}

    # -- views -------------------------------------------------------------------------------
    @property
    def measured_joints(self) -> np.ndarray:
        return np.array(self._q_meas)

    @property
    def true_joints(self) -> np.ndarray:
        return np.array(self._q_true)

    @property
    def setpoint_joints(self) -> np.ndarray:
        return np.array(self._setpoint)

    @property
    def max_step_ratio(self) -> np.ndarray:
        return np.array(self._max_step_ratio)

    @property
    def client_address(self) -> tuple[str, int]:
        return (self.config.client_host, self.config.client_port)

    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    def latency_summary_ms(self) -> dict[str, float]:
        """Request-send -> reply-receive latency (ms) of all replies received."""
        lat = self.stats.latencies_s
        if not lat:
            return {"p50": 0.0, "p99": 0.0, "p99.9": 0.0, "max": 0.0, "n": 0}
        a = np.fromiter(lat, dtype=float) * 1000.0
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "p99.9": float(np.percentile(a, 99.9)), "max": float(a.max()), "n": int(a.size)}

    # -- control -----------------------------------------------------------------------------
    async def start(self) -> None:
        """Bind, open the session (MONITORING_WAIT) and start sending."""
        loop = asyncio.get_running_loop()
        self._client_ip = self.config.client_host
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=(self.config.bind_host, self.config.bind_port))
        self._want_commanding = self.config.auto_command
        self._set_state(SessionState.MONITORING_WAIT, "session opened")
        self._task = loop.create_task(self._run(), name="fri-emulator")
        log.info("fri_emulator_started", local=self.local_address, client=self.client_address,
                 version=self.version.name, period_ms=self.config.period_ms)

    async def stop(self) -> None:
        """End the session (a few IDLE messages) and close the socket."""
        if self._task is None:
            return
        self._want_commanding = False
        self._task.cancel()
        try:
            await self._task
        except asyncio.CancelledError:
            pass
        self._task = None
        if self.session_state != SessionState.IDLE:
            self._set_state(SessionState.IDLE, "stopped")
            for _ in range(self.config.idle_messages_on_stop):
                self._send()
                await self.clock.sleep(self.period_s)
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        log.info("fri_emulator_stopped", sent=self.stats.sent, replies=self.stats.replies)

    def start_commanding(self) -> None:
        """The robot application starts a motion with an FRI overlay (when the session is ready)."""
        self._want_commanding = True

    def stop_commanding(self) -> None:
        """The robot application ends the overlay: back to MONITORING_READY."""
        self._want_commanding = False
        if self.session_state in _COMMANDING:
            self._set_state(SessionState.MONITORING_READY, "overlay ended")

    def inject(self, data: bytes) -> None:
        """Send raw bytes to the client from the controller's socket (tests: damaged datagrams)."""
        if self._transport is not None:
            self._transport.sendto(data, (self._client_ip, self.config.client_port))

    def acknowledge(self) -> None:
        """Clear a latched safety stop (the operator acknowledges on the pendant)."""
        self.safety_state = SafetyState.NORMAL_OPERATION
        self.last_safety_reason = None

    # -- the send tick -----------------------------------------------------------------------
    async def _run(self) -> None:
        next_t = self.clock.now()
        while True:
            self._tick()
            next_t += self.period_s
            now = self.clock.now()
            if now > next_t + self.period_s:  # fell behind by more than a period: resync
                self.stats.tick_overruns += 1
                next_t = now
            await self.clock.sleep_until(next_t)

    def _tick(self) -> None:
        self._account_previous()
        self._update_quality()
        self._advance_state()
        self._integrate(self.period_s)
        self._send()

    def _account_previous(self) -> None:
        """Did the message sent last tick get its reply before now?"""
        if self._seq == 0 or self.session_state == SessionState.IDLE:
            return
        k = max(1, self.config.receive_multiplier)
        answered = self._last_seq_replied is not None and self._last_seq_replied >= self._seq - k + 1
        if answered:
            self._unanswered_run = 0
            return
        self._unanswered_run += 1
        if self._unanswered_run >= k:
            self._unanswered_run = 0
            self._push_window(False, math.nan)
            self.stats.missing += 1
        # forget send times older than a few periods: a reply to them is late anyway
        for s in [s for s in self._sent_t if s < self._seq - 50]:
            del self._sent_t[s]

    def _push_window(self, ok: bool, latency_s: float) -> None:
        """Append to the quality window, keeping its tallies: the quality is re-judged every
        tick, and recounting a 500-reply window each time was 5-10 % of a bench run."""
        w = self._window
        if w.maxlen and len(w) == w.maxlen:
            old_ok, old_lat = w[0]
            if old_ok:
                self._w_ok -= 1
                self._w_lat_sum -= old_lat
            else:
                self._w_misses -= 1
        w.append((ok, latency_s))
        if ok:
            self._w_ok += 1
            self._w_lat_sum += latency_s
        else:
            self._w_misses += 1
        self._w_pushes += 1
        if self._w_pushes >= len(w):
            # re-anchor the running sum once per window length (amortised O(1)): its rounding
            # error stays within a few window lengths of additions
            self._w_pushes = 0
            self._w_lat_sum = self._exact_lat_sum()

    def _exact_lat_sum(self) -> float:
        return sum([lat for ok, lat in self._window if ok])

    def _update_quality(self) -> None:
        cfg = self.config
        w = self._window
        if len(w) >= cfg.quality_window:
            self._window_filled = True
        if not self._window_filled:
            self.quality = ConnectionQuality.POOR
            return
        misses = self._w_misses
        n_ok = self._w_ok
        P = self.period_s
        thresholds = (cfg.excellent_latency_frac * P, cfg.good_latency_frac * P)
        if n_ok:
            mean_lat = self._w_lat_sum / n_ok
            # The running sum differs from the sequential sum over the window by rounding only
            # (~1e-13 relative); where that could flip a threshold, use the sequential sum, so
            # that the quality is exactly what recounting the window gives.
            tol = 1e-9 * (abs(mean_lat) + max(thresholds))
            if any(abs(mean_lat - thr) <= tol for thr in thresholds):
                mean_lat = self._exact_lat_sum() / n_ok
        else:
            mean_lat = math.inf
        frac = misses / len(w)
        if misses == 0 and mean_lat <= thresholds[0]:
            q = ConnectionQuality.EXCELLENT
        elif frac <= cfg.good_miss_frac and mean_lat <= thresholds[1]:
            q = ConnectionQuality.GOOD
        elif frac <= cfg.fair_miss_frac:
            q = ConnectionQuality.FAIR
        else:
            q = ConnectionQuality.POOR
        if q != self.quality:
            if n_ok:
                mean_lat = self._exact_lat_sum() / n_ok
            log.info("fri_emulator_quality", old=self.quality.name, new=q.name, misses=misses, mean_latency_ms=round(mean_lat * 1e3, 3))
        self.quality = q

    def _advance_state(self) -> None:
        st = self.session_state
        good = self.quality >= ConnectionQuality.GOOD
        if st == SessionState.IDLE:
            return
        if st == SessionState.MONITORING_WAIT:
            if good:
                self._set_state(SessionState.MONITORING_READY, "quality sufficient")
        elif st == SessionState.MONITORING_READY:
            if not good:
                self._set_state(SessionState.MONITORING_WAIT, "quality insufficient")
            elif self._want_commanding and self.safety_state == SafetyState.NORMAL_OPERATION:
                self._sync_count = 0
                self._setpoint = self._q_true   # position hold where the arm is
                self._set_state(SessionState.COMMANDING_WAIT, "overlay started")
        elif st in _COMMANDING:
            if not good:
                self._set_state(SessionState.MONITORING_WAIT, f"quality {self.quality.name} while commanding")
            elif st == SessionState.COMMANDING_WAIT and self._sync_count >= self.config.commanding_wait_cycles:
                self._set_state(SessionState.COMMANDING_ACTIVE, "client synchronized")

    def _set_state(self, new: SessionState, why: str) -> None:
        if new == self.session_state:
            return
        log.info("fri_emulator_state", old=self.session_state.name, new=new.name, why=why)
        self.session_state = new
        self.stats.state_changes += 1

    def _integrate(self, dt: float) -> None:
        tau = self.config.lag_tau_s
        cached = self._alpha_dt
        if cached is not None and cached[0] == dt and cached[1] == tau:
            alpha = cached[2]
        else:
            alpha = 1.0 if tau <= 0 else 1.0 - math.exp(-dt / tau)
            self._alpha_dt = (dt, tau, alpha)
        self._q_true = q = tuple([x + alpha * (sp - x) for x, sp in zip(self._q_true, self._setpoint)])
        noise = self.config.noise_std_rad
        if noise > 0:
            # normal(0, s) is 0 + s * z with z the generator's standard normal draws, one after the
            # other: drawn 64 ticks at a time, the same numbers (tests/sim_world/test_sim_robot_speed.py)
            z = self._normals
            if len(z) < NUM_JOINTS:
                z.extend(self._rng.standard_normal(NUM_JOINTS * 64).tolist()[::-1])
            self._q_meas = tuple([x + noise * z.pop() for x in q])
        else:
            self._q_meas = q

    def _send(self) -> None:
        if self._transport is None:
            return
        self._seq += 1
        msg = self._monitoring_message()
        try:
            data = encode_monitoring(msg, self.version)
        except EncodeError:
            log.exception("fri_emulator_encode_failed")
            return
        self._sent_t[self._seq] = self.clock.now()
        if self.link_up:  # with the cable pulled the message is still "sent", and lost
            self._transport.sendto(data, (self._client_ip, self.config.client_port))
        self.stats.sent += 1

    def _monitoring_message(self) -> MonitoringMessage:
        st = self.session_state
        v2 = self.version.schema == 2
        t = self.clock.now()
        sec = int(t)
        ts = TimeStamp(sec & 0xFFFFFFFF, int((t - sec) * 1e9) & 0xFFFFFFFF)
        q_meas = self._q_meas
        setpoint = self._setpoint
        cart = None
        red = None
        if v2 and self.config.cartesian_pose_in_monitoring:
            cart = QuaternionTransformation("", _pose_elements(self._q_meas), ts)
            red = RedundancyInformation(RedundancyStrategy.E1, q_meas[2])
        md = MonitorData(
            measured_joint_position=q_meas,
            measured_torque=_ZERO7,
            commanded_joint_position=None if v2 else setpoint,
            commanded_torque=_ZERO7,
            external_torque=_ZERO7,
            external_force=_ZERO6 if v2 else None,
            measured_cartesian_pose=cart,
            measured_redundancy_information=red,
            timestamp=ts,
        )
        commanding = st in _COMMANDING
        ipo_q = setpoint if (commanding or self.config.ipo_in_monitoring) else None
        ipo_cart = ipo_red = None
        if v2 and commanding and self._cmd_mode == ClientCommandMode.CARTESIAN_POSE:
            ipo_cart = QuaternionTransformation("", _pose_elements(self._setpoint))
            ipo_red = RedundancyInformation(RedundancyStrategy.E1, setpoint[2])
        ipo = IpoData(
            joint_position=ipo_q,
            cartesian_pose=ipo_cart,
            redundancy_information=ipo_red,
            client_command_mode=self._cmd_mode,
            overlay_type=self._overlay,
            tracking_performance=1.0 if st == SessionState.COMMANDING_ACTIVE else 0.0,
        )
        # robotInfo and connectionInfo change only with the states: built once per value
        ri = _ROBOT_INFO.get(self.safety_state)
        if ri is None:
            ri = _ROBOT_INFO[self.safety_state] = RobotInfo(
                number_of_joints=NUM_JOINTS,
                safety_state=self.safety_state,
                drive_state=(DriveState.ACTIVE,) * NUM_JOINTS,
                operation_mode=OperationMode.AUTOMATIC_MODE,
                control_mode=ControlMode.POSITION_CONTROLMODE,
            )
        cfg = self.config   # read every time: tests replace it mid-session (a spoofed period)
        claimed = cfg.period_ms if cfg.claimed_period_ms is None else cfg.claimed_period_ms
        ci_key = (st, self.quality, claimed, cfg.receive_multiplier)
        ci = self._conn_info.get(ci_key)
        if ci is None:
            ci = self._conn_info[ci_key] = ConnectionInfo(st, self.quality, claimed, cfg.receive_multiplier)
        return MonitoringMessage(
            header=Header(MONITOR_MESSAGE_ID, self._seq & 0xFFFFFFFF, self._last_client_seq & 0xFFFFFFFF),
            robot_info=ri, monitor_data=md, connection_info=ci, ipo_data=ipo)

    # -- replies -----------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        t_rx = self.clock.now()
        if not self.link_up:
            return
        if addr[0] != self._client_ip or addr[1] != self.config.client_port:
            self.stats.ignored += 1
            return
        try:
            msg = decode_command(data, self.version)
        except DecodeError as e:
            self.stats.decode_errors += 1
            log.debug("fri_emulator_bad_reply", reason=str(e))
            return
        if msg.header.message_identifier != COMMAND_MESSAGE_ID:
            self.stats.bad_id += 1
            return
        self.stats.replies += 1
        if self.replies.maxlen:
            self.replies.append((self.session_state, msg))
        self._last_client_seq = msg.header.sequence_counter
        refl = msg.header.reflected_sequence_counter
        t_sent = self._sent_t.pop(refl, None)
        if t_sent is None:
            self.stats.unmatched += 1
            return
        latency = t_rx - t_sent
        self.stats.latencies_s.append(latency)
        on_time = refl == self._seq   # the next message has not gone out yet
        if on_time:
            self.stats.on_time += 1
            self._push_window(True, latency)
            self._last_seq_replied = refl
        else:
            self.stats.late += 1
        if refl <= self._last_applied_reflected:
            return   # an older reply overtaken by a newer one
        self._last_applied_reflected = refl
        self._apply(msg)

    def _apply(self, msg: CommandMessage) -> None:
        st = self.session_state
        cd = msg.command_data
        if st == SessionState.COMMANDING_WAIT:
            q = None if cd is None else cd.joint_position
            if self._cmd_mode == ClientCommandMode.CARTESIAN_POSE:
                ok = cd is not None and cd.cartesian_pose is not None and np.allclose(
                    cd.cartesian_pose.element, _pose_elements(self._setpoint), atol=1e-6)
            else:
                # np.allclose(q, setpoint, atol=1e-9, rtol=0) on 7 floats (NaN is never close)
                ok = q is not None and len(q) == NUM_JOINTS and all(
                    abs(a - b) <= 1e-9 for a, b in zip(q, self._setpoint))
            self._sync_count = self._sync_count + 1 if ok else 0
            return
        if st != SessionState.COMMANDING_ACTIVE:
            return
        target = self._target_joints(cd)
        if target is None:
            self.stats.commands_missing += 1
            return
        if not all(map(math.isfinite, target)):
            self._safety_stop("non-finite command")
            return
        # kinematics.within_limits on plain floats (the same limits)
        if not all(lo <= x <= hi for x, (lo, hi) in zip(target, self._limits)):
            self._safety_stop("commanded position outside the joint limits")
            return
        dt = self.period_s * max(1, self.config.receive_multiplier)
        cached = self._allowed_dt
        if cached is None or cached[0] != dt:
            cached = self._allowed_dt = (dt, (kinematics.JOINT_VMAX_RAD_S * dt).tolist())
        allowed = cached[1]
        ratio = [abs(x - sp) / al for x, sp, al in zip(target, self._setpoint, allowed)]
        self._max_step_ratio = [max(m, r) for m, r in zip(self._max_step_ratio, ratio)]
        tol = self.config.velocity_tolerance
        if any(r > tol for r in ratio):
            j = ratio.index(max(ratio))
            self._safety_stop(f"A{j + 1} commanded step {math.degrees(abs(target[j] - self._setpoint[j])):.3f} deg "
                              f"exceeds {math.degrees(allowed[j] * tol):.3f} deg per cycle")
            return
        self._setpoint = target
        self.stats.commands_applied += 1

    def _target_joints(self, cd) -> tuple[float, ...] | None:
        if cd is None:
            return None
        if self._cmd_mode == ClientCommandMode.CARTESIAN_POSE:
            if cd.cartesian_pose is None or len(cd.cartesian_pose.element) != 7:
                return None
            e = np.asarray(cd.cartesian_pose.element, dtype=float)
            if not np.all(np.isfinite(e)):
                return (math.nan,) * NUM_JOINTS
            red = cd.redundancy_information
            a3 = red.value if red is not None and red.strategy == RedundancyStrategy.E1 else None
            return tuple(_ik_joints(e, np.array(self._setpoint), a3).tolist())
        if cd.joint_position is None or len(cd.joint_position) != NUM_JOINTS:
            return None
        return tuple([float(x) for x in cd.joint_position])

    def _safety_stop(self, reason: str) -> None:
        self.stats.safety_stops += 1
        self.safety_state = SafetyState.SAFETY_STOP_LEVEL_0
        self.last_safety_reason = reason
        self._setpoint = self._q_true   # the drives brake where the arm is
        good = self.quality >= ConnectionQuality.GOOD
        self._set_state(SessionState.MONITORING_READY if good else SessionState.MONITORING_WAIT, f"safety stop: {reason}")
        log.warning("fri_emulator_safety_stop", reason=reason)


def _pose_elements(q: np.ndarray) -> tuple[float, ...]:
    """(tx, ty, tz mm, qw, qx, qy, qz) of the flange in the base.

    kinematics.fk_f: the floats kinematics.fk puts in its 4x4 (fk is built from them), without
    the array round trips; this runs every send period (#18)."""
    xx, xy, xz, yx, yy, yz, zx, zy, zz, tx, ty, tz = kinematics.fk_f(q)
    # fk_f gives the rotation's columns x, y, z: r_ij is component i of column j
    return (tx, ty, tz, *_quat_wxyz(xx, yx, zx, xy, yy, zy, xz, yz, zz))


def _quat_wxyz(r00: float, r01: float, r02: float, r10: float, r11: float, r12: float,
               r20: float, r21: float, r22: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (row-major elements).

    Markley's method (the one scipy's ``Rotation.from_matrix`` uses): build the quaternion from
    the largest of the trace and the diagonal, so that no small number is divided by. In plain
    floats because it runs every send period: scipy's call (with its SVD re-orthogonalisation,
    needless for a forward-kinematics product) cost ~6 % of a bench run. Agrees with scipy to
    1e-15 on orthonormal input (tests/sim_world/test_sim_robot_speed.py)."""
    tr = r00 + r11 + r22
    if tr >= r00 and tr >= r11 and tr >= r22:
        w, x, y, z = 1.0 + tr, r21 - r12, r02 - r20, r10 - r01
    elif r00 >= r11 and r00 >= r22:
        w, x, y, z = r21 - r12, 1.0 - tr + 2.0 * r00, r10 + r01, r20 + r02
    elif r11 >= r22:
        w, x, y, z = r02 - r20, r01 + r10, 1.0 - tr + 2.0 * r11, r21 + r12
    else:
        w, x, y, z = r10 - r01, r02 + r20, r12 + r21, 1.0 - tr + 2.0 * r22
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0 or (w == 0.0 and (x < 0.0 or (x == 0.0 and (y < 0.0 or (y == 0.0 and z < 0.0))))):
        n = -n
    return (w / n, x / n, y / n, z / n)


def _ik_joints(elements: np.ndarray, seed: np.ndarray, a3_rad: float | None = None) -> np.ndarray:
    """The controller's own IK for a commanded flange pose (2.7 CARTESIAN_POSE mode): the
    configuration nearest the setpoint, with A3 pulled to the E1 redundancy value when one is
    commanded (as the controller keeps the commanded redundancy)."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(elements[3:], scalar_first=True).as_matrix()
    T[:3, 3] = elements[:3]
    rest = np.array(seed, dtype=float)
    if a3_rad is not None and math.isfinite(a3_rad):
        rest[2] = a3_rad
    res = kinematics.ik(T, seed, rest, limit_gain=0.0)
    if not res.ok:
        return np.full(NUM_JOINTS, np.nan)
    return np.asarray(res.q, dtype=float)


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, emu: RobotEmulator) -> None:
        self.emu = emu

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.emu.datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:  # ICMP port unreachable while no client runs
        log.debug("fri_emulator_socket_error", error=repr(exc))


class EmulatorStartError(OSError):
    """The emulator process could not start; ``bind`` True when its socket could not be bound
    (``str()`` is then the system's reason), False when the process itself did not come up."""

    def __init__(self, why: str, bind: bool) -> None:
        super().__init__(why)
        self.bind = bind


class EmulatorProcess:
    """:class:`RobotEmulator` in its own process, as a real controller is: a stall of the daemon's
    loop (GC, a slow plugin) delays vistad's replies but never the robot's datagrams, so the
    emulator measures vistad's timing the way a KUKA controller would, and its own encode, IK
    (Cartesian mode) and integration cost nothing on vistad's loop.

    The child runs the same emulator on ``time.monotonic`` (uvloop when installed), ignores
    SIGINT (the daemon's Ctrl-C must not cut the robot before the client closed politely) and
    stops when told or when the parent goes away. ``stats`` and ``session_state`` are the final
    numbers, filled in by :meth:`stop`. The noise is seeded as in-process, so a seed gives the
    same measurement noise sequence; the timing is real time, so use the in-process
    :class:`RobotEmulator` on virtual-time loops.
    """

    def __init__(self, config: EmulatorConfig, start_timeout_s: float = 60.0) -> None:
        self.config = config
        self.stats = EmulatorStats()
        self.session_state = SessionState.IDLE
        self.quality = ConnectionQuality.POOR
        self.local_address: tuple[str, int] | None = None
        self._latency: dict[str, float] = {"p50": 0.0, "p99": 0.0, "p99.9": 0.0, "max": 0.0, "n": 0}
        self._start_timeout_s = start_timeout_s
        self._proc = None
        self._conn = None

    def latency_summary_ms(self) -> dict[str, float]:
        return dict(self._latency)

    async def start(self) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_emulator_process_main, args=(self.config, child), daemon=True,
                                 name="vistad-fri-emulator")
        self._proc.start()
        child.close()
        msg = await asyncio.get_running_loop().run_in_executor(None, self._recv, self._start_timeout_s)
        if msg is None or msg[0] != "started":
            await self._reap()
            if msg is None:
                raise EmulatorStartError(f"no answer within {self._start_timeout_s:.0f} s", bind=False)
            raise EmulatorStartError(msg[1], bind=True)
        self.local_address = tuple(msg[1])
        log.info("fri_emulator_process_started", pid=self._proc.pid, local=self.local_address)

    async def stop(self) -> None:
        if self._proc is None:
            return
        try:
            self._conn.send("stop")
        except (OSError, ValueError):
            pass
        msg = await asyncio.get_running_loop().run_in_executor(None, self._recv, 10.0)
        if msg is not None and msg[0] == "stopped":
            summary = msg[1]
            for k, v in summary["stats"].items():
                setattr(self.stats, k, v)
            self._latency = summary["latency_ms"]
            self.session_state = SessionState[summary["session_state"]]
            self.quality = ConnectionQuality[summary["quality"]]
        await self._reap()

    def _recv(self, timeout_s: float):
        try:
            if self._conn.poll(timeout_s):
                return self._conn.recv()
        except (EOFError, OSError):
            pass
        return None

    async def _reap(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        await asyncio.get_running_loop().run_in_executor(None, proc.join, 5.0)
        if proc.is_alive():
            proc.terminate()
            proc.join(1.0)
        try:
            self._conn.close()
        except OSError:
            pass


def _emulator_process_main(config: EmulatorConfig, conn) -> None:
    """The child process of :class:`EmulatorProcess`."""
    import logging
    import signal

    from vistad.clock import MonotonicClock
    from vistad.io.fri.client import bind_error_reason

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    structlog.configure(wrapper_class=structlog.make_filtering_bound_logger(logging.WARNING))

    async def main() -> None:
        emu = RobotEmulator(config, MonotonicClock())
        try:
            await emu.start()
        except OSError as e:
            conn.send(("error", bind_error_reason(config.bind_host, config.bind_port, e)))
            return
        conn.send(("started", emu.local_address))
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()
        loop.add_reader(conn.fileno(), stop.set)   # "stop", or EOF when the parent went away
        await stop.wait()
        loop.remove_reader(conn.fileno())
        await emu.stop()
        st = {k: v for k, v in vars(emu.stats).items() if isinstance(v, (int, float))}
        try:
            conn.send(("stopped", {"stats": st, "latency_ms": emu.latency_summary_ms(),
                                   "session_state": emu.session_state.name, "quality": emu.quality.name}))
        except OSError:
            pass

    try:
        import uvloop

        uvloop.run(main())
    except ImportError:
        asyncio.run(main())


__all__ = ["RobotEmulator", "EmulatorProcess", "EmulatorStartError", "EmulatorConfig", "EmulatorStats",
           "DEFAULT_Q0_DEG", "SEND_PERIODS_MS"]
