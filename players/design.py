"""The design calculator: Lemma 2, Lemma 3 and Theorem 1 evaluated for a game and graph."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .game import Game, PythonGame
from .graph import Graph
from .player import Algorithm

SVD_MAX_N = 10  # up to this N, the norms by SVDs of the N^2 x N^2 operators (~0.05 s), as ever
CLOSED_LOOP_MAX_N = 20  # up to this N, rho(A) by the eigenvalues of the N^2 x N^2 A (~0.2 s)


@dataclass
class Design:
    n: int
    h_bound: float  # Lemma 2: h < min_ij 1/(sum_l a_il + a_ij)
    H_norm: float  # ||H||, H = I - h (L (x) I + A0)
    mu: float
    l: float
    Hbar: list[list[float]]
    rho_Hbar: float
    rho_closed_loop: float | None  # rho(A), closed_loop(); None: not computed (N > 20)
    self_estimate: str  # the reading closed_loop() follows: "action" or "separate"
    gamma1: float
    gamma1_range: tuple[float, float]  # (rho(Hbar), 1)
    gamma: float  # rho(Hbar)/gamma1
    C_gamma: float  # sup_k ||(Hbar/gamma1)^k|| / gamma^k
    C: float  # eq. (44)
    half_range_x: float  # right side of (36): (2R+1)/2 must be at least this
    half_range_y: float  # right side of (37)
    R_x_bound: int | None  # smallest R satisfying (36)
    R_y_bound: int | None  # smallest R satisfying (37)
    R: int
    warnings: list[str] = field(default_factory=list)
    x_star_residual: float | None = None  # a python game: ||P(x*)||_2 of the numerical x*

    def json(self) -> dict[str, Any]:
        keys = ("n", "h_bound", "H_norm", "mu", "l", "rho_Hbar", "rho_closed_loop", "self_estimate",
                "gamma1", "C",
                "R_x_bound", "R_y_bound", "warnings", "gamma", "C_gamma", "half_range_x",
                "half_range_y", "R", "x_star_residual")
        return {k: getattr(self, k) for k in keys} | {"gamma1_range": list(self.gamma1_range)}

    def rows(self, h: float) -> list[tuple[str, object]]:
        """The table of `qnash design`, h the config's [algorithm].h."""
        rcl, na = self.rho_closed_loop, f"not computed (N > {CLOSED_LOOP_MAX_N})"
        residual = self.x_star_residual
        # Theorem 1 gives no finite range when gamma >= 1 (C_gamma infinite)
        no_range = "none (gamma >= 1: Theorem 1 gives no finite range)"
        return [
            ("Lemma 2 bound on h", self.h_bound), ("h", h), ("||H||", self.H_norm),
            ("mu (Assumption 2)", self.mu), ("l (Assumption 1)", self.l),
            *([("x* residual ||P(x*)||", residual)] if residual is not None else []),
            ("rho(Hbar): Lemma 3's bound", self.rho_Hbar),
            ("admissible gamma1 (Lemma 3)", f"({self.rho_Hbar:.6f}, 1)" if self.rho_Hbar < 1
             else f"none (rho(Hbar) = {self.rho_Hbar:.6f} >= 1)"),
            ("rho(A): the closed loop itself", na if rcl is None else rcl),
            ("reading of y_jj (self_estimate)", self.self_estimate),
            ("gamma1 the closed loop needs", na if rcl is None else "none (rho(A) >= 1)"
             if rcl >= 1 else f"({rcl:.6f}, 1): theta shrinks no faster than x - x*"),
            ("gamma1", self.gamma1),
            ("gamma = rho(Hbar)/gamma1", self.gamma), ("C_gamma", self.C_gamma),
            ("C (eq. 44)", self.C),
            ("(2R+1)/2 for x >= (36)", self.half_range_x),
            ("(2R+1)/2 for y >= (37)", self.half_range_y),
            ("smallest R for x", no_range if self.R_x_bound is None else self.R_x_bound),
            ("smallest R for y", no_range if self.R_y_bound is None else self.R_y_bound),
            ("R", self.R),
        ]


