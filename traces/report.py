"""`qnash report`: the paper's figures for a recording, and report.md with its summary.

Fig. 1: x_i(k) with the DoS intervals as grey bands, and theta(k) on a log axis.
Fig. 3: the quantized values Q that travelled, for x (Q_i) and for y (Q_ij).
Fig. 4: ||x(k) - x*|| quantized (the recording) versus unquantized (the same config and
        the same recorded deliveries, exact values on the wire: players/unquantized.py).
fig4.csv holds the data of Fig. 4, one row per k.
"""

from __future__ import annotations

import math
import re
import warnings
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, Protocol, cast

import numpy as np
from matplotlib.figure import Figure
from numpy.typing import NDArray

from qnash import wire
from qnash.coordinator.summary import bits_per_round
from qnash.output import _fmt
from qnash.players.unquantized import unquantized

from .records import TraceError
from .trace import Trace, decided

if TYPE_CHECKING:
    from matplotlib.axes import Axes

    from qnash.config import Config

_Colour = tuple[float, float, float, float]  # RGBA, as a colormap gives it

# a state record as wire.state_record writes it: id, k, (t,) x, theta, ...; anything else
# (hand-made, altered) is read message by message
_STATE = re.compile(rb'^\{"id": (\d+), "k": (\d+), (?:"t": [^,]+, )?"x": ([^,]+), '
                    rb'"theta": ([^,]+), "successes": [^\n]*$', re.MULTILINE)
FIGSIZE, DPI = (8.0, 6.0), 100  # every PNG is 800 x 600 pixels
MAX_POINTS = 20000  # per plotted line; the CSV keeps every round
MB = 10**6
STEP = 1 << 14  # messages decoded between two reports of progress



def states_of(datas: list[bytes]) -> tuple[NDArray[np.float64], ...] | None:
    """Recorded states' (id, k, x, theta) columns, each value as decode_state_record reads
    it; None when one record is not of that pattern (then read them one by one). Each
    record's four values are made a line of text by the pattern and parsed by numpy in C
    (correctly rounded, as float()): ~2x faster than the pattern's tuples made arrays."""
    text, count = _STATE.subn(rb"\1 \2 \3 \4", b"\n".join(datas))
    try:  # a value it cannot parse: ValueError, or (numpy 1) a short array
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            values = np.fromstring(text, sep=" ") if count else np.zeros(0)
    except ValueError:
        return None
    if count != len(datas) or values.size != 4 * count:
        return None
    return tuple(values.reshape(-1, 4).T)

class Parts(Protocol):
    """How a report tells its progress, part by part (qnash.progress.Progress is one):
    phase(what, total, unit, scale) as a part begins, update(done) as it goes (in units of
    1/scale of `unit`)."""

    def phase(self, what: str, total: int, unit: str, scale: int = 1) -> None: ...
    def update(self, done: int) -> None: ...


class _Quiet:
    """Parts that tell no one."""

    def phase(self, what: str, total: int, unit: str, scale: int = 1) -> None:
        pass

    def update(self, done: int) -> None:
        pass


