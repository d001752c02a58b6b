"""CLI commands that work on recorded MCAP traces. qnash.cli registers them (COMMANDS) on
its app; this module imports qnash.cli_common, never qnash.cli.

info, cat (every message, one line each), replay (--verify, or republish on Zenoh), report,
export (for Foxglove), recover, and monitor (a live view of a running or replayed run). A bad
file or flag is one line and exit code 2.
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn, Optional, TypeVar

import typer

from . import output
from .cli_common import (
    ConnectOpt,
    JsonOpt,
    RunOpt,
    WaitRouterOpt,
    ZenohOpt,
    bus_errors,
    check_out,
    fail,
)
from .interrupts import interrupt
from .outfile import OutFileError
from .stderr import say

if TYPE_CHECKING:
    from qnash.traces.trace import Trace

T = TypeVar("T")

McapArg = Annotated[Path, typer.Argument(
    metavar="FILE", help="A recording (by `qnash up`, `qnash coordinator` or `qnash simulate --out`).",
    exists=True, dir_okay=False, show_default=False)]


# Bars, of bytes of FILE, from where a command takes a second or so (they read ~7 MB/s,
# ~2 MB/s and ~2 MB/s here: info of a killed writer's file, recover and report)
INFO_BAR, RECOVER_BAR, REPORT_BAR = 5 * 10**6, 2 * 10**6, 2 * 10**6


def _wait(wait: float | None) -> float:
    return 5.0 if wait is None else wait


def _find_run(cmd: str, run: str, connect: list[str] | None, zenoh_config: Path | None,
              fn: Callable[[list[str] | None], T], patient: bool = False) -> T:
    """fn(connect): with no --connect or --zenoh-config, at the router of this machine's
    `qnash up` of that run (its run file), else the default endpoint; a run not found is one
    line with a hint. patient: a run not there yet is waited for (one line says so, Ctrl-C
    stops), its run file looked for again at each try: a monitor started before the run."""
    from qnash import runfile
    from qnash.bus import DEFAULT_ENDPOINT
    from qnash.transport import BusError

    if patient:
        told = False
        while True:
            try:
                found = None if connect or zenoh_config else runfile.find(run)
            except runfile.SeveralRuns as e:
                fail(f"qnash {cmd}: {e}")
            where = connect or ([found] if found else [DEFAULT_ENDPOINT])
            try:
                return fn(None if zenoh_config and not connect else where)
            except BusError as e:
                if type(e) is not BusError:  # refused (credentials): waiting will not help
                    raise
                if not told:
                    say(f"qnash {cmd}: waiting for run {run!r} (nothing at {where[0]} yet: "
                        "`qnash up CONFIG` starts one); Ctrl-C stops")
                    told = True

    if connect or zenoh_config:
        def hinted() -> T:
            try:
                return fn(connect)
            except BusError as e:  # nobody there (not Refused: credentials)
                if type(e) is BusError and cmd == "replay" and connect:
                    raise BusError(f"{e}; replay publishes through a router: `qnash router "
                                   f"--listen {connect[0]}` starts one there") from None
                raise
        return bus_errors(hinted)
    try:
        found = runfile.find(run)
    except runfile.SeveralRuns as e:
        fail(f"qnash {cmd}: {e}")
    try:
        return fn([found or DEFAULT_ENDPOINT])
    except BusError:
        # replay needs a router to publish on, not a run; the monitor watches a run
        start = ("start a router with `qnash router` (players and a monitor connect to it)"
                 if cmd == "replay" else "start one with `qnash up CONFIG`")
        fail(f"qnash {cmd}: no run {run!r} found on this machine (no `qnash up` of it, and no "
             f"router at {DEFAULT_ENDPOINT}); {start}, or give --connect ENDPOINT", 1)


def _trace(cmd: str, path: Path, progress: Callable[[int], None] | None = None) -> Trace:
    from qnash.traces.records import TraceError
    from qnash.traces.trace import Trace

    try:
        return Trace(path, progress)
    except TraceError as e:
        fail(f"qnash {cmd}: {e}")
    except MemoryError:
        _too_large(cmd, path)


def _too_large(cmd: str, path: Path | None) -> NoReturn:
    fail(f"qnash {cmd}: " + (f"{path}: " if path is not None else "") + "asks for more memory "
         "than this machine has (a damaged or altered recording, or one too large to read here)")


def _or_fail(cmd: str, fn: Callable[[], T], file: Path | None = None) -> T:
    """A recording that lacks what the command needs is bad input: one line, exit 2."""
    from qnash.errors import ConfigError, Diverged
    from qnash.traces.records import TraceError

    try:
        return fn()
    except TraceError as e:
        fail(f"qnash {cmd}: {e}")
    except (ConfigError, Diverged) as e:  # e.g. a round count beyond what any config may ask
        fail(f"qnash {cmd}: {file}: {e}")
    except MemoryError:
        _too_large(cmd, file)


def info(file: McapArg, json: JsonOpt = False) -> None:
    """What a recording holds: config, rounds, DoS share, players, channels and message
    counts, the final error and the duration."""
    from mcap.writer import MCAP0_MAGIC as MAGIC

    from qnash.progress import MB, Progress
    from qnash.traces.info import info as read
    from qnash.traces.records import magic

    # a finished file indexes itself (no bar); a killed writer's is scanned, then read
    torn = _or_fail("info", lambda: magic(file) != MAGIC, file)
    size = file.stat().st_size
    with Progress("info: scanning", size if torn else 0, min_total=INFO_BAR, unit="MB",
                  scale=MB) as bar:
        trace = _trace("info", file, bar.update)
        bar.phase("info: reading", size, "MB", MB)
        d = _or_fail("info", lambda: read(trace, bar.update), file)
    if json:
        return output.emit_json(d)
    c, dec = d["config"], d["decisions"]
    state = ("cut short: no summary" if not d["finished"] else
             f"incomplete: {d['lacking']}" if d["lacking"] else "complete")
    if not d["complete"]:
        state += ", no footer (run `qnash recover`)"
    output.emit_table(f"{file} ({state})", [
        ("run, mode", f"{d['run']}, {d['mode']}"),
        ("players", f"{c['players']} ({c['game']} game, {c['graph']} graph)"),
        ("algorithm", f"h = {c['h']}, delta = {c['delta']}, gamma1 = {c['gamma1']}, "
                      f"theta0 = {c['theta0']}, R = {c['R']} ({c['quantizer']})"),
        ("DoS", f"{c['dos']}" + (f", seed {c['seed']}" if c["seed"] is not None else "")),
        ("rounds recorded", f"{d['recorded_rounds']} of {d['rounds']} (Delta = {c['Delta']} s)"),
        ("decisions", f"{dec['delivered']} delivered, {dec['jammed']} jammed, "
                      f"{dec['incomplete']} late"),
        ("DoS share", "-" if d["dos_share"] is None else f"{d['dos_share']:.1%} "
                      f"(schedule: {d['schedule_dos_share']:.1%})"),
        ("||x - x*||", d["error_final"] if d["error_final"] is not None else "-"),
        ("theta_final", d["theta_final"] if d["theta_final"] is not None else "-"),
        ("duration (s)", d["duration_s"]),
        ("messages", d["messages"]),
        ("file", _file_line(d)),
        ("made by", {"export": "qnash export (a Foxglove view of a recording)",
                     "simulate": "qnash simulate --out (one process, in-memory medium)",
                     "emulation": "an emulation (players, jammer, coordinator over Zenoh)",
                     None: "- (no summary: the writer did not finish)"}[d["made_by"]]),
        ("start, end", _times(d["start_ns"], d["end_ns"])),
    ])
    width = max(len(ch["topic"]) for ch in d["channels"]) if d["channels"] else 0
    print(f"  channels ({len(d['channels'])})")
    for ch in d["channels"]:
        print(f"    {ch['topic']:<{width}}  {ch['encoding']:<7}  {ch['messages']}")


def _file_line(d: dict[str, Any]) -> str:
    """`34.9 MB, 218 chunks (zstd)`: what `mcap info` shows of a file's make-up."""
    chunks = "" if d["chunks"] is None else f", {d['chunks']} chunks"
    return f"{d['bytes'] / 1e6:.1f} MB{chunks} ({', '.join(d['compression']) or 'no chunks'})"


