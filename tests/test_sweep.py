"""qnash sweep: grids of overrides, each point a simulate, one row per run.

The grid syntax and the points are checked on the library (simulator/sweep.py); the rows
through the command as a person runs it (real processes: the CLI, its pool of workers, a
real Dask LocalCluster, Ctrl-C from a terminal), each against `simulate` of the same point
computed here, bit for bit.
"""

from __future__ import annotations

import csv
import itertools
import json
import os
import signal
import struct
import subprocess
import sys
import time
from decimal import Decimal
from pathlib import Path

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from qnash.config import load, parse
from qnash.errors import ConfigError
from qnash.jammer.dos import stats
from qnash.simulator import sweep as sw
from qnash.simulator.simulate import simulate
from tests.conftest import CONFIGS, ROOT, one_line_exit_2, run_cli
from tests.test_terminal import ctrl_c_at_terminal

NODOS = CONFIGS / "paper-nodos.toml"
PAPER = CONFIGS / "paper.toml"
TIMINGS = {"wall_s", "rounds_per_s"}


# -- helpers --------------------------------------------------------------------------------

def typed(text: str):
    """A CSV cell back as the value it was: empty None, True/False, a number, JSON (lists,
    dicts), inf/nan, else the string."""
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    try:
        return json.loads(text)
    except ValueError:
        pass
    try:
        return float(text)  # inf, -inf, nan (not JSON)
    except ValueError:
        return text


def bits(v):
    """v with every float as its IEEE-754 bytes: == on the result is bit for bit (and an
    int is not a float)."""
    if isinstance(v, bool) or v is None or isinstance(v, (int, str)):
        return (type(v).__name__, v)
    if isinstance(v, float):
        return ("float", struct.pack("<d", v))
    if isinstance(v, (list, tuple)):
        return [bits(x) for x in v]
    if isinstance(v, dict):
        return {str(k): bits(x) for k, x in v.items()}
    raise TypeError(f"{type(v).__name__}: {v!r}")


def read_csv(path: Path) -> tuple[list[str], list[dict[str, str]]]:
    """(header, rows); every row whole: as many cells as the header, no more."""
    with open(path, newline="") as f:
        r = csv.DictReader(f)
        rows = list(r)
        header = list(r.fieldnames or [])
    for row in rows:
        assert None not in row, f"a row longer than the header: {row}"
        assert None not in row.values(), f"a row shorter than the header: {row}"
    return header, rows


def by_point(rows: list[dict]) -> list[dict]:
    return sorted(rows, key=lambda r: int(r["point"]))


def sweep_cli(*args, timeout=600) -> subprocess.CompletedProcess:
    p = run_cli("sweep", *args, timeout=timeout)
    assert "Traceback" not in p.stderr, p.stderr
    return p


def err_lines(stderr: str) -> list[str]:
    """What stderr says, line by line (not blank ones: a progress bar that was never drawn
    leaves an empty line when stderr is no terminal, as simulate's does)."""
    return [ln for ln in stderr.splitlines() if ln.strip()]


def expected(config: Path, row: dict[str, str], keys: list[str], rounds: int | None) -> dict:
    """The point of row run on its own: simulate(parse(text, where, sets)), sets being the
    row's swept values (and its seed) typed as --set would take them."""
    sets = [f"{k}={row[k]}" for k in keys]
    if row["seed"] != "":
        sets.append(f"dos.seed={row['seed']}")
    cfg = parse(config.read_text(), str(config), sets)
    k = rounds or cfg.rounds
    res = simulate(cfg, k)
    s = stats(cfg.schedule, k * cfg.Delta, cfg.Delta)
    res.update(jammed_rounds=int(cfg.jammed(k).sum()), transitions=s.transitions,
               resilience=s.resilience, within_bound=s.within_bound)
    return res


def assert_rows_are_simulate(config: Path, rows: list[dict[str, str]], keys: list[str],
                             rounds: int | None) -> None:
    for row in rows:
        assert row["error"] == "" and row["diverged"] == "", row
        want = expected(config, row, keys, rounds)
        assert set(want) - TIMINGS - {"seed"} - set(sw.SCHEDULE) == set(sw.SUMMARY)
        for k in (*sw.SUMMARY, *sw.SCHEDULE):
            assert bits(typed(row[k])) == bits(want[k]), (row["point"], k, row[k], want[k])


def session(sid: int) -> list[int]:
    """The live (not zombie) processes of session sid, from /proc."""
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(f[3]) == sid and f[0] != "Z":
            out.append(int(d.name))
    return out


def data_rows(path: Path) -> int:
    try:
        with open(path, newline="") as f:
            return max(sum(1 for _ in csv.reader(f)) - 1, 0)
    except FileNotFoundError:
        return 0


def wait_until(cond, timeout: float, what: str):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if v := cond():
            return v
        time.sleep(0.05)
    raise AssertionError(f"no {what} within {timeout} s")


# -- parse_grid -----------------------------------------------------------------------------

