"""Algorithm 1, equation by equation: all N players, plain numpy, the paper's symbols.

players.player.Players is this computation fused into buffers. The two agree bit for bit
while the state is finite (tests/test_reference.py): every float operation here is one that
Players performs, on the same operands, in the same order (IEEE + and * commute, but do not
associate: where a sum has several terms, the order is Players' and is marked "ORDER").

  y[i, j] = y_ij, y_hat[i, j] = y_hat_ij for j != i. In (6a) the l = j term needs y_hat_jj,
  which Algorithm 1 leaves undefined (it ranges over j in N minus {i}). Two readings
  ([algorithm].self_estimate):
    "action": it is x_hat_j (player j's estimate of itself is its own action), as in
      unquantized.py; the diagonals of y, y_hat are unused and stay 0.
    "separate": eq. (15)'s y in R^{N^2}: y[i, i] = y_ii is a state of its own, y_ii(0) = 0,
      updated by (6a) with a_ii = 0 and encoded and decoded as every y_ij (Q_ii is sent), and
      the l = j term reads the decoded y_hat_jj = y_hat[j, j].
  Every decoder of player l's x_hat_l, y_hat_lj (at l's neighbours) receives the same
  integers as l's encoder and adds the same products: one x_hat, y_hat serve as both.
  The exact zeros Players adds besides (padded slots, masked terms) change no bit but, at
  most, a -0.0's sign (only if some x_i(0) = -0.0).
"""

from __future__ import annotations

from functools import reduce

import numpy as np
import numpy.typing as npt

from .game import Game, PythonGame
from .graph import Graph
from .player import Algorithm

Floats = npt.NDArray[np.float64]
Ints = npt.NDArray[np.int64]


def q_R(b: Floats, R: int, half: bool = False) -> Ints:
    """Eq. (4) elementwise, as the integers sent; half: Section V's variant, sign(b) for
    |b| >= 1/2 (decoded as sign(b)/2). f + [a - f >= 1/2], not floor(a + 1/2): a - floor(a)
    is exact, a + 1/2 rounds (0.49999999999999994 + 0.5 == 1.0)."""
    a = np.abs(b)
    f = np.floor(a)
    z: Floats = (a >= 0.5).astype(float) if half else np.minimum(f + (a - f >= 0.5), float(R))
    return np.copysign(z, b).astype(np.int64)


def in_order(terms: list[Floats]) -> Floats:
    """ORDER: ((t_0 + t_1) + t_2) + ..., as Players adds (np.add.accumulate in (5), slot after
    slot in (6a)). Another order is the same real number, not the same float."""
    return reduce(np.add, terms)


