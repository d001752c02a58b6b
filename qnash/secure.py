"""Per-run credentials and the access-control policy that makes Zenoh enforce who says what.

One user per role (`coordinator`, `jammer`, `player1` .. `playerN`) plus `observer` (for
`qnash monitor`), each with a random password. The router authenticates every session
(usrpwd: no or wrong credentials, no session) and its access control, default deny, lets
each user send and declare only its own keys:

  playerI      put  medium/tx/I, coordinator/state/I, coordinator/drops/playerI;
               token alive/player/I; subscribe player/I/**
  jammer       put  player/*/rx, coordinator/round, coordinator/awaiting,
               coordinator/drops/jammer;
               token alive/jammer; subscribe medium/**
  coordinator  put  medium/tick, medium/resend, player/*/tick, player/*/resend, coordinator/wake; token alive/coordinator;
               queryables (and replies) config, coordinator/**; subscribe **
  observer     subscribe **
  everyone     query config (playerI also its own coordinator/history/I, the jammer
               coordinator/last: nobody reads another's history); watch and query the
               liveliness tokens alive/**

all under qnash/RUN/. The router delivers to a user (egress) only what that user may read.
`write()` puts the files in a directory: `router.json5` (the policy and the path of the
password dictionary), `passwords.txt`, and one client config per user, `USER.json5`.
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from . import wire
from .errors import BAD_INPUT, QnashError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
ROUTER_FILE, DICTIONARY_FILE = "router.json5", "passwords.txt"


def users(n: int) -> list[str]:
    """Every user of a run with n players."""
    return ["coordinator", "jammer"] + [f"player{i}" for i in range(1, n + 1)] + ["observer"]


def new_credentials(n: int) -> dict[str, str]:
    """A fresh random password for every user (URL-safe, so no ':' in the dictionary)."""
    return {u: secrets.token_urlsafe(24) for u in users(n)}


def asked(run: str) -> list[str]:
    """What the coordinator may be asked: the config, a player's history, the last round."""
    return [wire.key(run, "config"), wire.history_key(run, "*"), wire.last_key(run)]


def asks(run: str, user: str) -> list[str]:
    """What `user` may ask: the config; a player its own history (what the medium sent it,
    to rebuild from), the jammer the last round; nobody another player's history."""
    own = ([wire.history_key(run, user.removeprefix("player"))] if user.startswith("player")
           else [wire.last_key(run)] if user == "jammer" else [])
    return [wire.key(run, "config"), *own]


def permissions(run: str, n: int) -> dict[str, dict[str, list[str]]]:
    """What each user may do: the keys it may `put`, the liveliness `token`s it may
    declare, the queryables it may `serve` (declare, and reply on), and what it may `read`
    (subscribe to, and be delivered)."""
    k: Callable[..., str] = lambda *p: wire.key(run, *p)  # noqa: E731
    perms = {
        "coordinator": {"put": [k("medium", "tick"), k("medium", "resend"), k("player", "*", "tick"),
                                k("player", "*", "resend"), k("coordinator", "wake")],
                        "token": [k("alive", "coordinator")],
                        # one queryable on coordinator/** answers history/I and last
                        "serve": [k("config"), k("coordinator", "**")],
                        "read": [k("**")]},
        "jammer": {"put": [wire.rx_key(run, "*"), wire.round_key(run), wire.awaiting_key(run),
                           wire.drops_key(run, "jammer")],
                   "token": [k("alive", "jammer")], "read": [k("medium", "**")]},
        "observer": {"read": [k("**")]},
    }
    for i in range(1, n + 1):
        perms[f"player{i}"] = {
            "put": [wire.tx_key(run, i), wire.state_key(run, i), wire.drops_key(run, f"player{i}")],
            "token": [k("alive", "player", i)], "read": [k("player", i, "**")]}
    return perms


def _rule(id: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": keys}


def access_control(run: str, n: int) -> dict[str, Any]:
    """The router's `access_control` section: default deny (both ways), then allow rules.
    Ingress (what a session sends the router) is what each user may say; egress (what the
    router sends a session) is what it may hear."""
    alive = wire.key(run, "alive", "**")
    everyone = [
        # who is here: liveliness subscribers and queries, and the tokens they return
        _rule("watch-alive", "ingress", ["declare_liveliness_subscriber", "liveliness_query"], [alive]),
        _rule("see-alive", "egress", ["liveliness_token"], [alive]),
        # the router telling a session who subscribes and who answers (matching)
        _rule("matching", "egress", ["declare_subscriber", "declare_queryable"], [wire.key(run, "**")]),
    ]
    rules, subjects, policies = list(everyone), [], []
    for user, p in permissions(run, n).items():
        # ask the coordinator what this user may ask, and get its answers
        mine = [_rule(f"{user}-ask", "ingress", ["query"], asks(run, user)),
                _rule(f"{user}-answers", "egress", ["reply"], asks(run, user))]
        if p.get("put"):
            mine.append(_rule(f"{user}-put", "ingress", ["put"], p["put"]))
        if p.get("token"):
            mine.append(_rule(f"{user}-token", "ingress", ["liveliness_token"], p["token"]))
        if p.get("serve"):
            mine.append(_rule(f"{user}-serve", "ingress", ["declare_queryable", "reply"], p["serve"]))
            mine.append(_rule(f"{user}-questions", "egress", ["query"], asked(run)))
        mine.append(_rule(f"{user}-subscribe", "ingress", ["declare_subscriber"], p["read"]))
        mine.append(_rule(f"{user}-receive", "egress", ["put"], p["read"]))
        rules += mine
        subjects.append({"id": user, "usernames": [user]})
        policies.append({"id": user, "subjects": [user],
                         "rules": [r["id"] for r in everyone + mine]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def router_config(run: str, n: int, dictionary: str,
                  listen: list[str] | None = None) -> dict[str, Any]:
    """A router that authenticates every session against `dictionary` and enforces
    access_control(run, n)."""
    return {"mode": "router", "listen": {"endpoints": list(listen or [DEFAULT_ENDPOINT])},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"dictionary_file": dictionary}}},
            "access_control": access_control(run, n)}


