"""The jammer process: the medium between the players.

For each round it collects every player's integers, then either forwards to each receiver
one bundle holding only its neighbours' messages, or drops the round for everyone: when the
DoS schedule covers k*Delta, or when the round is still incomplete at its deadline (the
next tick, in real time). Rounds are atomic, so theta stays synchronised in every player.
"""

from __future__ import annotations

import sys

import zenoh

from qnash import wire
from qnash.bus import open_session, watch_coordinator
from qnash.runinfo import fetch


class JammerError(RuntimeError):
    pass


def run_jammer(run: str = "default", connect=None, zenoh_config=None, wait_s: float = 30.0) -> int:
    with open_session(connect=connect, user_config=zenoh_config, wait_s=wait_s) as session:
        info = fetch(session, run, wait_s)
        cfg, rounds, n, R = info.cfg, info.rounds, info.cfg.n, info.cfg.algo.R
        realtime = info.mode == "realtime"
        jammed = cfg.jammed(rounds)
        neighbours = [[l + 1 for l in cfg.graph.neighbours(i)] for i in range(n)]
        rx = [session.declare_publisher(wire.rx_key(run, i + 1)) for i in range(n)]
        decision = session.declare_publisher(wire.round_key(run))
        # every player's integers and the clock, in order, through one subscriber
        inbox = session.declare_subscriber(wire.key(run, "medium", "**"),
                                           zenoh.handlers.FifoChannel(4096))
        _token = session.liveliness().declare_token(wire.key(run, "alive", "jammer"))
        _watch = watch_coordinator(session, run, "jammer")
        tick_key = wire.key(run, "medium", "tick")

        pending: dict[int, dict[int, list]] = {}
        k, ticked = 0, -1
        while True:
            s = inbox.recv()
            topic, data = str(s.key_expr), s.payload.to_bytes()
            try:
                if topic == tick_key:
                    g = wire.decode_tick(data)
                    if g == wire.STOP:
                        return 0
                    ticked = max(ticked, g)
                else:
                    i, tk, q = wire.decode_tx(data, n, R)
                    if topic != wire.tx_key(run, i):
                        raise wire.WireError(f"sender id {i} does not match {topic}")
                    if tk >= k:
                        pending.setdefault(tk, {}).setdefault(i, q)
            except wire.WireError as e:
                print(f"jammer: dropped a bad message ({e})", file=sys.stderr)
                continue
            while k < rounds:
                got = pending.get(k, {})
                complete = len(got) == n
                if not complete and not (realtime and ticked > k):
                    break
                if jammed[k] or not complete:
                    for pub in rx:
                        pub.put(wire.rx(k, None))
                    code = wire.JAMMED if jammed[k] else wire.INCOMPLETE
                else:
                    for i, pub in enumerate(rx):
                        pub.put(wire.rx(k, [[l, got[l]] for l in neighbours[i]]))
                    code = wire.DELIVERED
                decision.put(wire.round_(k, code))
                pending.pop(k, None)
                k += 1
