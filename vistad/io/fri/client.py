"""The FRI client: an asyncio UDP endpoint that answers the robot controller every cycle.

It follows the KUKA SDK's ``ClientApplication::step()`` (FRI.md section 5) for each monitoring
datagram, synchronously inside ``datagram_received`` (no await on that path, so the reply
leaves within the same loop iteration):

1. accept the datagram only from the configured controller address (others: ignored, counted);
2. decode it (length+CRC frame for 2.7; a damaged datagram is dropped and counted, never raised);
3. check ``messageIdentifier`` (0x245142) and that every JointValues has exactly 7 values;
4. call :meth:`FRIApplication.on_state_change` when ``connectionInfo.sessionState`` changed
   (the initial "old" state is IDLE);
5. fill the command for the state:

   ============================  ==========================================================
   state                         command content
   ============================  ==========================================================
   IDLE                          no reply at all
   MONITORING_WAIT / _READY      1.x: jointPosition = monitorData.commandedJointPosition;
                                 2.x: header only
   COMMANDING_WAIT               jointPosition = ipoData.jointPosition (mirror the IPO);
                                 CARTESIAN_POSE mode (2.x): cartesianPose = ipoData.cartesianPose
                                 + redundancy (strategy measured, value IPO)
   COMMANDING_ACTIVE             the application's command (:meth:`FRIApplication.command`);
                                 None = hold: repeat the last command sent in this commanding
                                 session (the IPO mirror until the application commanded)
   ============================  ==========================================================

   In TORQUE or WRENCH client command mode a zero torque / zero wrench is added to the joint
   mirror, because the controller's consistency checks want them in every commanding step;
6. apply the receive-multiplier gate, set ``sequenceCounter`` (our own, from 0, per sent
   command) and ``reflectedSequenceCounter`` (the robot's), encode and send to the source.

Why "hold" repeats the last command rather than mirroring the IPO after the application has
commanded: on a real controller ``ipoData.jointPosition`` is the programmed (position-hold)
motion, so mirroring it after an overlay moved the arm would command a jump back. Until the
application sends anything, the last command IS the IPO mirror, as in the SDK.

Send period (defect #11.1): the period and multiplier that size every limit are the CONFIGURED
ones (``ClientConfig.send_period_ms`` x ``receive_multiplier``), never the datagram's claim. A
datagram that reports another ``sendPeriod`` or ``receiveMultiplier`` than configured refuses
the session: one ``fri_period_mismatch`` fault naming both values, the application is not asked
for commands (every reply holds) and :attr:`FRIClient.refused` stays true until a datagram with
the configured values arrives outside commanding. The real arrival rate is cross-checked too:
over every span of about a second (counted in datagrams accepted here, never in the robot's
sequence counter, which a spoofer sets at will; lost datagrams only lengthen the measured
interval, and loop stalls inside a span only lengthen the span) the datagrams may not
arrive faster than ``1 / (min_interval_frac x period)``; faster is the same refusal, naming the
measured interval. A span starts after the backlog that a stall leaves in the socket queue
(datagrams read back to back right after the span's first one): their read times say nothing
about the sender's rate, and counting them made a 0.3 s stall at 10 ms a false refusal; a span
also starts afresh after a link timeout and after IDLE. FRI 1.15 has no CRC and UDP sources
can be spoofed, so the claim alone is never trusted.

Mirrors and Cartesian commands (defect #11.2): a Cartesian pose goes out only when it has 7
finite elements, a unit quaternion (within 1e-3), a translation inside ``MAX_POSE_MM`` and a
finite redundancy value; otherwise the last good one of this commanding session is repeated
(or, with none yet, a header-only reply), counted in ``invalid_commands`` and reported once per
session as ``fri_command_invalid``.

Health (reported through ``on_fault(reason, detail)``, the caller turns it into a HOLD):
``fri_left_commanding`` when the session leaves COMMANDING_ACTIVE, ``fri_quality_low`` when
the quality drops below GOOD while commanding, ``fri_timeout`` when no datagram arrived for
``timeout_s`` during a session (a small watchdog task on the injected clock),
``fri_command_invalid`` when the application's command is unusable (wrong shape, NaN, wrong
mode; the last good command is sent instead).

Joint positions are rad; Cartesian poses (2.x) are (tx, ty, tz mm, qw, qx, qy, qz) of the
robot's configured TCP in its base frame. All times come from the injected clock.
"""

from __future__ import annotations

import asyncio
import math
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import structlog

