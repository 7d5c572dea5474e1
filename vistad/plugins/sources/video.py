"""``video`` source: a recorded fluoroscopy sequence from a video file or a folder of images.

Decoding runs on the source's own single-thread executor (never on the loop). ``pace =
"realtime"`` delivers frames at ``fps`` on the injected clock; ``"fast"`` delivers each frame as
soon as the pipeline has taken the previous one (nothing is dropped), for replays and tests.
A corrupt image in a folder is skipped, counted and logged; a file that cannot be opened is a
clear start-up error.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar, AsyncIterator

import numpy as np
import structlog

from vistad.errors import InputError
from vistad.hookspecs import hookimpl
from vistad.imageops import to_gray_uint8
from vistad.types import Frame

log = structlog.get_logger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")


class FrameReader:
    """Blocking reader over a video file or an image folder (used by the source and by replay)."""

    def __init__(self, path: Path) -> None:
        import cv2

        self.path = path
        self.corrupt = 0
        self._files: list[Path] | None = None
        self._cap = None
        if path.is_dir():
            self._files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
            if not self._files:
                raise InputError(f"{path}: folder holds no images ({', '.join(IMAGE_SUFFIXES)})")
            self.fps_hint = None
        elif path.is_file():
            cap = cv2.VideoCapture(str(path))
            if not cap.isOpened():
                raise InputError(f"{path}: cannot open as a video (unsupported codec or not a video file)")
            self._cap = cap
            fps = cap.get(cv2.CAP_PROP_FPS)
            self.fps_hint = float(fps) if fps and np.isfinite(fps) and fps > 0 else None
        else:
            raise InputError(f"{path}: video file or image folder not found")
        self._i = 0

    def read(self) -> tuple[int, np.ndarray] | None:
        """(index, gray uint8 image), or None at the end. Corrupt images are skipped (counted)."""
        import cv2

        while True:
            if self._files is not None:
                if self._i >= len(self._files):
                    return None
                p = self._files[self._i]
                idx = self._i
                self._i += 1
                img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
                if img is None or img.size == 0:
                    self.corrupt += 1
                    log.warning("frame_corrupt", file=str(p))
                    continue
                return idx, to_gray_uint8(img)
            ok, img = self._cap.read()
            if not ok or img is None:
                return None
            idx = self._i
            self._i += 1
            return idx, to_gray_uint8(img)

    def describe(self, idx: int) -> str:
        """The file that frame ``idx`` came from (an image of the folder, or the video)."""
        if self._files is not None and 0 <= idx < len(self._files):
            return str(self._files[idx])
        return str(self.path)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


class VideoSource:
    """Frames from a video file or an image folder, paced in real time or as fast as consumed."""

    name = "video"
    kind = "source"
    accepts_pulse_requests: ClassVar[bool] = False  # frames come as they were taken: no per-pulse gating

    @dataclass(frozen=True)
    class Options:
        path: str = field(default="", metadata={"help": "video file or folder of images (relative to the config file)"})
        fps: float | None = field(default=None, metadata={"min": 0.1, "help": "frame rate; default: the video's own, else 15"})
        pace: str = field(default="realtime", metadata={"choices": ("realtime", "fast")})
        loop: bool = field(default=False, metadata={"help": "start again at the end"})

    def __init__(self, options: "VideoSource.Options", ctx) -> None:
        if not options.path:
            raise InputError("[source.video] path is required (a video file or a folder of images)")
        self.options = options
        self.ctx = ctx
        self.path = ctx.resolve_path(options.path)
        self._reader = FrameReader(self.path)  # fails now, with a clear message, if unreadable
        self.fps = options.fps or self._reader.fps_hint or 15.0
        self.paced = options.pace == "realtime"
        self._pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="vistad-video")
        self.frames_dropped = 0

    @property
    def corrupt(self) -> int:
        return self._reader.corrupt

    async def frames(self) -> AsyncIterator[Frame]:
        loop = asyncio.get_running_loop()
        clock = self.ctx.clock
        seq = 0
        t0 = clock.now()
        while True:
            item = await loop.run_in_executor(self._pool, self._reader.read)
            if item is None:
                if not self.options.loop:
                    return
                self._reader.close()
                self._reader = FrameReader(self.path)
                continue
            idx, img = item
            if self.paced:
                await clock.sleep_until(t0 + seq / self.fps)
            yield Frame(seq=seq, t_acquired=clock.now(), image=img, source=f"video:{self.path.name}", truth={"video_index": idx, "video_t": idx / self.fps})
            seq += 1

    async def close(self) -> None:
        self._reader.close()
        self._pool.shutdown(wait=False, cancel_futures=True)


@hookimpl
def vistad_register_sources():
    return [VideoSource]
