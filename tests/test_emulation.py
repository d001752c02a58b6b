"""The networked emulation: real processes, real Zenoh, real MCAP files."""

import signal
import subprocess
import time

import msgpack
import numpy as np
import pytest

from qnash.config import load
from qnash.simulator.simulate import simulate as simulate_in_process
from qnash.wire import STRETCH, topic_kind, tx_key
from tests.conftest import CONFIGS, ROOT
from tests.emulation import (
    QNASH,
    alive,
    assert_same_result,
    children,
    decisions,
    messages,
    simulate,
    summary_of,
    up,
    wait_for,
)

# every test here runs qnash up or its roles as real processes: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow


def test_lockstep_nodos_equals_simulate(tmp_path):
    out = tmp_path / "nodos.mcap"
    r = up(CONFIGS / "paper-nodos.toml", 3000, out, "--lockstep")
    assert_same_result(r, simulate(CONFIGS / "paper-nodos.toml", 3000))
    assert set(r["exit_codes"].values()) == {0} and len(r["exit_codes"]) == 8
    assert r["decisions"] == {"delivered": 3000, "jammed": 0, "incomplete": 0}
    assert summary_of(out)["x_final"] == r["x_final"]


def test_lockstep_paper_equals_simulate_and_wire_carries_only_bounded_integers(tmp_path):
    out = tmp_path / "paper.mcap"
    r = up(CONFIGS / "paper.toml", 20000, out, "--lockstep")
    assert_same_result(r, simulate(CONFIGS / "paper.toml", 20000))
    R = load(CONFIGS / "paper.toml").algo.R
    seen = {"tx": 0, "rx": 0}
    tx_rounds = set()

    def ints(v):
        assert type(v) is int and -R <= v <= R, v

    for topic, enc, data in messages(out):
        kind = topic_kind(topic)[0]
        if kind == "tx":
            assert enc == "msgpack"
            i, k, q = msgpack.unpackb(data)
            assert len(q) == 5 and topic == tx_key("default", i)
            for v in q:
                ints(v)
            seen["tx"] += 1
            tx_rounds.add(k)
        elif kind == "rx":
            k, bundle = msgpack.unpackb(data)
            for _l, q in bundle or []:
                for v in q:
                    ints(v)
            seen["rx"] += 1
    # every round's rx; tx of every delivered round and of the first round of each notice
    # closing a stretch of DoS (up to STRETCH rounds), the only ones that were sent
    jammed = load(CONFIGS / "paper.toml").jammed(20000)
    starts, k = [], 0
    while k < 20000:
        starts.append(k)
        k += 1 if not jammed[k] else next(
            (j - k for j in range(k, min(20000, k + STRETCH)) if not jammed[j]), min(STRETCH, 20000 - k))
    assert seen == {"tx": 5 * len(starts), "rx": 5 * 20000}
    assert tx_rounds == set(starts) and len(starts) < 2 * (~jammed).sum()
    # the trace holds the jammer's decision for every round, and it is the schedule's
    d = decisions(out)
    assert [d[k] == 1 for k in range(20000)] == jammed.tolist()


def test_realtime_equals_simulate_with_its_late_rounds_dropped(tmp_path):
    out = tmp_path / "rt.mcap"
    cfg = load(CONFIGS / "paper-nodos.toml")
    r = up(CONFIGS / "paper-nodos.toml", 300, out, "--realtime")
    assert set(r["tick_lateness_ms"]) == {"p50", "p99", "max"}
    d = decisions(out)
    late = np.array([d[k] == 2 for k in range(300)])
    assert r["late_rounds"] == int(late.sum())
    ref = simulate_in_process(cfg, 300, jammed=cfg.jammed(300) | late)
    assert_same_result(r, ref)
    if not late.any():
        assert_same_result(r, simulate(CONFIGS / "paper-nodos.toml", 300))


def test_sigint_stops_every_process(tmp_path):
    p = subprocess.Popen([*QNASH, "up", CONFIGS / "paper.toml", "--out", tmp_path / "x.mcap"],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    kids = wait_for(lambda: (c := children(p.pid)) and len(c) == 8 and c, what="8 processes")
    time.sleep(3)  # let the run get going
    p.send_signal(signal.SIGINT)
    assert p.wait(30) == 130
    assert "interrupted" in p.stderr.read().decode()
    wait_for(lambda: not any(alive(c) for c in kids), 10, "every child to exit")


def test_player_with_an_id_outside_the_run_fails_clearly(tmp_path):
    from qnash.config import load as _load  # noqa: F401
    from qnash.up import free_port
    from tests.emulation import start, stop

    ep = f"tcp/127.0.0.1:{free_port()}"
    router = start("router", "--listen", ep, stderr=subprocess.DEVNULL)
    coord = start("coordinator", CONFIGS / "paper-nodos.toml", "--connect", ep, "--out",
                  tmp_path / "c.mcap", "--wait", "20", stdout=subprocess.DEVNULL,
                  stderr=subprocess.DEVNULL)
    try:
        p = subprocess.run([*QNASH, "player", "--id", "9", "--connect", ep], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
        assert p.returncode != 0 and "Traceback" not in p.stderr
        assert "--id 9" in p.stderr and "1..5" in p.stderr
    finally:
        stop([coord, router])
