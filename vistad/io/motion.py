"""Cartesian motion for the magnet carrier: straight lines with slerped orientation, speed- and
acceleration-limited, re-planned smoothly when the target moves.

:class:`PoseInterpolator` turns a stream of target poses (whatever frame the caller works in,
usually the flange or TCP in the robot base, mm) into one pose per control cycle. Position
and orientation share one progress variable, so from rest the position moves on the straight
segment to the target while the orientation turns about the fixed axis of ``R_target R^-1``
(slerp), and both arrive together (VISTA step 9). The velocity profile is trapezoidal
(accelerate at the limit, cruise, brake at the limit), computed each cycle from the remaining
distance: the commanded velocity is the fastest one that can still stop at the target in
whole cycles, and the change of the velocity vector per cycle is capped at ``a_max * dt``.
A new target mid-motion therefore bends the path without any velocity jump; the old velocity
decays while the new one builds up.

Limits are on the norms: |v| <= v_max (mm/s), |a| <= a_max (mm/s^2), |omega| <= w_max (deg/s),
|d omega/dt| <= alpha_max (deg/s^2), with omega the angular velocity in the parent frame.

Speed (issue #18): a step is plain-float arithmetic on the quaternion (x, y, z, w) and 3-tuples,
not scipy Rotation / numpy calls (those cost ~30 small-array calls, 100+ us a step, measured by
bench/ik.py). The float code repeats scipy's own formulas in scipy's order (compose with
normalisation, ``as_rotvec``/``from_rotvec`` with the same small-angle series, ``magnitude``,
``as_matrix``), so every step is bit-for-bit what the scipy version gave
(tests/kinematics/test_kin_motion_floats.py checks it against a scipy reference on random
motions).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from vistad.errors import InputError
from vistad.io.transforms import Pose

# Below these the interpolator counts as at rest on its target (floating-point noise only).
_REST_MM = 1e-9
_REST_DEG = 1e-9


_RAD2DEG = 180.0 / math.pi
_DEG2RAD = math.pi / 180.0


def _positive(name: str, value: float, allow_zero: bool = False) -> float:
    v = float(value)
    if not math.isfinite(v) or v < 0.0 or (v == 0.0 and not allow_zero):
        expected = ">= 0" if allow_zero else "> 0"
        raise InputError(f"PoseInterpolator: {name} = {value!r}: expected a finite number {expected}")
    return v


# -- scipy's quaternion formulas in plain floats; quaternions are (x, y, z, w), scipy's order -----
def _compose(p: tuple, q: tuple) -> tuple:
    """``Rotation(p) * Rotation(q)`` (scipy normalises the product)."""
    px, py, pz, pw = p
    qx, qy, qz, qw = q
    x = pw * qx + qw * px + (py * qz - pz * qy)
    y = pw * qy + qw * py + (pz * qx - px * qz)
    z = pw * qz + qw * pz + (px * qy - py * qx)
    w = pw * qw - px * qx - py * qy - pz * qz
    n = math.sqrt(x * x + y * y + z * z + w * w)
    return (x / n, y / n, z / n, w / n)


def _delta(t: tuple, q: tuple) -> tuple:
    """``Rotation(t) * Rotation(q).inv()``."""
    return _compose(t, (-q[0], -q[1], -q[2], q[3]))


def _as_rotvec_deg(q: tuple) -> tuple:
    x, y, z, w = q
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    angle = 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), w)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 2.0 + a2 / 12 + 7 * (a2 * a2) / 2880
    else:
        scale = angle / math.sin(angle / 2.0)
    return (scale * x * _RAD2DEG, scale * y * _RAD2DEG, scale * z * _RAD2DEG)


def _from_rotvec_deg(rx: float, ry: float, rz: float) -> tuple:
    rx, ry, rz = rx * _DEG2RAD, ry * _DEG2RAD, rz * _DEG2RAD
    angle = math.sqrt(rx * rx + ry * ry + rz * rz)
    if angle <= 1e-3:
        a2 = angle * angle
        scale = 0.5 - a2 / 48 + (a2 * a2) / 3840
    else:
        scale = math.sin(angle / 2) / angle
    return (rx * scale, ry * scale, rz * scale, math.cos(angle / 2))


def _magnitude(q: tuple) -> float:
    x, y, z, w = q
    return 2.0 * math.atan2(math.sqrt(x * x + y * y + z * z), abs(w))


def quat_matrix_rows(q: tuple) -> tuple:
    """scipy's ``as_matrix`` of the quaternion (x, y, z, w): the 3x3 rotation, row-major, 9 floats."""
    x, y, z, w = q
    x2, y2, z2, w2 = x * x, y * y, z * z, w * w
    xy, zw, xz, yw, yz, xw = x * y, z * w, x * z, y * w, y * z, x * w
    return (x2 - y2 - z2 + w2, 2 * (xy - zw), 2 * (xz + yw),
            2 * (xy + zw), -x2 + y2 - z2 + w2, 2 * (yz - xw),
            2 * (xz - yw), 2 * (yz + xw), -x2 - y2 + z2 + w2)


