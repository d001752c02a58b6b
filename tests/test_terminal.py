"""The CLI as a person runs it: at a real pseudo-terminal, not through pipes.

A progress bar, a colour console or a library that swaps stdout only misbehaves when stdout
and stderr are a tty, so every test here starts the command under `pty.fork()` and reads
what would be on the screen: the exit code, the lines, and never a traceback.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import pty
import re
import select
import signal
import socket
import struct
import subprocess
import termios
import time
from pathlib import Path
from typing import NamedTuple

import pytest

from qnash.up import free_port, listening
from tests.conftest import CONFIGS, ROOT, run_cli
from tests.emulation import QNASH, alive, children, start, stop, verify, wait_for

CONFIG = CONFIGS / "paper-nodos.toml"
ROWS, COLS = 24, 80  # the classic terminal

# CSI (colours, cursor moves, erase), OSC (titles, links) and the two-byte escapes
_ANSI = re.compile(r"\x1b\[[0-?]*[ -/]*[@-~]|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)|\x1b[()][0-9A-Za-z]"
                   r"|\x1b[=>78]")


def strip_ansi(raw: str) -> str:
    return _ANSI.sub("", raw).replace("\r\n", "\n")


_TOKEN = re.compile(r"\x1b\[([0-?]*)[ -/]*([@-~])|\x1b\][^\x07\x1b]*(?:\x07|\x1b\\)|\x1b[()]?.|"
                    r"[\r\n\b\t]|[^\x1b\r\n\b\t]+", re.S)


def render(raw: str) -> list[str]:
    """The lines left on a terminal (of unbounded width and scrollback) after it has shown
    raw: carriage returns, cursor moves up and down and line erases applied, as they are by
    rich's progress bar, which redraws itself in place and erases itself at the end."""
    rows: list[list[str]] = [[]]
    r = c = 0
    for m in _TOKEN.finditer(raw):
        tok = m.group(0)
        if m.group(2):  # CSI
            args = [int(a) if a.isdigit() else 0 for a in m.group(1).split(";")]
            n = max(args[0], 1)
            op = m.group(2)
            if op == "A":
                r = max(r - n, 0)
            elif op in "BE":
                r += n
                c = 0 if op == "E" else c
            elif op == "C":
                c += n
            elif op == "D":
                c = max(c - n, 0)
            elif op == "G":
                c = n - 1
            elif op in "KJ":
                while r >= len(rows):
                    rows.append([])
                row, how = rows[r], args[0]
                if how == 0:
                    del row[c:]
                elif how == 1:
                    row[:c + 1] = [" "] * min(c + 1, len(row))
                else:
                    row.clear()
                if op == "J" and how == 0:
                    del rows[r + 1:]
                elif op == "J" and how == 2:
                    rows = [[] for _ in rows]
        elif tok.startswith("\x1b"):
            continue  # colours are CSI 'm' above; anything else moves nothing we look at
        elif tok == "\r":
            c = 0
        elif tok == "\n":
            r += 1
        elif tok == "\b":
            c = max(c - 1, 0)
        elif tok == "\t":
            c = (c // 8 + 1) * 8
        else:
            while r >= len(rows):
                rows.append([])
            row = rows[r]
            if len(row) < c:
                row.extend(" " * (c - len(row)))
            row[c:c + len(tok)] = tok
            c += len(tok)
    return ["".join(row).rstrip() for row in rows]


class Screen(str):
    """What a command wrote at the terminal, ANSI escapes stripped (all of it: also what
    was later drawn over); .lines: the non-blank lines left on the screen at the end."""

    lines: list[str]

    def __new__(cls, raw: str):
        s = super().__new__(cls, strip_ansi(raw))
        s.lines = [ln for ln in render(raw) if ln.strip()]
        return s


def _env(env: dict | None) -> dict:
    e = dict(os.environ if env is None else env)
    e["TERM"] = e.get("TERM") if e.get("TERM") not in (None, "", "dumb") else "xterm-256color"
    for k in ("COLUMNS", "LINES", "NO_COLOR", "QNASH_RUN", "QNASH_CONFIG", "QNASH_ROUNDS"):
        e.pop(k, None)  # a person's shell sets none of these
    return e


def spawn(argv, cwd=ROOT, env: dict | None = None, cols: int = COLS) -> tuple[int, int]:
    """argv on a new pseudo-terminal of ROWS x cols (its stdin, stdout, stderr and
    controlling terminal): (pid, the terminal's master fd)."""
    argv = [str(a) for a in argv]
    env = _env(env)
    pid, fd = pty.fork()
    if pid == 0:  # the child: nothing here may return into pytest
        try:
            os.chdir(cwd)
            os.execvpe(argv[0], argv, env)
        finally:
            os._exit(127)
    fcntl.ioctl(fd, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, cols, 0, 0))
    return pid, fd


