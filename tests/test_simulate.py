import re

import numpy as np
import pytest

from qnash.config import load, parse
from qnash.players.player import Players
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, cli_json

SIMULATE_KEYS = {"rounds", "successful_rounds", "x_final", "x_star", "error_final", "theta_final",
                 "max_abs_q_x", "max_abs_q_y", "saturations", "bits_per_round", "wall_s",
                 "rounds_per_s"}


def test_paper_nodos_converges_to_the_ne():
    r = cli_json("simulate", CONFIGS / "paper-nodos.toml")
    assert SIMULATE_KEYS <= r.keys()
    assert r["rounds"] == r["successful_rounds"] == 20000
    assert r["error_final"] < 1e-6
    assert r["saturations"] == [0] * 5
    assert r["bits_per_round"] == 5 * 5 * 19


@pytest.mark.slow
def test_paper_under_98_percent_dos():
    cfg = load(CONFIGS / "paper.toml")
    r = cli_json("simulate", CONFIGS / "paper.toml")
    assert r["error_final"] < 0.05
    assert r["saturations"] == [0] * 5
    jammed = cfg.jammed()
    assert r["successful_rounds"] == int((~jammed).sum())
    after0 = r["successful_rounds"] - (0 if jammed[0] else 1)
    assert r["theta_final"] == pytest.approx(1.0 * 0.9992 ** after0, rel=1e-9)
    s = cli_json("schedule", CONFIGS / "paper.toml")
    assert s["resilience"] == pytest.approx(0.98, abs=0.005)
    assert s["within_bound"] is True
    assert s["transitions"] == 50 and s["dos_duration_s"] == pytest.approx(1465)
    assert s["jammed_rounds"] == int(jammed.sum())


@pytest.mark.slow
def test_paper_r1_still_converges():
    r = simulate(load(CONFIGS / "paper-r1.toml"))
    assert r["error_final"] < 0.05
    assert r["max_abs_q_x"] <= 1 and r["max_abs_q_y"] <= 1


def test_half_quantizer_saturates(write_config):
    """The variant of Section V's last paragraph: its range is +-1/2, so it saturates. (In this
    reproduction it still converges; docs/reproduction.md says so.)"""
    cfg = load(write_config({'quantizer = "uniform"': 'quantizer = "half"'}))
    r = simulate(cfg, 5000)
    assert sum(r["saturations"]) > 0
    assert r["max_abs_q_x"] == 1 and r["max_abs_q_y"] == 1
    assert r["x_final"] != simulate(load(CONFIGS / "paper-nodos.toml"), 5000)["x_final"]


@pytest.mark.slow
def test_jamming_every_round_freezes_x(write_config):
    p = write_config({'kind = "none"': 'kind = "intervals"\nintervals = [[0.0, 1e9]]'})
    s = cli_json("schedule", p)
    assert s["within_bound"] is False and s["jammed_rounds"] == s["rounds"]
    r = cli_json("simulate", p, "--rounds", 500)
    assert r["successful_rounds"] == 0
    assert r["x_final"] == [0.0] * 5
    assert r["theta_final"] == 1.0


@pytest.mark.parametrize("graph", ['kind = "star"', 'kind = "path"', 'kind = "complete"',
                                   'kind = "edges"\nedges = [[1, 2], [2, 3], [3, 4], [4, 5], [1, 3]]\nweights = [1, 2, 0.5, 1, 1]'])
def test_one_player_per_object_is_bit_identical_to_the_batch(write_config, graph):
    """The player process holds Players([i]); the simulator Players(range(N)): same bits."""
    cfg = load(write_config({'kind = "ring"': graph, 'kind = "none"':
                             'kind = "periodic"\nperiod_s = 0.37\non_s = 0.2',
                             "h = 0.44": "h = 0.2"}))
    n, rounds = cfg.n, 400
    jammed = cfg.jammed(rounds)
    team = Players(cfg.game, cfg.graph, cfg.algo, range(n))
    solo = [Players(cfg.game, cfg.graph, cfg.algo, [i]) for i in range(n)]
    for k in range(rounds):
        q = team.encode(k)
        msgs = np.vstack([p.encode(k) for p in solo])
        assert (msgs == q).all()
        team.step(k, None if jammed[k] else q)
        for i, p in enumerate(solo):
            # a player hears only its neighbours
            p.step(k, None if jammed[k] else {l: msgs[l] for l in cfg.graph.neighbours(i)})
    for i, p in enumerate(solo):
        assert p.s[0].tobytes() == team.s[i].tobytes()
        assert p.theta[0] == team.theta[i]
    assert jammed.any() and not jammed.all()


