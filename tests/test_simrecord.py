"""`qnash simulate --out`: a simulation recorded like an emulation. A lockstep emulation's
recording and the simulation's hold identical payload sequences on every tx, rx, round and
state channel (only timestamps differ; a simulation has no ticks), and the file verifies."""

from __future__ import annotations

from collections import defaultdict

import pytest

from qnash.config import load
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simrecord import record
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, run_cli
from tests.emulation import assert_same_result, assert_whole, messages, up


def payloads(path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = defaultdict(list)
    for topic, _, data in messages(path):
        if "/tick" not in topic and "/drops/" not in topic:
            out[topic].append(data)
    return dict(out)


def assert_same_payloads(sim, emu) -> None:
    a, b = payloads(sim), payloads(emu)
    assert sorted(a) == sorted(b)
    for topic in b:
        assert a[topic] == b[topic], topic


@pytest.mark.parametrize("name,rounds", [("paper-nodos.toml", 150),
                                         pytest.param("paper.toml", 1200, marks=pytest.mark.slow)])
def test_a_simulation_records_what_the_emulation_records(tmp_path, name, rounds):
    """Against the real loops on the in-memory bus (the same PlayerNodes, Medium and
    CoordinatorNode as over Zenoh)."""
    cfg = load(CONFIGS / name)
    sim = record(cfg, rounds, tmp_path / "sim.mcap")
    emu = run_in_process(cfg, rounds, tmp_path / "emu.mcap", run="default", log=lambda m: None)
    assert_same_payloads(tmp_path / "sim.mcap", tmp_path / "emu.mcap")
    assert_same_result(sim, emu)
    assert_same_result(sim, simulate(cfg, rounds))
    assert sim["decisions"] == emu["decisions"]
    assert_whole(tmp_path / "sim.mcap", rounds)


@pytest.mark.slow
def test_simulate_out_at_the_command_line(tmp_path):
    out = tmp_path / "s.mcap"
    p = run_cli("simulate", CONFIGS / "paper-nodos.toml", "--rounds", "100", "--out", out)
    assert p.returncode == 0, p.stderr
    again = run_cli("simulate", CONFIGS / "paper-nodos.toml", "--rounds", "100", "--out", out)
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr
    info = run_cli("info", out)
    assert info.stdout.splitlines()[0].endswith("(complete)"), info.stdout


@pytest.mark.slow
def test_a_simulation_records_what_qnash_up_records(tmp_path):
    """Against a real `qnash up --lockstep`: separate processes over Zenoh."""
    cfg, rounds = load(CONFIGS / "paper.toml"), 3000
    record(cfg, rounds, tmp_path / "sim.mcap")
    up(CONFIGS / "paper.toml", rounds, tmp_path / "emu.mcap", "--lockstep")
    assert_same_payloads(tmp_path / "sim.mcap", tmp_path / "emu.mcap")
    assert_whole(tmp_path / "emu.mcap", rounds)
    assert_whole(tmp_path / "sim.mcap", rounds)
