"""The jammer process: the medium between the players.

For each round it collects every player's integers, then either forwards to each receiver
one bundle holding only its neighbours' messages, or drops the round for everyone: when the
DoS schedule covers k*Delta, or when the round is still incomplete at its deadline (the
next tick, in real time). Rounds are atomic, so theta stays synchronised in every player
(the rule: jammer/delivery.py).

`Medium` is that rule with no network (messages in, messages out); `run_jammer` puts it on
Zenoh. A restarted jammer resumes after the last round the coordinator recorded.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

from qnash import wire
from qnash.bus import open_bus
from qnash.config import Config
from qnash.errors import QnashError
from qnash.output import FewLines
from qnash.stderr import say
from qnash.transport import Bus, check_absent, fetch, query, watch_coordinator

from .delivery import decision, deliveries, stretch, stretch_ends

# the last rounds kept for the recorder, which may ask for them again (its link lapsed): in
# lockstep the clock grants at most a window past what it recorded, so the medium is never
# further ahead than the window plus a stretch; in real time this is 40 s at Delta = 10 ms
RETAIN = 4096


class JammerError(QnashError, RuntimeError):
    pass


@dataclass
class ClosedRound:
    """A round the medium closed: what each player gets, and the bundle for the recorder."""
    k: int
    rx: list[bytes]  # per player 1..N
    bundle: bytes
    count: int = 1  # rounds k .. k+count-1 (a stretch of DoS)
    resent: bool = False  # sent before: for the players that may have missed it, not the recorder


@dataclass
class Medium:
    cfg: Config
    rounds: int
    run: str
    realtime: bool
    k: int = 0  # the open round
    ticked: int = -1
    last: ClosedRound | None = None
    drops: wire.Drops = field(init=False)

    def __post_init__(self) -> None:
        n = self.n = self.cfg.n
        self.R = self.cfg.algo.R
        self.jammed = self.cfg.jammed(self.rounds)
        # a lockstep medium closes a stretch of DoS in one notice, once every player has sent
        # its first round (nothing flows in it)
        self._ends = stretch_ends(self.jammed)
        self.neighbours = [self.cfg.graph.neighbour_ids(i) for i in range(1, n + 1)]
        self.tx_keys = [wire.tx_key(self.run, i) for i in range(1, n + 1)]
        self.tick_key = wire.key(self.run, "medium", "tick")
        self.drops = wire.Drops(self.run)
        self.got: dict[int, tuple[list[int], bytes]] = {}  # round k's messages by sender
        self.resend_key = wire.medium_resend_key(self.run)
        self.kept: deque[ClosedRound] = deque()  # the last RETAIN rounds, for the recorder

    def resume(self, last_bundle: bytes | None) -> ClosedRound | None:
        """Continue after the last round the coordinator recorded; returns it to resend,
        since some players may not have got it."""
        if last_bundle is None:
            return None
        k, code, _, rx, count = wire.decode_bundle(last_bundle, self.n)
        self.k, self.last = k + count, ClosedRound(k, rx, last_bundle, count)
        return replace(self.last, resent=True)

    def kept_rounds(self, data: bytes) -> list[bytes]:
        """The recorder's request for rounds it lacks: the round messages of those kept."""
        try:
            ranges = wire.decode_resend(data, self.rounds)
        except wire.WireError as e:
            self.drops.count(self.resend_key, e.reason)
            return []
        return [c.bundle for c in self.kept
                if any(c.k <= b and a < c.k + c.count for a, b in ranges)]

    def awaiting(self) -> bytes | None:
        """Whom the open round waits on, for the recorder (which asks for rounds again when
        none closes: then it can name the player, which it cannot see). Real time: no round
        waits on anyone."""
        if self.realtime or self.k >= self.rounds:
            return None
        return wire.awaiting(self.k, [i for i in range(1, self.n + 1) if i not in self.got])

    def on_message(self, topic: str, data: bytes) -> list[ClosedRound] | None:
        """The rounds this message closes (in order); None means stop."""
        try:
            if topic == self.tick_key:
                g = wire.decode_tick(data, self.rounds)
                if g == wire.STOP:
                    return None
                if g <= self.ticked:
                    # a repeated tick: something may have been lost (a process came back)
                    return [replace(self.last, resent=True)] if self.last else []
                self.ticked = g
            else:
                self._on_tx(topic, data)
        except wire.WireError as e:
            self.drops.count(topic, e.reason)
            return []
        return self._close()

    def _on_tx(self, topic: str, data: bytes) -> None:
        i, k, q = wire.decode_tx(data, self.n, self.R, self.cfg.width)
        if topic != self.tx_keys[i - 1]:
            raise wire.WireError(f"sender id {i} does not match {topic}", wire.ID_MISMATCH)
        if k != self.k:
            # players cannot be ahead of the medium: a later round is forged or corrupt; an
            # earlier one in real time missed its deadline (expected: late, not bad)
            raise wire.WireError(f"tx: round {k}, open round {self.k}",
                                 wire.FUTURE if k > self.k else
                                 wire.LATE if self.realtime else wire.STALE)
        if k >= self.rounds:  # the run is over: there is no round k
            raise wire.WireError(f"tx: round {k} >= {self.rounds}", wire.OUT_OF_RANGE)
        if i in self.got:
            if self.got[i][1] != data:
                raise wire.WireError(f"tx: a second, different message from {i}", wire.DUPLICATE)
            return  # the same message resent after an outage: nothing new
        self.got[i] = (q, data)

    def _close(self) -> list[ClosedRound]:
        out = []
        while self.k < self.rounds:
            k, got = self.k, self.got
            complete = len(got) == self.n
            if not complete and not (self.realtime and self.ticked > k):
                break
            count = 1
            if self.jammed[k] and not self.realtime:
                count = stretch(self._ends, k)
            code = decision(bool(self.jammed[k]), complete)
            rx = deliveries(k, {i: q for i, (q, _) in got.items()} if code == wire.DELIVERED
                            else None, self.neighbours, count)
            tx = [got[i][1] if i in got else None for i in range(1, self.n + 1)]
            self.last = ClosedRound(k, rx, wire.bundle(k, code, tx, rx, count), count)
            out.append(self.last)
            self.kept.append(self.last)
            while self.kept[0].k + self.kept[0].count <= self.k + count - RETAIN:
                self.kept.popleft()
            self.k, self.got = k + count, {}
        return out


