"""The wire: key expressions and msgpack message layouts. Only integers travel to players.

Keys are grouped by their reader, so that every process reads all of a round through one
FIFO subscriber (ordered per sender, and no Python callback on the hot path):

  qnash/RUN/config                 queryable (coordinator): {"toml", "rounds", "mode"}
  qnash/RUN/medium/tx/I            player I -> medium: [I, k, [Q_1 .. Q_N]] (+ Q_II last
                                   when [algorithm].self_estimate = "separate")
  qnash/RUN/medium/tick            coordinator -> medium: [k]
  qnash/RUN/player/I/rx            medium -> player I: [k, [[l, [Q_1 .. Q_N]], ...]], its
                                   neighbours' messages, or [k, None]: round k is over and
                                   nothing came (DoS)
  qnash/RUN/player/I/tick          coordinator -> player I: [k]
                                   A tick [k] lets rounds up to k start; [-1] means stop.
  qnash/RUN/player/I/resend        coordinator -> player I, at the end of the run: [[a, b], ...]
                                   the rounds a..b whose states the recording lacks; the player
                                   recomputes them from its history and sends them again
  qnash/RUN/medium/resend          coordinator -> medium: [[a, b], ...] rounds the recorder
                                   lacks; the medium sends the round messages again (to it)
  qnash/RUN/coordinator/round      medium -> coordinator, once per round: [k, decision,
                                   [tx bytes of players 1..N or None], [rx bytes to 1..N]],
                                   decision 0 delivered, 1 jammed by the schedule, 2 dropped
                                   as incomplete; the exact bytes the medium got and sent
  qnash/RUN/coordinator/state/I    player I -> coordinator, batches of its state after
                                   rounds k: [I, [[k, x_i, theta, successes, max|Q_x|,
                                   max|Q_y|, saturations, min Q_x, max Q_x, min Q_y,
                                   max Q_y, saturations delivered], ...]] (STATE_FIELDS)
  qnash/RUN/coordinator/drops/WHO  a process's dropped messages: [[key, reason, count], ...]
  qnash/RUN/coordinator/history/I  queryable (coordinator): what the medium sent player I so
                                   far, to rebuild its state on a restart
  qnash/RUN/coordinator/last       queryable (coordinator): the last round recorded, for a
                                   restarted medium
  qnash/RUN/alive/ROLE             liveliness tokens: player/I, jammer, coordinator

Player ids on the wire are 1-based, as in configs and the paper.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Collection, Sequence
from enum import Enum
from typing import (
    TYPE_CHECKING,
    Any,
    SupportsFloat,
    SupportsInt,
    TypeAlias,
    TypedDict,
    TypeGuard,
    cast,
)

import msgpack
import numpy as np
from numpy.typing import NDArray

from .errors import QnashError

if TYPE_CHECKING:
    from numpy.typing import ArrayLike

STOP = -1
# at most this many jammed rounds per notice of the medium (a lockstep stretch of DoS): keeps
# the trace in round order within what a reader buffers (a stretch's states come after it)
STRETCH = 1024
# at most this many rounds per state report of a player (and so the most a player's states
# lag behind its rounds in the trace)
BATCH = 64
DELIVERED, JAMMED, INCOMPLETE = 0, 1, 2
DECISIONS = {DELIVERED: "delivered", JAMMED: "jammed", INCOMPLETE: "incomplete"}


def tally(decisions: ArrayLike) -> dict[str, int]:
    """How many rounds of each decision, from an array of codes (-1: not recorded)."""
    import numpy as np

    d = np.asarray(decisions)
    return {name: int((d == code).sum()) for code, name in DECISIONS.items()}


# why a message was dropped (counted per key and reason, in the trace and the summary)
MALFORMED, OUT_OF_RANGE, ID_MISMATCH = "malformed", "out_of_range", "id_mismatch"
STALE, FUTURE, DUPLICATE, NON_NEIGHBOUR = "stale", "future", "duplicate", "non_neighbour"
# not bad input: in real time a message after its round's deadline is expected, and counted
# apart from the drops
LATE = "late"
REASONS = (MALFORMED, OUT_OF_RANGE, ID_MISMATCH, STALE, FUTURE, DUPLICATE, NON_NEIGHBOUR, LATE)
# a tally of drops keeps at most this many distinct keys (the rest under OTHER_KEYS): no
# sender can grow a process's memory or the summary by inventing keys
MAX_KEYS, OTHER_KEYS = 32, "(other keys)"


def bounded(keys: Collection[str], key: str) -> str:
    """`key`, or OTHER_KEYS once `keys` (those tallied so far) holds MAX_KEYS others."""
    return key if key in keys or len(keys) < MAX_KEYS else OTHER_KEYS


class WireError(QnashError, ValueError):
    """A malformed bus message; .reason is one of the drop reasons above."""

    def __init__(self, msg: str, reason: str = MALFORMED) -> None:
        super().__init__(msg)
        self.reason = reason


def key(run: str, *parts: object) -> str:
    return "/".join(["qnash", run, *map(str, parts)])


# i: a player id, or "*" in a key expression (any player)
def tx_key(run: str, i: int | str) -> str:
    return key(run, "medium", "tx", i)


def rx_key(run: str, i: int | str) -> str:
    return key(run, "player", i, "rx")


def tick_keys(run: str, n: int) -> list[str]:
    """The clock's addressees: the medium, then every player."""
    return [key(run, "medium", "tick")] + [key(run, "player", i, "tick") for i in range(1, n + 1)]


