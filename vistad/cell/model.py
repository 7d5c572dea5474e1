"""The cell file (CELL.json) that ``vistad cell calibrate`` writes, and its loader.

``base_from_twin`` is T_base_twin: a point X in the twin frame (mm) is ``R X + t`` in the robot
base frame (``lbr_link_0``, mm), with ``t = position_mm`` and ``R`` the unit quaternion
``quaternion_wxyz``. The FRI output reads it through ``[output.fri] cell = "cell.json"``
(instead of inline ``base_from_twin`` numbers, with ``anchor = "base"``)::

    from vistad.cell import load_cell
    base_from_twin = load_cell(ctx.resolve_path(o.cell)).base_from_twin_table
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vistad.errors import InputError
from vistad.io.transforms import Pose, pose_from_config


@dataclass(frozen=True)
class Cell:
    """A loaded cell file. ``base_from_twin`` = T_base_twin (twin mm -> base mm)."""

    base_from_twin: Pose
    rms_mm: float | None
    residuals_mm: dict[str, float] = field(default_factory=dict)
    rejected: dict[str, float] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    path: str = "<cell>"

    @property
    def base_from_twin_table(self) -> dict[str, list[float]]:
        """``{position_mm, quaternion_wxyz}``: the form ``[output.fri] base_from_twin`` takes."""
        return {"position_mm": [float(x) for x in self.base_from_twin.position_mm],
                "quaternion_wxyz": [float(x) for x in self.base_from_twin.quaternion_wxyz]}


def load_cell(path: str | Path) -> Cell:
    """Read and validate CELL.json; any problem is one InputError naming the file and the key."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{path}: cell file not found (make one with `vistad cell calibrate`)") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read cell file ({e.strerror})") from None
    try:
        raw = json.loads(data, parse_constant=_no_constant)
    except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as e:
        raise InputError(f"{path}: not strict JSON ({getattr(e, 'msg', e)})") from None
    if not isinstance(raw, dict):
        raise InputError(f"{path}: expected a JSON object with 'base_from_twin'")
    if "base_from_twin" not in raw:
        raise InputError(f"{path}: key 'base_from_twin' missing: expected {{position_mm, quaternion_wxyz}}")
    table = raw["base_from_twin"]
    if isinstance(table, dict) and set(table) - {"position_mm", "quaternion_wxyz"}:
        extra = sorted(set(table) - {"position_mm", "quaternion_wxyz"})[0]
        raise InputError(f"{path}: key 'base_from_twin.{extra}' is unknown: expected position_mm and quaternion_wxyz")
    if isinstance(table, dict) and "quaternion_wxyz" not in table:
        raise InputError(f"{path}: key 'base_from_twin.quaternion_wxyz' missing: expected [w, x, y, z]")
    pose = pose_from_config(table, f"{path}: key 'base_from_twin'")
    rms = raw.get("rms_mm")
    if rms is not None and not (isinstance(rms, (int, float)) and not isinstance(rms, bool) and math.isfinite(rms) and rms >= 0):
        raise InputError(f"{path}: key 'rms_mm' = {rms!r}: expected a non-negative number (mm)")
    res = raw.get("residuals_mm", {})
    rej = raw.get("rejected", {})
    for key, m in (("residuals_mm", res), ("rejected", rej)):
        if not isinstance(m, dict):
            raise InputError(f"{path}: key '{key}' = {m!r}: expected a map of point names to distances (mm)")
        for name, v in m.items():
            if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and v >= 0):
                raise InputError(f"{path}: key '{key}.{name}' = {v!r}: expected a finite non-negative distance (mm)")
    prov = raw.get("provenance", {})
    return Cell(pose, None if rms is None else float(rms), {str(k): float(v) for k, v in res.items()},
                {str(k): float(v) for k, v in rej.items()}, prov if isinstance(prov, dict) else {}, str(path))


def _no_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a number (strict JSON has no NaN/Infinity)")