def _times(start_ns: int | None, end_ns: int | None) -> str:
    """The first and last message's log times, as UTC (a lockstep export's are k Delta from
    the epoch: 1970-01-01)."""
    import datetime

    if start_ns is None or end_ns is None:
        return "-"
    utc = datetime.timezone.utc
    a, b = (datetime.datetime.fromtimestamp(t / 1e9, utc) for t in (start_ns, end_ns))
    return f"{a.isoformat(timespec='milliseconds')}, {b.isoformat(timespec='milliseconds')}"


def cat(
    file: McapArg,
    topic: Annotated[Optional[list[str]], typer.Option(
        "--topic", help="Only the topics this Zenoh key expression matches: * is one chunk "
        "between slashes, ** any number of them; a topic as it is matches itself "
        "(repeatable: the topics any of them matches). One that matches no topic is an "
        "error naming the topics there are.", show_default=False,
        metavar="KEYEXPR")] = None,
    json: Annotated[bool, typer.Option(
        "--json", help='One JSON object a line instead: {"log_time_ns", "topic", '
        '"sequence", "data"}, bytes inside a message as hex, an infinite or NaN float as '
        'null; stdout holds only those lines.')] = False,
) -> None:
    """Every message of FILE in the order recorded, one line each, decoded (like `mcap cat`
    and `ros2 topic echo`): the seconds since the first message, the topic, and the message
    (msgpack or JSON) as one line of JSON text. Bytes inside a message show as "<N bytes>";
    a message that does not decode shows as !undecoded (why) and its bytes in hex.

    A file cut short (no footer: its writer was killed) prints what it holds, and one line
    on stderr says so (exit 0); a damaged part is skipped and reading goes on after it, and
    one line says what was skipped (exit code 1).

    Examples, every player's state; what each player received, as JSON:

    \b
      qnash cat run.mcap --topic 'qnash/*/coordinator/state/*'
      qnash cat run.mcap --topic '**/rx' --json | jq -c .data"""
    from qnash.traces.cat import CatError, note
    from qnash.traces.cat import cat as show

    trace = _trace("cat", file)
    out = sys.stdout
    try:
        done = _or_fail("cat", lambda: show(trace, out.write, topic, json), file)
        out.flush()
    except CatError as e:
        fail(f"qnash cat: {e}")
    except BrokenPipeError:  # `qnash cat F | head`: the reader has what it wanted
        os.dup2(os.open(os.devnull, os.O_WRONLY), out.fileno())  # (the exit's flush: quiet)
        sys.exit(0)
    trailer = note(trace, done)
    if trailer is not None:
        say(f"qnash cat: {trailer}")
    if done.damage:
        sys.exit(1)


