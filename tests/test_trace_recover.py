"""A coordinator killed with SIGKILL mid-run: `qnash recover` makes its file valid again."""

import json
import os
import re
import signal
import struct

import msgpack
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from qnash import wire
from qnash.traces.recover import rewrite
from qnash.up import free_port
from qnash.wire import BATCH, STRETCH, topic_kind
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.emulation import start, stop, wait_for
from tests.trace_recordings import RUNS, messages, official_reader_check, recording, round_of

# every test here reads a real run killed mid-way: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def killed(tmp_path_factory):
    """The MCAP of a lockstep run whose coordinator was SIGKILLed a few seconds in."""
    out = tmp_path_factory.mktemp("killed") / "killed.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    bus = ["--connect", ep]
    router = start("router", "--listen", ep)
    coord = start("coordinator", CONFIGS / "paper-nodos.toml", *bus, "--out", out,
                  "--rounds", 100000, stderr=-1, text=True)
    others = [start("jammer", *bus)] + [start("player", "--id", i, *bus) for i in range(1, 6)]
    try:
        wait_for(lambda: "all 5 players" in coord.stderr.readline(), 60, "the run to start")
        # let a few flushes (one per second) reach the file, then kill mid-chunk
        wait_for(lambda: out.stat().st_size > 200_000, 60, "a couple of flushed chunks")
        coord.send_signal(signal.SIGKILL)
        assert coord.wait(10) == -signal.SIGKILL
    finally:
        stop([coord, *others, router])
    return out


KINDS = ("tx", "rx", "state", "round")
NEED = {("round", None)} | {(kind, i) for kind in ("rx", "state") for i in range(1, 6)}
TX = {("tx", i) for i in range(1, 6)}


def rounds_in_order(path):
    """(k, (kind, player), delivered?) of each tx, rx, state and decision, in the order written."""
    for _topic, kind, i, _t, data in messages(path):
        if kind in KINDS:
            yield (round_of(kind, data), (kind, i),
                   kind == "round" and msgpack.unpackb(data)[1] == wire.DELIVERED)


def whole(have: dict, delivered: set, k: int) -> bool:
    """Every message of round k: 5 rx, 5 states, the decision and, if delivered, 5 tx (a round
    of DoS may lack tx: a stretch is closed on its first round's)."""
    return k in have and have[k] - TX == NEED and (k not in delivered or TX <= have[k])


def held_rounds(path) -> int:
    """Rounds 0..K-1 for which every message is in the file."""
    have, delivered = {}, set()
    for k, what, d in rounds_in_order(path):
        have.setdefault(k, set()).add(what)
        if d:
            delivered.add(k)
    k = 0
    while whole(have, delivered, k):
        k += 1
    return k


def longest_tail(path) -> tuple[int, int, int]:
    """Of the prefixes of a recording's tx, rx, state and decision messages in the order
    written (what a killed writer may leave), the one that reaches furthest past its first
    incomplete round: (its length, that round, the last round it holds)."""
    have, delivered, first, top, best = {}, set(), 0, -1, (0, 0, -1)
    for n, (k, what, d) in enumerate(rounds_in_order(path), start=1):
        have.setdefault(k, set()).add(what)
        if d:
            delivered.add(k)
        top = max(top, k)
        while whole(have, delivered, first):
            first += 1
        if top - first > best[2] - best[1]:
            best = (n, first, top)
    return best


def test_the_killed_file_has_no_footer_but_its_flushed_chunks_are_whole(killed):
    with open(killed, "rb") as f:
        with pytest.raises(McapError):
            make_reader(f).get_summary()  # no footer: the official seeking reader gives up


def flushed(path) -> list:
    """What the official stream reader gets out of a torn file before the tear."""
    out = []
    with open(path, "rb") as f:
        try:
            for _, channel, m in NonSeekingReader(f).iter_messages(log_time_order=False):
                out.append((channel.topic, m.log_time, m.sequence, m.data))
        except McapError:
            pass
    return out


