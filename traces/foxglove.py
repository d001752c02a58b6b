"""`qnash monitor --foxglove`: a running (or replayed) run, live, in Foxglove.

Served over Foxglove's WebSocket protocol by the foxglove-sdk server, on the channels of
`qnash export --foxglove` (the same topics, JSON Schemas and objects, so one layout,
configs/foxglove-layout.json, shows both): each player's state as the recorder writes it
(x_i, theta, successes, max |Q|, Q ranges, saturations, t), its tx integers decoded, the
medium's decision per round with the dos channel, and convergence (x(k), x*, ||x(k) - x*||,
theta(k)). Time stamps: t = k Delta in lockstep (the paper's time axis: a lockstep run moves
along it as fast as it computes), the wall clock in real time; each channel's metadata
("log_time") and the line `monitor` prints say which.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, NoReturn, Self

import foxglove
import zenoh

from qnash import wire
from qnash.stderr import say
from qnash.wire import BATCH

from .export import SCHEMAS, Convergence, dos_row, round_row, tx_row
from .monitor import View, Watch

HOST = "127.0.0.1"  # loopback only: the bus's data is not for the network at large
EARLY = 200_000  # messages kept while the config is on its way (then the oldest go)


class OncePerClient(logging.Handler):
    """The SDK's log, a line per client and kind of message at most every `every` s, then
    how many more there were: two clients sending garbage made 150,880 stderr lines in 40 s
    ("Invalid message from 127.0.0.1:PORT: ..."), slow ones 3,825 "Error sending message"."""

    _ADDR = re.compile(r"\d+\.\d+\.\d+\.\d+:\d+|\[[0-9a-f:]+\]:\d+")
    _DETAIL = re.compile(r":.*$")  # what follows the first colon after the address varies

    def __init__(self, write: Callable[[str], None], every: float = 10.0,
                 clock: Callable[[], float] = time.monotonic, most: int = 1000) -> None:
        super().__init__(logging.WARNING)
        self.write, self.every, self.clock, self.most = write, every, clock, most
        self.said: dict[tuple[str, str], list[float]] = {}  # kind -> [when said, not said]

    def kind(self, msg: str) -> tuple[str, str]:
        m = self._ADDR.search(msg)
        who = m.group(0) if m else ""
        head = msg[:m.end()] if m else msg
        return who, self._DETAIL.sub("", head.replace(who, "")) if m else msg[:60]

    def emit(self, record: logging.LogRecord) -> None:
        msg = " ".join(record.getMessage().split())
        k, now = self.kind(msg), self.clock()
        seen = self.said.get(k)
        if seen is not None and now - seen[0] < self.every:
            seen[1] += 1
            return
        more = f" ({int(seen[1])} more like it in {now - seen[0]:.0f} s)" if seen and seen[1] else ""
        if seen is None and len(self.said) >= self.most:  # bounded: the oldest kinds go
            del self.said[next(iter(self.said))]
        self.said[k] = [now, 0]
        self.write(f"qnash monitor: foxglove: {msg[:300]}{more}")


def quiet_sdk_log(write: Callable[[str], None] = say
                  ) -> OncePerClient:
    """The SDK's loggers ('foxglove.*') through OncePerClient, warnings and errors only."""
    log = logging.getLogger("foxglove")
    for h in [h for h in log.handlers if isinstance(h, OncePerClient)]:
        log.removeHandler(h)
    handler = OncePerClient(write)
    log.addHandler(handler)
    log.setLevel(logging.WARNING)
    log.propagate = False  # not also through the root logger's (or logging's last resort)
    return handler


class ServeError(RuntimeError):
    """The server cannot start (the port is taken): one line."""


