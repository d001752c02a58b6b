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
import math
import mmap
import os
import re
import stat
import struct
import tomllib
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple, Protocol, TypeAlias, cast

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC as MAGIC  # the format's own
from numpy.typing import NDArray

from qnash import wire
from qnash.config import MAX_CONFIG, Config, ConfigError, game_origin, parse
from qnash.coordinator import summary as run_summary
from qnash.errors import BAD_INPUT, QnashError
from qnash.recording import CONFIG, DOS, FOXGLOVE, SUMMARY
from qnash.wire import topic_kind


class TraceError(QnashError, ValueError, exit_code=BAD_INPUT):
    """The file is not a readable qnash recording; str() is one line naming what is wrong."""


class Msg(NamedTuple):
    topic: str
    kind: str  # tick | tx | rx | round | state | "" (not a qnash message)
    player: int | None  # I of .../tx/I, .../player/I/rx, .../state/I
    log_time: int  # ns
    sequence: int
    data: bytes


# -- records, each read whole within the length it declares

# what a record is read from: the file mapped (mmap) or read (bytes)
_Buf: TypeAlias = bytes | mmap.mmap


class _RecordClass(Protocol):
    """A record class of mcap: its static read(stream) (Message's, read(stream, length))."""

    def read(self, *args: Any, **kwargs: Any) -> McapRecord: ...


RECORDS: dict[int, _RecordClass] = {
    Opcode.ATTACHMENT: Attachment, Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    Opcode.CHANNEL: Channel, Opcode.CHUNK: Chunk, Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer, Opcode.HEADER: Header,
    Opcode.MESSAGE: Message, Opcode.MESSAGE_INDEX: MessageIndex, Opcode.METADATA: Metadata,
    Opcode.METADATA_INDEX: MetadataIndex, Opcode.SCHEMA: Schema,
    Opcode.STATISTICS: Statistics, Opcode.SUMMARY_OFFSET: SummaryOffset}
MAX_RECORD = 1 << 32  # the mcap reader's own limit: a longer record is a damaged length
# Where a record may start when reading resyncs after damage: an opcode and a length < 2^40.
HEAD = re.compile(rb"[\x01-\x0f].{5}\x00\x00\x00", re.DOTALL)
FOOTER_SIZE = 9 + 20
# A reading tells its progress (bytes of the file read) when it has read this much more: a
# bounded number of calls (~4 a MB), never one a message
TELL = 1 << 18
Tell: TypeAlias = Callable[[int], None]  # progress(the bytes of the file read so far)


class Damage(NamedTuple):
    """Bytes [start, end) of a file that did not read, and why; reading went on at end."""
    start: int
    end: int
    why: str
    # skipped: bytes [start, end) were skipped; length: a record's length was wrong, but its
    # fields and what follows read (nothing skipped); crc: all read, but the data section's
    # CRC says that some byte changed
    kind: str = "skipped"


class _Bad(Exception):
    """The record at an offset does not read."""


class _Torn(_Bad):
    """The record at an offset runs past the end of the file."""


