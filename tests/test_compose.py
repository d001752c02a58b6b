"""docker-compose.yml for real: seven containers (coordinator + jammer + 5 players) over a
Zenoh router must end in exactly the state the in-process simulator computes.

Runs .ci/docker.sh (installs docker.io, starts a private dockerd, builds offline). Skips
where that cannot work (not root, no apt-get, no engine) unless CI=true, where it fails.
Deselect with `-m "not docker"`.
"""
import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / ".ci" / "docker.sh"
ROUNDS = 2000
CANNOT_RUN = 77  # docker.sh's exit code for "this machine cannot run it"

pytestmark = [pytest.mark.docker, pytest.mark.slow]


def not_here(reason: str) -> None:
    """Skip, but fail in CI: there a skipped deployment test would hide a broken one."""
    if os.environ.get("CI") == "true":
        pytest.fail(f"compose test cannot run in CI: {reason}")
    pytest.skip(reason)


def compose_summary(runs: Path) -> tuple[Path, dict]:
    mcaps = sorted(runs.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
    assert mcaps, f"no MCAP in {runs}"
    with mcaps[-1].open("rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "qnash.summary":
                return mcaps[-1], json.loads(m.metadata["json"])
    raise AssertionError(f"no qnash.summary metadata in {mcaps[-1]}")


# the paper's game, and a python game whose module every container reads from the mounted
# ./games (the second run reuses the image: about 20 s)
@pytest.mark.parametrize("config", ["configs/paper-nodos.toml", "configs/cournot.toml"])
def test_compose_matches_simulate(tmp_path, config):
    if os.geteuid() != 0:
        not_here("needs root: installs docker.io and runs its own dockerd")
    if not shutil.which("apt-get") and not (shutil.which("dockerd") and shutil.which("docker-compose")
                                            and shutil.which("debootstrap")):
        not_here("no apt-get to install docker.io, docker-compose, debootstrap")

    runs = tmp_path / "runs"
    with socket.socket() as s:  # the coordinator's published port: a free one, not 7447
        s.bind(("127.0.0.1", 0))
        host_port = s.getsockname()[1]
    env = {**os.environ, "QNASH_CONFIG": config, "QNASH_ROUNDS": str(ROUNDS),
           "QNASH_RUNS_DIR": str(runs), "QNASH_HOST_PORT": str(host_port)}
    p = subprocess.run(["bash", str(SCRIPT)], cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                       capture_output=True, text=True, timeout=1500)
    if p.returncode == CANNOT_RUN:
        not_here(p.stderr.strip().splitlines()[-1])
    assert p.returncode == 0, f"docker.sh exited {p.returncode}\n{p.stderr[-4000:]}"

    mcap, got = compose_summary(runs)
    sim = subprocess.run([sys.executable, "-m", "qnash", "simulate", config, "--rounds",
                          str(ROUNDS), "--json"], cwd=ROOT, capture_output=True, text=True,
                         timeout=600)
    assert sim.returncode == 0, sim.stderr
    want = json.loads(sim.stdout)
    assert got["rounds"] == ROUNDS
    for key in ("x_final", "theta_final", "successful_rounds"):
        assert got[key] == want[key], key
    # The summary the script printed is the one in the MCAP.
    assert json.loads(p.stdout.strip().splitlines()[-1])["x_final"] == want["x_final"]
    # and the recording is whole, verified on the host (a python game's module found here
    # by its digest, though the containers named /app/configs)
    v = subprocess.run([sys.executable, "-m", "qnash", "replay", str(mcap), "--verify"],
                       cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert v.returncode == 0 and v.stdout.startswith(f"verified {ROUNDS} rounds"), \
        v.stdout + v.stderr
