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
        "error_final": float(np.linalg.norm(x - x_star)),
        "theta_final": float(theta),
        "max_abs_q_x": int(np.max(max_q_x)),
        "max_abs_q_y": int(np.max(max_q_y)),
        "saturations": [int(v) for v in saturations],
        "bits_per_round": bits_per_round(cfg),
        "seed": cfg.dos.get("seed"),
        "wall_s": wall_s,
        "rounds_per_s": rounds / wall_s if wall_s > 0 else None,
    }
