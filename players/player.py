"""Algorithm 1: the state machine of player i, with its own encoders and decoders.

`Players` holds any set of players, one per row: a player process holds one, the in-process
simulator holds all N. Every operation is elementwise or an ordered (sequential) sum over a
fixed axis, so a row evolves bit for bit the same whichever set it is held in; that is what
lets the simulator stand for the networked emulation.

Layout of a player's vectors (length N), the same for its message:
  s[i]    = x_i          s[j]    = y_ij        (state, eqs. (3) and (6))
  zhat[i] = x_hat_i      zhat[j] = y_hat_ij    (own encoder, eqs. (7)-(8))
  q[i]    = Q_i          q[j]    = Q_ij        (the integers it transmits)
  Z[l]    = neighbour l's zhat as decoded here; Z[l][l] = x_hat_l, Z[l][j] = y_hat_lj.
In this layout the l = j term of the consensus sum in (6) reads x_hat_j: player j's estimate
of itself is its own action.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .game import Game
from .graph import Graph
from .quantizer import make_quantizer


@dataclass(frozen=True)
class Algorithm:
    h: float  # consensus gain, eq. (6b)
    delta: float  # gradient step, eq. (5)
    gamma1: float  # zoom-in factor, eq. (9)
    theta0: float  # theta(0)
    R: int  # quantizer range, eq. (4)
    quantizer: str = "uniform"


class Players:
    def __init__(self, game: Game, graph: Graph, algo: Algorithm, ids):
        n, self.algo = graph.n, algo
        self.n = n
        self.ids = np.asarray(list(ids), dtype=np.int64)
        P = len(self.ids)
        rows = np.arange(P)
        self.q_R = make_quantizer(algo.quantizer, algo.R)

        # Neighbour slots in increasing id order, padded to the graph's max degree with the
        # player's own id (weight 0): a padded decoder then tracks zhat and adds exactly 0.
        D = graph.max_degree
        self._nbr = np.empty((P, D), dtype=np.int64)
        self._w = np.zeros((P, D, 1))
        pin_slot = np.zeros((P, n), dtype=np.int64)
        self._pin_w = np.zeros((P, n))  # a_ij where j is a neighbour: the leader term of (6)
        for p, i in enumerate(self.ids):
            nb = graph.neighbours(int(i))
            self._nbr[p] = nb + [int(i)] * (D - len(nb))
            self._w[p, : len(nb), 0] = graph.A[i, nb]
            for s, j in enumerate(nb):
                pin_slot[p, j] = s
                self._pin_w[p, j] = graph.A[i, j]
        self._pin_idx = (rows[:, None], pin_slot, np.arange(n)[None, :])
        self._own = (rows, self.ids)
        self._ymask = np.ones((P, n))
        self._ymask[self._own] = 0.0
        self._xmask = 1.0 - self._ymask
        self._M = game.M[self.ids]
        self._b = game.b[self.ids]

        self.k = 0
        self.s = np.zeros((P, n))  # y_ij(0) = 0
        self.s[self._own] = game.x0[self.ids]
        self.zhat = np.zeros((P, n))  # x_hat(0) = y_hat(0) = 0
        self.Z = np.zeros((P, D, n))
        self.theta = np.full(P, float(algo.theta0))
        self.successes = np.zeros(P, dtype=np.int64)
        self.saturations = np.zeros(P, dtype=np.int64)
        self.max_abs_q_x = np.zeros(P, dtype=np.int64)
        self.max_abs_q_y = np.zeros(P, dtype=np.int64)
        self._q = np.zeros((P, n), dtype=np.int64)

    @property
    def x(self) -> np.ndarray:
        return self.s[self._own]

    def encode(self, k: int) -> np.ndarray:
        """The integers each held player transmits at round k, shape (P, N).

        Q(k) = Q_R((s(k) - zhat(k-1)) / theta(k-1))  (eqs. (7b), (8b)); round 0 carries zeros.
        """
        if k != self.k:
            raise ValueError(f"encode({k}) called at round {self.k}")
        if k == 0:
            self._q = np.zeros_like(self._q)
            return self._q
        b = (self.s - self.zhat) / self.theta[:, None]
        q = self.q_R.index(b)
        self.saturations += self.q_R.saturated(b).sum(axis=1)
        a = np.abs(q)
        np.maximum(self.max_abs_q_x, a[self._own], out=self.max_abs_q_x)
        np.maximum(self.max_abs_q_y, (a * self._ymask.astype(np.int64)).max(axis=1), out=self.max_abs_q_y)
        self._q = q
        return q

    def step(self, k: int, received) -> None:
        """Apply Algorithm 1 at round k.

        received: None when nothing arrived (DoS, detected by absence), else each
        neighbour's integers: a mapping l -> N integers, or an (N, N) array whose row l is
        player l's message. Rows of the held players are taken from their own encode(k).
        """
        if k != self.k:
            raise ValueError(f"step({k}) called at round {self.k}")
        self.k = k + 1
        if received is None:
            return  # k in H_q: theta holds (gamma2 = 1), decoders hold, u = 0, sigma = 0
        inbox = self._inbox(received)
        if k >= 1:
            # Decoders: zhat(k) = zhat(k-1) + theta(k-1) Q(k)   (eqs. (7a), (8a))
            ts = self.theta * self.q_R.step
            self.zhat += ts[:, None] * self._q
            self.Z += ts[:, None, None] * inbox[self._nbr]
            self.theta *= self.algo.gamma1  # eq. (9), k not in H_q
        self.successes += 1
        a = self.algo
        # u_i = -delta df_i/dx_i(x_i, y_-i)  (eq. (5)); P_i is affine: b_i + sum_j M_ij s_j.
        grad = self._b + np.add.accumulate(self._M * self.s, axis=1)[:, -1]
        # sum_l a_il (y_hat_ij - y_hat_lj) + a_ij (y_hat_ij - x_hat_j)   (eq. (6a))
        diff = self.zhat[:, None, :] - self.Z
        cons = np.add.accumulate(self._w * diff, axis=1)[:, -1]
        pin = self._pin_w * (self.zhat - self.Z[self._pin_idx])
        self.s = self.s - (a.h * (cons + pin)) * self._ymask - (a.delta * grad)[:, None] * self._xmask

    def _inbox(self, received) -> np.ndarray:
        if isinstance(received, Mapping):
            inbox = np.zeros((self.n, self.n), dtype=np.int64)
            for l, q in received.items():
                inbox[l] = q
        else:
            inbox = np.array(received, dtype=np.int64, copy=True)
        inbox[self.ids] = self._q
        return inbox
