"""qnash as a library: configs, runs, recordings and sweeps as Python objects.

The CLI is a layer over these: `qnash simulate --json` prints `simulate(cfg).summary`,
`qnash sweep` writes `sweep(...)`'s rows, `qnash replay --verify` is `open(p).verify()`.
Public names are re-exported by `qnash` (its `__all__`); everything else may change.

    >>> import qnash
    >>> run = qnash.simulate(qnash.load_config("configs/paper-nodos.toml"), rounds=2000)
    >>> run.x.shape, run.summary["rounds"]
    ((2001, 5), 2000)
"""

from __future__ import annotations

import html
import json
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, NamedTuple, cast

import numpy as np
from numpy.typing import NDArray

from qnash import wire
from qnash.config import MAX_ROUNDS, Config, load
from qnash.coordinator.summary import Summary, error
from qnash.errors import ConfigError, QnashError
from qnash.jammer.delivery import decision
from qnash.overrides import parse_set
from qnash.traces.records import TraceError

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

    from qnash.traces.trace import Trace

__all__ = ["Config", "ConfigError", "Message", "QnashError", "Recording", "Run", "TraceError",
           "Verified", "emulate", "load_config", "open", "simulate", "sweep"]

Keep = Literal["all", "final"] | int | str  # "every N" (or the int N): rows k = 0, N, 2N, ..., K


def load_config(path: str | os.PathLike[str], sets: str | Sequence[str] = ()) -> Config:
    """The config at path with `--set`-style overrides ("algorithm.R=1", or a list of
    them): the CLI's checks, a ConfigError whose str() is the CLI's one line otherwise.

        >>> cfg = qnash.load_config("configs/paper.toml", ["algorithm.R=1"])
    """
    return load(Path(path), [sets] if isinstance(sets, str) else list(sets))


def _rounds(rounds: int | None) -> None:
    """rounds as --rounds takes it: None (the config's), or an int in 1 .. MAX_ROUNDS."""
    if rounds is None:
        return
    if not isinstance(rounds, (int, np.integer)) or isinstance(rounds, bool):
        raise TypeError(f"rounds={rounds!r}: an int (or None: the config's [run].rounds)")
    if not 1 <= rounds <= MAX_ROUNDS:
        raise ValueError(f"rounds={rounds}: 1 .. {MAX_ROUNDS:,} (or None: the config's)")


def _config(cfg: Config | str | os.PathLike[str]) -> Config:
    return cfg if isinstance(cfg, Config) else load_config(cfg)


@dataclass(eq=False)
class Run:
    """A run, simulated or read back from a recording, one array row per kept round.

    x[r] and theta[r] hold before round k[r] (x(0) = x0: row 0; the last row is after the
    last round); decisions[k] is round k's (wire.DELIVERED, JAMMED, INCOMPLETE), every round.
    summary: the `--json` summary (None: a recording cut short before it was written).
    """

    config: Config
    summary: Summary | None
    k: NDArray[np.int64]
    x: NDArray[np.float64]
    theta: NDArray[np.float64]
    decisions: NDArray[np.int8]
    mcap: Path | None = None  # the recording it was read from, if any

    def __repr__(self) -> str:
        e = None if self.summary is None else self.summary.get("error_final")
        return (f"qnash.Run({self.K:,} rounds, {self.config.n} players, {len(self.k):,} rows"
                + ("" if e is None else f", error_final={e:.6g}")
                + ("" if self.mcap is None else f", mcap={str(self.mcap)!r}") + ")")

    @property
    def cfg(self) -> Config:  # the name the report's figures read (traces.report.Curves)
        return self.config

    @property
    def K(self) -> int:
        """Rounds run (held, for a recording cut short)."""
        return len(self.decisions)

    @property
    def Delta(self) -> float:
        return self.config.Delta

    @property
    def t(self) -> NDArray[np.float64]:
        """t = k Delta of each row (s)."""
        return self.k.astype(np.float64) * self.config.Delta

    @cached_property
    def error(self) -> NDArray[np.float64]:
        """||x(k) - x*|| of each row, the same bits as the summary's error_final."""
        x_star = self.config.game.x_star
        return np.array([error(r, x_star) for r in self.x.tolist()])

    @cached_property
    def error_unquantized(self) -> NDArray[np.float64]:
        """||x(k) - x*|| of the same run without quantization (Fig. 4's other curve): the
        unquantized algorithm on the same delivered rounds."""
        from qnash.players.unquantized import unquantized

        cfg = self.config
        xu = unquantized(cfg.game, cfg.graph, cfg.algo, self.decisions == wire.DELIVERED)
        return cast(NDArray[np.float64], np.linalg.norm(xu[self.k] - cfg.game.x_star, axis=1))

    def frame(self) -> pd.DataFrame:
        """A pandas DataFrame indexed by round k: t, theta, error, x_1 .. x_N, and the
        decision of round k (none for the row after the last round)."""
        import pandas as pd

        cols: dict[str, Any] = {"t": self.t, "theta": self.theta, "error": self.error}
        for i in range(self.config.n):
            cols[f"x_{i + 1}"] = self.x[:, i]
        names = np.array(list(wire.DECISIONS.values()) + [None], dtype=object)
        codes = np.full(len(self.k), len(wire.DECISIONS))
        inside = self.k < self.K
        codes[inside] = self.decisions[self.k[inside]]
        cols["decision"] = pd.Categorical(names[codes], categories=list(wire.DECISIONS.values()))
        return pd.DataFrame(cols, index=pd.Index(self.k, name="k"))

    def save(self, path: str | os.PathLike[str], overwrite: bool = False) -> Path:
        """The MCAP `qnash simulate CONFIG --rounds K --out path` writes (the run again:
        it is a pure function of its config). FileExistsError unless overwrite."""
        from qnash.simulator.simrecord import record

        p = Path(path)
        if p.exists() and not overwrite:
            raise FileExistsError(f"{p} exists: give overwrite=True to write over it")
        record(self.config, self.K, p)
        return p

    def _repr_html_(self) -> str:
        rows = "".join(f"<tr><th style='text-align:left'>{html.escape(k)}</th>"
                       f"<td style='text-align:left'>{html.escape(json.dumps(v))}</td></tr>"
                       for k, v in (self.summary or {"summary": None}).items())
        return (f"<p>qnash run: {self.K:,} rounds of {self.config.n} players"
                + (f" ({html.escape(str(self.mcap))})" if self.mcap else "")
                + f"</p><table>{rows}</table>")


