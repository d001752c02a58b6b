"""The coordinator process: the clock and the recorder.

It serves the run's config, waits for all N players and the jammer, then lets rounds start:
in real time one tick every Delta; in lockstep a grant of `window` rounds ahead of the last
round the medium closed, so the clock is never on a round's critical path (player -> medium
-> player). It records every message into MCAP and, after the last round, tells everyone to
stop and returns the summary.

The medium sends it each round once, with the exact bytes it got and sent; players send
their states in batches. What it recorded is also what a restarted player or jammer
rebuilds from (the history and last queryables). A process that leaves is reported and
waited for (or, with on_missing="stop", the run stops with a valid MCAP); when it is back,
the clock repeats its last tick, which makes everyone resend what may have been lost.
"""

from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np
import zenoh

from qnash import wire
from qnash.bus import open_session
from qnash.config import Config
from qnash.output import Lines, clean
from qnash.runinfo import RunInfo

from .history import History
from .recorder import Recorder, RecorderError
from qnash.traces.trace import REPAIR
from .summary import describe_lost, summary


HISTORY_EVERY = 0.02  # s between two history answers, at the least (<= 50/s)
LATE_WARN = 0.01  # real time: a warning when more rounds than this share are late


class CoordinatorError(RuntimeError):
    pass


def run_coordinator(cfg: Config, rounds: int, mode: str = "lockstep", run: str = "default",
                    listen=None, connect=None, zenoh_config=None, out: Path | None = None,
                    wait_s: float = 60.0, idle_s: float = 30.0, window: int = 256,
                    progress=None, log=None, on_missing: str = "wait",
                    summary_file: Path | None = None, repair_s: float = 15.0) -> dict:
    """The run's summary; `lost` in it (and a non-zero exit of the CLI) when the recording
    lacks anything after asking again. With summary_file, the summary is also written
    there (atomically): a channel no terminal, logger or library can redirect."""
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = out or Path("runs") / f"{run}.mcap"
    try:
        rec = Recorder(out, cfg, rounds, mode, run)
    except RecorderError as e:
        raise CoordinatorError(str(e)) from None
    try:
        with open_session(connect=connect, listen=listen, user_config=zenoh_config,
                          wait_s=wait_s) as session:
            c = _Coordinator(session, cfg, rounds, mode, run, rec, log, on_missing)
            try:
                res = c.run(wait_s, idle_s, window, progress, repair_s)
                res["mcap"] = str(out)
                rec.metadata("qnash.summary", {"json": json.dumps(clean(res))})
                rec.close()  # complete before anyone is told to stop
            except RecorderError as e:
                # nothing more can be recorded: stop everyone now rather than run blind
                c.stop_everyone(timeout=2.0)
                raise CoordinatorError(f"{e}; stopped every process (what was flushed "
                                       f"before is readable: qnash recover {out})") from None
            if summary_file is not None:
                write_summary(summary_file, res)
            c.stop_everyone()
        return res
    finally:
        try:
            rec.close()  # a valid MCAP with everything so far, also when the run fails
        except RecorderError:
            pass  # already said


def write_summary(path: Path, res: dict) -> None:
    text = json.dumps(clean(res), allow_nan=False) + "\n"
    if str(path).startswith("/proc/self/fd/"):  # a file handed to us (qnash up's)
        path.write_text(text)
        return
    part = path.with_name(path.name + ".part")
    part.write_text(text)
    part.replace(path)  # whole or absent


