"""Helpers for tests that start real processes over real Zenoh."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
from mcap.reader import make_reader

from tests.conftest import ROOT, cli_json

QNASH = [sys.executable, "-m", "qnash"]


def simulate(config, rounds) -> dict:
    return cli_json("simulate", config, "--rounds", rounds)


def up(config, rounds, out: Path, *flags) -> dict:
    return cli_json("up", config, "--rounds", rounds, "--out", out, *flags, timeout=900)


def assert_same_result(a: dict, b: dict) -> None:
    """Bit for bit: ==, not approx."""
    for k in ("x_final", "theta_final", "successful_rounds", "saturations", "max_abs_q_x",
              "max_abs_q_y", "q_x_range", "q_y_range", "saturations_delivered",
              "first_round_below"):
        assert a[k] == b[k], (k, a[k], b[k])


def messages(path: Path):
    """(topic, message encoding, data) of every message in a recording."""
    with open(path, "rb") as f:
        r = make_reader(f)
        for _schema, channel, message in r.iter_messages(log_time_order=False):
            yield channel.topic, channel.message_encoding, message.data


def decisions(path: Path) -> dict[int, int]:
    return {k: code for topic, _, data in messages(path) if topic.endswith("/round")
            for k, code in [msgpack.unpackb(data)]}


def children(pid: int) -> list[int]:
    """Direct children of pid, from /proc."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d.name))
    return out


def alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f"/proc/{pid}/stat")
    try:
        return stat.read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def start(*args, **kw) -> subprocess.Popen:
    return subprocess.Popen([*QNASH, *map(str, args)], cwd=ROOT, stdin=subprocess.DEVNULL, **kw)


def wait_for(cond, timeout=60.0, what="condition"):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = cond()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def summary_of(path: Path) -> dict:
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "qnash.summary":
                return json.loads(m.metadata["json"])
    raise AssertionError("no qnash.summary in " + str(path))


class Cluster:
    """A run started by hand, one process per role, as on separate hosts: a router, the
    coordinator, the jammer and players, each a real OS process on loopback. A Zenoh
    session of the test's own watches the rounds, so a process can be killed at a chosen
    round and started again."""

    def __init__(self, tmp_path: Path, config, rounds: int, *coordinator_flags,
                 router: bool = True, env: dict | None = None):
        """router=False: the compose / separate-hosts layout, where the coordinator is the
        router (--listen) and there is no router of its own."""
        import zenoh

        from qnash import wire
        from qnash.bus import open_session
        from qnash.up import free_port

        self.dir, self.endpoint = tmp_path, f"tcp/127.0.0.1:{free_port()}"
        self.out = tmp_path / "run.mcap"
        self.procs: dict[str, subprocess.Popen] = {}
        bus = ["--connect", self.endpoint]
        self.env = env
        self.argv = {"router": ["router", "--listen", self.endpoint],
                     "coordinator": ["coordinator", config,
                                     *(bus if router else ["--listen", self.endpoint]),
                                     "--rounds", rounds, "--out", self.out, "--json",
                                     *coordinator_flags],
                     "jammer": ["jammer", *bus]}
        if not router:
            del self.argv["router"]
        n = load(config).n
        for i in range(1, n + 1):
            self.argv[f"player{i}"] = ["player", "--id", i, *bus]
        for name in self.argv:
            self.start(name)
        self.round = -1
        self.session = open_session(connect=[self.endpoint])

        def on_round(s):
            self.round = max(self.round, wire.decode_round(s.payload.to_bytes())[0])

        self._sub = self.session.declare_subscriber(wire.round_key("default"), on_round)
        self._zenoh = zenoh

    def start(self, name: str) -> subprocess.Popen:
        log = open(self.dir / f"{name}.log", "ab")  # appended: a restart keeps the story
        env = None if self.env is None else {**os.environ, **self.env}
        self.procs[name] = start(*self.argv[name], stderr=log, env=env,
                                 stdout=subprocess.PIPE if name == "coordinator" else log)
        return self.procs[name]

    def log(self, name: str) -> str:
        return (self.dir / f"{name}.log").read_text()

    def kill_at(self, name: str, k: int) -> int:
        """SIGKILL `name` once round k is closed; the round it was killed at."""
        wait_for(lambda: self.round >= k, 120, f"round {k}")
        self.procs[name].kill()
        self.procs[name].wait()
        return self.round

    def result(self, timeout: float = 300) -> tuple[int, dict | None]:
        p = self.procs["coordinator"]
        out, _ = p.communicate(timeout=timeout)
        lines = out.decode().strip().splitlines()  # a summary also when it exits 1 (lost)
        return p.returncode, (json.loads(lines[-1]) if lines else None)

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()
        stop(list(self.procs.values())[::-1])


def load(config):
    from qnash.config import load as load_config

    return load_config(Path(config))


def dropped_whole(path, rounds):
    """Which rounds the medium dropped as incomplete (after checking each is recorded once)."""
    import numpy as np

    d = decisions(path)
    assert sorted(d) == list(range(rounds)), "every round is recorded exactly once"
    return np.array([d[k] == 2 for k in range(rounds)])


def assert_whole(path: Path, rounds: int) -> None:
    """The rule of the recorder: every round verifies, and `info` calls the file complete."""
    v = verify(path)
    assert v.returncode == 0, v.stdout + v.stderr
    assert f"verified {rounds} rounds" in v.stdout, v.stdout
    info = subprocess.run([*QNASH, "info", str(path)], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)
    assert info.stdout.splitlines()[0].endswith("(complete)"), info.stdout


def verify(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*QNASH, "replay", str(path), "--verify"], cwd=ROOT,
                          capture_output=True, text=True, timeout=600)
