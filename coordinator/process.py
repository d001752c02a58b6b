"""The coordinator process: the clock and the recorder, a `CoordinatorNode` on a bus.

It serves the run's config, waits for all N players and the jammer, then lets rounds start:
in real time one tick every Delta; in lockstep a grant of `window` rounds ahead of the last
round recorded, so the clock is never on a round's critical path (player -> medium ->
player). It records every message into MCAP and, after the last round, tells everyone to
stop and returns the summary. What it decides is coordinator/node.py's, which returns it
as typed effects; this is the I/O that carries them out, in order, into the Recorder, the
History, the bus and the log (zenoh-python's example shape: a config, a session,
declarations, a loop).

The medium sends it each round once, with the exact bytes it got and sent; players send
their states in batches. What it recorded is also what a restarted player or jammer
rebuilds from (the history and last queryables). A process that leaves is reported and
waited for (or, with on_missing="stop", the run stops with a valid MCAP); when it is back,
the clock repeats its last tick, which makes everyone resend what may have been lost.
"""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from qnash import wire
from qnash.bus import open_bus
from qnash.config import Config, game_origin
from qnash.output import json_safe
from qnash.recording import SUMMARY
from qnash.stderr import say
from qnash.transport import Bus

from .history import History
from .node import (
    CoordinatorError,
    CoordinatorNode,
    Effect,
    Metadata,
    Phase,
    Publish,
    Record,
    RecordMany,
    Records,
    Remember,
    Say,
)
from .recorder import Recorder, RecorderError
from .summary import Summary

HISTORY_EVERY = 0.02  # s between two history answers, at the least (<= 50/s)
HEARTBEAT = 0.1  # s: the main loop wakes at least this often (the node's clock events)


@dataclass(frozen=True)
class CoordinatorOptions:
    """How a coordinator runs a run (rosbag2_py's style: one object, built by the CLI and
    the in-process run; `qnash up` passes the same as the coordinator's flags)."""

    mode: str = wire.Mode.lockstep
    run: str = "default"  # the run's name: its keys' prefix
    out: Path | None = None  # the MCAP; default runs/RUN.mcap
    listen: list[str] | None = None  # Zenoh endpoints (the coordinator as the router)
    connect: list[str] | None = None  # or a router's
    zenoh_config: Path | None = None
    wait_s: float = 60.0  # for the players and the jammer to come
    idle_s: float = 30.0  # without progress before it says whom the run waits on
    window: int = 256  # lockstep: rounds granted ahead of the last recorded
    on_missing: str = "wait"  # a process that leaves: "wait" for it, or "stop" the run
    repair_s: float = 15.0  # asking again for what the recording lacks, at the end
    summary_file: Path | None = None  # the summary written there too (atomically)


def run_coordinator(cfg: Config, rounds: int, options: CoordinatorOptions | None = None,
                    progress: Callable[[int], None] | None = None,
                    log: Callable[[str], None] | None = None,
                    bus: Bus | None = None) -> Summary:
    """The run's summary; `lost` in it (and a non-zero exit of the CLI) when the recording
    lacks anything after asking again. With options.summary_file, the summary is also
    written there: a channel no terminal, logger or library can redirect. On `bus` (an
    in-memory one, say) instead of a Zenoh session of its own when given."""
    o = options or CoordinatorOptions()
    mode, run, wait_s, summary_file = o.mode, o.run, o.wait_s, o.summary_file
    log = log or say
    out = o.out or Path("runs") / f"{run}.mcap"
    try:
        rec = Recorder(out, cfg, rounds, mode, run)
    except RecorderError as e:
        raise CoordinatorError(str(e)) from None
    try:
        with bus or open_bus(connect=o.connect, listen=o.listen, user_config=o.zenoh_config,
                             wait_s=wait_s) as b:
            node = CoordinatorNode(cfg, rounds, mode, run, o.on_missing, window=o.window,
                                   wait_s=wait_s, idle_s=o.idle_s, repair_s=o.repair_s)
            c = Loop(b, node, rec, log, rounds, cfg.Delta)
            try:
                res = c.run(progress)
                res["mcap"] = str(out)
                rec.metadata(SUMMARY, {"json": json.dumps(json_safe(res))})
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


def write_summary(path: Path, res: Summary) -> None:
    text = json.dumps(json_safe(res), allow_nan=False) + "\n"
    if str(path).startswith("/proc/self/fd/"):  # a file handed to us (qnash up's)
        path.write_text(text)
        return
    part = path.with_name(path.name + ".part")
    part.write_text(text)
    part.replace(path)  # whole or absent


