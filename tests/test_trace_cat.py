"""`qnash cat`: every message of a real recording, one line each, decoded, by a real process.

The recordings are `qnash simulate --out` files (the MCAP a lockstep emulation records, made
in a second or two); a copy cut short, one with a damaged chunk and one written here with
messages that do not decode are read as a person would read them: through pipes, `| head`
and a pseudo-terminal.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import msgpack
import pytest

from tests.conftest import CONFIGS, ROOT, cli_json, one_line_exit_2, run_cli

# real processes on real recordings, about a second each: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

CONFIG = CONFIGS / "paper-nodos.toml"
# SECONDS  TOPIC  VALUE: seconds with 6 decimals, the topic padded to the longest one
LINE = re.compile(r"\s*(\d+\.\d{6})  (\S+) {2,}(\S.*)")


def simulate(path, rounds):
    p = run_cli("simulate", CONFIG, "--rounds", rounds, "--out", path, timeout=300)
    assert p.returncode == 0, p.stderr
    return path


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """300 rounds of paper-nodos: one chunk, and `info --json` of it."""
    f = simulate(tmp_path_factory.mktemp("cat") / "short.mcap", 300)
    return f, cli_json("info", f)


@pytest.fixture(scope="module")
def long(tmp_path_factory):
    """1500 rounds: several chunks, so that a cut or a damaged chunk costs messages."""
    f = simulate(tmp_path_factory.mktemp("cat") / "long.mcap", 1500)
    return f, cli_json("info", f)


def cat(*args, **kw) -> subprocess.CompletedProcess:
    return run_cli("cat", *args, timeout=120, **kw)


def lines(p: subprocess.CompletedProcess) -> list[str]:
    assert p.stdout.endswith("\n") or not p.stdout
    return p.stdout.split("\n")[:-1]


def json_lines(p: subprocess.CompletedProcess) -> list[dict]:
    out = [json.loads(ln) for ln in lines(p)]
    for d in out:
        assert list(d) == ["log_time_ns", "topic", "sequence", "data"], d
    return out


def per_topic(info: dict) -> dict[str, int]:
    return {ch["topic"]: ch["messages"] for ch in info["channels"]}


def test_every_message_one_line(short):
    f, info = short
    p = cat(f)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    got = lines(p)
    assert len(got) == info["messages"] == 4800
    seen: dict[str, int] = {}
    last = 0.0
    for ln in got:
        m = LINE.fullmatch(ln)
        assert m, ln
        seen[m[2]] = seen.get(m[2], 0) + 1
        assert float(m[1]) >= last - 0.01  # file order: (about) the order recorded
        last = max(last, float(m[1]))
        json.loads(m[3])  # the value is JSON text
    assert seen == per_topic(info)
    assert LINE.fullmatch(got[0])[1] == "0.000000"
    first = {LINE.fullmatch(ln)[2]: LINE.fullmatch(ln)[3] for ln in reversed(got)}
    assert first["qnash/default/medium/tx/1"] == "[1, 0, [0, 0, 0, 0, 0]]"
    assert first["qnash/default/coordinator/round"] == "[0, 0]"
    state = json.loads(first["qnash/default/coordinator/state/1"])
    assert state["id"] == 1 and state["k"] == 0


def test_json_lines_are_the_messages(short):
    from qnash.traces.trace import Trace

    f, info = short
    p = cat(f, "--json")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    got = json_lines(p)
    assert len(got) == info["messages"]
    want = list(Trace(f).messages())
    assert [(d["topic"], d["sequence"], d["log_time_ns"]) for d in got] == \
        [(m.topic, m.sequence, m.log_time) for m in want]
    for d, m in zip(got, want):
        if m.kind == "state":
            assert d["data"] == json.loads(m.data)
        else:
            assert d["data"] == msgpack.unpackb(m.data, raw=False)
    rounds = [d["data"] for d in got if d["topic"].endswith("/round")]
    assert rounds == [[k, 0] for k in range(300)]
    # the human form is the same messages in the same order
    human = [LINE.fullmatch(ln)[2] for ln in lines(cat(f))]
    assert human == [d["topic"] for d in got]


@pytest.mark.parametrize("expr, want", [
    ("qnash/*/coordinator/state/*", [f"qnash/default/coordinator/state/{i}" for i in range(1, 6)]),
    ("**/rx", [f"qnash/default/player/{i}/rx" for i in range(1, 6)]),
    ("qnash/default/medium/**", [f"qnash/default/medium/tx/{i}" for i in range(1, 6)]),
    ("qnash/default/coordinator/round", ["qnash/default/coordinator/round"]),
    ("qnash/**/tx/3", ["qnash/default/medium/tx/3"]),
    ("**", None),
])
def test_topic_key_expressions(short, expr, want):
    f, info = short
    counts = per_topic(info)
    want = sorted(counts) if want is None else want
    p = cat(f, "--topic", expr, "--json")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    got = json_lines(p)
    assert sorted({d["topic"] for d in got}) == sorted(want)
    assert len(got) == sum(counts[t] for t in want)


def test_topics_repeated_are_their_union(short):
    f, info = short
    p = cat(f, "--topic", "**/round", "--topic", "**/tx/1")
    assert p.returncode == 0, p.stderr
    assert {LINE.fullmatch(ln)[2] for ln in lines(p)} == {
        "qnash/default/coordinator/round", "qnash/default/medium/tx/1"}
    assert len(lines(p)) == 600


@pytest.mark.parametrize("expr, says", [
    ("***", "--topic '***': not a Zenoh key expression"),
    ("", "--topic '': empty"),
    ("qnash//medium", "--topic 'qnash//medium': not a Zenoh key expression"),
    ("qnash/**/**", "not a Zenoh key expression"),
])
def test_a_bad_key_expression(short, expr, says):
    p = cat(short[0], "--topic", expr)
    one_line_exit_2(p, "qnash cat: ", says)
    assert p.stdout == ""


def test_a_topic_that_matches_nothing_is_an_error(short):
    """A typo is not an empty recording: exit 2, naming what there is (as replay --topics)."""
    p = cat(short[0], "--topic", "qnash/default/player/*/tx", "--json")
    line = one_line_exit_2(p, "matches none of the 16 topics", "qnash/default/player/*/rx",
                           "qnash/default/coordinator/state/*", "qnash/default/medium/tx/*")
    assert p.stdout == "", line


def test_not_an_mcap(tmp_path):
    one_line_exit_2(cat(ROOT / "README.md"), "README.md: not an MCAP file")
    one_line_exit_2(cat(tmp_path / "nothing.mcap"), "does not exist")


def test_a_file_cut_short(long, tmp_path):
    """A killed writer's file (here its first 60 %): what it holds, then one line saying it
    was cut short; exit 0, as `info` and `replay --verify` of such a file."""
    f, info = long
    data = f.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 6 // 10])
    held = cli_json("info", cut)["messages"]
    for flags in ([], ["--json"]):
        p = cat(cut, *flags)
        assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
        got = lines(p)
        assert 0 < len(got) == held < info["messages"]
        if flags:
            json_lines(p)
        else:
            assert all(LINE.fullmatch(ln) for ln in got)
        note = p.stderr.strip().splitlines()
        assert len(note) == 1 and "cut short" in note[0] and f"printed the {held} messages" \
            in note[0], p.stderr


def test_a_damaged_chunk_is_skipped(long, tmp_path):
    """A flipped byte in one chunk of a finished file: every other chunk printed, then one
    line naming the damage and what it cost, exit code 1."""
    from mcap.reader import make_reader

    f, info = long
    with open(f, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    assert len(chunks) >= 3
    data = bytearray(f.read_bytes())
    c = chunks[1]
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0xFF
    bad = tmp_path / "damaged.mcap"
    bad.write_bytes(data)
    p = cat(bad)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    got = lines(p)
    assert 0 < len(got) < info["messages"]
    assert all(LINE.fullmatch(ln) for ln in got)
    note = p.stderr.strip().splitlines()
    assert len(note) == 1, p.stderr
    assert f"damaged at byte {c.chunk_start_offset}" in note[0] and "skipped" in note[0]
    assert f"printed {len(got)} messages of the {info['messages']}" in note[0]
    # past the damage: the last round is there
    assert got[-1].split()[1] == "qnash/default/coordinator/state/5"


def test_messages_that_do_not_decode(tmp_path):
    """Bytes inside msgpack, a bad msgpack message, NaN, bad JSON, another encoding: each
    still one line, never a traceback."""
    from mcap.writer import Writer

    f = tmp_path / "odd.mcap"
    with open(f, "wb") as fh:
        w = Writer(fh)
        w.start()
        tx = w.register_channel("qnash/x/medium/tx/1", "msgpack", 0)
        st = w.register_channel("qnash/x/coordinator/state/1", "json", 0)
        other = w.register_channel("/tf", "cdr", 0)
        packed = msgpack.packb([1, b"\x01\x02\x03", float("nan")], use_bin_type=True)
        for ch, t, data in ((tx, 0, packed), (tx, 1, b"\xc1 not msgpack"),
                            (st, 2, b'{"x": NaN, "k": 3}'), (st, 3, b'{"x": '),
                            (other, 4, b"\x00\x01")):
            w.add_message(ch, t * 10**9, data, t * 10**9, sequence=t)
        w.finish()
    p = cat(f)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert [LINE.fullmatch(ln)[3] for ln in lines(p)] == [
        '[1, "<3 bytes>", NaN]',
        "!undecoded (not msgpack: FormatError) " + b"\xc1 not msgpack".hex(),
        '{"x": NaN, "k": 3}',
        "!undecoded (not json: JSONDecodeError) " + b'{"x": '.hex(),
        "!undecoded (encoding 'cdr': not decoded) 0001"]
    p = cat(f, "--json")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    got = [json.loads(ln, parse_constant=lambda c: pytest.fail(f"{c} in --json"))
           for ln in lines(p)]
    assert got[0]["data"] == [1, "010203", None]
    assert got[1]["data"] is None and got[1]["undecoded"] == b"\xc1 not msgpack".hex()
    assert got[1]["error"] == "not msgpack: FormatError"
    assert got[2]["data"] == {"x": None, "k": 3}
    assert got[4]["topic"] == "/tf" and got[4]["undecoded"] == "0001"
    p = cat(f, "--topic", "/tf")  # another tool's topic (not a key) selects itself
    assert p.returncode == 0 and len(lines(p)) == 1


@pytest.mark.parametrize("flags", [[], ["--json"]])
def test_piped_into_head_ends_quietly(long, flags):
    f, _ = long
    cmd = " ".join([sys.executable, "-m", "qnash", "cat", str(f), *flags])
    p = subprocess.run(["bash", "-o", "pipefail", "-c", f"{cmd} | head -3"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    assert p.stderr == "", p.stderr
    assert len(lines(p)) == 3


def test_at_a_terminal(short):
    from tests.test_terminal import assert_clean, at_terminal, qnash

    f, _ = short
    rc, text = at_terminal(qnash("cat", f, "--topic", "**/round"), 120)
    assert_clean(rc, text)
    rounds = [ln for ln in text.lines if LINE.fullmatch(ln)]
    assert len(rounds) == len(text.lines) == 300, text
    assert rounds[-1].endswith("qnash/default/coordinator/round  [299, 0]"), rounds[-1]