def design(game: Game | PythonGame, graph: Graph, algo: Algorithm) -> Design:
    N, A, h, delta, g1 = game.n, graph.A, algo.h, algo.delta, algo.gamma1
    # a python game: mu, l given or sampled (PythonGame), rho(A) of its linearization at x*
    lin = game.linearized() if isinstance(game, PythonGame) else game
    deg = A.sum(axis=1)
    h_bound = float(1.0 / (deg[:, None] + A).max())
    H_norm, S_norm, G_norm = _norms(graph, h)
    A0_norm = float(np.abs(A).max())
    mu, l = game.mu, game.l
    Hbar = np.array([
        [H_norm + delta * l * math.sqrt(N), delta * l * N],
        [delta * l * N, math.sqrt(max(0.0, 1 - 2 * delta * mu + (delta * l) ** 2))],
    ])
    rho = float(max(abs(np.linalg.eigvals(Hbar))))
    gamma = rho / g1
    C_gamma = _C_gamma(Hbar / g1, gamma)
    Cx0 = float(np.abs(game.x0).max())
    Cxs = float(np.abs(game.x_star).max())
    Cbar = max(gamma * C_gamma, 1.0)
    r0 = math.sqrt(N**2 * Cx0**2 + N * (Cxs + Cx0) ** 2)
    term1 = Cbar / algo.theta0 * r0 if r0 else 0.0  # x(0) = x* = 0: not inf * 0 = NaN
    term2 = (C_gamma * h * N * (S_norm + A0_norm) / (2 * g1**2 * (1 - gamma))
             if gamma < 1 else math.inf)
    C = max(term1, term2)
    hx = N / (2 * g1) + (1 + math.sqrt(N)) * delta * l * C  # (36)
    hy = N * G_norm / (2 * g1) + h * A0_norm * N / (2 * g1) + h * S_norm * C  # (37)

    rcl = rho_closed_loop(lin, graph, algo) if N <= CLOSED_LOOP_MAX_N else None
    # rho(A) decides where the paper's sufficient conditions say nothing (docs/commands.md: qnash design)
    w = _python_warnings(game) if isinstance(game, PythonGame) else []
    if h >= h_bound:
        head = f"h = {h:g} exceeds Lemma 2's sufficient bound {_frac(h_bound)}"
        if H_norm < 1:
            w.append(f"{head}; ||H|| = {H_norm:.3f} < 1 all the same")
        else:
            verdict = (f"rho(A), not computed for N > {CLOSED_LOOP_MAX_N}" if rcl is None
                       else f"rho(A) = {rcl:.6f} < 1: the unquantized iteration (5)-(6) "
                       f"converges all the same" if rcl < 1 else "rho(A) >= 1 (below)")
            why = ("" if algo.self_estimate == "separate" else  # there H is y's own block
                   ": H counts y_jj among the consensus states, and y_jj is x_j here")
            w.append(f"{head} and ||H|| = {H_norm:.3f} >= 1: Lemma 3 does not apply (||H|| < 1 "
                     f"is the paper's sufficient condition, not a necessary one{why}); what "
                     f"decides is the closed loop, {verdict}")
    if rcl is not None and rcl >= 1:
        w.append(f"rho(A) = {rcl:.6f} >= 1: the unquantized closed loop (5)-(6) does not "
                 f"converge from a generic state, whatever gamma1 and R (a run from y(0) = 0 "
                 f"can, where the graph's symmetry leaves y's modes with |lambda| >= 1 "
                 f"unexcited: the ring with h = 0.5, the complete graph with h = 0.44)")
    # gamma1 > rho(A): theta shrinks no faster than the closed loop converges
    why = (f"delta = {delta:g} is too large for Lemma 3 (see Appendix C)" if H_norm < 1
           else "with ||H|| >= 1 no delta satisfies Lemma 3")
    lemma3 = (f"rho(Hbar) = {rho:.6f} >= 1: {why}; no gamma1 < 1 is admissible" if rho >= 1 else
              f"gamma1 = {g1:g} is outside Lemma 3's admissible range ({rho:.6f}, 1)"
              if not rho < g1 < 1 else "")
    if rcl is not None and g1 <= rcl < 1:
        w.append((f"{lemma3}; " if lemma3 else "") + f"gamma1 = {g1:g} <= rho(A) = {rcl:.6f}, "
                 f"the closed loop's own rate: theta shrinks faster than x - x*, (x - x*)/theta "
                 f"grows like (rho(A)/gamma1)^k and any finite R saturates in the end (in "
                 f"exact arithmetic)")
    elif lemma3:
        w.append(lemma3 + ("" if rcl is None or rcl >= 1 else
                           f"; gamma1 > rho(A) = {rcl:.6f} all the same, the closed loop's own "
                           f"rate: (x - x*)/theta stays bounded and some finite R suffices "
                           f"(Theorem 1 gives none)"))
    for name, half in (("x", hx), ("y", hy)):
        if not math.isfinite(half):
            w.append(f"Theorem 1 gives no finite quantizer range for {name} (gamma >= 1)")
        elif (2 * algo.R + 1) / 2 < half:
            w.append(f"R = {algo.R} is below Theorem 1's sufficient bound for {name}: "
                     f"(2R+1)/2 = {(2 * algo.R + 1) / 2:g} < {half:.6g} (eq. ({36 if name == 'x' else 37})); "
                     f"saturation is possible")

    def Rmin(half: float) -> int | None:
        return math.ceil(half - 0.5) if math.isfinite(half) else None

    return Design(N, h_bound, H_norm, mu, l, Hbar.tolist(), rho, rcl, algo.self_estimate, g1,
                  (rho, 1.0), gamma, C_gamma, C, hx, hy, Rmin(hx), Rmin(hy), algo.R, w,
                  game.x_star_residual if isinstance(game, PythonGame) else None)


