"""The in-process simulator: all N players in one Players object over an in-memory medium.

The medium is the jammer's rule with no network (jammer/delivery.py): round k is delivered
whole to everyone, or (DoS) to no one. A run whose state diverges (not finite) stops with Diverged, naming the
first round and player, as a player process does.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from qnash.config import Config
from qnash.coordinator.summary import Summary, first_below, summary
from qnash.errors import Diverged
from qnash.jammer.delivery import decision
from qnash.players.player import Players
from qnash.wire import DELIVERED

CHECK_EVERY = 1024  # rounds between checks that the state is finite (Players.nonfinite: ~3 us)


def runs(jammed: np.ndarray) -> list[tuple[int, int, bool]]:
    """The schedule as runs of rounds alike: (first, end, jammed), in order."""
    if not len(jammed):
        return []
    cut = (np.flatnonzero(np.diff(jammed.astype(np.int8))) + 1).tolist()
    edges = [0, *cut, len(jammed)]
    return [(a, b, bool(jammed[a])) for a, b in zip(edges, edges[1:])]


class Trajectory(NamedTuple):
    """A simulated run: its summary, and x after every round it moved (it holds through a
    jammed one), which the summary's first_round_below is read from (qnash.api.Run)."""

    summary: Summary
    jammed: NDArray[np.bool_]  # per round
    ks: list[int]  # the rounds after which X's rows hold (ascending)
    X: NDArray[np.float64]  # (len(ks), N)


def simulate(cfg: Config, rounds: int | None = None, jammed: np.ndarray | None = None,
             progress: Callable[[int], None] | None = None,
             every: int = 2000) -> Summary:
    """Run `rounds` rounds; `jammed` overrides the config's schedule (e.g. a recorded one)."""
    return trajectory(cfg, rounds, jammed, progress, every).summary


def trajectory(cfg: Config, rounds: int | None = None, jammed: np.ndarray | None = None,
               progress: Callable[[int], None] | None = None, every: int = 2000) -> Trajectory:
    """simulate's run, with x after every round it moved (memory: 8 N bytes a delivered
    round, held by simulate too)."""
    rounds = cfg.rounds if rounds is None else rounds
    jammed = np.asarray(cfg.jammed(rounds) if jammed is None else jammed, dtype=bool)
    if len(jammed) < rounds:
        raise ValueError(f"{len(jammed)} jammed flags for {rounds} rounds")
    jammed = jammed[:rounds]
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    encode, step, s, own = team.encode, team.step, team.s, team._own
    # x after every delivered round (it holds through a jammed one): first_round_below
    X = np.empty((int((~jammed).sum()) + 1, cfg.n))
    ks: list[int] = []
    if rounds and jammed[0]:
        ks.append(0)
        X[0] = team.x
    t0 = time.perf_counter()
    told = 0
    # inf and NaN are caught below (the state is absorbing: once not finite, never finite
    # again); theta -> 0 makes Q_R saturate, with overflow warnings: both are no news
    with np.errstate(all="ignore"):
        for a, b, jam in runs(jammed):
            # in one process every message is in: a round is delivered unless jammed
            if decision(jam, True) != DELIVERED:
                team.hold(a, b - a)  # nothing moves: one encode, its saturations b - a times
            else:
                for k0 in range(a, b, CHECK_EVERY):
                    k1 = min(k0 + CHECK_EVERY, b)
                    j = len(ks)
                    for k in range(k0, k1):
                        step(k, encode(k))
                        s.take(own, None, X[j])
                        j += 1
                    ks.extend(range(k0, k1))
                    if team.nonfinite() is not None:
                        raise _diverged(cfg, jammed, k0, k1)
            if progress is not None and b - told >= every:
                progress(b)
                told = b
    wall = time.perf_counter() - t0
    X = X[: len(ks)]
    res = team_summary(cfg, rounds, team, wall, first_below(zip(ks, X), cfg.game.x_star))
    return Trajectory(res, jammed, ks, X)


def team_summary(cfg: Config, rounds: int, team: Players, wall: float,
                 first_round_below: dict[str, int | None] | None) -> Summary:
    """The summary of a run all of whose players are `team` (simulate, verify)."""
    return summary(cfg, rounds, team.x, team.theta[0], int(team.successes[0]),
                   team.max_abs_q_x, team.max_abs_q_y, team.saturations, wall,
                   q_x=team.q_x_range, q_y=team.q_y_range,
                   saturations_delivered=team.saturations_delivered,
                   first_round_below=first_round_below)


def _diverged(cfg: Config, jammed: np.ndarray, k0: int, k1: int) -> Diverged:
    """The state was finite after round k0 - 1 and is not after round k1 - 1: the run again
    from round 0 (the same bits), checked after every round from k0, names the first."""
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    for k, jam in enumerate(jammed[:k1].tolist()):
        q = team.encode(k)
        team.step(k, q if decision(jam, True) == DELIVERED else None)
        if k >= k0 and (i := team.nonfinite()) is not None:
            return Diverged.at(k, i, team.s[i], cfg.n)
    raise AssertionError("the rerun did not diverge")  # the run is deterministic
