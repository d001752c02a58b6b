"""The in-process simulator: all N players in one Players object over an in-memory medium.

The medium is the jammer's rule with no network: round k is delivered whole to everyone,
or (DoS) to no one.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from players import Players
from qnash.config import Config

from .summary import summary


def simulate(cfg: Config, rounds: int | None = None, jammed: np.ndarray | None = None,
             progress: Callable[[int], None] | None = None, every: int = 2000) -> dict:
    """Run `rounds` rounds; `jammed` overrides the config's schedule (e.g. a recorded one)."""
    rounds = cfg.rounds if rounds is None else rounds
    jammed = cfg.jammed(rounds) if jammed is None else jammed
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    jammed = np.asarray(jammed, dtype=bool).tolist()  # Python bools: cheaper to index and test
    encode, step = team.encode, team.step
    t0 = time.perf_counter()
    for k in range(rounds):
        q = encode(k)
        step(k, None if jammed[k] else q)
        if progress is not None and (k + 1) % every == 0:
            progress(k + 1)
    wall = time.perf_counter() - t0
    return summary(cfg, rounds, team.x, team.theta[0], int(team.successes[0]),
                   team.max_abs_q_x, team.max_abs_q_y, team.saturations, wall)