from vistad.clock import Clock
from vistad.io.fri.codec import (
    DecodeError,
    EncodeError,
    FriVersion,
    MonitoringDecoder,
    ReplyEncoder,
    encode_command,
    get_version,
)
from vistad.io.fri.messages import (
    COMMAND_MESSAGE_ID,
    MONITOR_MESSAGE_ID,
    NUM_JOINTS,
    ClientCommandMode,
    CommandData,
    CommandMessage,
    ConnectionQuality,
    DriveState,
    Header,
    MonitoringMessage,
    QuaternionTransformation,
    RedundancyInformation,
    RedundancyStrategy,
    SessionState,
    fast_constructor,
)

log = structlog.get_logger(__name__)

DEFAULT_PORT = 30200
#: A Cartesian command's translation farther than this from the base origin is not a pose of an
#: LBR Med 7 (reach 800 mm): it is refused like NaN.
MAX_POSE_MM = 2000.0
_QUAT_TOL = 1e-3
#: Two datagrams read less than this fraction of a period apart at a rate window's start were
#: queued, not sent that fast (see FRIClient._check_period).
_BACKLOG_FRAC = 0.25
_U32 = 0xFFFFFFFF
_ZERO7 = (0.0,) * NUM_JOINTS
_ZERO6 = (0.0,) * 6
_NOTHING = object()
COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
# The members the reply path compares with, as module constants: reading ``SessionState.IDLE``
# through the enum class costs ~0.3 us in Python 3.11 (its member lookup), a constant ~0.04 us,
# and the reply path compared with about ten of them per datagram.
_IDLE = SessionState.IDLE
_MON_WAIT = SessionState.MONITORING_WAIT
_MON_READY = SessionState.MONITORING_READY
_CMD_WAIT = SessionState.COMMANDING_WAIT
_CMD_ACTIVE = SessionState.COMMANDING_ACTIVE
_GOOD = ConnectionQuality.GOOD
_POOR = ConnectionQuality.POOR
_CARTESIAN_POSE = ClientCommandMode.CARTESIAN_POSE
_TORQUE = ClientCommandMode.TORQUE
_WRENCH = ClientCommandMode.WRENCH


@dataclass(frozen=True)
class ClientConfig:
    """Where the client listens and whom it answers.

    ``controller_port`` None accepts any source port from ``controller_host`` (replies always go
    to the datagram's source, as the SDK does). ``timeout_s``: no datagram for this long during
    a session is a fault. ``close_grace_s``: how long :meth:`FRIClient.close` keeps holding while
    the robot is still commanding. ``latency_samples``: size of the reply-latency ring buffer.
    """

    version: str = "2.7"
    local_host: str = "0.0.0.0"
    local_port: int = DEFAULT_PORT
    controller_host: str = "172.31.1.147"
    controller_port: int | None = DEFAULT_PORT
    timeout_s: float = 0.1
    close_grace_s: float = 2.0
    latency_samples: int = 20000
    #: the robot application's configured send period (ms) and receive multiplier; None = not
    #: configured (tests of the bare protocol): then nothing is compared and ``period_s`` is None
    send_period_ms: int | None = None
    receive_multiplier: int = 1
    #: refuse when datagrams arrive faster than this fraction of the configured period (averaged
    #: over ``rate_window_s``)
    min_interval_frac: float = 0.7
    rate_window_s: float = 1.0

    @property
    def command_period_s(self) -> float | None:
        """Seconds between two commands (configured period x multiplier): the dt of every limit."""
        if self.send_period_ms is None:
            return None
        return self.send_period_ms * 0.001 * max(1, self.receive_multiplier)


@dataclass(frozen=True, slots=True)
class CartesianCommand:
    """A 2.x CARTESIAN_POSE command: ``pose`` = (tx, ty, tz mm, qw, qx, qy, qz) of the TCP in the
    robot base; ``redundancy_rad`` = the E1 (A3) value, None = keep the IPO value."""

    pose: tuple[float, ...]
    redundancy_rad: float | None = None


