"""The wire: key expressions and msgpack message layouts. Only integers travel to players.

Keys are grouped by their reader, so that every process reads all of a round through one
FIFO subscriber (ordered per sender, and no Python callback on the hot path):

  qnash/RUN/config                 queryable (coordinator): {"toml", "rounds", "mode"}
  qnash/RUN/medium/tx/I            player I -> medium: [I, k, [Q_1 .. Q_N]]
  qnash/RUN/medium/tick            coordinator -> medium: [k]
  qnash/RUN/player/I/rx            medium -> player I: [k, [[l, [Q_1 .. Q_N]], ...]], its
                                   neighbours' messages, or [k, None]: round k is over and
                                   nothing came (DoS)
  qnash/RUN/player/I/tick          coordinator -> player I: [k]
                                   A tick [k] lets rounds up to k start; [-1] means stop.
  qnash/RUN/coordinator/round      medium -> coordinator: [k, decision]: 0 delivered,
                                   1 jammed by the schedule, 2 dropped as incomplete
  qnash/RUN/coordinator/state/I    player I -> coordinator, after round k:
                                   [I, k, x_i, theta, successes, max|Q_x|, max|Q_y|, saturations]
  qnash/RUN/alive/ROLE             liveliness tokens: player/I, jammer, coordinator

Player ids on the wire are 1-based, as in configs and the paper.
"""

from __future__ import annotations

import msgpack

STOP = -1
DELIVERED, JAMMED, INCOMPLETE = 0, 1, 2
DECISIONS = {DELIVERED: "delivered", JAMMED: "jammed", INCOMPLETE: "incomplete"}


class WireError(ValueError):
    """A malformed bus message."""


def key(run: str, *parts) -> str:
    return "/".join(["qnash", run, *map(str, parts)])


def tx_key(run, i):
    return key(run, "medium", "tx", i)


def rx_key(run, i):
    return key(run, "player", i, "rx")


def tick_keys(run, n):
    """The clock's addressees: the medium, then every player."""
    return [key(run, "medium", "tick")] + [key(run, "player", i, "tick") for i in range(1, n + 1)]


def round_key(run):
    return key(run, "coordinator", "round")


def state_key(run, i):
    return key(run, "coordinator", "state", i)


def kind_of(topic: str) -> str:
    """tx | rx | tick | round | state, from a key of this run ('' for others)."""
    parts = topic.split("/")
    if len(parts) < 4:
        return ""
    last = parts[-1] if parts[-1] in ("tx", "rx", "tick", "round", "state") else parts[-2]
    return last if last in ("tx", "rx", "tick", "round", "state") else ""


pack = msgpack.Packer(use_bin_type=True).pack


def unpack(data: bytes):
    try:
        return msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several types for bad input
        raise WireError(f"not msgpack ({type(e).__name__})") from None


def _int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def tx(i: int, k: int, q) -> bytes:
    return pack([i, k, q])


def decode_tx(data: bytes, n: int, R: int) -> tuple[int, int, list[int]]:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 3 and _int(m[0]) and _int(m[1])
            and isinstance(m[2], list)):
        raise WireError("tx: expected [id, k, [N integers]]")
    i, k, q = m
    if not 1 <= i <= n:
        raise WireError(f"tx: id {i} outside 1..{n}")
    if k < 0:
        raise WireError(f"tx: round {k} < 0")
    if len(q) != n or not all(_int(v) and -R <= v <= R for v in q):
        raise WireError(f"tx: expected {n} integers within [-{R}, {R}]")
    return i, k, q


def rx(k: int, bundle) -> bytes:
    return pack([k, bundle])


def decode_rx(data: bytes, n: int, R: int) -> tuple[int, list | None]:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 2 and _int(m[0]) and m[0] >= 0):
        raise WireError("rx: expected [k, bundle or None]")
    k, b = m
    if b is None:
        return k, None
    if not isinstance(b, list):
        raise WireError("rx: bundle must be a list of [l, [N integers]]")
    for e in b:
        if not (isinstance(e, list) and len(e) == 2 and _int(e[0]) and 1 <= e[0] <= n
                and isinstance(e[1], list) and len(e[1]) == n
                and all(_int(v) and -R <= v <= R for v in e[1])):
            raise WireError(f"rx: bundle entry must be [l in 1..{n}, {n} integers within +-{R}]")
    return k, b


def tick(k: int) -> bytes:
    return pack([k])


def decode_tick(data: bytes) -> int:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 1 and _int(m[0]) and m[0] >= STOP):
        raise WireError("tick: expected [k]")
    return m[0]


def round_(k: int, decision: int) -> bytes:
    return pack([k, decision])


def decode_round(data: bytes) -> tuple[int, int]:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == 2 and _int(m[0]) and m[1] in DECISIONS):
        raise WireError("round: expected [k, decision]")
    return m[0], m[1]


STATE_FIELDS = ("id", "k", "x", "theta", "successes", "max_abs_q_x", "max_abs_q_y", "saturations")


def state(i, k, x, theta, successes, mqx, mqy, sat) -> bytes:
    return pack([i, k, float(x), float(theta), int(successes), int(mqx), int(mqy), int(sat)])


def decode_state(data: bytes) -> dict:
    m = unpack(data)
    if not (isinstance(m, list) and len(m) == len(STATE_FIELDS) and all(_int(m[j]) for j in (0, 1, 4, 5, 6, 7))
            and all(isinstance(m[j], float) for j in (2, 3))):
        raise WireError("state: expected " + str(list(STATE_FIELDS)))
    return dict(zip(STATE_FIELDS, m))
