"""The run's configuration: one TOML file, validated with errors that name the key."""

from __future__ import annotations

import math
import os
import stat
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

import numpy as np
from numpy.typing import NDArray

from qnash.errors import ConfigError
from qnash.jammer.budget import Budget, attacker, rounds_before
from qnash.jammer.dos import BUDGET_KEYS, DOS_KEYS, Schedule
from qnash.overrides import Override, SetKeys, effective, set_note
from qnash.players import gamemodule
from qnash.players.game import Game, GameEnded, GameError, PythonGame
from qnash.players.graph import Graph
from qnash.players.player import Algorithm

# The bounds of docs/config.md. Every number is finite and within them, so that the
# schedule, the design and the run's arithmetic stay finite (only a diverging iteration can
# overflow, and that is caught: Diverged), and what a run allocates stays small.
MAX_PLAYERS = 100  # N processes in an emulation; the simulator holds (2D + 2) N^2 floats, D < N
MAX_ROUNDS = 10**7  # the coordinator keeps (1 + N) bytes a round; simulate: ~4 min at N = 5
MAX_INTERVALS = 10**6  # DoS intervals of a schedule: transitions, periods or listed intervals
MAX_TIME_S = 1e10  # any instant or length in s; rounds * Delta is at most 10^7 * 10^3 s too
DELTA_S = (1e-6, 1e3)  # [run].Delta
MAX_GAME = 1e6  # |rho_i|, |xd_i|, |p0|, |q0|, |M_ij|, |b_i|, |x0_i|
MIN_MU = 1e-6  # lambda_min(sym M), far above its rounding error (~1e-16 ||M|| < 1e-7)
MAX_GAIN = 1e6  # h, delta; graph weights within [1/MAX_GAIN, MAX_GAIN]
THETA0 = (1e-9, 1e9)  # theta(0): theta Q stays below 1e9 * 2^31 a round
GAMMA1_MIN = 1e-6  # gamma1 in [1e-6, 1)
MAX_R = 2**31 - 1  # q_R's levels are exact floats and int64s, +-R fits every wire integer
MAX_SEED = 2**63 - 1  # numpy's default_rng takes any integer >= 0; TOML's are int64
MAX_CONFIG = 1 << 20  # bytes (UTF-8) of a config's TOML, --set included: what is served and
# recorded, and all that a recording's reader takes (traces/trace.py) -- so one that runs
# is one whose recording reads back


@dataclass(frozen=True)
class Config:
    game: Game | PythonGame
    graph: Graph
    algo: Algorithm
    schedule: Schedule
    Delta: float
    rounds: int
    dos: dict[str, Any]  # the [dos] table as given (kind, seed, ...)
    text: str  # the TOML source, served to players and recorded; with --set, the effective one
    budget: Budget | None = None  # [dos.budget], else kind = "budget"'s own: what schedule checks
    # schedules for runs longer than [run].rounds (schedule_for), made once each
    _longer: dict[int, Schedule] = field(default_factory=dict, compare=False, repr=False)

    @property
    def n(self) -> int:
        return self.game.n

    @property
    def width(self) -> int:
        """Integers in a player's message: N, or N + 1 with Q_ii ([algorithm].self_estimate)."""
        return self.algo.width(self.n)

    def schedule_for(self, rounds: int) -> Schedule:
        """The schedule of a run of rounds rounds (`--rounds`, which may exceed [run].rounds):
        a [dos] whose horizon_s follows [run].rounds (bernoulli, random, periodic and budget
        without horizon_s) is made again over the run's own horizon, rounds * Delta: else
        `--rounds 40000` past 20000 of bernoulli p = 0.5 would jam 25 %, and the budget
        attacker would idle for the second half. An explicit horizon_s stays (horizon_end says
        where it ends)."""
        if rounds <= self.rounds or "horizon_s" in self.dos or self.dos.get("kind") in (
                None, "none", "intervals"):
            return self.schedule
        if rounds > MAX_ROUNDS:  # --rounds, which bypasses [run].rounds
            raise ConfigError(f"{rounds} rounds: at most {MAX_ROUNDS}, as for [run].rounds")
        if rounds not in self._longer:
            self._longer[rounds] = _schedule(_Table(self.dos, "dos", f"--rounds {rounds}"),
                                             rounds, self.Delta)
        return self._longer[rounds]

    def horizon_end(self, rounds: int) -> float | None:
        """Where an explicit [dos].horizon_s ends the schedule before a run of rounds rounds
        does (s), else None: what the run says of its later, unjammed rounds."""
        h = self.dos.get("horizon_s")
        return float(h) if isinstance(h, (int, float)) and h < rounds * self.Delta else None

    def jammed(self, rounds: int | None = None) -> NDArray[np.bool_]:
        rounds = self.rounds if rounds is None else rounds
        if rounds > MAX_ROUNDS:  # --rounds, which bypasses [run].rounds
            raise ConfigError(f"{rounds} rounds: at most {MAX_ROUNDS}, as for [run].rounds")
        return self.schedule_for(rounds).jammed(rounds, self.Delta)