def resend_key(run: str, i: int | str) -> str:
    return key(run, "player", i, "resend")


def medium_resend_key(run: str) -> str:
    return key(run, "medium", "resend")


def awaiting_key(run: str) -> str:
    return key(run, "coordinator", "awaiting")


def round_key(run: str) -> str:
    return key(run, "coordinator", "round")


def state_key(run: str, i: int | str) -> str:
    return key(run, "coordinator", "state", i)


def history_key(run: str, i: int | str) -> str:
    return key(run, "coordinator", "history", i)


def last_key(run: str) -> str:
    return key(run, "coordinator", "last")


def drops_key(run: str, who: str) -> str:
    """who: 'jammer' or 'player3'."""
    return key(run, "coordinator", "drops", who)


KINDS = ("tx", "rx", "tick", "round", "state", "drops")


def topic_kind(topic: str) -> tuple[str, int | None]:
    """(kind, player) of a key of a run: its last segment naming a kind (tx | rx | tick |
    round | state | drops, '' for none), and the player id next to it (None for none)."""
    parts = topic.split("/")
    for p in range(len(parts) - 1, 0, -1):
        if parts[p] in KINDS:
            for q in (p + 1, p - 1):
                if 0 <= q < len(parts) and parts[q].isdigit():
                    return parts[p], int(parts[q])
            return parts[p], None
    return "", None


# msgpack has no type hints: what it packs is any nesting of lists (or tuples), dicts, str,
# bytes, int, float, bool and None; what it unpacks (lists for arrays) is Any until checked
pack: Callable[[object], bytes] = msgpack.Packer(use_bin_type=True).pack

# what the decoders give, checked: msgpack decodes an array as a list, so a bundle's entry
# [l, [Q_1 .. Q_N]] is a list of an int and a list of ints, which a list type cannot say
Entry: TypeAlias = list[Any]
Bundle: TypeAlias = list[Entry]  # round k's delivery to one player: its neighbours' entries


def unpack(data: bytes) -> Any:
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several types for bad input
        raise WireError(f"not msgpack ({type(e).__name__})") from None


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


class Mode(str, Enum):
    """How the coordinator ticks: rounds back to back, or every Delta wall-clock seconds.
    Compares equal to its value (`Mode.realtime == "realtime"`); str() is the value."""

    lockstep = "lockstep"
    realtime = "realtime"

    def __str__(self) -> str:
        return self.value


MODES = tuple(m.value for m in Mode)


