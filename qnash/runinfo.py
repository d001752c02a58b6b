"""What every process of a run learns from the coordinator's config queryable."""

from __future__ import annotations

from dataclasses import dataclass

from . import wire
from .config import Config
from .transport import NoCoordinator, query  # noqa: F401  (their home)
from .transport import fetch as _fetch


@dataclass(frozen=True)
class RunInfo:
    cfg: Config
    rounds: int
    mode: str  # "lockstep" | "realtime"

    def reply(self) -> bytes:
        return wire.run_info(self.cfg.text, self.rounds, self.mode)


def fetch(bus, run: str, wait_s: float) -> RunInfo:
    """Ask the coordinator for the run's config, retrying until it answers."""
    return RunInfo(*_fetch(bus, run, wait_s))
