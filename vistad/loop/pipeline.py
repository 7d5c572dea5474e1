"""The per-frame perception path shared by the daemon and ``vistad replay``.

``FrameValidator`` rejects bad frames (wrong type, wrong size, empty) with one clear reason;
``Perception`` holds the detector and the localizer and counts plugin failures, so that an
exception inside a plugin drops that frame (logged with the plugin's name) and never crashes
the loop. Only the daemon decides what a repeated failure means (HOLD by policy).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import structlog

from vistad.protocols import Detector, Localizer
from vistad.types import Detection, Frame, NavState

log = structlog.get_logger("vistad.pipeline")


class FrameValidator:
    """Checks each frame against what the registration expects (uint8, 2-D, image size)."""

    def __init__(self, image_size: tuple[int, int] | None) -> None:
        self.image_size = image_size  # (width, height) or None to accept any size
        self.rejected: dict[str, int] = {}
        self._warned: set[str] = set()

    def check(self, frame: Frame) -> str | None:
        """None if the frame is usable, else the reason (counted, logged once per reason)."""
        img = frame.image
        reason = None
        if not isinstance(img, np.ndarray):
            reason = f"frame is {type(img).__name__}, expected a numpy image"
        elif img.size == 0:
            reason = "frame is empty"
        elif img.ndim != 2:
            reason = f"frame has shape {list(img.shape)}, expected a 2-D grayscale image"
        elif img.dtype != np.uint8:
            reason = f"frame dtype is {img.dtype}, expected uint8"
        elif self.image_size is not None and (img.shape[1], img.shape[0]) != tuple(self.image_size):
            reason = f"frame is {img.shape[1]}x{img.shape[0]} px, the registration expects {self.image_size[0]}x{self.image_size[1]}"
        if reason is not None:
            key = reason.split(",")[0]
            self.rejected[key] = self.rejected.get(key, 0) + 1
            if key not in self._warned:
                self._warned.add(key)
                log.warning("frame_rejected", seq=frame.seq, reason=reason, source=frame.source)
        return reason

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())


def to_gray_uint8(image: np.ndarray) -> np.ndarray:
    """Convert what a video decoder gives (BGR/BGRA/gray, 8 or 16 bit) to 2-D uint8."""
    import cv2

    img = image
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        elif img.shape[2] == 4:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY)
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8 and img.size:
        lo, hi = float(np.min(img)), float(np.max(img))
        img = np.zeros(img.shape, np.uint8) if hi <= lo else ((img - lo) * (255.0 / (hi - lo))).astype(np.uint8)
    return np.ascontiguousarray(img)


@dataclass
class PluginHealth:
    """Consecutive and total exceptions of one plugin."""

    name: str
    consecutive: int = 0
    total: int = 0
    last_error: str = ""

    def ok(self) -> None:
        self.consecutive = 0

    def failed(self, exc: BaseException) -> None:
        self.consecutive += 1
        self.total += 1
        self.last_error = f"{type(exc).__name__}: {exc}"


@dataclass
class Perception:
    detector: Detector
    localizer: Localizer
    detector_health: PluginHealth = field(init=False)
    localizer_health: PluginHealth = field(init=False)

    def __post_init__(self) -> None:
        self.detector_health = PluginHealth(f"detector.{self.detector.name}")
        self.localizer_health = PluginHealth(f"localizer.{self.localizer.name}")

    def detect(self, frame: Frame) -> list[Detection] | None:
        """Run the detector (blocking; the daemon calls this on its executor). None on failure."""
        try:
            hint = self.localizer.hint(frame.t_acquired)
            cands = self.detector.detect(frame.image, hint)
        except Exception as e:  # a plugin bug must not take the loop down
            return self.failed(frame, e)
        return self.accepted(cands)

    def failed(self, frame: Frame, e: BaseException) -> None:
        self.detector_health.failed(e)
        log.error("plugin_failed", plugin=self.detector_health.name, seq=frame.seq, error=self.detector_health.last_error)
        return None

    def accepted(self, cands: list[Detection]) -> list[Detection]:
        self.detector_health.ok()
        return [c for c in cands if _finite_detection(c)]

    def localize(self, frame: Frame, candidates: list[Detection]) -> tuple[bool, NavState | None]:
        """(ok, state). ok is False when the localizer raised (frame dropped)."""
        try:
            state = self.localizer.update(frame.seq, frame.t_acquired, candidates)
        except Exception as e:
            self.localizer_health.failed(e)
            log.error("plugin_failed", plugin=self.localizer_health.name, seq=frame.seq, error=self.localizer_health.last_error)
            return False, None
        self.localizer_health.ok()
        return True, state


def _finite_detection(d: Detection) -> bool:
    return bool(np.isfinite(d.u_px) and np.isfinite(d.v_px) and np.isfinite(d.confidence) and 0.0 <= d.confidence <= 1.0)