def _python_warnings(game: PythonGame) -> list[str]:
    """What is only estimated about a python game: x* (numerical) and mu, l (sampled)."""
    where = ("around x* and in [game].box" if game.box is not None
             else "around x* (no [game].box given)")
    w = []
    for name, est, what in (("mu", game.estimates[0], "min lambda_min(sym dP/dx)"),
                            ("l", game.estimates[1], "max ||dP/dx||_2")):
        if not est.given:
            w.append(f"{name} = {est.value:.6g} is estimated ({what} over Jacobians sampled by "
                     f"finite differences {where}), not a guarantee: give [game].{name} if you "
                     f"know it")
        elif (est.value > est.sampled) if name == "mu" else (est.value < est.sampled):
            w.append(f"[game].{name} = {est.value:g} is contradicted by the samples: "
                     f"{what} = {est.sampled:.6g} {where}")
    w.append(f"rho(A) is the closed loop linearized at x* (found numerically, ||P(x*)|| = "
             f"{game.x_star_residual:.3g}): a local rate, not a global one")
    return w


def closed_loop(game: Game, graph: Graph,
                algo: Algorithm) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A and c of the unquantized closed loop, DoS-free: z(k+1) = A z(k) + c.

    The loop is players/unquantized.py's step: Algorithm 1 with exact decoders (x_hat = x,
    y_hat = y) on a delivered round. z = Y.reshape(-1), z[i N + j] = Y[i, j]: Y[i, i] = x_i,
    Y[i, j] = y_ij (j != i); y_jj is not a state, (6a)'s l = j term reads x_j (as Players and
    players/reference.py do). Row by row, for the affine P_i = b_i + sum_j M_ij Y_ij:

      (5)   x_i(k+1)  = x_i - delta (b_i + sum_j M_ij Y_ij)
      (6a)  y_ij(k+1) = y_ij - h (sum_l a_il (Y_ij - Y_lj) + a_ij (Y_ij - x_j))
                      = y_ij - h ((L (x) I + A0) z - A0 (1_N (x) x))_ij

    With T (N x N^2) taking x out of z (x = T z, T[j, j N + j] = 1), E = T^T T (the x rows),
    K z = (M o Y) 1 (K[i, i N + j] = M_ij) and the paper's S = L (x) I_N + A0,
    A0 = diag(a_11 .. a_1N, a_21 .. a_NN):

      A = T^T (T - delta K) + (I - E) (I - h (S - A0 (1_N (x) I_N) T)),   c = -delta T^T b.

    Leader x_j enters y_ij twice (a_ij through l = j and a_ij itself): the y block of column j
    is I - h (L_-j + diag(a_ij, i != j)), L_-j the Laplacian without row and column j: a
    principal submatrix of the paper's S block j, so its eigenvalues lie within that block's
    range (Cauchy interlacing) and its norm is at most ||H||, often below 1 when ||H|| is not.
    """
    N = game.n
    if algo.width(N) > N:
        return _closed_loop_separate(game, graph, algo)
    I = np.eye(N * N)
    T = np.zeros((N, N * N))
    T[np.arange(N), np.arange(N) * (N + 1)] = 1.0
    K = (np.eye(N)[:, :, None] * game.M[:, None, :]).reshape(N, N * N)
    S, A0 = _S(graph)
    lead = A0 @ np.kron(np.ones((N, 1)), np.eye(N)) @ T  # z -> A0 (1_N (x) x)
    A: NDArray[np.float64] = T.T @ (T - algo.delta * K) + (I - T.T @ T) @ (
        I - algo.h * (S - lead))
    c: NDArray[np.float64] = -algo.delta * (T.T @ game.b)
    return A, c


def _closed_loop_separate(game: Game, graph: Graph,
                          algo: Algorithm) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """closed_loop() in the separate reading: eq. (15)'s own loop. With x and the paper's
    y in R^{N^2} (y_ii a state of its own, a_ii = 0, the l = j term reading y_jj), the exact
    (5)-(6) are, K_x = diag(M_ii), K_y[i, i N + j] = M_ij (j != i):

      x(k+1) = (I - delta K_x) x - delta K_y y - delta b
      y(k+1) = H y + h A0 (1_N (x) x),   H = I - h S (the paper's, eq. (15)):

    ||H|| < 1 (Lemma 2) is then the y block's own contraction. Returned in Players' layout,
    z = Y.reshape(-1) with Y of shape (N, N + 1): Y[i, i] = x_i, Y[i, j] = y_ij, Y[i, N] = y_ii.
    """
    N = game.n
    S, A0 = _S(graph)
    Kx = np.diag(np.diag(game.M))
    Ky = (np.eye(N)[:, :, None] * (game.M - Kx)[:, None, :]).reshape(N, N * N)
    P = np.block([[np.eye(N) - algo.delta * Kx, -algo.delta * Ky],
                  [algo.h * A0 @ np.kron(np.ones((N, 1)), np.eye(N)), np.eye(N * N) - algo.h * S]])
    c0 = np.concatenate([-algo.delta * game.b, np.zeros(N * N)])
    # paper order [x_1 .. x_N, y_11, y_12, .., y_NN] -> Players' layout
    W = N + 1
    i, j = np.divmod(np.arange(N * N), N)
    where = np.concatenate([np.arange(N) * W + np.arange(N), i * W + np.where(i == j, N, j)])
    A: NDArray[np.float64] = np.zeros((N * W, N * W))
    A[np.ix_(where, where)] = P
    c: NDArray[np.float64] = np.zeros(N * W)
    c[where] = c0
    return A, c


def rho_closed_loop(game: Game, graph: Graph, algo: Algorithm) -> float:
    """rho(A): the unquantized closed loop converges from every state iff it is < 1, at
    this rate per delivered round. rho(Hbar) >= rho(A): Lemma 3's proof bounds the same loop
    through norms ((28)-(34) hold for it, its y blocks having norm <= ||H||)."""
    return float(np.abs(np.linalg.eigvals(closed_loop(game, graph, algo)[0])).max())


def _S(graph: Graph) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The paper's S = L (x) I_N + A0 and A0 = diag(a_11 .. a_1N, a_21 .. a_NN)."""
    A0 = np.diag(graph.A.reshape(-1))
    return np.kron(graph.laplacian, np.eye(graph.n)) + A0, A0


def _norms(graph: Graph, h: float) -> tuple[float, ...]:
    """||H||, ||S||, ||G||: S = L (x) I + A0 (A0 = diag(a_ij) at entry (i, j) of the stacked y),
    H = I - h S, G = I + h S."""
    N, A = graph.n, graph.A
    if N <= SVD_MAX_N:
        S = _S(graph)[0]
        H = np.eye(N * N) - h * S
        G = np.eye(N * N) + h * S
        return tuple(float(np.linalg.norm(m, 2)) for m in (H, S, G))
    # Up to a permutation S is block diagonal, block j = L + diag(a_1j, ..., a_Nj) acting on
    # column j; it is symmetric and H, G have its eigenvectors: N eigenproblems of size N
    # (N = 50: 0.03 s; the SVDs of size N^2 take 200 s). The same norms to ~1e-15.
    lam = np.concatenate([np.linalg.eigvalsh(graph.laplacian + np.diag(A[:, j]))
                          for j in range(N)])
    return tuple(float(np.abs(v).max()) for v in (1 - h * lam, lam, 1 + h * lam))


def _C_gamma(A: NDArray[np.float64], gamma: float, kmax: int = 5000) -> float:
    """sup_k ||A^k|| / gamma^k, k = 0..kmax (Hbar is symmetric, so this is 1 in practice)."""
    best, P = 1.0, np.eye(len(A))
    if gamma <= 0 or gamma >= 1:
        return math.inf if gamma >= 1 else 1.0
    for _ in range(kmax):
        P = P @ (A / gamma)
        v = float(np.linalg.norm(P, 2))
        best = max(best, v)
        if v < 1e-3 * best:
            break
    return best


def _frac(x: float) -> str:
    """1/3 rather than 0.333333 where the bound is a unit fraction."""
    inv = 1 / x
    return f"1/{round(inv)}" if abs(inv - round(inv)) < 1e-9 else f"{x:.4g}"
