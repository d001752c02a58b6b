import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = ROOT / "configs"

# The Ctrl-C tests send SIGINT to the processes they start, which inherit an ignored signal:
# a suite started in the background by a shell without job control (`sh -c 'pytest &'`)
# ignores SIGINT and SIGQUIT, and so would every `qnash up` it starts. A handler of ours is
# reset to the default in a child at exec.
for _sig in (signal.SIGINT, signal.SIGQUIT):
    if signal.getsignal(_sig) == signal.SIG_IGN:
        signal.signal(_sig, signal.default_int_handler if _sig == signal.SIGINT
                      else signal.SIG_DFL)


def run_cli(*args, timeout=600, **kw) -> subprocess.CompletedProcess:
    """Run `qnash ARGS` as a real process."""
    return subprocess.run([sys.executable, "-m", "qnash", *map(str, args)], capture_output=True,
                          text=True, timeout=timeout, cwd=kw.pop("cwd", ROOT), **kw)


def one_line_exit_2(r: subprocess.CompletedProcess, *needles: str) -> str:
    """Bad input: exit code 2 and one line on stderr naming it (each needle in it), never a
    traceback; the line."""
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1, line
    for n in needles:
        assert n in line, line
    return line


def cli_json(*args, **kw) -> dict:
    p = run_cli(*args, "--json", **kw)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.strip().splitlines()
    assert len(lines) == 1, p.stdout
    return json.loads(lines[0])


@pytest.fixture
def write_config(tmp_path):
    """Write a variant of configs/paper-nodos.toml with some lines replaced."""
    def make(replace: dict[str, str] | None = None, base="paper-nodos.toml", extra="") -> Path:
        text = (CONFIGS / base).read_text()
        for old, new in (replace or {}).items():
            assert old in text, old
            text = text.replace(old, new)
        p = tmp_path / f"cfg{len(list(tmp_path.iterdir()))}.toml"
        p.write_text(text + extra)
        return p
    return make


@pytest.fixture
def cluster(tmp_path):
    """cluster(config, rounds, *coordinator_flags, router=True, env=None): a run started by
    hand, one real process per role (tests/emulation.py's Cluster), stopped at the end
    (a process a test left stopped with SIGSTOP is continued first)."""
    import os
    import signal

    from tests.emulation import Cluster

    made = []

    def make(config, rounds, *flags, **kw):
        made.append(Cluster(tmp_path, config, rounds, *flags, **kw))
        return made[-1]

    yield make
    for c in made:
        for p in c.procs.values():
            if p.poll() is None:
                os.kill(p.pid, signal.SIGCONT)
        c.close()
