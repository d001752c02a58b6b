"""README's five-minute tour, as a new user types it: every shell block of the tour, in
order, at a terminal, in a folder holding only configs/ (the quick start's `qnash up`
first), and the Python block as a script. What README quotes from the screen (the summary,
replay --verify's line) must be what the screen shows."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_terminal import Screen, assert_clean, at_terminal, press_ctrl_c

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
    """block at a terminal, Ctrl-C typed once the screen shows `seen`, then what README says
    next (`kill %1 %2`: its background jobs); the exit code is the block's last command's."""
    script = f"{block.rstrip()}\nrc=$?\nkill %1 %2 2>/dev/null\nwait\nexit $rc\n"
    raw, status = press_ctrl_c(["bash", "-c", script], lambda got: seen in got, within,
                               cwd, shell_env())
    screen = Screen(raw.decode("utf-8", "replace"))
    assert b"\x03" in raw, f"the screen never showed {seen!r}:\n{screen}"
    assert status is not None, screen
    return os.waitstatus_to_exitcode(status), screen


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
