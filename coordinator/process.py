"""The coordinator process: the clock and the recorder.

It serves the run's config, waits for all N players and the jammer, then lets rounds start:
in real time one tick every Delta; in lockstep a grant of `window` rounds ahead of the last
round the medium closed, so the clock is never on a round's critical path (player -> medium
-> player). It records every message into MCAP and, after the last round, tells everyone to
stop and returns the summary.
"""

from __future__ import annotations

import json
import queue
import sys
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

MSG, ALIVE = 0, 1


class CoordinatorError(RuntimeError):
    pass


def run_coordinator(cfg: Config, rounds: int, mode: str = "lockstep", run: str = "default",
                    listen=None, connect=None, zenoh_config=None, out: Path | None = None,
                    wait_s: float = 60.0, idle_s: float = 30.0, window: int = 256,
                    progress=None, log=None) -> dict:
    log = log or (lambda m: print(m, file=sys.stderr, flush=True))
    info = RunInfo(cfg, rounds, mode)
    out = out or Path("runs") / f"{run}.mcap"
    rec = Recorder(out, cfg, rounds, mode, run)
    try:
        return _run(cfg, rounds, mode, run, listen, connect, zenoh_config, out, wait_s, idle_s,
                    window, progress, log, info, rec)
    finally:
        rec.close()  # a valid MCAP with everything so far, also when the run fails


def _run(cfg, rounds, mode, run, listen, connect, zenoh_config, out, wait_s, idle_s, window,
         progress, log, info, rec) -> dict:
    n = cfg.n
    prefix = wire.key(run, "")
    with open_session(connect=connect, listen=listen, user_config=zenoh_config, wait_s=wait_s) as session:
        inbox: queue.SimpleQueue = queue.SimpleQueue()
        reply = info.reply()
        _config = session.declare_queryable(wire.key(run, "config"),
                                  lambda query: query.reply(wire.key(run, "config"), reply))
        _sub = session.declare_subscriber(wire.key(run, "**"), lambda s: inbox.put((MSG, s)))
        _alive = session.liveliness().declare_subscriber(wire.key(run, "alive", "**"),
                                                lambda s: inbox.put((ALIVE, s)), history=True)
        ticks = session.declare_publisher(wire.key(run, "tick"))
        _token = session.liveliness().declare_token(wire.key(run, "alive", "coordinator"))

        present: set[str] = set()
        finals: dict[int, dict] = {}
        decisions = np.full(rounds, -1, dtype=np.int8)
        closed = -1  # last round the medium closed

        def handle(kind, s) -> None:
            nonlocal closed
            topic = str(s.key_expr)
            if kind == ALIVE:
                role = topic[len(prefix) + len("alive/"):]
                (present.add if s.kind == zenoh.SampleKind.PUT else present.discard)(role)
                return
            part = topic[len(prefix):].split("/", 1)[0]
            data = s.payload.to_bytes()
            if part not in ("tick", "tx", "rx", "round", "state"):
                return
            try:
                if part == "state":
                    st = wire.decode_state(data)
                    if st["k"] == rounds - 1:
                        finals[st["id"]] = st
                elif part == "round":
                    k, code = wire.decode_round(data)
                    if 0 <= k < rounds:
                        decisions[k] = code
                        closed = max(closed, k)
                rec.record(topic, part, data)
            except wire.WireError as e:
                log(f"coordinator: dropped a bad message on {topic} ({e})")

        def drain(timeout: float) -> bool:
            try:
                handle(*inbox.get(timeout=max(timeout, 0.0)))
            except queue.Empty:
                return False
            while True:  # everything already queued, without blocking
                try:
                    handle(*inbox.get_nowait())
                except queue.Empty:
                    return True

        needed = {f"player/{i}" for i in range(1, n + 1)} | {"jammer"}
        t_wait, t_said = time.monotonic(), 0.0
        while not needed <= present:
            drain(0.5)
            now = time.monotonic()
            if now - t_said >= 2.0:
                missing = sorted(needed - present, key=_role_order)
                log(f"coordinator: run {run!r} waiting for {', '.join(missing)}")
                t_said = now
            if now - t_wait > wait_s:
                raise CoordinatorError(f"gave up after {wait_s:g} s; missing: "
                                       f"{', '.join(sorted(needed - present, key=_role_order))}")
        log(f"coordinator: run {run!r}: all {n} players and the jammer are here; "
            f"{rounds} rounds, {mode}")

        t0 = time.perf_counter()
        lateness = []
        last_seen = time.monotonic()
        if mode == "realtime":
            start = time.perf_counter() + 0.05
            for k in range(rounds + 1):  # tick `rounds` closes the last round's deadline
                target = start + k * cfg.Delta
                while (now := time.perf_counter()) < target:
                    drain(target - now)
                ticks.put(wire.tick(k))
                lateness.append(time.perf_counter() - target)
                if progress and k % 500 == 0:
                    progress(min(k, rounds))
        else:
            granted = min(rounds - 1, window - 1)
            ticks.put(wire.tick(granted))
        while closed < rounds - 1 or len(finals) < n:
            if drain(1.0):
                last_seen = time.monotonic()
            elif time.monotonic() - last_seen > idle_s:
                raise CoordinatorError(f"no progress for {idle_s:g} s after round {closed}; "
                                       f"present: {', '.join(sorted(present, key=_role_order))}")
            if mode != "realtime" and granted < rounds - 1 and closed + window // 2 >= granted:
                granted = min(rounds - 1, closed + window)
                ticks.put(wire.tick(granted))
            if progress:
                progress(closed + 1)
        wall = time.perf_counter() - t0
        ticks.put(wire.tick(wire.STOP))
        drain(0.05)

        ids = sorted(finals)
        theta = {finals[i]["theta"] for i in ids}
        if len(theta) != 1:
            raise CoordinatorError(f"theta is not synchronised across players: {sorted(theta)}")
        res = summary(cfg, rounds, [finals[i]["x"] for i in ids], theta.pop(),
                      finals[ids[0]]["successes"], [finals[i]["max_abs_q_x"] for i in ids],
                      [finals[i]["max_abs_q_y"] for i in ids], [finals[i]["saturations"] for i in ids],
                      wall)
        res["mode"] = mode
        res["decisions"] = {name: int((decisions == code).sum()) for code, name in wire.DECISIONS.items()}
        res["messages"] = dict(rec.counts)
        if mode == "realtime":
            lat = np.array(lateness) * 1e3
            res["tick_lateness_ms"] = {"p50": float(np.percentile(lat, 50)),
                                       "p99": float(np.percentile(lat, 99)), "max": float(lat.max())}
            res["late_rounds"] = res["decisions"]["incomplete"]
        res["mcap"] = str(out)
        rec.metadata("qnash.summary", {"json": json.dumps(res)})
        return res


def _role_order(role: str):
    kind, _, i = role.partition("/")
    return (kind != "player", int(i) if i.isdigit() else 0, kind)
