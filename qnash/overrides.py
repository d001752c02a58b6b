"""`--set SECTION.KEY=VALUE` overrides: parsed, set into a config's TOML document, and named
in the errors of the keys they set.

They work on the parsed TOML (a dict), before it is a Config: qnash.config validates the
result as it does a file, and names the override behind a bad key (set_note).
"""

from __future__ import annotations

import copy
import re
import shlex
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import tomli_w

from qnash.errors import ConfigError


@dataclass(frozen=True)
class Override:
    """One `--set SECTION.KEY=VALUE`: the key's path through the config's tables, say
    ("algorithm", "R"), and its value (a TOML value: int, float, str, bool, list, ...)."""

    path: tuple[str, ...]
    value: Any
    given: str  # as typed, SECTION.KEY=VALUE: what errors quote

    @property
    def key(self) -> str:
        return ".".join(self.path)


# A bare VALUE that is not TOML but a word (periodic, half) is that string.
_WORD = re.compile(r"[A-Za-z_][A-Za-z0-9_.+-]*")


def parse_set(given: str) -> Override:
    """One `--set` string, SECTION.KEY=VALUE (deeper KEY.KEY where the config has deeper
    tables), as an Override; else a ConfigError, one line, quoting it. VALUE is a TOML value
    (1, 0.4, "half", [[0, 5]], true); a bare word that is not TOML (periodic) is that string.
    Only the syntax is checked here: whether the key exists and the value fits, config.parse
    says."""
    shown = quoted(given)
    try:  # an argument's byte that is no UTF-8 (Python keeps it as a lone surrogate)
        given.encode()
    except UnicodeEncodeError:
        raise ConfigError(f"--set {shown}: not UTF-8 text (a config is UTF-8)") from None
    key, eq, value = given.partition("=")
    if not eq:
        raise ConfigError(f"--set {shown}: expected SECTION.KEY=VALUE (no '='), "
                          f"e.g. --set algorithm.R=1")
    if not key.strip():
        raise ConfigError(f"--set {shown}: empty key before '=' (expected SECTION.KEY=VALUE)")
    path = tuple(part.strip() for part in key.split("."))
    if len(path) < 2 or not all(path):
        raise ConfigError(f"--set {shown}: expected SECTION.KEY before '=', e.g. algorithm.R, "
                          f"got {printable(key.strip())!r}")
    value, string = value.strip(), quoted(key.strip() + '="text"')
    if not value:
        raise ConfigError(f"--set {shown}: no value after '=' (a string is quoted: {string})")
    try:
        doc = tomllib.loads(f"value = {value}")
    except tomllib.TOMLDecodeError as e:
        if _WORD.fullmatch(value):
            return Override(path, value, given)
        why = re.sub(r"at line 1, column (\d+)",  # where in VALUE, not in our `value = `
                     lambda m: f"at column {int(m[1]) - len('value = ')}", str(e))
        raise ConfigError(f"--set {shown}: the value is not a TOML value ({why}); a string "
                          f"that is not one word is quoted: {string}") from None
    if list(doc) != ["value"]:  # a newline, and more after it
        raise ConfigError(f"--set {shown}: expected one TOML value after '='")
    return Override(path, doc["value"], given)


def apply(raw: dict[str, Any], overrides: Sequence[Override], where: str = "config"
          ) -> dict[str, Any]:
    """A copy of raw (a parsed TOML document) with each override set in turn; raw is left as
    it is. A table on the way that is absent is made (e.g. [dos] for --set dos.kind=...), a
    key inside a value that is not a table is a ConfigError. Nothing else is checked:
    config.parse validates the result as it does a file."""
    out = copy.deepcopy(raw)
    for o in overrides:
        node = out
        for depth, part in enumerate(o.path[:-1]):
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ConfigError(f"{where}: {_key_name(o.path[:depth + 1])} is not a table: "
                                  f"--set {quoted(o.given)} cannot set a key inside it")
        node[o.path[-1]] = o.value
    return out


# The overrides behind a config's keys: a --set string by (section, key), the last of a key's.
SetKeys = dict[tuple[str, ...], str]


def effective(raw: dict[str, Any], sets: Sequence[str | Override], where: str = "config"
              ) -> tuple[str, SetKeys]:
    """The TOML of raw with the overrides sets applied in order (each a `--set` string or
    an Override), written by tomli_w after a comment line naming where and the overrides,
    and which key each set (set_note's argument)."""
    overrides = [o if isinstance(o, Override) else parse_set(o) for o in sets]
    text = (f"# {printable(where)} with "
            f"{' '.join(f'--set {quoted(o.given)}' for o in overrides)}\n"
            + tomli_w.dumps(apply(raw, overrides, where)))
    return text, {o.path[:2]: o.given for o in overrides}


def set_note(given: SetKeys, section: str, key: str | None = None) -> str:
    """What an error on [section].key adds when overrides made it: ` (from --set ...)` if
    that key (or section, key None) was set, ` (with --set ...)` naming the section's
    overrides if others were, else nothing."""
    mine = [g for p, g in given.items() if p[0] == section and (key is None or p[1] == key)]
    if mine:
        return f" (from --set {quoted(mine[-1])})"
    near = [g for p, g in given.items() if p[0] == section]
    return f" (with {' '.join(f'--set {quoted(g)}' for g in near)})" if near else ""


def _key_name(path: Sequence[str]) -> str:
    """("dos", "period_s") as errors name it: [dos].period_s."""
    return f"[{path[0]}]" + "".join(f".{p}" for p in path[1:])


def printable(s: str) -> str:
    """s on one line: control characters as escapes."""
    return "".join(c if c.isprintable() else c.encode("unicode_escape").decode() for c in s)


def quoted(given: str) -> str:
    """A --set argument as a shell would take it back, on one line."""
    return shlex.quote(printable(given))
