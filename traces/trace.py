"""A recorded run read back: its config, DoS schedule, delivery decisions and messages.

One reader for complete files and for files whose writer was killed (no footer): records
are read in file order, which is the order they were recorded in, up to the last complete
chunk. Topics are the Zenoh keys; what a message is (tick, tx, rx, round, state) and whose
it is (player I) is read off its key.

Each record is read whole, within the length it declares, before anything of it is used, and
a chunk's records only once its CRC checks: a damaged record is found and named by its byte
offset, and `qnash recover` skips it and goes on at the next record that reads.
"""

from __future__ import annotations

import io
import json
import os
import tomllib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any, NamedTuple, cast

import numpy as np
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    Footer,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import MCAP0_MAGIC as MAGIC  # the format's own
from numpy.typing import NDArray

from qnash import wire
from qnash.config import MAX_CONFIG, Config, game_origin, parse
from qnash.errors import ConfigError
from qnash.recording import CONFIG, DOS, SUMMARY
from qnash.wire import topic_kind

from .records import (
    MESSAGE_HEAD,
    RECORD_HEAD,
    TELL,
    BadRecord,
    Buf,
    Damage,
    ExactStream,
    Layout,
    Tell,
    TraceError,
    breakup,
    crc_of,
    layout,
    magic,
    read_records,
    read_summary,
    record,
    view,
)


class Msg(NamedTuple):
    topic: str
    kind: str  # tick | tx | rx | round | state | "" (not a qnash message)
    player: int | None  # I of .../tx/I, .../player/I/rx, .../state/I
    log_time: int  # ns
    sequence: int
    data: bytes


