"""The coordinator with no network: the clock and the recorder's rule, as events in, effects out.

`CoordinatorNode` takes what arrives (`on_message`), presence changes (`on_presence`), the
real-time ticker's ticks (`on_ticked`) and the passing of time (`on_clock(now)`), and
returns what to do as typed effects (h11's style), in the order they are to be done:
`Publish` on the bus, `Record`/`RecordMany`/`Records` into the MCAP, `Metadata`, `Remember`
(an entry of the history restarted players are served from) and `Say` (a line for the log).
It holds no recorder, file, bus or clock: every time is passed in, so a test drives it on
a fake clock and reads its effects. It counts what it had recorded (`counts`, `sequence`:
the summary's `messages`, the REPAIR mark) as the recorder will once they are carried out.
`coordinator.process` is the loop that puts it on a bus and carries its effects out: one
thread calls the node, others only enqueue for it.

A run goes through phases:
  WAITING    until every player and the jammer holds its liveliness token;
  RUNNING    real time: the ticker's tick k at k*Delta; lockstep: a grant of `window`
             rounds past the last round recorded without a gap (so a round the recorder
             lost holds the clock until the medium has sent it again);
  REPAIRING  every round and every player's every state must be in the file: the medium
             is asked for rounds it lacks, then the players for states (they recompute
             them from the history), for up to repair_s;
  DONE       `result()` is the summary, with `lost` when something never came.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from enum import Enum
from typing import Any, NamedTuple, TypedDict, cast

import numpy as np
from numpy.typing import NDArray

from qnash import wire
from qnash.config import Config
from qnash.errors import QnashError
from qnash.output import FewLines
from qnash.recording import REPAIR

from .summary import EPSILONS, Summary, describe_lost, error, summary

LATE_WARN = 0.01  # real time: a warning when more rounds than this share are late
FINAL_WAIT = 5.0  # s: every round closed but a final state missing: ask for it after this
ASK_EVERY = 5.0  # s between two requests to a player for the states the recording lacks



# -- effects: what the node asks its loop to do (NamedTuples: ~2x cheaper to make than frozen
# dataclasses; a round's records are one effect, not one each)
class Publish(NamedTuple):
    """Put `data` on `key`."""

    key: str
    data: bytes


class Record(NamedTuple):
    """One message into the recording; kind: tick | tx | rx | round | drops (msgpack wire
    bytes) | state (JSON); at t_ns (ns since the epoch; None: when it is recorded)."""

    key: str
    kind: str
    data: bytes
    t_ns: int | None = None


class RecordMany(NamedTuple):
    """Messages on one key, in this order, at one time (a batch of states, a stretch)."""

    key: str
    kind: str
    datas: Sequence[bytes]
    t_ns: int | None = None


class Records(NamedTuple):
    """Messages (key, kind, data) on several keys, in this order, at one time (None: when
    they are recorded, read once): a round's tx, rx and decision, a grant's ticks."""

    entries: list[tuple[str, str, bytes]]
    t_ns: int | None = None


class Metadata(NamedTuple):
    """A metadata record of the recording (REPAIR: where its out-of-order part starts)."""

    name: str
    data: dict[str, str]


class Remember(NamedTuple):
    """For the history: in round k the medium delivered rx[i - 1] to player i."""

    k: int
    rx: list[bytes]


class Say(NamedTuple):
    """A line for the log (stderr)."""

    line: str


Effect = Publish | Record | RecordMany | Records | Metadata | Remember | Say
Out = list[Publish]


class CoordinatorError(QnashError, RuntimeError):
    pass


class Gap(TypedDict):
    """Of what the recording lacks (`lost` in the summary): how many, and the first rounds."""

    count: int
    first_rounds: list[int]


NONE_YET = (int(np.iinfo(np.int64).max), int(np.iinfo(np.int64).min))  # an empty [min, max]


class Phase(str, Enum):
    WAITING = "waiting"
    RUNNING = "running"
    REPAIRING = "repairing"
    DONE = "done"


class CoordinatorNode:
    def __init__(self, cfg: Config, rounds: int, mode: str, run: str, on_missing: str = "wait",
                 window: int = 256, wait_s: float = 60.0, idle_s: float = 30.0,
                 repair_s: float = 15.0):
        """Every time comes in with the event (`now`, monotonic s; a tick's `t_ns`)."""
        self.cfg, self.rounds, self.mode, self.run = cfg, rounds, mode, run
        self.realtime = mode == wire.Mode.realtime
        self.on_missing = on_missing
        self._fx: list[Effect] = []  # the effects of the call under way, in order
        self._now = 0.0  # the last `now` of a message: the clock of the lines about drops
        # what was recorded, as the recorder counts it: messages per kind, the last sequence
        self.counts: dict[str, int] = {}
        self.sequence = 0
        self.window, self.wait_s, self.idle_s, self.repair_s = window, wait_s, idle_s, repair_s
        n = self.n = cfg.n
        self.R = cfg.algo.R
        self.x_star = cfg.game.x_star  # once: a game's x* is solved at each ask (~10 us)
        self.phase = Phase.WAITING
        # keys
        self.prefix = wire.key(run, "")
        self.tick_keys = wire.tick_keys(run, n)
        self.wake_key = wire.key(run, "coordinator", "wake")
        self.round_key = wire.round_key(run)
        self.state_keys = {wire.state_key(run, i): i for i in range(1, n + 1)}
        self.tx_keys = [wire.tx_key(run, i) for i in range(1, n + 1)]
        self.rx_keys = [wire.rx_key(run, i) for i in range(1, n + 1)]
        self.resend_keys = [wire.resend_key(run, i) for i in range(1, n + 1)]
        self.medium_resend_key = wire.medium_resend_key(run)
        self.awaiting_key = wire.awaiting_key(run)
        self.drops_prefix = wire.drops_key(run, "")  # + who
        self.my_drops_key = wire.drops_key(run, "coordinator")
        self.senders = {"coordinator", "jammer", *(f"player{i}" for i in range(1, n + 1))}
        # what was recorded
        self.decisions: NDArray[np.int8] = np.full(rounds, -1, dtype=np.int8)
        self.state_seen: NDArray[np.bool_] = np.zeros((n, rounds), dtype=bool)
        self.finals: dict[int, wire.State] = {}
        # ||x - x*|| per round, for first_round_below: x of rounds not yet whole
        self._partial: dict[int, list[float]] = {}
        self._missing_x: dict[int, int] = {}
        self.first_round_below: dict[str, int | None] = {e: None for e in EPSILONS}
        self.recent: dict[int, bytes] = {}  # last round -> the medium's bundle that closed it
        self.closed = -1  # the last round the medium closed
        self.contiguous = -1  # every round up to this one is recorded
        self.last_tick = -1
        self.granted = -1  # lockstep
        # drops and lateness
        self.drops = wire.Drops(run)
        self.dropped: dict[str, dict[str, dict[str, int]]] = {}  # at -> key -> reason -> count
        self.late: dict[str, int] = {}  # real time: messages after their deadline, per sender
        self.lateness: list[float] = []  # real time: s each tick was late (given to result)
        # lines about drops: a few, then a count
        self._say = FewLines("coordinator", write=self._log, clock=lambda: self._now)
        # presence and the clocks (when, not what)
        self.present: set[str] = set()
        self.missing_since: float | None = None
        # the medium's word on whom its open round waits (a diagnosis, so not recorded)
        self.awaited: tuple[int, list[int]] | None = None
        self.t_wait = self.t_said = self.t0 = self.progress_t = self.state_t = math.nan
        self.last_progress = -1  # closed, when progress_t was last set
        self.asked_medium = -1e9
        self.asked_players = -1e9
        self.repair_deadline = math.nan
        self.repairing = False  # states asked for again: recorded out of round order
        self.repaired: dict[int, int] = {}  # states that came again, per player
        self.wall = math.nan

    # -- inputs ---------------------------------------------------------------------------
    def start(self, now: float) -> None:
        self.t_wait, self.t_said = now, now - 2.0

    def on_message(self, topic: str, data: bytes, now: float) -> list[Effect]:
        self._now = now
        try:
            if topic == self.round_key:
                self._on_round(data, now)
            elif topic in self.state_keys:
                self._on_states(self.state_keys[topic], topic, data, now)
            elif topic == self.awaiting_key:
                self.awaited = wire.decode_awaiting(data, self.rounds, self.n)
            elif topic.startswith(self.drops_prefix) and "/" not in topic[len(self.drops_prefix):]:
                self._on_drops(topic, data)
            elif topic != self.wake_key:
                raise wire.WireError(f"no such key {topic}")
        except wire.WireError as e:
            self._drop(topic, e.reason, str(e))
        if (d := self.drops.take()) is not None:
            self._record(self.my_drops_key, "drops", d)
        return self.take()

    def on_presence(self, role: str, here: bool, now: float) -> list[Effect]:
        (self.present.add if here else self.present.discard)(role)
        if self.phase is not Phase.WAITING and role in self.needed():
            return self.take(self._changed(role, here, now))
        return self.take()

    def on_ticked(self, k: int, t_ns: int) -> list[Effect]:
        """The real-time ticker published tick k at t_ns: it is recorded."""
        self._ticked(k, t_ns)
        return self.take()

    def on_clock(self, now: float) -> list[Effect]:
        """What the passing of time asks for: the start, grants, asking again, watchdogs."""
        if self.phase is Phase.WAITING:
            if math.isnan(self.t_wait):
                self.start(now)
            return self.take(self._waiting(now))
        if self.phase is Phase.RUNNING:
            return self.take(self._running(now))
        if self.phase is Phase.REPAIRING:
            return self.take(self._repairing(now))
        return self.take()

    def take(self, out: Out | None = None) -> list[Effect]:
        """The effects made so far (then `out`'s publishes), taken. After a call that raised:
        what it did before (lines, records; never a publish, which come last), for the loop
        to carry out before the error goes on."""
        fx, self._fx = self._fx, []
        if out:
            fx += out
        return fx

    # -- effects, counted as the recorder will count them -------------------------------
    def _log(self, line: str) -> None:
        self._fx.append(Say(line))

    def _record(self, key: str, kind: str, data: bytes) -> None:
        self._counted(kind, 1)
        self._fx.append(Record(key, kind, data))

    def _record_many(self, key: str, kind: str, datas: Sequence[bytes]) -> None:
        self._counted(kind, len(datas))
        self._fx.append(RecordMany(key, kind, datas))

    def _counted(self, kind: str, c: int) -> None:
        """c messages of `kind` in a Records (none: not counted, as by the recorder)."""
        if c:
            self.sequence += c
            self.counts[kind] = self.counts.get(kind, 0) + c

    def _ticked(self, k: int, t_ns: int | None) -> None:
        """Tick k was published at t_ns (None: now; a grant of ours)."""
        self.last_tick = max(self.last_tick, k)
        data = wire.tick(k)
        self._counted("tick", len(self.tick_keys))
        self._fx.append(Records([(key, "tick", data) for key in self.tick_keys], t_ns))

    # -- answers --------------------------------------------------------------------------
    def last_answer(self) -> bytes:
        """For a restarted jammer: the bundle of the last round recorded without a gap."""
        C = self.contiguous
        return self.recent[C] if C >= 0 else b""

    def history_at(self, i: int) -> tuple[int, int]:
        """For player i: every round up to C is recorded, its states up to state_k (the
        loop reads the bytes from its History off its thread: every Remember of rounds <= C
        has been carried out)."""
        C = self.contiguous
        seen = self.state_seen[i - 1, :C + 1]
        return C, int(np.argmin(seen)) - 1 if not seen.all() else C

    def needed(self) -> list[str]:
        return [f"player/{i}" for i in range(1, self.n + 1)] + ["jammer"]

    def missing(self) -> list[str]:
        return [r for r in self.needed() if r not in self.present]

    def stop(self) -> list[Effect]:
        data = wire.tick(wire.STOP)
        return self.take([Publish(k, data) for k in self.tick_keys])

    # -- messages -------------------------------------------------------------------------
    def _drop(self, topic: str, reason: str, why: str) -> None:
        self.drops.count(topic, reason)
        self._count("coordinator", topic.removeprefix(self.prefix), reason, 1)
        self._say(f"coordinator: dropped a message on {topic} ({why})")

    def _count(self, at: str, key: str, reason: str, c: int) -> None:
        """Drops per sender, key and reason, bounded like wire.Drops: the senders are this
        run's processes (others are 'other'), at most MAX_KEYS keys each."""
        if at not in self.senders:
            at = "other"
        if reason == wire.LATE:
            self.late[at] = self.late.get(at, 0) + c
            return
        if reason not in wire.REASONS:
            reason = "other"
        keys = self.dropped.setdefault(at, {})
        d = keys.setdefault(wire.bounded(keys, key), {})
        d[reason] = d.get(reason, 0) + c

    def _on_drops(self, topic: str, data: bytes) -> None:
        at = topic.rsplit("/", 1)[1]
        for key, reason, c in wire.decode_drops(data):
            self._count(at, key[:200], reason, c)
            if reason != wire.LATE:
                self._say(f"coordinator: {at} dropped {c} message(s) on {key[:200]} ({reason})")
        self._record(topic, "drops", data)

    def _on_round(self, data: bytes, now: float) -> None:
        k, code, tx, rx, count = wire.decode_bundle(data, self.n)
        end = k + count  # a lockstep stretch of DoS closes rounds k..end-1 at once
        if end > self.rounds:
            raise wire.WireError(f"round {end - 1} >= {self.rounds}", wire.OUT_OF_RANGE)
        if k > self.last_tick:
            raise wire.WireError(f"round {k} not started yet", wire.FUTURE)
        if (self.decisions[k:end] != -1).any():
            if now - self.asked_medium < 10.0:
                return  # we asked the medium again, and it was in flight after all
            raise wire.WireError(f"round {k} already recorded", wire.DUPLICATE)
        for i, (t, r) in enumerate(zip(tx, rx), start=1):
            # the exact bytes the medium handled: they must be round k's, from / to i
            if t is not None and wire.decode_tx(t, self.n, self.R, self.cfg.width)[:2] != (i, k):
                raise wire.WireError(f"round {k}: tx of player {i} is not its round-{k} message")
            rk, b, c = wire.decode_rx_range(r, self.n, self.R, self.cfg.width)
            if rk != k or c != count or (b is None) != (code != wire.DELIVERED):
                raise wire.WireError(f"round {k}: rx to player {i} does not match the decision")
        records = [(key, "tx", t) for key, t in zip(self.tx_keys, tx) if t is not None]
        self._counted("tx", len(records))
        # the trace keeps one rx per player and one decision per round, also in a stretch
        if count == 1:
            records += [(key, "rx", r) for key, r in zip(self.rx_keys, rx)]
            records.append((self.round_key, "round", wire.round_(k, code)))
            self._counted("rx", self.n)
            self._counted("round", 1)
            self._fx.append(Records(records))  # one effect a round (~1 us each otherwise)
            if code == wire.DELIVERED:  # the history keeps what carries integers
                self._fx.append(Remember(k, rx))
        else:  # nothing delivered: each channel's rounds in one call
            if records:
                self._fx.append(Records(records))
            rxs, decided = wire.stretch_records(k, count, code)
            for key in self.rx_keys:
                self._record_many(key, "rx", rxs)
            self._record_many(self.round_key, "round", decided)
        self.recent[end - 1] = data
        self.decisions[k:end] = code
        self.closed = max(self.closed, end - 1)
        while self.contiguous + 1 < self.rounds and self.decisions[self.contiguous + 1] != -1:
            self.contiguous += 1
        for j in [j for j in self.recent if j < self.contiguous]:
            del self.recent[j]  # memory stays flat: the file has it

    def _on_states(self, i: int, topic: str, data: bytes, now: float) -> None:
        records: list[bytes] = []  # a batch's states, recorded in one call
        try:
            self._take_states(i, topic, data, now, records)
        finally:
            if records:
                self._record_many(topic, "state", records)

    def _take_states(self, i: int, topic: str, data: bytes, now: float,
                     records: list[bytes]) -> None:
        if self._take_batch(i, data, now, records):
            return
        for st in wire.decode_states(data):
            k = st["k"]
            if st["id"] != i:
                self._drop(topic, wire.ID_MISMATCH, f"state of player {st['id']}")
            elif not 0 <= k < self.rounds:
                self._drop(topic, wire.OUT_OF_RANGE, f"state of round {k}")
            elif k > max(self.last_tick, self.closed):  # a stretch may close beyond the grant
                self._drop(topic, wire.FUTURE, f"state of round {k}, not started yet")
            elif self.state_seen[i - 1, k]:
                self._drop(topic, wire.DUPLICATE, f"state of round {k} again")
            else:
                self.state_seen[i - 1, k] = True
                self._error_at(i, k, st["x"])
                self.state_t = now
                if self.repairing:
                    self.repaired[i] = self.repaired.get(i, 0) + 1
                records.append(wire.state_record(st, self.cfg.Delta))
                if k == self.rounds - 1:
                    self.finals[i] = st

    def _take_batch(self, i: int, data: bytes, now: float, records: list[bytes]) -> bool:
        """A batch [i, entries] of player i whose every state is well made and taken (new,
        of a round started, in range), taken at once: the records made without a dict per
        state (~2x the coordinator's intake). False, nothing taken: state by state, which
        drops and names what is not."""
        m = wire.unpack(data)
        if not (isinstance(m, list) and len(m) == 2 and type(m[0]) is int and m[0] == i
                and isinstance(m[1], list) and m[1] and wire.well_made_entries(m[1])):
            return False
        entries: list[list[Any]] = m[1]
        ks = [e[0] for e in entries]
        top = max(self.last_tick, self.closed)
        if not (0 <= min(ks) and max(ks) < self.rounds and max(ks) <= top):
            return False
        k_a = np.array(ks, dtype=np.int64)
        seen = self.state_seen[i - 1]
        if seen[k_a].any() or len(set(ks)) != len(ks):
            return False
        seen[k_a] = True
        for e in entries:
            self._error_at(i, e[0], e[1])
        self.state_t = now
        if self.repairing:
            self.repaired[i] = self.repaired.get(i, 0) + len(entries)
        records += wire.state_records(i, entries, self.cfg.Delta)
        if self.rounds - 1 in ks:
            e = entries[ks.index(self.rounds - 1)]
            self.finals[i] = cast(wire.State, dict(zip(wire.STATE_FIELDS, [i, *e])))
        return True

    def _error_at(self, i: int, k: int, x: float) -> None:
        """Round k's x, player by player; once whole, ||x - x*|| against the thresholds of
        first_round_below (whatever order the states come in: a minimum)."""
        row = self._partial.setdefault(k, [math.nan] * self.n)
        row[i - 1] = x
        self._missing_x[k] = self._missing_x.get(k, self.n) - 1
        if self._missing_x[k]:
            return
        del self._partial[k], self._missing_x[k]
        e = error(row, self.x_star)
        for eps in EPSILONS:
            first = self.first_round_below[eps]
            if e <= float(eps) and (first is None or k < first):
                self.first_round_below[eps] = k

    def _changed(self, role: str, here: bool, now: float) -> Out:
        who = role.replace("/", " ")
        if not here:
            self._log(f"coordinator: {who} left with round {self.closed + 1} open")
            if self.on_missing == "stop":
                raise CoordinatorError(f"{who} left with round {self.closed + 1} open; stopped "
                                       f"(--on-missing stop); the MCAP is valid up to here")
            if self.missing_since is None:
                self.missing_since = now
            return []
        self._log(f"coordinator: {who} is here again; repeating tick {self.last_tick}")
        if not self.missing():
            self.missing_since = None
            self.progress_t = now  # the wait is over: progress may resume
        # a repeated tick: everyone resends what may have been lost
        return self._tick(self.last_tick) if self.last_tick >= 0 else []

    def _tick(self, k: int) -> Out:
        self._ticked(k, None)  # recorded when it is carried out, just before it is sent
        data = wire.tick(k)
        return [Publish(key, data) for key in self.tick_keys]

    # -- the clock ------------------------------------------------------------------------
    def _waiting(self, now: float) -> Out:
        if missing := self.missing():
            if now - self.t_said >= 2.0:
                self._log(f"coordinator: run {self.run!r} waiting for {', '.join(missing)}")
                self.t_said = now
            if now - self.t_wait > self.wait_s:
                raise CoordinatorError(f"gave up after {self.wait_s:g} s; missing: "
                                       f"{', '.join(missing)}")
            return []
        self._log(f"coordinator: run {self.run!r}: all {self.n} players and the jammer are "
                 f"here; {self.rounds} rounds, {self.mode}")
        self.phase = Phase.RUNNING
        self.t0 = self.progress_t = self.state_t = now
        if self.realtime:
            return []  # the loop starts the ticker
        self.granted = min(self.rounds - 1, self.window - 1)
        return self._tick(self.granted)

    def _running(self, now: float) -> Out:
        last = self.rounds - 1
        if self.closed == last and (len(self.finals) == self.n or (
                now - self.state_t > FINAL_WAIT and self.missing_since is None)):
            # every round is closed (and its final states are here, or we ask for them)
            self.wall = now - self.t0
            self.phase = Phase.REPAIRING
            self.repair_deadline = now + self.repair_s
            return self._repairing(now)
        out: Out = []
        C = self.contiguous  # grants follow what is recorded, not what was heard of
        if not self.realtime and self.granted < last and C + self.window // 2 >= self.granted:
            self.granted = min(last, C + self.window)
            out += self._tick(self.granted)
        out += self._ask_medium(now)
        if self.closed != self.last_progress:
            self.last_progress, self.progress_t = self.closed, now
        elif self.missing_since is not None:
            if now - self.missing_since > self.wait_s:
                raise CoordinatorError(
                    f"gave up after waiting {self.wait_s:g} s for {', '.join(self.missing())} "
                    f"with round {self.closed + 1} open")
        elif now - self.progress_t > self.idle_s:
            raise CoordinatorError(
                f"no progress for {self.idle_s:g} s after round {self.closed}; {self._stuck()}")
        return out

    def _stuck(self) -> str:
        """Who a round that does not close waits on: a process that left, or (every one is
        here) the players whose message the medium lacks, stuck in their game, say."""
        if missing := self.missing():
            return f"missing: {', '.join(missing)}"
        if self.awaited is not None and self.awaited[0] == self.closed + 1 and self.awaited[1]:
            who = ", ".join(f"player/{i}" for i in self.awaited[1])
            return (f"every process is here and round {self.closed + 1} waits on {who} "
                    "(its game may be in a loop)")
        return "every process is here (the medium did not say what its open round waits on)"

    def _ask_medium(self, now: float, every: float = 1.0) -> Out:
        """Rounds the medium closed but the recorder never got (its link lapsed, say): a gap
        behind the last round heard of, or nothing new for a second. The medium keeps its
        last rounds and sends them again, to the recorder alone."""
        C = self.contiguous
        if C >= self.rounds - 1 or now - self.asked_medium < every:
            return []
        if self.closed > C:  # a gap: exactly the rounds missing below the last heard of
            missing = np.flatnonzero(self.decisions[C + 1:self.closed] == -1) + C + 1
        elif not self.realtime and now - self.progress_t > every:
            # nothing new: the rounds after C may all have been lost (in real time the
            # ticker goes on, so a loss shows as a gap)
            missing = np.arange(C + 1, self.rounds)
        else:
            return []
        self.asked_medium = now
        return [Publish(self.medium_resend_key, wire.resend(ranges(missing)[:256]))]

    def lacking_states(self) -> dict[int, NDArray[np.intp]]:
        return {i: ks for i in range(1, self.n + 1)
                if (ks := np.flatnonzero(~self.state_seen[i - 1])).size}

    def _repairing(self, now: float) -> Out:
        """The rounds first (a player recomputes its states from them), then the states,
        asked for again every ASK_EVERY s, until the deadline."""
        if now >= self.repair_deadline:
            self.phase, self.repairing = Phase.DONE, False
            return []
        if (self.decisions == -1).any():
            return self._ask_medium(now)
        lacking = self.lacking_states()
        if not lacking:
            self.phase, self.repairing = Phase.DONE, False
            return []
        out: Out = []
        if not self.repairing:
            # what comes now is recorded out of round order: say from which message on, so
            # that `replay --verify` reads those first
            self._fx.append(Metadata(REPAIR, {"sequence": str(self.sequence + 1)}))
            self.repairing = True
        if now - self.asked_players >= ASK_EVERY:
            for i, ks in lacking.items():
                self._log(f"coordinator: the recording lacks {ks.size} state(s) of player {i} "
                         f"from round {ks[0]}; asking for them again")
                out.append(Publish(self.resend_keys[i - 1], wire.resend(ranges(ks)[:256])))
            self.asked_players = now
        return out

    # -- the end --------------------------------------------------------------------------
    def result(self, lateness: Sequence[float] = ()) -> tuple[Summary, list[Effect]]:
        """The summary (`lost` in it when the recording lacks anything after asking again),
        and its lines. lateness: real time, how late (s) the ticker published each tick."""
        self.lateness = list(lateness)
        return self._complete(self._summary(self.wall)), self.take()

    def _summary(self, wall: float) -> Summary:
        # a final state still missing after asking again: its figures are unknown (NaN,
        # null in JSON), and `lost` says so
        def nan(i: int) -> wire.State:
            return {"id": i, "k": -1, "x": math.nan, "theta": math.nan, "successes": 0,
                    "max_abs_q_x": 0, "max_abs_q_y": 0, "saturations": 0,
                    "q_x_min": NONE_YET[0], "q_x_max": NONE_YET[1], "q_y_min": NONE_YET[0],
                    "q_y_max": NONE_YET[1], "saturations_delivered": 0}
        f = [self.finals.get(i) or nan(i) for i in range(1, self.n + 1)]
        theta = {st["theta"] for st in self.finals.values()}
        if len(theta) > 1:
            raise CoordinatorError(f"theta is not synchronised across players: {sorted(theta)}")
        res = summary(self.cfg, self.rounds, [st["x"] for st in f],
                      theta.pop() if theta else math.nan,
                      max(st["successes"] for st in f), [st["max_abs_q_x"] for st in f],
                      [st["max_abs_q_y"] for st in f], [st["saturations"] for st in f], wall,
                      q_x=[[st["q_x_min"], st["q_x_max"]] for st in f],
                      q_y=[[st["q_y_min"], st["q_y_max"]] for st in f],
                      saturations_delivered=[st["saturations_delivered"] for st in f],
                      first_round_below=dict(self.first_round_below))
        res["mode"] = self.mode
        res["decisions"] = wire.tally(self.decisions)
        res["messages"] = dict(self.counts)
        res["dropped"] = self.dropped
        if self.realtime and self.lateness:
            lat = np.array(self.lateness) * 1e3
            res["tick_lateness_ms"] = {"p50": float(np.percentile(lat, 50)),
                                       "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
            res["late_rounds"] = res["decisions"]["incomplete"]
            res["late_share"] = res["late_rounds"] / self.rounds
            if res["late_share"] > LATE_WARN:
                # the rounds dropped as late are DoS the config did not ask for
                res.setdefault("warnings", []).append(
                    f"{res['late_rounds']} of {self.rounds} rounds ({res['late_share']:.1%}) "
                    f"were late and dropped whole: the run's DoS schedule is no longer the "
                    f"config's (Delta = {self.cfg.Delta:g} s is too short for this machine or "
                    "network; try --lockstep or a larger Delta)")
                self._log(f"coordinator: warning: {res['warnings'][-1]}")
        return res

    def _complete(self, res: Summary) -> Summary:
        """The rule of the recorder: complete, or the summary says what it lacks."""
        lost: dict[str, dict[str, Gap]] = {}

        def gap(ks: NDArray[np.intp]) -> Gap:
            return {"count": int(ks.size), "first_rounds": [int(k) for k in ks[:5]]}
        if (ks := np.flatnonzero(self.decisions == -1)).size:
            lost["medium"] = {"round": gap(ks)}  # its decision, tx and rx
        for i, ks in self.lacking_states().items():
            lost[f"player{i}"] = {"state": gap(ks)}
        if self.repaired:
            res["repaired"] = {f"player{i}": c for i, c in sorted(self.repaired.items())}
        if self.late:
            res["late_messages"] = dict(self.late)
            self._log(f"coordinator: {sum(self.late.values())} message(s) came after their "
                     "round's deadline (real time: counted as late, their rounds dropped whole)")
        if lost:
            res["lost"] = lost
            self._log(f"coordinator: the recording is incomplete: {describe_lost(lost)}")
        return res


def ranges(ks: NDArray[np.integer[Any]]) -> list[list[int]]:
    """Sorted round numbers as inclusive ranges: [3, 4, 5, 9] -> [[3, 5], [9, 9]]."""
    if not ks.size:
        return []
    cut = np.flatnonzero(np.diff(ks) != 1)
    starts, ends = np.r_[ks[0], ks[cut + 1]], np.r_[ks[cut], ks[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]
