"""What `qnash schedule` says of a config's DoS schedule: its Section II-B figures and, with a
budget, whether the schedule keeps to it and Lemma 1's floor; as JSON and as table rows."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .budget import needed
from .dos import stats

if TYPE_CHECKING:
    from qnash.config import Config


def schedule_ends(cfg: Config, rounds: int) -> str | None:
    """Where [dos].horizon_s ends the schedule before a run of rounds rounds ends (None: it
    does not)."""
    h = cfg.horizon_end(rounds)
    if h is None:
        return None
    first = math.ceil(h / cfg.Delta - 1e-9)
    return (f"[dos].horizon_s = {h:g} s ends the DoS schedule at round {first} of {rounds}: "
            "no later round is jammed")


@dataclass(frozen=True)
class ScheduleReport:
    title: str  # after "DoS schedule of CONFIG "
    json: dict[str, Any]
    rows: list[tuple[str, object]]


def schedule_report(cfg: Config, rounds: int) -> ScheduleReport:
    """The schedule of cfg over a run of rounds rounds: n(0,t), |Xi(0,t)|, tau_D, T, eta,
    kappa, resilience; with a budget ([dos.budget], or kind = "budget"'s own), whether the
    schedule keeps to it over every window and Lemma 1's floor on the successful rounds."""
    k = rounds
    jammed = cfg.jammed(k)
    s = stats(cfg.schedule_for(k), k * cfg.Delta, cfg.Delta)
    ok = k - int(jammed.sum())
    out: dict[str, Any]  # JSON: the summary, with budget and lemma1_bound filled in below
    out = {"rounds": k, "jammed_rounds": k - ok, "transitions": s.transitions,
           "dos_duration_s": s.dos_duration_s, "tau_D": s.tau_D, "inv_T": s.inv_T, "eta": s.eta,
           "kappa": s.kappa, "resilience": s.resilience, "within_bound": s.within_bound,
           "horizon_s": s.horizon_s, "seed": cfg.dos.get("seed"), "successful_rounds": ok,
           "budget": None, "lemma1_bound": None, "schedule_ends": schedule_ends(cfg, k)}
    budget_rows: list[tuple[str, object]] = []
    b = cfg.budget
    if b is not None:
        need = needed(cfg.schedule_for(k), k * cfg.Delta, b.tau_D, b.T, cfg.Delta)
        sat = need.satisfies(b)
        out["budget"] = {"eta": b.eta, "kappa": b.kappa, "tau_D": b.tau_D, "T": b.T,
                         "satisfied": sat, "eta_needed": float(need.eta),
                         "kappa_needed": float(need.kappa), "resilience": b.resilience(cfg.Delta)}
        out["lemma1_bound"] = bound = b.lemma1_bound(k, cfg.Delta)
        budget_rows = [
            ("budget eta, kappa, tau_D, T", f"{b.eta:g}, {b.kappa:g} s, {b.tau_D:g} s, {b.T:g}"),
            ("over every window", "satisfied" if sat else "violated"),
            ("  needs eta, kappa at its tau_D, T",
             f"{float(need.eta):.6g}, {float(need.kappa):.6g} s"),
            ("  its 1/T + Delta/tau_D", b.resilience(cfg.Delta)),
            (f"Lemma 1 floor at k = {k}", bound),
            ("successful rounds", f"{ok} (floor + {ok - bound:.6g})"),
        ]
    rows: list[tuple[str, object]] = [
        ("jammed rounds", f"{out['jammed_rounds']} ({out['jammed_rounds'] / k:.1%})"),
        ("n(0,t) transitions", s.transitions), ("|Xi(0,t)| (s)", s.dos_duration_s),
        # the schedule's own averages over [0, t], and the least eta and kappa that every
        # window [tau, t] needs at them (Assumptions 3, 4); a budget's are below, at its own
        ("tau_D = t / n(0,t) (s)", s.tau_D), ("1/T = |Xi(0,t)| / t", s.inv_T),
        ("eta, kappa at that tau_D, T", f"{s.eta:.6g}, {s.kappa:.6g} s"),
        ("1/T + Delta/tau_D", s.resilience),
        ("Theorem 1 (< 1)", "holds" if s.within_bound else "violated: convergence not guaranteed"),
        *([("note", out["schedule_ends"])] if out["schedule_ends"] else []),
        *budget_rows,
    ]
    return ScheduleReport(f"({cfg.dos.get('kind', 'none')}) over {k} rounds = {s.horizon_s:g} s",
                          out, rows)