@pytest.mark.parametrize("given, key, values", [
    ("algorithm.h=0.2,0.44", "algorithm.h", (0.2, 0.44)),
    ("algorithm.R=1, 3 ,262143", "algorithm.R", (1, 3, 262143)),
    (" algorithm.R =7", "algorithm.R", (7,)),
    ("dos.kind=periodic,random,none", "dos.kind", ("periodic", "random", "none")),
    ('algorithm.quantizer="half",uniform', "algorithm.quantizer", ("half", "uniform")),
    ('dos.kind="a,b",c', "dos.kind", ("a,b", "c")),  # a comma inside quotes is the value's
    ('game.module="a:b:c"', "game.module", ("a:b:c",)),  # so are colons: not a range
    ("game.module='x:y:z','p'", "game.module", ("x:y:z", "p")),
    ('game.params={a="1:2:3"}', "game.params", ({"a": "1:2:3"},)),
    ("dos.intervals=[[0,5],[7,9]]", "dos.intervals", ([[0, 5], [7, 9]],)),
    ("dos.intervals=[[0,5],[7,9]],[[1, 2]]", "dos.intervals", ([[0, 5], [7, 9]], [[1, 2]])),
    ("game.x0=[0,0,0,0,0],[1.5,1,1,1,1]", "game.x0", ([0, 0, 0, 0, 0], [1.5, 1, 1, 1, 1])),
    ("x.flag=true,false", "x.flag", (True, False)),
    ("run.Delta=1e-2,0.02", "run.Delta", (0.01, 0.02)),
])
def test_grid_lists_are_toml_values(given, key, values):
    g = sw.parse_grid(given)
    assert g.key == key and g.given == given
    assert bits(list(g.values)) == bits(list(values))


@pytest.mark.parametrize("given, values", [
    ("dos.duration_s=1300:1490:10", tuple(range(1300, 1491, 10))),  # STOP included, ints
    ("algorithm.h=0.1:0.5:0.1", (0.1, 0.2, 0.3, 0.4, 0.5)),  # 0.3, not 0.30000000000000004
    ("algorithm.h=0:1:0.1", (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)),
    ("algorithm.h=0.05:0.25:0.05", (0.05, 0.1, 0.15, 0.2, 0.25)),
    ("algorithm.h=1:2:0.25", (1.0, 1.25, 1.5, 1.75, 2.0)),
    ("algorithm.h=0:1:0.3", (0.0, 0.3, 0.6, 0.9)),  # STOP not landed on: not included
    ("algorithm.R=5:1:-2", (5, 3, 1)),
    ("algorithm.R=7:7:1", (7,)),
    ("dos.transitions= 10 : 30 : 10 ", (10, 20, 30)),
    ("algorithm.delta=1e-3:3e-3:1e-3", (0.001, 0.002, 0.003)),
])
def test_grid_ranges_include_stop_and_are_decimal_clean(given, values):
    g = sw.parse_grid(given)
    assert bits(list(g.values)) == bits(list(values))
    assert all(len(repr(v)) <= 8 for v in g.values), g.values  # no 0.30000000000000004


@pytest.mark.parametrize("given", [
    "", "algorithm.h", "=0.1", "algorithm.h=", "algorithm.h= ",
    "algorithm.h=1:2:0", "algorithm.h=2:1:1", "algorithm.h=1:2:-1", "algorithm.h=a:b:c",
    "algorithm.h=1:2:", "algorithm.h=0:inf:1", "algorithm.h=nan:1:1", "algorithm.h=0:1:nan",
    "algorithm.h=0:1:1e-300", "algorithm.h=0:100000:1", "algorithm.h=1,,2", "algorithm.h=1,",
    "algorithm.h=[1,2", "algorithm.h=1 2", "h=1,2", "algorithm.h=1:2", "algorithm.h=\"x",
])
def test_bad_grids_are_one_line(given):
    with pytest.raises(sw.SweepError) as e:
        sw.parse_grid(given)
    assert isinstance(e.value, ConfigError)  # exit code 2 with the CLI's other bad input
    msg = str(e.value)
    assert msg.startswith("--grid ") and "\n" not in msg and len(msg) < 300, msg


GRID_TEXT = st.one_of(
    st.text(max_size=40),  # anything at all
    st.builds(lambda k, v: f"{k}={v}", st.sampled_from(["algorithm.h", "dos.kind", "x", ""]),
              st.text(alphabet='0123456789.,:-+e[]{}"\' =abinf', max_size=30)),
)


@settings(max_examples=500, deadline=None)
@given(text=GRID_TEXT)
@example(text="0=\n0")  # hypothesis found it: the text echoed with its newline, two lines
@example(text="x=1:a\n:3")
def test_any_grid_is_a_grid_or_one_line(text):
    """Whatever follows --grid: its values, or one line saying what is wrong (exit code 2
    at the CLI), never another exception."""
    try:
        g = sw.parse_grid(text)
    except sw.SweepError as e:
        msg = str(e)
        assert msg.startswith("--grid ") and "\n" not in msg, msg
    else:
        assert g.key == text.partition("=")[0].strip() and 1 <= len(g.values) <= 100_000


DECIMAL = st.decimals(min_value=-1000, max_value=1000, places=3)


