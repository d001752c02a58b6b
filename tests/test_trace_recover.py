"""A coordinator killed with SIGKILL mid-run: `qnash recover` makes its file valid again."""

import json
import signal

import msgpack
import pytest
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader

from coordinator.up import free_port
from players.process import BATCH
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.emulation import start, stop, wait_for
from tests.trace_recordings import messages, official_reader_check, round_of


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


def held_rounds(path) -> int:
    """Rounds 0..K-1 for which every message (5 tx, 5 rx, 5 states, decision) is in the file."""
    have = {}
    for topic, kind, i, t, data in messages(path):
        if kind in ("tx", "rx", "state", "round"):
            have.setdefault(round_of(kind, data), set()).add((kind, i))
    full = {("round", None)} | {(kind, i) for kind in ("tx", "rx", "state") for i in range(1, 6)}
    k = 0
    while have.get(k) == full:
        k += 1
    return k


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
