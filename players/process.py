"""A player process: one row of Players, its own encoders and decoders, over Zenoh.

It knows only its id and where the bus is. Per round k it publishes its integers once the
clock allows round k, then steps on what the medium delivers: its neighbours' integers, or
the notice that round k is over with nothing for it (DoS, detected by absence).

`PlayerNode` is that loop with no network (messages in, messages out); `run_player` puts
it on Zenoh. A restarted player rebuilds its state from the coordinator's recording of
what the medium sent it, then rejoins at the open round.
"""

from __future__ import annotations

import sys
import time

import zenoh

from qnash import wire
from qnash.bus import check_absent, open_session, watch_coordinator
from qnash.config import Config
from qnash.runinfo import fetch, query

from .player import Players

BATCH, BATCH_S = 64, 0.1  # state reports: at most this many rounds or seconds per message


class PlayerError(RuntimeError):
    pass


class PlayerNode:
    """Player i's side of the bus. on_message() takes what arrived, returns what to send:
    a list of (kind, bytes) with kind 'tx' | 'state' | 'drops', or None to stop."""

    def __init__(self, cfg: Config, rounds: int, i: int, run: str):
        self.i, self.n, self.R, self.rounds = i, cfg.n, cfg.algo.R, rounds
        self.me = Players(cfg.game, cfg.graph, cfg.algo, [i - 1])
        self.neighbours = sorted(l + 1 for l in cfg.graph.neighbours(i - 1))
        self.tick_key, self.rx_key = wire.key(run, "player", i, "tick"), wire.rx_key(run, i)
        self.drops = wire.Drops(run)
        self.granted = -1
        self.sent: bytes | None = None  # round k's message, once sent
        self._states: list[list] = []
        self._last_batch: bytes | None = None
        self._batch_t = time.monotonic()

    @property
    def k(self) -> int:
        return self.me.k

    def rebuild(self, rx_bytes: list[bytes | None], report_after: int) -> list[tuple[str, bytes]]:
        """Replay rounds 0..len-1 from what the medium sent (None: nothing came); states
        after round `report_after` are reported again (the coordinator lacks them)."""
        for k, data in enumerate(rx_bytes):
            bundle = None
            if data is not None:
                rk, bundle = wire.decode_rx(data, self.n, self.R)
                if rk != k:
                    raise wire.WireError(f"history: round {rk} recorded as round {k}")
            self.me.encode(k)
            self._step(k, bundle, report=k > report_after)
        return self._flush(force=True)

    def on_message(self, topic: str, data: bytes) -> list[tuple[str, bytes]] | None:
        out: list[tuple[str, bytes]] = []
        try:
            if topic == self.tick_key:
                g = wire.decode_tick(data, self.rounds)
                if g == wire.STOP:
                    return None
                if g <= self.granted and self.sent is not None:
                    # a repeated tick: the medium may have lost our message or our states
                    out.append(("tx", self.sent))
                    if self._last_batch:
                        out.append(("state", self._last_batch))
                self.granted = max(self.granted, g)
            elif topic == self.rx_key:
                self._on_rx(data)
                out += self._flush()
            else:
                raise wire.WireError(f"unexpected key {topic}")
        except wire.WireError as e:
            self.drops.count(topic, e.reason)
        return out + self.poll()

    def poll(self) -> list[tuple[str, bytes]]:
        """Round k's message, if the clock allows it and it is not sent yet."""
        out = []
        k = self.k
        if self.sent is None and k < self.rounds and self.granted >= k:
            self.sent = wire.tx(self.i, k, self.me.encode(k)[0].tolist())
            out.append(("tx", self.sent))
        if (d := self.drops.take()) is not None:
            out.append(("drops", d))
        return out

    def _on_rx(self, data: bytes) -> None:
        rk, bundle, count = wire.decode_rx_range(data, self.n, self.R)
        k = self.k
        if rk != k:
            # earlier: a resend after an outage; later: impossible (the medium needs our
            # message for round k first), so forged or corrupt
            raise wire.WireError(f"rx: round {rk} at round {k}",
                                 wire.STALE if rk < k else wire.FUTURE)
        if bundle is not None and sorted(l for l, _ in bundle) != self.neighbours:
            # a stranger, a sender twice or one missing: a partial round would desync theta
            raise wire.WireError("rx: the senders are not exactly the neighbours",
                                 wire.NON_NEIGHBOUR)
        if k >= self.rounds:  # the run is over: there is no round k
            raise wire.WireError(f"rx: round {k} >= {self.rounds}", wire.OUT_OF_RANGE)
        if count > 1 and k + count > self.rounds:
            raise wire.WireError(f"rx: rounds {k}..{k + count - 1} beyond the run", wire.OUT_OF_RANGE)
        for j in range(k, k + count):  # a stretch of DoS: every round is encoded and held
            if self.sent is None:
                self.me.encode(j)  # the round closed before our slot: it still counts
            self._step(j, bundle, report=True)

    def _step(self, k: int, bundle, report: bool) -> None:
        me = self.me
        me.step(k, None if bundle is None else {l - 1: q for l, q in bundle})
        self.sent = None
        if report:
            self._states.append(wire.state_entry(k, me.x[0], me.theta[0], me.successes[0],
                                                 me.max_abs_q_x[0], me.max_abs_q_y[0],
                                                 me.saturations[0]))

    def _flush(self, force: bool = False) -> list[tuple[str, bytes]]:
        now = time.monotonic()
        if not self._states or not (force or len(self._states) >= BATCH
                                    or self.k >= self.rounds or now - self._batch_t >= BATCH_S):
            return []
        out = []
        for j in range(0, len(self._states), BATCH):  # small messages: zenoh's batches
            self._last_batch = wire.states(self.i, self._states[j:j + BATCH])
            out.append(("state", self._last_batch))
        self._states, self._batch_t = [], now
        return out


