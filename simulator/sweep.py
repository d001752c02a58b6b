"""Sweeps: `simulate` over a grid of overrides, on this machine's cores or a Dask cluster.

A point is a set of overrides of one config (the `--set` machinery of qnash.overrides, so a
point is validated exactly like a file); each point is one simulate (never the emulation)
and one row: its index, the swept values, the seed, every summary field but the timings
(a row is a pure function of the config, so a local and a Dask sweep give the same rows),
and the schedule's Theorem 1 figures. A point whose overrides make a bad config is a row
with `error`; a run that diverges is a row too (`diverged`, its error_final inf): that is
a finding, not a failure.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import logging
import math
import os
import signal
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation
from pathlib import Path
from typing import Any

from qnash.config import Config, EndedOnLoad, game_origin, parse
from qnash.coordinator.summary import Summary
from qnash.errors import ConfigError, Diverged, QnashError
from qnash.outfile import take
from qnash.overrides import Override, parse_set
from qnash.players.game import GameEnded, GameError, PythonGame

# the summary fields of a row, in order (wall_s and rounds_per_s are left out: timings)
SUMMARY = ("rounds", "successful_rounds", "error_final", "x_final", "x_star", "theta_final",
           "first_round_below", "max_abs_q_x", "max_abs_q_y", "q_x_range", "q_y_range",
           "saturations", "saturations_delivered", "bits_per_round")
assert set(SUMMARY) <= Summary.__required_keys__
SCHEDULE = ("jammed_rounds", "transitions", "resilience", "within_bound")


class SweepError(ConfigError):
    """A bad --grid, --zip or --seeds: one line, exit 2."""


class GameChanged(SweepError):
    """A python game's source is not the one the sweep started with (edited meanwhile, or
    another on a Dask worker): its rows would come from other code; the sweep stops."""


class WorkerDied(QnashError, RuntimeError):
    """A local worker process ended while it ran a point: the sweep stops (exit code 1)."""


@dataclass(frozen=True)
class Grid:
    key: str
    values: tuple[Any, ...]
    given: str


def _split(text: str) -> list[str]:
    """V1,V2,... split at the commas outside brackets, braces and quotes."""
    out, depth, quote, cur = [], 0, "", ""
    for ch in text:
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        cur += ch
    return [*out, cur]


def _shown(given: str) -> str:
    """--grid's text as a message shows it: as typed, or quoted with escapes where it holds
    what is not printable (a newline would split the message's one line)."""
    return given if given.isprintable() else repr(given)


def _range(spec: str, given: str) -> list[str]:
    """START:STOP:STEP, STOP included when the steps land on it (decimal arithmetic: 0.1
    steps give 0.3, not 0.30000000000000004)."""
    try:
        start, stop, step = (Decimal(p.strip()) for p in spec.split(":"))
    except (ValueError, InvalidOperation):
        raise SweepError(f"--grid {_shown(given)}: START:STOP:STEP must be three numbers") from None
    if not all(d.is_finite() for d in (start, stop, step)):  # inf, nan: no count of steps
        raise SweepError(f"--grid {_shown(given)}: START:STOP:STEP must be three finite numbers")
    if step == 0 or (stop - start) / step < 0:
        raise SweepError(f"--grid {_shown(given)}: STEP must go from START towards STOP")
    if (stop - start) / step >= 100_000:  # before int(): 1e-300 steps would be 301 digits
        raise SweepError(f"--grid {_shown(given)}: more than 100000 values; at most 100000")
    count = int((stop - start) / step) + 1
    return [str(start + i * step) for i in range(count)]


def parse_grid(given: str) -> Grid:
    """KEY=V1,V2,... (each a TOML value, as --set takes it) or KEY=START:STOP:STEP."""
    key, eq, spec = given.partition("=")
    if not eq or not key.strip() or not spec.strip():
        raise SweepError(f"--grid {given!r}: expected KEY=V1,V2,... or KEY=START:STOP:STEP")
    # a range is three bare numbers: colons inside quotes or brackets are a value's own
    ranged = spec.count(":") == 2 and not any(c in spec for c in "\"'[{")
    raw = _range(spec, given) if ranged else _split(spec)
    try:
        values = tuple(parse_set(f"{key.strip()}={v.strip()}").value for v in raw)
    except ConfigError as e:  # parse_set's line names --set KEY=V: this one was --grid's
        raise SweepError(f"--grid {_shown(given)}: {str(e).removeprefix('--set ')}") from None
    return Grid(key.strip(), values, given)


# a sweep's bound: points, and runs (points × seeds); a run is ~0.1 s of simulate at the
# least, so 100000 is hours on a machine's cores. Checked before anything runs or is built.
MAX_RUNS = 100_000


class Points(Sequence[dict[str, Any]]):
    """The points of a sweep, made one at a time as they are asked for (never the whole
    product in memory): the cartesian product of the grids, or with zipped their pairing."""

    def __init__(self, grids: Sequence[Grid], zipped: bool):
        self.keys = tuple(g.key for g in grids)
        self.values = tuple(g.values for g in grids)
        self.zipped = zipped
        self._len = (len(self.values[0]) if zipped and self.values
                     else math.prod(len(v) for v in self.values))

    def __len__(self) -> int:
        return self._len

    def __getitem__(self, i: Any) -> Any:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(self._len))]
        if not -self._len <= i < self._len:
            raise IndexError(i)
        i %= self._len
        if self.zipped:
            return {k: v[i] for k, v in zip(self.keys, self.values)}
        picked = []
        for v in reversed(self.values):  # the last grid varies fastest, as in product()
            i, j = divmod(i, len(v))
            picked.append(v[j])
        return dict(zip(self.keys, reversed(picked)))

    def __iter__(self) -> Iterator[dict[str, Any]]:
        combos = (zip(*self.values) if self.zipped else itertools.product(*self.values))
        return (dict(zip(self.keys, c)) for c in combos)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, (list, Points)) and list(self) == list(other)

    __hash__ = None  # type: ignore[assignment]


