"""Damaged and odd files: info, replay --verify, report and recover answer in one line.

Every command on a file that is not a usable recording says so in one line on stderr naming
the file, with exit code 2 (1 for "not verified", and for recover when something was lost),
never a traceback and never a hang. recover skips a damaged chunk and keeps the rest.
"""

from __future__ import annotations

import io
import json
import os
import random
import time
import traceback
from contextlib import redirect_stderr, redirect_stdout

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import Writer

from qnash.traces.recover import rewrite
from qnash.traces.trace import Trace
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.trace_recordings import messages

# every test here runs the CLI four times or damages a real recording: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

COMMANDS = {"info": lambda out: ["info"], "verify": lambda out: ["replay", "--verify"],
            "report": lambda out: ["report", "--out", out / "report", "--force"],
            # (--force: each command runs again on the same out, for every file a test makes)
            "recover": lambda out: ["recover", "-o", out / "recovered.mcap", "--force"]}
TIMEOUT = 60  # s: every answer comes well within it; more is a hang


def record(path, rounds: int):
    return cli_json("up", CONFIGS / "paper-nodos.toml", "--rounds", rounds, "--out", path,
                    timeout=300)


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """A finished recording of 300 rounds (one chunk)."""
    out = tmp_path_factory.mktemp("damaged") / "short.mcap"
    record(out, 300)
    return out


@pytest.fixture(scope="module")
def long(tmp_path_factory):
    """A finished recording of 3000 rounds: several chunks (checked by the summary)."""
    out = tmp_path_factory.mktemp("damaged_long") / "long.mcap"
    record(out, 3000)
    with open(out, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) >= 2, f"{out}: {len(chunks)} chunk(s); the test needs several"
    return out


def summary(path):
    with open(path, "rb") as f:
        return make_reader(f).get_summary()


def answer(args, tmp_path):
    """Run the real CLI: (exit code, stdout, stderr lines), checked for what every answer
    must be: no traceback, within TIMEOUT, and one stderr line when the code is not 0."""
    t = time.monotonic()
    p = run_cli(*args, timeout=TIMEOUT)
    assert time.monotonic() - t < TIMEOUT
    lines = p.stderr.strip().splitlines()
    assert "Traceback" not in p.stderr, (args, p.stderr)
    if p.returncode != 0:
        assert len(lines) == 1, (args, p.stderr)
    return p.returncode, p.stdout, lines


def each(path, tmp_path, expect: dict, says: dict | None = None):
    """Every command on path: its exit code in expect[cmd] (a set), its stderr line naming
    the file and containing says[cmd] when given."""
    says = says or {}
    for cmd, extra in COMMANDS.items():
        rc, _, lines = answer([extra(tmp_path)[0], path, *extra(tmp_path)[1:]], tmp_path)
        assert rc in expect[cmd], (cmd, path.name, rc, lines)
        if rc != 0:
            assert path.name in lines[0], (cmd, lines)
        if cmd in says:
            assert lines and says[cmd] in lines[0], (cmd, lines)


NOT_MCAP = {c: {2} for c in COMMANDS}
NOT_QNASH = {"info": {2}, "verify": {1}, "report": {2}, "recover": {0}}


def test_an_empty_file(tmp_path):
    p = tmp_path / "empty.mcap"
    p.write_bytes(b"")
    each(p, tmp_path, NOT_MCAP, {c: "not an MCAP file" for c in COMMANDS})


def test_random_bytes_and_a_text_file(tmp_path):
    p = tmp_path / "random.mcap"
    p.write_bytes(random.Random(1).randbytes(100_000))
    each(p, tmp_path, NOT_MCAP, {c: "not an MCAP file" for c in COMMANDS})
    t = tmp_path / "notes.mcap"
    t.write_text("a text file\n" * 1000)
    each(t, tmp_path, NOT_MCAP, {c: "not an MCAP file" for c in COMMANDS})


def test_the_magic_only(tmp_path):
    p = tmp_path / "magic.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    each(p, tmp_path, NOT_QNASH, {"info": "no qnash.config metadata",
                                  "verify": "the recording has no config"})
    p.write_bytes(b"\x89MCAP0\r\n" * 2)
    each(p, tmp_path, NOT_QNASH)


def test_a_valid_mcap_that_is_not_a_qnash_recording(tmp_path):
    p = tmp_path / "other.mcap"
    with open(p, "wb") as f:
        w = Writer(f)
        w.start()
        c = w.register_channel("a/b", "json", w.register_schema("s", "jsonschema", b"{}"))
        w.add_message(c, log_time=1, data=b"{}", publish_time=1)
        w.add_metadata("other", {"k": "v"})
        w.finish()
    each(p, tmp_path, NOT_QNASH, {"info": "no qnash.config metadata",
                                  "report": "no qnash.config metadata"})