def _rows(K: int, keep: Keep) -> NDArray[np.int64]:
    """The rounds a Run keeps of 0 .. K."""
    if keep == "all":
        return np.arange(K + 1, dtype=np.int64)
    if keep == "final":
        return np.array([K], dtype=np.int64)
    every = keep
    if isinstance(keep, str):
        word, _, n = keep.partition(" ")
        if word != "every" or not n.strip().isdigit():
            raise ValueError(f"keep={keep!r}: 'all', 'final', 'every N' or an int N")
        every = int(n)
    if not isinstance(every, int) or isinstance(every, bool) or every < 1:
        raise ValueError(f"keep={keep!r}: every N needs N >= 1")
    rows = np.arange(0, K + 1, every, dtype=np.int64)
    return rows if rows[-1] == K else np.append(rows, K)


def simulate(cfg: Config | str | os.PathLike[str], rounds: int | None = None,
             keep: Keep = "all") -> Run:
    """The in-process simulator, bit for bit `qnash simulate` (its `--json` is
    `.summary`, wall_s and rounds_per_s aside).

    keep: the rows the Run holds: "all" (K + 1), "final" (one: x(K)), or "every N"
    (rounds 0, N, 2N, ..., K). The run itself holds x after every delivered round whatever
    keep is (8 N bytes a round, as `qnash simulate` does for first_round_below); keep
    decides what stays after it: x is 8 N bytes a kept row, theta and error 8 each.

        >>> run = qnash.simulate("configs/paper.toml")
        >>> run.frame().plot(y="error", logy=True)
    """
    from qnash.simulator.simulate import trajectory

    _rounds(rounds)
    c = _config(cfg)
    K = c.rounds if rounds is None else rounds
    rows = _rows(K, keep)  # a bad keep before the run, not after
    tr = trajectory(c, K)
    ks, X = np.asarray(tr.ks, dtype=np.int64), tr.X
    # x(k) for k >= 1 is x after round k - 1: the last row of X at or before it, else x0
    j = np.searchsorted(ks, rows - 1, side="right") - 1
    x0 = np.asarray(c.game.x0, dtype=np.float64)
    x = np.where((j >= 0)[:, None], X[np.maximum(j, 0)] if len(X) else x0, x0)
    codes = np.array([decision(False, True), decision(True, True)], dtype=np.int8)
    decisions = codes[tr.jammed.astype(np.intp)]
    # theta(k + 1) = gamma1 theta(k) after a delivered round k >= 1 (eq. (9)), else it holds:
    # the same products in the same order as the players' (cumprod multiplies in turn)
    factor = np.where(decisions == wire.DELIVERED, float(c.algo.gamma1), 1.0)
    if K:
        factor[0] = 1.0  # round 0 carries zeros
    theta = np.cumprod(np.concatenate([[float(c.algo.theta0)], factor]))[rows]
    return Run(c, tr.summary, rows, np.ascontiguousarray(x), theta, decisions)