@settings(max_examples=300, deadline=None)
@given(start=DECIMAL, stop=DECIMAL, step=DECIMAL.filter(lambda d: d != 0))
def test_a_range_is_every_step_from_start_to_stop(start, stop, step):
    """START:STOP:STEP in decimal: START + i STEP for i = 0.. while within STOP (STOP
    included when landed on), each value as short as its decimal; or one line."""
    given = f"algorithm.h={start}:{stop}:{step}"
    n = (stop - start) / step
    if n < 0 or n >= 100_000:
        with pytest.raises(sw.SweepError):
            sw.parse_grid(given)
        return
    values = sw.parse_grid(given).values
    want = [start + i * step for i in range(int(n) + 1)]
    assert [Decimal(repr(v)) for v in values] == want


@settings(max_examples=200, deadline=None)
@given(sizes=st.lists(st.integers(1, 4), min_size=1, max_size=4), i=st.integers(-300, 300))
def test_points_index_as_the_product_lists(sizes, i):
    """Points[i] (made on demand, never the whole product) is itertools.product's i-th."""
    grids = [sw.Grid(f"k{j}", tuple(range(10 * j, 10 * j + n)), "") for j, n in enumerate(sizes)]
    listed = [dict(zip((g.key for g in grids), c))
              for c in itertools.product(*(g.values for g in grids))]
    pts = sw.points(grids)
    assert len(pts) == len(listed) and list(pts) == listed
    if -len(listed) <= i < len(listed):
        assert pts[i] == listed[i]
    else:
        with pytest.raises(IndexError):
            pts[i]


@pytest.mark.slow  # 100,000 TOML values: ~1.5 s
def test_a_long_range_is_fine():
    g = sw.parse_grid("dos.seed=0:99999:1")
    assert len(g.values) == 100_000 and g.values[-1] == 99999


# -- points and tasks -----------------------------------------------------------------------

def test_points_are_the_product():
    a, b = sw.parse_grid("algorithm.h=0.1,0.2,0.3"), sw.parse_grid("algorithm.R=1,2")
    pts = sw.points([a, b])
    assert pts == [{"algorithm.h": h, "algorithm.R": r} for h in (0.1, 0.2, 0.3) for r in (1, 2)]
    assert sw.points([a]) == [{"algorithm.h": h} for h in (0.1, 0.2, 0.3)]


def test_points_zipped_pair_up():
    a, b = sw.parse_grid("algorithm.h=0.1,0.2,0.3"), sw.parse_grid("algorithm.R=1:3:1")
    assert sw.points([a, b], zipped=True) == [{"algorithm.h": 0.1, "algorithm.R": 1},
                                              {"algorithm.h": 0.2, "algorithm.R": 2},
                                              {"algorithm.h": 0.3, "algorithm.R": 3}]


def test_points_zipped_unequal_lengths_refused():
    a, b = sw.parse_grid("algorithm.h=0.1,0.2,0.3"), sw.parse_grid("algorithm.R=1,2")
    with pytest.raises(sw.SweepError) as e:
        sw.points([a, b], zipped=True)
    assert "algorithm.h: 3" in str(e.value) and "algorithm.R: 2" in str(e.value)
    assert "\n" not in str(e.value)
    assert len(sw.points([a, b])) == 6  # the product takes them


def test_points_are_made_as_asked():
    """The product is never listed: two axes of 100000 values each are 10^10 points."""
    big = [sw.parse_grid("algorithm.h=0.01:1000:0.01"), sw.parse_grid("dos.seed=0:99999:1")]
    pts = sw.Points(big, False)
    assert len(pts) == 10**10
    assert pts[0] == {"algorithm.h": 0.01, "dos.seed": 0}
    assert pts[100_001] == {"algorithm.h": 0.02, "dos.seed": 1}
    assert pts[-1] == {"algorithm.h": 1000.0, "dos.seed": 99999}
    a, b = sw.parse_grid("algorithm.h=0.1,0.2,0.3"), sw.parse_grid("algorithm.R=1,2")
    small = sw.points([a, b])
    assert [small[i] for i in range(len(small))] == list(small)


def test_too_many_points_refused_in_one_line():
    big = [sw.parse_grid("algorithm.h=0.01:1000:0.01"), sw.parse_grid("dos.seed=0:99999:1")]
    with pytest.raises(sw.SweepError) as e:
        sw.points(big)
    assert str(e.value) == ("--grid: 10000000000 points (100000 × 100000); a sweep has "
                            f"at most {sw.MAX_RUNS}")
    ok = sw.points([sw.parse_grid("algorithm.h=0.01:1000:0.01")])  # 100000: the bound
    assert len(ok) == sw.MAX_RUNS


@pytest.mark.slow  # a CLI process
def test_too_many_points_or_runs_at_the_cli(tmp_path):
    out = tmp_path / "rows.csv"
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.01:1000:0.01", "--grid",
                  "algorithm.R=1:100000:1", "--out", out, timeout=60)
    one_line_exit_2(p, "10000000000 points", f"at most {sw.MAX_RUNS}")
    assert not out.exists()
    p = sweep_cli(PAPER, "--grid", "dos.duration_s=1:1000:1", "--seeds", 101, "--out", out,
                  timeout=60)
    one_line_exit_2(p, "--seeds 101", f"more than {sw.MAX_RUNS} runs")
    assert not out.exists()


def test_points_a_key_twice_refused():
    with pytest.raises(sw.SweepError):
        sw.points([sw.parse_grid("algorithm.h=0.1"), sw.parse_grid("algorithm.h=0.2")])


