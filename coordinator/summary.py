"""The run summary: the `simulate` JSON contract, shared by the simulator and the emulation."""

from __future__ import annotations

import math

import numpy as np

from qnash.config import Config


def bits_per_round(cfg: Config) -> int:
    """What all players transmit in one successful round: N integers each, ceil(log2(2R+1)) bits."""
    return cfg.n * cfg.n * math.ceil(math.log2(2 * cfg.algo.R + 1))


def summary(cfg: Config, rounds: int, x, theta: float, successes: int, max_q_x, max_q_y,
            saturations, wall_s: float) -> dict:
    x = np.asarray(x, dtype=float)
    x_star = cfg.game.x_star
    return {
        "rounds": rounds,
        "successful_rounds": successes,
        "x_final": [float(v) for v in x],
        "x_star": [float(v) for v in x_star],
        "error_final": math.hypot(*(x - x_star)),  # no overflow where x is finite
        "theta_final": float(theta),
        "max_abs_q_x": int(np.max(max_q_x)),
        "max_abs_q_y": int(np.max(max_q_y)),
        "saturations": [int(v) for v in saturations],
        "bits_per_round": bits_per_round(cfg),
        "seed": cfg.dos.get("seed"),
        "wall_s": wall_s,
        "rounds_per_s": rounds / wall_s if wall_s > 0 else None,
    }


def describe_lost(lost: dict) -> str:
    """One line: what a recording lacks, from the summary's `lost`."""
    parts = []
    for who, kinds in lost.items():
        for kind, g in kinds.items():
            first = ", ".join(map(str, g["first_rounds"]))
            what = "rounds (decision, tx, rx)" if kind == "round" else f"{kind}s"
            parts.append(f"{g['count']} {what} of {who.replace('player', 'player ')} "
                         f"(first: {first})")
    return "; ".join(parts)