class Series:
    """What the figures need from a recording, one array row per round.

    x[k] and theta[k] are the values before round k (x[0] = x0); held rounds are those
    with every player's state, a prefix of the run when the coordinator was killed.
    progress: the file read (MB), its messages decoded, the unquantized run (rounds).
    """

    def __init__(self, trace: Trace, progress: Parts | None = None):
        from .export import not_an_export

        self._parts = progress or _Quiet()
        not_an_export(trace)
        cfg = trace.config
        n, rounds = cfg.n, trace.rounds
        self.cfg, self.Delta = cfg, cfg.Delta
        self.decisions = np.full(rounds, -1, dtype=np.int8)
        x = np.full((rounds + 1, n), np.nan)
        theta = np.full(rounds + 1, np.nan)
        x[0], theta[0] = cfg.game.x0, cfg.algo.theta0
        self.Q = np.zeros((rounds, n, n), dtype=np.int64)
        # Q_ii, for y_ii: only in the separate reading (the N + 1-th integer of a tx)
        self.Q_self = np.zeros((rounds, n), dtype=np.int64) if cfg.width > n else None
        seen = np.zeros((rounds, n), dtype=bool)
        size = trace.path.stat().st_size
        self._parts.phase("report: reading", size, "MB", MB)
        if not self._read_whole(trace, x, theta, seen):
            self._parts.phase("report: reading", size, "MB", MB)
            self._read_each(trace, x, theta, seen)
        self._cut(trace, x, theta, seen)

    def _read_whole(self, trace: Trace, x: NDArray[np.float64], theta: NDArray[np.float64],
                    seen: NDArray[np.bool_]) -> bool:
        """A finished file's messages channel by channel (Trace.payloads), a player's states
        parsed all at once by the pattern of their records (wire.state_record); False when
        it is not such a file or a state does not match (then _read_each names it)."""
        cfg, rounds, n = self.cfg, len(self.decisions), self.cfg.n
        if not trace.complete:
            return False
        parts = self._parts
        try:
            got = trace.payloads(("tx", "state", "round"), parts.update)
        except TraceError:
            return False
        parts.phase("report: decoding", sum(len(d) for d, _ in got.values()), "messages")
        done = 0

        def decoded(count: int) -> None:
            nonlocal done
            done += count
            parts.update(done)
        # each player's states: (ids, ks, xs, thetas), kept until all else has decoded
        parsed: list[tuple[NDArray[Any], ...]] = []
        for topic, (datas, _) in got.items():
            kind, i = wire.topic_kind(topic)
            if kind == "state":
                got_states = states_of(datas)
                if got_states is None:
                    return False
                parsed.append(got_states)
                decoded(len(datas))
        try:
            for topic, (datas, _) in got.items():
                kind, i = wire.topic_kind(topic)
                if kind == "round":
                    ks, codes = wire.decode_rounds(datas)
                    if (ks < 0).any():
                        raise ValueError("a malformed round message")  # _read_each names it
                    got_d = decided(ks, codes, rounds)
                    self.decisions[got_d >= 0] = got_d[got_d >= 0]
                    decoded(len(datas))
                elif kind == "tx":
                    for a in range(0, len(datas), STEP):
                        for d in datas[a:a + STEP]:
                            i, k, q = wire.decode_tx(d, n, cfg.algo.R, cfg.width)
                            if k < rounds:
                                self.Q[k, i - 1] = q[:n]
                                if self.Q_self is not None:
                                    self.Q_self[k, i - 1] = q[n]
                        decoded(min(STEP, len(datas) - a))
        except (wire.WireError, ValueError, KeyError, TypeError):
            self.decisions[:] = -1
            return False
        for ids, ks, xs, thetas in parsed:
            ids, ks = ids.astype(np.int64), ks.astype(np.int64)
            xs, thetas = xs.astype(np.float64), thetas.astype(np.float64)
            ok = (ks >= 0) & (ks < rounds) & (ids >= 1) & (ids <= n)
            ks, ids = ks[ok], ids[ok] - 1
            x[ks + 1, ids] = xs[ok]
            theta[ks + 1] = thetas[ok]
            seen[ks, ids] = True
        return True

    def _read_each(self, trace: Trace, x: NDArray[np.float64], theta: NDArray[np.float64],
                   seen: NDArray[np.bool_]) -> None:
        """Message by message: any recording, and the first malformed message named."""
        cfg, rounds, n = self.cfg, len(self.decisions), self.cfg.n
        for m in trace.messages(("tx", "state", "round"), progress=self._parts.update):
            try:
                if m.kind == "round":
                    k, code = wire.decode_round(m.data)
                    if 0 <= k < rounds:
                        self.decisions[k] = code
                elif m.kind == "tx":
                    i, k, q = wire.decode_tx(m.data, n, cfg.algo.R, cfg.width)
                    if k < rounds:
                        self.Q[k, i - 1] = q[:n]
                        if self.Q_self is not None:
                            self.Q_self[k, i - 1] = q[n]
                else:
                    st = wire.decode_state_record(m.data)
                    k, i = st["k"], st["id"]
                    if 0 <= k < rounds and 1 <= i <= n:
                        x[k + 1, i - 1], theta[k + 1] = st["x"], st["theta"]
                        seen[k, i - 1] = True
            except (wire.WireError, ValueError, KeyError, TypeError) as e:
                raise TraceError(f"{trace.path}: {m.topic} message #{m.sequence} is malformed "
                                 f"({e}); `qnash replay --verify` says more") from None

    def _cut(self, trace: Trace, x: NDArray[np.float64], theta: NDArray[np.float64],
             seen: NDArray[np.bool_]) -> None:
        """The rounds every player reported, and what follows from them."""
        cfg, rounds = self.cfg, len(self.decisions)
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
        if self.Q_self is not None:
            self.Q_self = self.Q_self[:K]
        self.t = np.arange(K + 1, dtype=np.float64) * self.Delta
        self.delivered = self.decisions == wire.DELIVERED
        x_star = cfg.game.x_star
        self.error = np.linalg.norm(self.x - x_star, axis=1)
        self._parts.phase("report: unquantized", K, "rounds")
        xu = unquantized(cfg.game, cfg.graph, cfg.algo, self.delivered, self._parts.update)
        self.error_unquantized = np.linalg.norm(xu - x_star, axis=1)


