"""The quantizer q_R of eq. (4), and the 'half' variant of Section V's last paragraph.

A quantizer maps a real b to an integer index z (what travels on the wire) and a level
`step` such that the decoded value is z * step. For q_R the step is 1; for the half
variant the index is sign(b) and the step is 1/2.

Both are z = sign(b) |z| with |z| a function of |b|. `encoder(shape)` returns a reusable
`Encoder` that computes |b|, |z| and the saturation count of a whole array in place, as
players.player.Players does every round; `index` and `saturated` are the same arithmetic.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray


class Encoder:
    """Buffers for quantizing arrays of one shape, again and again, without allocating.

    After `enc(b)`: enc.a = |b|, enc.z = |index(b)| as floats, enc.sat (floats holding
    exact integer counts) has grown by 1 where b is saturated, and enc.over says where.
    """

    def __init__(self, shape: tuple[int, ...]) -> None:
        self.a, self.z, self.sat = np.empty(shape), np.empty(shape), np.zeros(shape)
        self.over: NDArray[np.bool_] = np.zeros(shape, dtype=bool)

    def __call__(self, b: NDArray[np.float64]) -> None:
        raise NotImplementedError


class _RoundingEncoder(Encoder):
    """|q_R(b)| = min(f + (a - f >= 1/2), R), f = floor(a), a = |b|; saturated: a > R + 1/2.

    f + (a - f >= 1/2) is exact: a - floor(a) has no rounding error, unlike floor(a + 1/2).
    A ufunc call mixing bool and float costs ~1 us (a simulator round has ~20 us), so the two
    comparisons are one over stacked operands, a > R + 1/2 being a >= the next float above
    R + 1/2, and f + round-up and sat + saturated are one addition.
    """

    def __init__(self, shape: tuple[int, ...], R: NDArray[np.float64], limit: float) -> None:
        self._X = np.empty((2, *shape))  # [a - f, a]
        self._Y = np.zeros((2, *shape))  # [f, then |q_R(b)|; saturation count]
        self._T = np.empty((2, *shape))  # thresholds, as same-shape operands (cheaper)
        self._T[0], self._T[1] = 0.5, np.nextafter(limit, np.inf)
        self._C = np.empty((2, *shape), dtype=bool)
        self._R = R
        self.a, self.z, self.sat = self._X[1], self._Y[0], self._Y[1]
        self.over = self._C[1]

    def __call__(self, b: NDArray[np.float64]) -> None:
        a, z = self.a, self.z
        np.abs(b, a)
        np.floor(a, z)
        np.subtract(a, z, self._X[0])
        np.greater_equal(self._X, self._T, self._C)
        np.add(self._Y, self._C, self._Y)
        np.minimum(z, self._R, out=z)


class _HalfEncoder(Encoder):
    """|index(b)| = (|b| >= 1/2) (a NaN compares False: 0); saturated: |b| > limit."""

    def __init__(self, shape: tuple[int, ...], limit: float) -> None:
        super().__init__(shape)
        self._limit = limit

    def __call__(self, b: NDArray[np.float64]) -> None:
        np.abs(b, self.a)
        np.greater_equal(self.a, 0.5, self.z)
        np.add(self.sat, np.greater(self.a, self._limit, self.over), self.sat)


class Quantizer:
    """q_R(b): round half away from zero, saturating at +-R (eq. (4))."""

    name = "uniform"
    step = 1.0

    def __init__(self, R: int) -> None:
        self.R = int(R)
        # saturated: the quantization error exceeds 1/2, i.e. |b| > (2R+1)/2
        self.limit = self.R + 0.5

    def encoder(self, shape: tuple[int, ...]) -> Encoder:
        # R as a 0-d array: a cheaper ufunc operand than a Python int
        return _RoundingEncoder(shape, np.array(float(self.R)), self.limit)

    def index(self, b: NDArray[np.float64]) -> NDArray[np.int64]:
        enc = self.encoder(np.shape(b))
        enc(b)
        return np.copysign(enc.z, b).astype(np.int64)

    def saturated(self, b: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Inputs whose quantization error exceeds the level's half-width: |b| > limit."""
        return np.abs(b) > self.limit


class HalfQuantizer(Quantizer):
    """q(b) = 0 for |b| < 1/2, sign(b)/2 otherwise: the variant the paper says fails."""

    name = "half"
    step = 0.5

    def __init__(self, R: int) -> None:
        super().__init__(R)
        self.limit = 1.0  # levels 0 and +-1/2: the error exceeds 1/2 beyond |b| = 1

    def encoder(self, shape: tuple[int, ...]) -> Encoder:
        return _HalfEncoder(shape, self.limit)


def q_R(b: ArrayLike, R: int) -> NDArray[np.int64]:
    """Eq. (4) elementwise, as integers."""
    return Quantizer(R).index(np.asarray(b, dtype=float))


def make_quantizer(name: str, R: int) -> Quantizer:
    return {"uniform": Quantizer, "half": HalfQuantizer}[name](R)
