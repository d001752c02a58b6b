"""The `qnash` command line."""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional

import typer
import typer.core  # a submodule: imported by name, or an editor does not know typer.core

from . import cli_trace, interrupts, outfile, output
from .cli_common import (
    ConnectOpt,
    JsonOpt,
    OnMissing,
    RunOpt,
    SetOpt,
    WaitCoordinatorOpt,
    ZenohOpt,
    bus_errors,
    fail,
    one_line,
    take_out,
)
from .config import MAX_ROUNDS, Config, load
from .errors import INTERRUPTED, ConfigError, QnashError
from .jammer.report import schedule_ends
from .stderr import say
from .wire import Mode

if TYPE_CHECKING:  # the commands import their modules when run (startup time)
    from .coordinator.summary import Summary

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

def _version(value: bool) -> None:
    if value:
        from importlib.metadata import PackageNotFoundError, version

        try:
            v = version("qnash")
        except PackageNotFoundError:  # python -m qnash in a checkout never installed
            v = "(not installed)"
        print(f"qnash {v}")
        raise typer.Exit()


@app.callback()
def _qnash(version: Annotated[bool, typer.Option(
        "--version", help="Print qnash's version and exit.", is_eager=True,
        callback=_version)] = False) -> None:
    """Quantized distributed Nash equilibrium seeking under DoS attacks: design, simulate and
    emulate the algorithm of Feng, Ye, Xie and Xu."""


ConfigArg = Annotated[Path, typer.Argument(help="Run config (TOML), e.g. configs/paper.toml.",
                                           show_default=False, metavar="CONFIG")]
RoundsOpt = Annotated[Optional[int], typer.Option("--rounds", min=1, max=MAX_ROUNDS,
                                                  help="Rounds to run (default: [run].rounds).")]


def _load(path: Path, sets: Optional[list[str]] = None) -> Config:
    """CONFIG with its --set overrides (a bad one: a ConfigError, one line, exit code 2)."""
    return load(path, sets or ())


def _say_schedule_ends(cfg: Config, rounds: int) -> None:
    if (note := schedule_ends(cfg, rounds)) is not None:
        say(f"qnash: note: {note}")


@app.command()
def design(config: ConfigArg, json: JsonOpt = False, sets: SetOpt = None) -> None:
    """Lemma 2, Lemma 3 and Theorem 1 for CONFIG: h bound, ||H||, rho(Hbar), C, R bounds;
    and rho(A), the rate of the unquantized closed loop (5)-(6), which gamma1 must exceed."""
    from qnash.players.design import design as run

    cfg = _load(config, sets)
    d = run(cfg.game, cfg.graph, cfg.algo)
    if json:
        return output.emit_json(d.json())
    output.emit_table(f"design of {config} (N = {d.n})", d.rows(cfg.algo.h), d.warnings)


@app.command()
def schedule(config: ConfigArg, json: JsonOpt = False, rounds: RoundsOpt = None,
             sets: SetOpt = None) -> None:
    """The DoS schedule of CONFIG: n(0,t), |Xi(0,t)|, tau_D, T, eta, kappa, resilience; with a
    budget ([dos.budget], or kind = "budget"'s own), whether the schedule keeps to it over
    every window and Lemma 1's floor on the successful rounds."""
    from qnash.jammer.report import schedule_report

    cfg = _load(config, sets)
    report = schedule_report(cfg, rounds or cfg.rounds)
    if json:
        return output.emit_json(report.json)
    output.emit_table(f"DoS schedule of {config} {report.title}", report.rows)


@app.command()
def simulate(config: ConfigArg, rounds: RoundsOpt = None, json: JsonOpt = False,
             sets: SetOpt = None,
             out: Annotated[Optional[Path], typer.Option(
                 "--out", help="Also record the run into this MCAP, as a lockstep emulation's "
                 "coordinator would (tx, rx, round and state channels, the same payloads): "
                 "`info`, `report` and `replay --verify` read it. Slower: every message is "
                 "written.")] = None,
             force: Annotated[bool, typer.Option("--force", help="Overwrite an existing "
                                                 "--out file.")] = False) -> None:
    """Run CONFIG in one process (all players over the in-memory medium)."""
    from qnash.simulator.simulate import simulate as run

    from .progress import Progress

    cfg = _load(config, sets)
    k = rounds or cfg.rounds
    _say_schedule_ends(cfg, k)
    if out is not None:
        from qnash.coordinator.recorder import RecorderError
        from qnash.simulator.simrecord import record

        take_out("simulate", out, config, force)  # taken now: another writer is refused
        interrupts.install()  # Ctrl-C finishes the MCAP, between two records
        try:
            with Progress("simulate", k) as bar:
                res = record(cfg, k, out, progress=bar.update)
        except RecorderError as e:
            fail(f"qnash simulate: {e}", 1)
        except KeyboardInterrupt:
            fail(f"qnash simulate: interrupted; {out} holds the rounds so far, whole "
                 f"(qnash replay {out} --verify)", INTERRUPTED)
        finally:
            outfile.let_go(out)
    else:
        with Progress("simulate", k) as bar:
            res = run(cfg, k, progress=bar.update)
    if json:
        return output.emit_json(res)
    _print_summary(f"simulate {config}", res)



@app.command()
def sweep(config: ConfigArg,
          grid: Annotated[list[str], typer.Option(
              "--grid", help="KEY=V1,V2,... (TOML values, as --set takes them) or "
              "KEY=START:STOP:STEP (STOP included). Repeatable: the cartesian product.")],
          out: Annotated[Path, typer.Option("--out", help="The rows: FILE.csv, flushed as each "
                                            "point finishes (or FILE.parquet, with pyarrow).")],
          zipped: Annotated[bool, typer.Option("--zip", help="Pair the grids element-wise "
                                               "instead of their product.")] = False,
          seeds: Annotated[Optional[int], typer.Option(
              "--seeds", min=1, max=10_000, help="Run each point with dos.seed = 0..N-1 "
              "(where its schedule is random).")] = None,
          workers: Annotated[Optional[int], typer.Option(
              "--workers", min=1, max=1024, help="Local worker processes (default: this "
              "machine's cores).")] = None,
          dask: Annotated[Optional[str], typer.Option(
              "--dask", help="Send the points to this Dask distributed scheduler "
              "(tcp://HOST:8786; pip install 'qnash[dask]'; its workers need qnash).")] = None,
          plot_dir: Annotated[Optional[Path], typer.Option(
              "--plot", help="Draw error_final against one swept key, or a heatmap of two "
              "(with Theorem 1's boundary for DoS keys): DIR/error_final.png and the CSV "
              "it was drawn from.")] = None,
          rounds: RoundsOpt = None, json: JsonOpt = False, sets: SetOpt = None,
          force: ForceOpt = False) -> None:
    """Simulate CONFIG at every point of a grid of overrides; one row per run.

    Each point is a `simulate` of CONFIG with the point's values set as --set would set
    them (a bad value is a row with `error`; the sweep goes on and exits 1 at the end).
    Ctrl-C keeps the rows done so far and exits 130."""
    import time

    from qnash.players.game import GameEnded
    from qnash.simulator import sweep as sw

    from .progress import Progress

    base = _load(config, sets)
    try:
        grids = [sw.parse_grid(g) for g in grid]
        pts = sw.points(grids, zipped)
        if plot_dir is not None and not 1 <= len(grids) <= 2:
            raise sw.SweepError(f"--plot draws one or two swept keys; {len(grids)} are swept")
        if dask is not None and not dask.strip():
            raise sw.SweepError("--dask: give the scheduler's address, e.g. tcp://HOST:8786")
        ts = sw.tasks(base.text, str(config), pts, seeds, rounds, base)
    except ConfigError as e:
        fail(f"qnash sweep: {e}")
    if plot_dir is not None:
        _plot_dir(plot_dir)
    take_out("sweep", out, config, force, what="the rows", example="rows.csv")
    t0 = time.monotonic()
    n = sw.local_workers(workers, len(ts))
    try:
        with Progress("sweep", len(ts), min_total=1, unit="runs") as bar:
            rows = sw.sweep(ts, out, sw.columns(grids), n, dask, progress=bar.update)
    except KeyboardInterrupt:
        outfile.let_go(out)  # not one row written: no file
        sys.stderr.write(f"qnash sweep: interrupted; the rows done so far are in {out}\n"
                         if out.exists() else "qnash sweep: interrupted before any run\n")
        raise typer.Exit(130) from None
    except (ConfigError, GameEnded) as e:  # GameEnded: a game that ended its process
        fail(f"qnash sweep: {e}")
    except sw.WorkerDied as e:
        fail(f"qnash sweep: {e}", 1)
    finally:
        outfile.let_go(out)
    try:
        drawn = sw.plot(rows, grids, plot_dir) if plot_dir else []
    except OSError as e:  # checked before the runs; gone or full since
        fail(f"qnash sweep: --plot {plot_dir}: cannot write the plot ({e.strerror or e}); "
             f"the rows are in {out}", 1)
    res = sw.result(rows, len(pts), len(ts), out, drawn, time.monotonic() - t0,
                    dask or f"{n} local worker(s)")
    if json:
        output.emit_json(res)
    else:
        output.emit_table(f"sweep {config}", [(k, v) for k, v in res.items()])
    if (failed := sw.failures(rows, len(ts))) is not None:
        sys.stderr.write(f"qnash sweep: {failed}\n")
        raise typer.Exit(1)

