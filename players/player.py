"""Algorithm 1: the state machine of player i, with its own encoders and decoders.

`Players` holds any set of players, one per row: a player process holds one, the in-process
simulator holds all N. Every operation is elementwise or an ordered (sequential) sum over a
fixed axis, so a row evolves bit for bit the same whichever set it is held in; that is what
lets the simulator stand for the networked emulation.

Layout of a player's vectors (length N; N + 1 in the separate reading, below), the same for
its message:
  s[i]    = x_i          s[j]    = y_ij        (state, eqs. (3) and (6))
  zhat[i] = x_hat_i      zhat[j] = y_hat_ij    (own encoder, eqs. (7)-(8))
  q[i]    = Q_i          q[j]    = Q_ij        (the integers it transmits)
  Z[l]    = neighbour l's zhat as decoded here; Z[l][l] = x_hat_l, Z[l][j] = y_hat_lj.
In this layout the l = j term of the consensus sum in (6) reads x_hat_j: player j's estimate
of itself is its own action (self_estimate = "action", Algorithm 1's reading: j in N minus {i}).

self_estimate = "separate" (eq. (15)'s reading, y in R^{N^2}): player i also holds y_ii, its own
estimate of its action, updated by (6) with a_ii = 0 and encoded and decoded like every y_ij;
the l = j term reads the decoded y_hat_jj. Its entry is appended: the vectors (and the message)
have N + 1 entries, s[N] = y_ii, zhat[N] = y_hat_ii, q[N] = Q_ii, Z[l][N] = y_hat_li, and the
decoder of neighbour j at entry j decodes j's entry N, y_hat_jj (the leader term a_ij x_hat_j
keeps its own decoder of entry j).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .game import Game, PythonGame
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
    self_estimate: str = "action"  # y_jj in (6a): "action" (x_hat_j) or "separate" (y_hat_jj)

    def width(self, n: int) -> int:
        """Entries of a player's vectors and message: x_i and y_ij, plus y_ii if separate."""
        return n + (self.self_estimate == "separate")


