"""`qnash monitor`: a live view of a running or replayed run, from the bus alone.

It listens to the medium's round decisions and the players' states, asks the run's config
(served by the coordinator, or by `qnash replay`) for x*, and shows: the round, whether it
was jammed, ||x - x*||, theta, rounds/s and each player's saturations.

||x - x*|| is of the latest round every player has reported (players report in batches and
out of step: each one's last KEEP rounds are kept). The run is finished when the coordinator
leaves, or when its last round is decided and every player's state of it has come; when
nothing has come for QUIET seconds the table says so (the run ended, or its router went
away), and the live view goes on waiting (a paused run may go on). Until the first message
the table names the endpoint it watches, and Watch looks (moved) for the run elsewhere.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any, Self, cast

import zenoh
from rich.table import Table

from qnash import wire
from qnash.config import Config, parse
from qnash.coordinator import summary as run_summary
from qnash.errors import ConfigError

# each player's x of its last KEEP rounds: players report in batches of up to wire.BATCH
# rounds and not in step (one may be ~1000 rounds ahead of another), and ||x - x*|| needs
# every player's x of one round
KEEP = 4096
# seconds with no message, after some came, before the view says the run has gone quiet
QUIET = 5.0


class Moved(Exception):
    """The run's router is elsewhere: its run file came while the view waited at another."""

    def __init__(self, endpoint: str) -> None:
        super().__init__(endpoint)
        self.endpoint = endpoint


