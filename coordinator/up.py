"""`qnash up`: the whole emulation on this machine, one OS process per role.

A Zenoh router (a Python session in router mode), the coordinator, the jammer and N
players, each started as a separate process exactly as a person would on separate hosts,
connected to the router on a free loopback port. Every process it started is stopped
before it returns, also on Ctrl-C or when one of them fails.
"""

from __future__ import annotations

import json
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
                 extra: list[str] = ()):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        q = [sys.executable, "-m", "qnash"]
        bus = ["--connect", self.endpoint, "--run", run]
        self.argv = {"router": q + ["router", "--listen", self.endpoint]}
        self.argv["coordinator"] = (q + ["coordinator", str(config), *bus, "--out", str(out),
                                         f"--{mode}", "--json", "--progress"]
                                    + (["--rounds", str(rounds)] if rounds else []) + list(extra))
        self.argv["jammer"] = q + ["jammer", *bus]
        for i in range(1, n + 1):
            self.argv[f"player{i}"] = q + ["player", "--id", str(i), *bus]
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self) -> None:
        for name, argv in self.argv.items():
            # own session: a Ctrl-C reaches `up` alone, which then stops everyone in order
            self.procs[name] = subprocess.Popen(
                argv, start_new_session=True, stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE if name == "coordinator" else subprocess.DEVNULL)

    def wait(self) -> str | None:
        """Until the coordinator exits; the name of a process that failed first, if any."""
        coord = self.procs["coordinator"]
        while coord.poll() is None:
            for name, p in self.procs.items():
                if name != "coordinator" and p.poll() not in (None, 0):
                    return name
            time.sleep(0.05)
        # the coordinator said stop: the others exit by themselves
        deadline = time.monotonic() + 10
        for name, p in self.procs.items():
            if name != "router":
                try:
                    p.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    pass
        return None

    def stop(self) -> None:
        """Terminate every process still running (router last), then kill the stubborn."""
        order = [n for n in self.procs if n != "router"] + ["router"]
        for name in order:
            p = self.procs.get(name)
            if p and p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + 5
        for name in order:
            p = self.procs.get(name)
            if p is None:
                continue
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def exit_codes(self) -> dict[str, int | None]:
        return {name: p.returncode for name, p in self.procs.items()}


def up(config: Path, n: int, mode: str, rounds: int | None, out: Path, run: str = "default",
       extra: list[str] = ()) -> tuple[int, dict | None, str]:
    """Returns (exit code, summary or None, a one-line reason when it failed)."""
    u = Up(config, n, mode, rounds, out, run, extra)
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
    bad = [k for k, c in codes.items() if k != "router" and c != 0]
    return (1 if bad else 0), res, (f"{', '.join(bad)} did not exit cleanly" if bad else "")


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt
