"""MCAP records read from bytes: each whole within the length it declares, a chunk's
records only once its CRC checks, a damaged record found and named by its byte offset
(Damage) and reading resynced at the next record that reads; the summary section, and
what a summary says chunks hold. The raw layer under traces/trace.py's Trace and
`qnash recover`."""

from __future__ import annotations

import io
import mmap
import os
import re
import stat
import struct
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

from qnash.errors import BAD_INPUT, QnashError


class TraceError(QnashError, ValueError, exit_code=BAD_INPUT):
    """The file is not a readable qnash recording; str() is one line naming what is wrong."""


# -- records, each read whole within the length it declares

# what a record is read from: the file mapped (mmap) or read (bytes)
Buf: TypeAlias = bytes | mmap.mmap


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


class BadRecord(Exception):
    """The record at an offset does not read."""


class _Torn(BadRecord):
    """The record at an offset runs past the end of the file."""


class ExactStream(ReadDataStream):
    """A record's fields, each read whole: a field longer than what is left is damage."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise EndOfFile()
        return data


def record(buf: Buf, pos: int, limit: int, records: bool = True
           ) -> tuple[McapRecord, list[Message | Channel | Schema] | None, int, int]:
    """(record, the records inside it if it is a chunk, its end, where its fields end) of the
    record at pos, read from buf[pos:limit] only: _Torn if it runs past limit, else BadRecord if it
    does not read (a chunk: its compression, its CRC, or, unless not `records`, a record
    inside it)."""
    if limit - pos < 9:
        raise _Torn(f"{limit - pos} bytes left, a record header needs 9")
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    if opcode not in RECORDS:
        raise BadRecord(f"no record has opcode 0x{opcode:02x}")
    kind = Opcode(opcode).name.lower().replace("_", " ")
    end = pos + 9 + length
    if end > limit:
        cls = _Torn if length < MAX_RECORD else BadRecord
        raise cls(f"a {kind} record of {length} bytes, {limit - pos - 9} left in the file")
    if opcode == Opcode.MESSAGE_INDEX:  # a chunk has one per channel: read in one go
        return _message_index(buf, pos, end)
    s = ExactStream(io.BytesIO(buf[pos + 9:end]))
    try:
        r: McapRecord = (Message.read(s, length) if opcode == Opcode.MESSAGE
                         else RECORDS[opcode].read(s))
        inner = None
        if opcode == Opcode.CHUNK:
            c = cast(Chunk, r)  # RECORDS[Opcode.CHUNK] is Chunk
            if c.uncompressed_size > MAX_RECORD:
                raise ValueError(f"uncompressed size {c.uncompressed_size}")
            if records:
                inner = breakup(c)
            else:
                get_chunk_data_stream(c, validate_crc=True)
    except Exception as e:  # noqa: BLE001 (whatever damaged bytes make a parser raise)
        raise BadRecord(f"{kind} record: {type(e).__name__}: {e}".rstrip(": ")) from None
    return r, inner, end, pos + 9 + s.count


def _message_index(buf: Buf, pos: int, end: int) -> tuple[MessageIndex, None, int, int]:
    """record()'s answer for the MessageIndex record at pos (ending at end): its entries
    unpacked by one struct call, not two mcap reads each."""
    if end - pos < 9 + 6:
        raise BadRecord("message index record: EndOfFile")
    channel, size = struct.unpack_from("<HI", buf, pos + 9)
    if size % 16 or pos + 15 + size > end:
        raise BadRecord(f"message index record: {size} bytes of entries in {end - pos - 15}")
    # (log time, offset) rows, as an array: len() and iteration as the list mcap makes
    rows = np.frombuffer(buf, "<u8", count=size // 8, offset=pos + 15).reshape(-1, 2).copy()
    return MessageIndex(channel, rows), None, end, pos + 15 + size  # type: ignore[arg-type]


RECORD_HEAD = struct.Struct("<BQ")
_MESSAGE = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
MESSAGE_HEAD = struct.Struct("<BQHI")  # a message record's opcode, length, channel, sequence


def breakup(chunk: Chunk) -> list[Message | Channel | Schema]:
    """The records of a chunk whose CRC checks: its messages, channels and schemas (others
    skipped), as mcap's breakup_chunk gives them, each read within the length it declares.
    A loop of struct reads: mcap's reader spends ~4 us of Python on each message."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size)
    if len(data) != size:
        raise ValueError(f"the chunk holds {len(data)} bytes, not {size}")
    out: list[Message | Channel | Schema] = []
    add, head, message = out.append, RECORD_HEAD.unpack_from, _MESSAGE.unpack_from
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
                ExactStream(io.BytesIO(data[body:end]))))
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


def _plausible(buf: Buf, pos: int, limit: int) -> bool:
    """Whether a record header (or the end of the file) is at pos."""
    if pos == limit:
        return True
    if limit - pos < 9:
        return False
    opcode, length = struct.unpack_from("<BQ", buf, pos)
    return opcode in RECORDS and length < MAX_RECORD


def _resync(buf: Buf, start: int, limit: int, known: Iterable[int] = (),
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
            except BadRecord:
                i += 1
        if m is None:
            return None
        try:
            r, _, end, used = record(buf, at, limit)
        except BadRecord:
            pass
        else:  # what comes to its length exactly: a chunk (its CRC checked), a DataEnd,
            # or past the damaged record's end, anything followed by a record header
            if used == end and (isinstance(r, Chunk) or (isinstance(r, DataEnd) and end - at == 13)
                                or (after is not None and at >= after
                                    and _plausible(buf, end, limit))):
                return at
        q = at + 1


def view(f: BinaryIO) -> tuple[Buf, Callable[[], None]]:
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


def crc_of(buf: Buf, start: int, end: int, crc: int = 0) -> int:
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
    buf, release = view(f)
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
            except BadRecord as e:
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
                if r.data_section_crc and not skipped and crc_of(buf, 0, pos) != r.data_section_crc:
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
    buf, release = view(f)
    try:
        size = len(buf)
        at = size - len(MAGIC) - FOOTER_SIZE
        if at < len(MAGIC) or buf[at + FOOTER_SIZE:] != MAGIC:
            return None
        try:
            footer, _, _, _ = record(buf, at, size - len(MAGIC))
            if not isinstance(footer, Footer):
                raise BadRecord(f"a {type(footer).__name__} record where the footer should be")
            start = footer.summary_start
            if start == 0:
                return None
            if not len(MAGIC) + 13 <= start <= at:
                raise BadRecord(f"the summary section would start at byte {start}")
            if footer.summary_crc and crc_of(buf, start, at + 25) != footer.summary_crc:
                raise BadRecord("the summary section's CRC does not match")
        except BadRecord as e:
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
                    raise BadRecord("no DataEnd record before the summary section")
                crc = end.data_section_crc
        except BadRecord as e:
            raise TraceError(f"{name}: damaged at byte {pos} (the summary section: {e})") from None
        return s, start - 13, crc
    finally:
        release()


def chunks_between(f: BinaryIO, chunk_indexes: Iterable[ChunkIndex], start: int, end: int
         ) -> tuple[int, int | None]:
    """(chunks, messages) that a summary's chunk indexes put in bytes [start, end) of f, the
    messages counted in each chunk's message index records (None if one does not read)."""
    buf, release = view(f)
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
                except BadRecord:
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
