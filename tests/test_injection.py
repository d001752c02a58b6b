"""Bad messages injected into a running `qnash up` from an extra Zenoh session (issue: each
is dropped and counted per process, key and reason, in the trace and in the summary, no
process crashes, and the result stays identical to simulate).

Real processes, real Zenoh. Nothing injected is a well-formed message for the open round:
those are indistinguishable from the real ones on an open bus (`--secure` is what keeps
them out, see test_secure.py). A replayed old tick is injected too: it is well formed and
taken, and makes everyone resend what it sent last, which must change nothing either.
"""

from __future__ import annotations

import json
import re
import subprocess
import time

import msgpack
import pytest
import zenoh

from qnash import wire
from qnash.bus import open_session
from qnash.config import load
from tests.conftest import CONFIGS
from tests.emulation import (
    assert_same_result,
    messages,
    simulate,
    start,
    stop,
    summary_of,
    verify,
    wait_for,
)

# every test here injects into a real qnash up: not in `pytest -m "not slow"`
pytestmark = pytest.mark.slow

NODOS = CONFIGS / "paper-nodos.toml"
ROUNDS = 3000
RUN = "default"
CFG = load(NODOS)
N, R = CFG.n, CFG.algo.R
ZEROS = [0] * N
REASONS = {wire.MALFORMED, wire.OUT_OF_RANGE, wire.ID_MISMATCH, wire.STALE, wire.FUTURE,
           wire.DUPLICATE, wire.NON_NEIGHBOUR}
GARBAGE = [b"\xc1", b"\x93\x01", b"not msgpack at all \xff\xfe", b"\xdd\xff\xff\xff\xff"]


def k_(*parts) -> str:
    return wire.key(RUN, *parts)


class Injector:
    """A client session of the test's own: watches the rounds, the states and the drop
    reports go by, and puts whatever it is told to, counting what it expects dropped."""

    def __init__(self, endpoint: str):
        self.s = open_session(connect=[endpoint], wait_s=30)
        self.round, self.bundles = -1, {}
        self.batches: dict[int, bytes] = {}  # the first state batch of each player
        self.reported: dict[str, dict[tuple[str, str], int]] = {}  # who -> (key, reason) -> c
        self.expected: dict[str, dict[str, dict[str, int]]] = {}  # at -> key -> reason -> n
        self.subs = [
            self.s.declare_subscriber(wire.round_key(RUN), self._on_round),
            self.s.declare_subscriber(k_("coordinator", "state", "*"), self._on_state),
            self.s.declare_subscriber(k_("coordinator", "drops", "*"), self._on_drops),
        ]

    def _on_round(self, s) -> None:
        data = s.payload.to_bytes()
        k = wire.decode_round(data)[0]
        self.bundles.setdefault(k, data)
        self.round = max(self.round, k)

    def _on_state(self, s) -> None:
        i = int(str(s.key_expr).rsplit("/", 1)[1])
        self.batches.setdefault(i, s.payload.to_bytes())

    def _on_drops(self, s) -> None:
        who = str(s.key_expr).rsplit("/", 1)[1]
        try:
            entries = wire.decode_drops(s.payload.to_bytes())
        except wire.WireError:
            return  # one of ours
        d = self.reported.setdefault(who, {})
        for key, reason, c in entries:
            d[(key, reason)] = d.get((key, reason), 0) + c

    def put(self, at: str | None, key: str, data: bytes, reason: str | None = None,
            n: int = 1) -> None:
        """Put data on key; `at` (a process) should drop it n times for `reason`."""
        self.raw(key, data)
        if at:
            d = self.expected.setdefault(at, {}).setdefault(key.removeprefix(k_("")), {})
            d[reason] = d.get(reason, 0) + n

    def raw(self, key: str, data: bytes) -> None:
        # not to this session's own subscribers, which watch the real run
        self.s.put(key, data, allowed_destination=zenoh.Locality.REMOTE)

    def close(self) -> None:
        for sub in self.subs:
            sub.undeclare()
        self.s.close()


