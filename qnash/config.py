"""The run's configuration: one TOML file, validated with errors that name the key."""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jammer.dos import Schedule
from players import Algorithm, Game, Graph


class ConfigError(ValueError):
    """A bad config: str() is one line naming the key and the problem."""


@dataclass(frozen=True)
class Config:
    game: Game
    graph: Graph
    algo: Algorithm
    schedule: Schedule
    Delta: float
    rounds: int
    dos: dict  # the [dos] table as given (kind, seed, ...)
    text: str  # the TOML source, served to players and recorded

    @property
    def n(self) -> int:
        return self.game.n

    def jammed(self, rounds: int | None = None) -> np.ndarray:
        return self.schedule.jammed(self.rounds if rounds is None else rounds, self.Delta)


SECTIONS = {
    "game": {"kind", "rho", "xd", "p0", "q0", "M", "b", "x0"},
    "graph": {"kind", "edges", "weights"},
    "dos": {"kind", "intervals", "period_s", "on_s", "offset_s", "transitions", "duration_s",
            "horizon_s", "seed"},
    "algorithm": {"h", "delta", "gamma1", "theta0", "R", "quantizer"},
    "run": {"Delta", "rounds"},
}


def load(path: str | Path) -> Config:
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    return parse(text, str(path))


def parse(text: str, where: str = "config") -> Config:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML ({e})") from None
    for k in raw:
        if k not in SECTIONS:
            raise ConfigError(f"{where}: unknown section [{k}] (expected one of {', '.join(SECTIONS)})")
    t = {s: _Table(raw.get(s), s, where) for s in SECTIONS}
    for tab in t.values():
        tab.check_keys()
    game = _game(t["game"])
    n = game.n
    graph = _graph(t["graph"], n)
    algo = _algorithm(t["algorithm"])
    Delta = t["run"].number("Delta", positive=True)
    rounds = t["run"].integer("rounds", minimum=1)
    schedule = _schedule(t["dos"], rounds * Delta)
    return Config(game, graph, algo, schedule, Delta, rounds, dict(t["dos"].data), text)


class _Table:
    def __init__(self, data, name, where):
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{where}: [{name}] must be a table")
        self.data, self.name, self.where = data or {}, name, where

    def err(self, key, msg):
        return ConfigError(f"{self.where}: [{self.name}].{key}: {msg}")

    def check_keys(self):
        for k in self.data:
            if k not in SECTIONS[self.name]:
                raise self.err(k, f"unknown key (allowed: {', '.join(sorted(SECTIONS[self.name]))})")

    def get(self, key, default=...):
        if key in self.data:
            return self.data[key]
        if default is ...:
            raise self.err(key, "missing")
        return default

    def number(self, key, default=..., positive=False, minimum=None) -> float:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.err(key, f"expected a number, got {v!r}")
        if positive and v <= 0:
            raise self.err(key, f"must be > 0, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        return float(v)

    def integer(self, key, default=..., minimum=None) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        return v

    def string(self, key, choices, default=...) -> str:
        v = self.get(key, default)
        if v not in choices:
            raise self.err(key, f"expected one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def vector(self, key, n=None, default=...) -> np.ndarray:
        v = self.get(key, default)
        if not isinstance(v, list) or not v or not all(
            isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e) for e in v
        ):
            raise self.err(key, f"expected a non-empty list of numbers, got {v!r}")
        if n is not None and len(v) != n:
            raise self.err(key, f"expected {n} numbers (one per player), got {len(v)}")
        return np.array(v, dtype=float)


def _game(t: _Table) -> Game:
    kind = t.string("kind", ("hvac", "quadratic"))
    if kind == "hvac":
        rho = t.vector("rho")
        n = len(rho)
        if (rho <= 0).any():
            raise t.err("rho", "every rho_i must be > 0")
        xd = t.vector("xd", n)
        game = Game.hvac(rho, xd, t.number("p0"), t.number("q0", 0.0), t.vector("x0", n, [0.0] * n))
    else:
        M = t.get("M")
        if not isinstance(M, list) or not M or not all(isinstance(r, list) for r in M):
            raise t.err("M", "expected a square matrix (list of rows)")
        rows = [_row(t, r) for r in M]
        n = len(rows)
        if any(len(r) != n for r in rows):
            raise t.err("M", f"expected a square {n}x{n} matrix")
        game = Game.quadratic(np.array(rows), t.vector("b", n), t.vector("x0", n, [0.0] * n))
    if game.n < 2:
        raise t.err("kind", "a game needs at least 2 players")
    if game.mu <= 0:
        raise t.err("kind", f"the game is not strongly monotone (Assumption 2): "
                    f"lambda_min(sym M) = {game.mu:.4g} <= 0")
    return game


def _row(t, r):
    if not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in r):
        raise t.err("M", f"expected numbers, got {r!r}")
    return [float(e) for e in r]


