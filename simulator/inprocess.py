"""A whole emulation in one process: the same loops as `qnash up`, on an in-memory bus.

The coordinator, the jammer and N players each run their own loop (`run_coordinator`,
`run_jammer`, `run_player`: PlayerNode, Medium and CoordinatorNode each behind the loop
it has over Zenoh) in a thread of this process, on buses of one `qnash.memory.MemoryNet`.
It records the same MCAP and returns the same summary; in lockstep it equals `simulate`
bit for bit (tested). What it leaves out is only the network: no router, no sessions.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from pathlib import Path

from qnash.config import Config
from qnash.coordinator.process import CoordinatorOptions, run_coordinator
from qnash.coordinator.summary import Summary
from qnash.jammer.medium import run_jammer
from qnash.memory import MemoryNet
from qnash.players.process import run_player
from qnash.wire import Mode


def run_in_process(cfg: Config, rounds: int, out: Path, mode: str = Mode.lockstep,
                   run: str = "memory", window: int = 256,
                   log: Callable[[str], None] | None = None,
                   wait_s: float = 30.0) -> Summary:
    """The summary of a run of every role in this process; an error of any role is raised."""
    net = MemoryNet()
    failed: list[BaseException] = []

    def role(target: Callable[..., object], *args: int) -> threading.Thread:
        def go() -> None:
            try:
                target(*args, run=run, wait_s=wait_s, bus=net.bus())
            except BaseException as e:  # raised in the caller's thread, below
                failed.append(e)
        t = threading.Thread(target=go, daemon=True, name=f"qnash-{target.__name__}")
        t.start()
        return t

    threads = [role(run_jammer)] + [role(run_player, i) for i in range(1, cfg.n + 1)]
    try:
        res = run_coordinator(cfg, rounds, CoordinatorOptions(mode, run, out, window=window,
                                                              wait_s=wait_s),
                              log=log, bus=net.bus())
    finally:
        for t in threads:
            t.join(timeout=10.0)
    if failed:
        raise failed[0]
    return res