class LBRState:
    """Read-only view of one monitoring message with the SDK's getters (units: rad, s, mm)."""

    __slots__ = ("msg", "t_received")

    def __init__(self, msg: MonitoringMessage, t_received: float) -> None:
        self.msg = msg
        self.t_received = t_received

    @property
    def session_state(self) -> SessionState:
        return self.msg.session_state

    @property
    def quality(self) -> ConnectionQuality:
        ci = self.msg.connection_info
        return _POOR if ci is None else ci.quality

    @property
    def send_period_ms(self) -> int | None:
        ci = self.msg.connection_info
        return None if ci is None else ci.send_period_ms

    @property
    def sample_time_s(self) -> float | None:
        p = self.send_period_ms
        return None if p is None else p * 0.001

    @property
    def receive_multiplier(self) -> int:
        ci = self.msg.connection_info
        return 0 if ci is None or ci.receive_multiplier is None else ci.receive_multiplier

    @property
    def measured_joint_position(self) -> tuple[float, ...] | None:
        md = self.msg.monitor_data
        return None if md is None else md.measured_joint_position

    @property
    def commanded_joint_position(self) -> tuple[float, ...] | None:
        md = self.msg.monitor_data
        return None if md is None else md.commanded_joint_position

    @property
    def ipo_joint_position(self) -> tuple[float, ...] | None:
        ipo = self.msg.ipo_data
        return None if ipo is None else ipo.joint_position

    @property
    def client_command_mode(self) -> ClientCommandMode | None:
        ipo = self.msg.ipo_data
        return None if ipo is None else ipo.client_command_mode

    @property
    def ipo_cartesian_pose(self) -> tuple[float, ...] | None:
        ipo = self.msg.ipo_data
        return None if ipo is None or ipo.cartesian_pose is None else ipo.cartesian_pose.element

    @property
    def measured_cartesian_pose(self) -> tuple[float, ...] | None:
        md = self.msg.monitor_data
        return None if md is None or md.measured_cartesian_pose is None else md.measured_cartesian_pose.element

    @property
    def safety_state(self):
        ri = self.msg.robot_info
        return None if ri is None else ri.safety_state

    @property
    def drive_state(self) -> DriveState | None:
        """Accumulated: OFF if all OFF, ACTIVE if all ACTIVE, else TRANSITIONING (friLBRState.h)."""
        ri = self.msg.robot_info
        if ri is None or not ri.drive_state:
            return None
        if all(d == DriveState.OFF for d in ri.drive_state):
            return DriveState.OFF
        if all(d == DriveState.ACTIVE for d in ri.drive_state):
            return DriveState.ACTIVE
        return DriveState.TRANSITIONING


class FRIApplication:
    """What the client asks each cycle; subclass and override (all called on the loop, fast).

    ``command`` is called only in COMMANDING_ACTIVE and returns 7 joint positions (rad), a
    :class:`CartesianCommand` (2.x CARTESIAN_POSE mode), or None to hold.
    ``on_cycle`` runs after every accepted datagram (reply sent or not), for telemetry.
    """

    def on_state_change(self, old: SessionState, new: SessionState, state: LBRState) -> None:
        return None

    def command(self, state: LBRState) -> Any:
        return None

    def on_cycle(self, state: LBRState, reply: CommandMessage | None) -> None:
        return None


@dataclass
class ClientStats:
    datagrams: int = 0          # accepted from the controller address
    ignored: int = 0            # from any other address
    dropped: int = 0            # undecodable (truncated, corrupted, bad CRC) or bad id/shape
    decode_errors: int = 0      # of dropped: the codec refused it (frame, CRC, bounds, NaN, count != 7)
    bad_id: int = 0             # of dropped: wrong messageIdentifier
    period_mismatches: int = 0  # datagrams whose sendPeriod/receiveMultiplier differ from the config
    replies: int = 0
    gated: int = 0              # not answered because of the receive multiplier
    missed: int = 0             # gaps in the robot's sequence counter
    late: int = 0               # replies whose compute time exceeded half a send period
    held: int = 0               # COMMANDING_ACTIVE cycles answered with a hold
    invalid_commands: int = 0
    encode_errors: int = 0
    timeouts: int = 0
    state_changes: int = 0