class _Exact(ReadDataStream):
    """A record's fields, each read whole: a field longer than what is left is damage."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def record(buf: _Buf, pos: int, limit: int, records: bool = True
           ) -> tuple[McapRecord, list[Message | Channel | Schema] | None, int, int]:
    """(record, the records inside it if it is a chunk, its end, where its fields end) of the
    record at pos, read from buf[pos:limit] only: _Torn if it runs past limit, else _Bad if it
    does not read (a chunk: its compression, its CRC, or, unless not `records`, a record
    inside it)."""
    if limit - pos < 9:
        raise _Torn(f"{limit - pos} bytes left, a record header needs 9")
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    if opcode not in RECORDS:
        raise _Bad(f"no record has opcode 0x{opcode:02x}")
    kind = Opcode(opcode).name.lower().replace("_", " ")
    end = pos + 9 + length
    if end > limit:
        cls = _Torn if length < MAX_RECORD else _Bad
        raise cls(f"a {kind} record of {length} bytes, {limit - pos - 9} left in the file")
    if opcode == Opcode.MESSAGE_INDEX:  # a chunk has one per channel: read in one go
        return _message_index(buf, pos, end)
    s = _Exact(io.BytesIO(buf[pos + 9:end]))
    try:
        r: McapRecord = (Message.read(s, length) if opcode == Opcode.MESSAGE
                         else RECORDS[opcode].read(s))
        inner = None
        if opcode == Opcode.CHUNK:
            c = cast(Chunk, r)  # RECORDS[Opcode.CHUNK] is Chunk
            if c.uncompressed_size > MAX_RECORD:
                raise ValueError(f"uncompressed size {c.uncompressed_size}")
            if records:
                inner = _breakup(c)
            else:
                get_chunk_data_stream(c, validate_crc=True)
    except Exception as e:  # noqa: BLE001 (whatever damaged bytes make a parser raise)
        raise _Bad(f"{kind} record: {type(e).__name__}: {e}".rstrip(": ")) from None
    return r, inner, end, pos + 9 + s.count


def _message_index(buf: _Buf, pos: int, end: int) -> tuple[MessageIndex, None, int, int]:
    """record()'s answer for the MessageIndex record at pos (ending at end): its entries
    unpacked by one struct call, not two mcap reads each."""
    if end - pos < 9 + 6:
        raise _Bad("message index record: EndOfFile")
    channel, size = struct.unpack_from("<HI", buf, pos + 9)
    if size % 16 or pos + 15 + size > end:
        raise _Bad(f"message index record: {size} bytes of entries in {end - pos - 15}")
    # (log time, offset) rows, as an array: len() and iteration as the list mcap makes
    rows = np.frombuffer(buf, "<u8", count=size // 8, offset=pos + 15).reshape(-1, 2).copy()
    return MessageIndex(channel, rows), None, end, pos + 15 + size  # type: ignore[arg-type]


_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_HEAD_MESSAGE = struct.Struct("<BQHI")  # a message record's opcode, length, channel, sequence


def _breakup(chunk: Chunk) -> list[Message | Channel | Schema]:
    """The records of a chunk whose CRC checks: its messages, channels and schemas (others
    skipped), as mcap's breakup_chunk gives them, each read within the length it declares.
    A loop of struct reads: mcap's reader spends ~4 us of Python on each message."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size)
    if len(data) != size:
        raise ValueError(f"the chunk holds {len(data)} bytes, not {size}")
    out: list[Message | Channel | Schema] = []
    add, head, message = out.append, _HEAD.unpack_from, _MESSAGE.unpack_from
    pos = 0
    while pos < size:
        if size - pos < 9:
            raise ValueError(f"a record header at chunk byte {pos} runs past the chunk")
        opcode, length = head(data, pos)
        body, end = pos + 9, pos + 9 + length
        if end > size:
            raise ValueError(f"a record of {length} bytes at chunk byte {pos} runs past the chunk")
        if opcode == Opcode.MESSAGE:
            if length < 22:
                raise ValueError(f"a message record of {length} bytes at chunk byte {pos}")
            ch, seq, log_time, publish_time = message(data, body)
            add(Message(ch, log_time, data[body + 22:end], publish_time, seq))
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            # fields past the known ones are a later version's: skipped, as the spec says
            add((Channel if opcode == Opcode.CHANNEL else Schema).read(
                _Exact(io.BytesIO(data[body:end]))))
        pos = end
    return out


class Layout(NamedTuple):
    """Where a chunk's messages are, off its message index records, checked against its
    bytes: per channel, their offsets (in file order) and lengths; the chunk's first and last
    log time."""
    at: dict[int, np.ndarray]
    length: dict[int, np.ndarray]
    first: int
    last: int

    def datas(self, data: bytes, channel: int) -> tuple[list[bytes], list[int]]:
        at = self.at.get(channel)
        if at is None:
            return [], []
        start, end = (at + 31).tolist(), (at + 9 + self.length[channel]).tolist()
        return [data[a:b] for a, b in zip(start, end)], _field(data, at, 11, 4).tolist()