def at_terminal(argv, timeout: float, cwd=ROOT, env: dict | None = None,
                cols: int = COLS) -> tuple[int, Screen]:
    """Run argv with a pseudo-terminal as its stdin, stdout and stderr (and controlling
    terminal); (exit code, what it wrote with the ANSI escapes stripped, whose .lines are
    what is left on the screen). Past `timeout`
    seconds the child is interrupted, then killed (by pid), and the test fails with what
    was on the screen so far."""
    pid, fd = spawn(argv, cwd, env, cols)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout
    status = None
    try:
        while time.monotonic() < deadline:
            r, _, _ = select.select([fd], [], [], min(max(deadline - time.monotonic(), 0), 1.0))
            if not r:
                continue
            try:
                data = os.read(fd, 65536)
            except OSError as e:
                if e.errno == errno.EIO:  # Linux: every slave end is closed
                    break
                raise
            if not data:
                break
            chunks.append(data)
        status = _reap(pid, max(deadline - time.monotonic(), 0) + 5)
        if status is None:  # overran: Ctrl-C first (qnash up then stops what it started)
            for sig in (signal.SIGINT, signal.SIGKILL):
                os.kill(pid, sig)
                if _reap(pid, 10) is not None:
                    break
    finally:
        os.close(fd)
    text = Screen(b"".join(chunks).decode("utf-8", "replace"))
    if status is None:
        raise AssertionError(f"{' '.join(argv)} ran over {timeout} s at a terminal; the "
                             f"screen so far:\n{text}")
    return os.waitstatus_to_exitcode(status), text


class Pressed(NamedTuple):
    """What `ctrl_c_at_terminal` saw: the exit code, the screen, how long after the Ctrl-C
    the terminal closed, and the pid (its process group's too)."""
    rc: int
    screen: Screen
    after: float | None
    pid: int


def ctrl_c_at_terminal(argv, when, within: float = 120, cwd=ROOT,
                       seen: bytes = b"") -> Pressed:
    """Run argv at a terminal and press Ctrl-C once when() is true and the screen so far
    shows `seen` (the terminal sends SIGINT to the foreground group, as for a person); past
    `within` s, or 30 s after the press, its process group is interrupted, then killed (by
    pid), and the test fails."""
    pid, fd = spawn(argv, cwd)
    chunks: list[bytes] = []
    pressed = status = after = None
    deadline = time.monotonic() + within
    try:
        while time.monotonic() < deadline:
            if pressed is None and seen in b"".join(chunks) and when():
                os.write(fd, b"\x03")  # Ctrl-C
                pressed = time.monotonic()
                deadline = min(deadline, pressed + 30)
            r, _, _ = select.select([fd], [], [], 0.05)
            if not r:
                continue
            try:
                data = os.read(fd, 65536)
            except OSError as e:
                if e.errno == errno.EIO:  # every slave end closed: it has gone
                    break
                raise
            if not data:
                break
            chunks.append(data)
        if pressed is not None:  # the screen closed: the command and its children left
            after = time.monotonic() - pressed
        status = _reap(pid, 10)
    finally:
        if status is None:
            for sig in (signal.SIGINT, signal.SIGKILL):
                try:
                    os.killpg(pid, sig)
                except ProcessLookupError:
                    pass
                if (status := _reap(pid, 10)) is not None:
                    break
        os.close(fd)
    screen = Screen(b"".join(chunks).decode("utf-8", "replace"))
    assert pressed is not None, f"the moment to press Ctrl-C never came; the screen:\n{screen}"
    assert status is not None
    return Pressed(os.waitstatus_to_exitcode(status), screen, after, pid)


def press_ctrl_c(argv, ready, within: float, cwd=ROOT,
                 env: dict | None = None) -> tuple[bytes, int | None]:
    """argv at a terminal; Ctrl-C typed once ready(what the screen got so far) is true, then
    up to 30 s for it to end: (the raw screen, Ctrl-C as b"\\x03" where it was typed; the
    wait status, None if it did not end: then it was killed, by pid). Whatever it left
    running in its process group (a shell's background jobs) is killed at the end."""
    pid, fd = spawn(argv, cwd, env)
    raw, status = b"", None
    try:
        deadline = time.monotonic() + within
        while time.monotonic() < deadline and status is None:
            if select.select([fd], [], [], 0.1)[0]:
                try:
                    raw += os.read(fd, 65536)
                except OSError:
                    break
            if b"\x03" not in raw and ready(raw):
                os.write(fd, b"\x03")  # Ctrl-C, as typed
                raw += b"\x03"
            status = _reap(pid, 0)
        status = status if status is not None else _reap(pid, 30)
    finally:
        if status is None:
            os.kill(pid, signal.SIGKILL)
            _reap(pid, 10)
        try:
            os.killpg(pid, signal.SIGKILL)  # its group: ours, by the leader's pid
        except ProcessLookupError:
            pass
        os.close(fd)
    return raw, status


