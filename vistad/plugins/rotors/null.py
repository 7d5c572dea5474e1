"""The "null" rotor: takes magnet spin commands, drives nothing, reports the spin it was told.

For replays and hardware-free dry runs: the supervisor and the status API see
:class:`~vistad.types.RotorTelemetry` on :data:`vistad.bus.ROTOR` as from a real motor
driver, without anything turning. The spin follows commands at once (no ramp); the simulated
motor (``vistad.plugins.rotors.sim``) is the same rotor with a spin-up ramp.

Sign convention (vistad.twin.magnet): spinning the motor POSITIVELY (right-handed) about the
command's ``spin_axis`` turns the field at the robot positively about ``field_axis`` when
``spin_axis = spin_axis_for(robot - magnet, field_axis)``. The robot must travel along
``field_axis * sense``, and ``motor_sign`` is -1 where the actuation chose the opposite motor
axis (a radial placement reverses the field's sense), so the motor turns about ``spin_axis``
with sign ``sense * motor_sign`` at ``frequency_hz`` while ``rotating``.

The motor itself turns about the magnet's PHYSICAL axis, the tool +z that the arm output reports
in :class:`~vistad.types.ArmTelemetry` (``magnet_spin_axis``). The arm may hold the magnet with
that axis along ``-spin_axis`` (a shorter turn; the magnet is symmetric), so the published
``sign`` is about the physical axis: ``sense * motor_sign * flip`` with ``flip`` = the sign of
(physical axis · commanded spin_axis), followed live as the arm turns.
"""

from __future__ import annotations

import asyncio
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import structlog

from vistad import bus as topics
from vistad.hookspecs import hookimpl
from vistad.protocols import PluginContext
from vistad.types import Fault, FaultLevel, FrameRecord, MagnetCommand, RotorTelemetry

log = structlog.get_logger(__name__)


def spin_command_ok(command: MagnetCommand) -> bool:
    """What every rotor checks before it spins: a finite, non-negative frequency and a sense and
    motor sign of +-1 (a command that fails is counted as rejected and not applied)."""
    f = command.frequency_hz
    return (isinstance(f, (int, float)) and math.isfinite(f) and f >= 0.0
            and int(command.sense) in (1, -1) and command.motor_sign in (1, -1))


class SpinProfile:
    """The motor's signed frequency (Hz, + = positive about the spin axis) as a function of
    time: a straight ramp from the value at the last change toward the target at ``rate``
    Hz/s (``math.inf`` = a step). Pure function of time, so telemetry and stats agree
    whenever they are read."""

    def __init__(self, t: float = 0.0) -> None:
        self.t0 = t
        self.f0 = 0.0
        self.target = 0.0
        self.rate = math.inf

    def at(self, t: float) -> float:
        gap = self.target - self.f0
        if gap == 0.0 or self.rate == math.inf:
            return self.target
        step = self.rate * max(0.0, t - self.t0)
        # (within a nano-hertz counts as arrived: clock sums are not exact)
        return self.target if step >= abs(gap) - 1e-9 else self.f0 + math.copysign(step, gap)

    def set(self, t: float, target: float, rate: float) -> None:
        self.f0 = self.at(t)
        self.t0 = t
        self.target = target
        self.rate = rate

    def settled(self, t: float) -> bool:
        return self.at(t) == self.target


