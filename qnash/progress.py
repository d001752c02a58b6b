"""Progress of long runs on stderr (rich), quiet for short ones and where stderr is no
terminal (under `2>file`, or captured): there, nothing is written, and rich not imported."""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import rich.progress

MB = 10**6  # scale: bytes counted, megabytes shown


def _terminal() -> bool:
    """Whether stderr is a terminal (rich alone would draw nothing elsewhere, but end each bar
    with an empty line; and FORCE_COLOR would make it draw into a file)."""
    try:
        return sys.stderr.isatty()
    except (AttributeError, ValueError):  # replaced by an object without it, or closed
        return False


def _columns() -> list[rich.progress.ProgressColumn]:
    """`what ━━━━╸━━━ 33017/150000 rounds · 2.1 k/s · 0:01:00 left`."""
    import rich.progress
    from rich import filesize
    from rich.table import Column
    from rich.text import Text

    class Count(rich.progress.ProgressColumn):
        """'3/7': done of total, rounded (MofNCompleteColumn cuts 6.99 MB down to 6)."""

        def render(self, task: rich.progress.Task) -> Text:
            total = "?" if task.total is None else str(round(task.total))
            return Text(f"{round(task.completed):{len(total)}d}/{total}",
                        style="progress.download")

    class Rate(rich.progress.ProgressColumn):
        """'· 2.1 k/s': the task's speed in its unit a second (rich has it for bytes alone)."""

        def render(self, task: rich.progress.Task) -> Text:
            speed = task.finished_speed or task.speed
            if speed is None:  # not measured yet
                return Text("·")
            unit, suffix = filesize.pick_unit_and_suffix(int(speed), ["", " k", " M", " G"],
                                                         1000)
            return Text(f"· {speed / unit:.1f}{suffix}/s ·")

    # the words never wrap: on a narrow terminal the bar gives up its width (at most 40)
    whole = Column(no_wrap=True)
    return [rich.progress.TextColumn("{task.description}", table_column=whole),
            rich.progress.BarColumn(bar_width=None,
                                    table_column=Column(ratio=1, max_width=40, min_width=5)),
            Count(table_column=whole), rich.progress.TextColumn("{task.fields[unit]}",
                                                                table_column=whole),
            Rate(table_column=whole), rich.progress.TimeRemainingColumn(table_column=whole),
            rich.progress.TextColumn("left", table_column=whole)]


class Progress:
    """A bar that names its unit and rate: `33017/150000 rounds · 2.1 k/s · 0:01:00 left`.

    Counts are given in units of 1/scale of the unit shown (scale=MB: bytes given, `12/35 MB`
    shown). A command of several parts shows one at a time (phase), each in its own unit.
    Below min_total, or where stderr is no terminal, it does nothing."""

    def __init__(self, what: str, total: int, min_total: int = 20000, unit: str = "rounds",
                 scale: int = 1) -> None:
        self.enabled = total >= min_total and _terminal()
        self._scale = scale
        self._p: rich.progress.Progress | None = None
        if not self.enabled:
            return
        import rich.progress
        from rich.console import Console

        console = Console(stderr=True)
        if not console.is_interactive:  # a dumb terminal: no cursor to draw in place with
            self.enabled = False
            return
        self._p = rich.progress.Progress(
            *_columns(), console=console, transient=True,
            # stdout is not ours to wrap: it carries --json's one object, and a process that
            # swaps it while the bar is up (qnash.bus) would get it swapped back at the end
            redirect_stdout=False)
        self._task = self._p.add_task(what, total=total / scale, unit=unit)

    def __enter__(self) -> Progress:
        if self._p is not None:
            self._p.__enter__()
        return self

    def __exit__(self, *exc: Any) -> None:
        if self._p is not None:
            self._p.__exit__(*exc)

    def update(self, done: int) -> None:
        if self._p is not None:
            self._p.update(self._task, completed=done / self._scale)

    def phase(self, what: str, total: int, unit: str, scale: int = 1) -> None:
        """The bar starts again, for the next part of the work: `what`, of total (in units
        of 1/scale of `unit`), its rate and time left measured afresh."""
        self._scale = scale
        if self._p is not None:
            self._p.reset(self._task, total=total / scale, description=what, unit=unit)
