import json
import math
from fractions import Fraction

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from qnash.jammer.budget import Budget, needed
from qnash.jammer.dos import Schedule, stats
from tests.conftest import CONFIGS, run_cli


def test_round_jammed_iff_k_delta_in_an_interval():
    s = Schedule.from_intervals([[0.1, 0.05], [0.3, 0.0]])  # [0.1, 0.15) and a pulse at 0.3
    j = s.jammed(40, 0.01)
    assert np.flatnonzero(j).tolist() == [10, 11, 12, 13, 14, 30]


def test_random_schedule_has_the_requested_statistics():
    s = Schedule.random(50, 1465.0, 1500.0, seed=3)
    st = stats(s, 1500.0, 0.01)
    assert st.transitions == 50
    assert st.dos_duration_s == pytest.approx(1465.0)
    assert st.tau_D == pytest.approx(30.0)
    assert st.inv_T == pytest.approx(1465 / 1500)
    assert (np.diff(s.h) > 0).all()
    again = Schedule.random(50, 1465.0, 1500.0, seed=3)
    assert (again.h == s.h).all() and (again.tau == s.tau).all()  # a pure function of the seed


def test_eta_kappa_are_the_smallest_constants():
    s = Schedule.periodic(1.0, 0.4, 0.0, 10.0)
    st = stats(s, 10.0, 0.01)
    assert st.tau_D == pytest.approx(1.0) and st.inv_T == pytest.approx(0.4)
    # brute force over a grid of windows
    h, e = s.h, s.h + s.tau
    ts = np.linspace(0, 10, 1001)
    worst_n = worst_x = 0.0
    for a in ts[::10]:
        for b in ts[ts >= a][::5]:
            n = ((h >= a) & (h <= b)).sum()
            x = np.clip(np.minimum(e, b) - np.maximum(h, a), 0, None).sum()
            worst_n = max(worst_n, n - (b - a) / st.tau_D)
            worst_x = max(worst_x, x - (b - a) * st.inv_T)
    assert worst_n <= st.eta + 1e-9 and worst_n > st.eta - 0.05
    assert worst_x <= st.kappa + 1e-9 and worst_x > st.kappa - 0.05


def test_no_dos():
    st = stats(Schedule.none(), 100.0, 0.01)
    assert st.transitions == 0 and math.isinf(st.tau_D) and st.resilience == 0 and st.within_bound


# -- the budget of Assumptions 3-4, over every window ---------------------------------------

def _brute(s: Schedule, horizon: float, tau_D: float, T: float) -> tuple[Fraction, Fraction]:
    """The smallest eta and kappa by trying every window [tau, t] whose ends are instants of
    the schedule (where n and |Xi| - (t - tau)/T change slope), in exact arithmetic."""
    keep = [(Fraction(a), min(Fraction(a) + Fraction(b), Fraction(horizon)))
            for a, b in zip(s.h, s.tau) if a <= horizon]
    pts = sorted({Fraction(0), Fraction(horizon), *(a for a, _ in keep), *(e for _, e in keep)})
    eta = kappa = Fraction(0)
    for i, lo in enumerate(pts):
        for hi in pts[i:]:
            n = sum(lo <= a <= hi for a, _ in keep)
            cut = sorted((max(a, lo), min(e, hi)) for a, e in keep if min(e, hi) > max(a, lo))
            xi, end = Fraction(0), None
            for a, e in cut:
                if end is None or a > end:
                    xi, end = xi + e - a, e
                elif e > end:
                    xi, end = xi + e - end, e
            eta = max(eta, n - (hi - lo) / Fraction(tau_D))
            kappa = max(kappa, xi - (hi - lo) / Fraction(T))
    return eta, kappa


_iv = st.tuples(st.integers(0, 40).map(lambda v: v / 4),
                st.one_of(st.just(0.0), st.floats(0, 3, allow_subnormal=False)))


@settings(max_examples=150, deadline=None)
@given(iv=st.lists(_iv, max_size=7), tau_D=st.floats(0.05, 10), T=st.floats(1.01, 5),
       horizon=st.sampled_from([5.0, 8.5, 10.0, 12.0]))
def test_budget_check_is_exact_over_every_window(iv, tau_D, T, horizon):
    s = Schedule.from_intervals(iv)
    need = needed(s, horizon, tau_D, T, 0.01)
    assert (need.eta, need.kappa) == _brute(s, horizon, tau_D, T)


