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
import re
from collections.abc import Callable
from itertools import chain
from pathlib import Path
from typing import Any, BinaryIO, cast

import numpy as np
from numpy.typing import NDArray

from qnash import wire
from qnash.config import Config
from qnash.coordinator.mcapwriter import McapWriter
from qnash.coordinator.summary import error
from qnash.outfile import whole_file
from qnash.recording import DRAFT, FOXGLOVE

from .records import TraceError
from .trace import Msg, Trace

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
        ch = self.channel(topic, kind)
        data = obj if isinstance(obj, bytes) else json.dumps(obj, allow_nan=False).encode()
        self.seq += 1
        heapq.heappush(self.heap, (t_ns, self.seq, ch, data))
        self.top = max(self.top, t_ns)
        while self.heap and self.heap[0][0] < self.top - self.reach:
            self._write(*heapq.heappop(self.heap))

    def _write(self, t: int, seq: int, ch: int, data: bytes) -> None:
        self.w.add_message(ch, t, data, seq)
        self.written += 1

    def channel(self, topic: str, kind: str) -> int:
        """The channel of topic, made (and its kind's schema) on first use."""
        ch = self.channels.get(topic)
        if ch is None:
            sid = self.schema.get(kind)
            if sid is None:
                sid = self.schema[kind] = self.w.register_schema(
                    f"qnash.{kind}", "jsonschema", json.dumps(SCHEMAS[kind]).encode())
            ch = self.channels[topic] = self.w.register_channel(topic, "json", sid)
        return ch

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
           force: bool = True, whole: bool = True) -> dict[str, Any]:
    """Write the Foxglove view of `trace` into `out`: {"messages", "channels", "time", ...};
    without force, not over an `out` that another writer finished meanwhile. whole: a
    finished lockstep recording made a part at a time in arrays (_Whole), the same messages
    as message by message (False: message by message always, what the tests compare)."""
    not_an_export(trace)
    trace.check()
    Delta = trace.config.Delta
    lockstep = trace.mode == wire.Mode.lockstep
    reach = round(WINDOW * Delta * 1e9) if lockstep else WINDOW * 10**9
    skipped = 0
    with whole_file(out, force) as f:  # an error or Ctrl-C midway leaves no half export
        o = _start(f, trace, reach)
        done = whole and lockstep and _Whole(trace, o).run(progress)
        if whole and lockstep and not done:  # made again message by message, from the start
            f.seek(0)
            f.truncate()
            o = _start(f, trace, reach)
        if not done:
            skipped = _each(trace, o, progress)
        o.finish()
    return {"file": str(out), "source": str(trace.path), "messages": o.written,
            "channels": len(o.channels), "mode": trace.mode, "skipped": skipped,
            "log_time": "k*Delta" if lockstep else "recorded wall clock"}


def _start(f: BinaryIO, trace: Trace, reach: int) -> _Out:
    """The export's writer, the recording's metadata and the export's own written."""
    o = _Out(f, reach)
    lockstep = trace.mode == wire.Mode.lockstep
    for name, meta in sorted(trace.metadata.items()):
        o.w.add_metadata(name, meta)
    o.w.add_metadata(FOXGLOVE, {
        "source": trace.path.name, "mode": trace.mode, "Delta": repr(trace.config.Delta),
        "log_time": "k*Delta" if lockstep else "recorded wall clock",
        "state_t": "(k+1)*Delta", "convergence_t": "k*Delta"})
    return o


def _each(trace: Trace, o: _Out, progress: Callable[[int], None] | None) -> int:
    """The export message by message (any recording): the messages skipped (not qnash's)."""
    cfg, rounds, run = trace.config, trace.rounds, trace.run
    n, R, Delta, width = cfg.n, cfg.algo.R, cfg.Delta, cfg.width
    lockstep = trace.mode == wire.Mode.lockstep

    def at(k: int) -> int:  # ns of the paper's t_k = k Delta
        return round(k * Delta * 1e9)

    conv = Convergence(cfg)
    conv_key, dos_key = wire.key(run, "convergence"), wire.key(run, "dos")
    last_ns = 0  # the time of the latest message before this one (for drops and the stop)
    done = told = skipped = 0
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
    return skipped