def run_info(toml: str, rounds: int, mode: str, game: dict[str, str] | None = None) -> bytes:
    """The coordinator's config reply: the run's TOML text, its rounds and its mode; for a
    python game also `game`: {"base": the folder its path is relative to, "digest": its
    source's sha256} (never its code). An affine game's reply has no `game`: its TOML is the
    whole game."""
    m: dict[str, Any] = {"toml": toml, "rounds": int(rounds), "mode": str(mode)}
    if game is not None:
        m["game"] = {"base": str(game["base"]), "digest": str(game["digest"])}
    return pack(m)


def decode_run(data: bytes) -> tuple[str, int, str, dict[str, str] | None]:
    m = unpack(data)
    if not (isinstance(m, dict) and isinstance(m.get("toml"), str) and _is_int(m.get("rounds"))
            and m["rounds"] > 0 and m.get("mode") in MODES):
        raise WireError('config: expected {"toml": str, "rounds": int > 0, "mode": '
                        '"lockstep" | "realtime"}')
    game = m.get("game")
    if game is not None and not (isinstance(game, dict) and isinstance(game.get("base"), str)
                                 and isinstance(game.get("digest"), str)):
        raise WireError('config: "game" must be {"base": str, "digest": str}')
    return m["toml"], m["rounds"], m["mode"], game


def tx(i: int, k: int, q: Sequence[int]) -> bytes:
    return pack([i, k, q])


def decode_tx(data: bytes, n: int, R: int, width: int | None = None
              ) -> tuple[int, int, list[int]]:
    """width: integers in a message (Config.width: N, or N + 1 with Q_ii); default n."""
    w = n if width is None else width
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 3 and _is_int(m[0]) and _is_int(m[1])
            and isinstance(m[2], list)):
        raise WireError("tx: expected [id, k, [N integers]]")
    i, k, q = m
    if not 1 <= i <= n:
        raise WireError(f"tx: id {i} outside 1..{n}", ID_MISMATCH)
    if k < 0:
        raise WireError(f"tx: round {k} < 0", STALE)
    if len(q) != w or not all(_is_int(v) for v in q):
        raise WireError(f"tx: expected {w} integers")
    if not all(-R <= v <= R for v in q):
        raise WireError(f"tx: integers outside [-{R}, {R}]", OUT_OF_RANGE)
    return i, k, q


def rx(k: int, bundle: Sequence[Sequence[object]] | None, count: int = 1) -> bytes:
    """Round k's delivery to one player; with count > 1 (lockstep), the notice that rounds
    k .. k+count-1 are all over with nothing (a stretch of DoS closed in one message)."""
    return pack([k, bundle] if count == 1 else [k, None, count])


def decode_rx(data: bytes, n: int, R: int, width: int | None = None
              ) -> tuple[int, Bundle | None]:
    return decode_rx_range(data, n, R, width)[:2]


def decode_rx_range(data: bytes, n: int, R: int, width: int | None = None
                    ) -> tuple[int, Bundle | None, int]:
    """(k, bundle or None, count of rounds it closes); width as decode_tx's."""
    w = n if width is None else width
    m = unpack(data)
    if not (isinstance(m, list) and len(m) in (2, 3) and _is_int(m[0]) and m[0] >= 0):
        raise WireError("rx: expected [k, bundle or None] or [k, None, count]")
    if len(m) == 3:
        if not (m[1] is None and _is_int(m[2]) and m[2] >= 1):
            raise WireError("rx: expected [k, None, count >= 1]")
        return m[0], None, m[2]
    k, b = m
    if b is None:
        return k, None, 1
    if not isinstance(b, list):
        raise WireError("rx: bundle must be a list of [l, [N integers]]")
    for e in b:
        if not (isinstance(e, list) and len(e) == 2 and _is_int(e[0]) and 1 <= e[0] <= n
                and isinstance(e[1], list) and len(e[1]) == w and all(_is_int(v) for v in e[1])):
            raise WireError(f"rx: bundle entry must be [l in 1..{n}, {w} integers]")
        if not all(-R <= v <= R for v in e[1]):
            raise WireError(f"rx: integers outside [-{R}, {R}]", OUT_OF_RANGE)
    return k, b, 1


def tick(k: int) -> bytes:
    return pack([k])


