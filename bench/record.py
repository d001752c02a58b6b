"""The record pipeline against the mcap reader, measured in the same run.

One recording (configs/paper.toml by default: 150,000 rounds, ~1.67 M messages) and every
command that writes or reads it, each a real process timed by its wall clock, as a ratio to
L: iterating the same file's messages with the `mcap` package's reader alone (absolute
times on a shared machine are noise; ratios measured back to back are not). The goals
(issue 21) are printed beside each ratio.

    python bench/record.py [--config configs/paper.toml] [--rounds K] [--skip-up] [--linearity]

--linearity runs it all twice, at K/10 rounds and at K, and prints each command's ratio
(goal: a run 10x longer costs at most 11x; fixed costs such as startup make it less).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
QNASH = [sys.executable, "-m", "qnash"]

# what each command may cost, as a fraction of L (issue 21); None: no goal
GOALS = {"up": 1 / 2, "simulate --out - simulate": 1 / 8, "replay --verify": 1 / 6,
         "export --foxglove": 1 / 3, "report": 1 / 10, "recover (truncated)": 1 / 4}

READ_ALL = """
import sys
from mcap.reader import make_reader
with open(sys.argv[1], "rb") as f:
    n = sum(1 for _ in make_reader(f).iter_messages())
print(n)
"""


def timed(argv: list[str], ok=(0,)) -> tuple[float, str]:
    """(wall seconds, stdout) of one run; exits naming the command if it fails."""
    t0 = time.perf_counter()
    p = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if p.returncode not in ok:
        tail = (p.stderr.strip().splitlines() or ["(nothing on stderr)"])[-1]
        raise SystemExit(f"bench/record.py: {' '.join(argv[2:])} exited {p.returncode}: {tail}")
    return wall, p.stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/paper.toml")
    ap.add_argument("--rounds", type=int, default=None, help="default: the config's")
    ap.add_argument("--skip-up", action="store_true", help="leave out `qnash up` (the slowest)")
    ap.add_argument("--linearity", action="store_true",
                    help="also at a tenth of the rounds, and each command's ratio")
    a = ap.parse_args()
    print(f"# {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, "
          f"load average {os.getloadavg()[0]:.1f}; {a.config} "
          f"{f'--rounds {a.rounds}' if a.rounds else ''}")
    if not a.linearity:
        table(a.config, a.rounds, a.skip_up)
        return
    sys.path.insert(0, str(ROOT))
    from qnash.config import load
    rounds = a.rounds or load(Path(a.config)).rounds
    short = table(a.config, rounds // 10, a.skip_up)
    full = table(a.config, rounds, a.skip_up)
    print(f"\nlinearity: {rounds:,} rounds against {rounds // 10:,} (goal <= 11)")
    for name, t in full.items():
        if name in short and short[name] > 0:
            r = t / short[name]
            print(f"{name:28} {short[name]:8.2f} {t:8.2f} {r:7.2f}  {'met' if r <= 11 else 'NOT met'}")


def table(config: str, rounds_k: int | None, skip_up: bool) -> dict[str, float]:
    """Every command's wall time on one recording of `rounds_k` rounds, printed against L;
    returned by name."""
    rounds = ["--rounds", str(rounds_k)] if rounds_k else []
    d = Path(tempfile.mkdtemp(prefix="qnash-bench-"))
    try:
        rec = d / "sim.mcap"
        t_sim, _ = timed([*QNASH, "simulate", config, *rounds, "--json"])
        t_out, out = timed([*QNASH, "simulate", config, *rounds, "--out", str(rec), "--json"])
        messages = sum(json.loads(out)["messages"].values())
        size = rec.stat().st_size
        t_L, n = timed([sys.executable, "-c", READ_ALL, str(rec)])
        assert int(n) == messages, (n, messages)
        print(f"recording: {messages:,} messages, {size / 1e6:.1f} MB")
        print(f"L = mcap's reader over every message: {t_L:.2f} s ({messages / t_L / 1e3:.0f} k "
              f"messages/s)")
        rows: list[tuple[str, float]] = [("simulate", t_sim), ("simulate --out", t_out),
                                         ("simulate --out - simulate", t_out - t_sim)]
        if not skip_up:
            up = d / "up.mcap"
            t_up, out = timed([*QNASH, "up", config, *rounds, "--lockstep", "--out", str(up),
                               "--json"])
            s = json.loads(out)
            coord = s.get("cpu_s", {}).get("coordinator")
            recorded = sum(s.get("messages", {}).values())
            rows.append(("up", t_up))
            if coord is not None and recorded:
                print(f"qnash up: the coordinator's CPU per recorded message: "
                      f"{coord / recorded * 1e6:.2f} us ({recorded:,} messages; goal <= 3 us)")
        rows.append(("replay --verify", timed([*QNASH, "replay", str(rec), "--verify"])[0]))
        rows.append(("export --foxglove", timed([*QNASH, "export", str(rec), "--foxglove",
                                                 str(d / "fox.mcap")])[0]))
        rows.append(("report", timed([*QNASH, "report", str(rec), "--out", str(d / "rep")])[0]))
        rows.append(("info", timed([*QNASH, "info", str(rec)])[0]))
        cut = d / "cut.mcap"  # a killed writer's file: no summary, a torn last chunk
        with open(rec, "rb") as f, open(cut, "wb") as g:
            g.write(f.read(size * 45 // 100))
        rows.append(("info (truncated)", timed([*QNASH, "info", str(cut)])[0]))
        rows.append(("recover (truncated)", timed([*QNASH, "recover", str(cut), "-o",
                                                   str(d / "rec.mcap")], ok=(0, 1))[0]))
        print(f"{'command':28} {'s':>8} {'/ L':>7}  goal")
        for name, t in rows:
            goal = GOALS.get(name)
            mark = "" if goal is None else f"<= {goal:.3f}  {'met' if t / t_L <= goal else 'NOT met'}"
            if name.startswith("info"):
                mark = f"<= 1 s  {'met' if t <= 1 else 'NOT met'}"
            print(f"{name:28} {t:8.2f} {t / t_L:7.3f}  {mark}")
        return dict(rows)
    finally:
        shutil.rmtree(d, ignore_errors=True)



if __name__ == "__main__":
    main()