class Players:
    """Players `ids` of the game, one per row.

    The paper's equations one by one: players/reference.py; this is the same computation
    fused into buffers (bit for bit: tests/test_reference.py).

    A round is a fixed sequence of ufunc calls into buffers allocated here, outputs passed
    positionally: at ~10^5 rounds/s, allocations, fancy indexing, broadcasting and keyword
    parsing would cost more than the arithmetic. The layout lets one call serve every row
    and several terms of Algorithm 1 at once:
      _decoders = [zhat] * (D+1) + [Z[:, d] for each slot d] + [Xhat]: every decoder, updated by
          one gather, multiply and add (the copies of zhat get identical bits); Xhat[p, j]
          decodes entry j of the message Z[p, slot(j)] decodes: x_hat_j, bit for bit the same
          as Z[p, slot(j), j] in the action reading (in the separate one, that is y_hat_jj).
          Then zhat - decoder, for all D + 1 terms of (6a), is one same-shape subtract.
      _diff = [y_hat_ij - y_hat_lj for each slot] + [y_hat_ij - x_hat_j], weighted by
          [a_il ...] + [a_ij] in one multiply, then summed in order, slot by slot: eq. (6a)'s
          sum over neighbours, then its leader term: one fixed order, so that the sum rounds
          alike in every process and in the simulator (above). (Chained adds of whole
          slots rather than np.add.accumulate over axis 0, whose inner loop is that axis.)
    theta and the success count are the same in every row (they change only when all rows
    step), so they are Python scalars: the same float64 products. Operands are ordered as
    in the equations, except where the swap is faster: IEEE products are commutative.
    """

    def __init__(self, game: Game | PythonGame, graph: Graph, algo: Algorithm,
                 ids: Iterable[int]) -> None:
        n, self.algo = graph.n, algo
        self.n = n
        m = self.m = algo.width(n)  # entries per row: n, or n + 1 with y_ii (separate)
        self.ids = np.asarray(list(ids), dtype=np.int64)
        P = len(self.ids)
        rows = np.arange(P)
        self.q_R = make_quantizer(algo.quantizer, algo.R)
        # 0-d arrays: cheaper ufunc operands than Python floats
        self._h, self._delta = np.array(float(algo.h)), np.array(float(algo.delta))
        self._gamma1 = float(algo.gamma1)

        # Neighbour slots in increasing id order, padded to the graph's max degree with the
        # player's own id (weight 0): a padded decoder then tracks zhat and adds exactly 0.
        D = graph.max_degree
        nbr = np.empty((P, D), dtype=np.int64)
        self._weights = np.zeros((D + 1, P, m))  # a_il per slot, then a_ij (leader term)
        pin_slot = np.zeros((P, m), dtype=np.int64)  # slot of neighbour j; 0 (weight 0) if none
        for p, i in enumerate(self.ids):
            nb = graph.neighbours(int(i))
            nbr[p] = nb + [int(i)] * (D - len(nb))
            self._weights[: len(nb), p, :] = graph.A[i, nb][:, None]
            for s, j in enumerate(nb):
                pin_slot[p, j] = s
                self._weights[D, p, j] = graph.A[i, j]  # entry n (y_ii): a_ii = 0
        # sender of the message each entry of _decoders decodes, and which of its entries: as a
        # flat index into the inbox
        sender = np.concatenate([np.broadcast_to(self.ids[None, :, None], (D + 1, P, m)),
                                 np.broadcast_to(nbr.T[:, :, None], (D, P, m)),
                                 np.take_along_axis(nbr, pin_slot, axis=1)[None]])
        entry = np.broadcast_to(np.arange(m), sender.shape).copy()
        if m > n:  # separate: neighbour l's decoder reads y_hat_ll at entry l, y_hat_li at n
            for d in range(D):
                real = nbr[:, d] != self.ids  # not a padded slot (those track zhat as is)
                entry[D + 1 + d, rows[real], nbr[real, d]] = n
                entry[D + 1 + d, rows[real], n] = self.ids[real]
            entry[2 * D + 1, :, n] = entry[D + 1, :, n]  # weight 0: slot 0's, finite
        self._sources = sender * m + entry
        self._own = rows * m + self.ids  # flat index of s[p, i] = x_i
        self._rows = np.repeat(rows, m).reshape(P, m)
        ymask = np.ones((P, m))
        ymask.flat[self._own] = 0.0
        self._ymask = ymask
        self._mask = np.stack([ymask, 1.0 - ymask])  # y entries: eq. (6); x entries: eq. (5)
        # the pseudo-gradient: affine (fused below), or the user's Python (PythonGame.gradients)
        self._python_game = game if isinstance(game, PythonGame) else None
        if self._python_game is None:
            assert isinstance(game, Game)
            self._M = game.M[self.ids]
            self._b = game.b[self.ids]

        self.k = 0
        self.s = np.zeros((P, m))  # y_ij(0) = 0 (and y_ii(0) = 0)
        self.s.flat[self._own] = game.x0[self.ids]
        self._xy = self.s[:, :n]  # x_i and y_ij (j != i): what P_i reads; all of s if m == n
        self._gradient_reads = self._xy.view()  # what the user's gradient reads: it may not write our state
        self._gradient_reads.flags.writeable = False
        self._decoders = np.zeros((2 * D + 2, P, m))  # x_hat(0) = y_hat(0) = 0
        self.zhat = self._decoders[0]
        self.Z = self._decoders[D + 1 : 2 * D + 1].transpose(1, 0, 2)  # (P, D, N): slot d's decoder
        self._theta = float(algo.theta0)
        self._successes = 0
        self._enc = self.q_R.encoder((P, m))  # |b|, |Q| and the saturation counts, per entry
        self._maxq = np.zeros((P, m))  # max |Q| so far, per entry
        # what was delivered (rounds k >= 1; round 0 carries zeros): the signed range of Q per
        # entry (2 ufuncs per delivered round, ~1 us of a ~20 us simulator round); and the
        # saturations of encodings nobody received (counted in the jammed rounds, which cost
        # little, so that a delivered round pays nothing for saturations_delivered)
        self._qmin = np.full((P, m), np.iinfo(np.int64).max)
        self._qmax = np.full((P, m), np.iinfo(np.int64).min)
        self._sat_jammed = np.zeros((P, m))
        self._q = np.zeros((P, m), dtype=np.int64)
        # a batch of all players, in id order, is its own inbox: step(k, encode(k)) needs no copy
        self._whole = P == n and bool((self.ids == np.arange(n)).all())

        # scratch, overwritten every round; views made once
        self._theta_0d = np.empty(())  # theta(k-1) as a 0-d array, then theta(k-1) * step
        self._bq = np.empty((P, m))  # (s - zhat) / theta
        self._q_float = np.empty((P, m))  # Q as floats
        self._qf_flat = self._q_float.ravel()
        self._msg = np.empty_like(self._decoders)  # the Q each decoder reads, then theta Q
        self._diff = np.empty((D + 1, P, m))
        self._cons = np.empty((P, m))
        self._Ms = np.empty((P, n))
        self._Psum = np.empty((P, n))
        self._grad = np.empty(P)
        self._u = np.empty((2, P, m))
        self._views = (self._decoders[: D + 1], self._decoders[D + 1 :], self._Psum[:, n - 1], self._u[0],
                       self._u[1])
        self._terms = tuple(self._diff[1:])

    @property
    def x(self) -> NDArray[np.float64]:
        return self.s.take(self._own)

    @property
    def theta(self) -> NDArray[np.float64]:
        return np.full(len(self.ids), self._theta)

    @property
    def successes(self) -> NDArray[np.int64]:
        return np.full(len(self.ids), self._successes, dtype=np.int64)

    @property
    def saturations(self) -> NDArray[np.int64]:
        return self._enc.sat.sum(axis=1).astype(np.int64)  # type: ignore[no-any-return]

    @property
    def max_abs_q_x(self) -> NDArray[np.int64]:
        return self._maxq.take(self._own).astype(np.int64)

    @property
    def max_abs_q_y(self) -> NDArray[np.int64]:
        return (self._maxq * self._ymask).max(axis=1).astype(np.int64)  # type: ignore[no-any-return]

    @property
    def q_x_range(self) -> NDArray[np.int64]:
        """Per player, [min, max] of the signed Q_i it delivered (min > max: none yet)."""
        return np.stack([self._qmin.take(self._own), self._qmax.take(self._own)], axis=1)

    @property
    def q_y_range(self) -> NDArray[np.int64]:
        """Per player, [min, max] of the signed Q_ij (j != i) it delivered."""
        y = self._ymask.astype(bool)
        lo = np.where(y, self._qmin, np.iinfo(np.int64).max).min(axis=1, initial=np.iinfo(np.int64).max)
        hi = np.where(y, self._qmax, np.iinfo(np.int64).min).max(axis=1, initial=np.iinfo(np.int64).min)
        return np.stack([lo, hi], axis=1)

    @property
    def saturations_delivered(self) -> NDArray[np.int64]:
        """Per player, saturated entries among its delivered messages (`saturations` counts
        every encoding, also the repeats of a jammed stretch, which nobody receives)."""
        return (self._enc.sat - self._sat_jammed).sum(axis=1).astype(np.int64)  # type: ignore[no-any-return]

    def reports(self) -> list[tuple[float, float, int, int, int, int, int, int, int, int, int]]:
        """Every row's state as a state message carries it (wire.STATE_FIELDS after id and
        k), the per-player figures computed once for all rows."""
        x, mqx, mqy, sat = self.x, self.max_abs_q_x, self.max_abs_q_y, self.saturations
        qx, qy, satd = self.q_x_range, self.q_y_range, self.saturations_delivered
        theta, successes = float(self._theta), int(self._successes)
        return [(float(x[p]), theta, successes, int(mqx[p]), int(mqy[p]), int(sat[p]),
                 int(qx[p, 0]), int(qx[p, 1]), int(qy[p, 0]), int(qy[p, 1]), int(satd[p]))
                for p in range(len(self.ids))]

    def report(self, p: int) -> tuple[float, float, int, int, int, int, int, int, int, int, int]:
        """Row p's state as a state message carries it (see reports)."""
        return self.reports()[p]

    def nonfinite(self) -> int | None:
        """The id of the first held player whose state (x_i, y_ij) is not finite, else None:
        the run diverged, for good (inf and NaN never turn finite again). The decoders stay
        finite while the state does (each round adds theta Q to them, |Q| <= R). ~3 us: the
        simulator asks every 1024 rounds, a player process may ask every round."""
        ok = np.isfinite(self.s)
        if ok.all():
            return None
        return int(self.ids[np.flatnonzero(~ok.all(axis=1))[0]])

    def encode(self, k: int) -> NDArray[np.int64]:
        """The integers each held player transmits at round k, shape (P, width), read-only.

        Q(k) = Q_R((s(k) - zhat(k-1)) / theta(k-1))  (eqs. (7b), (8b)); round 0 carries zeros.
        """
        if k != self.k:
            raise ValueError(f"encode({k}) called at round {self.k}")
        if k == 0:
            self._q = np.zeros_like(self._q)
            return self._q
        b, z, qf = self._bq, self._enc.z, self._q_float
        self._theta_0d[()] = self._theta
        np.subtract(self.s, self.zhat, b)
        np.divide(b, self._theta_0d, b)
        self._enc(b)
        # fmax skips a NaN |Q| as the integer max skipped abs(int64 min) < 0
        np.fmax(self._maxq, z, out=self._maxq)
        np.copysign(z, b, qf)
        q = self._q = qf.astype(np.int64)
        # step() reads qf, not q, for the held rows: a caller must not alter what was sent, and
        # qf must be float(q), which it is not yet where Q_R's input was NaN (q = int64 min)
        q.setflags(write=False)
        np.copyto(qf, q)
        return q

    def hold(self, k: int, count: int) -> None:
        """Rounds k .. k+count-1 in H_q (DoS): encode(j) then step(j, None) for each, in one
        go. Nothing moves in a jammed round (theta, the state and the decoders hold), so
        every encode after the first gives the same Q and counts the same saturations: one
        encode, its saturations counted count times (exact: integer-valued floats)."""
        if count <= 0:
            return
        if k == 0:  # round 0 carries zeros and encodes nothing
            self.encode(0)
            self.step(0, None)
            k, count = 1, count - 1
            if count == 0:
                return
        sat = self._enc.sat
        before = sat.copy()
        self.encode(k)
        added = sat - before
        if count > 1:
            sat += added * (count - 1)
        self._sat_jammed += added * count  # none of these encodings is received
        self.k = k + count

    def step(self, k: int, received: Mapping[int, ArrayLike] | ArrayLike | None) -> None:
        """Apply Algorithm 1 at round k.

        received: None when nothing arrived (DoS, detected by absence), else each
        neighbour's integers: a mapping l -> N integers, or an (N, N) array whose row l is
        player l's message. Rows of the held players are taken from their own encode(k).
        """
        if k != self.k:
            raise ValueError(f"step({k}) called at round {self.k}")
        self.k = k + 1
        if received is None:
            if k >= 1:  # nobody receives this round's encoding: nor its saturations
                np.add(self._sat_jammed, self._enc.over, self._sat_jammed)
            return  # k in H_q: theta holds (gamma2 = 1), decoders hold, u = 0, sigma = 0
        if self._whole and received is self._q:
            inbox = self._qf_flat
        else:
            inbox = self._inbox(received).ravel()
        zhats, decoders, Psum_n, u0, u1 = self._views
        E, s, u, diff, cons = self._decoders, self._xy, self._u, self._diff, self._cons
        state = self.s  # s is its x and y_ij entries (all of it, but y_ii in "separate")
        if k >= 1:
            q = self._q  # what the held rows sent, delivered
            np.minimum(self._qmin, q, out=self._qmin)
            np.maximum(self._qmax, q, out=self._qmax)
            # Decoders: zhat(k) = zhat(k-1) + theta(k-1) Q(k)   (eqs. (7a), (8a))
            msg = inbox.take(self._sources, 0, self._msg, "clip")
            self._theta_0d[()] = self._theta * self.q_R.step
            np.multiply(msg, self._theta_0d, msg)
            np.add(E, msg, E)
            self._theta *= self._gamma1  # eq. (9), k not in H_q
        self._successes += 1
        # u_i = -delta df_i/dx_i(x_i, y_-i)  (eq. (5)); affine P_i: b_i + sum_j M_ij s_j.
        if self._python_game is None:
            np.multiply(self._M, s, self._Ms)
            np.add.accumulate(self._Ms, 1, None, self._Psum)
            grad = np.add(self._b, Psum_n, self._grad)
        else:  # the user's df_i/dx_i at z = s[p], finite or a GameError naming round and player
            grad = self._python_game.gradients(self.ids, self._gradient_reads, self._grad, k)
        np.multiply(self._delta, grad, grad)  # delta P_i
        # sum_l a_il (y_hat_ij - y_hat_lj) + a_ij (y_hat_ij - x_hat_j)   (eq. (6a); the l = j
        # term's y_hat_jj is x_hat_j or, separate, the decoded y_hat_jj)
        np.subtract(zhats, decoders, diff)
        np.multiply(self._weights, diff, diff)
        np.add(diff[0], self._terms[0], cons)
        for term in self._terms[1:]:
            np.add(cons, term, cons)
        # s(k+1) = s - h (6a) on the y entries - delta P_i on the x entry (masks: 1 or 0)
        np.multiply(self._h, cons, u0)
        grad.take(self._rows, 0, u1, "clip")  # delta P_i along row i
        np.multiply(u, self._mask, u)
        np.subtract(state, u0, state)
        np.subtract(state, u1, state)

    def _inbox(self, received: Mapping[int, ArrayLike] | ArrayLike) -> NDArray[np.float64]:
        if isinstance(received, Mapping):
            inbox = np.zeros((self.n, self.m), dtype=np.int64)
            for l, q in received.items():
                inbox[l] = q
        else:
            inbox = np.array(received, dtype=np.int64, copy=True)
        inbox[self.ids] = self._q
        return inbox.astype(float)  # as the products with theta would convert it