def replay(
    file: McapArg,
    verify: Annotated[bool, typer.Option(
        "--verify", help="Do not publish: re-run the recorded config through the Player state "
        "machine, fed with the recorded delivery decisions, and check every tx, rx and state "
        "message bit for bit. Exit 0 when identical, 1 naming the first differing round, "
        "player and field (or a missing or altered config or schedule).")] = False,
    rate: Annotated[Optional[float], typer.Option(
        "--rate", help="Speed factor: 10 plays a 2 s recording in 0.2 s.  [default: 1]",
        show_default=False)] = None,
    loop: Annotated[bool, typer.Option("--loop", help="Play again from the start, until "
                                       "Ctrl-C.")] = False,
    start_offset: Annotated[Optional[float], typer.Option(
        "--start-offset", help="Skip the first S seconds of the recording.", show_default=False,
        metavar="S")] = None,
    topics: Annotated[Optional[list[str]], typer.Option(
        "--topics", help="Only messages whose key matches this Zenoh key expression, e.g. "
        "'qnash/*/coordinator/**' (repeatable).", show_default=False, metavar="PATTERN")] = None,
    connect: ConnectOpt = None, zenoh_config: ZenohOpt = None, wait: WaitRouterOpt = None,
    json: JsonOpt = False,
) -> None:
    """Republish FILE on Zenoh with its original timing scaled by --rate (like `ros2 bag
    play`), serving its config as the coordinator did, so `qnash monitor` or any Zenoh
    client sees the run again; or, with --verify, check it bit for bit."""
    trace = _trace("replay", file)
    if verify:
        given = [f for f, v in (("--rate", rate), ("--loop", loop),
                                ("--start-offset", start_offset), ("--topics", topics),
                                ("--connect", connect), ("--zenoh-config", zenoh_config),
                                ("--wait", wait)) if v is not None and v is not False]
        if given:
            fail(f"qnash replay: --verify publishes nothing; drop {', '.join(given)}")
        return _verify(trace, file, json)
    rate = 1.0 if rate is None else rate
    if not rate > 0:
        fail(f"qnash replay: --rate must be > 0, got {rate:g}")
    if start_offset is not None and start_offset < 0:
        fail(f"qnash replay: --start-offset must be >= 0, got {start_offset:g}")
    from qnash.bus import open_session
    from qnash.traces.replay import live_here, patterns, serve_config
    from qnash.traces.replay import replay as play

    try:
        keys = patterns(trace, topics)
    except ValueError as e:
        fail(f"qnash replay: {e}")
    signal.signal(signal.SIGTERM, interrupt)  # a loop ends cleanly on SIGTERM, as on Ctrl-C

    def run(connect: list[str] | None) -> dict[str, Any]:
        with open_session(connect=connect, user_config=zenoh_config, wait_s=_wait(wait)) as session:
            if live_here(session, trace.run):
                where = ", ".join(connect) if connect else "this router"
                fail(f"qnash replay: run {trace.run!r} is live at {where} (its processes are "
                     "there): a replay would mix its messages with theirs; replay on a router "
                     "of its own (qnash router --listen EP, then --connect EP)", 1)
            served = serve_config(session, trace)
            say(f"qnash replay: {file} at rate {rate:g}" + (", looping" if loop else ""))
            try:
                return play(trace, session, rate, loop, start_offset or 0.0, keys)
            finally:
                if served is not None:
                    served.undeclare()  # type: ignore[no-untyped-call]  # zenoh stub
    res = _find_run("replay", trace.run, connect, zenoh_config,
                    lambda c: _or_fail("replay", lambda: run(c)))
    if res["behind_s"] > max(1.0, 0.1 * res["span_s"]):
        # the timing was not kept: say by how much, and the rate this machine can keep
        pace = res["rate"] * res["span_s"] / max(res["span_s"] + res["behind_s"], 1e-9)
        say(f"qnash replay: fell {res['behind_s']:.3g} s behind the recording's timing at "
            f"--rate {res['rate']:g} (publishing {res['messages'] / res['wall_s'] / 1e3:.3g} k "
            f"messages/s here); about --rate {pace:.2g} keeps it")
    if json:
        return output.emit_json(res)
    print(f"replayed {res['messages']} messages in {res['wall_s']:.3g} s "
          f"({res['passes']} pass{'es' if res['passes'] != 1 else ''})")


