"""The Python API (qnash.api, qnash.plot) against the CLI on the same configs: one
implementation, so what the CLI prints is what the API returns."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pandas as pd
import pytest
from mcap.reader import make_reader

import qnash
import qnash.plot
from qnash import wire
from qnash.simulator.sweep import cell
from qnash.traces.recover import rewrite
from tests.conftest import CONFIGS, ROOT, cli_json, run_cli

PAPER, NODOS = CONFIGS / "paper.toml", CONFIGS / "paper-nodos.toml"
TIMINGS = {"wall_s", "rounds_per_s"}


def test_the_public_names_are_typed_and_documented():
    assert (ROOT / "qnash" / "py.typed").exists()
    for name in qnash.__all__:
        obj = getattr(qnash, name)
        assert obj.__doc__, name
    with pytest.raises(AttributeError):
        qnash.no_such_name  # noqa: B018


@pytest.mark.parametrize("config, rounds", [(PAPER, 6000), (CONFIGS / "paper-r1.toml", 3000),
                                            (CONFIGS / "aggregative.toml", 500)])
def test_simulate_is_the_clis_simulate_key_for_key(config, rounds):
    want = cli_json("simulate", config, "--rounds", rounds)
    run = qnash.simulate(qnash.load_config(config), rounds=rounds)
    got = json.loads(json.dumps(run.summary))
    assert set(got) == set(want)
    assert {k: v for k, v in got.items() if k not in TIMINGS} == \
        {k: v for k, v in want.items() if k not in TIMINGS}
    assert run.x.shape == (rounds + 1, run.config.n) and run.theta.shape == (rounds + 1,)
    assert run.decisions.shape == (rounds,) and run.t[-1] == rounds * run.config.Delta
    assert run.x[-1].tolist() == want["x_final"]
    assert run.theta[-1] == want["theta_final"] and run.error[-1] == want["error_final"]
    assert wire.tally(run.decisions) == {"delivered": want["successful_rounds"] - 0,
                                         "jammed": rounds - want["successful_rounds"],
                                         "incomplete": 0}


def test_run_rows_are_the_recordings_states_bit_for_bit(tmp_path):
    """x(k), theta(k) of every round: what the recording's states say after round k - 1,
    and open(save(p)).run gives the same arrays back."""
    run = qnash.simulate(PAPER, rounds=4000)
    p = run.save(tmp_path / "run.mcap")
    assert run_cli("replay", p, "--verify").returncode == 0
    with pytest.raises(FileExistsError):
        run.save(p)
    rec = qnash.open(p)
    back = rec.run
    assert back.K == run.K and back.mcap == p
    for a, b in ((back.x, run.x), (back.theta, run.theta), (back.decisions, run.decisions)):
        assert a.tobytes() == b.tobytes()
    st = rec.states()
    n = run.config.n
    assert len(st) == n * run.K  # one row per player per recorded round
    assert st["round"].tolist() == np.repeat(np.arange(run.K), n).tolist()
    assert st["player"].tolist() == list(range(1, n + 1)) * run.K
    x = st["x"].to_numpy().reshape(run.K, n)
    assert x.tobytes() == run.x[1:].tobytes()
    assert st["theta"].to_numpy()[::n].tobytes() == run.theta[1:].tobytes()
    # and every row is the recorded state, as the mcap package reads it
    with open(p, "rb") as f:
        recorded = sorted((json.loads(m.data) for _, c, m in make_reader(f).iter_messages()
                           if wire.topic_kind(c.topic)[0] == "state"),
                          key=lambda r: (r["k"], r["id"]))
    assert len(recorded) == len(st)
    for r in recorded:  # a Q range with nothing delivered yet (min > max) reads as <NA>
        for q in ("q_x", "q_y"):
            if r[f"{q}_min"] > r[f"{q}_max"]:
                r[f"{q}_min"] = r[f"{q}_max"] = None
    rows = st.rename(columns={"round": "k", "player": "id"}).to_dict("records")
    assert [{k: r[k] for k in want} for r, want in zip(rows, recorded)] == recorded
    assert any(r["q_x_min"] is None for r in recorded)  # round 0 at least


def test_keep_final_and_every_n():
    full = qnash.simulate(NODOS, rounds=1000)
    last = qnash.simulate(NODOS, rounds=1000, keep="final")
    every = qnash.simulate(NODOS, rounds=1000, keep="every 300")
    assert last.k.tolist() == [1000] and last.x[-1].tobytes() == full.x[-1].tobytes()
    assert every.k.tolist() == [0, 300, 600, 900, 1000]
    assert every.x.tobytes() == full.x[every.k].tobytes()
    assert every.theta.tobytes() == full.theta[every.k].tobytes()
    assert qnash.simulate(NODOS, rounds=1000, keep=300).k.tolist() == every.k.tolist()
    for bad in ("every", "every -1", "sometimes", 0):
        with pytest.raises(ValueError, match="keep="):
            qnash.simulate(NODOS, rounds=10, keep=bad)
    with pytest.raises(ValueError, match="every round"):
        qnash.plot.fig4(every)


def test_frame_and_html():
    run = qnash.simulate(PAPER, rounds=3000)
    f = run.frame()
    assert f.index.name == "k" and len(f) == 3001
    assert list(f.columns) == ["t", "theta", "error", *[f"x_{i}" for i in range(1, 6)],
                               "decision"]
    assert f["x_3"].to_numpy().tobytes() == run.x[:, 2].tobytes()
    assert f["decision"].iloc[:-1].tolist() == [wire.DECISIONS[int(d)] for d in run.decisions]
    assert f["decision"].isna().tolist() == [False] * 3000 + [True]
    html = run._repr_html_()
    assert "<table>" in html and "error_final" in html


def test_load_config_errors_are_the_clis_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(PAPER.read_text().replace("R = ", "R = -", 1))
    with pytest.raises(qnash.ConfigError) as e:
        qnash.load_config(bad)
    cli = run_cli("simulate", bad)
    assert cli.returncode == 2 and str(e.value) in cli.stderr
    with pytest.raises(qnash.ConfigError, match=r"\(from --set algorithm.R=0\)"):
        qnash.load_config(PAPER, ["algorithm.R=0"])


def test_sweep_is_the_clis_csv_row_for_row(tmp_path):
    grid = {"algorithm.R": [1, 3], "dos.duration_s": [1000, 1465]}
    out = tmp_path / "rows.csv"
    p = run_cli("sweep", PAPER, "--rounds", 3000, "--grid", "algorithm.R=1,3", "--grid",
                "dos.duration_s=1000,1465", "--workers", 1, "--out", out)
    assert p.returncode == 0, p.stderr
    with open(out, newline="") as f:
        want = sorted(csv.DictReader(f), key=lambda r: int(r["point"]))
    frame = qnash.sweep(PAPER, grid, workers=1, rounds=3000)
    assert list(frame.columns) == list(want[0])
    got = [{k: str(cell(v)) for k, v in r.items()} for r in frame.to_dict("records")]
    assert got == want
    assert frame.attrs["grid"] == grid
    with pytest.raises(qnash.ConfigError, match="expected SECTION.KEY"):
        qnash.sweep(PAPER, {"R": [1]})


def test_the_figures_draw_into_given_axes(tmp_path):
    from matplotlib.figure import Figure

    run = qnash.simulate(PAPER, rounds=3000)
    fig = Figure()
    a, b = fig.subplots(2)
    assert qnash.plot.fig1(run, ax=a, theta_ax=b) is a
    n = run.config.n
    curves = [ln for ln in a.lines if ln.get_marker() != "|"]  # not the delivered ticks
    assert len(curves) == n + n + 1  # x_i, x*_i, x*'s legend entry
    assert curves[0].get_xydata()[-1].tolist() == [run.t[-1], run.x[-1, 0]]
    assert [ln.get_marker() for ln in a.lines].count("|") == 1  # the delivered stretches
    assert len([ln for ln in b.lines if ln.get_marker() != "|"]) == 1
    assert b.get_yscale() == "log"
    ax = Figure().subplots()
    assert qnash.plot.fig4(run, ax=ax) is ax
    assert [ln.get_label() for ln in ax.lines] == ["without quantization", "under quantization"]
    assert ax.lines[1].get_ydata()[-1] == run.error[-1]
    rec = qnash.open(run.save(tmp_path / "r.mcap"))
    assert isinstance(qnash.plot.fig3(rec), Figure)
    assert len(qnash.plot.fig4(rec, ax=Figure().subplots()).lines) == 2
    frame = qnash.sweep(PAPER, {"algorithm.R": [1, 3], "dos.duration_s": [1000, 1465]},
                        workers=1, rounds=2000)
    hm = Figure().subplots()
    assert qnash.plot.sweep(frame, ax=hm) is hm and hm.collections  # the heatmap's mesh
    with pytest.raises(ValueError, match="qnash.sweep"):
        qnash.plot.sweep(pd.DataFrame(frame.to_dict()))  # a frame that does not say its grid


def test_verify_is_an_object(tmp_path):
    p = qnash.simulate(NODOS, rounds=300).save(tmp_path / "r.mcap")
    v = qnash.open(p).verify()
    assert v.ok and bool(v) and v.reason is None and v.result is not None

    def corrupt(topic, data):
        st = json.loads(data) if topic.endswith("/state/2") else None
        return json.dumps({**st, "x": 0.0}).encode() if st and st["k"] == 33 else data

    bad = tmp_path / "bad.mcap"
    rewrite(p, bad, message=corrupt)
    v = qnash.open(bad).verify()
    assert not v.ok and not v and (v.k, v.player) == (33, 2)
    assert "state x is 0.0 in the recording" in v.reason
    assert v.reason in run_cli("replay", bad, "--verify").stderr


def test_messages_are_decoded_lazily(tmp_path):
    p = qnash.simulate(NODOS, rounds=50).save(tmp_path / "r.mcap")
    rec = qnash.open(p)
    tx = next(rec.messages(kind="tx"))
    assert tx.kind == "tx" and tx.player == 1 and tx.value[:2] == [1, 0]
    assert wire.unpack(tx.data) == tx.value
    st = [m for m in rec.messages(topic="qnash/default/coordinator/state/2")]
    assert len(st) == 50 and st[-1].value["k"] == 49 and st[-1].value["id"] == 2
    assert rec.complete and rec.summary is not None and rec.config.n == 5


@pytest.mark.slow
def test_emulate_is_simulate_in_lockstep(tmp_path):
    want = qnash.simulate(NODOS, rounds=300)
    for processes in (False, True):
        run = qnash.emulate(NODOS, rounds=300, out=tmp_path / f"e{processes}.mcap",
                            processes=processes)
        assert run.x.tobytes() == want.x.tobytes(), processes
        assert run.theta.tobytes() == want.theta.tobytes()
        assert run.summary is not None and run.summary["x_final"] == want.summary["x_final"]
        assert qnash.open(run.mcap).verify().ok
    assert set(run.summary["cpu_s"]) >= {"coordinator", "jammer", "router", "player1"}


@pytest.mark.slow
def test_ctrl_c_in_emulate_leaves_no_process(tmp_path):
    """A notebook's interrupt is SIGINT to the kernel alone: every process emulate started
    stops, and KeyboardInterrupt reaches the caller."""
    code = textwrap.dedent(f"""
        import qnash, sys
        try:
            qnash.emulate({str(NODOS)!r}, rounds=200000, out={str(tmp_path / 'e.mcap')!r})
        except KeyboardInterrupt:
            print("interrupted", flush=True)
            sys.exit(0)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                         cwd=ROOT)
    children: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline and len(children) < 8:
            time.sleep(0.2)
            children = _children(p.pid)
        assert len(children) == 8  # router, coordinator, jammer, 5 players
        time.sleep(1.0)
        os.kill(p.pid, signal.SIGINT)
        out, _ = p.communicate(timeout=60)
        assert p.returncode == 0 and "interrupted" in out
        assert [c for c in children if _alive(c)] == []
    finally:
        if p.poll() is None:
            p.kill()
        for c in children:
            if _alive(c):
                os.kill(c, signal.SIGKILL)