def client_config(user: str, password: str,
                  connect: list[str] | None = None) -> dict[str, Any]:
    """A client of the router, logging in as `user`."""
    return {"mode": "client", "connect": {"endpoints": list(connect or [DEFAULT_ENDPOINT])},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}


def write(dir: Path, run: str, n: int, connect: list[str] | None = None,
          listen: list[str] | None = None, router_dir: str | None = None) -> dict[str, Path]:
    """Write fresh credentials and the policy for run `run` with n players into `dir`
    (created private, files readable by the owner only). `router_dir` is where the router
    will see `dir` (e.g. a mount point in a container; default: dir itself).

    Returns the path of every file: "passwords", "router", then one per user.
    """
    dir = Path(dir)
    dir.mkdir(parents=True, exist_ok=True)
    os.chmod(dir, 0o700)
    creds = new_credentials(n)
    files = {"passwords": dir / DICTIONARY_FILE, "router": dir / ROUTER_FILE}
    _write_private(files["passwords"], "".join(f"{u}:{pw}\n" for u, pw in creds.items()))
    seen = (Path(router_dir) if router_dir else dir.resolve()) / DICTIONARY_FILE
    _write_private(files["router"], _json(router_config(run, n, str(seen), listen)))
    for user, pw in creds.items():
        files[user] = dir / f"{user}.json5"
        _write_private(files[user], _json(client_config(user, pw, connect)))
    return files


def _json(cfg: dict[str, Any]) -> str:
    return json.dumps(cfg, indent=2) + "\n"


def _write_private(path: Path, text: str) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.chmod(path, 0o600)  # also when the file was already there


def in_memory(files: dict[str, Path]) -> tuple[dict[str, Path], dict[str, list[int]]]:
    """The files of write() as anonymous in-memory files (memfd), for processes started
    by this one: each role's config as /proc/self/fd/N, the router's naming the password
    dictionary the same way. Returns (config path per role, the fds each role must
    inherit). Nothing is on disk once the caller removes the directory, and the files die
    with the last process holding them, however it ends (SIGKILL included)."""
    def memfd(name: str, text: str) -> int:
        fd = os.memfd_create(f"qnash-{name}")  # close-on-exec: passed on purpose only
        os.write(fd, text.encode())
        return fd

    pw = memfd("passwords", files["passwords"].read_text())
    router = files["router"].read_text().replace(
        json.dumps(str(json.loads(files["router"].read_text())["transport"]["auth"]["usrpwd"]
                       ["dictionary_file"])), json.dumps(f"/proc/self/fd/{pw}"))
    paths, fds = {}, {}
    for role, path in files.items():
        if role == "passwords":
            continue
        fd = memfd(role, router if role == "router" else path.read_text())
        paths[role], fds[role] = Path(f"/proc/self/fd/{fd}"), [fd] + ([pw] if role == "router" else [])
    return paths, fds


class CredentialsError(QnashError):
    """`qnash up --secure` cannot write its credentials in a temporary directory of its own:
    exit code 1 (not the user's input)."""


class SecureDirError(CredentialsError, exit_code=BAD_INPUT):
    """--secure-dir names a directory the credentials cannot be written in: bad input."""


@dataclass(frozen=True)
class RunCredentials:
    """The credentials of one `qnash up --secure` run."""

    files: dict[str, Path]  # each role's Zenoh config ("router", "coordinator", ...)
    fds: dict[str, list[int]] | None  # held in memory: the descriptors each role inherits
    where: str  # where they are, as up says it


def for_up(n: int, endpoint: str, keep_in: Path | None = None) -> RunCredentials:
    """Fresh credentials and the policy of run "default" with n players, the router
    listening and the clients connecting at endpoint: written into keep_in and kept there
    (--secure-dir), else held in memory only (in_memory), their temporary files removed
    before this returns, so that nothing of them survives the run, however it ends. A
    directory they cannot be written in: SecureDirError (keep_in) or CredentialsError."""
    where = keep_in or Path(tempfile.mkdtemp(prefix="qnash-secure-"))
    fds = None
    try:
        files = write(where, "default", n, connect=[endpoint], listen=[endpoint])
        if keep_in is None:
            files, fds = in_memory(files)
    except OSError as e:
        if keep_in is not None:
            raise SecureDirError(f"--secure-dir {where}: cannot write the credentials there "
                                 f"({e.strerror or e})") from None
        raise CredentialsError(f"--secure: cannot write {where}: {e.strerror or e}") from None
    finally:
        if keep_in is None:
            shutil.rmtree(where, ignore_errors=True)
    return RunCredentials(files, fds, f"in {where}" if keep_in is not None else
                          "held in memory only (their temporary files are removed before the "
                          "run starts)")
