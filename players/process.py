"""A player process: one row of Players, its own encoders and decoders, over Zenoh.

It knows only its id and where the bus is. Per round k it publishes its integers once the
clock allows round k, then steps on what the medium delivers: its neighbours' integers, or
the notice that round k is over with nothing for it (DoS, detected by absence).
"""

from __future__ import annotations

import sys

import zenoh

from qnash import wire
from qnash.bus import open_session, watch_coordinator
from qnash.runinfo import fetch

from .player import Players


class PlayerError(RuntimeError):
    pass


def run_player(i: int, run: str = "default", connect=None, zenoh_config=None,
               wait_s: float = 30.0) -> int:
    with open_session(connect=connect, user_config=zenoh_config, wait_s=wait_s) as session:
        info = fetch(session, run, wait_s)
        cfg, rounds, n, R = info.cfg, info.rounds, info.cfg.n, info.cfg.algo.R
        if not 1 <= i <= n:
            raise PlayerError(f"--id {i}: run {run!r} has players 1..{n}")
        me = Players(cfg.game, cfg.graph, cfg.algo, [i - 1])
        neighbours = set(cfg.graph.neighbours(i - 1))
        tx = session.declare_publisher(wire.tx_key(run, i))
        report = session.declare_publisher(wire.state_key(run, i))
        # ticks and the medium's deliveries, in order, through one subscriber
        inbox = session.declare_subscriber(wire.key(run, "player", i, "*"),
                                           zenoh.handlers.FifoChannel(1024))
        _token = session.liveliness().declare_token(wire.key(run, "alive", "player", i))
        _watch = watch_coordinator(session, run, f"player {i}")
        tick_key = wire.key(run, "player", i, "tick")

        granted, k, sent = -1, 0, False
        while True:
            if not sent and k < rounds and granted >= k:
                tx.put(wire.tx(i, k, me.encode(k)[0].tolist()))
                sent = True
            s = inbox.recv()
            data = s.payload.to_bytes()
            try:
                if str(s.key_expr) == tick_key:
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
