"""The attackers: random losses (kind = "bernoulli") and the worst-case time-constrained
attacker within a budget of Assumptions 3-4 (kind = "budget"), in every layout."""

from __future__ import annotations

import json
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qnash import wire
from qnash.config import parse
from qnash.errors import ConfigError
from qnash.jammer.budget import Budget, attacker, needed
from qnash.jammer.dos import Schedule
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, one_line_exit_2, run_cli
from tests.emulation import assert_same_result, assert_whole, decisions, up, verify

DELTA = 0.01
PAPER = (CONFIGS / "paper.toml").read_text()


def with_dos(dos: str, rounds: int | None = None, base: str = PAPER) -> str:
    """paper.toml with its [dos] table replaced (and [run].rounds)."""
    i, j = base.index("[dos]"), base.index("[algorithm]")
    text = base[:i] + "[dos]\n" + dos.strip() + "\n\n" + base[j:]
    return text.replace("rounds = 150000", f"rounds = {rounds}") if rounds else text


def outcome(b: Budget, K: int) -> tuple[Schedule, int, float]:
    """The attacker's schedule over K rounds, its successful rounds, Lemma 1's floor."""
    s = attacker(b, DELTA, K * DELTA)
    return s, K - int(s.jammed(K, DELTA).sum()), b.lemma1_bound(K, DELTA)


# -- bernoulli ------------------------------------------------------------------------------

@pytest.mark.parametrize("p", [0.02, 0.5, 0.98])
def test_bernoulli_rate_is_p_and_a_pure_function_of_the_seed(p):
    K = 40000
    cfg = parse(with_dos(f'kind = "bernoulli"\np = {p}\nseed = 7', K))
    j = cfg.jammed()
    # the rate: within 5 standard deviations (binomial), and each round is the k-th draw
    assert abs(j.mean() - p) <= 5 * math.sqrt(p * (1 - p) / K)
    assert (j == (np.random.default_rng(7).random(K) < p)).all()
    # independent rounds: a jammed round is followed by a jammed one with probability p
    assert abs(j[1:][j[:-1]].mean() - p) <= 5 * math.sqrt(p * (1 - p) / j[:-1].sum())
    again = parse(with_dos(f'kind = "bernoulli"\np = {p}\nseed = 7', K))
    assert again.schedule.intervals() == cfg.schedule.intervals()
    other = parse(with_dos(f'kind = "bernoulli"\np = {p}\nseed = 8', K))
    assert (other.jammed() != j).any()
    # each run of losses is [a Delta, b Delta): the share of DoS time is the share of rounds
    s = cfg.schedule
    assert s.tau.sum() == pytest.approx(j.sum() * DELTA)


def test_bernoulli_extremes_and_summary_seed():
    assert not parse(with_dos('kind = "bernoulli"\np = 0\nseed = 1', 500)).jammed().any()
    assert parse(with_dos('kind = "bernoulli"\np = 1\nseed = 1', 500)).jammed().all()
    cfg = parse(with_dos('kind = "bernoulli"\np = 0.3\nseed = 11', 300))
    assert simulate(cfg)["seed"] == 11


# -- the budget attacker --------------------------------------------------------------------

# kappa >= (tau_D/T)(1 - 1/T): the duration bucket holds one dwell time's share of DoS
REACHABLE = [
    Budget(1, 0.7, 30.0, 1500 / 1465),  # Section V's averages: configs/paper-budget.toml
    Budget(1, 1.0, 30.0, 1500 / 1465),
    Budget(1, 0.1, 0.05, 2.0),
    Budget(3.5, 0.37, 0.173, 1.7),
    Budget(4, 0.3, 1.37, 1.3),
    Budget(2, 2.0, 7.3, 1.25),
]
MARGIN = 4  # rounds above Lemma 1's floor (measured: 2 to 3.6)


@pytest.mark.parametrize("b", REACHABLE, ids=str)
def test_budget_attacker_keeps_to_its_budget_and_reaches_lemma1s_floor(b):
    K = 150000
    s, ok, floor = outcome(b, K)
    need = needed(s, 2 * K * DELTA, b.tau_D, b.T, DELTA)  # every window, also past the end
    assert need.satisfies(b), (float(need.eta), float(need.kappa))
    assert floor <= ok <= floor + MARGIN


@settings(max_examples=60, deadline=None)
@given(eta=st.sampled_from([1.0, 1.5, 2.0, 3.0]), kappa=st.floats(0, 0.2),
       dwell=st.floats(1.01, 40), T=st.floats(1.05, 6), K=st.integers(1, 3000))