def _field(data: bytes, at: np.ndarray, offset: int, width: int) -> np.ndarray:
    """The little-endian unsigned field at each offset + `offset` of data (width 2, 4, 8):
    the bytes gathered in one take, then viewed as integers."""
    u8 = np.frombuffer(data, dtype=np.uint8)
    rows = np.lib.stride_tricks.sliding_window_view(u8, width)[at + offset]
    return np.ascontiguousarray(rows).view(f"<u{width}")[:, 0].astype(np.uint64)


def layout(data: bytes, index: dict[int, np.ndarray]) -> Layout | None:
    """The Layout of a chunk's data (its CRC checked) given its message index (channel ->
    (log time, offset) rows), when the index accounts for every byte of it: a message record
    at each offset, of that channel and log time, end to end. None otherwise (a channel or
    schema record inside, an index lost with a torn tail): read it record by record."""
    size = len(data)
    index = {ch: rows for ch, rows in index.items() if len(rows)}
    if not index:
        return None
    rows = np.concatenate(list(index.values())).astype(np.uint64)
    channel = np.repeat(np.array(list(index), dtype=np.uint64), [len(r) for r in index.values()])
    order = np.argsort(rows[:, 1], kind="stable")
    at, times, channel = rows[order, 1], rows[order, 0], channel[order]
    if int(at[-1]) > size - 31:
        return None
    i = at.astype(np.intp)
    length = _field(data, i, 1, 8)
    if not ((np.frombuffer(data, dtype=np.uint8)[i] == Opcode.MESSAGE).all()
            and (length >= 22).all() and int(at[0]) == 0
            and (_field(data, i, 9, 2) == channel).all() and (_field(data, i, 15, 8) == times).all()
            and (at[1:] == at[:-1] + np.uint64(9) + length[:-1]).all()
            and int(at[-1] + np.uint64(9) + length[-1]) == size):
        return None
    pos = {ch: i[channel == ch] for ch in index}
    return Layout(pos, {ch: length[channel == ch].astype(np.intp) for ch in index},
                  int(times.min()), int(times.max()))


def _plausible(buf: _Buf, pos: int, limit: int) -> bool:
    """Whether a record header (or the end of the file) is at pos."""
    if pos == limit:
        return True
    if limit - pos < 9:
        return False
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    return opcode in RECORDS and length < MAX_RECORD


def _resync(buf: _Buf, start: int, limit: int, known: Iterable[int] = (),
            after: int | None = None) -> int | None:
    """The first offset >= start at which reading can go on after damage: a record at an
    offset the summary names (known), or one that reads to exactly its length: a chunk whose
    CRC checks, the DataEnd record, or, from `after` on (past the end the damaged record
    declares), any record followed by a record header. None: nothing reads after start."""
    known = sorted(k for k in set(known) if start <= k < limit)
    q, i = start, 0
    while True:
        m = HEAD.search(buf, q, limit)
        at = m.start() if m else limit
        while i < len(known) and known[i] <= at:
            try:
                record(buf, known[i], limit)
                return known[i]
            except _Bad:
                i += 1
        if m is None:
            return None
        try:
            r, _, end, used = record(buf, at, limit)
        except _Bad:
            pass
        else:  # what comes to its length exactly: a chunk (its CRC checked), a DataEnd,
            # or past the damaged record's end, anything followed by a record header
            if used == end and (isinstance(r, Chunk) or (isinstance(r, DataEnd) and end - at == 13)
                                or (after is not None and at >= after
                                    and _plausible(buf, end, limit))):
                return at
        q = at + 1


def _view(f: BinaryIO) -> tuple[_Buf, Callable[[], None]]:
    """The whole file as a read-only buffer (mapped, not read), and how to let it go."""
    try:
        size = os.fstat(f.fileno()).st_size
        if size:
            m = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ)
            return m, m.close
    except (AttributeError, OSError, ValueError, io.UnsupportedOperation):
        pass
    f.seek(0)
    return f.read(), lambda: None


