"""Whatever a python game's gradient returns, the answer is its float or one line naming
the player and the round (issue 22, case 12, over the whole space of return values:
`"1.5"` and True are not taken as 1.5 and 1.0, nor None reported as "returned nan")."""

import math
from decimal import Decimal
from fractions import Fraction

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from qnash.players.game import GameError, PythonGame

N, K = 4, 7
Z = np.tile(np.arange(1.0, N + 1), (N, 1))
IDS = np.arange(N)

VALUES = st.one_of(
    st.none(), st.booleans(), st.text(max_size=6), st.binary(max_size=4), st.integers(),
    st.floats(), st.complex_numbers(), st.decimals(), st.fractions(),
    st.lists(st.floats(), max_size=3), st.tuples(st.integers()),
    st.builds(np.float32, st.floats(width=32)), st.builds(np.float64, st.floats()),
    st.builds(np.int64, st.integers(-2**63, 2**63 - 1)), st.builds(np.bool_, st.booleans()),
    st.builds(np.array, st.floats()), st.builds(np.array, st.lists(st.floats(), max_size=2)),
    st.builds(np.array, st.text(max_size=3)),
    st.just(object()), st.just(Decimal("1.5")), st.just(Fraction(1, 3)),
)


def real(v) -> bool:
    """The oracle, written apart from players/game.py: a number that is an int or a float
    (numpy's too, a 0-d array of one), not a bool, and finite as a float."""
    if isinstance(v, np.ndarray):
        if v.shape != () or v.dtype.kind not in "fiu":
            return False
        v = v.item()
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        return False
    try:
        return math.isfinite(float(v))
    except OverflowError:  # an int past float's range
        return False


def game(bad: dict, v, batch: bool) -> PythonGame:
    def gradient(i, z):  # player 3 (i = 2) returns v once asked to; x* = (1, 2, 3, 4) before
        return v if bad["on"] and i == 2 else float(z[i] - (i + 1))

    def gradient_batch(ids, Zs):
        return v if bad["on"] else Zs[np.arange(len(ids)), ids] - (ids + 1)

    return PythonGame(N, np.zeros(N), gradient, gradient_batch if batch else None, {},
                      "path g.py: gradient", {"base": ".", "digest": "0"})


def gradients_once_returning(v, batch: bool) -> np.ndarray | GameError:
    """The pseudo-gradient at Z (round K) once the game returns v (x* found before), or the
    GameError it raised."""
    bad = {"on": False}
    g = game(bad, v, batch)
    bad["on"] = True
    try:
        return g.gradients(IDS, Z, k=K)
    except GameError as e:
        return e


def one_line(e: GameError) -> str:
    line = str(e)
    assert "\n" not in line and line.startswith(f"round {K}: "), line
    return line


@settings(max_examples=400, deadline=None)
@given(v=VALUES)
def test_a_gradient_returns_a_float_or_one_line_naming_player_and_round(v):
    out = gradients_once_returning(v, batch=False)
    if isinstance(out, GameError):
        e = out
        assert not real(v), (v, str(e))
        assert "the gradient of player 3 (path g.py: gradient)" in one_line(e)
    else:
        assert real(v), v
        assert out[2] == float(v) and out.tolist()[:2] == [0.0, 0.0]


@settings(max_examples=300, deadline=None)
@given(v=st.one_of(VALUES, st.lists(VALUES, min_size=N, max_size=N),
                   st.builds(np.array, st.lists(st.floats(), min_size=N, max_size=N)),
                   st.builds(np.array, st.lists(st.integers(-2**40, 2**40), min_size=N,
                                                max_size=N))))
def test_a_batch_returns_floats_or_one_line_naming_player_and_round(v):
    out = gradients_once_returning(v, batch=True)
    if isinstance(out, GameError):
        line = one_line(out)
        assert "gradient_batch (path g.py: gradient)" in line or "of player " in line, line
        ok = (isinstance(v, np.ndarray) and v.shape == (N,) and v.dtype.kind in "fiu"
              and np.isfinite(v.astype(float)).all())
        assert not ok, (v, line)
    else:
        a = np.asarray(v)
        assert a.shape == (N,) and a.dtype.kind in "fiu", v
        assert out.tolist() == a.astype(float).tolist()
