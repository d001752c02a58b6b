"""Hung, not dead: SIGSTOP/SIGCONT, with real processes. A process that falls behind
catches up, or the run says what it lacks; nothing hangs and nothing is lost silently."""

from __future__ import annotations

import os
import signal
import time

import pytest

from qnash.simulator.simulate import simulate as simulate_in_process
from tests.conftest import CONFIGS
from tests.emulation import (
    Cluster,
    assert_same_result,
    assert_whole,
    dropped_whole,
    load,
    simulate,
    verify,
    wait_for,
)

# every test here hangs real processes of a run: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

NODOS = CONFIGS / "paper-nodos.toml"


def hang(c: Cluster, name: str, at: int, seconds: float) -> int:
    """SIGSTOP `name` once round `at` is closed, SIGCONT `seconds` later; the round then."""
    wait_for(lambda: c.round >= at, 120, f"round {at}")
    pid = c.procs[name].pid
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(pid, signal.SIGCONT)
    return c.round


@pytest.mark.slow
@pytest.mark.parametrize("name, seconds", [("player3", 12), ("coordinator", 11)])
def test_hung_in_lockstep_the_run_pauses_and_loses_nothing(cluster, name, seconds):
    """A player: the run waits for it. The coordinator: the medium goes on closing the
    rounds it was granted, whose messages never reach the recorder; when it is back it
    asks the medium (and at the end the players) for what it lacks."""
    c = cluster(NODOS, 3000)
    hang(c, name, 1000, seconds)
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert "lost" not in r
    assert_same_result(r, simulate(NODOS, 3000))
    assert_whole(c.out, 3000)


@pytest.mark.slow
def test_player_hung_in_real_time_catches_up_and_its_rounds_are_dropped_whole(cluster):
    cfg = load(NODOS)
    c = cluster(NODOS, 3000, "--realtime")
    hang(c, "player3", 1000, 12)
    rc, r = c.result()
    assert rc == 0, c.log("coordinator") + c.log("player3")
    assert "lost" not in r
    late = dropped_whole(c.out, 3000)
    assert late[900:2400].sum() >= 1000  # the 12 s outage: nobody got those rounds
    ref = simulate_in_process(cfg, 3000, jammed=cfg.jammed(3000) | late)
    assert_same_result(r, ref)
    assert late[2500:].sum() < 100  # caught up: the last rounds run as usual
    assert_whole(c.out, 3000)


@pytest.fixture
def small_disk(tmp_path):
    """A 1 MiB tmpfs: a disk that fills during the run (needs root, as CI is)."""
    import subprocess

    d = tmp_path / "disk"
    d.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(d)],
                       capture_output=True, text=True)
    if r.returncode != 0:
        if os.environ.get("CI"):
            pytest.fail(f"cannot mount a tmpfs in CI: {r.stderr.strip()}")
        pytest.skip(f"cannot mount a tmpfs: {r.stderr.strip()}")
    yield d
    subprocess.run(["umount", "-l", str(d)], check=False)


def test_a_disk_that_fills_stops_everyone_in_one_line_and_what_was_flushed_recovers(
        small_disk, tmp_path):
    import re

    from tests.conftest import run_cli

    out = small_disk / "run.mcap"
    t0 = time.monotonic()
    p = run_cli("up", NODOS, "--rounds", 20000, "--out", out, timeout=120)
    assert p.returncode == 1, p.stderr
    assert time.monotonic() - t0 < 60  # stopped at once, not after the players' grace
    assert "Traceback" not in p.stderr
    line = [ln for ln in p.stderr.splitlines() if "No space left on device" in ln]
    assert line and re.search(rf"cannot write the recording {re.escape(str(out))}: No space "
                              r"left on device; stopped every process", line[0]), p.stderr
    exits = re.findall(r"exited with code", p.stderr)
    assert len(exits) <= 1  # the coordinator's, said once; nobody else failed
    fixed = tmp_path / "fixed.mcap"
    r = run_cli("recover", out, "-o", fixed)
    assert r.returncode == 0, r.stderr
    v = verify(fixed)
    assert v.returncode == 0, v.stdout + v.stderr
    assert int(re.search(r"verified (\d+) rounds", v.stdout).group(1)) >= 500


def test_a_burst_of_history_queries_does_not_stall_the_run(cluster):
    """Anyone who may ask for a player's history (under --secure: that player) asks 200
    times at once, again and again: the answers come off the main loop, bounded, and the
    run keeps at least half its pace."""
    from qnash import wire

    c = cluster(NODOS, 12000)
    wait_for(lambda: c.round >= 1500, 120, "round 1500")

    def pace(seconds: float, burst: bool) -> float:
        k0, t0 = c.round, time.monotonic()
        while time.monotonic() - t0 < seconds:
            if burst:
                for _ in range(200):
                    c.session.get(wire.history_key("default", 3), lambda r: None, timeout=5)
            time.sleep(0.25)
        return (c.round - k0) / (time.monotonic() - t0)

    before = pace(3, False)
    during = pace(3, True)
    after = pace(2, False)
    print(f"rounds/s before {before:.0f}, during the bursts {during:.0f}, after {after:.0f}")
    assert during >= 0.5 * min(before, after), (before, during, after)
    rc, r = c.result()
    assert rc == 0, c.log("coordinator")
    assert_same_result(r, simulate(NODOS, 12000))
    assert verify(c.out).returncode == 0
