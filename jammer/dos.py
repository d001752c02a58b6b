"""Time-constrained DoS (Section II-B): intervals H_q = {h_q} U [h_q, h_q + tau_q)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

# The config's [dos] kinds and the keys each takes, beside the schedules they make (and
# besides kind, and budget: Assumptions 3-4's constants, BUDGET_KEYS, which any kind may
# carry to be checked against, as [dos.budget]; kind = "budget" takes them directly).
BUDGET_KEYS = ("eta", "kappa", "tau_D", "T")
DOS_KEYS = {"none": set(), "intervals": {"intervals"},
            "periodic": {"period_s", "on_s", "offset_s", "horizon_s"},
            "random": {"transitions", "duration_s", "horizon_s", "seed"},
            "bernoulli": {"p", "seed", "horizon_s"},
            "budget": {*BUDGET_KEYS, "horizon_s"}}


@dataclass(frozen=True)
class Schedule:
    h: NDArray[np.float64]  # off/on transition instants h_q (s), increasing
    tau: NDArray[np.float64]  # lengths tau_q (s)

    @classmethod
    def from_intervals(cls, intervals: Iterable[Sequence[float]]) -> "Schedule":
        iv = sorted((float(a), float(b)) for a, b in intervals)
        return cls(np.array([a for a, _ in iv]), np.array([b for _, b in iv]))

    @classmethod
    def none(cls) -> "Schedule":
        return cls(np.zeros(0), np.zeros(0))

    @classmethod
    def periodic(cls, period_s: float, on_s: float, offset_s: float, horizon_s: float) -> "Schedule":
        h = np.arange(offset_s, horizon_s, period_s)
        return cls(h, np.full(len(h), float(on_s)))

    @classmethod
    def random(cls, transitions: int, duration_s: float, horizon_s: float, seed: int) -> "Schedule":
        """A sustained attack with variable period and duty cycle (Section V).

        n(0, horizon) = transitions and |Xi(0, horizon)| = duration_s: the DoS time and the
        DoS-free time are each split among the intervals by a Dirichlet draw.
        """
        rng = np.random.default_rng(seed)
        on = duration_s * rng.dirichlet(np.ones(transitions))
        off = (horizon_s - duration_s) * rng.dirichlet(np.ones(transitions))
        # interval q starts after the q-th DoS-free gap; the last one ends at the horizon
        h = np.cumsum(off) + np.concatenate([[0.0], np.cumsum(on)[:-1]])
        return cls(h, on)

    @classmethod
    def bernoulli(cls, p: float, rounds: int, Delta: float, seed: int) -> "Schedule":
        """Random losses: round k is jammed iff the k-th draw of default_rng(seed).random()
        is < p, independently. Each run of jammed rounds a..b-1 is the interval [a Delta,
        b Delta): the channel is down from the first loss to the next success."""
        jam = np.random.default_rng(seed).random(rounds) < p
        edges = np.flatnonzero(np.diff(np.concatenate([[0], jam.view(np.int8), [0]])))
        a, b = edges[::2], edges[1::2]
        return cls((a * Delta).astype(np.float64), ((b - a) * Delta).astype(np.float64))

    def jammed(self, rounds: int, Delta: float) -> NDArray[np.bool_]:
        """jammed[k] is True iff k*Delta lies in some H_q.

        Instants are compared with a tolerance of 1e-9 Delta, so that [0.1, 0.05] jams rounds
        10..14 at Delta = 0.01 whatever the rounding of 0.1 + 0.05.
        """
        t = np.arange(rounds) * Delta + 1e-9 * Delta
        starts, ends = _merge(self.h, self.h + self.tau)
        i = np.searchsorted(starts, t, side="right") - 1
        out = (i >= 0) & (t < ends[np.maximum(i, 0)]) if len(starts) else np.zeros(rounds, bool)
        pulses = self.h[self.tau == 0]  # tau_q = 0: H_q is the single instant h_q
        if len(pulses):
            near = np.searchsorted(pulses, t - 2e-9 * Delta)
            hit = near < len(pulses)
            out |= hit & (pulses[np.minimum(near, len(pulses) - 1)] <= t)
        return out

    def intervals(self) -> list[list[float]]:
        return [[float(a), float(b)] for a, b in zip(self.h, self.tau)]


@dataclass(frozen=True)
class Stats:
    horizon_s: float
    transitions: int  # n(0, t)
    dos_duration_s: float  # |Xi(0, t)|
    tau_D: float  # average dwell time t / n(0, t)
    inv_T: float  # 1/T = |Xi(0, t)| / t
    eta: float  # smallest eta of Assumption 3 with this tau_D
    kappa: float  # smallest kappa of Assumption 4 with this T
    resilience: float  # 1/T + Delta/tau_D
    within_bound: bool  # Theorem 1: resilience < 1


def stats(schedule: Schedule, horizon_s: float, Delta: float) -> Stats:
    """Statistics of a schedule over [0, horizon_s]."""
    keep = schedule.h <= horizon_s
    h = schedule.h[keep]
    end = np.minimum(h + schedule.tau[keep], horizon_s)
    n = len(h)
    xi = _union_length(h, end)
    tau_D = horizon_s / n if n else math.inf
    inv_T = xi / horizon_s
    # eta = sup over windows of n(tau, t) - (t - tau)/tau_D: windows from one transition to a
    # later one; c_b = b - h_b/tau_D and eta = 1 + max_{a<=b} (c_b - c_a).
    eta = 0.0
    if n:
        c = np.arange(n) - h / tau_D
        eta = max(0.0, 1.0 + float(np.max(c - np.minimum.accumulate(c))))
    # kappa = sup of F(t) - F(tau), F(t) = |Xi(0, t)| - t/T, t after tau: tau at interval
    # starts, t at interval ends.
    kappa = 0.0
    if n:
        starts, ends = _merge(h, end)
        cum_end = np.cumsum(ends - starts)
        F_start = (cum_end - (ends - starts)) - starts * inv_T
        F_end = cum_end - ends * inv_T
        kappa = max(0.0, float(np.max(F_end - np.minimum.accumulate(F_start))))
    res = inv_T + (Delta / tau_D if n else 0.0)
    return Stats(horizon_s, n, xi, tau_D, inv_T, eta, kappa, res, res < 1)


def _merge(h: NDArray[np.float64],
           end: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Union of [h_q, end_q) as disjoint sorted intervals."""
    starts: list[float] = []
    ends: list[float] = []
    for a, b in sorted(zip(h, end)):
        if starts and a <= ends[-1]:
            ends[-1] = max(ends[-1], b)
        else:
            starts.append(a)
            ends.append(b)
    return np.array(starts), np.array(ends)


def _union_length(h: NDArray[np.float64], end: NDArray[np.float64]) -> float:
    if not len(h):
        return 0.0
    s, e = _merge(h, end)
    return float((e - s).sum())