# -- a finished lockstep recording, in arrays: the same messages as _each's (the same
# topics, log times, sequence numbers and bytes, in the same order), ~4x faster, a part of
# the file at a time; anything else (real time, a damaged file, a message not as the
# recorder writes it) goes message by message

PART = 1 << 20  # bytes of (compressed) chunks read at a time: what the arrays hold
_F = rb"-?\d+(?:\.\d+(?:[eE][-+]?\d+)?|[eE][-+]?\d+)"  # a JSON number json.loads makes a float
_I = rb"(-?\d{1,19})"  # an integer (int64's, e.g. the empty range's [max, min])
_STATE_ROW = re.compile(
    rb'^\{"id": (\d{1,9}), "k": (\d{1,15}), "t": (?:' + _F + rb'|NaN|-?Infinity), "x": (' + _F
    + rb'), "theta": (' + _F + rb'), "successes": -?\d+, "max_abs_q_x": -?\d+, '
    rb'"max_abs_q_y": -?\d+, "saturations": -?\d+, "q_x_min": ' + _I + rb', "q_x_max": ' + _I
    + rb', "q_y_min": ' + _I + rb', "q_y_max": ' + _I + rb', "saturations_delivered": -?\d+\}$',
    re.MULTILINE)
_NAME = {c: json.dumps(name) for c, name in wire.DECISIONS.items()}
_I64 = NDArray[np.int64]


class _Items:
    """A part's messages as _each adds them: the place of the message each comes from, then
    0 for that message, 1 for the first one's row of x(0), 2 for a row made of it; topic,
    log time, bytes."""

    def __init__(self) -> None:
        self.place: list[_I64] = []
        self.sub: list[_I64] = []
        self.topic: list[_I64] = []
        self.t: list[_I64] = []
        self.datas: list[bytes] = []
        self.topics: list[tuple[str, str]] = []

    def add(self, topic: str, kind: str, place: _I64, sub: int, t: _I64,
            datas: list[bytes]) -> None:
        if (topic, kind) not in self.topics:
            self.topics.append((topic, kind))
        n = len(datas)
        self.place.append(place)
        self.sub.append(np.full(n, sub, dtype=np.int64))
        self.topic.append(np.full(n, self.topics.index((topic, kind)), dtype=np.int64))
        self.t.append(t)
        self.datas += datas


