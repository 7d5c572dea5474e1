"""Fault-injecting wrappers around the configured plugins (simulated bench only).

Each wrapper delegates everything to the plugin it wraps and changes only the behaviour its
:class:`~vistad.faults.spec.FaultSpec` names, while the fault is active; the plugins themselves
hold no fault branches. What each kind does, by stage:

=========  ===================================================================================
hang       the call does not return until the fault ends (a blocked thread; the source stops
           delivering). A worker-process hang sleeps inside the worker.
slow       each call takes ``factor`` x the frame budget
raise      the call raises (an output: ``OSError(ENOSPC)``, a full disk)
nan        non-finite or absurd values: NaN coordinates, a detection outside the image, a
           confidence of 5, a robot 10 m off the twin, a command with NaN position; a source
           stamps NaN times
garbage    a source delivers frames of the wrong size / dtype / all 0 / all 255 / float NaN;
           a plugin returns an object of the wrong type
backwards  a source's timestamps go back and sequence numbers repeat
kill       SIGKILL the detector worker process (:meth:`FaultPlan.tick`)
=========  ===================================================================================

Every frame or command made from injected bad data is noted (``plan.tainted_frames``,
``plan.tainted_commands``) so the suite can prove none reached an output.
"""

from __future__ import annotations

import asyncio
import dataclasses
import errno
import threading
import time
from typing import TYPE_CHECKING, Any

import numpy as np

from vistad.types import Detection, MagnetCommand, NavState

if TYPE_CHECKING:
    from vistad.faults import FaultPlan
    from vistad.faults.spec import FaultSpec

NAN = float("nan")


class InjectedFault(RuntimeError):
    """Raised by a wrapper for kind = "raise"."""


def _block_until(plan: "FaultPlan", t_end: float) -> None:
    """Block this thread until the injected clock passes ``t_end`` (virtual or real time)."""
    if threading.current_thread() is threading.main_thread():
        try:
            asyncio.get_running_loop()
        except RuntimeError:
            pass
        else:  # would freeze the loop itself: a test set-up error, say so
            raise RuntimeError("an injected hang/slow fault needs the stage on a thread (not the InlineExecutor)")
    # wait in 50 ms slices, not a busy poll: a thread waking 1000 times a second would take the
    # GIL from the loop (and the FRI replies) as often; the injected clock may be virtual
    while not plan.released:
        left = t_end - plan.now()
        if left <= 0.0:
            return
        plan.wakeup.wait(min(left, 0.05))


class _Wrapper:
    def __init__(self, inner: Any, plan: "FaultPlan", stage: str) -> None:
        self._inner = inner
        self._plan = plan
        self._stage = stage
        self.name = inner.name
        self.kind = getattr(type(inner), "kind", stage)

    def __getattr__(self, item: str) -> Any:  # everything not faulted is the plugin's own
        return getattr(self._inner, item)

    def _active(self) -> "tuple[int, FaultSpec] | None":
        return self._plan.active(self._stage, name=self.name if self._stage == "output" else None)

    def _timing(self, hit: "tuple[int, FaultSpec]") -> None:
        """hang / slow on a thread stage."""
        i, spec = hit
        now = self._plan.now()
        if spec.kind == "hang":
            _block_until(self._plan, self._plan.end_of(i))
        elif spec.kind == "slow":
            _block_until(self._plan, now + spec.factor * self._plan.budget_s)