def test_budget_attacker_always_satisfies_its_budget_and_lemma1(eta, kappa, dwell, T, K):
    """Any budget: satisfied exactly over every window, and Lemma 1's floor (a theorem about
    every schedule within the budget) holds."""
    b = Budget(eta, kappa, dwell * DELTA, T)
    s, ok, floor = outcome(b, K)
    assert needed(s, 2 * K * DELTA, b.tau_D, b.T, DELTA).satisfies(b)
    assert ok >= floor - 1e-9
    # every interval covers whole rounds: starts on the grid, a pulse or past a round by EPS
    assert np.allclose(s.h / DELTA, np.round(s.h / DELTA))


def test_a_larger_budget_never_jams_fewer():
    base = Budget(1, 0.05, 0.3, 2.0)
    jams = [outcome(b, 20000)[1] for b in (base, Budget(2, 0.05, 0.3, 2.0),
                                          Budget(1, 0.1, 0.3, 2.0), Budget(1, 0.05, 0.2, 2.0),
                                          Budget(1, 0.05, 0.3, 1.5))]
    assert all(j <= jams[0] for j in jams[1:]), jams


def _best(b: Budget, K: int) -> int:
    """Brute force: the fewest successful rounds of any schedule of intervals over whole rounds
    (a run a..e: a pulse, or [a D, (e + EPS) D)) within b, by trying every one."""
    from qnash.jammer.budget import EPS

    best = K
    D = Fraction(DELTA)

    def ok(blocks):
        s = Schedule(np.array([a for a, _ in blocks], float) * DELTA,
                     np.array([0.0 if e == a else float((e - a + EPS) * D) for a, e in blocks]))
        return needed(s, 2 * K * DELTA, b.tau_D, b.T, DELTA).satisfies(b)

    def grow(k, blocks, jammed):
        nonlocal best
        best = min(best, K - jammed)
        if K - jammed - (K - k) >= best:  # jamming all the rest would not beat it
            return
        for a in range(k, K):
            for e in range(a, K):
                nb = blocks + [(a, e)]
                if not ok(nb):
                    break  # a longer run only needs more
                grow(e + 1, nb, jammed + e - a + 1)
    grow(0, [], 0)
    return best


def test_budget_attacker_is_the_worst_case_on_short_runs():
    """Against every schedule of 8 to 10 rounds, on 20 random budgets: none jams more than
    one round more, and on most none jams more at all."""
    import random

    rng = random.Random(1)
    gaps = []
    for _ in range(20):
        b = Budget(rng.choice([1, 1.5, 2, 3]), round(rng.uniform(0, 0.06), 3),
                   round(rng.uniform(0.011, 0.08), 3), round(rng.uniform(1.05, 4), 2))
        K = rng.choice([8, 9, 10])
        gaps.append(outcome(b, K)[1] - _best(b, K))
    assert min(gaps) >= 0 and max(gaps) <= 1 and gaps.count(0) >= 16, gaps


@pytest.mark.parametrize("b", [
    Budget(1, 0.0, 0.01, 5.0),  # tau_D = Delta: a pulse at every round, no duration at all
    Budget(1, 0.0, 0.005, 5.0),  # tau_D < Delta
    Budget(1, 0.04, 0.04, 4 / 3),  # 1/T + Delta/tau_D = 1 exactly, kappa >= tau_D (1 - 1/T)
    Budget(2, 0.03, 0.025, 1.6),  # a dwell time not a whole number of rounds: eta >= 2
    Budget(2, 1.0, 30.0, 1.0 / (1 - 0.01 / 30)),  # Section V's dwell time, 1/T = 1 - Delta/tau_D
], ids=str)
def test_maximum_resilience_past_the_bound_every_round_is_jammed(b):
    """The paper's maximum resilience: with 1/T + Delta/tau_D >= 1 (and eta >= 1, kappa >=
    tau_D (1 - 1/T) + Delta, enough to span one dwell time) every transmission is denied."""
    assert b.resilience(DELTA) >= 1 - 1e-12
    K = 50000
    s, ok, _ = outcome(b, K)
    assert ok == 0
    assert needed(s, 2 * K * DELTA, b.tau_D, b.T, DELTA).satisfies(b)


def test_an_empty_budget_jams_nothing():
    assert outcome(Budget(0.9, 5.0, 1.0, 2.0), 1000)[1] == 1000  # eta < 1: no start at all


