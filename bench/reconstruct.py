"""Search for the free quantities of Section V: theta0 and x(0) (and the reading of y_jj).

    python bench/reconstruct.py [--reading separate] [--batches 4] [--batch 2000] [--seed 1]

The paper never states theta0, and takes x(0) from Ye & Hu 2017 without printing it. Everything
else is configs/paper.toml. Wanted, all at once (issue 14): with R = 2^18 - 1 error_final < 0.05,
no saturation, q_x_range == [-10, 1], q_y_range == [-6, 6]; with R = 1 error_final < 0.05; with
the half quantizer error_final > 1.

DoS only pauses Algorithm 1 (u = 0, sigma = 0, decoders and theta hold), so a run is its
delivered rounds in order. `Batch` runs B settings at once: players/reference.py's operations
with a leading batch axis, elementwise and in the same order, so each run has the bits of
`qnash simulate` (checked here on every candidate: the search's verdict is simulate's).

Why the window is narrow (the numbers it prints): q_x_range's max 1 needs the decoders to keep
up with x_5 at its start, |delta P_5| = 0.05 a round, so theta0 >~ 0.048; q_x_range's min -10
is Q_j(1) = round(x_j(1)/theta0) = -10 for some j, i.e. x_j(0) ~ -10 theta0; the half quantizer's
decoders can move at most theta0 / (2 (1 - gamma1)) = 625 theta0 in total (30 at theta0 = 0.048,
against x*_5 = 21.06), so it fails only through its saturated y encoders (G = I + hS, ||G|| > 1:
the y estimates wander), which at theta0 ~ 0.048 pushes x by more than 1 at the end in about
one run in 1,500 of those with the other three claims exact.
"""

from __future__ import annotations

import argparse
import sys
import time
from functools import reduce
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, as bench/simulate.py
from qnash.config import Config, load  # noqa: E402
from qnash.players.reference import q_R  # noqa: E402
from qnash.simulator.simulate import simulate  # noqa: E402

PAPER = ROOT / "configs" / "paper.toml"


class Batch:
    """B runs of one config differing in theta0 and x(0): players/reference.py's Reference,
    every array with a leading axis of B (its ORDER kept: the same bits per run)."""

    def __init__(self, cfg: Config, theta0: np.ndarray, x0: np.ndarray, quantizer: str, R: int):
        N = self.N = cfg.n
        self.M, self.b, self.A = cfg.game.M, cfg.game.b, cfg.graph.A
        self.N_i = [cfg.graph.neighbours(i) for i in range(N)]
        a = cfg.algo
        self.h, self.delta, self.gamma1 = float(a.h), float(a.delta), float(a.gamma1)
        self.R, self.half = R, quantizer == "half"
        self.level = 0.5 if self.half else 1.0
        self.limit = 1.0 if self.half else R + 0.5
        self.off = ~np.eye(N, dtype=bool)
        self.separate = a.self_estimate == "separate"
        self.ys = np.ones((N, N), dtype=bool) if self.separate else self.off
        B = len(theta0)
        self.theta = np.asarray(theta0, dtype=float).copy()  # (B,)
        self.x = np.asarray(x0, dtype=float).copy()  # (B, N)
        self.y, self.x_hat, self.y_hat = np.zeros((B, N, N)), np.zeros((B, N)), np.zeros((B, N, N))
        big, small = np.iinfo(np.int64).max, np.iinfo(np.int64).min
        self.qx, self.qy = np.array([[big, small]] * B), np.array([[big, small]] * B)
        self.saturated = np.zeros(B, dtype=bool)

    def q_R(self, b: np.ndarray) -> np.ndarray:  # the reference's eq. (4), elementwise
        return q_R(b, self.R, self.half)

    def step(self, k: int) -> None:
        """A delivered round k (reference.Reference.step with delivered=True)."""
        theta, off, ys = self.theta, self.off, self.ys
        if k >= 1:
            th = theta[:, None]
            b_x, b_y = (self.x - self.x_hat) / th, (self.y - self.y_hat) / th[:, :, None]
            Q_x, Q_y = self.q_R(b_x), self.q_R(b_y)
            self.saturated |= (np.abs(b_x) > self.limit).any(1)
            self.saturated |= ((np.abs(b_y) > self.limit) & ys).any((1, 2))
            self.qx[:, 0] = np.minimum(self.qx[:, 0], Q_x.min(1))
            self.qx[:, 1] = np.maximum(self.qx[:, 1], Q_x.max(1))
            yq = Q_y[:, ys]
            self.qy[:, 0] = np.minimum(self.qy[:, 0], yq.min(1))
            self.qy[:, 1] = np.maximum(self.qy[:, 1], yq.max(1))
            step = (theta * self.level)[:, None]
            self.x_hat = self.x_hat + Q_x * step
            self.y_hat = self.y_hat + Q_y * step[:, :, None]
            self.theta = theta * self.gamma1
        v = np.where(off, self.y, self.x[:, :, None])
        Mv = self.M * v
        P = self.b + reduce(np.add, [Mv[:, :, j] for j in range(self.N)])
        u = -self.delta * P
        Y_hat = self.y_hat if self.separate else np.where(off, self.y_hat, self.x_hat[:, None, :])
        S = np.empty_like(self.y)
        for i in range(self.N):
            S[:, i] = reduce(np.add, [self.A[i, l] * (Y_hat[:, i] - Y_hat[:, l]) for l in self.N_i[i]]
                             + [self.A[i] * (Y_hat[:, i] - self.x_hat)])
        self.y = np.where(ys, self.y - self.h * S, 0.0)
        self.x = self.x + u


