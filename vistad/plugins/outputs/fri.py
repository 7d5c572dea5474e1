"""``fri`` output: moves the magnet with a KUKA LBR Med 7 R800 over FRI (SDK 1.15 or 2.7 wire).

Frames (millimetres; see :mod:`vistad.types`): **twin** (commands arrive in it), **base** (the
robot's ``lbr_link_0``), **flange** (``lbr_link_ee``), **magnet** (the magnet centre; its +z is
the motor's spin axis). ``flange_to_magnet`` is ``T_flange_magnet``. The twin is placed by
``anchor``:

* ``"base"``: ``base_from_twin`` is ``T_base_twin`` itself;
* ``"connection"``: ``base_from_twin`` is the twin relative to the magnet pose measured at the
  first datagram, ``T_base_twin = T_base_magnet(q0) @ T_magnet0_twin``. The start
  configuration q0 is also the rest posture the IK's nullspace pulls toward.

Each :class:`~vistad.types.MagnetCommand` becomes a target magnet pose in base: the position is
transformed; the orientation is the MINIMAL rotation from the current target orientation that
aligns tool +z with the spin axis, so the magnet never twists needlessly about its own axis.
With ``allow_axis_flip`` the tool may align with MINUS the spin axis when that is the smaller
turn; the motor must then spin the other way. That sign is :attr:`FriOutput.spin_sign` (+1 or
-1, also in :meth:`stats` as ``spin_sign``), and :class:`~vistad.types.ArmTelemetry` always
carries the PHYSICAL spin axis (tool +z from the measured joints), so a rotor applies
``sign = command.motor_sign * spin_sign``, equivalently
``command.motor_sign * sign(dot(telemetry.magnet_spin_axis, command.spin_axis))``.
Targets that move less than ``deadband_mm`` and ``deadband_deg`` are ignored (the arm's
repeatability is 0.1 mm).

Planning, off the reply path (issue #11). The 1 kHz reply must not run the interpolator or the
IK, so a motion is planned in KNOTS ``plan_step_ms`` apart (rounded to whole command periods)
by a planner task that stays ``plan_ahead_ms`` ahead of playback, one knot per task step so a
datagram never waits behind more than one IK:

* each knot steps the Cartesian interpolator (lerp + slerp under v/a/omega/alpha limits) by
  the knot interval and solves the joint IK for it (:func:`vistad.io.kinematics.ik_step`,
  seeded with the previous knot, nullspace toward q0) inside the box of the joint limits and
  ``|dq| <= v_max * knot_dt * joint_velocity_margin``, then checks both again;
* each reply only SAMPLES the plan: the joint-space line between two knots, one whole
  command period per cycle (plain floats, no numpy), checked against the limits and the
  per-cycle step ``v_max * dt * margin`` once more before it goes out. A straight line between
  two joint vectors inside the (convex) limit box stays inside, and its per-cycle step is the
  knot step over the cycles, so the sampled trajectory keeps both limits by construction;
* a new target or a hold rewinds the look-ahead to the knot playback is heading for (the
  interpolator's state is kept per knot) and re-plans from there, so it takes effect within
  one knot; a planner that fell behind plans the next knot inline (counted as
  ``plan_underruns``) rather than stopping the arm dead.

``command_mode = "joint"`` sends the sampled joints. ``command_mode = "cartesian"`` (2.7 only)
sends the flange pose (position lerped, quaternion nlerped between knots) as ``cartesianPose``
with the E1 redundancy (A3) of our own IK, so the joint limits and joint speeds of every
Cartesian target are verified through the IK exactly as in joint mode (the controller does its
own IK; its Sunrise application must use the flange as TCP).

With ``free_twist`` the IK tracks only the magnet centre's position and the spin-axis
direction (the magnet is axisymmetric about it) and may turn the magnet about its own axis,
through its centre, to stay clear of limits; also with the magnet mounted off the flange's
axis the magnet stays on its target. By default it tracks the full minimal-rotation orientation.

Every limit uses dt = the CONFIGURED ``send_period_ms`` x ``receive_multiplier``; a controller
that reports another period (or sends faster than it) is refused by the client (HOLD fault
``fri_period_mismatch``, no motion). An IK failure or a limit violation holds the last good
joint command and reports a HOLD fault; never a zero or NaN command. Leaving COMMANDING_ACTIVE,
quality below GOOD, or silence (``timeout_s``) is a HOLD fault from the client; the target is
discarded, and after the session comes back the arm holds (mirrors the IPO) until a NEW command
is submitted. ``hold(reason)`` brakes within the acceleration limits and stays.

Telemetry runs in its own task, not in the datagram handler: :class:`~vistad.types.ArmTelemetry`
on ``bus.ARM`` (the latest datagram, at most every ``telemetry_interval_ms``; the simulated
world's physics runs in its subscriber) and ``(command seq, t)`` on ``bus.WIRE`` with the time
the first datagram toward a new target left.

Real-time deployment: the ``[realtime]`` table (:mod:`vistad.rt`) is read by this output and
applied when it starts (memory lock, CPU pinning, SCHED_FIFO of the loop thread).
"""

