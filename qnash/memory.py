"""An in-memory network: the `qnash.transport.Bus` of processes that share one Python process.

`MemoryNet` is the router; `net.bus()` is one process's session on it. A put reaches every
matching subscriber (of every bus, the sender's own too, as in Zenoh) in the order it was
put, under one lock, so the whole net is totally ordered. Subscribers never drop (an
unbounded FIFO: the recording path's BLOCK), a `ring` of questions keeps its last ones.
Liveliness tokens go when their bus closes. Key expressions: `*` is one chunk, `**` any
number (the subset qnash uses).

This is what `qnash.simulator.inprocess` runs a whole emulation on (PlayerNodes, the
Medium and the CoordinatorNode, each in its loop, in threads): the same loops as over Zenoh.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Callable

from .transport import BusError


def matches(keyexpr: str, key: str) -> bool:
    """Zenoh's `*` (one chunk) and `**` (zero or more chunks) against a concrete key."""
    return _match(keyexpr.split("/"), key.split("/"))


def _match(e: list[str], k: list[str]) -> bool:
    if not e:
        return not k
    if e[0] == "**":
        return any(_match(e[1:], k[j:]) for j in range(len(k) + 1))
    return bool(k) and (e[0] == "*" or e[0] == k[0]) and _match(e[1:], k[1:])


class BusClosed(BusError):
    """recv() on a bus that was closed (or lost its coordinator) with nothing left."""


class _Inbox:
    def __init__(self, bus: MemoryBus):
        self._bus = bus
        self._q: deque[tuple[str, bytes]] = deque()
        self._ready = threading.Condition(bus._net._lock)

    def _push(self, key: str, data: bytes) -> None:  # under the net's lock
        self._q.append((key, data))
        self._ready.notify()

    def recv(self) -> tuple[str, bytes]:
        with self._ready:
            while not self._q:
                if self._bus._closed:
                    raise BusClosed(self._bus.why or "the bus is closed")
                self._ready.wait()
            return self._q.popleft()

    def try_recv(self) -> tuple[str, bytes] | None:
        with self._ready:
            return self._q.popleft() if self._q else None


class _Query:
    data: bytes | None  # the reply, once there is one

    def __init__(self, key: str):
        self.key, self.data, self.done = key, None, threading.Event()

    def reply(self, data: bytes) -> None:
        self.data = data
        self.done.set()


class _Questions:
    def __init__(self, capacity: int, ring: bool):
        self._q: deque[_Query] = deque(maxlen=capacity if ring else None)

    def try_recv(self) -> _Query | None:
        try:
            return self._q.popleft()
        except IndexError:
            return None


class _Publisher:
    def __init__(self, bus: MemoryBus, key: str):
        self._bus, self._key = bus, key

    def put(self, data: bytes) -> None:
        self._bus.put(self._key, data)


class MemoryBus:
    """One process's session on a MemoryNet."""

    def __init__(self, net: MemoryNet):
        self._net = net
        self._closed = False
        self._tokens: list[str] = []
        self._inboxes: list[_Inbox] = []
        self.why = ""

    @property
    def closed(self) -> bool:
        return self._closed

    def publisher(self, key: str, block: bool = False, low: bool = False) -> _Publisher:
        return _Publisher(self, key)  # nothing is ever dropped, nothing overtakes

    def put(self, key: str, data: bytes) -> None:
        if self._closed:
            raise RuntimeError("put on a closed bus")
        net = self._net
        with net._lock:
            for owner, expr, inbox in net._subs:
                if not owner._closed and matches(expr, key):
                    inbox._push(key, bytes(data))

    def subscribe(self, keyexpr: str, capacity: int) -> _Inbox:
        inbox = _Inbox(self)
        with self._net._lock:
            self._net._subs.append((self, keyexpr, inbox))
            self._inboxes.append(inbox)
        return inbox

    def answer(self, key: str, data: bytes) -> None:
        with self._net._lock:
            self._net._answers.append((self, key, data))

    def questions(self, keyexpr: str, capacity: int, ring: bool = False) -> _Questions:
        qs = _Questions(capacity, ring)
        with self._net._lock:
            self._net._questions.append((self, keyexpr, qs))
        return qs

    def ask(self, key: str, timeout: float) -> bytes | None:
        net = self._net
        with net._lock:
            for owner, expr, data in net._answers:
                if not owner._closed and matches(expr, key):
                    return data
            asked = [qs for owner, expr, qs in net._questions
                     if not owner._closed and matches(expr, key)]
            q = _Query(key)
            for qs in asked:
                qs._q.append(q)
        if asked and q.done.wait(timeout):
            return q.data
        return None

    def token(self, key: str) -> None:
        with self._net._lock:
            self._tokens.append(key)
            self._net._changed(key, True)

    def present(self, keyexpr: str, on_change: Callable[[str, bool], None]) -> None:
        net = self._net
        with net._lock:
            net._watchers.append((self, keyexpr, on_change))
            for key in net._held():
                if matches(keyexpr, key):
                    on_change(key, True)

    def anyone(self, key: str) -> bool:
        with self._net._lock:
            return any(matches(key, k) for k in self._net._held())

    def linked(self) -> bool:
        return not self._closed

    def lost(self, why: str) -> None:
        """The coordinator is gone: this bus closes, and its loop's recv() raises BusClosed."""
        self.why = why
        self.close()

    def close(self) -> None:
        net = self._net
        with net._lock:
            if self._closed:
                return
            self._closed = True
            for key in self._tokens:
                net._changed(key, False)
            for inbox in self._inboxes:
                inbox._ready.notify_all()

    def __enter__(self) -> MemoryBus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class MemoryNet:
    """The router of in-memory buses."""

    def __init__(self) -> None:
        self._lock = threading.RLock()  # a liveliness callback may put
        self._subs: list[tuple[MemoryBus, str, _Inbox]] = []
        self._answers: list[tuple[MemoryBus, str, bytes]] = []
        self._questions: list[tuple[MemoryBus, str, _Questions]] = []
        self._watchers: list[tuple[MemoryBus, str, Callable[[str, bool], None]]] = []
        self._buses: list[MemoryBus] = []

    def bus(self) -> MemoryBus:
        b = MemoryBus(self)
        with self._lock:
            self._buses.append(b)
        return b

    def _held(self) -> list[str]:
        return [k for b in self._buses if not b._closed for k in b._tokens]

    def _changed(self, key: str, here: bool) -> None:  # under the lock
        for owner, expr, on_change in self._watchers:
            if not owner._closed and matches(expr, key):
                on_change(key, here)
