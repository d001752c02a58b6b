"""A Cournot oligopoly with nonlinear (concave quadratic) inverse demand and quadratic costs.

Firm i produces x_i; the price is p(S) = a - b S - e S^2 at the total output S = sum_j x_j;
its cost is c_i x_i + d_i x_i^2 / 2. It minimises f_i(x) = c_i x_i + d_i x_i^2 / 2 - x_i p(S),
so

    df_i/dx_i = c_i + d_i x_i - p(S) - x_i p'(S) = c_i + d_i x_i - a + b S + e S^2 + x_i (b + 2 e S).

In Algorithm 1 player i evaluates this at z: z[i] = x_i, z[j] = its estimate y_ij of x_j.
`i` is 0-based (player 1 is i = 0). Used by configs/cournot.toml.
"""

from __future__ import annotations

import numpy as np


def _total(z):
    """S = z_0 + z_1 + ... in this order, row by row: the same bits for one row or many."""
    S = z[..., 0]
    for j in range(1, z.shape[-1]):
        S = S + z[..., j]
    return S


def gradient(i, z, a, b, e, c, d):
    """df_i/dx_i at z (a numpy array of N floats)."""
    S = _total(z)
    x = z[i]
    return float(c[i] + d[i] * x - a + b * S + e * S * S + x * (b + 2 * e * S))


def gradient_batch(i, Z, a, b, e, c, d):
    """The same for rows Z[p] of players i[p] (i: an int array): what the runs evaluate."""
    S = _total(Z)
    x = Z[np.arange(len(i)), i]
    c, d = np.asarray(c)[i], np.asarray(d)[i]
    return c + d * x - a + b * S + e * S * S + x * (b + 2 * e * S)
