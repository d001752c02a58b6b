"""The rule of the recorder, with real processes: a recording is complete, or the run says
what it lacks. And the first contact: nothing hangs, nothing of a run outlives it."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time

import msgpack
import pytest

from tests.conftest import CONFIGS, run_cli
from tests.emulation import (
    alive,
    assert_same_result,
    assert_whole,
    simulate,
    start,
    verify,
    wait_for,
)

# every test here runs real processes end to end: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

NODOS, PAPER = CONFIGS / "paper-nodos.toml", CONFIGS / "paper.toml"


class Hogs:
    """A few bounded busy loops beside a test: the machine is shared, so are laptops."""

    def __init__(self, n: int = 3, seconds: float = 600):
        code = f"import time\nend = time.time() + {seconds}\nwhile time.time() < end: pass\n"
        self.procs = [subprocess.Popen([sys.executable, "-c", code]) for _ in range(n)]

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def up_json(*args, env=None, timeout=900) -> tuple[int, dict | None, str]:
    p = run_cli("up", *args, "--json", timeout=timeout,
                env=None if env is None else {**os.environ, **env})
    lines = p.stdout.strip().splitlines()
    return p.returncode, (json.loads(lines[-1]) if lines else None), p.stderr


def test_lost_states_end_the_run_with_lost_and_exit_1(tmp_path):
    """Player 3 never delivers its states of rounds 500..600, not even when asked again."""
    out = tmp_path / "cut.mcap"
    rc, r, err = up_json(NODOS, "--rounds", 1500, "--out", out,
                         env={"QNASH_FAULT_STATE_CUT": "3:500-600"})
    assert rc == 1, err
    assert r["lost"] == {"player3": {"state": {"count": 101,
                                               "first_rounds": [500, 501, 502, 503, 504]}}}
    assert "qnash up: the recording" in err and "is incomplete: 101 states of player 3" in err
    assert_same_result(r, simulate(NODOS, 1500))  # the run itself was fine
    info = run_cli("info", out)
    assert "(incomplete: 101 states of player 3" in info.stdout.splitlines()[0]
    assert "complete)" not in info.stdout.splitlines()[0].replace("incomplete", "")
    v = verify(out)
    assert v.returncode == 1
    assert "round 500, player 3: no state of player 3 recorded" in v.stderr
    assert "config altered" not in v.stderr
    rep = run_cli("report", out, "--out", tmp_path / "rep")
    assert rep.returncode == 0, rep.stderr
    assert "warning: the figures stop at round 500 of 1500" in rep.stdout


def test_states_lost_once_are_asked_for_again_and_the_recording_verifies(tmp_path):
    """The first sending of rounds 1000..1500 of player 3 is lost: at the end the coordinator
    asks again, the player recomputes them from its history, and the file is whole (the
    states recorded out of order, far beyond verify's look-ahead, join their rounds)."""
    out = tmp_path / "once.mcap"
    rc, r, err = up_json(PAPER, "--rounds", 30000, "--out", out,
                         env={"QNASH_FAULT_STATE_CUT": "3:1000-1500:once"})
    assert rc == 0, err
    assert "lost" not in r
    assert r["repaired"] == {"player3": 501}
    assert "player 3: sent 501 state(s) again from round 1000" in err
    assert_same_result(r, simulate(PAPER, 30000))
    assert_whole(out, 30000)


@pytest.mark.slow
def test_quick_start_beside_cpu_hogs_records_everything(tmp_path):
    """The README's first command (the full paper.toml) on a loaded machine."""
    out = tmp_path / "paper.mcap"
    with Hogs(3):
        rc, r, err = up_json(PAPER, "--out", out)
    assert rc == 0, err
    assert "lost" not in r and r["dropped"] == {}
    assert_same_result(r, simulate(PAPER, 150000))
    assert_whole(out, 150000)


@pytest.mark.slow
def test_two_players_then_the_jammer_killed_and_restarted_lockstep_paper(cluster):
    """Hand-started, with its own router, beside CPU hogs: complete and verifies."""
    rounds = 60000
    with Hogs(2):
        c = cluster(PAPER, rounds)
        for name, k in (("player2", 8000), ("player4", 16000), ("jammer", 30000)):
            c.kill_at(name, k)
            time.sleep(0.5)
            c.start(name)
        rc, r = c.result(600)
    assert rc == 0, c.log("coordinator")
    assert "lost" not in r
    assert_same_result(r, simulate(PAPER, rounds))
    assert_whole(c.out, rounds)


def test_coordinator_that_is_the_router_killed_everyone_exits_3(cluster):
    """The compose / separate-hosts layout: the coordinator is the router, so no liveliness
    DELETE can reach the others when it dies; they notice the lost link instead."""
    c = cluster(NODOS, 100000, router=False)
    c.kill_at("coordinator", 500)
    t0 = time.monotonic()
    for name in [n for n in c.procs if n != "coordinator"]:
        assert c.procs[name].wait(30) == 3, name
        assert "the coordinator of run 'default' is gone; exiting" in c.log(name)
    assert time.monotonic() - t0 < 20  # the 5 s grace, not the 45 s of silence seen before


def test_a_player_back_after_more_than_the_idle_limit_resumes_the_run(cluster):
    """The wait for a missing process and the no-progress watchdog (30 s) are one rule:
    a player restarted 35 s later (within --wait 60) is waited for, and the run goes on."""
    c = cluster(NODOS, 2000)
    c.kill_at("player3", 500)
    wait_for(lambda: "player 3 left" in c.log("coordinator"), 30, "the coordinator to notice")
    time.sleep(35)
    assert c.procs["coordinator"].poll() is None, c.log("coordinator")
    c.start("player3")
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert "no progress" not in c.log("coordinator")
    assert_same_result(r, simulate(NODOS, 2000))
    assert verify(c.out).returncode == 0


def test_a_flood_of_invented_drop_keys_is_bounded(tmp_path):
    """One drops report with 5,000 distinct keys on player 1's key: `up` does not block on
    the summary, and the tally stays bounded."""
    from qnash import wire
    from qnash.bus import open_session

    out, log = tmp_path / "flood.mcap", tmp_path / "up.log"
    p = start("up", NODOS, "--rounds", 3000, "--out", out, "--json", stdout=subprocess.PIPE,
              stderr=open(log, "wb"))
    ep = wait_for(lambda: re.search(r"router on (\S+);", log.read_text()), 60, "the endpoint")[1]
    with open_session(connect=[ep]) as s:
        wait_for(lambda: out.exists() and out.stat().st_size > 5000, 60, "the run to be going")
        flood = [[f"medium/tx/{j}x", "malformed", 1] for j in range(5000)]
        s.put(wire.drops_key("default", "player1"), msgpack.packb(flood))
        s.put(wire.drops_key("default", "nobody-at-all"), msgpack.packb(flood[:10]))
        stdout, _ = p.communicate(timeout=300)
    assert p.returncode == 0, log.read_text()
    r = json.loads(stdout)
    tally = r["dropped"]["player1"]
    assert len(tally) == wire.MAX_KEYS + 1  # the first keys, then the rest as one
    assert tally[wire.OTHER_KEYS]["malformed"] == 5000 - wire.MAX_KEYS
    assert sum(c for d in tally.values() for c in d.values()) == 5000
    assert r["dropped"]["other"] and "nobody-at-all" not in r["dropped"]
    assert len(stdout) < 20000
    assert log.read_text().count("dropped") < 50  # rate-limited, not 5,000 lines
    assert_same_result(r, simulate(NODOS, 3000))
    assert verify(out).returncode == 0


def test_qnash_up_killed_with_sigkill_leaves_nothing_behind(tmp_path):
    log, tmp = tmp_path / "up.log", tmp_path / "tmp"
    tmp.mkdir()
    p = start("up", NODOS, "--rounds", 10**6, "--out", tmp_path / "k.mcap",
              stdout=subprocess.DEVNULL, stderr=open(log, "wb"),
              env={**os.environ, "TMPDIR": str(tmp)})
    m = wait_for(lambda: re.search(r"router on tcp/127\.0\.0\.1:(\d+); pids: (.*)",
                                   log.read_text()), 60, "the pids")
    port, pids = int(m[1]), [int(x) for x in re.findall(r"\b(\d+)\b", m[2])]
    assert len(pids) == 8
    time.sleep(2)
    p.kill()
    p.wait()
    wait_for(lambda: not any(alive(q) for q in pids), 30, "every child of up to exit")
    import socket

    with socket.socket() as s:  # the router's port is free again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))
    assert list(tmp.iterdir()) == []  # no file of the run's either


def test_real_time_late_messages_are_counted_not_printed(write_config, tmp_path):
    """At Delta = 1 ms many rounds are late: expected in real time, so one line at the end
    and `late_messages` in the summary, not a line per message as if it were an attack."""
    cfg = write_config({"Delta = 0.01                  # s": "Delta = 0.001"})
    out = tmp_path / "rt.mcap"
    rc, r, err = up_json(cfg, "--realtime", "--rounds", 3000, "--out", out)
    assert rc == 0, err
    assert r["late_rounds"] > 0
    assert "dropped a bad message" not in err and "(stale)" not in err
    assert r["dropped"] == {}
    if r.get("late_messages"):
        assert err.count("came after their round's deadline") == 1
    assert verify(out).returncode == 0
