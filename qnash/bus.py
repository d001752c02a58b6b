"""Opening a Zenoh session: a config from endpoints (or the user's own file), retried."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class BusError(RuntimeError):
    pass


class AlreadyPresent(BusError):
    """A second process claims a role (a player id, the jammer) that is already here."""


_redirected = False


def native_stdout_to_stderr() -> None:
    """Zenoh's (Rust) logger writes to file descriptor 1, which would break `--json`'s one
    object on stdout: point fd 1 at stderr and keep the real stdout for Python alone."""
    global _redirected
    if _redirected:
        return
    _redirected = True
    sys.stdout.flush()
    ours = os.dup(1)
    os.dup2(2, 1)
    sys.stdout = os.fdopen(ours, "w", buffering=1)


def config(connect: list[str] | None = None, listen: list[str] | None = None,
           user_config: Path | None = None) -> zenoh.Config:
    """Router mode when listening, else a client of the router at `connect`.

    Endpoints are explicit and multicast scouting is off: multicast does not cross
    containers or most sandboxes.
    """
    cfg = zenoh.Config.from_file(str(user_config)) if user_config else zenoh.Config()
    if listen:
        cfg.insert_json5("mode", json.dumps("router"))
        cfg.insert_json5("listen/endpoints", json.dumps(list(listen)))
    elif not user_config or connect:
        cfg.insert_json5("mode", json.dumps("client"))
    if connect or not (listen or user_config):
        cfg.insert_json5("connect/endpoints", json.dumps(list(connect or [DEFAULT_ENDPOINT])))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return cfg


def open_session(connect=None, listen=None, user_config=None, wait_s: float = 30.0) -> zenoh.Session:
    """zenoh.open, retried while the router is not up yet (clients fail at once otherwise)."""
    native_stdout_to_stderr()
    zenoh.init_log_from_env_or("error")
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return zenoh.open(config(connect, listen, user_config))
        except zenoh.ZError as e:
            if time.monotonic() > deadline:
                where = ", ".join(connect or listen or [str(user_config or DEFAULT_ENDPOINT)])
                raise BusError(f"cannot open a Zenoh session on {where} within {wait_s:g} s "
                               f"({e})") from None
            time.sleep(0.2)


def check_absent(session: zenoh.Session, run: str, role: str, who: str) -> None:
    """Refuse to take a role whose liveliness token someone else holds."""
    from . import wire

    if any(r.ok is not None for r in session.liveliness().get(wire.key(run, "alive", role),
                                                             timeout=2.0)):
        raise AlreadyPresent(f"{who} is already present in run {run!r}; not starting a second one")


def watch_coordinator(session: zenoh.Session, run: str, who: str, grace_s: float = 5.0):
    """Exit (code 3) with a clear message when the run's coordinator disappears.

    The main loop blocks on a FIFO subscriber with no timeout; this is what keeps it from
    hanging. The grace lets a normal stop, already on its way, win the race, and a
    restarted router (the token comes back when the session reconnects) cancel it.
    """
    from . import wire

    timer: list[threading.Timer] = []

    def gone():
        sys.stderr.write(f"qnash {who}: the coordinator of run {run!r} is gone; exiting\n")
        sys.stderr.flush()
        os._exit(3)

    def on_change(sample):
        while timer:
            timer.pop().cancel()
        if sample.kind == zenoh.SampleKind.DELETE:
            timer.append(threading.Timer(grace_s, gone))
            timer[0].daemon = True
            timer[0].start()

    return session.liveliness().declare_subscriber(wire.key(run, "alive", "coordinator"), on_change)