class Carrier:
    """Carries a CoordinatorNode's effects out, in their order: into the Recorder, the
    History, the log and the bus (`publish`)."""

    def __init__(self, rec: Recorder, history: History, log: Callable[[str], None],
                 publish: Callable[[str, bytes], None]) -> None:
        self.rec, self.history, self.log, self.publish = rec, history, log, publish

    def __call__(self, fx: list[Effect]) -> None:
        rec = self.rec
        for e in fx:  # the commonest first (isinstance: cheaper than a match's patterns)
            if isinstance(e, RecordMany):
                rec.record_many(e.key, e.kind, e.datas, e.t_ns)
            elif isinstance(e, Records):
                rec.record_all(e.entries, e.t_ns)
            elif isinstance(e, Remember):
                for i, r in enumerate(e.rx, start=1):
                    self.history.add(i, e.k, r)
            elif isinstance(e, Record):
                rec.record(e.key, e.kind, e.data, e.t_ns)
            elif isinstance(e, Publish):
                self.publish(e.key, e.data)
            elif isinstance(e, Metadata):
                rec.metadata(e.name, e.data)
            elif isinstance(e, Say):
                self.log(e.line)
            else:
                raise TypeError(f"not an effect: {e!r}")


class Loop:
    """The coordinator's I/O: a CoordinatorNode on a bus, its effects carried out into the
    Recorder, the History (which this loop owns and serves) and the log. This thread alone
    calls the node; the liveliness callback, the heartbeat, the real-time ticker and the
    history server only enqueue for it (and wake it with a put on its own wake key)."""

    def __init__(self, bus: Bus, node: CoordinatorNode, rec: Recorder,
                 log: Callable[[str], None], rounds: int, Delta: float) -> None:
        self.bus, self.node, self.rounds, self.Delta = bus, node, rounds, Delta
        self.history = History(node.n, rounds)  # what the medium sent each player
        self._carry = Carrier(rec, self.history, log, self._put)
        run = node.run
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        # (role, here), from the liveliness callback
        self._presence: deque[tuple[str, bool]] = deque()
        # (k, t_ns), from the ticker, before each publish
        self._ticked: deque[tuple[int, int]] = deque()
        # (i, reply slot, done), from the history server
        self._asks: deque[tuple[int, list[int], threading.Event]] = deque()
        self.lateness: list[float] = []  # the ticker's
        bus.answer(wire.key(run, "config"), wire.run_info(node.cfg.text, rounds, node.mode,
                                                           game_origin(node.cfg)))
        # restarts ask what was recorded: the last round on this loop, a player's history
        # on a thread of its own (bounded: a ring drops a burst beyond 16)
        self.queries = bus.questions(wire.last_key(run), 256)
        self.history_queries = bus.questions(wire.history_key(run, "*"), 16, ring=True)
        self.history_keys = {wire.history_key(run, i): i for i in range(1, node.n + 1)}
        self.inbox = bus.subscribe(wire.key(run, "coordinator", "**"), 1 << 16)
        self.prefix_alive = wire.key(run, "alive", "")
        bus.present(wire.key(run, "alive", "**"), self._on_alive)
        self.ticks = [bus.publisher(k) for k in node.tick_keys]
        self.pubs = dict(zip(node.tick_keys, self.ticks))
        bus.token(wire.key(run, "alive", "coordinator"))

    # -- threads that only enqueue: the loop alone touches the node
    def _on_alive(self, key: str, here: bool) -> None:
        self._presence.append((key.split("/alive/", 1)[1], here))
        self._wake()

    def _wake(self) -> None:
        if not self._stop.is_set():  # a put racing the session's close fails it
            try:
                self.bus.put(self.node.wake_key, b"")
            except Exception:  # closing
                pass

    def _heartbeat(self) -> None:
        while not self._stop.wait(HEARTBEAT):
            self._wake()

    def _ticker(self) -> None:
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
            target = start + k * self.Delta
            while (now := time.perf_counter()) < target:
                time.sleep(target - now if target - now > spin else 0)
            # enqueued first: whatever tick k causes reaches the loop after it
            self._ticked.append((k, time.time_ns()))
            data = wire.tick(k)
            for pub in self.ticks:
                pub.put(data)
            self.lateness.append(time.perf_counter() - target)
            if self._stop.is_set():
                return

    def _serve_history(self) -> None:
        """Its own thread: what the medium sent player I, for a restarted or lagging player.
        The loop drains its inbox and says up to which round (so the answer covers every
        round the asker could have seen); the reading and packing happen here, from the
        index kept while recording, at most one answer at a time and HISTORY_EVERY s apart,
        from a bounded queue (a burst beyond it is dropped: the asker retries), so no one
        can stall the run by asking."""
        while not self._stop.is_set():
            q = self.history_queries.try_recv()
            if q is None:
                self._stop.wait(0.005)
                continue
            t0 = time.monotonic()
            i = self.history_keys.get(q.key)
            if i is None:
                continue
            slot: list[int] = []
            done = threading.Event()
            self._asks.append((i, slot, done))
            self._wake()
            if done.wait(1.0):
                C, state_k = slot
                q.reply(wire.history(C, state_k, self.history.rx(i, C)))
            self._stop.wait(max(0.0, HISTORY_EVERY - (time.monotonic() - t0)))

    # -- the loop
    def _put(self, key: str, data: bytes) -> None:
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = self.bus.publisher(key)
        pub.put(data)

    def _handle(self, msg: tuple[str, bytes]) -> None:
        self._take_ticks()
        if fx := self.node.on_message(msg[0], msg[1], time.monotonic()):
            self._carry(fx)

    def _take_ticks(self) -> None:
        """The ticker's ticks so far, to the node (before anything they may have caused)."""
        while self._ticked:
            self._carry(self.node.on_ticked(*self._ticked.popleft()))

    def _drain(self) -> None:
        """Take in everything that has arrived, so that an answer covers every round the
        asker could have seen."""
        while (m := self.inbox.try_recv()) is not None:
            self._handle(m)

    def _pump(self) -> None:
        """One step: a message, then questions, presence changes and the clock."""
        node = self.node
        self._handle(self.inbox.recv())
        if self._asks:
            self._drain()
            while self._asks:
                i, slot, done = self._asks.popleft()
                slot.extend(node.history_at(i))
                done.set()
        while (q := self.queries.try_recv()) is not None:
            self._drain()
            q.reply(node.last_answer())
        now = time.monotonic()
        while self._presence:
            self._carry(node.on_presence(*self._presence.popleft(), now))
        if fx := node.on_clock(now):  # mostly nothing: after every message
            self._carry(fx)

    def run(self, progress: Callable[[int], None] | None = None) -> Summary:
        node = self.node
        self._spawn(self._heartbeat)
        self._spawn(self._serve_history)
        ticker = None
        try:
            node.start(time.monotonic())
            t_prog = 0.0
            while node.phase is not Phase.DONE:
                self._pump()
                if node.phase is Phase.RUNNING and node.realtime and ticker is None:
                    # the ticker must get the GIL back from the recorder at once, not after
                    # the default 5 ms switch interval: that would be its lateness
                    sys.setswitchinterval(1e-4)
                    ticker = self._spawn(self._ticker)
                if node.phase is not Phase.RUNNING and ticker is not None and ticker.is_alive():
                    ticker.join()  # its last tick closes the last deadline
                    self._take_ticks()
                if progress and node.phase is Phase.RUNNING and time.monotonic() - t_prog > 0.2:
                    progress(node.closed + 1)
                    t_prog = time.monotonic()
            if ticker is not None:
                ticker.join()
            self._take_ticks()
            res, fx = node.result(self.lateness)
            self._carry(fx)
            return res
        except BaseException:
            # what the node did before it raised (its lines, its records) is done, as when
            # it wrote them itself; what it would have published is not
            try:
                self._carry(node.take())
            except RecorderError:
                pass  # already said
            raise
        finally:
            self._stop.set()
            for t in self._threads:
                t.join()  # no put may race the session's close
            self.history.close()

    def _spawn(self, target: Callable[[], None]) -> threading.Thread:
        self._threads.append(threading.Thread(target=target, daemon=True))
        self._threads[-1].start()
        return self._threads[-1]

    def stop_everyone(self, timeout: float = 5.0) -> None:
        """Tell every process to stop, and wait until they have left (or timeout)."""
        self._carry(self.node.stop())
        deadline = time.monotonic() + timeout
        present = set(self.node.present)
        while present - {"coordinator"} and time.monotonic() < deadline:
            time.sleep(0.01)
            while self._presence:
                role, here = self._presence.popleft()
                (present.add if here else present.discard)(role)