def test_seeds_only_where_the_schedule_is_random():
    paper, nodos = load(PAPER), load(NODOS)
    pts = sw.points([sw.parse_grid("dos.duration_s=1300,1400")])
    ts = sw.tasks(paper.text, str(PAPER), pts, 3, 500, paper)
    assert [(t.index, dict(t.point)["dos.duration_s"], t.seed) for t in ts] == [
        (0, 1300, 0), (1, 1300, 1), (2, 1300, 2), (3, 1400, 0), (4, 1400, 1), (5, 1400, 2)]
    assert all(t.rounds == 500 and t.text == paper.text and t.where == str(PAPER) for t in ts)
    # no --seeds: one run a point, the config's own seed
    assert [t.seed for t in sw.tasks(paper.text, str(PAPER), pts, None, None, paper)] == [None] * 2
    # no DoS: --seeds means nothing
    pts = sw.points([sw.parse_grid("algorithm.h=0.2,0.44")])
    assert [t.seed for t in sw.tasks(nodos.text, str(NODOS), pts, 3, None, nodos)] == [None] * 2
    # the point's own dos.kind decides, after its overrides
    pts = sw.points([sw.parse_grid("dos.kind=none,random,periodic")])
    assert [(dict(t.point)["dos.kind"], t.seed)
            for t in sw.tasks(nodos.text, str(NODOS), pts, 2, None, nodos)] == [
        ("none", None), ("random", 0), ("random", 1), ("periodic", None)]
    assert [(dict(t.point)["dos.kind"], t.seed)
            for t in sw.tasks(paper.text, str(PAPER), pts, 2, None, paper)] == [
        ("none", None), ("random", 0), ("random", 1), ("periodic", None)]


# -- a row in this process ------------------------------------------------------------------

def test_a_row_is_that_points_simulate():
    cfg = load(PAPER)
    t = sw.tasks(cfg.text, str(PAPER), [{"dos.duration_s": 1400, "algorithm.R": 1}], 2, 3000,
                 cfg)[1]
    row = sw.run(t)
    want = simulate(parse(cfg.text, str(PAPER), ["dos.duration_s=1400", "algorithm.R=1",
                                                 "dos.seed=1"]), 3000)
    assert row["point"] == 1 and row["seed"] == 1
    assert row["dos.duration_s"] == 1400 and row["algorithm.R"] == 1
    for k in sw.SUMMARY:
        assert bits(row[k]) == bits(want[k]), k
    assert not TIMINGS & row.keys()


def test_a_bad_point_is_a_row_with_error():
    cfg = load(NODOS)
    row = sw.run(sw.tasks(cfg.text, str(NODOS), [{"algorithm.R": 0}], None, 100, cfg)[0])
    assert "[algorithm].R" in row["error"] and "\n" not in row["error"]
    assert "error_final" not in row and row["algorithm.R"] == 0


# -- the command: rows == simulate ----------------------------------------------------------

@pytest.mark.slow
def test_rows_are_simulate_without_dos(tmp_path):
    out = tmp_path / "rows.csv"
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.44", "--grid", "algorithm.R=1,262143",
                  "--rounds", 300, "--workers", 2, "--out", out)
    assert p.returncode == 0, p.stderr
    assert err_lines(p.stderr) == [], p.stderr
    header, rows = read_csv(out)
    assert header == sw.columns([sw.parse_grid("algorithm.h=0"), sw.parse_grid("algorithm.R=1")])
    assert sorted(int(r["point"]) for r in rows) == [0, 1, 2, 3]
    assert {(r["algorithm.h"], r["algorithm.R"]) for r in rows} == {
        ("0.2", "1"), ("0.2", "262143"), ("0.44", "1"), ("0.44", "262143")}
    assert all(r["seed"] == "" and r["rounds"] == "300" for r in rows)
    assert_rows_are_simulate(NODOS, rows, ["algorithm.h", "algorithm.R"], 300)


@pytest.mark.slow
def test_rows_are_simulate_with_seeds(tmp_path):
    out = tmp_path / "rows.csv"
    p = sweep_cli(PAPER, "--grid", "dos.duration_s=1300,1465", "--grid", "dos.transitions=50,500",
                  "--seeds", 2, "--rounds", 3000, "--out", out)
    assert p.returncode == 0, p.stderr
    _, rows = read_csv(out)
    assert len(rows) == 8
    assert sorted((r["dos.duration_s"], r["dos.transitions"], r["seed"]) for r in rows) == [
        (d, n, s) for d in ("1300", "1465") for n in ("50", "500") for s in ("0", "1")]
    assert_rows_are_simulate(PAPER, rows, ["dos.duration_s", "dos.transitions"], 3000)
    seeds = {r["seed"]: r["x_final"] for r in rows if r["point"] in ("0", "1")}
    assert seeds["0"] != seeds["1"]  # the seed is the schedule's: it matters


# -- Dask -----------------------------------------------------------------------------------

