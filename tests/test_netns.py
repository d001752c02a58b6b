"""Separate hosts: the coordinator (also the router) and the jammer on one host, each player
on its own, in Linux network namespaces joined by veth pairs to a bridge. Players get only
--id and --connect."""

import json
import os
import shutil
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest

from qnash.simulator.simulate import simulate as simulate_in_process
from tests.conftest import CONFIGS, ROOT
from tests.emulation import assert_same_result, decisions, load, simulate, stop, verify, wait_for

# every test here runs real processes in network namespaces: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

SUBNET = "10.199.7"  # inside namespaces this test creates, nowhere else


def sh(*args, check=True):
    return subprocess.run(args, capture_output=True, text=True, check=check)


def _can_netns() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "iproute2 (ip) is not installed"
    name = f"qn-probe-{uuid.uuid4().hex[:6]}"
    r = sh("ip", "netns", "add", name, check=False)
    if r.returncode:
        return f"cannot create a network namespace: {r.stderr.strip()}"
    sh("ip", "netns", "del", name, check=False)
    return None


class Hosts(tuple):
    """(names, addr) as the first test unpacks it: the namespaces (coordinator's first, then
    player 1..N's) and each one's address; plus `dev`, each namespace's end of its veth."""

    def __new__(cls, names, addr, dev):
        self = super().__new__(cls, (names, addr))
        self.names, self.addr, self.dev = names, addr, dev
        return self


@pytest.fixture
def hosts():
    why = _can_netns()
    if why:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI must run the separate-hosts test: {why}")
        pytest.skip(why)
    tag = uuid.uuid4().hex[:5]
    hub = f"qn{tag}-hub"
    names = [f"qn{tag}-c"] + [f"qn{tag}-p{i}" for i in range(1, 6)]
    addr, dev, made = {}, {}, []
    try:
        sh("ip", "netns", "add", hub)
        made.append(hub)
        sh("ip", "netns", "exec", hub, "ip", "link", "add", "br0", "type", "bridge")
        sh("ip", "netns", "exec", hub, "ip", "link", "set", "br0", "up")
        for n, ns in enumerate(names):
            sh("ip", "netns", "add", ns)
            made.append(ns)
            a, b = f"v{tag}{n}a", f"v{tag}{n}b"
            sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            sh("ip", "link", "set", a, "netns", ns)
            sh("ip", "link", "set", b, "netns", hub)
            sh("ip", "netns", "exec", hub, "ip", "link", "set", b, "master", "br0", "up")
            addr[ns], dev[ns] = f"{SUBNET}.{n + 1}", a
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{addr[ns]}/24", "dev", a)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", a, "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield Hosts(names, addr, dev)
    finally:
        for ns in reversed(made):  # a namespace takes its veth ends and iptables rules with it
            sh("ip", "netns", "del", ns, check=False)
        for n in range(len(names)):  # a pair left in this namespace by a failed step
            for v in (f"v{tag}{n}a", f"v{tag}{n}b"):
                if os.path.exists(f"/sys/class/net/{v}"):
                    sh("ip", "link", "del", v, check=False)


def test_players_on_separate_hosts_equal_simulate(hosts, tmp_path):
    names, addr = hosts
    coord_ns, player_ns = names[0], names[1:]
    ep = f"tcp/{addr[coord_ns]}:7447"
    rounds = 2000

    def on(ns, *args, **kw):
        return subprocess.Popen(["ip", "netns", "exec", ns, sys.executable, "-m", "qnash",
                                 *map(str, args)], cwd=ROOT, stdin=subprocess.DEVNULL, **kw)

    coord = on(coord_ns, "coordinator", CONFIGS / "paper.toml", "--listen", ep, "--rounds", rounds,
               "--out", tmp_path / "hosts.mcap", "--json", stdout=subprocess.PIPE,
               stderr=subprocess.PIPE)
    others = [on(coord_ns, "jammer", "--connect", ep)]
    others += [on(ns, "player", "--id", i, "--connect", ep) for i, ns in enumerate(player_ns, 1)]
    try:
        out, err = coord.communicate(timeout=300)
        assert coord.returncode == 0, err.decode()
        codes = [p.wait(30) for p in others]
    finally:
        for p in [coord, *others]:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert codes == [0] * 6
    r = json.loads(out)
    assert_same_result(r, simulate(CONFIGS / "paper.toml", rounds))


