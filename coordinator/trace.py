"""A recorded run read back: its config, DoS schedule, delivery decisions and messages.

One reader for complete files and for files whose writer was killed (no footer): records
are read in file order, which is the order they were recorded in, up to the last complete
chunk. Topics are the Zenoh keys; what a message is (tick, tx, rx, round, state) and whose
it is (player I) is read off its key.
"""

from __future__ import annotations

import json
import math
import os
import struct
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import NamedTuple

import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from qnash import wire
from qnash.config import Config, ConfigError, parse

MAGIC = b"\x89MCAP0\r\n"
KINDS = ("tick", "tx", "rx", "round", "state")
CONFIG, DOS, SUMMARY = "qnash.config", "qnash.dos", "qnash.summary"


class TraceError(ValueError):
    """The file is not a readable qnash recording; str() is one line naming what is wrong."""


class Msg(NamedTuple):
    topic: str
    kind: str  # tick | tx | rx | round | state | "" (not a qnash message)
    player: int | None  # I of .../tx/I, .../player/I/rx, .../state/I
    log_time: int  # ns
    sequence: int
    data: bytes


def topic_kind(topic: str) -> tuple[str, int | None]:
    """(kind, player) of a key: the last segment naming a kind, and an id next to it."""
    parts = topic.split("/")
    for p in range(len(parts) - 1, 0, -1):
        if parts[p] in KINDS:
            for q in (p + 1, p - 1):
                if 0 <= q < len(parts) and parts[q].isdigit():
                    return parts[p], int(parts[q])
            return parts[p], None
    return "", None


def read_records(f, strict: bool = False) -> Iterator:
    """Every record in file order. A torn tail (a killed writer) ends the iteration; in a
    file that was finished (strict) a record that does not read is damage: TraceError."""
    try:
        yield from StreamReader(f, validate_crcs=True).records
    except (McapError, struct.error, zstandard.ZstdError, ValueError, EOFError) as e:
        if strict:
            raise TraceError(f"{getattr(f, 'name', 'the file')}: damaged at byte {f.tell()} "
                             f"({type(e).__name__}: {e})") from None


def magic(path: Path) -> bytes:
    """The file's last 8 bytes, after checking that it starts as an MCAP file does."""
    try:
        with open(path, "rb") as f:
            head = f.read(len(MAGIC))
            f.seek(max(0, os.fstat(f.fileno()).st_size - len(MAGIC)))
            tail = f.read(len(MAGIC))
    except OSError as e:
        raise TraceError(f"{path}: cannot read ({e.strerror})") from None
    if head != MAGIC:
        raise TraceError(f"{path}: not an MCAP file")
    return tail


class Trace:
    """A recording: its metadata, channels and counts on opening, its messages on demand."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        tail = magic(self.path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.counts: dict[int, int] = {}  # messages per channel id
        self.start_ns = self.end_ns = None
        # complete: the writer finished (footer); else it was killed and the tail is torn
        self.complete = tail == MAGIC and self._read_summary()
        if not self.complete:
            self._scan()

    def _read_summary(self) -> bool:
        """A finished file indexes itself: its summary section, without reading the chunks."""
        try:
            with open(self.path, "rb") as f:
                r = make_reader(f)
                s = r.get_summary()
                if s is None or s.statistics is None:
                    return False
                self.metadata = {m.name: dict(m.metadata) for m in r.iter_metadata()}
        except (McapError, struct.error, ValueError, EOFError):
            return False
        self.channels, self.schemas = dict(s.channels), dict(s.schemas)
        self.counts = dict(s.statistics.channel_message_counts)
        if s.statistics.message_count:
            st = s.statistics
            self.start_ns, self.end_ns = st.message_start_time, st.message_end_time
        return True

    def _scan(self) -> None:
        """Everything a killed writer left, record by record."""
        with open(self.path, "rb") as f:
            for r in read_records(f):
                if isinstance(r, Message):
                    self.counts[r.channel_id] = self.counts.get(r.channel_id, 0) + 1
                    t = r.log_time
                    self.start_ns = t if self.start_ns is None else min(self.start_ns, t)
                    self.end_ns = t if self.end_ns is None else max(self.end_ns, t)
                elif isinstance(r, Channel):
                    self.channels.setdefault(r.id, r)
                elif isinstance(r, Schema):
                    self.schemas.setdefault(r.id, r)
                elif isinstance(r, Metadata):
                    self.metadata[r.name] = dict(r.metadata)

    # -- what the coordinator wrote as metadata
    def _meta(self, name: str, key: str) -> str:
        m = self.metadata.get(name)
        if m is None:
            raise TraceError(f"{self.path}: no {name} metadata (not a qnash recording?)")
        if key not in m:
            raise TraceError(f"{self.path}: {name} metadata has no {key!r}")
        return m[key]

    @property
    def config_text(self) -> str:
        return self._meta(CONFIG, "toml")

    @property
    def config(self) -> Config:
        try:
            return parse(self.config_text, f"{self.path.name} ({CONFIG})")
        except ConfigError as e:
            raise TraceError(str(e)) from None

    @property
    def config_table(self) -> dict:
        """The TOML as written (kinds of game, graph and DoS are not kept by Config)."""
        try:
            return tomllib.loads(self.config_text)
        except tomllib.TOMLDecodeError as e:
            raise TraceError(f"{self.path}: {CONFIG} is not valid TOML ({e})") from None

    @property
    def rounds(self) -> int:
        v = self._meta(CONFIG, "rounds")
        if not v.isdigit():
            raise TraceError(f"{self.path}: {CONFIG} rounds = {v!r} is not a round count")
        return int(v)

    @property
    def mode(self) -> str:
        return self._meta(CONFIG, "mode")

    @property
    def run(self) -> str:
        return self._meta(CONFIG, "run")

    @property
    def intervals(self) -> list[list[float]]:
        """The DoS intervals [h_q, tau_q] the coordinator recorded."""
        text = self._meta(DOS, "intervals")
        try:
            iv = json.loads(text)
            return [[float(a), float(b)] for a, b in iv]
        except (ValueError, TypeError) as e:
            raise TraceError(f"{self.path}: {DOS} intervals are not [[h_q, tau_q], ...] "
                             f"({e})") from None

    @property
    def summary(self) -> dict | None:
        """The run summary, written last: None when the coordinator did not finish."""
        m = self.metadata.get(SUMMARY)
        if m is None:
            return None
        try:
            return json.loads(m["json"])
        except (KeyError, ValueError) as e:
            raise TraceError(f"{self.path}: {SUMMARY} is not JSON ({e})") from None

    @property
    def duration_s(self) -> float:
        return 0.0 if self.start_ns is None else (self.end_ns - self.start_ns) / 1e9

    # -- the messages
    def messages(self, kinds=None) -> Iterator[Msg]:
        """Messages of these kinds (None: all) in recorded order (file order)."""
        kinds = None if kinds is None else set(kinds)
        chans: dict[int, tuple[str, str, int | None]] = {}
        with open(self.path, "rb") as f:
            for r in read_records(f, strict=self.complete):
                if isinstance(r, Message):
                    c = chans.get(r.channel_id)
                    if c is None:
                        continue
                    if kinds is None or c[1] in kinds:
                        yield Msg(c[0], c[1], c[2], r.log_time, r.sequence, r.data)
                elif isinstance(r, Channel) and r.id not in chans:
                    chans[r.id] = (r.topic, *topic_kind(r.topic))
                elif isinstance(r, Footer):
                    return

    def decisions(self) -> np.ndarray:
        """The medium's decision per round (wire.DELIVERED, JAMMED, INCOMPLETE), -1 if none."""
        d = np.full(self.rounds, -1, dtype=np.int8)
        for m in self.messages(("round",)):
            try:
                k, code = wire.decode_round(m.data)
            except wire.WireError:
                continue  # shown as missing here; `replay --verify` names it
            if 0 <= k < len(d):
                d[k] = code
        return d

    def channel_list(self) -> list[dict]:
        out = []
        for cid, c in sorted(self.channels.items(), key=lambda kv: kv[1].topic):
            s = self.schemas.get(c.schema_id)
            out.append({"topic": c.topic, "encoding": c.message_encoding,
                        "schema": s.name if s else "", "messages": self.counts.get(cid, 0)})
        return out


