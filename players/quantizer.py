"""The quantizer q_R of eq. (4), and the 'half' variant of Section V's last paragraph.

A quantizer maps a real b to an integer index z (what travels on the wire) and a level
`step` such that the decoded value is z * step. For q_R the step is 1; for the half
variant the index is sign(b) and the step is 1/2.
"""

from __future__ import annotations

import numpy as np


class Quantizer:
    """q_R(b): round half away from zero, saturating at +-R (eq. (4))."""

    name = "uniform"
    step = 1.0

    def __init__(self, R: int):
        self.R = int(R)

    def index(self, b: np.ndarray) -> np.ndarray:
        a = np.abs(b)
        f = np.floor(a)
        # f + (a - f >= 1/2) is exact: a - floor(a) has no rounding error, unlike floor(a + 1/2).
        z = f + (a - f >= 0.5)
        np.minimum(z, self.R, out=z)
        return np.copysign(z, b).astype(np.int64)

    def saturated(self, b: np.ndarray) -> np.ndarray:
        """Inputs whose quantization error exceeds 1/2, i.e. |b| > (2R+1)/2."""
        return np.abs(b) > self.R + 0.5


class HalfQuantizer(Quantizer):
    """q(b) = 0 for |b| < 1/2, sign(b)/2 otherwise: the variant the paper says fails."""

    name = "half"
    step = 0.5

    def index(self, b: np.ndarray) -> np.ndarray:
        return np.where(np.abs(b) >= 0.5, np.sign(b), 0.0).astype(np.int64)

    def saturated(self, b: np.ndarray) -> np.ndarray:
        return np.abs(b) > 1.0


def q_R(b, R: int) -> np.ndarray:
    """Eq. (4) elementwise, as integers."""
    return Quantizer(R).index(np.asarray(b, dtype=float))


def make_quantizer(name: str, R: int) -> Quantizer:
    return {"uniform": Quantizer, "half": HalfQuantizer}[name](R)