def inject(inj: Injector) -> None:
    J = "jammer"
    # -- the medium: players' integers and the clock
    for i in range(1, N + 1):
        tx = k_("medium", "tx", i)
        for g in GARBAGE:
            inj.put(J, tx, g, wire.MALFORMED)
        inj.put(J, tx, wire.tx(i, 0, ZEROS[:-1]), wire.MALFORMED)  # wrong length
        inj.put(J, tx, wire.tx(i, 0, ZEROS + [0]), wire.MALFORMED)
        inj.put(J, tx, wire.tx(i, 0, [True] + ZEROS[1:]), wire.MALFORMED)  # not integers
        inj.put(J, tx, wire.tx(i, 0, [0.5] + ZEROS[1:]), wire.MALFORMED)
        inj.put(J, tx, msgpack.packb([i, 0]), wire.MALFORMED)
        inj.put(J, tx, wire.tx(i % N + 1, inj.round, ZEROS), wire.ID_MISMATCH)  # another's id
        inj.put(J, tx, wire.tx(N + 4, 0, ZEROS), wire.ID_MISMATCH)  # nobody's
        inj.put(J, tx, wire.tx(i, 0, [R + 1] + ZEROS[1:]), wire.OUT_OF_RANGE)
        inj.put(J, tx, wire.tx(i, 0, ZEROS[1:] + [-2 ** 63]), wire.OUT_OF_RANGE)
        inj.put(J, tx, wire.tx(i, 0, ZEROS), wire.STALE)  # round 0, long closed
        inj.put(J, tx, wire.tx(i, -1, ZEROS), wire.STALE)
        inj.put(J, tx, wire.tx(i, 10 ** 6, ZEROS), wire.FUTURE)  # far ahead
        inj.put(J, tx, wire.tx(i, 2 ** 64 - 1, ZEROS), wire.FUTURE)
    inj.put(J, k_("medium", "bogus"), wire.tx(1, 0, ZEROS), wire.ID_MISMATCH)  # no player's key
    tick = k_("medium", "tick")
    for g in GARBAGE:
        inj.put(J, tick, g, wire.MALFORMED)
    inj.put(J, tick, wire.tick(-2), wire.MALFORMED)
    inj.put(J, tick, msgpack.packb([1, 2]), wire.MALFORMED)
    inj.put(J, tick, wire.tick(ROUNDS + 1), wire.OUT_OF_RANGE)  # `rounds` is the last one
    inj.put(J, tick, wire.tick(2 ** 40), wire.OUT_OF_RANGE)
    inj.put(None, tick, wire.tick(0))  # an old tick, replayed: the medium resends its last round

    # -- the players: deliveries and the clock
    for i in range(1, N + 1):
        who, rx, t = f"player{i}", k_("player", i, "rx"), k_("player", i, "tick")
        nbrs = CFG.graph.neighbour_ids(i)
        good = [[l, ZEROS] for l in nbrs]  # a bundle that would do, for the right round
        for g in GARBAGE:
            inj.put(who, rx, g, wire.MALFORMED)
        inj.put(who, rx, wire.rx(0, [[nbrs[0], ZEROS[1:]], [nbrs[1], ZEROS]]), wire.MALFORMED)
        inj.put(who, rx, wire.rx(0, [[nbrs[0], [None] * N], [nbrs[1], ZEROS]]), wire.MALFORMED)
        inj.put(who, rx, wire.rx(0, [[N + 1, ZEROS], [nbrs[1], ZEROS]]), wire.MALFORMED)
        inj.put(who, rx, msgpack.packb([-1, None]), wire.MALFORMED)
        inj.put(who, rx, wire.rx(0, [[nbrs[0], [R + 1] + ZEROS[1:]], [nbrs[1], ZEROS]]),
                wire.OUT_OF_RANGE)
        inj.put(who, rx, wire.rx(0, None), wire.STALE)
        inj.put(who, rx, wire.rx(0, good), wire.STALE)
        inj.put(who, rx, wire.rx(10 ** 6, None), wire.FUTURE)
        inj.put(who, rx, wire.rx(10 ** 6, good), wire.FUTURE)
        # the lockstep notice of a stretch of DoS, [k, None, count]: old, ahead, or spoilt
        inj.put(who, rx, wire.rx(0, None, 5), wire.STALE)
        inj.put(who, rx, wire.rx(10 ** 6, None, 2), wire.FUTURE)
        inj.put(who, rx, msgpack.packb([0, None, 0]), wire.MALFORMED)
        inj.put(who, rx, msgpack.packb([0, good, 2]), wire.MALFORMED)
        inj.put(who, k_("player", i, "bogus"), wire.rx(0, None), wire.MALFORMED)
        for g in GARBAGE:
            inj.put(who, t, g, wire.MALFORMED)
        inj.put(who, t, wire.tick(-2), wire.MALFORMED)
        inj.put(who, t, msgpack.packb([False]), wire.MALFORMED)
        inj.put(who, t, wire.tick(ROUNDS + 1), wire.OUT_OF_RANGE)
        inj.put(who, t, wire.tick(2 ** 64 - 1), wire.OUT_OF_RANGE)
        inj.put(None, t, wire.tick(0))  # replayed: it resends its message and its states

    # -- the coordinator: rounds, states, drop reports
    rk = wire.round_key(RUN)
    for g in GARBAGE:
        inj.put("coordinator", rk, g, wire.MALFORMED)
    old = inj.bundles[min(inj.bundles)]
    inj.put("coordinator", rk, old, wire.DUPLICATE)  # a round recorded long ago, again
    m = msgpack.unpackb(old)
    m[0] = ROUNDS - 1  # the last round: not started yet
    inj.put("coordinator", rk, msgpack.packb(m), wire.FUTURE)
    m[0] = ROUNDS
    inj.put("coordinator", rk, msgpack.packb(m), wire.OUT_OF_RANGE)
    inj.put("coordinator", rk, msgpack.packb(m[:4] + [2]), wire.MALFORMED)  # a stretch not jammed
    m[0], m[1] = ROUNDS - 1, wire.JAMMED
    inj.put("coordinator", rk, msgpack.packb(m[:4] + [2]), wire.OUT_OF_RANGE)  # past the end
    m[1] = 7
    inj.put("coordinator", rk, msgpack.packb(m), wire.MALFORMED)
    inj.put("coordinator", rk, msgpack.packb(m[:3]), wire.MALFORMED)
    for i in range(1, N + 1):
        sk = wire.state_key(RUN, i)
        for g in GARBAGE:
            inj.put("coordinator", sk, g, wire.MALFORMED)
        batch = inj.batches[i]
        j, entries = msgpack.unpackb(batch)
        assert j == i and entries
        inj.put("coordinator", sk, batch, wire.DUPLICATE, len(entries))  # all recorded already
        inj.put("coordinator", sk, wire.states(i % N + 1, entries), wire.ID_MISMATCH, len(entries))
        inj.put("coordinator", sk, wire.state(i % N + 1, *entries[0]), wire.ID_MISMATCH)
        last = [ROUNDS - 1] + entries[0][1:]
        inj.put("coordinator", sk, wire.states(i, [last]), wire.FUTURE)
        inj.put("coordinator", sk, wire.states(i, [[ROUNDS] + last[1:], [-1] + last[1:]]),
                wire.OUT_OF_RANGE, 2)
        inj.put("coordinator", sk, msgpack.packb([i, [[last[0], 1, 2, 3, 4, 5, 6]]]),
                wire.MALFORMED)  # integers where floats go
    for who in ("x", "jammer", "player2"):
        for data in (GARBAGE[0], msgpack.packb([["medium/tx/1", "stale", 0]]),
                     msgpack.packb([["medium/tx/1", "stale"]]), msgpack.packb({"a": 1})):
            inj.put("coordinator", k_("coordinator", "drops", who), data, wire.MALFORMED)
    inj.put("coordinator", k_("coordinator", "bogus"), GARBAGE[0], wire.MALFORMED)


