"""Emulation speed: lockstep rounds/s (N = 5 paper, N = 10 and 20 ring) and real-time tick
lateness at Delta = 10 ms, each a real `qnash up` (router, coordinator, jammer, N players), against the
bus's own floor (bench/floor.py) measured in the same run.

    python bench/emulation.py [--rounds K] [--rt-rounds K]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bench.simulate import ring_config  # noqa: E402


def up(config: Path, rounds: int, *flags) -> dict:
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "-m", "qnash", "up", str(config), "--rounds", str(rounds),
                            "--out", f"{d}/bench.mcap", "--json", *flags], cwd=ROOT,
                           capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"qnash up failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5000)
    ap.add_argument("--rt-rounds", type=int, default=2000)
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    from bench.floor import measure

    floor = measure()
    rtt = floor["rtt_p50_us"]
    print(f"floor: ping-pong round trip p50 {rtt:.0f} us (two hops; ceiling {1e6 / rtt:.0f} rounds/s)")
    print(f"{'run':<28} {'rounds':>7} {'rounds/s':>9} {'ms/round':>9} {'round/RTT':>10}")
    with tempfile.TemporaryDirectory() as d:
        runs = [("N=5 paper.toml lockstep", ROOT / "configs/paper.toml"),
                ("N=5 paper-nodos lockstep", ROOT / "configs/paper-nodos.toml")]
        for n in (10, 20):
            p = Path(d) / f"ring{n}.toml"
            p.write_text(ring_config(n, a.rounds))
            runs.append((f"N={n} ring lockstep", p))
        for name, cfg in runs:
            r = up(cfg, a.rounds, "--lockstep")
            ratio = 1e6 / r["rounds_per_s"] / rtt
            print(f"{name:<28} {a.rounds:>7} {r['rounds_per_s']:>9.0f} {1e3 / r['rounds_per_s']:>9.3f} "
                  f"{ratio:>9.1f}x")
        r = up(ROOT / "configs/paper.toml", a.rt_rounds, "--realtime")
        lat = r["tick_lateness_ms"]
        print(f"\nreal time, Delta = 10 ms, {a.rt_rounds} rounds: tick lateness p50 {lat['p50']:.3f} ms, "
              f"p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms; rounds dropped as late: "
              f"{r['late_rounds']}")


if __name__ == "__main__":
    main()