class Trace:
    """A recording: its metadata, channels and counts on opening, its messages on demand."""

    def __init__(self, path: str | os.PathLike[str], progress: Tell | None = None) -> None:
        """progress: of the scan of a file without a footer (bytes read), if it is one."""
        self.path = Path(path)
        tail = magic(self.path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.counts: dict[int, int] = {}  # messages per channel id
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.compressions: set[str] = set()  # of its chunks ("" for none)
        self.damage: list[Damage] = []  # what did not read, found on opening
        self.known: tuple[int, ...] = ()  # where the summary says records start
        self.chunks: tuple[tuple[int, int], ...] = ()  # (offset, length) of each, by the summary
        # each chunk's message index (channel -> (log time, offset) rows), or where it is
        # in the file (a finished file: read when wanted); None: read the chunk record by record
        self._index: list[dict[int, np.ndarray] | dict[int, int] | None] = []
        self._layout_used: list[bool] = []  # per chunk, the last reading: off its index?
        # per chunk, its Layout once checked against its bytes (a chunk's bytes do not change
        # while the file is open: each later reading skips the check, ~3 ms a chunk)
        self._layouts: dict[int, Layout] = {}
        self.data_end: int | None = None
        self.data_crc: int | None = None
        # complete: the writer finished (footer); else it was killed and the tail is torn
        self.complete = tail == MAGIC and self._read_summary()
        if not self.complete:
            self._scan(progress)

    def _read_summary(self) -> bool:
        """A finished file indexes itself: its summary section, without reading the chunks.
        False if it has none (read it as a killed writer's); TraceError if it is damaged."""
        with open(self.path, "rb") as f:
            got = read_summary(f)
            if got is None or got[0].statistics is None:
                return False
            s, self.data_end, self.data_crc = got
            buf, release = view(f)
            try:
                for ix in s.metadata_indexes:
                    try:
                        m, _, end, _ = record(buf, ix.offset, self.data_end)
                        if not isinstance(m, Metadata) or m.name != ix.name:
                            raise BadRecord(f"no {ix.name} metadata record there")
                    except BadRecord as e:
                        raise TraceError(f"{self.path}: damaged at byte {ix.offset} (the summary's "
                                         f"index of {ix.name} metadata: {e})") from None
                    self.metadata[m.name] = dict(m.metadata)
            finally:
                release()
        self.chunks = tuple((c.chunk_start_offset, c.chunk_length) for c in s.chunk_indexes)
        self.compressions = {c.compression for c in s.chunk_indexes}
        self._index = [dict(c.message_index_offsets) for c in s.chunk_indexes]
        self.known = tuple([c.chunk_start_offset for c in s.chunk_indexes]
                           + [m.offset for m in s.metadata_indexes] + [self.data_end])
        self.channels, self.schemas = dict(s.channels), dict(s.schemas)
        assert s.statistics is not None  # got[0].statistics, checked above
        self.counts = dict(s.statistics.channel_message_counts)
        if s.statistics.message_count:
            st = s.statistics
            self.start_ns, self.end_ns = st.message_start_time, st.message_end_time
        return True

    def _scan(self, progress: Tell | None = None) -> None:
        """Everything a killed writer left, record by record (and what did not read). A chunk
        is counted off the message index records after it where they account for every byte
        of it (no object per message: 0.6 s for a 20 MB copy of the paper's recording, 9 s
        read message by message), else read record by record."""
        whole: list[tuple[int, int]] = []
        pending: tuple[Chunk, list[MessageIndex]] | None = None
        loose = False  # a message outside any chunk: payloads() would not see it

        def take(rs: Iterable[McapRecord]) -> None:
            for r in rs:
                if isinstance(r, Message):
                    self.counts[r.channel_id] = self.counts.get(r.channel_id, 0) + 1
                    self._saw(r.log_time, r.log_time)
                elif isinstance(r, Channel):
                    self.channels.setdefault(r.id, r)
                elif isinstance(r, Schema):
                    self.schemas.setdefault(r.id, r)

        def settle() -> None:
            if pending is None:
                return
            chunk, indexes = pending
            # record() makes each MessageIndex's records an array (_message_index)
            index = {ix.channel_id: cast(np.ndarray, ix.records) for ix in indexes}
            stream, size = get_chunk_data_stream(chunk, validate_crc=True)
            got = layout(stream.read(size), index) if len(index) == len(indexes) else None
            self._index.append(index if got is not None else None)
            self._layout_used.append(got is not None)
            if got is not None:
                self._layouts[len(self._index) - 1] = got
            if got is None:
                take(breakup(chunk))
                return
            for ch, at in got.at.items():
                self.counts[ch] = self.counts.get(ch, 0) + len(at)
            self._saw(got.first, got.last)

        with open(self.path, "rb") as f:
            for r in read_records(f, skipped=self.damage, whole=whole, progress=progress):
                if isinstance(r, MessageIndex) and pending is not None:
                    pending[1].append(r)
                    continue
                settle()
                pending = None
                if isinstance(r, Chunk):
                    pending = (r, [])
                    self.compressions.add(r.compression)
                elif isinstance(r, Metadata):
                    self.metadata[r.name] = dict(r.metadata)
                else:
                    loose = loose or isinstance(r, Message)
                    take((r,))
            settle()
        # clean and all in chunks: read by chunk, as a finished file is (payloads)
        self.chunks = () if self.damage or loose else tuple(whole)

    def _saw(self, first: int, last: int) -> None:
        self.start_ns = first if self.start_ns is None else min(self.start_ns, first)
        self.end_ns = last if self.end_ns is None else max(self.end_ns, last)

    def check(self) -> None:
        """TraceError unless the recording reads back as it was written, without parsing its
        messages: for a finished file, its data section's CRC if the writer kept one, else
        each chunk's (where the summary says they are); for a killed writer's, what did not
        read on opening. (Metadata records have no CRC of their own.)"""
        if self.damage:
            d = self.damage[0]
            raise TraceError(f"{self.path}: damaged at byte {d.start} ({d.why})")
        if not self.complete:
            return
        assert self.data_end is not None  # complete: the summary says where the data ends
        with open(self.path, "rb") as f:
            buf, release = view(f)
            try:
                if self.data_crc and crc_of(buf, 0, self.data_end) == self.data_crc:
                    return
                for at, length in self.chunks:
                    try:
                        c, _, end, _ = record(buf, at, self.data_end, records=False)
                        if not isinstance(c, Chunk) or end - at != length:
                            raise BadRecord(f"not the chunk of {length} bytes the summary has there")
                    except BadRecord as e:
                        raise TraceError(f"{self.path}: damaged at byte {at} ({e})") from None
            finally:
                release()
            if self.data_crc:
                for _ in read_records(f, strict=True, known=self.known, data_end=self.data_end):
                    pass  # raises at the first record that does not read, or at the CRC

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
        text = self._meta(CONFIG, "toml")
        if len(text) > MAX_CONFIG:
            raise TraceError(f"{self.path}: {CONFIG} holds {len(text) / 1e6:.1f} MB of TOML, more "
                             f"than any config (at most {MAX_CONFIG >> 20} MiB): altered?")
        return text

    @property
    def game(self) -> dict[str, str] | None:
        """A python game's {"base", "digest"} as recorded (None: an affine game)."""
        m = self.metadata.get(CONFIG) or {}
        if "game_digest" not in m:
            return None
        return {"base": m.get("game_base", "."), "digest": m["game_digest"]}

    @property
    def config(self) -> Config:
        game = self.game
        try:
            cfg = parse(self.config_text, f"{self.path.name} ({CONFIG})",
                        base=None if game is None else game["base"], elsewhere=True)
        except ConfigError as e:
            raise TraceError(str(e)) from None
        mine = game_origin(cfg)
        if game is not None and mine is not None and mine["digest"] != game["digest"]:
            raise TraceError(f"{self.path}: the game module here ({cfg.game.source}, "  # type: ignore[union-attr]
                             f"{mine['digest'][:19]}...) is not the one recorded "
                             f"({game['digest'][:19]}...): cannot re-run this recording's game")
        return cfg

    @property
    def config_table(self) -> dict[str, Any]:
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
    def summary(self) -> dict[str, Any] | None:
        """The run summary, written last: None when the coordinator did not finish."""
        m = self.metadata.get(SUMMARY)
        if m is None:
            return None
        try:
            s = json.loads(m["json"])
        except (KeyError, ValueError) as e:
            raise TraceError(f"{self.path}: {SUMMARY} is not JSON ({e})") from None
        if not isinstance(s, dict):
            raise TraceError(f"{self.path}: {SUMMARY} is not a JSON object")
        return s

    @property
    def duration_s(self) -> float:
        # end_ns: set with start_ns (_saw, _read_summary)
        return 0.0 if self.start_ns is None else (cast(int, self.end_ns) - self.start_ns) / 1e9

    # -- the messages
    def messages(self, kinds: Iterable[str] | None = None, *,
                 skipped: list[Damage] | None = None, progress: Tell | None = None
                 ) -> Iterator[Msg]:
        """Messages of these kinds (None: all) in recorded order (file order). TraceError at
        the first record that does not read; given a list `skipped`, a Damage noted there
        instead and reading goes on at the next record that reads (read_records), a message
        whose channel record was lost with it named by the summary's (a finished file).
        progress: the bytes read (read_records)."""
        kinds = None if kinds is None else set(kinds)
        chans: dict[int, tuple[str, str, int | None]] = {}
        with open(self.path, "rb") as f:
            for r in read_records(f, strict=self.complete, skipped=skipped, known=self.known,
                                  data_end=self.data_end, progress=progress):
                if isinstance(r, Message):
                    c = chans.get(r.channel_id)
                    if c is None:
                        known = self.channels.get(r.channel_id) if skipped else None
                        if known is None:
                            continue
                        c = chans[r.channel_id] = (known.topic, *topic_kind(known.topic))
                    if kinds is None or c[1] in kinds:
                        yield Msg(c[0], c[1], c[2], r.log_time, r.sequence, r.data)
                elif isinstance(r, Channel) and r.id not in chans:
                    chans[r.id] = (r.topic, *topic_kind(r.topic))
                elif isinstance(r, Footer):
                    return

    def payloads(self, kinds: Iterable[str], progress: Tell | None = None,
                 places: dict[str, list[NDArray[np.int64]]] | None = None,
                 chunks: range | None = None) -> dict[str, tuple[list[bytes], list[int]]]:
        """A finished file's messages of these kinds by topic: (their data, their sequence
        numbers), each in file order, read chunk by chunk where the summary says the chunks
        are, in one loop of struct reads (no object per message). TraceError if a chunk
        does not read (messages() then says where); for a killed writer's file, messages().
        progress(offset): the end of the chunks read so far, every TELL bytes or so.
        places: given, filled with each topic's messages' places in the file, ascending in
        file order across topics (the r-th chunk in the file, its message at offset o:
        r * 2**32 + o), as arrays. chunks: only these of self.chunks (a part of the file
        at a time: memory bounded by the part)."""
        if not self.complete and not self.chunks:
            raise TraceError(f"{self.path}: damaged or not in chunks; read it message by "
                             "message")
        kinds = set(kinds)
        want = {cid: c.topic for cid, c in self.channels.items()
                if topic_kind(c.topic)[0] in kinds}
        if len(set(want.values())) != len(want):
            raise TraceError(f"{self.path}: two channels of one topic; read it message by message")
        datas: dict[int, list[bytes]] = {cid: [] for cid in want}
        seqs: dict[int, list[int]] = {cid: [] for cid in want}
        # by channel id, in lists (faster than a dict lookup a message); None: not wanted
        top = max(self.channels, default=0) + 1
        data_of: list[list[bytes] | None] = [datas.get(cid) for cid in range(top)]
        seq_of: list[list[int] | None] = [seqs.get(cid) for cid in range(top)]
        head, full = RECORD_HEAD.unpack_from, MESSAGE_HEAD.unpack_from
        used = self._layout_used = [False] * len(self.chunks)
        where: dict[int, list[NDArray[np.int64]]] = {cid: [] for cid in want}
        at_of: list[list[int]] = [[] for _ in range(top)]  # a chunk's offsets, record by record
        order = np.argsort(np.argsort([at for at, _ in self.chunks], kind="stable")).tolist()
        told = 0
        with open(self.path, "rb") as f:
            buf, release = view(f)
            try:
                for j in range(len(self.chunks)) if chunks is None else chunks:
                    at, length = self.chunks[j]
                    if progress is not None and at - told >= TELL:
                        progress(at)
                        told = at
                    try:  # the chunk record read, then decompressed and checked once
                        opcode, n = RECORD_HEAD.unpack_from(buf, at)
                        if opcode != Opcode.CHUNK or 9 + n != length or at + length > len(buf):
                            raise BadRecord(f"not the chunk of {length} bytes the summary has there")
                        c = Chunk.read(ExactStream(io.BytesIO(buf[at + 9:at + length])))
                        stream, size = get_chunk_data_stream(c, validate_crc=True)
                        data = stream.read(size)
                    except Exception as e:  # noqa: BLE001 (whatever damaged bytes make a parser raise)
                        raise TraceError(f"{self.path}: damaged at byte {at} ({e})") from None
                    # where the index says the messages are (checked), wanted ones alone
                    got = self._layout(buf, j, data)
                    if got is not None:
                        used[j] = True
                        for cid in want:
                            ds, ss = got.datas(data, cid)
                            datas[cid] += ds
                            seqs[cid] += ss
                            if places is not None and ds:
                                where[cid].append(got.at[cid].astype(np.int64) + (order[j] << 32))
                        continue
                    mark = {cid: len(datas[cid]) for cid in want}
                    pos = 0
                    while pos < size:
                        if size - pos >= 15:  # a message's head and ids in one read
                            opcode, n, ch, seq = full(data, pos)
                        elif size - pos >= 9:
                            (opcode, n), ch, seq = head(data, pos), 0, 0
                        else:
                            raise TraceError(f"{self.path}: damaged at byte {at} (a record "
                                             f"runs past its chunk)")
                        end = pos + 9 + n
                        if opcode == Opcode.MESSAGE and n >= 22 and ch < top:
                            d = data_of[ch]
                            if d is not None:
                                d.append(data[pos + 31:end])
                                seq_of[ch].append(seq)
                                if places is not None:
                                    at_of[ch].append(pos)
                        pos = end
                    if pos != size:
                        raise TraceError(f"{self.path}: damaged at byte {at} (a record runs "
                                         f"past its chunk)")
                    if places is not None:
                        for cid in want:
                            if len(datas[cid]) > mark[cid]:
                                where[cid].append(np.array(at_of[cid], dtype=np.int64) + (order[j] << 32))
                                at_of[cid].clear()
            finally:
                release()
        if places is not None:
            places.update({topic: where[cid] for cid, topic in want.items() if datas[cid]})
        return {topic: (datas[cid], seqs[cid]) for cid, topic in want.items() if datas[cid]}

    def _layout(self, buf: Buf, j: int, data: bytes) -> Layout | None:
        """Chunk j's Layout, off its message index (read from buf if the summary says where)."""
        if j in self._layouts:
            return self._layouts[j]
        index = self._index[j] if j < len(self._index) else None
        if index is None:
            return None
        rows: dict[int, np.ndarray] = {}
        for ch, ix in index.items():
            if not isinstance(ix, int):
                rows[ch] = ix
                continue
            try:
                r = record(buf, ix, len(buf))[0]
            except BadRecord:
                return None
            if not isinstance(r, MessageIndex) or r.channel_id != ch:
                return None
            rows[ch] = r.records  # type: ignore[assignment]
        got = layout(data, rows)
        if got is not None:
            self._layouts[j] = got
        return got

    def _datas(self, kind: str) -> list[bytes]:
        """The data of every message of this kind, each topic's in file order: by chunk
        where that reads (payloads), else message by message."""
        return self._datas_of((kind,))[kind]

    def _datas_of(self, kinds: tuple[str, ...], progress: Tell | None = None
                  ) -> dict[str, list[bytes]]:
        """_datas of several kinds in one reading of the file (each chunk decompressed and
        checked once for all of them); progress: the bytes read."""
        out: dict[str, list[bytes]] = {kind: [] for kind in kinds}
        if self.chunks:
            try:
                for topic, (datas, _) in self.payloads(kinds, progress).items():
                    out[topic_kind(topic)[0]] += datas
                return out
            except TraceError:
                out = {kind: [] for kind in kinds}
        for m in self.messages(kinds, progress=progress):
            out[m.kind].append(m.data)
        return out

    def decisions(self, datas: list[bytes] | None = None) -> NDArray[np.int8]:
        """The medium's decision per round (wire.DELIVERED, JAMMED, INCOMPLETE), -1 if none
        (off the round messages' datas when given)."""
        # a malformed one (k = -1) is shown as missing here; `replay --verify` names it
        k, code = wire.decode_rounds(self._datas("round") if datas is None else datas)
        return decided(k, code, self.rounds)

    def channel_list(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        for cid, c in sorted(self.channels.items(), key=lambda kv: kv[1].topic):
            s = self.schemas.get(c.schema_id)
            out.append({"topic": c.topic, "encoding": c.message_encoding,
                        "schema": s.name if s else "", "messages": self.counts.get(cid, 0)})
        return out


def decided(k: NDArray[np.int64], code: NDArray[np.int64], rounds: int) -> NDArray[np.int8]:
    """The decision per round of 0..rounds-1 (-1 if none) from the round messages' (k,
    decision), in file order: where a round is there twice, its last message's."""
    d = np.full(rounds, -1, dtype=np.int8)
    inside = np.flatnonzero((k >= 0) & (k < rounds))
    _, last = np.unique(k[inside][::-1], return_index=True)
    rows = inside[::-1][last]
    d[k[rows]] = code[rows]
    return d