def _crc(buf: _Buf, start: int, end: int, crc: int = 0) -> int:
    for a in range(start, end, 1 << 22):
        crc = zlib.crc32(buf[a:min(end, a + (1 << 22))], crc)
    return crc


def read_records(f: BinaryIO, strict: bool = False, skipped: list[Damage] | None = None,
                 known: Sequence[int] = (), data_end: int | None = None,
                 whole: list[tuple[int, int]] | None = None, progress: Tell | None = None
                 ) -> Iterator[McapRecord]:
    """Every record of the data section in file order, to its DataEnd (or Footer) record.

    Each record is read whole, a chunk's records yielded only once its CRC checks; at the
    DataEnd record, the data section's CRC is checked. A record that runs past the end of the
    file is the torn tail a killed writer leaves: it ends the iteration quietly, unless strict
    (a finished file, where nothing may be torn) or a chunk that reads comes later (then its
    length was damaged). Any other record that does not read is damage: TraceError naming
    its byte, or, given a list `skipped`, a Damage noted there and reading goes on at the next
    record that reads (a chunk whose CRC checks, or an offset in `known`). data_end: where
    the summary says the DataEnd record is (nothing after it is read). Given a list `whole`,
    a chunk is yielded itself (its CRC checked), not its records, and (offset, length)
    appended there. progress(offset): how far reading has come, every TELL bytes or so."""
    name = getattr(f, "name", "the file")
    buf, release = _view(f)
    try:
        limit = len(buf) if data_end is None else min(len(buf), data_end + 13)
        if buf[:len(MAGIC)] != MAGIC:
            raise TraceError(f"{name}: not an MCAP file")
        prev = pos = natural = told = len(MAGIC)  # natural: where the last record's fields ended
        while pos < limit:
            if progress is not None and pos - told >= TELL:
                progress(pos)
                told = pos
            try:
                r, inner, end, used = record(buf, pos, limit, records=whole is None)
            except _Bad as e:
                # A length too long for its record hides the records it overlaps: look again
                # from where that record's fields ended (first of all, right there).
                start = natural if natural < pos else pos + 1
                fits = struct.unpack_from("<Q", buf, pos + 1)[0] if limit - pos >= 9 else None
                after = pos + 9 + fits if fits is not None and pos + 9 + fits <= limit else None
                nxt = _resync(buf, start, limit, (*known, natural) if natural < pos else known,
                              after)
                if nxt is None and not strict and (
                        isinstance(e, _Torn) or not buf[pos:limit].strip(b"\0")):
                    return  # what a killed writer left (or a crash: zeros past the last write)
                if nxt == natural < pos:
                    why = (f"the record at byte {prev} declares {pos - prev - 9} bytes, its fields "
                           f"take {natural - prev - 9}")
                    d, what = Damage(prev, natural, why, "length"), f"damaged at byte {prev}"
                else:
                    d = Damage(min(pos, natural), limit if nxt is None else nxt, str(e))
                    what = f"damaged at byte {pos}"
                if skipped is None:
                    raise TraceError(f"{name}: {what} ({d.why})") from None
                skipped.append(d)
                if nxt is None:
                    return
                prev = pos = natural = nxt
                continue
            if whole is not None and isinstance(r, Chunk):
                whole.append((pos, end - pos))
            yield from (inner if inner is not None else (r,))
            if isinstance(r, DataEnd):
                if r.data_section_crc and not skipped and _crc(buf, 0, pos) != r.data_section_crc:
                    why = ("the data section's CRC does not match: a record outside the chunks "
                           "(metadata, an index, the header) changed")
                    if skipped is None:
                        raise TraceError(f"{name}: damaged ({why})")
                    skipped.append(Damage(0, pos, why, "crc"))
                return
            if isinstance(r, Footer):
                return
            prev, natural, pos = pos, used, end
        if strict:
            why = "the file ends before its data section does"
            if skipped is None:
                raise TraceError(f"{name}: damaged at byte {pos} ({why})")
            skipped.append(Damage(pos, limit, why))
    finally:
        release()


