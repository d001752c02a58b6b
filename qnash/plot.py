"""The paper's figures as functions that draw into a matplotlib Axes (or make one) and
return it, to combine with a user's own; `qnash report` draws its files with the same.

    >>> import matplotlib.pyplot as plt, qnash, qnash.plot
    >>> fig, (a, b) = plt.subplots(2, sharex=True)
    >>> qnash.plot.fig1(qnash.simulate("configs/paper.toml"), ax=a, theta_ax=b)
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from qnash.api import Recording, Run

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = ["fig1", "fig3", "fig4", "sweep", "theta"]


def _axes(ax: Axes | None) -> Axes:
    if ax is not None:
        return ax
    import matplotlib.pyplot as plt

    return plt.subplots()[1]


def _run(r: Run | Recording) -> Run:
    run = r.run if isinstance(r, Recording) else r
    if len(run.k) != run.K + 1:
        raise ValueError("the run kept some rounds only (simulate's keep=): a figure needs "
                         "every round (keep='all')")
    return run


def fig1(r: Run | Recording, ax: Axes | None = None, theta_ax: Axes | None = None) -> Axes:
    """Fig. 1: x_i(k) of every player against t = k Delta, x* dotted, DoS intervals grey;
    with theta_ax, theta(k) there too (the figure's lower panel)."""
    run = _run(r)
    from qnash.traces.report import draw_theta, draw_x

    a = _axes(ax)
    draw_x(a, run)
    a.legend(fontsize=8)
    if theta_ax is not None:
        draw_theta(theta_ax, run)
    return a


def theta(r: Run | Recording, ax: Axes | None = None) -> Axes:
    """theta(k), the quantizer's zoom (Fig. 1's lower panel), log scale."""
    from qnash.traces.report import draw_theta

    a = _axes(ax)
    draw_theta(a, _run(r))
    return a


def fig3(rec: Recording) -> Figure:
    """Fig. 3: the integers that travelled, per player (a figure of its own: one row of two
    panels per player). Drawn from a recording, which holds them."""
    from qnash.traces.report import Series, Style, _fig3

    if not isinstance(rec, Recording):
        raise TypeError("fig3 draws the integers that travelled, which a recording holds: "
                        "qnash.open(path), or run.save(path) first")
    return _fig3(Series(rec._trace), Style())


def fig4(r: Run | Recording, ax: Axes | None = None) -> Axes:
    """Fig. 4: ||x(k) - x*|| under quantization and, on the same delivered rounds, without."""
    from qnash.traces.report import draw_error

    a = _axes(ax)
    draw_error(a, _run(r))
    return a


def sweep(frame: pd.DataFrame, ax: Axes | None = None) -> Axes:
    """`qnash sweep --plot` of qnash.sweep's frame: error_final against the one swept key,
    or a heatmap over two (with Theorem 1's boundary where both are DoS parameters)."""
    from qnash.simulator.sweep import Grid, draw

    grid: dict[str, list[Any]] = frame.attrs.get("grid", {})
    if not grid:
        raise ValueError("not a frame of qnash.sweep (it names its grid in frame.attrs)")
    grids = [Grid(k, tuple(v), k) for k, v in grid.items()]
    # a missing text cell is NaN in a frame: draw() reads "no error" as falsy
    rows = [{str(k): (None if isinstance(v, float) and v != v and k in ("error", "diverged")
                      else v) for k, v in row.items()} for row in frame.to_dict("records")]
    a = _axes(ax)
    draw(a, rows, grids)
    return a