def decode_tick(data: bytes, rounds: int | None = None) -> int:
    """k, or STOP; with `rounds`, a tick beyond `rounds` (real time's last deadline) is bad."""
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 1 and _is_int(m[0]) and m[0] >= STOP):
        raise WireError("tick: expected [k]")
    if rounds is not None and m[0] > rounds:
        raise WireError(f"tick: round {m[0]} > {rounds}", OUT_OF_RANGE)
    return cast(int, m[0])


def round_(k: int, decision: int) -> bytes:
    """The decision alone, as the trace records it on the round channel."""
    return pack([k, decision])


def stretch_records(k: int, count: int, decision: int) -> tuple[list[bytes], list[bytes]]:
    """What the trace records of rounds k .. k+count-1, none delivered: each player's rx of
    every round (one per round, also where one notice closed them all) and the round
    channel's decisions. The one owner: the coordinator's recording, simulate --out and
    replay --verify's expectation."""
    return ([rx(j, None) for j in range(k, k + count)],
            [round_(j, decision) for j in range(k, k + count)])


def bundle(k: int, decision: int, tx_bytes: list[bytes | None], rx_bytes: list[bytes],
           count: int = 1) -> bytes:
    """count > 1: rounds k .. k+count-1, all jammed, closed at once (tx: round k's)."""
    return pack([k, decision, tx_bytes, rx_bytes] + ([count] if count > 1 else []))


def decode_round(data: bytes) -> tuple[int, int]:
    """(k, decision) of a round message: a bundle, or the recorded [k, decision]."""
    return round_span(data)[:2]


def round_span(data: bytes) -> tuple[int, int, int]:
    """(k, decision, count) of a round message: count > 1 for a lockstep bundle that closes
    the jammed rounds k .. k+count-1 at once, else 1."""
    m = unpack(data)
    if not (isinstance(m, list) and len(m) in (2, 4, 5) and _is_int(m[0]) and m[0] >= 0
            and _is_int(m[1]) and m[1] in DECISIONS):
        raise WireError("round: expected [k, decision, ...]")
    return m[0], m[1], m[4] if len(m) == 5 else 1


# msgpack's canonical [k, decision] (what the recorder writes): 0x92, k as a positive fixint
# or uint8/16/32, the decision a positive fixint; by the byte after 0x92, k's width and
# offset and the message's length
_ROUND_FORMS = ((None, 1, 1, 3), (0xCC, 1, 2, 4), (0xCD, 2, 2, 5), (0xCE, 4, 2, 7))


def _pairs(datas: Sequence[bytes]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(k, b) of each message that is msgpack's canonical [k, one byte b] (k a positive
    fixint or uint8/16/32, b a positive fixint or nil, 0xC0), -1 in both for any other: a
    few array operations for all (0.1 s for 150,000 messages, 0.9 s one by one)."""
    m = len(datas)
    k = np.full(m, -1, dtype=np.int64)
    last = np.full(m, -1, dtype=np.int64)
    if not m:
        return k, last
    lengths = np.fromiter(map(len, datas), dtype=np.int64, count=m)
    start = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    u8 = np.frombuffer(b"".join(datas) + bytes(8), dtype=np.uint8)  # padded: reads stay in
    first = np.where(lengths >= 3, u8[start], 0)
    second = u8[start + 1].astype(np.int64)
    for marker, width, at, size in _ROUND_FORMS:
        form = (first == 0x92) & (lengths == size)
        form &= second <= 0x7F if marker is None else second == marker
        rows = np.flatnonzero(form)
        if marker is None:
            ks = second[rows]
        else:
            ks = np.zeros(len(rows), dtype=np.int64)
            for b in range(width):  # big-endian
                ks = ks * 256 + u8[start[rows] + at + b]
        bs = u8[start[rows] + at + width].astype(np.int64)
        fine = (bs <= 0x7F) | (bs == 0xC0)
        k[rows[fine]], last[rows[fine]] = ks[fine], bs[fine]
    return k, last


def decode_rounds(datas: Sequence[bytes]) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(k, decision) of each round message, as decode_round gives them, -1 in both where
    it raises (or k is past int64, no round of any run): the recorder's canonical [k,
    decision] read in array operations (_pairs), anything else one by one."""
    k, decision = _pairs(datas)
    done = np.isin(decision, list(DECISIONS))
    k[~done], decision[~done] = -1, -1
    for j in np.flatnonzero(~done).tolist():
        try:
            kj, dj = decode_round(datas[j])
        except WireError:
            continue
        if kj < 2**63:  # past int64: no round of any run (left -1)
            k[j], decision[j] = kj, dj
    return k, decision


