"""The unquantized reference of Fig. 4: Algorithm 1 with exact values on the wire.

The same game, graph, gains and DoS holds, but y_ij and x_j themselves are used in eq. (6)
instead of their decoded estimates: no encoders, no theta, no saturation.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from .game import Game, PythonGame
from .graph import Graph
from .player import Algorithm

Floats = npt.NDArray[np.float64]
STEP = 1 << 12  # rounds run between two reports of progress


def stepper(game: Game | PythonGame, graph: Graph, algo: Algorithm) -> Callable[[Floats], Floats]:
    """One delivered round (k not in H_q) of (5)-(6) with exact values: Y(k) -> Y(k+1).

    Y[i] is player i's vector: Y[i, i] = x_i, Y[i, j] = y_ij, and (self_estimate =
    "separate") Y[i, N] = y_ii, the layout of players.player.Players.
    For an affine game this is z(k+1) = A z(k) + c on z = Y.reshape(-1): players.design's
    closed_loop() builds A and c from these lines (tests/test_design.py checks they agree).
    """
    A, L, n = graph.A, graph.laplacian, game.n
    own = np.eye(n, dtype=bool)
    ids = np.arange(n)
    separate = algo.width(n) > n

    def step(Y: Floats) -> Floats:
        XY = Y[:, :n]  # x_i on the diagonal, y_ij off it
        x = np.diag(XY)
        # df_i/dx_i(x_i, y_-i), eq. (5)
        grad = (game.gradients(ids, XY) if isinstance(game, PythonGame)
                else game.b + (game.M * XY).sum(axis=1))
        # the estimates (6a) reads: y_lj, and for l = j x_j (action) or y_jj (separate)
        Est = np.where(own, Y[:, n][:, None], XY) if separate else XY
        # sum_l a_il (y_ij - y_lj) + a_ij (y_ij - x_j)   (eq. (6a), exact values; a_ii = 0)
        cons = L @ Est + A * (Est - x[None, :])
        y = Est - algo.h * cons
        new: Floats = np.where(own, (x - algo.delta * grad)[:, None], y)
        return np.hstack([new, np.diag(y)[:, None]]) if separate else new

    return step


def unquantized(game: Game | PythonGame, graph: Graph, algo: Algorithm, delivered: np.ndarray,
                progress: Callable[[int], None] | None = None) -> np.ndarray:
    """x(k) for k = 0 .. len(delivered): row k is the actions before round k; progress(k):
    the rounds run so far, every STEP rounds.

    Y[i] is player i's vector: Y[i, i] = x_i, Y[i, j] = y_ij (Y[i, N] = y_ii, separate), the
    layout of players.player.Players.
    """
    n = game.n
    own = np.eye(n, dtype=bool)
    step = stepper(game, graph, algo)
    Y = np.zeros((n, algo.width(n)))
    Y[:, :n][own] = game.x0
    xs = np.empty((len(delivered) + 1, n))
    xs[0] = game.x0
    for a in range(0, len(delivered), STEP):
        for k, ok in enumerate(delivered[a:a + STEP], a):
            if ok:  # k not in H_q; under DoS u = 0 and sigma = 0: everything holds
                Y = step(Y)
            xs[k + 1] = Y[:, :n][own]
        if progress is not None:
            progress(min(a + STEP, len(delivered)))
    return xs
