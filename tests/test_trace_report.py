"""`qnash report`: the paper's figures and report.md for real recordings."""

import struct

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from qnash import wire
from qnash.config import load, parse
from qnash.players.unquantized import unquantized
from qnash.simulator.simrecord import record
from qnash.simulator.simulate import simulate
from qnash.traces.report import Series, Style, _fig1, _fig3, _numbers, report, states_of
from qnash.traces.trace import Trace
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.trace_recordings import recording

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def paper(tmp_path_factory):
    return recording("paper", tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def nodos(tmp_path_factory):
    return recording("nodos", tmp_path_factory.getbasetemp())


def png_size(path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == PNG and data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def fig4(path) -> np.ndarray:
    d = np.loadtxt(path, delimiter=",", skiprows=1)
    assert path.read_text().splitlines()[0] == "k,t_s,quantized,unquantized"
    return d


@pytest.mark.slow
def test_report_writes_the_figures_and_report_md(paper, tmp_path):
    path, res = paper
    out = tmp_path / "report"
    r = cli_json("report", path, "--out", out)
    for name, size in (("fig1", (800, 600)), ("fig3", (800, 650)), ("fig4", (800, 600))):
        png = out / f"{name}.png"
        assert png.stat().st_size > 10_000  # a drawn figure, not an empty canvas
        assert png_size(png) == size  # fig3: a row per player, 1.1 in each
        assert r["files"][name] == str(png)
    md = (out / "report.md").read_text()
    for needle in ("![Fig. 1](fig1.png)", "![Fig. 3](fig3.png)", "![Fig. 4](fig4.png)",
                   f"| rounds held / run | {res['rounds']} / {res['rounds']} |",
                   "| DoS | random (seed 2023) |", "| bits per round | 475 |"):
        assert needle in md, needle
    assert r["rounds"] == res["rounds"] and r["x_final"] == res["x_final"]
    assert r["error_final"] == res["error_final"] and r["theta_final"] == res["theta_final"]
    assert r["decisions"] == res["decisions"]
    d = fig4(out / "fig4.csv")
    assert len(d) == res["rounds"] + 1 and d[-1, 2] == res["error_final"]
    # under DoS both hold: the curves are flat over every jammed stretch
    assert np.all(np.diff(d[:, 2]) <= 0) and np.all(np.diff(d[:, 3]) <= 0)


@pytest.mark.slow
def test_fig4_shows_both_curves_decreasing_for_paper_nodos(nodos, tmp_path):
    path, res = nodos
    cli_json("report", path, "--out", tmp_path)
    d = fig4(tmp_path / "fig4.csv")
    k, quantized, unquantized_ = d[:, 0], d[:, 2], d[:, 3]
    assert list(k) == list(range(res["rounds"] + 1))
    assert np.all(np.diff(quantized) < 0) and np.all(np.diff(unquantized_) < 0)
    assert quantized[-1] < quantized[0] / 10 and unquantized_[-1] < unquantized_[0] / 10
    # the paper: the convergence speeds are very close, quantization-free slightly faster
    assert unquantized_[-1] <= quantized[-1] < 2 * unquantized_[-1]


@pytest.mark.slow
def test_report_into_a_file_is_refused(paper, tmp_path):
    f = tmp_path / "file"
    f.write_text("")
    p = run_cli("report", paper[0], "--out", f)
    assert p.returncode == 2
    assert p.stderr.strip() == f"qnash report: --out {f}: exists and is not a directory"


def test_unquantized_reference_converges_and_holds_under_dos():
    cfg = load(CONFIGS / "paper-nodos.toml")
    delivered = np.ones(3000, dtype=bool)
    delivered[1000:1500] = False
    xs = unquantized(cfg.game, cfg.graph, cfg.algo, delivered)
    assert xs.shape == (3001, 5) and np.array_equal(xs[0], cfg.game.x0)
    assert np.array_equal(xs[1000], xs[1500])  # DoS: u = 0, sigma = 0, everything holds
    e = np.linalg.norm(xs - cfg.game.x_star, axis=1)
    assert np.all(np.diff(e[:1000]) < 0) and e[-1] < 0.1
    # with R = 2^18 - 1 the quantized run tracks it closely
    q = simulate(cfg, 3000, jammed=~delivered)
    assert abs(q["error_final"] - e[-1]) < 0.05


# -- the figures, on simulated recordings (simulate --out records what a lockstep run does)

@pytest.fixture(scope="module")
def simulated(tmp_path_factory):
    """paper.toml's first 600 rounds (delivered and jammed stretches) and a 20-player game."""
    d = tmp_path_factory.mktemp("figs")
    cfg = load(CONFIGS / "paper.toml")
    record(cfg, 600, d / "paper.mcap")
    n = 20
    many = parse(f"""
[game]
kind = "hvac"
rho = {[1.0] * n}
xd = {[5.0 * (i + 1) for i in range(n)]}
p0 = 0.1
x0 = {[0.0] * n}
[graph]
kind = "ring"
[dos]
kind = "periodic"
period_s = 2.0
on_s = 0.5
horizon_s = 10.0
[algorithm]
h = 0.3
delta = 0.001
gamma1 = 0.9995
theta0 = 1.0
R = 262143
[run]
Delta = 0.01
rounds = 400
""", "20 players")
    record(many, 400, d / "many.mcap")
    return d / "paper.mcap", d / "many.mcap"


def _integer_ticks(fig) -> None:
    for ax in fig.axes:
        ticks = ax.get_yticks()
        lo, hi = ax.get_ylim()
        shown = [v for v in ticks if lo <= v <= hi]
        assert len(shown) >= 2 and all(float(v).is_integer() for v in shown), shown


def test_fig3_is_a_step_plot_per_player_with_integer_ticks(simulated):
    s = Series(Trace(simulated[0]))
    fig = _fig3(s, Style())
    assert len(fig.axes) == 2 * 5  # Q_i and Q_ij for each player
    _integer_ticks(fig)
    left = fig.axes[0]  # player 1's Q_1: a line held over each delivered round
    k = np.flatnonzero(s.delivered)
    xs = np.concatenate([ln.get_xdata() for ln in left.get_lines()])
    assert np.isnan(xs).any()  # broken where nothing was delivered
    ys = np.concatenate([ln.get_ydata() for ln in left.get_lines()])
    assert set(ys[~np.isnan(ys)].astype(int)) == set(s.Q[k, 0, 0].tolist())
    assert [t.get_text() for t in fig.texts] == [
        "Fig. 3: the values of $Q_R(\\cdot)$ for x and y (delivered rounds)"]
    assert not _fig3(s, Style(titles=False)).texts


def test_fig3_draws_q_ii_in_the_separate_reading(tmp_path):
    """self_estimate = "separate": a player's message has Q_ii (for y_ii) last; its y panel
    spans Q_ij over every j, i included (Q_ii leaves the j != i range in about a third of
    the delivered rounds here), and the report's Q_y_range covers it."""
    cfg = load(CONFIGS / "paper-reconstructed.toml")
    res = record(cfg, 600, tmp_path / "sep.mcap")
    trace = Trace(tmp_path / "sep.mcap")
    s = Series(trace)
    k = np.flatnonzero(s.delivered)
    assert s.Q_self is not None and s.Q_self.shape == (600, 5)
    fig = _fig3(s, Style())
    for i in range(5):
        right = fig.axes[2 * i + 1]
        hi, lo = (ln.get_ydata() for ln in right.get_lines() if ln.get_marker() == ".")
        y = np.column_stack([np.delete(s.Q[k, i], i, axis=1), s.Q_self[k, i]])
        assert np.array_equal(hi, y.max(axis=1)) and np.array_equal(lo, y.min(axis=1))
    assert "(j = i too)" in fig.axes[1].get_title()
    top = max(abs(v) for v in res["q_y_range"])
    assert _numbers(trace, s)["Q_y_range"] == [-top, top]


def test_twenty_players_get_distinct_colours_and_a_legend(simulated):
    s = Series(Trace(simulated[1]))
    fig = _fig1(s, Style())
    (legend,) = fig.legends
    labels = [t.get_text() for t in legend.get_texts()]
    assert labels[0] == "DoS" and labels[-1] == "$x_i^*$"
    assert labels[1:-1] == [f"$x_{{{i}}}$" for i in range(1, 21)]  # x_10, not x_1 0
    colours = [tuple(h.get_color()) for h in legend.legend_handles[1:-1]]
    assert len(set(colours)) == 20
    fig3 = _fig3(s, Style())
    assert len(fig3.axes) == 2  # the range over the players, for x and for y
    _integer_ticks(fig3)


def test_report_format_dpi_and_no_title_at_the_command_line(simulated, tmp_path):
    out = tmp_path / "svg"
    r = cli_json("report", simulated[0], "--out", out, "--format", "svg", "--dpi", 50,
                 "--no-title")
    for name in ("fig1", "fig3", "fig4"):
        f = out / f"{name}.svg"
        assert r["files"][name] == str(f) and f.read_bytes()[:5] == b"<?xml"
    md = (out / "report.md").read_text()
    assert "![Fig. 3](fig3.svg)" in md and not list(out.glob("*.png"))
    svg = (out / "fig1.svg").read_text()  # text stays text: no title, the axis labels
    assert "Fig. 1" not in svg and "(s)" in svg
    p = run_cli("report", simulated[0], "--out", tmp_path / "e", "--format", "jpg")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == "qnash report: --format 'jpg': one of png, pdf, svg"


def test_a_report_is_not_written_over_without_force(simulated, tmp_path):
    """An earlier report in --out DIR: refused in one line (it was written over silently);
    --force writes over it; a folder that did not exist is said to be created."""
    out = tmp_path / "new" / "figs"
    first = run_cli("report", simulated[0], "--out", out)
    assert first.returncode == 0, first.stderr
    assert f"qnash report: created the folder {out}" in first.stderr.splitlines()
    md = (out / "report.md").read_bytes()
    (out / "report.md").write_text("my notes")
    again = run_cli("report", simulated[0], "--out", out, "--format", "pdf")
    assert again.returncode == 2 and again.stdout == "", again.stderr
    assert again.stderr.strip() == (f"qnash report: --out {out} holds a report already "
                                    "(fig4.csv): give --force to write over it, or another folder")
    assert (out / "report.md").read_text() == "my notes" and not list(out.glob("*.pdf"))
    forced = run_cli("report", simulated[0], "--out", out, "--force")
    assert forced.returncode == 0 and "created" not in forced.stderr, forced.stderr
    assert (out / "report.md").read_bytes() == md
    empty = tmp_path / "empty"
    empty.mkdir()  # a folder of one's own that holds no report: taken as it is
    assert run_cli("report", simulated[0], "--out", empty).returncode == 0


@pytest.mark.slow
def test_report_pdf_png_dpi_and_the_same_files_again(simulated, tmp_path):
    trace = Trace(simulated[0])
    report(trace, tmp_path / "pdf", Style("pdf"))
    assert (tmp_path / "pdf" / "fig3.pdf").read_bytes()[:4] == b"%PDF"
    report(trace, tmp_path / "pdf2", Style("pdf"))
    for name in ("fig1", "fig3", "fig4"):  # no dates inside: a pure function of the file
        assert ((tmp_path / "pdf" / f"{name}.pdf").read_bytes()
                == (tmp_path / "pdf2" / f"{name}.pdf").read_bytes())
    report(trace, tmp_path / "png", Style("png", dpi=50))
    assert png_size(tmp_path / "png" / "fig1.png") == (400, 300)
    assert "Fig. 1" in (tmp_path / "png" / "report.md").read_text()


# -- the states read whole (one pattern over a channel, numpy's parse) = one by one

@given(st.lists(st.tuples(st.integers(1, 50), st.integers(0, 2**40),
                          st.floats(allow_nan=True, allow_infinity=True),
                          st.floats(allow_nan=True, allow_infinity=True),
                          st.one_of(st.none(), st.floats(1e-9, 1e3))), max_size=20))
@example([(1, 0, 5e-324, -0.0, 1e-3), (2, 7, float("nan"), float("inf"), None)])
def test_states_read_whole_are_each_record_as_json_reads_it(records):
    datas = [wire.state_json(i, k, x, theta, *[3] * 9, Delta=Delta)
             for i, k, x, theta, Delta in records]
    got = states_of(datas)
    assert got is not None
    want = [[st_["id"], st_["k"], st_["x"], st_["theta"]]
            for st_ in map(wire.decode_state_record, datas)]
    want_a = np.array(want, dtype=np.float64).reshape(-1, 4).T
    for g, w in zip(got, want_a):  # bit for bit, NaN included
        assert g.tobytes() == w.tobytes()


@pytest.mark.parametrize("bad", [b'{"id": 1, "k": 2, "x": oops, "theta": 1.0, "successes": 0}',
                                 b'{"id": 1, "k": 2, "theta": 1.0, "x": 1.0, "successes": 0}',
                                 b'{"id": 1, "k": -2, "x": 1.0, "theta": 1.0, "successes": 0}',
                                 b'not json'])
def test_a_state_not_of_the_pattern_sends_the_reading_one_by_one(bad):
    good = wire.state_json(1, 0, 1.5, 2.5, *[0] * 9, Delta=None)
    assert states_of([good]) is not None
    assert states_of([good, bad]) is None


def test_a_finished_file_read_whole_gives_what_reading_each_message_gives(simulated):
    whole = Series(Trace(simulated[0]))
    each = Series(Trace(simulated[0]))
    trace = Trace(simulated[0])
    n, rounds = trace.config.n, trace.rounds
    x = np.full((rounds + 1, n), np.nan)
    theta = np.full(rounds + 1, np.nan)
    seen = np.zeros((rounds, n), dtype=bool)
    assert whole._read_whole(trace, x.copy(), theta.copy(), seen.copy())  # the fast path ran
    each.decisions[:], each.Q[:] = -1, 0
    x[0], theta[0] = trace.config.game.x0, trace.config.algo.theta0
    each._read_each(trace, x, theta, seen)
    assert seen.all()
    assert np.array_equal(x, whole.x) and np.array_equal(theta, whole.theta)
    assert np.array_equal(each.decisions, whole.decisions) and np.array_equal(each.Q, whole.Q)


def test_fig4_csv_holds_each_float_as_its_shortest_text_bit_for_bit(simulated, tmp_path):
    """The same bits as the figure's series, each float the shortest text that reads back to
    them (0.03, not 0.029999999999999999)."""
    report(Trace(simulated[0]), tmp_path / "rep")
    text = (tmp_path / "rep" / "fig4.csv").read_text()
    s = Series(Trace(simulated[0]))
    rows = [line.split(",") for line in text.splitlines()[1:]]
    assert [int(r[0]) for r in rows] == list(range(s.K + 1))
    for j, col in enumerate((s.t, s.error, s.error_unquantized), start=1):
        got = np.array([float(r[j]) for r in rows])
        assert got.tobytes() == col.tobytes()
        assert all(r[j] == repr(float(r[j])) for r in rows)
    assert "0.03," in text and "0.029999999999999999" not in text


# -- figures for a paper (--size): a column's width, 8 pt type, colours no one shares

def test_a_column_size_figure_is_3_5_in_wide_with_8_pt_type(simulated, tmp_path):
    import matplotlib
    from matplotlib.text import Text

    from qnash.traces.report import PAPER_RC, _fig4, size_of

    style = Style("png", 100, True, size_of("column"))
    report(Trace(simulated[0]), tmp_path / "col", style)
    assert png_size(tmp_path / "col" / "fig1.png") == (350, 260)
    assert png_size(tmp_path / "col" / "fig4.png") == (350, 260)
    assert png_size(tmp_path / "col" / "fig3.png")[0] == 350
    s = Series(Trace(simulated[0]))
    with matplotlib.rc_context(PAPER_RC):
        for fig in (_fig1(s, style), _fig3(s, style), _fig4(s, style)):
            fig.canvas.draw() if hasattr(fig.canvas, "draw") else None
            texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()]
            assert texts and min(t.get_fontsize() for t in texts) >= 8  # readable in print
            assert max(t.get_fontsize() for t in texts) <= 9
    assert size_of("page") == (7.0, 4.2) and size_of("4x3") == (4.0, 3.0)
    for bad in ("3x", "x2", "huge", "0.5x2", "30x2"):
        with pytest.raises(ValueError, match="column, page, or WxH"):
            size_of(bad)


def test_theta_has_a_colour_no_player_has_and_each_x_star_its_players(simulated):
    from matplotlib.colors import to_rgba

    from qnash.traces.report import _colours

    s = Series(Trace(simulated[0]))
    fig = _fig1(s, Style())
    top, bottom = fig.axes[:2]
    players = [to_rgba(c) for c in _colours(s.cfg.n)]
    (theta,) = [ln for ln in bottom.lines if ln.get_marker() != "|"]  # not the ticks
    assert to_rgba(theta.get_color()) not in players
    stars = [ln for ln in top.lines if ln.get_linestyle() == ":" and len(ln.get_xdata()) == 2]
    assert [to_rgba(ln.get_color()) for ln in stars] == players  # x*_i in player i's colour


def test_fig3_in_a_pdf_is_an_image_inside_vector_axes(paper, tmp_path):
    """Thousands of steps as paths were ~600 KB; rasterized (300 dpi), with the axes, ticks
    and text still vectors."""
    report(Trace(paper[0]), tmp_path / "pdf", Style("pdf"))
    pdf = (tmp_path / "pdf" / "fig3.pdf").read_bytes()
    assert b"/Subtype /Image" in pdf and b"/Font" in pdf
    assert b"/Subtype /Image" not in (tmp_path / "pdf" / "fig1.pdf").read_bytes()


def test_a_bad_size_is_one_line(simulated, tmp_path):
    p = run_cli("report", simulated[0], "--out", tmp_path / "r", "--size", "3x")
    assert p.returncode == 2 and "Traceback" not in p.stderr
    assert p.stderr.strip() == ("qnash report: --size '3x': column, page, or WxH in inches, "
                                "each 1 to 20 (e.g. 3.5x2.6)")
    assert not (tmp_path / "r").exists()


def test_every_figure_shares_one_time_axis_to_the_runs_end(simulated):
    """Fig. 3 draws only delivered rounds: its axis still runs, as Fig. 1's and Fig. 4's,
    from 0 to K Delta (the run's last round is jammed here)."""
    from qnash.traces.report import _fig4

    s = Series(Trace(simulated[0]))
    assert not s.delivered[-1]
    end = s.K * s.Delta
    for fig in (_fig1(s, Style()), _fig3(s, Style()), _fig4(s, Style())):
        for ax in fig.axes:
            assert ax.get_xlim() == (0.0, end)


def test_a_log_axis_over_a_decade_or_so_has_enough_labels():
    """θ of the paper's whole run spans 1 to ~0.06: more than its two powers of ten
    labelled (the figures draw a Run as they draw a recording's Series)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    import qnash

    run = qnash.simulate(CONFIGS / "paper.toml")
    assert 0.01 < run.theta[-1] < 0.1
    fig = _fig1(run, Style())
    FigureCanvasAgg(fig).draw()
    theta_ax = fig.axes[1]
    lo, hi = theta_ax.get_ylim()
    labels = [t for t in [*theta_ax.get_yticklabels(), *theta_ax.get_yticklabels(minor=True)]
              if t.get_text() and lo <= t.get_position()[1] <= hi]
    assert len(labels) >= 4, [t.get_text() for t in labels]


def test_each_stretch_of_delivered_rounds_has_a_tick_whatever_the_resolution(simulated):
    """A marker (points, not data units) at the top edge for every delivered stretch, in
    Fig. 1 and Fig. 4 alike."""
    s = Series(Trace(simulated[0]))
    ok = np.concatenate([[0], s.delivered.astype(np.int8), [0]])
    first = np.flatnonzero(np.diff(ok) == 1) * s.Delta
    top = _fig1(s, Style()).axes[0]
    (ticks,) = [ln for ln in top.lines if ln.get_marker() == "|"]
    assert ticks.get_xdata().tolist() == first.tolist() and len(first) > 1
    assert ticks.get_label() == "_delivered"  # the figure's legend keeps its entries


@pytest.fixture(scope="module")
def paper_whole(tmp_path_factory):
    """paper.toml's 150,000 rounds, simulated: its integers for y reach +-3 (Fig. 3)."""
    out = tmp_path_factory.mktemp("whole") / "paper.mcap"
    record(load(CONFIGS / "paper.toml"), 150000, out)
    return out


@pytest.mark.parametrize("size", [None, "column", "page"])
def test_fig3s_tick_labels_never_overlap(paper_whole, size):
    """A reviewer's look at Fig. 3 at each size: within every panel, no two tick labels
    overlap (seven levels -3..3 in a 0.6 in panel did at --size page)."""
    import matplotlib

    from qnash.traces.report import PAPER_RC, size_of

    style = Style("png", 100, True, None if size is None else size_of(size))
    s = Series(Trace(paper_whole))
    with matplotlib.rc_context(PAPER_RC if size else None):
        from matplotlib.backends.backend_agg import FigureCanvasAgg

        canvas = FigureCanvasAgg(_fig3(s, style))
        canvas.draw()
        fig, r = canvas.figure, canvas.get_renderer()
        for ax in fig.axes:
            labels = [t for t in ax.get_yticklabels() + ax.get_yticklabels(which="minor")
                      if t.get_visible() and t.get_text().strip()]
            ylo, yhi = ax.get_ylim()
            labels = [t for t in labels if ylo <= t.get_position()[1] <= yhi]
            assert len(labels) >= 2, [t.get_text() for t in labels]
            boxes = sorted((t.get_window_extent(r) for t in labels), key=lambda b: b.y0)
            for below, above in zip(boxes, boxes[1:]):
                assert below.y1 <= above.y0, (size, [t.get_text() for t in labels])


@pytest.mark.parametrize("size", ["column", "page"])
def test_at_a_papers_size_every_text_is_inside_the_figure_and_apart(paper_whole, size):
    """Titles, labels and legends at a column's (and a page's) width: inside the figure
    (a title longer than the figure wraps), and no two of them on top of each other."""
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.text import Text

    from qnash.traces.report import PAPER_RC, _fig4, size_of

    style = Style("png", 100, True, size_of(size))
    s = Series(Trace(paper_whole))
    with matplotlib.rc_context(PAPER_RC):
        for make in (_fig1, _fig3, _fig4):
            canvas = FigureCanvasAgg(make(s, style))
            canvas.draw()
            fig, r = canvas.figure, canvas.get_renderer()
            whole = fig.bbox
            unseen = set()  # tick labels past an axis's limits: made, never drawn
            for ax in fig.axes:
                for axis in (ax.xaxis, ax.yaxis):
                    lo, hi = sorted(axis.get_view_interval())
                    for tick in axis.get_major_ticks() + axis.get_minor_ticks():
                        if not lo - 1e-9 <= tick.get_loc() <= hi + 1e-9:
                            unseen |= {id(tick.label1), id(tick.label2)}
            texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text().strip()
                     and id(t) not in unseen and t.get_window_extent(r).width > 0]
            for t in texts:
                b = t.get_window_extent(r)
                assert (b.x0 >= whole.x0 - 1 and b.x1 <= whole.x1 + 1 and b.y0 >= whole.y0 - 1
                        and b.y1 <= whole.y1 + 1), (make.__name__, t.get_text(), b, whole)
            titles = [fig._suptitle] + [ax.title for ax in fig.axes]  # type: ignore[attr-defined]
            boxes = [(t.get_text(), t.get_window_extent(r)) for t in titles
                     if t is not None and t.get_text().strip()]
            for i, (a, ba) in enumerate(boxes):
                for b, bb in boxes[i + 1:]:
                    assert not ba.overlaps(bb), (make.__name__, a, b)