def _plot_dir(where: Path) -> None:
    """--plot DIR checked before the first run: a directory (made now) we can write in."""
    import tempfile

    if where.exists() and not where.is_dir():
        fail(f"qnash sweep: --plot {where} is not a directory; give a directory for "
             "error_final.png and sweep-plot.csv")
    try:
        where.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=where, prefix=".qnash-plot.", suffix=".probe")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        fail(f"qnash sweep: --plot {where}: cannot write there ({e.strerror or e})")


ModeOpt = Annotated[bool, typer.Option("--realtime/--lockstep", help="Tick every Delta "
                                       "wall-clock seconds, or run rounds back to back (default).")]


ForceOpt = Annotated[bool, typer.Option("--force", help="Overwrite an existing --out file "
                                        "(without it, an existing file is refused).")]


@app.command()
def player(
    id: Annotated[int, typer.Option("--id", min=1, help="This player's id, 1..N.", show_default=False)],
    connect: ConnectOpt = None, run: RunOpt = "default", zenoh_config: ZenohOpt = None,
    wait: WaitCoordinatorOpt = 30.0,
) -> None:
    """Run player ID: fetch the run's config from the coordinator, then play every round."""
    from qnash.players.process import run_player

    bus_errors(lambda: run_player(id, run, connect, zenoh_config, wait))


@app.command()
def jammer(connect: ConnectOpt = None, run: RunOpt = "default", zenoh_config: ZenohOpt = None,
           wait: WaitCoordinatorOpt = 30.0) -> None:
    """Run the medium: forward each round's integers to the neighbours, or drop the round (DoS)."""
    from qnash.jammer.medium import run_jammer

    bus_errors(lambda: run_jammer(run, connect, zenoh_config, wait))