# --- networks that misbehave: a link cut, delay, loss ------------------------------------
#
# This kernel has no `netem` qdisc (`tc qdisc add ... netem` says "Specified qdisc kind is
# unknown"), so: a cut is `ip link set DEV down` in the player's namespace; delay is a TCP
# proxy inside the coordinator's namespace (tests/netem.py) that player 3 connects to
# instead of the router; loss is iptables' `statistic` match in player 3's namespace.

NODOS = CONFIGS / "paper-nodos.toml"
PROXY_PORT = 7448


class SeparateHosts:
    """One run in the separate-hosts layout: the coordinator (the router, --listen) and the
    jammer in the coordinator's namespace, player I in its own. Every process's stderr goes
    to tmp_path/NAME.log (stdout to NAME.out); close() undoes every change to the network
    and stops every process this started, by pid."""

    def __init__(self, hosts: Hosts, tmp_path):
        self.hosts, self.dir = hosts, tmp_path
        self.coord_ns, self.player_ns = hosts.names[0], hosts.names[1:]
        self.ip = hosts.addr[self.coord_ns]
        self.ep = f"tcp/{self.ip}:7447"
        self.procs: dict[str, subprocess.Popen] = {}
        self.files: list = []
        self.undo: list = []
        self.round = -1
        self.out = tmp_path / "run.mcap"
        self.commands = open(tmp_path / "commands.txt", "a")

    # processes
    def spawn(self, name: str, ns: str, *argv, on_line=None) -> subprocess.Popen:
        """`python ARGV` in namespace ns; on_line(line) for each line of its stdout."""
        cmd = ["ip", "netns", "exec", ns, sys.executable, *map(str, argv)]
        print(" ".join(cmd), file=self.commands, flush=True)
        err = open(self.dir / f"{name}.log", "ab")
        out = subprocess.PIPE if on_line else open(self.dir / f"{name}.out", "ab")
        self.files += [err] if on_line else [err, out]
        # `ip netns exec` execs the command: this pid is the process itself
        p = subprocess.Popen(cmd, cwd=ROOT, stdin=subprocess.DEVNULL, stdout=out, stderr=err,
                             env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs[name] = p
        if on_line:
            def read():
                for line in p.stdout:
                    on_line(line.decode().strip())
            threading.Thread(target=read, daemon=True).start()
        return p

    def log(self, *names: str) -> str:
        return "".join(f"\n--- {n} stderr ---\n" + (self.dir / f"{n}.log").read_text(
            errors="replace")[-6000:] for n in names)

    def start(self, config, rounds: int, *flags, connect: dict[int, str] | None = None,
              watch: bool = True) -> None:
        """The coordinator, the jammer and the players; connect={3: EP} points player 3
        elsewhere (at a proxy). watch: follow the closed rounds (self.round) with a Zenoh
        session of the test's own, from the coordinator's namespace."""
        self.spawn("coordinator", self.coord_ns, "-m", "qnash", "coordinator", config,
                   "--listen", self.ep, "--rounds", rounds, "--out", self.out, "--json",
                   *flags)
        self.spawn("jammer", self.coord_ns, "-m", "qnash", "jammer", "--connect", self.ep)
        for i, ns in enumerate(self.player_ns, 1):
            ep = (connect or {}).get(i, self.ep)
            self.spawn(f"player{i}", ns, "-m", "qnash", "player", "--id", i, "--connect", ep)
        if watch:
            def on_line(line):
                if line.isdigit():
                    self.round = max(self.round, int(line))
            self.spawn("watch", self.coord_ns, "-m", "tests.netem", "rounds", "--connect",
                       self.ep, "--max-time", 900, on_line=on_line)

    def wait_round(self, k: int, timeout: float = 120) -> int:
        try:
            wait_for(lambda: self.round >= k, timeout, f"round {k}")
        except AssertionError as e:
            raise AssertionError(f"{e} (at {self.round})"
                                 + self.log("coordinator", "watch")) from None
        return self.round

    def result(self, timeout: float) -> tuple[int, dict | None]:
        p = self.procs["coordinator"]
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"the coordinator did not end within {timeout} s"
                                 + self.log("coordinator", "player3")) from None
        lines = (self.dir / "coordinator.out").read_text().strip().splitlines()
        return p.returncode, (json.loads(lines[-1]) if lines else None)

    def exit_codes(self, timeout: float = 30) -> dict[str, int | None]:
        """The jammer's and players' exit codes once the coordinator has told them to stop."""
        codes = {}
        for name, p in self.procs.items():
            if name == "jammer" or name.startswith("player"):
                try:
                    codes[name] = p.wait(timeout)
                except subprocess.TimeoutExpired:
                    codes[name] = None
        return codes

    # the network
    def on(self, ns: str, *args, check: bool = True) -> subprocess.CompletedProcess:
        print("ip netns exec", ns, *args, file=self.commands, flush=True)
        return subprocess.run(["ip", "netns", "exec", ns, *args], capture_output=True,
                              text=True, check=check, timeout=30)

    def link(self, i: int, state: str) -> None:
        """Player i's veth down or up."""
        ns = self.player_ns[i - 1]
        self.on(ns, "ip", "link", "set", self.hosts.dev[ns], state)

    def cut(self, i: int, seconds: float) -> None:
        self.undo.append(lambda: self.link(i, "up"))
        self.link(i, "down")
        try:
            time.sleep(seconds)
        finally:
            self.link(i, "up")

    def delay(self, seconds: float) -> str:
        """A proxy in the coordinator's namespace adding `seconds` each way; its endpoint."""
        ready = threading.Event()

        def on_line(line):
            if line.startswith("ready"):
                ready.set()
        p = self.spawn("proxy", self.coord_ns, "-m", "tests.netem", "proxy",
                       f"{self.ip}:{PROXY_PORT}", f"{self.ip}:7447", "--delay", seconds,
                       "--max-time", 900, on_line=on_line)
        wait_for(lambda: ready.is_set() or p.poll() is not None, 30, "the proxy")
        assert p.poll() is None, self.log("proxy")
        return f"tcp/{self.ip}:{PROXY_PORT}"

    def drop(self, i: int, probability: float) -> list[str]:
        """Random loss of what reaches player i (iptables' statistic match); the rule."""
        ns = self.player_ns[i - 1]
        rule = ["INPUT", "-m", "statistic", "--mode", "random", "--probability",
                str(probability), "-j", "DROP"]
        r = self.on(ns, "iptables", "-A", *rule, check=False)
        if r.returncode:
            no_iptables(f"iptables -A {' '.join(rule)} failed: {r.stderr.strip()}")
        self.undo.append(lambda: self.on(ns, "iptables", "-D", *rule, check=False))
        return rule

    def dropped_packets(self, i: int) -> int:
        r = self.on(self.player_ns[i - 1], "iptables", "-L", "INPUT", "-v", "-x", "-n")
        return sum(int(ln.split()[0]) for ln in r.stdout.splitlines()[2:]
                   if "statistic" in ln and "DROP" in ln)

    def connections(self, i: int) -> list[str]:
        """Peers of player i's established TCP connections."""
        r = self.on(self.player_ns[i - 1], "ss", "-Htn", "state", "established")
        return [ln.split()[-1] for ln in r.stdout.splitlines() if ln.strip()]

    def close(self) -> None:
        for f in reversed(self.undo):
            try:
                f()
            except Exception:
                pass
        stop(list(self.procs.values())[::-1])
        for f in self.files:
            f.close()
        self.commands.close()


