import json
import math
import re
from dataclasses import replace

import numpy as np
import pytest

from qnash.cli import main
from qnash.config import Config, load, parse
from qnash.players.design import closed_loop, design, rho_closed_loop
from qnash.players.game import Game
from qnash.players.graph import Graph
from qnash.players.player import Players
from qnash.players.unquantized import stepper, unquantized
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, cli_json, run_cli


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
    # the closed loop itself: rho(A) = 0.997901 < rho(Hbar), Lemma 3's bound
    assert d["rho_closed_loop"] == pytest.approx(0.997901, abs=1e-6)
    assert d["rho_closed_loop"] < 0.99914 and d["rho_closed_loop"] < d["rho_Hbar"]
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
    d = design(cfg.game, cfg.graph, replace(cfg.algo, delta=0.2))
    assert d.rho_Hbar >= 1 and any("too large" in w for w in d.warnings)


# --- the closed loop (issue 13, "qnash design: the bound and the truth") ---------------------

RHO_PAPER = 0.997901  # rho(A) of Section V's design (h = 0.44, delta = 0.001, the ring)
GRAPHS = {"ring": Graph.named("ring", 5), "path": Graph.named("path", 5),
          "complete": Graph.named("complete", 5), "star": Graph.named("star", 5),
          "weighted": Graph.from_edges(5, [(0, 1), (1, 2), (2, 3), (3, 4), (0, 2), (1, 4)],
                                       [0.5, 2.0, 1.0, 3.0, 0.25, 1.5])}


def _cli(capsys, *args) -> tuple[int, str]:
    """qnash ARGS in this process (fast): (exit code, stdout)."""
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code or 0, capsys.readouterr().out


def _with(text: str, **algorithm) -> Config:
    """The config of text with some [algorithm] keys edited (e.g. h=0.49), as a file would."""
    for k, v in algorithm.items():
        text, n = re.subn(rf"(?m)^{k} = \S+", f"{k} = {v}", text)
        assert n == 1, k
    return parse(text, "edited")


@pytest.mark.parametrize("name", ["paper.toml", "paper-nodos.toml", "paper-r1.toml"])
@pytest.mark.parametrize("graph", list(GRAPHS))
def test_A_is_one_step_of_unquantized(name, graph):
    """z(k+1) = A z(k) + c is unquantized.py's step, on random states, to rounding."""
    cfg = load(CONFIGS / name)
    rng = np.random.default_rng(13)
    games = [cfg.game, Game.quadratic(np.diag(rng.uniform(2, 4, 5)) + rng.normal(size=(5, 5)),
                                      rng.normal(size=5), np.zeros(5))]
    for game in games:
        algo = replace(cfg.algo, h=float(rng.uniform(0.05, 0.5)))
        A, c = closed_loop(game, GRAPHS[graph], algo)
        step = stepper(game, GRAPHS[graph], algo)
        for _ in range(5):
            Y = rng.normal(scale=10, size=(5, 5))  # Y[i, i] = x_i, Y[i, j] = y_ij
            z = Y.reshape(-1)
            scale = np.abs(A) @ np.abs(z) + np.abs(c)  # the sum of the terms' magnitudes
            diff = np.abs(step(Y).reshape(-1) - (A @ z + c))
            assert np.all(diff <= 16 * np.finfo(float).eps * scale), diff.max()


def test_rho_closed_loop_is_the_rate_unquantized_converges_at():
    """Section V: rho(A) = 0.997901, below Lemma 3's bound rho(Hbar) = 0.99914; and it is the
    contraction per round of ||x(k) - x*|| in unquantized.py (the truth, measured)."""
    cfg = load(CONFIGS / "paper-nodos.toml")
    d = design(cfg.game, cfg.graph, cfg.algo)
    assert d.rho_closed_loop == pytest.approx(RHO_PAPER, abs=1e-6)
    assert d.rho_closed_loop < 0.99914 and d.rho_closed_loop < d.rho_Hbar < d.gamma1 < 1
    assert rho_closed_loop(cfg.game, cfg.graph, cfg.algo) == d.rho_closed_loop
    xs = unquantized(cfg.game, cfg.graph, cfg.algo, np.ones(12000, bool))
    err = np.linalg.norm(xs - cfg.game.x_star, axis=1)  # 1e-9 at k = 12000, above rounding
    k = np.arange(6000, 12000)
    rate = np.exp(np.polyfit(k, np.log(err[k]), 1)[0])
    assert rate == pytest.approx(d.rho_closed_loop, abs=2e-6)


def test_H_norm_above_one_with_a_converging_closed_loop():
    """The ring with h = 0.49: ||H|| = 1.065 >= 1 (Lemma 2 and 3 do not apply), but rho(A) =
    0.997901 < 1: the warning says so, and the run converges (quantized, 19-bit)."""
    text = (CONFIGS / "paper-nodos.toml").read_text()
    cfg = _with(text, h=0.49)
    d = design(cfg.game, cfg.graph, cfg.algo)
    assert d.H_norm >= 1 and d.rho_closed_loop == pytest.approx(RHO_PAPER, abs=1e-6)
    (w,) = [w for w in d.warnings if "exceeds Lemma 2's sufficient bound 1/3" in w]
    assert "||H|| = 1.065 >= 1" in w and "sufficient condition, not a necessary one" in w
    assert "rho(A) = 0.997901 < 1: the unquantized iteration (5)-(6) converges all the same" in w
    assert not any("diverges" in w for w in d.warnings)
    s = simulate(cfg, 20000)
    assert s["error_final"] < 1e-8 and s["saturations"] == [0] * 5


