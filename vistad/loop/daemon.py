"""The daemon: one process, one event loop, the whole closed loop.

``Daemon.serve()`` is awaitable (tests drive it directly, in virtual time); ``run()`` owns the
loop (uvloop by name from config), installs the signal handlers and returns the exit code.

Tasks:
  acquisition   source.frames() -> latest-frame mailbox (stale frames dropped, counted)
  perception    mailbox -> detector (bounded executor) -> localizer -> actuation -> outputs
  watchdog      stale detection stream, output readiness, auto-start, run limits (10 Hz)
  status        one info line per interval (fps, latency, drops, state)
  loop-lag      event-loop lag monitor
Shutdown order: stop intake, drain perception (grace), command the actuator to a safe state
(rotation off, arm held), close outputs, close the source, shut the executor down.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import math
import signal
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import structlog

from vistad import __version__, bus as topics
from vistad import logging as vlog
from vistad.bus import Bus
from vistad.clock import Clock, LoopClock, MonotonicClock
from vistad.executors import InlineExecutor  # noqa: F401  (re-exported for tests)
from vistad.config import Config
from vistad.errors import ConfigError, InputError, SafetyError
from vistad.loop import detect_process
from vistad.loop.deadline import DeadlineMonitor, DeadlinePolicy, LoopLagMonitor
from vistad.loop.mailbox import LatestMailbox
from vistad.loop.pipeline import FrameValidator, Perception
from vistad.loop.supervisor import State, Supervisor, Transition, TransitionError
from vistad.protocols import PluginContext
from vistad.types import Fault, FaultLevel, Frame, FrameRecord, MagnetCommand, NavState

log = structlog.get_logger("vistad.daemon")

AUTO_CLEAR_SOURCES = {"deadline", "stale", "localizer"}


@dataclass
class RunCounters:
    frames: int = 0
    frames_processed: int = 0
    frames_rejected: int = 0
    detections: int = 0
    commands: int = 0
    commands_rejected: int = 0
    stale_results: int = 0
    faults: dict[str, int] = field(default_factory=dict)


class Daemon:
    def __init__(
        self,
        config: Config,
        *,
        clock: Clock | None = None,
        shared: dict[str, Any] | None = None,
        executor: concurrent.futures.Executor | None = None,
        services: list[Any] | None = None,
        extra_plugins: tuple[Any, ...] = (),
    ) -> None:
        """``executor`` replaces the daemon's detector thread pool (tests pass an
        :class:`InlineExecutor` for fully deterministic virtual-time runs)."""
        self.config = config
        self._executor_override = executor
        self.services = list(services or [])  # objects with async start(daemon) / stop()
        self._extra_plugins = extra_plugins  # plugin objects a reload must register again
        self._tasks: list[asyncio.Task] = []
        self.clock: Clock = clock or LoopClock()
        self.bus = Bus()
        self.session_id = vlog.new_session_id()
        self.counters = RunCounters()
        self.supervisor = Supervisor(self.clock.now, self._on_transition)
        self.deadline = DeadlineMonitor(
            DeadlinePolicy(config.deadline.budget_ms, config.deadline.tolerance_ms, config.deadline.hold_after_misses, config.deadline.safe_stop_after_misses),
            self.report_fault,
            window=config.deadline.window,
        )
        self._shared = shared if shared is not None else {}
        self._stop = asyncio.Event()
        self.result = "running"
        self.state: NavState | None = None
        self.last_command: MagnetCommand | None = None
        self.t_started: float | None = None
        self.t_nav_start: float | None = None
        self.t_done: float | None = None
        self._t_last_frame: float | None = None
        self._source_ended = False
        self._frames_wire: dict[int, float] = {}
        self.ctx: PluginContext | None = None
        self.summary: dict[str, Any] | None = None
        self.lag: LoopLagMonitor | None = None
        self._status_t0: float | None = None
        self._status_frames0 = 0

    # -- public control ----------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            log.info("daemon_stopping", reason=reason)
            if self.result == "running":
                self.result = "stopped"
            self._stop.set()

    def request(self, what: str, goal: int | None = None) -> str:
        """An operator request (arm/start/pause/resume/reverse/stop/acknowledge/goal).

        Returns the resulting supervisor state; raises TransitionError when not allowed.
        """
        now = self.clock.now()
        if what in ("reverse", "goal"):
            if self.supervisor.state not in (State.NAVIGATING, State.PAUSED, State.ARMED):
                raise TransitionError(f"cannot {what} while {self.supervisor.state.value}")
            cmd = self.actuation.request(what, self.state, now, goal=goal)
            if cmd is not None and self.supervisor.state is State.NAVIGATING:
                self._dispatch(cmd)
            return self.supervisor.state.value
        if what in ("start", "resume"):
            self._check_can_drive(what, now)
        self.supervisor.request(what)
        if what == "acknowledge":
            self.deadline.acknowledge()
        if what in ("start", "resume"):
            if self.t_nav_start is None:
                self.t_nav_start = now
            cmd = self.actuation.request("resume" if what == "resume" else "start", self.state, now)
            if cmd is not None:
                self._dispatch(cmd)
        elif what == "pause":
            cmd = self.actuation.request("pause", self.state, now)
            if cmd is not None:
                self._dispatch(cmd, force=True)
        elif what == "stop":
            cmd = self.actuation.request("stop", self.state, now)
            self._hold_outputs("stop requested")
        return self.supervisor.state.value

    def _check_can_drive(self, what: str, now: float) -> None:
        """Start and resume need a fresh, initialized state and ready outputs."""
        st = self.state
        if st is None or not st.initialized:
            raise TransitionError(f"cannot {what}: the robot is not localized yet")
        age = now - st.t + st.stale_age_s
        if age > self.config.navigation.max_stale_s:
            raise TransitionError(f"cannot {what}: the last accepted detection is {age:.2f} s old (navigation.max_stale_s = {self.config.navigation.max_stale_s})")
        if not self._outputs_ready():
            raise TransitionError(f"cannot {what}: outputs not ready (" + ", ".join(o.name for o in [*self._arm_outputs, self.rotor] if not o.ready()) + ")")

    # -- faults ------------------------------------------------------------------------------
    def report_fault(self, fault: Fault) -> None:
        self.counters.faults[fault.source] = self.counters.faults.get(fault.source, 0) + 1
        if fault.level is FaultLevel.WARN:
            log.warning("fault", source=fault.source, reason=fault.reason)
            return
        if fault.level is FaultLevel.SAFE_STOP:
            tr = self.supervisor.safe_stop(fault.source, fault.reason)
            if tr is not None:
                log.error("safe_stop", source=fault.source, reason=fault.reason)
            self._hold_outputs(f"SAFE_STOP: {fault.source}: {fault.reason}")
            return
        tr = self.supervisor.hold(fault.source, fault.reason)
        if tr is not None or self.supervisor.state is State.HOLD:
            self._hold_outputs(f"HOLD: {fault.source}: {fault.reason}")
            if not fault.detail.get("auto_clear", fault.source in AUTO_CLEAR_SOURCES):
                # needs an explicit resume: mark the cause as sticky
                self.supervisor.hold_causes[fault.source] = fault.reason + " (resume to continue)"

    def _clear(self, source: str) -> None:
        if source not in self.supervisor.hold_causes:
            return
        if not self.config.navigation.hold_recovers:
            return
        if "(resume to continue)" in self.supervisor.hold_causes[source]:
            return
        if len(self.supervisor.hold_causes) == 1 and self.supervisor.state is State.HOLD:
            # leaving HOLD re-drives the robot: only with a fresh state and ready outputs
            try:
                self._check_can_drive("resume", self.clock.now())
            except TransitionError as e:
                log.debug("hold_kept", cause=source, reason=str(e))
                return
        tr = self.supervisor.clear(source)
        if tr is not None and tr.new is State.NAVIGATING:
            cmd = self.actuation.request("resume", self.state, self.clock.now())
            if cmd is not None:
                self._dispatch(cmd)

    def _on_transition(self, tr: Transition) -> None:
        self.bus.publish(topics.SUPERVISOR, tr.new.value)

    # -- serve ----------------------------------------------------------------------------------
    async def serve(self) -> dict[str, Any]:
        """Run until done, stopped, or the source ends; returns the run summary."""
        vlog.bind_session(self.session_id)
        cfg = self.config
        if cfg.daemon.switch_interval_ms:
            sys.setswitchinterval(cfg.daemon.switch_interval_ms / 1000.0)
        self.t_started = self.clock.now()
        self.bus.subscribe(topics.WIRE, self._on_wire)
        self._tasks: list[asyncio.Task] = []
        self._swapped = asyncio.Event()
        loop = asyncio.get_running_loop()
        try:
            self._build()
            await self._start_plugins()
            self.lag = LoopLagMonitor(self.clock, cfg.deadline.loop_lag_interval_ms / 1000.0)
            self.lag.start()
            self._start_tasks()
            for svc in self.services:
                await svc.start(self)
            log.info("daemon_ready", state=self.supervisor.state.value, start=cfg.navigation.start)
            self.bus.publish(topics.LIFECYCLE, "ready")
            stop_wait = loop.create_task(self._stop.wait(), name="stop-wait")
            while not self._stop.is_set():
                self._swapped.clear()
                swap_wait = loop.create_task(self._swapped.wait(), name="swap-wait")
                done, _ = await asyncio.wait([stop_wait, swap_wait, *self._tasks], return_when=asyncio.FIRST_COMPLETED)
                swap_wait.cancel()
                for t in done:
                    if t in self._tasks and not t.cancelled() and t.exception() is not None:
                        self.result = "error"
                        log.error("task_failed", task=t.get_name(), error=repr(t.exception()), exc_info=t.exception())
                        self._stop.set()
            stop_wait.cancel()
        finally:
            self.bus.publish(topics.LIFECYCLE, "stopping")
            await self._shutdown(self._tasks)
            for svc in reversed(self.services):
                try:
                    await svc.stop()
                except Exception as e:
                    log.error("service_stop_failed", service=getattr(svc, "name", svc), error=repr(e))
        self.summary = self._summary()
        return self.summary

    def _build(self) -> None:
        """Create the context and every plugin from ``self.config`` (start-up and reload)."""
        cfg = self.config
        self.ctx = ctx = self._make_context()
        log.info("daemon_starting", version=__version__, config=str(cfg.path), plugins=cfg.plugin_versions())
        self.source = cfg.selection("source").create(ctx)
        self.detector = cfg.selection("detector").create(ctx)
        self.localizer = cfg.selection("localizer").create(ctx)
        self.actuation = cfg.selection("actuation").create(ctx)
        self.rotor = cfg.selection("rotor").create(ctx)
        self.outputs = [s.create(ctx) for s in cfg.outputs]
        self.imaging = cfg.selection("imaging").create(ctx)
        self._bind_imaging()
        self._arm_outputs = [o for o in self.outputs if getattr(o, "controls_arm", False)]
        self.all_outputs = [*self.outputs, self.rotor]
        self.perception = Perception(self.detector, self.localizer)
        self.validator = FrameValidator(ctx.projection.image_size if ctx.projection is not None else None)
        from vistad.safety import CommandValidator

        self.safety = CommandValidator(cfg.safety)
        self.mailbox: LatestMailbox[Frame] = LatestMailbox()
        self._detect_in_process = self._executor_override is None and cfg.daemon.detector_executor == "process"
        if self._executor_override is not None:
            self.executor = self._executor_override
        elif self._detect_in_process:
            sel = cfg.selection("detector")
            self.executor = detect_process.make_executor(sel.info.cls, sel.options, ctx)
        else:
            self.executor = concurrent.futures.ThreadPoolExecutor(max_workers=cfg.daemon.detector_threads, thread_name_prefix="vistad-detect")

    def _bind_imaging(self) -> None:
        """Refuse imaging policies the rest of the config cannot serve; hand the gate to the source."""
        cfg, im = self.config, self.imaging
        predicts = bool(getattr(type(self.localizer), "predicts", False))
        accepts = bool(getattr(type(self.source), "accepts_pulse_requests", False))
        where = f"{cfg.path}: " if cfg.path else ""
        if im.requires_prediction and not predicts:
            raise ConfigError(f'{where}[imaging] use = "{im.name}" needs a localizer that predicts (kalman); [localizer] use = "{self.localizer.name}" does not')
        if im.requires_pulse_requests and not accepts:
            raise ConfigError(
                f'{where}[imaging] use = "{im.name}" needs a source that accepts pulse requests (sim, or a C-arm on an external exposure '
                f'trigger: docs/imaging.md); [source] use = "{self.source.name}" does not'
            )
        gap = float(im.max_interval_s())
        if gap > cfg.navigation.max_stale_s / 2.0:
            raise ConfigError(
                f"{where}[imaging.{im.name}] leaves up to {gap:.2f} s between pulses while navigating; expected at most half of "
                f"navigation.max_stale_s = {cfg.navigation.max_stale_s} (raise floor_hz)"
            )
        im.bind(self.localizer if predicts else None)
        if accepts:
            self.source.set_pulse_gate(im.fire)

    async def _start_plugins(self) -> None:
        if self._detect_in_process:
            await asyncio.get_running_loop().run_in_executor(self.executor, detect_process.warm_up)  # spawns and warms the worker
            return await self._start_outputs()
        warm = getattr(self.detector, "warm_up", None)
        if callable(warm):
            await asyncio.get_running_loop().run_in_executor(self.executor, warm)
        await self._start_outputs()

    async def _start_outputs(self) -> None:
        for out in self.all_outputs:
            await out.start()

    def _start_tasks(self) -> None:
        loop = asyncio.get_running_loop()
        self._source_ended = False
        self._tasks = [
            loop.create_task(self._acquire(), name="acquisition"),
            loop.create_task(self._perceive(), name="perception"),
            loop.create_task(self._watchdog(), name="watchdog"),
            loop.create_task(self._status(), name="status"),
        ]

    async def reload(self, path: str | Path | None = None) -> str:
        """Re-read and validate the config; swap plugins if allowed. Returns what happened.

        Never mid-navigation: refused (and the running config kept) while NAVIGATING, PAUSED or
        HOLD. An invalid config is rejected with its one-line error; the old one keeps running.
        """
        from vistad.config import load_config

        path = Path(path) if path is not None else self.config.path
        if self.supervisor.state in (State.NAVIGATING, State.PAUSED, State.HOLD):
            msg = f"reload refused: navigation in progress ({self.supervisor.state.value}); stop or finish first"
            log.warning("reload_refused", reason=msg)
            return msg
        self.bus.publish(topics.LIFECYCLE, "reloading")
        try:
            # parsing and plugin imports take milliseconds: off the loop (FRI answers meanwhile)
            new = await asyncio.get_running_loop().run_in_executor(None, lambda: load_config(path, extra_plugins=self._extra_plugins))
        except InputError as e:
            log.error("reload_rejected", error=str(e))
            self.bus.publish(topics.LIFECYCLE, "reloaded")
            return f"reload rejected: {e}"
        old = self.config
        await self._teardown_plugins()
        self.config = new
        try:
            self._build()
            await self._start_plugins()
        except InputError as e:
            log.error("reload_failed_restoring", error=str(e))
            await self._teardown_plugins()
            self.config = old
            self._build()
            await self._start_plugins()
            self._start_tasks()
            self._swapped.set()
            self.bus.publish(topics.LIFECYCLE, "reloaded")
            return f"reload rejected: {e}"
        self.state = None
        self._start_tasks()
        self._swapped.set()
        log.info("reloaded", config=str(path), plugins=new.plugin_versions())
        self.bus.publish(topics.LIFECYCLE, "reloaded")
        return "reloaded"

    async def _teardown_plugins(self) -> None:
        """Stop the tasks, hold and close the outputs, close the source (for a reload)."""
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        self.mailbox.close()
        self._hold_outputs("reload")
        for out in self.all_outputs:
            try:
                await asyncio.wait_for(out.close(), timeout=self.config.daemon.shutdown_grace_s)
            except Exception as e:
                log.error("output_close_failed", output=out.name, error=repr(e))
        try:
            await asyncio.wait_for(self.source.close(), timeout=self.config.daemon.shutdown_grace_s)
        except Exception as e:
            log.error("source_close_failed", error=repr(e))
        self.imaging.close()
        if self._executor_override is None:
            self.executor.shutdown(wait=False, cancel_futures=True)

    def healthy(self) -> bool:
        """For the service watchdog: the loop is responsive and every task is alive."""
        if any(t.done() for t in getattr(self, "_tasks", ())):
            return False
        if self.lag is not None:
            w = self.lag.stats.window_summary()
            if w["n"] and w["max"] > 1000.0:
                return False
        return True

    def status(self) -> dict[str, Any]:
        """A snapshot for the status API and dashboard (cheap; no percentiles over the run)."""
        st = self.state
        now = self.clock.now()
        nav_t = None
        if self.t_nav_start is not None:
            nav_t = (self.t_done if self.t_done is not None else now) - self.t_nav_start
        e2e = self.deadline.stats["end_to_end"].window_summary()
        src = getattr(self, "source", None)
        cmd = self.last_command
        return {
            "session": self.session_id,
            "state": self.supervisor.state.value,
            "reason": self.supervisor.reason,
            "hold_causes": dict(self.supervisor.hold_causes),
            "navigation": None if st is None else {**st.to_json(), "seq": st.seq, "t": st.t},
            "elapsed_s": None if nav_t is None else round(nav_t, 3),
            "arm_movements": int(getattr(getattr(self, "actuation", None), "arm_movements", 0)),
            "xray_on_time_s": _round(getattr(src, "xray_on_time_s", None)),
            "dose_mgy": _round(getattr(src, "dose_mgy", None), 5),
            "frames": self.counters.frames,
            "frames_dropped": getattr(getattr(self, "mailbox", None), "dropped", 0),
            "deadline_misses": self.deadline.misses,
            "latency_ms": e2e,
            "last_command": None if cmd is None else cmd.to_json(),
            "plugins": {k: v.name for k, v in self.config.slots.items()} | {"output": [o.name for o in self.config.outputs]},
        }

    def _make_context(self) -> PluginContext:
        cfg = self.config
        nav = cfg.navigation
        twin = projection = None
        if nav.twin:
            from vistad.twin.model import Twin

            twin = Twin.load(cfg.resolve(nav.twin))
        if nav.registration:
            from vistad.twin.projection import load_registration, registration_meta

            reg_path = cfg.resolve(nav.registration)
            projection = load_registration(reg_path)
            rms = registration_meta(reg_path).get("rms_px")
            if isinstance(rms, (int, float)) and rms > nav.max_registration_rms_px:
                raise InputError(
                    f"{reg_path}: registration RMS {rms:.2f} px is above navigation.max_registration_rms_px = "
                    f"{nav.max_registration_rms_px} px; re-register (vistad register) before navigating"
                )
        roi = tuple(nav.roi_px) if nav.roi_px else None
        return PluginContext(
            clock=self.clock,
            bus=self.bus,
            report_fault=self.report_fault,
            twin=twin,
            projection=projection,
            roi_px=roi,  # type: ignore[arg-type]
            config_path=cfg.path,
            settings=dict(cfg.settings),
            shared=self._shared,
        )

    # -- tasks -----------------------------------------------------------------------------------
    async def _acquire(self) -> None:
        paced = getattr(self.source, "paced", True)
        try:
            async for frame in self.source.frames():
                if not paced:
                    await self.mailbox.wait_empty()
                self.counters.frames += 1
                self._t_last_frame = frame.t_acquired
                self.bus.publish(topics.FRAME, frame)
                self.mailbox.put(frame)
                if self._stop.is_set():
                    break
        finally:
            self._source_ended = True
            self.mailbox.close()
            log.info("source_ended", frames=self.counters.frames)

    async def _perceive(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            frame = await self.mailbox.get()
            if frame is None:
                break
            await self._process(frame, loop)
        if self._source_ended and not self._stop.is_set():
            if self.result == "running":
                self.result = "done" if self.supervisor.state is State.DONE else "source_ended"
            self._stop.set()

    async def _process(self, frame: Frame, loop: asyncio.AbstractEventLoop) -> None:
        clock = self.clock
        vlog.bind_frame(frame.seq)
        t0 = clock.now()
        if self.validator.check(frame) is not None:
            self.counters.frames_rejected += 1
            return
        if self._detect_in_process:
            try:
                raw = await loop.run_in_executor(self.executor, detect_process.detect, frame.image, self.localizer.hint(frame.t_acquired))
                cands = self.perception.accepted(raw)
            except Exception as e:  # the plugin's exception, or a dead worker
                cands = self.perception.failed(frame, e)
        else:
            cands = await loop.run_in_executor(self.executor, self.perception.detect, frame)
        t1 = clock.now()
        if cands is None:
            self._plugin_failed(self.perception.detector_health)
            return
        ok, state = self.perception.localize(frame, cands)
        t2 = clock.now()
        if not ok:
            self._plugin_failed(self.perception.localizer_health)
            return
        self.counters.frames_processed += 1
        if cands:
            self.counters.detections += 1
        command = None
        stale = False
        if state is not None:
            self.state = state
            self.bus.publish(topics.STATE, state)
            self._check_state_health(state)
            # commands come from MEASURED states only: a state without a detection this frame
            # (a prediction, or a stale hold-over) never drives the actuation
            if self.supervisor.state is State.NAVIGATING and state.initialized and state.detection is not None:
                if self.deadline.is_stale(frame.t_acquired, t2):
                    stale = True
                    self.counters.stale_results += 1
                    log.debug("result_stale", seq=frame.seq, age_ms=round((t2 - frame.t_acquired) * 1000, 2))
                else:
                    try:
                        command = self.actuation.on_state(state, t2)
                    except Exception as e:
                        log.error("plugin_failed", plugin=f"actuation.{self.actuation.name}", error=repr(e))
                        self.report_fault(Fault(f"actuation.{self.actuation.name}", f"raised {type(e).__name__}: {e}", FaultLevel.HOLD, t2))
                        command = None
        t3 = clock.now()
        if command is not None:
            if not self._dispatch(command):
                command = None
        t4 = clock.now()
        stages = {
            "queue": (t0 - frame.t_acquired) * 1000.0,
            "detect": (t1 - t0) * 1000.0,
            "localize": (t2 - t1) * 1000.0,
            "actuate": (t3 - t2) * 1000.0,
            "output": (t4 - t3) * 1000.0,
            "end_to_end": (t4 - frame.t_acquired) * 1000.0,
        }
        self.deadline.record(stages, t4)
        if self.deadline.recovered():
            self._clear("deadline")
        if self.actuation.done and self.supervisor.state is State.NAVIGATING:
            self.t_done = t4
            self.supervisor.done("final goal reached")
            self.result = "done"
            if self.config.daemon.exit_when_done:
                self.stop("navigation done")
        record = FrameRecord(
            seq=frame.seq, t_acquired=frame.t_acquired, detection=state.detection if state else (cands[0] if cands else None),
            state=state, command=command, latency_ms=stages, supervisor_state=self.supervisor.state.value,
            stale=stale, truth=frame.truth, candidates=len(cands),
        )
        self.bus.publish(topics.RECORD, record)
        for out in self.all_outputs:
            try:
                out.record(record)
            except Exception as e:  # a recorder's failure must not stop the loop
                log.error("plugin_failed", plugin=f"{getattr(out, 'kind', 'output')}.{out.name}", seq=frame.seq, error=repr(e))
        log.debug("frame", candidates=len(cands), milestone=state.milestone if state else None, e2e_ms=round(stages["end_to_end"], 3))

    def _plugin_failed(self, health) -> None:
        if health.consecutive >= self.config.deadline.plugin_errors_hold_after:
            self.report_fault(Fault(health.name, f"{health.consecutive} consecutive failures ({health.last_error})", FaultLevel.HOLD, self.clock.now(), {"auto_clear": False}))

    def _check_state_health(self, state: NavState) -> None:
        nav = self.config.navigation
        if state.stale_age_s > nav.max_stale_s:
            if self.supervisor.state is State.NAVIGATING:
                self.report_fault(Fault("stale", f"no accepted detection for {state.stale_age_s:.2f} s", FaultLevel.HOLD, self.clock.now(), {"auto_clear": True}))
        else:
            self._clear("stale")
        if state.uncertain:
            if self.supervisor.state is State.NAVIGATING:
                self.report_fault(Fault("localizer", "navigation state uncertain", FaultLevel.HOLD, self.clock.now(), {"auto_clear": True}))
        else:
            self._clear("localizer")

    def _dispatch(self, cmd: MagnetCommand, force: bool = False) -> bool:
        """Validate and hand a command to every output. False if it was refused."""
        if not force and self.supervisor.state not in (State.NAVIGATING, State.PAUSED):
            return False
        try:
            self.safety.validate(cmd, self.state)
        except SafetyError as e:
            self.counters.commands_rejected += 1
            log.error("command_rejected", seq=cmd.seq, reason=str(e))
            self.report_fault(Fault("safety", str(e), FaultLevel.HOLD, self.clock.now(), {"auto_clear": False}))
            return False
        self.counters.commands += 1
        self.last_command = cmd
        log.info("command", **cmd.to_json())
        self.bus.publish(topics.COMMAND, cmd)
        for out in self.all_outputs:
            try:
                out.submit(cmd)
            except Exception as e:  # an output bug: that output is suspect, hold everything
                log.error("plugin_failed", plugin=f"{getattr(out, 'kind', 'output')}.{out.name}", seq=cmd.seq, error=repr(e))
                self.report_fault(Fault(f"{getattr(out, 'kind', 'output')}.{out.name}", f"submit raised {type(e).__name__}: {e}", FaultLevel.HOLD, self.clock.now(), {"auto_clear": False}))
        self._frames_wire[cmd.seq] = self._frame_time(cmd.frame_seq)
        if len(self._frames_wire) > 64:  # outputs that never report the wire (null, pose stream)
            self._frames_wire.pop(next(iter(self._frames_wire)))
        return True

    def _frame_time(self, frame_seq: int) -> float:
        st = self.state
        return st.t if st is not None and st.seq == frame_seq else self.clock.now()

    def _on_wire(self, value: tuple[int, float]) -> None:
        seq, t_sent = value
        t_acq = self._frames_wire.pop(seq, None)
        if t_acq is not None:
            self.deadline.add_sample("wire", (t_sent - t_acq) * 1000.0)

    def _hold_outputs(self, reason: str) -> None:
        for out in getattr(self, "all_outputs", ()):
            try:
                out.hold(reason)
            except Exception:
                log.exception("hold_failed", output=out.name)

    def _outputs_ready(self) -> bool:
        return all(o.ready() for o in self._arm_outputs) and self.rotor.ready()

    async def _watchdog(self) -> None:
        nav = self.config.navigation
        limit = self.config.daemon.max_run_s
        while True:
            await self.clock.sleep(0.1)
            now = self.clock.now()
            if limit is not None and now - self.t_started >= limit:
                self.result = "time_limit" if self.result == "running" else self.result
                self.stop(f"daemon.max_run_s = {limit} reached")
                return
            st = self.supervisor.state
            # a stalled stream (no frames at all) is as stale as frames without detections
            if st is State.NAVIGATING and self._t_last_frame is not None and now - self._t_last_frame > nav.max_stale_s:
                self.report_fault(Fault("stale", f"no frame for {now - self._t_last_frame:.2f} s", FaultLevel.HOLD, now, {"auto_clear": True}))
            if st is State.NAVIGATING and self._arm_outputs and not all(o.ready() for o in self._arm_outputs):
                self.report_fault(Fault("output", "arm output not ready (" + ", ".join(o.name for o in self._arm_outputs if not o.ready()) + ")", FaultLevel.HOLD, now, {"auto_clear": False}))
            if nav.start == "auto":
                self._auto_start()

    def _auto_start(self) -> None:
        st = self.supervisor.state
        try:
            if st is State.IDLE and self.t_nav_start is None and self._outputs_ready():
                self.request("arm")
            elif st is State.ARMED and self.state is not None and self.state.initialized and self.state.stale_age_s < 0.5 and self._outputs_ready():
                log.info("auto_start", milestone=self.state.milestone)
                self.request("start")
        except TransitionError as e:
            log.debug("auto_start_waiting", reason=str(e))

    async def _status(self) -> None:
        interval = self.config.daemon.status_interval_s
        self._status_t0 = self.clock.now()
        while True:
            await self.clock.sleep(interval)
            now = self.clock.now()
            frames = self.counters.frames
            fps = (frames - self._status_frames0) / max(1e-9, now - self._status_t0)
            self._status_t0, self._status_frames0 = now, frames
            e2e = self.deadline.stats["end_to_end"].window_summary()
            st = self.state
            log.info(
                "status", state=self.supervisor.state.value, fps=round(fps, 1), frames=frames,
                dropped=self.mailbox.dropped, milestone=st.milestone if st else None,
                s_mm=round(st.s_mm, 1) if st else None, e2e_p50_ms=e2e["p50"], e2e_p99_ms=e2e["p99"],
                misses=self.deadline.misses, arm_movements=self.actuation.arm_movements,
            )

    async def _shutdown(self, tasks: list[asyncio.Task]) -> None:
        grace = self.config.daemon.shutdown_grace_s
        # 1. stop intake
        acq = next((t for t in tasks if t.get_name() == "acquisition"), None)
        if acq is not None and not acq.done():
            acq.cancel()
        if hasattr(self, "mailbox"):
            self.mailbox.close()
        # 2. drain perception (the frame in flight) with a deadline
        perc = next((t for t in tasks if t.get_name() == "perception"), None)
        if perc is not None and not perc.done():
            try:
                await asyncio.wait_for(asyncio.shield(perc), timeout=min(grace, 1.0))
            except (asyncio.TimeoutError, Exception):
                perc.cancel()
        for t in tasks:
            if not t.done():
                t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
        # 3. actuator to a safe state: rotation off, arm held
        self._hold_outputs("shutdown")
        # 4. close outputs (the FRI client keeps mirroring until the robot leaves commanding)
        for out in getattr(self, "all_outputs", ()):
            try:
                await asyncio.wait_for(out.close(), timeout=grace)
            except Exception as e:
                log.error("output_close_failed", output=out.name, error=repr(e))
        if hasattr(self, "source"):
            try:
                await asyncio.wait_for(self.source.close(), timeout=grace)
            except Exception as e:
                log.error("source_close_failed", error=repr(e))
        if self.lag is not None:
            await self.lag.stop()
        if hasattr(self, "executor"):
            self.executor.shutdown(wait=False, cancel_futures=True)
        log.info("daemon_stopped", result=self.result)

    # -- summary ---------------------------------------------------------------------------------
    def _summary(self) -> dict[str, Any]:
        lat = self.deadline.run_summary()
        end = self.t_done if self.t_done is not None else self.clock.now()
        nav_time = None if self.t_nav_start is None else round(end - self.t_nav_start, 3)
        src = self.source
        out_stats = {o.name: o.stats() for o in self.all_outputs}
        act_stats = self.actuation.stats() if hasattr(self.actuation, "stats") else {}
        return {
            "result": self.result,
            "navigation_time_s": nav_time,
            "arm_movements": int(self.actuation.arm_movements),
            "xray_on_time_s": _round(getattr(src, "xray_on_time_s", None)),
            "dose_mgy": _round(getattr(src, "dose_mgy", None), 5),
            "frames": self.counters.frames,
            "frames_dropped": self.mailbox.dropped + int(getattr(src, "frames_dropped", 0) or 0),
            "frames_rejected": self.counters.frames_rejected,
            "frames_processed": self.counters.frames_processed,
            "pulses_fired": int(self.imaging.stats().get("pulses_fired", 0)),
            "pulses_skipped": int(self.imaging.stats().get("pulses_skipped", 0)),
            "imaging": {"policy": self.imaging.name, **self.imaging.stats()},
            "detections": self.counters.detections,
            "latency_ms": {k: {"p50": v["p50"], "p99": v["p99"], "max": v["max"]} for k, v in lat.items()},
            "loop_lag_ms": self.lag.stats.run_summary() if self.lag else None,
            "timer_lag_ms": self.lag.timer_stats.run_summary() if self.lag else None,
            "deadline_misses": self.deadline.misses,
            "stale_results": self.counters.stale_results,
            "commands": self.counters.commands,
            "commands_rejected": self.counters.commands_rejected,
            "holds": self.supervisor.holds,
            "safe_stops": self.supervisor.safe_stops,
            "faults": dict(self.counters.faults),
            "final_state": self.supervisor.state.value,
            "final_milestone": self.state.milestone if self.state else None,
            "transitions": [{"t": round(t.t - (self.t_started or 0), 3), "from": t.old.value, "to": t.new.value, "reason": t.reason} for t in self.supervisor.history],
            "actuation": act_stats,
            "outputs": out_stats,
            "plugins": self.config.plugin_versions(),
            "session": self.session_id,
            "vistad_version": __version__,
        }


def summary_line(s: dict[str, Any]) -> str:
    """One human line for the end of a run."""
    parts = [f"vistad: {s['result']}"]
    if s.get("navigation_time_s") is not None:
        parts.append(f"navigation {s['navigation_time_s']:.1f} s")
    parts.append(f"{s['arm_movements']} arm movements")
    if s.get("xray_on_time_s") is not None:
        parts.append(f"beam-on {s['xray_on_time_s']:.1f} s")
    if s.get("dose_mgy") is not None:
        parts.append(f"{s['dose_mgy']:.2f} mGy")
    e2e = s.get("latency_ms", {}).get("end_to_end")
    if e2e:
        parts.append(f"latency p50/p99 {e2e['p50']:.1f}/{e2e['p99']:.1f} ms")
    parts.append(f"{s['frames']} frames ({s['frames_dropped']} dropped), {s['deadline_misses']} deadline misses, {s['holds']} holds")
    return ", ".join(parts)


def _round(x: Any, nd: int = 3) -> Any:
    return round(float(x), nd) if isinstance(x, (int, float)) and math.isfinite(x) else None


def loop_factory(name: str):
    if name == "uvloop":
        try:
            import uvloop
        except ImportError:
            raise ConfigError("daemon.loop = 'uvloop' but uvloop is not installed; install it or set loop = 'asyncio'") from None
        return uvloop.new_event_loop
    return asyncio.new_event_loop


def run(config: Config, summary_path: Path | None = None) -> int:
    """Own the event loop: run the daemon until it ends; SIGINT/SIGTERM stop it in order,
    a second SIGINT forces exit. Returns the process exit code."""
    from vistad.twin.model import write_json_atomic

    daemon_box: dict[str, Daemon] = {}
    interrupts = {"n": 0}

    from vistad.service import make_services, reload_signal_handler

    async def main() -> dict[str, Any]:
        loop = asyncio.get_running_loop()
        services = make_services(config)  # InputError (e.g. a token file others can read) stops here
        d = Daemon(config, clock=MonotonicClock(), services=services)
        daemon_box["d"] = d

        def on_signal(signum: int) -> None:
            if signum == signal.SIGINT:
                interrupts["n"] += 1
                if interrupts["n"] >= 2:
                    log.error("forced_exit", signal="SIGINT")
                    sys.stderr.flush()
                    import os

                    os._exit(130)
            d.stop(f"signal {signal.Signals(signum).name}")

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal, sig)
        loop.add_signal_handler(signal.SIGHUP, reload_signal_handler(services))
        try:
            return await d.serve()
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
                loop.remove_signal_handler(sig)

    with asyncio.Runner(loop_factory=loop_factory(config.daemon.loop)) as runner:
        summary = runner.run(main())
    path = summary_path or (config.resolve(config.daemon.summary) if config.daemon.summary else None)
    if path is not None:
        write_json_atomic(path, summary)
    print(summary_line(summary), file=sys.stderr)
    ok = summary["result"] in ("done", "stopped", "source_ended", "time_limit")
    if config.daemon.exit_when_done and summary["result"] == "time_limit":
        ok = False
    return 0 if ok else 1