def spray_non_neighbours(inj: Injector, i: int, timeout: float = 60) -> int:
    """Deliveries from a non-neighbour to player i for rounds r, r+1, ... from a round it has
    not passed yet: with the player's round somewhere in between, one of them is for its
    open round, and is dropped as non_neighbour (the others are stale or future). In chunks,
    until the player reports it. Returns how many were sent."""
    rx, who, sent = k_("player", i, "rx"), f"player{i}", 0
    stranger = next(l for l in range(1, N + 1)
                    if l != i and l - 1 not in CFG.graph.neighbours(i - 1))
    nbr = CFG.graph.neighbours(i - 1)[0] + 1
    deadline = time.monotonic() + timeout
    while not inj.reported.get(who, {}).get((f"player/{i}/rx", wire.NON_NEIGHBOUR)):
        assert time.monotonic() < deadline, f"{who} never reported a non_neighbour drop"
        start_k = max(inj.round, 0)
        for k in range(start_k, min(ROUNDS, start_k + 200)):
            inj.raw(rx, wire.rx(k, [[nbr, ZEROS], [stranger, ZEROS]]))
            sent += 1
        time.sleep(0.3)
    return sent


def traced_drops(path) -> dict:
    """{at: {key: {reason: count}}} from the trace's coordinator/drops/AT channels."""
    out: dict = {}
    prefix = k_("coordinator", "drops", "")
    for topic, enc, data in messages(path):
        if topic.startswith(prefix):
            assert enc == "msgpack"
            at = topic.removeprefix(prefix)
            for key, reason, c in wire.decode_drops(data):
                d = out.setdefault(at, {}).setdefault(key, {})
                d[reason] = d.get(reason, 0) + c
    return out


