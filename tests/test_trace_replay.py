"""`qnash replay` republishing a real recording over a real Zenoh router to a real subscriber."""

import json
import signal
import threading
import time

import pytest

from qnash import wire
from qnash.bus import open_session
from qnash.up import free_port
from tests.conftest import CONFIGS, cli_json, run_cli
from tests.emulation import start, stop, wait_for
from tests.trace_recordings import messages, recording

# every test here replays a real recording to a real router: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def realtime(tmp_path_factory):
    return recording("realtime", tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def router():
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = start("router", "--listen", ep)
    yield ep
    stop([p])


class Subscriber:
    """Everything under qnash/** through one subscriber: arrival order is the bus's order."""

    def __init__(self, ep):
        self.got, self._lock = [], threading.Lock()
        self._session = open_session(connect=[ep], wait_s=10)
        self._sub = self._session.declare_subscriber("qnash/**", self._on)
        time.sleep(0.3)  # let the router learn of the subscription

    def _on(self, s):
        with self._lock:
            self.got.append((time.perf_counter(), str(s.key_expr), s.payload.to_bytes()))

    def settle(self, quiet=0.5, timeout=30):
        """Wait until nothing new arrived for `quiet` seconds."""
        deadline = time.monotonic() + timeout
        n = -1
        while time.monotonic() < deadline and n != len(self.got):
            n = len(self.got)
            time.sleep(quiet)
        return [(k, d) for _, k, d in self.got]

    def close(self):
        self._sub.undeclare()
        self._session.close()


@pytest.fixture
def sub(router):
    s = Subscriber(router)
    yield s
    s.close()


def recorded(path, keep=lambda m: True):
    """(key, bytes) as they were on the wire: states go back from JSON to msgpack."""
    return [(topic, wire.state(*(json.loads(data)[f] for f in wire.STATE_FIELDS))
             if kind == "state" else data)
            for topic, kind, i, t, data in messages(path) if keep((kind, i, t))]


def test_rate_10_plays_a_2_s_recording_in_about_0_2_s_every_message_in_order(realtime, router, sub):
    path, _ = realtime
    want = recorded(path)
    duration = (max(t for *_, t, _ in messages(path)) - min(t for *_, t, _ in messages(path))) / 1e9
    assert 1.8 < duration < 3.0  # a 2 s real-time recording
    res = cli_json("replay", path, "--rate", 10, "--connect", router)
    assert res["messages"] == len(want) and res["passes"] == 1
    assert duration / 10 <= res["wall_s"] < 1.5  # original timing / 10 (loose bound: 2 cores)
    got = sub.settle()
    assert got == want
    times = [t for t, _, _ in sub.got]
    assert 0.1 < times[-1] - times[0] < 1.5


def test_loop_repeats_the_recording(realtime, router, sub):
    path, _ = realtime
    want = recorded(path)
    p = start("replay", path, "--rate", 20, "--loop", "--connect", router, "--json",
              stdout=-1, stderr=-1, text=True)
    wait_for(lambda: len(sub.got) >= 2 * len(want) + 10, timeout=60, what="two passes")
    p.send_signal(signal.SIGTERM)
    out, err = p.communicate(timeout=20)
    assert p.returncode == 0, err
    assert json.loads(out)["passes"] >= 2
    got = [(k, d) for _, k, d in sub.got]
    assert got[: len(want)] == want and got[len(want): 2 * len(want)] == want


def test_topics_filters_by_key_expression(realtime, router, sub):
    path, _ = realtime
    want = recorded(path, lambda m: m[0] == "round" or m[:2] == ("state", 1))
    assert len(want) == 400
    res = cli_json("replay", path, "--rate", 10, "--topics", "**/round",
                   "--topics", "qnash/*/**/state/1", "--connect", router)
    assert res["messages"] == len(want)
    assert sub.settle() == want


def test_start_offset_skips_the_beginning(realtime, router, sub):
    path, _ = realtime
    t0 = min(t for *_, t, _ in messages(path))
    want = recorded(path, lambda m: m[2] >= t0 + 1e9)
    assert 0 < len(want) < len(recorded(path))
    cli_json("replay", path, "--rate", 10, "--start-offset", 1, "--connect", router)
    assert sub.settle() == want


def test_monitor_sees_a_replayed_run(realtime, router):
    """The replay serves the recorded config: the monitor learns x* and the round count."""
    path, res = realtime
    p = start("replay", path, "--connect", router, stdout=-1, stderr=-1)
    try:
        snap = cli_json("monitor", "--connect", router, "--for", 0.5, "--timeout", 20)
    finally:
        p.wait(30)
    assert snap["mode"] == "realtime" and snap["rounds"] == res["rounds"]
    assert 0 <= snap["round"] < res["rounds"]
    assert snap["error"] is not None and snap["players"] == [1, 2, 3, 4, 5]


def test_replay_needs_a_router(realtime):
    """Nobody at --connect: one line, and the hint names what replay needs, a router (not
    `qnash up`: a run is not what it replays into)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    p = run_cli("replay", realtime[0], "--connect", ep, "--wait", 0, timeout=60)
    assert p.returncode == 1 and "cannot open a Zenoh session" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr
    assert f"`qnash router --listen {ep}` starts one there" in p.stderr


def test_a_rate_this_machine_cannot_keep_says_so(router, tmp_path):
    """--rate 1000 on 40,000 simulated rounds (~0.5 s of messages at that rate, far more to
    publish): one line on stderr saying how far behind it fell and a rate that keeps up;
    every message still sent."""
    path = tmp_path / "sim.mcap"
    p = run_cli("simulate", CONFIGS / "paper-nodos.toml", "--rounds", 40000, "--out", path)
    assert p.returncode == 0, p.stderr
    p = run_cli("replay", path, "--rate", 1000, "--connect", router, "--json")
    assert p.returncode == 0, p.stderr
    res = json.loads(p.stdout)
    assert res["behind_s"] > 1.0 and res["messages"] == 640000, res
    (line,) = [ln for ln in p.stderr.splitlines() if "behind" in ln]
    assert line.startswith("qnash replay: fell ") and "about --rate " in line, p.stderr
    # at a rate it can keep, nothing said
    p = run_cli("replay", path, "--rate", 1, "--topics", "**/round", "--start-offset", 390,
                "--connect", router)
    assert p.returncode == 0 and "behind" not in p.stderr, p.stderr


def test_a_replay_into_a_live_run_of_its_name_refuses(realtime, router):
    """A router where a run of the recording's name is live (one of its processes holds
    its token; here a session of ours as player 1): replaying there would mix the two
    runs' messages on the same keys. One line, exit 1, nothing published."""
    path, _ = realtime
    run = json.loads(run_cli("info", path, "--json").stdout)["run"]
    s = open_session(connect=[router], wait_s=10)
    token = s.liveliness().declare_token(wire.key(run, "alive", "player", "1"))
    try:
        time.sleep(0.3)
        p = run_cli("replay", path, "--connect", router, timeout=60)
    finally:
        token.undeclare()
        s.close()
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    (line,) = p.stderr.splitlines()
    assert line.startswith(f"qnash replay: run {run!r} is live at {router} "), line
    assert "qnash router --listen EP" in line, line
