"""Taking a file to write as one step: two qnash processes never write the same file.

Refusing an existing --out and then opening it, as two steps, would let two commands started
at once with the same --out both pass the check, both write the file and both exit 0 with
the file damaged. `take` is one step. Without --force the file is created with O_EXCL (the
kernel refuses an existing one, however close the other writer came); with --force it is
opened without truncating, locked (an exclusive `flock`, not waiting for it) and only then
emptied, so a file that another qnash process is writing is never emptied under it. The
lock is held until the file is closed: a later writer sees it and is refused in one line
(`qnash up` hands its lock to its coordinator, which inherits the open file).

The file stays at its path while it is written (what a killed coordinator leaves is for
`qnash recover`). A file that appears only when whole (`whole_file`: export, recover) is
written as PATH.part, taken the same way, and linked to PATH under the lock: a PATH that
another writer finished meanwhile is not replaced, unless forced.
"""

from __future__ import annotations

import errno
import fcntl
import os
import stat
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

from .errors import BAD_INPUT, QnashError

LOCK_WAIT_S = 0.5  # how long a lock is tried: `busy` holds one for microseconds


class OutFileError(QnashError, exit_code=BAD_INPUT):
    """The file to write is taken (another process writes it) or exists; str() names it
    and is one line, to follow `qnash CMD: FLAG `."""


def busy_line(path: Path) -> str:
    return (f"{path} is being written by another qnash process; wait for it to finish, or "
            "give another name")


def exists_line(path: Path) -> str:
    return f"{path} exists; pass --force to overwrite it, or give another name"


def busy(path: Path) -> bool:
    """Whether a process holds path's lock (a shared lock tried, and let go at once)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except OSError:
        return True
    finally:
        os.close(fd)  # closing lets go of a lock we got


def _lock(fd: int) -> bool:
    deadline = time.monotonic() + LOCK_WAIT_S
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except BlockingIOError:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)


def _take(path: Path, force: bool) -> tuple[BinaryIO, bool]:
    """(path open for writing, empty and locked until closed; whether we made it)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    flags = os.O_WRONLY | os.O_CREAT | os.O_CLOEXEC
    for _ in range(16):  # renamed or removed between our open and our lock: open it again
        try:
            fd, made = os.open(path, flags | os.O_EXCL, 0o666), True
        except FileExistsError:
            if not force:
                raise OutFileError(busy_line(path) if busy(path) else exists_line(path)) from None
            fd, made = os.open(path, flags, 0o666), False
        try:
            if not _lock(fd):
                raise OutFileError(busy_line(path))
            mine = os.fstat(fd)
            try:
                now = os.stat(path)
            except FileNotFoundError:
                now = None
            if now is None or (now.st_dev, now.st_ino) != (mine.st_dev, mine.st_ino):
                os.close(fd)
                continue
            if made and mine.st_size:  # a --force writer had it before our lock: its file now
                raise OutFileError(exists_line(path))
            if stat.S_ISREG(mine.st_mode):
                os.ftruncate(fd, 0)  # only now, under our lock
            return os.fdopen(fd, "wb"), made  # (fdopen truncates nothing)
        except BaseException:
            os.close(fd)
            raise
    raise OutFileError(busy_line(path))


_kept: dict[str, tuple[BinaryIO, bool]] = {}


def _key(path: Path) -> str:
    return os.path.abspath(path)


def take(path: Path, force: bool = True) -> BinaryIO:
    """`path` open for writing, empty, and locked until closed, in one step: without force
    an existing file is refused (OutFileError, "exists"); a file another process holds is
    refused either way (OutFileError, "being written by another qnash process"). The file
    `keep` took for this process, if it took this path. OSError: it cannot be written."""
    kept = _kept.pop(_key(path), None)
    return kept[0] if kept is not None else _take(path, force)[0]


def keep(path: Path, force: bool) -> BinaryIO:
    """take(path, force) now, before anything runs, kept for the writer's take(path) later
    in this process (the Recorder's); `let_go` at the end."""
    f, made = _take(path, force)
    _kept[_key(path)] = f, made
    return f


def adopt(path: Path, fd: int) -> None:
    """The file a parent took for this process (`qnash up` for its coordinator), inherited
    as fd, kept for take(path): its lock is the parent's, shared."""
    try:
        mine, now = os.fstat(fd), os.stat(path)
    except OSError as e:
        raise OutFileError(f"{path}: not the file of the inherited descriptor {fd} "
                           f"({e.strerror or e})") from None
    if (now.st_dev, now.st_ino) != (mine.st_dev, mine.st_ino):
        raise OutFileError(f"{path}: not the file of the inherited descriptor {fd}")
    os.set_inheritable(fd, False)
    _kept[_key(path)] = os.fdopen(fd, "wb"), False


def let_go(path: Path) -> None:
    """A file `keep` took that no writer took from it (the command ended first): closed, and
    removed when this process made it and it is still empty."""
    kept = _kept.pop(_key(path), None)
    if kept is None:
        return
    f, made = kept
    try:
        if made and _same(path, f) and os.fstat(f.fileno()).st_size == 0:
            os.unlink(path)  # under our lock: nobody else has it
    except OSError:
        pass
    finally:
        f.close()


def _same(path: Path, f: BinaryIO) -> bool:
    """Whether path still names f's file."""
    try:
        a, b = os.stat(path), os.fstat(f.fileno())
    except OSError:
        return False
    return (a.st_dev, a.st_ino) == (b.st_dev, b.st_ino)


def _commit(part: Path, path: Path, force: bool) -> None:
    """part renamed to path (under part's lock); without force, never over a path that
    exists (another writer's, finished meanwhile): a link, which the kernel refuses then."""
    if force:
        os.replace(part, path)
        return
    try:
        os.link(part, path)
    except FileExistsError:
        raise OutFileError(f"{path} was written by another process meanwhile; pass --force to "
                           "overwrite it, or give another name") from None
    except OSError as e:  # a file system without hard links: the check, then the rename
        if e.errno not in (errno.EPERM, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EMLINK):
            raise
        if os.path.lexists(path):
            raise OutFileError(exists_line(path)) from None
        os.replace(part, path)
        return
    os.unlink(part)


@contextmanager
def whole_file(path: Path, force: bool = True) -> Iterator[BinaryIO]:
    """`path` written as PATH.part, which appears as `path` only when the block ends well;
    removed when anything (an error, Ctrl-C) ends it: a file under `path` is always whole,
    and one that was there before stays until the new one is. The .part is taken (`take`:
    another process writing it is refused; one nobody holds is a killed writer's, reused);
    without force, a `path` that another writer finished meanwhile is not replaced."""
    part = path.with_name(path.name + ".part")
    try:
        f = take(part)
    except OutFileError:
        raise OutFileError(busy_line(path)) from None
    try:
        yield f
        f.flush()
        _commit(part, path, force)
    except BaseException:
        if _same(part, f):  # still ours (we hold its lock): no trace of it
            part.unlink(missing_ok=True)
        raise
    finally:
        f.close()
