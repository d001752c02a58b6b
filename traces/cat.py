"""`qnash cat`: every message of a recording, one line each, decoded (like `mcap cat` and
`ros2 topic echo`), in file order, streamed: the lines are written in batches as the file is
read, never all held.

A line is `SECONDS  TOPIC  VALUE` (seconds since the recording's first message; the value
is the message decoded, msgpack or JSON as its channel's message_encoding says, written as
one line of JSON text), or with --json one JSON object: {"log_time_ns", "topic",
"sequence", "data"}. Bytes inside a msgpack message are `"<N bytes>"` in the first form
(a line stays a line), their hex in the second (nothing lost). A message that does not
decode is still a line: its raw bytes in hex, marked (`!undecoded (why) HEX`; in --json,
"data" null, "undecoded" the hex and "error" why).

--topic takes Zenoh key expressions (`*` one chunk, `**` any number of chunks, `$*` part
of one), checked by zenoh itself, as `replay --topics` does.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Iterable, Sequence
from typing import Any, NamedTuple

import msgpack

from qnash.recording import CONFIG, SUMMARY

from .records import Damage
from .trace import Trace

BATCH = 1000  # lines a write
SHAPES = 8  # topic shapes named when --topic matches nothing


class CatError(ValueError):
    """A --topic that is not a key expression, or that matches no topic: str() is one line."""


class Done(NamedTuple):
    """What cat printed: messages; of how many the file's summary counts on those topics
    (None: it has none, a killed writer's file); what did not read (reading went on after
    each); whether the file lacks its footer (cut short, or still being written); whether
    --topic chose the topics."""
    messages: int
    counted: int | None
    damage: list[Damage]
    cut_short: bool
    chosen: bool = False


def topics(trace: Trace, exprs: Sequence[str] | None) -> set[str]:
    """The recorded topics that the key expressions select (None or empty: every topic). A
    recorded topic given as it is selects itself, a key or not (another tool's `/tf`); any
    other expression must be a Zenoh key expression that matches a recorded topic."""
    recorded = {c.topic for c in trace.channels.values()}
    if not exprs:
        return recorded
    import zenoh

    keys: dict[str, zenoh.KeyExpr] = {}
    for t in recorded:
        try:
            keys[t] = zenoh.KeyExpr(t)
        except zenoh.ZError:
            pass  # matched only by its own name
    out: set[str] = set()
    for e in exprs:
        if e in recorded:
            out.add(e)
            continue
        if not e:
            raise CatError("--topic '': empty, not a key expression (e.g. 'qnash/*/medium/**')")
        try:
            ke = zenoh.KeyExpr(e)
        except zenoh.ZError as err:
            m = re.search(r"`: (.*?)(?: at \S+:\d+)?\.?$", str(err))
            why = f" ({m.group(1)})" if m else ""
            raise CatError(f"--topic {e!r}: not a Zenoh key expression{why}; e.g. "
                           "'qnash/*/coordinator/state/*', '**/rx'") from None
        got = {t for t, k in keys.items() if ke.includes(k)}
        if not got:
            shapes = shape(recorded)
            named = ", ".join(shapes[:SHAPES]) + (", ..." if len(shapes) > SHAPES else "")
            raise CatError(f"--topic {e!r}: matches none of the {len(recorded)} topics of "
                           f"{trace.path}" + (f" ({named})" if named else ""))
        out |= got
    return out


def shape(recorded: Iterable[str]) -> list[str]:
    """The topics with each all-digit chunk (a player id) as `*`: key expressions for them."""
    return sorted({"/".join("*" if c.isdigit() else c for c in t.split("/")) for t in recorded})


def _short(o: object) -> object:
    """json.dumps' default= for the human form: bytes as a placeholder."""
    if isinstance(o, (bytes, bytearray, memoryview)):
        return f"<{len(o)} byte{'s' if len(o) != 1 else ''}>"
    return repr(o)  # anything else msgpack makes (its Timestamp)


def _hex(o: object) -> object:
    """json.dumps' default= for --json: bytes as their hex."""
    if isinstance(o, (bytes, bytearray, memoryview)):
        return bytes(o).hex()
    return repr(o)


def _plain(v: Any, by: Callable[[object], object], finite: bool) -> Any:
    """v with what json.dumps refuses made JSON: keys other than str, int, float, bool and
    None as text (bytes by `by`), and with `finite` an infinite or NaN float as null."""
    if isinstance(v, float):
        return None if finite and not math.isfinite(v) else v
    if isinstance(v, dict):
        return {_key(k, by): _plain(x, by, finite) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x, by, finite) for x in v]
    return v


def _key(k: object, by: Callable[[object], object]) -> object:
    """A map's key as json.dumps takes it, in either form: str, int, bool, None or a finite
    float as it is, bytes by `by`, anything else as text."""
    if k is None or isinstance(k, (str, int, bool)) or (isinstance(k, float)
                                                       and math.isfinite(k)):
        return k
    return str(by(k) if isinstance(k, (bytes, bytearray, memoryview)) else k)


