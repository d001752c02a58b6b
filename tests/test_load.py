"""Load: N = 20 players, 10,000 lockstep rounds, every round verified, memory flat."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from bench.simulate import ring_config
from tests.emulation import Cluster, assert_same_result, simulate, verify, wait_for

# 20 real players for 10^4 rounds: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

N, ROUNDS = 20, 10000


def rss_mb(pid: int) -> float:
    status = Path(f"/proc/{pid}/status").read_text()
    return int(re.search(r"VmRSS:\s+(\d+) kB", status).group(1)) / 1024


def test_twenty_players_ten_thousand_rounds(tmp_path):
    config = tmp_path / "ring20.toml"
    config.write_text(ring_config(N, ROUNDS))
    c = Cluster(tmp_path, config, ROUNDS)
    try:
        players = {name: p.pid for name, p in c.procs.items() if name.startswith("player")}
        wait_for(lambda: c.round >= ROUNDS // 5, 600, "a fifth of the run")
        early = {name: rss_mb(pid) for name, pid in players.items()}
        early["coordinator"] = rss_mb(c.procs["coordinator"].pid)
        wait_for(lambda: c.round >= ROUNDS * 9 // 10, 600, "nine tenths of the run")
        late = {name: rss_mb(pid) for name, pid in players.items()}
        late["coordinator"] = rss_mb(c.procs["coordinator"].pid)
        rc, r = c.result(600)
    finally:
        c.close()
    assert rc == 0, c.log("coordinator")
    for name in early:
        assert late[name] - early[name] < 8, (name, early[name], late[name])  # flat
    assert max(v for k, v in late.items() if k != "coordinator") <= 80  # per player process
    assert_same_result(r, simulate(config, ROUNDS))
    v = verify(c.out)  # no lost, duplicated or reordered round, every message bit for bit
    assert v.returncode == 0, v.stdout + v.stderr
    assert f"verified {ROUNDS} rounds" in v.stdout
