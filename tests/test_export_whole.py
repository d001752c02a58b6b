"""The export of a finished lockstep recording made channel by channel in arrays
(export._plan, McapWriter.add_many) gives the same messages as message by message: the same
channels and schemas, metadata, and every message's topic, log time, sequence number and
bytes, in the same order; anything it does not read as the recorder writes it goes message
by message, with the same result or the same one-line error."""

from __future__ import annotations

import io
import json
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from qnash import wire
from qnash.config import load
from qnash.coordinator.mcapwriter import McapWriter
from qnash.simulator.simrecord import record
from qnash.traces.export import WINDOW, _start, _Whole, export
from qnash.traces.records import TraceError
from qnash.traces.recover import rewrite
from qnash.traces.trace import Trace
from tests.conftest import CONFIGS
from tests.trace_recordings import recording


def content(path: Path) -> tuple[list, list, list]:
    """(channels with their schemas, metadata, messages in file order) of an MCAP."""
    with open(path, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s is not None
        chans = sorted((c.id, c.topic, c.message_encoding, s.schemas[c.schema_id].name,
                        s.schemas[c.schema_id].data) for c in s.channels.values())
        meta = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
        msgs = [(c.topic, m.log_time, m.publish_time, m.sequence, m.data)
                for _, c, m in r.iter_messages(log_time_order=False)]
    return chans, meta, msgs


def planned(src: Path) -> bool:
    """Whether the arrays' path makes src's export (else it goes message by message)."""
    t = Trace(src)
    return _Whole(t, _start(io.BytesIO(), t, round(WINDOW * t.config.Delta * 1e9))).run(None)


def assert_same_export(src: Path, tmp: Path) -> list:
    a, b = tmp / "whole.mcap", tmp / "each.mcap"
    ra = export(Trace(src), a, whole=True)
    rb = export(Trace(src), b, whole=False)
    assert {**ra, "file": ""} == {**rb, "file": ""}
    ca, cb = content(a), content(b)
    assert ca[0] == cb[0] and ca[1] == cb[1]
    assert len(ca[2]) == len(cb[2]) == ra["messages"]
    assert ca[2] == cb[2]
    return ca[2]


@pytest.mark.parametrize("config, rounds", [
    ("paper.toml", 700),  # delivered rounds, then jammed stretches
    ("paper-nodos.toml", 300),  # every round delivered
    ("paper-reconstructed.toml", 300),  # the separate reading: N + 1 integers a message
    ("cournot.toml", 200),  # a python game
    ("aggregative.toml", 200),  # N = 8, a path
])
def test_a_simulated_recording_exports_whole_as_message_by_message(config, rounds, tmp_path):
    src = tmp_path / "src.mcap"
    record(load(CONFIGS / config), rounds, src)
    assert planned(src)  # the arrays' path was taken
    msgs = assert_same_export(src, tmp_path)
    kinds = {topic.rsplit("/", 2)[-2] if topic[-1].isdigit() else topic.rsplit("/", 1)[-1]
             for topic, *_ in msgs}
    assert {"tx", "rx", "round", "state", "dos", "convergence"} <= kinds


@pytest.mark.parametrize("part", [1, 200_000])
def test_parts_of_the_file_at_a_time_give_the_same_messages(tmp_path, monkeypatch, part):
    """Read a chunk at a time (rounds whose states straddle two parts, messages held back
    within the window) or a few chunks at a time: as message by message."""
    import qnash.traces.export as export_module

    src = tmp_path / "src.mcap"
    record(load(CONFIGS / "paper.toml"), 20_000, src)
    assert len(Trace(src).chunks) >= 4
    monkeypatch.setattr(export_module, "PART", part)
    assert planned(src)
    assert_same_export(src, tmp_path)


@pytest.mark.slow
def test_a_real_lockstep_run_exports_whole_as_message_by_message(tmp_path_factory, tmp_path):
    """qnash up (router, coordinator, jammer, players over Zenoh): its ticks, the stop and
    the states as they came in batches."""
    src, _ = recording("paper", tmp_path_factory.getbasetemp())
    assert planned(src)
    msgs = assert_same_export(src, tmp_path)
    assert any("/tick" in topic for topic, *_ in msgs)


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    src = tmp_path_factory.mktemp("whole") / "paper.mcap"
    record(load(CONFIGS / "paper.toml"), 400, src)
    return src


def spoiled(src: Path, dst: Path, kind: str, change) -> Path:
    """src with the 50th message of this kind changed by change(data)."""
    seen = [0]

    def spoil(topic: str, data: bytes) -> bytes:
        if f"/{kind}" in topic:
            seen[0] += 1
            if seen[0] == 50:
                return change(data)
        return data
    rewrite(src, dst, message=spoil)
    return dst


@pytest.mark.parametrize("kind, change", [
    # a state whose x is written as an integer: JSON reads an int, which the loop keeps
    ("state", lambda d: json.dumps({**json.loads(d), "x": 1}).encode()),
    # a state with its keys in another order
    ("state", lambda d: json.dumps(dict(reversed(json.loads(d).items()))).encode()),
    # an rx in msgpack's non-canonical int32 for k
    ("rx", lambda d: b"\x92\xd2" + msgpack_k(d).to_bytes(4, "big") + b"\xc0"),
])
def test_what_is_not_as_the_recorder_writes_it_goes_message_by_message(
        small, tmp_path, kind, change):
    src = spoiled(small, tmp_path / "odd.mcap", kind, change)
    assert planned(src) == (kind == "rx")  # an odd rx is decoded alone, in the arrays' path
    assert_same_export(src, tmp_path)


def msgpack_k(data: bytes) -> int:
    return wire.decode_rx(data, 5, 10**6)[0]


@pytest.mark.parametrize("kind, change", [("tx", lambda d: b"\xc1"), ("state", lambda d: b"{")])
def test_a_malformed_message_is_named_as_message_by_message(small, tmp_path, kind, change):
    src = spoiled(small, tmp_path / "bad.mcap", kind, change)
    errors = []
    for whole in (True, False):
        with pytest.raises(TraceError) as e:
            export(Trace(src), tmp_path / f"out-{whole}.mcap", whole=whole)
        errors.append(str(e.value))
        assert not (tmp_path / f"out-{whole}.mcap").exists()
    assert errors[0] == errors[1] and "is malformed" in errors[0]


# -- McapWriter.add_many: the bytes of add_message on each

MESSAGE = st.tuples(st.integers(1, 3), st.integers(0, 2**40), st.binary(max_size=300),
                    st.integers(0, 2**32 - 1))


@settings(max_examples=200, deadline=None)
@given(batches=st.lists(st.lists(MESSAGE, max_size=40), max_size=6),
       chunk_size=st.sampled_from([1, 64, 500, 4096, 1 << 20]), late_channel=st.booleans())
def test_add_many_writes_the_bytes_add_message_writes(batches, chunk_size, late_channel):
    outs = []
    for many in (True, False):
        f = io.BytesIO()
        w = McapWriter(f, chunk_size=chunk_size)
        w.start()
        sid = w.register_schema("s", "jsonschema", b"{}")
        for _ in range(3):
            w.register_channel(f"t{_}", "json", sid)
        for j, batch in enumerate(batches):
            if late_channel and j == 1:  # a channel record in the open chunk, between batches
                w.register_channel("late", "json", sid)
            if many:
                w.add_many([c for c, *_ in batch], [t for _, t, _, _ in batch],
                           [d for *_, d, _ in batch], [s for *_, s in batch])
            else:
                for c, t, d, s in batch:
                    w.add_message(c, t, d, s)
        w.finish()
        outs.append(f.getvalue())
    assert outs[0] == outs[1]


def test_add_many_refuses_what_a_message_record_cannot_hold():
    w = McapWriter(io.BytesIO())
    w.start()
    with pytest.raises(ValueError, match="32 bits"):
        w.add_many([1], [0], [b""], [2**32])
    with pytest.raises(ValueError, match="differ in count"):
        w.add_many([1, 1], [0], [b""], [1])
