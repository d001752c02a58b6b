"""`qnash report`: the paper's figures for a recording, and report.md with its summary.

Fig. 1: x_i(k) with the DoS intervals as grey bands, and theta(k) on a log axis.
Fig. 3: the quantized values Q that travelled, for x (Q_i) and for y (Q_ij).
Fig. 4: ||x(k) - x*|| quantized (the recording) versus unquantized (the same config and
        the same recorded deliveries, exact values on the wire: players/unquantized.py).
fig4.csv holds the data of Fig. 4, one row per k.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from qnash import wire
from qnash.coordinator.summary import bits_per_round
from qnash.output import _fmt
from qnash.players.unquantized import unquantized

from .trace import Trace, TraceError

FIGSIZE, DPI = (8.0, 6.0), 100  # every PNG is 800 x 600 pixels
MAX_POINTS = 20000  # per plotted line; the CSV keeps every round


class Series:
    """What the figures need from a recording, one array row per round.

    x[k] and theta[k] are the values before round k (x[0] = x0); held rounds are those
    with every player's state, a prefix of the run when the coordinator was killed.
    """

    def __init__(self, trace: Trace):
        cfg = trace.config
        n, rounds = cfg.n, trace.rounds
        self.cfg, self.Delta = cfg, cfg.Delta
        self.decisions = np.full(rounds, -1, dtype=np.int8)
        x = np.full((rounds + 1, n), np.nan)
        theta = np.full(rounds + 1, np.nan)
        x[0], theta[0] = cfg.game.x0, cfg.algo.theta0
        self.Q = np.zeros((rounds, n, n), dtype=np.int64)
        seen = np.zeros((rounds, n), dtype=bool)
        for m in trace.messages(("tx", "state", "round")):
            try:
                if m.kind == "round":
                    k, code = wire.decode_round(m.data)
                    if 0 <= k < rounds:
                        self.decisions[k] = code
                elif m.kind == "tx":
                    i, k, q = wire.decode_tx(m.data, n, cfg.algo.R, cfg.width)
                    if k < rounds:  # Q_ii (self_estimate = "separate") is not in the figures
                        self.Q[k, i - 1] = q[:n]
                else:
                    st = wire.decode_state_record(m.data)
                    k, i = st["k"], st["id"]
                    if 0 <= k < rounds and 1 <= i <= n:
                        x[k + 1, i - 1], theta[k + 1] = st["x"], st["theta"]
                        seen[k, i - 1] = True
            except (wire.WireError, ValueError, KeyError, TypeError) as e:
                raise TraceError(f"{trace.path}: {m.topic} message #{m.sequence} is malformed "
                                 f"({e}); `qnash replay --verify` says more") from None
        full = seen.all(axis=1) & (self.decisions >= 0)
        self.K = int(np.argmin(full)) if not full.all() else rounds  # rounds held
        K = self.K
        self.stops = None  # why the figures stop before the run's end, in one line
        if K < rounds:
            why = ("the medium's decision" if self.decisions[K] < 0 else "the state of player(s) "
                   + ", ".join(str(i + 1) for i in np.flatnonzero(~seen[K])))
            cause = (f"{trace.path.name} lacks {why} for round {K}"
                     + (" (the run was cut short)" if trace.summary is None else
                        " (the run reported its recording incomplete)"
                        if trace.summary.get("lost") else ""))
            self.stops = f"the figures stop at round {K} of {rounds}: {cause}"
        self.x, self.theta = x[: K + 1], theta[: K + 1]
        self.decisions, self.Q = self.decisions[:K], self.Q[:K]
        self.t = np.arange(K + 1) * self.Delta
        self.delivered = self.decisions == wire.DELIVERED
        x_star = cfg.game.x_star
        self.error = np.linalg.norm(self.x - x_star, axis=1)
        xu = unquantized(cfg.game, cfg.graph, cfg.algo, self.delivered)
        self.error_unquantized = np.linalg.norm(xu - x_star, axis=1)


def report(trace: Trace, out: Path) -> dict:
    """Write fig1.png, fig3.png, fig4.png, fig4.csv and report.md into out."""
    out.mkdir(parents=True, exist_ok=True)
    s = Series(trace)
    paths = {"fig1": out / "fig1.png", "fig3": out / "fig3.png", "fig4": out / "fig4.png",
             "fig4_csv": out / "fig4.csv", "report": out / "report.md"}
    _fig1(s, paths["fig1"])
    _fig3(s, paths["fig3"])
    _fig4(s, paths["fig4"])
    np.savetxt(paths["fig4_csv"], np.column_stack([np.arange(s.K + 1), s.t, s.error,
                                                   s.error_unquantized]),
               delimiter=",", header="k,t_s,quantized,unquantized", comments="", fmt="%.17g")
    numbers = _numbers(trace, s)
    paths["report"].write_text(_markdown(trace, s, numbers))
    return {"rounds": s.K, "of": trace.rounds, "stops": s.stops, **numbers,
            "files": {k: str(v) for k, v in paths.items()}}


def _stride(K: int) -> int:
    return max(1, -(-K // MAX_POINTS))


def _figure(rows: int) -> tuple[Figure, list]:
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    return fig, [fig.add_subplot(rows, 1, r + 1) for r in range(rows)]


def _bands(ax, s: Series) -> None:
    """Grey bands over the jammed rounds (the DoS intervals), orange over late rounds."""
    for code, colour, label in ((wire.JAMMED, "0.8", "DoS"), (wire.INCOMPLETE, "#f5c9a0", "late")):
        hit = np.concatenate([[0], (s.decisions == code).astype(np.int8), [0]])
        starts, ends = np.flatnonzero(np.diff(hit) == 1), np.flatnonzero(np.diff(hit) == -1)
        for q, (a, b) in enumerate(zip(starts, ends)):
            ax.axvspan(a * s.Delta, b * s.Delta, color=colour, lw=0, zorder=0,
                       label=label if q == 0 else None)


def _fig1(s: Series, path: Path) -> None:
    fig, (top, bottom) = _figure(2)
    st = _stride(s.K)
    _bands(top, s)
    for i in range(s.cfg.n):
        top.plot(s.t[::st], s.x[::st, i], lw=1.2, label=f"$x_{i + 1}$")
    for v in s.cfg.game.x_star:
        top.axhline(v, color="k", lw=0.5, ls=":")
    top.set_ylabel("$x_i(k)$")
    top.legend(loc="best", fontsize=8, ncol=2)
    _bands(bottom, s)
    bottom.semilogy(s.t[::st], s.theta[::st], color="C3", lw=1.2)
    bottom.set_ylabel(r"$\theta(k)$")
    bottom.set_xlabel("t = k $\\Delta$ (s)")
    top.set_title("Fig. 1: time responses of x(k) (top) and $\\theta$(k) (bottom)")
    fig.savefig(path)


def _fig3(s: Series, path: Path) -> None:
    """Only delivered rounds: under DoS nothing travels, so there is no Q to show."""
    fig, (top, bottom) = _figure(2)
    k = np.flatnonzero(s.delivered)
    t = k * s.Delta
    n = s.cfg.n
    for i in range(n):
        top.plot(t, s.Q[k, i, i], ".", ms=2, label=f"$Q_{i + 1}$")
        for j in range(n):
            if j != i:
                bottom.plot(t, s.Q[k, i, j], ".", ms=1.5)
    top.set_ylabel("Q for x")
    top.legend(loc="best", fontsize=8, ncol=n)
    bottom.set_ylabel("Q for y")
    bottom.set_xlabel("t = k $\\Delta$ (s)")
    top.set_title("Fig. 3: the values of $Q_R(\\cdot)$ for x (top) and y (bottom)")
    fig.savefig(path)


def _fig4(s: Series, path: Path) -> None:
    fig = Figure(figsize=FIGSIZE, dpi=DPI, layout="constrained")
    ax = fig.add_subplot()
    st = _stride(s.K)
    ax.semilogy(s.t[::st], s.error_unquantized[::st], lw=1.5, label="without quantization")
    ax.semilogy(s.t[::st], s.error[::st], lw=1.5, ls="--", label="under quantization")
    ax.set_xlabel("t = k $\\Delta$ (s)")
    ax.set_ylabel(r"$\|x(k) - x^*\|$")
    ax.legend()
    ax.set_title("Fig. 4: dynamics of $\\|x(k) - x^*\\|$ without and under quantization")
    fig.savefig(path)


def _numbers(trace: Trace, s: Series) -> dict:
    q_x = np.abs(np.diagonal(s.Q[s.delivered], axis1=1, axis2=2))
    off = ~np.eye(s.cfg.n, dtype=bool)
    q_y = np.abs(s.Q[s.delivered][:, off])
    return {
        "decisions": wire.tally(s.decisions),
        "x_final": [float(v) for v in s.x[-1]], "x_star": [float(v) for v in s.cfg.game.x_star],
        "error_final": float(s.error[-1]),
        "error_final_unquantized": float(s.error_unquantized[-1]),
        "theta_final": float(s.theta[-1]),
        "Q_x_range": [int(-q_x.max()), int(q_x.max())] if q_x.size else [0, 0],
        "Q_y_range": [int(-q_y.max()), int(q_y.max())] if q_y.size else [0, 0],
        "bits_per_round": bits_per_round(s.cfg),
    }


def _markdown(trace: Trace, s: Series, v: dict) -> str:
    cfg, table, summ = s.cfg, trace.config_table, trace.summary
    d = v["decisions"]
    dos = table.get("dos", {})
    rows = [
        ("recording", f"`{trace.path.name}` ({'cut short: no summary' if not summ else 'incomplete' if s.stops else 'complete'})"),
        ("run, mode", f"{trace.run}, {trace.mode}"),
        ("players N, graph", f"{cfg.n}, {table.get('graph', {}).get('kind')}"),
        ("DoS", f"{dos.get('kind', 'none')}" + (f" (seed {dos['seed']})" if "seed" in dos else "")),
        ("h, delta, gamma1, theta0",
         f"{cfg.algo.h}, {cfg.algo.delta}, {cfg.algo.gamma1}, {cfg.algo.theta0}"),
        ("R, quantizer", f"{cfg.algo.R}, {cfg.algo.quantizer}"),
        ("Delta (s)", cfg.Delta),
        ("rounds held / run", f"{s.K} / {trace.rounds}" + (f" ({s.stops})" if s.stops else "")),
        ("delivered / jammed / late", f"{d['delivered']} / {d['jammed']} / {d['incomplete']}"
         f" ({d['jammed'] / max(s.K, 1):.1%} DoS)"),
        ("x_final", _fmt(v["x_final"])), ("x*", _fmt(v["x_star"])),
        ("‖x − x*‖ under quantization", _fmt(v["error_final"])),
        ("‖x − x*‖ without quantization", _fmt(v["error_final_unquantized"])),
        ("θ final", _fmt(v["theta_final"])),
        ("range of Q for x, for y", f"{v['Q_x_range']}, {v['Q_y_range']}"),
        ("saturations", _fmt(summ.get("saturations", "n/a")) if summ else "n/a"),
        ("bits per round", v["bits_per_round"]),
    ]
    wall, rate = (summ or {}).get("wall_s"), (summ or {}).get("rounds_per_s")
    if wall and all(type(v) in (int, float) for v in (wall, rate)):  # as the coordinator writes
        rows.append(("wall (s), rounds/s", f"{wall:.3g}, {rate:.4g}"))
    late = "; orange: rounds dropped as late" if d["incomplete"] else ""
    table_md = "\n".join(f"| {k} | {_fmt(x) if not isinstance(x, str) else x} |" for k, x in rows)
    return f"""# qnash report: {trace.path.name}

Quantized distributed NE seeking under DoS (Feng, Ye, Xie, Xu), as recorded by the emulation.

| | |
|---|---|
{table_md}

## Fig. 1: time responses of x(k) (top) and θ(k) (bottom)

Grey bands: rounds the DoS schedule jammed{late}.

![Fig. 1](fig1.png)

## Fig. 3: the values of Q_R(·) for x (top) and y (bottom)

The integers that travelled in delivered rounds.

![Fig. 3](fig3.png)

## Fig. 4: ‖x(k) − x*‖ without and under quantization

The unquantized curve re-runs the same config with the same deliveries, exact values on
the wire. Data: [fig4.csv](fig4.csv).

![Fig. 4](fig4.png)
"""
