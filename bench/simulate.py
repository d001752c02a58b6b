"""Simulator speed: rounds/s for N = 5, 10, 20, 50 (ring, no DoS), and for each shipped
nonlinear game (configs/cournot.toml, configs/aggregative.toml: a python gradient) without
its DoS, so that every round evaluates the gradient.

    python bench/simulate.py [--rounds K]
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, as bench/emulation.py
from qnash.config import parse  # noqa: E402
from qnash.coordinator.simulate import simulate  # noqa: E402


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


if __name__ == "__main__":
    main()