FORMATS = ("png", "pdf", "svg")
SMALL_MULTIPLES = 8  # Fig. 3: one row per player up to this many, else ranges over players


# --size: a paper's column and page widths (in), and the type size that stays readable there
SIZES = {"column": (3.5, 2.6), "page": (7.0, 4.2)}
PAPER_RC = {"font.size": 8, "axes.labelsize": 8, "axes.titlesize": 8.5, "xtick.labelsize": 8,
            "ytick.labelsize": 8, "legend.fontsize": 8, "figure.titlesize": 9}
VECTOR_DPI = 300  # what a PDF or SVG rasterizes (Fig. 3's steps) at, at the least: print


class Style(NamedTuple):
    """How the figures are written: file format, resolution, whether they carry titles
    (a paper's captions replace them), and their size: None (8 x 6 in, 10 pt) or (w, h) in
    inches at 8 pt type (size_of: column, page or WxH)."""

    format: str = "png"
    dpi: int = DPI
    titles: bool = True
    size: tuple[float, float] | None = None


def size_of(text: str) -> tuple[float, float]:
    """--size's value: column (3.5 x 2.6 in), page (7 x 4.2 in) or WxH in inches."""
    if text in SIZES:
        return SIZES[text]
    w, x, h = text.lower().partition("x")
    try:
        size = (float(w), float(h))
    except ValueError:
        size = (0.0, 0.0)
    if not x or not all(1.0 <= v <= 20.0 for v in size):
        raise ValueError(f"--size {text!r}: column, page, or WxH in inches, each 1 to 20 "
                         "(e.g. 3.5x2.6)")
    return size


def _size(style: Style, default: tuple[float, float] = FIGSIZE) -> tuple[float, float]:
    return default if style.size is None else style.size


def _lw(style: Style, wide: float = 1.2) -> float:
    """A curve's line width: thinner at a paper's size, where 1.2 pt would merge curves."""
    return wide if style.size is None else 0.8 * wide / 1.2


def _fig4_csv(path: Path, s: Series) -> None:
    """Fig. 4's numbers, a row per round: each float as its shortest text that reads back
    to the same bits (repr; savetxt's %.17g wrote 0.029999999999999999 for 0.03)."""
    rows = zip(range(s.K + 1), s.t.tolist(), s.error.tolist(), s.error_unquantized.tolist())
    path.write_text("k,t_s,quantized,unquantized\n"
                    + "".join(f"{k},{t!r},{a!r},{b!r}\n" for k, t, a, b in rows))


def report(trace: Trace, out: Path, style: Style | None = None,
           progress: Parts | None = None) -> dict[str, Any]:
    """Write fig1, fig3, fig4 (style.format), fig4.csv and report.md into out; progress:
    part by part (Series's, then the figures drawn)."""
    style = style or Style()
    if style.format not in FORMATS:
        raise ValueError(f"format {style.format!r}: one of {', '.join(FORMATS)}")
    out.mkdir(parents=True, exist_ok=True)
    s = Series(trace, progress)
    ext = style.format
    paths = {name: out / f for name, f in zip(("fig1", "fig3", "fig4", "fig4_csv", "report"),
                                              report_files(ext))}
    parts = progress or _Quiet()
    parts.phase("report: drawing", 3, "figures")
    draws: list[tuple[str, Callable[[Series, Style], Figure]]] = [
        ("fig1", _fig1), ("fig3", _fig3), ("fig4", _fig4)]
    import matplotlib

    with matplotlib.rc_context(cast(Any, PAPER_RC) if style.size is not None else None):
        for j, (name, draw) in enumerate(draws):
            _save(draw(s, style), paths[name], style)
            parts.update(j + 1)
    _fig4_csv(paths["fig4_csv"], s)
    numbers = _numbers(trace, s)
    paths["report"].write_text(_markdown(trace, s, numbers, ext))
    return {"rounds": s.K, "of": trace.rounds, "stops": s.stops, **numbers,
            "files": {k: str(v) for k, v in paths.items()}}


