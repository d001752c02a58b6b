"""`qnash export FILE.mcap --foxglove OUT.mcap`: a recording as Foxglove shows it.

The recording keeps the wire's exact msgpack bytes (what `replay --verify` checks), which
Foxglove cannot decode. The export is the same run with every channel as `json` (a JSON
Schema each, declaring its draft), on the same topics, plus two channels of its own:

  qnash/RUN/dos          per round k: {"k", "t", "dos": 1 if jammed else 0, "decision"}
  qnash/RUN/convergence  per k, once every player's state is in: the paper's x(k) (x(0) =
                         x0 at t = 0), x*, ||x(k) - x*||, theta(k), their log10 (Foxglove's
                         plots have no log axis) and the range of the integers delivered so far

Log time: lockstep recordings (and `simulate --out`) get t = k Delta, the paper's time axis
(round k's messages at k Delta, the state after round k, x(k+1), at (k+1) Delta); real-time
ones keep the recorder's wall clock. Which it is, is the metadata record qnash.foxglove.
configs/foxglove-layout.json lays the channels out as the paper's figures.
"""

from __future__ import annotations

import heapq
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO, cast

from qnash import wire
from qnash.config import Config
from qnash.coordinator.mcapwriter import McapWriter
from qnash.coordinator.summary import error
from qnash.outfile import whole_file
from qnash.recording import DRAFT

from .trace import Msg, Trace, TraceError

FOXGLOVE = "qnash.foxglove"  # metadata: how the export's time axis was made
WINDOW = 8192  # rounds: messages are written in log-time order within this reach

_INT, _NUM = {"type": "integer"}, {"type": "number"}
_INTS, _NUMS = {"type": "array", "items": _INT}, {"type": "array", "items": _NUM}


def _object(title: str, **props: dict[str, Any]) -> dict[str, Any]:
    return {"$schema": DRAFT, "title": title, "type": "object", "properties": props,
            "required": list(props), "additionalProperties": False}


_STATE = {name: _INT for name in wire.STATE_FIELDS} | {"x": _NUM, "theta": _NUM, "t": _NUM}
SCHEMAS = {
    "tick": _object("tick: rounds up to k may start (k = -1: stop)", k=_INT),
    "tx": _object("tx: player id's integers of round k; Q[id-1] is Q_id (for x_id), Q[j-1] is "
                  "Q_id,j (for y_id,j); Q_x = Q[id-1]", id=_INT, k=_INT, t=_NUM, Q=_INTS,
                  Q_x=_INT),
    "rx": _object("rx: what the medium delivered to a player in round k (nothing under DoS)",
                  k=_INT, t=_NUM, delivered={"type": "boolean"},
                  **{"from": {"type": "array", "items": _object("a neighbour's integers",
                                                                 id=_INT, Q=_INTS)}}),
    "round": _object("round k: the medium's decision (0 delivered, 1 jammed, 2 incomplete)",
                     k=_INT, t=_NUM, decision={"enum": [0, 1, 2]},
                     name={"enum": list(wire.DECISIONS.values())}),
    "state": _object("player state after round k: x(k+1), from t = (k + 1) Delta on",
                     # the recorded record's keys, in its order
                     **{f: _STATE[f] for f in ("id", "k", "t", *wire.STATE_FIELDS[2:])}),
    "drops": _object("messages a process dropped", drops={"type": "array", "items": _object(
        "a key's drops", key={"type": "string"}, reason={"type": "string"}, count=_INT)}),
    "dos": _object("round k jammed by the DoS schedule (1) or not (0)", k=_INT, t=_NUM,
                   dos={"enum": [0, 1]}, decision={"enum": [0, 1, 2]}),
    "convergence": _object(
        "x(k) of every player (x(0) = x0), x*, ||x(k) - x*||, theta(k), and the range of the "
        "integers delivered up to round k - 1 (0, 0 before any)", k=_INT, t=_NUM, x=_NUMS,
        x_star=_NUMS, error=_NUM, log10_error=_NUM, theta=_NUM, log10_theta=_NUM,
        q_x_min=_INT, q_x_max=_INT, q_y_min=_INT, q_y_max=_INT),
}


def _log10(v: float) -> float:
    return math.log10(v) if v > 0 else -300.0


