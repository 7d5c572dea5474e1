"""``recording`` output: one JSON line per frame (state, detection, command, latencies, truth),
plus one ``{"event": "command", ...}`` line per command handed to the outputs.

Lines are buffered in memory and written by a background thread, so the loop never waits for
the disk. The file is opened at start; an existing file is not overwritten unless
``overwrite = true`` (a session's record is never lost by a restart). ``{session}`` in the path
is replaced by the session start time (UTC, from the wall clock, only for the file name).
"""

from __future__ import annotations

import json
import queue
import threading
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.types import FrameRecord, MagnetCommand

log = structlog.get_logger(__name__)


class RecordingOutput:
    """Per-frame JSONL recording of everything the loop decided."""

    name = "recording"
    kind = "output"
    controls_arm = False

    @dataclass(frozen=True)
    class Options:
        path: str = field(default="vistad-{session}.jsonl", metadata={"help": "output file (relative to the config file); {session} = start time"})
        overwrite: bool = False
        flush_every: int = field(default=30, metadata={"min": 1, "help": "frames between flushes"})

    def __init__(self, options: "RecordingOutput.Options", ctx) -> None:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        self.path = ctx.resolve_path(options.path.replace("{session}", stamp))
        self.options = options
        self.ctx = ctx
        self.lines = 0
        self._q: queue.SimpleQueue[str | None] = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._file = None
        self.errors = 0

    async def start(self) -> None:
        if self.path.exists() and not self.options.overwrite:
            raise InputError(f"{self.path}: recording file exists; choose another [output.recording] path or set overwrite = true")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "w", encoding="utf-8")
        except OSError as e:
            raise InputError(f"{self.path}: cannot create recording file ({e.strerror})") from None
        self._thread = threading.Thread(target=self._writer, name="vistad-recording", daemon=True)
        self._thread.start()
        log.info("recording_started", path=str(self.path))

    def _writer(self) -> None:
        n = 0
        while True:
            line = self._q.get()
            if line is None:
                break
            try:
                self._file.write(line)
                n += 1
                if n % self.options.flush_every == 0:
                    self._file.flush()
            except OSError:
                self.errors += 1
        self._file.flush()

    def submit(self, command: MagnetCommand) -> None:
        """Every command also gets an event line (operator requests produce commands that no
        frame record carries); ``seq`` identifies it in both."""
        if self._thread is None:
            return
        self._q.put(json.dumps({"event": "command", "t": round(command.t_issued, 6), "command": command.to_json()}) + "\n")

    def record(self, record: FrameRecord) -> None:
        if self._thread is None:
            return
        obj = record.to_json()
        try:
            line = json.dumps(obj, allow_nan=False, default=_default)
        except ValueError:  # a NaN somewhere (e.g. in simulator truth): write null, never crash
            line = json.dumps(_no_nan(obj), allow_nan=False, default=_default)
        self._q.put(line + "\n")
        self.lines += 1

    def hold(self, reason: str) -> None:
        return None

    def ready(self) -> bool:
        return True

    def stats(self) -> dict[str, Any]:
        return {"path": str(self.path), "lines": self.lines, "write_errors": self.errors}

    async def close(self) -> None:
        if self._thread is not None:
            self._q.put(None)
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._file is not None:
            self._file.close()
            self._file = None


def _no_nan(o: Any) -> Any:
    import math

    if isinstance(o, float):
        return o if math.isfinite(o) else None
    if isinstance(o, dict):
        return {k: _no_nan(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_no_nan(v) for v in o]
    return o


def _default(o: Any) -> Any:
    try:
        import numpy as np

        if isinstance(o, np.generic):
            return o.item()
        if isinstance(o, np.ndarray):
            return o.tolist()
    except ImportError:
        pass
    return str(o)


@hookimpl
def vistad_register_outputs():
    return [RecordingOutput]
