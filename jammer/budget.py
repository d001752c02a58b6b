"""The time-constrained attacker's budget (Assumptions 3-4) and the worst case within it.

A budget (eta, kappa, tau_D, T) bounds the DoS on EVERY window [tau, t]:

    n(tau, t)    <= eta   + (t - tau)/tau_D      (Assumption 3, frequency)
    |Xi(tau, t)| <= kappa + (t - tau)/T          (Assumption 4, duration)

Each is a token bucket, full at t = 0 (no window starts before 0): the frequency bucket holds
at most eta, refills at 1/tau_D and pays 1 for each DoS start h_q; the duration bucket holds
at most kappa, refills at 1/T and drains at 1 while DoS is on. A schedule satisfies the
budget iff neither bucket ever goes below 0 (the Lindley recursion of the sup over windows).

`needed` is the exact check: the smallest eta (for this tau_D) and kappa (for this T) over
all windows, in rational arithmetic on the schedule's floats. `attacker` is the greedy
worst case: it jams every round it can, each run of rounds a..b one interval [a D, (b + EPS) D).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, fields
from fractions import Fraction

import numpy as np

from .dos import BUDGET_KEYS, Schedule

# An interval jamming rounds a..b (b > a) is [a Delta, (b + EPS) Delta): H_q is half-open, so
# it must reach past b Delta, by more than jammed()'s tolerance (1e-9 Delta) and the rounding
# of b Delta (~1e-9 Delta at 10^7 rounds); each such interval costs EPS Delta of duration.
EPS = Fraction(1, 2**24)
SLACK = 2 * 10**9  # the attacker's instants may be 1/SLACK round early (needed() allows 1e-9)


@dataclass(frozen=True)
class Budget:
    eta: float  # chattering bound of the frequency (Assumption 3), >= 0
    kappa: float  # chattering bound of the duration (Assumption 4), s, >= 0
    tau_D: float  # average dwell time, s, > 0
    T: float  # 1/T: the share of time under DoS, T > 1

    def resilience(self, Delta: float) -> float:
        """1/T + Delta/tau_D: Theorem 1 needs it < 1."""
        return 1 / self.T + Delta / self.tau_D

    def lemma1_bound(self, k: int, Delta: float) -> float:
        """Lemma 1's floor on T_S(0, k Delta), the successful transmissions in [0, k Delta]."""
        return (1 - self.resilience(Delta)) * k - (self.kappa + self.eta * Delta) / Delta


assert BUDGET_KEYS == tuple(f.name for f in fields(Budget))  # the config's keys are its fields


@dataclass(frozen=True)
class Needed:
    """The smallest constants a schedule needs over every window [tau, t] of [0, horizon]."""
    eta: Fraction  # for the budget's tau_D
    kappa: Fraction  # for the budget's T, s
    tolerance_s: float  # rounding of the instants: a window may miss by this much time

    def satisfies(self, b: Budget) -> bool:
        tol = Fraction(self.tolerance_s)
        return (self.eta <= Fraction(b.eta) + tol / Fraction(b.tau_D)
                and self.kappa <= Fraction(b.kappa) + tol)


def tolerance_s(horizon_s: float, Delta: float) -> float:
    """How far from exact a schedule's instants can be: jammed() compares instants to within
    1e-9 Delta, and a float instant or length is off its real value by < 1.2e-16 of it (the
    attacker's windows add up at most 4 such: 4e-15 of the horizon)."""
    return 1e-9 * Delta + 4e-15 * horizon_s