def test_design_text_and_json_show_rho_closed_loop(capsys, write_config):
    p = write_config({"h = 0.44 ": "h = 0.49 "})
    rc, out = _cli(capsys, "design", p)
    assert rc == 0
    rows = dict(line.strip().split("  ", 1) for line in out.splitlines()[1:]
                if not line.startswith("  warning:"))
    assert rows["rho(A): the closed loop itself"].strip() == "0.997901"
    assert rows["gamma1 the closed loop needs"].strip().startswith("(0.997901, 1)")
    assert rows["rho(Hbar): Lemma 3's bound"].strip() == "1.07308"
    assert "warning: h = 0.49 exceeds Lemma 2's sufficient bound 1/3 and ||H|| = 1.065" in out
    rc, out = _cli(capsys, "design", p, "--json")
    d = json.loads(out)
    assert d["rho_closed_loop"] == pytest.approx(RHO_PAPER, abs=1e-6)
    assert list(d)[list(d).index("rho_Hbar") + 1] == "rho_closed_loop"


def test_rho_closed_loop_at_least_one():
    """The complete graph with h = 0.44: y's block of column j is I - h (L_-j + I), with
    eigenvalue 1 - 6h = -1.64. The unquantized loop diverges (its rounding excites the
    mode); the warning says the loop does not converge from a generic state."""
    cfg = load(CONFIGS / "paper-nodos.toml")
    g = GRAPHS["complete"]
    d = design(cfg.game, g, cfg.algo)
    assert d.rho_closed_loop == pytest.approx(1.64, abs=1e-9)
    assert any(w.startswith("rho(A) = 1.640000 >= 1: the unquantized closed loop (5)-(6) does "
                            "not converge from a generic state") for w in d.warnings)
    with np.errstate(all="ignore"):
        xs = unquantized(cfg.game, g, cfg.algo, np.ones(3000, bool))
    assert not np.isfinite(xs[-1]).all()


def test_the_ring_at_h_one_half_is_marginal_and_converges_by_symmetry():
    """The ring with h = 0.5: y's block of column j has eigenvalue -1 (rho(A) = 1), on modes
    odd under the reflection about j, which y(0) = 0 and the leader x_j never excite: the
    run converges all the same, as the rho(A) >= 1 warning allows."""
    cfg = _with((CONFIGS / "paper-nodos.toml").read_text(), h=0.5)
    d = design(cfg.game, cfg.graph, cfg.algo)
    assert d.rho_closed_loop == pytest.approx(1.0, abs=1e-12)
    assert any(w.startswith("rho(A) = 1.000000 >= 1") for w in d.warnings)
    s = simulate(cfg, 20000)
    assert s["error_final"] < 1e-8 and s["saturations"] == [0] * 5


def test_gamma1_at_or_below_rho_closed_loop_is_warned():
    cfg = load(CONFIGS / "paper-nodos.toml")
    d = design(cfg.game, cfg.graph, replace(cfg.algo, gamma1=0.9985))  # Lemma 3: no; A: yes
    (w,) = [w for w in d.warnings if "gamma1 = 0.9985" in w]
    assert "outside Lemma 3's admissible range" in w and "gamma1 > rho(A) = 0.997901" in w
    d = design(cfg.game, cfg.graph, replace(cfg.algo, gamma1=0.99))
    (w,) = [w for w in d.warnings if "gamma1 = 0.99 " in w]
    assert "gamma1 = 0.99 <= rho(A) = 0.997901" in w and "grows like (rho(A)/gamma1)^k" in w


def _scaled_error_rate(cfg: Config, rounds: int = 12000) -> float:
    """d/dk log(||x(k) - x*|| / theta(k)) over k in [rounds/2, rounds), quantized, no DoS."""
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    r = np.empty(rounds)
    for k in range(rounds):
        team.step(k, team.encode(k))
        r[k] = np.linalg.norm(team.x - cfg.game.x_star) / team.theta[0]
    k = np.arange(rounds // 2, rounds)
    return float(np.polyfit(k, np.log(r[k]), 1)[0])


@pytest.mark.slow
def test_gamma1_limit_is_rho_closed_loop_measured():
    """The quantized loop (19-bit): (x - x*)/theta, the chi of Lemma 3, grows for gamma1 just
    below rho(A) = 0.997901 and shrinks just above it, at ln(rho(A)/gamma1) a round; Lemma 3
    asks for gamma1 > 0.99914."""
    text = (CONFIGS / "paper-nodos.toml").read_text()
    for g1 in (0.9978, 0.998):
        rate = _scaled_error_rate(_with(text, gamma1=g1))
        assert rate == pytest.approx(math.log(RHO_PAPER / g1), abs=1e-5)


def test_design_says_none_where_no_interval_or_range_exists():
    """Cournot: rho(Hbar) > 1 and gamma > 1. The table said 'admissible gamma1 (1.034081, 1)'
    (an empty interval shown as a range) and 'smallest R for x None'."""
    p = run_cli("design", CONFIGS / "cournot.toml")
    assert p.returncode == 0, p.stderr
    rows = {ln[:33].strip(): ln[33:].strip() for ln in p.stdout.splitlines()[1:]
            if not ln.strip().startswith("warning:")}
    assert rows["admissible gamma1 (Lemma 3)"] == "none (rho(Hbar) = 1.034081 >= 1)"
    for name in ("x", "y"):
        assert rows[f"smallest R for {name}"] == "none (gamma >= 1: Theorem 1 gives no finite range)"
    assert "None" not in p.stdout
    paper = run_cli("design", CONFIGS / "paper.toml").stdout
    assert "  admissible gamma1 (Lemma 3)      (0.999141, 1)" in paper.splitlines()