def run_jammer(run: str = "default", connect: list[str] | None = None,
               zenoh_config: Path | None = None, wait_s: float = 30.0,
               bus: Bus | None = None) -> int:
    """The medium on its own Zenoh session (or on `bus`), until the coordinator says stop."""
    with bus or open_bus(connect=connect, user_config=zenoh_config, wait_s=wait_s) as b:
        info = fetch(b, run, wait_s, who="jammer")
        check_absent(b, run, "jammer", "the jammer")
        medium = Medium(info.cfg, info.rounds, run, info.mode == wire.Mode.realtime)
        n = medium.n
        rx = [b.publisher(wire.rx_key(run, i + 1)) for i in range(n)]
        # the recording path loses nothing (BLOCK: a full queue makes the put wait). The
        # rounds keep the deliveries' priority, so the recorder hears of a round before any
        # player can (a restart rebuilds from it); the drops go on a lower one.
        to_coordinator = b.publisher(wire.round_key(run), block=True)
        awaiting = b.publisher(wire.awaiting_key(run), low=True)
        drops = b.publisher(wire.drops_key(run, "jammer"), block=True, low=True)
        # every player's integers and the clock, in order, through one subscriber
        inbox = b.subscribe(wire.key(run, "medium", "**"), 4096)
        last = query(b, wire.last_key(run), wait_s) or None
        try:
            to_resend = medium.resume(last)
        except wire.WireError as e:
            raise JammerError(f"the coordinator's last round is unreadable ({e})") from None
        if to_resend:
            say(f"jammer: resuming run {run!r} at round {medium.k}")

        def publish(closed: list[ClosedRound]) -> None:
            for c in closed:
                # the recorder first: it then holds every round any player has got (a round
                # sent again is the players'; the recorder asks for what it lacks itself)
                if not c.resent:
                    to_coordinator.put(c.bundle)
                for pub, data in zip(rx, c.rx):
                    pub.put(data)

        publish([to_resend] if to_resend else [])
        b.token(wire.key(run, "alive", "jammer"))
        drop_line = FewLines("jammer")
        watch_coordinator(b, run, "jammer")
        while True:
            key, data = inbox.recv()
            if key == medium.resend_key:
                for m in medium.kept_rounds(data):
                    to_coordinator.put(m)  # the recorder's alone: the players had theirs
                if (w := medium.awaiting()) is not None:
                    awaiting.put(w)
                continue
            closed = medium.on_message(key, data)
            if closed is None:
                return 0
            publish(closed)
            if (d := medium.drops.take()) is not None:
                drops.put(d)
                if medium.drops.bad:
                    drop_line(f"jammer: dropped a bad message on {key}")