def needed(schedule: Schedule, horizon_s: float, tau_D: float, T: float,
           Delta: float) -> Needed:
    """The smallest eta and kappa with which `schedule` satisfies Assumptions 3-4 over every
    window [tau, t] of [0, horizon_s], for this tau_D and T; exact: O(n log n).

    n(tau, t) counts the starts h_q in [tau, t] (each H_q is a transition, as in stats());
    Xi is the union of the H_q, cut at the horizon.
    Frequency: the worst windows run from one start to a later one, [h_a, h_b]:
      eta = 1 + max_{a<=b} (c_b - c_a), c_b = b - h_b/tau_D.
    Duration: F(t) = |Xi(0, t)| - t/T rises while DoS is on and falls otherwise, so the worst
    window starts at a start of the union and ends at an end of it:
      kappa = max(0, max_{a<=b} F(e_b) - F(s_a)).
    """
    keep = schedule.h <= horizon_s
    h, tau = schedule.h[keep], schedule.tau[keep]
    ints, s = _exact([*h.tolist(), *tau.tolist(), horizon_s])
    n = len(h)
    H, TAU, HZ = ints[:n], ints[n:2 * n], ints[-1]
    one = 1 << s  # 1 s, scaled
    # frequency, times p * 2^s with tau_D = p/q
    p, q = Fraction(tau_D).as_integer_ratio()
    W = p * one
    eta, lo = Fraction(0), None
    if n:
        best = 0
        for b, Hb in enumerate(sorted(H)):
            c = b * W - Hb * q
            lo = c if lo is None or c < lo else lo
            best = max(best, c - lo)
        eta = Fraction(W + best, W)
    # duration, times p * 2^s with T = p/q: X_b = p P_b - q e_b, Y_a = p P_{a-1} - q s_a
    p, q = Fraction(T).as_integer_ratio()
    best, P, ylo = 0, 0, None
    for a0, e0 in _merge(sorted(zip(H, (min(a + t, HZ) for a, t in zip(H, TAU))))):
        y = p * P - q * a0
        ylo = y if ylo is None or y < ylo else ylo
        P += e0 - a0
        best = max(best, p * P - q * e0 - ylo)
    return Needed(eta, Fraction(best, p * one), tolerance_s(horizon_s, Delta))


def _exact(values: Iterable[float]) -> tuple[list[int], int]:
    """values as integers over one power of two, 2^s (a float is exactly m 2^e): ([v 2^s], s)."""
    ratios = [float(v).as_integer_ratio() for v in values]
    s = max((d.bit_length() - 1 for _, d in ratios), default=0)
    return [m << (s - d.bit_length() + 1) for m, d in ratios], s


def _merge(iv: list[tuple[int, int]]) -> Iterable[tuple[int, int]]:
    """The union of sorted [a, e) as disjoint sorted intervals (pulses, a == e, stay as they
    are unless inside another: they add no duration)."""
    cur: list[int] | None = None
    for a, e in iv:
        if cur is not None and a <= cur[1]:
            cur[1] = max(cur[1], e)
            continue
        if cur is not None:
            yield cur[0], cur[1]
        cur = [a, e]
    if cur is not None:
        yield cur[0], cur[1]


def rounds_before(horizon_s: float, Delta: float) -> int:
    """The rounds k whose instant k Delta is before horizon_s (to within 1e-9 Delta)."""
    return max(0, math.ceil(Fraction(horizon_s) / Fraction(Delta) - Fraction(1, 10**9)))


def attacker(b: Budget, Delta: float, horizon_s: float) -> Schedule:
    """The worst-case DoS within budget b: the most rounds k Delta < horizon_s it can jam.

    Each run of jammed rounds a..e is one interval: a pulse {a Delta} (a token, no duration)
    or [a Delta, (e + EPS) Delta) (a token and (e - a + EPS) Delta of duration). Jamming every
    round it can, as early as it can, is not the most: the duration bucket refills only up to
    kappa, and an interval needs a token, so an attacker that spends its duration at once then
    sits idle and full until its next token. So:
    - steady: an interval starts whenever the token bucket is full (a token is never wasted,
      the reserve eta - 1 is kept) and lasts as long as the duration bucket is back to within
      one round of full at the next start (it never overflows; the reserve is kept) and
      stays >= 0;
    - the end: from some interval c on, every round is jammed (each interval runs up to the
      next start), interval c as long as leaves the duration these need, and the tokens kept
      become pulses in the last idle rounds. c is the best one, found by one backward pass
      (the duration a fully jammed tail needs from each start on).
    Also the same with the reserve eta - 1 spent first (an interval starts as soon as there is
    a token): on short horizons that can be more; the better of the two is returned.
    Exact, in integers (units of 1/Q round); O(intervals).
    """
    K = rounds_before(horizon_s, Delta)
    if b.eta < 1 or K == 0:  # one start already exceeds eta on the window [h_q, h_q]
        return Schedule.none()
    D = Fraction(Delta)
    d = Fraction(b.tau_D) / D  # a token every d rounds
    if d <= 1:  # a token at every round: a pulse at every round, no duration
        return Schedule((np.arange(K) * Delta).astype(np.float64), np.zeros(K))
    blocks = _Machine(Fraction(b.eta), d, Fraction(b.kappa) / D, Fraction(b.T), K).plan()
    tau = [0.0 if e == a else float((e - a + EPS) * D) for a, e in blocks]
    return Schedule(np.array([a for a, _ in blocks], dtype=np.float64) * Delta,
                    np.array(tau, dtype=np.float64))


