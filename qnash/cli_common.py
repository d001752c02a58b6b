"""What the `qnash` command modules share: typer options, the modes, and errors as exit codes.

qnash.cli defines the app and its run commands and registers qnash.cli_trace's commands on
it; both import this module, which imports neither (no cycle).

Errors: a `QnashError` (qnash.errors) that reaches the command line is one line on stderr,
`qnash: ...`, and exit code `e.exit_code` (`errors_to_exit`, `bus_errors`, and `main`'s last
resort); anything else is a bug and shows as one, a traceback.
"""

from __future__ import annotations

import enum
import os
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, BinaryIO, NoReturn, Optional, TypeVar

import typer

from . import outfile
from .errors import BAD_INPUT, ConfigError, QnashError
from .overrides import parse_set
from .stderr import say

T = TypeVar("T")


class OnMissing(str, enum.Enum):
    """What the coordinator does when a player or the jammer leaves during the run."""

    wait = "wait"
    stop = "stop"

    def __str__(self) -> str:
        return self.value


# -- errors as exit codes

def one_line(e: QnashError) -> str:
    """What a QnashError says after `qnash: ` (a config's error says that it is one)."""
    return f"config error: {e}" if isinstance(e, ConfigError) else str(e)


@contextmanager
def errors_to_exit(prefix: str = "qnash") -> Iterator[None]:
    """A QnashError raised inside (a `with` block, or a function it decorates) becomes one
    line on stderr, `PREFIX: ...`, and `typer.Exit(e.exit_code)`; anything else passes."""
    try:
        yield
    except QnashError as e:
        say(f"{prefix}: {one_line(e)}")
        raise typer.Exit(e.exit_code) from None


def bus_errors(fn: Callable[[], T]) -> T:
    """fn(), with bus and run failures (a QnashError: BusError, Refused, NoCoordinator,
    PlayerError, JammerError, CoordinatorError, ...) one line and their exit code. Zenoh's
    own errors reach here as BusError (qnash.bus.open_session); any other exception is a bug
    and shows as one."""
    with errors_to_exit():
        return fn()


def fail(line: str, code: int = BAD_INPUT) -> NoReturn:
    """One line on stderr and exit with code (default 2: bad input)."""
    say(line)
    sys.exit(code)


def check_out(cmd: str, out: Path, source: Path, force: bool, flag: str = "--out",
              source_is: str = "the config", what: str = "the recording",
              example: str = "run.mcap") -> None:
    """A file a command will write, checked before anything runs: not its source (the config,
    or the recording read), not a directory or device, not an existing file unless --force
    (nor one another qnash process is writing), and in a folder we can write. Only a check:
    a command that writes `out` itself takes it with `take_out`; one that writes OUT.part
    first takes that (qnash.outfile.whole_file)."""
    if _refuse(cmd, out, source, flag, source_is, what, example):
        if outfile.busy(out):
            fail(f"qnash {cmd}: {flag} {outfile.busy_line(out)}")
        if not force:
            fail(f"qnash {cmd}: {flag} {out} exists; pass --force to overwrite it, or another "
                 f"{flag}")
        if not os.access(out, os.W_OK):
            fail(f"qnash {cmd}: {flag} {out}: not writable")
        return
    try:  # the one true test (root passes os.access checks that /proc then refuses), on a
        # name of its own: another command checking the same `out` meanwhile is no conflict
        out.parent.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=out.parent, prefix=f".{out.name}.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        fail(f"qnash {cmd}: {flag} {out}: cannot write it ({e.strerror or e})")


def take_out(cmd: str, out: Path, source: Path, force: bool, flag: str = "--out",
             source_is: str = "the config", what: str = "the recording",
             example: str = "run.mcap") -> BinaryIO:
    """check_out's checks, and `out` taken in the same step as refusing an existing one
    (qnash.outfile.keep): two commands started at once with the same `out` cannot both
    write it; the second is refused in one line, exit code 2. Kept for the writer's
    qnash.outfile.take(out) (the Recorder's); the command ends with outfile.let_go(out)."""
    _refuse(cmd, out, source, flag, source_is, what, example)
    try:
        return outfile.keep(out, force)
    except outfile.OutFileError as e:
        fail(f"qnash {cmd}: {flag} {e}")
    except OSError as e:
        fail(f"qnash {cmd}: {flag} {out}: cannot write it ({e.strerror or e})")