class FRIClient:
    """UDP FRI client (see module docstring). ``start()`` binds; ``close()`` ends politely."""

    def __init__(
        self,
        config: ClientConfig,
        clock: Clock,
        app: FRIApplication | None = None,
        on_fault: Callable[[str, dict[str, Any]], None] | None = None,
    ) -> None:
        self.config = config
        self.version: FriVersion = get_version(config.version)
        self.clock = clock
        self.app = app or FRIApplication()
        self.on_fault = on_fault or (lambda reason, detail: None)
        self.stats = ClientStats()
        self.latencies_s: deque[float] = deque(maxlen=config.latency_samples)
        self.session_state = SessionState.IDLE
        self.quality = ConnectionQuality.POOR
        self.last_state: LBRState | None = None
        self.last_command_joints: tuple[float, ...] | None = None   # last jointPosition sent
        self._hold_joints: tuple[float, ...] | None = None          # what "hold" repeats now
        self._hold_cartesian: CartesianCommand | None = None
        self._seq = 0
        self._send_counter = 0
        self._last_robot_seq: int | None = None
        self._t_last_rx: float | None = None
        self._timed_out = False
        self._quality_fault = False
        self._closing = False
        self._refused: dict[str, Any] | None = None   # the period-mismatch fault's detail, latched
        self._refused_kind: str | None = None         # "claim" or "rate" (a rate refusal needs a good window)
        self._rate_anchor: tuple[float, int] | None = None   # (t, _rx_count) of the rate window's start
        self._rate_prev_t: float | None = None               # t_rx of the datagram before (the backlog skip)
        self._rate_skips = 0                                 # backlog datagrams skipped at this window's start
        self._rx_count = 0                                   # datagrams accepted (the rate window's count)
        self._cart_mirror: CartesianCommand | None = None    # last good IPO Cartesian mirror
        self._invalid_reported = False                      # fri_command_invalid once per session
        # the rate check's constants (the config is frozen); _claim_ok: the last connectionInfo
        # object whose sendPeriod and receiveMultiplier were the configured ones
        self._period_cfg_s = config.send_period_ms * 0.001 if config.send_period_ms is not None else None
        self._window_n = (max(1, math.ceil(config.rate_window_s / self._period_cfg_s - 1e-9))
                          if self._period_cfg_s is not None else 1)
        self._claim_ok: object = _NOTHING
        self._encoder = ReplyEncoder(self.version)   # the per-cycle reply, into one preallocated buffer
        self._decoder = MonitoringDecoder(self.version)   # decode_monitoring, reusing unchanged submessages
        self._transport: asyncio.DatagramTransport | None = None
        self._watchdog: asyncio.Task | None = None
        self._controller_ip: str | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    @property
    def local_address(self) -> tuple[str, int] | None:
        if self._transport is None:
            return None
        return self._transport.get_extra_info("sockname")[:2]

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._controller_ip = await _resolve(self.config.controller_host)
        self._transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=(self.config.local_host, self.config.local_port))
        self._watchdog = loop.create_task(self._watch(), name="fri-watchdog")
        log.info("fri_client_listening", version=self.version.name, local=self.local_address,
                 controller=(self.config.controller_host, self.config.controller_port))

    async def close(self) -> None:
        """Stop commanding politely: while the robot is still commanding, keep answering with a
        hold (no motion) until it leaves commanding or ``close_grace_s`` passes; then close."""
        self._closing = True
        deadline = self.clock.now() + self.config.close_grace_s
        while (self._transport is not None and self.session_state in COMMANDING
               and not self._timed_out and self.clock.now() < deadline):
            await self.clock.sleep(0.001)
        if self._watchdog is not None:
            self._watchdog.cancel()
            try:
                await self._watchdog
            except asyncio.CancelledError:
                pass
            self._watchdog = None
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        log.info("fri_client_closed", state=self.session_state.name, replies=self.stats.replies)

    @property
    def closing(self) -> bool:
        return self._closing

    @property
    def refused(self) -> bool:
        """True while the session is refused for a send period other than the configured one."""
        return self._refused is not None

    @property
    def period_s(self) -> float | None:
        """The configured command period (s): the dt of every limit (None when not configured)."""
        return self.config.command_period_s

    @property
    def timed_out(self) -> bool:
        """True after ``timeout_s`` without a datagram during a session (until the next one)."""
        return self._timed_out

    # -- the cycle ---------------------------------------------------------------------------
    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        t_rx = self.clock.now()
        cfg = self.config
        if addr[0] != self._controller_ip or (cfg.controller_port is not None and addr[1] != cfg.controller_port):
            self.stats.ignored += 1
            return
        self.stats.datagrams += 1
        try:
            msg = self._decoder.decode(data)
        except DecodeError as e:
            self.stats.dropped += 1
            self.stats.decode_errors += 1
            log.debug("fri_datagram_dropped", reason=str(e), size=len(data))
            return
        if msg.header.message_identifier != MONITOR_MESSAGE_ID or not _joint_counts_ok(msg):
            self.stats.dropped += 1
            if msg.header.message_identifier != MONITOR_MESSAGE_ID:
                self.stats.bad_id += 1
            return
        self._t_last_rx = t_rx
        if self._timed_out:
            self._timed_out = False
            self._rate_anchor = None
            log.info("fri_link_back")
        seq = msg.header.sequence_counter
        if self._last_robot_seq is not None:
            gap = (seq - self._last_robot_seq - 1) & _U32
            if 0 < gap < 10000:
                self.stats.missed += gap
        self._last_robot_seq = seq
        # the rate window counts the datagrams WE accepted, never the robot's counter: a spoofer
        # interleaving its own counter (or a counter that jumps) must not restart the window
        self._rx_count += 1

        state = LBRState(msg, t_rx)
        self.last_state = state
        new = msg.session_state
        old = self.session_state
        self.quality = state.quality
        if cfg.send_period_ms is not None:
            if new != _IDLE:
                self._check_period(state, new, t_rx, self._rx_count)
            else:   # no session: the next one measures its rate afresh (a pause is not one long interval)
                self._rate_anchor = None
        if new != old:
            self.session_state = new
            self.stats.state_changes += 1
            self._on_state_change(old, new, state)
        self._check_quality(new, state)

        reply: CommandMessage | None = None
        if new != _IDLE:
            self._send_counter += 1
            if self._send_counter >= state.receive_multiplier:
                self._send_counter = 0
                # the application steps once per SENT command (k send periods apart)
                cd = self._command_data(new, state)
                my_seq = self._seq
                try:
                    out = self._encode(my_seq, seq, cd)
                except EncodeError as e:
                    self.stats.encode_errors += 1
                    log.error("fri_encode_failed", reason=str(e))
                else:
                    if self._transport is not None:
                        self._transport.sendto(out, addr)
                    lat = self.clock.now() - t_rx   # receive -> send: nothing below is on the reply's path
                    self.latencies_s.append(lat)
                    self._seq = (my_seq + 1) & _U32
                    self.stats.replies += 1
                    if cd is not None and cd.joint_position is not None:
                        self.last_command_joints = cd.joint_position
                    period = cfg.send_period_ms * 0.001 if cfg.send_period_ms is not None else state.sample_time_s
                    if period is not None and lat > 0.5 * period:
                        self.stats.late += 1
                    reply = _new_command_message(_new_header(COMMAND_MESSAGE_ID, my_seq, seq), cd, None)
            else:
                self.stats.gated += 1
        try:
            self.app.on_cycle(state, reply)
        except Exception:  # telemetry must never break the link
            log.exception("fri_on_cycle_failed")

    def _encode(self, my_seq: int, robot_seq: int, cd: CommandData | None) -> bytes:
        """The reply datagram: the preallocated :class:`ReplyEncoder` for header-only and joint
        (+ the zero torque / zero wrench of those modes) replies, the generic encoder otherwise."""
        if cd is None:
            return self._encoder.encode(my_seq, robot_seq, None)
        jp = cd.joint_position
        if jp is not None and cd.cartesian_pose is None and not cd.commanded_transformations and not cd.write_io_request:
            jt = cd.joint_torque
            wr = cd.cartesian_wrench_feed_forward
            if jt is None and wr is None:
                return self._encoder.encode(my_seq, robot_seq, jp)
            if jt is _ZERO7 and wr is None:
                return self._encoder.encode(my_seq, robot_seq, jp, "torque")
            if wr is _ZERO6 and jt is None:
                return self._encoder.encode(my_seq, robot_seq, jp, "wrench")
        return encode_command(CommandMessage(Header(COMMAND_MESSAGE_ID, my_seq, robot_seq), cd), self.version)

    def _check_period(self, state: LBRState, st: SessionState, t_rx: float, count: int) -> None:
        """Refuse a session whose claimed or measured period is not the configured one."""
        cfg = self.config
        ci = state.msg.connection_info
        if ci is not self._claim_ok:   # the decoder hands out the same object while its bytes repeat
            reported = state.send_period_ms
            mult = state.receive_multiplier or 1     # absent or 0: the SDK answers every message
            if (reported is not None and reported != cfg.send_period_ms) or mult != max(1, cfg.receive_multiplier):
                self.stats.period_mismatches += 1
                self._refuse({"configured_ms": cfg.send_period_ms, "reported_ms": reported,
                              "configured_multiplier": max(1, cfg.receive_multiplier), "reported_multiplier": mult},
                             f"the controller reports sendPeriod {reported} ms x receiveMultiplier {mult}, "
                             f"configured {cfg.send_period_ms} ms x {max(1, cfg.receive_multiplier)}", "claim")
                return
            if ci is not None:
                self._claim_ok = ci   # frozen: the same object makes the same claim
        # the arrival rate over ~rate_window_s, counted in datagrams accepted here (lost ones only
        # lengthen the measured interval, extra ones - spoofed, whatever their counter - shorten it)
        period_s = self._period_cfg_s
        window_n = self._window_n
        anchor = self._rate_anchor
        prev_t, self._rate_prev_t = self._rate_prev_t, t_rx
        rate_ok: bool | None = None     # None: the window is not complete yet
        if anchor is None:
            self._rate_anchor = (t_rx, count)
            self._rate_skips = 0
        elif (count - anchor[1] == 1 and prev_t is not None and t_rx - prev_t < _BACKLOG_FRAC * period_s
              and self._rate_skips < window_n):
            # A datagram read right after the window's first one: both sat in the socket queue (a
            # start-up or loop stall, the backlog read in one go after a link timeout), and the
            # first one's read time is late by the stall. Start the window at the end of the
            # backlog instead, else the queued datagrams look like a fast sender (a 0.3 s stall
            # at 10 ms was a false refusal). Only consecutive datagrams from the window's start,
            # at most one window's count of them: a burst-only sender is still measured, in the
            # next window's count (a spoofer interleaving its datagrams costs one skip a window).
            self._rate_anchor = (t_rx, count)
            self._rate_skips += 1
        else:
            n = count - anchor[1]
            if n >= window_n:
                interval = (t_rx - anchor[0]) / n
                self._rate_anchor = (t_rx, count)
                self._rate_skips = 0   # this datagram may be the first of a backlog too
                rate_ok = interval >= cfg.min_interval_frac * period_s
                if not rate_ok:
                    self.stats.period_mismatches += 1
                    self._refuse({"configured_ms": cfg.send_period_ms, "measured_ms": round(interval * 1e3, 4)},
                                 f"datagrams arrive every {interval * 1e3:.3f} ms, configured {cfg.send_period_ms} ms",
                                 "rate")
                    return
        # a refusal ends outside commanding only: a claim refusal at the next right claim, a rate
        # refusal after a whole window at the right rate
        if self._refused is not None and st not in COMMANDING and (self._refused_kind == "claim" or rate_ok):
            log.info("fri_period_ok", configured_ms=cfg.send_period_ms)
            self._refused = None
            self._refused_kind = None

    def _refuse(self, detail: dict[str, Any], why: str, kind: str) -> None:
        if self._refused is None:
            self._refused = detail
            self._fault("fri_period_mismatch", {**detail, "why": why})
        if kind == "rate" or self._refused_kind is None:
            self._refused_kind = kind

    def _on_state_change(self, old: SessionState, new: SessionState, state: LBRState) -> None:
        log.info("fri_state", old=old.name, new=new.name, quality=state.quality.name)
        if new in COMMANDING and old not in COMMANDING:
            # a new commanding session: hold means "mirror the IPO" until the app commands
            self._hold_joints = None
            self._hold_cartesian = None
            self._cart_mirror = None
            self._invalid_reported = False
        elif new == _CMD_ACTIVE:
            # WAIT -> ACTIVE after leaving ACTIVE: the last command of the previous ACTIVE spell is
            # stale (the WAIT replies mirrored the IPO); holding it would jump back in one cycle.
            # Hold means "mirror the IPO" again, which is also where the application starts.
            self._hold_joints = None
            self._hold_cartesian = None
        if old == _CMD_ACTIVE:
            self._fault("fri_left_commanding", {"new_state": new.name, "quality": state.quality.name})
        try:
            self.app.on_state_change(old, new, state)
        except Exception:
            log.exception("fri_on_state_change_failed")

    def _check_quality(self, new: SessionState, state: LBRState) -> None:
        low = state.quality < _GOOD
        if new == _CMD_ACTIVE and low:
            if not self._quality_fault:
                self._quality_fault = True
                self._fault("fri_quality_low", {"quality": state.quality.name})
        elif not low:
            self._quality_fault = False

    def _fault(self, reason: str, detail: dict[str, Any]) -> None:
        log.warning("fri_fault", reason=reason, **detail)
        try:
            self.on_fault(reason, detail)
        except Exception:
            log.exception("fri_on_fault_failed")

    def _command_data(self, st: SessionState, state: LBRState) -> CommandData | None:
        if st == _MON_WAIT or st == _MON_READY:
            if self.version.schema == 1:
                cmd = _finite_or_none(state.commanded_joint_position)
                if cmd is None and state.commanded_joint_position is not None:
                    self._invalid("the controller's commanded position is not finite; not mirrored")
                return None if cmd is None else CommandData(joint_position=cmd)
            return None
        ipo_data = state.msg.ipo_data
        mode = None if ipo_data is None else ipo_data.client_command_mode
        if mode == _CARTESIAN_POSE and self.version.schema == 2:
            return self._cartesian_data(st, state)
        ipo = None if ipo_data is None else ipo_data.joint_position
        if ipo is not None and (type(ipo) is not tuple or _plain7(ipo) is None):
            ipo = _finite_or_none(ipo)
            if ipo is None:
                self._invalid("the controller's IPO position is not finite; not mirrored")
        if st == _CMD_WAIT or self._closing:
            joints = self._hold_joints if (self._closing and self._hold_joints is not None) else ipo
        else:
            joints = self._active_joints(state, ipo)
        if joints is None:
            return None   # no IPO in a commanding state: the SDK would throw; send header only
        self._hold_joints = joints if st == _CMD_ACTIVE else self._hold_joints
        return _joint_data(joints, mode)

    def _active_joints(self, state: LBRState, ipo: tuple[float, ...] | None) -> tuple[float, ...] | None:
        fallback = self._hold_joints if self._hold_joints is not None else ipo
        if self._refused is not None:
            self.stats.held += 1
            return fallback
        try:
            cmd = self.app.command(state)
        except Exception:
            log.exception("fri_app_command_failed")
            cmd = None
            self._invalid("application raised")
        if cmd is None:
            self.stats.held += 1
            return fallback
        if type(cmd) is tuple:
            joints = _plain7(cmd)    # the common case (7 plain floats) checked without copying
            if joints is not None:
                return joints
        if isinstance(cmd, CartesianCommand):
            self._invalid("Cartesian command while the robot is in joint mode")
            return fallback
        try:
            joints = tuple(float(x) for x in cmd)
        except (TypeError, ValueError):
            self._invalid("joint command is not a sequence of numbers")
            return fallback
        if len(joints) != NUM_JOINTS or not all(math.isfinite(x) for x in joints):
            self._invalid(f"joint command must be {NUM_JOINTS} finite values")
            return fallback
        return joints

    def _cartesian_data(self, st: SessionState, state: LBRState) -> CommandData | None:
        ipo = state.msg.ipo_data
        md = state.msg.monitor_data
        strategy = (md.measured_redundancy_information.strategy
                    if md is not None and md.measured_redundancy_information is not None else RedundancyStrategy.E1)
        # the IPO mirror, only when it is a valid pose; else the last good mirror of this session
        mirror = None
        if ipo is not None and ipo.cartesian_pose is not None and ipo.redundancy_information is not None:
            mirror = valid_cartesian(CartesianCommand(tuple(ipo.cartesian_pose.element),
                                                      ipo.redundancy_information.value))
        if mirror is None:
            if ipo is not None and (ipo.cartesian_pose is not None or ipo.redundancy_information is not None):
                self._invalid("the controller's IPO Cartesian pose is not a complete, finite pose; not mirrored")
            mirror = self._cart_mirror
        else:
            self._cart_mirror = mirror
        cmd: CartesianCommand | None
        if st == _CMD_WAIT:
            cmd = mirror
        elif self._closing or self._refused is not None:
            cmd = self._hold_cartesian or mirror
            self.stats.held += int(not self._closing)
        else:
            fallback = self._hold_cartesian or mirror
            try:
                got = self.app.command(state)
            except Exception:
                log.exception("fri_app_command_failed")
                got = fallback
                self._invalid("application raised")
            if got is None:
                self.stats.held += 1
                cmd = fallback
            else:
                good = valid_cartesian(got) if isinstance(got, CartesianCommand) else None
                if good is None:
                    self._invalid("Cartesian command must be 7 finite values with a unit quaternion "
                                  "(robot is in CARTESIAN_POSE mode)")
                    cmd = fallback
                else:
                    cmd = good
            if cmd is not None:
                self._hold_cartesian = cmd
        if cmd is None:
            return None   # nothing valid to mirror yet: a header-only reply, never a made-up pose
        red = cmd.redundancy_rad if cmd.redundancy_rad is not None else (mirror.redundancy_rad if mirror else None)
        if red is None:
            return None
        return CommandData(
            cartesian_pose=QuaternionTransformation("", cmd.pose),
            redundancy_information=RedundancyInformation(strategy, red),
        )

    def _invalid(self, why: str) -> None:
        self.stats.invalid_commands += 1
        if not self._invalid_reported:   # counted every cycle, reported once per commanding session
            self._invalid_reported = True
            self._fault("fri_command_invalid", {"why": why})

    # -- watchdog ----------------------------------------------------------------------------
    async def _watch(self) -> None:
        tick = max(0.001, self.config.timeout_s / 4.0)
        while True:
            await self.clock.sleep(tick)
            t = self._t_last_rx
            if t is None or self._timed_out or self.session_state == SessionState.IDLE:
                continue
            silence = self.clock.now() - t
            if silence > self.config.timeout_s:
                self._timed_out = True
                self.stats.timeouts += 1
                self._fault("fri_timeout", {"silence_s": round(silence, 4), "state": self.session_state.name})

    # -- numbers -----------------------------------------------------------------------------
    def latency_summary_ms(self) -> dict[str, float]:
        """Receive -> send latency of the replies (ms): p50, p99, max over the ring buffer."""
        if not self.latencies_s:
            return {"p50": 0.0, "p99": 0.0, "max": 0.0, "n": 0}
        a = np.fromiter(self.latencies_s, dtype=float) * 1000.0
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
                "max": float(a.max()), "n": int(a.size)}

    def stats_dict(self) -> dict[str, Any]:
        s = self.stats
        return {
            "datagrams": s.datagrams, "replies": s.replies, "ignored": s.ignored, "dropped": s.dropped,
            "bad_id": s.bad_id, "decode_errors": s.decode_errors, "period_mismatches": s.period_mismatches,
            "refused": self._refused is not None, "gated": s.gated, "missed": s.missed, "late": s.late, "held": s.held,
            "invalid_commands": s.invalid_commands, "encode_errors": s.encode_errors,
            "timeouts": s.timeouts, "state_changes": s.state_changes,
            "session_state": self.session_state.name, "quality": self.quality.name,
            "reply_latency_ms": self.latency_summary_ms(),
        }


