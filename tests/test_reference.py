"""players/reference.py (Algorithm 1 equation by equation) is players.player.Players bit for bit."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from qnash.config import Config, load, parse
from qnash.players import reference
from qnash.players.player import Players
from qnash.players.reference import Reference
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS

PERIODIC = 'kind = "periodic"\nperiod_s = 0.5\non_s = 0.2\noffset_s = 0.13'  # 20 of 50 jammed

QUADRATIC = """
[game]
kind = "quadratic"          # P = M x + b, M not symmetric
M = [[3.0, 1.0, 0.0, 0.5], [-0.5, 2.5, 0.3, 0.0], [0.2, 0.0, 2.0, 0.4], [0.0, 0.6, -0.1, 3.0]]
b = [-1.0, 2.0, -3.0, 0.5]
x0 = [1.0, -2.0, 0.5, 0.0]
[graph]
kind = "edges"
edges = [[1, 2], [2, 3], [3, 4], [1, 3]]
weights = [0.7, 1.3, 0.4, 2.0]
[dos]
kind = "periodic"
period_s = 0.37
on_s = 0.11
[algorithm]
h = 0.1
delta = 0.01
gamma1 = 0.999
theta0 = 2.0
R = 1000
[run]
Delta = 0.01
rounds = 3000
"""


def variant(replace: dict[str, str], base: str = "paper-nodos.toml") -> Config:
    text = (CONFIGS / base).read_text()
    for old, new in replace.items():
        assert old in text, old
        text = text.replace(old, new)
    return parse(text, f"{base} with {replace}")


def shared(team: Players) -> bytes:
    """Every state Players holds, in a fixed order: s, zhat, the decoders Z of each
    neighbour's zhat (padded slots: of its own), the x_hat_j decoders (j in N_i), theta,
    the success count and the summary's per-player figures."""
    xhat_decoders = team._decoders[-1][team._weights[-1] > 0]
    return b"".join([team.s.tobytes(), team.zhat.tobytes(), team.Z.tobytes(),
                     xhat_decoders.tobytes(), np.float64(team._theta).tobytes(),
                     team.successes.tobytes(), team.max_abs_q_x.tobytes(),
                     team.max_abs_q_y.tobytes(), team.saturations.tobytes()])


def shared_ref(ref: Reference, slots: np.ndarray) -> bytes:
    """The same, from the paper's variables: Players' layout puts x_i at s[i, i] and x_hat_i
    at zhat[i, i] (and, separate, y_ii at s[i, N], y_hat_ii at zhat[i, N]); every decoder of
    player l's encoder holds the encoder's bits (separate: neighbour l's decoder at entry l
    holds y_hat_ll, at entry N y_hat_li)."""
    own = ~ref.off
    n = ref.N
    zhat = np.where(own, ref.x_hat[:, None], ref.y_hat)
    s = np.where(own, ref.x[:, None], ref.y)
    Z = zhat[slots]  # Z[i, d] = zhat of player slots[i, d]
    if ref.separate:
        zhat = np.hstack([zhat, np.diag(ref.y_hat)[:, None]])
        s = np.hstack([s, np.diag(ref.y)[:, None]])
        Z = zhat[slots]
        for i, d in np.ndindex(slots.shape):
            if (l := slots[i, d]) != i:  # a real neighbour (padded slots track zhat as is)
                Z[i, d, l], Z[i, d, n] = ref.y_hat[l, l], ref.y_hat[l, i]
    return b"".join([s.tobytes(), zhat.tobytes(),
                     Z.tobytes(), np.broadcast_to(ref.x_hat, (n, n))[ref.A > 0].tobytes(),
                     np.float64(ref.theta).tobytes(), np.full(n, ref.successes).tobytes(),
                     ref.max_abs_q_x.tobytes(), ref.max_abs_q_y.tobytes(),
                     ref.saturations.tobytes()])


def neighbour_slots(cfg: Config) -> np.ndarray:
    """slots[i, d]: whose zhat player i's decoder d holds: N_i in increasing order, padded
    with i to the maximum degree (as Players pads)."""
    D = cfg.graph.max_degree
    return np.array([(nb := cfg.graph.neighbours(i)) + [i] * (D - len(nb))
                     for i in range(cfg.n)])


def run(cfg: Config, rounds: int, ref: Reference | None = None) -> tuple[int | None, Reference]:
    """Step Players as simulator/simulate.py does, and the reference beside it; the first
    round after which some shared state differs in any bit, else None."""
    team = Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    ref = Reference(cfg.game, cfg.graph, cfg.algo) if ref is None else ref
    slots = neighbour_slots(cfg)
    assert shared(team) == shared_ref(ref, slots)
    with np.errstate(all="ignore"):  # theta -> 0: b = +-inf, 0/0; as in simulate()
        for k, jam in enumerate(cfg.jammed(rounds).tolist()):
            q = team.encode(k)
            team.step(k, None if jam else q)
            ref.step(k, delivered=not jam)
            if shared(team) != shared_ref(ref, slots):
                return k, ref
    return None, ref