class Convergence:
    """The convergence channel's rows: x(k) once every player's state after round k - 1 is
    in, with x*, ||x(k) - x*||, theta(k), their log10, and the range of the integers
    delivered so far (each state carries its player's range since round 0)."""

    def __init__(self, cfg: Config, keep: int | None = None):
        """keep: at most this many rounds waiting for states (a live view that joined
        mid-batch never gets some); None: all (a recording has every state)."""
        self.cfg, self.n, self.Delta, self.keep = cfg, cfg.n, cfg.Delta, keep
        self.x_star = [float(v) for v in cfg.game.x_star]
        self.pending: dict[int, dict[int, dict[str, Any]]] = {}
        self.qr = [0, 0, 0, 0]  # q_x_min, q_x_max, q_y_min, q_y_max over all players

    def initial(self) -> dict[str, Any]:
        """x(0) = x0 and theta(0) = theta0, before anything moved."""
        return self.row(0, [float(v) for v in self.cfg.game.x0], self.cfg.algo.theta0)

    def add(self, st: dict[str, Any]) -> dict[str, Any] | None:
        """The row of x(k + 1) if st (the state after round k) completes it, else None;
        ValueError if it is not finite."""
        by = self.pending.setdefault(st["k"], {})
        by[st["id"]] = st
        if len(by) < self.n:
            if self.keep is not None and len(self.pending) > self.keep:
                del self.pending[min(self.pending)]
            return None
        del self.pending[st["k"]]
        for s in by.values():
            if s["q_x_min"] <= s["q_x_max"]:  # min > max: nothing delivered yet
                self.qr[0], self.qr[1] = min(self.qr[0], s["q_x_min"]), max(self.qr[1], s["q_x_max"])
            if s["q_y_min"] <= s["q_y_max"]:
                self.qr[2], self.qr[3] = min(self.qr[2], s["q_y_min"]), max(self.qr[3], s["q_y_max"])
        return self.row(st["k"] + 1, [by[i]["x"] for i in range(1, self.n + 1)], by[1]["theta"])

    def row(self, k: int, x: list[float], theta: float) -> dict[str, Any]:
        e = error(x, self.x_star)  # the summary's ||x - x*||, the same bits
        if not (math.isfinite(e) and math.isfinite(theta)):
            raise ValueError(f"x({k}) or theta({k}) is not finite")
        q = self.qr
        return {"k": k, "t": k * self.Delta, "x": x, "x_star": self.x_star, "error": e,
                "log10_error": _log10(e), "theta": theta, "log10_theta": _log10(theta),
                "q_x_min": q[0], "q_x_max": q[1], "q_y_min": q[2], "q_y_max": q[3]}


def dos_row(k: int, code: int, Delta: float) -> dict[str, Any]:
    return {"k": k, "t": k * Delta, "dos": int(code == wire.JAMMED), "decision": code}


def round_row(k: int, code: int, Delta: float) -> dict[str, Any]:
    return {"k": k, "t": k * Delta, "decision": code, "name": wire.DECISIONS[code]}


def tx_row(i: int, k: int, q: list[int], Delta: float) -> dict[str, Any]:
    return {"id": i, "k": k, "t": k * Delta, "Q": q, "Q_x": q[i - 1]}


class _Out:
    """The export's writer: channels made on first use, messages in log-time order within
    WINDOW rounds (the recorder writes states some rounds after their round)."""

    def __init__(self, f: BinaryIO, reach_ns: int) -> None:
        self.w = McapWriter(f, profile="", library="qnash export")
        self.w.start()
        self.schema: dict[str, int] = {}
        self.channels: dict[str, int] = {}
        self.heap: list[tuple[int, int, int, bytes]] = []
        self.reach, self.top, self.seq, self.written = reach_ns, 0, 0, 0

    def add(self, topic: str, kind: str, t_ns: int, obj: dict[str, Any] | bytes) -> None:
        ch = self.channels.get(topic)
        if ch is None:
            sid = self.schema.get(kind)
            if sid is None:
                sid = self.schema[kind] = self.w.register_schema(
                    f"qnash.{kind}", "jsonschema", json.dumps(SCHEMAS[kind]).encode())
            ch = self.channels[topic] = self.w.register_channel(topic, "json", sid)
        data = obj if isinstance(obj, bytes) else json.dumps(obj, allow_nan=False).encode()
        self.seq += 1
        heapq.heappush(self.heap, (t_ns, self.seq, ch, data))
        self.top = max(self.top, t_ns)
        while self.heap and self.heap[0][0] < self.top - self.reach:
            self._write(*heapq.heappop(self.heap))

    def _write(self, t: int, seq: int, ch: int, data: bytes) -> None:
        self.w.add_message(ch, t, data, seq)
        self.written += 1

    def finish(self) -> None:
        while self.heap:
            self._write(*heapq.heappop(self.heap))
        self.w.finish()


def not_an_export(trace: Trace) -> None:
    """TraceError if trace is an export (its channels are json, not the wire's bytes)."""
    m = trace.metadata.get(FOXGLOVE)
    if m is not None:
        raise TraceError(f"{trace.path}: a Foxglove view (qnash export) of "
                         f"{m.get('source', 'a recording')}, not a recording: use that")