def no_iptables(why: str):
    if os.environ.get("CI") == "true":
        pytest.fail(f"CI must run the loss test: {why}")
    pytest.skip(why)


def need_iptables() -> None:
    """iptables, installed with apt-get when missing and root."""
    if shutil.which("iptables"):
        return
    if os.geteuid() == 0 and shutil.which("apt-get"):
        for cmd in (["apt-get", "install", "-y", "--no-install-recommends", "iptables"],
                    ["apt-get", "update"],
                    ["apt-get", "install", "-y", "--no-install-recommends", "iptables"]):
            subprocess.run(cmd, capture_output=True, timeout=600,
                           env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
            if shutil.which("iptables"):
                return
    no_iptables("iptables is not installed and could not be installed with apt-get")


@pytest.fixture
def separate_hosts(hosts, tmp_path):
    made = []

    def make() -> SeparateHosts:
        made.append(SeparateHosts(hosts, tmp_path))
        return made[-1]

    yield make
    for s in made:
        s.close()


def late_rounds(path, rounds: int) -> np.ndarray:
    """Round k dropped as incomplete (decision 2); every round recorded exactly once."""
    d = decisions(path)
    assert sorted(d) == list(range(rounds)), "every round is recorded exactly once"
    return np.array([d[k] == 2 for k in range(rounds)])


def stretches(flags: np.ndarray) -> str:
    """[3, 4, 5, 9] set -> '3-5 9'."""
    ks = np.flatnonzero(flags)
    if not ks.size:
        return "none"
    cut = np.flatnonzero(np.diff(ks) != 1)
    return " ".join(f"{a}-{b}" if a != b else f"{a}"
                    for a, b in zip(np.r_[ks[0], ks[cut + 1]], np.r_[ks[cut], ks[-1]]))


def link_cut_in_real_time(net: SeparateHosts, seconds: float, least_late: int) -> dict:
    rounds, at = 3000, 1000
    cfg = load(NODOS)
    net.start(NODOS, rounds, "--realtime")
    t0 = time.monotonic()
    k0 = net.wait_round(at)
    net.cut(3, seconds)
    k1 = net.round
    rc, r = net.result(300)
    wall = time.monotonic() - t0
    logs = net.log("coordinator", "player3")
    assert rc == 0, logs
    assert r is not None and "lost" not in r, (r, logs)
    late = late_rounds(net.out, rounds)
    story = (f"cut {seconds} s from round {k0} to {k1}; late rounds: {stretches(late)}; tick "
             f"lateness {r.get('tick_lateness_ms')}; load average {os.getloadavg()}" + logs)
    assert r["late_rounds"] == late.sum()
    ref = simulate_in_process(cfg, rounds, jammed=cfg.jammed(rounds) | late)
    assert_same_result(r, ref)
    v = verify(net.out)
    assert v.returncode == 0, v.stdout + v.stderr
    codes = net.exit_codes()
    assert all(c == 0 for c in codes.values()), (codes, net.log(*codes))
    # the cut: nobody got those rounds (atomic rounds) ...
    assert late[max(0, k0 - 100):k0 + int(seconds / cfg.Delta) + 1500].sum() >= least_late, story
    # ... then player 3 caught up: the last rounds run as usual
    assert late[rounds - 300:].sum() < 100, story
    print(f"\ncut {seconds} s at round {k0} (round {k1} when back up): {late.sum()} late "
          f"rounds ({r['late_share']:.1%}): {stretches(late)}; run {wall:.1f} s; tick "
          f"lateness {r['tick_lateness_ms']}; load average {os.getloadavg()}")
    return r


@pytest.mark.slow
def test_player_link_cut_8s_in_real_time_catches_up(separate_hosts):
    """Player 3's link down for 8 s at round ~1000 of a 30 s real-time run: its rounds are
    dropped whole for everyone, it catches up from the coordinator's history when the link
    is back, and the run equals simulate with the dropped rounds added to the schedule."""
    link_cut_in_real_time(separate_hosts(), 8, 500)


@pytest.mark.slow
def test_player_link_cut_3s_in_real_time(separate_hosts):
    link_cut_in_real_time(separate_hosts(), 3, 150)


def test_lockstep_through_20ms_delay_and_5pct_loss_is_bit_exact(separate_hosts):
    """Player 3 behind 20 ms each way and 5 % random loss of what reaches it: TCP resends
    what was lost, the run only slows, and lockstep is still simulate bit for bit."""
    need_iptables()
    rounds = 600  # ~18 rounds/s through 20 ms and 5 % loss: some 35 s
    net = separate_hosts()
    net.drop(3, 0.05)
    ep = net.delay(0.020)
    t0 = time.monotonic()
    net.start(NODOS, rounds, connect={3: ep}, watch=False)
    peers = wait_for(lambda: net.connections(3), 60, "player 3's connection")
    assert all(p.endswith(f":{PROXY_PORT}") for p in peers), peers  # only via the proxy
    rc, r = net.result(600)
    wall = time.monotonic() - t0
    assert rc == 0, net.log("coordinator", "player3", "proxy")
    assert r is not None and "lost" not in r, r
    assert net.dropped_packets(3) > 0  # the loss was real
    assert_same_result(r, simulate(NODOS, rounds))
    v = verify(net.out)
    assert v.returncode == 0, v.stdout + v.stderr
    codes = net.exit_codes()
    assert all(c == 0 for c in codes.values()), (codes, net.log(*codes))
    print(f"\nlockstep, 20 ms each way + 5 % loss: {rounds} rounds in {r['wall_s']:.1f} s "
          f"({r['rounds_per_s']:.1f} rounds/s; {wall:.1f} s in all), "
          f"{net.dropped_packets(3)} packets dropped")


def test_real_time_with_20ms_delay_says_its_rounds_were_late(separate_hosts):
    """Real time at Delta = 10 ms with player 3 20 ms away each way: its rounds cannot
    complete in time, so they are dropped whole: the run still ends (exit 0) and equals
    simulate with those rounds jammed, but it says so (late_share, warnings, stderr)."""
    rounds = 500
    cfg = load(NODOS)
    net = separate_hosts()
    ep = net.delay(0.020)
    net.start(NODOS, rounds, "--realtime", connect={3: ep}, watch=False)
    peers = wait_for(lambda: net.connections(3), 60, "player 3's connection")
    assert all(p.endswith(f":{PROXY_PORT}") for p in peers), peers
    rc, r = net.result(180)
    log = net.log("coordinator")
    assert rc == 0, net.log("coordinator", "player3", "proxy")
    assert r is not None and "lost" not in r, r
    late = late_rounds(net.out, rounds)
    assert r["late_rounds"] == late.sum()
    assert r["late_share"] == late.sum() / rounds
    assert r["late_share"] > 0.01, r["late_share"]
    assert isinstance(r.get("warnings"), list), r
    assert any("were late and dropped whole" in w for w in r["warnings"]), r
    assert "coordinator: warning:" in log and "were late and dropped whole" in log, log
    v = verify(net.out)
    assert v.returncode == 0, v.stdout + v.stderr
    ref = simulate_in_process(cfg, rounds, jammed=cfg.jammed(rounds) | late)
    assert_same_result(r, ref)
    codes = net.exit_codes()
    assert all(c == 0 for c in codes.values()), (codes, net.log(*codes))
    print(f"\nreal time, 20 ms each way: late_share {r['late_share']:.3f} "
          f"({r['late_rounds']} of {rounds}), tick lateness {r['tick_lateness_ms']}")