def _graph(t: _Table, n: int) -> Graph:
    kind = t.string("kind", ("ring", "path", "complete", "star", "edges"))
    if kind != "edges":
        for k in ("edges", "weights"):
            if k in t.data:
                raise t.err(k, f"only used with kind = 'edges', not {kind!r}")
        g = Graph.named(kind, n)
    else:
        edges = t.get("edges")
        if not isinstance(edges, list) or not edges:
            raise t.err("edges", "expected a non-empty list of [i, j] pairs (1-based)")
        pairs = []
        for e in edges:
            if (not isinstance(e, list) or len(e) != 2
                    or not all(isinstance(v, int) and not isinstance(v, bool) for v in e)):
                raise t.err("edges", f"expected [i, j] pairs of integers, got {e!r}")
            i, j = e
            if not (1 <= i <= n and 1 <= j <= n):
                raise t.err("edges", f"{e!r}: players are numbered 1..{n}")
            if i == j:
                raise t.err("edges", f"{e!r}: a self-loop is not allowed")
            pairs.append((i - 1, j - 1))
        w = None
        if "weights" in t.data:
            w = t.vector("weights", len(pairs))
            if (w <= 0).any():
                raise t.err("weights", "every weight must be > 0")
        g = Graph.from_edges(n, pairs, w)
    if not g.is_connected():
        raise t.err("kind", f"the graph ({kind}) is disconnected; the paper requires a connected graph")
    return g


def _algorithm(t: _Table) -> Algorithm:
    a = Algorithm(
        h=t.number("h", positive=True),
        delta=t.number("delta", positive=True),
        gamma1=t.number("gamma1", positive=True),
        theta0=t.number("theta0", positive=True),
        R=t.integer("R", minimum=1),
        quantizer=t.string("quantizer", ("uniform", "half"), "uniform"),
    )
    if a.gamma1 >= 1:
        raise t.err("gamma1", f"the zoom-in factor must be < 1, got {a.gamma1}")
    return a


def _schedule(t: _Table, run_horizon: float) -> Schedule:
    kind = t.string("kind", ("none", "intervals", "periodic", "random"), "none")
    allowed = {"none": set(), "intervals": {"intervals"},
               "periodic": {"period_s", "on_s", "offset_s", "horizon_s"},
               "random": {"transitions", "duration_s", "horizon_s", "seed"}}[kind] | {"kind"}
    for k in t.data:
        if k not in allowed:
            raise t.err(k, f"not used with kind = {kind!r}")
    if kind == "none":
        return Schedule.none()
    if kind == "intervals":
        iv = t.get("intervals")
        if not isinstance(iv, list) or not all(
            isinstance(e, list) and len(e) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in e) for e in iv
        ):
            raise t.err("intervals", "expected a list of [h_q, tau_q] pairs (start and length, s)")
        if any(a < 0 or b < 0 for a, b in iv):
            raise t.err("intervals", "starts and lengths must be >= 0")
        return Schedule.from_intervals(iv)
    horizon = t.number("horizon_s", run_horizon, positive=True)
    if kind == "periodic":
        period = t.number("period_s", positive=True)
        on = t.number("on_s", minimum=0)
        if on > period:
            raise t.err("on_s", f"the DoS length {on} exceeds the period {period}")
        return Schedule.periodic(period, on, t.number("offset_s", 0.0, minimum=0), horizon)
    n = t.integer("transitions", minimum=1)
    d = t.number("duration_s", minimum=0)
    if d >= horizon:
        raise t.err("duration_s", f"must be < horizon_s = {horizon}, got {d}")
    return Schedule.random(n, d, horizon, t.integer("seed"))