def run_player(i: int, run: str = "default", connect=None, zenoh_config=None,
               wait_s: float = 30.0) -> int:
    with open_session(connect=connect, user_config=zenoh_config, wait_s=wait_s) as session:
        info = fetch(session, run, wait_s)
        if not 1 <= i <= info.cfg.n:
            raise PlayerError(f"--id {i}: run {run!r} has players 1..{info.cfg.n}")
        check_absent(session, run, f"player/{i}", f"player {i}")
        node = PlayerNode(info.cfg, info.rounds, i, run)
        pubs = {"tx": session.declare_publisher(wire.tx_key(run, i)),
                "state": session.declare_publisher(wire.state_key(run, i)),
                "drops": session.declare_publisher(wire.drops_key(run, f"player{i}"))}
        # ticks and the medium's deliveries, in order, through one subscriber; declared
        # before the history is asked for, so no round falls between the two
        inbox = session.declare_subscriber(wire.key(run, "player", i, "*"),
                                           zenoh.handlers.FifoChannel(1024))
        data = query(session, wire.history_key(run, i), wait_s)
        try:
            closed, state_k, rx_bytes = wire.decode_history(data)
            out = node.rebuild(rx_bytes, state_k)
        except wire.WireError as e:
            raise PlayerError(f"the coordinator's history is unreadable ({e})") from None
        if closed >= 0:
            print(f"player {i}: rebuilt rounds 0..{closed} from the coordinator's recording; "
                  f"rejoining at round {node.k}", file=sys.stderr)
        for kind, b in out:
            pubs[kind].put(b)
        _token = session.liveliness().declare_token(wire.key(run, "alive", "player", i))
        _watch = watch_coordinator(session, run, f"player {i}")
        while True:
            s = inbox.recv()
            out = node.on_message(str(s.key_expr), s.payload.to_bytes())
            if out is None:
                return 0
            for kind, b in out:
                pubs[kind].put(b)
                if kind == "drops":
                    print(f"player {i}: dropped a bad message on {s.key_expr}", file=sys.stderr)