# Every key a config may hold, the one list: per [game] kind (besides "kind" and x0) and
# per [dos] kind (jammer/dos.py's DOS_KEYS, beside the schedules), then per section. An unknown key, or one of another kind, is
# an error naming it, in the file as in --set.
GAME_KEYS = {"hvac": {"rho", "xd", "p0", "q0"}, "quadratic": {"M", "b"},
             "python": {"module", "path", "gradient", "gradient_batch", "params", "n", "mu",
                        "l", "box"}}  # and x0
SECTIONS = {
    "game": {"kind", "x0"}.union(*GAME_KEYS.values()),
    "graph": {"kind", "edges", "weights"},
    "dos": {"kind", "budget"}.union(*DOS_KEYS.values()),
    "algorithm": {"h", "delta", "gamma1", "theta0", "R", "quantizer", "self_estimate"},
    "run": {"Delta", "rounds"},
}


def load(path: str | Path, sets: Sequence[str | Override] = ()) -> Config:
    """The config file at path, with the overrides sets (see parse); a python game's path
    is relative to the file's folder."""
    p = Path(path)
    try:
        with open(p) as f:
            text = f.read(MAX_CONFIG + 1)  # no more than that is read: a config is not larger
            st = os.fstat(f.fileno())
    except OSError as e:
        raise ConfigError(f"{path}: cannot read ({e.strerror})") from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not a text file ({e.reason} at byte {e.start})"
                          + _looks_like(p)) from None
    if len(text) > MAX_CONFIG:  # characters: at least as many bytes
        _too_large(str(path), st.st_size if stat.S_ISREG(st.st_mode) else None)
    return parse(text, str(path), sets, base=p.resolve().parent)


# the first bytes of files given as CONFIG by mistake, and what to say of each
_MAGIC = ((b"\x89MCAP", "an MCAP recording: read it with `qnash info`, `qnash replay` or "
           "`qnash report`, not as a config"),
          (b"\x89PNG", "a PNG image"), (b"%PDF", "a PDF document"), (b"\x1f\x8b", "gzip data"),
          (b"PK\x03\x04", "a zip archive"), (b"\x7fELF", "an executable"))


def _looks_like(p: Path) -> str:
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError:
        return ""
    return next((f"; it looks like {what}" for magic, what in _MAGIC if head.startswith(magic)),
                "")


def _round_up(x: float, digits: int = 3) -> float:
    """x rounded up to digits significant digits (a bound's hint: the value named meets it)."""
    if not x > 0 or not math.isfinite(x):
        return x
    unit = 10.0 ** (math.floor(math.log10(x)) - digits + 1)
    return math.ceil(x / unit * (1 - 1e-12)) * unit