def test_a_directory_and_a_pipe(tmp_path):
    d = tmp_path / "dir.mcap"
    d.mkdir()
    each(d, tmp_path, NOT_MCAP, {c: "is a directory" for c in COMMANDS})
    fifo = tmp_path / "pipe.mcap"  # opening it would wait for a writer
    os.mkfifo(fifo)
    each(fifo, tmp_path, NOT_MCAP, {c: "not a regular file" for c in COMMANDS})


@pytest.mark.skipif(os.geteuid() == 0, reason="root reads a file whatever its permissions")
def test_an_unreadable_file(tmp_path):
    p = tmp_path / "locked.mcap"
    p.write_bytes(b"\x89MCAP0\r\n")
    p.chmod(0)
    each(p, tmp_path, NOT_MCAP)


def test_truncated_at_several_offsets(short, tmp_path):
    """A cut recording is what a killed writer leaves: cut before the config, it is not a
    recording (2); cut later, info describes it (no footer), verify checks what it holds,
    report draws it, recover rewrites it (0) -- but none of them fails badly."""
    data = short.read_bytes()
    s = summary(short)
    first = s.chunk_indexes[0].chunk_start_offset
    config = next(m for m in s.metadata_indexes if m.name == "qnash.config")
    for cut in (4, 9, 20, 40, config.offset + config.length - 1, first, first + 50,
                len(data) // 2, len(data) - 100, len(data) - 30, len(data) - 8, len(data) - 1):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        if cut < 8:
            each(p, tmp_path, NOT_MCAP, {c: "not an MCAP file" for c in COMMANDS})
        elif cut < config.offset + config.length:  # in the header or the config's record
            each(p, tmp_path, NOT_QNASH, {"info": "no qnash.config metadata"})
        else:
            each(p, tmp_path, {"info": {0}, "verify": {0, 1}, "report": {0, 2}, "recover": {0}})
            assert "no footer (run `qnash recover`)" in run_cli("info", p).stdout


def flipped(src, at: int, path, xor: int = 0x5A):
    data = bytearray(src.read_bytes())
    data[at] ^= xor
    path.write_bytes(data)
    return path


def test_one_byte_flipped_in_a_chunk(short, tmp_path):
    c = summary(short).chunk_indexes[0]
    for where, at in (("data", c.chunk_start_offset + c.chunk_length // 2),
                      ("length", c.chunk_start_offset + 4), ("opcode", c.chunk_start_offset)):
        p = flipped(short, at, tmp_path / f"chunk-{where}.mcap")
        each(p, tmp_path, {"info": {2}, "verify": {1}, "report": {2}, "recover": {1}},
             {"info": f"damaged at byte {c.chunk_start_offset}",
              "verify": "not verified: the recording is damaged",
              "report": f"damaged at byte {c.chunk_start_offset}",
              "recover": "skipped 1 damaged part"})


def test_one_byte_flipped_in_the_summary_or_the_footer(short, tmp_path):
    """The summary section is damaged, the data section whole: info, verify and report say
    so (2); recover rebuilds it from the data section, losing nothing (0)."""
    size = short.stat().st_size
    for at in (size - 300, size - 20):
        p = flipped(short, at, tmp_path / f"summary{at}.mcap")
        each(p, tmp_path, {"info": {2}, "verify": {2}, "report": {2}, "recover": {0}},
             {c: "damaged at byte" for c in ("info", "verify", "report")})
        assert cli_json("recover", p, "-o", tmp_path / "r.mcap", "--force")["lost"] is None


def test_one_byte_flipped_in_a_metadata_record(short, tmp_path):
    """Metadata records have no CRC: a flipped byte of the config shows as an altered config
    (or as not a config at all), or in its comments as nothing."""
    with open(short, "rb") as f:
        ix = next(m for m in make_reader(f).get_summary().metadata_indexes
                  if m.name == "qnash.config")
    for at in (ix.offset + 9 + 2, ix.offset + ix.length // 2, ix.offset + ix.length - 3):
        p = flipped(short, at, tmp_path / f"meta{at}.mcap", xor=0x01)
        each(p, tmp_path, {"info": {0, 2}, "verify": {0, 1, 2}, "report": {0, 2},
                           "recover": {0, 1}})


@pytest.mark.parametrize("how", ["a 50 MB string", "a 50 MB config TOML"])
def test_huge_metadata(short, tmp_path, how):
    """Read in bounded time: an extra 50 MB value changes nothing; a config TOML of 50 MB
    is not a config (at most 1 MiB), said in one line."""
    big = "#" * 50_000_000

    def grow(name, m):
        if name != "qnash.config":
            return m
        return {**m, "junk": big} if how == "a 50 MB string" else {**m, "toml": m["toml"] + big}

    p = tmp_path / "huge.mcap"
    rewrite(short, p, metadata=grow)
    if how == "a 50 MB string":
        each(p, tmp_path, {"info": {0}, "verify": {0}, "report": {0}, "recover": {0}})
    else:
        each(p, tmp_path, {"info": {2}, "verify": {1}, "report": {2}, "recover": {0}},
             {"info": "more than any config", "verify": "the recorded config is unusable",
              "report": "more than any config"})


def test_a_round_count_no_config_may_ask(short, tmp_path):
    p = tmp_path / "rounds.mcap"
    rewrite(short, p, metadata=lambda n, m: {**m, "rounds": "99999999999"}
            if n == "qnash.config" else m)
    each(p, tmp_path, {"info": {2}, "verify": {1}, "report": {2}, "recover": {0}})


# -- recover: a damaged chunk of a finished recording is skipped, the rest kept

def first_chunk(path) -> tuple[int, int, int]:
    """(offset, length, messages) of the first chunk, read by the official reader."""
    c = summary(path).chunk_indexes[0]
    with open(path, "rb") as f:
        chunk = next(r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk))
    held = sum(isinstance(r, Message) for r in breakup_chunk(chunk, validate_crc=True))
    return c.chunk_start_offset, c.chunk_length, held


def official(path) -> list:
    return [(t, lt, d) for t, _, _, lt, d in messages(path)]


@pytest.mark.parametrize("where", ["data", "length", "opcode"])
def test_recover_skips_a_damaged_first_chunk_and_keeps_the_rest(long, tmp_path, where):
    start, length, held = first_chunk(long)
    at = {"data": start + length // 2, "length": start + 5, "opcode": start}[where]
    bad = flipped(long, at, tmp_path / "bad.mcap")
    out = tmp_path / "recovered.mcap"
    rc, stdout, lines = answer(["recover", bad, "-o", out], tmp_path)
    total = summary(long).statistics.message_count
    assert rc == 1 and stdout.startswith(f"recovered {total - held} messages")
    assert lines[0].startswith(f"qnash recover: {bad}: skipped 1 damaged part (bytes {start}..")
    assert "(1 chunk)" in lines[0] and lines[0].endswith(f"{held} of {total} messages lost")
    # every later chunk's messages, exactly, in order; the file is valid and says it lacks
    assert official(out) == official(long)[held:]
    assert summary(out).statistics.message_count == total - held
    res = cli_json("info", out)
    assert res["complete"] and res["finished"] and res["lacking"]
    p = run_cli("recover", bad, "-o", tmp_path / "again.mcap", "--json")
    d = json.loads(p.stdout)
    assert p.returncode == 1 and d["lost_messages"] == held and d["of"] == total
    assert [(g["start"], g["chunks"], g["messages"]) for g in d["skipped"]] == [(start, 1, held)]


def test_recover_of_an_intact_recording_loses_nothing(long, tmp_path):
    out = tmp_path / "same.mcap"
    rc, stdout, lines = answer(["recover", long, "-o", out], tmp_path)
    assert rc == 0 and lines == [] and "(the source was already complete)" in stdout
    assert official(out) == official(long)


def test_recover_of_a_wrong_length_that_costs_nothing(long, tmp_path):
    """A chunk's length made a little longer: its records read all the same, and the next
    record is found where its fields end. Nothing is lost: exit 0, and a note of it."""
    start, length, _ = first_chunk(long)
    data = bytearray(long.read_bytes())
    data[start + 1:start + 9] = (length - 9 + 5).to_bytes(8, "little")
    bad = tmp_path / "longer.mcap"
    bad.write_bytes(data)
    out = tmp_path / "recovered.mcap"
    rc, _, lines = answer(["recover", bad, "-o", out], tmp_path)
    assert rc == 0 and len(lines) == 1 and "nothing lost" in lines[0], lines
    assert official(out) == official(long)
    p = run_cli("replay", bad, "--verify")  # the file itself is damaged all the same
    assert p.returncode == 1 and "damaged at byte" in p.stderr


def test_recover_never_calls_a_file_it_repaired_already_complete(long, tmp_path):
    """A finished file (footer and all) that recover had to repair: a damaged chunk skipped,
    a wrong length read past, a damaged summary rebuilt. It was not "already complete"."""
    start, length, _ = first_chunk(long)
    longer = bytearray(long.read_bytes())
    longer[start + 1:start + 9] = (length - 9 + 5).to_bytes(8, "little")
    (tmp_path / "longer.mcap").write_bytes(longer)
    size = long.stat().st_size
    for bad in (flipped(long, start + length // 2, tmp_path / "chunk.mcap"),
                tmp_path / "longer.mcap",
                flipped(long, size - 300, tmp_path / "summary.mcap")):
        out = tmp_path / f"{bad.stem}.recovered.mcap"
        rc, stdout, lines = answer(["recover", bad, "-o", out], tmp_path)
        assert rc in (0, 1) and lines, (bad.name, rc, lines)  # what it did is said
        assert stdout.startswith("recovered ") and "already complete" not in stdout, stdout


# -- any mutation of a real recording, through the three commands in-process

def inproc(*args) -> tuple[object, str, str]:
    """(exit code, stdout, stderr) of `qnash ARGS` run in this process, a traceback (what a
    real process would print) as code "exception"."""
    from qnash.cli import main

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            main([str(a) for a in args])
            rc = 0
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        except Exception:  # noqa: BLE001 (the property: there is none)
            rc = "exception"
            err.write("Traceback (most recent call last):\n" + traceback.format_exc())
    return rc, out.getvalue(), err.getvalue()


def mutation():
    op = st.sampled_from(["flip", "truncate", "insert", "delete"])
    return st.tuples(op, st.floats(0, 1, exclude_max=True), st.integers(1, 255),
                     st.binary(min_size=1, max_size=64), st.integers(1, 4096))


def mutate(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op, where, xor, blob, n in ops:
        if not b:
            break
        at = int(where * len(b))
        if op == "flip":
            b[at] ^= xor
        elif op == "truncate":
            del b[at:]
        elif op == "insert":
            b[at:at] = blob
        else:
            del b[at:at + n]
    return bytes(b)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops=st.lists(mutation(), min_size=1, max_size=3))
def test_any_mutation_is_answered_in_one_line(short_data, tmp_path_factory, ops):
    src, data, intact = short_data
    d = tmp_path_factory.mktemp("mutated")
    p = d / "mutated.mcap"
    p.write_bytes(mutate(data, ops))
    for cmd in (["info", p], ["replay", p, "--verify"], ["report", p, "--out", d / "r"]):
        rc, _, err = inproc(*cmd)
        assert rc in (0, 1, 2), (cmd[0], ops, rc, err)
        assert "Traceback" not in err, (cmd[0], ops, err)
        if rc != 0:
            assert len(err.strip().splitlines()) == 1, (cmd[0], ops, err)
        if cmd[0] == "replay" and rc == 0:
            # verified: the mutation missed every message (a comment, what a cut left whole)
            got = [(m.topic, m.log_time, m.data) for m in Trace(p).messages()]
            assert got == intact[:len(got)], ops


@pytest.fixture(scope="module")
def short_data(short):
    return short, short.read_bytes(), official(short)


def test_a_few_mutations_through_real_processes(short, tmp_path):
    rng = random.Random(7)
    data = short.read_bytes()
    for q in range(3):
        ops = [(rng.choice(["flip", "insert", "delete"]), rng.random(), rng.randrange(1, 256),
                rng.randbytes(8), rng.randrange(1, 100))]
        p = tmp_path / f"m{q}.mcap"
        p.write_bytes(mutate(data, ops))
        each(p, tmp_path, {"info": {0, 2}, "verify": {0, 1, 2}, "report": {0, 2},
                           "recover": {0, 1, 2}})


def test_the_real_recording_itself(short, tmp_path):
    each(short, tmp_path, {c: {0} for c in COMMANDS})


def test_a_summary_with_a_key_renamed_or_of_another_type(short, tmp_path):
    """Metadata records have no CRC: a flipped byte of the run's summary JSON renames a key
    or changes a value. Every command still answers in one line (or 0: what it reads holds)."""
    keys = list(json.loads(Trace(short).metadata["qnash.summary"]["json"])) + ["lost"]
    for key in keys:
        for how in ("renamed", "a string"):
            def change(s: dict, how: str = how, key: str = key) -> dict:
                if how == "renamed":
                    return {("X" + k if k == key else k): v for k, v in s.items()}
                return {**s, key: "x"}

            p = tmp_path / "summary.mcap"
            rewrite(short, p, metadata=lambda n, m: {**m, "json": json.dumps(change(
                json.loads(m["json"])))} if n == "qnash.summary" else m)
            for cmd in (["info", p], ["replay", p, "--verify"],
                        ["report", p, "--out", tmp_path / "r", "--force"]):
                rc, _, err = inproc(*cmd)
                assert rc in (0, 1, 2) and "Traceback" not in err, (key, how, cmd[0], err)
                if rc != 0:
                    assert len(err.strip().splitlines()) == 1, (key, how, cmd[0], err)
