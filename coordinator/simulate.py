"""The in-process simulator: all N players in one Players object over an in-memory medium.

The medium is the jammer's rule with no network (jammer/delivery.py): round k is delivered
whole to everyone, or (DoS) to no one. A run whose state diverges (not finite) stops with Diverged, naming the
first round and player, as a player process does.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from qnash.config import Config, Diverged
from qnash.jammer.delivery import decision
from qnash.players import Players
from qnash.wire import DELIVERED

from .summary import summary

CHECK_EVERY = 1024  # rounds between checks that the state is finite (Players.nonfinite: ~3 us)


def simulate(cfg: Config, rounds: int | None = None, jammed: np.ndarray | None = None,
             progress: Callable[[int], None] | None = None, every: int = 2000) -> dict:
    """Run `rounds` rounds; `jammed` overrides the config's schedule (e.g. a recorded one)."""
    rounds = cfg.rounds if rounds is None else rounds
    jammed = np.asarray(cfg.jammed(rounds) if jammed is None else jammed, dtype=bool)
    if len(jammed) < rounds:
        raise ValueError(f"{len(jammed)} jammed flags for {rounds} rounds")
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    encode, step = team.encode, team.step
    t0 = time.perf_counter()
    # inf and NaN are caught below (the state is absorbing: once not finite, never finite
    # again); theta -> 0 makes Q_R saturate, with overflow warnings: both are no news
    with np.errstate(all="ignore"):
        for k0 in range(0, rounds, CHECK_EVERY):
            k1 = min(k0 + CHECK_EVERY, rounds)
            # Python bools: cheaper to test
            for k, jam in zip(range(k0, k1), jammed[k0:k1].tolist()):
                q = encode(k)
                # in one process every message is in: delivered unless jammed
                step(k, q if decision(jam, True) == DELIVERED else None)
                if progress is not None and (k + 1) % every == 0:
                    progress(k + 1)
            if team.nonfinite() is not None:
                raise _diverged(cfg, jammed, k0, k1)
    wall = time.perf_counter() - t0
    return summary(cfg, rounds, team.x, team.theta[0], int(team.successes[0]),
                   team.max_abs_q_x, team.max_abs_q_y, team.saturations, wall)


def _diverged(cfg: Config, jammed: np.ndarray, k0: int, k1: int) -> Diverged:
    """The state was finite after round k0 - 1 and is not after round k1 - 1: the run again
    from round 0 (the same bits), checked after every round from k0, names the first."""
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    for k, jam in enumerate(jammed[:k1].tolist()):
        q = team.encode(k)
        team.step(k, q if decision(jam, True) == DELIVERED else None)
        if k >= k0 and (i := team.nonfinite()) is not None:
            return Diverged.at(k, i, team.s[i])
    raise AssertionError("the rerun did not diverge")  # the run is deterministic
