"""`qnash up`: the whole emulation on this machine, one OS process per role.

A Zenoh router (a Python session in router mode), the coordinator, the jammer and N
players, each started as a separate process exactly as a person would on separate hosts,
connected to the router on a free loopback port. Every process it started is stopped
before it returns, also on Ctrl-C or when one of them fails.
"""

from __future__ import annotations

import ctypes
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import NoReturn

from qnash.coordinator.summary import Summary
from qnash.errors import BAD_INPUT, QnashError
from qnash.stderr import say

_libc = ctypes.CDLL(None, use_errno=True)
PR_SET_PDEATHSIG = 1


class UpError(QnashError, RuntimeError):
    pass


EARLY_S = 10.0  # s the coordinator has to exit after a process left before the run's end


# qnash.bus.DEFAULT_ENDPOINT's port (not imported: that would load zenoh into `up`), where
# `qnash monitor` looks when given no --connect
DEFAULT_PORT = 7447


def free_port(prefer: int = 0) -> int:
    """`prefer` if it is free on loopback, else any free port."""
    for port in ((prefer, 0) if prefer else (0,)):
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return int(s.getsockname()[1])
    raise OSError("no free port on 127.0.0.1")


def listening(port: int) -> bool:
    """Whether something listens on that loopback port (one left in TIME_WAIT by the last
    run is nobody's)."""
    try:
        socket.create_connection(("127.0.0.1", port), timeout=1).close()
        return True
    except OSError:
        return False


def _die_with(parent: int) -> Callable[[], None]:
    """In the child, before exec: SIGTERM when `up` dies, however it dies (SIGKILL, the
    OOM killer, a CI timeout), so nothing of a run outlives it."""
    def arm() -> None:
        _libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
        if os.getppid() != parent:  # it died before the line above
            os._exit(1)
    return arm


