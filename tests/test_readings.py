"""The two readings of y_jj ([algorithm].self_estimate): "action" (Algorithm 1, y_jj is x_j)
and "separate" (eq. (15), y_jj an estimate of its own, Q_jj on the wire). The equation-by-
equation check of both is tests/test_reference.py; here: config, the wire's message length,
the design's closed loop, and the player processes against the simulator."""

from __future__ import annotations

from dataclasses import replace

import msgpack
import numpy as np
import pytest

from qnash import wire
from qnash.config import load
from qnash.errors import Diverged
from qnash.players.design import closed_loop, design, rho_closed_loop
from qnash.players.player import Players
from qnash.players.unquantized import stepper, unquantized
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simulate import simulate
from qnash.wire import topic_kind
from tests.conftest import CONFIGS, cli_json, one_line_exit_2, run_cli
from tests.emulation import assert_same_result, assert_whole, messages, up

SEPARATE = ["algorithm.self_estimate=separate"]
# theta0 small enough that x_hat moves from the first rounds on: the readings differ at once
SMALL = ["algorithm.theta0=0.05"]


def test_default_is_action_and_a_bad_reading_is_one_line():
    assert load(CONFIGS / "paper.toml").algo.self_estimate == "action"
    assert load(CONFIGS / "paper.toml", SEPARATE).width == 6
    r = run_cli("simulate", CONFIGS / "paper.toml", "--set", "algorithm.self_estimate=own")
    one_line_exit_2(r, "[algorithm].self_estimate", "'action', 'separate'", "--set")


def test_a_diverged_y_ii_is_named_so():
    row = np.zeros(6)
    row[5] = np.nan  # player 4's y_44, at entry N
    assert "(y_4,4 = nan)" in str(Diverged.at(17, 3, row, 5))
    row[5], row[3] = 0.0, np.inf
    assert "(x_4 = inf)" in str(Diverged.at(17, 3, row, 5))


def test_separate_sends_n_plus_one_integers_and_differs_from_action():
    a = simulate(load(CONFIGS / "paper.toml", SMALL))
    s = simulate(load(CONFIGS / "paper.toml", SMALL + SEPARATE))
    assert a["bits_per_round"] == 5 * 5 * 19 and s["bits_per_round"] == 5 * 6 * 19
    assert a["x_final"] != s["x_final"] and max(a["error_final"], s["error_final"]) < 0.05
    cfg = load(CONFIGS / "paper.toml", SEPARATE)
    team = Players(cfg.game, cfg.graph, cfg.algo, range(5))
    assert team.encode(0).shape == (5, 6)
    # the wire checks the length the reading implies
    msg = wire.tx(1, 3, [0] * 6)
    assert wire.decode_tx(msg, 5, cfg.algo.R, cfg.width)[2] == [0] * 6
    with pytest.raises(wire.WireError, match="expected 5 integers"):
        wire.decode_tx(msg, 5, cfg.algo.R)
    with pytest.raises(wire.WireError, match="6 integers"):
        wire.decode_rx(wire.rx(3, [[2, [0] * 5]]), 5, cfg.algo.R, cfg.width)


def test_one_player_alone_is_its_row_of_the_team_in_the_separate_reading():
    """A player process holds Players([i]), the simulator all N: the same bits, the decoders'
    entry N (y_hat_li) and their y_hat_jj included."""
    cfg = load(CONFIGS / "paper.toml", SMALL + SEPARATE)
    team = Players(cfg.game, cfg.graph, cfg.algo, range(5))
    solo = [Players(cfg.game, cfg.graph, cfg.algo, [i]) for i in range(5)]
    jammed = cfg.jammed(6000)
    for k in range(6000):
        q = team.encode(k)
        msgs = np.vstack([p.encode(k) for p in solo])
        assert (q == msgs).all()
        team.step(k, None if jammed[k] else q)
        for p in solo:
            p.step(k, None if jammed[k] else msgs)
    for i, p in enumerate(solo):
        assert p.s[0].tobytes() == team.s[i].tobytes() and p.Z[0].tobytes() == team.Z[i].tobytes()
    assert np.abs(team.s[:, 5]).max() > 1  # y_ii moved


