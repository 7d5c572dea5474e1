"""``capture`` source: live frames through ``cv2.VideoCapture`` (a frame grabber, a device index,
or a stream URL). Frames are stamped with the injected clock at arrival. When the device goes
away the source reports "disconnected" (log + fault WARN, so the supervisor's stale-stream rule
holds navigation) and reconnects with exponential backoff."""

from __future__ import annotations

import asyncio
import concurrent.futures
from dataclasses import dataclass, field
from typing import ClassVar, AsyncIterator

import structlog

from vistad.hookspecs import hookimpl
from vistad.imageops import to_gray_uint8
from vistad.types import Fault, FaultLevel, Frame

log = structlog.get_logger(__name__)


class CaptureSource:
    """Live capture from a device index or URL, with reconnect and backoff."""

    name = "capture"
    kind = "source"
    accepts_pulse_requests: ClassVar[bool] = False  # frames come as they were taken: no per-pulse gating

    @dataclass(frozen=True)
    class Options:
        device: str = field(default="0", metadata={"help": "device index (\"0\") or URL / path understood by OpenCV"})
        width: int | None = None
        height: int | None = None
        fps: float | None = None
        backoff_initial_s: float = field(default=0.5, metadata={"min": 0.01})
        backoff_max_s: float = field(default=10.0, metadata={"min": 0.01})
        read_timeout_s: float = field(default=2.0, metadata={"min": 0.05})

    def __init__(self, options: "CaptureSource.Options", ctx) -> None:
        self.options = options
        self.ctx = ctx
        self.paced = True
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vistad-capture")
        self._cap = None
        self.status = "connecting"
        self.reconnects = 0
        self.frames_dropped = 0
        self._closed = False

    def _open(self) -> bool:
        import cv2

        dev = self.options.device
        target = int(dev) if dev.isdigit() else dev
        cap = cv2.VideoCapture(target)
        if not cap.isOpened():
            cap.release()
            return False
        if self.options.width:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.options.width)
        if self.options.height:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.options.height)
        if self.options.fps:
            cap.set(cv2.CAP_PROP_FPS, self.options.fps)
        self._cap = cap
        return True

    def _read(self):
        ok, img = self._cap.read()
        return img if ok and img is not None and img.size else None

    def _set_status(self, status: str, detail: str = "") -> None:
        if status != self.status:
            self.status = status
            log.info("capture_status", status=status, device=self.options.device, detail=detail)
            if status == "disconnected":
                self.ctx.report_fault(Fault("source.capture", f"capture device {self.options.device} disconnected {detail}".strip(), FaultLevel.WARN, self.ctx.clock.now()))

    async def frames(self) -> AsyncIterator[Frame]:
        loop = asyncio.get_running_loop()
        clock = self.ctx.clock
        backoff = self.options.backoff_initial_s
        seq = 0
        while not self._closed:
            if self._cap is None:
                opened = await loop.run_in_executor(self._pool, self._open)
                if not opened:
                    self._set_status("disconnected", f"(retry in {backoff:.1f} s)")
                    await clock.sleep(backoff)
                    backoff = min(self.options.backoff_max_s, backoff * 2)
                    continue
                self.reconnects += 1
                backoff = self.options.backoff_initial_s
                self._set_status("connected")
            try:
                img = await asyncio.wait_for(loop.run_in_executor(self._pool, self._read), self.options.read_timeout_s)
            except asyncio.TimeoutError:
                img = None
            if img is None:
                self._cap.release()
                self._cap = None
                self._set_status("disconnected", "(read failed)")
                continue
            yield Frame(seq=seq, t_acquired=clock.now(), image=to_gray_uint8(img), source=f"capture:{self.options.device}")
            seq += 1

    async def close(self) -> None:
        self._closed = True
        if self._cap is not None:
            self._pool.submit(self._cap.release)
        self._pool.shutdown(wait=False)


@hookimpl
def vistad_register_sources():
    return [CaptureSource]