def _save(fig: Figure, path: Path, style: Style) -> None:
    import matplotlib

    # no creation date in PDF and SVG: the same recording gives the same files; SVG text
    # stays text (editable in a paper's figure, and searchable)
    meta = {"png": {}, "pdf": {"CreationDate": None}, "svg": {"Date": None}}[style.format]
    dpi = style.dpi if style.format == "png" else max(style.dpi, VECTOR_DPI)
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "qnash"}):
        fig.savefig(path, dpi=dpi, metadata=meta)



def _stride(K: int) -> int:
    return max(1, -(-K // MAX_POINTS))


def _figure(rows: int, size: tuple[float, float] = FIGSIZE) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=size, dpi=DPI, layout="constrained")
    return fig, [fig.add_subplot(rows, 1, r + 1) for r in range(rows)]


def _colours(n: int) -> list[_Colour]:
    """n distinguishable colours, none repeated: tab10, tab20, else a sampled colormap."""
    from matplotlib import colormaps

    if n <= 10:
        return [colormaps["tab10"](i) for i in range(n)]
    if n <= 20:
        return [colormaps["tab20"](i) for i in range(n)]
    return [colormaps["turbo"](v) for v in np.linspace(0.05, 0.95, n)]


def _legend(fig: Figure, ax: Axes, n: int) -> None:
    """Outside the axes, on the right (inside, it would cover some curve: they fill the
    plot), in columns of at most 12 entries."""
    fig.legend(*ax.get_legend_handles_labels(), loc="outside right center", fontsize=8,
               ncol=-(-n // 12))


class Curves(Protocol):
    """What Fig. 1 and Fig. 4 draw, one array row per round (k = 0 .. K): a report's Series,
    or a qnash.Run."""

    @property
    def cfg(self) -> Config: ...
    @property
    def Delta(self) -> float: ...
    @property
    def K(self) -> int: ...
    @property
    def t(self) -> NDArray[np.float64]: ...
    @property
    def x(self) -> NDArray[np.float64]: ...
    @property
    def theta(self) -> NDArray[np.float64]: ...
    @property
    def decisions(self) -> NDArray[np.int8]: ...
    @property
    def error(self) -> NDArray[np.float64]: ...
    @property
    def error_unquantized(self) -> NDArray[np.float64]: ...


def _bands(ax: Axes, s: Curves) -> None:
    """Grey bands over the jammed rounds (the DoS intervals), orange over late rounds, and
    a tick at the top edge for each stretch of delivered rounds. A delivered round between
    jammed ones is 1/150,000 of the paper's axis: as a gap in the band it shows as a white
    hairline or not at all depending on the resolution; the tick is a marker, a fixed
    size in points, so it shows at any size and dpi."""
    for code, colour, label in ((wire.JAMMED, "0.8", "DoS"), (wire.INCOMPLETE, "#f5c9a0", "late")):
        hit = np.concatenate([[0], (s.decisions == code).astype(np.int8), [0]])
        starts, ends = np.flatnonzero(np.diff(hit) == 1), np.flatnonzero(np.diff(hit) == -1)
        for q, (a, b) in enumerate(zip(starts, ends)):
            ax.axvspan(a * s.Delta, b * s.Delta, color=colour, lw=0, zorder=0,
                       label=label if q == 0 else None)
    ok = np.concatenate([[0], (s.decisions == wire.DELIVERED).astype(np.int8), [0]])
    first = np.flatnonzero(np.diff(ok) == 1)  # the first round of each delivered stretch
    if len(first) and (s.decisions != wire.DELIVERED).any():
        ax.plot(first * s.Delta, np.ones(len(first)), ls="", marker="|", ms=5, mew=0.8,
                color="0.25", transform=ax.get_xaxis_transform(), clip_on=False,
                label="_delivered", zorder=3)  # (not in the legend: docs/figures.md says)


def report_files(ext: str) -> list[str]:
    """The names of what a report writes into its folder (figures in format ext)."""
    return [f"fig1.{ext}", f"fig3.{ext}", f"fig4.{ext}", "fig4.csv", "report.md"]


def draw_x(ax: Axes, s: Curves, lw: float = 1.2) -> None:
    """Fig. 1, top: each x_i(k) in its colour, x*_i dotted in the same colour (a game whose
    x* are close, as Cournot's, still shows whose is whose), the DoS intervals grey."""
    st = _stride(s.K)
    _bands(ax, s)
    colours = _colours(s.cfg.n)
    for i, c in enumerate(colours):
        ax.plot(s.t[::st], s.x[::st, i], lw=lw, color=c, label=f"$x_{{{i + 1}}}$")
    for v, c in zip(s.cfg.game.x_star, colours):
        ax.axhline(v, color=c, lw=0.6, ls=":")
    ax.plot([], [], color="0.3", lw=0.6, ls=":", label="$x_i^*$")
    ax.set_ylabel("$x_i(k)$")
    _time_axis(ax, s)


def _log_labels(ax: Axes, values: NDArray[np.float64]) -> None:
    """A log axis over fewer than two decades of values labels its 2 and 5 x 10^n minor
    ticks too (θ of the paper's run, 1 to 0.06, showed two labels); more would crowd a
    column-wide figure."""
    from matplotlib.ticker import FuncFormatter

    v = values[np.isfinite(values) & (values > 0)]
    if not v.size or v.max() / v.min() >= 100:
        return

    def label(y: float, _: int) -> str:
        e = math.floor(math.log10(y) + 1e-9)
        m = round(y / 10.0**e)
        return f"${m}\\times10^{{{e}}}$" if m in (2, 5) else ""
    ax.yaxis.set_minor_formatter(FuncFormatter(label))


def _time_axis(ax: Axes, s: Curves) -> None:
    """t from 0 to the last round's end, K Delta, in every figure: Fig. 3, which draws only
    delivered rounds, ends where the run does, not where its last delivered round does. A
    file holding no whole round (K = 0) gets one round's width, not an empty axis."""
    ax.set_xlim(0.0, max(s.K, 1) * s.Delta)


def draw_theta(ax: Axes, s: Curves, lw: float = 1.2) -> None:
    """Fig. 1, bottom: theta(k), log scale."""
    _bands(ax, s)
    st = _stride(s.K)
    ax.semilogy(s.t[::st], s.theta[::st], lw=lw, color="k")  # black: no player's colour
    ax.set_ylabel(r"$\theta(k)$")
    _log_labels(ax, s.theta)
    _time_axis(ax, s)
    ax.set_xlabel("t = k $\\Delta$ (s)")


def draw_error(ax: Axes, s: Curves, lw: float = 1.5) -> None:
    """Fig. 4: ||x(k) - x*|| without and under quantization, log scale."""
    st = _stride(s.K)
    ax.semilogy(s.t[::st], s.error_unquantized[::st], lw=lw, label="without quantization")
    ax.semilogy(s.t[::st], s.error[::st], lw=lw, ls="--", label="under quantization")
    ax.set_xlabel("t = k $\\Delta$ (s)")
    ax.set_ylabel(r"$\|x(k) - x^*\|$")
    _log_labels(ax, np.concatenate([s.error, s.error_unquantized]))
    _time_axis(ax, s)
    ax.legend()


def _fig1(s: Curves, style: Style) -> Figure:
    fig, (top, bottom) = _figure(2, _size(style))
    draw_x(top, s, _lw(style))
    _legend(fig, top, s.cfg.n + 2)
    draw_theta(bottom, s, _lw(style))
    if style.titles:
        fig.suptitle("Fig. 1: time responses of x(k) (top) and $\\theta$(k) (bottom)", wrap=True)
    return fig


def _runs(k: np.ndarray) -> np.ndarray:
    """Where a new stretch of consecutive rounds starts in the sorted rounds k."""
    return np.flatnonzero(np.diff(k) != 1) + 1


def _steps(ax: Axes, t: np.ndarray, v: np.ndarray, breaks: np.ndarray, Delta: float,
           lo: np.ndarray | None = None, **kw: Any) -> None:
    """A step plot of integers: v held over each delivered round [t, t + Delta) (bold, a dot
    on each, so that an isolated round shows too), the risers between rounds faint (dense
    rounds would make them a solid block, hiding which integers occur), broken where rounds
    were not delivered (nothing travelled then); with lo, the band between lo and v.
    Rasterized in a PDF or SVG (at VECTOR_DPI; axes and text stay vectors): thousands of
    steps as paths would more than double the paper's fig3.pdf (596 KB, against 266 KB)."""
    kw["rasterized"] = True
    tt = np.insert(np.column_stack([t, t + Delta]).ravel(), 2 * breaks, np.nan)
    flat = np.column_stack([t, t + Delta, np.full(len(t), np.nan)]).ravel()

    def holding(a: np.ndarray) -> np.ndarray:
        return np.insert(np.repeat(a.astype(float), 2), 2 * breaks, np.nan)

    def levels(a: np.ndarray) -> np.ndarray:
        return np.column_stack([a, a, np.full(len(a), np.nan)]).ravel()
    for a in (v,) if lo is None else (v, lo):
        line, = ax.plot(tt, holding(a), lw=0.5, alpha=0.35, **kw)
        kw["color"] = line.get_color()
        ax.plot(flat, levels(a), lw=1.2, solid_capstyle="butt", **kw)
        ax.plot(t, a, ".", ms=2.5, **kw)
    if lo is not None:
        ax.fill_between(tt, holding(lo), holding(v), color=kw["color"], alpha=0.2, lw=0)


def _integer_axis(ax: Axes, height_in: float | None = None) -> None:
    """Integer ticks only: every integer when there are a few levels and their labels fit
    the panel's height (8 pt labels need ~10.4 pt each), else a labelled integer step
    with an unlabelled tick at every level."""
    from matplotlib.ticker import MaxNLocator, MultipleLocator

    lo, hi = ax.get_ylim()
    a, b = int(np.ceil(lo)), int(np.floor(hi))
    fit = 7 if height_in is None else max(2, int(height_in * 72 / (LABEL_PT * 1.3)))
    if b - a <= 12:
        ax.set_ylim(a - 0.5, b + 0.5)
    if b - a + 1 <= fit and b - a <= 6:
        ax.set_yticks(range(a, b + 1))
    else:
        ax.yaxis.set_major_locator(MaxNLocator(nbins=max(1, fit - 1), integer=True,
                                               min_n_ticks=2))
        if b - a <= 12:
            ax.yaxis.set_minor_locator(MultipleLocator(1))
    ax.tick_params(axis="y", labelsize=LABEL_PT)


LABEL_PT = 8  # Fig. 3's tick labels, at every size


def _q_y(s: Series, k: np.ndarray) -> np.ndarray:
    """The integers for y on rounds k, (len(k), N, N - 1 or N): each player's Q_ij for
    j != i, and in the separate reading its Q_ii too."""
    n = s.cfg.n
    y = s.Q[k][:, ~np.eye(n, dtype=bool)].reshape(len(k), n, n - 1)
    return y if s.Q_self is None else np.concatenate([y, s.Q_self[k][:, :, None]], axis=2)


def _fig3(s: Series, style: Style) -> Figure:
    """The integers that travelled, for x (Q_i) and for y (Q_ij; and Q_ii in the separate
    reading), on the delivered rounds only (under DoS nothing travels), each held over its
    round. Up to SMALL_MULTIPLES players: one row per player (its colour in Fig. 1), Q_i on
    the left, the range of its Q_ij over j on the right; more: per round, the range of the
    integers over all players.
    """
    k = np.flatnonzero(s.delivered)
    t, n = k * s.Delta, s.cfg.n
    breaks = _runs(k)
    colours = _colours(n)
    if n > SMALL_MULTIPLES:
        fig, (top, bottom) = _figure(2, _size(style))
        for ax, q, what in ((top, np.diagonal(s.Q[k], axis1=1, axis2=2), "x"),
                            (bottom, _q_y(s, k).reshape(len(k), -1), "y")):
            if len(k):
                _steps(ax, t, q.max(axis=1), breaks, s.Delta, lo=q.min(axis=1), color="C0")
            ax.set_ylabel(f"Q for {what}")
            _integer_axis(ax)
            _time_axis(ax, s)
        top.set_title(f"per round, from the smallest to the largest over the {n} players",
                      fontsize="medium")
        bottom.set_xlabel("t = k $\\Delta$ (s)")
    else:
        w, h = _size(style)
        # a row per player: 1.1 in each at 10 pt, 0.55 in at a paper's 8 pt
        size = (w, max(h, (1.1 if style.size is None else 0.55) * n + 1.0))
        fig = Figure(figsize=size, dpi=DPI, layout="constrained")
        axes = fig.subplots(n, 2, sharex=True, sharey="col", squeeze=False)
        q_y = _q_y(s, k)
        for i in range(n):
            left, right = axes[i]
            if len(k):
                _steps(left, t, s.Q[k, i, i], breaks, s.Delta, color=colours[i])
                y = q_y[:, i]
                _steps(right, t, y.max(axis=1), breaks, s.Delta, lo=y.min(axis=1),
                       color=colours[i])
            left.set_ylabel(f"$Q_{{{i + 1}}}$", rotation=0, ha="right", va="center")
            right.set_ylabel(f"$Q_{{{i + 1}j}}$", rotation=0, ha="left", va="center")
            right.yaxis.set_label_position("right")
            right.yaxis.tick_right()
        # a panel's height: the figure's less its titles and time axis (~1 in), per row
        panel_in = (size[1] - 1.0) / n
        for ax in axes.ravel():
            _integer_axis(ax, panel_in)
            _time_axis(ax, s)
            ax.grid(axis="y", lw=0.3, color="0.85")
        axes[0, 0].set_title("for x: $Q_i$", fontsize="medium")
        # at a paper's size the shorter words fit above a half-width panel
        over = "j (j = i too)" if s.Q_self is not None else "j $\\neq$ i"
        axes[0, 1].set_title(f"for y: $Q_{{ij}}$, from the smallest to the largest over {over}"
                             if style.size is None else f"for y: $Q_{{ij}}$ over {over}",
                             fontsize="medium")
        for ax in axes[-1]:
            ax.set_xlabel("t = k $\\Delta$ (s)")
    if style.titles:
        fig.suptitle("Fig. 3: the values of $Q_R(\\cdot)$ for x and y (delivered rounds)",
                     wrap=True)
    return fig


def _fig4(s: Curves, style: Style) -> Figure:
    fig = Figure(figsize=_size(style), dpi=DPI, layout="constrained")
    draw_error(fig.add_subplot(), s, _lw(style, 1.5))
    if style.titles:
        fig.suptitle("Fig. 4: dynamics of $\\|x(k) - x^*\\|$ without and under quantization",
                     wrap=True)
    return fig


def _numbers(trace: Trace, s: Series) -> dict[str, Any]:
    q_x = np.abs(np.diagonal(s.Q[s.delivered], axis1=1, axis2=2))
    q_y = np.abs(_q_y(s, np.flatnonzero(s.delivered)))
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


def _markdown(trace: Trace, s: Series, v: dict[str, Any], ext: str = "png") -> str:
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
    fig3_how = ("one row per player: Q_i for x on the left, the range of Q_ij over j for y on "
                "the right"
                if cfg.n <= SMALL_MULTIPLES else
                f"per round, from the smallest to the largest over the {cfg.n} players")
    return f"""# qnash report: {trace.path.name}

Quantized distributed NE seeking under DoS (Feng, Ye, Xie, Xu), as recorded by the emulation.

| | |
|---|---|
{table_md}

## Fig. 1: time responses of x(k) (top) and θ(k) (bottom)

Grey bands: rounds the DoS schedule jammed{late}.

![Fig. 1](fig1.{ext})

## Fig. 3: the values of Q_R(·) for x and y

The integers that travelled, in delivered rounds ({fig3_how}).

![Fig. 3](fig3.{ext})

## Fig. 4: ‖x(k) − x*‖ without and under quantization

The unquantized curve re-runs the same config with the same deliveries, exact values on
the wire. Data: [fig4.csv](fig4.csv).

![Fig. 4](fig4.{ext})
"""
