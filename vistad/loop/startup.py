"""Checks the daemon runs before it will arm: the cell check of the running config.

``vistad cell check`` (every pose the plan can ask for reachable and clear) runs at start-up
and after each reload when the config's ``[cell] check_before_arm`` policy asks for it
(``real``: only with real hardware, ``always``, ``never``). It takes seconds of CPU, so it runs
off the loop; arming waits for it and is refused while it has failed.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any

import structlog

if TYPE_CHECKING:
    from vistad.config import Config

log = structlog.get_logger("vistad.startup")


class CellCheck:
    """The cell check of one config and the arm check it implies (``Daemon.arm_checks``)."""

    def __init__(self) -> None:
        self.report: Any = None  # vistad.cell.check.CellReport; None while not run or not required
        self.pending = False

    async def run(self, cfg: "Config") -> None:
        from vistad.cell.check import check_cell
        from vistad.cell.options import CellOptions
        from vistad.config import real_hardware

        policy = (cfg.settings.get("cell") or CellOptions()).check_before_arm
        self.report = None
        if policy == "never" or (policy == "real" and not real_hardware(cfg)):
            return
        self.pending = True
        try:
            self.report = await asyncio.get_running_loop().run_in_executor(None, check_cell, cfg)
        finally:
            self.pending = False
        if not self.report.ok:
            log.error("cell_check_failed", failures=[str(f) for f in self.report.failures][:10])
        else:
            log.info("cell_check_passed", poses=len(self.report.poses))

    def refusal(self, _daemon: Any, what: str) -> str | None:
        """Why arming (or start/resume) is refused now, or None."""
        if self.pending:
            return "the cell check (vistad cell check) is still running"
        rep = self.report
        if rep is None or rep.ok:
            return None
        names = "; ".join(str(f) for f in rep.failures[:5])
        more = f" (+{len(rep.failures) - 5} more)" if len(rep.failures) > 5 else ""
        return f"the cell check failed: {names}{more}; run `vistad cell check -c CONFIG` for the table"
