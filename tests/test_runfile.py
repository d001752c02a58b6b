"""Where monitor and replay find this machine's `qnash up` of a run: a file per run and
router; two runs of one name are both named, never one picked silently."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from qnash import runfile


@pytest.fixture
def here(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    return tmp_path / "qnash"


def put(here, run: str, endpoint: str, pid: int) -> None:
    here.mkdir(exist_ok=True)
    (here / f"{run}.{pid}.json").write_text(json.dumps({"run": run, "endpoint": endpoint,
                                                        "pid": pid}))


def test_one_run_is_found_and_removed_by_its_own_router(here):
    runfile.write("default", "tcp/127.0.0.1:7447")
    assert runfile.find("default") == "tcp/127.0.0.1:7447"
    assert runfile.find("other") is None
    runfile.remove("default", "tcp/127.0.0.1:7447")
    assert runfile.find("default") is None and not here.exists()


def test_two_runs_of_one_name_are_both_named(here):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        runfile.write("default", "tcp/127.0.0.1:7447")
        put(here, "default", "tcp/127.0.0.1:40001", sleeper.pid)
        put(here, "default", "tcp/127.0.0.1:40002", 2**22 + 12345)  # no such process: ignored
        put(here, "default.x", "tcp/127.0.0.1:40003", sleeper.pid)  # another name
        assert sorted(runfile.live("default")) == sorted(
            [("tcp/127.0.0.1:7447", os.getpid()), ("tcp/127.0.0.1:40001", sleeper.pid)])
        with pytest.raises(runfile.SeveralRuns) as e:
            runfile.find("default")
        said = str(e.value)
        assert said.startswith("2 runs named 'default' on this machine: ")
        assert "tcp/127.0.0.1:7447" in said and "--connect ENDPOINT" in said
        assert f"tcp/127.0.0.1:40001 (router pid {sleeper.pid})" in said and "40002" not in said
        assert runfile.find("default.x") == "tcp/127.0.0.1:40003"
        runfile.remove("default", "tcp/127.0.0.1:7447")  # ours only
        assert runfile.find("default") == "tcp/127.0.0.1:40001"
    finally:
        sleeper.kill()
        sleeper.wait()


def test_monitor_and_replay_name_both_runs_in_one_line(here, tmp_path):
    from tests.conftest import CONFIGS, one_line_exit_2, run_cli

    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        put(here, "default", "tcp/127.0.0.1:40001", sleeper.pid)
        put(here, "default", "tcp/127.0.0.1:40002", os.getpid())
        env = {**os.environ, "XDG_RUNTIME_DIR": str(tmp_path)}
        line = one_line_exit_2(run_cli("monitor", "--once", env=env, timeout=60),
                               "qnash monitor: 2 runs named 'default' on this machine",
                               "tcp/127.0.0.1:40001", "tcp/127.0.0.1:40002")
        assert "--connect" in line
        rec = tmp_path / "r.mcap"
        assert run_cli("simulate", CONFIGS / "paper.toml", "--rounds", 20, "--out", rec,
                       env=env).returncode == 0
        one_line_exit_2(run_cli("replay", rec, env=env, timeout=60),
                        "qnash replay: 2 runs named 'default'")
    finally:
        sleeper.kill()
        sleeper.wait()