def _rotation(q: tuple) -> Rotation:
    return Rotation(list(q), normalize=False)


def _quat(R: Rotation) -> tuple:
    x, y, z, w = R.as_quat().tolist()
    return (x, y, z, w)


_ZERO3 = (0.0, 0.0, 0.0)


class PoseInterpolator:
    """Speed/acceleration-limited lerp + slerp toward a moving target pose.

    ``reset(pose)`` puts it at rest at ``pose`` (call it with the measured pose before the first
    ``step``); ``set_target(pose)`` aims it (ignored, returning False, when within
    ``deadband_mm`` AND ``deadband_deg`` of the current target: the arm cannot realise moves
    below its 0.1 mm repeatability); ``step(dt_s)`` advances one cycle and returns the pose to
    command (:meth:`advance` does the same without building the Pose; :meth:`matrix_rows` is
    the pose as 12 plain floats). ``hold()`` brakes to a stop at the acceleration limits along
    the current path and then stays; ``hold(immediate=True)`` stops dead (a velocity jump: for
    emergencies).
    """

    def __init__(
        self,
        v_max_mm_s: float = 50.0,
        a_max_mm_s2: float = 250.0,
        w_max_deg_s: float = 30.0,
        alpha_max_deg_s2: float = 150.0,
        deadband_mm: float = 0.1,
        deadband_deg: float = 0.1,
    ) -> None:
        self.v_max_mm_s = _positive("v_max_mm_s", v_max_mm_s)
        self.a_max_mm_s2 = _positive("a_max_mm_s2", a_max_mm_s2)
        self.w_max_deg_s = _positive("w_max_deg_s", w_max_deg_s)
        self.alpha_max_deg_s2 = _positive("alpha_max_deg_s2", alpha_max_deg_s2)
        self.deadband_mm = _positive("deadband_mm", deadband_mm, allow_zero=True)
        self.deadband_deg = _positive("deadband_deg", deadband_deg, allow_zero=True)
        # all plain floats: positions (mm) and velocities as 3-tuples, orientations as (x, y, z, w)
        self._p: tuple | None = None
        self._q = (0.0, 0.0, 0.0, 1.0)
        self._tp = _ZERO3
        self._tq = (0.0, 0.0, 0.0, 1.0)
        self._v = _ZERO3  # mm/s
        self._w = _ZERO3  # deg/s, parent frame
        self._holding = False

    # -- commands -----------------------------------------------------------------------------
    def reset(self, pose: Pose) -> None:
        """At rest at ``pose``, which is also the target."""
        p = pose.position_mm.tolist()
        self._p = (p[0], p[1], p[2])
        self._q = _quat(pose.rotation)
        self._tp = self._p
        self._tq = self._q
        self._v = _ZERO3
        self._w = _ZERO3
        self._holding = False

    def set_target(self, pose: Pose) -> bool:
        """Aim at ``pose``. Returns False (and changes nothing) inside the deadband of the current
        target, unless holding: any target given while holding is taken and resumes motion."""
        self._require_reset()
        if not isinstance(pose, Pose):
            raise TypeError(f"set_target needs a Pose, got {type(pose).__name__}")
        p = pose.position_mm.tolist()
        q = _quat(pose.rotation)
        if not self._holding:
            dx, dy, dz = p[0] - self._tp[0], p[1] - self._tp[1], p[2] - self._tp[2]
            d_mm = math.sqrt(dx * dx + dy * dy + dz * dz)
            d_deg = math.degrees(_magnitude(_delta(q, self._tq)))
            if d_mm < self.deadband_mm and d_deg < self.deadband_deg:
                return False
        self._tp = (p[0], p[1], p[2])
        self._tq = q
        self._holding = False
        return True

    def hold(self, immediate: bool = False) -> None:
        """Stop: brake at ``a_max``/``alpha_max`` along the current path (default), or at once."""
        self._require_reset()
        if immediate:
            self._v = _ZERO3
            self._w = _ZERO3
            self._settle_here()
        else:
            self._holding = True

    def step(self, dt_s: float) -> Pose:
        """Advance by ``dt_s`` seconds and return the pose to command now (a non-positive or
        non-finite ``dt_s`` returns the current pose unchanged)."""
        self.advance(dt_s)
        return self.pose

    def advance(self, dt_s: float) -> None:
        """:meth:`step` without building the returned Pose (the planner reads :meth:`matrix_rows`)."""
        self._require_reset()
        dt = float(dt_s)
        if not math.isfinite(dt) or dt <= 0.0:
            return
        px, py, pz = self._p
        tx, ty, tz = self._tp
        dpx, dpy, dpz = tx - px, ty - py, tz - pz
        thx, thy, thz = _as_rotvec_deg(_delta(self._tq, self._q))
        lp = math.sqrt(dpx * dpx + dpy * dpy + dpz * dpz)
        lr = math.sqrt(thx * thx + thy * thy + thz * thz)
        one_step = False
        if self._holding or (lp == 0.0 and lr == 0.0):
            vdx = vdy = vdz = wdx = wdy = wdz = 0.0
        else:
            # The remaining path as a fraction s in [0, 1]; its rate and acceleration limits
            # are the tighter of the linear and angular ones.
            s_rate = math.inf
            s_acc = math.inf
            if lp > 0.0:
                s_rate = min(s_rate, self.v_max_mm_s / lp)
                s_acc = min(s_acc, self.a_max_mm_s2 / lp)
            if lr > 0.0:
                s_rate = min(s_rate, self.w_max_deg_s / lr)
                s_acc = min(s_acc, self.alpha_max_deg_s2 / lr)
            # Fastest rate from which braking by s_acc*dt per cycle still stops within s = 1:
            # n cycles of braking from n*s_acc*dt cover s_acc*dt^2*n(n+1)/2.
            u = s_acc * dt
            s_brake = u * (math.sqrt(0.25 + 2.0 / (u * dt)) - 0.5)
            s_dot = min(s_rate, s_brake)
            if 1.0 / dt <= s_dot:
                # The rest fits in this cycle (and is then <= a_max*dt^2, so the stop after it
                # is within the limits too): land exactly.
                s_dot = 1.0 / dt
                one_step = True
            vdx, vdy, vdz = dpx * s_dot, dpy * s_dot, dpz * s_dot
            wdx, wdy, wdz = thx * s_dot, thy * s_dot, thz * s_dot
        vx, vy, vz = self._v
        wx, wy, wz = self._w
        dvx, dvy, dvz = vdx - vx, vdy - vy, vdz - vz
        dwx, dwy, dwz = wdx - wx, wdy - wy, wdz - wz
        c = 1.0
        n = math.sqrt(dvx * dvx + dvy * dvy + dvz * dvz)
        if n > self.a_max_mm_s2 * dt:
            c = self.a_max_mm_s2 * dt / n
        n = math.sqrt(dwx * dwx + dwy * dwy + dwz * dwz)
        if n > self.alpha_max_deg_s2 * dt:
            c = min(c, self.alpha_max_deg_s2 * dt / n)
        vx, vy, vz = vx + c * dvx, vy + c * dvy, vz + c * dvz
        wx, wy, wz = wx + c * dwx, wy + c * dwy, wz + c * dwz
        self._v = (vx, vy, vz)
        self._w = (wx, wy, wz)
        if one_step and c == 1.0:
            self._p = self._tp
            self._q = self._tq
        else:
            self._p = (px + vx * dt, py + vy * dt, pz + vz * dt)
            self._q = _compose(_from_rotvec_deg(wx * dt, wy * dt, wz * dt), self._q)
        if self._holding and not (vx or vy or vz) and not (wx or wy or wz):
            self._settle_here()

    def matrix_rows(self) -> tuple:
        """The pose of the last step as 12 floats: the 3x3 rotation row-major, then the position (mm)."""
        self._require_reset()
        return quat_matrix_rows(self._q) + self._p

    def snapshot(self) -> tuple:
        """The motion state (pose and velocities, not the target): :meth:`restore` rewinds to it.
        A planner that runs ahead of playback keeps one per planned knot, so a new target or a
        hold re-plans from where the arm will really be, not from the end of the look-ahead."""
        self._require_reset()
        return (self._p, self._q, self._v, self._w)

    def restore(self, snap: tuple) -> None:
        """Back to a :meth:`snapshot` (the target and the hold flag are kept)."""
        self._p, self._q, self._v, self._w = snap

    # -- state --------------------------------------------------------------------------------
    @property
    def pose(self) -> Pose:
        """The pose of the last step (the one to command)."""
        self._require_reset()
        return Pose(np.array(self._p), _rotation(self._q))

    @property
    def target(self) -> Pose:
        self._require_reset()
        return Pose(np.array(self._tp), _rotation(self._tq))

    @property
    def velocity_mm_s(self) -> np.ndarray:
        return np.array(self._v)

    @property
    def angular_velocity_deg_s(self) -> np.ndarray:
        """Angular velocity (deg/s) about the parent frame's axes."""
        return np.array(self._w)

    @property
    def holding(self) -> bool:
        return self._holding

    @property
    def remaining_mm(self) -> float:
        self._require_reset()
        p, t = self._p, self._tp
        dx, dy, dz = t[0] - p[0], t[1] - p[1], t[2] - p[2]
        return math.sqrt(dx * dx + dy * dy + dz * dz)

    @property
    def remaining_deg(self) -> float:
        self._require_reset()
        return math.degrees(_magnitude(_delta(self._tq, self._q)))

    @property
    def at_target(self) -> bool:
        """On the target and at rest."""
        v, w = self._v, self._w
        return (
            self.remaining_mm <= _REST_MM
            and self.remaining_deg <= _REST_DEG
            and not (v[0] or v[1] or v[2])
            and not (w[0] or w[1] or w[2])
        )

    # -- internals ----------------------------------------------------------------------------
    def _settle_here(self) -> None:
        assert self._p is not None
        self._tp = self._p
        self._tq = self._q
        self._holding = False

    def _require_reset(self) -> None:
        if self._p is None:
            raise RuntimeError("PoseInterpolator: call reset(pose) with the current pose first")
