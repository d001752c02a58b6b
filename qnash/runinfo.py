"""What every process of a run learns from the coordinator's config queryable."""

from __future__ import annotations

import time
from dataclasses import dataclass

import zenoh

from . import wire
from .config import Config, ConfigError, parse


@dataclass(frozen=True)
class RunInfo:
    cfg: Config
    rounds: int
    mode: str  # "lockstep" | "realtime"

    def reply(self) -> bytes:
        return wire.pack({"toml": self.cfg.text, "rounds": self.rounds, "mode": self.mode})


class NoCoordinator(RuntimeError):
    pass


def fetch(session: zenoh.Session, run: str, wait_s: float) -> RunInfo:
    """Ask the coordinator for the run's config, retrying until it answers."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        for reply in session.get(wire.key(run, "config"), timeout=1.0):
            if reply.ok is None:
                continue
            try:
                m = wire.unpack(reply.ok.payload.to_bytes())
                return RunInfo(parse(m["toml"], "the coordinator's config"), int(m["rounds"]),
                               str(m["mode"]))
            except (wire.WireError, KeyError, TypeError, ValueError, ConfigError) as e:
                raise NoCoordinator(f"the coordinator of run {run!r} sent a bad config ({e})") from None
        time.sleep(0.2)
    raise NoCoordinator(f"no coordinator of run {run!r} answered within {wait_s:g} s")


def query(session: zenoh.Session, key: str, wait_s: float, timeout: float = 5.0) -> bytes:
    """The first answer of the queryable at `key`, retrying until it answers."""
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        for reply in session.get(key, timeout=min(timeout, wait_s)):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
        time.sleep(0.2)
    raise NoCoordinator(f"nobody answered {key} within {wait_s:g} s")
