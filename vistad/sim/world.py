"""The simulated bench's physics world: the EndoBot moving along the phantom under the magnet.

One :class:`World` per run, shared through ``ctx.shared["sim.world"]`` (:func:`get_world`).
It listens on ``ctx.bus`` to what the hardware side reports, never to what was commanded:

* :data:`vistad.bus.ARM` (:class:`~vistad.types.ArmTelemetry`): the magnet centre and spin
  axis in the twin frame, from forward kinematics of the MEASURED joints (lags the command);
* :data:`vistad.bus.ROTOR` (:class:`~vistad.types.RotorTelemetry`): the motor's frequency and
  sign about that spin axis.

Inputs are piecewise constant: before a new input applies, the world integrates up to its time.
The simulated C-arm asks for the robot at each pulse with ``world.advance_to(t)``. Twin frame
== phantom frame (the twin is built from the phantom's mesh), so telemetry needs no transform.

Integration: a fixed grid ``t0 + k * step_s`` (t0 = the first input or query). Random draws
(OU noise, stall events) and geometry refreshes happen only at grid points; between them the
lag dynamics are solved exactly. A step is split only where an input arrives, and a query
between grid points is answered from the closed form without committing anything, so the
trajectory depends on the seed and the inputs, never on how often anyone looks.

Model: PHYSICS.md 1.7 (see :mod:`vistad.sim.endobot`) with the field from
:mod:`vistad.sim.field`. Calibration and its provenance: docs/sim-calibration.md.

Units: mm, s, Hz, mT, mN in names. Positions and axes in the twin (phantom) frame.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import structlog

from vistad import bus as topics
from vistad.bus import Bus
from vistad.errors import InputError
from vistad.options import build_options
from vistad.sim import endobot
from vistad.sim.endobot import EndoBotState
from vistad.sim.field import (
    MAGNET_MOMENT_AM2,
    ROBOT_MOMENT_AM2,
    FieldAtRobot,
    relate_to_tangent,
    sample_field,
)
from vistad.sim import branching
from vistad.sim.branching import BranchedPath
from vistad.sim.phantoms import PHANTOMS, TREE_PHANTOMS, get_phantom
from vistad.types import ArmTelemetry, RotorTelemetry, is_finite

log = structlog.get_logger(__name__)

SHARED_KEY = "sim.world"
_TABLE_STEP_MM = 0.05  # centerline lookup resolution (chord sagitta < 1e-4 mm at 6 mm radius)
_MIN_DISTANCE_MM = 25.0  # magnet centre to robot: the 50 mm cube's half size
# Tangent refresh step: the tangent turns by 0.05 mm / R (0.5 deg in the 6 mm s-bend, 0.1 deg
# on the helix) between refreshes, far below what cos(theta) notices.
_GEOMETRY_STEP_MM = 0.05


@dataclass(frozen=True)
class WorldOptions:
    """The ``[sim]`` settings the world reads (PHYSICS.md 1.7 defaults; docs/sim-calibration.md).

    Tags: [B] bench, [D] derived, [E] estimate (see PHYSICS.md). The defaults reproduce the
    paper's flow-phantom speeds at a 5 Hz drive with the field axis on the tangent.
    """

    phantom: str = field(default="helix", metadata={"choices": tuple(sorted(PHANTOMS) + sorted(TREE_PHANTOMS)), "help": "vessel phantom"})
    seed: int = field(default=0, metadata={"help": "seed of the noise and stall draws"})
    start_s_mm: float = field(default=0.0, metadata={"min": 0.0, "help": "robot's arc length at the start"})
    step_s: float = field(default=0.002, metadata={"min": 1e-4, "max": 0.05, "help": "integration grid"})
    flow_mm_s: float | None = field(
        default=None, metadata={"help": "mean lumen velocity, + toward increasing s; None = the phantom's"}
    )
    advance_mm_per_turn: float = field(
        default=endobot.ADVANCE_MM_PER_TURN, metadata={"min": 0.0, "help": "k_v [D/E]: v_p / 5 Hz"}
    )
    mismatch_exponent: float = field(default=1.0, metadata={"min": 0.0, "max": 4.0, "help": "n in cos^n theta [B/E]"})
    flow_coupling: float = field(
        default=endobot.FLOW_COUPLING, metadata={"min": 0.0, "max": 1.5, "help": "kappa in kappa*u [D]"}
    )
    gradient_mobility_mm_s_per_mN: float = field(
        default=10.0, metadata={"min": 0.0, "help": "b: drift per mN of axial pull [E]"}
    )
    chirality: int = field(default=1, metadata={"choices": (1, -1), "help": "+1: advances along the field's rotation axis"})
    robot_moment_Am2: float = field(default=ROBOT_MOMENT_AM2, metadata={"min": 0.0, "help": "m_r [E]"})
    magnet_moment_Am2: float = field(default=MAGNET_MOMENT_AM2, metadata={"min": 0.0, "help": "50 mm N52 cube [D]"})
    step_out_ref_hz: float = field(default=25.0, metadata={"min": 0.0, "help": "f_so at step_out_ref_mT, theta 0 [E]"})
    step_out_ref_mT: float = field(default=20.0, metadata={"min": 1e-3, "help": "B_ref of f_so"})
    velocity_lag_s: float = field(default=0.1, metadata={"min": 1e-3, "help": "tau_v [E]"})
    noise_mm_s: float = field(default=0.1 * endobot.PROPULSION_MM_S, metadata={"min": 0.0, "help": "OU sigma [E]"})
    noise_corr_s: float = field(default=0.5, metadata={"min": 1e-3, "help": "OU correlation time [E]"})
    static_friction: float = field(default=0.3, metadata={"min": 0.0, "help": "mu_s while the field is still [E]"})
    weight_mN: float = field(default=0.06, metadata={"min": 0.0, "help": "net weight in blood, adds to N [E]"})
    rotating_above_hz: float = field(default=0.2, metadata={"min": 0.0, "help": "below: field counts as still"})
    stall_rate_per_min: float = field(
        default=1.0, metadata={"min": 0.0, "help": "random stalls per minute of unstalled rotation [E]"}
    )
    stall_mean_s: float = field(default=6.0, metadata={"min": 0.0, "help": "mean stall duration (exponential) [E]"})
    stall_efficiency: float = field(
        default=0.05, metadata={"min": 0.0, "max": 1.0, "help": "propulsion and flow factor while stalled [E]"}
    )
    stall_escape_mm: float = field(
        default=1.0, metadata={"min": 0.0, "help": "a stall ends once the robot got this far from where it stuck"}
    )
    sticky_spots_mm: tuple[float, ...] = field(
        default=(), metadata={"help": "arc lengths where a rotating robot crossing them stalls"}
    )
    field_phases: int = field(default=12, metadata={"min": 8, "max": 16, "help": "magnet phases per field sample"})
    field_tolerance_mm: float = field(
        default=0.25, metadata={"min": 0.0, "help": "re-sample the field after this much robot or magnet motion"}
    )
    # tree phantoms only: the branch choice at a junction (sim/branching.py, docs/trees.md)
    branch_alignment_weight: float = field(
        default=branching.ALIGNMENT_WEIGHT, metadata={"min": 0.0, "max": 1.0, "help": "tree: weight w of the field's push vs the heading at a junction [E]"}
    )
    branch_temperature: float = field(
        default=branching.TEMPERATURE, metadata={"min": 0.001, "max": 10.0, "help": "tree: tau of P(branch) ~ exp(cos / tau); larger = more random [E]"}
    )

    def __post_init__(self) -> None:
        # What config validation (vistad.options, from the metadata) already covers, checked
        # again for direct construction where a bad value would hang or break the integrator.
        if not (1e-4 <= self.step_s <= 0.05 and self.velocity_lag_s > 0.0 and self.noise_corr_s > 0.0):
            raise ValueError("step_s must be in [1e-4, 0.05] s and velocity_lag_s, noise_corr_s > 0")
        if not 8 <= self.field_phases <= 16:
            raise ValueError(f"field_phases = {self.field_phases}: expected 8..16")
        if self.chirality not in (1, -1):
            raise ValueError(f"chirality = {self.chirality}: expected 1 or -1")
        if not 0.0 <= self.stall_efficiency <= 1.0 or self.start_s_mm < 0.0:
            raise ValueError("stall_efficiency must be in [0, 1] and start_s_mm >= 0")
        if not (0.0 <= self.branch_alignment_weight <= 1.0 and 0.001 <= self.branch_temperature <= 10.0):
            raise ValueError("branch_alignment_weight must be in [0, 1] and branch_temperature in [0.001, 10]")

    @classmethod
    def from_settings(cls, settings: Any, source: str | Path | None = None) -> WorldOptions:
        """Options from the ``[sim]`` table: a dict (validated here, errors name ``source``), a
        ready ``WorldOptions`` (what vistad.config builds for plugins that declare
        ``settings_sections = {"sim": WorldOptions}``), or None for the defaults."""
        if isinstance(settings, cls):
            return settings
        file = str(source) if source else "settings"
        if settings is None:
            settings = {}
        if not isinstance(settings, Mapping):
            raise InputError(f"{file}: [sim] must be a table, got {type(settings).__name__}")
        return build_options(cls, dict(settings), where="sim", file=file)


@dataclass(frozen=True, slots=True)
class RobotState:
    """Ground truth at time ``t`` (for recordings, the C-arm renderer and tests).

    ``s_mm`` arc length; ``v_mm_s`` its rate (+ toward increasing s); ``position_mm`` and
    ``tangent`` on the phantom centerline (twin frame). Field terms as last sampled at the
    robot: ``theta_deg`` mismatch of the field's rotation axis against the tangent (90 with no
    magnet), ``B_min_mT`` the weakest field over a revolution, ``F_parallel_mN`` the mean pull
    along the tangent, ``F_perp_mN`` the wall-ward rest. ``frequency_hz`` is signed (motor sign
    times frequency); ``rotating`` is false below ``rotating_above_hz``. ``stalls`` counts the
    stalls started so far.
    """

    t: float
    s_mm: float
    v_mm_s: float
    position_mm: tuple[float, float, float]
    tangent: tuple[float, float, float]
    theta_deg: float
    B_min_mT: float
    F_parallel_mN: float
    F_perp_mN: float
    frequency_hz: float
    rotating: bool
    stalled: bool
    stalls: int

    def to_json(self) -> dict[str, Any]:
        out = dataclasses.asdict(self)
        for k, v in out.items():
            if isinstance(v, float):
                out[k] = round(v, 6)
            elif isinstance(v, tuple):
                out[k] = [round(x, 6) for x in v]
        return out


class World:
    """The EndoBot on the phantom's analytic centerline, driven by arm and rotor telemetry.

    ``bus``: when given, the world subscribes to ARM and ROTOR (and starts from their latest
    values); without one, feed it with :meth:`set_magnet` / :meth:`set_rotor`. ``source``: the
    config file, named in errors.
    """

    def __init__(self, options: WorldOptions | None = None, bus: Bus | None = None, source: str | Path | None = None) -> None:
        o = options or WorldOptions()
        self.options = o
        # a tree phantom (#17): the current inlet-to-leaf path, switched at junctions (sim/branching.py)
        self.branching = (BranchedPath(TREE_PHANTOMS[o.phantom], o.seed, alignment_weight=o.branch_alignment_weight, temperature=o.branch_temperature)
                          if o.phantom in TREE_PHANTOMS else None)
        self.phantom = self.branching.phantom if self.branching is not None else get_phantom(o.phantom)
        self.length_mm = self.phantom.length_mm
        if o.start_s_mm > self.length_mm:
            raise InputError(
                f"{source or 'settings'}: [sim] start_s_mm = {o.start_s_mm}: expected <= {self.length_mm:.3f} "
                f"(length of phantom {o.phantom!r})"
            )
        self.flow_mm_s = self.phantom.flow_mm_s if o.flow_mm_s is None else o.flow_mm_s

        self._build_tables()

        noise_seq, stall_seq = np.random.SeedSequence(o.seed).spawn(2)
        self._noise_rng = np.random.default_rng(noise_seq)
        self._stall_rng = np.random.default_rng(stall_seq)
        self._normals: list[float] = []
        self._ou_a, self._ou_c = endobot.ou_coefficients(o.step_s, o.noise_mm_s, o.noise_corr_s)

        self.bot = EndoBotState(s_mm=o.start_s_mm)
        self.bot.noise_mm_s = o.noise_mm_s * self._normal()
        self.bot.stall_countdown_s = self._next_stall_countdown()

        # time: None until the first input or query fixes the grid origin
        self._t0: float | None = None
        self._k = 0  # grid index of the last grid point reached
        self._tc = 0.0  # committed time
        self._t_latest = 0.0  # max of committed and queried times

        # inputs (piecewise constant)
        self._magnet_mm: tuple[float, float, float] | None = None
        self._spin_axis: tuple[float, float, float] | None = None
        self._f_hz = 0.0  # signed

        # geometry and field at the last grid point
        self._s_grid = self.bot.s_mm
        self._pos = (0.0, 0.0, 0.0)
        self._tan = (1.0, 0.0, 0.0)
        self._field: FieldAtRobot | None = None
        self._field_key: tuple[float, ...] | None = None
        self._v_target = self._v_base = self._noise_gain = 0.0
        self._s_geometry = self._s_grid
        self._stalled_at_target = False
        self._refresh_geometry()
        self._retarget()

        self._unsubscribe: list[Any] = []
        if bus is not None:
            arm = bus.latest(topics.ARM)
            rotor = bus.latest(topics.ROTOR)
            if isinstance(arm, ArmTelemetry):
                self.on_arm(arm)
            if isinstance(rotor, RotorTelemetry):
                self.on_rotor(rotor)
            self._unsubscribe = [bus.subscribe(topics.ARM, self.on_arm), bus.subscribe(topics.ROTOR, self.on_rotor)]
        log.info(
            "sim_world_created", phantom=o.phantom, length_mm=round(self.length_mm, 3), seed=o.seed,
            start_s_mm=o.start_s_mm, flow_mm_s=self.flow_mm_s,
        )

    def _build_tables(self) -> None:
        self.length_mm = self.phantom.length_mm
        n = max(2, math.ceil(self.length_mm / _TABLE_STEP_MM) + 1)
        grid = np.linspace(0.0, self.length_mm, n)
        self._ds = self.length_mm / (n - 1)
        pts = self.phantom.point_at(grid)
        tans = self.phantom.tangent_at(grid)
        # Python lists: the per-step lookup is scalar, and list indexing beats numpy's there.
        self._px, self._py, self._pz = (pts[:, i].tolist() for i in range(3))
        self._tx, self._ty, self._tz = (tans[:, i].tolist() for i in range(3))

    # -- inputs -------------------------------------------------------------------------------
    def on_arm(self, tel: ArmTelemetry) -> None:
        """Bus callback: the magnet's measured pose (twin frame)."""
        if tel.magnet_position_mm is None or tel.magnet_spin_axis is None:
            self.set_magnet(tel.t, None, None)
        else:
            self.set_magnet(tel.t, tel.magnet_position_mm, tel.magnet_spin_axis)

    def on_rotor(self, tel: RotorTelemetry) -> None:
        """Bus callback: the motor's frequency and sign."""
        self.set_rotor(tel.t, tel.frequency_hz, tel.sign, tel.on)

    def set_magnet(self, t: float, position_mm: Any, spin_axis: Any) -> None:
        """Magnet centre (mm) and spin axis from time ``t`` on; ``None`` = no magnet known."""
        if position_mm is None or spin_axis is None:
            pos = axis = None
        else:
            if type(position_mm) is tuple and type(spin_axis) is tuple and len(position_mm) == 3 == len(spin_axis):
                # what the FRI output publishes every cycle: no array round trip (~1 % of a run)
                pos = (float(position_mm[0]), float(position_mm[1]), float(position_mm[2]))
                a0, a1, a2 = float(spin_axis[0]), float(spin_axis[1]), float(spin_axis[2])
            else:
                p = np.asarray(position_mm, dtype=float).reshape(3)
                a = np.asarray(spin_axis, dtype=float).reshape(3)
                pos = (float(p[0]), float(p[1]), float(p[2]))
                a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
            # plain-float checks: this runs every FRI cycle (100 Hz); types.is_finite's array
            # conversions cost 50 us a call here (2 % of a bench run)
            if not (t is not None and math.isfinite(t) and all(map(math.isfinite, (*pos, a0, a1, a2)))):
                log.warning("sim_world_input_rejected", input="arm", reason="not finite")
                return
            # = np.linalg.norm of the 3-vector (its dot product sums in this order)
            na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2)
            if na < 1e-9:
                log.warning("sim_world_input_rejected", input="arm", reason="zero spin axis")
                return
            axis = (a0 / na, a1 / na, a2 / na)
        # integrate up to every report, changed or not: spreads the work over the FRI cycles
        self._apply_at(t)
        if pos == self._magnet_mm and axis == self._spin_axis:
            return
        self._magnet_mm, self._spin_axis = pos, axis
        # the tangent is the one the current field was related to: within the tolerance the
        # field, and so the target speed, stay exactly as they are (no work per FRI cycle)
        if self._refresh_field(same_tangent=True):
            self._retarget()

    def set_rotor(self, t: float, frequency_hz: float, sign: int, on: bool = True) -> None:
        """Motor spin from time ``t`` on: ``frequency_hz`` >= 0, ``sign`` +1/-1 about the spin axis."""
        if not (_finite(t) and _finite(frequency_hz)) or frequency_hz < 0.0 or sign not in (1, -1):
            log.warning("sim_world_input_rejected", input="rotor", frequency_hz=frequency_hz, sign=sign)
            return
        f = float(frequency_hz) * sign if on else 0.0
        self._apply_at(t)
        if f == self._f_hz:
            return
        self._f_hz = f
        self._retarget()

    # -- queries ------------------------------------------------------------------------------
    def advance_to(self, t: float) -> float:
        """Integrate to time ``t`` and return the robot's arc length (mm, in [0, L]).

        Time never goes back: an earlier ``t`` answers with the state at the latest time.
        """
        return self._state_at(t)[0]

    def robot_state(self, t: float) -> RobotState:
        """Advance to ``t`` (as :meth:`advance_to`) and return the full ground truth there."""
        s, v, t_eff = self._state_at(t)
        fa = self._field
        o = self.options
        pos, tan = self._geometry(s)
        return RobotState(
            t=t_eff,
            s_mm=s,
            v_mm_s=v,
            position_mm=pos,
            tangent=tan,
            theta_deg=90.0 if fa is None else fa.theta_deg,
            B_min_mT=0.0 if fa is None else fa.sample.B_min_T * 1e3,
            F_parallel_mN=0.0 if fa is None else fa.F_parallel_N * 1e3,
            F_perp_mN=0.0 if fa is None else fa.F_perp_N * 1e3,
            frequency_hz=self._f_hz,
            rotating=abs(self._f_hz) >= o.rotating_above_hz,
            stalled=self.bot.stalled,
            stalls=self.bot.stalls,
        )

    @property
    def t(self) -> float | None:
        """The latest time the world has reached (None before the first input or query)."""
        return None if self._t0 is None else self._t_latest

    def close(self) -> None:
        """Stop listening to the bus."""
        for unsub in self._unsubscribe:
            unsub()
        self._unsubscribe = []

    # -- integration --------------------------------------------------------------------------
    def _start(self, t: float) -> None:
        self._t0 = float(t)
        self._tc = self._t_latest = float(t)
        self._k = 0

    def _grid_time(self, k: int) -> float:
        assert self._t0 is not None
        return self._t0 + k * self.options.step_s

    def _apply_at(self, t: float) -> None:
        """Commit the state up to the input time ``t`` (or the latest time, if ``t`` is older)."""
        if self._t0 is None:
            self._start(t)
            return
        if t < self._t_latest:
            log.debug("sim_world_input_late", t=t, world_t=self._t_latest)
            t = self._t_latest
        self._commit_to(t)
        self._t_latest = max(self._t_latest, t)

    def _commit_to(self, t: float) -> None:
        dt_grid = self.options.step_s
        eps = 1e-9 * dt_grid
        while t > self._tc + eps:
            if self._idle():
                # held still, nothing due: jump whole grid steps (each would change nothing)
                n = math.floor((t - self._grid_time(self._k)) / dt_grid + 1e-9)
                if n > 0:
                    self._k += n
                    self._tc = self._grid_time(self._k)
                    continue
            t_next = self._grid_time(self._k + 1)
            if t >= t_next - eps:
                self._substep(t_next - self._tc)
                self._tc = t_next
                self._k += 1
                self._on_grid()
            else:
                self._substep(t - self._tc)
                self._tc = t

    def _idle(self) -> bool:
        """Held by friction with nothing left to decay: stepping would change nothing (the OU
        noise is frozen while the field is still, stalls need rotation). Snaps the lag's tail."""
        bot = self.bot
        if self._v_target != 0.0 or bot.stalled or abs(self._f_hz) >= self.options.rotating_above_hz:
            return False
        if abs(bot.v_mm_s) >= 1e-9:
            return False
        bot.v_mm_s = 0.0
        return True

    def _state_at(self, t: float) -> tuple[float, float, float]:
        """(s, v, t) at ``t`` >= latest: commit whole grid steps, then the closed form."""
        if self._t0 is None:
            self._start(t)
        if t < self._t_latest:
            log.debug("sim_world_query_past", t=t, world_t=self._t_latest)
            t = self._t_latest
        self._t_latest = t
        dt_grid = self.options.step_s
        assert self._t0 is not None
        k_floor = math.floor((t - self._t0) / dt_grid + 1e-9)
        t_floor = self._grid_time(k_floor)
        if t_floor > self._tc:
            self._commit_to(t_floor)
        tau = t - self._tc
        if tau <= 0.0:
            return self.bot.s_mm, self.bot.v_mm_s, t
        s, v = self._advance(self.bot.s_mm, self.bot.v_mm_s, tau)
        return s, v, t

    def _advance(self, s: float, v: float, dt: float) -> tuple[float, float]:
        s, v = endobot.lag_advance(s, v, self._v_target, dt, self.options.velocity_lag_s)
        # ends are walls: stop there, keep no velocity into the wall
        if s <= 0.0:
            s, v = 0.0, max(v, 0.0)
        elif s >= self.length_mm:
            s, v = self.length_mm, min(v, 0.0)
        return s, v

    def _substep(self, dt: float) -> None:
        bot = self.bot
        bot.s_mm, bot.v_mm_s = self._advance(bot.s_mm, bot.v_mm_s, dt)
        if bot.stalled:
            bot.stalled_time_s += dt

    def _on_grid(self) -> None:
        """Events at a grid point: stall bookkeeping, a noise draw, geometry and field refresh."""
        o = self.options
        bot = self.bot
        s_prev, s = self._s_grid, bot.s_mm
        rotating = abs(self._f_hz) >= o.rotating_above_hz
        if bot.stalled:
            bot.stall_left_s -= o.step_s
            escaped = abs(s - bot.stall_origin_mm) >= o.stall_escape_mm
            if bot.stall_left_s <= 0.0 or escaped:
                bot.stalled = False
                log.info("sim_stall_end", s_mm=round(s, 3), reason="escaped" if escaped else "timeout", t=self._tc)
        elif rotating:
            spot = next((x for x in o.sticky_spots_mm if s != s_prev and (s_prev - x) * (s - x) <= 0.0), None)
            if spot is not None:
                self._begin_stall(s, "sticky_spot")
            else:
                bot.stall_countdown_s -= o.step_s
                if bot.stall_countdown_s <= 0.0:
                    self._begin_stall(s, "random")
                    bot.stall_countdown_s = self._next_stall_countdown()
        if rotating:  # the noise is the screw's: frozen while the field is still
            bot.noise_mm_s = self._ou_a * bot.noise_mm_s + self._ou_c * self._normal()
        self._s_grid = s
        if self.branching is not None and self.branching.cross(s_prev, s, self._push_direction(), self._tan):
            self.phantom = self.branching.phantom  # same s up to the junction: only the way on changes
            self._build_tables()
            self._s_geometry = math.inf  # force the refresh below
        if abs(s - self._s_geometry) > _GEOMETRY_STEP_MM or bot.stalled != self._stalled_at_target:
            self._refresh_geometry()
            self._retarget()
        else:
            self._v_target = self._v_base + self._noise_gain * bot.noise_mm_s

    def _push_direction(self) -> tuple[float, float, float] | None:
        """Where the rotating field drives the robot (twin frame): chirality * sign(f) * omega_h."""
        if self._field is None or abs(self._f_hz) < self.options.rotating_above_hz:
            return None
        k = self.options.chirality * (1.0 if self._f_hz > 0 else -1.0)
        ax = self._field.sample.rotation_axis
        return (k * ax[0], k * ax[1], k * ax[2])

    def _begin_stall(self, s: float, cause: str) -> None:
        bot = self.bot
        bot.stalled = True
        bot.stalls += 1
        mean = self.options.stall_mean_s
        bot.stall_left_s = float(self._stall_rng.exponential(mean)) if mean > 0.0 else 0.0
        bot.stall_origin_mm = s
        # the robot catches on the wall: it keeps only the stalled share of its speed
        bot.v_mm_s *= self.options.stall_efficiency
        log.info("sim_stall_start", s_mm=round(s, 3), cause=cause, duration_s=round(bot.stall_left_s, 3), t=self._tc)

    def _next_stall_countdown(self) -> float:
        rate_per_s = self.options.stall_rate_per_min / 60.0
        if rate_per_s <= 0.0:
            return math.inf
        return float(self._stall_rng.exponential(1.0 / rate_per_s))

    def _normal(self) -> float:
        if not self._normals:
            # drawn in blocks: one generator call per 4096 steps, same stream every run
            self._normals = self._noise_rng.standard_normal(4096).tolist()[::-1]
        return self._normals.pop()

    # -- geometry, field, target speed --------------------------------------------------------
    def _geometry(self, s: float) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
        x = min(max(s / self._ds, 0.0), len(self._px) - 1.0)
        i = min(int(x), len(self._px) - 2)
        w = x - i
        u = 1.0 - w
        px, py, pz, tx, ty, tz = self._px, self._py, self._pz, self._tx, self._ty, self._tz
        pos = (u * px[i] + w * px[i + 1], u * py[i] + w * py[i + 1], u * pz[i] + w * pz[i + 1])
        a, b, c = u * tx[i] + w * tx[i + 1], u * ty[i] + w * ty[i + 1], u * tz[i] + w * tz[i + 1]
        n = math.sqrt(a * a + b * b + c * c)
        return pos, (a / n, b / n, c / n)

    def _refresh_geometry(self) -> None:
        self._s_geometry = self._s_grid
        self._pos, self._tan = self._geometry(self._s_grid)
        self._refresh_field()

    def _refresh_field(self, same_tangent: bool = False) -> bool:
        """Re-sample the field when the robot or the magnet moved more than the tolerance;
        otherwise only re-measure the cached sample against the current tangent (nothing to do
        when ``same_tangent``: the cached field was related to it). Returns whether the field
        may have changed."""
        if self._magnet_mm is None or self._spin_axis is None:
            self._field = None
            self._field_key = None
            return True
        px, py, pz = self._pos
        mx, my, mz = self._magnet_mm
        ax, ay, az = self._spin_axis
        key = (px, py, pz, mx, my, mz, ax, ay, az)
        old = self._field_key
        tol = self.options.field_tolerance_mm
        if old is not None and self._field is not None:
            d_robot = (px - old[0]) ** 2 + (py - old[1]) ** 2 + (pz - old[2]) ** 2
            d_magnet = (mx - old[3]) ** 2 + (my - old[4]) ** 2 + (mz - old[5]) ** 2
            # an axis turn of da rad moves the field like a displacement of ~da * distance
            reach = self._field.sample.distance_mm
            d_axis = ((ax - old[6]) ** 2 + (ay - old[7]) ** 2 + (az - old[8]) ** 2) * reach * reach
            if max(d_robot, d_magnet, d_axis) <= tol * tol:
                if not same_tangent:
                    self._field = relate_to_tangent(self._field.sample, self._tan)
                return not same_tangent
        o = self.options
        rel = np.array([px - mx, py - my, pz - mz])
        dist = float(np.linalg.norm(rel))
        if dist < 1e-9:
            self._field = None
            self._field_key = None
            return True
        if dist < _MIN_DISTANCE_MM:
            # the magnet body cannot be nearer; keep the direction, cap the field
            rel *= _MIN_DISTANCE_MM / dist
        sample = sample_field(rel, self._spin_axis, o.magnet_moment_Am2, o.robot_moment_Am2, o.field_phases)
        self._field = relate_to_tangent(sample, self._tan)
        self._field_key = key
        return True

    def _retarget(self) -> None:
        """The speed the robot relaxes toward under the current inputs (mm/s): a part fixed
        until the geometry, the inputs or the stall change, plus the gain on the OU noise."""
        o = self.options
        fa = self._field
        b = o.gradient_mobility_mm_s_per_mN
        f_par_mN = 0.0 if fa is None else fa.F_parallel_N * 1e3
        flow = o.flow_coupling * self.flow_mm_s
        self._stalled_at_target = self.bot.stalled
        if abs(self._f_hz) >= o.rotating_above_hz:
            prop = 0.0
            if fa is not None:
                prop = endobot.propulsion_mm_s(
                    self._f_hz, fa.sense, fa.theta_deg, fa.sample.B_min_T,
                    advance_mm_per_turn=o.advance_mm_per_turn, mismatch_exponent=o.mismatch_exponent,
                    chirality=o.chirality, step_out_ref_hz=o.step_out_ref_hz,
                    step_out_ref_T=o.step_out_ref_mT * 1e-3,
                )
            eff = o.stall_efficiency if self.bot.stalled else 1.0
            self._v_base = eff * (prop + flow) + b * f_par_mN
            self._noise_gain = eff
        else:
            f_perp_mN = 0.0 if fa is None else fa.F_perp_N * 1e3
            normal_mN = math.hypot(f_perp_mN, o.weight_mN)  # directions unknown in 1-D: taken perpendicular
            self._v_base = endobot.held_speed_mm_s(b * f_par_mN + flow, b * o.static_friction * normal_mN)
            self._noise_gain = 0.0
        self._v_target = self._v_base + self._noise_gain * self.bot.noise_mm_s


def _finite(v: Any) -> bool:
    """``types.is_finite`` for one value, without its array conversion for a plain number (the
    rotor reports every few ms; the conversion was ~1 % of a bench run)."""
    try:
        return math.isfinite(v)
    except TypeError:
        return is_finite(v)


def get_world(ctx: Any) -> World:
    """The run's one :class:`World`: ``ctx.shared["sim.world"]``, created on first use from
    ``ctx.settings["sim"]`` and subscribed to ``ctx.bus``."""
    world = ctx.shared.get(SHARED_KEY)
    if world is None:
        options = WorldOptions.from_settings(ctx.settings.get("sim"), source=ctx.config_path)
        world = World(options, bus=ctx.bus, source=ctx.config_path)
        ctx.shared[SHARED_KEY] = world
    elif not isinstance(world, World):
        raise TypeError(f"ctx.shared[{SHARED_KEY!r}] holds a {type(world).__name__}, not a World")
    return world
