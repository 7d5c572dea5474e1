"""The plain-float PoseInterpolator against the scipy-Rotation one it replaced (issue #18): the
same poses, velocities and arrival, bit for bit, on random motions with re-targets and holds."""

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vistad.io.motion import PoseInterpolator, _positive, quat_matrix_rows
from vistad.io.transforms import Pose

_REST_MM = 1e-9
_REST_DEG = 1e-9


class ScipyInterpolator:
    """The scipy-Rotation interpolator that vistad.io.motion replaced (commit 1c1d044), verbatim
    but for its docstrings and state views: the float one must match it bit for bit."""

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
        self._p: np.ndarray | None = None
        self._R = Rotation.identity()
        self._tp = np.zeros(3)
        self._tR = Rotation.identity()
        self._v = np.zeros(3)  # mm/s
        self._w = np.zeros(3)  # deg/s, parent frame
        self._holding = False

    # -- commands -----------------------------------------------------------------------------
    def reset(self, pose: Pose) -> None:
        """At rest at ``pose``, which is also the target."""
        self._p = np.array(pose.position_mm, dtype=float)
        self._R = pose.rotation
        self._tp = self._p.copy()
        self._tR = pose.rotation
        self._v = np.zeros(3)
        self._w = np.zeros(3)
        self._holding = False

    def set_target(self, pose: Pose) -> bool:
        """Aim at ``pose``. Returns False (and changes nothing) inside the deadband of the current
        target, unless holding: any target given while holding is taken and resumes motion."""
        self._require_reset()
        if not isinstance(pose, Pose):
            raise TypeError(f"set_target needs a Pose, got {type(pose).__name__}")
        if not self._holding:
            d_mm = float(np.linalg.norm(pose.position_mm - self._tp))
            d_deg = math.degrees((pose.rotation * self._tR.inv()).magnitude())
            if d_mm < self.deadband_mm and d_deg < self.deadband_deg:
                return False
        self._tp = np.array(pose.position_mm, dtype=float)
        self._tR = pose.rotation
        self._holding = False
        return True

    def hold(self, immediate: bool = False) -> None:
        """Stop: brake at ``a_max``/``alpha_max`` along the current path (default), or at once."""
        self._require_reset()
        if immediate:
            self._v = np.zeros(3)
            self._w = np.zeros(3)
            self._settle_here()
        else:
            self._holding = True

    def step(self, dt_s: float) -> Pose:
        """Advance by ``dt_s`` seconds and return the pose to command now (a non-positive or
        non-finite ``dt_s`` returns the current pose unchanged)."""
        self._require_reset()
        assert self._p is not None
        dt = float(dt_s)
        if not math.isfinite(dt) or dt <= 0.0:
            return self.pose
        dp = self._tp - self._p
        dth = (self._tR * self._R.inv()).as_rotvec(degrees=True)
        lp = math.sqrt(dp @ dp)
        lr = math.sqrt(dth @ dth)
        one_step = False
        if self._holding or (lp == 0.0 and lr == 0.0):
            v_des = np.zeros(3)
            w_des = np.zeros(3)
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
            v_des = dp * s_dot
            w_des = dth * s_dot
        dv = v_des - self._v
        dw = w_des - self._w
        c = 1.0
        n = math.sqrt(dv @ dv)
        if n > self.a_max_mm_s2 * dt:
            c = self.a_max_mm_s2 * dt / n
        n = math.sqrt(dw @ dw)
        if n > self.alpha_max_deg_s2 * dt:
            c = min(c, self.alpha_max_deg_s2 * dt / n)
        self._v = self._v + c * dv
        self._w = self._w + c * dw
        if one_step and c == 1.0:
            self._p = self._tp.copy()
            self._R = self._tR
        else:
            self._p = self._p + self._v * dt
            self._R = Rotation.from_rotvec(self._w * dt, degrees=True) * self._R
        if self._holding and not self._v.any() and not self._w.any():
            self._settle_here()
        return self.pose

    def snapshot(self) -> tuple:
        """The motion state (pose and velocities, not the target): :meth:`restore` rewinds to it.
        A planner that runs ahead of playback keeps one per planned knot, so a new target or a
        hold re-plans from where the arm will really be, not from the end of the look-ahead."""
        self._require_reset()
        assert self._p is not None
        return (self._p.copy(), self._R, self._v.copy(), self._w.copy())

    def restore(self, snap: tuple) -> None:
        """Back to a :meth:`snapshot` (the target and the hold flag are kept)."""
        p, R, v, w = snap
        self._p = p.copy()
        self._R = R
        self._v = v.copy()
        self._w = w.copy()

    def _require_reset(self) -> None:
        assert self._p is not None

    def _settle_here(self) -> None:
        self._tp = self._p.copy()
        self._tR = self._R
        self._holding = False

    @property
    def pose(self) -> Pose:
        return Pose(self._p, self._R)

    @property
    def at_target(self) -> bool:
        return (float(np.linalg.norm(self._tp - self._p)) <= _REST_MM
                and math.degrees((self._tR * self._R.inv()).magnitude()) <= _REST_DEG
                and not self._v.any() and not self._w.any())


def _same(a: Pose, b: Pose) -> bool:
    return (a.position_mm.tolist() == b.position_mm.tolist()
            and a.rotation.as_quat().tolist() == b.rotation.as_quat().tolist())


@pytest.mark.parametrize("seed", range(4))
def test_float_interpolator_matches_scipy_bit_for_bit(seed):
    rng = np.random.default_rng(seed)
    start = Pose(rng.uniform(-500, 500, 3), Rotation.random(random_state=seed))
    new, old = PoseInterpolator(), ScipyInterpolator()
    new.reset(start)
    old.reset(start)
    dt = float(rng.choice([0.001, 0.005, 0.01]))
    steps = arrivals = 0
    for k in range(30):
        scale = float(rng.choice([0.01, 1.0, 30.0]))   # deadbanded, short and long moves
        target = Pose(new.target.position_mm + rng.normal(size=3) * scale,
                      Rotation.from_rotvec(rng.normal(size=3) * scale * 0.01) * new.target.rotation)
        assert new.set_target(target) == old.set_target(target)
        for i in range(int(rng.integers(1, 400))):
            if rng.random() < 0.003:
                imm = bool(rng.random() < 0.3)
                new.hold(immediate=imm)
                old.hold(immediate=imm)
            a, b = new.step(dt), old.step(dt)
            steps += 1
            assert _same(a, b), (k, i)
            assert new.velocity_mm_s.tolist() == old._v.tolist()
            assert new.angular_velocity_deg_s.tolist() == old._w.tolist()
            assert new.at_target == old.at_target
            if new.at_target:
                arrivals += 1
                break
        M = np.array(quat_matrix_rows(new._q)).reshape(3, 3)
        assert M.tolist() == old._R.as_matrix().tolist()   # the planner's matrix, as scipy's
        assert new.matrix_rows()[9:] == tuple(old._p.tolist())
        snap = new.snapshot()
        new.step(dt)
        new.restore(snap)
        assert _same(new.pose, old.pose)
    assert steps > 1000 and arrivals > 3