@pytest.mark.slow
def test_dask_rows_are_the_local_rows(tmp_path):
    pytest.importorskip("distributed")
    from dask.distributed import LocalCluster

    args = [PAPER, "--grid", "dos.duration_s=1300,1400,1465", "--grid",
            "dos.transitions=50,500", "--seeds", 2, "--rounds", 3000]
    # the dashboard on any free port: 8787 may be someone else's
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                      dashboard_address=":0") as cluster:
        address = cluster.scheduler_address
        p = sweep_cli(*args, "--dask", address, "--out", tmp_path / "dask.csv", "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["where"] == address and res["runs"] == res["rows"] == 12
    q = sweep_cli(*args, "--workers", 2, "--out", tmp_path / "local.csv")
    assert q.returncode == 0, q.stderr
    h1, dask_rows = read_csv(tmp_path / "dask.csv")
    h2, local_rows = read_csv(tmp_path / "local.csv")
    assert h1 == h2
    assert by_point(dask_rows) == by_point(local_rows)  # every column, as text: bit for bit
    assert [r["point"] for r in by_point(dask_rows)] == [str(i) for i in range(12)]


@pytest.mark.slow  # a scheduler and a worker as processes
def test_a_scheduler_killed_mid_sweep_is_one_line_and_the_rows_done_stay(tmp_path):
    """SIGKILL to the Dask scheduler once the first row is in: one line naming the scheduler
    and what was kept, exit 1, within seconds (before: a 78-line traceback, and 125 s once);
    the rows file holds the rows done, whole."""
    pytest.importorskip("distributed")
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler",
                                  "--host", "127.0.0.1", "--port", str(port),
                                  "--dashboard-address", ":0"], **quiet)
    worker = None
    out = tmp_path / "rows.csv"
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with socket.socket() as c:
                if c.connect_ex(("127.0.0.1", port)) == 0:
                    break
            time.sleep(0.2)
        worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address,
                                   "--nworkers", "1", "--nthreads", "1"], **quiet)
        sweep = subprocess.Popen([sys.executable, "-m", "qnash", "sweep", NODOS, "--rounds",
                                  "20000", "--grid", "algorithm.h=0.1,0.15,0.2,0.3,0.4,0.44",
                                  "--dask", address, "--out", out], cwd=ROOT, text=True,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        while time.monotonic() < deadline and (
                not out.exists() or len(out.read_text().splitlines()) < 2):
            assert sweep.poll() is None, sweep.communicate()
            time.sleep(0.1)
        scheduler.kill()
        t0 = time.monotonic()
        _, err = sweep.communicate(timeout=60)
        took = time.monotonic() - t0
    finally:
        for p in (scheduler, worker):
            if p is not None:
                p.kill()
                p.wait()
    assert sweep.returncode == 1 and "Traceback" not in err, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"qnash sweep: --dask {address}: the scheduler was lost mid-sweep"), err
    assert took < 20, f"{took:.0f} s after the scheduler went"
    header, rows = read_csv(out)
    assert 1 <= len(rows) < 6 and all(r["error_final"] for r in rows)


@pytest.mark.slow  # the client tries for its 10 s timeout
def test_dask_nobody_there(tmp_path):
    out = tmp_path / "rows.csv"
    t0 = time.monotonic()
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.44", "--rounds", 100,
                  "--dask", "tcp://127.0.0.1:1", "--out", out)
    assert p.returncode == 2, p.stderr
    lines = err_lines(p.stderr)
    assert len(lines) == 1 and "--dask tcp://127.0.0.1:1" in lines[0], p.stderr
    assert not out.exists()  # no header-only file to refuse the next try without --force
    assert time.monotonic() - t0 < 60


@pytest.mark.slow  # importing distributed: ~1 s
@pytest.mark.parametrize("address", ["127.0.0.1", "tcp://127.0.0.1:port", "xyz://a:1"])
def test_dask_not_an_address(tmp_path, address):
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2", "--dask", address, "--out",
                  tmp_path / "rows.csv")
    assert p.returncode == 2, p.stderr
    lines = err_lines(p.stderr)
    assert len(lines) == 1 and f"--dask {address}" in lines[0], p.stderr


class _Http400(__import__("http.server").server.BaseHTTPRequestHandler):
    protocol_version = "HTTP/1.1"  # its error page starts "HTTP/1.1 400": 3.07 EiB as a length

    def log_message(self, *a):
        pass


def _listen(kind: str):
    """A server on a free loopback port that is no Dask scheduler, in a thread: python's
    http.server ("http": it waits for a request line; "http400": answers HTTP/1.1 400 to
    what is no request), or one that greets every connection with an HTTP 400 ("greets")."""
    import http.server
    import socket
    import threading

    if kind == "greets":
        srv = socket.create_server(("127.0.0.1", 0))
        srv.settimeout(0.2)
        stop = threading.Event()

        def serve():
            while not stop.is_set():
                try:
                    c, _ = srv.accept()
                except OSError:
                    continue
                c.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                time.sleep(0.5)
                c.close()
        t = threading.Thread(target=serve, daemon=True)
        t.start()

        def close():
            stop.set()
            t.join()
            srv.close()
        return srv.getsockname()[1], close
    handler = _Http400 if kind == "http400" else http.server.BaseHTTPRequestHandler
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    httpd.daemon_threads = True
    t = threading.Thread(target=httpd.serve_forever, daemon=True)
    t.start()

    def stop_http():
        httpd.shutdown()
        httpd.server_close()
    return httpd.server_address[1], stop_http