def read_summary(f: BinaryIO, data_end: bool = True) -> tuple[Summary, int, int] | None:
    """(the summary section, where the data section ends (its DataEnd record), the data
    section's CRC) of a finished file, checked against the footer's CRC; None if the file has
    no summary. TraceError if it is damaged (or, unless not data_end, its DataEnd record)."""
    name = getattr(f, "name", "the file")
    buf, release = _view(f)
    try:
        size = len(buf)
        at = size - len(MAGIC) - FOOTER_SIZE
        if at < len(MAGIC) or buf[at + FOOTER_SIZE:] != MAGIC:
            return None
        try:
            footer, _, _, _ = record(buf, at, size - len(MAGIC))
            if not isinstance(footer, Footer):
                raise _Bad(f"a {type(footer).__name__} record where the footer should be")
            start = footer.summary_start
            if start == 0:
                return None
            if not len(MAGIC) + 13 <= start <= at:
                raise _Bad(f"the summary section would start at byte {start}")
            if footer.summary_crc and _crc(buf, start, at + 25) != footer.summary_crc:
                raise _Bad("the summary section's CRC does not match")
        except _Bad as e:
            raise TraceError(f"{name}: damaged at byte {at} (the footer: {e})") from None
        s, pos = Summary(), start
        try:
            while pos < at:
                r, _, pos, _ = record(buf, pos, at)
                if isinstance(r, Statistics):
                    s.statistics = r
                elif isinstance(r, Schema):
                    s.schemas[r.id] = r
                elif isinstance(r, Channel):
                    s.channels[r.id] = r
                elif isinstance(r, ChunkIndex):
                    s.chunk_indexes.append(r)
                elif isinstance(r, MetadataIndex):
                    s.metadata_indexes.append(r)
                elif isinstance(r, AttachmentIndex):
                    s.attachment_indexes.append(r)
            pos, crc = start - 13, 0
            if data_end:
                end, _, _, _ = record(buf, pos, start)
                if not isinstance(end, DataEnd):
                    raise _Bad("no DataEnd record before the summary section")
                crc = end.data_section_crc
        except _Bad as e:
            raise TraceError(f"{name}: damaged at byte {pos} (the summary section: {e})") from None
        return s, start - 13, crc
    finally:
        release()


def chunks_between(f: BinaryIO, chunk_indexes: Iterable[ChunkIndex], start: int, end: int
         ) -> tuple[int, int | None]:
    """(chunks, messages) that a summary's chunk indexes put in bytes [start, end) of f, the
    messages counted in each chunk's message index records (None if one does not read)."""
    buf, release = _view(f)
    try:
        messages: int | None
        chunks, messages = 0, 0
        for c in chunk_indexes:
            if not start <= c.chunk_start_offset < end:
                continue
            chunks += 1
            for at in c.message_index_offsets.values():
                try:
                    r: McapRecord | None = record(buf, at, len(buf))[0]
                except _Bad:
                    r = None
                if not isinstance(r, MessageIndex) or messages is None:
                    messages = None
                    continue
                messages += len(r.records)
        return chunks, messages
    finally:
        release()