def empty_rx_rounds(datas: Sequence[bytes]) -> NDArray[np.int64]:
    """k of each rx message that is the canonical [k, nil] (round k delivered nothing: as
    decode_rx reads it, (k, None)), -1 for any other (decode_rx it)."""
    k, last = _pairs(datas)
    return np.where(last == 0xC0, k, -1)


def decode_bundle(data: bytes, n: int) -> tuple[int, int, list[bytes | None], list[bytes], int]:
    """(k, decision, tx bytes or None per player, rx bytes per player, count of rounds)."""
    m = unpack(data)
    if isinstance(m, list) and len(m) == 5:
        if not (_is_int(m[4]) and m[4] >= 2 and m[1] == JAMMED):
            raise WireError("round: a stretch of rounds must be jammed, count >= 2")
        count = m.pop()
    else:
        count = 1
    if not (isinstance(m, list) and len(m) == 4 and _is_int(m[0]) and m[0] >= 0
            and _is_int(m[1]) and m[1] in DECISIONS and isinstance(m[2], list) and len(m[2]) == n
            and all(t is None or isinstance(t, bytes) for t in m[2])
            and isinstance(m[3], list) and len(m[3]) == n
            and all(isinstance(r, bytes) for r in m[3])):
        raise WireError(f"round: expected [k, decision, [{n} tx bytes or None], [{n} rx bytes]]")
    return m[0], m[1], m[2], m[3], count


STATE_FIELDS = ("id", "k", "x", "theta", "successes", "max_abs_q_x", "max_abs_q_y",
                "saturations", "q_x_min", "q_x_max", "q_y_min", "q_y_max",
                "saturations_delivered")
# the float fields; every other one is an integer
_FLOATS = (2, 3)
_INTS = tuple(j for j in range(len(STATE_FIELDS)) if j not in _FLOATS)


class State(TypedDict):
    """A player's state after round k, as decode_state(s) give it: the STATE_FIELDS.
    q_*_min/max: the signed range of what it delivered (min > max: nothing yet);
    saturations counts every encoding, saturations_delivered those that were delivered."""

    id: int
    k: int
    x: float
    theta: float
    successes: int
    max_abs_q_x: int
    max_abs_q_y: int
    saturations: int
    q_x_min: int
    q_x_max: int
    q_y_min: int
    q_y_max: int
    saturations_delivered: int


# a state in a batch (state_entry): the STATE_FIELDS after the id
StateEntry: TypeAlias = list[int | float]


def _values(k: int, x: SupportsFloat, theta: SupportsFloat,
            rest: Sequence[SupportsInt]) -> StateEntry:
    if len(rest) != len(STATE_FIELDS) - 4:
        raise ValueError(f"a state has {len(STATE_FIELDS)} fields")
    return [int(k), float(x), float(theta), *(int(v) for v in rest)]


def state(i: int, k: int, x: SupportsFloat, theta: SupportsFloat, *rest: SupportsInt) -> bytes:
    """One state message: [I, k, x, theta, successes, ...] (STATE_FIELDS), e.g.
    state(i, k, *players.report(p))."""
    return pack([int(i), *_values(k, x, theta, rest)])


def _is_state(m: object) -> TypeGuard[list[Any]]:
    return (isinstance(m, list) and len(m) == len(STATE_FIELDS)
            and all(_is_int(m[j]) for j in _INTS)
            and all(isinstance(m[j], float) for j in _FLOATS))


# a batch entry [k, x, theta, successes, ...] as msgpack decodes a well-made one: the types
# exactly (bool is not int), checked in C by one comparison (_is_state's checks ran ~8 us)
_ENTRY_TYPES = [int if j in _INTS else float for j in range(1, len(STATE_FIELDS))]


