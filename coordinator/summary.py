"""The run summary: the `simulate` JSON contract, shared by the simulator and the emulation."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from typing import TYPE_CHECKING, Any, NotRequired, SupportsFloat, SupportsInt, TypedDict

import numpy as np
from numpy.typing import ArrayLike

from qnash.config import Config

if TYPE_CHECKING:
    from .node import Gap


class Summary(TypedDict):
    """A run's summary: what `simulate --json` prints and the recording's qnash.summary
    holds. summary() builds the first part, the figures of every run; the rest is added by
    the run that knows it (coordinator/node.py, simrecord.py, process.py, up.py)."""

    rounds: int
    successful_rounds: int
    x_final: list[float]
    x_star: list[float]
    error_final: float  # ||x(K) - x*||
    theta_final: float
    max_abs_q_x: int
    max_abs_q_y: int
    saturations: list[int]  # per player, every encoding (a jammed stretch's repeats too)
    q_x_range: list[int] | None  # [min, max] of the delivered Q_i; None: none delivered
    q_y_range: list[int] | None
    saturations_delivered: list[int] | None
    first_round_below: dict[str, int | None] | None  # per EPSILONS
    bits_per_round: int
    seed: int | None  # the DoS schedule's
    wall_s: float
    rounds_per_s: float | None
    # a recorded run (the emulation, simulate --out)
    mode: NotRequired[str]  # wire.Mode's value
    simulated: NotRequired[bool]  # simulate --out: no network
    decisions: NotRequired[dict[str, int]]  # wire.tally
    messages: NotRequired[dict[str, int]]  # recorded, per kind
    dropped: NotRequired[dict[str, Any]]  # what the coordinator dropped, and why
    mcap: NotRequired[str]
    # real time
    tick_lateness_ms: NotRequired[dict[str, float]]  # p50, p99, max
    late_rounds: NotRequired[int]
    late_share: NotRequired[float]
    late_messages: NotRequired[dict[str, int]]
    warnings: NotRequired[list[str]]
    # what the recording lacks or had to ask again for
    lost: NotRequired[dict[str, dict[str, Gap]]]
    repaired: NotRequired[dict[str, int]]
    # qnash up: every process's
    exit_codes: NotRequired[dict[str, int | None]]  # None: still running
    cpu_s: NotRequired[dict[str, float]]
    peak_rss_mb: NotRequired[dict[str, float]]


# what a re-run of the config on the recorded decisions gives again, bit for bit (verify)
REPRODUCED = ("rounds", "successful_rounds", "x_final", "x_star", "error_final", "theta_final",
              "max_abs_q_x", "max_abs_q_y", "saturations", "bits_per_round", "seed",
              "q_x_range", "q_y_range", "saturations_delivered", "first_round_below")
assert set(REPRODUCED) <= Summary.__required_keys__


def bits_per_round(cfg: Config) -> int:
    """What all players transmit in one successful round: N (N + 1 with Q_ii) integers each,
    ceil(log2(2R+1)) bits."""
    return cfg.n * cfg.width * math.ceil(math.log2(2 * cfg.algo.R + 1))


# first_round_below's thresholds on ||x - x*||
EPSILONS = ("1", "0.1", "0.01", "0.001")


def error(x: Iterable[SupportsFloat], x_star: Iterable[SupportsFloat]) -> float:
    """||x - x*||, the same bits wherever it is computed (x_i - x*_i as float64, then hypot:
    no overflow where x is finite)."""
    return math.hypot(*(float(a) - float(b) for a, b in zip(x, x_star)))


def first_below(rows: Iterable[tuple[SupportsInt, Iterable[SupportsFloat]]],
                x_star: Iterable[SupportsFloat]) -> dict[str, int | None]:
    """rows: (k, x after round k) in ascending k, each holding until the next: the first
    round k after which ||x - x*|| <= eps, per eps (None: never)."""
    out: dict[str, int | None] = {e: None for e in EPSILONS}
    todo = list(EPSILONS)
    for k, x in rows:
        e = error(x, x_star)
        while todo and e <= float(todo[0]):
            out[todo.pop(0)] = int(k)
        if not todo:
            break
    return out


def _range(r: ArrayLike) -> list[int] | None:
    """Per player [min, max] -> the run's [min, max] (None: nothing was delivered)."""
    r = np.asarray(r, dtype=np.int64).reshape(-1, 2)
    lo, hi = int(r[:, 0].min()), int(r[:, 1].max())
    return None if lo > hi else [lo, hi]


