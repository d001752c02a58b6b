"""`replay --verify`: re-run a recording through the Player state machine, bit for bit.

All N players are held in one Players object, as in the simulator, and fed with the
medium's recorded decision for each round. Every recorded tx, rx and state message must
equal, byte for byte, what the wire encoders make of the re-run; the first that does not is
named by round, player and field. Before that, the recording is checked against itself:
its config, its DoS schedule, the decisions and the summary must agree.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np
from numpy.typing import NDArray

from qnash import wire
from qnash.config import Config
from qnash.coordinator.summary import REPRODUCED, bits_per_round, describe_lost, first_below
from qnash.errors import QnashError
from qnash.jammer.delivery import decision, deliveries
from qnash.players.player import Players
from qnash.recording import CONFIG, DOS, REPAIR
from qnash.simulator.simulate import team_summary
from qnash.wire import BATCH, STRETCH

from .records import TraceError
from .trace import Msg, Trace

# How many rounds a message may trail its round in the file (lockstep grants 256 ahead).
LAG = 4096


class NotVerified(QnashError):
    """str() is one line; k, player and field locate the first difference when there is one."""

    def __init__(self, reason: str, k: int | None = None, player: int | None = None,
                 field: str | None = None):
        where = ", ".join(p for p in (f"round {k}" if k is not None else "",
                                      f"player {player}" if player is not None else "") if p)
        super().__init__(f"{where}: {reason}" if where else reason)
        self.k, self.player, self.field = k, player, field


@dataclass
class _Round:
    decision: int | None = None
    tx: dict[int, bytes] = field(default_factory=dict)
    rx: dict[int, bytes] = field(default_factory=dict)
    state: dict[int, bytes] = field(default_factory=dict)


def verify(trace: Trace, progress: Callable[[int], None] | None = None) -> dict[str, Any]:
    """{"rounds": verified, "of": the run's rounds, "complete": bool, "messages": {...}}.

    Raises NotVerified naming the first difference, or what is missing or altered. A config
    edited after the run shows as "config altered" when the summary is there to tell; in a
    killed run (no summary) it shows as its first differing message. progress(k): rounds
    re-run so far, every 2,000.
    """
    from .export import not_an_export

    try:
        not_an_export(trace)
    except TraceError as e:
        raise NotVerified(str(e)) from None
    cfg = _config(trace)
    try:
        return _replay(trace, cfg, progress)
    except TraceError as e:
        raise NotVerified(f"the recording is damaged: {e}") from None
    except NotVerified as e:
        lost = (trace.summary or {}).get("lost")
        if lost:  # the run said so itself: not an alteration
            try:
                said = describe_lost(lost)
            except (AttributeError, KeyError, TypeError):
                said = "its summary's `lost` is unreadable"
            err = NotVerified(f"{e} (the run reported its recording incomplete: {said})")
            err.k, err.player, err.field = e.k, e.player, e.field
            raise err from None
        if (e.k is not None and trace.summary is not None
                and not (trace.decisions() == -1).any()  # a missing decision: that is named
                and not _reproduces(trace, cfg)):
            if (why := _not_deterministic(cfg)) is not None:  # not the config: the game
                err = NotVerified(f"the game's output differs from the run's: {why} (first "
                                  f"difference: {e})")
                err.k, err.player, err.field = e.k, e.player, e.field
                raise err from None
            err = NotVerified(f"config altered: the recorded config and decisions do not "
                              f"reproduce the recorded summary (first difference: {e})")
            err.k, err.player, err.field = e.k, e.player, e.field
            raise err from None
        raise


def _ulps(recorded: object, derived: list[float], most: int = 64) -> bool:
    """Whether a recorded x* is the derived one to within a few units in the last place:
    x* is solved by the machine's LAPACK, whose kernels (chosen per CPU) round differently,
    so a recording made on another machine differs there, and in nothing else."""
    if not (isinstance(recorded, list) and len(recorded) == len(derived)
            and all(isinstance(v, float) for v in recorded)):
        return False
    a, b = np.array(recorded), np.array(derived)
    return bool((np.abs(a - b) <= most * np.spacing(np.maximum(np.abs(a), np.abs(b)))).all())


def _lapack_only(key: str, recorded: dict[str, Any], rerun: dict[str, Any]) -> bool:
    """x* and what is measured from it (error_final, ||x - x*||) may differ in their last
    bits between machines (_ulps); every message and state is still compared bit for bit."""
    xs = rerun["x_star"]
    if key == "x_star":
        return _ulps(recorded.get(key), xs)
    if key == "error_final" and _ulps(recorded.get("x_star"), xs):
        a, b = recorded.get(key), rerun[key]
        slack = 64 * len(xs) * float(np.spacing(max(abs(v) for v in xs)))
        return isinstance(a, float) and isinstance(b, float) and abs(a - b) <= slack
    return False


def _not_deterministic(cfg: Config) -> str | None:
    """Why a python game is no function of its arguments (its gradient gave two values at
    one point: it reads a clock, a random number, a global it changes), else None. A re-run
    that differs while the config and the game's digest match is that, not an alteration."""
    from qnash.players.game import PythonGame

    g = cfg.game
    if not isinstance(g, PythonGame):
        return None
    n = g.n
    rng = np.random.default_rng(0)
    Z = np.vstack([np.tile(g.x0, (n, 1)), np.tile(g.x_star, (n, 1)),
                   g.x_star + rng.uniform(-1, 1, (n, n))])
    ids = np.tile(np.arange(n), 3)
    try:
        first, again = g.gradients(ids, Z.copy()), g.gradients(ids, Z.copy())
    except QnashError as e:
        return f"its gradient failed when called again ({e})"
    if (d := np.flatnonzero(first.view(np.int64) != again.view(np.int64))).size:
        p = int(d[0])
        return (f"the gradient of player {int(ids[p]) + 1} ({g.source}) gave {first[p]!r} and "
                f"then {again[p]!r} at one z: a game must be a function of its arguments")
    return None


def _reproduces(trace: Trace, cfg: Config) -> bool:
    """Whether config + recorded decisions give the recorded outcome.

    The re-run depends on nothing else, so a corrupt message leaves this true, while a config
    that is not the one that ran makes it false.
    """
    from qnash.simulator.simulate import simulate

    res: dict[str, Any] = {**simulate(cfg, trace.rounds,
                                      jammed=trace.decisions() != wire.DELIVERED)}
    # the caller checked that there is a summary
    return all(cast("dict[str, Any]", trace.summary).get(key) == res[key]
               for key in REPRODUCED)


def _replay(trace: Trace, cfg: Config, progress: Callable[[int], None] | None = None
            ) -> dict[str, Any]:
    fast = _whole(trace, cfg, progress)
    return fast if fast is not None else _by_round(trace, cfg, progress)


def _whole(trace: Trace, cfg: Config, progress: Callable[[int], None] | None = None
           ) -> dict[str, Any] | None:
    """A finished lockstep recording, verified channel by channel: the lockstep recording
    is a function of the config alone (simulator/simrecord.py plays it), so each
    channel's recorded payloads must be that list of byte strings, and each message may
    trail the furthest round recorded before it by at most LAG rounds. None when it is not
    such a file or anything differs: _by_round then names the first difference (this is ~10x
    faster, and says nothing _by_round would not)."""
    from collections import defaultdict

    import numpy as np

    from qnash.simulator.simrecord import play

    s = trace.summary
    if (not trace.complete or s is None or s.get("lost") or trace.mode != wire.Mode.lockstep
            or REPAIR in trace.metadata or _state_delta(trace, cfg) != cfg.Delta):
        return None
    try:
        trace.check()
        got = trace.payloads(("tx", "rx", "state", "round"))
    except TraceError:
        return None
    want: dict[str, list[bytes]] = defaultdict(list)
    first: dict[str, list[tuple[int, int]]] = defaultdict(list)  # (k, how many) per emit

    def emit(topic: str, kind: str, k: int, datas: list[bytes]) -> None:
        want[topic] += datas
        first[topic].append((k, len(datas)))

    team, _, rows = play(cfg, trace.rounds, trace.run, emit, progress)
    if got.keys() != want.keys() or any(got[t][0] != want[t] for t in want):
        return None
    # each message's round (an emit's messages are rounds a, a+1, ...), in file order
    kind = {t: wire.topic_kind(t)[0] for t in want}
    seq = np.concatenate([np.asarray(got[t][1], dtype=np.int64) for t in want])
    k = np.concatenate([np.arange(a, a + c) for t in want for a, c in first[t]])
    k = k[np.argsort(seq, kind="stable")]
    if (k < np.maximum.accumulate(k) - LAG).any():
        return None
    _check_summary(trace, cfg, team, trace.rounds, rows)
    counts = {"tx": 0, "rx": 0, "state": 0, "round": 0}
    for t, v in want.items():
        counts[kind[t]] += len(v)
    return {"rounds": trace.rounds, "of": trace.rounds, "complete": True, "messages": counts}


def _by_round(trace: Trace, cfg: Config, progress: Callable[[int], None] | None = None
              ) -> dict[str, Any]:
    """The re-run round by round against the recording grouped by round: any recording
    (real time, killed, repaired), and the first difference named."""
    rounds, n = trace.rounds, cfg.n
    jammed = cfg.jammed(rounds)
    finished = trace.summary is not None
    team = Players(cfg.game, cfg.graph, cfg.algo, range(n))
    nbrs = [cfg.graph.neighbour_ids(i) for i in range(1, n + 1)]
    counts = {"tx": 0, "rx": 0, "state": 0, "round": 0}
    verified, rounds_in = 0, _rounds(trace, cfg)
    rows: list[tuple[int, NDArray[np.float64]]] = []
    Delta = _state_delta(trace, cfg)
    for k, r in rounds_in:
        if k >= rounds:
            raise NotVerified(f"recorded, but the run has {rounds} rounds", k)
        gaps: list[tuple[str, int | None]] = []
        q = team.encode(k)
        d = r.decision
        # A round that is not delivered may lack tx: in real time a player can miss the
        # deadline altogether; in lockstep a stretch of DoS is closed once its first round's
        # tx are in, so the later rounds' were never sent. Those that were must match.
        _compare(k, "tx", r.tx, {i: wire.tx(i, k, q[i - 1].tolist()) for i in range(1, n + 1)},
                 gaps if d not in (wire.INCOMPLETE, wire.JAMMED) else None)
        if d is None:
            gaps.insert(0, ("decision of the medium", None))  # named first: the rest follows
        else:
            if d != decision(bool(jammed[k]), d != wire.INCOMPLETE):
                raise NotVerified(
                    f"the medium's decision is {wire.DECISIONS[d]}, but the config's DoS schedule "
                    f"{'jams' if jammed[k] else 'does not jam'} k*Delta = {k * cfg.Delta:g} s "
                    "(schedule altered?)", k, field="round")
            delivered = d == wire.DELIVERED
            # the medium forwards to each player its neighbours' messages, or nothing (None)
            sent = deliveries(k, {i: q[i - 1].tolist() for i in range(1, n + 1)}
                              if delivered else None, nbrs)
            rx = dict(enumerate(sent, start=1))
            _compare(k, "rx", r.rx, rx, gaps)
            team.step(k, q if delivered else None)
            if delivered or k == 0:  # x moves only then: first_round_below's rows
                rows.append((k, team.x))
            _compare(k, "state", r.state, _states(team, k, Delta), gaps)
        if gaps:
            what, who = gaps[0]
            if finished:
                raise NotVerified(f"no {what} recorded", k, who)
            _tail(k, rounds_in)  # a killed run: the rounds it holds are what it has
            break
        for kind in ("tx", "rx", "state"):
            counts[kind] += len(getattr(r, kind))
        counts["round"] += 1
        verified = k + 1
        if progress is not None and verified % 2000 == 0:
            progress(verified)
    if finished:
        if verified < rounds:
            raise NotVerified(f"the recording ends after round {verified - 1}; the run had "
                              f"{rounds} rounds", verified)
        _check_summary(trace, cfg, team, rounds, rows)
    out: dict[str, Any] = {"rounds": verified, "of": rounds, "complete": finished,
                           "messages": counts}
    if not finished:  # info's "rounds recorded": the medium's decisions the file holds
        out["decided"] = sum(wire.tally(trace.decisions()).values())
    return out


def _config(trace: Trace) -> Config:
    """The recorded config and schedule, checked against each other and the summary."""
    if CONFIG not in trace.metadata:
        raise NotVerified(f"the recording has no config ({CONFIG} metadata is missing)")
    if DOS not in trace.metadata:
        raise NotVerified(f"the recording has no DoS schedule ({DOS} metadata is missing)")
    try:
        cfg = trace.config
        meta = trace.metadata[CONFIG]
        trace.rounds, trace.intervals  # noqa: B018 (readable, or TraceError)
    except TraceError as e:
        raise NotVerified(f"the recorded config is unusable: {e}") from None
    for key, value in (("Delta", repr(cfg.Delta)), ("seed", str(cfg.dos.get("seed")))):
        if meta.get(key) != value:
            raise NotVerified(f"config altered: {CONFIG} says {key} = {meta.get(key)}, its TOML "
                              f"says {value}", field=key)
    if meta.get("mode") not in wire.MODES:
        raise NotVerified(f"config altered: mode {meta.get('mode')!r}", field="mode")
    recorded, derived = trace.intervals, cfg.schedule_for(trace.rounds).intervals()
    if recorded != derived:
        q = next((q for q, (a, b) in enumerate(zip(recorded, derived)) if a != b),
                 min(len(recorded), len(derived)))
        raise NotVerified(f"schedule altered: the recorded DoS intervals ({len(recorded)}) differ "
                          f"from the config's [dos] ({len(derived)}), first at interval {q + 1}",
                          field="intervals")
    s = trace.summary
    if s is not None:
        ref: dict[str, Any] = {
            "rounds": trace.rounds, "x_star": [float(v) for v in cfg.game.x_star],
            "bits_per_round": bits_per_round(cfg), "seed": cfg.dos.get("seed")}
        for key in ref:
            if s.get(key) != ref[key] and not (key == "x_star" and _ulps(s.get(key), ref[key])):
                if (why := _not_deterministic(cfg)) is not None:
                    raise NotVerified(f"the game's output differs from the run's: the "
                                      f"summary's {key} is {s.get(key)}, the re-run's "
                                      f"{ref[key]}; {why}", field=key)
                raise NotVerified(f"config altered: the summary's {key} is {s.get(key)}, the "
                                  f"config's is {ref[key]}", field=key)
    return cfg


def _repaired(trace: Trace, n: int, R: int, w: int) -> tuple[int | None, dict[int, dict[int, bytes]]]:
    """States the coordinator asked for again at the end of the run, recorded out of round
    order from the sequence number in its qnash.repair metadata: (that number, {k: {i:
    data}}), read first so that each joins its round."""
    m = trace.metadata.get(REPAIR)
    if m is None:
        return None, {}
    try:
        first = int(m["sequence"])
    except (KeyError, ValueError):
        raise NotVerified(f"{REPAIR} metadata has no sequence number") from None
    late: dict[int, dict[int, bytes]] = {}
    for msg in trace.messages(("state",)):
        if msg.sequence >= first:
            k, i = _round_of(msg, n, R, w)
            if i in late.setdefault(k, {}):
                raise NotVerified("state recorded twice", k, i, "state")
            late[k][cast(int, i)] = msg.data  # a state's i is its id (_round_of)
    return first, late


def _rounds(trace: Trace, cfg: Config) -> Iterator[tuple[int, _Round]]:
    """(k, _Round) for k = 0, 1, ...: messages grouped by round, in about round order."""
    n, R, w = cfg.n, cfg.algo.R, cfg.width
    first, late = _repaired(trace, n, R, w)
    buf: dict[int, _Round] = {}
    for k, by in late.items():
        buf.setdefault(k, _Round()).state.update(by)
    top, nxt = -1, 0
    for m in trace.messages(("tx", "rx", "state", "round")):
        if first is not None and m.kind == "state" and m.sequence >= first:
            continue  # read first, already in its round
        k, i = _round_of(m, n, R, w)
        if k < nxt:
            raise NotVerified(f"{m.kind} recorded more than {LAG} rounds late", k, i)
        r = buf.setdefault(k, _Round())
        if m.kind == "round":
            if r.decision is not None:
                raise NotVerified("the medium's decision is recorded twice", k, field="round")
            r.decision = wire.decode_round(m.data)[1]
        else:
            slot = getattr(r, m.kind)
            if i in slot:
                raise NotVerified(f"{m.kind} recorded twice", k, i, m.kind)
            slot[i] = m.data
        top = max(top, k)
        while nxt < top - LAG:
            yield nxt, buf.pop(nxt, _Round())
            nxt += 1
    while nxt <= top:
        yield nxt, buf.pop(nxt, _Round())
        nxt += 1


def _round_of(m: Msg, n: int, R: int, w: int) -> tuple[int, int | None]:
    i: int | None
    try:
        if m.kind == "tx":
            i, k, _ = wire.decode_tx(m.data, n, R, w)
            if i != m.player:
                raise wire.WireError(f"sender {i} on the key of player {m.player}")
        elif m.kind == "rx":
            k, i = wire.decode_rx(m.data, n, R, w)[0], m.player
        elif m.kind == "round":
            k, i = wire.decode_round(m.data)[0], None
        else:
            st = wire.decode_state_record(m.data)
            k, i = st["k"], st["id"]
            if i != m.player:
                raise wire.WireError(f"state of player {i} on the key of player {m.player}")
    except (wire.WireError, ValueError, KeyError, TypeError) as e:
        raise NotVerified(f"{m.topic} message #{m.sequence} is malformed ({e})", player=m.player,
                          field=m.kind) from None
    if i is not None and not 1 <= i <= n:
        raise NotVerified(f"{m.topic}: no player {i} in a run of {n}", field=m.kind)
    return k, i


def _states(team: Players, k: int, Delta: float | None) -> dict[int, bytes]:
    """Every player's state after round k, as the recorder writes it."""
    return {i: wire.state_json(i, k, *v, Delta=Delta)
            for i, v in enumerate(team.reports(), start=1)}


def _state_delta(trace: Trace, cfg: Config) -> float | None:
    """Delta, for the states' t; None for a recording made before states had t (its state
    schema does not ask for it)."""
    for s in trace.schemas.values():
        if s.name == "qnash.state":
            try:
                required = json.loads(s.data).get("required", [])
            except (ValueError, AttributeError):
                return cfg.Delta
            return cfg.Delta if "t" in required else None
    return cfg.Delta


def _compare(k: int, kind: str, got: dict[int, bytes], want: dict[int, bytes],
             gaps: list[tuple[str, int | None]] | None) -> None:
    """Raise at the first player whose recorded bytes differ; note missing ones in gaps."""
    if gaps is not None:
        gaps.extend((f"{kind} of player {i}", i) for i in sorted(want) if i not in got)
    i = next((i for i in sorted(want) if i in got and got[i] != want[i]), None)
    if i is None:
        return
    fld, rec, rerun = _field(kind, got[i], want[i])
    raise NotVerified(f"{kind} {fld} is {rec} in the recording, {rerun} in the re-run", k, i,
                      f"{kind}.{fld}")


def _field(kind: str, got: bytes, want: bytes) -> tuple[str, object, object]:
    """The first differing field: Q_i (x component) or Q_i,j (y component), or a state field."""
    if kind == "state":
        a, b = _json(got), _json(want)
        f = next((f for f in (*wire.STATE_FIELDS, "t") if a.get(f) != b.get(f)), "bytes")
        return f, a.get(f, "absent"), b.get(f)
    a, b = wire.unpack(got), wire.unpack(want)
    if kind == "tx":
        return _q_diff(a[0], a[2], b[2]) if _same_shape(a, b) else ("message", a, b)
    if a[1] is None or b[1] is None or a[0] != b[0] or len(a[1]) != len(b[1]):
        return "bundle", _bundle(a), _bundle(b)
    for (la, qa), (lb, qb) in zip(a[1], b[1]):
        if la != lb or len(qa) != len(qb):
            return "bundle", _bundle(a), _bundle(b)
        if qa != qb:
            f, x, y = _q_diff(la, qa, qb)
            return f"{f} (from player {la})", x, y
    return "bytes", got.hex(), want.hex()


def _json(data: bytes) -> dict[str, Any]:
    try:
        st = json.loads(data)
    except ValueError:
        return {}
    return st if isinstance(st, dict) else {}


def _same_shape(a: Any, b: Any) -> bool:
    return (isinstance(a, list) and len(a) == 3 and a[:2] == b[:2] and isinstance(a[2], list)
            and len(a[2]) == len(b[2]))


def _q_diff(l: int, qa: list[int], qb: list[int]) -> tuple[str, object, object]:
    j = next(j for j in range(len(qb)) if qa[j] != qb[j]) + 1
    return (f"Q_{l}" if j == l else f"Q_{l},{j}"), qa[j - 1], qb[j - 1]


def _bundle(m: Any) -> str:
    return "jammed (None)" if m[1] is None else f"round {m[0]}, {len(m[1])} entries"


# How far a killed run's recording may reach past its first incomplete round. The medium
# sends each decision to the recorder before the players get its rx, so nothing recorded is
# later than the last decision. Its last notice, for rounds s..e, needed every player's tx
# of round s, sent after the player's states up to round s - BATCH (it holds back fewer than
# BATCH: it sends them at BATCH). In lockstep one notice closes a stretch of DoS of up to
# STRETCH rounds, so e - (s - BATCH + 1) <= STRETCH + BATCH - 2. The grant window adds
# nothing (it bounds where a notice may start, not what trails it), nor does BATCH_S (it
# only sends states sooner).
TAIL = STRETCH + BATCH


def _tail(k: int, rounds_in: Iterable[tuple[int, _Round]]) -> None:
    """A run killed or stopped early ends in partial rounds: up to the medium's last notice
    (a stretch of DoS of up to STRETCH rounds, in lockstep), with the players' states up to
    BATCH rounds behind it; anything later than TAIL rounds past k is a gap."""
    for j, r in rounds_in:
        if j > k + TAIL and (r.tx or r.rx or r.state or r.decision is not None):
            raise NotVerified(f"recorded, but round {k} is incomplete", j)


def _check_summary(trace: Trace, cfg: Config, team: Players, rounds: int,
                   rows: list[tuple[int, NDArray[np.float64]]]) -> None:
    s = cast("dict[str, Any]", trace.summary)  # the callers checked that there is one
    ref: dict[str, Any] = {**team_summary(cfg, rounds, team, 1.0,
                                          first_below(rows, cfg.game.x_star))}
    for key in REPRODUCED:
        if s.get(key) != ref[key] and not _lapack_only(key, s, ref):
            raise NotVerified(f"summary: {key} is {s.get(key)} in the recording, {ref[key]} in the "
                              "re-run", field=f"summary.{key}")

