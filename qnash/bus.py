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


class Refused(BusError):
    """The router is there but refuses this session: wrong or missing credentials."""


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


def load_config(path: Path) -> zenoh.Config:
    """A Zenoh config file; a /proc/self/fd/N (what `qnash up --secure` hands its children,
    so that no secret is on disk) is read as JSON5: Zenoh wants an extension."""
    if not str(path).startswith("/proc/self/fd/"):
        return zenoh.Config.from_file(str(path))
    try:
        text = Path(path).read_text()
    except OSError as e:
        raise zenoh.ZError(f"cannot read {path}: {e.strerror}") from None
    return zenoh.Config.from_json5(text)


def config(connect: list[str] | None = None, listen: list[str] | None = None,
           user_config: Path | None = None) -> zenoh.Config:
    """Router mode when listening, else a client of the router at `connect`.

    Endpoints are explicit and multicast scouting is off: multicast does not cross
    containers or most sandboxes.
    """
    cfg = load_config(user_config) if user_config else zenoh.Config()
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
    # Zenoh's own log only when asked for (RUST_LOG=error, ...): our errors are one line each,
    # and its per-retry ERROR lines would bury them
    zenoh.init_log_from_env_or("off")
    deadline = time.monotonic() + wait_s
    cfg = config(connect, listen, user_config)
    refused = 0
    while True:
        try:
            return zenoh.open(cfg)
        except zenoh.ZError as e:
            # Zenoh says the same for "nobody there" and "credentials refused": a router
            # that accepts TCP but not the session, three times, refuses us. Said at once.
            if not listen and (ep := _reachable(cfg)) and _has_credentials(cfg):
                refused += 1
                if refused >= 3:
                    raise Refused(f"the router at {ep} refused the session: wrong or unknown "
                                  "user/password in the --zenoh-config file") from None
            else:
                refused = 0
            if time.monotonic() > deadline:
                where = ", ".join(connect or listen or [str(user_config or DEFAULT_ENDPOINT)])
                raise BusError(f"cannot open a Zenoh session on {where} within {wait_s:g} s "
                               f"({zenoh_error(e)})") from None
            time.sleep(0.2)


def _has_credentials(cfg: zenoh.Config) -> bool:
    try:
        return json.loads(cfg.get_json("transport/auth/usrpwd/user")) not in (None, "")
    except (zenoh.ZError, ValueError):
        return False


def _reachable(cfg: zenoh.Config) -> str | None:
    """The first tcp/ connect endpoint that accepts a TCP connection, if any."""
    import socket

    try:
        eps = json.loads(cfg.get_json("connect/endpoints"))
    except (zenoh.ZError, ValueError):
        return None
    for ep in eps if isinstance(eps, list) else eps.get("client", []) or []:
        proto, _, addr = str(ep).partition("/")
        host, _, port = addr.split("#")[0].rpartition(":")
        if proto != "tcp" or not port.isdigit():
            continue
        try:
            with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
                return str(ep)
        except OSError:
            continue
    return None


def warn_if_open(listen: list[str] | None, user_config: Path | None) -> None:
    """A router on a non-loopback address without access control: anyone who reaches it
    can publish as any player or stop the run. Say so (README: Access control)."""
    import ipaddress

    if not listen:
        return
    if user_config is not None:
        try:
            cfg = load_config(user_config)
            if json.loads(cfg.get_json("access_control/enabled")) is True:
                return
        except (zenoh.ZError, ValueError):
            pass
    for ep in listen:
        host = str(ep).partition("/")[2].split("#")[0].rpartition(":")[0].strip("[]")
        try:
            loop = ipaddress.ip_address(host).is_loopback
        except ValueError:
            loop = host == "localhost"
        if not loop:
            sys.stderr.write(f"qnash: warning: listening on {ep} without access control: "
                             "anyone who can reach it can publish as any player or stop the "
                             "run (see `qnash secure` and README's Access control)\n")
            sys.stderr.flush()


def zenoh_error(e: Exception) -> str:
    """Zenoh's message without its Rust source location, on one line."""
    import re

    return " ".join(re.sub(r"\s*(at|-->)?\s*\S+\.rs:\d+(:\d+)?\.?", "", str(e)).split())


def check_absent(session: zenoh.Session, run: str, role: str, who: str) -> None:
    """Refuse to take a role whose liveliness token someone else holds."""
    from . import wire

    if any(r.ok is not None for r in session.liveliness().get(wire.key(run, "alive", role),
                                                             timeout=2.0)):
        raise AlreadyPresent(f"{who} is already present in run {run!r}; not starting a second one")


def watch_coordinator(session: zenoh.Session, run: str, who: str, grace_s: float = 5.0):
    """Exit (code 3) with a clear message when the run's coordinator disappears.

    The main loop blocks on a FIFO subscriber with no timeout; this is what keeps it from
    hanging. Two signs, either one enough: the coordinator's liveliness token is deleted
    (it died, its router lives on), or this session has no router at all for the grace
    (the coordinator was the router, or the router is gone: then no DELETE can arrive).
    The grace lets a normal stop, already on its way, win the race, and a restarted router
    (the session reconnects, the token comes back) cancel it.
    """
    from . import wire

    lock = threading.Lock()
    since: list[float | None] = [None]  # when the token went or the router link was lost

    def gone(why: str):
        sys.stderr.write(f"qnash {who}: the coordinator of run {run!r} is gone; exiting "
                         f"({why})\n")
        sys.stderr.flush()
        os._exit(3)

    def on_change(sample):
        with lock:
            since[0] = time.monotonic() if sample.kind == zenoh.SampleKind.DELETE else None

    def watch():
        routerless = None
        while True:
            time.sleep(0.2)
            now = time.monotonic()
            try:
                linked = any(True for _ in session.info.routers_zid())
            except Exception:  # the session is closing: the process is on its way out
                return
            routerless = None if linked else (routerless or now)
            with lock:
                token_gone = since[0]
            if routerless is not None and now - routerless > grace_s:
                gone(f"no router for {grace_s:g} s")
            if token_gone is not None and now - token_gone > grace_s:
                gone("its liveliness token was deleted")

    threading.Thread(target=watch, daemon=True, name="qnash-watch-coordinator").start()
    return session.liveliness().declare_subscriber(wire.key(run, "alive", "coordinator"), on_change)
