import numpy as np
import pytest

from players.quantizer import HalfQuantizer, Quantizer, q_R


def test_rounding_edges_of_eq4():
    R = 3
    b = np.array([0.0, 0.49999999999999994, 0.5, -0.5, -0.49999999999999994, 1.4999999999999998,
                  1.5, 2.5, 3.5, 3.5000001, 100.0, -100.0])
    assert q_R(b, R).tolist() == [0, 0, 1, -1, 0, 1, 2, 3, 3, 3, 3, -3]


def test_symmetry():
    rng = np.random.default_rng(1)
    b = rng.normal(scale=5, size=10000)
    b = np.concatenate([b, np.arange(-20, 20) / 2])  # every half-integer tie
    assert (q_R(-b, 7) == -q_R(b, 7)).all()


def test_error_at_most_half_when_unsaturated():
    R = 5
    b = np.linspace(-(2 * R + 1) / 2, (2 * R + 1) / 2, 100001)
    assert np.abs(b - q_R(b, R)).max() <= 0.5


def test_saturation_count_is_strictly_beyond_the_range():
    q = Quantizer(2)
    b = np.array([2.5, -2.5, 2.5000001, -2.5000001, 0.0])
    assert q.saturated(b).tolist() == [False, False, True, True, False]


def test_half_variant_is_integers_on_the_wire():
    h = HalfQuantizer(1)
    assert h.index(np.array([0.49, 0.5, -0.5, 7.0, -0.2])).tolist() == [0, 1, -1, 1, 0]
    assert h.step == 0.5


@pytest.mark.parametrize("R", [1, 2, 262143])
def test_integers_within_range(R):
    b = np.random.default_rng(R).normal(scale=10 * R, size=1000)
    z = q_R(b, R)
    assert z.dtype.kind == "i" and np.abs(z).max() <= R
