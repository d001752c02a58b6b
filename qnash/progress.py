"""Progress of long runs on stderr (rich), quiet for short ones."""

from __future__ import annotations

from typing import Any

import rich.progress
from rich import filesize
from rich.console import Console
from rich.text import Text


class _Rate(rich.progress.ProgressColumn):
    """'· 2.1 k/s': the task's speed in its unit a second (rich has it for bytes alone)."""

    def render(self, task: rich.progress.Task) -> Text:
        speed = task.finished_speed or task.speed
        if speed is None:  # not measured yet
            return Text("·")
        unit, suffix = filesize.pick_unit_and_suffix(int(speed), ["", " k", " M", " G"], 1000)
        return Text(f"· {speed / unit:.1f}{suffix}/s ·")


class Progress:
    """A bar that names its unit and rate: `33017/150000 rounds · 2.1 k/s · 0:01:00 left`."""

    def __init__(self, what: str, total: int, min_total: int = 20000, unit: str = "rounds") -> None:
        self.enabled = total >= min_total
        self._p = rich.progress.Progress(
            rich.progress.TextColumn(f"{what}"), rich.progress.BarColumn(),
            rich.progress.MofNCompleteColumn(), rich.progress.TextColumn(unit), _Rate(),
            rich.progress.TimeRemainingColumn(), rich.progress.TextColumn("left"),
            console=Console(stderr=True), transient=True, disable=not self.enabled,
            # stdout is not ours to wrap: it carries --json's one object, and a process that
            # swaps it while the bar is up (qnash.bus) would get it swapped back at the end
            redirect_stdout=False)
        self._task = self._p.add_task(what, total=total)

    def __enter__(self) -> Progress:
        self._p.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        return self._p.__exit__(*exc)

    def update(self, done: int) -> None:
        self._p.update(self._task, completed=done)
