"""The robot cell: arm-to-twin calibration (CELL.json), touching points with the arm, and the
reachability check before arming.

Public API (imported lazily, so ``vistad.config`` can read the ``[cell]`` table cheaply)::

    from vistad.cell import load_cell, check_cell
    cell = load_cell("cell.json")          # .base_from_twin (Pose), .base_from_twin_table
    report = check_cell(config)            # .ok, .failures (every unreachable pose, named)
"""

from __future__ import annotations

from typing import Any

__all__ = ["load_cell", "Cell", "check_cell", "CellReport"]


def __getattr__(name: str) -> Any:
    if name in ("load_cell", "Cell"):
        from vistad.cell import model

        return getattr(model, name)
    if name in ("check_cell", "CellReport"):
        from vistad.cell import check

        return getattr(check, name)
    raise AttributeError(f"module 'vistad.cell' has no attribute {name!r}")