def _stat(pid: int) -> list[str] | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None


def _children(ppid: int) -> list[int]:
    """Live processes whose parent is ppid."""
    return [int(d) for d in os.listdir("/proc") if d.isdigit()
            and (s := _stat(int(d))) is not None and int(s[1]) == ppid and s[0] != "Z"]


def _alive(pid: int) -> bool:
    s = _stat(pid)
    return s is not None and s[0] != "Z"


@pytest.mark.slow
def test_the_docs_python_block_runs_as_written(tmp_path):
    """docs/api.md's example, in a folder holding configs/ and runs/paper.mcap (the quick
    start's recording; here from the simulator, 20,000 rounds)."""
    import re
    import shutil

    text = (ROOT / "docs" / "api.md").read_text()
    (block,) = re.findall(r"```python\n(.*?)```", text, re.S)
    shutil.copytree(CONFIGS, tmp_path / "configs")
    (tmp_path / "runs").mkdir()
    qnash.simulate(PAPER, rounds=20000).save(tmp_path / "runs" / "paper.mcap")
    # as docs/api.md says to run it in a script: under the main guard (sweep's workers import it)
    script = tmp_path / "example.py"
    script.write_text("import matplotlib\nmatplotlib.use('Agg')\n\n\ndef main():\n"
                      + textwrap.indent(block, "    ") + "\n\nif __name__ == '__main__':\n"
                      "    main()\n")
    p = subprocess.run([sys.executable, str(script)], cwd=tmp_path, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "runs" / "paper-sim.mcap").exists()


