"""Separate hosts: the coordinator (also the router) and the jammer on one host, each player
on its own, in Linux network namespaces joined by veth pairs to a bridge. Players get only
--id and --connect."""

import json
import os
import shutil
import subprocess
import sys
import uuid

import pytest

from tests.conftest import CONFIGS, ROOT
from tests.emulation import assert_same_result, simulate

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
    sh("ip", "netns", "add", hub)
    sh("ip", "netns", "exec", hub, "ip", "link", "add", "br0", "type", "bridge")
    sh("ip", "netns", "exec", hub, "ip", "link", "set", "br0", "up")
    addr = {}
    try:
        for n, ns in enumerate(names):
            sh("ip", "netns", "add", ns)
            a, b = f"v{tag}{n}a", f"v{tag}{n}b"
            sh("ip", "link", "add", a, "type", "veth", "peer", "name", b)
            sh("ip", "link", "set", a, "netns", ns)
            sh("ip", "link", "set", b, "netns", hub)
            sh("ip", "netns", "exec", hub, "ip", "link", "set", b, "master", "br0", "up")
            addr[ns] = f"{SUBNET}.{n + 1}"
            sh("ip", "netns", "exec", ns, "ip", "addr", "add", f"{addr[ns]}/24", "dev", a)
            sh("ip", "netns", "exec", ns, "ip", "link", "set", a, "up")
            sh("ip", "netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield names, addr
    finally:
        for ns in names + [hub]:
            sh("ip", "netns", "del", ns, check=False)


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
