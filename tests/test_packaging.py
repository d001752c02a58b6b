"""The roles install under qnash (qnash.players, qnash.jammer, qnash.coordinator,
qnash.traces), never as generic top-level names; a source tree also runs uninstalled."""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile

import pytest

from tests.conftest import ROOT

ROLES = ("players", "jammer", "coordinator", "traces")


def test_a_source_tree_uses_its_own_roles(tmp_path):
    """`python -m qnash` in a copy of the repository: the copy's folders, not an installed
    qnash's, and a run works."""
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(".git", "*.egg-info", "runs",
                                                             "__pycache__", "wheels"))
    probe = "import qnash.players.game as g, qnash.traces.trace as t; print(g.__file__, t.__file__)"
    p = subprocess.run([sys.executable, "-c", probe], cwd=src, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == [str(src / "players" / "game.py"), str(src / "traces" / "trace.py")]
    p = subprocess.run([sys.executable, "-m", "qnash", "simulate", "configs/paper-nodos.toml",
                        "--rounds", "50", "--json"], cwd=src, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and '"rounds": 50' in p.stdout, p.stderr


@pytest.mark.slow
def test_the_wheel_holds_only_qnash(tmp_path):
    """A wheel built from the tree has one top-level package; installed in a venv, `qnash`
    runs from anywhere and `import players` is not a thing it brought."""
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                        str(tmp_path / "whl"), str(ROOT)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    (wheel,) = (tmp_path / "whl").glob("qnash-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"qnash", wheel.name.split("-py")[0] + ".dist-info"}
    assert all(any(n.startswith(f"qnash/{r}/") for n in names) for r in ROLES)
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True,
                   timeout=120)
    py = venv / "bin" / "python"
    p = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    for r in ROLES:
        assert not (tmp_path / site / r).exists()
    p = subprocess.run([str(venv / "bin" / "qnash"), "simulate", str(ROOT / "configs" / "paper-nodos.toml"),
                        "--rounds", "50", "--json"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and '"rounds": 50' in p.stdout, p.stderr
    probe = "import qnash.players as p; print(p.__file__)"
    p = subprocess.run([str(py), "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60)
    assert p.stdout.strip().startswith(site), (p.stdout, site)
