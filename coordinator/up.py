"""`qnash up`: the whole emulation on this machine, one OS process per role.

A Zenoh router (a Python session in router mode), the coordinator, the jammer and N
players, each started as a separate process exactly as a person would on separate hosts,
connected to the router on a free loopback port. Every process it started is stopped
before it returns, also on Ctrl-C or when one of them fails.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Up:
    def __init__(self, config: Path, n: int, mode: str, rounds: int | None, out: Path, run: str,
                 extra: list[str] = (), zenoh_configs: dict[str, Path] | None = None,
                 endpoint: str | None = None):
        self.endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
        q = [sys.executable, "-m", "qnash"]
        bus = ["--connect", self.endpoint, "--run", run]
        self.argv = {"router": q + ["router", "--listen", self.endpoint]}
        self.argv["coordinator"] = (q + ["coordinator", str(config), *bus, "--out", str(out),
                                         f"--{mode}", "--json", "--progress"]
                                    + (["--rounds", str(rounds)] if rounds else []) + list(extra))
        self.argv["jammer"] = q + ["jammer", *bus]
        for i in range(1, n + 1):
            self.argv[f"player{i}"] = q + ["player", "--id", str(i), *bus]
        for name, path in (zenoh_configs or {}).items():  # e.g. qnash.secure's, per role
            if name in self.argv:
                self.argv[name] += ["--zenoh-config", str(path)]
        self.procs: dict[str, subprocess.Popen] = {}
        self.cpu_s: dict[str, float] = {}  # user + system CPU seconds of each exited process
        self.rss_mb: dict[str, float] = {}  # and its peak resident memory

    def start(self) -> None:
        for name in self.argv:
            self._start(name)
        pids = ", ".join(f"{name} {p.pid}" for name, p in self.procs.items())
        print(f"qnash up: router on {self.endpoint}; pids: {pids}", file=sys.stderr, flush=True)

    def _start(self, name: str) -> None:
        # own session: a Ctrl-C reaches `up` alone, which then stops everyone in order
        self.procs[name] = subprocess.Popen(
            self.argv[name], start_new_session=True, stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE if name == "coordinator" else subprocess.DEVNULL)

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
        """Until the coordinator exits; the name of a process that failed first, if any."""
        while self.poll("coordinator") is None:
            if (code := self.poll("router")) is not None:
                # the router holds no state: a new one on the same endpoint, and every
                # session reconnects to it (what was in flight is resent or dropped whole)
                self._start("router")
                print(f"qnash up: the router exited (code {code}); restarted it, pid "
                      f"{self.procs['router'].pid}", file=sys.stderr, flush=True)
            for name in self.procs:
                if name not in ("coordinator", "router") and self.poll(name) not in (None, 0):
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
       extra: list[str] = (), zenoh_configs: dict[str, Path] | None = None,
       endpoint: str | None = None) -> tuple[int, dict | None, str]:
    """Returns (exit code, summary or None, a one-line reason when it failed)."""
    u = Up(config, n, mode, rounds, out, run, extra, zenoh_configs, endpoint)
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    failed = None
    try:
        u.start()
        failed = u.wait()
        coord_out = u.procs["coordinator"].stdout.read() if failed is None else b""
    except KeyboardInterrupt:
        u.stop()
        return 130, None, "interrupted; every process stopped"
    finally:
        u.stop()
        signal.signal(signal.SIGTERM, previous)
    codes = u.exit_codes()
    if failed:
        return 1, None, f"{failed} exited with code {codes[failed]}; every process stopped"
    if codes["coordinator"] != 0:
        return codes["coordinator"], None, f"the coordinator exited with code {codes['coordinator']}"
    res = json.loads(coord_out.decode().strip().splitlines()[-1])
    res["exit_codes"] = codes
    res["cpu_s"] = {name: round(c, 3) for name, c in u.cpu_s.items()}
    res["peak_rss_mb"] = {name: round(m, 1) for name, m in u.rss_mb.items()}
    bad = [k for k, c in codes.items() if k != "router" and c != 0]
    return (1 if bad else 0), res, (f"{', '.join(bad)} did not exit cleanly" if bad else "")


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