@app.command()
def router(listen: Annotated[Optional[list[str]], typer.Option(
               "--listen", help="Endpoint(s) to listen on (default: those of the --zenoh-config "
               "file, else tcp/127.0.0.1:7447).", show_default=False)] = None,
           zenoh_config: ZenohOpt = None,
           announce: Annotated[Optional[str], typer.Option(
               "--announce", hidden=True, metavar="RUN",
               help="Write this machine's run file for RUN while it serves (qnash up's "
               "router: how `qnash monitor` finds it).")] = None,
           quiet: Annotated[bool, typer.Option("--quiet", hidden=True)] = False,
           ready_fd: Annotated[Optional[int], typer.Option("--ready-fd", hidden=True)] = None,
           ) -> None:
    """A Zenoh router (a Python session in router mode): no zenohd to install."""
    import signal
    import threading
    import time

    from qnash.bus import DEFAULT_ENDPOINT, open_session, warn_if_open

    listen = listen or _listen_of(zenoh_config) or [DEFAULT_ENDPOINT]
    warn_if_open(listen, zenoh_config)
    # a flag, not an Event: Event.set() in a handler can deadlock on the lock the main
    # thread holds inside Event.wait(), and the router would outlive a killed `up`
    stopped: list[int] = []
    signal.signal(signal.SIGTERM, lambda *a: stopped.append(1))
    signal.signal(signal.SIGINT, lambda *a: stopped.append(1))

    def serve() -> None:
        from qnash import runfile

        with open_session(listen=listen, user_config=zenoh_config, wait_s=0):
            if not quiet:
                say(f"qnash router listening on {', '.join(listen)}")
            if announce:
                runfile.write(announce, listen[0])
            if ready_fd is not None:  # qnash up starts the others once we listen
                os.write(ready_fd, b"ready\n")
                os.close(ready_fd)
            try:
                while not stopped:
                    time.sleep(0.1)
            finally:
                if announce:
                    runfile.remove(announce, listen[0])
                # closing a router session can wait on peers that are dying with us (when
                # `up` is killed): a router holds no state, so a bounded exit
                bound = threading.Timer(3.0, os._exit, (0,))
                bound.daemon = True  # it must not keep a clean exit waiting
                bound.start()
    bus_errors(serve)


def _listen_of(zenoh_config: Optional[Path]) -> list[str]:
    """The listen endpoints a Zenoh config file sets itself ([] if it leaves the default)."""
    import json as j

    import zenoh

    if zenoh_config is None:
        return []
    from qnash.bus import load_config

    mine = load_config(zenoh_config).get_json("listen/endpoints")
    if mine == zenoh.Config().get_json("listen/endpoints"):
        return []
    eps = j.loads(mine)
    return list(eps.get("router", []) if isinstance(eps, dict) else eps)


