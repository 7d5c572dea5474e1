"""``recording`` output: one JSON line per frame (state, detection, command, latencies, truth),
plus one ``{"event": "command", ...}`` line per command handed to the outputs, one
``{"event": "hold", "t", "reason"}`` line per hold the daemon sends its outputs (the shutdown
hold included) and, last, one ``{"event": "summary", "t", "summary": {...}}`` line: the run
summary the daemon hands its outputs at shutdown (bus topic ``SUMMARY``), the same object
``vistad run --summary`` writes, so ``vistad report`` takes dose and times from one source.

Lines are queued in memory and written by a background thread, so the loop never waits for
the disk. Durability: the thread writes and flushes every line as soon as it is queued, so a
killed process (SIGKILL, a crash) loses at most the frame in flight; it fsyncs at least every
``fsync_interval_s`` (1 s), so a power cut loses at most that much. Every line is strict JSON
(a non-finite value becomes null, never ``NaN``). A write that fails (disk full, I/O error) is
counted (``write_errors``) and reported once per failing stretch as a WARN fault
``output.recording`` naming the file, so the operator learns that the record is incomplete.

The file is opened at start; an existing file is not overwritten unless ``overwrite = true`` (a
session's record is never lost by a restart). ``{session}`` in the path is replaced by the
run's session id (the hex id of every log line and of the summary's ``session``).
"""

from __future__ import annotations

import asyncio
import os
import queue
import threading
from pathlib import Path
import time
from dataclasses import dataclass, field
from typing import Any

import structlog

from vistad import bus as topics
from vistad import jsonio
from vistad import logging as vlog
from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.types import Fault, FaultLevel, FrameRecord, MagnetCommand

log = structlog.get_logger(__name__)

# recordings this process created: a reload's new recording output appends to its own file
_WRITTEN_BY_THIS_PROCESS: set[Path] = set()

_STOP = None