class View:
    """What the monitor knows of a run. Bus callbacks write it, the display reads it.
    where: the endpoint it watches, when known (named while it waits)."""

    def __init__(self, run: str, where: str | None = None) -> None:
        self.run, self.where = run, where
        self._lock = threading.Lock()
        self.cfg: Config | None = None
        self.rounds: int | None = None
        self.mode: str | None = None
        self.k = -1  # the last round the medium decided
        self.decision: int | None = None
        self.seen = {name: 0 for name in wire.DECISIONS.values()}  # since the monitor joined
        self.states: dict[int, wire.State] = {}  # latest per player
        self._x: dict[int, dict[int, float]] = {}  # player -> {k: x}, its last KEEP rounds
        self._latest: dict[int, int] = {}  # player -> the latest round it reported
        self._pace: deque[tuple[float, int]] = deque()  # (time, k) over the last few seconds
        self.present: set[str] = set()
        self.coordinator_left = False
        self.first_t: float | None = None
        self.last_t: float | None = None  # when the last message came

    # -- fed by the bus
    def on_round(self, data: bytes) -> None:
        # a lockstep bundle of count > 1 closes the jammed rounds k .. k+count-1 at once
        k, code, count = wire.round_span(data)
        now = time.monotonic()
        with self._lock:
            self.first_t, self.last_t = self.first_t or now, now
            self.seen[wire.DECISIONS[code]] += count
            if k < self.k:  # the run started again (a looped replay)
                self._pace.clear()
                self._x.clear()
                self._latest.clear()
            # the medium decides rounds in order
            self.k, self.decision = k + count - 1, code
            self._pace.append((now, self.k))
            while self._pace and now - self._pace[0][0] > 3.0:
                self._pace.popleft()

    def on_state(self, data: bytes) -> None:
        for st in wire.decode_states(data):  # a player's batch, or one state (a replay)
            with self._lock:
                self.last_t = time.monotonic()
                self.first_t = self.first_t or self.last_t
                i, k = st["id"], st["k"]
                self.states[i] = st
                xs = self._x.setdefault(i, {})
                if k < self._latest.get(i, k) - KEEP:  # the run started again (a replay)
                    xs.clear()
                    del self._latest[i]
                xs[k] = st["x"]
                while len(xs) > KEEP:  # a player's rounds come in order: the oldest first
                    del xs[next(iter(xs))]
                self._latest[i] = max(self._latest.get(i, k), k)

    def on_alive(self, sample: zenoh.Sample) -> None:
        role = str(sample.key_expr).split("/alive/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.present.add(role)
            else:
                self.present.discard(role)
                self.coordinator_left |= role == "coordinator"

    def on_config(self, toml: str, rounds: int, mode: str,
                  game: dict[str, str] | None = None) -> None:
        cfg = parse(toml, "the run's config", base=None if game is None else game["base"],
                    elsewhere=True)
        with self._lock:
            self.cfg, self.rounds, self.mode = cfg, rounds, mode

    # -- read by the display
    def _whole(self, n: int) -> int | None:
        """The latest round of which every player's x is here (under the lock): at most the
        earliest of the players' latest rounds."""
        if not n or any(i not in self._latest for i in range(1, n + 1)):
            return None
        top = min(self._latest[i] for i in range(1, n + 1))
        xs = [self._x[i] for i in range(1, n + 1)]
        if all(top in by for by in xs):
            return top
        fewest = min(xs, key=len)
        for k in sorted((k for k in fewest if k <= top), reverse=True):
            if all(k in by for by in xs):
                return k
        return None

    def snapshot(self) -> dict[str, Any]:
        with self._lock:
            n = self.cfg.n if self.cfg else (max(self.states) if self.states else 0)
            error = x = None
            error_k = self._whole(n)
            if error_k is not None:
                x = [self._x[i][error_k] for i in range(1, n + 1)]
                if self.cfg is not None:
                    error = run_summary.error(x, self.cfg.game.x_star)
            pace = None
            if len(self._pace) >= 2 and self._pace[-1][0] > self._pace[0][0]:
                (t0, k0), (t1, k1) = self._pace[0], self._pace[-1]
                pace = (k1 - k0) / (t1 - t0)
            # the coordinator left, or the last round is decided and every player's state
            # of it came (a replay has no coordinator; after a live run its router may go
            # with `up` before any liveliness DELETE reaches us)
            last = None if self.rounds is None else self.rounds - 1
            finished = self.coordinator_left or (
                last is not None and bool(n) and self.k >= last
                and all(self._latest.get(i, -1) >= last for i in range(1, n + 1)))
            quiet = None if self.last_t is None else time.monotonic() - self.last_t
            if not finished and quiet is not None and quiet >= QUIET:
                pace = None  # not the pace of a run that has gone quiet
            return {
                "run": self.run, "endpoint": self.where, "mode": self.mode,
                "rounds": self.rounds,
                "round": self.k,
                # the cast: get(None), before the first decision, is None
                "dos": cast("dict[int | None, str]", wire.DECISIONS).get(self.decision),
                "seen": dict(self.seen),
                "error": error, "error_round": error_k, "x": x,
                "theta": self.states[min(self.states)]["theta"] if self.states else None,
                "rounds_per_s": pace,
                "saturations": [self.states[i]["saturations"] if i in self.states else None
                                for i in range(1, n + 1)],
                "players": sorted(self.states),
                "present": sorted(self.present),
                "finished": finished,
                # seconds since the last message (None before the first)
                "quiet_s": None if quiet is None else round(quiet, 1),
            }


def table(s: dict[str, Any]) -> Table:
    t = Table(title=f"qnash run {s['run']!r}" + (f" ({s['mode']})" if s["mode"] else ""),
              show_header=False, title_justify="left")
    t.add_column(style="bold")
    t.add_column()
    of = f" / {s['rounds']}" if s["rounds"] else ""
    # rounds 0 .. k are decided: k + 1 of them
    t.add_row("round", f"{s['round'] + 1}{of} decided (k = {s['round']})" if s["round"] >= 0
              else "waiting" + (f" (at {s['endpoint']})" if s["endpoint"] else ""))
    t.add_row("DoS", {"jammed": "[red]jammed[/]", "incomplete": "[yellow]late[/]",
                      "delivered": "[green]delivered[/]"}.get(s["dos"], "-"))
    seen = s["seen"]
    t.add_row("seen", f"{seen['delivered']} delivered, {seen['jammed']} jammed, "
                      f"{seen['incomplete']} late")
    t.add_row("||x - x*||", "-" if s["error"] is None else
              f"{s['error']:.6g} (after round {s['error_round']})")
    t.add_row("theta", "-" if s["theta"] is None else f"{s['theta']:.6g}")
    t.add_row("rounds/s", "-" if s["rounds_per_s"] is None else f"{s['rounds_per_s']:.1f}")
    t.add_row("saturations", ", ".join(f"{i + 1}: {'-' if v is None else v}"  # not heard yet
                                       for i, v in enumerate(s["saturations"])) or "-")
    t.add_row("on the bus", ", ".join(s["present"]) or "-")
    if s["finished"]:
        t.add_row("", "[bold]finished[/]")
    elif s["quiet_s"] is not None and s["quiet_s"] >= QUIET:
        t.add_row("", f"[yellow]quiet for {s['quiet_s']:.0f} s: the run ended, or its router "
                      "went away[/]")
    return t


class Watch:
    """The view's subscriptions on a session, and a thread asking for the run's config.
    moved(): where the run is if not where the view watches (its run file, looked at once a
    second until the first message): then once and live raise Moved."""

    def __init__(self, session: zenoh.Session, view: View,
                 moved: Callable[[], str | None] | None = None) -> None:
        self.view, self._stop = view, threading.Event()
        self._moved, self._looked = moved, 0.0
        run = view.run

        def guard(fn: Callable[[bytes], None]) -> Callable[[zenoh.Sample], None]:
            def cb(sample: zenoh.Sample) -> None:
                try:
                    fn(sample.payload.to_bytes())
                except wire.WireError:
                    pass  # a monitor shows what it can; the coordinator logs bad messages
            return cb

        # '**' also matches no chunk: keys qnash/RUN/round and qnash/RUN/coordinator/round alike
        self._subs = [
            session.declare_subscriber(wire.key(run, "**", "round"), guard(view.on_round)),
            session.declare_subscriber(wire.key(run, "**", "state", "*"), guard(view.on_state)),
            session.liveliness().declare_subscriber(wire.key(run, "alive", "**"), view.on_alive,
                                                    history=True)]
        self._asker = threading.Thread(target=self._ask_config, args=(session,), daemon=True)
        self._asker.start()

    def _ask_config(self, session: zenoh.Session) -> None:
        """Until someone (the coordinator, or a replay) serves it: x* and the round count."""
        key = wire.key(self.view.run, "config")
        while not self._stop.is_set() and self.view.cfg is None:
            for reply in session.get(key, timeout=1.0):
                if reply.ok is not None:
                    try:
                        self.view.on_config(*wire.decode_run(reply.ok.payload.to_bytes()))
                    except (wire.WireError, ConfigError):
                        pass
            self._stop.wait(0.5)

    def close(self) -> None:
        """Before the session closes: nothing may still be using it."""
        self._stop.set()
        self._asker.join(timeout=3)
        for s in self._subs:
            s.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh's stub

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _look(self) -> None:
        """Nothing yet: is the run elsewhere? (once a second)"""
        now = time.monotonic()
        if self._moved is None or self.view.first_t is not None or now - self._looked < 1.0:
            return
        self._looked = now
        if (ep := self._moved()) is not None:
            raise Moved(ep)

    def once(self, for_s: float, timeout: float) -> dict[str, Any] | None:
        """The snapshot after for_s seconds of messages; None if none came within timeout."""
        deadline = time.monotonic() + timeout
        while self.view.first_t is None:
            if time.monotonic() > deadline:
                return None
            self._look()
            time.sleep(0.05)
        time.sleep(for_s)
        settle = time.monotonic() + 2.0  # the config (for x*) may still be on its way
        while self.view.cfg is None and time.monotonic() < settle:
            time.sleep(0.05)
        return self.view.snapshot()

    def live(self) -> dict[str, Any]:
        """Redraw the table four times a second until the run finishes or Ctrl-C (not on
        silence alone: a paused run may go on; the table says how long it has been quiet)."""
        from rich.live import Live

        snap = self.view.snapshot()
        # Ctrl-C ends the view and goes on up: the command exits 130, every time, wherever
        # the interrupt lands (not 0 when it lands here)
        with Live(table(snap), refresh_per_second=4) as live:
            while not snap["finished"]:
                time.sleep(0.25)
                try:
                    self._look()
                except Moved:
                    live.transient = True  # the waiting table goes: the run's comes instead
                    raise
                snap = self.view.snapshot()
                live.update(table(snap))
        return snap