@app.command()
def coordinator(
    config: Annotated[Path, typer.Argument(envvar="QNASH_CONFIG", help="Run config (TOML).",
                                           show_default=False, metavar="CONFIG")],
    listen: Annotated[Optional[list[str]], typer.Option(
        "--listen", help="Also be the Zenoh router, listening here, e.g. tcp/0.0.0.0:7447.",
        show_default=False)] = None,
    connect: ConnectOpt = None, run: RunOpt = "default", zenoh_config: ZenohOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="MCAP file to write "
                                                "(default runs/RUN.mcap).", show_default=False)] = None,
    realtime: ModeOpt = False,
    rounds: Annotated[Optional[int], typer.Option("--rounds", min=1, max=MAX_ROUNDS,
                                                  envvar="QNASH_ROUNDS",
                                                  help="Rounds to run (default: [run].rounds).")] = None,
    wait: Annotated[float, typer.Option("--wait", min=0, help="Seconds to wait for every "
                                        "player and the jammer, at start and when one leaves "
                                        "during the run.")] = 60.0,
    on_missing: Annotated[OnMissing, typer.Option(
        "--on-missing", help="When a player or the jammer leaves during the run: 'wait' for it "
        "to come back (a restarted player rebuilds its state from this recording), or 'stop' "
        "the run at once with a valid MCAP (exit code 1).")] = OnMissing.wait,
    json: JsonOpt = False,
    progress: Annotated[bool, typer.Option("--progress", help="Progress bar on stderr.")] = False,
    force: ForceOpt = False,
    summary_file: Annotated[Optional[Path], typer.Option(
        "--summary-file", help="Also write the summary JSON to this file at the end (whole "
        "or not at all; `qnash up` reads it from here).", dir_okay=False,
        show_default=False)] = None,
    sets: SetOpt = None,
    out_fd: Annotated[Optional[int], typer.Option(
        "--out-fd", hidden=True, help="--out is already open, as this inherited descriptor, "
        "and locked (qnash up took it).")] = None,
) -> None:
    """The clock and the recorder: serve CONFIG, wait for all players and the jammer, tick,
    record every message and state into MCAP, then tell everyone to stop. Exit code 1 when
    the recording lacks anything after asking again (the summary's `lost` says what)."""
    from qnash.bus import native_stdout_to_stderr, warn_if_open
    from qnash.coordinator.process import CoordinatorOptions, run_coordinator
    from qnash.coordinator.summary import describe_lost

    from .progress import Progress

    cfg = _load(config, sets)
    k = rounds or cfg.rounds
    mode = Mode.realtime if realtime else Mode.lockstep
    out = out or Path("runs") / f"{run}.mcap"
    if out_fd is None:
        take_out("coordinator", out, config, force)  # taken now: another writer is refused
    else:  # qnash up checked and took it, and handed it to us
        try:
            outfile.adopt(out, out_fd)
        except outfile.OutFileError as e:
            fail(f"qnash coordinator: --out {e}")
    native_stdout_to_stderr()  # before the progress bar: Zenoh's own log must not reach stdout
    warn_if_open(listen or _listen_of(zenoh_config), zenoh_config)
    interrupts.install()  # Ctrl-C and SIGTERM finish the MCAP, between two records
    try:
        with Progress(f"{mode.value} {config.name}", k,
                      min_total=1 if progress else 10**18) as bar:
            options = CoordinatorOptions(mode.value, run, out, listen, connect, zenoh_config,
                                         wait, on_missing=on_missing.value,
                                         summary_file=summary_file)
            res = bus_errors(lambda: run_coordinator(cfg, k, options, progress=bar.update))
    except KeyboardInterrupt:
        fail(f"qnash coordinator: interrupted; {out} holds what was recorded, whole "
             f"(qnash replay {out} --verify)", INTERRUPTED)
    finally:
        outfile.let_go(out)
    if json:
        output.emit_json(res)
    else:
        _print_summary(f"{mode.value} emulation of {config} (trace: {res['mcap']})", res)
    if "lost" in res:
        fail(f"qnash coordinator: the recording {res['mcap']} is incomplete: "
             f"{describe_lost(res['lost'])}", 1)


