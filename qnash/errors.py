"""The one base of qnash's own errors, and what each means as an exit code.

Every error the project raises on purpose (a bad config, a refused file, a run that failed)
is a `QnashError`: str() is one line saying what is wrong, and `exit_code` is the code the
command line exits with when it reaches it (qnash.cli_common turns it into one line on
stderr, `qnash: ...`). Anything else that escapes is a bug, and shows as one (a traceback).

A subclass sets its code on its class line, so that it stays one line (ConfigError below).

This module imports nothing of qnash: any module can import it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

OK = 0
FAILED = 1      # the run failed, or what it wrote is incomplete; a recording not verified
BAD_INPUT = 2   # a bad config, flag or file; a file refused; credentials refused; a role taken
GONE = 3        # the coordinator is gone (players and the jammer: qnash.bus.watch_coordinator)
INTERRUPTED = 130  # Ctrl-C, SIGTERM


class QnashError(Exception):
    """One of qnash's own errors: str() is one line; the CLI exits with `exit_code`."""

    exit_code: int = FAILED

    def __init_subclass__(cls, exit_code: int | None = None, **kw: object) -> None:
        super().__init_subclass__(**kw)
        if exit_code is not None:
            cls.exit_code = exit_code


def brief(e: BaseException, limit: int = 200) -> str:
    """What an exception says (one raised by the user's code: a game's), on one line of at
    most `limit` characters."""
    s = " ".join(str(e).split())
    return s if len(s) <= limit else s[:limit - 3] + "..."


class ConfigError(QnashError, ValueError, exit_code=BAD_INPUT):
    """A bad config: str() is one line naming the key and the problem. Here, not in
    qnash.config, because qnash.overrides raises it too, and qnash.config imports that."""


class Diverged(QnashError, exit_code=BAD_INPUT):
    """A valid config whose run's state is not finite any more: one line naming the round and
    the player. Exit code 2, as bad input: the run is a pure function of the config (and
    --rounds), so the same config diverges again, wherever it runs."""

    @classmethod
    def at(cls, k: int, i: int, s: Sequence[float] | Any,
           n: int | None = None) -> "Diverged":
        """After round k, player i (0-based, as Players.nonfinite() names it) holds the state
        s (its row: x_i at i, y_ij elsewhere, y_ii at n in the separate reading), not all
        finite."""
        j = next(j for j, v in enumerate(s) if not math.isfinite(v))
        name = f"x_{i + 1}" if j == i else f"y_{i + 1},{(i if j == n else j) + 1}"
        return cls(f"round {k}: the state of player {i + 1} is not finite ({name} = {s[j]}): "
                   f"the iteration diverges (see qnash design: ||H||, rho(Hbar))")
