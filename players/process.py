"""A player process: one row of Players, its own encoders and decoders, over Zenoh.

It knows only its id and where the bus is. Per round k it publishes its integers once the
coordinator allows round k, then steps on what the medium delivers: its neighbours'
integers, or the notice that round k is over with nothing for it (DoS, detected by absence).
"""

from __future__ import annotations

import queue
import sys

from qnash import wire
from qnash.bus import open_session
from qnash.runinfo import fetch

from .player import Players

TICK, RX = 0, 1


class PlayerError(RuntimeError):
    pass


def run_player(i: int, run: str = "default", connect=None, zenoh_config=None, wait_s: float = 30.0,
               idle_s: float = 60.0) -> int:
    with open_session(connect=connect, user_config=zenoh_config, wait_s=wait_s) as session:
        info = fetch(session, run, wait_s)
        cfg, rounds, n, R = info.cfg, info.rounds, info.cfg.n, info.cfg.algo.R
        if not 1 <= i <= n:
            raise PlayerError(f"--id {i}: run {run!r} has players 1..{n}")
        me = Players(cfg.game, cfg.graph, cfg.algo, [i - 1])
        neighbours = set(cfg.graph.neighbours(i - 1))
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        tx = session.declare_publisher(wire.key(run, "tx", i))
        report = session.declare_publisher(wire.key(run, "state", i))
        _rx_sub = session.declare_subscriber(wire.key(run, "rx", i), lambda s: inbox.put((RX, s.payload.to_bytes())))
        _tick_sub = session.declare_subscriber(wire.key(run, "tick"), lambda s: inbox.put((TICK, s.payload.to_bytes())))
        _token = session.liveliness().declare_token(wire.key(run, "alive", "player", i))

        granted, k, sent = -1, 0, False
        while True:
            if not sent and k < rounds and granted >= k:
                tx.put(wire.tx(i, k, me.encode(k)[0].tolist()))
                sent = True
            try:
                kind, data = inbox.get(timeout=idle_s)
            except queue.Empty:
                raise PlayerError(f"player {i}: nothing from run {run!r} for {idle_s:g} s") from None
            try:
                if kind == TICK:
                    g = wire.decode_tick(data)
                    if g == wire.STOP:
                        return 0
                    granted = max(granted, g)
                    continue
                rk, bundle = wire.decode_rx(data, n, R)
            except wire.WireError as e:
                print(f"player {i}: dropped a bad message ({e})", file=sys.stderr)
                continue
            if rk != k:
                continue  # stale: not this round's outcome
            if not sent:
                me.encode(k)  # the round closed before our slot (real time): it still counts
            received = None
            if bundle is not None:
                received = {l - 1: q for l, q in bundle if l - 1 in neighbours}
                if received.keys() != neighbours:
                    # a partial bundle would desynchronise theta: the round reads as lost
                    print(f"player {i}: round {k} bundle lacks neighbours", file=sys.stderr)
                    received = None
            me.step(k, received)
            report.put(wire.state(i, k, me.x[0], me.theta[0], me.successes[0], me.max_abs_q_x[0],
                                  me.max_abs_q_y[0], me.saturations[0]))
            k, sent = k + 1, False