def points(grids: Sequence[Grid], zipped: bool = False) -> Points:
    """The cartesian product of the grids, or with zipped their element-wise pairing; at
    most MAX_RUNS points."""
    if len({g.key for g in grids}) < len(grids):
        raise SweepError("--grid: a key is given twice")
    if zipped and len({len(g.values) for g in grids}) > 1:
        raise SweepError("--zip: the grids must have as many values each, got "
                         + ", ".join(f"{g.key}: {len(g.values)}" for g in grids))
    pts = Points(grids, zipped)
    if len(pts) > MAX_RUNS:
        raise SweepError(f"--grid: {len(pts)} points ("
                         + " × ".join(str(len(g.values)) for g in grids)
                         + f"); a sweep has at most {MAX_RUNS}")
    return pts


@dataclass(frozen=True)
class Task:
    """One row to compute: everything a worker needs (picklable, small)."""
    index: int
    text: str
    where: str
    point: tuple[tuple[str, Any], ...]
    seed: int | None
    rounds: int | None
    folder: str | None = None  # a python game: the folder its path is relative to
    digest: str | None = None  # and its source's digest when the sweep began: checked by each


def tasks(text: str, where: str, pts: Sequence[dict[str, Any]], seeds: int | None,
          rounds: int | None, base: Config) -> list[Task]:
    """With seeds, each point runs with dos.seed = 0..seeds-1 where its schedule is random
    (the point's own dos.kind, after its overrides)."""
    out: list[Task] = []
    origin = game_origin(base) or {}
    folder, digest = origin.get("base"), origin.get("digest")
    for p in pts:
        kind = p.get("dos.kind", base.dos.get("kind", "none"))
        for seed in (range(seeds) if seeds and kind in ("random", "bernoulli") else [None]):
            if len(out) == MAX_RUNS:
                raise SweepError(f"--seeds {seeds}: more than {MAX_RUNS} runs "
                                 f"({len(pts)} points × up to {seeds} seeds); a sweep has "
                                 f"at most {MAX_RUNS}")
            out.append(Task(len(out), text, where, tuple(p.items()), seed, rounds, folder,
                            digest))
    return out