class Verified(NamedTuple):
    """What `qnash replay --verify` found: ok, or the first difference (reason, located by
    round k, player and field where it can be)."""

    ok: bool
    reason: str | None = None
    k: int | None = None
    player: int | None = None
    field: str | None = None
    result: dict[str, Any] | None = None  # verify's own figures, when ok

    def __bool__(self) -> bool:
        return self.ok


class Message(NamedTuple):
    """A recorded message, decoded: JSON for states and drops, msgpack for the rest."""

    topic: str
    kind: str  # wire.KINDS
    player: int | None
    log_time_ns: int
    value: Any
    data: bytes  # the exact bytes


class Recording:
    """An MCAP recording (qnash up, simulate --out, a recovered file), read on demand.

        >>> rec = qnash.open("runs/paper.mcap")
        >>> rec.verify().ok, rec.run.x[-1]
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        from qnash.traces.trace import Trace

        self.path = Path(path)
        self._trace: Trace = Trace(self.path)

    def __repr__(self) -> str:
        return f"qnash.Recording({str(self.path)!r})"

    @property
    def config(self) -> Config:
        return self._trace.config

    @property
    def summary(self) -> Summary | None:
        """The run's summary; None when the writer did not finish (a killed coordinator)."""
        return cast("Summary | None", self._trace.summary)

    @property
    def complete(self) -> bool:
        """Whether the file is whole (its summary and footer there); `recover` mends one
        that is not."""
        return bool(self._trace.complete)

    @cached_property
    def run(self) -> Run:
        """The Run it holds, up to the last round every player reported."""
        from qnash.traces.report import Series

        s = Series(self._trace)
        run = Run(self.config, self.summary, np.arange(s.K + 1, dtype=np.int64), s.x,
                  s.theta, s.decisions, self.path)
        # the Series re-ran the unquantized algorithm already (Fig. 4's other curve): its
        # result is the Run's cached property, not a second run of it
        run.__dict__["error_unquantized"] = s.error_unquantized
        return run

    def messages(self, topic: str | None = None, kind: str | None = None) -> Iterator[Message]:
        """Every message in recorded order, decoded as it is read; only those on `topic`,
        or of `kind` (tx, rx, tick, round, state, drops), when given."""
        if kind is not None and kind not in wire.KINDS:
            raise ValueError(f"kind={kind!r}: one of {', '.join(wire.KINDS)}")
        kinds = None if kind is None else [kind]
        for m in self._trace.messages(kinds):
            if topic is not None and m.topic != topic:
                continue
            value = json.loads(m.data) if m.kind in ("state", "drops") else wire.unpack(m.data)
            yield Message(m.topic, m.kind, m.player, m.log_time, value, m.data)

    def states(self) -> pd.DataFrame:
        """Every recorded state, a row per player per round, in round order: round k, t,
        player i, then the state's fields (x, theta, successes, the Q ranges, saturations).
        A state is the player's after round k: its x is x_i(k + 1), Run.x[k + 1], and t is
        (k + 1) Delta, from when it holds. A Q range with nothing delivered yet is <NA>
        (the summary's null). About 10 us a state (the paper's 750,000: ~10 s)."""
        import pandas as pd

        from qnash.traces.records import TraceError

        trace = self._trace
        try:  # a finished file's, chunk by chunk (no object per message); else one by one
            datas = [d for ds, _ in trace.payloads(["state"]).values() for d in ds]
        except TraceError:
            datas = [m.data for m in trace.messages(["state"])]
        rows = [wire.decode_state_record(d) for d in datas]
        Delta, fields = self.config.Delta, wire.STATE_FIELDS[2:]
        cols: dict[str, list[Any]] = {
            "round": [r["k"] for r in rows], "player": [r["id"] for r in rows],
            "t": [r.get("t", wire.state_time(r["k"], Delta)) for r in rows],
            **{f: [r.get(f) for r in rows] for f in fields}}
        out = pd.DataFrame(cols, columns=["round", "t", "player", *fields])
        for q in ("q_x", "q_y"):  # min > max: none delivered yet (wire.NONE_YET's sentinels)
            none = out[f"{q}_min"] > out[f"{q}_max"]
            for end in ("min", "max"):
                out[f"{q}_{end}"] = out[f"{q}_{end}"].astype("Int64").mask(none)
        return out.sort_values(["round", "player"], kind="stable", ignore_index=True)

    def verify(self) -> Verified:
        """`qnash replay --verify` as an object: every bit of every tx, rx and state against
        a re-run of the config on the recorded decisions."""
        from qnash.traces.verify import NotVerified, verify

        try:
            res = verify(self._trace)
        except NotVerified as e:
            return Verified(False, str(e), e.k, e.player, e.field)
        return Verified(True, result=res)


