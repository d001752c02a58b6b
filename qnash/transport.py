"""The seam between a process's loop and the network: one `Bus` protocol, two transports.

`qnash.bus.ZenohBus` is the real one (a Zenoh session); `qnash.memory.MemoryNet` hands out
in-memory buses that deliver in one process, in order (the whole run in one process, and
tests). A loop (`run_player`, `run_jammer`, `run_coordinator`) is written once against
this protocol, as httpx's client is against its transport. What a loop needs of a bus:

- publishers: `put(bytes)`; `block=True` for the recording path (a full queue waits rather
  than drops), `low=True` for what may wait behind the round's integers;
- a FIFO subscriber: `recv()` blocks, `try_recv()` does not; messages are (key, bytes);
- queryables: a fixed answer (`answer`) or questions to answer later (`questions`);
  `ask(key, timeout)` is the first answer or None;
- liveliness: a `token(key)` held while the bus is open, `present(keyexpr, on_change)`
  (on_change(key, here), the tokens already held first) and `anyone(key)`;
- `linked()`: whether this bus reaches a router at all (a client whose router is gone).

And here, the few steps every role takes on any bus: fetch the run's config, ask a
queryable until it answers, refuse a role someone holds, watch the coordinator.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Callable, Protocol

from . import wire
from .config import Config, GameModuleError, game_origin, parse
from .errors import BAD_INPUT, ConfigError, QnashError


class Publisher(Protocol):
    def put(self, data: bytes) -> None: ...


class Inbox(Protocol):
    def recv(self) -> tuple[str, bytes]: ...

    def try_recv(self) -> tuple[str, bytes] | None: ...


class Query(Protocol):
    key: str

    def reply(self, data: bytes) -> None: ...


class Questions(Protocol):
    def try_recv(self) -> Query | None: ...


class Bus(Protocol):
    def publisher(self, key: str, block: bool = False, low: bool = False) -> Publisher: ...

    def put(self, key: str, data: bytes) -> None: ...

    def subscribe(self, keyexpr: str, capacity: int) -> Inbox: ...

    def answer(self, key: str, data: bytes) -> None: ...

    def questions(self, keyexpr: str, capacity: int, ring: bool = False) -> Questions: ...

    def ask(self, key: str, timeout: float) -> bytes | None: ...

    def token(self, key: str) -> None: ...

    def present(self, keyexpr: str, on_change: Callable[[str, bool], None]) -> None: ...

    def anyone(self, key: str) -> bool: ...

    def linked(self) -> bool: ...

    def lost(self, why: str) -> None:
        """The run's coordinator is gone: end this process (a Zenoh one exits with code 3)."""

    @property
    def closed(self) -> bool: ...

    # a loop closes its bus when it ends (`with bus or open_bus(...) as b`)
    def __enter__(self) -> Bus: ...

    def __exit__(self, *exc: object) -> None: ...


class BusError(QnashError, RuntimeError):
    pass


class AlreadyPresent(BusError, exit_code=BAD_INPUT):
    """A second process claims a role (a player id, the jammer) that is already here."""


class NoCoordinator(QnashError, RuntimeError):
    pass


@dataclass(frozen=True)
class RunInfo:
    """What every process of a run learns from the coordinator's config queryable."""
    cfg: Config
    rounds: int
    mode: str  # "lockstep" | "realtime"
    game: dict[str, str] | None = None  # a python game: {"base", "digest"} (wire.run_info)


class GameMismatch(QnashError, exit_code=BAD_INPUT):
    """This host's game module is missing or is not the coordinator's: not starting."""


def fetch(bus: Bus, run: str, wait_s: float, who: str = "qnash") -> RunInfo:
    """Ask the coordinator for the run's config, retrying until it answers. A python game
    is loaded from this host (its path relative to the folder the coordinator names) and
    must have the coordinator's digest: else GameMismatch (who: named in its line)."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        data = bus.ask(wire.key(run, "config"), timeout=1.0)
        if data is not None:
            try:
                toml, rounds, mode, game = wire.decode_run(data)
                cfg = parse(toml, "the coordinator's config",
                            base=None if game is None else game["base"], elsewhere=True)
            except GameModuleError as e:
                raise GameMismatch(f"{who}: the run's game is not on this host: {e}") from None
            except (wire.WireError, ConfigError) as e:
                raise NoCoordinator(f"the coordinator of run {run!r} sent a bad config "
                                    f"({e})") from None
            mine = game_origin(cfg)
            if (mine is None) != (game is None) or (
                    mine is not None and game is not None and mine["digest"] != game["digest"]):
                src = getattr(cfg.game, "source", "none")
                raise GameMismatch(
                    f"{who}: this host's game module ({src}, "
                    f"{mine['digest'][:19] if mine else 'none'}...) differs from the "
                    f"coordinator's ({game['digest'][:19] if game else 'none'}...); every "
                    f"process of a run must run the same game: not starting")
            return RunInfo(cfg, rounds, mode, game)
        time.sleep(0.2)
    raise NoCoordinator(f"no coordinator of run {run!r} answered within {wait_s:g} s")


def query(bus: Bus, key: str, wait_s: float, timeout: float = 5.0) -> bytes:
    """The first answer of the queryable at `key`, retrying until it answers."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        data = bus.ask(key, timeout=min(timeout, wait_s))
        if data is not None:
            return data
        time.sleep(0.2)
    raise NoCoordinator(f"nobody answered {key} within {wait_s:g} s")


def check_absent(bus: Bus, run: str, role: str, who: str) -> None:
    """Refuse to take a role whose liveliness token someone else holds."""
    if bus.anyone(wire.key(run, "alive", role)):
        raise AlreadyPresent(f"{who} is already present in run {run!r}; not starting a second one")


def watch_coordinator(bus: Bus, run: str, who: str, grace_s: float = 5.0) -> None:
    """Exit (code 3) with a clear message when the run's coordinator disappears.

    The main loop blocks on a FIFO subscriber with no timeout; this is what keeps it from
    hanging. Two signs, either one enough: the coordinator's liveliness token is deleted
    (it died, its router lives on), or this bus has no router at all for the grace (the
    coordinator was the router, or the router is gone: then no DELETE can arrive). The
    grace lets a normal stop, already on its way, win the race, and a restarted router (the
    session reconnects, the token comes back) cancel it. The watch ends with the bus.
    """
    lock = threading.Lock()
    since: list[float | None] = [None]  # when the token went or the router link was lost

    def gone(why: str) -> None:
        bus.lost(f"qnash {who}: the coordinator of run {run!r} is gone; exiting ({why})")

    def on_change(_key: str, here: bool) -> None:
        with lock:
            since[0] = None if here else time.monotonic()

    def watch() -> None:
        routerless = None
        while not bus.closed:
            time.sleep(0.2)
            now = time.monotonic()
            try:
                linked = bus.linked()
            except Exception:  # the session is closing: the process is on its way out
                return
            routerless = None if linked else (routerless or now)
            with lock:
                token_gone = since[0]
            if bus.closed:
                return
            if routerless is not None and now - routerless > grace_s:
                return gone(f"no router for {grace_s:g} s")
            if token_gone is not None and now - token_gone > grace_s:
                return gone("its liveliness token was deleted")

    bus.present(wire.key(run, "alive", "coordinator"), on_change)
    threading.Thread(target=watch, daemon=True, name="qnash-watch-coordinator").start()
