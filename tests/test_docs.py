"""The docs site (docs/, mkdocs.yml) and README's links into it: `mkdocs build --strict`
checks every relative link and anchor of the site; these tests also hold README's links,
the generated command reference and the summary's table to what the code says."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest
import typer

from qnash.cli import app
from qnash.coordinator.summary import Summary

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("site")
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir",
                        str(out)], cwd=ROOT, capture_output=True, text=True, timeout=300,
                       env={**os.environ, "NO_MKDOCS_2_WARNING": "1"})
    assert p.returncode == 0, p.stderr
    return out


class _Ids(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.ids: set[str] = set()

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.ids.update(v for k, v in attrs if k == "id" and v)


def ids_of(site: Path, page: str) -> set[str]:
    """The anchors of docs/PAGE.md as built (PAGE/index.html; index.md is the root's)."""
    html = site / ("index.html" if page == "index" else f"{page}/index.html")
    parser = _Ids()
    parser.feed(html.read_text())
    return parser.ids


def test_the_site_builds_strict_and_holds_every_page(site):
    nav = (ROOT / "mkdocs.yml").read_text()
    pages = sorted(p.stem for p in (ROOT / "docs").glob("*.md"))
    for page in pages:
        assert f"{page}.md" in nav, f"docs/{page}.md is in no nav entry"
        assert ids_of(site, page), page


def test_readmes_links_into_docs_reach_a_page_and_its_anchor(site):
    """README is read on a forge, outside the site: its links are checked here, file and
    anchor, as mkdocs checks the site's own."""
    text = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\(((?!https?:)[^)\s]+)\)", text)
    assert len(links) >= 15, links
    for link in links:
        path, _, anchor = link.partition("#")
        assert (ROOT / path).exists(), link
        if anchor:
            assert path.startswith("docs/") and path.endswith(".md"), link
            assert anchor in ids_of(site, Path(path).stem), link


def test_the_command_reference_is_every_commands_help(site):
    """docs/cli.md is generated from the CLI at build time: every command, and every option
    of each, is on the built page."""
    html = (site / "cli" / "index.html").read_text()
    ids = ids_of(site, "cli")
    group = typer.main.get_command(app)
    ctx = typer.Context(group, info_name="qnash")
    names = group.list_commands(ctx)  # type: ignore[attr-defined]
    assert len(names) >= 17, names
    for name in names:
        assert f"qnash-{name}" in ids, name
        cmd = group.get_command(ctx, name)  # type: ignore[attr-defined]
        for param in cmd.params:
            if not getattr(param, "hidden", False):
                for opt in param.opts:
                    if opt.startswith("-"):
                        assert f"<code>{opt}" in html, (name, opt)


def test_the_summary_table_names_every_key_of_the_summary():
    """docs/commands.md's table of the run summary, against its one typed owner."""
    text = (ROOT / "docs" / "commands.md").read_text()
    table = text.split("## The run summary", 1)[1]
    named = set(re.findall(r"^\| ((?:`\w+`(?:, )?)+) \|", table, re.M))
    keys = {k for cell in named for k in re.findall(r"`(\w+)`", cell)}
    assert keys == set(Summary.__annotations__), keys ^ set(Summary.__annotations__)


def test_the_state_records_table_names_every_field():
    """docs/trace.md's table of a recorded state, against wire.STATE_FIELDS (and t)."""
    from qnash import wire

    text = (ROOT / "docs" / "trace.md").read_text()
    table = text.split("## A state record", 1)[1]
    keys = {k for cell in re.findall(r"^\| ((?:`\w+`(?:, )?)+) \|", table, re.M)
            for k in re.findall(r"`(\w+)`", cell)}
    assert keys == {*wire.STATE_FIELDS, "t"}, keys ^ {*wire.STATE_FIELDS, "t"}