def well_made_entries(entries: list[Any]) -> bool:
    """Whether every entry of a batch [I, entries] is [k, x, theta, ...] of exactly those
    types: what _is_state accepts, for msgpack's values (no subclass of int or float)."""
    types = _ENTRY_TYPES
    return all(isinstance(e, list) and [*map(type, e)] == types for e in entries)


def state_records(i: int, entries: Sequence[Sequence[Any]], Delta: float | None) -> list[bytes]:
    """state_record(st, Delta) of each state [i, *entry] of a well-made batch
    (well_made_entries), without a dict per state. A finite state is one f-string (repr is
    json.dumps's text of a finite float): the coordinator's largest cost per state, 5.3 ->
    3.4 us (the rest is mostly float repr's three shortest texts); one with inf or NaN, or
    without t, is written by the general template."""
    out = []
    for e in entries:
        k, x, theta, s, mqx, mqy, sat, qx0, qx1, qy0, qy1, satd = e
        t = 0.0 if Delta is None else state_time(k, Delta)
        if Delta is None or x - x != 0.0 or theta - theta != 0.0 or t - t != 0.0:
            head = "" if Delta is None else f'"t": {_jfloat(t)}, '
            out.append((f'{{"id": {i}, "k": {k}, {head}' + _state_rest(x, theta, e[3:])).encode())
            continue
        out.append(f'{{"id": {i}, "k": {k}, "t": {t!r}, "x": {x!r}, '
                   f'"theta": {theta!r}, "successes": {s}, "max_abs_q_x": {mqx}, '
                   f'"max_abs_q_y": {mqy}, "saturations": {sat}, "q_x_min": {qx0}, '
                   f'"q_x_max": {qx1}, "q_y_min": {qy0}, "q_y_max": {qy1}, '
                   f'"saturations_delivered": {satd}}}'.encode())
    return out


def decode_state(data: bytes) -> State:
    m = unpack(data)
    if not _is_state(m):
        raise WireError("state: expected " + str(list(STATE_FIELDS)))
    return cast(State, dict(zip(STATE_FIELDS, m)))


def state_time(k: int, Delta: float) -> float:
    """t of the state after round k: x(k+1) holds from t_(k+1) = (k + 1) Delta on."""
    return (k + 1) * Delta


def state_record(st: State, Delta: float | None) -> bytes:
    """A state as the recorder writes it (JSON, readable in any MCAP tool): a dict of
    STATE_FIELDS, from decode_states, with "t" = state_time(k, Delta) after "k" (Delta None:
    without it, as recordings made before t was recorded). The bytes are json.dumps's of
    that dict (tested), written by a template: json.dumps spent ~10 us a state."""
    fields = cast(dict[str, Any], st)
    if type(st["x"]) is not float or type(st["theta"]) is not float or not all(
            type(fields[f]) is int for f in _INT_NAMES):  # not a decoded state: as json.dumps does
        if Delta is None:
            return json.dumps(st).encode()
        return json.dumps({"id": st["id"], "k": st["k"], "t": state_time(st["k"], Delta),
                           **st}).encode()
    k = st["k"]
    head = f'{{"id": {st["id"]}, "k": {k}, '
    t = "" if Delta is None else f'"t": {_jfloat(state_time(k, Delta))}, '
    return (head + t + _state_rest(st["x"], st["theta"], [fields[f] for f in _REST])).encode()


# the fields after id, k (and t), in their order in a state record; those besides x, theta
_REST = STATE_FIELDS[4:]
_INT_NAMES = ("id", "k", *_REST)


def _jfloat(v: float) -> str:
    """A float as json.dumps writes it."""
    if v - v == 0.0:  # finite (inf - inf and nan - nan are nan)
        return float.__repr__(v)
    if v != v:
        return "NaN"
    return "Infinity" if v > 0 else "-Infinity"


assert _REST == ("successes", "max_abs_q_x", "max_abs_q_y", "saturations", "q_x_min",
                 "q_x_max", "q_y_min", "q_y_max", "saturations_delivered")