def info(trace: Trace) -> dict:
    """What is inside a recording: config, rounds, DoS share, players, channels, outcome."""
    cfg, table = trace.config, trace.config_table
    s = trace.summary or {}  # a finished run's summary saves reading the messages
    if "decisions" in s:
        decisions = s["decisions"]
    else:
        d = trace.decisions()
        decisions = {name: int((d == code).sum()) for code, name in wire.DECISIONS.items()}
    recorded = sum(decisions.values())
    jammed = cfg.jammed(trace.rounds)
    if {"x_final", "theta_final", "error_final"} <= s.keys():
        x_final, theta, error = s["x_final"], s["theta_final"], s["error_final"]
    else:
        x_final, theta, error = _final(trace, cfg)
    return {
        "file": str(trace.path), "bytes": trace.path.stat().st_size,
        "complete": trace.complete, "finished": trace.summary is not None,
        "run": trace.run, "mode": trace.mode,
        "config": {"players": cfg.n, "game": table.get("game", {}).get("kind"),
                   "graph": table.get("graph", {}).get("kind"),
                   "dos": table.get("dos", {}).get("kind", "none"), "seed": cfg.dos.get("seed"),
                   "h": cfg.algo.h, "delta": cfg.algo.delta, "gamma1": cfg.algo.gamma1,
                   "theta0": cfg.algo.theta0, "R": cfg.algo.R, "quantizer": cfg.algo.quantizer,
                   "Delta": cfg.Delta},
        "rounds": trace.rounds, "recorded_rounds": recorded, "decisions": decisions,
        "dos_share": decisions["jammed"] / recorded if recorded else None,
        "schedule_dos_share": float(jammed.mean()),
        "players": list(range(1, cfg.n + 1)),
        "channels": trace.channel_list(),
        "messages": sum(trace.counts.values()),
        "x_final": x_final, "x_star": [float(v) for v in cfg.game.x_star],
        "theta_final": theta, "error_final": error,
        "duration_s": trace.duration_s,
    }


def _final(trace: Trace, cfg: Config):
    """x, theta and ||x - x*|| after the last round every player reported."""
    last: dict[int, dict[int, dict]] = {}
    for m in trace.messages(("state",)):
        try:
            st = json.loads(m.data)
            last.setdefault(st["k"], {})[st["id"]] = st
        except (ValueError, KeyError, TypeError):
            continue  # `replay --verify` names a malformed message
    ids = set(range(1, cfg.n + 1))
    full = [k for k, by in last.items() if by.keys() == ids]
    if not full:
        return None, None, None
    by = last[max(full)]
    x = [by[i]["x"] for i in range(1, cfg.n + 1)]
    err = float(np.linalg.norm(np.array(x) - cfg.game.x_star))
    return x, by[1]["theta"], err if math.isfinite(err) else None