def _reap(pid: int, within: float) -> int | None:
    """The wait status of child pid once it has exited, or None if it runs past `within` s."""
    end = time.monotonic() + within
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            return status
        if time.monotonic() >= end:
            return None
        time.sleep(0.05)


def qnash(*args) -> list[str]:
    return [*QNASH, *map(str, args)]


def assert_clean(rc: int, text: str, want: int = 0) -> None:
    assert "Traceback" not in text, text
    assert rc == want, f"exit code {rc}, screen:\n{text}"


def assert_summary(text: str, rounds: int) -> None:
    lines = text.lines
    assert any(re.fullmatch(rf"\s*successful rounds\s+{rounds}", ln) for ln in lines), text
    assert any(re.fullmatch(rf"\s*rounds\s+{rounds}", ln) for ln in lines), text
    assert any(ln.strip().startswith("||x - x*||") for ln in lines), text


def assert_verifies(mcap: Path, rounds: int | None = None) -> None:
    p = verify(mcap)
    assert p.returncode == 0, p.stdout + p.stderr
    if rounds is not None:
        assert p.stdout.startswith(f"verified {rounds} rounds"), p.stdout


# -- the emulation at a terminal ------------------------------------------------------------

@pytest.mark.slow
def test_up_at_a_terminal(tmp_path):
    """The README's first command, as a new user types it."""
    out = tmp_path / "a.mcap"
    rc, text = at_terminal(qnash("up", CONFIG, "--rounds", 1500, "--out", out), 300)
    assert_clean(rc, text)
    assert_summary(text, 1500)
    codes = [ln for ln in text.lines if ln.strip().startswith("exit codes")]
    assert len(codes) == 1, text
    assert codes[0].split() == ["exit", "codes", "0", "(all", "8", "processes)"], codes[0]
    # no Python reprs: the decisions in words, in the table's columns
    (dec,) = [ln for ln in text.lines if ln.strip().startswith("decisions")]
    assert dec.split()[1:] == ["delivered", "1500,", "jammed", "0,", "incomplete", "0"], dec
    assert dec.find("delivered") == codes[0].find("0 (all"), text  # one column of values
    # the CPU the processes took, as README says the summary shows it
    (cpu,) = [ln for ln in text.lines if ln.strip().startswith("cpu (s)")]
    assert re.fullmatch(r"\s*cpu \(s\)\s+[\d.]+ in all \((coordinator|jammer|router|player\d) "
                        r"[\d.]+, the most\)", cpu), cpu
    table = text.lines[next(i for i, ln in enumerate(text.lines) if ln.startswith("emulation of")):]
    assert not [ln for ln in table if "{" in ln or "'" in ln], text
    assert_verifies(out, 1500)


@pytest.mark.slow
def test_up_beside_another_run_says_its_port_calmly(tmp_path):
    """7447 taken (by another run, here a socket of ours): one calm line naming this run's
    router and how to watch it; the run is whole."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # the last run's TIME_WAIT is no one's
    try:
        s.bind(("127.0.0.1", 7447))
    except OSError:
        pytest.skip("something else holds tcp/127.0.0.1:7447")
    s.listen()
    try:
        out = tmp_path / "b.mcap"
        rc, text = at_terminal(qnash("up", CONFIG, "--rounds", 300, "--out", out), 300)
    finally:
        s.close()
    assert_clean(rc, text)
    said = [ln for ln in text.lines if "7447" in ln]
    assert len(said) == 1, text
    m = re.fullmatch(r"qnash up: 7447 is taken \(another run\?\): this run's router is on "
                     r"(tcp/127\.0\.0\.1:\d+) \(qnash monitor --connect \1 watches it\)", said[0])
    assert m, said
    assert any(ln.startswith(f"qnash up: router on {m[1]}; pids: ") for ln in text.lines), text
    assert_summary(text, 300)
    assert_verifies(out, 300)


@pytest.mark.slow
def test_up_json_at_a_terminal(tmp_path):
    out = tmp_path / "j.mcap"
    rc, text = at_terminal(qnash("up", CONFIG, "--rounds", 1500, "--out", out, "--json"), 300)
    assert_clean(rc, text)
    objs = [ln.strip() for ln in text.lines if ln.lstrip().startswith("{")]
    assert len(objs) == 1, text
    res = json.loads(objs[0])
    assert res["rounds"] == res["successful_rounds"] == 1500
    assert res["mcap"] and Path(res["mcap"]).resolve() == out.resolve()
    assert set(res["exit_codes"].values()) == {0}, res["exit_codes"]
    assert_verifies(out, 1500)


@pytest.mark.slow
def test_coordinator_with_progress_at_a_terminal(tmp_path):
    """A run started by hand: router, jammer and players in the background, the coordinator
    (with its progress bar) in the person's terminal."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "c.mcap"
    procs = []
    try:
        for name, argv in [("router", ["router", "--listen", ep]),
                           ("jammer", ["jammer", "--connect", ep]),
                           *[(f"player{i}", ["player", "--id", i, "--connect", ep])
                             for i in range(1, 6)]]:
            log = open(tmp_path / f"{name}.log", "wb")
            procs.append(start(*argv, stdout=log, stderr=subprocess.STDOUT))
        rc, text = at_terminal(qnash("coordinator", CONFIG, "--rounds", 1500, "--progress",
                                     "--connect", ep, "--out", out), 300)
        assert_clean(rc, text)
        assert_summary(text, 1500)
        assert any("emulation of" in ln and "c.mcap" in ln for ln in text.lines), text
        for p in procs[1:]:  # the coordinator said stop: the jammer and players leave by themselves
            assert p.wait(30) == 0
    finally:
        stop(procs[::-1])
    logs = "".join((tmp_path / f).read_text() for f in os.listdir(tmp_path) if f.endswith(".log"))
    assert "Traceback" not in logs, logs
    assert_verifies(out, 1500)