def _state_rest(x: float, theta: float, r: Sequence[int]) -> str:
    """`"x": ..., "theta": ..., "successes": ..., ...}`: a state record from its x on (the
    fields of _REST, spelled out: a join over them cost the coordinator ~3 us a state)."""
    return (f'"x": {_jfloat(x)}, "theta": {_jfloat(theta)}, "successes": {int(r[0])}, '
            f'"max_abs_q_x": {int(r[1])}, "max_abs_q_y": {int(r[2])}, '
            f'"saturations": {int(r[3])}, "q_x_min": {int(r[4])}, "q_x_max": {int(r[5])}, '
            f'"q_y_min": {int(r[6])}, "q_y_max": {int(r[7])}, '
            f'"saturations_delivered": {int(r[8])}}}')


def state_json(i: int, k: int, x: SupportsFloat, theta: SupportsFloat,
               *rest: SupportsInt, Delta: float | None) -> bytes:
    """What the recorder writes on receiving state(i, k, ...): the same bytes as
    state_record(decode_state(state(i, k, ...)), Delta), without the round trip (the
    simulator's recording and the verifier's expectation)."""
    st = dict(zip(STATE_FIELDS, [int(i), *_values(k, x, theta, rest)]))
    return state_record(cast(State, st), Delta)


def state_times(k: int, count: int, Delta: float | None) -> list[str]:
    """The `"t": ..., ` of the state records after rounds k .. k+count-1 ("" without
    Delta), for held_state_jsons: the same for every player, so written once."""
    if Delta is None:
        return [""] * count
    return [f'"t": {_jfloat(state_time(j, Delta))}, ' for j in range(k, k + count)]


def held_state_jsons(i: int, k: int, x: float, theta: float, rest: Sequence[int],
                     saturations: Sequence[int], times: Sequence[str]) -> list[bytes]:
    """state_json(i, j, x, theta, *rest) for j = k .. k+count-1 (count = len(times), from
    state_times), with rest's saturations (STATE_FIELDS' "saturations") taken from
    `saturations[j - k]`: a held player's states through a stretch of DoS, where only k, t
    and the saturations move (one template)."""
    count = len(times)
    if len(rest) != len(_REST) or len(saturations) != count:
        raise ValueError(f"a state has {len(STATE_FIELDS)} fields; {count} saturations")
    s = _REST.index("saturations")
    fixed = [int(v) for v in rest]
    fixed[s] = -1
    body = _state_rest(float(x), float(theta), fixed)
    before, after = body.split('"saturations": -1', 1)
    before += '"saturations": '
    return [f'{{"id": {i}, "k": {j}, {t}{before}{int(sat)}{after}'.encode()
            for j, t, sat in zip(range(k, k + count), times, saturations)]


def decode_state_record(data: bytes) -> dict[str, Any]:
    """A recorded state: a dict of STATE_FIELDS (WireError otherwise). Only "id" and "k" are
    checked (ints): the others are whatever the JSON holds."""
    try:
        st = json.loads(data)
    except ValueError:
        raise WireError("state: not JSON") from None
    if not (isinstance(st, dict) and all(f in st for f in STATE_FIELDS)
            and _is_int(st["id"]) and _is_int(st["k"])):
        raise WireError("state: expected a JSON object of " + ", ".join(STATE_FIELDS))
    return st


def state_entry(k: int, x: SupportsFloat, theta: SupportsFloat, *rest: SupportsInt) -> StateEntry:
    """One entry of a batch: the STATE_FIELDS after the id, e.g.
    state_entry(k, *players.report(p))."""
    return _values(k, x, theta, rest)


def states(i: int, entries: list[StateEntry]) -> bytes:
    """A batch of player i's state entries (state_entry), in round order."""
    return pack([i, entries])


