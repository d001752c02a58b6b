"""Printing results: one JSON object on stdout, or a readable summary."""

from __future__ import annotations

import json
import math
import sys


def _clean(v):
    """JSON has no infinity: an unbounded figure is null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def emit_json(obj: dict) -> None:
    sys.stdout.write(json.dumps(_clean(obj), allow_nan=False) + "\n")


def emit_table(title: str, rows: list[tuple[str, object]], notes: list[str] = ()) -> None:
    print(title)
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"  {k:<{width}}  {_fmt(v)}")
    for n in notes:
        print(f"  warning: {n}")


def _fmt(v) -> str:
    if isinstance(v, float):
        return "inf" if math.isinf(v) else f"{v:.6g}"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)
