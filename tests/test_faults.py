"""Faults with real processes: SIGKILL a player, the jammer, the router at a chosen round."""

from __future__ import annotations

import re
import time

import pytest

from qnash.simulator.simulate import simulate as simulate_in_process
from qnash.wire import BATCH
from tests.conftest import CONFIGS, run_cli
from tests.emulation import (
    assert_same_result,
    dropped_whole,
    load,
    simulate,
    start,
    verify,
    wait_for,
)

# every test here kills and restarts real processes of a run: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

NODOS = CONFIGS / "paper-nodos.toml"


def test_player_killed_in_lockstep_rebuilds_from_the_recording_and_rejoins(cluster):
    c = cluster(NODOS, 3000)
    k = c.kill_at("player3", 1000)
    wait_for(lambda: "player 3 left" in c.log("coordinator"), 30, "the coordinator to notice")
    time.sleep(1.0)  # the run waits; nothing moves without player 3
    assert c.round <= k + 1
    c.start("player3")
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert re.search(r"player 3: rebuilt rounds 0\.\.\d+ from the coordinator's recording",
                     c.log("player3"))
    assert_same_result(r, simulate(NODOS, 3000))  # lockstep: the pause drops nothing
    assert r["decisions"]["incomplete"] == 0
    assert verify(c.out).returncode == 0


def test_player_killed_in_real_time_misses_rounds_that_are_dropped_whole(cluster):
    cfg = load(NODOS)
    c = cluster(NODOS, 1200, "--realtime")
    c.kill_at("player3", 200)
    time.sleep(1.0)
    c.start("player3")
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    late = dropped_whole(c.out, 1200)
    assert late.sum() >= 50  # at least the half second it was gone
    ref = simulate_in_process(cfg, 1200, jammed=cfg.jammed(1200) | late)
    assert_same_result(r, ref)
    assert r["theta_final"] == ref["theta_final"]
    assert verify(c.out).returncode == 0


def test_jammer_killed_in_real_time_reads_as_dos_then_the_run_resumes(cluster):
    cfg = load(NODOS)
    c = cluster(NODOS, 1200, "--realtime")
    k = c.kill_at("jammer", 200)
    time.sleep(1.0)
    c.start("jammer")
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert "jammer: resuming run 'default' at round" in c.log("jammer")
    late = dropped_whole(c.out, 1200)
    assert late[k + 1:k + 50].all()  # the outage: every round dropped for everyone
    ref = simulate_in_process(cfg, 1200, jammed=cfg.jammed(1200) | late)
    assert_same_result(r, ref)
    assert r["error_final"] < 0.5 * simulate_in_process(cfg, 1)["error_final"]  # converging
    assert verify(c.out).returncode == 0


def test_jammer_killed_in_lockstep_pauses_the_run_and_loses_nothing(cluster):
    c = cluster(NODOS, 3000)
    c.kill_at("jammer", 1500)
    wait_for(lambda: "jammer left" in c.log("coordinator"), 30, "the coordinator to notice")
    c.start("jammer")
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert_same_result(r, simulate(NODOS, 3000))
    assert verify(c.out).returncode == 0


def test_on_missing_stop_ends_the_run_with_a_valid_mcap(cluster):
    c = cluster(NODOS, 100000, "--on-missing", "stop")
    k = c.kill_at("player2", 500)
    rc, r = c.result(60)
    assert rc == 1
    assert "player 2 left with round" in c.log("coordinator")
    assert "--on-missing stop" in c.log("coordinator")
    v = verify(c.out)  # finished, valid, and true for every round it holds
    assert v.returncode == 0, v.stdout + v.stderr
    # all but the killed player's last batch of states, which it never sent
    assert int(re.search(r"verified (\d+) rounds", v.stdout).group(1)) >= k - BATCH


def test_a_second_player_with_the_same_id_is_refused(cluster):
    c = cluster(NODOS, 100000)
    wait_for(lambda: c.round >= 10, 60, "the run to start")
    p = start(*c.argv["player2"], stderr=-1, stdout=-1)
    out, err = p.communicate(timeout=30)
    assert p.returncode == 2
    assert err.decode().strip().splitlines()[-1] == (
        "qnash: player 2 is already present in run 'default'; not starting a second one")
    before = c.round
    wait_for(lambda: c.round > before + 100, 30, "the run to go on")


def test_router_killed_under_qnash_up_is_restarted_and_the_run_completes(tmp_path):
    out = tmp_path / "run.mcap"
    log = open(tmp_path / "up.log", "wb")
    p = start("up", NODOS, "--rounds", 4000, "--out", out, "--json", stdout=-1, stderr=log)
    text = wait_for(lambda: re.search(r"pids: router (\d+)", (tmp_path / "up.log").read_text()),
                    60, "qnash up's pids")
    router = int(text.group(1))
    wait_for(lambda: out.exists() and out.stat().st_size > 20000, 120, "the run to be going")
    import os
    import signal

    os.kill(router, signal.SIGKILL)
    stdout, _ = p.communicate(timeout=300)
    up_log = (tmp_path / "up.log").read_text()
    assert p.returncode == 0, up_log
    assert "the router exited (code -9); restarted it" in up_log
    import json

    r = json.loads(stdout)
    assert_same_result(r, simulate(NODOS, 4000))  # lockstep: what was in flight is resent
    v = verify(out)
    assert v.returncode == 0, v.stdout + v.stderr


def test_coordinator_killed_everyone_exits_3_and_the_mcap_recovers(cluster, tmp_path):
    c = cluster(NODOS, 100000)
    c.kill_at("coordinator", 2000)
    others = [n for n in c.procs if n not in ("router", "coordinator")]
    for name in others:
        assert c.procs[name].wait(30) == 3, name  # not hanging: the watchdog's grace is 5 s
        assert "the coordinator of run 'default' is gone; exiting" in c.log(name)
    fixed = tmp_path / "fixed.mcap"
    r = run_cli("recover", c.out, "-o", fixed)
    assert r.returncode == 0, r.stderr
    v = verify(fixed)
    assert v.returncode == 0, v.stdout + v.stderr
    assert int(re.search(r"verified (\d+) rounds", v.stdout).group(1)) >= 1000