def export(trace: Trace, out: Path, progress: Callable[[int], None] | None = None,
           force: bool = True) -> dict[str, Any]:
    """Write the Foxglove view of `trace` into `out`: {"messages", "channels", "time", ...};
    without force, not over an `out` that another writer finished meanwhile."""
    not_an_export(trace)
    trace.check()
    cfg, rounds, run = trace.config, trace.rounds, trace.run
    n, R, Delta, width = cfg.n, cfg.algo.R, cfg.Delta, cfg.width
    lockstep = trace.mode == wire.Mode.lockstep

    def at(k: int) -> int:  # ns of the paper's t_k = k Delta
        return round(k * Delta * 1e9)

    conv = Convergence(cfg)
    conv_key, dos_key = wire.key(run, "convergence"), wire.key(run, "dos")

    last_ns = 0  # the time of the latest message before this one (for drops and the stop)
    done = told = skipped = 0
    with whole_file(out, force) as f:  # an error or Ctrl-C midway leaves no half export
        o = _Out(f, at(WINDOW) if lockstep else WINDOW * 10**9)
        for name, meta in sorted(trace.metadata.items()):
            o.w.add_metadata(name, meta)
        o.w.add_metadata(FOXGLOVE, {
            "source": trace.path.name, "mode": trace.mode, "Delta": repr(Delta),
            "log_time": "k*Delta" if lockstep else "recorded wall clock",
            "state_t": "(k+1)*Delta", "convergence_t": "k*Delta"})
        first = True
        for m in trace.messages():
            try:
                k, obj, st = _convert(m, n, R, Delta, width)
            except _Foreign:
                skipped += 1
                continue
            except (wire.WireError, ValueError, KeyError, TypeError) as e:
                raise TraceError(f"{trace.path}: {m.topic} message #{m.sequence} is malformed "
                                 f"({e}); `qnash replay --verify` says more") from None
            if not lockstep:
                t_ns = m.log_time
            elif k is None or k < 0:
                t_ns = last_ns if k is None else at(rounds)  # drops, or the stop tick
            else:
                t_ns = at(k + 1) if m.kind == "state" else at(k)
            last_ns = max(last_ns, t_ns)
            o.add(m.topic, m.kind, t_ns, obj)
            if first:
                first = False
                o.add(conv_key, "convergence", 0 if lockstep else m.log_time, conv.initial())
            if m.kind == "round":
                row_of = cast("dict[str, Any]", obj)  # a round's is round_row's dict (_convert)
                o.add(dos_key, "dos", t_ns, dos_row(row_of["k"], row_of["decision"], Delta))
                done = max(done, row_of["k"] + 1)
                if progress is not None and done - told >= 2000:
                    progress(done)
                    told = done
            elif m.kind == "state":
                try:
                    row = conv.add(cast("dict[str, Any]", st))  # a state's, parsed (_convert)
                except ValueError as e:
                    raise TraceError(f"{trace.path}: {e}") from None
                if row is not None:
                    o.add(conv_key, "convergence", t_ns, row)
        o.finish()
    return {"file": str(out), "source": str(trace.path), "messages": o.written,
            "channels": len(o.channels), "mode": trace.mode, "skipped": skipped,
            "log_time": "k*Delta" if lockstep else "recorded wall clock"}


def _convert(m: Msg, n: int, R: int, Delta: float, width: int
             ) -> tuple[int | None, dict[str, Any] | bytes, dict[str, Any] | None]:
    """(round k or None, the message as a JSON object; a recorded state as its JSON bytes,
    and a state, parsed); width: integers in a message (N, or N + 1 in the separate
    reading)."""
    if m.kind == "tx":
        i, k, q = wire.decode_tx(m.data, n, R, width)
        return k, tx_row(i, k, q, Delta), None
    if m.kind == "rx":
        k, b = wire.decode_rx(m.data, n, R, width)
        return k, {"k": k, "t": k * Delta, "delivered": b is not None,
                   "from": [{"id": int(l), "Q": list(q)} for l, q in (b or [])]}, None
    if m.kind == "round":
        k, code = wire.decode_round(m.data)
        return k, round_row(k, code, Delta), None
    if m.kind == "tick":
        k = wire.decode_tick(m.data)
        return k, {"k": k}, None
    if m.kind == "state":
        st = wire.decode_state_record(m.data)
        if "t" in st:  # as recorded
            return st["k"], m.data, st
        # recorded before states had t: as the recorder writes them now
        return st["k"], wire.state_record(cast(wire.State, {f: st[f] for f in wire.STATE_FIELDS}),
                                          Delta), st
    if m.kind == "drops":
        return None, {"drops": [{"key": a, "reason": b, "count": c}
                                for a, b, c in wire.decode_drops(m.data)]}, None
    raise _Foreign()


class _Foreign(Exception):
    """A channel that is not a qnash message kind: not exported (counted as skipped)."""
