"""Progress for the long-running tools, on a terminal only (rich).

    with progress_bar(total=n, description="sim render", unit="frames") as bar:
        for ...:
            bar.advance()

    with stage("twin build: centerline (voxelize + skeletonize)"):
        cl = centerline_from_mesh(...)

Off a terminal (CI, pipes, systemd) both are silent: no ``\\r`` sequences land in logs. A bar
shows the count, the rate and the time left when ``total`` is known (the elapsed time and the
count otherwise); a stage shows a spinner and the elapsed time. Both vanish when done, so the
command's own one-line result stays the last thing printed.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator
from typing import IO, Any

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)


def on_tty(stream: IO[str] | None = None) -> bool:
    stream = stream or sys.stderr
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class _Bar:
    def __init__(self, progress: Progress | None, task: Any) -> None:
        self._p, self._task = progress, task

    def advance(self, n: float = 1.0) -> None:
        if self._p is not None:
            self._p.advance(self._task, n)

    def update(self, completed: float, total: float | None = None) -> None:
        if self._p is not None:
            self._p.update(self._task, completed=completed, **({"total": total} if total is not None else {}))


@contextlib.contextmanager
def progress_bar(total: float | None, description: str, *, unit: str = "", stream: IO[str] | None = None,
                 force: bool | None = None) -> Iterator[_Bar]:
    """A transient bar on ``stream`` (stderr) when it is a terminal (``force`` overrides)."""
    show = on_tty(stream) if force is None else force
    if not show:
        yield _Bar(None, None)
        return
    console = Console(file=stream or sys.stderr, force_terminal=True if force else None)
    columns = [TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
               TextColumn(unit), TimeElapsedColumn()]
    if total:
        columns.append(TextColumn("eta"))
        columns.append(TimeRemainingColumn())
    with Progress(*columns, console=console, transient=True) as p:
        yield _Bar(p, p.add_task(description, total=total))


@contextlib.contextmanager
def stage(description: str, *, stream: IO[str] | None = None, force: bool | None = None) -> Iterator[None]:
    """A transient spinner with the elapsed time for one long step."""
    show = on_tty(stream) if force is None else force
    if not show:
        yield
        return
    console = Console(file=stream or sys.stderr, force_terminal=True if force else None)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), TimeElapsedColumn(), console=console, transient=True) as p:
        p.add_task(description, total=None)
        yield


__all__ = ["progress_bar", "stage", "on_tty"]
