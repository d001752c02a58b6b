"""`qnash recover`: rewrite what a killed writer left into a valid MCAP.

A coordinator killed with SIGKILL leaves no footer and a torn last chunk; every chunk it
flushed before is whole. Reading records in file order up to the tear and writing them
again, with the same topics, schemas, times and sequence numbers, gives a valid file.

A damaged record (a chunk whose CRC or compression fails, a torn or unknown record, a length
that runs past the end) is skipped: reading goes on at the next record that reads (a chunk
whose CRC checks, found by scanning when the damaged length cannot be trusted), and what was
skipped is reported, with the chunks and messages it cost when the summary section says.
Channels and schemas defined in a skipped chunk are taken from the summary section.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from mcap.records import (
    Attachment,
    Channel,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
)
from mcap.writer import MCAP0_MAGIC as MAGIC

from qnash import wire
from qnash.coordinator.mcapwriter import McapWriter
from qnash.outfile import whole_file
from qnash.wire import topic_kind

from .records import Damage, Tell, TraceError, chunks_between, magic, read_records, read_summary

if TYPE_CHECKING:
    from mcap.summary import Summary

# A rewrite may change or drop (None) a message, (topic, data) -> data | None, or a metadata
# record, (name, map) -> map | None. Tests use this to tamper with recordings.
MessageFn = Callable[[str, bytes], bytes | None]
MetadataFn = Callable[[str, dict[str, str]], dict[str, str] | None]


def rewrite(src: Path, dst: Path, message: MessageFn | None = None,
            metadata: MetadataFn | None = None, force: bool = True,
            progress: Tell | None = None) -> dict[str, Any]:
    """Copy every whole record of src into a new MCAP at dst, skipping what does not read;
    returns what was copied, what was skipped and, in one line, what that lost (None: nothing).
    progress(offset): how far into src the copy has come (read_records)."""
    finished = magic(src) == MAGIC  # one-line TraceError if src is not an MCAP at all
    out = {"messages": 0, "channels": 0, "metadata": 0, "attachments": 0, "complete": False}
    last = -1  # the last round the medium decided
    schemas: dict[int, int] = {}  # id in src -> id in dst
    channels: dict[int, tuple[int, str]] = {}
    summary, bad_summary = None, None
    if finished:
        with open(src, "rb") as f:
            try:
                summary = read_summary(f, data_end=False)  # it only marks where that ends
            except TraceError as e:  # the data section may be whole all the same
                bad_summary = str(e)
    s = summary[0] if summary else None
    known = () if s is None else (
        [c.chunk_start_offset for c in s.chunk_indexes] + [m.offset for m in s.metadata_indexes]
        + [cast("tuple[Summary, int, int]", summary)[1]])  # s is not None: nor is summary
    skipped: list[Damage] = []
    after: dict[int, int] = {}  # messages the index records after a skip name, by skip
    read = orphans = 0  # messages read on a known channel, and on none
    # dst appears only when whole (and an error or Ctrl-C midway leaves nothing)
    with open(src, "rb") as f, whole_file(Path(dst), force) as g:
        w = McapWriter(g)
        started, seen, pending = False, 0, None

        def schema(r: Schema) -> int:
            if r.id not in schemas:
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            return schemas[r.id]

        def channel(r: Channel) -> None:
            if r.id in channels:
                return
            if r.schema_id not in schemas and s is not None and r.schema_id in s.schemas:
                schema(s.schemas[r.schema_id])  # it too was defined in a skipped chunk
            cid = w.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, 0),
                                     r.metadata)
            channels[r.id] = (cid, r.topic)
            out["channels"] += 1

        for r in read_records(f, skipped=skipped, known=known,
                              data_end=summary[1] if summary else None, progress=progress):
            if len(skipped) > seen:  # what follows a skip may be its chunk's message indexes
                seen, pending = len(skipped), len(skipped) - 1
            if isinstance(r, MessageIndex):
                if pending is not None:
                    after[pending] = after.get(pending, 0) + len(r.records)
                continue
            pending = None
            if isinstance(r, Header):
                if not started:
                    w.start(r.profile, r.library)
                    started = True
                continue
            if not started:  # the header did not read: keep the writer sane
                w.start("qnash", "qnash recover")
                started = True
            if isinstance(r, Schema):
                schema(r)
            elif isinstance(r, Channel):
                channel(r)
            elif isinstance(r, Message):
                if r.channel_id not in channels and s is not None and r.channel_id in s.channels:
                    channel(s.channels[r.channel_id])  # defined in a skipped chunk
                if r.channel_id not in channels:
                    orphans += 1  # defined in a skipped chunk, and nowhere else
                    continue
                read += 1
                cid, topic = channels[r.channel_id]
                data = message(topic, r.data) if message else r.data
                if data is None:
                    continue
                w.add_message(cid, r.log_time, data, r.sequence, r.publish_time)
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
            elif isinstance(r, (DataEnd, Footer)):
                out["complete"] = finished or isinstance(r, Footer)
        if not started:
            w.start("qnash", "qnash recover")
        w.finish()
        gaps: list[dict[str, Any]] = []
        for q, d in enumerate(skipped):
            chunks, held_ = chunks_between(f, s.chunk_indexes, d.start, d.end) if s else (None, after.get(q))
            meta = sum(d.start <= m.offset < d.end for m in s.metadata_indexes) if s else None
            gaps.append({"start": d.start, "end": d.end, "why": d.why, "kind": d.kind,
                         "chunks": chunks, "messages": held_ if d.kind == "skipped" else 0,
                         "metadata": meta if d.kind == "skipped" else 0})
    total = s.statistics.message_count if s is not None and s.statistics is not None else None
    if total is not None:
        lost = max(0, total - read)
    elif all(g["messages"] is not None for g in gaps):
        lost = orphans + sum(g["messages"] for g in gaps)
    else:
        lost = None
    res = {**out, "last_round": last if last >= 0 else None, "skipped": gaps,
           "lost_messages": lost, "of": total, "summary_damaged": bad_summary}
    return {**res, **describe(src, res)}


def describe(src: Path, res: dict[str, Any]) -> dict[str, str | None]:
    """{"lost": one line of what the rewrite lost, "note": one line of what did not read
    though nothing was lost}, each None if there is nothing to say. Lost: messages (or an
    unknown number of them), metadata in a skipped part (or maybe: no summary to say), or a
    CRC saying that some record changed."""
    gaps = res["skipped"]
    skipped = [g for g in gaps if g["kind"] == "skipped"]
    lost, meta = res["lost_messages"], sum(g["metadata"] or 0 for g in skipped)
    unsure = any(g["metadata"] is None for g in skipped)
    is_lost = (lost is None or lost > 0 or meta > 0 or unsure
               or any(g["kind"] == "crc" for g in gaps))
    if not gaps:
        if is_lost:
            return {"lost": f"{src}: {lost} messages lost (on channels defined in what did not "
                            "read)", "note": None}
        note = res["summary_damaged"] and (f"{res['summary_damaged']}; the data section is "
                                           "whole: nothing lost, the summary rebuilt")
        return {"lost": None, "note": note or None}
    parts = [f"bytes {g['start']}..{g['end']}"
             + (f" ({g['chunks']} chunk{'s' if g['chunks'] != 1 else ''})" if g["chunks"] else "")
             + f": {g['why']}" for g in gaps[:3]]
    if len(gaps) > 3:
        parts.append(f"and {len(gaps) - 3} more")
    what = (f"skipped {len(skipped)} damaged part{'s' if len(skipped) != 1 else ''}" if skipped
            else "damaged")
    of = f" of {res['of']}" if res["of"] is not None else ""
    if not is_lost:
        return {"lost": None, "note": f"{src}: {what} ({'; '.join(parts)}); nothing lost "
                                      f"({res['messages']}{of} messages copied)"}
    cost = ("an unknown number of messages lost" if lost is None else f"{lost}{of} messages lost")
    cost += (f", and {meta} metadata record{'s' if meta != 1 else ''}" if meta else
             ", and maybe metadata" if unsure else "")
    return {"lost": f"{src}: {what} ({'; '.join(parts)}), {cost}", "note": None}


def recover(src: Path, dst: Path, force: bool = True, progress: Tell | None = None
            ) -> dict[str, Any]:
    """Everything that was flushed, as a valid file; `complete` says whether src had its
    footer. Without force, not over a `dst` that another writer finished meanwhile.
    progress(offset): how far into src the copy has come."""
    if Path(src).resolve() == Path(dst).resolve():
        raise ValueError(f"-o {dst}: would overwrite the recording being read")
    return rewrite(src, dst, force=force, progress=progress)
