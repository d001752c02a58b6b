"""Where a python game's code comes from: a module importable here, or a file named relative
to the config's folder; and the digest of its source, which every process of a run compares
(docs/deployment.md, "Security": the bus carries the name and the digest, never code)."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import posix
import stat
import sys
import threading
from pathlib import Path
from types import ModuleType
from typing import TextIO

from qnash import interrupts
from qnash.errors import brief

_LOADED: dict[tuple[str, str], ModuleType] = {}  # (file, digest) -> module: each executed once


class ModuleLoadError(ValueError):
    """The module cannot be found or imported: str() is one line (the config says which key)."""


# -- a game's code must not end its process
#
# A gradient (or a module, on import) that calls sys.exit, os._exit or raises
# KeyboardInterrupt ended whatever ran it: `simulate` exited 0 printing nothing, a sweep's
# worker vanished (the pool waited for it forever), a player exited 0 and its run waited for
# it. Its code runs between `running(True)` and `running(False)` on its thread; SystemExit
# and a KeyboardInterrupt that no signal raised (interrupts.signals) are caught there, and
# os._exit (posix._exit, the same function) is replaced, once a game is loaded, by one that
# raises `Ended` on that thread (and exits, as the real one does, on any other): `ending` says what the
# game did, and the run fails in one line naming the player and the round.

_EXIT = os._exit  # the real one
_running: list[int | None] = [None]  # the thread running the game's code now, if any
_stdout: list[TextIO | None] = [None]  # sys.stdout while the game's code runs with stderr's


class Ended(BaseException):
    """os._exit(code), called by the game's code: trapped (a BaseException, as SystemExit
    is, so that the game's own `except Exception` does not take it)."""

    def __init__(self, code: object) -> None:
        super().__init__(code)
        self.code = code


def _exit(code: int) -> None:
    if threading.get_ident() == _running[0]:
        raise Ended(code)
    _EXIT(code)


def running(on: bool) -> None:
    """The game's code runs (True) on this thread, or does no more (False). While it runs,
    what it prints goes to stderr: stdout is the command's (a `print` in a gradient made
    `simulate --json` print invalid JSON)."""
    _running[0] = threading.get_ident() if on else None
    if on and _stdout[0] is None:
        _stdout[0], sys.stdout = sys.stdout, sys.stderr
    elif not on and _stdout[0] is not None:
        sys.stdout, _stdout[0] = _stdout[0], None


def ending(e: BaseException) -> str | None:
    """What the game's code did to end its process, if e is that (e raised from its code):
    "sys.exit(0)", "os._exit(3)", "KeyboardInterrupt"; None for anything else, a Ctrl-C of
    the user's (a signal came) included."""
    if isinstance(e, Ended):
        return f"os._exit({e.code!r})"
    if isinstance(e, SystemExit):
        return f"sys.exit({'' if e.code is None else repr(e.code)})"
    if isinstance(e, KeyboardInterrupt) and not interrupts.signals:
        return "KeyboardInterrupt"
    return None


def _trap() -> None:
    os._exit = _exit  # type: ignore[assignment]  # (a module's `from os import _exit` too,
    posix._exit = _exit  # type: ignore[assignment]  # as it is imported after this)


MAX_SOURCE = 16 << 20  # bytes of a game's source: far above any module, far below a machine's
# memory ([game].path = "/dev/zero" was read until the OOM killer ended the machine's work)


def read_source(file: Path) -> bytes:
    """The bytes of a game's source file: a regular file (a device or a FIFO is refused
    before it is opened: opening a FIFO waits for a writer), at most MAX_SOURCE bytes."""
    st = os.stat(file)
    if not stat.S_ISREG(st.st_mode):
        raise ModuleLoadError(f"{file} is not a regular file ({_kind(st.st_mode)}): a game's "
                              "source must be one")
    with open(file, "rb") as f:
        source = f.read(MAX_SOURCE + 1)  # no more than that: the file may grow as it is read
    if len(source) > MAX_SOURCE:
        raise ModuleLoadError(f"{file} holds more than {MAX_SOURCE >> 20} MiB: not a game's "
                              "source")
    return source


def _kind(mode: int) -> str:
    for test, name in ((stat.S_ISDIR, "a folder"), (stat.S_ISCHR, "a character device"),
                       (stat.S_ISBLK, "a block device"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return "not a file"


def digest(source: bytes) -> str:
    return "sha256:" + hashlib.sha256(source).hexdigest()


def find(path: str, base: Path) -> Path:
    """base/path; where there is none (the folder another host or a container named: a
    served config, a recording), the same file under the current folder, base's trailing
    folders taken from here, the longest first: /app/configs/../games/g.py is found as
    ./configs/../games/g.py in a checkout. The digest that travels with the config says
    whether it is the same module, so a wrong guess is refused, never run."""
    first = (base / path).resolve()
    if (base.is_dir() and first.exists()) or Path(path).is_absolute():
        return first
    parts = base.parts[1:] if base.is_absolute() else base.parts
    for i in range(len(parts) + 1):
        # only folders that are here: resolve() takes "x/.." away even when x is not
        folder = Path.cwd().joinpath(*parts[i:])
        if folder.is_dir() and (here := (folder / path).resolve()).exists():
            return here
    return first


def load(module: str | None, path: str | None, base: Path,
         elsewhere: bool = False) -> tuple[ModuleType, str, str]:
    """The game's module, its file and the digest of its source. path: relative to base (the
    config file's folder; with elsewhere, a folder another host named: as `find` finds it),
    or absolute; module: imported as Python imports it here."""
    if path is not None:
        file = find(path, base) if elsewhere else (base / path).resolve()
        try:
            source = read_source(file)
        except OSError as e:
            raise ModuleLoadError(f"cannot read {file} ({e.strerror}; relative to {base})") from None
        d = digest(source)
        mod = _LOADED.get((str(file), d))
        if mod is None:
            name = f"qnash_game_{d[7:23]}"
            spec = importlib.util.spec_from_file_location(name, file)
            if spec is None or spec.loader is None:
                raise ModuleLoadError(f"{file} is not a Python module")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod  # dataclasses and pickling look modules up by name
            _trap()
            running(True)
            try:
                # the bytes digested, not the file read again: what runs is what the digest names
                exec(compile(source, str(file), "exec"), mod.__dict__)
            except BaseException as e:
                del sys.modules[name]
                if not isinstance(e, Exception) and (what := ending(e)) is None:
                    raise  # the user's Ctrl-C
                raise ModuleLoadError(f"importing {file} " + (
                    f"raised {type(e).__name__}: {brief(e)}" if isinstance(e, Exception) else
                    f"tried to end the process ({what}): a game's module must not")) from None
            finally:
                running(False)
            _LOADED[(str(file), d)] = mod
        return mod, str(file), d
    assert module is not None
    _trap()
    running(True)
    try:
        mod = importlib.import_module(module)
    except BaseException as e:
        if not isinstance(e, Exception) and (what := ending(e)) is None:
            raise  # the user's Ctrl-C
        raise ModuleLoadError(f"cannot import {module!r} (" + (
            f"{type(e).__name__}: {brief(e)}" if isinstance(e, Exception) else
            f"it tried to end the process: {what}") + ")") from None
    finally:
        running(False)
    src = getattr(mod, "__file__", None)
    if src is None:
        raise ModuleLoadError(f"{module!r} has no source file to take a digest of")
    try:
        return mod, src, digest(read_source(Path(src)))
    except OSError as e:
        raise ModuleLoadError(f"cannot read {src} ({e.strerror})") from None