def test_a_router_on_a_taken_port_says_so_in_one_line():
    """`qnash router` where another listens (another run's router, here a socket of ours):
    one line naming the endpoint and what to do, exit code 1, no Zenoh internals."""
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    s.listen()
    ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    try:
        rc, text = at_terminal(qnash("router", "--listen", ep), 60)
    finally:
        s.close()
    assert_clean(rc, text, want=1)
    assert text.lines == [f"qnash: {ep} is taken (another router, or another run's?): listen "
                          "on another, e.g. --listen tcp/127.0.0.1:7448"], text


def test_sweeps_bar_counts_runs(tmp_path):
    """A sweep's bar counts what it runs: `3/8 runs`, not rounds."""
    rc, text = at_terminal(qnash("sweep", CONFIG, "--grid", "algorithm.gamma1=0.99:0.997:0.001",
                                 "--rounds", 3000, "--workers", 1, "--out", tmp_path / "s.csv"), 300)
    assert_clean(rc, text)
    assert re.search(r"sweep .*\b\d/8 runs\b", text), text
    assert not re.search(r"\d+/8 rounds", text), text


def test_simulate_at_a_terminal():
    """20,000 rounds: long enough for the progress bar."""
    rc, text = at_terminal(qnash("simulate", CONFIG), 300)
    assert_clean(rc, text)
    assert_summary(text, 20000)
    assert re.search(r"\b\d+/20000\b", text), text  # the bar was drawn at least once
    # it names its unit, its rate (once measured) and the time left
    assert re.search(r"\b\d+/20000 rounds ·( [\d.]+( k| M| G)?/s ·)? \S+ left", text), text
    assert not any("/20000" in ln for ln in text.lines), text.lines  # and erased at the end
    assert re.fullmatch(r"simulate \S*paper-nodos\.toml", text.lines[0]), text.lines


def test_the_summary_names_the_dos_seed():
    """A random schedule's seed is in the table (a run is a function of its config and
    seed); a run with no random schedule shows none."""
    rc, text = at_terminal(qnash("simulate", CONFIGS / "paper.toml", "--rounds", 2000), 300)
    assert_clean(rc, text)
    assert [ln.split() for ln in text.lines if "seed" in ln] == [["DoS", "seed", "2023"]], text
    rc, text = at_terminal(qnash("simulate", CONFIG, "--rounds", 2000), 300)
    assert_clean(rc, text)
    assert not [ln for ln in text.lines if "seed" in ln], text


# -- commands on a recording ----------------------------------------------------------------

@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rec") / "r.mcap"
    p = run_cli("up", CONFIG, "--rounds", 300, "--out", out, timeout=300)
    assert p.returncode == 0, p.stderr
    return out


@pytest.mark.slow
def test_replay_verify_at_a_terminal(recording):
    rc, text = at_terminal(qnash("replay", recording, "--verify"), 300)
    assert_clean(rc, text)
    lines = text.lines
    assert len(lines) == 1 and lines[0].startswith("verified 300 rounds ("), text