class _Coordinator:
    def __init__(self, session: zenoh.Session, cfg: Config, rounds: int, mode: str, run: str,
                 rec: Recorder, log, on_missing: str):
        self.s, self.cfg, self.rounds, self.mode, self.run_name = session, cfg, rounds, mode, run
        self.rec, self.log, self.n, self.on_missing = rec, log, cfg.n, on_missing
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        n, self.R = cfg.n, cfg.algo.R
        reply = RunInfo(cfg, rounds, mode).reply()
        self._config = session.declare_queryable(
            wire.key(run, "config"), lambda q: q.reply(wire.key(run, "config"), reply))
        # restarts ask what was recorded: the last round on the main loop, a player's
        # history on a thread of its own (bounded: a ring drops a burst beyond 16)
        self.queries = session.declare_queryable(wire.last_key(run),
                                                 zenoh.handlers.FifoChannel(256))
        self.history_queries = session.declare_queryable(wire.history_key(run, "*"),
                                                         zenoh.handlers.RingChannel(16))
        self.history = History(n, rounds)
        self._want_drain, self._drained = False, threading.Event()
        self.inbox = session.declare_subscriber(wire.key(run, "coordinator", "**"),
                                                zenoh.handlers.FifoChannel(1 << 16))
        self.present: set[str] = set()
        self._presence: deque = deque()  # (role, here?) from the liveliness thread
        self._alive = session.liveliness().declare_subscriber(
            wire.key(run, "alive", "**"), self._on_alive, history=True)
        self.tick_keys = wire.tick_keys(run, n)
        self.ticks = [session.declare_publisher(k) for k in self.tick_keys]
        self._ticked: deque = deque()  # (k, t_ns) published by the ticker thread, to record
        self._wake_key = wire.key(run, "coordinator", "wake")
        self._token = session.liveliness().declare_token(wire.key(run, "alive", "coordinator"))
        self.prefix = wire.key(run, "")
        self.state_keys = {wire.state_key(run, i): i for i in range(1, n + 1)}
        self.history_keys = {wire.history_key(run, i): i for i in range(1, n + 1)}
        self.tx_keys = [wire.tx_key(run, i) for i in range(1, n + 1)]
        self.rx_keys = [wire.rx_key(run, i) for i in range(1, n + 1)]
        self.round_key = wire.round_key(run)
        self.drops = wire.Drops(run)
        self.senders = {"coordinator", "jammer", *(f"player{i}" for i in range(1, n + 1))}
        self.resend_pubs = [session.declare_publisher(wire.resend_key(run, i))
                            for i in range(1, n + 1)]
        self.medium_resend = session.declare_publisher(wire.medium_resend_key(run))
        self._asked_medium = -1e9
        self.dropped: dict[str, dict[str, dict[str, int]]] = {}  # at -> key -> reason -> count
        self.finals: dict[int, dict] = {}
        self.decisions = np.full(rounds, -1, dtype=np.int8)
        self.recent: dict[int, bytes] = {}  # last round -> the medium's bundle that closed it
        self.state_seen = np.zeros((n, rounds), dtype=bool)
        self.closed = -1  # the last round the medium closed
        self.repairing = False
        self.state_t = time.monotonic()  # when a state last came
        self.contiguous = -1  # every round up to this one is recorded
        self.last_tick = -1
        self.running, self.missing_since = False, None
        self.progress_t = time.monotonic()  # the no-progress watchdog's clock
        self.lateness: list[float] = []
        self.late: dict[str, int] = {}  # real time: messages after their deadline, per sender
        self.repaired: dict[int, int] = {}  # states asked for again at the end, per player
        self._say = Lines("coordinator", write=log)  # lines about drops: a few, then a count

    # -- threads that only publish: they wake the main loop, which alone touches the state
    def _on_alive(self, s):
        role = str(s.key_expr).split("/alive/", 1)[1]
        here = s.kind == zenoh.SampleKind.PUT
        (self.present.add if here else self.present.discard)(role)
        self._presence.append((role, here))
        if not self._stop.is_set():  # a put racing the session's close fails it
            self.s.put(self._wake_key, b"")

    def _heartbeat(self):
        while not self._stop.wait(0.1):
            self.s.put(self._wake_key, b"")

    def _ticker(self):
        """Real time: tick k at start + k*Delta; tick `rounds` closes the last deadline."""
        # A deadline clock: when allowed (root, CAP_SYS_NICE) it runs before ordinary work
        # and wakes on time from one sleep; otherwise it spins through the last 0.5 ms.
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
            spin = 0.0
        except (PermissionError, AttributeError, OSError):
            spin = 0.0005
        start = time.perf_counter() + 0.05
        for k in range(self.rounds + 1):
            target = start + k * self.cfg.Delta
            while (now := time.perf_counter()) < target:
                time.sleep(target - now if target - now > spin else 0)
            self._publish_tick(k)
            self.lateness.append(time.perf_counter() - target)
            if self._stop.is_set():
                return

    def _publish_tick(self, k: int) -> None:
        self.last_tick = max(self.last_tick, k)
        data = wire.tick(k)
        for pub in self.ticks:
            pub.put(data)
        self._ticked.append((k, time.time_ns()))

    def tick(self, k: int) -> None:
        self._publish_tick(k)
        self._record_ticks()

    def _record_ticks(self) -> None:
        while self._ticked:
            k, t = self._ticked.popleft()
            data = wire.tick(k)
            for key in self.tick_keys:
                self.rec.record(key, "tick", data, t)

    # -- the main loop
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

    def _handle(self, s) -> None:
        topic = str(s.key_expr)
        data = s.payload.to_bytes()
        try:
            if topic == self.round_key:
                self._on_round(data)
            elif topic in self.state_keys:
                self._on_states(self.state_keys[topic], topic, data)
            elif wire.kind_of(topic) == "drops":
                at = topic.rsplit("/", 1)[1]
                for key, reason, c in wire.decode_drops(data):
                    self._count(at, key[:200], reason, c)
                    if reason != wire.LATE:
                        self._say(f"coordinator: {at} dropped {c} message(s) on {key[:200]} "
                                  f"({reason})")
                self.rec.record(topic, "drops", data)
            elif topic != self._wake_key:
                raise wire.WireError(f"no such key {topic}")
        except wire.WireError as e:
            self._drop(topic, e.reason, str(e))
        self._record_ticks()
        if (d := self.drops.take()) is not None:
            self.rec.record(wire.drops_key(self.run_name, "coordinator"), "drops", d)

    def _on_round(self, data: bytes) -> None:
        k, code, tx, rx, count = wire.decode_bundle(data, self.n)
        end = k + count  # a lockstep stretch of DoS closes rounds k..end-1 at once
        if end > self.rounds:
            raise wire.WireError(f"round {end - 1} >= {self.rounds}", wire.OUT_OF_RANGE)
        if k > self.last_tick:
            raise wire.WireError(f"round {k} not started yet", wire.FUTURE)
        if (self.decisions[k:end] != -1).any():
            if time.monotonic() - self._asked_medium < 10.0:
                return  # we asked the medium again, and it was in flight after all
            raise wire.WireError(f"round {k} already recorded", wire.DUPLICATE)
        for i, (t, r) in enumerate(zip(tx, rx), start=1):
            # the exact bytes the medium handled: they must be round k's, from / to i
            if t is not None and wire.decode_tx(t, self.n, self.R)[:2] != (i, k):
                raise wire.WireError(f"round {k}: tx of player {i} is not its round-{k} message")
            rk, b, c = wire.decode_rx_range(r, self.n, self.R)
            if rk != k or c != count or (b is None) != (code != wire.DELIVERED):
                raise wire.WireError(f"round {k}: rx to player {i} does not match the decision")
        for i in range(self.n):
            if tx[i] is not None:
                self.rec.record(self.tx_keys[i], "tx", tx[i])
        # the trace keeps one rx per player and one decision per round, also in a stretch
        per_round = [rx] if count == 1 else [[wire.rx(j, None)] * self.n for j in range(k, end)]
        for j, rx_j in enumerate(per_round, start=k):
            for i, (key, r) in enumerate(zip(self.rx_keys, rx_j), start=1):
                self.rec.record(key, "rx", r)
                if code == wire.DELIVERED:  # the history keeps what carries integers
                    self.history.add(i, j, r)
            self.rec.record(self.round_key, "round", wire.round_(j, code))
        self.recent[end - 1] = data
        self.decisions[k:end] = code
        self.closed = max(self.closed, end - 1)
        while self.contiguous + 1 < self.rounds and self.decisions[self.contiguous + 1] != -1:
            self.contiguous += 1
        for j in [j for j in self.recent if j < self.contiguous]:
            del self.recent[j]  # memory stays flat: the file has it

    def _on_states(self, i: int, topic: str, data: bytes) -> None:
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
                self.state_t = time.monotonic()
                if self.repairing:
                    self.repaired[i] = self.repaired.get(i, 0) + 1
                self.rec.record_json(topic, "state", st)
                if k == self.rounds - 1:
                    self.finals[i] = st

    def _drain(self) -> None:
        """Take in everything that has arrived, so that an answer covers every round the
        asker could have seen."""
        while (s := self.inbox.try_recv()) is not None:
            self._handle(s)

    def _answer(self, q) -> None:
        """A restarted jammer asks for the last round recorded (cheap: on the main loop)."""
        self._drain()
        C = self.contiguous
        q.reply(str(q.key_expr), self.recent[C] if C >= 0 else b"")

    def _serve_history(self) -> None:
        """Its own thread: what the medium sent player I, for a restarted or lagging player.
        The main loop only drains its inbox first (on request); the reading and packing
        happen here, from the index kept while recording, at most one answer at a time
        and HISTORY_EVERY s apart, from a bounded queue (a burst beyond it is dropped:
        the asker retries), so no one can stall the run by asking."""
        while not self._stop.is_set():
            q = self.history_queries.try_recv()
            if q is None:
                self._stop.wait(0.005)
                continue
            t0 = time.monotonic()
            i = self.history_keys.get(str(q.key_expr))
            if i is None:
                continue
            self._drained.clear()
            self._want_drain = True
            self.s.put(self._wake_key, b"")
            self._drained.wait(1.0)
            C = self.contiguous
            seen = self.state_seen[i - 1, :C + 1]
            state_k = int(np.argmin(seen)) - 1 if not seen.all() else C
            try:
                q.reply(str(q.key_expr), wire.history(C, state_k, self.history.rx(i, C)))
            except (zenoh.ZError, OSError):
                pass  # the asker is gone, or we are closing
            self._stop.wait(max(0.0, HISTORY_EVERY - (time.monotonic() - t0)))

    def _pump(self) -> None:
        """One step of the main loop: a message, then any questions and presence changes."""
        self._handle(self.inbox.recv())
        if self._want_drain:
            self._drain()
            self._want_drain = False
            self._drained.set()
        while (q := self.queries.try_recv()) is not None:
            self._answer(q)
        while self._presence:
            role, here = self._presence.popleft()
            if self.running and role in self._needed():
                self._changed(role, here)

    def _needed(self) -> list[str]:
        return [f"player/{i}" for i in range(1, self.n + 1)] + ["jammer"]

    def _missing(self) -> list[str]:
        return [r for r in self._needed() if r not in self.present]

    def _changed(self, role: str, here: bool) -> None:
        who = role.replace("/", " ")
        if not here:
            self.log(f"coordinator: {who} left with round {self.closed + 1} open")
            if self.on_missing == "stop":
                raise CoordinatorError(f"{who} left with round {self.closed + 1} open; stopped "
                                       f"(--on-missing stop); the MCAP is valid up to here")
            self.missing_since = self.missing_since or time.monotonic()
        else:
            self.log(f"coordinator: {who} is here again; repeating tick {self.last_tick}")
            if not self._missing():
                self.missing_since = None
                self.progress_t = time.monotonic()  # the wait is over: progress may resume
            if self.last_tick >= 0:
                self.tick(self.last_tick)  # a repeated tick: resend what may have been lost

    def run(self, wait_s: float, idle_s: float, window: int, progress,
            repair_s: float = 15.0) -> dict:
        self._spawn(self._heartbeat)
        self._spawn(self._serve_history)
        try:
            self._run(wait_s, idle_s, window, progress)
            self._repair(repair_s)
            return self._complete(self._summary(self.wall))
        finally:
            self._stop.set()
            for t in self._threads:
                t.join()  # no put may race the session's close
            self.history.close()

    def _spawn(self, target) -> None:
        self._threads.append(threading.Thread(target=target, daemon=True))
        self._threads[-1].start()

    def _run(self, wait_s, idle_s, window, progress) -> dict:
        t_wait, t_said = time.monotonic(), 0.0
        while missing := self._missing():
            self._pump()
            now = time.monotonic()
            if now - t_said >= 2.0:
                self.log(f"coordinator: run {self.run_name!r} waiting for {', '.join(missing)}")
                t_said = now
            if now - t_wait > wait_s:
                raise CoordinatorError(f"gave up after {wait_s:g} s; missing: {', '.join(missing)}")
        self.log(f"coordinator: run {self.run_name!r}: all {self.n} players and the jammer are "
                 f"here; {self.rounds} rounds, {self.mode}")
        self.running = True

        t0 = time.perf_counter()
        realtime = self.mode == "realtime"
        if realtime:
            # the ticker must get the GIL back from the recorder at once, not after the
            # default 5 ms switch interval: that would be its lateness
            sys.setswitchinterval(1e-4)
            self._spawn(self._ticker)
        else:
            granted = min(self.rounds - 1, window - 1)
            self.tick(granted)
        last, t_prog = self.closed, 0.0
        self.progress_t = time.monotonic()
        while self.closed < self.rounds - 1 or len(self.finals) < self.n:
            if (self.closed == self.rounds - 1 and time.monotonic() - self.state_t > 5.0
                    and self.missing_since is None):
                break  # every round is closed but a final state is not here: ask for it
            self._pump()
            # grants follow what is recorded (contiguous), not what was heard of (closed):
            # a round the recorder lost holds the clock until the medium has sent it again
            C = self.contiguous
            if not realtime and granted < self.rounds - 1 and C + window // 2 >= granted:
                granted = min(self.rounds - 1, C + window)
                self.tick(granted)
            now = time.monotonic()
            self._ask_medium(now)
            if self.closed != last:
                last, self.progress_t = self.closed, now
            elif self.missing_since is not None:
                if now - self.missing_since > wait_s:
                    raise CoordinatorError(
                        f"gave up after waiting {wait_s:g} s for {', '.join(self._missing())} "
                        f"with round {self.closed + 1} open")
            elif now - self.progress_t > idle_s:
                raise CoordinatorError(
                    f"no progress for {idle_s:g} s after round {self.closed}; missing: "
                    f"{', '.join(self._missing()) or 'nobody'}")
            if progress and now - t_prog > 0.2:
                progress(self.closed + 1)
                t_prog = now
        self.wall = time.perf_counter() - t0
        if realtime:
            self._threads[-1].join()  # the ticker: its last tick closes the last deadline
        self._record_ticks()

    def _ask_medium(self, now: float, every: float = 1.0) -> None:
        """Rounds the medium closed but the recorder never got (its link lapsed, say): a gap
        behind the last round heard of, or nothing new for a second. The medium keeps its
        last rounds and sends them again, to the recorder alone."""
        C = self.contiguous
        if C >= self.rounds - 1 or now - self._asked_medium < every:
            return
        if self.closed > C:  # a gap: exactly the rounds missing below the last heard of
            missing = np.flatnonzero(self.decisions[C + 1:self.closed] == -1) + C + 1
        elif self.mode == "lockstep" and now - self.progress_t > every:
            # nothing new: the rounds after C may all have been lost (in real time the
            # ticker goes on, so a loss shows as a gap)
            missing = np.arange(C + 1, self.rounds)
        else:
            return
        self.medium_resend.put(wire.resend(ranges(missing)[:256]))
        self._asked_medium = now

    def _lacking_states(self) -> dict[int, np.ndarray]:
        return {i: ks for i in range(1, self.n + 1)
                if (ks := np.flatnonzero(~self.state_seen[i - 1])).size}

    def _repair(self, repair_s: float) -> None:
        """Every round and every player's every state must be in the file: ask the medium
        for the rounds it lacks, then a player for its states (it recomputes them from its
        history, which needs the rounds), again every 5 s, for up to repair_s."""
        deadline = time.monotonic() + repair_s
        while (self.decisions == -1).any() and time.monotonic() < deadline:
            self._ask_medium(time.monotonic())
            self._pump()
        if not self._lacking_states() or (self.decisions == -1).any():
            return
        # what comes now is recorded out of round order: say from which message on, so
        # that `replay --verify` reads those first
        self.rec.metadata(REPAIR, {"sequence": str(self.rec.sequence + 1)})
        self.repairing = True
        asked = -1e9
        while (lacking := self._lacking_states()) and time.monotonic() < deadline:
            if time.monotonic() - asked >= 5.0:
                for i, ks in lacking.items():
                    self.log(f"coordinator: the recording lacks {ks.size} state(s) of player {i} "
                             f"from round {ks[0]}; asking for them again")
                    self.resend_pubs[i - 1].put(wire.resend(ranges(ks)[:256]))
                asked = time.monotonic()
            self._pump()  # the heartbeat wakes it every 0.1 s
        self.repairing = False

    def _complete(self, res: dict) -> dict:
        """The rule of the recorder: complete, or the summary says what it lacks."""
        lost: dict[str, dict] = {}

        def gap(ks: np.ndarray) -> dict:
            return {"count": int(ks.size), "first_rounds": [int(k) for k in ks[:5]]}
        if (ks := np.flatnonzero(self.decisions == -1)).size:
            lost["medium"] = {"round": gap(ks)}  # its decision, tx and rx
        for i, ks in self._lacking_states().items():
            lost[f"player{i}"] = {"state": gap(ks)}
        if self.repaired:
            res["repaired"] = {f"player{i}": c for i, c in sorted(self.repaired.items())}
        if self.late:
            res["late_messages"] = dict(self.late)
            self.log(f"coordinator: {sum(self.late.values())} message(s) came after their "
                     "round's deadline (real time: counted as late, their rounds dropped whole)")
        if lost:
            res["lost"] = lost
            self.log(f"coordinator: the recording is incomplete: {describe_lost(lost)}")
        return res

    def stop_everyone(self, timeout: float = 5.0) -> None:
        """Tell every process to stop, and wait until they have left (or timeout)."""
        data = wire.tick(wire.STOP)
        for pub in self.ticks:
            pub.put(data)
        deadline = time.monotonic() + timeout
        while self.present - {"coordinator"} and time.monotonic() < deadline:
            time.sleep(0.01)

    def _summary(self, wall: float) -> dict:
        # a final state still missing after asking again: its figures are unknown (NaN,
        # null in JSON), and `lost` says so
        nan = {"x": math.nan, "theta": math.nan, "successes": 0, "max_abs_q_x": 0,
               "max_abs_q_y": 0, "saturations": 0}
        f = [self.finals.get(i, nan) for i in range(1, self.n + 1)]
        theta = {st["theta"] for st in self.finals.values()}
        if len(theta) > 1:
            raise CoordinatorError(f"theta is not synchronised across players: {sorted(theta)}")
        res = summary(self.cfg, self.rounds, [st["x"] for st in f],
                      theta.pop() if theta else math.nan,
                      max(st["successes"] for st in f), [st["max_abs_q_x"] for st in f],
                      [st["max_abs_q_y"] for st in f], [st["saturations"] for st in f], wall)
        res["mode"] = self.mode
        res["decisions"] = {name: int((self.decisions == code).sum())
                            for code, name in wire.DECISIONS.items()}
        res["messages"] = dict(self.rec.counts)
        res["dropped"] = self.dropped
        if self.mode == "realtime":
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
                self.log(f"coordinator: warning: {res['warnings'][-1]}")
        return res


def ranges(ks: np.ndarray) -> list[list[int]]:
    """Sorted round numbers as inclusive ranges: [3, 4, 5, 9] -> [[3, 5], [9, 9]]."""
    if not ks.size:
        return []
    cut = np.flatnonzero(np.diff(ks) != 1)
    starts, ends = np.r_[ks[0], ks[cut + 1]], np.r_[ks[cut], ks[-1]]
    return [[int(a), int(b)] for a, b in zip(starts, ends)]