class Up:
    def __init__(self, config: Path, n: int, mode: str, rounds: int | None, out: Path, run: str,
                 extra: Sequence[str] = (), zenoh_configs: dict[str, Path] | None = None,
                 endpoint: str | None = None, fds: dict[str, list[int]] | None = None,
                 sets: Sequence[str] = (), out_fd: int | None = None) -> None:
        # the default port when free, so that `qnash monitor` finds the run with no flags
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port(DEFAULT_PORT)}"
        self.run = run
        q = [sys.executable, "-m", "qnash"]
        bus = ["--connect", self.endpoint, "--run", run]
        # the summary comes back in a file of our own: stdout belongs to the terminal (a
        # progress bar, a logger or a library may redirect it), and a pipe nobody reads
        # while the child runs can fill and block it
        # (an unlinked temporary file, inherited: nothing is left on disk however `up` ends)
        self._summary = tempfile.TemporaryFile()
        self.summary_file = Path(f"/proc/self/fd/{self._summary.fileno()}")
        # the router says where the run is (a run file, while it serves; `up` already
        # printed the endpoint, so it does not)
        self._chosen = endpoint is not None  # else the default may be taken by the time we bind
        self.router_argv = q + ["router", "--quiet", "--announce", run, "--listen"]
        self.argv = {"router": [*self.router_argv, self.endpoint]}
        self.argv["coordinator"] = (q + ["coordinator", str(config), *bus, "--out", str(out),
                                         f"--{mode}", "--progress", "--force",
                                         "--summary-file", str(self.summary_file)]
                                    + (["--rounds", str(rounds)] if rounds else [])
                                    # the same overrides: the effective config is the
                                    # coordinator's to serve (the others fetch it) and record
                                    + [f"--set={s}" for s in sets] + list(extra)
                                    # `out`, taken by the CLI (qnash.outfile): inherited
                                    + ([f"--out-fd={out_fd}"] if out_fd is not None else []))
        self.argv["jammer"] = q + ["jammer", *bus]
        for i in range(1, n + 1):
            self.argv[f"player{i}"] = q + ["player", "--id", str(i), *bus]
        for name, path in (zenoh_configs or {}).items():  # e.g. qnash.secure's, per role
            if name in self.argv:
                self.argv[name] += ["--zenoh-config", str(path)]
        self.router_extra = self.argv["router"][len(self.router_argv) + 1:]
        # file descriptors a process inherits: its summary file, qnash.secure.in_memory's
        self.fds = {name: list(v) for name, v in (fds or {}).items()}
        self.fds.setdefault("coordinator", []).append(self._summary.fileno())
        if out_fd is not None:
            self.fds["coordinator"].append(out_fd)
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.cpu_s: dict[str, float] = {}  # user + system CPU seconds of each exited process
        self.rss_mb: dict[str, float] = {}  # and its peak resident memory

    def start(self) -> None:
        self._start_router()
        for name in self.argv:
            if name != "router":
                self._start(name)
        pids = ", ".join(f"{name} {p.pid}" for name, p in self.procs.items())
        if (not self._chosen and not self.endpoint.endswith(f":{DEFAULT_PORT}")
                and listening(DEFAULT_PORT)):
            # the default port is someone else's: a calm line, and how to watch this run
            # (a port left in TIME_WAIT by the last run is nobody's: nothing to say)
            say(f"qnash up: {DEFAULT_PORT} is taken (another run?): this run's router is on "
                f"{self.endpoint} (qnash monitor --connect {self.endpoint} watches it)")
        say(f"qnash up: router on {self.endpoint}; pids: {pids}")

    def _start_router(self, tries: int = 3) -> None:
        """The router first, and the others only once it listens: a port found free can be
        taken by another run before our router binds it (then a free one is tried)."""
        import select

        for attempt in range(tries):
            r, w = os.pipe()
            self.argv["router"] = [*self.router_argv, self.endpoint, *self.router_extra,
                                   "--ready-fd", str(w)]
            self._start("router", extra_fds=[w])
            os.close(w)
            with os.fdopen(r, "rb") as f:  # "ready", or EOF when it exited
                ready = bool(select.select([f], [], [], 30.0)[0]) and f.readline() == b"ready\n"
            if ready:
                return
            p = self.procs["router"]
            if p.poll() is None:
                p.kill()
            code = p.wait()
            if self._chosen or attempt == tries - 1:
                raise UpError(f"the router could not listen on {self.endpoint} (exit code {code})")
            old, self.endpoint = self.endpoint, f"tcp/127.0.0.1:{free_port()}"
            for argv in self.argv.values():
                argv[:] = [self.endpoint if a == old else a for a in argv]

    def _start(self, name: str, extra_fds: Sequence[int] = ()) -> None:
        # own session: a Ctrl-C reaches `up` alone, which then stops everyone in order
        self.procs[name] = subprocess.Popen(
            self.argv[name], start_new_session=True, stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, preexec_fn=_die_with(os.getpid()),
            pass_fds=[*self.fds.get(name, ()), *extra_fds])

    def summary(self) -> Summary | None:
        try:
            self._summary.seek(0)
            res: Summary = json.loads(self._summary.read())  # the coordinator's (Summary)
            return res
        except (OSError, ValueError):
            return None

    def cleanup(self) -> None:
        self._summary.close()

    def poll(self, name: str) -> int | None:
        """Popen.poll, but reaping with wait4 to keep the process's CPU time."""
        p = self.procs[name]
        if p.returncode is None:
            try:
                pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            except ChildProcessError:
                return p.poll()
            if pid:
                p.returncode = os.waitstatus_to_exitcode(status)
                self.cpu_s[name] = ru.ru_utime + ru.ru_stime
                self.rss_mb[name] = ru.ru_maxrss / 1024
        return p.returncode

    def wait(self) -> str | None:
        """Until the coordinator exits; the name of a process that failed first, if any: one
        that exited with an error, or with 0 before the run ended (before the coordinator
        wrote its summary, which it does before it tells anyone to stop) and the
        coordinator still running EARLY_S later (it stops everyone when it fails, and exits)."""
        early: dict[str, float] = {}  # exited 0 before the summary: when it was seen
        while self.poll("coordinator") is None:
            if (code := self.poll("router")) is not None:
                # the router holds no state: a new one on the same endpoint, and every
                # session reconnects to it (what was in flight is resent or dropped whole)
                self._start_router(tries=1)
                say(f"qnash up: the router exited (code {code}); restarted it, pid "
                    f"{self.procs['router'].pid}")
            for name in self.procs:
                if name in ("coordinator", "router"):
                    continue
                code = self.poll(name)
                if code not in (None, 0):
                    return name
                if code == 0 and name not in early and self.summary() is None:
                    early[name] = time.monotonic()
                if (name in early and time.monotonic() - early[name] > EARLY_S
                        and self.summary() is None):
                    return name
            time.sleep(0.05)
        # the coordinator said stop: the others exit by themselves
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(
                self.poll(name) is None for name in self.procs if name != "router"):
            time.sleep(0.02)
        return None

    def stop(self) -> None:
        """Terminate every process still running (router last), then kill the stubborn."""
        order = [n for n in self.procs if n != "router"] + ["router"]
        for name in order:
            p = self.procs.get(name)
            if p and self.poll(name) is None:
                p.terminate()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(self.poll(n) is None for n in order):
            time.sleep(0.02)
        for name in order:
            if self.poll(name) is None:
                self.procs[name].kill()
                while self.poll(name) is None:
                    time.sleep(0.01)

    def exit_codes(self) -> dict[str, int | None]:
        return {name: p.returncode for name, p in self.procs.items()}


