"""The ``[cell]`` config table: the physical cell around the arm (for ``vistad cell check`` / ``touch``).

Frames: the table plane and the keep-out boxes are in the robot **base** frame (``lbr_link_0``,
mm): they are fixed to the room, not to the phantom. Every key is optional; an unset table plane
or an empty keep-out list is not checked.

Example::

    [cell]
    pointer_tip_mm = [0.0, 0.0, 150.0]        # touch: the pointer tip in the flange frame
    joint_margin_deg = 3.0
    table_point_mm = [0.0, 0.0, 0.0]          # the plane the arm and the phantom stand on
    table_normal = [0.0, 0.0, 1.0]            # pointing up, into the free side
    keep_out = [ { name = "c-arm detector", min_mm = [300.0, -400.0, 700.0], max_mm = [900.0, 400.0, 1100.0] } ]
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

#: The start configuration when the config names none: the emulator's and the lab's usual
#: "flange straight down, 546 mm in front" posture (A4 = -90, A6 = 60 keep clear of singularities).
DEFAULT_START_Q_DEG = (0.0, 30.0, 0.0, -90.0, 0.0, 60.0, 0.0)


@dataclass(frozen=True)
class KeepOutBox:
    """An axis-aligned box in the base frame (mm) that no part of the arm or magnet may enter."""

    name: str
    min_mm: np.ndarray
    max_mm: np.ndarray


@dataclass(frozen=True)
class CellOptions:
    """The ``[cell]`` table (see the module docstring)."""

    pointer_tip_mm: tuple[float, ...] | None = field(default=None, metadata={"help": "touch: pointer tool tip in the flange frame (mm)"})
    start_q_deg: tuple[float, ...] = field(default=DEFAULT_START_Q_DEG, metadata={"help": "check: the arm's start configuration A1..A7 (deg): IK seed and rest posture"})
    joint_margin_deg: float = field(default=3.0, metadata={"min": 0.0, "max": 60.0, "help": "check: every joint at least this far inside the command limits (deg; those are already 1 deg inside the hard stops)"})
    min_singular_mm: float = field(default=40.0, metadata={"min": 0.0, "help": "check: smallest singular value of the task Jacobian (mm/rad, rotation weighted 200 mm/rad); below it the IK damps and tracking degrades"})
    magnet_radius_mm: float = field(default=25.0, metadata={"min": 0.0, "help": "check: clearance kept around the magnet centre"})
    link_radius_mm: float = field(default=60.0, metadata={"min": 0.0, "help": "check: clearance kept around the arm's links (elbow, wrist, flange)"})
    table_point_mm: tuple[float, ...] | None = field(default=None, metadata={"help": "check: a point on the table plane, base frame (mm); unset = no table check"})
    table_normal: tuple[float, ...] = field(default=(0.0, 0.0, 1.0), metadata={"help": "check: the table plane's normal, toward the free side (base frame)"})
    keep_out: tuple[dict, ...] = field(default=(), metadata={"help": "check: boxes {name, min_mm, max_mm} (base frame) nothing may enter"})
    path_step_mm: float = field(default=2.0, metadata={"min": 0.1, "max": 20.0, "help": "check: the motion between poses is followed in steps this long"})
    plot: str | None = field(default=None, metadata={"help": "check: write the margins PNG here (default: beside the config, cell-check.png)"})
    check_before_arm: str = field(default="real", metadata={"choices": ("real", "always", "never"), "help": "the daemon runs `vistad cell check` at start-up and refuses to arm on failure: with real hardware only (real), always, or never"})

    def __post_init__(self) -> None:
        for key, n in (("pointer_tip_mm", 3), ("start_q_deg", 7), ("table_point_mm", 3), ("table_normal", 3)):
            v = getattr(self, key)
            if v is not None and (len(v) != n or not all(math.isfinite(x) for x in v)):
                raise ValueError(f"{key} = {list(v)}: expected {n} finite numbers")
        if float(np.linalg.norm(self.table_normal)) < 1e-9:
            raise ValueError(f"table_normal = {list(self.table_normal)}: expected a non-zero direction")
        self.boxes()   # validates keep_out

    def boxes(self) -> tuple[KeepOutBox, ...]:
        out = []
        for i, b in enumerate(self.keep_out):
            where = f"keep_out[{i}]"
            unknown = sorted(set(b) - {"name", "min_mm", "max_mm"})
            if unknown:
                raise ValueError(f"{where}: key '{unknown[0]}' is unknown; expected name, min_mm, max_mm")
            name = b.get("name", f"box {i}")
            if not isinstance(name, str):
                raise ValueError(f"{where}.name = {name!r}: expected a string")
            corners = []
            for key in ("min_mm", "max_mm"):
                v = b.get(key)
                if not (isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
                    raise ValueError(f"{where}.{key} = {v!r}: expected [x, y, z] in mm (base frame)")
                corners.append(np.array(v, dtype=float))
            if not np.all(corners[0] < corners[1]):
                raise ValueError(f"{where} ({name}): min_mm {corners[0].tolist()} must be below max_mm {corners[1].tolist()} on every axis")
            out.append(KeepOutBox(name, corners[0], corners[1]))
        return tuple(out)

    @property
    def start_q_rad(self) -> np.ndarray:
        return np.radians(np.asarray(self.start_q_deg, dtype=float))
