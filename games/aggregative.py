"""An aggregative game with log utilities: N users share a resource priced by its total use.

User i takes x_i > -1, has utility w_i log(1 + x_i) and pays the price c + k S per unit at the
aggregate S = sum_j x_j. It minimises f_i(x) = x_i (c + k S) - w_i log(1 + x_i), so

    df_i/dx_i = c + k S + k x_i - w_i / (1 + x_i)

(not a polynomial: x* has no closed form). In Algorithm 1 player i evaluates this at z:
z[i] = x_i, z[j] = its estimate y_ij of x_j. `i` is 0-based (player 1 is i = 0). No batch
variant: the runs call this once per player and round. Used by configs/aggregative.toml.
"""

from __future__ import annotations

import math


def gradient(i, z, w, c, k):
    """df_i/dx_i at z (a numpy array of N floats)."""
    S = 0.0
    for v in z:  # in order: S is the same float wherever it is evaluated
        S += float(v)
    x = float(z[i])
    return c + k * S + k * x - w[i] / (1.0 + x) if x > -1.0 else math.nan
