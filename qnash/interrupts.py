"""Ctrl-C and SIGTERM end a command between two records, never inside one.

Python raises KeyboardInterrupt at any bytecode of the main thread. Raised inside mcap's
writer, it left half a message record in the open chunk; the `finally` then finished the
file, which read as damaged ("chunk record: EndOfFile"): one `qnash up` in five stopped by
Ctrl-C in a stress run. A command that writes a file installs `interrupt` for SIGINT and
SIGTERM (`install()`), and a writer holds `held` around what must be whole: a signal that
arrives meanwhile is kept, and raised as KeyboardInterrupt when the writer lets go.

Only a counter and a flag: a handler that took a lock could deadlock on the one the main
thread holds where the signal found it.

A file made from another (an export, a recovered copy) is written as
`qnash.outfile.whole_file`: it appears under its name only once finished, and an error or a
Ctrl-C leaves no trace of it.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType


class _Held:
    """How deep the main thread is in writing that must be whole, and whether a signal came."""

    __slots__ = ("depth", "pending")

    def __init__(self) -> None:
        self.depth = 0
        self.pending = False

    def __enter__(self) -> None:
        self.depth += 1

    def __exit__(self, *exc: object) -> None:
        self.depth -= 1
        if self.pending and not self.depth and exc[0] is None:
            self.pending = False
            raise KeyboardInterrupt


held = _Held()

# SIGINT and SIGTERM taken by a handler of ours in this process. A KeyboardInterrupt while
# there was none is not the user's: a python game's code raised it (players.gamemodule).
signals = 0


def interrupt(signum: int, frame: FrameType | None) -> None:
    """The handler: KeyboardInterrupt now, or when the write it arrived in is whole."""
    global signals
    signals += 1
    if held.depth:
        held.pending = True
        return
    raise KeyboardInterrupt


def install() -> None:
    """Ctrl-C and SIGTERM through `interrupt` (from the main thread; elsewhere a no-op:
    only the main thread may set handlers, and only it runs them). An ignored SIGINT stays
    ignored."""
    if threading.current_thread() is threading.main_thread():
        if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:  # nohup's, a shell's `&`
            signal.signal(signal.SIGINT, interrupt)
        signal.signal(signal.SIGTERM, interrupt)


def ctrl_c(signum: int, frame: FrameType | None) -> None:
    """SIGINT as Python's own handler takes it (KeyboardInterrupt), counted."""
    global signals
    signals += 1
    raise KeyboardInterrupt


def count_ctrl_c() -> None:
    """`ctrl_c` for SIGINT where Python's own handler has it (from the main thread; any
    other handler, an ignored SIGINT included, stays)."""
    if (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler):
        signal.signal(signal.SIGINT, ctrl_c)