def test_budget_check_is_not_an_average_from_0():
    """From 0 both schedules keep to the budget; on one window they do not."""
    b = Budget(eta=1, kappa=0.5, tau_D=2.0, T=5.0)
    burst = Schedule.from_intervals([[9 + 0.01 * q, 0.0] for q in range(5)])  # 5 pulses
    st_ = stats(burst, 10.0, 0.01)
    assert st_.transitions <= b.eta + 10 / b.tau_D  # n(0, 10) = 5 <= 6
    assert not needed(burst, 10.0, b.tau_D, b.T, 0.01).satisfies(b)
    long = Schedule.from_intervals([[8.0, 2.0]])  # |Xi(0, 10)| = 2 <= 0.5 + 10/5
    assert not needed(long, 10.0, b.tau_D, b.T, 0.01).satisfies(b)
    assert float(needed(long, 10.0, b.tau_D, b.T, 0.01).kappa) == pytest.approx(2 - 2 / 5)
    assert needed(long, 10.0, b.tau_D, 1.25, 0.01).satisfies(Budget(1, 0.4, 2.0, 1.25))


def _schedule(capsys, *args) -> dict:
    """qnash schedule ARGS --json in this process."""
    from qnash.cli import main

    with pytest.raises(SystemExit) as e:
        main(["schedule", *map(str, args), "--json"])
    out, err = capsys.readouterr()
    assert (e.value.code or 0) == 0, err
    return json.loads(out)


def test_schedule_reports_the_budget_and_lemma1(capsys):
    r = _schedule(capsys, CONFIGS / "paper-budget.toml")
    b = r["budget"]
    assert b["satisfied"] and (b["eta"], b["kappa"], b["tau_D"]) == (1.0, 0.7, 30.0)
    assert b["kappa_needed"] <= 0.7 and b["eta_needed"] == 1.0
    assert r["lemma1_bound"] <= r["successful_rounds"] <= r["lemma1_bound"] + 4
    # any schedule against a [dos.budget]: Section V's random one needs eta = 5.08
    r = _schedule(capsys, CONFIGS / "paper.toml", *_budget_sets(2, 30, 30, 1.02))
    assert not r["budget"]["satisfied"] and r["budget"]["eta_needed"] > 5
    assert r["budget"]["kappa_needed"] < 30
    r = _schedule(capsys, CONFIGS / "paper.toml", *_budget_sets(6, 5, 30, 1.02))
    assert r["budget"]["satisfied"] and r["successful_rounds"] >= r["lemma1_bound"]
    assert _schedule(capsys, CONFIGS / "paper.toml")["budget"] is None


def _budget_sets(eta, kappa, tau_D, T) -> list[str]:
    return [a for k, v in (("eta", eta), ("kappa", kappa), ("tau_D", tau_D), ("T", T))
            for a in ("--set", f"dos.budget.{k}={v}")]


def test_schedule_with_a_budget_at_a_terminal():
    from tests.test_terminal import assert_clean, at_terminal, qnash

    rc, text = at_terminal(qnash("schedule", CONFIGS / "paper-budget.toml"), 120)
    assert_clean(rc, text)
    lines = [" ".join(ln.split()) for ln in text.lines]
    assert "over every window satisfied" in lines, text
    assert "Lemma 1 floor at k = 150000 3379" in lines, text
    assert "successful rounds 3381 (floor + 2)" in lines, text
    rc, text = at_terminal(qnash("schedule", CONFIGS / "paper.toml",
                                 *_budget_sets(2, 30, 30, 1.02)), 120)
    assert_clean(rc, text)
    assert "over every window violated" in [" ".join(ln.split()) for ln in text.lines], text


def test_each_kappa_and_resilience_row_says_whose_it_is():
    """With a budget, schedule printed 'kappa' and 'needs eta, kappa' and '1/T + Delta/tau_D'
    twice without saying which tau_D and T each is at: every row's name is its own."""
    p = run_cli("schedule", CONFIGS / "paper-budget.toml")
    assert p.returncode == 0, p.stderr
    names = [ln.strip().split("  ")[0] for ln in p.stdout.splitlines()[1:]]
    assert len(names) == len(set(names)), names
    rows = {ln.strip().split("  ")[0]: ln.split("  ")[-1].strip()
            for ln in p.stdout.splitlines()[1:]}
    assert rows["tau_D = t / n(0,t) (s)"] == "30"
    assert rows["eta, kappa at that tau_D, T"] == "1, 0.685971 s"
    assert rows["needs eta, kappa at its tau_D, T"] == "1, 0.699767 s"
    assert rows["its 1/T + Delta/tau_D"] == "0.977" and rows["1/T + Delta/tau_D"] == "0.97746"
