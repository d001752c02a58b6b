"""`qnash recover`: rewrite what a killed writer left into a valid MCAP.

A coordinator killed with SIGKILL leaves no footer and a torn last chunk; every chunk it
flushed before is whole. Reading records in file order up to the tear and writing them
again, with the same topics, schemas, times and sequence numbers, gives a valid file.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from mcap.records import Attachment, Channel, Footer, Header, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from qnash import wire

from .trace import magic, read_records, topic_kind

# A rewrite may change or drop (None) a message, (topic, data) -> data | None, or a metadata
# record, (name, map) -> map | None. Tests use this to tamper with recordings.
MessageFn = Callable[[str, bytes], bytes | None]
MetadataFn = Callable[[str, dict], dict | None]


def rewrite(src: Path, dst: Path, message: MessageFn | None = None,
            metadata: MetadataFn | None = None) -> dict:
    """Copy every whole record of src into a new MCAP at dst; returns what was copied."""
    magic(src)  # one-line TraceError if src is not an MCAP at all
    out = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0, "complete": False}
    last = -1  # the last round the medium decided
    schemas: dict[int, int] = {}  # id in src -> id in dst
    channels: dict[int, tuple[int, str]] = {}
    part = Path(dst).with_name(Path(dst).name + ".part")  # dst appears only when whole
    with open(src, "rb") as f, open(part, "wb") as g:
        w = Writer(g, compression=CompressionType.ZSTD)
        started = False
        for r in read_records(f):
            if isinstance(r, Header):
                w.start(profile=r.profile, library=r.library)
                started = True
                continue
            if not started:  # cannot happen after a valid magic, but keep the writer sane
                w.start(profile="qnash", library="qnash recover")
                started = True
            if isinstance(r, Schema) and r.id not in schemas:
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and r.id not in channels:
                cid = w.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, 0),
                                         r.metadata)
                channels[r.id] = (cid, r.topic)
                out["channels"] += 1
            elif isinstance(r, Message) and r.channel_id in channels:
                cid, topic = channels[r.channel_id]
                data = message(topic, r.data) if message else r.data
                if data is None:
                    continue
                w.add_message(cid, log_time=r.log_time, data=data, publish_time=r.publish_time,
                              sequence=r.sequence)
                out["messages"] += 1
                if topic_kind(topic)[0] == "round":
                    try:
                        k = wire.decode_round(data)[0]
                    except wire.WireError:
                        continue  # copied all the same; it just does not count as a round
                    last = max(last, k)
            elif isinstance(r, Metadata):
                m = metadata(r.name, dict(r.metadata)) if metadata else dict(r.metadata)
                if m is not None:
                    w.add_metadata(r.name, m)
                    out["metadata"] += 1
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
                out["attachments"] += 1
            elif isinstance(r, Footer):
                out["complete"] = True
        if not started:
            w.start(profile="qnash", library="qnash recover")
        w.finish()
    part.replace(dst)
    return {**out, "last_round": last if last >= 0 else None}


def recover(src: Path, dst: Path) -> dict:
    """Everything that was flushed, as a valid file; `complete` says whether src was whole."""
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"-o {dst}: would overwrite the recording being read")
    return rewrite(src, dst)
