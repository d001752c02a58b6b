"""The design calculator: Lemma 2, Lemma 3 and Theorem 1 evaluated for a game and graph."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .game import Game
from .graph import Graph
from .player import Algorithm

SVD_MAX_N = 10  # up to this N, the norms by SVDs of the N^2 x N^2 operators (~0.05 s), as ever


@dataclass
class Design:
    n: int
    h_bound: float  # Lemma 2: h < min_ij 1/(sum_l a_il + a_ij)
    H_norm: float  # ||H||, H = I - h (L (x) I + A0)
    mu: float
    l: float
    Hbar: list[list[float]]
    rho_Hbar: float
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

    def json(self) -> dict[str, Any]:
        keys = ("n", "h_bound", "H_norm", "mu", "l", "rho_Hbar", "gamma1", "C", "R_x_bound",
                "R_y_bound", "warnings", "gamma", "C_gamma", "half_range_x", "half_range_y", "R")
        return {k: getattr(self, k) for k in keys} | {"gamma1_range": list(self.gamma1_range)}


def design(game: Game, graph: Graph, algo: Algorithm) -> Design:
    N, A, h, delta, g1 = game.n, graph.A, algo.h, algo.delta, algo.gamma1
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

    w = []
    if h >= h_bound:
        w.append(f"h = {h:g} exceeds Lemma 2's sufficient bound {_frac(h_bound)}; "
                 + (f"||H|| = {H_norm:.3f} < 1 all the same" if H_norm < 1
                    else f"||H|| = {H_norm:.3f} >= 1: the consensus of (6) diverges"))
    if rho >= 1:
        w.append(f"rho(Hbar) = {rho:.6f} >= 1: delta = {delta:g} is too large for Lemma 3 "
                 f"(see Appendix C); no gamma1 < 1 is admissible")
    elif not rho < g1 < 1:
        w.append(f"gamma1 = {g1:g} is outside Lemma 3's admissible range ({rho:.6f}, 1)")
    for name, half in (("x", hx), ("y", hy)):
        if not math.isfinite(half):
            w.append(f"Theorem 1 gives no finite quantizer range for {name} (gamma >= 1)")
        elif (2 * algo.R + 1) / 2 < half:
            w.append(f"R = {algo.R} is below Theorem 1's sufficient bound for {name}: "
                     f"(2R+1)/2 = {(2 * algo.R + 1) / 2:g} < {half:.6g} (eq. ({36 if name == 'x' else 37})); "
                     f"saturation is possible")

    def Rmin(half: float) -> int | None:
        return math.ceil(half - 0.5) if math.isfinite(half) else None

    return Design(N, h_bound, H_norm, mu, l, Hbar.tolist(), rho, g1, (rho, 1.0), gamma, C_gamma,
                  C, hx, hy, Rmin(hx), Rmin(hy), algo.R, w)


def _norms(graph: Graph, h: float) -> tuple[float, ...]:
    """||H||, ||S||, ||G||: S = L (x) I + A0 (A0 = diag(a_ij) at entry (i, j) of the stacked y),
    H = I - h S, G = I + h S."""
    N, A = graph.n, graph.A
    if N <= SVD_MAX_N:
        S = np.kron(graph.laplacian, np.eye(N)) + np.diag(A.reshape(-1))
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
