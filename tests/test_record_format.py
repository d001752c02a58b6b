"""The recording's bytes: what coordinator/mcapwriter.py writes is what mcap's own Writer
wrote (the same records, read alike by mcap's reader and by ours), and recordings made
before it (tests/fixtures/v1-*.mcap: written by mcap's Writer, `simulate --out` and a
lockstep `qnash up`) still read, verify, report, export and recover."""

from __future__ import annotations

import io
import random
import subprocess
from collections import defaultdict
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from qnash.coordinator.mcapwriter import McapWriter
from qnash.traces.trace import Trace
from tests.conftest import ROOT
from tests.emulation import QNASH

FIXTURES = sorted((ROOT / "tests" / "fixtures").glob("v1-*.mcap"))


def _by_mcap(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    """(sequence, log time, data) per topic, in file order, by mcap's reader."""
    out: dict[str, list] = defaultdict(list)
    with open(path, "rb") as f:
        for _, ch, m in make_reader(f).iter_messages(log_time_order=False):
            out[ch.topic].append((m.sequence, m.log_time, m.data))
    return dict(out)


def _by_trace(path: Path) -> dict[str, list[tuple[int, int, bytes]]]:
    out: dict[str, list] = defaultdict(list)
    for m in Trace(path).messages():
        out[m.topic].append((m.sequence, m.log_time, m.data))
    return dict(out)


def _write_both(bulk: bool) -> tuple[bytes, bytes]:
    """Random messages on three channels, small chunks (many flushes), by mcap's Writer
    with the options the recorder had and by ours (bulk: some in add_messages calls)."""
    rnd = random.Random(7)
    a, b = io.BytesIO(), io.BytesIO()
    ref = Writer(a, chunk_size=4096, compression=CompressionType.ZSTD, enable_data_crcs=True)
    ref.start(profile="qnash", library="qnash")
    new = McapWriter(b, chunk_size=4096, profile="qnash", library="qnash")
    new.start()
    for w in (ref, new):
        sid = w.register_schema("s", "jsonschema", b"{}")
        for topic in ("a", "b", "c"):
            w.register_channel(topic, "msgpack", sid)
        w.add_metadata("m", {"k": "v"})
    seq = 0
    for _ in range(3000):
        ch, t = rnd.randrange(1, 4), rnd.randrange(10**12)
        datas = [rnd.randbytes(rnd.randrange(0, 40)) for _ in range(rnd.choice((1, 1, 5)))]
        for d in datas:
            seq += 1
            ref.add_message(ch, log_time=t, data=d, publish_time=t, sequence=seq)
            if not bulk:
                new.add_message(ch, t, d, seq)
        if bulk:
            new.add_messages(ch, t, datas, seq - len(datas) + 1)
    for w in (ref, new):
        w.add_metadata("last", {"x": "y"})
        w.finish()
    return a.getvalue(), b.getvalue()


def test_the_writer_writes_what_mcaps_writer_writes():
    ref, new = _write_both(bulk=False)
    assert new == ref


def test_messages_in_bulk_read_as_if_written_one_by_one(tmp_path):
    """add_messages closes a chunk after the call, not inside it: other chunk boundaries,
    the same messages, statistics and metadata for both readers."""
    ref, new = _write_both(bulk=True)
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    a.write_bytes(ref)
    b.write_bytes(new)
    assert _by_mcap(b) == _by_mcap(a) == _by_trace(b)
    with open(a, "rb") as f, open(b, "rb") as g:
        ra, rb = make_reader(f), make_reader(g)
        sa, sb = ra.get_summary(), rb.get_summary()
        assert sa is not None and sb is not None
        assert sb.statistics.message_count == sa.statistics.message_count
        assert dict(sb.statistics.channel_message_counts) == dict(
            sa.statistics.channel_message_counts)
        assert [(m.name, m.metadata) for m in rb.iter_metadata()] == [
            (m.name, m.metadata) for m in ra.iter_metadata()]
    assert Trace(b).complete
    Trace(b).check()


@pytest.mark.parametrize("fixture", FIXTURES, ids=[p.stem for p in FIXTURES])
def test_a_recording_of_the_previous_writer_reads_as_before(fixture, tmp_path):
    assert _by_trace(fixture) == _by_mcap(fixture)
    for argv in (["info", str(fixture)], ["replay", str(fixture), "--verify"],
                 ["report", str(fixture), "--out", str(tmp_path / "rep")],
                 ["export", str(fixture), "--foxglove", str(tmp_path / "fox.mcap")]):
        p = subprocess.run([*QNASH, *argv], cwd=ROOT, capture_output=True, text=True,
                           timeout=300)
        assert p.returncode == 0 and "Traceback" not in p.stderr, (argv, p.stdout + p.stderr)
        if argv[0] == "info":
            assert p.stdout.splitlines()[0].endswith("(complete)"), p.stdout
    cut = tmp_path / "cut.mcap"  # a killed writer's: recover keeps what was flushed
    cut.write_bytes(fixture.read_bytes()[: fixture.stat().st_size * 6 // 10])
    p = subprocess.run([*QNASH, "recover", str(cut), "-o", str(tmp_path / "rec.mcap")], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode in (0, 1) and "Traceback" not in p.stderr, p.stdout + p.stderr
    kept = _by_trace(tmp_path / "rec.mcap")
    before = _by_mcap(fixture)
    assert kept and all(kept[t] == before[t][: len(kept[t])] for t in kept)


def test_a_new_recording_reads_alike_in_both_readers(tmp_path):
    """`simulate --out` of a run with DoS (stretches recorded in bulk) and delivered rounds:
    mcap's reader and ours read the same messages, sequence numbers 1, 2, ... in file order."""
    out = tmp_path / "r.mcap"
    p = subprocess.run([*QNASH, "simulate", "configs/paper.toml", "--rounds", "3000", "--out",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    ours, theirs = _by_trace(out), _by_mcap(out)
    assert ours == theirs
    with open(out, "rb") as f:
        seqs = [m.sequence for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert seqs == list(range(1, len(seqs) + 1))


def test_mcap_core_in_node_reads_a_new_and_a_recovered_recording(tmp_path):
    """@mcap/core's indexed reader (tests/node/read_mcap.mjs): no problem in a `simulate
    --out` recording, nor in what `recover` makes of a truncated copy."""
    import json
    import shutil

    node = shutil.which("node")
    node_dir = ROOT / "tests" / "node"
    if node is None or not (node_dir / "node_modules" / "@mcap" / "core").is_dir():
        pytest.skip("node or tests/node/node_modules missing (.ci/run installs both)")
    src, cut, rec = tmp_path / "s.mcap", tmp_path / "cut.mcap", tmp_path / "rec.mcap"
    p = subprocess.run([*QNASH, "simulate", "configs/paper.toml", "--rounds", "2000", "--out",
                        str(src)], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    p = subprocess.run([*QNASH, "recover", str(cut), "-o", str(rec)], cwd=ROOT,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode in (0, 1) and rec.exists(), p.stdout + p.stderr
    for path in (src, rec):
        p = subprocess.run([node, node_dir / "read_mcap.mjs", path], capture_output=True,
                           text=True, timeout=300, cwd=node_dir)
        assert p.returncode == 0, p.stderr
        d = json.loads(p.stdout)
        assert d["problems"] == [], d["problems"]
        assert d["messages"] == sum(len(v) for v in _by_mcap(path).values())