CASES = {
    # the shipped configs; paper*.toml: a prefix with 8 DoS intervals, 407 rounds delivered
    "paper-nodos": (lambda: load(CONFIGS / "paper-nodos.toml"), 3000),
    "paper": (lambda: load(CONFIGS / "paper.toml"), 6500),
    "paper-r1": (lambda: load(CONFIGS / "paper-r1.toml"), 6500),  # R = 1: saturates
    # graphs of players/graph.py under periodic DoS
    "ring": (lambda: variant({'kind = "none"': PERIODIC}), 2000),
    "path": (lambda: variant({'"ring"': '"path"', 'kind = "none"': PERIODIC}), 2000),
    "star": (lambda: variant({'"ring"': '"star"', "h = 0.44": "h = 0.2",
                              'kind = "none"': PERIODIC}), 2000),
    "complete": (lambda: variant({'"ring"': '"complete"', "h = 0.44": "h = 0.15",
                                  'kind = "none"': PERIODIC}), 2000),
    "half quantizer": (lambda: variant({'"uniform"': '"half"', 'kind = "none"': PERIODIC}),
                       2000),
    "weighted edges, quadratic game": (lambda: parse(QUADRATIC, "quadratic"), 2000),
    # theta underflows to 0.0 after round 262: Q_R's inputs are +-inf and NaN (0/0) from then
    "theta -> 0": (lambda: variant({"gamma1 = 0.9992": "gamma1 = 0.01",
                                    'kind = "none"': PERIODIC}), 2000),
}


def reading(cfg: Config, self_estimate: str) -> Config:
    """cfg with [algorithm].self_estimate set."""
    return dataclasses.replace(cfg, algo=dataclasses.replace(cfg.algo, self_estimate=self_estimate))


@pytest.mark.parametrize("self_estimate", ["action", "separate"])
@pytest.mark.parametrize("case", CASES)
def test_reference_is_players_bit_for_bit(case, self_estimate):
    cfg, rounds = reading(CASES[case][0](), self_estimate), CASES[case][1]
    mismatch, ref = run(cfg, rounds)
    assert mismatch is None, (f"{case} ({self_estimate}): the reference differs from Players "
                              f"after round {mismatch}")
    assert ref.separate == (self_estimate == "separate")
    # not vacuous: many rounds of each kind ran, and x moved
    jammed = cfg.jammed(rounds)
    assert ref.k == rounds and ref.successes == int((~jammed).sum()) >= 400
    assert case == "paper-nodos" or jammed.sum() >= 400
    assert np.abs(ref.x - cfg.game.x0).max() > 1.0
    assert ref.theta < cfg.algo.theta0 and ref.max_abs_q_x.max() > 0
    if case in ("paper-r1", "half quantizer", "theta -> 0"):
        assert ref.saturations.sum() > 0
    assert (ref.theta == 0.0) == (case == "theta -> 0")


@pytest.mark.parametrize("self_estimate", ["action", "separate"])
def test_summary_from_the_reference_is_simulates(self_estimate):
    cfg, rounds = reading(load(CONFIGS / "paper.toml"), self_estimate), 4000
    ref = Reference(cfg.game, cfg.graph, cfg.algo)
    for k, jam in enumerate(cfg.jammed(rounds).tolist()):
        ref.step(k, delivered=not jam)
    r = simulate(cfg, rounds)
    assert r["x_final"] == ref.x.tolist() and r["theta_final"] == ref.theta
    assert r["successful_rounds"] == ref.successes
    assert r["max_abs_q_x"] == ref.max_abs_q_x.max()
    assert r["max_abs_q_y"] == ref.max_abs_q_y.max()
    assert r["saturations"] == ref.saturations.tolist()


def reversed_sums(monkeypatch) -> None:
    monkeypatch.setattr(reference, "in_order", lambda terms: reference.reduce(np.add, terms[::-1]))


def one_ulp_more_h(cfg: Config) -> Reference:
    algo = dataclasses.replace(cfg.algo, h=float(np.nextafter(cfg.algo.h, 1.0)))
    return Reference(cfg.game, cfg.graph, algo)


@pytest.mark.parametrize("case, perturb, within", [
    ("paper-nodos", "h", 100),
    ("paper-nodos", "reading", 300),  # Players separate, the reference action (and back)
    ("weighted edges, quadratic game", "reading", 300),
    ("paper-nodos", "order", 1000),  # (5)'s sum; (6a)'s happens to be exact on this ring
    ("weighted edges, quadratic game", "order", 100),
])
def test_a_changed_bit_is_seen(monkeypatch, case, perturb, within):
    """The comparison is sharp: h one ulp off, or the sums of (5) and (6a) in reverse order
    (the same real numbers), and the reference leaves Players within a few hundred rounds."""
    cfg = CASES[case][0]()
    if perturb == "order":
        reversed_sums(monkeypatch)
    if perturb == "reading":
        for a, b in (("action", "separate"), ("separate", "action")):
            other = reading(cfg, b)
            ref = Reference(other.game, other.graph, other.algo)
            # shared() of a separate Players has N + 1 columns: compare its action part
            team = Players(cfg.game, cfg.graph, reading(cfg, a).algo, range(cfg.n))
            for k in range(within):
                q = team.encode(k)
                team.step(k, q)
                ref.step(k, delivered=True)
            n = cfg.n
            assert team.s[:, :n].tobytes() != np.where(ref.off, ref.y, ref.x[:, None]).tobytes()
        return
    mismatch, _ = run(cfg, within, one_ulp_more_h(cfg) if perturb == "h" else None)
    assert mismatch is not None


def test_rounds_in_order():
    cfg = load(CONFIGS / "paper-nodos.toml")
    ref = Reference(cfg.game, cfg.graph, cfg.algo)
    ref.step(0, True)
    with pytest.raises(ValueError):
        ref.step(2, True)