# -- the config -----------------------------------------------------------------------------

@pytest.mark.parametrize("dos,needles", [
    ('kind = "bernoulli"\np = 1.5\nseed = 1', ("[dos].p", "<= 1")),
    ('kind = "bernoulli"\np = -0.1\nseed = 1', ("[dos].p", ">= 0")),
    ('kind = "bernoulli"\np = 0.5', ("[dos].seed", "missing")),
    ('kind = "bernoulli"\np = 0.5\nseed = 1\ntransitions = 3', ("[dos].transitions", "not used")),
    ('kind = "budget"\neta = -1\nkappa = 1\ntau_D = 1\nT = 2', ("[dos].eta", ">= 0")),
    ('kind = "budget"\neta = 1\nkappa = -1\ntau_D = 1\nT = 2', ("[dos].kappa", ">= 0")),
    ('kind = "budget"\neta = 1\nkappa = 1\ntau_D = 0\nT = 2', ("[dos].tau_D", "> 0")),
    ('kind = "budget"\neta = 1\nkappa = 1\ntau_D = 1\nT = 1', ("[dos].T", "> 1")),
    ('kind = "budget"\neta = 1\nkappa = 1\ntau_D = 1', ("[dos].T", "missing")),
    ('kind = "budget"\neta = 1\nkappa = 1\ntau_D = 1e-6\nT = 2', ("[dos].tau_D", "at most")),
    ('kind = "budget"\neta = 1\nkappa = 1\ntau_D = 1\nT = 2\np = 0.5', ("[dos].p", "not used")),
    ('kind = "none"\nbudget = 3', ("[dos].budget", "table")),
    ('kind = "none"\n[dos.budget]\neta = 1\nkappa = 1\ntau_D = 1\nT = 2\nrho = 1',
     ("[dos.budget].rho", "unknown key")),
    ('kind = "none"\n[dos.budget]\neta = 1\nkappa = 1\ntau_D = 1\nT = 0.5',
     ("[dos.budget].T", "> 1")),
])
def test_bad_attacker_keys_are_one_line_errors(dos, needles):
    with pytest.raises(ConfigError) as e:
        parse(with_dos(dos, 1000), "c.toml")
    line = str(e.value)
    assert len(line.splitlines()) == 1 and line.startswith("c.toml: ")
    assert all(n in line for n in needles), line


@pytest.mark.parametrize("cmd,dos,needle", [
    ("schedule", 'kind = "bernoulli"\np = 1.5\nseed = 1', "[dos].p"),
    ("simulate", 'kind = "budget"\neta = 1\nkappa = 1\ntau_D = 0\nT = 2', "[dos].tau_D"),
])
def test_bad_attacker_keys_exit_2(tmp_path, cmd, dos, needle):
    p = tmp_path / "c.toml"
    p.write_text(with_dos(dos, 1000))
    one_line_exit_2(run_cli(cmd, p), needle)


def test_a_budget_override_names_its_set(tmp_path):
    r = run_cli("schedule", CONFIGS / "paper.toml", "--set", "dos.budget.eta=1",
                "--set", "dos.budget.kappa=1", "--set", "dos.budget.tau_D=30",
                "--set", "dos.budget.T=0.9")
    one_line_exit_2(r, "[dos.budget].T", "from --set dos.budget.")


# -- every layout takes the new kinds -------------------------------------------------------

@pytest.mark.parametrize("dos", ['kind = "bernoulli"\np = 0.6\nseed = 3',
                                 'kind = "budget"\neta = 2\nkappa = 0.05\ntau_D = 0.2\nT = 2'])
def test_a_whole_run_in_one_process_is_simulate(tmp_path, dos):
    cfg = parse(with_dos(dos, base=(CONFIGS / "paper-nodos.toml").read_text()))
    out = tmp_path / "run.mcap"
    res = run_in_process(cfg, 400, out, log=lambda m: None)
    assert_same_result(res, simulate(cfg, 400))
    codes = decisions(out)
    assert [c == wire.JAMMED for _, c in sorted(codes.items())] == cfg.jammed(400).tolist()
    assert 0 < cfg.jammed(400).sum() < 400
    assert_whole(out, 400)  # replay --verify, and info calls it complete


