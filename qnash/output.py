"""Printing results: one JSON object on stdout, or a readable summary."""

from __future__ import annotations

import json
import math
import sys
from collections.abc import Callable, Mapping, Sequence
from typing import Any

from .stderr import say


def json_safe(v: Any) -> Any:
    """JSON has no infinity: an unbounded figure is null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: json_safe(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [json_safe(x) for x in v]
    return v


def emit_json(obj: Mapping[str, Any]) -> None:
    sys.stdout.write(json.dumps(json_safe(obj), allow_nan=False) + "\n")


def emit_table(title: str, rows: list[tuple[str, object]],
               notes: Sequence[str] = ()) -> None:
    print(title)
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {_fmt(v)}")
    for n in notes:
        print(f"  warning: {n}")


def _fmt(v: object) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, dict):  # a count per kind, say: read as words, not as a Python dict
        return ", ".join(f"{k} {_fmt(x)}" for k, x in v.items()) if v else "none"
    return str(v)


class FewLines:
    """Lines about bad input on stderr: at most one per `every` s, then how many were left
    unsaid, so that a flood cannot bury the terminal (the counts are in the summary)."""

    def __init__(self, who: str, every: float = 0.2,
                 write: Callable[[str], None] | None = None,
                 clock: Callable[[], float] | None = None) -> None:
        """clock: monotonic s (a sans-I/O node's, passed in with its events)."""
        import time

        self.who, self.every, self._clock = who, every, clock or time.monotonic
        self._write = write or say
        self._said, self._unsaid = -1e9, 0

    def __call__(self, line: str) -> None:
        now = self._clock()
        if now - self._said < self.every:
            self._unsaid += 1
            return
        if self._unsaid:
            self._write(f"{self.who}: ({self._unsaid} more lines about dropped messages)")
        self._said, self._unsaid = now, 0
        self._write(line)
