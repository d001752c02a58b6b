"""The roles install under qnash (qnash.players, qnash.jammer, qnash.coordinator,
qnash.traces), never as generic top-level names; a source tree also runs uninstalled."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import zipfile

import pytest

from tests.conftest import ROOT

ROLES = ("players", "jammer", "coordinator", "simulator", "traces")


def test_a_source_tree_uses_its_own_roles(tmp_path):
    """`python -m qnash` in a copy of the repository: the copy's folders, not an installed
    qnash's, and a run works."""
    src = tmp_path / "src"
    shutil.copytree(ROOT, src, symlinks=True,  # qnash/players & co. stay symlinks, as in git
                    ignore=shutil.ignore_patterns(".git", "*.egg-info", "runs", "__pycache__",
                                                  "wheels", ".venv", "node_modules"))
    probe = "import qnash.players.game as g, qnash.traces.trace as t; print(g.__file__, t.__file__)"
    p = subprocess.run([sys.executable, "-c", probe], cwd=src, capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 0, p.stderr
    found = [pathlib.Path(f) for f in p.stdout.split()]
    assert found == [src / "qnash" / "players" / "game.py", src / "qnash" / "traces" / "trace.py"]
    assert [f.resolve() for f in found] == [src / "players" / "game.py", src / "traces" / "trace.py"]
    p = subprocess.run([sys.executable, "-m", "qnash", "simulate", "configs/paper-nodos.toml",
                        "--rounds", "50", "--json"], cwd=src, capture_output=True, text=True,
                       timeout=120)
    assert p.returncode == 0 and '"rounds": 50' in p.stdout, p.stderr


def modules() -> set[str]:
    """Every module of the code as the wheel names it: qnash/*.py and qnash/<role>/*.py."""
    out = {f"qnash/{p.relative_to(ROOT / 'qnash')}" for p in (ROOT / "qnash").glob("*.py")}
    return out | {f"qnash/{r}/{p.name}" for r in ROLES for p in (ROOT / r).glob("*.py")}


def test_each_role_is_a_symlink_in_qnash():
    """The layout every tool reads without help: qnash/<role> -> ../<role>."""
    for r in ROLES:
        link = ROOT / "qnash" / r
        assert link.is_symlink() and os.readlink(link) == f"../{r}", r


@pytest.mark.slow
def test_the_wheel_holds_only_qnash(tmp_path):
    """A wheel built from the tree has one top-level package; installed in a venv, `qnash`
    runs from anywhere and `import players` is not a thing it brought. Built from a copy
    of the tree: setuptools leaves build/ and *.egg-info where it builds, which the checkout
    must not gain (pyright, at an editor and in the test below, would read build/ too)."""
    tree = tmp_path / "tree"
    shutil.copytree(ROOT, tree, symlinks=True, ignore=shutil.ignore_patterns(
        ".git", "node_modules", "build", "*.egg-info", "__pycache__", ".hypothesis",
        ".pytest_cache", ".mypy_cache", ".ruff_cache"))
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "-w",
                        str(tmp_path / "whl"), str(tree)], capture_output=True, text=True,
                       timeout=600)
    assert p.returncode == 0, p.stderr
    (wheel,) = (tmp_path / "whl").glob("qnash-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert {n.split("/")[0] for n in names} == {"qnash", wheel.name.split("-py")[0] + ".dist-info"}
    assert {n for n in names if n.endswith(".py")} == modules()
    assert "qnash/py.typed" in names  # the API's types reach a user's mypy and editor
    # the sdist carries them too (as files: a symlink does not survive every unpacker)
    sdist = tmp_path / "sdist"
    p = subprocess.run([sys.executable, "-c", "import sys; from setuptools import build_meta; "
                        f"build_meta.build_sdist({str(sdist)!r})"], cwd=tree,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    (tgz,) = sdist.glob("qnash-*.tar.gz")
    with tarfile.open(tgz) as t:
        members = t.getmembers()
    top = members[0].name.split("/")[0]
    held = {m.name.removeprefix(top + "/") for m in members if m.isfile()}
    assert modules() <= held
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    # the dependencies from the suite's own environment (a venv of its own on a fresh
    # machine, whose base Python has none), after the venv's own site-packages: a .pth line
    # adds a folder without running that folder's .pth files, so the suite's editable qnash
    # stays out
    site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                          capture_output=True, text=True, check=True).stdout.strip()
    outer = {sysconfig.get_path("purelib"), sysconfig.get_path("platlib")}
    (pathlib.Path(site) / "_suite_deps.pth").write_text("\n".join(sorted(outer)) + "\n")
    p = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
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
    probe = ("import qnash; r = qnash.simulate(qnash.load_config(%r), rounds=20); "
             "print(r.x.shape)" % str(ROOT / "configs" / "paper-nodos.toml"))
    p = subprocess.run([str(py), "-c", probe], cwd=tmp_path, capture_output=True, text=True,
                       timeout=60)
    assert p.stdout.strip() == "(21, 5)", p.stderr  # the API, installed


def _declared() -> set[str]:
    """The distributions pyproject.toml declares: dependencies and every extra (normalized)."""
    import re
    import tomllib

    proj = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(proj["dependencies"])
    for extra in proj.get("optional-dependencies", {}).values():
        reqs += extra
    out = set()
    for r in reqs:
        out.add(re.split(r"[\s<>=!~;\[(]", r.strip(), maxsplit=1)[0])
        m = re.search(r"\[([^\]]*)\]", r)  # dask[distributed]: the extra's own distribution
        out |= set(m.group(1).split(",")) if m else set()
    return {re.sub(r"[-_.]+", "-", d).lower() for d in out}


def test_every_import_is_declared():
    """Every module the code, the tests and the benchmarks import is the standard library's,
    this project's, or a distribution pyproject.toml declares: one this machine merely has
    would pass here and fail on a fresh one (README's test command, `.ci/run`'s venv)."""
    import ast
    import importlib.metadata as md
    import re

    declared = _declared()
    dists = md.packages_distributions()
    local = {p.name for p in ROOT.iterdir() if p.is_dir()} | {p.stem for p in ROOT.glob("*.py")}
    bad = []
    sources = []
    for top, dirs, files in os.walk(ROOT):  # pruned: .venv, .git, node_modules are not ours
        dirs[:] = [d for d in dirs if not d.startswith(".")
                   and d not in ("node_modules", "build", "wheels", "runs")]
        sources += [pathlib.Path(top, f) for f in files if f.endswith(".py")]
    for path in sorted(sources):
        rel = path.relative_to(ROOT)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                mods = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                mods = [node.module]
            else:
                continue
            for m in mods:
                top = m.split(".")[0]
                if top in sys.stdlib_module_names or top in local or top == "__future__":
                    continue
                owners = {re.sub(r"[-_.]+", "-", d).lower() for d in dists.get(top, ())}
                if not owners & declared:
                    bad.append(f"{rel}:{node.lineno} imports {top} "
                               f"({', '.join(sorted(owners)) or 'not installed'})")
    assert not bad, "undeclared in pyproject.toml:\n" + "\n".join(bad)


PYRIGHT = ROOT / "tests" / "node" / "node_modules" / ".bin" / "pyright"


@pytest.mark.slow  # ~2 min: pyright reads the whole tree
def test_an_editor_resolves_every_import():
    """pyright (the engine of VS Code's Pylance), in its basic mode, on this checkout as
    README installs it: no import unresolved. Before the symlinks, qnash.players & co. were
    found only through package-dir and an import hook, and 142 imports showed red."""
    if not PYRIGHT.exists():
        pytest.skip("tests/node has no node_modules: run `npm ci` in tests/node (.ci/run does)")
    p = subprocess.run([str(PYRIGHT), "--pythonpath", sys.executable, "--outputjson", "."],
                       cwd=ROOT, capture_output=True, text=True, timeout=900)
    found = json.loads(p.stdout)
    assert found["summary"]["filesAnalyzed"] > 50, found["summary"]
    said = ("could not be resolved", "is not a known attribute of module")
    unresolved = [f"{pathlib.Path(d['file']).relative_to(ROOT)}:{d['range']['start']['line'] + 1}"
                  f": {d['message']}" for d in found["generalDiagnostics"]
                  if any(w in d["message"] for w in said)]
    assert unresolved == []