class Live:
    """The Foxglove server and the bus subscriptions that feed it (next to a Watch, which
    asks for the config and follows who is on the bus)."""

    def __init__(self, session: zenoh.Session, view: View, port: int,
                 say: Callable[[str], None] = lambda line: None) -> None:
        self.view, self.say = view, say
        self._lock = threading.RLock()  # the backlog's handlers run inside _ready
        quiet_sdk_log()
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name=f"qnash {view.run}", host=HOST, port=port,
                                                context=self.ctx)
        except Exception as e:  # noqa: BLE001 (the SDK raises its own error types)
            raise ServeError(f"--port {port}: cannot serve Foxglove there ({e})") from None
        self.port = self.server.port
        self.watch = Watch(session, view)
        self._channels: dict[str, foxglove.Channel] = {}
        self._conv: Convergence | None = None
        self.log_time = ""
        self.published = 0
        # what came before the config (x*, Delta, the mode): served once it is here
        self._early: deque[tuple[Callable[[str, bytes], None], str, bytes]] = deque(maxlen=EARLY)
        run = view.run

        def guard(fn: Callable[[str, bytes], None]) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                try:
                    fn(str(sample.key_expr), sample.payload.to_bytes())
                except (wire.WireError, ValueError, KeyError, TypeError):
                    pass  # the coordinator counts bad messages; a viewer shows what it can
            return cb

        self._subs = [
            session.declare_subscriber(wire.key(run, "**", "round"), guard(self._on_round)),
            session.declare_subscriber(wire.key(run, "**", "state", "*"), guard(self._on_state)),
            session.declare_subscriber(wire.key(run, "medium", "tx", "*"), guard(self._on_tx)),
        ]

    # -- bus callbacks (zenoh threads)
    def _ready(self, handler: Callable[[str, bytes], None], topic: str, data: bytes) -> bool:
        cfg = self.view.cfg
        if cfg is None:
            self._early.append((handler, topic, data))
            return False
        if self._conv is None:
            lockstep = self.view.mode == wire.Mode.lockstep
            self.log_time = "k*Delta" if lockstep else "wall clock"
            self._conv = Convergence(cfg, keep=4 * BATCH)
            self.say(f"run {self.view.run!r} is {self.view.mode}: time stamps are "
                     + ("t = k*Delta (the paper's time axis)" if lockstep else
                        "the wall clock (real time)"))
            self._publish(wire.key(self.view.run, "convergence"), "convergence", 0,
                          self._conv.initial())
            while self._early:
                fn, t, d = self._early.popleft()
                try:
                    fn(t, d)
                except (wire.WireError, ValueError, KeyError, TypeError):
                    pass
        return True

    def _t(self, k: int) -> int:
        if self.log_time == "k*Delta":
            assert self.view.cfg is not None  # the log time is set once the config is here
            return round(k * self.view.cfg.Delta * 1e9)
        return time.time_ns()

    def _publish(self, topic: str, kind: str, t_ns: int, obj: dict[str, Any] | bytes) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            schema = foxglove.Schema(name=f"qnash.{kind}", encoding="jsonschema",
                                     data=json.dumps(SCHEMAS[kind]).encode())
            ch = self._channels[topic] = foxglove.Channel(
                topic, schema=schema, message_encoding="json", context=self.ctx,
                metadata={"log_time": self.log_time})
        ch.log(obj if isinstance(obj, bytes) else json.dumps(obj).encode(), log_time=t_ns)
        self.published += 1

    def _on_round(self, topic: str, data: bytes) -> None:
        # the medium's bundle (count > 1: a lockstep stretch of DoS, closed at once), or a
        # replayed [k, decision]
        k, code, count = wire.round_span(data)
        with self._lock:
            if not self._ready(self._on_round, topic, data):
                return
            assert self.view.cfg is not None  # _ready: the config is here
            Delta = self.view.cfg.Delta
            for j in range(k, k + count):
                t = self._t(j)
                self._publish(wire.round_key(self.view.run), "round", t, round_row(j, code, Delta))
                self._publish(wire.key(self.view.run, "dos"), "dos", t, dos_row(j, code, Delta))

    def _on_state(self, topic: str, data: bytes) -> None:
        with self._lock:
            if not self._ready(self._on_state, topic, data):
                return
            assert self._conv is not None and self.view.cfg is not None
            Delta = self.view.cfg.Delta
            for st in wire.decode_states(data):  # a player's batch, or one state (a replay)
                t = self._t(st["k"] + 1)  # x(k+1) holds from (k + 1) Delta on
                self._publish(topic, "state", t, wire.state_record(st, Delta))
                try:
                    row = self._conv.add(dict(st))
                except ValueError:
                    continue  # diverged: the player stops the run and says so
                if row is not None:
                    self._publish(wire.key(self.view.run, "convergence"), "convergence", t, row)

    def _on_tx(self, topic: str, data: bytes) -> None:
        with self._lock:
            if not self._ready(self._on_tx, topic, data):
                return
            cfg = self.view.cfg
            assert cfg is not None  # _ready: the config is here
            i, k, q = wire.decode_tx(data, cfg.n, cfg.algo.R, cfg.width)
            self._publish(topic, "tx", self._t(k), tx_row(i, k, q, cfg.Delta))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh's stub
        self.watch.close()
        self.server.stop()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def serve(self, ready: Callable[[], None] | None = None) -> NoReturn:
        """Until Ctrl-C (or SIGTERM), which it raises: the run may be replayed again, and a
        Foxglove window keeps what it got. `ready` (the "Ctrl-C stops" line) is called where
        a Ctrl-C is already this loop's to take."""
        if ready is not None:
            ready()
        while True:  # a KeyboardInterrupt goes on up: the command exits 130, every time
            time.sleep(0.25)
