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

Every FRI cycle in COMMANDING_ACTIVE (inside the datagram handler, no await): the Cartesian
interpolator (lerp + slerp under v/a/omega/alpha limits) steps by the command period, then

* ``command_mode = "joint"``: damped-least-squares IK (:func:`vistad.io.kinematics.ik_step`,
  seeded with the last command, nullspace toward q0) inside the box of the joint limits and
  ``|dq| <= v_max * dt * joint_velocity_margin``; both are checked again before sending.
  With ``free_twist`` the IK tracks only the position and the spin-axis direction (the magnet
  is axisymmetric about it) and may turn the magnet about its axis to stay clear of limits;
  by default it tracks the full minimal-rotation orientation;
* ``command_mode = "cartesian"`` (2.7 only): the flange pose goes out as ``cartesianPose`` and
  the controller does the IK (its Sunrise application must use the flange as TCP).

An IK failure or a limit violation holds the last good joint command and reports a HOLD fault;
never a zero or NaN command. Leaving COMMANDING_ACTIVE, quality below GOOD, or silence
(``timeout_s``) is a HOLD fault from the client; the target is discarded, and after the
session comes back the arm holds (mirrors the IPO) until a NEW command is submitted.
``hold(reason)`` freezes the target at the current commanded pose.

Publishes :class:`~vistad.types.ArmTelemetry` on ``bus.ARM`` every cycle and
``(command seq, t)`` on ``bus.WIRE`` when the first datagram toward a new target leaves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from vistad import bus as topics
from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.io import kinematics
from vistad.io.fri.client import CartesianCommand, ClientConfig, FRIApplication, FRIClient, LBRState
from vistad.io.fri.messages import ConnectionQuality, SessionState
from vistad.io.motion import PoseInterpolator
from vistad.io.transforms import Pose, min_rotation_aligning, pose_from_config
from vistad.types import ArmTelemetry, Fault, FaultLevel, FrameRecord, MagnetCommand, is_finite

log = structlog.get_logger(__name__)

_Z = np.array([0.0, 0.0, 1.0])


