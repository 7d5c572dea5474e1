"""Fault injection on the simulated bench: the ``[[faults]]`` config array (:mod:`.spec`), the
wrappers that inject them around the configured plugins (:mod:`.inject`), and the plan that
times them from the start of navigation and keeps the record the fault suite checks."""

from __future__ import annotations

import asyncio
import threading
from typing import Any

import structlog

from vistad.faults.spec import FaultSpec, parse_faults  # noqa: F401
from vistad.types import MagnetCommand

log = structlog.get_logger("vistad.faults")

BAD_DATA_KINDS = ("nan", "garbage")  # faults whose results are bad data (not merely late or missing)


class FaultPlan:
    """The configured faults of one run, timed on the injected clock from navigation start."""

    def __init__(self, specs: list[FaultSpec], clock: Any, budget_s: float) -> None:
        self.specs = list(specs)
        self.clock = clock
        self.budget_s = budget_s
        self.t0: float | None = None
        self.released = False  # set at shutdown: a hung wrapper thread lets go
        self.wakeup = threading.Event()  # set with released
        self.injected_at: list[float | None] = [None] * len(self.specs)
        self.calls = [0] * len(self.specs)
        self.tainted_frames: set[int] = set()
        self.tainted_commands: list[MagnetCommand] = []
        self.lost_records: dict[str, int] = {}  # by output: records an injected fault swallowed
        self._killed: set[int] = set()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._loop_thread = 0
        self._offset = 0.0
        self._n = 0
        # the frame the pipeline is detecting on (set on the loop before each detect call; one
        # frame at a time is in the detector): a detector fault that returns bad data taints it
        self.current_frame: int | None = None

    @classmethod
    def for_config(cls, cfg: Any, clock: Any, nav_started_at: float | None) -> "FaultPlan | None":
        """The plan of ``cfg``'s ``[[faults]]`` (None without any), already armed when navigation
        started before (a reload keeps the faults' times)."""
        if not cfg.faults:
            return None
        plan = cls(cfg.faults, clock, budget_s=cfg.deadline.budget_ms / 1000.0)
        if nav_started_at is not None:
            plan.navigation_started(nav_started_at)
        return plan

    # -- timing -----------------------------------------------------------------------------
    def now(self) -> float:
        """The injected clock's time, from the loop or from a stage's worker thread."""
        if self._loop is not None and threading.get_ident() != self._loop_thread:
            return self._loop.time() + self._offset  # LoopClock.now() needs the running loop
        return self.clock.now()

    def navigation_started(self, now: float) -> None:
        if self.t0 is None:
            self._loop = asyncio.get_running_loop()
            self._loop_thread = threading.get_ident()
            self._offset = self.clock.now() - self._loop.time()
            self.t0 = now
            log.warning("faults_armed", faults=[s.label for s in self.specs], t0=round(now, 3))

    def active(self, stage: str, name: str | None = None) -> tuple[int, FaultSpec] | None:
        if self.t0 is None:
            return None
        t = self.now() - self.t0
        for i, s in enumerate(self.specs):
            if s.stage == stage and (name is None or s.output == name) and s.kind != "kill" and s.active(t):
                return i, s
        return None

    def end_of(self, i: int) -> float:
        return (self.t0 or 0.0) + self.specs[i].at_s + self.specs[i].duration_s

    def mark(self, i: int, frame_seq: int | None = None) -> None:
        if self.injected_at[i] is None:
            self.injected_at[i] = now = self.now()
            log.warning("fault_injected", fault=self.specs[i].label, t_nav_s=round(now - (self.t0 or 0.0), 3))
        self.calls[i] += 1
        if frame_seq is not None:
            self.tainted_frames.add(frame_seq)

    def release(self) -> None:
        """Let every hung wrapper go (shutdown): no thread outlives the run."""
        self.released = True
        self.wakeup.set()

    def has_stage(self, stage: str) -> bool:
        return any(s.stage == stage for s in self.specs)

    # -- wiring -----------------------------------------------------------------------------
    def wrap(self, stage: str, plugin: Any) -> Any:
        """``plugin`` inside the stage's fault wrapper, when a fault names that stage."""
        from vistad.faults.inject import WRAPPERS

        if plugin is None:
            return None
        if stage == "output":
            if not any(s.stage == "output" and s.output == plugin.name for s in self.specs):
                return plugin
        elif not any(s.stage == stage and s.kind != "kill" for s in self.specs):
            return plugin
        return WRAPPERS[stage](plugin, self)

    def worker_directive(self, now: float, frame_seq: int | None = None) -> tuple[str, float, int] | None:
        """A detector/worker fault to apply inside the worker process for this call (frame
        ``frame_seq``, tainted when the fault returns bad data)."""
        for stage in ("worker", "detector"):
            hit = self.active(stage)
            if hit is not None:
                i, spec = hit
                self.mark(i, frame_seq if spec.kind in BAD_DATA_KINDS else None)
                self._n += 1
                seconds = self.end_of(i) - now if spec.kind == "hang" else spec.factor * self.budget_s
                return spec.kind, max(0.0, seconds), self._n
        return None

    def tick(self, now: float, pipeline: Any) -> None:
        """Instantaneous faults (kill the detector worker) when their time comes; ``pipeline`` is
        the running :class:`vistad.loop.pipeline.Pipeline` (passed in: faults/ imports no loop)."""
        if self.t0 is None:
            return
        for i, s in enumerate(self.specs):
            if s.kind == "kill" and i not in self._killed and now - self.t0 >= s.at_s:
                self._killed.add(i)
                pids = pipeline.kill_worker()
                self.mark(i)
                log.warning("fault_worker_killed", pids=pids)

    def report(self) -> list[dict[str, Any]]:
        return [
            {"fault": s.label, "at_s": s.at_s, "duration_s": s.duration_s,
             "injected_at_s": None if t is None or self.t0 is None else round(t - self.t0, 3), "calls": n}
            for s, t, n in zip(self.specs, self.injected_at, self.calls)
        ]
