"""qnash.progress's bar at a terminal's width: one line, whatever its words' lengths (the
report's `unquantized` phase of 150,000 rounds wrapped its rate onto a second line at 80
columns)."""

from __future__ import annotations

import io

import pytest
import rich.progress
from rich.console import Console

from qnash.progress import _columns


@pytest.mark.parametrize("width", [80, 100, 200])
def test_a_bar_is_one_line_at_a_terminals_width(width):
    out = io.StringIO()
    console = Console(file=out, width=width, force_terminal=True, color_system=None)
    now = [0.0]  # a clock of our own: 0.1 s between updates, so a rate is measured
    p = rich.progress.Progress(*_columns(), console=console, auto_refresh=False,
                               get_time=lambda: now[0])
    task = p.add_task("report: unquantized", total=150000, unit="rounds")
    for done in (8192, 28672, 45056, 69632):
        now[0] += 0.1
        p.update(task, completed=done)
    console.print(p.get_renderable())
    (line,) = [ln for ln in out.getvalue().splitlines() if ln.strip()]
    assert line.startswith("report: unquantized ") and line.rstrip().endswith(" left"), line
    assert " 69632/150000 rounds · " in line and "k/s · " in line, line
    assert len(line.rstrip()) <= width, line