def run_batch(cfg: Config, theta0, x0, quantizer="uniform", R=None) -> Batch:
    t = Batch(cfg, theta0, x0, quantizer, cfg.algo.R if R is None else R)
    with np.errstate(all="ignore"):
        for k in np.flatnonzero(~cfg.jammed()).tolist():
            t.step(k)
    return t


def error(t: Batch, cfg: Config) -> np.ndarray:
    return np.linalg.norm(t.x - cfg.game.x_star, axis=1)


def sets(reading: str, theta0: float, x0) -> list[str]:
    return [f'algorithm.self_estimate="{reading}"', f"algorithm.theta0={theta0!r}",
            f"game.x0={[float(v) for v in x0]!r}"]


def check(reading: str, theta0: float, x0) -> dict:
    """The four claims by `qnash simulate` itself."""
    base = sets(reading, theta0, x0)
    a = simulate(load(PAPER, base))
    r1 = simulate(load(PAPER, base + ["algorithm.R=1"]))
    half = simulate(load(PAPER, base + ['algorithm.quantizer="half"']))
    return {"error_final": a["error_final"], "saturations": sum(a["saturations"]),
            "q_x_range": a["q_x_range"], "q_y_range": a["q_y_range"],
            "error_final_R1": r1["error_final"], "error_final_half": half["error_final"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reading", default="separate", choices=("action", "separate"))
    ap.add_argument("--batches", type=int, default=4)
    ap.add_argument("--batch", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--theta0", type=float, nargs=2, default=(0.0476, 0.0495))
    a = ap.parse_args()
    cfg = load(PAPER, [f'algorithm.self_estimate="{a.reading}"'])
    rng = np.random.default_rng(a.seed)
    N, B = cfg.n, a.batch
    best = None
    for batch in range(a.batches):
        t0 = time.perf_counter()
        theta0 = np.round(rng.uniform(*a.theta0, B), 5)
        # x_j(1) = (1 - delta M_jj) x_j(0) - delta b_j (y(0) = 0): Q_j(1) = round(x_j(1)/theta0)
        # within [-10, 1], and -10 for one j
        keep = 1 - a_delta(cfg) * np.diag(cfg.game.M)
        x0 = rng.uniform(-10.4, 1.4, (B, N)) * theta0[:, None]
        j = rng.integers(N, size=B)
        x0[np.arange(B), j] = -10 * theta0
        x0 = np.round((x0 + a_delta(cfg) * cfg.game.b) / keep, 4)
        u = run_batch(cfg, theta0, x0)
        ok = ((error(u, cfg) < 0.05) & ~u.saturated & (u.qx == [-10, 1]).all(1)
              & (u.qy == [-6, 6]).all(1))
        idx = np.flatnonzero(ok)
        h = run_batch(cfg, theta0[idx], x0[idx], "half")
        eh = error(h, cfg)
        r1 = run_batch(cfg, theta0[idx], x0[idx], R=1)
        e1 = error(r1, cfg)
        win = idx[(eh > 1) & (e1 < 0.05)]
        print(f"batch {batch}: {B} settings, {len(idx)} with q_x_range [-10, 1], q_y_range "
              f"[-6, 6], converging unsaturated; their half error_final median "
              f"{np.median(eh) if len(eh) else np.nan:.3f}, max {eh.max(initial=0):.3f}, "
              f"> 1 in {(eh > 1).sum()}; all four: {len(win)} ({time.perf_counter() - t0:.0f} s)",
              flush=True)
        for w in win:
            c = check(a.reading, float(theta0[w]), x0[w])
            good = (c["error_final"] < 0.05 and c["saturations"] == 0 and c["q_x_range"] == [-10, 1]
                    and c["q_y_range"] == [-6, 6] and c["error_final_R1"] < 0.05
                    and c["error_final_half"] > 1)
            print(f"  theta0 = {float(theta0[w])!r}, x0 = {x0[w].tolist()}: simulate {c}"
                  f"{'  ALL FOUR' if good else ''}", flush=True)
            if good and (best is None or c["error_final_half"] > best[2]["error_final_half"]):
                best = (float(theta0[w]), x0[w].tolist(), c)
    if best is not None:
        print(f"best: theta0 = {best[0]!r}, x0 = {best[1]}: {best[2]}")


def a_delta(cfg: Config) -> float:
    return float(cfg.algo.delta)


if __name__ == "__main__":
    main()