def magic(path: Path) -> bytes:
    """The file's last 8 bytes, after checking that it starts as an MCAP file does."""
    try:
        if not stat.S_ISREG(os.stat(path).st_mode):  # a pipe would block the open
            raise TraceError(f"{path}: not a regular file, so not a recording")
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
            buf, release = _view(f)
            try:
                for ix in s.metadata_indexes:
                    try:
                        m, _, end, _ = record(buf, ix.offset, self.data_end)
                        if not isinstance(m, Metadata) or m.name != ix.name:
                            raise _Bad(f"no {ix.name} metadata record there")
                    except _Bad as e:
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
                take(_breakup(chunk))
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
            buf, release = _view(f)
            try:
                if self.data_crc and _crc(buf, 0, self.data_end) == self.data_crc:
                    return
                for at, length in self.chunks:
                    try:
                        c, _, end, _ = record(buf, at, self.data_end, records=False)
                        if not isinstance(c, Chunk) or end - at != length:
                            raise _Bad(f"not the chunk of {length} bytes the summary has there")
                    except _Bad as e:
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
        head, full = _HEAD.unpack_from, _HEAD_MESSAGE.unpack_from
        used = self._layout_used = [False] * len(self.chunks)
        where: dict[int, list[NDArray[np.int64]]] = {cid: [] for cid in want}
        at_of: list[list[int]] = [[] for _ in range(top)]  # a chunk's offsets, record by record
        order = np.argsort(np.argsort([at for at, _ in self.chunks], kind="stable")).tolist()
        told = 0
        with open(self.path, "rb") as f:
            buf, release = _view(f)
            try:
                for j in range(len(self.chunks)) if chunks is None else chunks:
                    at, length = self.chunks[j]
                    if progress is not None and at - told >= TELL:
                        progress(at)
                        told = at
                    try:  # the chunk record read, then decompressed and checked once
                        opcode, n = _HEAD.unpack_from(buf, at)
                        if opcode != Opcode.CHUNK or 9 + n != length or at + length > len(buf):
                            raise _Bad(f"not the chunk of {length} bytes the summary has there")
                        c = Chunk.read(_Exact(io.BytesIO(buf[at + 9:at + length])))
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

    def _layout(self, buf: _Buf, j: int, data: bytes) -> Layout | None:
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
            except _Bad:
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


def info(trace: Trace, progress: Tell | None = None) -> dict[str, Any]:
    """What is inside a recording: config, rounds, DoS share, players, channels, outcome;
    progress: the bytes read of the messages, when the summary does not say enough."""
    trace.check()
    cfg, table = trace.config, trace.config_table
    s = trace.summary or {}  # a finished run's summary saves reading the messages
    final_known = _numbers(s.get("x_final"), cfg.n) and all(
        k in s and (s[k] is None or _numbers(s[k])) for k in ("theta_final", "error_final"))
    # what the summary does not say is read off the messages, in one reading of the file
    need = (() if _counts(s.get("decisions")) else ("round",)) + (() if final_known
                                                                  else ("state",))
    datas = trace._datas_of(need, progress) if need else {}
    if "round" not in datas:
        decisions = s["decisions"]
    else:
        decisions = wire.tally(trace.decisions(datas["round"]))
    recorded = sum(decisions.values())
    jammed = cfg.jammed(trace.rounds)
    if final_known:
        x_final, theta, error = s["x_final"], s["theta_final"], s["error_final"]
    else:
        x_final, theta, error = _final(trace, cfg, datas["state"])
    return {
        "file": str(trace.path), "bytes": trace.path.stat().st_size,
        "complete": trace.complete, "finished": trace.summary is not None,
        "lacking": lacking(trace, cfg.n),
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
        "start_ns": trace.start_ns, "end_ns": trace.end_ns,
        "chunks": len(trace.chunks) if trace.complete else None,
        "compression": sorted(c or "none" for c in trace.compressions),
        "made_by": made_by(trace),
    }


def made_by(trace: Trace) -> str | None:
    """What wrote the file: "export" (qnash export, a Foxglove view), "simulate" (simulate
    --out: one process, the in-memory medium), "emulation" (up or a coordinator: a run over
    Zenoh); None when nothing says (a killed writer's file has no summary)."""
    if FOXGLOVE in trace.metadata:
        return "export"
    s = trace.summary
    if s is None:
        return None
    return "simulate" if s.get("simulated") else "emulation"


def _counts(d: object) -> bool:
    """Whether a summary's decisions are a count of each kind, as the coordinator writes."""
    return (isinstance(d, dict) and d.keys() == set(wire.DECISIONS.values())
            and all(type(v) is int and v >= 0 for v in d.values()))


def _numbers(v: object, n: int | None = None) -> bool:
    """Whether v is a number (n None) or a list of n numbers, as the coordinator writes."""
    if n is None:
        return type(v) in (int, float)
    return isinstance(v, list) and len(v) == n and all(type(x) in (int, float) for x in v)


