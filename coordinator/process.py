"""The coordinator process: the clock and the recorder.

It serves the run's config, waits for all N players and the jammer, then lets rounds start:
in real time one tick every Delta; in lockstep a grant of `window` rounds ahead of the last
round the medium closed, so the clock is never on a round's critical path (player -> medium
-> player). It records every message into MCAP and, after the last round, tells everyone to
stop and returns the summary.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from qnash import wire
from qnash.bus import open_session
from qnash.config import Config
from qnash.runinfo import RunInfo

from .recorder import Recorder
from .summary import summary


class CoordinatorError(RuntimeError):
    pass


def run_coordinator(cfg: Config, rounds: int, mode: str = "lockstep", run: str = "default",
                    listen=None, connect=None, zenoh_config=None, out: Path | None = None,
                    wait_s: float = 60.0, idle_s: float = 30.0, window: int = 256,
                    progress=None, log=None) -> dict:
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    out = out or Path("runs") / f"{run}.mcap"
    rec = Recorder(out, cfg, rounds, mode, run)
    try:
        with open_session(connect=connect, listen=listen, user_config=zenoh_config,
                          wait_s=wait_s) as session:
            c = _Coordinator(session, cfg, rounds, mode, run, rec, log)
            res = c.run(wait_s, idle_s, window, progress)
            res["mcap"] = str(out)
            rec.metadata("qnash.summary", {"json": json.dumps(res)})
            rec.close()  # complete before anyone is told to stop
            c.stop_everyone()
        return res
    finally:
        rec.close()  # a valid MCAP with everything so far, also when the run fails


class _Coordinator:
    def __init__(self, session: zenoh.Session, cfg: Config, rounds: int, mode: str, run: str,
                 rec: Recorder, log):
        self.s, self.cfg, self.rounds, self.mode, self.run_name = session, cfg, rounds, mode, run
        self.rec, self.log, self.n = rec, log, cfg.n
        reply = RunInfo(cfg, rounds, mode).reply()
        self._config = session.declare_queryable(
            wire.key(run, "config"), lambda q: q.reply(wire.key(run, "config"), reply))
        self.inbox = session.declare_subscriber(wire.key(run, "**"), zenoh.handlers.FifoChannel(1 << 16))
        self.present: set[str] = set()
        self._alive = session.liveliness().declare_subscriber(
            wire.key(run, "alive", "**"), self._on_alive, history=True)
        self.ticks = [session.declare_publisher(k) for k in wire.tick_keys(run, self.n)]
        self._wake_key = wire.key(run, "coordinator", "wake")
        self._token = session.liveliness().declare_token(wire.key(run, "alive", "coordinator"))
        self.finals: dict[int, dict] = {}
        self.decisions = np.full(rounds, -1, dtype=np.int8)
        self.closed = -1  # the last round the medium closed
        self.lateness: list[float] = []
        self._stop = threading.Event()

    # -- threads that only publish: they wake the main loop, which alone touches the state
    def _on_alive(self, s):
        role = str(s.key_expr).split("/alive/", 1)[1]
        (self.present.add if s.kind == zenoh.SampleKind.PUT else self.present.discard)(role)
        self.s.put(self._wake_key, b"")

    def _heartbeat(self):
        while not self._stop.wait(0.5):
            self.s.put(self._wake_key, b"")

    def _ticker(self):
        """Real time: tick k at start + k*Delta; tick `rounds` closes the last deadline."""
        start = time.perf_counter() + 0.05
        for k in range(self.rounds + 1):
            target = start + k * self.cfg.Delta
            while (now := time.perf_counter()) < target:
                time.sleep(min(target - now, 0.002) if target - now > 0.0005 else 0)
            self.tick(k)
            self.lateness.append(time.perf_counter() - target)
            if self._stop.is_set():
                return

    def tick(self, k: int) -> None:
        data = wire.tick(k)
        for pub in self.ticks:
            pub.put(data)

    # -- the main loop
    def _handle(self, s) -> None:
        topic = str(s.key_expr)
        kind = wire.kind_of(topic)
        if not kind:
            return
        data = s.payload.to_bytes()
        try:
            if kind == "state":
                st = wire.decode_state(data)
                if st["k"] == self.rounds - 1:
                    self.finals[st["id"]] = st
            elif kind == "round":
                k, code = wire.decode_round(data)
                if 0 <= k < self.rounds:
                    self.decisions[k] = code
                    self.closed = max(self.closed, k)
            self.rec.record(topic, kind, data)
        except wire.WireError as e:
            self.log(f"coordinator: dropped a bad message on {topic} ({e})")

    def _missing(self) -> list[str]:
        needed = [f"player/{i}" for i in range(1, self.n + 1)] + ["jammer"]
        return [r for r in needed if r not in self.present]

    def run(self, wait_s: float, idle_s: float, window: int, progress) -> dict:
        hb = threading.Thread(target=self._heartbeat, daemon=True)
        hb.start()
        try:
            return self._run(wait_s, idle_s, window, progress)
        finally:
            self._stop.set()

    def _run(self, wait_s, idle_s, window, progress) -> dict:
        t_wait, t_said = time.monotonic(), 0.0
        while missing := self._missing():
            self._handle(self.inbox.recv())
            now = time.monotonic()
            if now - t_said >= 2.0:
                self.log(f"coordinator: run {self.run_name!r} waiting for {', '.join(missing)}")
                t_said = now
            if now - t_wait > wait_s:
                raise CoordinatorError(f"gave up after {wait_s:g} s; missing: {', '.join(missing)}")
        self.log(f"coordinator: run {self.run_name!r}: all {self.n} players and the jammer are "
                 f"here; {self.rounds} rounds, {self.mode}")

        t0 = time.perf_counter()
        realtime = self.mode == "realtime"
        if realtime:
            ticker = threading.Thread(target=self._ticker, daemon=True)
            ticker.start()
        else:
            granted = min(self.rounds - 1, window - 1)
            self.tick(granted)
        last, last_t, t_prog = self.closed, time.monotonic(), 0.0
        while self.closed < self.rounds - 1 or len(self.finals) < self.n:
            self._handle(self.inbox.recv())
            if not realtime and granted < self.rounds - 1 and self.closed + window // 2 >= granted:
                granted = min(self.rounds - 1, self.closed + window)
                self.tick(granted)
            now = time.monotonic()
            if self.closed != last:
                last, last_t = self.closed, now
            elif now - last_t > idle_s:
                raise CoordinatorError(
                    f"no progress for {idle_s:g} s after round {self.closed}; missing: "
                    f"{', '.join(self._missing()) or 'nobody'}")
            if progress and now - t_prog > 0.2:
                progress(self.closed + 1)
                t_prog = now
        wall = time.perf_counter() - t0
        if realtime:
            ticker.join()
        return self._summary(wall)

    def stop_everyone(self, timeout: float = 5.0) -> None:
        """Tell every process to stop, and wait until they have left (or timeout)."""
        self.tick(wire.STOP)
        deadline = time.monotonic() + timeout
        while self.present - {"coordinator"} and time.monotonic() < deadline:
            time.sleep(0.01)

    def _summary(self, wall: float) -> dict:
        f = [self.finals[i] for i in sorted(self.finals)]
        theta = {st["theta"] for st in f}
        if len(theta) != 1:
            raise CoordinatorError(f"theta is not synchronised across players: {sorted(theta)}")
        res = summary(self.cfg, self.rounds, [st["x"] for st in f], theta.pop(),
                      f[0]["successes"], [st["max_abs_q_x"] for st in f],
                      [st["max_abs_q_y"] for st in f], [st["saturations"] for st in f], wall)
        res["mode"] = self.mode
        res["decisions"] = {name: int((self.decisions == code).sum())
                            for code, name in wire.DECISIONS.items()}
        res["messages"] = dict(self.rec.counts)
        if self.mode == "realtime":
            lat = np.array(self.lateness) * 1e3
            res["tick_lateness_ms"] = {"p50": float(np.percentile(lat, 50)),
                                       "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
            res["late_rounds"] = res["decisions"]["incomplete"]
        return res