@pytest.mark.slow
def test_lockstep_processes_under_the_budget_attacker_equal_simulate(tmp_path):
    out = tmp_path / "budget.mcap"
    r = up(CONFIGS / "paper-budget.toml", 9000, out, "--lockstep")
    from tests.emulation import simulate as simulate_cli
    assert_same_result(r, simulate_cli(CONFIGS / "paper-budget.toml", 9000))
    assert r["decisions"]["jammed"] > 8000
    p = verify(out)
    assert p.returncode == 0 and p.stdout.startswith("verified 9000 rounds"), p.stdout + p.stderr


def test_sweep_seeds_a_bernoulli_schedule():
    from qnash.simulator import sweep as sw

    cfg = parse(with_dos('kind = "bernoulli"\np = 0.5\nseed = 1', 300), "b.toml")
    pts = sw.points([sw.parse_grid("dos.p=0.2,0.5")])
    assert [t.seed for t in sw.tasks(cfg.text, "b.toml", pts, 2, None, cfg)] == [0, 1, 0, 1]


# -- a schedule covers every round the run has, whichever flag set it -------------------------

@pytest.mark.parametrize("dos, share", [('kind = "bernoulli"\np = 0.5\nseed = 7', 0.5),
                                        ('kind = "periodic"\nperiod_s = 1.0\non_s = 0.5', 0.5)])
def test_rounds_beyond_run_rounds_are_jammed_as_the_first(dos, share):
    """--rounds 4000 past [run].rounds = 2000: the schedule's horizon follows the run, not
    [run].rounds (bernoulli p = 0.5 jammed 25 % of such a run); the same as setting
    run.rounds, and its first 2000 rounds those of the shorter run."""
    cfg = parse(with_dos(dos, 2000))
    j = cfg.jammed(4000)
    assert abs(j.mean() - share) < 0.03 and abs(j[2000:].mean() - share) < 0.05
    assert (j == parse(with_dos(dos, 4000)).jammed()).all()
    assert (j[:2000] == cfg.jammed()).all()


def test_the_budget_attacker_attacks_the_whole_of_a_longer_run(tmp_path):
    """paper-budget.toml --rounds 300000 jammed 48.9 % (the attacker idled after [run].rounds'
    150000); now 97.7 %, as with run.rounds = 300000; `schedule` says no note."""
    cfg = tmp_path / "budget.toml"
    cfg.write_text((CONFIGS / "paper-budget.toml").read_text().replace(
        "rounds = 150000", "rounds = 15000"))
    r = run_cli("schedule", cfg, "--rounds", 30000, "--json")
    longer = json.loads(r.stdout)
    same = json.loads(run_cli("schedule", cfg, "--set", "run.rounds=30000", "--json").stdout)
    assert longer["jammed_rounds"] == same["jammed_rounds"] and longer["schedule_ends"] is None
    assert longer["jammed_rounds"] / 30000 > 0.95 and longer["budget"]["satisfied"]


def test_an_explicit_horizon_says_where_the_schedule_ends(tmp_path):
    """horizon_s shorter than the run: kept (the user's), and said: schedule's table and a
    note on stderr from simulate (its --json stdout unchanged)."""
    cfg = tmp_path / "b.toml"
    cfg.write_text(with_dos('kind = "bernoulli"\np = 0.5\nseed = 7\nhorizon_s = 10.0', 2000))
    note = "[dos].horizon_s = 10 s ends the DoS schedule at round 1000 of 2000"
    assert note in run_cli("schedule", cfg).stdout
    r = run_cli("simulate", cfg, "--json")
    assert note in r.stderr and json.loads(r.stdout)["successful_rounds"] > 1000
    assert note not in run_cli("simulate", cfg, "--rounds", 1000).stderr


@pytest.mark.slow
def test_up_and_simulate_out_beyond_run_rounds_agree_and_verify(tmp_path):
    """The emulation past [run].rounds: the jammer's schedule is the simulator's (bit for bit)
    and both recordings verify (their DoS metadata is the longer run's)."""
    cfg = tmp_path / "b.toml"
    cfg.write_text(with_dos('kind = "bernoulli"\np = 0.5\nseed = 7', 200))
    sim = run_cli("simulate", cfg, "--rounds", 400, "--json", "--out", tmp_path / "s.mcap")
    assert sim.returncode == 0, sim.stderr
    s = json.loads(sim.stdout)
    assert 150 < 400 - s["successful_rounds"] < 250  # half of 400, not of 200
    res = up(cfg, 400, tmp_path / "u.mcap")
    assert_same_result(res, s)
    for f in ("s.mcap", "u.mcap"):
        v = verify(tmp_path / f)
        assert v.returncode == 0 and "verified 400 rounds" in v.stdout, v.stdout + v.stderr
