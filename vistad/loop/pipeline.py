"""The pipeline owns the frame: plugins, executors, validators, deadlines and the output fan-out.

A frame goes daemon -> :meth:`Pipeline.step` -> plugins -> back to the daemon once, as a
:class:`~vistad.types.FrameRecord`. Per frame: validate the frame, detect (on the detector
executor), localize, check the state, actuate (both on the stage executor) when navigating,
validate and dispatch the command to every output, record. The daemon decides what a fault
means (its policy: HOLD, SAFE_STOP, auto-clear); the pipeline only reports, through
``policy.report_fault`` / ``policy.clear``.

**Every wait has a deadline** (:class:`Timeouts`). A stage that has not returned in time is
abandoned: its future stays referenced until it ends, its late result is discarded (counted),
and no new frame enters that stage meanwhile (frames are skipped and counted), so a plugin is
never called from two threads at once. A stuck detector worker PROCESS is killed and a fresh
one spawned. Outputs run on the loop (the FRI client must): their ``submit`` cannot be
preempted, so its deadline is checked after it returns; a submit that blocks for good is the
loop-lag monitor's and the systemd watchdog's to catch (``Daemon.healthy``).

``vistad replay`` runs the same :meth:`step` with no outputs and no supervisor gate.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import concurrent.futures.process
import dataclasses
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Callable, Protocol

import structlog

from vistad import bus as topics
from vistad import logging as vlog
from vistad.checks import check_imaging
from vistad.errors import SafetyError, StageTimeout
from vistad.executors import DaemonThreadExecutor, InlineExecutor
from vistad.loop import detect_process
from vistad.loop.mailbox import LatestMailbox
from vistad.loop.validate import FrameValidator, state_problem, usable_detections
from vistad.protocols import PluginContext, capability
from vistad.loop.offroute import OffRoutePolicy
from vistad.types import Fault, FaultLevel, Frame, FrameRecord, MagnetCommand, NavState

if TYPE_CHECKING:
    from vistad.config import Config
    from vistad.loop.deadline import DeadlineMonitor

log = structlog.get_logger("vistad.pipeline")


def make_context(config: "Config", clock: Any, bus: Any, report_fault: Callable[[Fault], None], shared: dict[str, Any]) -> PluginContext:
    """The plugin context of one config: the twin, the registration (checked), the ROI."""
    from vistad.errors import InputError

    nav = config.navigation
    twin = projection = None
    if nav.twin:
        from vistad.twin.model import Twin

        from vistad.twin.route import navigation_twin  # [navigation] target: the route twin, built here (#17)

        twin = navigation_twin(Twin.load(config.resolve(nav.twin)), nav.target, source=str(config.path), aim_mm=nav.junction_aim_mm)
    if nav.registration:
        from vistad.twin.projection import load_registration, registration_meta

        reg_path = config.resolve(nav.registration)
        projection = load_registration(reg_path, twin=twin)  # the twin in front of the source, or one line naming the file
        rms = registration_meta(reg_path).get("rms_px")
        if isinstance(rms, (int, float)) and rms > nav.max_registration_rms_px:
            raise InputError(
                f"{reg_path}: registration RMS {rms:.2f} px is above navigation.max_registration_rms_px = "
                f"{nav.max_registration_rms_px} px; re-register (vistad register) before navigating"
            )
    roi = tuple(nav.roi_px) if nav.roi_px else None
    return PluginContext(clock=clock, bus=bus, report_fault=report_fault, twin=twin, projection=projection,
                         roi_px=roi, config_path=config.path, settings=dict(config.settings), shared=shared,  # type: ignore[arg-type]
                         effective_config=config.effective())


@dataclass
class PluginHealth:
    """Consecutive and total exceptions of one plugin."""

    name: str
    consecutive: int = 0
    total: int = 0
    last_error: str = ""

    def ok(self) -> None:
        self.consecutive = 0

    def failed(self, exc: BaseException | str) -> None:
        self.consecutive += 1
        self.total += 1
        self.last_error = exc if isinstance(exc, str) else f"{type(exc).__name__}: {exc}"


# -- deadlines --------------------------------------------------------------------------------
@dataclass(frozen=True)
class Timeouts:
    """How long the loop waits on each stage (seconds). Defaults: a detector, localizer or
    actuation call may take 10 frame budgets (at least 0.1 s) but never more than half of
    ``navigation.max_stale_s`` (so the HOLD lands inside max_stale_s of the last processed
    frame); the source may be silent for ``max_stale_s``; an output's submit gets one budget."""

    source_s: float
    detect_s: float
    localize_s: float
    actuate_s: float
    output_s: float
    safe_stop_after: int = 3

    @classmethod
    def from_config(cls, config: "Config") -> "Timeouts":
        d, nav = config.deadline, config.navigation
        budget_s = d.budget_ms / 1000.0
        stage = min(max(10.0 * budget_s, 0.1), max(nav.max_stale_s / 2.0, 0.01))

        def pick(v: float | None, default: float) -> float:
            return float(v) if v is not None else default  # None in the config: derived

        return cls(
            source_s=pick(d.source_timeout_s, max(nav.max_stale_s, 0.01)),
            detect_s=pick(d.detect_timeout_s, stage),
            localize_s=pick(d.localize_timeout_s, stage),
            actuate_s=pick(d.actuate_timeout_s, stage),
            output_s=pick(d.output_timeout_s, budget_s),
            safe_stop_after=d.stage_timeouts_safe_stop_after,
        )


