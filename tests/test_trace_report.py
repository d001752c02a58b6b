"""`qnash report`: the paper's figures and report.md for real recordings."""

import struct

import numpy as np
import pytest

from qnash.config import load
from qnash.coordinator.simulate import simulate
from qnash.players.unquantized import unquantized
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
    for name in ("fig1", "fig3", "fig4"):
        png = out / f"{name}.png"
        assert png.stat().st_size > 10_000  # a drawn figure, not an empty canvas
        assert png_size(png) == (800, 600)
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