@app.command()
def up(
    config: ConfigArg, realtime: ModeOpt = False, rounds: RoundsOpt = None,
    out: Annotated[Optional[Path], typer.Option("--out", help="MCAP file to write "
                                                "(default runs/<config>.mcap).", show_default=False)] = None,
    json: JsonOpt = False,
    secure: Annotated[bool, typer.Option("--secure", help="Zenoh enforces who may say what: "
                                         "fresh random passwords for every process (no "
                                         "credentials, no connection) and an access-control "
                                         "policy on the router, so player I can publish only "
                                         "as player I, only the jammer can deliver and only "
                                         "the coordinator can tick or serve the config. The "
                                         "files live in a private temporary directory, "
                                         "removed at the end.")] = False,
    secure_dir: Annotated[Optional[Path], typer.Option(
        "--secure-dir", help="With --secure: write the files here instead, and keep them "
        "(observer.json5 lets `qnash monitor --zenoh-config` watch).", file_okay=False,
        show_default=False)] = None,
    force: ForceOpt = False,
    sets: SetOpt = None,
) -> None:
    """The whole emulation on this machine: a Zenoh router, the coordinator, the jammer and N
    players, each its own OS process. The router listens on tcp/127.0.0.1:7447 when that is
    free (else a free port), so `qnash monitor` finds the run with no flags. Prints the
    router's endpoint and every pid on stderr, restarts the router if it dies, prints the
    summary and stops them all; they also stop when `up` itself is killed. Exit code 1 when
    a process failed or the recording lacks anything (the summary's `lost` says what)."""
    cfg = _load(config, sets)
    out = out or Path("runs") / f"{config.stem}.mcap"
    if secure_dir and not secure:
        fail("qnash up: error: --secure-dir needs --secure (see qnash up --help)")
    # taken now, in one step: a second `up` (or any writer) of the same --out is refused; the
    # coordinator inherits it, lock and all
    taken = take_out("up", out, config, force)
    _say_schedule_ends(cfg, rounds or cfg.rounds)
    try:
        rc, res, why = _launch(config, cfg, out, taken.fileno(), realtime, rounds, secure,
                               secure_dir, sets)
    finally:
        outfile.let_go(out)  # an empty file of ours (the run never started) is removed
    if res is not None:
        if json:
            output.emit_json(res)
        else:
            from qnash.coordinator.summary import cpu_line, exit_codes_line

            _print_summary(f"emulation of {config} ({cfg.n} players, trace: {res['mcap']})", res,
                           (("exit codes", exit_codes_line(res["exit_codes"])),
                            ("cpu (s)", cpu_line(res["cpu_s"]))))
    if rc:
        fail(f"qnash up: {why}", rc)


def _launch(config: Path, cfg: Config, out: Path, out_fd: int, realtime: bool,
            rounds: Optional[int], secure: bool, secure_dir: Optional[Path],
            sets: Optional[list[str]]) -> tuple[int, Optional[Summary], str]:
    """The run of `qnash up`, with --secure's credentials: (exit code, the summary or None,
    why it failed)."""
    from qnash.up import free_port
    from qnash.up import up as run_up

    files, fds, endpoint = None, None, None
    if secure:
        from .secure import CredentialsError, for_up

        endpoint = f"tcp/127.0.0.1:{free_port(7447)}"
        try:
            creds = for_up(cfg.n, endpoint, secure_dir)
        except CredentialsError as e:
            fail(f"qnash up: {e}", e.exit_code)
        files, fds = creds.files, creds.fds
        say(f"qnash up: --secure: credentials and access control {creds.where}")
    mode = Mode.realtime if realtime else Mode.lockstep
    return run_up(config, cfg.n, mode.value, rounds, out, zenoh_configs=files,
                  endpoint=endpoint, fds=fds, sets=sets or (), out_fd=out_fd)


@app.command("secure")
def secure_files(
    dir: Annotated[Path, typer.Argument(help="Directory to write into (created private; keep "
                                        "it out of the repository and the image).",
                                        file_okay=False, metavar="DIR", show_default=False)],
    config: Annotated[Path, typer.Option("--config", help="Run config (TOML): how many "
                                         "players.", show_default=False)],
    run: RunOpt = "default",
    connect: Annotated[Optional[list[str]], typer.Option(
        "--connect", help="Router endpoint written into the clients' files (repeatable; "
        "default tcp/127.0.0.1:7447; --connect on their command line overrides it).",
        show_default=False)] = None,
    listen: Annotated[Optional[list[str]], typer.Option(
        "--listen", help="Endpoint written into router.json5 (repeatable; default "
        "tcp/127.0.0.1:7447; --listen on the command line overrides it).",
        show_default=False)] = None,
    router_dir: Annotated[Optional[str], typer.Option(
        "--router-dir", help="Where the router will see DIR, e.g. /secure inside its "
        "container (router.json5 names the password file by this path; default: DIR).",
        show_default=False)] = None,
    json: JsonOpt = False,
) -> None:
    """Write fresh per-run credentials and the access-control policy of `qnash up --secure`
    for a hand-started or docker compose deployment: router.json5 (and passwords.txt) for
    the router (or `qnash coordinator --listen`), USER.json5 for coordinator, jammer,
    player1..N and observer; pass each to its process with --zenoh-config."""
    from .secure import write

    cfg = _load(config)
    try:
        files = write(dir, run, cfg.n, connect=connect, listen=listen, router_dir=router_dir)
    except OSError as e:
        fail(f"qnash secure: cannot write {dir}: {e.strerror or e}", 1)
    out = {"dir": str(dir), "run": run, "players": cfg.n,
           "files": {k: str(v) for k, v in files.items()}}
    if json:
        return output.emit_json(out)
    print(f"credentials and access control for run {run!r} ({cfg.n} players) in {dir}:")
    for role, path in files.items():
        print(f"  {role:<12} {path}")
    print(f"e.g. qnash router --zenoh-config {files['router']}\n"
          f"     qnash player --id 1 --run {run} --zenoh-config {files['player1']}")


