"""A simulation recorded like an emulation: `qnash simulate CONFIG --out FILE.mcap`.

The simulator plays every player in one Players, round by round, and writes what a lockstep
emulation's coordinator records: the config and DoS metadata, per round each player's tx
(the exact wire bytes), what the medium sent each (rx), the medium's decision (round), the
players' states (JSON), and the summary last. A jammed stretch is closed as the lockstep
medium closes it: one notice for up to STRETCH rounds, so only its first round's tx exist.
The payload sequences on every tx, rx, round and state channel are the emulation's (tested);
only timestamps differ, and there are no ticks (the clock is the loop). So `info`, `report`
and `replay --verify` work on a simulation, and the bit-identity claim is checkable by
anyone on any config: record both, compare.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Final

import numpy as np
from numpy.typing import NDArray

from qnash import wire
from qnash.config import Config
from qnash.coordinator.recorder import Recorder
from qnash.coordinator.summary import Summary, first_below
from qnash.jammer.delivery import decision, deliveries, stretch, stretch_ends
from qnash.output import json_safe
from qnash.players.player import Players
from qnash.recording import SUMMARY

from .simulate import CHECK_EVERY, _diverged, team_summary

# emit(topic, kind, k, datas): the messages of one channel for rounds k, k+1, ... (a tx: one
# message, of round k), in the order a recorder writes them
Emit = Callable[[str, str, int, list[bytes]], None]


def play(cfg: Config, rounds: int, run: str, emit: Emit,
         progress: Callable[[int], None] | None = None, every: int = 2000
         ) -> tuple[Players, NDArray[np.int8], list[tuple[int, NDArray[np.float64]]]]:
    """Every message a lockstep emulation of `rounds` rounds records on its tx, rx, round
    and state channels, channel by channel through `emit`; (the players after the last
    round, each round's decision, (k, x) after each round x moved: first_below's rows).
    One owner for `simulate --out` (record) and `replay --verify`'s expectation."""
    n = cfg.n
    jammed = cfg.jammed(rounds)
    ends = stretch_ends(jammed)
    nbrs = [cfg.graph.neighbour_ids(i) for i in range(1, n + 1)]
    tx_keys = [wire.tx_key(run, i) for i in range(1, n + 1)]
    rx_keys = [wire.rx_key(run, i) for i in range(1, n + 1)]
    state_keys = [wire.state_key(run, i) for i in range(1, n + 1)]
    round_key = wire.round_key(run)
    keys = (rx_keys, state_keys, round_key)
    team = Players(cfg.game, cfg.graph, cfg.algo, range(n))
    decisions = np.full(rounds, -1, dtype=np.int8)
    rows: list[tuple[int, NDArray[np.float64]]] = []
    told = 0
    with np.errstate(all="ignore"):
        k = 0
        while k < rounds:
            # a lockstep medium closes a jammed stretch at once: one notice, one round's tx
            count = stretch(ends, k) if jammed[k] else 1
            code = decision(bool(jammed[k]), True)
            q = team.encode(k)
            for i in range(1, n + 1):
                emit(tx_keys[i - 1], "tx", k, [wire.tx(i, k, q[i - 1].tolist())])
            if code == wire.DELIVERED:
                sent = {i: q[i - 1].tolist() for i in range(1, n + 1)}
                for key, r in zip(rx_keys, deliveries(k, sent, nbrs)):
                    emit(key, "rx", k, [r])
                emit(round_key, "round", k, [wire.round_(k, code)])
                team.step(k, q)
                rows.append((k, team.x))
                for i, values in enumerate(team.reports(), start=1):
                    emit(state_keys[i - 1], "state", k,
                         [wire.state_json(i, k, *values, Delta=cfg.Delta)])
            else:
                _held(emit, team, k, count, code, keys, cfg.Delta)
                if k == 0:
                    rows.append((0, team.x))
            decisions[k:k + count] = code
            if k // CHECK_EVERY != (k + count) // CHECK_EVERY and team.nonfinite() is not None:
                raise _diverged(cfg, jammed, 0, k + count)
            k += count
            if progress is not None and k - told >= every:
                progress(k)
                told = k
    return team, decisions, rows


def record(cfg: Config, rounds: int, out: Path, run: str = "default",
           progress: Callable[[int], None] | None = None,
           every: int = 2000) -> Summary:
    """Simulate `rounds` rounds into the MCAP `out`; the summary (with "mcap")."""
    rec = Recorder(out, cfg, rounds, wire.Mode.lockstep.value, run)

    def emit(topic: str, kind: str, k: int, datas: list[bytes]) -> None:
        if len(datas) == 1:
            rec.record(topic, kind, datas[0])
        else:
            rec.record_many(topic, kind, datas)

    t0 = time.perf_counter()
    try:
        team, decisions, rows = play(cfg, rounds, run, emit, progress, every)
        res = team_summary(cfg, rounds, team, time.perf_counter() - t0,
                           first_below(rows, cfg.game.x_star))
        res["mode"], res["simulated"] = wire.Mode.lockstep.value, True
        res["decisions"], res["messages"] = wire.tally(decisions), dict(rec.counts)
        res["dropped"], res["mcap"] = {}, str(out)
        rec.metadata(SUMMARY, {"json": json.dumps(json_safe(res))})
    finally:
        rec.close()
    return res


def _held(emit: Emit, team: Players, k: int, count: int, code: int,
          keys: tuple[list[str], list[str], str], Delta: float) -> None:
    """Rounds k .. k+count-1, none delivered (round k encoded and its tx emitted): each
    player's rx and state and the round's decision for every one of them, each channel's in
    one call. Nothing moves but the saturations (Players.hold), so the states are one
    template per player."""
    rx_keys, state_keys, round_key = keys
    team.step(k, None)
    first = team.reports()
    if count > 1:
        team.hold(k + 1, count - 1)
    last = team.reports()
    rxs, decided = wire.stretch_records(k, count, code)
    for key in rx_keys:
        emit(key, "rx", k, rxs)
    emit(round_key, "round", k, decided)
    # saturations in a report (x, theta, successes, max|Q_x|, max|Q_y|, saturations, ...)
    s: Final = 5  # Final: a[s] is a[5], the int
    times = wire.state_times(k + 1, count - 1, Delta)
    for i, (a, b) in enumerate(zip(first, last), start=1):
        # round k as reported (round 0 encodes nothing, so its max |Q| may differ), then
        # each later round adds the one encoding's saturations
        states = [wire.state_json(i, k, *a, Delta=Delta)]
        if count > 1:
            per = (b[s] - a[s]) // (count - 1)
            sats = [a[s] + per * j for j in range(1, count)]
            states += wire.held_state_jsons(i, k + 1, b[0], b[1], b[2:], sats, times)
        emit(state_keys[i - 1], "state", k, states)
