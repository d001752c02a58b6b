"""The MCAP trace: every bus message as its exact wire bytes, player states as JSON (the
layout: qnash/recording.py).

Self-contained: the config and the DoS intervals are metadata records, the summary is
written last. The open chunk is flushed every `flush_s` so a killed coordinator loses at
most about that much.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterable, Sequence
from pathlib import Path

from qnash.config import Config, game_origin
from qnash.errors import QnashError
from qnash.interrupts import held
from qnash.outfile import take
from qnash.recording import CONFIG, DOS, SCHEMAS

from .mcapwriter import McapWriter


class RecorderError(QnashError, RuntimeError):
    """The recording cannot be written (disk full, I/O error): one line naming the file."""


class Recorder:
    def __init__(self, path: Path, cfg: Config, rounds: int, mode: str, run: str,
                 flush_s: float = 1.0):
        self.path, self.broken = path, False
        self._flush_s, self._last_flush = flush_s, time.monotonic()
        self.counts: dict[str, int] = {}
        try:
            self._f = take(path)  # one step, locked while open (qnash.outfile)
        except OSError as e:
            raise RecorderError(f"cannot write the recording {path}: {e.strerror or e}") from None
        self._channels: dict[str, int] = {}
        self._seq = 0
        # with the data section's CRC: then `qnash info` notices any flipped byte, metadata
        # included
        self._w = McapWriter(self._f, profile="qnash", library="qnash")
        try:
            with held:  # a Ctrl-C here comes after the header: then the file is finished
                self._start(cfg, rounds, mode, run)
        except OSError as e:
            err = self._failed(e)
            self.close()
            raise err from None
        except BaseException:
            self.close()
            raise

    def _start(self, cfg: Config, rounds: int, mode: str, run: str) -> None:
        self._w.start()
        self._schema = {
            kind: self._w.register_schema(f"qnash.{kind}", "jsonschema", json.dumps(s).encode())
            for kind, s in SCHEMAS.items()
        }
        self._w.add_metadata(CONFIG, {
            "toml": cfg.text, "rounds": str(rounds), "mode": mode, "run": run,
            "Delta": repr(cfg.Delta), "seed": str(cfg.dos.get("seed")),
            # a python game: where its path is relative to, and its source's digest
            **{f"game_{k}": v for k, v in (game_origin(cfg) or {}).items()},
        })
        self._w.add_metadata(DOS, {"intervals": json.dumps(cfg.schedule_for(rounds).intervals()),
                                           "kind": str(cfg.dos.get("kind", "none"))})

    def _failed(self, e: OSError) -> RecorderError:
        """A write failed: stop writing (what was flushed stays readable: `qnash recover`)."""
        self.broken = True
        return RecorderError(f"cannot write the recording {self.path}: {e.strerror or e}")

    def _channel(self, topic: str, kind: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            enc = "json" if kind == "state" else "msgpack"
            ch = self._channels[topic] = self._w.register_channel(topic, enc, self._schema[kind])
        return ch

    def record(self, topic: str, kind: str, data: bytes, t_ns: int | None = None) -> None:
        """kind: tick | tx | rx | round | drops (msgpack wire bytes) | state (JSON)."""
        t = time.time_ns() if t_ns is None else t_ns
        # whole or not at all, even under Ctrl-C (held: about 0.2 us a message)
        with held:
            try:
                self._seq += 1
                self._w.add_message(self._channel(topic, kind), t, data, self._seq)
                self.counts[kind] = self.counts.get(kind, 0) + 1
                self._maybe_flush()
            except OSError as e:
                raise self._failed(e) from None

    def record_many(self, topic: str, kind: str, datas: Sequence[bytes],
                    t_ns: int | None = None) -> None:
        """Messages on one topic at one time, in this order: as many record() calls, in one."""
        t = time.time_ns() if t_ns is None else t_ns
        with held:
            try:
                self._w.add_messages(self._channel(topic, kind), t, datas, self._seq + 1)
                self._seq += len(datas)
                self.counts[kind] = self.counts.get(kind, 0) + len(datas)
                self._maybe_flush()
            except OSError as e:
                raise self._failed(e) from None

    def record_all(self, entries: Iterable[tuple[str, str, bytes]],
                   t_ns: int | None = None) -> None:
        """Messages (topic, kind, data) at one time, in this order: as many record() calls,
        in one."""
        t = time.time_ns() if t_ns is None else t_ns
        with held:
            try:
                add, channel, counts = self._w.add_message, self._channel, self.counts
                for topic, kind, data in entries:
                    self._seq += 1
                    add(channel(topic, kind), t, data, self._seq)
                    counts[kind] = counts.get(kind, 0) + 1
                self._maybe_flush()
            except OSError as e:
                raise self._failed(e) from None

    def _maybe_flush(self) -> None:
        now = time.monotonic()
        if now - self._last_flush >= self._flush_s:
            self._w.flush()
            self._last_flush = now

    @property
    def sequence(self) -> int:
        """The sequence number of the last message recorded."""
        return self._seq

    def metadata(self, name: str, data: dict[str, str]) -> None:
        with held:
            try:
                self._w.add_metadata(name, data)
            except OSError as e:
                raise self._failed(e) from None

    def close(self) -> None:
        with held:
            self._close()

    def _close(self) -> None:
        if self._f.closed:
            return
        try:
            if not self.broken:
                self._w.finish()
            self._f.close()
        except OSError as e:
            self.broken = True
            try:
                self._f.close()
            except OSError:
                pass
            raise RecorderError(f"cannot finish the recording {self.path}: "
                                f"{e.strerror or e}") from None
