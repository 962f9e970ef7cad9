"""Terminal output: the status lines of stages and rich progress bars with rate and ETA."""

from __future__ import annotations

import os
import sys

from rich.console import Console
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, ProgressColumn, Task, TextColumn,
                           TimeElapsedColumn, TimeRemainingColumn)
from rich.text import Text

# Piped or logged output (CI, `| tee`) gets 120 columns so tables are not folded at rich's 80.
_PIPE_WIDTH = None if sys.stdout.isatty() or os.environ.get("COLUMNS") else 120
console = Console(highlight=False, width=_PIPE_WIDTH)
err_console = Console(stderr=True, highlight=False)


def say(line: str) -> None:
    """One status line on stdout (rich markup allowed)."""
    console.print(line)


def warn(line: str) -> None:
    """One warning line on stderr."""
    err_console.print(f"[yellow]warning:[/] {line}")


class RateColumn(ProgressColumn):
    """Items per second, with the item's unit (`pairs/s`, `frames/s`, `steps/s`; a task's own `unit` field first)."""

    def __init__(self, unit: str) -> None:
        super().__init__()
        self.unit = unit

    def render(self, task: Task) -> Text:
        speed = task.finished_speed or task.speed
        unit = task.fields.get("unit", self.unit)
        return Text(f"{speed:6.1f} {unit}/s" if speed else f"   ... {unit}/s", style="progress.data.speed")


class BoundedTimeRemaining(TimeRemainingColumn):
    """The ETA, at most the time left to a task's own `deadline` field (the bar's clock, e.g. a --time-budget's end)."""

    def render(self, task: Task) -> Text:
        deadline = task.fields.get("deadline")
        left = task.time_remaining
        if deadline is None or task.total is None or (left is not None and left <= deadline - task.get_time()):
            return super().render(task)
        minutes, seconds = divmod(int(max(0.0, deadline - task.get_time())), 60)
        hours, minutes = divmod(minutes, 60)
        return Text(f"{hours:d}:{minutes:02d}:{seconds:02d}", style="progress.remaining")


class _Progress(Progress):
    """A Progress that leaves no half-drawn bar above an error: a refused input mid-run stays its one line (a
    finished bar stays, unless transient)."""

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self.live.transient = True
            self._failed = True
        super().__exit__(exc_type, exc, tb)

    def stop(self) -> None:
        """Off a terminal rich ends a bar with an empty line: none where the block raised (its one line follows)."""
        if getattr(self, "_failed", False) and not self.disable:
            self.live.stop()
            return
        super().stop()


def progress(unit: str = "it", *, transient: bool = False) -> Progress:
    """A progress bar: description, bar, done / total, rate, elapsed, ETA (bounded by a task's `deadline`)."""
    return _Progress(
        TextColumn("[progress.description]{task.description}"), BarColumn(), MofNCompleteColumn(),
        RateColumn(unit), TimeElapsedColumn(), TextColumn("eta"), BoundedTimeRemaining(),
        console=console, transient=transient,
    )