def _refuse(cmd: str, out: Path, source: Path, flag: str, source_is: str, what: str,
            example: str) -> bool:
    """Whether out exists; fail when it is the source itself, a directory or not a file."""
    if not (out.exists() or out.is_symlink()):
        return False
    if out.resolve() == source.resolve():
        fail(f"qnash {cmd}: {flag} {out} is {source_is} itself; give {what} another name")
    if out.is_dir():
        fail(f"qnash {cmd}: {flag} {out} is a directory; give a file name, e.g. "
             f"{out}/{example}")
    if not out.is_file():
        fail(f"qnash {cmd}: {flag} {out} is not a regular file")
    return True


# -- options shared by qnash.cli and qnash.cli_trace

def zenoh_config_file(path: Optional[Path]) -> Optional[Path]:
    """A --zenoh-config that Zenoh cannot load is a usage error (one line, exit 2), found
    before any retrying."""
    if path is None:
        return None
    import re

    import zenoh

    try:
        from qnash.bus import load_config

        load_config(path)
    except zenoh.ZError as e:
        msg = re.sub(r" at \S+\.rs:\d+\.?$", "", str(e).strip())  # Zenoh's source location
        where = re.search(r"--> (\d+):(\d+)", msg)
        field = re.search(r'msg: "(.*?)(?:, expected one of .*)?", location: Some\(Location '
                          r'\{ line: (\d+), column: (\d+)', msg)
        if where and "=" in msg:  # a JSON5 syntax error: "line L, column C: expected ..."
            msg = f"line {where[1]}, column {where[2]}: {msg.rsplit('=', 1)[1]}"
        elif field:  # e.g. an unknown key
            msg = f"line {field[2]}, column {field[3]}: {field[1]}"
        raise typer.BadParameter(f"{path}: not a Zenoh config ({' '.join(msg.split())})") from None
    return path


def set_options(values: Optional[list[str]]) -> list[str]:
    """--set's syntax (SECTION.KEY=VALUE), checked as the command line is read: a usage
    error, one line and exit code 2. Whether the key exists and the value fits is the
    config's to say (qnash.config.parse, which the commands give these strings)."""
    for given in values or ():
        try:
            parse_set(given)
        except ConfigError as e:
            raise typer.BadParameter(str(e).removeprefix("--set ")) from None
    return list(values or ())


SetOpt = Annotated[Optional[list[str]], typer.Option(
    "--set", metavar="SECTION.KEY=VALUE", callback=set_options, show_default=False,
    help="Override one key of the config (repeatable, in order; the last of a key wins). "
    "VALUE is a TOML value: --set algorithm.R=1, --set 'algorithm.quantizer=\"half\"', "
    "--set 'dos.intervals=[[0, 5]]'; a bare word that is not TOML is a string: --set "
    "dos.kind=periodic. Checked as the file's keys are; the config with its overrides is "
    "what runs, and what a recording holds (an emulation's players get it too).")]
"""design, schedule, simulate, up, coordinator: overrides of the CONFIG's keys."""

JsonOpt = Annotated[bool, typer.Option("--json", help="Print exactly one JSON object on stdout.")]
RunOpt = Annotated[str, typer.Option("--run", envvar="QNASH_RUN",
                                      help="Run name: the key prefix qnash/RUN/ on the bus.")]
ConnectOpt = Annotated[Optional[list[str]], typer.Option(
    "--connect", help="Zenoh endpoint of the router, e.g. tcp/10.0.0.1:7447 (repeatable; "
    "default tcp/127.0.0.1:7447).", show_default=False)]
ZenohOpt = Annotated[Optional[Path], typer.Option(
    "--zenoh-config", help="Your own Zenoh JSON5 config (TLS, authentication, endpoints, "
    "...); --connect/--listen still apply on top.", exists=True, dir_okay=False,
    show_default=False, callback=zenoh_config_file)]

# Three different --wait options, three names. (The coordinator's, for every player and
# the jammer, is written out on `qnash coordinator` itself.)
WaitCoordinatorOpt = Annotated[float, typer.Option(
    "--wait", min=0, help="Seconds to keep retrying the router and the coordinator at start "
    "(then exit code 1).")]
"""player, jammer: how long to wait for the router and the run's coordinator (its config)."""
WaitRouterOpt = Annotated[Optional[float], typer.Option(
    "--wait", min=0, help="Seconds to keep retrying the router at start (no coordinator "
    "needed).  [default: 5; monitor's live view: until the run is there, or Ctrl-C]",
    show_default=False, metavar="S")]
"""replay, monitor: how long to wait for a Zenoh router only (None: 5 s)."""