class _Machine:
    """Both buckets, in integers: every time is in units of 1/Q round. Tokens are kept as
    Lam = L d (rounds of refill), the duration bucket as Gam = G T, so that every quantity has
    a denominator dividing Q."""

    def __init__(self, eta: Fraction, d: Fraction, kap: Fraction, T: Fraction, K: int):
        Q = 1
        for f in (d, eta * d, kap * T, T, EPS * T, EPS * (T - 1), EPS):
            Q = Q * f.denominator // math.gcd(Q, f.denominator)
        self.Q, self.K = Q, K
        self.d, self.etad, self.kapT = int(d * Q), int(eta * d * Q), int(kap * T * Q)
        self.T, self.T1 = int(T * Q), int((T - 1) * Q)
        self.epsT, self.epsT1, self.eps = int(EPS * T * Q), int(EPS * (T - 1) * Q), int(EPS * Q)
        # instants may be early by SLACK round (within needed()'s tolerance): a token due
        # 2e-16 round after round k (tau_D/Delta = 5.0000000000000002 for 0.05/0.01) is k's
        self.tol = Q // SLACK  # in time
        self.tolG = self.T // SLACK  # in G T

    def steady(self, early: bool) -> list[tuple[int, int, int, int]]:
        """The steady phase to the horizon: (first round, last round, G T at the start, tokens
        L d at the start before paying) of each interval. early: an interval starts as soon as
        there is a token, not when the bucket is full (the reserve eta - 1 spent first)."""
        Q, K = self.Q, self.K
        k, Lam, tL, Gam, tG = 0, self.etad, 0, self.kapT, 0  # tokens at tL, duration at tG
        out: list[tuple[int, int, int, int]] = []
        while True:
            a = max(k, -((-(tL + self.d - Lam - self.tol)) // Q),  # a token, the bucket full:
                    -1 if early else (tL + self.etad - Q - Lam - self.tol) // Q + 1)  # L > eta - 1/d
            if a >= K:
                return out
            aQ = a * Q
            lev = min(self.etad, Lam + aQ - tL)  # may be below d by tol: accounted for
            Lam, tL = lev - self.d, aQ
            g = min(self.kapT, Gam + aQ - tG)  # G T at a
            nxt = max(a + 1, -((-(aQ + self.d - Lam - self.tol)) // Q),
                      -1 if early else (aQ + self.etad - Q - Lam - self.tol) // Q + 1)
            last = min(a + max(0, (g + self.tolG - self.epsT1) // self.T1),  # cost <= g
                       nxt - 1, K - 1)
            if nxt < K:  # the bucket within one round of full at nxt
                last = max(a, min(last, self._reach(a, g, nxt, self.kapT - self.T)))
            out.append((a, last, g, lev))
            if last > a:
                Gam, tG = g - (last - a) * self.T1 - self.epsT1, last * Q + self.eps
            else:
                Gam, tG = g, aQ
            k = last + 1

    def _reach(self, a: int, g: int, nxt: int, need: int) -> int:
        """The last round e of an interval from a (G T = g there) that leaves G T >= need at
        nxt: g - (e - a + EPS)(T - 1) + (nxt - e - EPS) >= need."""
        return (g + a * self.T1 + nxt * self.Q - self.epsT - need) // self.T

    def _cost(self, a: int, e: int) -> int:
        """G T that an interval over rounds a..e uses."""
        return (e - a) * self.T1 + self.epsT1 if e > a else 0

    def plan(self) -> list[tuple[int, int]]:
        """The intervals (first, last round) of the better of the two ways to spend the tokens
        kept (eta - 1): as soon as possible, or as pulses at the end."""
        plans = [self._plan(False), self._plan(True)]
        return max(plans, key=lambda p: sum(e - a + 1 for a, e in p))

    def _plan(self, early: bool) -> list[tuple[int, int]]:
        Q, K = self.Q, self.K
        st = self.steady(early)
        n = len(st)
        starts = [a for a, _, _, _ in st] + [K]
        best_total = sum(e - a + 1 for a, e, _, _ in st)
        best_c, best_e = n, None  # no end phase
        done = [0] * (n + 1)  # rounds jammed by the steady intervals before j
        for j, (a, e, _, _) in enumerate(st):
            done[j + 1] = done[j] + e - a + 1
        need = 0  # G T needed at start j + 1 to jam every round from it to the horizon
        for j in range(n - 1, -1, -1):
            a, a2 = starts[j], starts[j + 1]
            cost = self._cost(a, a2 - 1)
            refill = (Q - self.eps if a2 - 1 > a else Q) if j + 1 < n else 0
            need_j = max(cost, cost - refill + need) if j + 1 < n else cost
            # the end phase from j + 1 on, interval j as long as leaves `need`
            if j + 1 < n:
                g = st[j][2]
                e = min(a2 - 1, a + max(0, (g + self.tolG - self.epsT1) // self.T1),
                        self._reach(a, g, a2, need) if a2 - 1 > a else a2 - 1)
                e = max(a, e)
                left = (g - self._cost(a, e) + (a2 * Q - (e * Q + self.eps if e > a else a * Q)))
                if min(left, self.kapT) + self.tolG >= need:
                    total = done[j] + (e - a + 1) + (K - a2)
                    if total > best_total:
                        best_total, best_c, best_e = total, j, e
            if need_j > self.kapT + self.tolG:
                break
            need = need_j
            if j == 0:  # every round from 0 on
                best_total, best_c, best_e = K, -1, None
        if best_c >= n:
            blocks = [(a, e) for a, e, _, _ in st]
        elif best_c < 0:
            blocks = [(starts[j], starts[j + 1] - 1) for j in range(n)]
        else:
            assert best_e is not None
            blocks = ([(a, e) for a, e, _, _ in st[:best_c]] + [(starts[best_c], best_e)]
                      + [(starts[j], starts[j + 1] - 1) for j in range(best_c + 1, n)])
        return self._pulses(blocks, st)

    def _pulses(self, blocks: list[tuple[int, int]], st: list[tuple[int, int, int, int]]
                ) -> list[tuple[int, int]]:
        """The tokens the steady phase kept (eta - 1), as pulses in the last idle rounds: p
        pulses before start j leave each later start its token while p <= L(start) - 1, and
        those after the last start their own while p <= L after it."""
        if not blocks:
            return blocks
        lev = [v for _, _, _, v in st]  # L d at each start, before paying
        low = lev[-1] - self.d  # after the last start: p pulses need L >= p there
        used = 0
        extra: list[tuple[int, int]] = []
        for j in range(len(blocks) - 1, -1, -1):
            if j + 1 < len(blocks):
                low = min(low, lev[j + 1] - self.d)  # after paying for start j + 1
            room = (low + self.tol) // self.d - used
            if room <= 0:
                break
            lo, hi = blocks[j][1] + 1, blocks[j + 1][0] if j + 1 < len(blocks) else self.K
            p = max(0, min(hi - lo, room))
            extra += [(r, r) for r in range(hi - p, hi)]
            used += p
        return sorted(blocks + extra)
