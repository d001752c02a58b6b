"""The recording's --out path is checked before anything runs: an existing file is not
overwritten without --force, the config is never overwritten, and a path that cannot be a
recording is one line and exit code 2, not a traceback after the processes have started."""

from __future__ import annotations

import shutil
import time

import pytest

from qnash.coordinator.up import free_port
from tests.conftest import CONFIGS, run_cli
from tests.emulation import verify

CONFIG = CONFIGS / "paper-nodos.toml"


def one_line(p) -> str:
    assert "Traceback" not in p.stderr + p.stdout, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, p.stderr
    assert p.stdout == "", p.stdout
    return lines[0]


@pytest.mark.slow
def test_up_refuses_an_existing_out_file_unless_forced(tmp_path):
    x = tmp_path / "x.mcap"
    precious = b"a file the user cares about\n" * 100
    x.write_bytes(precious)
    p = run_cli("up", CONFIG, "--rounds", 300, "--out", x, timeout=120)
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert str(x) in line and "--force" in line, line
    assert x.read_bytes() == precious

    p = run_cli("up", CONFIG, "--rounds", 300, "--out", x, "--force", timeout=300)
    assert p.returncode == 0, p.stderr
    assert x.read_bytes() != precious and x.read_bytes()[:8] == b"\x89MCAP0\r\n"
    v = verify(x)
    assert v.returncode == 0 and v.stdout.startswith("verified 300 rounds"), v.stdout + v.stderr


def test_up_refuses_to_write_over_its_config(tmp_path):
    cfg = tmp_path / "mine.toml"
    shutil.copy(CONFIG, cfg)
    before = cfg.read_bytes()
    p = run_cli("up", cfg, "--rounds", 300, "--out", cfg, timeout=120)
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert str(cfg) in line and "config" in line, line
    assert cfg.read_bytes() == before
    # nor through a symlink to it, even with --force
    link = tmp_path / "run.mcap"
    link.symlink_to(cfg)
    p = run_cli("up", cfg, "--rounds", 300, "--out", link, "--force", timeout=120)
    assert p.returncode == 2, p.stderr
    one_line(p)
    assert cfg.read_bytes() == before


def test_up_refuses_a_directory(tmp_path):
    d = tmp_path / "out"
    d.mkdir()
    p = run_cli("up", CONFIG, "--rounds", 300, "--out", d, timeout=120)
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert str(d) in line and "directory" in line, line
    assert list(d.iterdir()) == []


def test_up_refuses_a_path_it_cannot_write():
    p = run_cli("up", CONFIG, "--rounds", 300, "--out", "/proc/qnash.mcap", timeout=120)
    assert p.returncode in (1, 2), p.stderr
    line = one_line(p)
    assert "/proc/qnash.mcap" in line, line


def test_coordinator_refuses_an_existing_out_file_before_opening_a_session(tmp_path):
    x = tmp_path / "x.mcap"
    x.write_bytes(b"keep me")
    nobody = f"tcp/127.0.0.1:{free_port()}"  # no router there: only the check can end it fast
    t0 = time.monotonic()
    p = run_cli("coordinator", CONFIG, "--rounds", 300, "--out", x, "--connect", nobody,
                timeout=60)
    took = time.monotonic() - t0
    assert p.returncode == 2, p.stderr
    line = one_line(p)
    assert str(x) in line and "--force" in line, line
    assert took < 10, f"{took:.1f} s: it waited for a router before checking --out"
    assert x.read_bytes() == b"keep me"
