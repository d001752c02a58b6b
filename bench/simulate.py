"""Simulator speed: rounds/s for N = 5, 10, 20, 50 (ring, no DoS), and for each shipped
nonlinear game (configs/cournot.toml, configs/aggregative.toml: a python gradient) without
its DoS, so that every round evaluates the gradient.

    python bench/simulate.py [--rounds K]

Its last line is the floor of a round at N = 5: the numpy calls a round makes (counted) times
what one costs here (timed): the target of 100 k rounds/s (10 us a round) against it.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import timeit
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, as bench/emulation.py
from qnash.config import parse  # noqa: E402
from qnash.simulator.simulate import simulate  # noqa: E402


def ring_config(n: int, rounds: int) -> str:
    xs = ", ".join(f"{5.0 * (i + 1)}" for i in range(n))
    ones = ", ".join(["1.0"] * n)
    return f"""
[game]
kind = "hvac"
rho = [{ones}]
xd = [{xs}]
p0 = 0.1
[graph]
kind = "ring"
[algorithm]
h = 0.44
delta = 0.001
gamma1 = 0.9992
theta0 = 1.0
R = 262143
[run]
Delta = 0.01
rounds = {rounds}
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=20000)
    a = ap.parse_args()
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"Python {platform.python_version()}")
    print(f"{'N':>4} {'rounds':>8} {'rounds/s':>10} {'us/round':>9}")
    for n in (5, 10, 20, 50):
        k = a.rounds if n <= 20 else a.rounds // 4
        r = simulate(parse(ring_config(n, k)))
        print(f"{n:>4} {k:>8} {r['rounds_per_s']:>10.0f} {1e6 / r['rounds_per_s']:>9.1f}")
    for name in ("cournot", "aggregative"):
        path = ROOT / "configs" / f"{name}.toml"
        text = re.sub(r"\[dos\][^[]*", '[dos]\nkind = "none"\n', path.read_text())
        cfg = parse(text, str(path), base=path.parent)
        r = simulate(cfg, a.rounds)
        print(f"{cfg.n:>4} {a.rounds:>8} {r['rounds_per_s']:>10.0f} "
              f"{1e6 / r['rounds_per_s']:>9.1f}  {name}.toml (python game, no DoS)")
    print("target: >= 50000 rounds/s at N = 5 (affine)")
    calls, each = numpy_calls_a_round(), ufunc_cost()
    print(f"floor at N = 5: {calls:.0f} numpy calls a round x {each:.2f} us each (np.add, 5x5, "
          f"out=) = {calls * each:.1f} us; 100 k rounds/s is 10 us a round")


def numpy_calls_a_round(rounds: int = 100) -> float:
    """The numpy functions and ufunc methods Players.encode and .step call a round (and the
    simulator's s.take), counted through a stand-in for the numpy module; array methods
    (take, astype, setflags) are not counted: a lower bound."""
    from qnash.players import player, quantizer

    count = [0]

    class Counted:
        def __init__(self, f: Any) -> None:
            self.f = f

        def __call__(self, *a: Any, **k: Any) -> Any:
            count[0] += 1
            return self.f(*a, **k)

        def __getattr__(self, name: str) -> Any:  # np.add.accumulate
            g = getattr(self.f, name)
            return Counted(g) if callable(g) else g

    class Module:
        def __getattr__(self, name: str) -> Any:
            f = getattr(np, name)
            return f if isinstance(f, type) or not callable(f) else Counted(f)

    cfg = parse(ring_config(5, rounds + 2))
    team = player.Players(cfg.game, cfg.graph, cfg.algo, range(cfg.n))
    team.step(0, team.encode(0))
    try:
        player.np = quantizer.np = Module()  # type: ignore[assignment]
        for k in range(1, rounds + 1):
            team.step(k, team.encode(k))
    finally:
        player.np = quantizer.np = np
    return count[0] / rounds


def ufunc_cost() -> float:
    """us per np.add(a, b, out) on 5x5 float arrays, the best of 5."""
    a, b, o = np.ones((5, 5)), np.ones((5, 5)), np.empty((5, 5))
    add = np.add
    n = 200_000
    return min(timeit.repeat(lambda: add(a, b, o), number=n, repeat=5)) / n * 1e6


if __name__ == "__main__":
    main()
