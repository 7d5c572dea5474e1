"""Image conversions shared by the frame sources (below the loop: sources must not import it)."""

from __future__ import annotations

import numpy as np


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