def summary(cfg: Config, rounds: int, x: ArrayLike, theta: float, successes: int,
            max_q_x: ArrayLike, max_q_y: ArrayLike, saturations: Iterable[SupportsInt],
            wall_s: float, q_x: ArrayLike | None = None, q_y: ArrayLike | None = None,
            saturations_delivered: Iterable[SupportsInt] | None = None,
            first_round_below: dict[str, int | None] | None = None) -> Summary:
    """The figures of every run (Summary's first part). q_x, q_y: per player [min, max] of the signed Q it delivered; first_round_below: from
    first_below()."""
    x = np.asarray(x, dtype=float)
    x_star = cfg.game.x_star
    return {
        "rounds": rounds,
        "successful_rounds": successes,
        "x_final": [float(v) for v in x],
        "x_star": [float(v) for v in x_star],
        "error_final": error(x, x_star),
        "theta_final": float(theta),
        "max_abs_q_x": int(np.max(max_q_x)),
        "max_abs_q_y": int(np.max(max_q_y)),
        "saturations": [int(v) for v in saturations],
        "q_x_range": None if q_x is None else _range(q_x),
        "q_y_range": None if q_y is None else _range(q_y),
        "saturations_delivered": None if saturations_delivered is None
        else [int(v) for v in saturations_delivered],
        "first_round_below": first_round_below,
        "bits_per_round": bits_per_round(cfg),
        "seed": cfg.dos.get("seed"),
        "wall_s": wall_s,
        "rounds_per_s": rounds / wall_s if wall_s > 0 else None,
    }


def describe_lost(lost: Mapping[str, Mapping[str, Gap]]) -> str:
    """One line: what a recording lacks, from the summary's `lost`."""
    parts = []
    for who, kinds in lost.items():
        for kind, g in kinds.items():
            first = ", ".join(map(str, g["first_rounds"]))
            what = "rounds (decision, tx, rx)" if kind == "round" else f"{kind}s"
            parts.append(f"{g['count']} {what} of {who.replace('player', 'player ')} "
                         f"(first: {first})")
    return "; ".join(parts)


def table_rows(res: Summary) -> list[tuple[str, object]]:
    """The table a run's command prints of its summary (simulate, coordinator, up): the
    figures every run has, then those of an emulation that it has."""
    return [
        ("rounds", res["rounds"]), ("successful rounds", res["successful_rounds"]),
        ("x_final", res["x_final"]), ("x*", res["x_star"]), ("||x - x*||", res["error_final"]),
        ("theta_final", res["theta_final"]), ("max |Q| for x", res["max_abs_q_x"]),
        ("max |Q| for y", res["max_abs_q_y"]), ("saturations", res["saturations"]),
        ("bits per round", res["bits_per_round"]), ("wall (s)", res["wall_s"]),
        ("rounds/s", res["rounds_per_s"]),
    ] + ([("DoS seed", res["seed"])] if res["seed"] is not None else []) + [(k, res[k]) for k in ("decisions", "tick_lateness_ms", "late_rounds", "late_share",
                               "repaired", "lost") if k in res]


def exit_codes_line(codes: Mapping[str, int | None]) -> str:
    """Every process's exit code in a few words: '0 (all 8 processes)', or the others'."""
    if set(codes.values()) == {0}:
        return f"0 (all {len(codes)} processes)"
    bad = [f"{who} {rc}" for who, rc in codes.items() if rc != 0]
    return ", ".join(bad) + f"; the other {len(codes) - len(bad)} 0"


def cpu_line(cpu_s: Mapping[str, float]) -> str:
    """The processes' CPU seconds in a few words: the total, and who took the most."""
    if not cpu_s:
        return "unknown"
    top = max(cpu_s, key=lambda who: cpu_s[who])
    return f"{sum(cpu_s.values()):.1f} in all ({top} {cpu_s[top]:.1f}, the most)"