class Reference:
    """All N players. Drive it as simulator/simulate.py drives Players: for k, jam in
    enumerate(cfg.jammed(rounds)): ref.step(k, delivered=not jam). Then x, theta, successes,
    max_abs_q_x, max_abs_q_y and saturations are what Players' summary reads."""

    def __init__(self, game: Game | PythonGame, graph: Graph, algo: Algorithm) -> None:
        N = self.N = game.n
        self.game, self.A = game, graph.A
        if isinstance(game, Game):
            self.M, self.b = game.M, game.b  # P_i(x) = b_i + sum_j M_ij x_j
        self.N_i = [graph.neighbours(i) for i in range(N)]  # increasing: ORDER of (6a)
        self.h, self.delta, self.gamma1 = float(algo.h), float(algo.delta), float(algo.gamma1)
        self.R, self.half = algo.R, algo.quantizer == "half"
        self.level = 0.5 if self.half else 1.0  # index z decodes to z * level
        self.limit = 1.0 if self.half else algo.R + 0.5  # saturated: |b| > limit
        self.off = ~np.eye(N, dtype=bool)  # the (i, j), j != i
        self.separate = algo.self_estimate == "separate"
        self.ys = np.ones((N, N), dtype=bool) if self.separate else self.off  # y_ij that exist
        # Algorithm 1, "Require"
        self.k = 0
        self.theta = float(algo.theta0)  # theta(0) = theta_0
        self.x: Floats = np.array(game.x0, dtype=float)  # x_i(0) (the paper: 0)
        self.y: Floats = np.zeros((N, N))  # y_ij(0) = 0
        self.x_hat: Floats = np.zeros(N)  # x_hat_j(0) = 0
        self.y_hat: Floats = np.zeros((N, N))  # y_hat_ij(0) = 0
        # the summary's per-player figures: counted at every attempt, delivered or not
        self.successes = 0
        self.max_abs_q_x: Ints = np.zeros(N, np.int64)
        self.max_abs_q_y: Ints = np.zeros(N, np.int64)  # over j != i
        self.saturations: Ints = np.zeros(N, np.int64)  # of x_i and every y_ij

    def step(self, k: int, delivered: bool) -> None:
        """Round k of Algorithm 1 for all players; delivered: k not in H_q."""
        if k != self.k:
            raise ValueError(f"step({k}) called at round {self.k}")
        self.k, theta, off, ys = k + 1, self.theta, self.off, self.ys
        if k >= 1:  # the lines marked * in Algorithm 1: nothing is encoded at k = 0
            # (7b), (8b): Q(k) = q_R((y(k) - y_hat(k-1)) / theta(k-1)), sent delivered or not
            b_x, b_y = (self.x - self.x_hat) / theta, (self.y - self.y_hat) / theta
            Q_x, Q_y = q_R(b_x, self.R, self.half), q_R(b_y, self.R, self.half)
            self.max_abs_q_x = np.maximum(self.max_abs_q_x, np.abs(Q_x))
            self.max_abs_q_y = np.maximum(self.max_abs_q_y, np.where(ys, np.abs(Q_y), 0).max(1))
            self.saturations += (np.abs(b_x) > self.limit) + (
                (np.abs(b_y) > self.limit) & ys).sum(1)
        if not delivered:  # k in H_q: u = 0 (5), sigma = 0 (6b), decoders and theta hold
            return  # ((7a), (8a), (9) with gamma2 = 1): nothing changes
        self.successes += 1
        if k >= 1:
            # (7a), (8a): x_hat(k) = x_hat(k-1) + theta(k-1) Q(k); Q * (theta * level)
            self.x_hat = self.x_hat + Q_x * (theta * self.level)
            self.y_hat = self.y_hat + Q_y * (theta * self.level)
            # (9): theta(k) = gamma1 theta(k-1), k not in H_q
            self.theta = theta * self.gamma1
        # (5): u_i = -delta df_i/dx_i(x_i, y_-i); v[i] = (y_i1, .., x_i at i, .., y_iN)
        v = np.where(off, self.y, self.x[:, None])
        if isinstance(self.game, PythonGame):  # the user's df_i/dx_i at v[i], as Players asks
            P = self.game.gradients(np.arange(self.N), v, k=k)
        else:
            P = self.b + in_order(list((self.M * v).T))  # ORDER: sum_j M_ij v_j, j = 1..N
        u = -self.delta * P
        # (6a): sum_{l in N_i} a_il (y_hat_ij - y_hat_lj) + a_ij (y_hat_ij - x_hat_j)
        # y_hat_jj: x_hat_j (action), or its own decoder (separate)
        Y_hat = self.y_hat if self.separate else np.where(off, self.y_hat, self.x_hat[None, :])
        S = np.empty((self.N, self.N))
        for i in range(self.N):
            S[i] = in_order([self.A[i, l] * (Y_hat[i] - Y_hat[l]) for l in self.N_i[i]]
                            + [self.A[i] * (Y_hat[i] - self.x_hat)])  # a_ij = 0 off N_i, a_ii = 0
        # (6a) with sigma(k) = h (6b): y(k+1) = y(k) - h S
        self.y = np.where(ys, self.y - self.h * S, 0.0)
        # (3): x(k+1) = x(k) + u(k)
        self.x = self.x + u