@pytest.mark.slow  # importing distributed, and the probe's 5 s for a server that waits
@pytest.mark.parametrize("kind", ["http", "http400", "greets"])
def test_dask_not_a_scheduler(tmp_path, kind):
    """An HTTP server at --dask: Dask's client would wait for its answer forever, or read
    "HTTP/1.1 400" as a frame of 3 EiB; one line instead, in bounded time."""
    port, stop = _listen(kind)
    address = f"tcp://127.0.0.1:{port}"
    out = tmp_path / "rows.csv"
    try:
        t0 = time.monotonic()
        p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.44", "--rounds", 100, "--dask",
                      address, "--out", out, timeout=60)
        took = time.monotonic() - t0
    finally:
        stop()
    assert p.returncode == 2, p.stderr
    lines = err_lines(p.stderr)
    assert len(lines) == 1 and f"--dask {address}: not a Dask scheduler" in lines[0], p.stderr
    assert not out.exists()
    assert took < 15, took


# -- Ctrl-C ---------------------------------------------------------------------------------

# 40 points of 20,000 rounds on 2 workers: seconds of work, Ctrl-C lands well inside it
LONG = [NODOS, "--grid", "algorithm.h=0.01:0.40:0.01", "--workers", 2]


def assert_whole_rows(out: Path) -> None:
    header, rows = read_csv(out)
    assert header == sw.columns([sw.parse_grid("algorithm.h=0.1")])
    assert len(rows) >= 2, rows
    for r in rows:
        assert r["error"] == "" and r["rounds"] == "20000", r
        assert isinstance(typed(r["error_final"]), float) and len(typed(r["x_final"])) == 5
    assert len({r["point"] for r in rows}) == len(rows)


@pytest.mark.slow
def test_an_interrupted_sweep_ends_its_pool_at_once(tmp_path):
    """The pool goes with the exception, not when its traceback is freed (the CLI's Exit(130)
    holds it as __context__ until the interpreter leaves)."""
    import multiprocessing

    cfg = load(NODOS)
    grids = [sw.parse_grid("algorithm.h=0.01:0.40:0.01")]
    ts = sw.tasks(cfg.text, str(NODOS), sw.points(grids), None, None, cfg)

    def progress(n: int) -> None:
        if n >= 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt) as held:
        sw.sweep(ts, tmp_path / "rows.csv", sw.columns(grids), 2, progress=progress)
    assert held.value is not None
    assert multiprocessing.active_children() == []
    assert data_rows(tmp_path / "rows.csv") == 2


