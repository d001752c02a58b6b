"""One line on stderr, in one write.

`print(line, file=sys.stderr)` writes the text and its newline in two calls; under
PYTHONUNBUFFERED (common in containers and CI) each is its own write(2), and when several
processes share one stderr (`qnash up`'s children do) another's line lands between them:
"...round 52 openqnash: round 51: ...". A line written whole is one write(2) (atomic on
a pipe up to PIPE_BUF, 4 KiB), so lines of several processes never mix.

This module imports nothing of qnash: any module can import it.
"""

from __future__ import annotations

import sys


def say(line: str) -> None:
    """Write line and its newline to stderr in one call, and flush."""
    sys.stderr.write(line + "\n")
    sys.stderr.flush()