def _too_large(where: str, size: int | None, sets: str = "") -> NoReturn:
    big = "more than 1 MiB" if size is None else f"{size:,} bytes"  # (None: a pipe's, say)
    raise ConfigError(f"{where}: {big} of TOML{sets}: a config is at most 1 MiB "
                      f"({MAX_CONFIG:,} bytes)")


def parse(text: str, where: str = "config", sets: Sequence[str | Override] = (),
          base: str | Path | None = None, elsewhere: bool = False) -> Config:
    """The config of the TOML text (where: its name in errors). sets: overrides, each a
    `--set` string SECTION.KEY=VALUE (qnash.overrides.parse_set) or an Override, applied in order (the last
    of one key wins) and validated as the file's own keys are; an error on a key that was
    set says so (`(from --set KEY=VALUE)`). Without sets, Config.text is text byte for byte;
    with them, the effective config as TOML (written by tomli_w, a comment line first
    naming where and the overrides), which is what is served and recorded: parse(cfg.text)
    gives the same config again. base: the folder a python game's [game].path is relative
    to (the config file's; from the bus or a recording, the one the coordinator used);
    default the current directory. elsewhere: base was named by another host or a
    container (a served config, a recording): where it holds no such file, the same file
    is looked for under the current folder (players.gamemodule.find; the digest decides)."""
    if len(text) > MAX_CONFIG or len(text.encode()) > MAX_CONFIG:
        _too_large(where, len(text.encode()))
    raw = _parsed_toml(text, where)
    folder = Path.cwd() if base is None else Path(base)
    if not sets:
        return _config(raw, where, text, {}, folder, elsewhere)
    text, given = effective(raw, sets, where)
    if len(text.encode()) > MAX_CONFIG:  # what would be served and recorded
        _too_large(where, len(text.encode()), " with its --set overrides")
    return _config(_parsed_toml(text, where), where, text, given, folder, elsewhere)


def _parsed_toml(text: str, where: str) -> dict[str, Any]:
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{where}: not valid TOML ({e})") from None


def _config(raw: dict[str, Any], where: str, text: str,
            given: SetKeys, base: Path, elsewhere: bool = False) -> Config:
    """The Config of the TOML document raw, whose text is text; given: the overrides in it
    (a --set string by (section, key)), which errors name."""
    for k in raw:
        if k not in SECTIONS:
            raise ConfigError(f"{where}: unknown section [{k}] (expected one of "
                              f"{', '.join(SECTIONS)}){set_note(given, k)}")
    t = {s: _Table(raw.get(s), s, where, given) for s in SECTIONS}
    for tab in t.values():
        tab.check_keys()
    game = _game(t["game"], base, elsewhere)
    n = game.n
    graph = _graph(t["graph"], n)
    algo = _algorithm(t["algorithm"])
    Delta = t["run"].number("Delta", minimum=DELTA_S[0], maximum=DELTA_S[1])
    rounds = t["run"].integer("rounds", minimum=1, maximum=MAX_ROUNDS)
    schedule = _schedule(t["dos"], rounds, Delta)
    return Config(game, graph, algo, schedule, Delta, rounds, dict(t["dos"].data), text,
                  _checked_budget(t["dos"]))