def test_bad_arguments_are_one_line_before_anything_runs(tmp_path):
    """What a new user tried: each a clear exception naming the argument, and nothing
    started, nothing overwritten."""
    keep = tmp_path / "keep.mcap"
    keep.write_bytes(b"a recording of mine")
    with pytest.raises(FileExistsError, match="overwrite=True"):
        qnash.emulate(NODOS, rounds=10, out=keep)
    with pytest.raises(FileExistsError):
        qnash.emulate(NODOS, rounds=10, out=keep, processes=False)
    assert keep.read_bytes() == b"a recording of mine"
    with pytest.raises(ValueError, match="mode='fast'"):
        qnash.emulate(NODOS, rounds=10, mode="fast")  # type: ignore[arg-type]
    for bad, err in ((-5, ValueError), (0, ValueError), (10.5, TypeError), ("100", TypeError),
                     (True, TypeError)):
        with pytest.raises(err, match="rounds="):
            qnash.simulate(NODOS, rounds=bad)
        with pytest.raises(err, match="rounds="):
            qnash.emulate(NODOS, rounds=bad)
    with pytest.raises(ValueError, match="rounds="):
        qnash.sweep(NODOS, {"algorithm.R": [1]}, rounds=-1)
    with pytest.raises(TypeError, match=r"grid\['algorithm.R'\]: a list"):
        qnash.sweep(NODOS, {"algorithm.R": "1,3"})
    assert qnash.load_config(NODOS, "algorithm.R=3").algo.R == 3  # one --set as a string
    p = qnash.simulate(NODOS, rounds=20).save(tmp_path / "r.mcap")
    with pytest.raises(ValueError, match="kind='txx': one of tx, rx"):
        next(qnash.open(p).messages(kind="txx"))
    with pytest.raises(TypeError, match="a recording holds"):
        qnash.plot.fig3(qnash.simulate(NODOS, rounds=20))  # type: ignore[arg-type]
    with pytest.raises(qnash.TraceError):
        qnash.open(keep)
    assert issubclass(qnash.TraceError, qnash.QnashError)