def test_recover_writes_a_valid_mcap_with_every_round_up_to_the_last_flush(killed, tmp_path):
    out = tmp_path / "recovered.mcap"
    res = cli_json("recover", killed, "-o", out)
    with open(out, "rb") as f:
        r = make_reader(f)
        s = r.get_summary()
        assert s is not None
        assert {m.name for m in r.iter_metadata()} == {"qnash.config", "qnash.dos"}
        got = [(c.topic, m.log_time, m.sequence, m.data)
               for _, c, m in r.iter_messages(log_time_order=False)]
    assert got == flushed(killed) and len(got) == res["messages"] == s.statistics.message_count
    # states arrive in batches of up to BATCH rounds, behind the medium's decisions
    assert official_reader_check(out, 5) >= res["last_round"] - BATCH
    decided = sorted(msgpack.unpackb(d)[0] for t, kind, _, _, d in messages(out) if kind == "round")
    assert decided == list(range(len(decided))) and decided[-1] == res["last_round"] > 100
    assert not res["complete"]
    # a torn tail is not damage: nothing skipped, nothing said on stderr, exit 0
    assert res["skipped"] == [] and res["lost"] is None and res["note"] is None
    p = run_cli("recover", killed, "-o", tmp_path / "again.mcap")
    assert p.returncode == 0 and p.stderr == ""


def test_the_recovered_file_verifies_for_the_rounds_it_holds(killed, tmp_path):
    out = tmp_path / "recovered.mcap"
    cli_json("recover", killed, "-o", out)
    k = held_rounds(out)
    p = run_cli("replay", out, "--verify")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"verified {k} rounds of 100000: the run was cut short")
    info = cli_json("info", out)
    assert info["complete"] and not info["finished"] and info["error_final"] is not None


def test_info_and_verify_read_the_killed_file_itself(killed):
    info = cli_json("info", killed)
    assert not info["complete"] and not info["finished"] and info["recorded_rounds"] > 100
    p = run_cli("info", killed)
    assert "no footer (run `qnash recover`)" in p.stdout
    out = json.loads(run_cli("replay", killed, "--verify", "--json").stdout)
    assert out["verified"] and not out["complete"] and out["rounds"] == held_rounds(killed)


DOS_ROUNDS = 60000  # paper.toml is 98 % DoS: a lockstep run of this many takes some 20 s


@pytest.fixture(scope="module")
def killed_dos(tmp_path_factory):
    """The MCAP of `qnash up configs/paper.toml` (lockstep, stretches of DoS closed in one
    notice each) whose coordinator was SIGKILLed 40 % into the run."""
    from qnash import wire
    from qnash.bus import open_session

    d = tmp_path_factory.mktemp("killed_dos")
    out, log = d / "killed.mcap", d / "up.log"
    with open(log, "wb") as f:
        up = start("up", CONFIGS / "paper.toml", "--lockstep", "--rounds", DOS_ROUNDS,
                   "--out", out, stdout=-1, stderr=f)
    try:
        said = wait_for(lambda: re.search(r"router on (\S+); pids: .*coordinator (\d+)",
                                          log.read_text()), 60, "qnash up's pids")
        endpoint, coordinator = said.group(1), int(said.group(2))
        top = [-1]  # the last round the medium closed, as the test's own session sees it

        def on_round(s):
            top[0] = max(top[0], wire.decode_round(s.payload.to_bytes())[0])

        with open_session(connect=[endpoint]) as session:
            sub = session.declare_subscriber(wire.round_key("default"), on_round)
            wait_for(lambda: top[0] >= DOS_ROUNDS * 4 // 10, 120, "40 % of the rounds")
            os.kill(coordinator, signal.SIGKILL)
            sub.undeclare()
        up.communicate(timeout=60)  # it sees the coordinator gone and stops everyone
        assert up.returncode != 0, log.read_text()
    finally:
        stop([up])
    return out


def test_a_killed_run_with_dos_stretches_recovers_and_verifies(killed_dos, tmp_path):
    # The last flush may hold a stretch's decisions (up to STRETCH rounds in one notice)
    # while the players' states trail by up to BATCH rounds: all legitimate.
    out = tmp_path / "recovered.mcap"
    res = cli_json("recover", killed_dos, "-o", out)
    assert not res["complete"] and res["last_round"] > DOS_ROUNDS // 10
    k = held_rounds(out)
    p = run_cli("replay", out, "--verify")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"verified {k} rounds of {DOS_ROUNDS}: the run was cut short")
    assert k > 0