def _verify(trace: Trace, file: Path, json: bool) -> None:
    from qnash.errors import ConfigError
    from qnash.progress import Progress
    from qnash.traces.records import TraceError
    from qnash.traces.verify import NotVerified, verify

    try:
        rounds = trace.rounds
    except TraceError:
        rounds = 0  # verify says what is wrong with it
    try:
        with Progress("verify", rounds) as bar:  # the rounds re-run so far
            res = verify(trace, bar.update)
    except (NotVerified, TraceError, ConfigError) as e:
        if json:
            output.emit_json({"verified": False, "reason": str(e), "round": getattr(e, "k", None),
                              "player": getattr(e, "player", None),
                              "field": getattr(e, "field", None)})
        fail(f"qnash replay: {file}: not verified: {e}", 1)
    except MemoryError:
        _too_large("replay", file)
    if json:
        return output.emit_json({"verified": True, **res})
    m = res["messages"]
    cut = "" if res["complete"] else (f" of {res['of']}: the run was cut short (no summary); "
                                      "these are the rounds it holds")
    if not res["complete"] and res["decided"] > res["rounds"]:  # one count, or both explained
        late = res["decided"] - res["rounds"]
        cut += (f" whole, of the {res['decided']} whose decision it holds (info's rounds "
                f"recorded): from round {res['rounds']} on, {late} lack messages that never "
                "reached the recorder")
    print(f"verified {res['rounds']} rounds{cut} ({m['tx']} tx, {m['rx']} rx, {m['state']} "
          "state messages bit for bit)")


