"""qnash: quantized distributed Nash equilibrium seeking under DoS attacks, emulated.

As a library (qnash.api; the figures in qnash.plot):

    >>> import qnash
    >>> run = qnash.simulate(qnash.load_config("configs/paper.toml"))
    >>> run.summary["error_final"], run.x[-1]
    >>> qnash.open("runs/paper.mcap").verify().ok

The roles live in top-level folders of the repository (players/, jammer/, coordinator/,
simulator/, traces/); qnash/players & co. are symlinks to them, so they are qnash.players,
qnash.jammer, qnash.coordinator, qnash.simulator and qnash.traces to Python and to every
tool, in a checkout and installed alike.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from qnash import plot
    from qnash.api import (
        Config,
        ConfigError,
        Message,
        QnashError,
        Recording,
        Run,
        TraceError,
        Verified,
        emulate,
        load_config,
        open,
        simulate,
        sweep,
    )

__all__ = ["Config", "ConfigError", "Message", "QnashError", "Recording", "Run", "TraceError",
           "Verified", "emulate", "load_config", "open", "plot", "simulate", "sweep"]


def __getattr__(name: str) -> Any:
    """The API on first use: `qnash CMD` (and every process of a run) starts without it."""
    import importlib

    if name == "plot":
        return importlib.import_module("qnash.plot")
    if name in __all__:
        return getattr(importlib.import_module("qnash.api"), name)
    raise AttributeError(f"module 'qnash' has no attribute {name!r}")