def _encoder(default: Callable[[object], object], allow_nan: bool) -> Callable[[Any], str]:
    """json.dumps(v, default=default, allow_nan=allow_nan), its encoder made once (dumps
    makes one on each call with these arguments: ~3 times the cost of encoding a round's
    message)."""
    return json.JSONEncoder(default=default, allow_nan=allow_nan, check_circular=False).encode


_ENCODE = {False: _encoder(_short, True), True: _encoder(_hex, False)}


def render(v: Any, as_json: bool) -> str:
    """v as one line of JSON text: bytes as `"<N bytes>"` (human) or hex (as_json); for
    as_json strict JSON (an infinite or NaN float is null, as in every --json of qnash)."""
    try:
        return _ENCODE[as_json](v)
    except (TypeError, ValueError):  # a key json.dumps refuses, or NaN in --json
        by = _hex if as_json else _short
        return json.dumps(_plain(v, by, as_json), default=by, allow_nan=not as_json)


def value(encoding: str, data: bytes, as_json: bool) -> tuple[str | None, str | None]:
    """(the message decoded, as one line of JSON text (render), None), or (None, why it
    does not decode). A JSON message that is one line of ASCII (as the recorder writes them)
    is its own text once it parses (in --json, unless it holds NaN or Infinity)."""
    try:
        if encoding == "msgpack":
            v = msgpack.unpackb(data, raw=False, strict_map_key=False)
        elif encoding == "json":
            text = data.decode("utf-8")  # what MCAP's json encoding is
            v = json.loads(text)
            if (text.isascii() and "\n" not in text and "\r" not in text
                    and not (as_json and ("NaN" in text or "Infinity" in text))):
                return text.strip(), None
        else:
            return None, f"encoding {encoding or 'none'!r}: not decoded"
        return render(v, as_json), None
    except RecursionError:
        return None, f"not {encoding}: nested too deep"
    except Exception as e:  # noqa: BLE001 (msgpack raises several types for bad input)
        return None, f"not {encoding}: {type(e).__name__}"


def cat(trace: Trace, write: Callable[[str], object], exprs: Sequence[str] | None = None,
        as_json: bool = False, batch: int = BATCH) -> Done:
    """Write each message of the topics `exprs` select (CatError if one selects none), in
    file order, one line each, `batch` lines a write. A damaged part of the file is skipped
    and reading goes on after it (Done.damage says what)."""
    chosen = topics(trace, exprs)
    encoding: dict[str, str] = {}
    for c in sorted(trace.channels.values(), key=lambda c: c.id):
        encoding.setdefault(c.topic, c.message_encoding)
    base = trace.start_ns or 0
    width = max((len(t) for t in chosen), default=0)
    secs = len(f"{trace.duration_s:.6f}")
    # per topic, what starts its lines: the topic padded, or its JSON string
    head = {t: (json.dumps(t) if as_json else f"{t:<{width}}") for t in chosen}
    skipped: list[Damage] = []
    lines: list[str] = []
    n = 0
    for m in trace.messages(skipped=skipped):
        h = head.get(m.topic)
        if h is None:
            continue
        v, why = value(encoding.get(m.topic, ""), m.data, as_json)
        if as_json:
            body = (f'"data": {v}' if why is None else
                    f'"data": null, "undecoded": "{m.data.hex()}", "error": {json.dumps(why)}')
            lines.append(f'{{"log_time_ns": {m.log_time}, "topic": {h}, '
                         f'"sequence": {m.sequence}, {body}}}')
        else:
            shown = v if why is None else f"!undecoded ({why}) {m.data.hex()}"
            lines.append(f"{(m.log_time - base) / 1e9:{secs}.6f}  {h}  {shown}")
        n += 1
        if len(lines) >= batch:
            write("\n".join(lines) + "\n")
            lines.clear()
    if lines:
        write("\n".join(lines) + "\n")
    counted = (sum(k for cid, k in trace.counts.items()
                   if cid in trace.channels and trace.channels[cid].topic in chosen)
               if trace.complete else None)
    return Done(n, counted, skipped, not trace.complete, bool(exprs))


def note(trace: Trace, done: Done) -> str | None:
    """What to say after the lines, in one line (None: nothing): where the file was damaged
    (what was skipped), or that it was cut short (no footer, or a run with no summary)."""
    n = done.messages
    held = f"{n} message{'s' if n != 1 else ''}" + (" of those topics" if done.chosen else "")
    if done.damage:
        d = done.damage[0]
        more = len(done.damage) - 1
        what = (f"damaged at byte {d.start} ({d.why})" + ("" if d.kind != "skipped" else
                f": bytes {d.start}..{d.end} skipped") + (f", and {more} more damaged part"
                                                          f"{'s' if more != 1 else ''}"
                                                          if more else ""))
        of = (f" of the {done.counted} its summary counts" if done.counted is not None
              and done.counted != n else "")
        return f"{trace.path}: {what}; printed {held}{of}"
    if done.cut_short:
        return (f"{trace.path}: cut short (no footer: its writer was killed, or is still "
                f"writing; run `qnash recover`): printed the {held} it holds")
    if CONFIG in trace.metadata and SUMMARY not in trace.metadata:
        return f"{trace.path}: the run was cut short (no summary): printed the {held} it holds"
    return None