class _Whole:
    """export's messages of a finished lockstep recording made channel by channel, a part
    of the file (PART bytes of chunks) at a time; what crosses parts is carried: the states
    of rounds not yet complete, the ranges of Q so far, the latest log time, the messages
    not yet final (within `reach` of the latest)."""

    def __init__(self, trace: Trace, o: _Out) -> None:
        self.trace, self.o, self.cfg = trace, o, trace.config
        self.rounds = trace.rounds
        self.conv_key = wire.key(trace.run, "convergence")
        self.dos_key = wire.key(trace.run, "dos")
        self.pending = (np.zeros(0, dtype=np.int64), np.zeros((0, 8)))  # (places, state rows)
        self.complete = np.zeros(self.rounds, dtype=bool)  # rounds whose row is made
        self.qr = [0, 0, 0, 0]  # q_x_min, q_x_max, q_y_min, q_y_max so far
        self.added = 0  # messages added so far (the next one's sequence number - 1)
        self.top = 0  # the latest log time added
        self.latest = 0  # the latest log time of a recorded message (a drops message's)
        self.first = True
        self.rounds_done = 0
        self.x_star = [float(v) for v in self.cfg.game.x_star]
        self.stars = ", ".join(map(repr, self.x_star))
        # not yet written: log time, sequence, channel id, bytes
        self.wait: tuple[_I64, _I64, _I64, list[bytes]] = (
            np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=np.int64), [])

    def at(self, ks: _I64) -> _I64:  # round(k Delta 1e9), halves to even as round()
        return np.rint(ks.astype(np.float64) * self.cfg.Delta * 1e9).astype(np.int64)

    def run(self, progress: Callable[[int], None] | None) -> bool:
        """Every part written; False where _each must make the export (nothing of this one
        is to be kept then)."""
        t = self.trace
        if not t.complete or any(wire.topic_kind(c.topic)[0] == "" for c in t.channels.values()):
            return False  # _each counts a foreign channel's messages as skipped
        starts = [at for at, _ in t.chunks]
        if not starts or starts != sorted(starts):
            return False  # parts in file order: places ascend part after part
        a = 0
        while a < len(t.chunks):
            b, size = a, 0
            while b < len(t.chunks) and size < PART:
                size += t.chunks[b][1]
                b += 1
            places: dict[str, list[_I64]] = {}
            try:
                got = t.payloads(wire.KINDS, places=places, chunks=range(a, b))
            except TraceError:
                return False
            if not self._part(got, places):
                return False
            if progress is not None:
                progress(min(self.rounds_done, self.rounds))
            a = b
        self._write(final=True)
        return True

    def _part(self, got: dict[str, tuple[list[bytes], list[int]]],
              places: dict[str, list[_I64]]) -> bool:
        cfg = self.cfg
        n, R, Delta, width = cfg.n, cfg.algo.R, cfg.Delta, cfg.width
        items = _Items()
        states: list[tuple[_I64, NDArray[np.float64]]] = [self.pending]
        try:
            for topic, (datas, _) in got.items():
                kind = wire.topic_kind(topic)[0]
                place = np.concatenate(places[topic])
                if kind == "round":
                    ks_a, codes_a = wire.decode_rounds(datas)
                    if (ks_a < 0).any():
                        return False
                    ks, codes, ts = ks_a.tolist(), codes_a.tolist(), (ks_a * Delta).tolist()
                    self.rounds_done = max(self.rounds_done, int(ks_a.max()) + 1)
                    items.add(topic, kind, place, 0, self.at(ks_a), [
                        f'{{"k": {k}, "t": {t!r}, "decision": {c}, "name": {_NAME[c]}}}'.encode()
                        for k, t, c in zip(ks, ts, codes)])
                    items.add(self.dos_key, "dos", place, 2, self.at(ks_a), [
                        f'{{"k": {k}, "t": {t!r}, "dos": {int(c == wire.JAMMED)}, '
                        f'"decision": {c}}}'.encode() for k, t, c in zip(ks, ts, codes)])
                elif kind == "state":
                    found = _STATE_ROW.findall(b"\n".join(datas))  # tuples made in C
                    if len(found) != len(datas):
                        return False
                    rows = np.fromstring(b" ".join(chain.from_iterable(found)),
                                         sep=" ").reshape(-1, 8)
                    states.append((place, rows))
                    items.add(topic, kind, place, 0, self.at(rows[:, 1].astype(np.int64) + 1),
                              datas)
                elif kind in ("tx", "rx", "tick"):
                    out, kl = [], []
                    # the rounds that delivered nothing (DoS) in arrays; any other one by one
                    empty = wire.empty_rx_rounds(datas).tolist() if kind == "rx" else []
                    for j, d in enumerate(datas):
                        if empty and empty[j] >= 0:
                            k = empty[j]
                            out.append(f'{{"k": {k}, "t": {k * Delta!r}, "delivered": false, '
                                       f'"from": []}}'.encode())
                        elif kind == "tx":
                            i, k, q = wire.decode_tx(d, n, R, width)
                            out.append(f'{{"id": {i}, "k": {k}, "t": {k * Delta!r}, "Q": '
                                       f'[{", ".join(map(str, q))}], "Q_x": {q[i - 1]}}}'.encode())
                        elif kind == "rx":
                            k, b = wire.decode_rx(d, n, R, width)
                            froms = ", ".join(f'{{"id": {int(l)}, "Q": [{", ".join(map(str, q))}]}}'
                                              for l, q in (b or []))
                            out.append(f'{{"k": {k}, "t": {k * Delta!r}, "delivered": '
                                       f'{"false" if b is None else "true"}, "from": [{froms}]}}'
                                       .encode())
                        else:
                            k = wire.decode_tick(d)
                            out.append(f'{{"k": {k}}}'.encode())
                        kl.append(self.rounds if k < 0 else k)  # the stop tick: the run's end
                    items.add(topic, kind, place, 0, self.at(np.array(kl, dtype=np.int64)), out)
                else:  # drops: the log time of the latest message before it (_ordered)
                    out = [json.dumps({"drops": [{"key": a, "reason": b, "count": c}
                                                 for a, b, c in wire.decode_drops(d)]},
                                      allow_nan=False).encode() for d in datas]
                    items.add(topic, kind, place, 0, np.full(len(out), -1, dtype=np.int64), out)
        except (wire.WireError, ValueError, KeyError, TypeError):
            return False
        if not self._convergence(items, states):
            return False
        if self.first and items.place:
            self.first = False  # the first message's row of x(0), at t = 0
            first = min(int(p[0]) for p in items.place if len(p))
            items.add(self.conv_key, "convergence", np.array([first]), 1,
                      np.zeros(1, dtype=np.int64),
                      [json.dumps(Convergence(cfg).initial(), allow_nan=False).encode()])
        return self._ordered(items)

    def _convergence(self, items: _Items, states: list[tuple[_I64, NDArray[np.float64]]]
                     ) -> bool:
        """The convergence rows, as Convergence makes them: x(k + 1) once the last of the N
        states after round k is in (those of rounds not complete kept for the next part);
        False where _each must make them (a state twice, an id outside 1..N, a round past
        the run's, a value not finite)."""
        n, Delta = self.cfg.n, self.cfg.Delta
        place = np.concatenate([p for p, _ in states])
        rows = np.concatenate([r for _, r in states])
        if not len(place):
            return True
        ids, ks = rows[:, 0].astype(np.int64), rows[:, 1].astype(np.int64)
        if ((ids < 1) | (ids > n) | (ks >= self.rounds)).any() or self.complete[ks].any():
            return False
        order = np.lexsort((ids, ks))
        ids, ks, place, rows = ids[order], ks[order], place[order], rows[order]
        if len(ks) > 1 and ((np.diff(ks) == 0) & (np.diff(ids) == 0)).any():
            return False  # a state twice: _each's pending rounds
        uniq, start, count = np.unique(ks, return_index=True, return_counts=True)
        full = count == n
        left = ~np.isin(ks, uniq[full])
        self.pending = (place[left], rows[left])
        k_done, start = uniq[full], start[full]
        if not len(k_done):
            return True
        self.complete[k_done] = True
        at_row = start[:, None] + np.arange(n)  # players 1..N of each complete round, by id
        x, theta = rows[at_row, 2], rows[start, 3]
        completes = place[at_row].max(axis=1)
        by = np.argsort(completes, kind="stable")  # the order the rows complete in
        k_done, x, theta, completes = k_done[by], x[by], theta[by], completes[by]
        # the ranges, as floats (rounding keeps min <= max; an empty range is int64's [max,
        # min]); one not empty and past 2**53 would not be exact: _each's
        q = rows[at_row[by]][:, :, 4:8]
        xv, yv = q[:, :, 0] <= q[:, :, 1], q[:, :, 2] <= q[:, :, 3]  # min > max: none yet
        if (np.abs(q[:, :, 0:2])[xv] >= 2**53).any() or (np.abs(q[:, :, 2:4])[yv] >= 2**53).any():
            return False
        inf, qr0 = np.inf, self.qr
        qr = [np.minimum(np.minimum.accumulate(np.where(xv, q[:, :, 0], inf).min(axis=1)), qr0[0]),
              np.maximum(np.maximum.accumulate(np.where(xv, q[:, :, 1], -inf).max(axis=1)), qr0[1]),
              np.minimum(np.minimum.accumulate(np.where(yv, q[:, :, 2], inf).min(axis=1)), qr0[2]),
              np.maximum(np.maximum.accumulate(np.where(yv, q[:, :, 3], -inf).max(axis=1)), qr0[3])]
        qi = [r.astype(np.int64) for r in qr]
        self.qr = [int(r[-1]) for r in qi]
        out = []
        last: tuple[Any, ...] = ()
        body = b""
        for k, xs, th, a, b, c, d in zip((k_done + 1).tolist(), x.tolist(), theta.tolist(),
                                          *(r.tolist() for r in qi)):
            if (xs, th, a, b, c, d) != last:  # through a stretch of DoS only k and t move
                last = (xs, th, a, b, c, d)
                e = error(xs, self.x_star)
                if not (math.isfinite(e) and math.isfinite(th)):
                    return False  # _each says which round
                body = (f'"x": [{", ".join(map(repr, xs))}], "x_star": [{self.stars}], '
                        f'"error": {e!r}, "log10_error": {_log10(e)!r}, "theta": {th!r}, '
                        f'"log10_theta": {_log10(th)!r}, "q_x_min": {a}, "q_x_max": {b}, '
                        f'"q_y_min": {c}, "q_y_max": {d}}}').encode()
            out.append(f'{{"k": {k}, "t": {k * Delta!r}, '.encode() + body)
        items.add(self.conv_key, "convergence", completes, 2, self.at(k_done + 1), out)
        return True

    def _ordered(self, items: _Items) -> bool:
        """The part's messages numbered in _each's order of adding, then those that are
        final written in _Out's order: by log time, then sequence number. That order holds
        where no message comes more than `reach` before the latest one added (False: _Out's
        window would write another order)."""
        if not items.place:
            return True
        place, sub = np.concatenate(items.place), np.concatenate(items.sub)
        added = np.lexsort((sub, place))
        t = np.concatenate(items.t)[added]
        src = sub[added] == 0
        if (t < 0).any():  # a drops message: the latest recorded message's time before it
            source = np.where(src, t, -1)
            before = np.maximum.accumulate(np.concatenate(([self.latest], source[:-1])))
            t = np.where(t < 0, before, t)
        if src.any():
            self.latest = max(self.latest, int(t[src].max()))
        top = np.maximum.accumulate(np.concatenate(([self.top], t)))
        if (t < top[:-1] - self.o.reach).any():
            return False
        self.top = int(top[-1])
        seq = self.added + 1 + np.arange(len(t))
        self.added += len(t)
        topic = np.concatenate(items.topic)[added]
        ids = np.zeros(len(items.topics), dtype=np.int64)
        # channels made in the order of first adding (their ids: _Out.add's)
        first = np.unique(topic, return_index=True)
        for c in first[0][np.argsort(first[1])].tolist():
            ids[c] = self.o.channel(*items.topics[c])
        wt, ws, wc, wd = self.wait
        self.wait = (np.concatenate((wt, t)), np.concatenate((ws, seq)),
                     np.concatenate((wc, ids[topic])), wd + [items.datas[j] for j in added.tolist()])
        self._write(final=False)
        return True

    def _write(self, final: bool) -> None:
        """What waits and can no longer be passed (all of it at the end), in log-time order."""
        t, seq, ch, datas = self.wait
        order = np.lexsort((seq, t))
        if not final:
            order = order[t[order] < self.top - self.o.reach]
        if not len(order):
            return
        keep = np.ones(len(t), dtype=bool)
        keep[order] = False
        rows = order.tolist()
        self.o.w.add_many(ch[order], t[order], [datas[j] for j in rows], seq[order])
        self.o.written += len(order)
        left = np.flatnonzero(keep)
        self.wait = (t[left], seq[left], ch[left], [datas[j] for j in left.tolist()])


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