_new_command_data = fast_constructor(CommandData)
_new_header = fast_constructor(Header)
_new_command_message = fast_constructor(CommandMessage)


def _joint_data(joints: tuple[float, ...], mode: ClientCommandMode | None) -> CommandData:
    """The joint command, with the zero torque (TORQUE) or zero wrench (WRENCH) the controller's
    consistency checks want in every commanding step (the fast constructor: ~1.5 us less a reply)."""
    if mode == _TORQUE:
        return _new_command_data(joints, None, _ZERO7, (), (), None, None)
    if mode == _WRENCH:
        return _new_command_data(joints, _ZERO6, None, (), (), None, None)
    return _new_command_data(joints, None, None, (), (), None, None)


def _joint_counts_ok(msg: MonitoringMessage) -> bool:
    md = msg.monitor_data
    if md is not None:
        for jv in (md.measured_joint_position, md.measured_torque, md.commanded_joint_position,
                   md.commanded_torque, md.external_torque):
            if jv is not None and len(jv) != NUM_JOINTS:
                return False
    ipo = msg.ipo_data
    if ipo is not None and ipo.joint_position is not None and len(ipo.joint_position) != NUM_JOINTS:
        return False
    return True


def bind_error_reason(host: str, port: int, exc: OSError) -> str:
    """The system's words for a failed UDP bind (e.g. "Address already in use"). uvloop and
    asyncio wrap the errno in their own text, sometimes dropping it, so when no errno is found
    on the exception chain one plain bind of the same address asks the kernel again."""
    import os
    import socket

    e: BaseException | None = exc
    while e is not None:
        if isinstance(e, OSError) and e.errno:
            return os.strerror(e.errno)
        e = e.__cause__ or e.__context__
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        probe.bind((host, port))
    except OSError as again:
        return os.strerror(again.errno) if again.errno else str(again)
    finally:
        probe.close()
    return exc.strerror or str(exc)


