"""Where a `qnash up` run on this machine can be found: a small file per run (name and router).

`qnash up`'s router writes `RUN.PID.json` ({"run", "endpoint", "pid"}) under the user's
runtime directory while it serves and removes it when it stops (also when `up` was killed:
the router gets SIGTERM then); `qnash monitor` and `qnash replay` read it when no --connect
or --zenoh-config is given, and name every one when a run name has several. A file whose
pid is gone is ignored.
"""

from __future__ import annotations

import glob
import json
import os
import tempfile
from pathlib import Path

from qnash.errors import BAD_INPUT, QnashError


def folder() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and os.path.isdir(base):
        return Path(base) / "qnash"
    return Path(tempfile.gettempdir()) / f"qnash-{os.getuid()}"


def _name(run: str) -> str:
    return run.replace("/", "_")


def _path(run: str, pid: int) -> Path:
    return folder() / f"{_name(run)}.{pid}.json"


def write(run: str, endpoint: str) -> None:
    try:
        folder().mkdir(mode=0o700, parents=True, exist_ok=True)
        _path(run, os.getpid()).write_text(
            json.dumps({"run": run, "endpoint": endpoint, "pid": os.getpid()}))
    except OSError:
        pass  # only a convenience: --connect still works


def remove(run: str, endpoint: str) -> None:
    """Our own file only (another `up` of the same run name has its own)."""
    if (endpoint, os.getpid()) in live(run):
        try:
            _path(run, os.getpid()).unlink()
            folder().rmdir()  # when no other run is there
        except OSError:
            pass


def live(run: str) -> list[tuple[str, int]]:
    """(endpoint, router pid) of each live `qnash up` of this run name, oldest first."""
    found = []
    for f in folder().glob(f"{glob.escape(_name(run))}.*.json"):
        try:
            d = json.loads(f.read_text())
            if d["run"] != run:
                continue  # another name that begins the same ("a.b" and "a.b.c")
            os.kill(int(d["pid"]), 0)
            found.append((f.stat().st_mtime, str(d["endpoint"]), int(d["pid"])))
        except (OSError, ValueError, KeyError, TypeError):
            continue
    return [(ep, pid) for _, ep, pid in sorted(found)]


class SeveralRuns(QnashError, exit_code=BAD_INPUT):
    """Two or more live runs of one name here: which one to watch is the user's to say."""


def find(run: str) -> str | None:
    """The endpoint of the live `qnash up` of this run, if there is one; SeveralRuns, naming
    each, when there are more (two `up` of one name: each has its router)."""
    runs = live(run)
    if len(runs) > 1:
        raise SeveralRuns(f"{len(runs)} runs named {run!r} on this machine: "
                          + ", ".join(f"{ep} (router pid {pid})" for ep, pid in runs)
                          + "; give --connect ENDPOINT (or start each up with its own --run)")
    return runs[0][0] if runs else None