def open(path: str | os.PathLike[str]) -> Recording:  # noqa: A001  (qnash.open, as io.open)
    """The recording at path (a TraceError, one line, when it is not one)."""
    return Recording(path)


def sweep(cfg: Config | str | os.PathLike[str], grid: Mapping[str, Sequence[Any]],
          zip: bool = False, seeds: int | None = None, workers: int | None = None,  # noqa: A002
          client: Client | None = None, rounds: int | None = None) -> pd.DataFrame:
    """`qnash sweep`: a simulate of cfg at every point of the grid, a row per run (the
    CLI's columns, lists as lists), sorted by point. grid: each key (as --set names it) to
    its values; zip: the i-th values together, not every combination; seeds: each random
    schedule with dos.seed = 0 .. seeds-1; workers: local processes (default: the cores);
    client: a dask.distributed Client to run them on instead.

        >>> qnash.sweep("configs/paper.toml", {"algorithm.R": [1, 3], "dos.duration_s": [1000, 1465]})
    """
    import warnings

    import pandas as pd

    from qnash.simulator import sweep as sw

    _rounds(rounds)
    base = _config(cfg)
    where = "config" if isinstance(cfg, Config) else str(cfg)
    grids = []
    for key, values in grid.items():
        parse_set(f"{key}=0")  # SECTION.KEY, as --grid takes it; the values as each run's
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
            raise TypeError(f"grid[{key!r}]: a list of values, not {values!r}")
        vs = tuple(values)
        grids.append(sw.Grid(key, vs, f"{key}={','.join(json.dumps(v) for v in vs)}"))
    pts = sw.points(grids, zip)
    ts = sw.tasks(base.text, where, pts, seeds, rounds, base)
    if client is not None:
        found: Iterator[dict[str, Any]] = sw.dask_rows(client, ts, "the client", close=False)
    else:
        found = sw.local(ts, max(1, min(workers or os.cpu_count() or 1, len(ts))))
    try:
        rows = sorted(found, key=lambda r: (r["point"], r.get("seed") or 0))
    except sw.WorkerDied as e:  # its line names the CLI's flag: here it is an argument
        raise sw.WorkerDied(str(e).replace("--workers 1", "workers=1")) from None
    finally:
        found.close()  # type: ignore[attr-defined]  # a generator: the pool, now
    cols = sw.columns(grids)
    frame = pd.DataFrame([{c: r.get(c) for c in cols} for r in rows], columns=cols)
    frame.attrs["grid"] = {g.key: list(g.values) for g in grids}  # for qnash.plot.sweep
    failed = [r for r in rows if r.get("error")]
    if failed:  # as the CLI exits 1 saying so; the rows are still the caller's
        warnings.warn(f"{len(failed)} of {len(rows)} run(s) failed (the error column); the "
                      f"first: {failed[0]['error']}", stacklevel=2)
    return frame


def emulate(cfg: Config | str | os.PathLike[str], rounds: int | None = None,
            mode: Literal["lockstep", "realtime"] = "lockstep",
            out: str | os.PathLike[str] | None = None, processes: bool = True,
            overwrite: bool = False) -> Run:
    """The emulation: `qnash up` (router, coordinator, jammer and a process per player over
    Zenoh), or with processes=False every role in this process over the in-memory bus;
    its Run read back from the recording `out` (default: a new file in a temporary folder,
    kept; an existing `out` is FileExistsError unless overwrite). Ctrl-C
    (KeyboardInterrupt) stops every process it started, then is raised.

        >>> run = qnash.emulate("configs/paper-nodos.toml", rounds=500)
        >>> run.mcap, run.summary["cpu_s"]
    """
    if mode not in (wire.Mode.lockstep.value, wire.Mode.realtime.value):
        raise ValueError(f"mode={mode!r}: 'lockstep' or 'realtime'")
    _rounds(rounds)
    c = _config(cfg)
    K = c.rounds if rounds is None else rounds
    if out is not None and Path(out).exists() and not overwrite:
        raise FileExistsError(f"{out} exists: give overwrite=True to write over it")
    path = Path(out) if out is not None else Path(tempfile.mkdtemp(prefix="qnash-")) / "run.mcap"
    if processes:
        from qnash.up import up

        with tempfile.TemporaryDirectory(prefix="qnash-config-") as d:
            text = Path(d) / "config.toml"  # the config as the coordinator serves it
            text.write_text(c.text)
            code, res, why = up(text, c.n, mode, K, path, run=f"api{os.getpid()}")
        if code == 130:
            raise KeyboardInterrupt
        if res is None or code:
            raise QnashError(f"qnash.emulate: {why or f'exit code {code}'}")
        summary: Summary = res
    else:
        from qnash.simulator.inprocess import run_in_process

        summary = run_in_process(c, K, path, mode=mode)
    run = Recording(path).run
    run.summary = summary
    return run
