"""The daemon: lifecycle, reload, tasks, the supervisor and the fault policy.

``Daemon.serve()`` is awaitable (tests drive it directly, in virtual time); :func:`run`
(:mod:`vistad.loop.run`) owns the loop. The frame itself belongs to the
:class:`~vistad.loop.pipeline.Pipeline`: one object per config, swapped whole on reload.

Tasks:
  acquisition   source -> the pipeline's latest-frame mailbox (:mod:`vistad.loop.acquisition`)
  perception    mailbox -> pipeline.step (detector, localizer, actuation, outputs) -> record
  watchdog      processed-frame age (a stage that never returns), output readiness, auto-start,
                run limits, scheduled faults (10 Hz; :mod:`vistad.loop.watchdog`)
  status        one info line per interval; the ``status_hooks`` see each snapshot
  loop-lag      event-loop lag monitor
Shutdown order: stop intake, drain perception (grace), command the actuator to a safe state
(rotation off, arm held, the halt recorded), close outputs, close the source, the executors.
Start-up checks (the cell check) are in :mod:`vistad.loop.startup`, the operator's requests in
:mod:`vistad.loop.requests`, the status and the run summary in :mod:`vistad.loop.summary`.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import sys
from pathlib import Path
from typing import Any, Callable

import structlog

from vistad import __version__, bus as topics
from vistad import logging as vlog
from vistad.bus import Bus
from vistad.clock import Clock, LoopClock
from vistad.config import Config
from vistad.errors import InputError, TransitionError
from vistad.executors import InlineExecutor  # noqa: F401  (re-exported for tests)
from vistad.faults import FaultPlan
from vistad.loop import summary as summaries
from vistad.loop.acquisition import acquire
from vistad.loop.deadline import DeadlineMonitor, LoopLagMonitor
from vistad.loop.pipeline import Pipeline, RunCounters, make_context
from vistad.loop.run import run  # noqa: F401  (re-exported: vistad.cli, tests)
from vistad.loop import requests
from vistad.loop.resume import ResumeWait
from vistad.loop.startup import CellCheck
from vistad.loop.supervisor import State, Supervisor, Transition
from vistad.loop.watchdog import watchdog
from vistad.protocols import PluginContext
from vistad.types import Fault, FaultLevel

log = structlog.get_logger("vistad.daemon")

AUTO_CLEAR_SOURCES = {"deadline", "stale", "localizer", "source"}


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
        """``executor`` replaces the pipeline's detector and stage executors (tests pass an
        :class:`InlineExecutor` for fully deterministic virtual-time runs)."""
        self.config = config
        self._executor_override = executor
        self.services = list(services or [])  # objects with async start(daemon) / stop()
        self._extra_plugins = extra_plugins  # plugin objects a reload must register again
        self.clock: Clock = clock or LoopClock()
        self.bus = Bus()
        self.session_id = vlog.new_session_id()
        self.counters = RunCounters()
        self.faults_seen: dict[str, int] = {}
        self.supervisor = Supervisor(self.clock.now, self._on_transition)
        self.deadline = DeadlineMonitor.from_config(config.deadline, self.report_fault)
        self._shared = shared if shared is not None else {}
        self._stop = asyncio.Event()
        self._swapped = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self.result = "running"
        self.t_started: float | None = None
        self.t_nav_start: float | None = None
        self.t_done: float | None = None
        self.ctx: PluginContext | None = None
        self.pipeline: Pipeline | None = None
        self.summary: dict[str, Any] | None = None
        self.lag: LoopLagMonitor | None = None
        self.faults: FaultPlan | None = None  # on the simulated bench with [[faults]]
        # Hook points for other subsystems (called on the loop, must be quick):
        # arm_checks: before arm/start/resume, each returns None (ok) or a reason to refuse
        self.arm_checks: list[Callable[["Daemon", str], str | None]] = []
        # status_hooks: each status snapshot (every daemon.status_interval_s), e.g. a terminal panel
        self.status_hooks: list[Callable[[dict[str, Any]], None]] = []
        self.cell = CellCheck()  # `vistad cell check` of this config, at start-up and reload
        self.arm_checks.append(self.cell.refusal)
        # a resume waiting for a fresh image (the C-arm was off while PAUSED or in a HOLD that
        # waits for the operator): loop/resume.py
        self.resume_wait = ResumeWait(self.bus, self.request, lambda: self.pipeline.drive_problem(self.clock.now()) is None)
        self._pending_clear: str | None = None  # a HOLD cause gone, waiting for a drivable state

    # -- the pipeline's parts, for the API, the status and tests ---------------------------
    state = property(lambda self: self.pipeline.state if self.pipeline else None)
    last_command = property(lambda self: self.pipeline.last_command if self.pipeline else None)
    source = property(lambda self: self.pipeline.source)
    detector = property(lambda self: self.pipeline.detector)
    localizer = property(lambda self: self.pipeline.localizer)
    actuation = property(lambda self: self.pipeline.actuation)
    rotor = property(lambda self: self.pipeline.rotor)
    imaging = property(lambda self: self.pipeline.imaging)
    outputs = property(lambda self: self.pipeline.outputs)
    all_outputs = property(lambda self: self.pipeline.all_outputs if self.pipeline else [])
    cell_report = property(lambda self: self.cell.report)

    # -- public control ----------------------------------------------------------------------
    def stop(self, reason: str = "stop requested") -> None:
        if not self._stop.is_set():
            log.info("daemon_stopping", reason=reason)
            if self.result == "running":
                self.result = "stopped"
            self._stop.set()

    def request(self, what: str, goal: int | None = None) -> str:
        """An operator request (arm/start/pause/resume/reverse/stop/acknowledge/goal), checked
        and carried out by :func:`vistad.loop.requests.handle`. Returns the resulting supervisor
        state; raises TransitionError when not allowed."""
        return requests.handle(self, what, goal)

    @property
    def resume_pending_since(self) -> float | None:
        """Clock time of a resume waiting for its first image (the beam was off), or None."""
        return self.resume_wait.since

    # -- fault policy (LoopPolicy for the pipeline) -----------------------------------------------
    def report_fault(self, fault: Fault) -> None:
        self.faults_seen[fault.source] = self.faults_seen.get(fault.source, 0) + 1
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
            if tr is not None:
                self._hold_outputs(f"HOLD: {fault.source}: {fault.reason}")
            sticky = not fault.detail.get("auto_clear", fault.source in AUTO_CLEAR_SOURCES)
            if sticky:
                # needs an explicit resume: mark the cause as sticky
                self.supervisor.hold_causes[fault.source] = fault.reason + " (resume to continue)"
            if sticky or not self.config.navigation.hold_recovers:
                self.bus.publish(topics.HOLD_WAITS, True)  # images cannot clear it: the C-arm may stop

    def clear(self, source: str) -> None:
        """A HOLD cause went away: leave HOLD (by policy) once nothing else holds."""
        causes = self.supervisor.hold_causes
        if source not in causes or not self.config.navigation.hold_recovers or "(resume to continue)" in causes[source]:
            return
        p = self.pipeline
        if len(causes) == 1 and self.supervisor.state is State.HOLD:
            # leaving HOLD re-drives the robot: only with a fresh state and ready outputs; until
            # then the cause is tried again on every processed frame (recheck)
            why = p.drive_refusal(self.clock.now())
            if why:
                self._pending_clear = source
                log.debug("hold_kept", cause=source, reason=why)
                return
        self._pending_clear = None
        tr = self.supervisor.clear(source)
        if tr is not None and tr.new is State.NAVIGATING:
            p.on_request("resume", self.clock.now())

    def recheck(self) -> None:
        """A frame was processed: a cause whose clearing waited for a drivable state is tried again."""
        if self._pending_clear is not None:
            self.clear(self._pending_clear)

    def finished(self, now: float) -> None:
        """The actuation reached its final goal."""
        self.t_done = now
        self.supervisor.done("final goal reached")
        self.result = "done"
        if self.config.daemon.exit_when_done:
            self.stop("navigation done")

    def _on_transition(self, tr: Transition) -> None:
        if tr.new not in (State.PAUSED, State.HOLD):
            self.resume_wait.end()
        self.bus.publish(topics.SUPERVISOR, tr.new.value)

    def _hold_outputs(self, reason: str) -> None:
        if self.pipeline is not None:
            self.pipeline.hold_outputs(reason)

    # -- serve ----------------------------------------------------------------------------------
    async def serve(self) -> dict[str, Any]:
        """Run until done, stopped, or the source ends; returns the run summary."""
        vlog.bind_session(self.session_id)
        cfg = self.config
        if cfg.daemon.switch_interval_ms:
            sys.setswitchinterval(cfg.daemon.switch_interval_ms / 1000.0)
        self.t_started = self.clock.now()
        loop = asyncio.get_running_loop()
        try:
            self._build()
            await self.pipeline.start()
            await self.cell.run(cfg)
            # None on a virtual-time loop: nothing to measure there (the summary then says null)
            self.lag = LoopLagMonitor.start_if_real_time(self.clock, cfg.deadline.loop_lag_interval_ms / 1000.0)
            self._start_tasks()
            for svc in self.services:
                await svc.start(self)
            log.info("daemon_ready", state=self.supervisor.state.value, start=cfg.navigation.start)
            self.bus.publish(topics.LIFECYCLE, "ready")
            stop_wait = loop.create_task(self._stop.wait(), name="stop-wait")
            while not self._stop.is_set():
                self._swapped.clear()
                swap_wait = loop.create_task(self._swapped.wait(), name="swap-wait")
                running = [t for t in self._tasks if not t.done()]  # a task that ended is not waited on again
                done, _ = await asyncio.wait([stop_wait, swap_wait, *running], return_when=asyncio.FIRST_COMPLETED)
                swap_wait.cancel()
                for t in done:
                    if t in self._tasks and not t.cancelled() and t.exception() is not None:
                        self.result = "error"
                        log.error("task_failed", task=t.get_name(), error=repr(t.exception()), exc_info=t.exception())
                        self._stop.set()
            stop_wait.cancel()
        finally:
            self.bus.publish(topics.LIFECYCLE, "stopping")
            await self._shutdown()
            for svc in reversed(self.services):
                try:
                    await svc.stop()
                except Exception as e:
                    log.error("service_stop_failed", service=type(svc).__name__, error=repr(e))
        if self.summary is None:
            self.summary = summaries.run_summary(self)
        return self.summary

    def _build(self) -> None:
        """The context and one Pipeline from ``self.config`` (start-up and reload)."""
        cfg = self.config
        self.ctx = make_context(cfg, self.clock, self.bus, self.report_fault, self._shared)
        log.info("daemon_starting", version=__version__, config=str(cfg.path), plugins=cfg.plugin_versions())
        self.faults = FaultPlan.for_config(cfg, self.clock, self.t_nav_start)
        self.pipeline = Pipeline(
            cfg, self.ctx, policy=self, gate=self.supervisor, deadline=self.deadline, counters=self.counters,
            executor=self._executor_override, faults=self.faults,
        )

    def _start_tasks(self) -> None:
        loop = asyncio.get_running_loop()
        self._tasks = [
            loop.create_task(acquire(self.pipeline, self._stop), name="acquisition"),
            loop.create_task(self._perceive(), name="perception"),
            loop.create_task(watchdog(self), name="watchdog"),
            loop.create_task(summaries.status_loop(self), name="status"),
        ]

    async def reload(self, path: str | Path | None = None) -> str:
        """Re-read and validate the config; swap the pipeline if allowed. Returns what happened.

        Never mid-navigation: refused (and the running config kept) while NAVIGATING, PAUSED or
        HOLD. An invalid config is rejected with its one-line error; the old one keeps running.
        """
        from vistad.config import load_config, reload_config

        explicit = path is not None
        path = Path(path) if path is not None else self.config.path
        if self.supervisor.state in (State.NAVIGATING, State.PAUSED, State.HOLD):
            msg = f"reload refused: navigation in progress ({self.supervisor.state.value}); stop or finish first"
            log.warning("reload_refused", reason=msg)
            return msg
        self.bus.publish(topics.LIFECYCLE, "reloading")
        # parsing and plugin imports take milliseconds: off the loop (FRI answers meanwhile); a
        # layered run (-c base -c site --set k=v) reads the same layers again, a path given is one file
        extra = self._extra_plugins
        load = (lambda: load_config(path, extra_plugins=extra)) if explicit else (lambda: reload_config(self.config, extra_plugins=extra))
        try:
            new = await asyncio.get_running_loop().run_in_executor(None, load)
        except InputError as e:
            log.error("reload_rejected", error=str(e))
            self.bus.publish(topics.LIFECYCLE, "reloaded")
            return f"reload rejected: {e}"
        old, result = self.config, "reloaded"
        try:
            await self._swap(new)
        except Exception as e:  # a bad config, or an output that cannot start (a port in use)
            log.error("reload_failed_restoring", error=str(e))
            try:
                await self._swap(old)
            except Exception as e2:  # neither config runs: no pipeline, so nothing may navigate
                log.error("reload_restore_failed", error=str(e2))
                self.result = "error"
                self.supervisor.safe_stop("reload", f"the running config could not be restored after a failed reload: {e2}")
                self.bus.publish(topics.LIFECYCLE, "reloaded")
                self.stop("reload: no runnable config")
                return f"reload rejected: {e}; restoring the running config failed too ({e2}): stopping"
            result = f"reload rejected: {e}"
        await self.cell.run(self.config)
        self._start_tasks()
        self._swapped.set()
        if result == "reloaded":
            log.info("reloaded", config=str(path), plugins=new.plugin_versions())
        self.bus.publish(topics.LIFECYCLE, "reloaded")
        return result

    async def _swap(self, cfg: Config) -> None:
        """Stop the tasks, hold and close the pipeline, then build and start ``cfg``'s."""
        for t in self._tasks:
            t.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks = []
        self._hold_outputs("reload")
        await self.pipeline.close(self.config.daemon.shutdown_grace_s)
        self.config = cfg
        self._build()
        await self.pipeline.start()

    def healthy(self) -> bool:
        """For the service watchdog: the loop is responsive, every task is alive, and while
        navigating a frame was processed within ``navigation.max_stale_s`` (a wedged pipeline)."""
        if not self._tasks or any(t.done() for t in self._tasks):
            return False  # no tasks: a reload or start-up that did not finish
        if self.lag is not None:
            w = self.lag.stats.window_summary()
            if w["n"] and w["max"] > 1000.0:
                return False
        if self.supervisor.state is State.NAVIGATING and self.pipeline is not None:
            if self.pipeline.processed_age_s(self.clock.now(), self.t_nav_start or 0.0) > self.config.navigation.max_stale_s:
                return False
        return True

    def status(self) -> dict[str, Any]:
        """A snapshot for the status API and dashboard (cheap; no percentiles over the run)."""
        return summaries.status_snapshot(self)

    # -- tasks -----------------------------------------------------------------------------------
    async def _perceive(self) -> None:
        p = self.pipeline
        while True:
            frame = await p.mailbox.get()
            if frame is None:
                break
            try:
                await p.step(frame)
            except Exception as e:  # a bug the pipeline's own guards missed: HOLD, keep serving
                log.exception("frame_failed", seq=frame.seq)
                self.report_fault(Fault("pipeline", f"frame {frame.seq} failed: {type(e).__name__}: {e}", FaultLevel.HOLD, self.clock.now(), {"auto_clear": False}))
        if not self._stop.is_set():  # the mailbox closed by itself: the source ended
            if self.result == "running":
                self.result = "done" if self.supervisor.state is State.DONE else "source_ended"
            self._stop.set()

    async def _shutdown(self) -> None:
        tasks = self._tasks
        grace = self.config.daemon.shutdown_grace_s
        p = self.pipeline
        # 1. stop intake
        acq = next((t for t in tasks if t.get_name() == "acquisition"), None)
        if acq is not None and not acq.done():
            acq.cancel()
        if p is not None:
            p.mailbox.close()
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
        # 3. actuator to a safe state: rotation off, arm held (and recorded); the supervisor
        #    leaves NAVIGATING so that the summary's final_state is true
        if self.supervisor.state in (State.NAVIGATING, State.PAUSED, State.HOLD, State.ARMED):
            try:
                self.supervisor.request("stop", "shutdown")
            except TransitionError:
                pass
        self._hold_outputs("shutdown")
        try:
            # the summary, once: the outputs (the recording's last line) and the caller get the same
            self.summary = summaries.run_summary(self)
            self.bus.publish(topics.SUMMARY, self.summary)
        except Exception as e:  # a plugin's stats() bug: reported, and the closing goes on
            log.exception("summary_failed")
            self.result = "error"
            self.summary = {"result": "error", "error": f"the run summary failed: {type(e).__name__}: {e}", "final_state": self.supervisor.state.value}
        finally:
            # 4. close outputs (the FRI client keeps mirroring until the robot leaves commanding), the source, executors
            if self.faults is not None:
                self.faults.release()  # a hung fault wrapper lets its thread go
            if p is not None:
                await p.close(grace)
            if self.lag is not None:
                await self.lag.stop()
        log.info("daemon_stopped", result=self.result, final_state=self.supervisor.state.value)