def test_a_sweep_whose_runs_fail_warns_as_the_cli_exits_1():
    with pytest.warns(UserWarning, match=r"2 of 2 run\(s\) failed.*unknown key"):
        frame = qnash.sweep(NODOS, {"algorithm.Rx": [1, 3]}, workers=1, rounds=10)
    assert frame["error"].str.contains("unknown key").all()


def test_a_run_says_itself_in_one_line_and_states_say_none_yet_as_na(tmp_path):
    run = qnash.simulate(NODOS, rounds=20)
    assert repr(run).startswith("qnash.Run(20 rounds, 5 players, 21 rows, error_final=")
    assert "\n" not in repr(run) and len(repr(run)) < 120
    st = qnash.open(run.save(tmp_path / "r.mcap")).states()
    first = st[st["round"] == 0]
    assert first["q_x_min"].isna().all() and first["q_y_max"].isna().all()  # none delivered
    assert st["q_x_min"].dtype == "Int64" and not st[st["round"] == 5]["q_x_min"].isna().any()


def test_a_sweep_whose_workers_cannot_start_names_the_argument(tmp_path):
    """As the CLI's line names --workers 1, the API's names workers=1."""
    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(
        "import os, sys\nif '--multiprocessing-fork' in sys.argv:\n    os._exit(3)\n")
    code = ("import qnash\n"
            "try:\n"
            f"    qnash.sweep({str(PAPER)!r}, {{'algorithm.h': [0.3, 0.2]}}, workers=2, rounds=50)\n"
            "except qnash.QnashError as e:\n"
            "    print(e)\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(site)}, timeout=120)
    assert p.stdout.strip().endswith("workers=1 runs the points in this process"), p
