"""Games with an affine pseudo-gradient P(x) = M x + b (Section II)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray


@dataclass(frozen=True)
class Game:
    """A game whose pseudo-gradient (eq. (2)) is P(x) = M x + b; row i is df_i/dx_i."""

    M: NDArray[np.float64]
    b: NDArray[np.float64]
    x0: NDArray[np.float64]

    @property
    def n(self) -> int:
        return len(self.b)

    @property
    def x_star(self) -> NDArray[np.floating[Any]]:
        """The unique NE: P(x*) = 0."""
        return np.linalg.solve(self.M, -self.b)

    @property
    def mu(self) -> float:
        """Assumption 2's strong monotonicity constant: lambda_min(sym M)."""
        return float(np.linalg.eigvalsh((self.M + self.M.T) / 2).min())

    @property
    def l(self) -> float:
        """Assumption 1's Lipschitz constant of P: ||M||_2."""
        return float(np.linalg.norm(self.M, 2))

    @classmethod
    def hvac(cls, rho: ArrayLike, xd: ArrayLike, p0: float, q0: float, x0: ArrayLike) -> "Game":
        """f_i = rho_i (x_i - xd_i)^2 + (p0 sum_j x_j + q0) x_i  (Section V).

        df_i/dx_i = 2 rho_i (x_i - xd_i) + p0 sum_j x_j + p0 x_i + q0.
        """
        rho, xd = np.asarray(rho, float), np.asarray(xd, float)
        n = len(rho)
        M = np.full((n, n), float(p0)) + np.diag(2 * rho + p0)
        b = -2 * rho * xd + q0
        return cls(M, b, np.asarray(x0, float))

    @classmethod
    def quadratic(cls, M: ArrayLike, b: ArrayLike, x0: ArrayLike) -> "Game":
        return cls(np.asarray(M, float), np.asarray(b, float), np.asarray(x0, float))