@pytest.mark.parametrize("graph", ["ring", "path", "star", "complete"])
def test_the_separate_closed_loop_is_one_step_of_unquantized(graph):
    cfg = load(CONFIGS / "paper.toml", SEPARATE + [f"graph.kind={graph}"])
    rng = np.random.default_rng(5)
    algo = replace(cfg.algo, h=0.2)
    A, c = closed_loop(cfg.game, cfg.graph, algo)
    assert A.shape == (30, 30)
    step = stepper(cfg.game, cfg.graph, algo)
    for _ in range(5):
        Y = rng.normal(scale=10, size=(5, 6))
        z = Y.reshape(-1)
        scale = np.abs(A) @ np.abs(z) + np.abs(c)
        assert np.all(np.abs(step(Y).reshape(-1) - (A @ z + c)) <= 16 * np.finfo(float).eps * scale)


def test_design_evaluates_the_closed_loop_of_the_reading_in_use():
    cfg = load(CONFIGS / "paper-nodos.toml", SEPARATE)
    d = design(cfg.game, cfg.graph, cfg.algo)
    assert d.self_estimate == "separate" and d.json()["self_estimate"] == "separate"
    rho = rho_closed_loop(cfg.game, cfg.graph, cfg.algo)
    assert d.rho_closed_loop == rho == pytest.approx(0.997902, abs=1e-6)
    assert rho != rho_closed_loop(cfg.game, cfg.graph, load(CONFIGS / "paper-nodos.toml").algo)
    # the rate the separate unquantized iteration converges at
    xs = unquantized(cfg.game, cfg.graph, cfg.algo, np.ones(12000, bool))
    e = np.linalg.norm(xs - cfg.game.x_star, axis=1)
    assert (e[12000] / e[8000]) ** (1 / 4000) == pytest.approx(rho, abs=2e-6)
    # where ||H|| >= 1 the warning does not say y_jj is x_j
    w = design(cfg.game, cfg.graph, replace(cfg.algo, h=0.6)).warnings
    assert w and not any("y_jj is x_j" in m for m in w)
    j = cli_json("design", CONFIGS / "paper.toml", "--set", SEPARATE[0])
    assert j["self_estimate"] == "separate" and j["rho_closed_loop"] == pytest.approx(rho)


def test_a_whole_separate_run_in_one_process_is_simulate(tmp_path):
    """The real loops (PlayerNode, Medium, CoordinatorNode) over the in-memory bus, separate
    reading: simulate's summary bit for bit, N + 1 integers on every tx, and the recording
    verifies."""
    cfg = load(CONFIGS / "paper.toml", SMALL + SEPARATE)
    out = tmp_path / "sep.mcap"
    rounds = 1000
    res = run_in_process(cfg, rounds, out, log=lambda m: None)
    assert_same_result(res, simulate(cfg, rounds))
    assert res["dropped"] == {} and "lost" not in res
    lengths = {len(msgpack.unpackb(d)[2]) for t, _, d in messages(out) if topic_kind(t)[0] == "tx"}
    assert lengths == {6}
    assert_whole(out, rounds)


@pytest.mark.slow
def test_lockstep_separate_equals_simulate_and_verifies(tmp_path):
    """Real processes over Zenoh on the separate reading: == simulate, and replay --verify."""
    out = tmp_path / "sep.mcap"
    flags = [a for s in SMALL + SEPARATE for a in ("--set", s)]
    r = up(CONFIGS / "paper.toml", 6000, out, "--lockstep", *flags)
    ref = cli_json("simulate", CONFIGS / "paper.toml", "--rounds", 6000, *flags)
    assert_same_result(r, ref)
    assert set(r["exit_codes"].values()) == {0} and r["dropped"] == {}
    assert r["bits_per_round"] == 5 * 6 * 19
    assert_whole(out, 6000)
