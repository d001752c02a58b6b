"""Emulation speed against the bus's own floor (bench/floor.py), measured in the same run.

Each line is a real `qnash up` (router, coordinator, jammer, N players: separate processes):
lockstep rounds/s and the round time as a multiple of the ping-pong round trip, the CPU
time each process spent per round, and in real time the tick lateness and late rounds.

    python bench/emulation.py [--rounds K] [--rt-rounds K] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from bench.simulate import ring_config  # noqa: E402


def up(config: Path, rounds: int | None, *flags) -> dict:
    with tempfile.TemporaryDirectory() as d:
        p = subprocess.run([sys.executable, "-m", "qnash", "up", str(config), "--out",
                            f"{d}/bench.mcap", "--json", *flags]
                           + (["--rounds", str(rounds)] if rounds else []),
                           cwd=ROOT, capture_output=True, text=True)
    if p.returncode:
        raise SystemExit(f"qnash up failed: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout)


def cpu_line(r: dict) -> str:
    """CPU us per round: each role (players: mean of all); the coordinator's per recorded
    message too (issue 21's goal: <= 3 us at N = 5 and N = 20)."""
    k, c = r["rounds"], r["cpu_s"]
    recorded = sum(r.get("messages", {}).values())
    players = [v for name, v in c.items() if name.startswith("player")]
    parts = [f"{role} {c[role] / k * 1e6:.0f}" for role in ("router", "coordinator", "jammer")]
    parts.append(f"player {sum(players) / len(players) / k * 1e6:.0f} (x{len(players)})")
    rss = max(v for name, v in r["peak_rss_mb"].items() if name.startswith("player"))
    per = f"; coordinator {c['coordinator'] / recorded * 1e6:.1f} us/recorded message" \
        if recorded else ""
    return "    CPU us/round: " + ", ".join(parts) + f"; player peak RSS {rss:.0f} MB" + per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=5000, help="rounds of the no-DoS and ring runs")
    ap.add_argument("--rt-rounds", type=int, default=10000, help="rounds of the real-time runs")
    ap.add_argument("--quick", action="store_true", help="paper.toml for 20,000 rounds, not all")
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    from bench.floor import measure

    floor = measure()
    rtt = floor["rtt_p50_us"]
    print(f"floor: ping-pong round trip p50 {rtt:.0f} us (two hops; ceiling {1e6 / rtt:.0f} "
          "rounds/s)")
    print(f"{'run':<32} {'rounds':>7} {'wall s':>7} {'rounds/s':>9} {'ms/round':>9} "
          f"{'round/RTT':>10}")
    with tempfile.TemporaryDirectory() as d:
        runs = [("N=5 paper.toml (98 % DoS)", ROOT / "configs/paper.toml",
                 20000 if a.quick else None),
                ("N=5 paper-nodos.toml", ROOT / "configs/paper-nodos.toml", a.rounds)]
        for n in (10, 20):
            p = Path(d) / f"ring{n}.toml"
            p.write_text(ring_config(n, a.rounds))
            runs.append((f"N={n} ring, no DoS", p, a.rounds))
        for name, cfg, rounds in runs:
            r = up(cfg, rounds, "--lockstep")
            ratio = 1e6 / r["rounds_per_s"] / rtt
            print(f"{name:<32} {r['rounds']:>7} {r['wall_s']:>7.1f} {r['rounds_per_s']:>9.0f} "
                  f"{1e3 / r['rounds_per_s']:>9.3f} {ratio:>9.1f}x")
            print(cpu_line(r))
        print("target: round time <= 2x the round trip; paper.toml (150,000 rounds) < 100 s; "
              "player RSS <= 80 MB")
        fast = Path(d) / "delta1ms.toml"
        fast.write_text(re.sub(r"(?m)^Delta = 0\.01", "Delta = 0.001",
                               (ROOT / "configs/paper-nodos.toml").read_text()))
        for delta, cfg in (("10 ms", ROOT / "configs/paper-nodos.toml"), ("1 ms", fast)):
            r = up(cfg, a.rt_rounds, "--realtime")
            lat = r["tick_lateness_ms"]
            print(f"real time, Delta = {delta}, {a.rt_rounds} rounds: tick lateness p50 "
                  f"{lat['p50']:.3f} ms, p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms; "
                  f"rounds dropped as late: {r['late_rounds']}")
        print("target: Delta = 10 ms: p99 < 1 ms, no round dropped as late")


if __name__ == "__main__":
    main()