def up(config: Path, n: int, mode: str, rounds: int | None, out: Path, run: str = "default",
       extra: Sequence[str] = (), zenoh_configs: dict[str, Path] | None = None,
       endpoint: str | None = None, fds: dict[str, list[int]] | None = None,
       sets: Sequence[str] = (), out_fd: int | None = None
       ) -> tuple[int, Summary | None, str]:
    """Returns (exit code, summary or None, a one-line reason when it failed). sets: the
    config's --set overrides (SECTION.KEY=VALUE), passed to the coordinator; out_fd: `out`
    already open and locked (qnash.outfile.keep), which the coordinator inherits."""
    u = Up(config, n, mode, rounds, out, run, extra, zenoh_configs, endpoint, fds, sets, out_fd)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    failed = None
    try:
        u.start()
        failed = u.wait()
        res = u.summary()
    except KeyboardInterrupt:
        u.stop()
        return 130, None, "interrupted; every process stopped"
    except UpError as e:
        return 1, None, f"{e}; every process stopped"
    finally:
        u.stop()
        u.cleanup()
        signal.signal(signal.SIGTERM, previous)
    codes = u.exit_codes()
    if failed:  # 2 (bad input: its own line said why, e.g. its python game's) is up's code too
        code = codes[failed]
        return (2 if code == BAD_INPUT else 1), None, (
            f"{failed} exited with code {code}"
            + (" before the run ended (its python game's code ended it?)" if code == 0 else "")
            + "; every process stopped")
    if res is None:
        return codes["coordinator"] or 1, None, (f"the coordinator exited with code "
                                                 f"{codes['coordinator']} and no summary")
    res["exit_codes"] = codes
    res["cpu_s"] = {name: round(c, 3) for name, c in u.cpu_s.items()}
    res["peak_rss_mb"] = {name: round(m, 1) for name, m in u.rss_mb.items()}
    if "lost" in res:
        from qnash.coordinator.summary import describe_lost

        return 1, res, f"the recording {res['mcap']} is incomplete: {describe_lost(res['lost'])}"
    bad = [k for k, c in codes.items() if k != "router" and c != 0]
    return (1 if bad else 0), res, (f"{', '.join(bad)} did not exit cleanly" if bad else "")


def _raise_interrupt(signum: int, frame: FrameType | None) -> NoReturn:
    raise KeyboardInterrupt