@pytest.mark.slow
def test_replay_verify_shows_its_progress_at_a_terminal(tmp_path):
    """40,000 rounds (paper-nodos.toml, simulated): a bar of the rounds re-run, erased at
    the end, then the one line; the same for the round-by-round path (a recording without
    its summary, as a killed coordinator leaves it)."""
    out = tmp_path / "long.mcap"
    p = run_cli("simulate", CONFIG, "--rounds", 40000, "--out", out, timeout=300)
    assert p.returncode == 0, p.stderr
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(out.read_bytes()[: out.stat().st_size * 9 // 10])
    for path, rc_want in ((out, 0), (cut, 0)):
        rc, text = at_terminal(qnash("replay", path, "--verify"), 300)
        assert_clean(rc, text, rc_want)
        assert re.search(r"verify .*\b\d+/40000\b", text), text  # the bar was drawn
        # in its unit, at a rate, with the time left: `2000/40000 rounds · 8.1 k/s · 0:00:05 left`
        assert re.search(r"\b\d+/40000 rounds · [\d.]+( k| M)?/s · \d+:\d\d:\d\d left", text), text
        assert not any("/40000" in ln for ln in text.lines), text.lines  # and erased
        assert len(text.lines) == 1 and text.lines[0].startswith("verified "), text.lines


@pytest.fixture(scope="module")
def long_recording(tmp_path_factory) -> tuple[Path, Path]:
    """30,000 rounds of configs/paper.toml, simulated (7 MB: long enough for the bars of
    report, recover and info), and a copy of its first 90 % (6 MB), as a killed writer
    leaves it: no footer, a torn last chunk."""
    d = tmp_path_factory.mktemp("long")
    out, cut = d / "long.mcap", d / "cut.mcap"
    p = run_cli("simulate", CONFIGS / "paper.toml", "--rounds", 30000, "--out", out, timeout=300)
    assert p.returncode == 0, p.stderr
    cut.write_bytes(out.read_bytes()[: out.stat().st_size * 9 // 10])
    return out, cut


# a bar's count, unit, rate (once measured) and time left: `3/7 MB · 21.4/s · 0:00:01 left`
def _bar(unit: str, total: int | str = r"\d+") -> str:
    return rf"\b\d+/{total} {unit} · [\d.]+( k| M)?/s · \d+:\d\d:\d\d left"


def _one_line_each(text: Screen, starts: str) -> None:
    """Every bar drawn fits the terminal's width: its rate and time left on the line of its
    name (a row too long for 80 columns wrapped its tail onto a line of its own)."""
    for line in text.splitlines():
        if re.search(r"\bleft\b|^\s*·|/s\b", line):
            assert line.lstrip().startswith(starts), (line, text)


def _erased(text: Screen) -> None:
    left = [ln for ln in text.lines if re.search(r"\d+/\d+ (MB|messages|rounds|figures)\b", ln)]
    assert not left, text.lines


@pytest.mark.slow
def test_report_shows_its_progress_at_a_terminal(long_recording, tmp_path):
    """Part by part, each in its unit: the file read (MB), its messages decoded, the
    unquantized re-run (rounds), the figures drawn; erased at the end, then the report's
    lines. Where stderr is no terminal, nothing of it."""
    src, _ = long_recording
    rc, text = at_terminal(qnash("report", src, "--out", tmp_path / "a"), 300)
    assert_clean(rc, text)
    assert re.search(r"report: reading .*\b\d+/7 MB\b", text), text
    assert re.search(r"report: decoding .*" + _bar("messages"), text), text
    assert re.search(r"report: unquantized .*\b\d+/30000 rounds\b", text), text
    assert re.search(r"report: drawing .*\b[0-3]/3 figures\b", text), text
    _one_line_each(text, "report: ")
    _erased(text)
    # the folder it made said first, then what it holds
    assert text.lines[0] == f"qnash report: created the folder {tmp_path / 'a'}", text.lines
    assert text.lines[1].startswith(f"report of {src}: 30000 rounds, "), text.lines
    p = run_cli("report", src, "--out", tmp_path / "b")
    assert p.returncode == 0, p.stderr
    assert p.stderr == f"qnash report: created the folder {tmp_path / 'b'}\n", p.stderr


@pytest.mark.slow
def test_recover_shows_its_progress_at_a_terminal(long_recording, tmp_path):
    """A bar of the MB of FILE copied, erased at the end, then the one line; where stderr is
    no terminal, nothing of it (not even an empty line)."""
    _, cut = long_recording
    rc, text = at_terminal(qnash("recover", cut, "-o", tmp_path / "a.mcap"), 300)
    assert_clean(rc, text)
    assert re.search(r"recover .*" + _bar("MB", 6), text), text
    _erased(text)
    assert len(text.lines) == 1 and text.lines[0].startswith("recovered "), text.lines
    p = run_cli("recover", cut, "-o", tmp_path / "b.mcap")
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert p.stdout.startswith("recovered "), p.stdout


@pytest.mark.slow
def test_info_of_a_cut_short_file_shows_its_progress_at_a_terminal(long_recording):
    """A killed writer's file is scanned record by record, then its messages read: a bar of
    the MB of each, erased at the end. A finished file (its summary indexes it) has none;
    nor has a stderr that is no terminal."""
    src, cut = long_recording
    rc, text = at_terminal(qnash("info", cut), 120)
    assert_clean(rc, text)
    assert re.search(r"info: scanning .*\b\d+/6 MB\b", text), text
    assert re.search(r"info: reading .*\b\d+/6 MB\b", text), text
    assert re.search(_bar("MB", 6), text), text  # at a rate, in one part or the other
    _erased(text)
    assert text.lines[0] == f"{cut} (cut short: no summary, no footer (run `qnash recover`))", \
        text.lines
    rc, text = at_terminal(qnash("info", src), 120)
    assert_clean(rc, text)
    assert "info: " not in text and "━" not in text, text  # no bar (its " MB" line is the file)
    assert text.lines[0] == f"{src} (complete)", text.lines
    p = run_cli("info", cut)
    assert p.returncode == 0 and p.stderr == "", p.stderr
    assert p.stdout.startswith(f"{cut} (cut short"), p.stdout


@pytest.mark.slow
def test_report_at_a_terminal(recording, tmp_path):
    rc, text = at_terminal(qnash("report", recording, "--out", tmp_path / "rep"), 300)
    assert_clean(rc, text)
    lines = text.lines
    assert lines[0] == f"qnash report: created the folder {tmp_path / 'rep'}", text
    assert lines[1].startswith(f"report of {recording}: 300 rounds, ||x - x*|| = "), text
    assert (tmp_path / "rep" / "report.md").is_file()
    assert any(ln.strip().endswith("fig1.png") for ln in lines), text


@pytest.mark.slow
def test_info_at_a_terminal(recording):
    rc, text = at_terminal(qnash("info", recording), 120)
    assert_clean(rc, text)
    lines = text.lines
    assert lines[0] == f"{recording} (complete)", text
    assert any(re.fullmatch(r"\s*rounds recorded\s+300 of 300 .*", ln) for ln in lines), text
    assert any(ln.strip().startswith("channels (") for ln in lines), text


def test_version_at_a_terminal():
    """`qnash --version`, as people type it first (it was 'No such option')."""
    from importlib.metadata import version

    rc, text = at_terminal(qnash("--version"), 60)
    assert_clean(rc, text)
    assert text.lines == [f"qnash {version('qnash')}"], text
    rc, text = at_terminal(qnash("--help"), 60)
    assert_clean(rc, text)
    assert any(ln.split() == ["--version", "Print", "qnash's", "version", "and", "exit."]
               for ln in text.lines), text


def test_help_fits_a_narrow_terminal_and_names_its_arguments_plainly():
    """--help wraps to the terminal it is shown at, and a usage line reads `CONFIG`, as
    click, argparse and man pages write it (typer 0.29 wrote `{CONFIG}`)."""
    rc, text = at_terminal(qnash("simulate", "--help"), 60, cols=60)
    assert_clean(rc, text)
    assert text.lines[0] == "Usage: qnash simulate [OPTIONS] CONFIG", text
    assert max(len(ln) for ln in text.lines) <= 60, text
    assert any("Override one key of the config" in ln for ln in text.lines), text
    from typer.testing import CliRunner

    from qnash.cli import app

    names = [c.name or c.callback.__name__ for c in app.registered_commands]
    assert {"simulate", "up", "sweep", "info", "replay", "secure"} <= set(names)
    for name in names:
        usage = CliRunner().invoke(app, [name, "--help"], prog_name="qnash").output.splitlines()[0]
        assert usage.startswith(f"Usage: qnash {name} [OPTIONS]") and "{" not in usage, usage


# -- monitor --------------------------------------------------------------------------------

@pytest.mark.slow
def test_monitor_with_no_flags_finds_a_running_up(tmp_path):
    """`qnash up` in one terminal, `qnash monitor --once` in another: no --connect needed."""
    from qnash import runfile

    out = tmp_path / "m.mcap"
    log = open(tmp_path / "up.log", "wb")
    up = subprocess.Popen([*QNASH, "up", str(CONFIG), "--rounds", "20000", "--out", str(out)],
                          cwd=ROOT, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    kids: list[int] = []
    try:
        # its router's run file, naming the router's pid (a child of this up), is how
        # monitor finds it
        wait_for(lambda: _run_file_pid("default") in children(up.pid)
                 and runfile.find("default"), 60, "the run file of qnash up")
        kids = wait_for(lambda: c if len(c := children(up.pid)) >= 8 else None, 60,
                        "the 8 processes of qnash up")
        rc, text = at_terminal(qnash("monitor", "--once"), 120)
        assert_clean(rc, text)
        lines = text.lines
        assert any(ln.startswith("qnash run 'default'") for ln in lines), text
        rnd = [ln for ln in lines if re.match(r"\W*round\b", ln)]
        assert rnd and re.search(r"\b\d+ / 20000\b", rnd[0]), text
        theta = [ln for ln in lines if re.match(r"\W*theta\b", ln)]
        assert theta and re.search(r"\btheta\W+[0-9.e-]+", theta[0]), text
        assert up.poll() is None, "qnash up ended before the monitor looked: " + \
            (tmp_path / "up.log").read_text()
    finally:
        if up.poll() is None:
            up.send_signal(signal.SIGINT)  # Ctrl-C: up stops every process it started
        try:
            rc_up = up.wait(60)
        except subprocess.TimeoutExpired:
            up.kill()
            up.wait()
            raise
        log.close()
    assert rc_up == 130, (tmp_path / "up.log").read_text()
    assert not [k for k in kids if alive(k)], "processes of qnash up outlived it"
    assert "Traceback" not in (tmp_path / "up.log").read_text(), (tmp_path / "up.log").read_text()
    # the coordinator finished the MCAP on its way out: the rounds it holds verify
    p = verify(out)
    assert p.returncode == 0 and p.stdout.startswith("verified "), p.stdout + p.stderr


@pytest.mark.slow
def test_ctrl_c_ends_the_live_monitor_with_130(tmp_path):
    """The live table of a running up, then Ctrl-C: exit 130 like every command a Ctrl-C
    stops, no traceback, and not 0 when the interrupt lands in the table's loop."""
    from tests.test_trace_monitor import router_endpoint

    up = subprocess.Popen([*QNASH, "up", str(CONFIGS / "paper-nodos.toml"), "--rounds", "100000",
                           "--out", str(tmp_path / "up.mcap")], cwd=ROOT, stdin=subprocess.DEVNULL,
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ep = wait_for(lambda: router_endpoint(up.pid), 60, "the router of qnash up")
        shown = time.monotonic()
        rc, text, after, _ = ctrl_c_at_terminal(
            qnash("monitor", "--connect", ep, "--timeout", 60),
            lambda: time.monotonic() > shown + 2, seen=b"/ 100000")  # the table, a while
        assert_clean(rc, text, 130)
        assert any(re.search(r"\b\d+ / 100000\b", ln) for ln in text.lines), text
        assert after is not None and after < 10, after
        assert up.poll() is None  # the monitor's Ctrl-C was its own: the run goes on
    finally:
        up.send_signal(signal.SIGINT)
        assert up.wait(60) == 130


def _run_file_pid(run: str) -> int | None:
    """The router pid of the one live run file of this name (None: none, or several)."""
    from qnash import runfile

    runs = runfile.live(run)
    return runs[0][1] if len(runs) == 1 else None



def test_monitor_with_nothing_running_says_how_to_start_one():
    # nothing of ours runs now; a run name nobody uses, so no stray run can answer; and the
    # default endpoint free, else a router there would answer (that is another message)
    try:
        wait_for(lambda: not listening(7447), 60, "nothing listening on tcp/127.0.0.1:7447")
    except AssertionError:
        pytest.skip("something else listens on tcp/127.0.0.1:7447")
    t0 = time.monotonic()
    rc, text = at_terminal(qnash("monitor", "--once", "--wait", 0, "--timeout", 2,
                                 "--run", "nosuchrun"), 60)
    assert "Traceback" not in text, text
    assert rc != 0, text
    lines = text.lines
    assert len(lines) == 1, text
    assert "qnash up" in lines[0] or "--connect" in lines[0], text
    assert "nosuchrun" in lines[0], text
    assert ".rs" not in text, text  # no Rust source location from Zenoh
    assert time.monotonic() - t0 < 30


def test_bad_flag_at_a_terminal():
    rc, text = at_terminal(qnash("up", CONFIG, "--rounds", 0), 60)
    assert_clean(rc, text, 2)
    lines = text.lines
    assert len(lines) == 1 and "--rounds" in lines[0], text


# -- Foxglove ---------------------------------------------------------------------------------

@pytest.mark.slow
def test_export_at_a_terminal(tmp_path):
    """6,000 rounds (paper-nodos.toml, simulated): long enough for the progress bar."""
    src, out = tmp_path / "s.mcap", tmp_path / "s.foxglove.mcap"
    p = run_cli("simulate", CONFIG, "--rounds", 6000, "--out", src)
    assert p.returncode == 0, p.stderr
    rc, text = at_terminal(qnash("export", src, "--foxglove", out), 300)
    assert_clean(rc, text)
    assert re.search(r"\b\d+/6000\b", text), text  # the bar was drawn
    assert len(text.lines) == 1, text.lines  # and erased at the end
    assert re.fullmatch(rf"exported \d+ messages on 18 json channels -> {out} "
                        r"\(log time: k\*Delta\)", text.lines[0]), text.lines


@pytest.mark.slow
def test_monitor_foxglove_at_a_terminal():
    """Serves until Ctrl-C, typed at the terminal."""
    ep, port = f"tcp/127.0.0.1:{free_port()}", free_port()
    router = start("router", "--listen", ep, stderr=subprocess.DEVNULL)
    try:
        def serving(raw: bytes) -> bool:
            if b"Ctrl-C stops" not in raw:
                return False
            socket.create_connection(("127.0.0.1", port), timeout=5).close()  # it serves
            return True

        raw, status = press_ctrl_c(qnash("monitor", "--foxglove", "--port", port,
                                         "--connect", ep), serving, 60)
        text = Screen(raw.replace(b"\x03", b"").decode("utf-8", "replace"))
        assert status is not None, text
        assert_clean(os.waitstatus_to_exitcode(status), text, 130)  # Ctrl-C: 130, as up's
        assert any(ln.startswith(f"qnash monitor: serving run 'default' to Foxglove at "
                                 f"ws://127.0.0.1:{port} ") for ln in text.lines), text
    finally:
        stop([router])


def monitor_then_up(tmp_path: Path, waiting: bytes, pause: float,
                    table: bytes) -> tuple[bytes, int | None, list[str]]:
    """`qnash monitor` at a terminal, started first; once its screen shows `waiting`, and
    `pause` s later, `qnash up` of 100,000 rounds; Ctrl-C once the screen shows `table`.
    (the raw screen, the monitor's wait status, up's stderr lines)"""
    up: subprocess.Popen[bytes] | None = None
    log = tmp_path / "up.err"

    def shown(raw: bytes) -> bool:
        nonlocal up
        if up is None and waiting in raw:
            time.sleep(pause)
            with log.open("wb") as err:
                up = subprocess.Popen([*QNASH, "up", str(CONFIGS / "paper-nodos.toml"),
                                       "--rounds", "100000", "--out", str(tmp_path / "up.mcap")],
                                      cwd=ROOT, stdin=subprocess.DEVNULL,
                                      stdout=subprocess.DEVNULL, stderr=err)
        return up is not None and table in raw

    try:
        raw, status = press_ctrl_c(qnash("monitor"), shown, 120)
    finally:
        if up is not None:
            up.send_signal(signal.SIGINT)
            up.wait(60)
    assert up is not None, raw  # it said it waits
    return raw, status, log.read_text().splitlines()


@pytest.mark.slow
def test_the_live_monitor_waits_for_a_run_started_after_it(tmp_path):
    """Started before the run, as one does (`ros2 topic echo` style): one line saying it
    waits, then the run's table once `qnash up` is there, then Ctrl-C: 130, no traceback."""
    try:
        wait_for(lambda: not listening(7447), 60, "nothing listening on tcp/127.0.0.1:7447")
    except AssertionError:
        pytest.skip("something else listens on tcp/127.0.0.1:7447")
    # a while of waiting (3 s): it must not give up (it did after 5 s)
    raw, status, _ = monitor_then_up(tmp_path, b"waiting for run 'default'", 3.0, b"/ 100000")
    text = Screen(raw.decode(errors="replace"))
    assert b"\x03" in raw, text  # the table came once the run was there
    assert status is not None and os.waitstatus_to_exitcode(status) == 130, text
    assert "Traceback" not in text and "cannot open a Zenoh session" not in text, text


@pytest.mark.slow
def test_the_live_monitor_follows_a_run_to_its_own_port(tmp_path):
    """`qnash up CONFIG & qnash monitor` with 7447 held by another router: `up` picks another
    port (its run file says which) after the monitor looked; the monitor, waiting at 7447,
    finds the run file and watches there: the table, then Ctrl-C: 130, no traceback."""
    if listening(7447):
        pytest.skip("something else listens on tcp/127.0.0.1:7447")
    other = start("router", "--listen", "tcp/127.0.0.1:7447", stderr=subprocess.DEVNULL)
    try:
        wait_for(lambda: listening(7447), 30, "our router on tcp/127.0.0.1:7447")
        # waiting at the wrong router, then up goes to another port and writes its run file
        raw, status, up_err = monitor_then_up(tmp_path, b"waiting", 2.0, b"/ 100000 decided")
    finally:
        stop([other])
    text = Screen(raw.decode(errors="replace"))
    assert any("7447 is taken" in ln for ln in up_err), up_err  # up went elsewhere
    assert "waiting (at tcp/127.0.0.1:7447)" in text, text  # it said where it waited
    assert b"\x03" in raw, text  # the table came
    assert re.search(r"run 'default' is at tcp/127\.0\.0\.1:\d+ \(its run file\)", text), text
    assert status is not None and os.waitstatus_to_exitcode(status) == 130, text
    assert "Traceback" not in text, text