@pytest.mark.slow
def test_ctrl_c_keeps_the_rows(tmp_path):
    out = tmp_path / "rows.csv"
    p = subprocess.Popen([sys.executable, "-m", "qnash", "sweep", *map(str, LONG), "--out",
                          str(out)], cwd=ROOT, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    sid = p.pid  # a session (and process group) of its own, as a terminal's job is
    try:
        wait_until(lambda: data_rows(out) >= 2 or p.poll() is not None, 120, "2 rows")
        assert p.poll() is None, p.communicate()
        procs = session(sid)
        assert len(procs) >= 3, procs  # the sweep and its 2 workers (and the resource tracker)
        t0 = time.monotonic()
        os.killpg(sid, signal.SIGINT)  # what a terminal does on Ctrl-C: the whole group
        stdout, stderr = p.communicate(timeout=30)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            os.killpg(sid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 130, stderr
    assert took < 10, took
    assert "Traceback" not in stderr and "KeyboardInterrupt" not in stderr, stderr
    lines = err_lines(stderr)
    assert len(lines) == 1 and "interrupted" in lines[0] and str(out) in lines[0], stderr
    assert_whole_rows(out)
    assert data_rows(out) < 40  # it did stop early
    wait_until(lambda: not session(sid), 10, "end of every process of the sweep")


@pytest.mark.slow
def test_ctrl_c_at_a_terminal(tmp_path):
    """A person presses Ctrl-C: the terminal sends SIGINT to the foreground group (the sweep
    and its workers); the screen keeps one line."""
    out = tmp_path / "rows.csv"
    argv = [sys.executable, "-m", "qnash", "sweep", *map(str, LONG), "--out", str(out)]
    rc, text, after, pid = ctrl_c_at_terminal(argv, lambda: data_rows(out) >= 2)
    assert after is not None and after < 10, text
    assert "Traceback" not in text and "KeyboardInterrupt" not in text, text
    assert rc == 130, text
    assert len(text.lines) == 1 and text.lines[0].startswith("qnash sweep: interrupted"), text
    assert_whole_rows(out)
    wait_until(lambda: not session(pid), 10, "end of every process of the sweep")


# -- a failing point ------------------------------------------------------------------------

@pytest.mark.parametrize("grid, bad, good", [("algorithm.R=1,0", "0", "1"),
                                             ('algorithm.h=0.4,"x"', "x", "0.4")])
def test_a_failing_point_is_a_row(tmp_path, grid, bad, good):
    out = tmp_path / "rows.csv"
    key = grid.split("=")[0]
    p = sweep_cli(NODOS, "--grid", grid, "--grid", "algorithm.delta=0.001,0.002", "--rounds",
                  300, "--workers", 1, "--out", out)
    assert p.returncode == 1, p.stderr
    lines = err_lines(p.stderr)
    assert len(lines) == 1 and "2 of 4 run(s) failed" in lines[0], p.stderr
    assert f"[{key.replace('.', '].')}" in lines[0], p.stderr
    _, rows = read_csv(out)
    assert len(rows) == 4
    failed = [r for r in rows if r["error"]]
    assert sorted(r[key] for r in failed) == [bad, bad]
    for r in failed:
        assert f"[{key.replace('.', '].')}" in r["error"], r["error"]  # names the key
        assert r["rounds"] == r["error_final"] == "", r
    fine = [r for r in rows if not r["error"]]
    assert sorted(r[key] for r in fine) == [good, good]
    assert_rows_are_simulate(NODOS, fine, [key, "algorithm.delta"], 300)


# -- Parquet, --plot, --json ----------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("grid", ["algorithm.h=0.2,0.3,0.44", 'algorithm.h=0.4,"x"'])
def test_parquet_rows_are_the_csv_rows(tmp_path, grid):
    pq = pytest.importorskip("pyarrow.parquet")
    args = [NODOS, "--grid", grid, "--rounds", 300, "--workers", 1]
    want = 1 if "x" in grid else 0
    p = sweep_cli(*args, "--out", tmp_path / "rows.csv")
    assert p.returncode == want, p.stderr
    q = sweep_cli(*args, "--out", tmp_path / "rows.parquet")
    assert q.returncode == want, q.stderr
    assert sorted(os.listdir(tmp_path)) == ["rows.csv", "rows.parquet"]  # no .partial.csv
    header, rows = read_csv(tmp_path / "rows.csv")
    table = pq.read_table(tmp_path / "rows.parquet")
    assert table.column_names == header
    as_text = [{k: "" if v is None else str(v) for k, v in r.items()} for r in table.to_pylist()]
    assert by_point(as_text) == by_point(rows)
    assert str(table.schema.field("error_final").type) == "double"  # numbers stay numbers
    assert str(table.schema.field("rounds").type) == "int64"


@pytest.mark.slow
def test_plot_one_key(tmp_path):
    out, where = tmp_path / "rows.csv", tmp_path / "plot"
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.3,0.44", "--rounds", 2000, "--out", out,
                  "--plot", where, "--json")
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1, p.stdout
    res = json.loads(lines[0])
    assert res["points"] == res["runs"] == res["rows"] == 3 and res["failed"] == 0
    assert Path(res["out"]) == out
    assert [Path(f) for f in res["plot"]] == [where / "error_final.png", where / "sweep-plot.csv"]
    assert_png(where / "error_final.png")
    header, drawn = read_csv(where / "sweep-plot.csv")
    assert header[0] == "algorithm.h" and "error_final_median" in header
    _, rows = read_csv(out)
    assert {(r["algorithm.h"], float(r["error_final"])) for r in rows} == {
        (d["algorithm.h"], float(d["error_final_median"])) for d in drawn}


@pytest.mark.slow
def test_plot_two_dos_keys(tmp_path):
    out, where = tmp_path / "rows.csv", tmp_path / "plot"
    p = sweep_cli(PAPER, "--grid", "dos.duration_s=1300,1465", "--grid", "dos.transitions=50,500",
                  "--seeds", 2, "--rounds", 3000, "--out", out, "--plot", where, "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["points"] == 4 and res["runs"] == res["rows"] == 8
    assert_png(where / "error_final.png")
    header, drawn = read_csv(where / "sweep-plot.csv")
    assert header[:2] == ["dos.duration_s", "dos.transitions"]
    assert len(drawn) == 4 and all(d["runs"] == "2" for d in drawn)


@pytest.mark.slow  # a CLI process
@pytest.mark.parametrize("where", ["/proc/plots", "FILE"])
def test_plot_dir_checked_before_any_run(tmp_path, where):
    """A --plot DIR that cannot be one: one line, exit 2, before the first run (not a
    traceback once every run finished)."""
    if where == "FILE":
        where = tmp_path / "a-file"
        where.write_text("x")
    out = tmp_path / "rows.csv"
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.44", "--rounds", 100, "--out", out,
                  "--plot", where, timeout=120)
    one_line_exit_2(p, f"--plot {where}")
    assert not out.exists()  # refused before anything ran


@pytest.mark.slow
@pytest.mark.parametrize("grid", [["--grid", "algorithm.quantizer=uniform,half"],
                                  ["--grid", "algorithm.quantizer=half,uniform", "--grid",
                                   "dos.duration_s=1300,1465"]])
def test_plot_string_keys_as_categories(tmp_path, grid):
    out, where = tmp_path / "rows.csv", tmp_path / "plot"
    p = sweep_cli(PAPER, *grid, "--rounds", 300, "--out", out, "--plot", where, "--json")
    assert p.returncode == 0, p.stderr
    assert_png(where / "error_final.png")
    header, drawn = read_csv(where / "sweep-plot.csv")
    key = grid[1].split("=")[0]
    assert header[0] == key
    assert {d[key] for d in drawn} == set(grid[1].split("=")[1].split(","))
    _, rows = read_csv(out)
    assert len(drawn) == len(rows) == (2 if len(grid) == 2 else 4)
    assert all(r["error"] == "" for r in rows)


@pytest.mark.slow  # CLI processes
def test_a_worker_pool_that_cannot_start_says_so_in_one_line(tmp_path):
    """Worker processes that exit as they start (here a sitecustomize that ends every
    spawned child; in the field: no processes or semaphores left): one line saying the pool
    could not start and what to do, exit 1, at once (before: exit 1 and no message; then a
    line blaming a python game). --workers 1, which needs no pool, runs."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import os, sys\nif '--multiprocessing-fork' in sys.argv:\n    os._exit(3)\n")
    env = {**os.environ, "PYTHONPATH": str(site)}
    out = tmp_path / "rows.csv"
    t0 = time.monotonic()
    r = run_cli("sweep", CONFIGS / "paper.toml", "--rounds", 50, "--grid", "algorithm.h=0.3,0.2",
                "--workers", 2, "--out", out, env=env, timeout=60)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [
        "qnash sweep: the worker processes could not start (one exited with code 3 before it "
        "took a point); --workers 1 runs the points in this process"], r.stderr
    assert time.monotonic() - t0 < 30
    r = run_cli("sweep", CONFIGS / "paper.toml", "--rounds", 50, "--grid", "algorithm.h=0.3,0.2",
                "--workers", 1, "--out", out, "--force", env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    assert len(out.read_text().splitlines()) == 3


@pytest.mark.slow  # a CLI process
def test_no_more_workers_than_runs(tmp_path):
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2,0.44", "--rounds", 100, "--workers", 8,
                  "--out", tmp_path / "rows.csv", "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["where"] == "2 local worker(s)"


@pytest.mark.slow
def test_out_a_directory_names_a_csv(tmp_path):
    p = sweep_cli(NODOS, "--grid", "algorithm.h=0.2", "--out", tmp_path)
    line = one_line_exit_2(p, f"--out {tmp_path} is a directory", f"{tmp_path}/rows.csv")
    assert ".mcap" not in line


@pytest.mark.slow
def test_sigterm_before_the_first_row_leaves_the_header(tmp_path):
    """Killed before any run finished: the file holds the header, not 0 bytes (a header
    that sits in a buffer until the first row is lost)."""
    out = tmp_path / "rows.csv"
    p = subprocess.Popen([sys.executable, "-m", "qnash", "sweep", str(NODOS), "--grid",
                          "algorithm.h=0.2,0.44", "--rounds", "5000000", "--workers", "1",
                          "--out", str(out)], cwd=ROOT, stdin=subprocess.DEVNULL,
                         stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        got = wait_until(lambda: out.exists() and out.stat().st_size > 0 or p.poll() is not None,
                         60, "a header in the rows file")
        assert got and p.poll() is None
        time.sleep(0.5)
        p.send_signal(signal.SIGTERM)
        p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    header, rows = read_csv(out)
    assert header == sw.columns([sw.parse_grid("algorithm.h=0.2")]) and rows == []


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 1000, path


SLOW_GAME = """
import time

def gradient(i, z, pause=0.0):
    time.sleep(pause)  # a point of 40 rounds x 2 players: ~0.25 s
    return z[i] - 1.0
"""

SLOW_GAME_TOML = """
[game]
kind = "python"
path = "g.py"
gradient = "gradient"
n = 2
params = { pause = 0.003 }
[graph]
kind = "ring"
[algorithm]
h = 0.3
delta = 0.01
gamma1 = 0.995
theta0 = 1.0
R = 1000
[run]
Delta = 0.01
rounds = 40
"""


@pytest.mark.parametrize("workers", [1, 2])
def test_a_game_edited_during_a_sweep_stops_it(tmp_path, workers):
    """Rows 0-5 and 6-7 came from different code, no error: each task carries the digest the
    sweep began with, a worker whose source differs stops the sweep (one line, exit 2), and
    every row written names the digest it ran (game_digest), all the first one's."""
    (game := tmp_path / "g.py").write_text(SLOW_GAME)
    (cfg := tmp_path / "c.toml").write_text(SLOW_GAME_TOML)
    want = load(cfg).game.digest
    out = tmp_path / "rows.csv"
    p = subprocess.Popen([sys.executable, "-m", "qnash", "sweep", str(cfg), "--grid",
                          "algorithm.h=0.1:0.4:0.01", "--workers", str(workers), "--out",
                          str(out)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    try:
        deadline = time.monotonic() + 120
        while not (out.exists() and len(out.read_text().splitlines()) >= 3):
            assert p.poll() is None and time.monotonic() < deadline, p.communicate()
            time.sleep(0.05)
        # saved as an editor does, whole at once: a worker that read it half-written would
        # fail to load it (a row with its error, and no digest) rather than see it edited
        (edited := tmp_path / "g.py.new").write_text(SLOW_GAME + "\n# edited\n")
        os.replace(edited, game)
        _, err = p.communicate(timeout=120)
    finally:
        p.kill()
    r = subprocess.CompletedProcess(p.args, p.returncode, "", err)
    one_line_exit_2(r, "qnash sweep: the game's source (path g.py: gradient) changed during "
                    "the sweep (point ")
    header, rows = read_csv(out)
    assert "game_digest" in header and 2 <= len(rows) < 31
    assert {row["game_digest"] for row in rows} == {want}