from __future__ import annotations

import asyncio
import math
import socket
from collections import deque
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
import structlog

from vistad import bus as topics
from vistad import rt
from vistad.errors import ConfigError, InputError
from vistad.hookspecs import hookimpl
from vistad.io import kinematics
from vistad.io.fri.client import (
    CartesianCommand,
    ClientConfig,
    FRIApplication,
    FRIClient,
    LBRState,
    bind_error_reason,
)
from vistad.io.fri.messages import ConnectionQuality, SessionState
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose, min_rotation_aligning, pose_from_config
from vistad.types import ArmTelemetry, Fault, FaultLevel, FrameRecord, MagnetCommand, is_finite

log = structlog.get_logger(__name__)

_Z = np.array([0.0, 0.0, 1.0])
_LO = tuple(float(x) for x in kinematics.JOINT_LIMITS_RAD[:, 0])
_HI = tuple(float(x) for x in kinematics.JOINT_LIMITS_RAD[:, 1])


def _identity_table() -> dict[str, Any]:
    return {"position_mm": [0.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def _default_tool() -> dict[str, Any]:
    return {"position_mm": [0.0, 0.0, 80.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


@dataclass(slots=True)
class _Knot:
    """One planned point: joints (plain floats for playback, an array for the next IK seed),
    the flange pose (cartesian mode), the interpolator's state after it, and flags."""

    q: tuple[float, ...]
    q_arr: np.ndarray
    pose: tuple[float, ...] | None
    snap: tuple
    arrived: bool = False          # the interpolator is at its target and at rest after this knot
    wire_seq: int | None = None    # the first knot toward command ``wire_seq``


@dataclass(slots=True)
class _Segment:
    """Playback from the knot reached last to ``end``: ``n`` cycles of ``dq`` (and ``dpose``)."""

    end: _Knot
    q0: tuple[float, ...]
    dq: tuple[float, ...]
    pose0: tuple[float, ...] | None
    n: int
    i: int = 0


class FriOutput(FRIApplication):
    """The arm output over FRI (see the module docstring for frames, planning and safety)."""

    name = "fri"
    kind = "output"
    controls_arm = True
    settings_sections: ClassVar[dict[str, type]] = {"realtime": rt.RealtimeOptions}

    @dataclass(frozen=True)
    class Options:
        version: str = field(default="2.7", metadata={"choices": ("1.15", "2.7"), "help": "FRI client SDK wire version"})
        controller_host: str = field(default="172.31.1.147", metadata={"help": "robot controller (KONI) address; only its datagrams are accepted"})
        controller_port: int = field(default=30200, metadata={"min": 0, "max": 65535, "help": "controller source port; 0 = any port from controller_host"})
        local_host: str = field(default="0.0.0.0", metadata={"help": "address to bind"})
        local_port: int = field(default=30200, metadata={"min": 0, "max": 65535, "help": "FRI port to bind (30200-30209 on a real robot)"})
        send_period_ms: int = field(default=10, metadata={"choices": (1, 2, 5, 10), "help": "the robot application's FRI send period; a controller reporting another is refused (HOLD)"})
        receive_multiplier: int = field(default=1, metadata={"min": 1, "max": 100, "help": "the robot application's receive multiplier (a command every N datagrams)"})
        command_mode: str = field(default="joint", metadata={"choices": ("joint", "cartesian"), "help": "joint: IK here; cartesian: 2.7 CARTESIAN_POSE, IK on the controller (and verified here)"})
        base_from_twin: dict = field(default_factory=_identity_table, metadata={"help": "{position_mm, quaternion_wxyz | rpy_deg}: T_base_twin (anchor=base) or T_magnet0_twin (anchor=connection)"})
        cell: str | None = field(default=None, metadata={"path": True, "help": "CELL.json from `vistad cell calibrate` (anchor = base): its base_from_twin replaces the inline one"})
        flange_to_magnet: dict = field(default_factory=_default_tool, metadata={"help": "{position_mm, quaternion_wxyz | rpy_deg}: T_flange_magnet; magnet +z = spin axis"})
        anchor: str = field(default="connection", metadata={"choices": ("connection", "base"), "help": "how base_from_twin is read"})
        v_max_mm_s: float = field(default=50.0, metadata={"min": 0.1, "max": 250.0, "help": "magnet linear speed limit"})
        a_max_mm_s2: float = field(default=250.0, metadata={"min": 1.0, "help": "magnet linear acceleration limit"})
        w_max_deg_s: float = field(default=30.0, metadata={"min": 0.1, "max": 180.0, "help": "magnet angular speed limit"})
        alpha_max_deg_s2: float = field(default=150.0, metadata={"min": 1.0, "help": "magnet angular acceleration limit"})
        joint_velocity_margin: float = field(default=0.8, metadata={"min": 0.05, "max": 1.0, "help": "per-cycle joint step <= margin * v_max * dt"})
        deadband_mm: float = field(default=0.1, metadata={"min": 0.0, "help": "ignore target moves smaller than this (and deadband_deg)"})
        deadband_deg: float = field(default=0.1, metadata={"min": 0.0, "help": "ignore target turns smaller than this (and deadband_mm)"})
        allow_axis_flip: bool = field(default=True, metadata={"help": "align tool +z with -spin_axis when that turn is smaller (rotor sign flips)"})
        timeout_s: float = field(default=0.1, metadata={"min": 0.005, "help": "no datagram this long during a session = HOLD"})
        close_grace_s: float = field(default=2.0, metadata={"min": 0.0, "help": "on close, hold this long at most while the robot still commands"})
        plan_step_ms: float = field(default=10.0, metadata={"min": 1.0, "max": 50.0, "help": "knot spacing of the planned joint trajectory (rounded to whole command periods)"})
        plan_ahead_ms: float = field(default=30.0, metadata={"min": 0.0, "max": 500.0, "help": "how far the planner runs ahead of playback"})
        telemetry_interval_ms: float = field(default=4.0, metadata={"min": 0.0, "help": "arm telemetry at most this often (at least once per command period)"})
        ik_iterations: int = field(default=3, metadata={"min": 1, "max": 20, "help": "DLS iterations per knot"})
        track_tol_mm: float = field(default=1.0, metadata={"min": 0.001, "help": "IK residual above this = IK failure"})
        track_tol_deg: float = field(default=1.0, metadata={"min": 0.001, "help": "IK residual above this = IK failure"})
        nullspace_gain_per_s: float = field(default=0.5, metadata={"min": 0.0, "help": "pull of the redundancy toward the start configuration"})
        free_twist: bool = field(default=False, metadata={"help": "let the joint IK turn the magnet about its own spin axis (5-D task) to stay clear of joint limits"})

    def __init__(self, options: "FriOutput.Options", ctx) -> None:
        self.options = o = options
        self.ctx = ctx
        self._where = where = f"{ctx.config_path or 'config'}: [output.fri]"
        if o.command_mode == "cartesian" and o.version != "2.7":
            raise InputError(f"{where} command_mode = 'cartesian': needs version '2.7' (1.x has no Cartesian pose command)")
        T_fm = pose_from_config(o.flange_to_magnet, f"{where} flange_to_magnet")
        self._M_flange_magnet = np.array(T_fm.matrix)
        self._M_magnet_flange = np.array(T_fm.inverse().matrix)
        if o.cell:
            if o.anchor != "base":
                raise InputError(f"{where} cell = {o.cell!r}: a cell calibration is T_base_twin; expected anchor = \"base\" (anchor = {o.anchor!r})")
            from vistad.cell import load_cell

            self._T_cfg_twin = pose_from_config(load_cell(ctx.resolve_path(o.cell)).base_from_twin_table, f"{where} cell {o.cell}: base_from_twin")
        else:
            self._T_cfg_twin = pose_from_config(o.base_from_twin, f"{where} base_from_twin")
        self._M_base_twin: np.ndarray | None = None
        self._M_twin_base: np.ndarray | None = None
        self._twin_base_f: tuple[float, ...] | None = None
        self._fm_t = tuple(self._M_flange_magnet[:3, 3].tolist())    # magnet centre in the flange (mm)
        self._fm_z = tuple(self._M_flange_magnet[:3, 2].tolist())    # spin axis in the flange
        if o.anchor == "base":
            self._set_base_from_twin(np.array(self._T_cfg_twin.matrix))
        self.client = FRIClient(
            ClientConfig(version=o.version, local_host=o.local_host, local_port=o.local_port,
                         controller_host=o.controller_host, controller_port=o.controller_port or None,
                         timeout_s=o.timeout_s, close_grace_s=o.close_grace_s,
                         send_period_ms=o.send_period_ms, receive_multiplier=o.receive_multiplier),
            ctx.clock, app=self, on_fault=self._on_client_fault)
        self._interp = PoseInterpolator(o.v_max_mm_s, o.a_max_mm_s2, o.w_max_deg_s, o.alpha_max_deg_s2,
                                        o.deadband_mm, o.deadband_deg)
        # every limit's dt: the CONFIGURED period x multiplier, never the datagram's claim
        self.dt_s = o.send_period_ms * 0.001 * o.receive_multiplier
        self._cycles_per_knot = max(1, round(o.plan_step_ms * 0.001 / self.dt_s))
        self.knot_dt_s = self._cycles_per_knot * self.dt_s
        self._ahead_knots = max(1, math.ceil(o.plan_ahead_ms * 0.001 / self.knot_dt_s - 1e-9))
        vstep = kinematics.JOINT_VMAX_RAD_S * o.joint_velocity_margin
        self._vstep_knot = vstep * self.knot_dt_s
        self._vstep_knot_f = tuple(float(x) * (1.0 + 1e-9) for x in self._vstep_knot)
        self._vstep_cycle = tuple(float(x) * self.dt_s * (1.0 + 1e-9) for x in vstep)
        self._tel_interval_s = max(o.telemetry_interval_ms * 0.001, 0.0)
        # the spin axis in the flange frame: the one rotation the IK may leave free
        self._free_axis = tuple((self._M_flange_magnet[:3, :3] @ _Z).tolist()) if o.free_twist else None
        # ... turning about the axis through the MAGNET centre: the IK tracks the magnet's position
        # (an off-axis mount would otherwise swing the magnet off its target with the twist)
        self._tool_point = tuple(self._M_flange_magnet[:3, 3].tolist()) if o.free_twist else None
        self._cartesian = o.command_mode == "cartesian"
        self._session = False          # a planning session is running (COMMANDING_ACTIVE)
        self._q_sent: tuple[float, ...] | None = None     # the last joint command handed to the client
        self._pose_sent: tuple[float, ...] | None = None  # cartesian mode: the last pose handed over
        self._q_plan: np.ndarray | None = None            # the planner's last knot (the IK seed)
        self._q_rest: np.ndarray | None = None
        self._knots: deque[_Knot] = deque()
        self._seg: _Segment | None = None
        self._last_knot: _Knot | None = None   # where playback stands or is heading (rewind point)
        self._has_target = False
        self._plan_done = True     # the interpolator reached its target: nothing more to plan
        self._held = False  # a hold stopped the arm short of its target (a resume re-aims it)
        self._moving = False
        self._wire_next: int | None = None     # command seq for the next planned knot
        self._wire_out: tuple[int, float] | None = None   # (seq, t) to publish on bus.WIRE
        self._tel_state: LBRState | None = None
        self._plan_wake: asyncio.Event | None = None
        self._tel_wake: asyncio.Event | None = None
        self._tasks: list[asyncio.Task] = []
        self.spin_sign = 1
        self.last_command: MagnetCommand | None = None
        self.realtime_applied: list[str] = []
        self.counts = {"commands": 0, "deadbanded": 0, "rejected": 0, "rejected_not_ready": 0, "holds": 0,
                       "ik_failures": 0, "limit_violations": 0, "axis_flips": 0, "movements_completed": 0,
                       "faults": 0, "cycles_commanded": 0, "knots_planned": 0, "plan_underruns": 0}

    # -- Output protocol ---------------------------------------------------------------------
    async def start(self) -> None:
        o = self.options
        self.realtime_applied = rt.apply(self.ctx.settings.get("realtime"), f"{self.ctx.config_path or 'config'}: [realtime]")
        try:
            await self.client.start()
        except socket.gaierror as e:   # (an OSError too: first)
            raise ConfigError(f"{self.ctx.config_path or 'config'}: output.fri.controller_host = {o.controller_host!r}: "
                              f"cannot resolve it ({e.strerror or e}); expected an IPv4 address or a resolvable name") from None
        except OSError as e:
            raise ConfigError(
                f"{self.ctx.config_path or 'config'}: output.fri.local_port = {o.local_port}: cannot bind UDP "
                f"{o.local_host}:{o.local_port} ({bind_error_reason(o.local_host, o.local_port, e)}); another FRI client (or vistad) holds it, "
                f"or the address is not this PC's: pick a free port or stop the other process") from None
        self._plan_wake = asyncio.Event()
        self._tel_wake = asyncio.Event()
        loop = asyncio.get_running_loop()
        self._tasks = [loop.create_task(self._plan_loop(), name="fri-planner"),
                       loop.create_task(self._telemetry_loop(), name="fri-telemetry")]

    def submit(self, command: MagnetCommand) -> None:
        """Aim the magnet at ``command`` (twin frame). Ignored unless commanding (never queued)."""
        self.last_command = command
        # ``arm_move`` False means "same pose as before": keep the current target. But after a HOLD
        # the interpolator stopped short of it (holding), and a resume at the same milestone must
        # re-aim the arm there. A non-move never starts a motion in a session without a target.
        if not command.arm_move and not (self.ready() and self._held):
            return
        if not self.ready() or not self._session or self._M_base_twin is None:
            self.counts["rejected_not_ready"] += 1
            log.warning("fri_command_not_ready", seq=command.seq, state=self.client.session_state.name)
            return
        axis = np.asarray(command.spin_axis, dtype=float)
        if not is_finite(command.position_mm, axis) or axis.shape != (3,) or np.linalg.norm(axis) < 1e-9:
            self.counts["rejected"] += 1
            log.error("fri_command_rejected", seq=command.seq, reason="not finite or zero axis")
            return
        R_bt = self._M_base_twin[:3, :3]
        p_base = R_bt @ np.asarray(command.position_mm, dtype=float) + self._M_base_twin[:3, 3]
        a_base = R_bt @ (axis / np.linalg.norm(axis))
        current = self._interp.target.rotation
        R_new, flipped = min_rotation_aligning(current, _Z, a_base, allow_flip=self.options.allow_axis_flip)
        # the sign changes even when the pose is deadbanded (an axis reversed by the command)
        self.spin_sign = -1 if flipped else 1
        self.counts["axis_flips"] += int(flipped)
        if not self._interp.set_target(Pose(p_base, R_new)):
            self.counts["deadbanded"] += 1
            return
        self._rewind()
        self.counts["commands"] += 1
        self._has_target = True
        self._plan_done = False
        self._held = False
        self._moving = True
        self._wire_next = command.seq
        self._plan_first()
        log.info("fri_target", seq=command.seq, position_base_mm=[round(float(x), 2) for x in p_base],
                 spin_sign=self.spin_sign)

    def record(self, record: FrameRecord) -> None:
        return None

    def hold(self, reason: str) -> None:
        """Brake to a stop within the acceleration limits: no further motion until a new command."""
        self.counts["holds"] += 1
        if self._session and self._has_target:
            # brake within the acceleration limit (motion is never jumped), re-planned from the knot
            # playback is heading for; link loss and IK failures stop at once in _stop_here
            self._rewind()
            self._interp.hold(immediate=False)
            self._plan_done = False
            self._plan_first()
        self._held = True
        self._moving = False
        self._wire_next = None
        log.info("fri_hold", reason=reason)

    def ready(self) -> bool:
        c = self.client
        return (c.session_state == SessionState.COMMANDING_ACTIVE and c.quality >= ConnectionQuality.GOOD
                and not c.closing and not c.timed_out and not c.refused)

    def stats(self) -> dict[str, Any]:
        c = self.client.stats_dict()
        return {
            "cycles": c["datagrams"], "replies": c["replies"], "late": c["late"], "missed": c["missed"],
            "dropped": c["dropped"], "decode_errors": c["decode_errors"], "ignored": c["ignored"],
            "timeouts": c["timeouts"], "period_mismatches": c["period_mismatches"],
            "reply_latency_ms": c["reply_latency_ms"], "session_state": c["session_state"],
            "quality": c["quality"], "spin_sign": self.spin_sign, **self.counts,
        }

    async def close(self) -> None:
        await self.client.close()
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            try:
                await t
            except asyncio.CancelledError:
                pass
            except Exception:   # a task that died must not keep the rest of the shutdown from running
                log.exception("fri_task_failed", task=t.get_name())
        self._tasks = []

    # -- FRI application (called synchronously inside datagram_received: plain floats only) ---
    def on_state_change(self, old: SessionState, new: SessionState, state: LBRState) -> None:
        self._ensure_anchor(state)
        if new == SessionState.COMMANDING_ACTIVE:
            self._start_session(state)
        elif old == SessionState.COMMANDING_ACTIVE:
            self._end_session()

    def command(self, state: LBRState) -> Any:
        """One reply: the next sample of the planned trajectory, or None (hold)."""
        if not self._session or self._q_sent is None:
            return None
        self.counts["cycles_commanded"] += 1
        seg = self._seg
        if seg is None:
            if not self._knots:
                if self._plan_done or not self._has_target:
                    return None       # at rest: the client repeats the last command
                self.counts["plan_underruns"] += 1
                if not self._plan_guarded() or not self._knots:
                    return None
            seg = self._seg = self._segment(self._knots.popleft())
            if seg.end.wire_seq is not None:
                self._wire_out = (seg.end.wire_seq, self.ctx.clock.now())
            self._wake_planner()
        i = seg.i = seg.i + 1
        q = tuple([a + d * i for a, d in zip(seg.q0, seg.dq)]) if i < seg.n else seg.end.q
        # belt and braces: never send a sample the controller would stop for
        for j, (x, p, lo, hi, vs) in enumerate(zip(q, self._q_sent, _LO, _HI, self._vstep_cycle)):
            if not (lo <= x <= hi) or abs(x - p) > vs:   # (a NaN fails lo <= x too)
                self.counts["limit_violations"] += 1
                self._stop_here("joint_limit", {"q_rad": [round(v, 5) for v in q], "joint": f"A{j + 1}"})
                return None
        self._q_sent = q
        out: Any = q
        if self._cartesian:
            end = seg.end.pose
            if i < seg.n:
                p0 = seg.pose0
                f = i / seg.n
                pose = [a + (b - a) * f for a, b in zip(p0, end)]
                n = math.sqrt(pose[3] * pose[3] + pose[4] * pose[4] + pose[5] * pose[5] + pose[6] * pose[6])
                pose[3] /= n
                pose[4] /= n
                pose[5] /= n
                pose[6] /= n
                pose_t = tuple(pose)
            else:
                pose_t = end
            self._pose_sent = pose_t
            out = CartesianCommand(pose_t, q[2])   # E1 redundancy = A3 of our verified IK
        if i >= seg.n:
            self._seg = None
            if seg.end.arrived and self._moving:
                self._moving = False
                self.counts["movements_completed"] += 1
        return out

    def on_cycle(self, state: LBRState, reply) -> None:
        self._tel_state = state
        wake = self._tel_wake
        if wake is not None:
            wake.set()
        else:  # not started through start() (unit use): publish inline
            self._publish_telemetry()

    # -- the planner (a task, one knot per step) -----------------------------------------------
    def _wake_planner(self) -> None:
        if self._plan_wake is not None:
            self._plan_wake.set()

    def _plan_first(self) -> None:
        """After a rewind: the first knot now (we are in the caller's task, not on the reply path),
        so that the next datagram, which may come before the planner task runs, finds it."""
        if self._plan_needed():
            self._plan_guarded()
        self._wake_planner()

    def _plan_needed(self) -> bool:
        if not self._session or self._plan_done or not self._has_target or self._q_plan is None:
            return False
        return len(self._knots) < self._ahead_knots

    async def _plan_loop(self) -> None:
        wake = self._plan_wake
        assert wake is not None
        while True:
            if self._plan_needed():
                self._plan_guarded()
                await asyncio.sleep(0)   # let datagrams in between two knots
                continue
            wake.clear()
            await wake.wait()

    def _plan_guarded(self) -> bool:
        """:meth:`_plan_one`, with an exception (a bug, a numerical error) a HOLD like an IK failure:
        it must neither kill the planner task silently (playback would then plan every knot on
        the reply path, with no fault) nor escape into the reply."""
        try:
            return self._plan_one()
        except Exception as e:
            log.exception("fri_plan_failed")
            self._stop_here("plan_failed", {"error": f"{type(e).__name__}: {e}"})
            return False

    def _plan_one(self) -> bool:
        """Plan the next knot; False (and a HOLD fault) when the IK or a limit refuses it."""
        assert self._q_plan is not None
        o = self.options
        dt = self.knot_dt_s
        self._interp.advance(dt)
        r = self._interp.matrix_rows()   # (the Pose's own matrix, without building the Pose)
        M_flange = np.array(((r[0], r[1], r[2], r[9]), (r[3], r[4], r[5], r[10]), (r[6], r[7], r[8], r[11]),
                             (0.0, 0.0, 0.0, 1.0))) @ self._M_magnet_flange
        step = kinematics.ik_step(M_flange, self._q_plan, self._q_rest, dt, o.joint_velocity_margin,
                                  iterations=o.ik_iterations, track_tol_mm=o.track_tol_mm,
                                  track_tol_deg=o.track_tol_deg, nullspace_gain_per_s=o.nullspace_gain_per_s,
                                  free_axis=self._free_axis, tool_point_mm=self._tool_point)
        if not step.ok:
            self.counts["ik_failures"] += 1
            self._stop_here("ik_failed", {"residual_mm": round(float(step.residual_mm), 4),
                                          "residual_deg": round(float(step.residual_deg), 4)})
            return False
        q = np.asarray(step.q_next, dtype=float)
        ql = q.tolist() if q.shape == (kinematics.N_JOINTS,) else []
        # the joint limits and the per-knot speed, in plain floats (a NaN fails lo <= x)
        ok = len(ql) == kinematics.N_JOINTS
        for x, p, lo, hi, vs in zip(ql, self._q_plan.tolist(), _LO, _HI, self._vstep_knot_f):
            if not (lo <= x <= hi) or abs(x - p) > vs:
                ok = False
                break
        if not ok:
            self.counts["limit_violations"] += 1
            self._stop_here("joint_limit", {"q_rad": [round(float(x), 5) for x in q.ravel()]})
            return False
        pose_el = None
        if self._cartesian:
            # the flange pose of the VERIFIED joints (with free_twist the twist is the IK's own, not
            # the target's), so the controller's IK lands on the joints checked here
            pose_el = _pose_elements(kinematics.fk(q))
            prev = self._knots[-1].pose if self._knots else (self._last_knot.pose if self._last_knot else None)
            if prev is not None and sum(a * b for a, b in zip(prev[3:], pose_el[3:])) < 0.0:
                pose_el = pose_el[:3] + tuple(-x for x in pose_el[3:])   # same hemisphere: nlerp stays short
        knot = _Knot(tuple(ql), q, pose_el, self._interp.snapshot(), self._interp.at_target,
                     self._wire_next)
        self._wire_next = None
        self._q_plan = q
        self._knots.append(knot)
        self.counts["knots_planned"] += 1
        if knot.arrived:
            self._plan_done = True
        return True

    def _segment(self, end: _Knot) -> _Segment:
        n = self._cycles_per_knot
        q0 = self._q_sent
        assert q0 is not None
        dq = tuple((b - a) / n for a, b in zip(q0, end.q))
        self._last_knot = end
        return _Segment(end, q0, dq, self._pose_sent, n)

    def _rewind(self) -> None:
        """Drop the look-ahead: re-plan from the knot playback is heading for (or stands at)."""
        if not self._session or self._last_knot is None:
            return
        self._knots.clear()
        k = self._last_knot
        self._interp.restore(k.snap)
        self._q_plan = k.q_arr

    # -- telemetry (a task: off the reply path) --------------------------------------------------
    async def _telemetry_loop(self) -> None:
        wake = self._tel_wake
        assert wake is not None
        while True:
            await wake.wait()
            wake.clear()
            self._publish_telemetry()
            if self._tel_interval_s > self.dt_s:
                await self.ctx.clock.sleep(self._tel_interval_s)

    def _publish_telemetry(self) -> None:
        if self._wire_out is not None:
            self.ctx.bus.publish(topics.WIRE, self._wire_out)
            self._wire_out = None
        state = self._tel_state
        if state is None:
            return
        self._ensure_anchor(state)
        q = state.measured_joint_position
        if q is None:
            return
        pos = axis = None
        tb = self._twin_base_f
        if tb is not None:
            # the magnet centre and spin axis in the twin, in plain floats (no 4x4 products)
            F = kinematics.fk_f(q)
            tx, ty, tz = self._fm_t
            zx, zy, zz = self._fm_z
            mx = F[0] * tx + F[3] * ty + F[6] * tz + F[9]
            my = F[1] * tx + F[4] * ty + F[7] * tz + F[10]
            mz = F[2] * tx + F[5] * ty + F[8] * tz + F[11]
            ax = F[0] * zx + F[3] * zy + F[6] * zz
            ay = F[1] * zx + F[4] * zy + F[7] * zz
            az = F[2] * zx + F[5] * zy + F[8] * zz
            r00, r01, r02, r10, r11, r12, r20, r21, r22, t0, t1, t2 = tb
            pos = (r00 * mx + r01 * my + r02 * mz + t0, r10 * mx + r11 * my + r12 * mz + t1,
                   r20 * mx + r21 * my + r22 * mz + t2)
            axis = (r00 * ax + r01 * ay + r02 * az, r10 * ax + r11 * ay + r12 * az, r20 * ax + r21 * ay + r22 * az)
        self.ctx.bus.publish(topics.ARM, ArmTelemetry(
            t=state.t_received, measured_joints_rad=tuple(q), commanded_joints_rad=self.client.last_command_joints,
            session_state=state.session_state.name, quality=state.quality.name,
            magnet_position_mm=pos, magnet_spin_axis=axis, moving=self._moving))

    # -- internals -----------------------------------------------------------------------------
    def _ensure_anchor(self, state: LBRState) -> None:
        if self._q_rest is not None:
            return
        q = state.measured_joint_position
        if q is None or not is_finite(q):
            return
        q0 = np.asarray(q, dtype=float)
        # one anchor per controller for the process: a config reload must not move the twin frame
        key = f"fri.anchor:{self.options.controller_host}:{self.options.controller_port}:{self.options.anchor}"
        kept = self.ctx.shared.get(key)
        if kept is not None:
            q0, M = kept
            self._q_rest = np.asarray(q0, dtype=float)
            if self.options.anchor == "connection":
                self._set_base_from_twin(np.asarray(M, dtype=float))
            log.info("fri_anchor_kept", anchor=self.options.anchor)
            return
        self._q_rest = q0
        if self.options.anchor == "connection":
            M_base_magnet0 = kinematics.fk(q0) @ self._M_flange_magnet
            self._set_base_from_twin(M_base_magnet0 @ np.array(self._T_cfg_twin.matrix))
        self.ctx.shared[key] = (q0.copy(), None if self._M_base_twin is None else np.array(self._M_base_twin))
        log.info("fri_anchored", anchor=self.options.anchor, q0_deg=[round(math.degrees(x), 3) for x in q0])

    def _set_base_from_twin(self, M: np.ndarray) -> None:
        self._M_base_twin = M
        self._M_twin_base = np.linalg.inv(M)
        # T_twin_base as 12 floats (rotation row-major, translation) for the telemetry task
        self._twin_base_f = tuple(self._M_twin_base[:3, :3].ravel().tolist()) + tuple(self._M_twin_base[:3, 3].tolist())

    def _start_session(self, state: LBRState) -> None:
        ipo = state.ipo_joint_position
        if ipo is None or not is_finite(ipo):
            self._session = False
            return
        q = np.asarray(ipo, dtype=float)
        M_flange = kinematics.fk(q)
        if self._cartesian:
            cart = state.ipo_cartesian_pose
            if cart is not None and len(cart) == 7 and is_finite(cart):
                M_flange = _matrix_from_elements(cart)
        self._interp.reset(Pose.from_matrix(M_flange @ self._M_flange_magnet))
        self._q_sent = tuple(float(x) for x in q)
        self._pose_sent = _pose_elements(M_flange) if self._cartesian else None
        self._q_plan = q
        self._knots.clear()
        self._seg = None
        self._last_knot = _Knot(self._q_sent, q, self._pose_sent, self._interp.snapshot(), True)
        self._has_target = False      # a new session never moves on its own
        self._plan_done = True
        self._moving = False
        self._wire_next = None
        self._session = True

    def _end_session(self) -> None:
        self._session = False
        self._has_target = False
        self._plan_done = True
        self._moving = False
        self._wire_next = None
        self._knots.clear()
        self._seg = None
        self._last_knot = None
        self._q_sent = None
        self._q_plan = None

    def _stop_here(self, reason: str, detail: dict[str, Any]) -> None:
        """Hold the last command sent: drop the plan, put the interpolator at rest on that pose."""
        self._halt()
        self._report(reason, detail)

    def _halt(self) -> None:
        self._knots.clear()
        self._seg = None
        if self._session and self._q_sent is not None:
            q = np.asarray(self._q_sent, dtype=float)
            M_flange = kinematics.fk(q)
            if self._cartesian and self._pose_sent is not None:
                M_flange = _matrix_from_elements(self._pose_sent)
            self._interp.reset(Pose.from_matrix(M_flange @ self._M_flange_magnet))
            self._q_plan = q
            self._last_knot = _Knot(self._q_sent, q, self._pose_sent, self._interp.snapshot(), True)
        self._has_target = False
        self._plan_done = True
        self._held = True
        self._moving = False
        self._wire_next = None

    def _on_client_fault(self, reason: str, detail: dict[str, Any]) -> None:
        self._halt()
        self._report(reason, detail)

    def _report(self, reason: str, detail: dict[str, Any]) -> None:
        self.counts["faults"] += 1
        log.warning("fri_output_fault", reason=reason, **detail)
        self.ctx.report_fault(Fault("fri", reason, FaultLevel.HOLD, self.ctx.clock.now(), {**detail, "auto_clear": False}))


def _pose_elements(M: np.ndarray) -> tuple[float, ...]:
    """(tx, ty, tz mm, qw, qx, qy, qz) of a 4x4 pose."""
    q = Pose.from_matrix(M).quaternion_wxyz
    return (float(M[0, 3]), float(M[1, 3]), float(M[2, 3]), *(float(x) for x in q))


def _matrix_from_elements(e) -> np.ndarray:
    return np.array(Pose.from_quaternion_wxyz(e[:3], e[3:]).matrix)


@hookimpl
def vistad_register_outputs():
    return [FriOutput]


__all__ = ["FriOutput"]
