"""Progress of long runs on stderr (rich), quiet for short ones."""

from __future__ import annotations

import rich.progress
from rich.console import Console


class Progress:
    def __init__(self, what: str, total: int, min_total: int = 20000):
        self.enabled = total >= min_total
        self._p = rich.progress.Progress(
            rich.progress.TextColumn(f"{what}"), rich.progress.BarColumn(),
            rich.progress.MofNCompleteColumn(), rich.progress.TimeRemainingColumn(),
            console=Console(stderr=True), transient=True, disable=not self.enabled,
            # stdout is not ours to wrap: it carries --json's one object, and a process that
            # swaps it while the bar is up (qnash.bus) would get it swapped back at the end
            redirect_stdout=False)
        self._task = self._p.add_task(what, total=total)

    def __enter__(self):
        self._p.__enter__()
        return self

    def __exit__(self, *exc):
        return self._p.__exit__(*exc)

    def update(self, done: int) -> None:
        self._p.update(self._task, completed=done)
