"""A recording read off its chunks' message index records (no object per message) reads as it
does record by record: a finished file, a killed writer's torn copy cut at several places, and
one whose message index was altered (the check of the index against the chunk's bytes takes
it record by record then)."""

from __future__ import annotations

import struct

import pytest
from mcap.writer import MCAP0_MAGIC

from qnash.traces import info as I
from qnash.traces import trace as T
from tests.conftest import CONFIGS, run_cli


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    out = tmp_path_factory.mktemp("index") / "paper.mcap"
    p = run_cli("simulate", CONFIGS / "paper.toml", "--rounds", 20000, "--out", out)
    assert p.returncode == 0, p.stderr
    return out


def reading(path):
    """What the readers built on Trace see: counts, times, channels, decisions, the last
    whole round's x and info's table."""
    tr = T.Trace(path)
    d = I.info(tr)
    del d["file"]
    payloads = tr.payloads(("tick", "tx", "rx", "state", "round"))  # every message, by topic
    return (tr.complete, tr.counts, tr.start_ns, tr.end_ns,
            sorted(c.topic for c in tr.channels.values()), tr.decisions().tolist(),
            I._final(tr, tr.config), d, payloads), tr


def record_by_record(path, monkeypatch):
    with monkeypatch.context() as m:
        m.setattr(T, "layout", lambda data, index: None)  # no chunk read off its index
        got, tr = reading(path)
    assert not any(tr._layout_used)
    return got


def torn(src, dst, share: float):
    data = src.read_bytes()
    dst.write_bytes(data[:int(len(data) * share)])
    return dst


def message_index_at(path) -> int:
    """The offset of the first message index record (after the first chunk)."""
    buf = path.read_bytes()
    pos = len(MCAP0_MAGIC)
    while True:
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        if opcode == 0x07:
            return pos
        pos += 9 + length


@pytest.mark.parametrize("share", [None, 0.4, 0.7, 0.97])
def test_read_off_the_index_as_record_by_record(recording, tmp_path, monkeypatch, share):
    path = recording if share is None else torn(recording, tmp_path / "torn.mcap", share)
    fast, tr = reading(path)
    assert any(tr._layout_used), "no chunk was read off its index"
    assert fast == record_by_record(path, monkeypatch)
    if share is not None:
        assert not fast[0] and fast[1]  # torn, and it holds messages


def test_an_altered_index_is_not_believed(recording, tmp_path, monkeypatch):
    path = torn(recording, tmp_path / "altered.mcap", 0.7)
    at = message_index_at(path)
    data = bytearray(path.read_bytes())
    # the first entry's offset (after opcode, length, channel id, the entries' size and
    # its log time) moved by one message record's worth
    (offset,) = struct.unpack_from("<Q", data, at + 9 + 2 + 4 + 8)
    struct.pack_into("<Q", data, at + 9 + 2 + 4 + 8, offset + 40)
    path.write_bytes(bytes(data))
    fast, tr = reading(path)
    assert tr._layout_used[0] is False and any(tr._layout_used[1:])
    assert fast == record_by_record(path, monkeypatch)