def report(
    file: McapArg,
    out: Annotated[Path, typer.Option("--out", "-o", help="Directory for the figures and "
                                      "report.md (created).", show_default=False)],
    format: Annotated[str, typer.Option(
        "--format", help="The figures' file format: png, pdf or svg (vector, for a paper).",
        metavar="png|pdf|svg")] = "png",
    dpi: Annotated[int, typer.Option("--dpi", help="Resolution of PNGs (8 x 6 in: 100 gives "
                                     "800 x 600 pixels); for PDF and SVG, of what is "
                                     "rasterized.", min=10, max=1200)] = 100,
    no_title: Annotated[bool, typer.Option("--no-title", help="No titles on the figures (a "
                                           "paper's captions replace them).")] = False,
    size: Annotated[Optional[str], typer.Option(
        "--size", help="For a paper: column (3.5 x 2.6 in), page (7 x 4.2 in) or WxH in "
        "inches, with 8 pt type and thinner curves (default 8 x 6 in at 10 pt).",
        metavar="column|page|WxH", show_default=False)] = None,
    force: Annotated[bool, typer.Option("--force", help="Write over a report that DIR holds "
                                        "already.")] = False,
    json: JsonOpt = False,
) -> None:
    """Figures like the paper's for FILE, and report.md with its summary table.

    fig1: x_i(k) with x* and the DoS intervals as grey bands, and theta(k) on a log axis.
    fig3: the integers Q that travelled for x and for y, held over each delivered round (one
    row per player, up to 8 players; else their range over the players). fig4: ||x(k) - x*||
    quantized versus unquantized (the same config and deliveries re-run with exact values),
    its data in fig4.csv."""
    from mcap.writer import MCAP0_MAGIC as MAGIC

    from qnash.progress import MB, Progress
    from qnash.traces.records import magic
    from qnash.traces.report import FORMATS, Style, report_files, size_of
    from qnash.traces.report import report as write

    if format not in FORMATS:
        fail(f"qnash report: --format {format!r}: one of {', '.join(FORMATS)}")
    if out.exists() and not out.is_dir():
        fail(f"qnash report: --out {out}: exists and is not a directory")
    # an earlier report is not written over unless asked, like every other --out
    existing = [f for f in report_files(format) if (out / f).exists()]
    if existing and not force:
        fail(f"qnash report: --out {out} holds a report already ({existing[0]}): give --force to "
             "write over it, or another folder")
    created = not out.exists()
    try:
        inches = None if size is None else size_of(size)
    except ValueError as e:
        fail(f"qnash report: {e}")
    style = Style(format, dpi, not no_title, inches)
    # part by part: a killed writer's file scanned, the file read (MB), its messages
    # decoded, the unquantized run (rounds), the figures drawn
    torn = _or_fail("report", lambda: magic(file) != MAGIC, file)
    with Progress("report: scanning" if torn else "report: reading", file.stat().st_size,
                  min_total=REPORT_BAR, unit="MB", scale=MB) as bar:
        trace = _trace("report", file, bar.update)
        try:
            res = _or_fail("report", lambda: write(trace, out, style, bar), file)
        except OSError as e:
            fail(f"qnash report: --out {out}: {e.strerror}")
    if created:  # once it holds the report, before the list of what it holds
        say(f"qnash report: created the folder {out}")
    if json:
        output.emit_json(res)
    else:
        print(f"report of {file}: {res['rounds']} rounds, ||x - x*|| = "
              f"{res['error_final']:.6g} (unquantized {res['error_final_unquantized']:.6g})")
        for name, p in res["files"].items():
            print(f"  {name:<8}  {p}")
        if res["stops"]:
            print(f"  warning: {res['stops']}")


