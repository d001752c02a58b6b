"""Lines of several processes on one stderr never mix (qnash/stderr.py).

`qnash up`'s children share its stderr. Unbuffered (PYTHONUNBUFFERED=1), print() writes a
line and its newline in two write(2)s, and another process's line can land between them:
"coordinator: player 3 left with round 52 openqnash: round 51: ...". A line is one write.
"""

import ast
import os
import subprocess
import sys
from pathlib import Path

import pytest

from .conftest import ROOT

WRITER = """
import sys
{how}
for n in range(4000):
    say(f"process {{sys.argv[1]}} line {{n}} " + "x" * 60)
"""
HOW = {
    "say": "from qnash.stderr import say",
    "print": "say = lambda line: print(line, file=sys.stderr, flush=True)",
}


def interleaved(how: str) -> list[str]:
    """Three processes writing 4000 lines each to one pipe, unbuffered: the lines that are
    not whole."""
    r, w = os.pipe()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    code = WRITER.format(how=HOW[how])
    procs = [subprocess.Popen([sys.executable, "-c", code, str(i)], stderr=w, env=env, cwd=ROOT)
             for i in range(3)]
    os.close(w)
    with os.fdopen(r) as f:
        lines = f.read().splitlines()
    for p in procs:
        assert p.wait(timeout=60) == 0
    assert len(lines) >= 3 * 4000
    return [ln for ln in lines if not (ln.startswith("process ") and ln.endswith("x" * 60)
                                       and ln.count("process ") == 1)]


def test_lines_of_three_processes_on_one_stderr_stay_whole():
    assert interleaved("say") == []


def test_print_mixes_them_which_is_what_say_is_for():
    """The test above could fail: print(), under PYTHONUNBUFFERED, mixes lines (a few times
    in 12,000 on two busy cores; tried up to five times, as it depends on scheduling)."""
    for _ in range(5):
        if interleaved("print"):
            return
    pytest.skip("print() happened to write every line whole five times over")


CODE = [ROOT / d for d in ("qnash", "players", "jammer", "coordinator", "traces")]


def test_no_module_prints_to_stderr_in_two_writes():
    """The rule the test above shows the need of: a line on stderr is say(line)."""
    found = []
    for f in sorted(p for d in CODE for p in Path(d).rglob("*.py")):
        for n in ast.walk(ast.parse(f.read_text(), str(f))):
            if (isinstance(n, ast.Call) and isinstance(n.func, ast.Name) and n.func.id == "print"
                    and any(k.arg == "file" and ast.unparse(k.value) == "sys.stderr"
                            for k in n.keywords)):
                found.append(f"{f.relative_to(ROOT)}:{n.lineno}")
    assert found == [], "use qnash.stderr.say: " + ", ".join(found)
