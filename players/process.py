"""A player process: one row of Players, its own encoders and decoders, over Zenoh.

It knows only its id and where the bus is. Per round k it publishes its integers once the
clock allows round k, then steps on what the medium delivers: its neighbours' integers, or
the notice that round k is over with nothing for it (DoS, detected by absence).

`PlayerNode` is that loop with no network (messages in, messages out); `run_player` puts
it on Zenoh. A restarted player rebuilds its state from the coordinator's recording of
what the medium sent it, then rejoins at the open round.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import cast

from qnash import wire
from qnash.bus import open_bus
from qnash.config import Config
from qnash.errors import Diverged, QnashError
from qnash.output import FewLines
from qnash.stderr import say
from qnash.transport import Bus, check_absent, fetch, query, watch_coordinator
from qnash.wire import BATCH

from .player import Players

BATCH_S = 0.1  # s: a state report waits at most this long (and wire.BATCH rounds)


class PlayerError(QnashError, RuntimeError):
    pass


class PlayerNode:
    """Player i's side of the bus. on_message() takes what arrived, returns what to send:
    a list of (kind, bytes) with kind 'tx' | 'state' | 'drops', or None to stop."""

    def __init__(self, cfg: Config, rounds: int, i: int, run: str, realtime: bool = False,
                 clock: Callable[[], float] = time.monotonic):
        """clock: s, monotonic (a fake one in tests): when a batch of states is due."""
        self.cfg, self.run, self.realtime, self._clock = cfg, run, realtime, clock
        self.behind = False  # real time: the medium has closed rounds we have not seen
        self.i, self.n, self.R, self.rounds = i, cfg.n, cfg.algo.R, rounds
        self.me = Players(cfg.game, cfg.graph, cfg.algo, [i - 1])
        self.neighbours = cfg.graph.neighbour_ids(i)
        self.tick_key, self.rx_key = wire.key(run, "player", i, "tick"), wire.rx_key(run, i)
        self.drops = wire.Drops(run)
        self.granted = -1
        self.sent: bytes | None = None  # round k's message, once sent
        self._states: list[wire.StateEntry] = []
        self._batch_t = clock()

    @property
    def k(self) -> int:
        return self.me.k

    def rebuild(self, rx_bytes: list[bytes | None], report_after: int,
                wanted: Callable[[int], bool] | None = None) -> list[tuple[str, bytes]]:
        """Replay rounds 0..len-1 from what the medium sent (None: nothing came); states
        after round `report_after` (or, given `wanted(k)`, those it wants) are reported again
        (the coordinator lacks them)."""
        wanted = wanted or (lambda k: k > report_after)
        for k, data in enumerate(rx_bytes):
            bundle = None
            if data is not None:
                rk, bundle = wire.decode_rx(data, self.n, self.R, self.cfg.width)
                if rk != k:
                    raise wire.WireError(f"history: round {rk} recorded as round {k}")
            self.me.encode(k)
            self._step(k, bundle, report=wanted(k))
        return self._flush(force=True)

    def recompute(self, rx_bytes: list[bytes | None],
                  ranges: list[tuple[int, int]]) -> list[tuple[str, bytes]]:
        """The states of rounds a..b the coordinator asks for again, recomputed by a fresh
        replay of the history (this node's own state is not touched)."""
        last = max(b for _, b in ranges)
        if len(rx_bytes) <= last:
            raise wire.WireError(f"history: rounds 0..{len(rx_bytes) - 1}, asked for {last}")
        fresh = PlayerNode(self.cfg, self.rounds, self.i, self.run)
        return fresh.rebuild(rx_bytes[:last + 1], -1,
                             wanted=lambda k: any(a <= k <= b for a, b in ranges))

    def catch_up(self, rx_bytes: list[bytes | None]) -> list[tuple[str, bytes]]:
        """Rounds k .. len-1 closed without us (real time: we were hung or cut off), stepped
        on what the medium sent us then, from the coordinator's recording of it."""
        self.behind = False
        for k in range(self.k, len(rx_bytes)):
            bundle = None
            if rx_bytes[k] is not None:
                rk, bundle = wire.decode_rx(cast(bytes, rx_bytes[k]), self.n, self.R,
                                            self.cfg.width)
                if rk != k:
                    raise wire.WireError(f"history: round {rk} recorded as round {k}")
            if self.sent is None:
                self.me.encode(k)  # round k's message was never made: it still counts
            self._step(k, bundle, report=True)
        return self._flush(force=True)

    def on_message(self, topic: str, data: bytes) -> list[tuple[str, bytes]] | None:
        out: list[tuple[str, bytes]] = []
        try:
            if topic == self.tick_key:
                g = wire.decode_tick(data, self.rounds)
                if g == wire.STOP:
                    return None
                if g <= self.granted and self.sent is not None:
                    # a repeated tick: the medium may have lost our message (states the
                    # recorder lacks it asks for itself, at the end)
                    out.append(("tx", self.sent))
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
        rk, bundle, count = wire.decode_rx_range(data, self.n, self.R, self.cfg.width)
        k = self.k
        if rk != k:
            # earlier: a resend after an outage; later: in lockstep impossible (the medium
            # needs our message for round k first), so forged or corrupt; in real time we
            # fell behind (hung, or our link was down): catch up from the history
            if self.realtime:  # behind, or what was in the queue when we caught up
                self.behind = self.behind or rk > k
                raise wire.WireError(f"rx: round {rk} at round {k}", wire.LATE)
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
        if self.sent is None:
            self.me.encode(k)  # the round closed before our slot: it still counts
        self._step(k, bundle, report=True)
        if count > 1:  # a stretch of DoS: every later round is encoded and held
            self._hold(k + 1, count - 1)

    def _hold(self, k: int, count: int) -> None:
        """Rounds k .. k+count-1 jammed, after a jammed round k - 1 was stepped: nothing
        moves but the saturations (Players.hold: one encode for all, as the simulator
        does), so their states are the last one's with k and the saturations changed
        (~1 us a round, against ~50 us for an encode, a step and a report each)."""
        me, s = self.me, 6  # the saturations' place in a state entry [k, x, theta, ...]
        before = self._states[-1][s]
        me.hold(k, count)
        last = wire.state_entry(k + count - 1, *me.report(0))
        per = (int(last[s]) - int(before)) // count
        for j in range(count - 1):
            e = last.copy()
            e[0], e[s] = k + j, int(before) + per * (j + 1)
            self._states.append(e)
        self._states.append(last)
        self.sent = None

    def _step(self, k: int, bundle: wire.Bundle | None, report: bool) -> None:
        me = self.me
        me.step(k, None if bundle is None else {l - 1: q for l, q in bundle})
        if me.nonfinite() is not None:  # diverged: stop in one line, before it goes on the wire
            raise Diverged.at(k, self.i - 1, me.s[0], self.n)
        self.sent = None
        if report:
            self._states.append(wire.state_entry(k, *me.report(0)))

    def _flush(self, force: bool = False) -> list[tuple[str, bytes]]:
        now = self._clock()
        if not self._states or not (force or len(self._states) >= BATCH
                                    or self.k >= self.rounds or now - self._batch_t >= BATCH_S):
            return []
        out = []
        for j in range(0, len(self._states), BATCH):  # small messages: zenoh's batches
            out.append(("state", wire.states(self.i, self._states[j:j + BATCH])))
        self._states, self._batch_t = [], now
        return out


def run_player(i: int, run: str = "default", connect: list[str] | None = None,
               zenoh_config: Path | None = None, wait_s: float = 30.0,
               bus: Bus | None = None) -> int:
    """Player i on its own Zenoh session (or on `bus`, an in-memory one say), until the
    coordinator says stop."""
    import numpy as np

    np.seterr(all="ignore")  # a diverging state is said in one line (Diverged), not as warnings
    with bus or open_bus(connect=connect, user_config=zenoh_config, wait_s=wait_s) as b:
        info = fetch(b, run, wait_s, who=f"player {i}")  # a game not the coordinator's: exit 2
        if not 1 <= i <= info.cfg.n:
            raise PlayerError(f"--id {i}: run {run!r} has players 1..{info.cfg.n}")
        check_absent(b, run, f"player/{i}", f"player {i}")
        node = PlayerNode(info.cfg, info.rounds, i, run, realtime=info.mode == wire.Mode.realtime)
        # the recording path loses nothing: a full queue makes the put wait (BLOCK) instead of
        # dropping, on its own priority so that a wait never holds up the round's integers
        pubs = {"tx": b.publisher(wire.tx_key(run, i)),
                "state": b.publisher(wire.state_key(run, i), block=True, low=True),
                "drops": b.publisher(wire.drops_key(run, f"player{i}"), block=True, low=True)}
        resend_key = wire.resend_key(run, i)
        caught = -1e9  # when we last caught up (real time, behind)
        cut, cut_once = _state_cut(i)
        # ticks and the medium's deliveries, in order, through one subscriber; declared
        # before the history is asked for, so no round falls between the two
        inbox = b.subscribe(wire.key(run, "player", i, "*"), 1024)
        data = query(b, wire.history_key(run, i), wait_s)
        out: list[tuple[str, bytes]] | None  # None: stop (on_message)
        try:
            closed, state_k, rx_bytes = wire.decode_history(data)
            out = node.rebuild(rx_bytes, state_k)
        except wire.WireError as e:
            raise PlayerError(f"the coordinator's history is unreadable ({e})") from None
        if closed >= 0:
            say(f"player {i}: rebuilt rounds 0..{closed} from the coordinator's recording; "
                f"rejoining at round {node.k}")
        m: bytes | None  # a state batch may be cut to nothing (_state_cut)
        for kind, m in out:
            pubs[kind].put(m)
        b.token(wire.key(run, "alive", "player", i))
        drop_line = FewLines(f"player {i}")
        watch_coordinator(b, run, f"player {i}")
        while True:
            key, data = inbox.recv()
            resending = key == resend_key
            if resending:
                out = _resend(b, node, data, wait_s)
            else:
                out = node.on_message(key, data)
            if out is None:
                return 0
            if node.behind and time.monotonic() - caught >= 0.5:
                out += _catch_up(b, node, wait_s)
                caught = time.monotonic()
            for kind, m in out:
                if kind == "state" and cut and not (resending and cut_once) and not (m := cut(m)):
                    continue
                pubs[kind].put(m)
                if kind == "drops" and node.drops.bad:
                    drop_line(f"player {i}: dropped a bad message on {key}")


def _state_cut(i: int) -> tuple[Callable[[bytes], bytes | None] | None, bool]:
    """Fault injection for tests of the recorder: QNASH_FAULT_STATE_CUT="I:A-B" makes player
    I never deliver its states of rounds A..B (resends included), as if its link to the
    recorder were cut for them; "I:A-B:once" cuts only the first sending. (None, False) when
    not set for this player."""
    import os

    who, _, span = os.environ.get("QNASH_FAULT_STATE_CUT", "").partition(":")
    if who != str(i):
        return None, False
    span, _, once = span.partition(":")
    a, b = map(int, span.split("-"))

    def cut(batch: bytes) -> bytes | None:
        sid, entries = wire.unpack(batch)
        kept = [e for e in entries if not a <= e[0] <= b]
        return wire.states(sid, kept) if kept else None
    return cut, once == "once"


def _catch_up(bus: Bus, node: PlayerNode, wait_s: float) -> list[tuple[str, bytes]]:
    k = node.k
    try:
        _, _, rx_bytes = wire.decode_history(
            query(bus, wire.history_key(node.run, node.i), max(wait_s, 60.0), timeout=30.0))
        out = node.catch_up(rx_bytes)
    except wire.WireError as e:
        say(f"player {node.i}: cannot catch up ({e})")
        return []
    if node.k > k:
        say(f"player {node.i}: fell behind at round {k}; caught up to round {node.k} from "
            "the coordinator's history")
    return out + node.poll()


def _resend(bus: Bus, node: PlayerNode, data: bytes, wait_s: float) -> list[tuple[str, bytes]]:
    """The coordinator lacks some of our states: recompute them from the history it
    recorded (the same rx bytes we stepped on) and send them again."""
    try:
        ranges = wire.decode_resend(data, node.rounds)
        # answered from the recording on the coordinator's main loop: give it time
        closed, _, rx_bytes = wire.decode_history(
            query(bus, wire.history_key(node.run, node.i), max(wait_s, 60.0), timeout=30.0))
        out = node.recompute(rx_bytes, ranges)
    except wire.WireError as e:
        node.drops.count(wire.resend_key(node.run, node.i), e.reason)
        say(f"player {node.i}: cannot resend states ({e})")
        return node.poll()
    n = sum(b - a + 1 for a, b in ranges)
    say(f"player {node.i}: sent {n} state(s) again from round {ranges[0][0]}, recomputed from "
        "the coordinator's history")
    return out