def test_a_hole_far_before_the_end_of_a_killed_run_still_fails(killed_dos, tmp_path):
    last = cli_json("recover", killed_dos, "-o", tmp_path / "whole.mcap")["last_round"]
    hole = last - STRETCH - BATCH - 3000  # thousands of rounds before the end
    assert hole > 0

    def drop(topic, data):  # player 3's state of one round, nothing else
        return None if topic_kind(topic) == ("state", 3) and json.loads(data)["k"] == hole else data

    bad = tmp_path / "hole.mcap"
    rewrite(killed_dos, bad, message=drop)
    p = run_cli("replay", bad, "--verify")
    assert p.returncode == 1, p.stdout
    assert p.stderr.strip().endswith(f"recorded, but round {hole} is incomplete"), p.stderr


def test_a_recording_cut_where_it_runs_furthest_past_its_first_incomplete_round_verifies(
        tmp_path_factory, tmp_path):
    # the write order of a real lockstep run with DoS, cut where a killed writer could have
    # left it with the most rounds after the first incomplete one: a stretch's decisions are
    # in, its states (and up to BATCH rounds of states before it) not yet
    src, _ = recording("paper", tmp_path_factory.getbasetemp())
    n, k, top = longest_tail(src)
    assert 2 + BATCH < top - k <= STRETCH + BATCH

    def cut(topic, data):
        if seen[0] >= n:
            return None
        seen[0] += topic_kind(topic)[0] in KINDS
        return data

    seen, out = [0], tmp_path / "cut.mcap"
    rewrite(src, out, message=cut, metadata=lambda name, m: None if name == "qnash.summary" else m)
    assert held_rounds(out) == k
    p = run_cli("replay", out, "--verify")
    assert p.returncode == 0, p.stderr
    assert p.stdout.startswith(f"verified {k} rounds of {RUNS['paper'][1]}: the run was cut short")


def test_damage_in_a_killed_file_is_skipped_and_said(killed_dos, tmp_path):
    """A flipped byte in the second chunk of a killed writer's file: the other chunks are
    copied, the skip is said in one line (exit 1); info and verify name the damaged byte."""
    data = bytearray(killed_dos.read_bytes())
    starts, at = [], 8  # the whole chunks, walked by their record headers (opcode, length)
    while len(starts) < 2 and at + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, at)
        if opcode == 0x06 and at + 9 + length <= len(data):
            starts.append(at)
        at += 9 + length
    assert len(starts) == 2, "the killed file has fewer than two whole chunks"
    data[starts[1] + 200] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data)
    whole = cli_json("recover", killed_dos, "-o", tmp_path / "whole.mcap")["messages"]
    p = run_cli("recover", bad, "-o", tmp_path / "out.mcap", "--json")
    res = json.loads(p.stdout)
    assert p.returncode == 1 and res["messages"] < whole and res["messages"] > 0
    [gap] = res["skipped"]
    assert gap["start"] == starts[1] and gap["messages"] == whole - res["messages"]
    assert p.stderr.strip().splitlines() == [f"qnash recover: {res['lost']}"]
    assert f"skipped 1 damaged part (bytes {starts[1]}.." in p.stderr
    for args, code in ((["info"], 2), (["replay", "--verify"], 1)):
        q = run_cli(args[0], bad, *args[1:])
        assert q.returncode == code and f"damaged at byte {starts[1]}" in q.stderr, q.stderr