class FaultySource(_Wrapper):
    def __init__(self, inner: Any, plan: "FaultPlan") -> None:
        super().__init__(inner, plan, "source")
        self._it = None  # the plugin's iterator, kept across restarts after a raise
        self._n = 0
        self._last_seq: int | None = None

    async def frames(self):
        if self._it is None:
            self._it = self._inner.frames().__aiter__()
        plan = self._plan
        while True:
            hit = self._active()
            if hit is not None and hit[1].kind == "hang":
                plan.mark(hit[0])
                await plan.clock.sleep_until(plan.end_of(hit[0]))
            try:
                frame = await self._it.__anext__()
            except StopAsyncIteration:
                return
            hit = self._active()
            if hit is None:
                self._last_seq = frame.seq
                yield frame
                continue
            i, spec = hit
            if spec.kind == "slow":
                plan.mark(i)
                await plan.clock.sleep(spec.factor * plan.budget_s)
            elif spec.kind == "raise":
                plan.mark(i)
                raise InjectedFault("injected source fault")
            else:
                frame = self._corrupt(i, spec, frame)
            self._last_seq = frame.seq
            yield frame

    def _corrupt(self, i: int, spec: "FaultSpec", frame: Any) -> Any:
        plan = self._plan
        self._n += 1
        plan.mark(i, frame_seq=frame.seq)
        if spec.kind == "nan":
            return dataclasses.replace(frame, t_acquired=NAN)
        if spec.kind == "backwards":
            if self._n % 2 and self._last_seq is not None:
                return dataclasses.replace(frame, seq=self._last_seq)  # a repeated sequence number
            return dataclasses.replace(frame, t_acquired=frame.t_acquired - 5.0)  # time goes back
        img = frame.image
        h, w = img.shape[:2]
        variants = [
            np.zeros((h // 2, w), np.uint8),            # wrong size
            img.astype(np.float32),                      # wrong dtype
            np.zeros_like(img),                          # all 0
            np.full_like(img, 255),                      # all 255
            np.full(img.shape, np.nan, np.float32),      # float NaN
        ]
        return dataclasses.replace(frame, image=variants[self._n % len(variants)])


class FaultyDetector(_Wrapper):
    def __init__(self, inner: Any, plan: "FaultPlan") -> None:
        super().__init__(inner, plan, "detector")
        self._n = 0

    def detect(self, image: np.ndarray, hint: Any) -> Any:
        hit = self._active()
        if hit is None:
            return self._inner.detect(image, hint)
        # bad data taints the frame being detected on, so that the suite's "commands from bad
        # data" can see a command made from it (late or missing results are not bad data)
        self._plan.mark(hit[0], self._plan.current_frame if hit[1].kind in ("nan", "garbage") else None)
        return _detector_fault(hit[1].kind, lambda: self._timing(hit), self._inner.detect, image, hint, self._next())

    def _next(self) -> int:
        self._n += 1
        return self._n


def _detector_fault(kind: str, wait: Any, detect: Any, image: np.ndarray, hint: Any, n: int) -> Any:
    if kind in ("hang", "slow"):
        wait()
        return detect(image, hint)
    if kind == "raise":
        raise InjectedFault("injected detector fault")
    h, w = image.shape[:2]
    if kind == "nan":
        return [[Detection(NAN, NAN, 0.9)], [Detection(-5.0 * w, 20.0 * h, 0.9)], [Detection(w / 2, h / 2, 5.0)], [Detection(w / 2, h / 2, NAN)]][n % 4]
    return ["garbage", [object()], None, 42][n % 4]  # garbage


def apply_in_worker(directive: tuple[str, float, int], detect: Any, image: np.ndarray, hint: Any) -> Any:
    """A detector/worker fault inside the worker process (its clock is real time)."""
    kind, seconds, n = directive
    return _detector_fault(kind, lambda: time.sleep(seconds), detect, image, hint, n)


class FaultyLocalizer(_Wrapper):
    def __init__(self, inner: Any, plan: "FaultPlan") -> None:
        super().__init__(inner, plan, "localizer")
        self._n = 0

    def update(self, frame_seq: int, t: float, candidates: list[Detection]) -> Any:
        hit = self._active()
        if hit is None:
            return self._inner.update(frame_seq, t, candidates)
        i, spec = hit
        self._plan.mark(i)
        if spec.kind in ("hang", "slow"):
            self._timing(hit)
            return self._inner.update(frame_seq, t, candidates)
        if spec.kind == "raise":
            raise InjectedFault("injected localizer fault")
        self._n += 1
        self._plan.mark(i, frame_seq=frame_seq)
        st = self._inner.update(frame_seq, t, candidates)
        if spec.kind == "garbage":
            return {"milestone": "three"}
        if st is None:
            return NavState(frame_seq, t, 0, NAN, (NAN, NAN, NAN), (1.0, 0.0, 0.0), 0.9, 0.0)
        bad = [
            dict(s_mm=NAN),
            dict(position_mm=(st.position_mm[0] + 10_000.0, st.position_mm[1], st.position_mm[2])),  # a 10 m robot
            dict(milestone=10_000),
            dict(s_mm=st.s_mm + 1e6),
        ][self._n % 4]
        return dataclasses.replace(st, **bad)


class FaultyActuation(_Wrapper):
    def __init__(self, inner: Any, plan: "FaultPlan") -> None:
        super().__init__(inner, plan, "actuation")

    def on_state(self, state: NavState, now: float) -> Any:
        hit = self._active()
        if hit is None:
            return self._inner.on_state(state, now)
        i, spec = hit
        if spec.kind != "nan":
            self._plan.mark(i)
        if spec.kind in ("hang", "slow"):
            self._timing(hit)
            return self._inner.on_state(state, now)
        if spec.kind == "raise":
            raise InjectedFault("injected actuation fault")
        if spec.kind == "garbage":
            return "garbage"
        cmd = self._inner.on_state(state, now)
        if cmd is None:  # no event on this frame: nothing to corrupt
            return None
        self._plan.mark(i)
        bad = dataclasses.replace(cmd, position_mm=(NAN, cmd.position_mm[1], cmd.position_mm[2]))
        self._plan.tainted_commands.append(bad)
        return bad


class FaultyOutput(_Wrapper):
    def __init__(self, inner: Any, plan: "FaultPlan") -> None:
        super().__init__(inner, plan, "output")

    def submit(self, command: MagnetCommand) -> None:
        hit = self._active()
        if hit is None:
            return self._inner.submit(command)
        i, spec = hit
        self._plan.mark(i)
        if spec.kind == "hang":
            return None  # a wedged output: takes nothing (and says it is not ready)
        if spec.kind == "slow":
            time.sleep(spec.factor * self._plan.budget_s)  # on the loop, as a slow output would be
            return self._inner.submit(command)
        raise OSError(errno.ENOSPC, "No space left on device (injected)")

    def record(self, record: Any) -> None:
        hit = self._active()
        if hit is not None and hit[1].kind == "raise":
            self._plan.mark(hit[0])
            self._plan.lost_records[self.name] = self._plan.lost_records.get(self.name, 0) + 1
            raise OSError(errno.ENOSPC, "No space left on device (injected)")
        if hit is not None and hit[1].kind == "hang":
            self._plan.lost_records[self.name] = self._plan.lost_records.get(self.name, 0) + 1
            return None
        return self._inner.record(record)

    def ready(self) -> bool:
        hit = self._active()
        if hit is not None and hit[1].kind == "hang":
            self._plan.mark(hit[0])
            return False
        return self._inner.ready()


WRAPPERS = {"source": FaultySource, "detector": FaultyDetector, "localizer": FaultyLocalizer,
            "actuation": FaultyActuation, "output": FaultyOutput}
