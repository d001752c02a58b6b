"""Where a `qnash up` run on this machine can be found: a small file per run name.

`qnash up`'s router writes `RUN.json` ({"endpoint", "pid"}) under the user's runtime
directory while it serves and removes it when it stops (also when `up` was killed: the
router gets SIGTERM then); `qnash monitor` and `qnash replay` read it when no --connect or
--zenoh-config is given. A file whose pid is gone is ignored.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path


def folder() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    if base and os.path.isdir(base):
        return Path(base) / "qnash"
    return Path(tempfile.gettempdir()) / f"qnash-{os.getuid()}"


def _path(run: str) -> Path:
    return folder() / f"{run.replace('/', '_')}.json"


def write(run: str, endpoint: str) -> None:
    try:
        folder().mkdir(mode=0o700, parents=True, exist_ok=True)
        _path(run).write_text(json.dumps({"endpoint": endpoint, "pid": os.getpid()}))
    except OSError:
        pass  # only a convenience: --connect still works


def remove(run: str, endpoint: str) -> None:
    """Our own file only (another `up` of the same run name may have written its own)."""
    if find(run) == endpoint:
        try:
            _path(run).unlink()
            folder().rmdir()  # when no other run is there
        except OSError:
            pass


def find(run: str) -> str | None:
    """The endpoint of the live `qnash up` of this run, if there is one."""
    try:
        d = json.loads(_path(run).read_text())
        os.kill(int(d["pid"]), 0)
        return str(d["endpoint"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
