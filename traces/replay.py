"""`qnash replay`: put a recording back on the bus with its original timing, like `ros2 bag play`.

Each message goes out on its recorded key, at its recorded offset from the start of the
recording divided by the rate, in recorded order, as it was on the wire: the recorder keeps
player states as JSON (for Foxglove), replay sends them as the players did (msgpack). The
run's config is served as the coordinator served it, so a live subscriber (`qnash monitor`,
any Zenoh client) sees the run again.
"""

from __future__ import annotations

import time
from typing import Any

import zenoh

from qnash import wire

from .records import TraceError
from .trace import Msg, Trace


def patterns(trace: Trace, topics: list[str] | None) -> list[zenoh.KeyExpr] | None:
    """--topics as key expressions; each must match a recorded topic."""
    if not topics:
        return None
    out = []
    recorded = [c.topic for c in trace.channels.values()]
    for t in topics:
        try:
            ke = zenoh.KeyExpr(t)
        except zenoh.ZError:
            raise ValueError(f"--topics {t!r}: not a Zenoh key expression "
                             "(e.g. qnash/*/coordinator/**)") from None
        if not any(ke.intersects(zenoh.KeyExpr(r)) for r in recorded):
            raise ValueError(f"--topics {t!r}: matches none of the {len(recorded)} recorded topics")
        out.append(ke)
    return out


def live_here(session: zenoh.Session, run: str) -> bool:
    """Whether a process of `run` holds its liveliness token on this bus: a live run of the
    recording's name, which a replay (the same keys) would mix with its own messages."""
    try:
        replies = session.liveliness().get(wire.key(run, "alive", "**"), timeout=1.0)
        return any(r.ok is not None for r in replies)
    except zenoh.ZError:
        return False


def serve_config(session: zenoh.Session, trace: Trace) -> zenoh.Queryable[None] | None:
    """The config queryable, answered from the recording (players and monitors ask it)."""
    try:
        reply = wire.run_info(trace.config_text, trace.rounds, trace.mode, trace.game)
        key = wire.key(trace.run, "config")
    except TraceError:
        return None  # not a qnash recording: there is nothing to serve
    return session.declare_queryable(key, lambda q: q.reply(key, reply))


def on_the_wire(m: Msg) -> bytes:
    """The bytes as they travelled: a recorded JSON state back in its msgpack wire form."""
    if m.kind == "state" and m.data[:1] == b"{":
        try:
            st = wire.decode_state_record(m.data)
            return wire.state(*(st[f] for f in wire.STATE_FIELDS))
        except (wire.WireError, TypeError):
            pass  # not a state the recorder wrote: send it as it is
    return m.data


def replay(trace: Trace, session: zenoh.Session, rate: float = 1.0, loop: bool = False,
           start_offset: float = 0.0, topics: list[zenoh.KeyExpr] | None = None
           ) -> dict[str, Any]:
    """Publish the recording; returns {"messages", "passes", "wall_s", "rate", "behind_s",
    "span_s"}, all passes: behind_s, how far the publishing fell behind the recording's
    timing at most (this machine's pace, or the link's, caps the rate); span_s, what one
    pass takes at that rate.

    Timing is kept against the pass's start, so a late message does not delay the rest.
    With loop, it repeats until interrupted (KeyboardInterrupt then ends it cleanly).
    """
    pubs: dict[str, zenoh.Publisher] = {}
    wanted: dict[str, bool] = {}
    start = (trace.start_ns or 0) + int(start_offset * 1e9)
    sent, passes, t_begin = 0, 0, time.perf_counter()
    behind = span = 0.0
    try:
        while True:
            t0 = time.perf_counter()
            for m in trace.messages():
                if m.log_time < start:
                    continue
                ok = wanted.get(m.topic)
                if ok is None:
                    ke = zenoh.KeyExpr(m.topic)
                    ok = wanted[m.topic] = topics is None or any(p.intersects(ke) for p in topics)
                if not ok:
                    continue
                at = (m.log_time - start) / 1e9 / rate
                wait = t0 + at - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
                elif -wait > behind:
                    behind = -wait
                span = max(span, at)
                pub = pubs.get(m.topic)
                if pub is None:  # block rather than drop when the link is busy: all must arrive
                    pub = pubs[m.topic] = session.declare_publisher(
                        m.topic, congestion_control=zenoh.CongestionControl.BLOCK)
                pub.put(on_the_wire(m))
                sent += 1
            passes += 1
            if not loop:
                break
    except KeyboardInterrupt:
        if not loop:
            raise
    finally:
        for p in pubs.values():
            p.undeclare()  # type: ignore[no-untyped-call]  # unannotated in zenoh's stub
    return {"messages": sent, "passes": passes, "wall_s": time.perf_counter() - t_begin,
            "rate": rate, "behind_s": behind, "span_s": span}