class RecordingOutput:
    """Per-frame JSONL recording of everything the loop decided."""

    name = "recording"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        path: str = field(default="vistad-{session}.jsonl", metadata={"help": "output file (relative to the config file); {session} = the session id"})
        overwrite: bool = False
        fsync_interval_s: float = field(default=1.0, metadata={"min": 0.0, "max": 60.0, "help": "longest time between fsyncs (0: after every write); each line is flushed at once"})

    def __init__(self, options: "RecordingOutput.Options", ctx) -> None:
        session = vlog.current_session() or vlog.new_session_id()  # outside a run (tests): a fresh id
        self.path = ctx.resolve_path(options.path.replace("{session}", session))
        self.options = options
        self.ctx = ctx
        self.lines = 0
        self.errors = 0
        self.fsyncs = 0
        self._q: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._file = None
        # Durability is about the disk, in wall time, on a thread off the loop: the injected
        # (maybe virtual) clock is not the right one for "at least once a second".
        self._wall = time.monotonic
        self._loop: asyncio.AbstractEventLoop | None = None
        self._failing = False  # the last write failed (a fault was reported for this stretch)
        bus = getattr(ctx, "bus", None)  # a bare test context has no bus (and no run to summarize)
        self._unsubscribe = bus.subscribe(topics.SUMMARY, self._on_summary) if bus is not None else (lambda: None)

    async def start(self) -> None:
        if self.path.is_dir():
            raise InputError(f"{self.path}: [output.recording] path is a directory; expected a file path such as {self.path / 'vistad-{session}.jsonl'}")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # "x": an existing file is refused atomically (no check-then-open race); a file this
            # process wrote itself (a reload swapping the pipeline) is continued, not refused
            mode = "a" if self.path.resolve() in _WRITTEN_BY_THIS_PROCESS else ("w" if self.options.overwrite else "x")
            self._file = open(self.path, mode, encoding="utf-8")
            _WRITTEN_BY_THIS_PROCESS.add(self.path.resolve())
        except FileExistsError:
            raise InputError(f"{self.path}: recording file exists; choose another [output.recording] path or set [output.recording] overwrite = true") from None
        except OSError as e:
            raise InputError(f"{self.path}: cannot create recording file ({e.strerror or e}); check [output.recording] path") from None
        self._loop = asyncio.get_running_loop()
        self._thread = threading.Thread(target=self._writer, name="vistad-recording", daemon=True)
        self._thread.start()
        log.info("recording_started", path=str(self.path), fsync_interval_s=self.options.fsync_interval_s)

    def _writer(self) -> None:
        """Write + flush each batch of queued lines at once; fsync when the oldest unsynced
        write is ``fsync_interval_s`` old (and at the end)."""
        f = self._file
        interval = float(self.options.fsync_interval_s)
        unsynced_since: float | None = None
        stopping = False
        while not stopping:
            timeout = None if unsynced_since is None else max(0.0, unsynced_since + interval - self._wall())
            try:
                batch = [self._q.get(timeout=timeout)]
            except queue.Empty:
                batch = []
            while True:  # whatever else is queued goes in the same write
                try:
                    batch.append(self._q.get_nowait())
                except queue.Empty:
                    break
            if _STOP in batch:
                stopping = True
                batch = [b for b in batch if b is not _STOP]
            if batch:
                try:
                    f.write("".join(batch))
                    f.flush()  # in the kernel now: a killed process loses nothing written
                    self._failing = False
                except (OSError, ValueError) as e:
                    self._write_failed(e)
                if unsynced_since is None:
                    unsynced_since = self._wall()
            if unsynced_since is not None and (stopping or self._wall() - unsynced_since >= interval):
                self._fsync()
                unsynced_since = None

    def _fsync(self) -> None:
        try:
            os.fsync(self._file.fileno())
            self.fsyncs += 1
        except (OSError, ValueError) as e:
            self._write_failed(e)

    def _write_failed(self, e: BaseException) -> None:
        """(writer thread) Count the failure; the first of a stretch becomes a WARN fault, handed
        to the loop (report_fault is not thread-safe)."""
        self.errors += 1
        if self._failing:
            return
        self._failing = True
        why = getattr(e, "strerror", None) or str(e) or type(e).__name__
        if self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._report_write_fault, why)
            except RuntimeError:  # the loop is closed: the run is over, the count stays in stats
                pass

    def _report_write_fault(self, why: str) -> None:
        log.error("recording_write_failed", path=str(self.path), error=why)
        self.ctx.report_fault(Fault("output.recording", f"cannot write {self.path} ({why}): the recording is incomplete",
                                    FaultLevel.WARN, self.ctx.clock.now(), {"path": str(self.path)}))

    def _put(self, obj: dict[str, Any]) -> None:
        try:
            line = jsonio.dumps_line(obj, where=str(self.path))
        except ValueError:  # a NaN somewhere (e.g. in simulator truth): write null, never stop the loop
            line = jsonio.dumps_line(jsonio.finite_or_none(obj), where=str(self.path))
        except TypeError as e:  # something without a JSON form: count it, do not break the loop
            self.errors += 1
            log.error("recording_unserialisable", error=str(e))
            return
        self._q.put(line)

    def submit(self, command: MagnetCommand) -> None:
        """Every command also gets an event line (operator requests produce commands that no
        frame record carries); ``seq`` identifies it in both."""
        if self._thread is None:
            return
        self._put({"event": "command", "t": round(command.t_issued, 6), "command": command.to_json()})

    def record(self, record: FrameRecord) -> None:
        if self._thread is None:
            return
        self._put(record.to_json())
        self.lines += 1

    def hold(self, reason: str) -> None:
        """The daemon held its outputs (a fault, a pause, the shutdown): one event line, so the
        recording shows why motion stopped."""
        if self._thread is None:
            return
        self._put({"event": "hold", "t": round(float(self.ctx.clock.now()), 6), "reason": str(reason)})

    def _on_summary(self, summary: dict[str, Any]) -> None:
        """The run summary, once, before the outputs close: the recording's last line."""
        if self._thread is None:
            return
        self._put({"event": "summary", "t": round(float(self.ctx.clock.now()), 6), "summary": summary})

    def ready(self) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        return {"path": str(self.path), "lines": self.lines, "write_errors": self.errors, "fsyncs": self.fsyncs}

    async def close(self) -> None:
        self._unsubscribe()
        if self._thread is not None:
            self._q.put(_STOP)
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._file is not None:
            try:
                self._file.close()  # flushes: may fail like any write
            except OSError as e:
                self._write_failed(e)
            self._file = None


@hookimpl
def vistad_register_outputs():
    return [RecordingOutput]
