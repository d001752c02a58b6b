"""The recording's --out path is checked before anything runs: an existing file is not
overwritten without --force, the config is never overwritten, and a path that cannot be a
recording is one line and exit code 2, not a traceback after the processes have started."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from qnash.up import free_port
from tests.conftest import CONFIGS, ROOT, run_cli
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


# -- two writers, one file: taking the output is one step (qnash/outfile.py)

BUSY = "is being written by another qnash process"
MEANWHILE = "was written by another process meanwhile; pass --force"


def refused(p, path) -> str:
    """The loser of two writers: exit code 2 and one line naming the file. Which line
    depends on when the winner's finish fell: while the loser took OUT (busy), before it
    began (exists), or while it ran (the loser then finds OUT written meanwhile)."""
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    line = one_line(p)
    assert str(path) in line and any(w in line for w in (BUSY, "exists; pass --force",
                                                         MEANWHILE)), line
    return line


def finished(procs, timeout=600) -> list[subprocess.CompletedProcess]:
    done = []
    for argv, p in procs:
        out, err = p.communicate(timeout=timeout)
        done.append(subprocess.CompletedProcess(argv, p.returncode, out, err))
    return done


def popen(*args) -> tuple[list, subprocess.Popen]:
    argv = [sys.executable, "-m", "qnash", *map(str, args)]
    return argv, subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.DEVNULL,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def released_together(tmp_path, text: str, commands) -> list[subprocess.CompletedProcess]:
    """Each command (its config named CONFIG) started with a config of its own that is a
    named pipe, and both pipes written at the same instant once every command waits on its
    own: the commands go on from reading their config within a millisecond of each other,
    as two started by hand at the same moment would at best."""
    procs, fifos = [], []
    for n, argv in enumerate(commands):
        fifo = tmp_path / f"together{n}.toml"
        fifo.unlink(missing_ok=True)
        os.mkfifo(fifo)
        fifos.append(fifo)
        procs.append(popen(*[fifo if a == "CONFIG" else a for a in argv]))
    fds: list[int | None] = [None] * len(fifos)
    deadline = time.monotonic() + 60
    while None in fds:  # a pipe opens for writing only once its reader waits on it
        assert time.monotonic() < deadline, "the commands never read their config"
        for n, fifo in enumerate(fifos):
            if fds[n] is None:
                try:
                    fds[n] = os.open(fifo, os.O_WRONLY | os.O_NONBLOCK)
                except OSError as e:
                    assert e.errno == errno.ENXIO, e
        time.sleep(0.001)
    data = text.encode()
    for fd in fds:
        assert fd is not None
        os.set_blocking(fd, True)
    for fd in fds:  # both before either is closed: neither reader sees its EOF first
        assert os.write(fd, data) == len(data)
    for fd in fds:
        assert fd is not None
        os.close(fd)
    return finished(procs)


def one_wins(results, out) -> subprocess.CompletedProcess:
    """Exactly one exited 0; every other one was refused in one line; `out` verifies."""
    won = [p for p in results if p.returncode == 0]
    assert len(won) == 1, [(p.returncode, p.stderr[-300:]) for p in results]
    for p in results:
        if p is not won[0]:
            refused(p, out)
    v = verify(out)
    assert v.returncode == 0, v.stdout + v.stderr
    return won[0]


@pytest.mark.slow
def test_two_simulates_of_one_out_at_the_same_moment_one_wins(tmp_path):
    """Twenty times, beside two CPU hogs: exactly one of two `simulate --out F` started at
    the same moment writes F (the other is refused in one line, exit code 2), and F
    verifies. Before, each checked that F did not exist and then opened it: both wrote F."""
    from tests.test_trust import Hogs

    text = CONFIG.read_text()
    with Hogs(2, seconds=600):
        for attempt in range(20):
            out = tmp_path / f"sim{attempt}.mcap"
            results = released_together(tmp_path, text, [
                ["simulate", "CONFIG", "--rounds", 300, "--out", out, "--json"]] * 2)
            won = one_wins(results, out)
            assert json.loads(won.stdout)["rounds"] == 300


@pytest.mark.slow
def test_two_ups_of_one_out_at_the_same_moment_one_wins(tmp_path):
    """A few times, beside two CPU hogs: of two `qnash up --out F` started at once, one runs
    and records F, the other is refused in one line before it starts any process."""
    from tests.test_trust import Hogs

    with Hogs(2, seconds=900):
        for attempt in range(3):
            out = tmp_path / f"up{attempt}.mcap"
            results = finished([popen("up", CONFIG, "--rounds", 300, "--out", out, "--json")
                                for _ in range(2)], timeout=600)
            won = one_wins(results, out)
            assert json.loads(won.stdout.strip().splitlines()[-1])["rounds"] == 300
            loser = next(p for p in results if p is not won)
            assert "pids:" not in loser.stderr  # refused before anything was started


def wait_for_file(path, timeout=60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} never appeared"
        time.sleep(0.01)


@pytest.mark.slow
def test_force_does_not_take_a_file_another_qnash_is_writing(tmp_path):
    """--force overwrites a file, never one being written. A coordinator takes --out before
    it opens its session, and holds it while it waits for a router: meanwhile `simulate
    --out F` (with --force or not), `up --out F --force` and another `coordinator --out F
    --force` are each refused in one line (exit code 2); the first writer's F is whole."""
    out = tmp_path / "c.mcap"
    nobody = f"tcp/127.0.0.1:{free_port()}"
    first = popen("coordinator", CONFIG, "--rounds", 300, "--out", out, "--connect", nobody,
                  "--wait", 120)
    try:
        wait_for_file(out)
        for cmd in (["simulate", CONFIG, "--rounds", 300, "--force"],
                    ["simulate", CONFIG, "--rounds", 300],
                    ["up", CONFIG, "--rounds", 300, "--force"],
                    ["coordinator", CONFIG, "--rounds", 300, "--connect", nobody, "--force"]):
            p = run_cli(*cmd, "--out", out, "--json", timeout=120)
            assert BUSY in refused(p, out), cmd
            assert first[1].poll() is None, "the first writer is still waiting"
    finally:
        first[1].terminate()
        (res,) = finished([first])
    assert res.returncode == 130, res.stderr
    v = verify(out)
    assert v.returncode == 0 and v.stdout.startswith("verified 0 rounds of 300"), v.stdout


