import math

import numpy as np
import pytest

from qnash.jammer.dos import Schedule, stats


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
