"""The region of interest, shared by every detector: validated once, clipped per image.

Only detections inside the ROI count (VISTA step 3): instruments and anatomy outside it are
never candidates. Coordinates are image pixels (u right, v down).
"""

from __future__ import annotations

import math
from typing import Any

from vistad.errors import InputError


def check_roi(roi: Any) -> tuple[float, float, float, float] | None:
    """``roi`` as (u0, v0, u1, v1) floats, None for the whole image; InputError if malformed."""
    if roi is None:
        return None
    try:
        u0, v0, u1, v1 = (float(x) for x in roi)
    except (TypeError, ValueError):
        raise InputError(f"roi_px = {roi!r}, expected four numbers u0, v0, u1, v1") from None
    if not all(math.isfinite(x) for x in (u0, v0, u1, v1)) or u1 <= u0 or v1 <= v0:
        raise InputError(f"roi_px = {roi!r}, expected finite u0 < u1 and v0 < v1 (pixels)")
    return (u0, v0, u1, v1)


def roi_box(roi: tuple[float, float, float, float] | None, w: int, h: int) -> tuple[int, int, int, int] | None:
    """The ROI as integer pixel bounds [u0, u1) x [v0, v1) clipped to a w x h image; None if it
    does not overlap the image."""
    if roi is None:
        return (0, 0, w, h)
    u0, v0, u1, v1 = roi
    box = (max(0, int(math.ceil(u0))), max(0, int(math.ceil(v0))), min(w, int(math.floor(u1)) + 1), min(h, int(math.floor(v1)) + 1))
    return box if box[2] > box[0] and box[3] > box[1] else None
