"""`qnash monitor` against a running `qnash up`: the round advances."""

import signal
import subprocess
from pathlib import Path

import pytest

from qnash.up import free_port
from tests.conftest import CONFIGS, ROOT, cli_json, run_cli
from tests.emulation import QNASH, children, wait_for

# every test here watches a real run: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow


def router_endpoint(up_pid: int) -> str | None:
    """`qnash up` picks a free port for its router; read it off the router's command line."""
    for c in children(up_pid):
        try:
            argv = Path(f"/proc/{c}/cmdline").read_bytes().decode().split("\0")
        except OSError:
            continue
        if "router" in argv and "--listen" in argv:
            return argv[argv.index("--listen") + 1]
    return None


def test_monitor_shows_the_round_advancing_in_a_running_up(tmp_path):
    up = subprocess.Popen([*QNASH, "up", CONFIGS / "paper-nodos.toml", "--rounds", "100000",
                           "--out", tmp_path / "up.mcap"], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.DEVNULL)
    try:
        ep = wait_for(lambda: router_endpoint(up.pid), 60, "the router of qnash up")
        a = cli_json("monitor", "--connect", ep, "--for", 0.5, "--timeout", 60)
        b = cli_json("monitor", "--connect", ep, "--for", 0.5)
        assert 0 <= a["round"] < b["round"] < 100000
        assert a["rounds"] == 100000 and a["mode"] == "lockstep" and a["dos"] == "delivered"
        assert a["players"] == [1, 2, 3, 4, 5] and a["saturations"] == [0] * 5
        assert b["error"] < a["error"] and b["theta"] < a["theta"] <= 1.0  # no DoS: it converges
        assert a["rounds_per_s"] > 0 and not b["finished"]
        assert {"coordinator", "jammer", "player/1"} <= set(b["present"])
        p = run_cli("monitor", "--connect", ep, "--once", "--for", 0.2)
        assert p.returncode == 0 and "round" in p.stdout and "/ 100000" in p.stdout
    finally:
        up.send_signal(signal.SIGINT)  # up stops every process it started
        assert up.wait(60) == 130


def test_monitor_with_no_run_says_so():
    ep = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([*QNASH, "router", "--listen", ep], cwd=ROOT,
                              stderr=subprocess.DEVNULL)
    try:
        p = run_cli("monitor", "--connect", ep, "--json", "--timeout", 1, "--run", "nobody")
        assert p.returncode == 1 and p.stdout == ""
        assert p.stderr.strip() == "qnash monitor: nothing from run 'nobody' within 1 s"
    finally:
        router.send_signal(signal.SIGTERM)
        router.wait(10)


def test_monitor_goes_where_the_run_file_says_once_it_comes(tmp_path):
    """The run file, read before `up` wrote its own, named another router (here: a stale
    file of a live router's pid); while nothing has come, the monitor looks again and goes
    to the run's router. (The same with 7447 someone else's: tests/test_terminal.py.)"""
    import json
    import os
    import time

    env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}
    other = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([*QNASH, "router", "--listen", other], cwd=ROOT,
                              stderr=subprocess.DEVNULL)
    files = tmp_path / "qnash"
    files.mkdir()
    stale = files / f"default.{router.pid}.json"
    stale.write_text(json.dumps({"run": "default", "endpoint": other, "pid": router.pid}))
    up = None
    try:
        mon = subprocess.Popen([*QNASH, "monitor", "--json", "--for", "0.5", "--timeout", "90"],
                               cwd=ROOT, env=env, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        time.sleep(3)  # it watches `other`, where nothing of the run comes
        assert mon.poll() is None
        stale.unlink()
        up = subprocess.Popen([*QNASH, "up", CONFIGS / "paper-nodos.toml", "--rounds", "100000",
                               "--out", tmp_path / "up.mcap"], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out, err = mon.communicate(timeout=120)
        assert mon.returncode == 0, err
        snap = json.loads(out)
        ep = router_endpoint(up.pid)
        assert ep is not None and ep != other and snap["endpoint"] == ep
        assert 0 <= snap["round"] < 100000 and snap["rounds"] == 100000
        assert f"qnash monitor: run 'default' is at {ep} (its run file): watching there" in err
    finally:
        if up is not None:
            up.send_signal(signal.SIGINT)
            up.wait(60)
        router.send_signal(signal.SIGTERM)
        router.wait(10)