def test_bad_messages_injected_into_qnash_up_are_dropped_counted_and_change_nothing(tmp_path):
    out, log = tmp_path / "run.mcap", tmp_path / "up.log"
    log_f = open(log, "wb")
    up = start("up", NODOS, "--rounds", ROUNDS, "--json", "--out", out,
               stdout=subprocess.PIPE, stderr=log_f)
    procs, inj = [up], None
    try:
        m = wait_for(lambda: re.search(r"qnash up: router on (tcp/[\d.]+:\d+);", log.read_text()),
                     60, "qnash up's router line")
        endpoint = m.group(1)
        inj = Injector(endpoint)
        wait_for(lambda: inj.round >= 100 and len(inj.batches) == N, 120, "the run to be going")
        # a second jammer: refused, and the run goes on
        second = start("jammer", "--connect", endpoint, "--wait", "10",
                       stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        procs.append(second)
        assert inj.round < ROUNDS // 2, "the run is too far on to inject early"
        inject(inj)
        sprayed = {i: spray_non_neighbours(inj, i) for i in range(1, N + 1)}
        _, err = second.communicate(timeout=60)
        assert second.returncode == 2, err
        assert err.decode().strip().splitlines()[-1] == (
            "qnash: the jammer is already present in run 'default'; not starting a second one")
        stdout, _ = up.communicate(timeout=600)
    finally:
        if inj:
            inj.close()
        stop(procs)
        log_f.close()
    assert up.returncode == 0, log.read_text()[-3000:]
    res = json.loads(stdout.decode().strip().splitlines()[-1])
    assert res["exit_codes"] and all(c == 0 for c in res["exit_codes"].values()), res["exit_codes"]
    assert_same_result(res, simulate(NODOS, ROUNDS))
    assert res["decisions"] == {"delivered": ROUNDS, "jammed": 0, "incomplete": 0}
    v = verify(out)
    assert v.returncode == 0, v.stdout + v.stderr

    dropped = res["dropped"]
    # every process dropped what it was sent, per key and reason
    exact = {wire.MALFORMED, wire.OUT_OF_RANGE, wire.ID_MISMATCH}  # nothing real makes these
    for at, keys in inj.expected.items():
        for key, reasons in keys.items():
            for reason, n in reasons.items():
                got = dropped.get(at, {}).get(key, {}).get(reason, 0)
                if reason in exact or (reason == wire.FUTURE and not key.endswith("/rx")):
                    assert got == n, (at, key, reason, got, n)
                else:  # the replayed ticks' resends, the sprays: more stale, duplicate, future
                    assert got >= n, (at, key, reason, got, n)
    for i in range(1, N + 1):
        rx = dropped[f"player{i}"][f"player/{i}/rx"]
        assert rx.get(wire.NON_NEIGHBOUR, 0) >= 1, rx
        # every sprayed delivery is dropped: stale, future, or from a non-neighbour
        assert (rx[wire.STALE] + rx[wire.FUTURE] + rx[wire.NON_NEIGHBOUR]
                >= sprayed[i] + inj.expected[f"player{i}"][f"player/{i}/rx"][wire.STALE]
                + inj.expected[f"player{i}"][f"player/{i}/rx"][wire.FUTURE]), rx
    assert dropped["jammer"]["medium/tick"] == {wire.MALFORMED: len(GARBAGE) + 2,
                                                wire.OUT_OF_RANGE: 2}
    # the injected duplicate round is dropped; the medium's resend of its last round on
    # the replayed old tick goes to the players alone (their stale drops above), since the
    # recorder asks the medium itself for any round it lacks
    assert dropped["coordinator"]["coordinator/round"][wire.DUPLICATE] >= 1
    # only the keys something was injected on (or resent to) have drops; reasons are known
    for at, keys in dropped.items():
        assert at in inj.expected, at
        for key, reasons in keys.items():
            assert key in inj.expected[at], (at, key)
            assert set(reasons) <= REASONS, reasons
    # in the trace: the drops channels hold exactly what the summary says, as does its copy
    assert traced_drops(out) == dropped
    assert summary_of(out)["dropped"] == dropped
    topics = {t for t, _, _ in messages(out)}
    assert {k_("coordinator", "drops", w) for w in ["coordinator", "jammer"]
            + [f"player{i}" for i in range(1, N + 1)]} <= topics
    # and nothing injected was recorded as the run's: one message per round on each channel
    counts: dict[str, int] = {}
    for t, _, _ in messages(out):
        counts[t] = counts.get(t, 0) + 1
    for i in range(1, N + 1):
        for key in (wire.tx_key(RUN, i), wire.rx_key(RUN, i), wire.state_key(RUN, i)):
            assert counts[key] == ROUNDS, (key, counts[key])
    assert counts[wire.round_key(RUN)] == ROUNDS