def lacking(trace: Trace, n: int) -> str | None:
    """What a finished recording lacks, in one line (None: nothing): what the run's summary
    says it lost, else what the message counts show (every round has one decision, and one
    rx and one state per player)."""
    from qnash.coordinator.summary import describe_lost

    s = trace.summary
    if s is None:
        return None  # cut short: said otherwise
    if s.get("lost"):
        try:
            return describe_lost(s["lost"])
        except (AttributeError, KeyError, TypeError) as e:
            raise TraceError(f"{trace.path}: {SUMMARY}'s lost is not what the coordinator writes "
                             f"({type(e).__name__}: {e})") from None
    rounds = trace.rounds
    per: dict[tuple[str, int | None], int] = {}
    for cid, c in trace.channels.items():
        kind, i = topic_kind(c.topic)
        if kind in ("round", "rx", "state"):
            per[kind, i] = per.get((kind, i), 0) + trace.counts.get(cid, 0)
    short: list[tuple[str, int | None, int]] = [(kind, None, per.get((kind, None), 0))
                                                for kind in ("round",)]
    short += [(kind, i, per.get((kind, i), 0)) for kind in ("rx", "state")
              for i in range(1, n + 1)]
    parts = [f"{rounds - c} {kind}{'s' if kind != 'rx' else ''}"
             + (f" of player {i}" if i else "") for kind, i, c in short if c < rounds]
    return "; ".join(parts) + " missing" if parts else None


# the id and k a state record starts with (wire.state_record); anything else is parsed whole
_STATE_HEAD = re.compile(rb'^\{"id": (\d+), "k": (\d+),', re.MULTILINE)
_STATE_HEAD_BYTES = 40  # ids and rounds of up to 10 digits each; longer: parsed whole


def _final(trace: Trace, cfg: Config, datas: list[bytes] | None = None
           ) -> tuple[list[float] | None, float | None, float | None]:
    """x, theta and ||x - x*|| after the last round every player reported (off the state
    messages' datas when given). Only that round's states are parsed; the others' ids and
    rounds are read off their records' first bytes (a file of a killed writer: every state
    is read, once)."""
    datas = trace._datas("state") if datas is None else datas
    # the first bytes of each record are enough for its id and k (the pattern is anchored
    # at each line, so only that much is searched: 65 MB of records are 17 MB of heads)
    joined = b"\n".join([d[:_STATE_HEAD_BYTES] for d in datas]) if datas else b""
    heads = _STATE_HEAD.findall(joined) if datas else []
    if len(heads) != len(datas) or joined.count(b"\n") != len(datas) - 1:
        return _final_each(datas, cfg)
    n = cfg.n
    ids = np.array([i for i, _ in heads]).astype(np.int64)
    ks = np.array([k for _, k in heads]).astype(np.int64)
    ok = (ids >= 1) & (ids <= n)
    pairs = np.unique(ks[ok] * (n + 1) + ids[ok])
    rounds, per = np.unique(pairs // (n + 1), return_counts=True)
    full = np.setdiff1d(rounds[per == n], ks[~ok])  # a stranger's id spoils its round
    if not len(full):
        return None, None, None
    last = int(full.max())
    return _final_each([datas[j] for j in np.flatnonzero(ks == last)], cfg)


def _final_each(datas: list[bytes], cfg: Config
                ) -> tuple[list[float] | None, float | None, float | None]:
    last: dict[int, dict[int, dict[str, Any]]] = {}
    for data in datas:
        try:
            st = wire.decode_state_record(data)
            last.setdefault(st["k"], {})[st["id"]] = st
        except (ValueError, KeyError, TypeError):
            continue  # `replay --verify` names a malformed message
    ids = set(range(1, cfg.n + 1))
    full = [k for k, by in last.items() if by.keys() == ids]
    if not full:
        return None, None, None
    by = last[max(full)]
    x = [by[i]["x"] for i in range(1, cfg.n + 1)]
    err = run_summary.error(x, cfg.game.x_star)  # the bits the coordinator's summary has
    return x, by[1]["theta"], err if math.isfinite(err) else None
