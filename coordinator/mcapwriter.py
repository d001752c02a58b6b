"""An MCAP writer for many small messages, appended one at a time or many at once.

The file is what `mcap.writer.Writer` writes (chunked, zstd, CRCs of chunks, of the data
section and of the summary, message indexes, statistics, summary offsets), with the same
records in the same places; the mcap package's record classes write every record but the
two that come once per message. Why not that Writer: it spends ~5 us of Python on each
message (a Message object, a BytesIO write per field, a MessageIndex entry written field by
field), which bounded every recording (`simulate --out` of paper.toml: 1.67 M messages). Here
a message is one struct.pack of its 31-byte header and two list appends (~0.5 us), and a
chunk's message indexes are packed in one call per channel.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from typing import IO

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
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
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import MCAP0_MAGIC as MAGIC  # the format's own
from numpy.typing import NDArray

# a Message record's header: opcode, length, channel id, sequence, log time, publish time
_MESSAGE = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
# a MessageIndex record's head: opcode, length, channel id, the records' byte length
_INDEX = struct.Struct("<BQHI")
# the same header as numpy lays it out
_HEAD_DTYPE = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel", "<u2"),
                        ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])
assert _HEAD_DTYPE.itemsize == _MESSAGE.size == 31


def _end(b: RecordBuilder) -> bytes:
    """What a RecordBuilder holds, taken (mcap's end() has no annotations)."""
    return b.end()  # type: ignore[no-untyped-call, no-any-return]


def _encoded(r: Header | Metadata | DataEnd | Schema | Channel | Chunk | Footer | Attachment
             ) -> bytes:
    b = RecordBuilder()
    r.write(b)
    return _end(b)


class _Open:
    """The chunk being filled: its records, appended to one buffer (not a list of small
    byte strings: one object, and the coordinator's memory stays flat), and its indexes."""

    def __init__(self) -> None:
        self.records = bytearray()
        self.size = 0
        self.start = self.end = 0  # message log times
        self.messages = 0
        # channel id -> [log_time, offset, ...] pieces, in order: lists (add_message) and
        # arrays (add_messages)
        self.index: dict[int, list[list[int] | NDArray[np.uint64]]] = {}


class McapWriter:
    """Writes to `stream` (binary, positioned at 0) from `start` on; `finish` writes the
    summary and footer (it does not close the stream)."""

    def __init__(self, stream: IO[bytes], chunk_size: int = 1 << 20, profile: str = "",
                 library: str = "") -> None:
        self._out = stream
        self._pos = 0  # bytes written to the stream
        self._crc = 0  # of the data section so far
        self._chunk_size = chunk_size
        self._chunk = _Open()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self.message_count = 0
        self.counts: dict[int, int] = {}  # messages per channel id, in order of the first
        self._start = self._end = 0
        self._chunks = 0
        self._header = Header(profile=profile, library=library)

    def start(self, profile: str | None = None, library: str | None = None) -> None:
        """The magic and the header record (profile and library: the constructor's unless
        given): first of all."""
        h = self._header
        self._write(MAGIC)
        self._record(Header(profile=h.profile if profile is None else profile,
                            library=h.library if library is None else library))

    # -- the stream
    def _write(self, data: bytes) -> None:
        self._out.write(data)
        self._pos += len(data)
        self._crc = zlib.crc32(data, self._crc)

    def _record(self, r: Header | Metadata | DataEnd | Attachment) -> None:
        self._write(_encoded(r))

    # -- schemas and channels: records in the open chunk, as mcap's Writer places them
    def _in_chunk(self, r: Schema | Channel) -> None:
        data = _encoded(r)
        c = self._chunk
        c.records += data
        c.size += len(data)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        s = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(s)
        self._in_chunk(s)
        return s.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int,
                         metadata: dict[str, str] | None = None) -> int:
        ch = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                     schema_id=schema_id, metadata=dict(metadata or {}))
        self._channels.append(ch)
        self._in_chunk(ch)
        return ch.id

    # -- messages
    def add_message(self, channel_id: int, log_time: int, data: bytes, sequence: int,
                    publish_time: int | None = None) -> None:
        c = self._chunk
        head = _MESSAGE.pack(Opcode.MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence,
                             log_time, log_time if publish_time is None else publish_time)
        ix = c.index.get(channel_id)
        last = None if ix is None else ix[-1]
        if isinstance(last, list):
            last += (log_time, c.size)
        elif ix is None:
            c.index[channel_id] = [[log_time, c.size]]
        else:
            ix.append([log_time, c.size])
        c.records += head
        c.records += data
        c.size += 31 + len(data)
        if c.messages:
            if log_time < c.start:
                c.start = log_time
            if log_time > c.end:
                c.end = log_time
        else:
            c.start = c.end = log_time
        c.messages += 1
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        if c.size > self._chunk_size:
            self.flush()

    def add_messages(self, channel_id: int, log_time: int, datas: Sequence[bytes],
                     first_sequence: int) -> None:
        """Messages on one channel at one log time, sequence numbers from first_sequence on:
        the headers packed by numpy in one array (~0.2 us a message, against ~1 us for one
        struct.pack and two appends each)."""
        n = len(datas)
        if n == 0:
            return
        if not 0 <= first_sequence and first_sequence + n - 1 < 1 << 32:
            raise ValueError(f"sequence numbers {first_sequence}.. do not fit in 32 bits")
        c = self._chunk
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)
        starts = np.zeros(n, dtype=np.int64)
        np.cumsum(lengths[:-1] + 31, out=starts[1:])
        total = int(starts[-1] + 31 + lengths[-1])
        head = np.empty(n, dtype=_HEAD_DTYPE)
        head["opcode"], head["length"] = Opcode.MESSAGE, lengths + _MESSAGE_FIELDS
        head["channel"], head["sequence"] = channel_id, np.arange(first_sequence,
                                                                   first_sequence + n)
        head["log_time"] = head["publish_time"] = log_time
        heads = head.tobytes()
        records: list[bytes] = [b""] * (2 * n)  # header, data, header, data, ...
        records[0::2] = [heads[a:a + 31] for a in range(0, 31 * n, 31)]
        records[1::2] = datas
        ix = c.index.get(channel_id)
        if ix is None:
            ix = c.index[channel_id] = []
        ix.append(np.column_stack((np.full(n, log_time, dtype=np.uint64),
                                   (starts + c.size).astype(np.uint64))).ravel())
        c.records += b"".join(records)
        c.size += total
        if c.messages:
            c.start, c.end = min(c.start, log_time), max(c.end, log_time)
        else:
            c.start = c.end = log_time
        c.messages += n
        self.counts[channel_id] = self.counts.get(channel_id, 0) + n
        if c.size > self._chunk_size:
            self.flush()

    def add_many(self, channel_ids: Sequence[int] | NDArray[np.int64],
                 log_times: Sequence[int] | NDArray[np.int64], datas: Sequence[bytes],
                 sequences: Sequence[int] | NDArray[np.int64]) -> None:
        """add_message(channel_ids[j], log_times[j], datas[j], sequences[j]) for each j in
        order, to the same bytes (each chunk ends at the same message), a chunk's headers
        and index packed by numpy at once: ~0.3 us a message against ~2.5."""
        n = len(datas)
        if not n == len(channel_ids) == len(log_times) == len(sequences):
            raise ValueError("add_many: channel ids, log times, datas and sequences differ in count")
        if n == 0:
            return
        ch = np.asarray(channel_ids, dtype=np.int64)
        t = np.asarray(log_times, dtype=np.uint64)
        seq = np.asarray(sequences, dtype=np.int64)
        if seq.min() < 0 or seq.max() >= 1 << 32 or ch.min() < 0 or ch.max() >= 1 << 16:
            raise ValueError("add_many: a sequence number past 32 bits or a channel id past 16")
        lengths = np.fromiter(map(len, datas), dtype=np.int64, count=n)
        ends = np.cumsum(lengths + 31)  # of each record, from the first one's start
        a = 0
        while a < n:
            c = self._chunk
            before = int(ends[a - 1]) if a else 0
            # the message that takes the chunk past its size ends it (add_message's flush)
            # (at once when schema or channel records took it past already)
            b = int(np.searchsorted(ends, self._chunk_size - c.size + before, side="right"))
            b = min(max(b, a) + 1, n)
            rows = slice(a, b)
            head = np.empty(b - a, dtype=_HEAD_DTYPE)
            head["opcode"], head["length"] = Opcode.MESSAGE, lengths[rows] + _MESSAGE_FIELDS
            head["channel"], head["sequence"] = ch[rows], seq[rows]
            head["log_time"] = head["publish_time"] = t[rows]
            heads = head.tobytes()
            records: list[bytes] = [b""] * (2 * (b - a))
            records[0::2] = [heads[j:j + 31] for j in range(0, 31 * (b - a), 31)]
            records[1::2] = datas[a:b]
            offsets = (ends[rows] - (lengths[rows] + 31) - before + c.size).astype(np.uint64)
            chans, first = np.unique(ch[rows], return_index=True)
            for cid in chans[np.argsort(first)].tolist():
                mine = ch[rows] == cid
                pair = np.column_stack((t[rows][mine], offsets[mine])).ravel()
                c.index.setdefault(cid, []).append(pair)
                self.counts[cid] = self.counts.get(cid, 0) + int(mine.sum())
            c.records += b"".join(records)
            c.size += int(ends[b - 1]) - before
            lo, hi = int(t[rows].min()), int(t[rows].max())
            c.start, c.end = (min(c.start, lo), max(c.end, hi)) if c.messages else (lo, hi)
            c.messages += b - a
            if c.size > self._chunk_size:
                self.flush()
            a = b

    # -- the chunk, written
    def flush(self) -> None:
        """Writes the open chunk (if it holds a message) and its message indexes, and flushes
        the stream."""
        c = self._chunk
        if c.messages:
            data = c.records  # (zstd and crc32 take the buffer: no copy)
            compressed = zstandard.compress(data)
            chunk = Chunk(compression="zstd", data=compressed, message_start_time=c.start,
                          message_end_time=c.end, uncompressed_crc=zlib.crc32(data),
                          uncompressed_size=len(data))
            record = _encoded(chunk)
            at = self._pos
            self._write(record)
            index_start = self._pos
            offsets: dict[int, int] = {}
            blobs: list[bytes] = []
            n = 0
            for ch, pieces in c.index.items():
                body = b"".join(np.asarray(p, dtype="<u8").tobytes() for p in pieces)
                head = _INDEX.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(body), ch, len(body))
                offsets[ch] = index_start + n
                blobs += (head, body)
                n += len(head) + len(body)
            self._write(b"".join(blobs))
            self._chunk_indexes.append(ChunkIndex(
                message_start_time=c.start, message_end_time=c.end, chunk_start_offset=at,
                chunk_length=len(record), message_index_offsets=offsets,
                message_index_length=n, compression="zstd", compressed_size=len(compressed),
                uncompressed_size=len(data)))
            self._chunks += 1
            self._start = c.start if self.message_count == 0 else min(self._start, c.start)
            self._end = max(self._end, c.end)
            self.message_count += c.messages
            self._chunk = _Open()
        self._out.flush()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        at = self._pos
        self._record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=at, length=self._pos - at, name=name))

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str,
                       data: bytes) -> None:
        at = self._pos
        self._record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=at, length=self._pos - at, log_time=log_time, create_time=create_time,
            data_size=len(data), name=name, media_type=media_type))

    def finish(self) -> None:
        """The last chunk, the DataEnd record, the summary section and the footer."""
        self.flush()  # schemas or channels with no message since stay out, as in mcap's Writer
        self._record(DataEnd(data_section_crc=self._crc))
        start = self._pos
        b = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Sequence[Schema | Channel | Statistics | ChunkIndex
                                                    | AttachmentIndex | MetadataIndex]) -> None:
            g = b.count
            for r in records:
                r.write(b)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=start + g,
                                         group_length=b.count - g))

        stats = Statistics(message_count=self.message_count, schema_count=len(self._schemas),
                           channel_count=len(self._channels),
                           attachment_count=len(self._attachment_indexes),
                           metadata_count=len(self._metadata_indexes), chunk_count=self._chunks,
                           message_start_time=self._start, message_end_time=self._end,
                           channel_message_counts=dict(self.counts))
        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        offset_start = start + b.count
        for o in offsets:
            o.write(b)
        summary = _end(b)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4,
                                     start if summary else 0, offset_start), crc)
        self._out.write(summary)
        self._out.write(_encoded(Footer(summary_start=start if summary else 0,
                                        summary_offset_start=offset_start, summary_crc=crc)))
        self._out.write(MAGIC)
        self._out.flush()
