"""The in-memory bus, and a whole run on it in one process: the same loops as over Zenoh
(run_coordinator, run_jammer, run_player), which equal `simulate` bit for bit and record a
file that verifies."""

from __future__ import annotations

import threading
import time

import pytest

from qnash import wire
from qnash.config import load
from qnash.memory import BusClosed, MemoryNet, matches
from qnash.simulator.inprocess import run_in_process
from qnash.simulator.simulate import simulate
from qnash.transport import AlreadyPresent, check_absent, fetch, query
from tests.conftest import CONFIGS
from tests.emulation import assert_same_result, assert_whole, decisions


def test_key_expressions():
    assert matches("qnash/r/player/1/*", "qnash/r/player/1/tick")
    assert not matches("qnash/r/player/1/*", "qnash/r/player/1/tick/x")
    assert not matches("qnash/r/player/1/*", "qnash/r/player/12/tick")
    assert matches("qnash/r/coordinator/**", "qnash/r/coordinator/state/3")
    assert matches("qnash/r/coordinator/**", "qnash/r/coordinator")
    assert matches("qnash/r/**/tick", "qnash/r/player/2/tick")
    assert not matches("qnash/r/medium/**", "qnash/other/medium/tx/1")


def test_a_memory_bus_delivers_in_order_answers_and_tells_presence():
    net = MemoryNet()
    a, b = net.bus(), net.bus()
    inbox = b.subscribe("k/**", 4)
    mine = a.subscribe("k/own", 4)
    pub = a.publisher("k/x", block=True)
    for j in range(100):  # beyond the capacity: a memory bus never drops
        pub.put(bytes([j]))
    a.put("k/own", b"me")
    a.put("other", b"no")
    got = [inbox.recv() for _ in range(101)]
    assert [d[0] for _, d in got[:100]] == list(range(100)) and got[100] == ("k/own", b"me")
    assert inbox.try_recv() is None and mine.recv() == ("k/own", b"me")  # the sender's own too
    # queryables: a fixed answer, and questions answered by another thread
    a.answer("q/config", b"cfg")
    assert b.ask("q/config", 1.0) == b"cfg" and b.ask("q/none", 0.05) is None
    qs = a.questions("q/history/*", 2, ring=True)

    def answer():
        while (q := qs.try_recv()) is None:
            time.sleep(0.001)
        q.reply(q.key.encode())
    threading.Thread(target=answer).start()
    assert b.ask("q/history/3", 2.0) == b"q/history/3"
    # liveliness: tokens held first, then changes; gone with their bus
    seen = []
    b.present("alive/**", lambda k, here: seen.append((k, here)))
    a.token("alive/player/1")
    b.present("alive/player/*", lambda k, here: seen.append(("late " + k, here)))
    assert b.anyone("alive/player/1") and not b.anyone("alive/jammer")
    a.close()
    assert seen == [("alive/player/1", True), ("late alive/player/1", True),
                    ("alive/player/1", False), ("late alive/player/1", False)]
    assert not b.anyone("alive/player/1")
    # a closed bus: its loop's recv() ends with BusClosed instead of blocking for ever
    b.lost("the coordinator is gone")
    with pytest.raises(BusClosed, match="gone"):
        inbox.recv()


def test_roles_on_a_memory_bus_fetch_query_and_refuse_a_second_holder():
    net = MemoryNet()
    c, p = net.bus(), net.bus()
    cfg = load(CONFIGS / "paper-nodos.toml")
    c.answer(wire.key("r", "config"), wire.run_info(cfg.text, 7, "lockstep"))
    info = fetch(p, "r", 2.0)
    assert (info.cfg.text, info.rounds, info.mode) == (cfg.text, 7, "lockstep")
    c.answer(wire.last_key("r"), b"last")
    assert query(p, wire.last_key("r"), 2.0) == b"last"
    c.token(wire.key("r", "alive", "player", 2))
    with pytest.raises(AlreadyPresent):
        check_absent(p, "r", "player/2", "player 2")
    check_absent(p, "r", "player/3", "player 3")


@pytest.mark.parametrize("name,rounds", [("paper-nodos.toml", 200),
                                         pytest.param("paper.toml", 3000, marks=pytest.mark.slow)])
def test_a_whole_run_in_one_process_is_simulate(tmp_path, name, rounds):
    """PlayerNodes, the Medium and the CoordinatorNode, each in its own loop, over the
    in-memory bus: the summary is simulate's bit for bit, and the recording is whole."""
    cfg = load(CONFIGS / name)
    out = tmp_path / "run.mcap"
    res = run_in_process(cfg, rounds, out, log=lambda m: None)
    ref = simulate(cfg, rounds)
    assert_same_result(res, ref)
    assert res["dropped"] == {} and "lost" not in res
    codes = decisions(out)
    assert len(codes) == rounds
    jammed = cfg.jammed(rounds)
    assert [c == wire.JAMMED for _, c in sorted(codes.items())] == jammed.tolist()
    if name == "paper.toml":
        assert 0 < jammed.sum() < rounds  # DoS and delivered rounds both
    assert_whole(out, rounds)