def test_batch_fed_its_own_message_or_a_copy_is_bit_identical(write_config):
    """step(k, encode(k)) takes a shortcut (the float copy encode kept, hence a read-only
    message); a copy of the message takes the general way: same bits."""
    cfg = load(write_config({'kind = "none"': 'kind = "periodic"\nperiod_s = 0.37\non_s = 0.2',
                             "R = 262143": "R = 1"}))
    n, rounds = cfg.n, 1000
    jammed = cfg.jammed(rounds)
    fast, slow = (Players(cfg.game, cfg.graph, cfg.algo, range(n)) for _ in range(2))
    for k in range(rounds):
        q = fast.encode(k)
        assert (q == slow.encode(k)).all()
        if k:
            assert not q.flags.writeable
        fast.step(k, None if jammed[k] else q)
        slow.step(k, None if jammed[k] else np.array(q))
    for attr in ("s", "zhat", "Z", "x", "theta", "successes", "saturations", "max_abs_q_x",
                 "max_abs_q_y"):
        a, b = getattr(fast, attr), getattr(slow, attr)
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), attr
    assert fast.saturations.sum() > 0


@pytest.mark.parametrize("change", [{"delta = 0.001": "delta = 5.0"},  # diverges: inf, NaN
                                    {"gamma1 = 0.9992": "gamma1 = 0.01"}])  # theta -> 0: b = inf
def test_bit_identical_when_the_run_blows_up(write_config, change):
    """Non-finite values too: a NaN Q_R input goes out as int64 min, and decodes as such."""
    cfg = load(write_config(change))
    n, rounds = cfg.n, 400
    team = Players(cfg.game, cfg.graph, cfg.algo, range(n))
    solo = [Players(cfg.game, cfg.graph, cfg.algo, [i]) for i in range(n)]
    with np.errstate(all="ignore"):
        for k in range(rounds):
            q = team.encode(k)
            msgs = np.vstack([p.encode(k) for p in solo])
            assert (msgs == q).all()
            team.step(k, q)
            for i, p in enumerate(solo):
                p.step(k, {l: msgs[l] for l in cfg.graph.neighbours(i)})
    for i, p in enumerate(solo):
        assert p.s[0].tobytes() == team.s[i].tobytes()
        assert p.Z[0].tobytes() == team.Z[i].tobytes()
    assert not np.isfinite(team.s).all() or team.theta[0] == 0.0


def test_delivered_figures_where_the_answer_is_known_by_hand():
    """theta0 tiny: every encoding saturates (|Q| = R = 1 everywhere but where b = 0); the
    first 20 rounds after round 0 jammed, then delivered ones: saturations counts every
    encoding, saturations_delivered only the delivered ones; the signed ranges are [-1, 1]
    or inside; first_round_below names rounds after which the error is below each eps."""
    text = (CONFIGS / "paper-nodos.toml").read_text()
    text = re.sub(r"theta0 = [^\n]+", "theta0 = 1e-9", text)
    text = re.sub(r"\nR = [^\n]+", "\nR = 1", text)
    cfg = parse(text, "tiny-theta")
    jammed = np.zeros(40, dtype=bool)
    jammed[1:21] = True
    r = simulate(cfg, 40, jammed=jammed)
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    per_round_sat = []
    for k in range(40):
        before = team.saturations.copy()
        q = team.encode(k)
        team.step(k, None if jammed[k] else q)
        per_round_sat.append(team.saturations - before)
    delivered = [k for k in range(1, 40) if not jammed[k]]
    assert r["saturations"] == sum(per_round_sat).tolist()
    assert r["saturations_delivered"] == sum(per_round_sat[k] for k in delivered).tolist()
    assert r["saturations"] != r["saturations_delivered"]  # the jammed rounds' are counted
    assert sum(r["saturations"]) - sum(r["saturations_delivered"]) == sum(
        per_round_sat[k].sum() for k in range(1, 21))
    lo, hi = r["q_x_range"]
    assert -1 <= lo <= hi <= 1 and r["q_y_range"][0] >= -1 and r["q_y_range"][1] <= 1
    x_star = cfg.game.x_star
    err = {}
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    for k in range(40):
        q = team.encode(k)
        team.step(k, None if jammed[k] else q)
        err[k] = float(np.linalg.norm(team.x - x_star))
    for eps, k in r["first_round_below"].items():
        hits = [j for j in range(40) if err[j] <= float(eps)]
        assert k == (hits[0] if hits else None), (eps, k, hits[:3])


def test_first_round_below_on_the_paper_game():
    r = simulate(load(CONFIGS / "paper-nodos.toml"), 6000)
    f = r["first_round_below"]
    assert list(f) == ["1", "0.1", "0.01", "0.001"]
    assert 0 < f["1"] < f["0.1"] < f["0.01"] < f["0.001"] < 6000
    assert r["q_x_range"] == [-1, 1] and r["q_y_range"][0] < 0 < r["q_y_range"][1]