def export(
    file: McapArg,
    foxglove: Annotated[Path, typer.Option(
        "--foxglove", help="The MCAP to write: every channel as json (with a JSON Schema), log "
        "time k*Delta for lockstep recordings (real-time ones keep their wall clock), plus a "
        "dos channel (0/1 per round) and a convergence channel (x(k), x*, ||x(k) - x*||, "
        "theta(k)). Open it in Foxglove with configs/foxglove-layout.json.",
        show_default=False, metavar="OUT.mcap")],
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing OUT.mcap.")] = False,
    json: JsonOpt = False,
) -> None:
    """A view of FILE that Foxglove (and any MCAP tool) can show: the same run, every channel
    json; FILE itself is not changed (its msgpack channels are what `replay --verify` checks)."""
    out = foxglove
    check_out("export", out, file, force, "--foxglove", "FILE", "the export", "foxglove.mcap")
    from qnash.progress import Progress
    from qnash.traces.export import export as write

    trace = _trace("export", file)
    rounds = _or_fail("export", lambda: trace.rounds, file)
    with Progress("export", rounds, min_total=5000) as bar:  # ~20 k messages a second
        try:
            res = _or_fail("export", lambda: write(trace, out, bar.update, force), file)
        except OutFileError as e:  # another export of OUT runs, or finished meanwhile
            fail(f"qnash export: --foxglove {e}")
        except OSError as e:  # export.whole_file left no OUT.part, and any OUT as it was
            fail(f"qnash export: --foxglove {out}: {e.strerror or e}")
    if json:
        return output.emit_json(res)
    print(f"exported {res['messages']} messages on {res['channels']} json channels -> {out} "
          f"(log time: {res['log_time']})")


def recover(
    file: McapArg,
    o: Annotated[Path, typer.Option("-o", "--out", help="The valid MCAP to write.",
                                    show_default=False, metavar="OUT.mcap")],
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing OUT.mcap.")] = False,
    json: JsonOpt = False,
) -> None:
    """Rewrite FILE, whose writer was killed (no footer), into a valid MCAP holding every
    chunk it flushed: all rounds up to the last flush. A damaged chunk (a flipped byte, a
    bad length) is skipped and the rest kept; what was skipped and how many messages that
    cost is one line, and the exit code is then 1."""
    from qnash.progress import MB, Progress
    from qnash.traces.recover import recover as rewrite

    if o.resolve() != file.resolve():  # (that one is recover's own to say)
        check_out("recover", o, file, force, "-o", "FILE", "the recovered copy",
                  "recovered.mcap")
    with Progress("recover", file.stat().st_size, min_total=RECOVER_BAR, unit="MB",
                  scale=MB) as bar:  # the bytes of FILE copied so far
        try:
            res = rewrite(file, o, force, bar.update)
        except OutFileError as e:  # another recover of OUT runs, or finished meanwhile
            fail(f"qnash recover: -o {e}")
        except ValueError as e:  # TraceError included
            fail(f"qnash recover: {e}")
        except OSError as e:
            fail(f"qnash recover: -o {o}: {e.strerror}")
        except MemoryError:
            _too_large("recover", file)
    if json:
        output.emit_json(res)
    else:
        last = res["last_round"]
        # complete: it had its footer; whole: and nothing in it had to be skipped or rebuilt
        whole = (res["complete"] and not res["skipped"] and not res["summary_damaged"]
                 and res["lost"] is None and res["note"] is None)
        print(f"recovered {res['messages']} messages on {res['channels']} channels"
              + (f", rounds 0..{last}" if last is not None else "")
              + (" (the source was already complete)" if whole else "") + f" -> {o}")
    if res["lost"]:  # damaged parts skipped: what is in OUT is all there is
        fail(f"qnash recover: {res['lost']}", 1)
    if res["note"]:
        say(f"qnash recover: {res['note']}")