def _print_summary(title: str, res: Summary,
                   more: tuple[tuple[str, object], ...] = ()) -> None:
    from qnash.coordinator.summary import table_rows

    output.emit_table(title, table_rows(res) + list(more), res.get("warnings", []))


# The roles of a run: a Zenoh session's threads live in them until the end
ROLES = ("player", "jammer", "coordinator", "router")


def main(argv: list[str] | None = None) -> None:
    """Entry point: usage and config errors are one line on stderr and exit code 2.

    A role's process (argv None: sys.argv) ends with os._exit once the command has
    returned, its recording, summary and session closed: zenoh's threads outlive the
    session's close, and one that enters Python while the interpreter is torn down aborts
    the process ("FATAL: exception not rethrown", -6) or crashes it (-11) after a run that
    finished well. Either is rare, but a role that finished well must exit 0, every time."""
    if argv is not None or len(sys.argv) < 2 or sys.argv[1] not in ROLES:
        return _main(argv)
    try:
        _main(argv)
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
        if not isinstance(e.code, (int, type(None))):
            say(str(e.code))
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:  # a closed pipe: nothing more can be said
            pass
    os._exit(code)


def _main(argv: list[str] | None) -> None:
    interrupts.count_ctrl_c()  # a KeyboardInterrupt no Ctrl-C raised is a python game's
    cmd = typer.main.get_command(app)
    try:
        rc = cmd.main(args=argv, prog_name="qnash", standalone_mode=False)
    except QnashError as e:  # one raised outside a command's own handling (a config's, ...)
        fail(f"qnash: {one_line(e)}", e.exit_code)
    except (typer.Abort, KeyboardInterrupt):
        fail("qnash: interrupted", INTERRUPTED)
    except typer.TyperException as e:  # click's usage errors, vendored by typer
        ctx = getattr(e, "ctx", None)
        if type(e).__name__ == "NoArgsIsHelpError" and ctx is not None:
            print(ctx.get_help())
            sys.exit(0)
        where = ctx.command_path if ctx is not None else "qnash"
        msg = " ".join(e.format_message().split())
        fail(f"{where}: error: {msg} (see {where} --help)", getattr(e, "exit_code", 2))
    sys.exit(rc if isinstance(rc, int) else 0)


# Commands on recorded traces (info, cat, replay, report, recover, monitor) live in their own
# module; registered last, so that --help lists them after the run commands.
for _command in cli_trace.COMMANDS:
    app.command()(_command)


class _Command(typer.core.TyperCommand):
    """typer's command with its usage line as click, argparse and man pages write it:
    `qnash simulate [OPTIONS] CONFIG`, not typer 0.29's `{CONFIG}` for a required one."""

    def collect_usage_pieces(self, ctx: Any) -> list[str]:  # typer's private click's Context
        return [re.sub(r"^\{(.+)\}((?:\.\.\.)?)$", r"\1\2", piece)
                for piece in super().collect_usage_pieces(ctx)]


for _info in app.registered_commands:
    if _info.cls in (None, typer.core.TyperCommand):
        _info.cls = _Command
