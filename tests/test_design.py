import numpy as np
import pytest

from qnash.config import load
from qnash.players.design import design
from tests.conftest import CONFIGS, cli_json


def test_paper_design_matches_section_v():
    d = cli_json("design", CONFIGS / "paper.toml")
    assert d["n"] == 5
    assert d["H_norm"] == pytest.approx(0.8571, abs=1e-4)
    assert d["rho_Hbar"] == pytest.approx(0.9991, abs=2e-4)
    assert d["h_bound"] == pytest.approx(1 / 3)
    assert d["R_x_bound"] == pytest.approx(851, rel=0.05)
    assert d["R_y_bound"] == pytest.approx(179960, rel=0.05)
    assert any("exceeds Lemma 2's sufficient bound 1/3" in w for w in d["warnings"])
    assert d["gamma1"] == 0.9992 and d["rho_Hbar"] < d["gamma1"] < 1
    for k in ("mu", "l", "C", "R_x_bound", "R_y_bound"):
        assert d[k] > 0


def test_x_star_of_the_hvac_game():
    cfg = load(CONFIGS / "paper.toml")
    assert np.round(cfg.game.x_star, 4).tolist() == [2.0147, 6.7766, 11.5385, 16.3004, 21.0623]


@pytest.mark.slow
def test_warnings_for_r1_and_bad_gamma1(write_config):
    d = cli_json("design", CONFIGS / "paper-r1.toml")
    assert any("R = 1 is below Theorem 1's sufficient bound for x" in w for w in d["warnings"])
    p = write_config({"gamma1 = 0.9992": "gamma1 = 0.99"})
    d = cli_json("design", p)
    assert any("gamma1 = 0.99 is outside Lemma 3's admissible range" in w for w in d["warnings"])


def test_large_delta_makes_rho_hbar_exceed_one():
    cfg = load(CONFIGS / "paper.toml")
    from dataclasses import replace
    d = design(cfg.game, cfg.graph, replace(cfg.algo, delta=0.2))
    assert d.rho_Hbar >= 1 and any("too large" in w for w in d.warnings)