class StageGuard:
    """One waited-on stage: its deadline, the call abandoned at that deadline (if any)."""

    def __init__(self, name: str, plugin: str, timeout_s: float) -> None:
        self.name = name          # "detector", "localizer", "actuation"
        self.plugin = plugin      # "detector.blob"
        self.timeout_s = timeout_s
        self.timeouts = 0
        self.consecutive = 0
        self.late_discarded = 0
        self.abandoned: asyncio.Future | None = None

    @property
    def busy(self) -> bool:
        return self.abandoned is not None and not self.abandoned.done()

    def abandon(self, fut: asyncio.Future) -> None:
        self.timeouts += 1
        self.consecutive += 1
        self.abandoned = fut

        def late(f: asyncio.Future) -> None:
            self.late_discarded += 1
            err = None if f.cancelled() else f.exception()
            log.warning("late_result_discarded", stage=self.name, plugin=self.plugin, error=repr(err) if err else None)

        fut.add_done_callback(late)

    def stats(self) -> dict[str, Any]:
        return {"timeout_s": round(self.timeout_s, 4), "timeouts": self.timeouts, "late_discarded": self.late_discarded}


class LoopPolicy(Protocol):
    """What the pipeline tells the daemon (its fault policy)."""

    def report_fault(self, fault: Fault) -> None: ...

    def clear(self, source: str) -> None: ...

    def finished(self, now: float) -> None: ...

    def recheck(self) -> None: ...


def state_age_s(st: NavState, now: float) -> float:
    """Seconds since ``st``'s last accepted detection, at clock time ``now``; compare with
    ``not age <= limit`` so that a NaN fails closed."""
    return now - st.t + st.stale_age_s


class _Gate(Protocol):
    @property
    def navigating(self) -> bool: ...

    @property
    def state_name(self) -> str: ...


class OpenGate:
    """The gate for ``vistad replay``: never navigating (no command is made)."""

    navigating = False
    state_name = "REPLAY"


@dataclass
class RunCounters:
    frames: int = 0
    frames_processed: int = 0
    frames_rejected: int = 0
    frames_skipped: int = 0
    detections: int = 0
    detections_rejected: int = 0
    commands: int = 0
    commands_rejected: int = 0
    stale_results: int = 0


