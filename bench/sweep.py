"""Sweep speed: runs/s of qnash sweep's local pool at 1 worker and at this machine's cores.

docs/sweeps.md's sweep of configs/paper.toml (150,000 rounds a run): dos.duration_s =
1300:1490:10 x dos.transitions = 50,500,1000,2000,4000 x 2 seeds = 200 runs, through the
library (simulator.sweep.sweep, what `qnash sweep` calls), once on 1 worker (in this
process) and once on a pool of os.cpu_count() workers; and one simulate of the same config
timed in the same run, the rate a worker cannot beat.

    python bench/sweep.py [--runs N] [--workers W]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # run as a script from anywhere, as bench/emulation.py
from qnash.config import load, parse  # noqa: E402
from qnash.simulator import sweep as sw  # noqa: E402
from qnash.simulator.simulate import simulate  # noqa: E402

CONFIG = ROOT / "configs/paper.toml"
GRID = ["dos.duration_s=1300:1490:10", "dos.transitions=50,500,1000,2000,4000"]
SEEDS = 2


def timed_sweep(ts: list[sw.Task], cols: list[str], workers: int, d: str) -> tuple[float, list]:
    t0 = time.perf_counter()
    rows = sw.sweep(ts, Path(d) / f"w{workers}.csv", cols, workers)
    return time.perf_counter() - t0, rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200, help="the first N runs of the sweep")
    ap.add_argument("--workers", type=int, default=os.cpu_count() or 1,
                    help="the pool's size (default: this machine's cores)")
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    cfg = load(CONFIG)
    grids = [sw.parse_grid(g) for g in GRID]
    ts = sw.tasks(cfg.text, str(CONFIG), sw.points(grids), SEEDS, None, cfg)[:a.runs]
    cols = sw.columns(grids)
    print(f"sweep: {len(ts)} runs of {CONFIG.name} ({cfg.rounds} rounds each): "
          f"{' x '.join(GRID)} x {SEEDS} seeds")

    # simulate alone, in this process: paper.toml itself (best of 3, warm); then every 10th
    # run of the sweep, the floor of a worker's time a run (a run's time is its delivered
    # rounds': 1300 s of DoS leaves 20,000, 1490 s 1,000; a jammed stretch costs ~nothing)
    simulate(cfg, 1000)
    own = min(simulate(cfg)["wall_s"] for _ in range(3))
    print(f"simulate alone, {CONFIG.name} as it is: {own:.3f} s ({cfg.rounds / own:.0f} "
          "rounds/s)")
    sample = ts[::10]
    t0 = time.perf_counter()
    for t in sample:
        simulate(parse(t.text, t.where, [*(f"{k}={v}" for k, v in t.point),
                                         f"dos.seed={t.seed}"]))
    one = (time.perf_counter() - t0) / len(sample)
    print(f"simulate alone, every 10th run of the sweep ({len(sample)}): {one:.3f} s a run "
          f"({cfg.rounds / one:.0f} rounds/s): at most {1 / one:.2f} runs/s a worker")

    print(f"{'workers':>7} {'wall s':>8} {'runs/s':>8} {'s/run':>7} {'vs alone':>9}")
    with tempfile.TemporaryDirectory() as d:
        res = {}
        for w in dict.fromkeys((1, a.workers)):
            wall, rows = timed_sweep(ts, cols, w, d)
            res[w] = (wall, sorted(rows, key=lambda r: r["point"]))
            print(f"{w:>7} {wall:>8.1f} {len(ts) / wall:>8.2f} {wall / len(ts):>7.3f} "
                  f"{len(ts) / wall * one:>8.2f}x")
    walls = {w: wall for w, (wall, _) in res.items()}
    failed = sum(1 for r in res[1][1] if r.get("error"))
    same = all(rows == res[1][1] for _, rows in res.values())
    if a.workers != 1:
        print(f"speed-up at {a.workers} workers: {walls[1] / walls[a.workers]:.2f}x "
              f"(target >= 1.6x on 2 cores)")
    fast = walls[a.workers]
    print(f"{len(ts)} runs in {fast:.0f} s at {a.workers} workers: "
          f"{'under' if fast < 300 else 'OVER'} 5 minutes; rows alike at every pool size: "
          f"{'yes' if same else 'NO'}; failed runs: {failed}")
    print(f"# load average at the end {os.getloadavg()[0]:.1f} (a shared machine: other "
          "processes take cores from the pool)")


if __name__ == "__main__":
    main()