def decode_states(data: bytes) -> list[State]:
    """A batch [I, [[k, x, theta, ...], ...]] or a single state, as state dicts."""
    m = unpack(data)
    if _is_state(m):
        return [cast(State, dict(zip(STATE_FIELDS, m)))]
    if not (isinstance(m, list) and len(m) == 2 and _is_int(m[0]) and isinstance(m[1], list)):
        raise WireError("state: expected [id, [[k, x, theta, ...], ...]]")
    out: list[State] = []
    for e in m[1]:
        full = [m[0], *e] if isinstance(e, list) else None
        if not _is_state(full):
            raise WireError("state: entry must be [" + ", ".join(STATE_FIELDS[1:]) + "]")
        out.append(cast(State, dict(zip(STATE_FIELDS, full))))
    return out


def drops(entries: Sequence[Sequence[object]]) -> bytes:  # [[key, reason, count], ...]
    return pack(entries)


def decode_drops(data: bytes) -> list[tuple[str, str, int]]:
    m = unpack(data)
    if not (isinstance(m, list) and all(
            isinstance(e, list) and len(e) == 3 and isinstance(e[0], str)
            and isinstance(e[1], str) and _is_int(e[2]) and e[2] > 0 for e in m)):
        raise WireError("drops: expected [[key, reason, count], ...]")
    return [tuple(e) for e in m]


def resend(ranges: list[list[int]]) -> bytes:
    """Rounds a..b (inclusive) whose states the coordinator asks player I for again."""
    return pack([[int(a), int(b)] for a, b in ranges])


def decode_resend(data: bytes, rounds: int) -> list[tuple[int, int]]:
    m = unpack(data)
    if not (isinstance(m, list) and m and all(
            isinstance(e, list) and len(e) == 2 and _is_int(e[0]) and _is_int(e[1])
            and 0 <= e[0] <= e[1] < rounds for e in m)):
        raise WireError(f"resend: expected [[a, b], ...] with 0 <= a <= b < {rounds}")
    return [(a, b) for a, b in m]


def awaiting(k: int, ids: list[int]) -> bytes:
    """The medium's answer to a resend request that names its open round k: the players
    whose message of round k has not come (a player stuck in its game, say)."""
    return pack([int(k), [int(i) for i in ids]])


def decode_awaiting(data: bytes, rounds: int, n: int) -> tuple[int, list[int]]:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 2 and _is_int(m[0]) and 0 <= m[0] < rounds
            and isinstance(m[1], list) and all(_is_int(i) and 1 <= i <= n for i in m[1])):
        raise WireError(f"awaiting: expected [k, [ids]] with 0 <= k < {rounds}, ids in 1..{n}")
    return m[0], list(m[1])


def history(closed: int, state_k: int, rx_bytes: list[bytes | None]) -> bytes:
    """Reply to player I: rounds 0..closed are recorded, its states up to state_k, and what
    the medium sent it each round (rx bytes, or None: nothing came)."""
    return pack([closed, state_k, rx_bytes])


def decode_history(data: bytes) -> tuple[int, int, list[bytes | None]]:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 3 and _is_int(m[0]) and _is_int(m[1])
            and isinstance(m[2], list) and len(m[2]) == m[0] + 1
            and all(r is None or isinstance(r, bytes) for r in m[2])):
        raise WireError("history: expected [closed, state_k, [rx bytes or None, ...]]")
    return m[0], m[1], m[2]


class Drops:
    """The messages one process dropped, per key and reason; reported in batches."""

    def __init__(self, run: str) -> None:
        self.prefix = key(run, "")
        self.total: dict[tuple[str, str], int] = {}
        self._new: dict[tuple[str, str], int] = {}
        self._keys: set[str] = set()  # the keys tallied (bounded: see `bounded`)
        self.bad = 0  # of the last take: drops other than late messages (worth a line)

    def count(self, topic: str, reason: str) -> None:
        topic = bounded(self._keys, topic.removeprefix(self.prefix))
        self._keys.add(topic)
        k = (topic, reason)
        self.total[k] = self.total.get(k, 0) + 1
        self._new[k] = self._new.get(k, 0) + 1

    def take(self) -> bytes | None:
        """The drops since the last take, as a drops message (None if there were none)."""
        if not self._new:
            return None
        self.bad = sum(c for (_, r), c in self._new.items() if r != LATE)
        out, self._new = [[k, r, c] for (k, r), c in self._new.items()], {}
        return drops(out)