def _toml_value(v: Any) -> str:
    """A value as --set would take it (for the one line that names a bad point)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    return json.dumps(v) if isinstance(v, (str, list, dict)) else repr(v)


def run(task: Task) -> dict[str, Any]:
    """One row (a worker's job: imports here, so a Dask worker needs qnash and nothing else)."""
    import numpy as np

    from qnash.jammer.dos import stats

    from .simulate import simulate

    row: dict[str, Any] = {"point": task.index, **dict(task.point), "seed": task.seed}
    sets = [Override(tuple(k.split(".")), v, f"{k}={_toml_value(v)}") for k, v in task.point]
    if task.seed is not None:
        sets.append(Override(("dos", "seed"), task.seed, f"dos.seed={task.seed}"))
    try:
        cfg = parse(task.text, task.where, sets, base=task.folder)
    except EndedOnLoad:
        raise  # the game tried to end the process: the sweep stops (the CLI's one line)
    except ConfigError as e:
        return {**row, "error": str(e)}
    if isinstance(cfg.game, PythonGame):
        row["game_digest"] = d = cfg.game.digest
        if task.digest is not None and d != task.digest:
            raise GameChanged(f"the game's source ({cfg.game.source}) changed "
                              f"during the sweep (point {task.index}: {d[:19]}…, "
                              f"at the start {task.digest[:19]}…); the rows before it are "
                              "from the code the sweep began with")
    rounds = task.rounds or cfg.rounds
    row["seed"] = cfg.dos.get("seed")
    s = stats(cfg.schedule_for(rounds), rounds * cfg.Delta, cfg.Delta)
    row.update(jammed_rounds=int(cfg.jammed(rounds).sum()), transitions=s.transitions,
               resilience=s.resilience, within_bound=s.within_bound)
    try:
        with np.errstate(all="ignore"):
            res = simulate(cfg, rounds)
    except Diverged as e:
        return {**row, "rounds": rounds, "error_final": math.inf, "diverged": str(e)}
    except GameEnded:
        raise  # the game tried to end the process: the sweep stops (the CLI's one line)
    except GameError as e:  # a python game's gradient failed: the point's config is bad
        return {**row, "error": str(e)}
    figures: Mapping[str, Any] = res
    row.update({k: figures[k] for k in SUMMARY})
    return row


def columns(grids: Sequence[Grid]) -> list[str]:
    # game_digest: a python game's source digest, empty for an affine game
    return ["point", *(g.key for g in grids), "seed", *SUMMARY, *SCHEDULE, "game_digest",
            "diverged", "error"]


def cell(v: Any) -> Any:
    """A CSV cell: lists and dicts as JSON, None as empty."""
    if v is None:
        return ""
    if isinstance(v, (list, dict)):
        return json.dumps(v)
    return v


def _quiet(started: Any = None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    if started is not None:  # a worker that gets here has started: it can take points
        started.set()


def local(ts: Sequence[Task], workers: int) -> Iterator[dict[str, Any]]:
    """Rows as they finish, from a pool of worker processes (spawned: no thread of ours is
    forked). On an exception in the consumer (Ctrl-C) the pool is terminated."""
    import multiprocessing

    if workers <= 1:
        yield from map(run, ts)
        return
    ctx = multiprocessing.get_context("spawn")
    try:  # a machine that cannot make the pool (no processes left, no semaphores)
        started = ctx.Event()
        pool = ctx.Pool(workers, initializer=_quiet, initargs=(started,))
    except OSError as e:
        raise WorkerDied(f"could not start {workers} worker processes ({e.strerror or e}); "
                         "--workers 1 runs the points in this process") from None
    # its workers, to watch (the pool's own list; typeshed leaves out the private _pool)
    procs = list(pool._pool)  # type: ignore[attr-defined]
    try:
        rows = pool.imap_unordered(run, ts)
        while True:
            try:
                yield rows.next(timeout=0.5)
            except StopIteration:
                break
            except multiprocessing.TimeoutError:
                # a worker that died (killed; a game's code that ended it some way trapping
                # cannot see) leaves its point undone: the pool would wait for it forever
                dead = next((p for p in procs if p.exitcode is not None), None)
                if dead is not None and not started.is_set():
                    raise WorkerDied(f"the worker processes could not start (one exited with "
                                     f"code {dead.exitcode} before it took a point); --workers "
                                     "1 runs the points in this process") from None
                if dead is not None:
                    raise WorkerDied(f"a worker process ended (exit code {dead.exitcode}) "
                                     "while it ran a point; stopped the sweep (a python "
                                     "game that ends its process?)") from None
        pool.close()
    except BaseException:
        pool.terminate()
        raise
    finally:
        pool.join()


def on_dask(ts: Sequence[Task], address: str) -> Iterator[dict[str, Any]]:
    """Rows as they finish, from an existing Dask distributed scheduler (qnash[dask]).
    Connects at the call (not a generator itself): no scheduler, no --out file made."""
    try:
        from distributed import Client
    except ImportError:
        raise SweepError("--dask needs dask.distributed: pip install 'qnash[dask]'") from None
    _probe(address)
    try:
        client = Client(address, timeout="10s")  # type: ignore[no-untyped-call]  # unannotated
    except (OSError, TimeoutError) as e:
        raise SweepError(f"--dask {address}: no scheduler there ({e})") from None
    except ValueError as e:  # tcp://HOST without a port, a port that is no number
        raise SweepError(f"--dask {address}: not a scheduler address ({e})") from None
    return dask_rows(client, ts, address)


# a scheduler's handshake, the first thing it sends: a frame of a few hundred bytes
PROBE_S, MAX_HANDSHAKE = 5.0, 1 << 20


def _probe(address: str) -> None:
    """Whether a tcp:// address that accepts a connection is a Dask scheduler: one sends
    its handshake at once (an 8-byte length, then the frame). Dask's client writes its own,
    then waits for the answer without a deadline: an HTTP server there never answers (a
    hang), one that does says "HTTP/1.1 400", read as a length of 3 EiB. Anything else
    (no connection: the client retries for its 10 s) is left to the client."""
    import socket
    import struct

    from distributed.comm.addressing import parse_address, parse_host_port

    try:
        scheme, loc = parse_address(address)
        host, port = parse_host_port(loc)
    except ValueError:
        return
    if scheme != "tcp":
        return
    try:
        conn = socket.create_connection((host, port), timeout=PROBE_S)
    except OSError:
        return
    head, closed = b"", False
    with conn:
        try:
            while len(head) < 8 and not closed:
                got = conn.recv(8 - len(head))
                head, closed = head + got, not got
        except OSError:  # socket.timeout included
            pass
    if len(head) < 8:
        said = (f"it said {head!r} and no more" if head else
                "it closed the connection at once" if closed else
                f"it said nothing in {PROBE_S:g} s")
        raise SweepError(f"--dask {address}: not a Dask scheduler ({said})")
    (length,) = struct.unpack("<Q", head)
    if not 0 < length <= MAX_HANDSHAKE:
        raise SweepError(f"--dask {address}: not a Dask scheduler (it said {head!r}...)")


def dask_rows(client: Any, ts: Sequence[Task], address: str, close: bool = True
              ) -> Iterator[dict[str, Any]]:
    """Rows as they finish, from `client` (closed at the end unless close is False: a
    caller's own, qnash.sweep's)."""
    from concurrent.futures import CancelledError

    from distributed import as_completed

    # distributed logs a lost scheduler as tracebacks on stderr, some at exit from its own
    # thread; what it means is said below, in one line. Its loggers each have their level.
    for name in ["distributed", *logging.root.manager.loggerDict]:
        if name.split(".")[0] == "distributed":
            logging.getLogger(name).setLevel(logging.CRITICAL)
    futures = client.map(run, ts, pure=False)
    lost: BaseException | None = None
    try:
        for fut in as_completed(futures):  # type: ignore[no-untyped-call]  # unannotated
            try:
                row = fut.result()
            except (CancelledError, OSError) as e:  # distributed's, when the scheduler goes
                if isinstance(e, OSError) and client.status == "running":
                    raise  # a point's own error
                lost = e
                break
            yield row
    except BaseException:
        client.cancel(futures)
        raise
    finally:
        if not close:
            pass
        elif lost is None:
            client.close()
        else:  # nobody to say goodbye to: do not wait for the scheduler
            client.close(timeout=1)
    if lost is not None:
        why = (str(lost).strip().splitlines() or [type(lost).__name__])[0]
        raise WorkerDied(f"--dask {address}: the scheduler was lost mid-sweep ({why}); the "
                         "rows done so far are in the file") from None


class Rows:
    """The rows file: CSV, one row flushed as each point finishes; .parquet (pyarrow) is
    written at the end from rows kept meanwhile in FILE.partial.csv."""

    rows: list[dict[str, Any]]

    def __init__(self, out: Path, cols: list[str]) -> None:
        self.out, self.cols, self.rows = out, cols, []
        self.parquet = out.suffix == ".parquet"
        if self.parquet:
            try:
                import pyarrow  # type: ignore[import-untyped]  # noqa: F401  (no stubs)
            except ImportError:
                raise SweepError(f"--out {out}: a .parquet file needs pyarrow "
                                 "(pip install pyarrow); or give a .csv name") from None
        self.csv_path = out.with_name(out.name + ".partial.csv") if self.parquet else out
        # taken: another writer of the same file is refused (qnash.outfile; the CLI took
        # `out` before anything ran)
        self._out = take(out)
        self._f = io.TextIOWrapper(take(self.csv_path) if self.parquet else self._out,
                                   newline="")
        self._w = csv.DictWriter(self._f, cols, extrasaction="ignore")
        self._w.writeheader()
        self._f.flush()  # a sweep killed before its first row leaves the header, not 0 bytes

    def add(self, row: dict[str, Any]) -> None:
        self.rows.append(row)
        self._w.writerow({k: cell(row.get(k)) for k in self.cols})
        self._f.flush()

    def close(self) -> None:
        if not self.parquet:
            self._f.close()
            return
        self._f.flush()
        try:  # under the .partial.csv's lock until it is removed (qnash.outfile)
            self._parquet()
            self.csv_path.unlink()
        finally:
            self._f.close()

    def _parquet(self) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq  # type: ignore[import-untyped]  # no type hints of its own

        def column(k: str) -> Any:
            vs = [cell(r.get(k)) if isinstance(r.get(k), (list, dict)) else r.get(k)
                  for r in self.rows]
            try:
                return pa.array(vs)
            except (pa.ArrowInvalid, pa.ArrowTypeError):  # mixed, say 0.4 and "x": text
                return pa.array([None if v is None else str(v) for v in vs])

        table = pa.table({k: column(k) for k in self.cols})
        with self._out:
            pq.write_table(table, self._out)


def sweep(ts: Sequence[Task], out: Path, cols: list[str], workers: int,
          dask: str | None = None,
          progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Every task's row into `out`, in the order they finish; the rows."""
    found = on_dask(ts, dask) if dask else local(ts, workers)  # a bad --dask: before `out`
    rows = Rows(out, cols)
    try:
        for n, row in enumerate(found, start=1):
            rows.add(row)
            if progress is not None:
                progress(n)
    finally:
        found.close()  # type: ignore[attr-defined]  # the pool or client, now (Ctrl-C)
        rows.close()
    return rows.rows


def local_workers(asked: int | None, runs: int) -> int:
    """The local worker processes of a sweep of runs runs: asked (--workers), default this
    machine's cores; never more than the runs, as the others would only start, import and
    wait."""
    return max(1, min(asked or os.cpu_count() or 1, runs))


def result(rows: Sequence[dict[str, Any]], points: int, runs: int, out: Path,
           plots: Sequence[Path], wall_s: float, where: str) -> dict[str, Any]:
    """What `qnash sweep` says at its end, in this order (its JSON, and its table's rows):
    points and runs asked for, rows written, how many failed or diverged, where the rows
    and plots are, the wall time, and where the runs ran."""
    return {"points": points, "runs": runs, "rows": len(rows),
            "failed": sum(1 for r in rows if r.get("error")),
            "diverged": sum(1 for r in rows if r.get("diverged")), "out": str(out),
            "plot": [str(p) for p in plots], "wall_s": wall_s, "where": where}


def failures(rows: Sequence[dict[str, Any]], runs: int) -> str | None:
    """The line a sweep whose runs failed ends with (exit code 1), else None."""
    failed = [r for r in rows if r.get("error")]
    if not failed:
        return None
    return (f"{len(failed)} of {runs} run(s) failed (their `error` column says why; first: "
            f"{failed[0]['error']})")


def plot(rows: Sequence[dict[str, Any]], grids: Sequence[Grid], where: Path) -> list[Path]:
    """One swept key: error_final (log) against it (every seed a dot, the median a line).
    Two: a heatmap of log10 error_final (median over seeds), with Theorem 1's boundary
    (resilience = 1) drawn where both keys are DoS parameters. PNG, and the CSV it was
    drawn from. Points that failed are left out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not 1 <= len(grids) <= 2:
        raise SweepError(f"--plot: draws one or two swept keys, not {len(grids)}")
    where.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
    table = draw(ax, rows, grids)
    keys = [g.key for g in grids]
    data = where / "sweep-plot.csv"
    with open(data, "w", newline="") as f:
        w = csv.DictWriter(f, [*keys, "error_final_median", "resilience", "runs"])
        w.writeheader()
        w.writerows({k: cell(v) for k, v in t.items()} for t in table)
    fig.tight_layout()
    png = where / "error_final.png"
    fig.savefig(png)
    plt.close(fig)
    return [png, data]


def draw(ax: Any, rows: Sequence[dict[str, Any]], grids: Sequence[Grid]) -> list[dict[str, Any]]:
    """plot's figure into the matplotlib Axes ax (qnash.plot.sweep too); the table it is
    drawn from: per point, the median error_final and resilience over its seeds."""
    import numpy as np

    if not 1 <= len(grids) <= 2:
        raise SweepError(f"draws one or two swept keys, not {len(grids)}")
    ok = [r for r in rows if not r.get("error")]
    keys = [g.key for g in grids]
    # a key whose values are not all numbers (dos.kind=random,periodic, a list) is drawn
    # as categories: its values in the grid's order, one tick each
    nums = [all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in g.values)
            for g in grids]

    def at(k: int, v: Any) -> float:
        return float(v) if nums[k] else float(grids[k].values.index(v))

    by: dict[tuple[float, ...], list[dict[str, Any]]] = {}
    for r in ok:
        by.setdefault(tuple(at(k, r[key]) for k, key in enumerate(keys)), []).append(r)

    def med(rs: list[dict[str, Any]], f: str) -> float:
        return float(np.median([float(r[f]) for r in rs]))
    table = [{**{key: rs[0][key] for key in keys}, "error_final_median": med(rs, "error_final"),
              "resilience": med(rs, "resilience"), "runs": len(rs)} for rs in by.values()]

    def ticks(k: int, axis: Any) -> list[float]:
        """The positions along key k; its values' names as the ticks where categorical."""
        if nums[k]:
            return sorted({p[k] for p in by})
        vs = grids[k].values
        axis.set_ticks(range(len(vs)), [str(cell(v)) for v in vs])
        return [float(i) for i in range(len(vs))]
    if len(keys) == 1:
        ticks(0, ax.xaxis)
        xs = [at(0, r[keys[0]]) for r in ok]
        ax.scatter(xs, [max(float(r["error_final"]), 1e-300) for r in ok], s=10, alpha=0.5,
                   label="each run")
        line = sorted((p[0], med(rs, "error_final")) for p, rs in by.items())
        ax.plot(*zip(*line), "-o", ms=3, label="median") if line else None
        ax.set_yscale("log")
        ax.set_xlabel(keys[0])
        ax.set_ylabel("‖x − x*‖ at the end")
        ax.legend()
    else:
        a, b = ticks(0, ax.xaxis), ticks(1, ax.yaxis)
        Z = np.full((len(b), len(a)), np.nan)
        Rz = np.full((len(b), len(a)), np.nan)
        for p, rs in by.items():
            j, i = a.index(p[0]), b.index(p[1])
            e = med(rs, "error_final")
            Z[i, j] = math.log10(e) if 0 < e < math.inf else (np.nan if e == 0 else 300)
            Rz[i, j] = med(rs, "resilience")
        # float64's floor for x - x* is ~1e-13: below it the colours would say nothing
        im = ax.pcolormesh(a, b, np.clip(Z, -13, 3), shading="nearest", cmap="viridis")
        ax.figure.colorbar(im, ax=ax, label="log10 ‖x − x*‖ at the end (median)")
        if (all(k.startswith("dos.") for k in keys) and all(nums) and len(a) > 1
                and len(b) > 1):
            cs = ax.contour(a, b, Rz, levels=[1.0], colors="red", linewidths=1.5)
            if any(len(seg) for seg in cs.allsegs[0]):  # the grid crosses the bound
                ax.clabel(cs, fmt={1.0: "1/T + Δ/τ_D = 1"}, fontsize=7)
                ax.plot([], [], color="red", label="Theorem 1's bound (converges to its left)")
                ax.legend(loc="upper left", fontsize=7)
        ax.set_xlabel(keys[0])
        ax.set_ylabel(keys[1])
    ax.set_title(f"{len(ok)} runs")
    return table