class _Table:
    data: dict[str, Any]  # the TOML table, {} if absent

    def __init__(self, data: object, name: str, where: str,
                 given: SetKeys | None = None) -> None:
        if data is not None and not isinstance(data, dict):
            raise ConfigError(f"{where}: [{name}] must be a table")
        self.data, self.name, self.where = data or {}, name, where
        self.given = given or {}  # the overrides, which errors name (parse)

    def err(self, key: str, msg: str) -> ConfigError:
        # key may be an element's, M[0][1]: the override is M's
        return ConfigError(f"{self.where}: [{self.name}].{key}: {msg}"
                           f"{set_note(self.given, self.name, key.split('[', 1)[0])}")

    def check_keys(self) -> None:
        for k in self.data:
            if k not in SECTIONS[self.name]:
                raise self.err(k, f"unknown key (allowed: {', '.join(sorted(SECTIONS[self.name]))})")

    def get(self, key: str, default: Any = ...) -> Any:
        if key in self.data:
            return self.data[key]
        if default is ...:
            raise self.err(key, "missing")
        return default

    def number(self, key: str, default: Any = ..., positive: bool = False,
               minimum: float | None = None, maximum: float | None = None,
               magnitude: float | None = None) -> float:
        return _number(self, key, self.get(key, default), positive, minimum, maximum, magnitude)

    def integer(self, key: str, default: Any = ..., minimum: int | None = None,
                maximum: int | None = None) -> int:
        v = self.get(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(key, f"expected an integer, got {v!r}")
        if minimum is not None and v < minimum:
            raise self.err(key, f"must be >= {minimum}, got {v!r}")
        if maximum is not None and v > maximum:
            raise self.err(key, f"must be <= {maximum}, got {v!r}")
        return v

    def string(self, key: str, choices: tuple[str, ...], default: Any = ...) -> str:
        v: str = self.get(key, default)  # else not returned: it must be one of choices
        if v not in choices:
            raise self.err(key, f"expected one of {', '.join(map(repr, choices))}, got {v!r}")
        return v

    def vector(self, key: str, n: int | None = None, default: Any = ...,
               **bounds: Any) -> NDArray[np.float64]:
        """A list of numbers, each as number() checks it (bounds: its keywords)."""
        v = self.get(key, default)
        if not isinstance(v, list) or not v or not all(
            isinstance(e, (int, float)) and not isinstance(e, bool) for e in v
        ):
            raise self.err(key, f"expected a non-empty list of numbers, got {_short(v)}")
        if n is not None and len(v) != n:
            raise self.err(key, f"expected {n} numbers (one per player), got {len(v)}")
        return np.array([_number(self, f"{key}[{j}]", e, **bounds) for j, e in enumerate(v)])


def _number(t: _Table, key: str, v: Any, positive: bool = False, minimum: float | None = None,
            maximum: float | None = None, magnitude: float | None = None) -> float:
    """v as a float, else a ConfigError naming key: finite, > 0 if positive, within
    [minimum, maximum], |v| <= magnitude."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise t.err(key, f"expected a number, got {_short(v)}")
    if not math.isfinite(v):
        raise t.err(key, f"expected a finite number, got {v!r}")
    if positive and v <= 0:
        raise t.err(key, f"must be > 0, got {v!r}")
    if minimum is not None and v < minimum:
        raise t.err(key, f"must be >= {minimum:g}, got {v!r}")
    if maximum is not None and v > maximum:
        raise t.err(key, f"must be <= {maximum:g}, got {v!r}")
    if magnitude is not None and abs(v) > magnitude:
        raise t.err(key, f"must be within +-{magnitude:g}, got {v!r}")
    return float(v)


def _short(v: object) -> str:
    """repr(v), cut to one readable line."""
    r = repr(v)
    return r if len(r) <= 80 else r[:77] + "..."


def _game(t: _Table, base: Path, elsewhere: bool = False) -> Game | PythonGame:
    kind = t.string("kind", tuple(GAME_KEYS))
    big: dict[str, Any] = {"magnitude": MAX_GAME}
    for k in t.data:
        if k not in GAME_KEYS[kind] | {"kind", "x0"}:
            raise t.err(k, f"not used with kind = {kind!r}")
    if kind == "python":
        return _python_game(t, base, elsewhere)
    if kind == "hvac":
        rho = t.vector("rho", positive=True, **big)
        n = _players(t, "rho", len(rho))
        xd = t.vector("xd", n, **big)
        game = Game.hvac(rho, xd, t.number("p0", **big), t.number("q0", 0.0, **big),
                         t.vector("x0", n, [0.0] * n, **big))
    else:
        M = t.get("M")
        if not isinstance(M, list) or not M or not all(isinstance(r, list) for r in M):
            raise t.err("M", "expected a square matrix (list of rows)")
        n = _players(t, "M", len(M))
        if any(len(r) != n for r in M):
            raise t.err("M", f"expected a square {n}x{n} matrix")
        rows = [_row(t, i, r) for i, r in enumerate(M)]
        game = Game.quadratic(np.array(rows), t.vector("b", n, **big),
                              t.vector("x0", n, [0.0] * n, **big))
    if game.n < 2:
        raise t.err("kind", "a game needs at least 2 players")
    if not game.mu >= MIN_MU:  # then |x*| <= |b| / mu is far inside float64, mu's sign is sure
        raise t.err("kind", f"the game is not strongly monotone (Assumption 2): "
                    f"lambda_min(sym M) = {game.mu:.4g} < {MIN_MU:g}")
    return game


class EndedOnLoad(ConfigError):
    """A python game's gradient tried to end its process (players.game.GameEnded) while the
    config was read (x*, mu, l): a config error, at which a sweep stops (not one point's)."""


class GameModuleError(ConfigError):
    """A python game's module is missing here, cannot be imported, or is not the one the
    run's coordinator has (transport.fetch: a process refuses to start)."""


def _python_game(t: _Table, base: Path, elsewhere: bool = False) -> PythonGame:
    """[game] kind = "python": the user's gradient, x* found and mu, l sampled (PythonGame)."""
    n = t.integer("n", minimum=2, maximum=MAX_PLAYERS)
    big: dict[str, Any] = {"magnitude": MAX_GAME}
    x0 = t.vector("x0", n, [0.0] * n, **big)
    if ("module" in t.data) == ("path" in t.data):
        raise t.err("path", "give exactly one of module = \"pkg.mod\" (importable here) or "
                    "path = \"games/mod.py\" (relative to the config file)")
    key = "module" if "module" in t.data else "path"
    name = t.get(key)
    if not isinstance(name, str) or not name:
        raise t.err(key, f"expected a non-empty string, got {_short(name)}")
    try:
        mod, file, dg = gamemodule.load(name if key == "module" else None,
                                        name if key == "path" else None, base, elsewhere)
    except gamemodule.ModuleLoadError as e:
        raise GameModuleError(t.err(key, str(e)).args[0]) from None
    funcs: list[Any] = []  # gradient, gradient_batch (None: absent)
    for fk in ("gradient", "gradient_batch"):
        fname = t.get(fk, None if fk == "gradient_batch" else ...)
        if fname is None:
            funcs.append(None)
            continue
        if not isinstance(fname, str):
            raise t.err(fk, f"expected the name of a function in {name}, got {_short(fname)}")
        f = getattr(mod, fname, None)
        if not callable(f):
            raise t.err(fk, f"{name} has no function {fname!r}")
        funcs.append(f)
    params = t.get("params", {})
    if not isinstance(params, dict):
        raise t.err("params", f"expected a table of keyword arguments, got {_short(params)}")
    box = None
    if "box" in t.data:
        box = _box(t, n)
    consts = {c: t.number(c, None, positive=True, maximum=MAX_GAME) if c in t.data else None
              for c in ("mu", "l")}
    source = f"{key} {name}: {t.data['gradient']}"
    try:
        return PythonGame(n, x0, funcs[0], funcs[1], params, source,
                          {"base": str(base), "digest": dg}, box, **consts)
    except GameEnded as e:
        raise EndedOnLoad(t.err("gradient", str(e)).args[0]) from None
    except GameError as e:
        raise t.err("gradient", str(e)) from None


def _box(t: _Table, n: int) -> NDArray[np.float64]:
    """[game].box: [lo, hi] for every x_i, or N pairs [lo_i, hi_i]."""
    v = t.get("box")
    pairs = [v] * n if (isinstance(v, list) and len(v) == 2
                        and not any(isinstance(e, list) for e in v)) else v
    if not isinstance(pairs, list) or len(pairs) != n or not all(
            isinstance(p, list) and len(p) == 2 for p in pairs):
        raise t.err("box", f"expected [lo, hi] or {n} pairs [lo_i, hi_i], got {_short(v)}")
    out = np.array([[_number(t, f"box[{i}][{j}]", e, magnitude=MAX_GAME) for j, e in enumerate(p)]
                    for i, p in enumerate(pairs)])
    if not (out[:, 0] < out[:, 1]).all():
        raise t.err("box", "each pair must be [lo, hi] with lo < hi")
    return out


def game_origin(cfg: Config) -> dict[str, str] | None:
    """What the coordinator serves and records beside the TOML of a python game: the folder
    its path is relative to and its source's digest (None: an affine game, nothing more)."""
    return cfg.game.origin if isinstance(cfg.game, PythonGame) else None


def _players(t: _Table, key: str, n: int) -> int:
    if n > MAX_PLAYERS:
        raise t.err(key, f"{n} players: at most {MAX_PLAYERS}")
    return n


def _row(t: _Table, i: int, r: list[Any]) -> list[float]:
    if not all(isinstance(e, (int, float)) and not isinstance(e, bool) for e in r):
        raise t.err("M", f"expected numbers, got {_short(r)}")
    return [_number(t, f"M[{i}][{j}]", e, magnitude=MAX_GAME) for j, e in enumerate(r)]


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
                raise t.err("edges", f"expected [i, j] pairs of integers, got {_short(e)}")
            i, j = e
            if not (1 <= i <= n and 1 <= j <= n):
                raise t.err("edges", f"{e!r}: players are numbered 1..{n}")
            if i == j:
                raise t.err("edges", f"{e!r}: a self-loop is not allowed")
            pairs.append((i - 1, j - 1))
        w = None
        if "weights" in t.data:
            w = t.vector("weights", len(pairs), minimum=1 / MAX_GAIN, maximum=MAX_GAIN)
        g = Graph.from_edges(n, pairs, w)
    if not g.is_connected():
        raise t.err("kind", f"the graph ({kind}) is disconnected; the paper requires a connected graph")
    return g


def _algorithm(t: _Table) -> Algorithm:
    a = Algorithm(
        h=t.number("h", positive=True, maximum=MAX_GAIN),
        delta=t.number("delta", positive=True, maximum=MAX_GAIN),
        gamma1=t.number("gamma1", minimum=GAMMA1_MIN),
        theta0=t.number("theta0", minimum=THETA0[0], maximum=THETA0[1]),
        R=t.integer("R", minimum=1, maximum=MAX_R),
        quantizer=t.string("quantizer", ("uniform", "half"), "uniform"),
        self_estimate=t.string("self_estimate", ("action", "separate"), "action"),
    )
    if a.gamma1 >= 1:
        raise t.err("gamma1", f"the zoom-in factor must be < 1, got {a.gamma1}")
    return a


def _schedule(t: _Table, rounds: int, Delta: float) -> Schedule:
    run_horizon = rounds * Delta
    kind = t.string("kind", tuple(DOS_KEYS), "none")
    for k in t.data:
        if k not in DOS_KEYS[kind] | {"kind", "budget"}:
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
        if len(iv) > MAX_INTERVALS:
            raise t.err("intervals", f"{len(iv)} intervals: at most {MAX_INTERVALS}")
        return Schedule.from_intervals([[_number(t, f"intervals[{q}][{j}]", v, minimum=0,
                                                 maximum=MAX_TIME_S) for j, v in enumerate(e)]
                                        for q, e in enumerate(iv)])
    secs: dict[str, Any] = {"maximum": MAX_TIME_S}
    horizon = t.number("horizon_s", run_horizon, positive=True, **secs)
    if kind == "bernoulli":
        p = t.number("p", minimum=0, maximum=1)
        draws = rounds_before(horizon, Delta)
        if draws > MAX_ROUNDS:
            raise t.err("horizon_s", f"{horizon!r} s is {draws} rounds of Delta = {Delta:g} s "
                        f"to draw; at most {MAX_ROUNDS}")
        losses = Schedule.bernoulli(p, draws, Delta,
                                    t.integer("seed", minimum=0, maximum=MAX_SEED))
        if len(losses.h) > MAX_INTERVALS:
            raise t.err("p", f"{p!r} over {draws} rounds makes {len(losses.h)} DoS intervals "
                        f"(runs of jammed rounds); at most {MAX_INTERVALS}")
        return losses
    if kind == "budget":
        b = _budget(t)
        most = b.eta + horizon / b.tau_D
        if most > MAX_INTERVALS:
            if b.eta >= MAX_INTERVALS:  # eta alone: no tau_D helps
                raise t.err("eta", f"{b.eta!r} allows {b.eta:,.0f} DoS intervals at once; at "
                            f"most {MAX_INTERVALS:,} in all: eta < {MAX_INTERVALS:,}")
            # the hint rounded up, so that the value it names meets the bound
            raise t.err("tau_D", f"{b.tau_D!r} s allows up to {most:,.0f} DoS intervals in "
                        f"horizon_s = {horizon:g} s (eta + horizon_s/tau_D); at most "
                        f"{MAX_INTERVALS:,}: tau_D >= "
                        f"{_round_up(horizon / (MAX_INTERVALS - b.eta)):.3g}")
        return attacker(b, Delta, horizon)
    if kind == "periodic":
        period = t.number("period_s", positive=True, **secs)
        offset = t.number("offset_s", 0.0, minimum=0, **secs)
        span = horizon - offset
        if span / period > MAX_INTERVALS:
            raise t.err("period_s", f"{period!r} s makes {span / period:.3g} DoS intervals in "
                        f"[offset_s, horizon_s) = [{offset:g}, {horizon:g}) s; at most "
                        f"{MAX_INTERVALS}: period_s >= {span / MAX_INTERVALS:.3g}")
        on = t.number("on_s", minimum=0, **secs)
        if on > period:
            raise t.err("on_s", f"the DoS length {on} exceeds the period {period}")
        return Schedule.periodic(period, on, offset, horizon)
    n = t.integer("transitions", minimum=1, maximum=MAX_INTERVALS)
    d = t.number("duration_s", minimum=0, **secs)
    if d >= horizon:
        raise t.err("duration_s", f"must be < horizon_s = {horizon}, got {d}")
    return Schedule.random(n, d, horizon, t.integer("seed", minimum=0, maximum=MAX_SEED))


def _budget(t: _Table) -> Budget:
    """The four constants of Assumptions 3-4 in table t ([dos] or [dos.budget])."""
    b = Budget(eta=t.number("eta", minimum=0, maximum=MAX_INTERVALS),
               kappa=t.number("kappa", minimum=0, maximum=MAX_TIME_S),
               tau_D=t.number("tau_D", positive=True, maximum=MAX_TIME_S),
               T=t.number("T", maximum=MAX_TIME_S))
    if b.T <= 1:
        raise t.err("T", f"must be > 1 (Assumption 4: 1/T is the share of time under DoS), "
                    f"got {b.T!r}")
    return b


class _BudgetTable(_Table):
    """[dos.budget]: a budget to check the schedule against (qnash schedule)."""

    def err(self, key: str, msg: str) -> ConfigError:
        return ConfigError(f"{self.where}: [dos.budget].{key}: {msg}"
                           f"{set_note(self.given, 'dos', 'budget')}")

    def check_keys(self) -> None:
        for k in self.data:
            if k not in BUDGET_KEYS:
                raise self.err(k, f"unknown key (allowed: {', '.join(sorted(BUDGET_KEYS))})")


def _checked_budget(t: _Table) -> Budget | None:
    """[dos.budget] if given, else the budget kind's own constants, else None."""
    if "budget" in t.data:
        if not isinstance(t.data["budget"], dict):
            raise t.err("budget", "must be a table of eta, kappa, tau_D, T")
        sub = _BudgetTable(t.data["budget"], "dos", t.where, t.given)
        sub.check_keys()
        return _budget(sub)
    return _budget(t) if t.data.get("kind") == "budget" else None