def _identity_table() -> dict[str, Any]:
    return {"position_mm": [0.0, 0.0, 0.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


def _default_tool() -> dict[str, Any]:
    return {"position_mm": [0.0, 0.0, 80.0], "quaternion_wxyz": [1.0, 0.0, 0.0, 0.0]}


class FriOutput(FRIApplication):
    """The arm output over FRI (see the module docstring for frames, sign rule and safety)."""

    name = "fri"
    kind = "output"
    controls_arm = True

    @dataclass(frozen=True)
    class Options:
        version: str = field(default="2.7", metadata={"choices": ("1.15", "2.7"), "help": "FRI client SDK wire version"})
        controller_host: str = field(default="172.31.1.147", metadata={"help": "robot controller (KONI) address; only its datagrams are accepted"})
        controller_port: int = field(default=30200, metadata={"min": 0, "max": 65535, "help": "controller source port; 0 = any port from controller_host"})
        local_host: str = field(default="0.0.0.0", metadata={"help": "address to bind"})
        local_port: int = field(default=30200, metadata={"min": 0, "max": 65535, "help": "FRI port to bind (30200-30209 on a real robot)"})
        command_mode: str = field(default="joint", metadata={"choices": ("joint", "cartesian"), "help": "joint: IK here; cartesian: 2.7 CARTESIAN_POSE, IK on the controller"})
        base_from_twin: dict = field(default_factory=_identity_table, metadata={"help": "{position_mm, quaternion_wxyz | rpy_deg}: T_base_twin (anchor=base) or T_magnet0_twin (anchor=connection)"})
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
        ik_iterations: int = field(default=3, metadata={"min": 1, "max": 20, "help": "DLS iterations per cycle"})
        track_tol_mm: float = field(default=1.0, metadata={"min": 0.001, "help": "IK residual above this = IK failure"})
        track_tol_deg: float = field(default=1.0, metadata={"min": 0.001, "help": "IK residual above this = IK failure"})
        nullspace_gain_per_s: float = field(default=0.5, metadata={"min": 0.0, "help": "pull of the redundancy toward the start configuration"})
        free_twist: bool = field(default=False, metadata={"help": "let the joint IK turn the magnet about its own spin axis (5-D task) to stay clear of joint limits"})

    def __init__(self, options: "FriOutput.Options", ctx) -> None:
        self.options = o = options
        self.ctx = ctx
        where = f"{ctx.config_path or 'config'}: [output.fri]"
        if o.command_mode == "cartesian" and o.version != "2.7":
            raise InputError(f"{where} command_mode = 'cartesian': needs version '2.7' (1.x has no Cartesian pose command)")
        T_fm = pose_from_config(o.flange_to_magnet, f"{where} flange_to_magnet")
        self._M_flange_magnet = np.array(T_fm.matrix)
        self._M_magnet_flange = np.array(T_fm.inverse().matrix)
        self._T_cfg_twin = pose_from_config(o.base_from_twin, f"{where} base_from_twin")
        self._M_base_twin: np.ndarray | None = None
        self._M_twin_base: np.ndarray | None = None
        if o.anchor == "base":
            self._set_base_from_twin(np.array(self._T_cfg_twin.matrix))
        self.client = FRIClient(
            ClientConfig(version=o.version, local_host=o.local_host, local_port=o.local_port,
                         controller_host=o.controller_host, controller_port=o.controller_port or None,
                         timeout_s=o.timeout_s, close_grace_s=o.close_grace_s),
            ctx.clock, app=self, on_fault=self._on_client_fault)
        self._interp = PoseInterpolator(o.v_max_mm_s, o.a_max_mm_s2, o.w_max_deg_s, o.alpha_max_deg_s2,
                                        o.deadband_mm, o.deadband_deg)
        self._vstep = kinematics.JOINT_VMAX_RAD_S * o.joint_velocity_margin   # rad/s, times dt per cycle
        # the spin axis in the flange frame: the one rotation the IK may leave free
        self._free_axis = self._M_flange_magnet[:3, :3] @ _Z if o.free_twist else None
        self._session = False          # an interpolator session is running (COMMANDING_ACTIVE)
        self._q_cmd: np.ndarray | None = None
        self._q_rest: np.ndarray | None = None
        self._has_target = False
        self._held = False  # a hold stopped the arm short of its target (a resume re-aims it)
        self._moving = False
        self._wire_pending: int | None = None
        self.spin_sign = 1
        self.last_command: MagnetCommand | None = None
        self.counts = {"commands": 0, "deadbanded": 0, "rejected": 0, "rejected_not_ready": 0, "holds": 0,
                       "ik_failures": 0, "limit_violations": 0, "axis_flips": 0, "movements_completed": 0,
                       "faults": 0, "cycles_commanded": 0}

    # -- Output protocol ---------------------------------------------------------------------
    async def start(self) -> None:
        await self.client.start()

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
        self.counts["commands"] += 1
        self._has_target = True
        self._held = False
        self._moving = True
        self._wire_pending = command.seq
        log.info("fri_target", seq=command.seq, position_base_mm=[round(float(x), 2) for x in p_base],
                 spin_sign=self.spin_sign)

    def record(self, record: FrameRecord) -> None:
        return None

    def hold(self, reason: str) -> None:
        """Freeze at the current commanded pose: no further motion until a new command."""
        self.counts["holds"] += 1
        if self._session:
            # brake within the acceleration limit (motion is never jumped); link loss and IK
            # failures stop at once in _stop_here
            self._interp.hold(immediate=False)
        self._held = True
        self._moving = False
        self._wire_pending = None
        log.info("fri_hold", reason=reason)

    def ready(self) -> bool:
        return (self.client.session_state == SessionState.COMMANDING_ACTIVE
                and self.client.quality >= ConnectionQuality.GOOD and not self.client.closing
                and not self.client.timed_out)

    def stats(self) -> dict[str, Any]:
        c = self.client.stats_dict()
        return {
            "cycles": c["datagrams"], "replies": c["replies"], "late": c["late"], "missed": c["missed"],
            "dropped": c["dropped"], "ignored": c["ignored"], "timeouts": c["timeouts"],
            "reply_latency_ms": c["reply_latency_ms"], "session_state": c["session_state"],
            "quality": c["quality"], "spin_sign": self.spin_sign, **self.counts,
        }

    async def close(self) -> None:
        await self.client.close()

    # -- FRI application (called synchronously inside datagram_received) ---------------------
    def on_state_change(self, old: SessionState, new: SessionState, state: LBRState) -> None:
        self._ensure_anchor(state)
        if new == SessionState.COMMANDING_ACTIVE:
            self._start_session(state)
        elif old == SessionState.COMMANDING_ACTIVE:
            self._end_session()

    def command(self, state: LBRState) -> Any:
        if not self._session or self._q_cmd is None:
            return None
        self.counts["cycles_commanded"] += 1
        if not self._has_target:
            return None     # the client repeats the last command: hold
        if self._interp.at_target:
            if self._moving:
                self._moving = False
                self.counts["movements_completed"] += 1
            return None
        dt = (state.sample_time_s or 0.0) * max(1, state.receive_multiplier)
        if dt <= 0.0:
            return None
        pose = self._interp.step(dt)
        M_flange = pose.matrix @ self._M_magnet_flange
        if self.options.command_mode == "cartesian":
            out: Any = CartesianCommand(_pose_elements(M_flange))
        else:
            step = kinematics.ik_step(M_flange, self._q_cmd, self._q_rest, dt, self.options.joint_velocity_margin,
                                      iterations=self.options.ik_iterations, track_tol_mm=self.options.track_tol_mm,
                                      track_tol_deg=self.options.track_tol_deg,
                                      nullspace_gain_per_s=self.options.nullspace_gain_per_s,
                                      free_axis=self._free_axis)
            if not step.ok:
                self.counts["ik_failures"] += 1
                self._stop_here("ik_failed", {"residual_mm": round(float(step.residual_mm), 4),
                                              "residual_deg": round(float(step.residual_deg), 4)})
                return None
            q = np.asarray(step.q_next, dtype=float)
            # belt and braces: never send a step the controller would stop for
            if not kinematics.within_limits(q) or np.any(np.abs(q - self._q_cmd) > self._vstep * dt * (1.0 + 1e-9)):
                self.counts["limit_violations"] += 1
                self._stop_here("joint_limit", {"q_rad": [round(float(x), 5) for x in q]})
                return None
            self._q_cmd = q
            out = q
        if self._interp.at_target and self._moving:
            self._moving = False
            self.counts["movements_completed"] += 1
        if self._wire_pending is not None:
            self.ctx.bus.publish(topics.WIRE, (self._wire_pending, self.ctx.clock.now()))
            self._wire_pending = None
        return out

    def on_cycle(self, state: LBRState, reply) -> None:
        self._ensure_anchor(state)
        q = state.measured_joint_position
        if q is None:
            return
        pos = axis = None
        if self._M_twin_base is not None:
            M = kinematics.fk(q) @ self._M_flange_magnet
            R_tb = self._M_twin_base[:3, :3]
            p = R_tb @ M[:3, 3] + self._M_twin_base[:3, 3]
            z = R_tb @ M[:3, 2]
            pos = (float(p[0]), float(p[1]), float(p[2]))
            axis = (float(z[0]), float(z[1]), float(z[2]))
        cmd = self.client.last_command_joints
        self.ctx.bus.publish(topics.ARM, ArmTelemetry(
            t=state.t_received, measured_joints_rad=tuple(q), commanded_joints_rad=cmd,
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

    def _start_session(self, state: LBRState) -> None:
        ipo = state.ipo_joint_position
        if ipo is None or not is_finite(ipo):
            self._session = False
            return
        self._q_cmd = np.asarray(ipo, dtype=float)
        M_magnet = kinematics.fk(self._q_cmd) @ self._M_flange_magnet
        if self.options.command_mode == "cartesian" and state.ipo_cartesian_pose is not None:
            M_magnet = _matrix_from_elements(state.ipo_cartesian_pose) @ self._M_flange_magnet
        self._interp.reset(Pose.from_matrix(M_magnet))
        self._has_target = False      # a new session never moves on its own
        self._moving = False
        self._wire_pending = None
        self._session = True

    def _end_session(self) -> None:
        self._session = False
        self._has_target = False
        self._moving = False
        self._wire_pending = None
        self._q_cmd = None

    def _stop_here(self, reason: str, detail: dict[str, Any]) -> None:
        """Hold the last good joint command and put the interpolator back on its pose."""
        assert self._q_cmd is not None
        self._interp.reset(Pose.from_matrix(kinematics.fk(self._q_cmd) @ self._M_flange_magnet))
        self._has_target = False
        self._held = True
        self._moving = False
        self._wire_pending = None
        self._report(reason, detail)

    def _on_client_fault(self, reason: str, detail: dict[str, Any]) -> None:
        if self._session and self._q_cmd is not None:
            self._interp.hold(immediate=True)
        self._has_target = False
        self._held = True
        self._moving = False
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