# -- the pipeline -----------------------------------------------------------------------------
class Pipeline:
    """The plugins of one config, their executors and the per-frame path (``step``)."""

    def __init__(
        self,
        config: "Config",
        ctx: PluginContext,
        *,
        policy: LoopPolicy,
        gate: _Gate = OpenGate(),
        deadline: "DeadlineMonitor | None" = None,
        counters: RunCounters | None = None,
        executor: concurrent.futures.Executor | None = None,
        faults: Any = None,
        outputs: bool = True,
        slots: dict[str, Any] | None = None,
        timer: Callable[[], float] | None = None,
    ) -> None:
        """``executor`` replaces the detector's (and the stage) executor: tests pass an
        :class:`InlineExecutor` for deterministic virtual-time runs. ``faults`` is a
        :class:`vistad.faults.FaultPlan` (simulated bench only) whose wrappers go around the
        configured plugins. ``slots`` gives prebuilt plugins by slot (replay's detector and
        localizer). ``timer`` stamps the stages (default the context's clock; replay measures
        the plugins' own time with a performance counter)."""
        from vistad.safety import CommandValidator

        self.config = config
        self.ctx = ctx
        self.policy = policy
        self.gate = gate
        self.deadline = deadline
        self.counters = counters or RunCounters()
        self.faults = faults
        self._timer = timer or ctx.clock.now
        made = dict(slots or {})
        for slot in ("source", "detector", "localizer", "actuation", "rotor", "imaging"):
            if slot not in made and slot in config.slots:
                made[slot] = config.selection(slot).create(ctx)
        self.source = made.get("source")
        self.detector = made["detector"]
        self.localizer = made["localizer"]
        self.actuation = made.get("actuation")
        self.off_route = OffRoutePolicy(config.navigation.off_route, config.navigation.off_route_retries, ctx.twin)  # #17
        self.rotor = made.get("rotor")
        self.outputs = [s.create(ctx) for s in config.outputs] if outputs else []
        if faults is not None:
            self.source = faults.wrap("source", self.source)
            self.detector = faults.wrap("detector", self.detector)
            self.localizer = faults.wrap("localizer", self.localizer)
            self.actuation = faults.wrap("actuation", self.actuation)
            self.outputs = [faults.wrap("output", o) for o in self.outputs]
            if self.rotor is not None:
                self.rotor = faults.wrap("output", self.rotor)
        self.imaging = made.get("imaging")
        if self.imaging is not None and self.source is not None:
            self._bind_imaging()
        self.arm_outputs = [o for o in self.outputs if capability(o, "output", "controls_arm")]
        self.all_outputs = [*self.outputs, *([self.rotor] if self.rotor is not None and outputs else [])]
        self.paced = bool(capability(self.source, "source", "paced")) if self.source is not None else True
        self.validator = FrameValidator(ctx.projection.image_size if ctx.projection is not None else None)
        self.safety = CommandValidator(config.safety)
        self.mailbox: LatestMailbox[Frame] = LatestMailbox()
        self.detector_health = PluginHealth(f"detector.{self.detector.name}")
        self.localizer_health = PluginHealth(f"localizer.{self.localizer.name}")
        self.hint_health = PluginHealth(f"localizer.{self.localizer.name}.hint")
        self._hysteresis_mm = float(capability(self.localizer, "localizer", "hysteresis_mm"))
        self.timeouts = t = Timeouts.from_config(config)
        self.guards = {
            "detector": StageGuard("detector", self.detector_health.name, t.detect_s),
            "localizer": StageGuard("localizer", self.localizer_health.name, t.localize_s),
            "actuation": StageGuard("actuation", f"actuation.{self.actuation.name}" if self.actuation else "actuation", t.actuate_s),
        }
        self._executor_override = executor
        self.in_process = executor is None and config.daemon.detector_executor == "process"
        self.executor = self._make_detector_executor()
        # localizer + actuation: one thread, so a stage that never returns cannot wedge the loop
        self.stage_executor: concurrent.futures.Executor = (
            executor if executor is not None else DaemonThreadExecutor(max_workers=1, thread_name_prefix="vistad-stage")
        )
        self.state: NavState | None = None
        self.last_command: MagnetCommand | None = None
        self.in_flight: tuple[str, float] | None = None  # (stage, since) while a frame is inside
        self.t_last_processed: float | None = None
        self.output_slow: dict[str, int] = {}
        self._frames_wire: dict[int, float] = {}
        self._abandoned_at: dict[str, float] = {}
        # operator requests that came while the actuation was busy on its thread (an on_state in
        # flight, or one abandoned and still running): the actuation is never called from two
        # threads at once, so they wait for it; the epoch discards the in-flight call's command
        self._epoch = 0
        self._pending_requests: list[tuple[str, int | None]] = []
        self._holding = False   # hold_outputs is running (a SAFE_STOP it raises holds again)
        self._worker_deaths = 0  # detector worker deaths in a row (reset by a detection)
        self._respawn_not_before = 0.0
        self._unsubscribe = ctx.bus.subscribe(topics.WIRE, self.on_wire)

    def _bind_imaging(self) -> None:
        """Refuse an imaging policy the rest of the config cannot serve (check-config's own
        check); hand its gate to the source."""
        im = self.imaging
        check_imaging(self.config, im, self.source, self.localizer)
        im.bind(self.localizer if capability(self.localizer, "localizer", "predicts") else None)
        if capability(self.source, "source", "accepts_pulse_requests"):
            self.source.set_pulse_gate(im.fire)

    def _make_detector_executor(self) -> concurrent.futures.Executor:
        if self._executor_override is not None:
            return self._executor_override
        if self.in_process:
            sel = self.config.selection("detector")
            return detect_process.make_executor(sel.info.cls, sel.options, self.ctx)
        return DaemonThreadExecutor(max_workers=self.config.daemon.detector_threads, thread_name_prefix="vistad-detect")

    # -- lifecycle ------------------------------------------------------------------------
    async def start(self) -> None:
        """Spawn the detector worker (process executor) and start the outputs."""
        if self.in_process:
            await asyncio.get_running_loop().run_in_executor(self.executor, detect_process.ping)
        for out in self.all_outputs:
            await out.start()

    async def close(self, grace_s: float) -> None:
        """Close the outputs, then the source, then the executors (never waits on a stuck stage)."""
        self._unsubscribe()
        self.mailbox.close()
        for out in self.all_outputs:
            try:
                await asyncio.wait_for(out.close(), timeout=grace_s)
            except Exception as e:
                log.error("output_close_failed", output=out.name, error=repr(e))
        if self.source is not None:
            try:
                await asyncio.wait_for(self.source.close(), timeout=grace_s)
            except Exception as e:
                log.error("source_close_failed", error=repr(e))
        if self.imaging is not None:
            self.imaging.close()
        if self._executor_override is None:
            if self.in_process:
                detect_process.kill_workers(self.executor)
            self.executor.shutdown(wait=False, cancel_futures=True)
            self.stage_executor.shutdown(wait=False, cancel_futures=True)

    def stuck_calls(self) -> int:
        """Stage calls abandoned at their deadline that still have not returned (their threads)."""
        return sum(1 for g in self.guards.values() if g.busy)

    def hold_outputs(self, reason: str) -> None:
        """Every output holds (arm still, rotor off); if the last command was spinning, its
        halted copy (rotating false, same pose) goes to the outputs that do not move the arm
        (recordings, streams), so the record shows the rotation stop."""
        if self._holding:
            return
        self._holding = True
        failed: list[str] = []
        try:
            for out in self.all_outputs:
                try:
                    out.hold(reason)
                except Exception as e:
                    log.exception("hold_failed", output=out.name)
                    failed.append(f"{self._label(out)}: hold failed ({type(e).__name__}: {e})")
            self._halt_record(reason)
            # the hold itself is the safety reaction: an output that cannot hold is a SAFE_STOP
            for why in failed:
                self.policy.report_fault(Fault(why.split(":")[0], why, FaultLevel.SAFE_STOP, self.ctx.clock.now(), {"auto_clear": False}))
        finally:
            self._holding = False

    def _halt_record(self, reason: str) -> None:
        last = self.last_command
        if last is None or not last.rotating:
            return
        halted = dataclasses.replace(last, t_issued=self.ctx.clock.now(), rotating=False, frequency_hz=0.0, arm_move=False,
                                     reason=f"hold: {reason}"[:120])
        self.last_command = halted
        for out in self.outputs:
            if out in self.arm_outputs:
                continue
            try:
                out.submit(halted)
            except Exception as e:
                log.error("plugin_failed", plugin=f"output.{out.name}", seq=halted.seq, error=repr(e))

    def outputs_ready(self) -> bool:
        return all(o.ready() for o in self.arm_outputs) and (self.rotor is None or self.rotor.ready())

    def not_ready(self) -> list[str]:
        return [o.name for o in [*self.arm_outputs, *([self.rotor] if self.rotor is not None else [])] if not o.ready()]

    def drive_refusal(self, now: float, fresh: bool = True) -> str | None:
        """Why navigation may not (re)start now, or None: starting and resuming need a fresh,
        initialized state, no stage still stuck on an older frame and ready outputs
        (``fresh=False``: all but the state's age, for a resume that images first)."""
        st = self.state
        if st is None or not st.initialized:
            return "the robot is not localized yet"
        if fresh:
            problem = self.drive_problem(now)
            if problem is not None:
                return problem
        stuck = [g.name for g in self.guards.values() if g.busy]
        if stuck:
            return f"the {', '.join(stuck)} has not returned yet"
        if not self.outputs_ready():
            return f"outputs not ready ({', '.join(self.not_ready())})"
        return None

    def drive_problem(self, now: float, what: str = "resume") -> str | None:
        """Why the newest navigation state may not drive the robot, or None. The same rule as
        the per-frame path: a MEASURED state (a detection in its frame, not a prediction), not
        uncertain, on the route, younger than ``navigation.max_stale_s`` (written so that a NaN
        age fails closed)."""
        st, max_stale_s = self.state, self.config.navigation.max_stale_s
        if st is None or not st.initialized:
            return "the robot is not localized yet"
        age = state_age_s(st, now)
        if not age <= max_stale_s:
            return f"the last accepted detection is {age:.2f} s old (navigation.max_stale_s = {max_stale_s})"
        if st.detection is None:
            return "the newest navigation state is a prediction (no detection in its frame)"
        if st.uncertain:
            return "the navigation state is uncertain"
        # an operator reverse is the way back; a resume (or the automatic recovery) mid-reverse
        # re-issues the policy's reverse (loop/offroute.py); nothing else drives off the route
        if st.off_route and not (what == "reverse" or (what == "resume" and self.off_route.active)):
            return ("the robot is off the route (a branch the route does not take): reverse it out "
                    "([navigation] off_route = \"reverse\" does it by itself) or stop")
        return None

    def processed_age_s(self, now: float, since: float) -> float:
        """Seconds since the last processed frame (or since ``since`` when none yet)."""
        ref = self.t_last_processed if self.t_last_processed is not None else since
        return now - ref

    def stall(self, now: float, since: float) -> Fault | None:
        """A HOLD when no frame was processed for ``navigation.max_stale_s`` (counted from
        ``since`` while none was yet): the stage a frame is stuck in, else "no frame processed"
        (frames do not arrive, or none gets through validation). None while frames get through."""
        age = self.processed_age_s(now, since)
        if age < self.config.navigation.max_stale_s - 1e-9:  # the watchdog wakes at exactly max_stale_s
            return None
        stuck = self.stuck_stage(now)
        if stuck is not None and stuck[0] in self.guards:
            return Fault(stuck[0], f"{stuck[0]} has not returned for {stuck[1]:.2f} s", FaultLevel.HOLD, now, {"auto_clear": False})
        c = self.counters
        return Fault("stale", f"no frame processed for {age:.2f} s ({c.frames} acquired, {c.frames_rejected} rejected)", FaultLevel.HOLD, now, {"auto_clear": True})

    def stuck_stage(self, now: float) -> tuple[str, float] | None:
        """The stage a frame has been waiting on, and for how long (None when none)."""
        for g in self.guards.values():
            if g.busy:
                return g.name, now - self._abandoned_at.get(g.name, now)
        if self.in_flight is not None:
            stage, since = self.in_flight
            return stage, now - since
        return None

    # -- the frame ------------------------------------------------------------------------
    async def step(self, frame: Frame) -> FrameRecord | None:
        """One frame through the plugins; the record, or None when the frame went no further
        (rejected, skipped behind an abandoned stage, or a stage failed)."""
        now = self._timer
        vlog.bind_frame(frame.seq)
        t0 = now()
        if self.validator.check(frame, self.ctx.clock.now(), self.config.navigation.max_stale_s) is not None:
            self.counters.frames_rejected += 1
            return None
        if any(g.busy for g in self.guards.values()):
            self.counters.frames_skipped += 1  # a stage is still stuck on an older frame
            return None
        if self._pending_requests:
            self._apply_pending(self.ctx.clock.now())
        if self.in_process and self.ctx.clock.now() < self._respawn_not_before:
            self.counters.frames_skipped += 1  # the detector worker keeps dying: respawns back off
            return None
        try:
            self.in_flight = ("detector", t0)
            try:
                hint = self.localizer.hint(frame.t_acquired)
                self.hint_health.ok()
            except Exception as e:  # a localizer bug: detect without a hint (a full search); repeated: HOLD
                self._plugin_failed(self.hint_health, e, frame)
                hint = None
            if self.faults is not None:
                self.faults.current_frame = frame.seq
            try:
                if self.in_process:  # an injected detector/worker fault travels with the frame
                    directive = None if self.faults is None else self.faults.worker_directive(t0, frame.seq)
                    raw = await self._call(self.guards["detector"], self.executor, detect_process.detect, frame.image, hint, directive)
                else:
                    raw = await self._call(self.guards["detector"], self.executor, self.detector.detect, frame.image, hint)
                cands, dropped = usable_detections(raw, frame.image.shape)
            except StageTimeout as e:
                self._stage_timed_out(self.guards["detector"], e)
                return None
            except Exception as e:  # the plugin's exception, a dead worker, or a wrong return type
                self._detector_failed(frame, e)
                return None
            self.detector_health.ok()
            self._worker_deaths = 0
            if dropped:
                self.counters.detections_rejected += dropped
                log.warning("detections_rejected", seq=frame.seq, count=dropped, reason="non-finite, outside the image or not a Detection")
            t1 = now()
            self.in_flight = ("localizer", t1)
            try:
                state = await self._call(self.guards["localizer"], self.stage_executor, self.localizer.update, frame.seq, frame.t_acquired, cands)
                problem = None if state is None else state_problem(state, self.ctx.twin, frame, self._hysteresis_mm)
            except StageTimeout as e:
                self._stage_timed_out(self.guards["localizer"], e)
                return None
            except Exception as e:
                self._plugin_failed(self.localizer_health, e, frame)
                return None
            if problem is not None:
                self._plugin_failed(self.localizer_health, problem, frame)
                return None
            self.localizer_health.ok()
            t2 = now()
            self.counters.frames_processed += 1
            self.t_last_processed = t2
            if cands:
                self.counters.detections += 1
            command, stale = None, False
            if state is not None:
                self.state = state
                self.ctx.bus.publish(topics.STATE, state)
                self._check_state_health(state)
                self.policy.recheck()  # a HOLD cause whose clearing waited for a drivable state
                # commands come from MEASURED states only: a state without a detection in this
                # frame (a prediction, a stale hold-over) never drives the actuation
                if self.gate.navigating and state.initialized and state.detection is not None and self.actuation is not None:
                    if self.deadline is not None and self.deadline.is_stale(frame.t_acquired, t2):
                        stale = True
                        self.counters.stale_results += 1
                        log.debug("result_stale", seq=frame.seq, age_ms=round((t2 - frame.t_acquired) * 1000, 2))
                    else:
                        self.in_flight = ("actuation", t2)
                        epoch = self._epoch
                        # the actuation's command; never one from an off-route state but the policy's reverse (loop/offroute.py)
                        command = await self.off_route.command(state, t2, self._actuate, self.actuation)
                        command, stale = self._after_actuation(command, epoch, frame, now())
            t3 = now()
            self.in_flight = ("output", t3)
            if command is not None and not self.dispatch(command):
                command = None
            t4 = now()
        finally:
            self.in_flight = None
        if self._pending_requests:
            self._apply_pending(self.ctx.clock.now())
        stages = {
            "queue": (t0 - frame.t_acquired) * 1000.0,
            "detect": (t1 - t0) * 1000.0,
            "localize": (t2 - t1) * 1000.0,
            "actuate": (t3 - t2) * 1000.0,
            "output": (t4 - t3) * 1000.0,
            "end_to_end": (t4 - frame.t_acquired) * 1000.0,
        }
        if self.deadline is not None:
            self.deadline.record(stages, t4)
            if self.deadline.recovered():
                self.policy.clear("deadline")
        if self.actuation is not None and self.actuation.done and self.gate.navigating:
            self.policy.finished(t4)
        record = FrameRecord(
            seq=frame.seq, t_acquired=frame.t_acquired, detection=state.detection if state else (cands[0] if cands else None),
            state=state, command=command, latency_ms=stages, supervisor_state=self.gate.state_name,
            stale=stale, truth=frame.truth, candidates=len(cands),
        )
        self.record(record)
        log.debug("frame", candidates=len(cands), milestone=state.milestone if state else None, e2e_ms=round(stages["end_to_end"], 3))
        return record

    async def _call(self, guard: StageGuard, executor: concurrent.futures.Executor, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on ``executor`` within ``guard.timeout_s``; StageTimeout (call abandoned)."""
        if isinstance(executor, InlineExecutor):
            result = fn(*args)  # deterministic tests: no thread, no timer
            guard.consecutive = 0
            return result
        fut = asyncio.get_running_loop().run_in_executor(executor, fn, *args)
        done, _ = await asyncio.wait({fut}, timeout=guard.timeout_s)
        if not done:
            self._abandoned_at[guard.name] = self.ctx.clock.now()
            guard.abandon(fut)
            raise StageTimeout(f"{guard.name} has not returned for {guard.timeout_s:.2f} s")
        guard.consecutive = 0
        return fut.result()

    def _after_actuation(self, command: MagnetCommand | None, epoch: int, frame: Frame, now: float) -> tuple[MagnetCommand | None, bool]:
        """The actuation's command if it may still go out, and whether it was too late. While
        the actuation ran on its thread the operator may have paused, stopped, reversed (a
        request: ``epoch`` moved on) or a fault held: then the command is dropped, as is one from
        a frame older than the budget (the actuation believes it went out, so the run HOLDs and
        the automatic recovery re-plans from a fresh frame)."""
        if command is None:
            return None, False
        if epoch != self._epoch or not self.gate.navigating:
            log.info("command_superseded", seq=command.seq, reason="a request or a fault came while the actuation ran")
            return None, False
        if self.deadline is not None and self.deadline.is_stale(frame.t_acquired, now):
            self.counters.stale_results += 1
            age_ms = (now - frame.t_acquired) * 1000.0
            log.warning("command_stale", seq=command.seq, age_ms=round(age_ms, 2))
            self.policy.report_fault(Fault("deadline", f"command {command.seq} from a frame {age_ms:.0f} ms old not sent (budget {self.deadline.policy.budget_ms:g} ms)",
                                           FaultLevel.HOLD, now, {"auto_clear": True}))
            return None, True
        return command, False

    async def _actuate(self, state: NavState, now: float) -> MagnetCommand | None:
        name = f"actuation.{self.actuation.name}"
        try:
            cmd = await self._call(self.guards["actuation"], self.stage_executor, self.actuation.on_state, state, now)
        except StageTimeout as e:
            self._stage_timed_out(self.guards["actuation"], e)
            return None
        except Exception as e:
            log.error("plugin_failed", plugin=name, error=repr(e))
            self.policy.report_fault(Fault(name, f"raised {type(e).__name__}: {e}", FaultLevel.HOLD, now))
            return None
        if cmd is not None and not isinstance(cmd, MagnetCommand):
            self.policy.report_fault(Fault(name, f"returned {type(cmd).__name__}, expected a MagnetCommand", FaultLevel.HOLD, now, {"auto_clear": False}))
            return None
        return cmd

    # -- faults the pipeline sees ---------------------------------------------------------
    def _stage_timed_out(self, guard: StageGuard, e: StageTimeout) -> None:
        now = self.ctx.clock.now()
        log.error("stage_timeout", stage=guard.name, plugin=guard.plugin, timeout_s=guard.timeout_s, consecutive=guard.consecutive)
        limit = self.timeouts.safe_stop_after
        level = FaultLevel.SAFE_STOP if guard.consecutive >= limit else FaultLevel.HOLD
        reason = f"{e} (call abandoned; {guard.consecutive} in a row)"
        if guard.name == "detector" and self.in_process:
            reason += "; worker process killed and respawned"
            self.respawn_worker()
        if guard.name == "localizer":
            guard.abandoned.add_done_callback(lambda _f: self.localizer.reset())  # its state is suspect
        self.policy.report_fault(Fault(guard.name, reason, level, now, {"auto_clear": False, "stage": guard.name}))

    def kill_worker(self) -> list[int]:
        """SIGKILL the detector worker process (an injected fault); the next detect call finds
        the pool broken and respawns it. The pids killed (none without a worker process)."""
        return detect_process.kill_workers(self.executor) if self.in_process else []

    def respawn_worker(self) -> None:
        """Kill the detector worker process and start a fresh one (frames skip until it is up)."""
        old = self.executor
        detect_process.kill_workers(old)
        old.shutdown(wait=False, cancel_futures=True)
        self.executor = self._make_detector_executor()
        fut = asyncio.get_running_loop().run_in_executor(self.executor, detect_process.ping)
        g = self.guards["detector"]
        g.abandoned = fut  # busy until the new worker answers
        self._abandoned_at["detector"] = self.ctx.clock.now()
        log.warning("detector_worker_respawned")

    def _detector_failed(self, frame: Frame, e: BaseException) -> None:
        if isinstance(e, concurrent.futures.process.BrokenProcessPool):
            self.detector_health.failed("worker process died")
            self._worker_deaths += 1
            n, now = self._worker_deaths, self.ctx.clock.now()
            log.error("detector_worker_died", seq=frame.seq, in_a_row=n)
            if n >= self.timeouts.safe_stop_after:
                self.policy.report_fault(Fault("detector", f"detector worker process died {n} times in a row; not respawned", FaultLevel.SAFE_STOP, now, {"auto_clear": False}))
                self._respawn_not_before = float("inf")
                return
            self.policy.report_fault(Fault("detector", f"detector worker process died ({n} in a row); respawned", FaultLevel.HOLD, now, {"auto_clear": False}))
            # a worker that dies on every call would otherwise load a model per frame, for ever
            self._respawn_not_before = now + min(8.0, 0.5 * 2 ** (n - 1))
            self.respawn_worker()
            return
        self._plugin_failed(self.detector_health, e, frame)

    def _plugin_failed(self, health: PluginHealth, e: BaseException | str, frame: Frame) -> None:
        health.failed(e)
        log.error("plugin_failed", plugin=health.name, seq=frame.seq, error=health.last_error)
        hold_after = self.config.deadline.plugin_errors_hold_after
        if health.consecutive >= hold_after:
            self.policy.report_fault(Fault(health.name, f"{health.consecutive} consecutive failures ({health.last_error})", FaultLevel.HOLD, self.ctx.clock.now(), {"auto_clear": False}))

    def _check_state_health(self, state: NavState) -> None:
        nav = self.config.navigation
        now = self.ctx.clock.now()
        if state.stale_age_s > nav.max_stale_s:
            if self.gate.navigating:
                self.policy.report_fault(Fault("stale", f"no accepted detection for {state.stale_age_s:.2f} s", FaultLevel.HOLD, now, {"auto_clear": True}))
        else:
            self.policy.clear("stale")
        if state.uncertain:
            if self.gate.navigating:
                self.policy.report_fault(Fault("localizer", "navigation state uncertain", FaultLevel.HOLD, now, {"auto_clear": True}))
        else:
            self.policy.clear("localizer")
        off = self.off_route.fault(state, now)  # a wrong turn at a junction (route twins, #17): HOLD, or SAFE_STOP once reversing failed
        if off is not None and self.gate.navigating:
            self.policy.report_fault(off)

    # -- commands -------------------------------------------------------------------------
    def on_request(self, what: str, now: float, goal: int | None = None) -> None:
        """The actuation's answer to an operator request the supervisor allowed: start and
        resume commands go out only when the supervisor navigates (a resume back into PAUSED
        sends nothing); reverse and goal ones only while navigating (else the actuation just
        remembers them); pause stops the spin at once; stop holds every output. While the
        actuation is busy on its thread the request waits for it (pause and stop hold the
        outputs at once) and the busy call's command is dropped."""
        if self.actuation is None:
            if what in ("stop", "pause"):
                self.hold_outputs(f"{what} requested")
            return
        self._epoch += 1
        if self._actuation_busy():
            self._pending_requests.append((what, goal))
            if what in ("stop", "pause"):
                self.hold_outputs(f"{what} requested")
            log.info("request_deferred", request=what, reason="the actuation is still computing")
            return
        self._request(what, now, goal)

    def _actuation_busy(self) -> bool:
        return self.guards["actuation"].busy or (self.in_flight is not None and self.in_flight[0] == "actuation")

    def _apply_pending(self, now: float) -> None:
        if self._actuation_busy():
            return
        pending, self._pending_requests = self._pending_requests, []
        for what, goal in pending:
            self._request(what, now, goal)

    def _request(self, what: str, now: float, goal: int | None) -> None:
        name = f"actuation.{self.actuation.name}"
        try:
            if what == "stop":
                try:
                    self.off_route.abort("stop requested")
                    self.actuation.request("stop", self.state, now)
                finally:
                    self.hold_outputs("stop requested")
                return
            # loop/offroute.py: numbered; no forward resume mid-reverse
            cmd = self.off_route.request(self.actuation, what, self.state, now, goal=goal)
        except Exception as e:  # a plugin bug: nothing may keep moving on it
            log.error("plugin_failed", plugin=name, request=what, error=repr(e))
            self.hold_outputs(f"{what}: the actuation failed")
            self.policy.report_fault(Fault(name, f"request({what}) raised {type(e).__name__}: {e}", FaultLevel.HOLD, now, {"auto_clear": False}))
            return
        if cmd is None:
            if what == "pause":
                self.hold_outputs("pause requested")  # no halt command: hold instead
            return
        if what == "pause":
            if cmd.rotating:  # a pause that keeps spinning is a plugin bug
                self.hold_outputs("pause requested")
                self.policy.report_fault(Fault(name, f"request(pause) returned a rotating command {cmd.seq}", FaultLevel.HOLD, now, {"auto_clear": False}))
                return
            self.dispatch(cmd, force=True)
        elif self.gate.navigating:
            self.dispatch(cmd)

    def resettable_outputs(self) -> list[Any]:
        """Outputs that latch their own faults (a CiA 402 drive): an acknowledge resets them."""
        return [o for o in self.all_outputs if capability(o, "rotor" if o is self.rotor else "output", "acknowledges_faults")]

    def dispatch(self, cmd: MagnetCommand, force: bool = False) -> bool:
        """Validate and hand a command to every output. False if it was refused."""
        clock = self.ctx.clock
        if not force and not self.gate.navigating:
            return False
        last = self.last_command
        if last is not None and isinstance(cmd.seq, int) and cmd.seq <= last.seq:
            # made before a newer command went out (a request raced a frame): out of order
            log.warning("command_out_of_order", seq=cmd.seq, after=last.seq)
            return False
        try:
            self.safety.validate(cmd, self.state)
        except SafetyError as e:
            self.counters.commands_rejected += 1
            log.error("command_rejected", seq=cmd.seq, reason=str(e))
            self.policy.report_fault(Fault("safety", str(e), FaultLevel.HOLD, clock.now(), {"auto_clear": False}))
            return False
        self.counters.commands += 1
        self.last_command = cmd
        log.info("command", **cmd.to_json())
        # the leg's goal first, so that a subscriber (adaptive imaging's "near the goal") sees
        # the goal this command drives toward when the command arrives
        self.ctx.bus.publish(topics.GOAL, capability(self.actuation, "actuation", "goal") if self.actuation is not None else None)
        self.ctx.bus.publish(topics.COMMAND, cmd)
        for out in self.all_outputs:
            if not self._submit(out, cmd):
                # that output is suspect and the run holds: the outputs after it (the rotor is
                # last) must not get the command that the hold just stopped
                self.hold_outputs(f"{self._label(out)} failed")
                break
        self._frames_wire[cmd.seq] = self._frame_time(cmd.frame_seq)
        if len(self._frames_wire) > 64:  # outputs that never report the wire (null, pose stream)
            self._frames_wire.pop(next(iter(self._frames_wire)))
        return True

    def _submit(self, out: Any, cmd: MagnetCommand) -> bool:
        """``out.submit(cmd)``; False (and a HOLD) when it raised or took longer than its deadline."""
        clock = self.ctx.clock
        name = self._label(out)
        t0 = clock.now()
        try:
            out.submit(cmd)
        except Exception as e:  # an output bug: that output is suspect, hold everything
            log.error("plugin_failed", plugin=name, seq=cmd.seq, error=repr(e))
            self.policy.report_fault(Fault(name, f"submit raised {type(e).__name__}: {e}", FaultLevel.HOLD, clock.now(), {"auto_clear": False}))
            return False
        took = clock.now() - t0
        if took > self.timeouts.output_s:
            self.output_slow[name] = self.output_slow.get(name, 0) + 1
            self.policy.report_fault(Fault(name, f"submit took {took * 1000:.0f} ms (deadline {self.timeouts.output_s * 1000:.0f} ms)", FaultLevel.HOLD, clock.now(), {"auto_clear": False}))
            return False
        return True

    def record(self, record: FrameRecord) -> None:
        """The record to the bus and every output's ``record`` (a recorder that fails holds)."""
        self.ctx.bus.publish(topics.RECORD, record)
        for out in self.all_outputs:
            try:
                out.record(record)
            except Exception as e:  # a recorder's failure must not stop the loop, nor pass unseen
                name = self._label(out)
                log.error("plugin_failed", plugin=name, seq=record.seq, error=repr(e))
                self.policy.report_fault(Fault(name, f"record raised {type(e).__name__}: {e}", FaultLevel.HOLD, self.ctx.clock.now(), {"auto_clear": False}))

    def _label(self, out: Any) -> str:
        """"rotor.sim", "output.fri": how faults and logs name an output."""
        return f"{'rotor' if out is self.rotor else 'output'}.{out.name}"

    def _frame_time(self, frame_seq: int) -> float:
        st = self.state
        return st.t if st is not None and st.seq == frame_seq else self.ctx.clock.now()

    def on_wire(self, value: tuple[int, float]) -> None:
        """An output reports the first datagram carrying command ``seq`` left at ``t_sent``."""
        seq, t_sent = value
        t_acq = self._frames_wire.pop(seq, None)
        if t_acq is not None and self.deadline is not None:
            self.deadline.add_sample("wire", (t_sent - t_acq) * 1000.0)

    def stats(self) -> dict[str, Any]:
        return {g.name: g.stats() for g in self.guards.values()} | {"frames_skipped": self.counters.frames_skipped, "output_slow": dict(self.output_slow)}