class NullRotor:
    """Rotor that accepts commands and does nothing physical (kind "rotor", name "null").

    Publishes :class:`RotorTelemetry` (``frequency_hz`` >= 0, ``sign`` about the spin axis,
    ``on``) at every change and every ``1 / publish_hz`` seconds on the injected clock.
    Commands with a non-finite or negative frequency, or a sense / motor sign other than +1/-1,
    are rejected (counted, a WARN fault) and change nothing; frequencies above
    ``max_frequency_hz`` are clamped to it (counted).
    """

    name: ClassVar[str] = "null"
    # nothing physical turns (nor in the sim rotor): vistad.config.real_hardware allows the
    # bench's start = "auto" only when every rotor and arm output declares this
    simulated: ClassVar[bool] = True
    kind: ClassVar[str] = "rotor"

    @dataclass(frozen=True)
    class Options:
        publish_hz: float = field(default=50.0, metadata={"min": 1.0, "max": 1000.0, "help": "telemetry rate"})
        max_frequency_hz: float = field(
            default=20.0, metadata={"min": 0.0, "help": "commands above this are clamped to it"}
        )

    def __init__(self, options: NullRotor.Options, ctx: PluginContext) -> None:
        self.options = options
        self.ctx = ctx
        self._profile = SpinProfile()
        self._last_sign = 1
        self._on = False
        self._task: asyncio.Task[None] | None = None
        self._counts = {"commands": 0, "rejected": 0, "clamped": 0, "holds": 0, "published": 0, "axis_flips": 0}
        # The motor turns about the magnet's PHYSICAL axis (the tool +z the arm reports). The arm
        # output may align that axis with -spin_axis when the turn is shorter; then the motor
        # must turn the other way for the field at the robot to keep its sense.
        self._cmd_axis: tuple[float, float, float] | None = None
        self._cmd_hz = 0.0
        self._cmd_sign = 1
        self._flip = 1
        self._unsubscribe = None

    # -- ramp rates (the sim rotor overrides these) ---------------------------------------------
    def _rate_hz_s(self) -> float:
        return math.inf

    def _hold_rate_hz_s(self) -> float:
        return math.inf

    # -- Output protocol -------------------------------------------------------------------------
    async def start(self) -> None:
        if self._task is None:
            now = self.ctx.clock.now()
            self._profile = SpinProfile(now)
            self._publish()
            self._task = asyncio.get_running_loop().create_task(self._run(now), name=f"rotor-{self.name}")
            self._unsubscribe = self.ctx.bus.subscribe(topics.ARM, self._on_arm)
            log.info("rotor_started", rotor=self.name, publish_hz=self.options.publish_hz)

    def _on_arm(self, arm) -> None:
        """Follow which way the physical magnet axis points relative to the commanded one."""
        axis = getattr(arm, "magnet_spin_axis", None)
        if axis is None or self._cmd_axis is None:
            return
        d = axis[0] * self._cmd_axis[0] + axis[1] * self._cmd_axis[1] + axis[2] * self._cmd_axis[2]
        flip = -1 if d < 0.0 else 1
        if flip != self._flip:
            self._flip = flip
            self._counts["axis_flips"] += 1
            # re-sign only a spin that is running now: never re-energise a held or stopped motor
            if self._cmd_hz > 0.0 and self._profile.target != 0.0:
                sign = self._cmd_sign * flip
                self._last_sign = sign
                self._profile.set(self.ctx.clock.now(), sign * self._cmd_hz, self._rate_hz_s())
                self._publish()

    def submit(self, command: MagnetCommand) -> None:
        self._counts["commands"] += 1
        f = command.frequency_hz
        sense = int(command.sense)
        if not spin_command_ok(command):
            self._counts["rejected"] += 1
            log.warning(
                "rotor_command_rejected", rotor=self.name, seq=command.seq, frequency_hz=f, sense=sense,
                motor_sign=command.motor_sign,
            )
            self.ctx.report_fault(
                Fault(
                    source=f"rotor.{self.name}", reason="bad_command", level=FaultLevel.WARN, t=self.ctx.clock.now(),
                    detail={"seq": command.seq, "frequency_hz": f, "sense": sense, "motor_sign": command.motor_sign},
                )
            )
            return
        if f > self.options.max_frequency_hz:
            self._counts["clamped"] += 1
            log.warning("rotor_frequency_clamped", rotor=self.name, frequency_hz=f, max_hz=self.options.max_frequency_hz)
            f = self.options.max_frequency_hz
        self._cmd_axis = tuple(float(x) for x in command.spin_axis)  # type: ignore[assignment]
        arm = self.ctx.bus.latest(topics.ARM)
        if arm is not None:
            self._on_arm(arm)
        self._cmd_sign = sense * command.motor_sign
        sign = self._cmd_sign * self._flip
        now = self.ctx.clock.now()
        self._cmd_hz = float(f) if command.rotating else 0.0
        if command.rotating and f > 0.0:
            self._last_sign = sign
            self._on = True
            self._profile.set(now, sign * float(f), self._rate_hz_s())
        else:
            self._profile.set(now, 0.0, self._rate_hz_s())
        log.debug("rotor_command", rotor=self.name, seq=command.seq, frequency_hz=f, sign=sign, rotating=command.rotating)
        self._publish()

    def record(self, record: FrameRecord) -> None:
        """Nothing to record: the rotor's state goes out as telemetry."""

    def hold(self, reason: str) -> None:
        self._counts["holds"] += 1
        self._cmd_hz = 0.0  # a hold forgets the commanded spin: only a new command restarts it
        self._profile.set(self.ctx.clock.now(), 0.0, self._hold_rate_hz_s())
        log.info("rotor_hold", rotor=self.name, reason=reason)
        self._publish()

    def ready(self) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        now = self.ctx.clock.now()
        f = self._profile.at(now)
        return {
            **self._counts,
            "frequency_hz": abs(f),
            "sign": self._sign(f),
            "target_hz": abs(self._profile.target),
            "on": self._is_on(now),
        }

    async def close(self) -> None:
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._profile.set(self.ctx.clock.now(), 0.0, math.inf)
        self._on = False
        self._publish()
        log.info("rotor_closed", rotor=self.name, **self._counts)

    # -- telemetry -------------------------------------------------------------------------------
    def telemetry(self) -> RotorTelemetry:
        """The motor's state now."""
        now = self.ctx.clock.now()
        f = self._profile.at(now)
        return RotorTelemetry(t=now, frequency_hz=abs(f), sign=self._sign(f), on=self._is_on(now))

    def _sign(self, f: float) -> int:
        return self._last_sign if f == 0.0 else (1 if f > 0.0 else -1)

    def _is_on(self, now: float) -> bool:
        # on while turning or told to turn; off once a stop has run down
        if self._on and self._profile.target == 0.0 and self._profile.settled(now):
            self._on = False
        return self._on

    def _publish(self) -> None:
        self._counts["published"] += 1
        self.ctx.bus.publish(topics.ROTOR, self.telemetry())

    async def _run(self, t_start: float) -> None:
        period = 1.0 / self.options.publish_hz
        clock = self.ctx.clock
        t_next = t_start
        while True:
            t_next += period
            await clock.sleep_until(t_next)
            now = clock.now()
            if now - t_next > period:  # the loop was held up: resume the beat, no burst
                t_next = now
            self._publish()


@hookimpl
def vistad_register_rotors() -> list[type]:
    return [NullRotor]