async def _resolve(host: str) -> str:
    """The IPv4 address datagrams from ``host`` will carry (a name is resolved once)."""
    import socket

    try:
        socket.inet_aton(host)
        return host
    except OSError:
        pass
    infos = await asyncio.get_running_loop().getaddrinfo(host, None, family=socket.AF_INET, type=socket.SOCK_DGRAM)
    return infos[0][4][0]


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, client: FRIClient) -> None:
        self.client = client

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.client.datagram_received(data, addr)

    def error_received(self, exc: Exception) -> None:  # e.g. ICMP port unreachable on loopback
        log.debug("fri_socket_error", error=repr(exc))


def valid_cartesian(cmd: CartesianCommand) -> CartesianCommand | None:
    """``cmd`` with plain floats when it is a complete, finite pose (7 elements, unit quaternion
    within 1e-3, translation within :data:`MAX_POSE_MM`, finite redundancy), else None."""
    try:
        pose = tuple(float(x) for x in cmd.pose)
        red = None if cmd.redundancy_rad is None else float(cmd.redundancy_rad)
    except (TypeError, ValueError):
        return None
    if len(pose) != 7 or not all(math.isfinite(x) for x in pose) or (red is not None and not math.isfinite(red)):
        return None
    tx, ty, tz, qw, qx, qy, qz = pose
    if abs(math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz) - 1.0) > _QUAT_TOL:
        return None
    if tx * tx + ty * ty + tz * tz > MAX_POSE_MM * MAX_POSE_MM:
        return None
    return CartesianCommand(pose, red)


def _plain7(q: tuple) -> tuple | None:
    """``q`` when it is a tuple of exactly 7 finite plain floats, else None (then the caller
    checks it the slow way). x - x is 0.0 for a finite float and NaN for NaN and +-inf."""
    if len(q) != NUM_JOINTS:
        return None
    a, b, c, d, e, f, g = q
    if (type(a) is float and type(b) is float and type(c) is float and type(d) is float and type(e) is float
            and type(f) is float and type(g) is float
            and (a - a) + (b - b) + (c - c) + (d - d) + (e - e) + (f - f) + (g - g) == 0.0):
        return q
    return None


def _finite_or_none(q):
    """``q`` when it is 7 finite numbers, else None: a mirror source must never carry NaN."""
    if q is None:
        return None
    if type(q) is tuple and _plain7(q) is not None:
        return q
    try:
        vals = tuple(float(x) for x in q)
    except (TypeError, ValueError):
        return None
    return vals if len(vals) == NUM_JOINTS and all(math.isfinite(x) for x in vals) else None
