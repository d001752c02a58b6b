import numpy as np
import pytest

from qnash.players.quantizer import HalfQuantizer, Quantizer, q_R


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


def _reference_index(b, R):
    """Eq. (4) as first written, one array operation at a time."""
    a = np.abs(b)
    f = np.floor(a)
    z = np.minimum(f + (a - f >= 0.5), R)
    return np.copysign(z, b).astype(np.int64)


@pytest.mark.parametrize("R", [1, 3, 262143])
def test_encoder_is_the_arithmetic_of_eq4_with_its_saturation_count(R):
    """The stacked one-pass encoder Players uses: same integers, same counts, even at ties,
    at +-(R + 1/2), its neighbouring floats, and +-inf / NaN."""
    rng = np.random.default_rng(R)
    edges = np.array([R + 0.5, np.nextafter(R + 0.5, np.inf), np.nextafter(R + 0.5, 0), R, R + 1,
                      0.49999999999999994, 0.5, 1.5, 2.5, 0.0, 1e300, np.inf, np.nan])
    b = np.concatenate([rng.normal(scale=2 * R, size=4001), np.arange(-40, 41) / 2, edges, -edges])
    b = b.reshape(-1, 2)
    q = Quantizer(R)
    enc = q.encoder(b.shape)
    with np.errstate(invalid="ignore"):  # NaN to int64: the same garbage both ways
        for _ in range(3):
            enc(b)
        assert (np.copysign(enc.z, b).astype(np.int64) == _reference_index(b, R)).all()
    assert (enc.sat == 3 * q.saturated(b)).all()
    assert np.array_equal(enc.a, np.abs(b), equal_nan=True)


def test_half_encoder():
    h = HalfQuantizer(1)
    b = np.array([0.49, 0.5, -0.5, 7.0, -0.2, 1.0, -1.0000001, np.inf, np.nan, -0.0])
    enc = h.encoder(b.shape)
    enc(b)
    with np.errstate(invalid="ignore"):
        ref = np.where(np.abs(b) >= 0.5, np.sign(b), 0.0).astype(np.int64)
    assert (np.copysign(enc.z, b).astype(np.int64) == ref).all()
    assert enc.sat.tolist() == h.saturated(b).tolist()
