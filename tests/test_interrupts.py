"""Ctrl-C and SIGTERM end a recording between two records (qnash/interrupts.py).

A KeyboardInterrupt raised inside the MCAP writer left half a record in the open chunk, and
the finished file read as damaged: one `qnash up` in five stopped by Ctrl-C, and once in
CI. Here the signal is raised at a chosen write inside the writer (a record of the mcap
package's, or a message's header in coordinator/mcapwriter.py), in a real process that
records a real MCAP; with the old handler (raise at once) every one of these files is
damaged or lacks its config (checked by hand)."""

from __future__ import annotations

import subprocess
import sys

import pytest
from mcap.reader import make_reader

from tests.conftest import ROOT
from tests.emulation import QNASH, verify
from tests.test_terminal import ctrl_c_at_terminal

SCRIPT = r'''
import signal, sys
from pathlib import Path

import mcap.data_stream as ds

from qnash import interrupts
from qnash.config import load
from qnash.coordinator import mcapwriter
from qnash.coordinator.recorder import Recorder

interrupts.install()
write, calls, at = ds.RecordBuilder.write, [0], int(sys.argv[2])


def tick():
    calls[0] += 1
    if calls[0] == at:  # Python runs the handler at its next bytecode: inside this record
        signal.raise_signal(signal.SIGTERM)


def write_then_signal(self, data):
    tick()
    write(self, data)


class Head:
    """The writer's message header, packed: where a signal lands inside a message record."""

    def __init__(self, s):
        self.s = s

    def pack(self, *v):
        tick()
        return self.s.pack(*v)


ds.RecordBuilder.write = write_then_signal  # the header, metadata, chunks and the summary
mcapwriter._MESSAGE = Head(mcapwriter._MESSAGE)  # each message
n = -1  # the constructor did not return
try:
    rec = Recorder(Path(sys.argv[1]), load("configs/paper.toml"), 100, "lockstep", "default")
    n = 0
    try:
        while True:
            rec.record("qnash/default/tx/1", "tx", b"\x93\x01\x02\x03")
            n += 1
    finally:
        rec.close()
except KeyboardInterrupt:
    print(n, calls[0])
'''


@pytest.mark.parametrize("at", [10, 100, 1000, 5000, 40000])
def test_a_signal_inside_a_record_is_taken_once_the_record_is_whole(tmp_path, at):
    """at 10: in the constructor's header; then in a message record; at 40000, past the
    first chunk (~30,000 messages of 4 bytes fill 1 MiB) and its flush."""
    script, out = tmp_path / "rec.py", tmp_path / "r.mcap"
    script.write_text(SCRIPT)
    p = subprocess.run([sys.executable, str(script), str(out), str(at)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stdout + p.stderr
    n, calls = map(int, p.stdout.split())
    assert calls >= at  # the signal came, and ended the loop
    with open(out, "rb") as f:  # whole: summary, index and every message
        r = make_reader(f)
        assert r.get_summary() is not None
        # the record the signal arrived in is whole, and the last
        assert sum(1 for _ in r.iter_messages()) == n + 1
    info = subprocess.run([*QNASH, "info", str(out)], cwd=ROOT, capture_output=True, text=True)
    assert info.returncode == 0, info.stdout + info.stderr
    assert "cut short: no summary" in info.stdout  # an interrupted run says so


def test_an_ignored_sigint_stays_ignored():
    """nohup, or a shell's `cmd &`: the user asked that Ctrl-C not reach it."""
    code = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN)\n"
            "from qnash import interrupts; interrupts.install()\n"
            "print(signal.getsignal(signal.SIGINT) is signal.SIG_IGN,"
            " signal.getsignal(signal.SIGTERM) is interrupts.interrupt)")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True)
    assert p.stdout.split() == ["True", "True"], p.stdout + p.stderr


@pytest.mark.slow
def test_ctrl_c_of_simulate_out_at_a_terminal_leaves_a_recording_that_verifies(tmp_path):
    """`qnash simulate CONFIG --out F` and Ctrl-C once the file grows: exit 130 with one
    line, and F holds the rounds done so far, whole (replay --verify)."""
    out = tmp_path / "sim.mcap"
    argv = [*QNASH, "simulate", "configs/paper.toml", "--out", str(out)]
    rc, text, _, _ = ctrl_c_at_terminal(argv, lambda: out.exists() and out.stat().st_size > 2e6)
    assert rc == 130, text
    assert "Traceback" not in text, text
    assert text.lines and text.lines[-1].startswith(
        f"qnash simulate: interrupted; {out} holds the rounds so far"), repr(text)
    p = verify(out)
    assert p.returncode == 0 and p.stdout.startswith("verified "), p.stdout + p.stderr


def test_the_coordinator_command_takes_sigterm_between_records(tmp_path):
    """`qnash coordinator` itself (its handler, its exit): SIGTERM arrives inside the
    header's records; the file is finished, the exit is 130 with one line naming it."""
    out = tmp_path / "c.mcap"
    code = SCRIPT.split("ds.RecordBuilder.write = write_then_signal")[0].replace(
        "interrupts.install()", "") + (
        "ds.RecordBuilder.write = write_then_signal\n"
        "sys.argv = ['qnash', 'coordinator', 'configs/paper.toml', '--out', sys.argv[1],"
        " '--listen', 'tcp/127.0.0.1:0']\n"
        "from qnash.cli import main\nmain()\n")
    p = subprocess.run([sys.executable, "-c", code, str(out), "10"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 130 and "Traceback" not in p.stderr, p.stdout + p.stderr
    assert p.stderr.strip().splitlines()[-1] == (
        f"qnash coordinator: interrupted; {out} holds what was recorded, whole "
        f"(qnash replay {out} --verify)"), p.stderr
    with open(out, "rb") as f:
        assert make_reader(f).get_summary() is not None
