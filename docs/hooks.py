"""MkDocs hook: docs/cli.md's command reference, generated from the CLI when the site is
built (typer's own Markdown generator, `typer qnash.cli utils docs`), so it cannot drift
from `qnash --help`."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

MARKER = "<!-- the command reference: generated from the CLI by docs/hooks.py -->"


def reference() -> str:
    p = subprocess.run([sys.executable, "-m", "typer", "qnash.cli", "utils", "docs",
                        "--name", "qnash", "--title", "qnash"],
                       capture_output=True, text=True, check=True)
    # typer's page starts at '#': under this page's own title, one level down
    return "\n".join("#" + ln if ln.startswith("#") else ln for ln in p.stdout.splitlines())


def on_page_markdown(markdown: str, page: Any, **_: Any) -> str:
    if page.file.src_uri != "cli.md":
        return markdown
    if MARKER not in markdown:
        raise RuntimeError(f"docs/cli.md lacks its marker {MARKER}")
    return markdown.replace(MARKER, reference())