@pytest.mark.slow
@pytest.mark.parametrize("cmd", ["export", "recover"])
def test_two_exports_or_recovers_of_one_out(tmp_path, cmd):
    """Two exports (or recovers) of one OUT at once: one writes OUT, the other is refused in
    one line; and an OUT that another writer finished while one ran is not replaced
    without --force (it is with it)."""
    src = tmp_path / "src.mcap"
    p = run_cli("simulate", CONFIG, "--rounds", 4000, "--out", src)
    assert p.returncode == 0, p.stderr
    out = tmp_path / "out.mcap"
    flag = "--foxglove" if cmd == "export" else "-o"
    results = finished([popen(cmd, src, flag, out, "--json") for _ in range(2)])
    won = [r for r in results if r.returncode == 0]
    assert len(won) == 1, [(r.returncode, r.stderr) for r in results]
    refused(next(r for r in results if r.returncode != 0), out)
    assert not out.with_name(out.name + ".part").exists()
    if cmd == "recover":
        v = verify(out)
        assert v.returncode == 0, v.stdout + v.stderr
    whole = out.read_bytes()
    assert whole.startswith(b"\x89MCAP0\r\n") and whole.endswith(b"\x89MCAP0\r\n")

    # another writer finishes OUT while ours runs: ours does not replace it
    later = tmp_path / "later.mcap"
    for force in ([], ["--force"]):
        later.unlink(missing_ok=True)
        ours = popen(cmd, src, flag, later, *force)
        wait_for_file(later.with_name(later.name + ".part"))
        later.write_bytes(b"finished by someone else\n")
        (r,) = finished([ours])
        if force:
            assert r.returncode == 0, r.stderr
            assert later.read_bytes().startswith(b"\x89MCAP0\r\n")
        else:
            assert "written by another process meanwhile" in refused_line(r, later)
            assert later.read_bytes() == b"finished by someone else\n"
        assert not later.with_name(later.name + ".part").exists()


def refused_line(p, path) -> str:
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    line = one_line(p)
    assert str(path) in line, line
    return line
