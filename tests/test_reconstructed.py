"""configs/paper-reconstructed.toml: Section V's every claim at once (docs/reproduction.md),
and the search that found it (bench/reconstruct.py) is simulate's bits."""

from __future__ import annotations

import numpy as np
import pytest

from bench.reconstruct import PAPER, Batch, run_batch, sets
from qnash.config import load
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS

RECONSTRUCTED = CONFIGS / "paper-reconstructed.toml"


def run(*overrides: str) -> dict:
    return simulate(load(RECONSTRUCTED, list(overrides)))


def test_it_is_section_v_but_for_theta0_x0_and_the_reading():
    paper, rec = load(CONFIGS / "paper.toml"), load(RECONSTRUCTED)
    assert (rec.game.M == paper.game.M).all() and (rec.game.b == paper.game.b).all()
    assert (rec.graph.A == paper.graph.A).all() and rec.dos == paper.dos
    assert (rec.Delta, rec.rounds) == (paper.Delta, paper.rounds) == (0.01, 150000)
    assert (rec.jammed() == paper.jammed()).all()
    same = ("h", "delta", "gamma1", "R", "quantizer")
    assert all(getattr(rec.algo, k) == getattr(paper.algo, k) for k in same)
    assert rec.algo.R == 2**18 - 1 and rec.algo.self_estimate == "separate"


def test_converges_under_98_percent_dos_with_fig3s_ranges_unsaturated():
    r = run()
    assert r["error_final"] < 0.05 and r["successful_rounds"] == 3502
    assert sum(r["saturations"]) == 0 and sum(r["saturations_delivered"]) == 0
    assert r["q_x_range"] == [-10, 1] and r["q_y_range"] == [-6, 6]


def test_R_1_still_converges():
    r = run("algorithm.R=1")
    assert r["error_final"] < 0.05 and sum(r["saturations_delivered"]) > 0


def test_the_half_quantizer_fails():
    r = run('algorithm.quantizer="half"')
    assert r["error_final"] > 1


def test_the_action_reading_misses_fig3s_y_range():
    """The same theta0 and x(0), y_jj read as x_j: a y step of 2h x_hat_j."""
    r = run("algorithm.self_estimate=action")
    assert r["q_x_range"] == [-10, 1] and r["q_y_range"] == [-9, 4]


@pytest.mark.parametrize("reading", ["separate", "action"])
def test_the_search_batch_is_simulate_bit_for_bit(reading):
    """bench/reconstruct.py's verdicts are simulate's: Batch has its bits (both readings)."""
    cfg = load(PAPER, [f"algorithm.self_estimate={reading}"])
    theta0, x0 = np.array([0.04823, 0.3]), np.array([[-0.1445, -0.5034, 0.0142, -0.4219, -0.3156],
                                                     [1.0, -2.0, 0.5, 0.0, 3.0]])
    for quantizer, R in (("uniform", None), ("half", None)) if reading == "separate" else (
            ("uniform", None),):
        b: Batch = run_batch(cfg, theta0, x0, quantizer, R)
        for i in range(2):
            extra = [f'algorithm.quantizer="{quantizer}"'] + ([f"algorithm.R={R}"] if R else [])
            s = simulate(load(PAPER, sets(reading, float(theta0[i]), x0[i]) + extra))
            assert s["x_final"] == b.x[i].tolist()
            if R is None and quantizer == "uniform":
                assert [s["q_x_range"], s["q_y_range"]] == [b.qx[i].tolist(), b.qy[i].tolist()]


def test_the_half_quantizer_at_a_terminal():
    """As a person types it: the summary says the error stays above 1, 570 bits a round."""
    from tests.test_terminal import assert_clean, at_terminal, qnash

    rc, text = at_terminal(qnash("simulate", RECONSTRUCTED, "--set", 'algorithm.quantizer="half"'),
                           120)
    assert_clean(rc, text)
    err = next(ln for ln in text.lines if ln.strip().startswith("||x - x*||"))
    assert float(err.split()[-1]) > 1, text
    assert any(ln.split() == ["bits", "per", "round", "570"] for ln in text.lines), text
