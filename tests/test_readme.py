"""README's five-minute tour, as a new user types it: every shell block of the tour, in
order, at a terminal, in a folder holding only configs/ (the quick start's `qnash up`
first), and the Python block as a script. What README quotes from the screen (the summary,
replay --verify's line) must be what the screen shows."""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_terminal import Screen, _reap, assert_clean, at_terminal, spawn

ROOT = Path(__file__).resolve().parent.parent
README = (ROOT / "README.md").read_text()
TOUR = README.split("## A five-minute tour", 1)[1].split("\n## ", 1)[0]
BIN = Path(sys.executable).parent  # the venv's `qnash`, as README's install puts it on PATH


def blocks(lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", TOUR, re.S)


def shell_env() -> dict[str, str]:
    return {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}"}


def in_bash(block: str, cwd: Path, timeout: float) -> tuple[int, Screen]:
    return at_terminal(["bash", "-e", "-c", block], timeout, cwd=cwd, env=shell_env())


def with_ctrl_c(block: str, cwd: Path, seen: bytes, within: float) -> tuple[int, Screen]:
    """block at a terminal; Ctrl-C typed once the screen shows `seen`; then every process
    the block left (its background jobs) is stopped, by the block's process group."""
    pid, fd = spawn(["bash", "-c", block], cwd, shell_env())
    raw, status, pressed = b"", None, False
    try:
        deadline = time.monotonic() + within
        while time.monotonic() < deadline and status is None:
            if select.select([fd], [], [], 0.1)[0]:
                try:
                    raw += os.read(fd, 65536)
                except OSError:
                    break
            if not pressed and seen in raw:
                os.write(fd, b"\x03")
                pressed = True
            status = _reap(pid, 0)
        status = status if status is not None else _reap(pid, 30)
    finally:
        for sig in (signal.SIGTERM, signal.SIGKILL):  # the block's jobs: ours, by group
            try:
                os.killpg(pid, sig)
            except ProcessLookupError:
                break
            time.sleep(1.0)
        if status is None:
            status = _reap(pid, 10)
        os.close(fd)
    assert pressed, f"the screen never showed {seen!r}:\n{Screen(raw.decode('utf-8', 'replace'))}"
    assert status is not None
    return os.waitstatus_to_exitcode(status), Screen(raw.decode("utf-8", "replace"))


@pytest.mark.slow
def test_the_tour_works_as_written(tmp_path):
    shutil.copytree(ROOT / "configs", tmp_path / "configs")
    # the quick start's run (README's first command, without its `pip install .`)
    first = re.search(r"```sh\npip install \. && (qnash up [^\n]+)\n```", README)
    assert first, "README's first command"
    rc, screen = in_bash(first[1], tmp_path, 600)
    assert_clean(rc, screen)
    # the summary README quotes is the screen's, line for line (its "..." aside)
    (quoted,) = re.findall(r"```text\n(.*?)```", TOUR, re.S)
    for line in quoted.splitlines():
        if line.strip() != "...":
            assert line.rstrip() in screen.lines, (line, screen.lines)

    sh = blocks("sh")
    assert [b.split()[1] for b in sh] == ["report", "info", "router", "sweep", "export"], sh
    report, verify, replay, sweep, export = sh
    for block, timeout in ((report, 300), (verify, 300)):
        rc, screen = in_bash(block, tmp_path, timeout)
        assert_clean(rc, screen)
    assert (tmp_path / "runs" / "report" / "fig1.png").exists()
    said = re.search(r"`(verified \d+ rounds \([^`]*\))`", TOUR)
    assert said and said[1] in screen.lines, (said, screen.lines)

    # the block's router takes the default port: another's there would get the replay
    from qnash.up import listening
    deadline = time.monotonic() + 60
    while listening(7447) and time.monotonic() < deadline:
        time.sleep(1)
    assert not listening(7447), "something else holds tcp/127.0.0.1:7447"
    rc, screen = with_ctrl_c(replay, tmp_path, b"rounds/s", 120)
    assert not [ln for ln in screen.lines if "taken" in ln], screen
    assert "Traceback" not in screen, screen
    assert rc == 130, (rc, screen)
    assert any("DoS" in ln for ln in screen.lines), screen

    for block in (sweep, export):
        rc, screen = in_bash(block, tmp_path, 600)
        assert_clean(rc, screen)
    assert (tmp_path / "runs" / "gamma1" / "error_final.png").exists()
    assert (tmp_path / "runs" / "paper.foxglove.mcap").exists()

    (python,) = blocks("python")
    p = subprocess.run([sys.executable, "-c", python], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert re.fullmatch(r"[\d.e-]+ \[.*\]\n", p.stdout), p.stdout
