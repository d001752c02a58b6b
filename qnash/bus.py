"""Zenoh: opening a session (a config from endpoints or the user's own file, retried) and
`ZenohBus`, the real transport of qnash.transport's `Bus`."""

from __future__ import annotations

import json
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TypedDict

import zenoh

from .errors import BAD_INPUT
from .transport import BusError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


class Refused(BusError, exit_code=BAD_INPUT):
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


def open_session(connect: list[str] | None = None, listen: list[str] | None = None,
                 user_config: Path | None = None, wait_s: float = 30.0) -> zenoh.Session:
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
            if listen and "already in use" in str(e):
                raise BusError(f"{', '.join(listen)} is taken (another router, or another "
                               "run's?): listen on another, e.g. --listen "
                               "tcp/127.0.0.1:7448") from None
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
    can publish as any player or stop the run. Say so (docs/deployment.md: Access control)."""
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
                             "run (see `qnash secure` and docs/deployment.md, Access control)\n")
            sys.stderr.flush()


def zenoh_error(e: Exception) -> str:
    """Zenoh's message without its Rust source location, on one line."""
    import re

    return " ".join(re.sub(r"\s*(at|-->)?\s*\S+\.rs:\d+(:\d+)?\.?", "", str(e)).split())


class _Inbox:
    def __init__(self, sub: zenoh.Subscriber[zenoh.Handler[zenoh.Sample]]):
        self._sub = sub

    def recv(self) -> tuple[str, bytes]:
        s = self._sub.recv()
        return str(s.key_expr), s.payload.to_bytes()

    def try_recv(self) -> tuple[str, bytes] | None:
        s = self._sub.try_recv()
        return None if s is None else (str(s.key_expr), s.payload.to_bytes())


class _Query:
    def __init__(self, q: zenoh.Query):
        self._q, self.key = q, str(q.key_expr)

    def reply(self, data: bytes) -> None:
        try:
            self._q.reply(self.key, data)
        except (zenoh.ZError, OSError):
            pass  # the asker is gone, or we are closing


class _Questions:
    def __init__(self, queryable: zenoh.Queryable[zenoh.Handler[zenoh.Query]]):
        self._queryable = queryable

    def try_recv(self) -> _Query | None:
        q = self._queryable.try_recv()
        return None if q is None else _Query(q)


class _PublisherOptions(TypedDict, total=False):  # of Session.declare_publisher
    congestion_control: zenoh.CongestionControl
    priority: zenoh.Priority


class ZenohBus:
    """A Zenoh session as a `qnash.transport.Bus`. Declarations live as long as the bus."""

    def __init__(self, session: zenoh.Session):
        self.session = session
        self._keep: list[object] = []  # declared entities: undeclared when the session closes
        self._closed = False
        # The coordinator watch's linked(), on a thread of its own, against close(): a thread
        # still inside zenoh while the process exits crashes it (SIGSEGV/SIGABRT as the
        # runtime is torn down; tests/test_bus.py). Not around put: a zenoh callback's put
        # (the coordinator's wake) waiting on a lock the loop holds inside zenoh could deadlock
        self._use = threading.Lock()

    @property
    def closed(self) -> bool:
        return self._closed

    def publisher(self, key: str, block: bool = False, low: bool = False) -> zenoh.Publisher:
        opts: _PublisherOptions = {}
        if block:
            opts["congestion_control"] = zenoh.CongestionControl.BLOCK
        if low:
            opts["priority"] = zenoh.Priority.DATA_LOW
        return self.session.declare_publisher(key, **opts)

    def put(self, key: str, data: bytes) -> None:
        if self._closed:
            raise BusError("the bus is closed")
        self.session.put(key, data)

    def subscribe(self, keyexpr: str, capacity: int) -> _Inbox:
        sub = self.session.declare_subscriber(keyexpr, zenoh.handlers.FifoChannel(capacity))
        self._keep.append(sub)
        return _Inbox(sub)

    def answer(self, key: str, data: bytes) -> None:
        self._keep.append(self.session.declare_queryable(key, lambda q: q.reply(key, data)))

    def questions(self, keyexpr: str, capacity: int, ring: bool = False) -> _Questions:
        handler: zenoh.handlers.RingChannel[zenoh.Query] | zenoh.handlers.FifoChannel[zenoh.Query]
        handler = (zenoh.handlers.RingChannel if ring else zenoh.handlers.FifoChannel)(capacity)
        q = self.session.declare_queryable(keyexpr, handler)
        self._keep.append(q)
        return _Questions(q)

    def ask(self, key: str, timeout: float) -> bytes | None:
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        return None

    def token(self, key: str) -> None:
        self._keep.append(self.session.liveliness().declare_token(key))

    def present(self, keyexpr: str, on_change: Callable[[str, bool], None]) -> None:
        def changed(s: zenoh.Sample) -> None:
            on_change(str(s.key_expr), s.kind == zenoh.SampleKind.PUT)
        self._keep.append(self.session.liveliness().declare_subscriber(
            keyexpr, changed, history=True))

    def anyone(self, key: str) -> bool:
        return any(r.ok is not None for r in self.session.liveliness().get(key, timeout=2.0))

    def linked(self) -> bool:
        with self._use:
            if self._closed:
                raise BusError("the bus is closed")
            return any(True for _ in self.session.info.routers_zid())

    def lost(self, why: str) -> None:
        """The loop blocks on a subscriber with no timeout: exit, in one line, code 3."""
        sys.stderr.write(why + "\n")
        sys.stderr.flush()
        os._exit(3)

    def close(self) -> None:
        with self._use:  # waits for a call under way; none starts after
            self._closed = True
        self._keep.clear()
        self.session.close()  # type: ignore[no-untyped-call]  # unannotated in zenoh's stub

    def __enter__(self) -> ZenohBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def open_bus(connect: list[str] | None = None, listen: list[str] | None = None,
             user_config: Path | None = None, wait_s: float = 30.0) -> ZenohBus:
    """open_session as a Bus."""
    return ZenohBus(open_session(connect, listen, user_config, wait_s))