def monitor(
    connect: ConnectOpt = None, run: RunOpt = "default", zenoh_config: ZenohOpt = None,
    wait: WaitRouterOpt = None,
    once: Annotated[bool, typer.Option("--once", help="Watch for --for seconds, print one "
                                       "snapshot and exit (no live view).")] = False,
    json: JsonOpt = False,
    for_s: Annotated[float, typer.Option("--for", help="With --once/--json: seconds to watch "
                                         "after the first message.", min=0, metavar="S")] = 1.0,
    timeout: Annotated[float, typer.Option("--timeout", help="With --once/--json: seconds to "
                                           "wait for the run's first message.", min=0,
                                           metavar="S")] = 30.0,
    foxglove: Annotated[bool, typer.Option(
        "--foxglove", help="Serve the run to Foxglove over its WebSocket protocol (on "
        "127.0.0.1, until Ctrl-C) instead of the terminal view: each player's state, its tx "
        "integers, the DoS decision per round and ||x - x*||, on the channels of `qnash export "
        "--foxglove` (configs/foxglove-layout.json shows them); time stamps t = k*Delta in "
        "lockstep, the wall clock in real time.")] = False,
    port: Annotated[int, typer.Option("--port", help="With --foxglove: the WebSocket port "
                                      "(0: any free one).", min=0, max=65535)] = 8765,
) -> None:
    """A live view of a running (or replayed) emulation: round, DoS state, ||x - x*||, theta,
    rounds/s and each player's saturations. --json prints one snapshot (implies --once);
    --foxglove serves the run to Foxglove instead."""
    from qnash import runfile
    from qnash.bus import open_session
    from qnash.traces.monitor import Moved, View, Watch, table

    signal.signal(signal.SIGTERM, interrupt)
    if foxglove:
        if once or json:
            fail("qnash monitor: --foxglove serves until Ctrl-C; drop "
                 + " and ".join(f for f, v in (("--once", once), ("--json", json)) if v))
        return _serve_foxglove(connect, run, zenoh_config, wait, port)

    # the live view, with no --wait, waits for the run as `ros2 topic echo` does; a snapshot
    # (--once, --json: scripts) gives up after --wait (default 5 s)
    patient = wait is None and not (once or json)

    def watch(where: list[str] | None) -> dict[str, Any] | None:
        while True:
            at = where[0] if where else None

            def moved(at: str | None = at) -> str | None:
                """With no --connect or --zenoh-config: the run's router, if its run file
                (written by `up` after we looked, at a port of its own) names another."""
                try:
                    found = runfile.find(run)
                except runfile.SeveralRuns:
                    return None  # two of this name: which one is the user's to say
                return found if found not in (None, at) else None

            try:
                with open_session(connect=where, user_config=zenoh_config,
                                  wait_s=2.0 if patient else _wait(wait)) as s:
                    with Watch(s, View(run, at), None if connect or zenoh_config else moved) as w:
                        got: dict[str, Any] | None = (w.once(for_s, timeout) if once or json
                                                      else w.live())
                        return got
            except Moved as m:
                say(f"qnash monitor: run {run!r} is at {m.endpoint} (its run file): watching "
                    "there")
                where = [m.endpoint]
    snap = _find_run("monitor", run, connect, zenoh_config, watch, patient)
    if snap is None:
        fail(f"qnash monitor: nothing from run {run!r} within {timeout:g} s", 1)
    if json:
        return output.emit_json(snap)
    if once:
        from rich.console import Console

        Console().print(table(snap))


def _serve_foxglove(connect: list[str] | None, run: str, zenoh_config: Path | None,
                    wait: float | None, port: int) -> None:
    from qnash.bus import open_session
    from qnash.traces.foxglove import Live, ServeError
    from qnash.traces.monitor import View

    def tell(line: str) -> None:
        say(f"qnash monitor: {line}")

    def serve(connect: list[str] | None) -> None:
        with open_session(connect=connect, user_config=zenoh_config, wait_s=_wait(wait)) as s:
            try:
                live = Live(s, View(run), port, tell)
            except ServeError as e:
                fail(f"qnash monitor: {e}")
            with live:  # until Ctrl-C: Live.serve never returns
                live.serve(lambda: tell(
                    f"serving run {run!r} to Foxglove at ws://127.0.0.1:{live.port} (in "
                    "Foxglove: Open connection, Foxglove WebSocket); Ctrl-C stops"))
    _find_run("monitor", run, connect, zenoh_config, serve)


COMMANDS = (info, cat, replay, report, export, recover, monitor)  # in this order in `qnash --help`
