"""Bad bus messages, in process (issue: malformed, wrong type or length, out of range, wrong or
stale round, wrong id, non-neighbour, duplicate): random and mutated messages fed to the
player's, the jammer's and the coordinator's decoders.

Whatever arrives, no exception escapes. A message invalid by construction is dropped and
counted (per key and reason), changes no state, and the run then ends exactly as it would
have without it (bit for bit). Random input that happens to be valid is allowed to be
accepted: then only "no exception, and a valid decode" is claimed.

The run is played in memory: real `PlayerNode`s and a real `Medium` against each other,
their messages delivered in FIFO order, the test being the lockstep clock.
"""

from __future__ import annotations

import copy
import json
from collections import deque
from functools import lru_cache

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from qnash import wire
from qnash.config import load, parse
from qnash.coordinator.history import History
from qnash.coordinator.node import CoordinatorNode, Publish
from qnash.coordinator.process import Carrier
from qnash.coordinator.recorder import Recorder
from qnash.jammer.medium import Medium
from qnash.players.process import PlayerNode
from qnash.simulator.simulate import simulate as simulate_in_process
from tests.conftest import CONFIGS
from tests.emulation import messages

RUN = "fuzz"
ROUNDS = 16
WINDOW = 4
NODOS = load(CONFIGS / "paper-nodos.toml")
# rounds 8..11 jammed by the schedule: [k, None] deliveries are part of the valid traffic
DOS = parse((CONFIGS / "paper-nodos.toml").read_text().replace(
    'kind = "none"', 'kind = "intervals"\nintervals = [[0.08, 0.04]]', 1), "dos.toml")
CFGS = {"nodos": NODOS, "dos": DOS}
N, R = NODOS.n, NODOS.algo.R
PREFIX = wire.key(RUN, "")
FUZZ = settings(max_examples=100, deadline=None, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])


def short(topic: str) -> str:
    return topic.removeprefix(PREFIX)


def span(bundle: bytes) -> tuple[int, int, int]:
    """(first round, decision, count of rounds) of a medium's bundle; in lockstep a stretch
    of DoS is closed in one bundle."""
    d = wire.decode_bundle(bundle, N)
    return d[0], d[1], d[4] if len(d) > 4 else 1


def codes_of(bundles: dict[int, bytes]) -> list[int]:
    """The decision of every round, stretches expanded; each round closed exactly once."""
    out: dict[int, int] = {}
    for b in bundles.values():
        k, code, count = span(b)
        for j in range(k, k + count):
            assert j not in out
            out[j] = code
    assert sorted(out) == list(range(len(out)))
    return [out[j] for j in range(len(out))]


# -- the run in memory ------------------------------------------------------------------------

class Net:
    """N PlayerNodes and a Medium against each other, messages in FIFO order; the net is the
    lockstep clock (grants of WINDOW rounds ahead of the last closed round)."""

    def __init__(self, cfg, rounds: int = ROUNDS):
        self.cfg, self.rounds, self.n = cfg, rounds, cfg.n
        self.players = {i: PlayerNode(cfg, rounds, i, RUN) for i in range(1, cfg.n + 1)}
        self.medium = Medium(cfg, rounds, RUN, realtime=False)
        self.queue: deque[tuple[str, bytes]] = deque()
        self.bundles: dict[int, bytes] = {}  # what the medium closed, by first round
        self.states: dict[tuple[int, int], list] = {}  # (i, k) -> state entry
        self.batches: list[tuple[int, bytes]] = []  # the state messages, as sent
        self.rx: dict[int, list[bytes]] = {i: [] for i in self.players}  # delivered to i
        self.closed, self.granted = -1, -1
        self.last_closed, self.last_report = None, None  # the medium's, for its last message
        self.grant(min(rounds - 1, WINDOW - 1))

    def grant(self, g: int) -> None:
        self.granted = g
        for k in wire.tick_keys(RUN, self.n):
            self.queue.append((k, wire.tick(g)))

    def node_of(self, topic: str):
        parts = short(topic).split("/")
        if parts[0] == "medium":
            return self.medium
        return self.players[int(parts[1])]

    def deliver(self, topic: str, data: bytes) -> bool:
        """Hand one message to its reader and route what comes out; False: it stopped."""
        node = self.node_of(topic)
        if node is self.medium:
            closed = self.medium.on_message(topic, data)
            if closed is None:
                return False
            for c in closed:
                if c.k in self.bundles:
                    assert self.bundles[c.k] == c.bundle  # a resend: the same bytes
                self.bundles[c.k] = c.bundle
                k, _, count = span(c.bundle)
                assert k == c.k
                for i, r in enumerate(c.rx, start=1):
                    self.queue.append((wire.rx_key(RUN, i), r))
                self.closed = max(self.closed, k + count - 1)
            if self.granted < self.rounds - 1 and self.closed + WINDOW // 2 >= self.granted:
                self.grant(min(self.rounds - 1, self.closed + WINDOW))
            self.last_closed = closed
            d = self.medium.drops.take()  # what the jammer would report
            self.last_report = wire.decode_drops(d) if d is not None else None
            return True
        out = node.on_message(topic, data)
        if out is None:
            return False
        if topic == node.rx_key:
            self.rx[node.i].append(data)
        for kind, b in out:
            assert kind in ("tx", "state", "drops"), kind
            if kind == "tx":
                self.queue.append((wire.tx_key(RUN, node.i), b))
            elif kind == "state":
                self.batches.append((node.i, b))
                for st_ in wire.decode_states(b):
                    assert st_["id"] == node.i
                    entry = [st_[f] for f in wire.STATE_FIELDS[1:]]
                    key = (node.i, st_["k"])
                    assert self.states.setdefault(key, entry) == entry  # a resend is the same
            else:
                wire.decode_drops(b)
        return True

    def run(self, steps: int | None = None) -> None:
        while self.queue and (steps is None or steps > 0):
            assert self.deliver(*self.queue.popleft())
            if steps is not None:
                steps -= 1

    def finish(self) -> None:
        self.run()
        assert self.medium.k == self.rounds
        assert all(p.k == self.rounds for p in self.players.values())
        assert len(codes_of(self.bundles)) == self.rounds


def result(net: Net) -> dict:
    """The end of a run, for a bit-for-bit comparison."""
    out = {"bundles": dict(net.bundles), "states": dict(net.states), "medium_k": net.medium.k}
    for i, p in net.players.items():
        me = p.me
        out[i] = {"k": me.k, "theta": me._theta, "successes": me._successes,
                  "s": me.s.copy(), "zhat": me.zhat.copy(), "Z": me.Z.copy(), "E": me._decoders.copy(),
                  "maxq": me._maxq.copy(), "sat": me._enc.sat.copy(), "x": me.x,
                  "saturations": me.saturations, "max_abs_q_x": me.max_abs_q_x,
                  "max_abs_q_y": me.max_abs_q_y}
    return out


def assert_same(a, b, where="") -> None:
    """== everywhere; arrays compared bit for bit (dtype, shape and bytes)."""
    if isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray), where
        assert a.dtype == b.dtype and a.shape == b.shape, where
        # NaN is NaN (scratch buffers start uninitialised): equal bytes is the test
        assert a.tobytes() == b.tobytes(), where
        assert np.array_equal(a, b, equal_nan=a.dtype.kind in "fc"), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), (where, set(a) ^ set(b))
        for k in a:
            assert_same(a[k], b[k], f"{where}/{k}")
    elif isinstance(a, float):
        assert isinstance(b, float) and (a == b or (a != a and b != b)), (where, a, b)
        assert np.float64(a).tobytes() == np.float64(b).tobytes(), (where, a, b)
    else:
        assert a == b, (where, a, b)


@lru_cache(maxsize=None)
def reference(name: str) -> dict:
    net = Net(CFGS[name])
    net.finish()
    return result(net)


def snapshot(node) -> dict:
    """Everything a message could change: every array and number of the node's Players (its
    scratch buffers too), its encoder's, and the node's own bookkeeping."""
    if isinstance(node, Medium):
        return {"k": node.k, "ticked": node.ticked, "last": copy.deepcopy(node.last),
                "got": copy.deepcopy(node.got)}
    out = {"granted": node.granted, "sent": node.sent, "states": copy.deepcopy(node._states),
           "batch_t": node._batch_t}
    for owner, obj in (("me", node.me), ("enc", node.me._enc)):
        for name, v in vars(obj).items():
            if isinstance(v, np.ndarray):
                out[f"{owner}.{name}"] = v.copy()
            elif isinstance(v, (int, float, bool)):
                out[f"{owner}.{name}"] = v
    return out


def new_drops(before: dict, after: dict) -> dict:
    return {k: c - before.get(k, 0) for k, c in after.items() if c != before.get(k, 0)}


def targets(net: Net) -> list[str]:
    """Every key a node of the net reads, and a stray key under each subscription."""
    keys = [wire.tx_key(RUN, i) for i in range(1, N + 1)] + [wire.key(RUN, "medium", "tick"),
                                                             wire.key(RUN, "medium", "x", "y")]
    for i in range(1, N + 1):
        keys += [wire.rx_key(RUN, i), wire.key(RUN, "player", i, "tick"),
                 wire.key(RUN, "player", i, "bogus")]
    return keys


def feed(net: Net, topic: str, data: bytes):
    """Deliver one foreign message; (dropped {(key, reason): count}, stopped?). A dropped
    message must be counted once, for its key, be reported at once, and change nothing."""
    node = net.node_of(topic)
    before_drops = dict(node.drops.total)
    before = snapshot(node)
    if node is net.medium:
        closed_before = dict(net.bundles)
        ok = net.deliver(topic, data)
    else:
        out = node.on_message(topic, data)
        ok = out is not None
        if ok:
            # route what came out (a resend after a repeated tick, say) like any output
            net.queue.extendleft(reversed([(wire.tx_key(RUN, node.i), b) for kind, b in out
                                           if kind == "tx"]))
            for kind, b in out:
                if kind == "state":
                    for st_ in wire.decode_states(b):
                        entry = [st_[f] for f in wire.STATE_FIELDS[1:]]
                        assert net.states.setdefault((node.i, st_["k"]), entry) == entry
            if topic == node.rx_key and node.k != before["me.k"]:
                net.rx[node.i].append(data)
    dropped = new_drops(before_drops, node.drops.total)
    if dropped:
        assert len(dropped) == 1 and list(dropped.values()) == [1], dropped
        ((key, reason),) = dropped
        assert key == short(topic) and reason in REASONS, dropped
        assert_same(snapshot(node), before, "state after a dropped message")
        if node is net.medium:
            # it closes nothing, and the drop is reported at once
            assert net.last_closed == [] and net.bundles == closed_before
            assert net.last_report == [(key, reason, 1)]
        else:
            # the drop is reported at once, and nothing else is sent
            assert [kind for kind, _ in out] == ["drops"], out
            assert wire.decode_drops(out[0][1]) == [(key, reason, 1)]
    return dropped, not ok


REASONS = {wire.MALFORMED, wire.OUT_OF_RANGE, wire.ID_MISMATCH, wire.STALE, wire.FUTURE,
           wire.DUPLICATE, wire.NON_NEIGHBOUR}


# -- strategies -------------------------------------------------------------------------------

# integers a decoder must tell apart: small ones, rounds, ids, the range's edges, 64-bit ends
INTS = st.one_of(st.integers(-3, ROUNDS + 3), st.sampled_from([R, R + 1, -R, -R - 1]),
                 st.integers(-2 ** 63, 2 ** 64 - 1))
SCALARS = st.one_of(st.none(), st.booleans(), INTS, st.floats(), st.text(max_size=8),
                    st.binary(max_size=8))
OBJECTS = st.recursive(SCALARS, lambda c: st.one_of(
    st.lists(c, max_size=N + 2), st.dictionaries(st.one_of(st.text(max_size=4), INTS), c,
                                                 max_size=3)), max_leaves=24)
# shaped like a message, with arbitrary contents: more of them reach the checks past the shape
SHAPED = st.one_of(
    st.tuples(INTS, INTS, st.lists(INTS, min_size=N - 1, max_size=N + 1)).map(list),  # tx
    st.tuples(INTS, st.one_of(st.none(), st.lists(st.tuples(INTS, st.lists(
        INTS, min_size=N - 1, max_size=N + 1)).map(list), max_size=3))).map(list),  # rx
    st.lists(INTS, min_size=0, max_size=2),  # tick
)


def packed(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


ARBITRARY = st.one_of(st.binary(max_size=80), OBJECTS.map(packed), SHAPED.map(packed),
                      # a valid message's bytes, cut or with a byte flipped
                      st.tuples(st.sampled_from([wire.tx(1, 0, [0] * N), wire.rx(3, None),
                                                 wire.tick(5)]), st.integers(0, 40),
                                st.integers(0, 255)).map(
                          lambda t: t[0][:t[1]] if t[1] < len(t[0]) else
                          t[0][:t[1] % len(t[0])] + bytes([t[2]]) + t[0][t[1] % len(t[0]) + 1:]))

IN_RANGE = st.integers(-R, R)
OUT_RANGE = st.one_of(st.integers(R + 1, 2 ** 64 - 1), st.integers(-2 ** 63, -R - 1))
NOT_INT = st.one_of(st.booleans(), st.floats(), st.none(), st.text(max_size=3),
                    st.binary(max_size=3), st.lists(st.integers(-9, 9), max_size=2))


def vector(draw) -> list[int]:
    return draw(st.lists(IN_RANGE, min_size=N, max_size=N))


def spoil(draw, q: list) -> tuple[list, str]:
    """q, made invalid: its length, a type, or an integer outside [-R, R]."""
    how = draw(st.sampled_from(["short", "long", "type", "range"]))
    q = list(q)
    if how == "short":
        return q[:draw(st.integers(0, len(q) - 1))], wire.MALFORMED
    if how == "long":
        return q + draw(st.lists(IN_RANGE, min_size=1, max_size=3)), wire.MALFORMED
    j = draw(st.integers(0, len(q) - 1))
    if how == "type":
        q[j] = draw(NOT_INT)
        return q, wire.MALFORMED
    q[j] = draw(OUT_RANGE)
    return q, wire.OUT_OF_RANGE


def bad_tick(draw, rounds: int) -> tuple[bytes, str]:
    """A tick that is not one: beyond the run, below STOP, another type, another shape."""
    how = draw(st.sampled_from(["beyond", "below", "type", "shape", "garbage"]))
    if how == "beyond":
        return wire.tick(draw(st.integers(rounds + 1, 2 ** 64 - 1))), wire.OUT_OF_RANGE
    if how == "below":
        return wire.tick(draw(st.integers(-2 ** 63, -2))), wire.MALFORMED
    if how == "type":
        return packed([draw(NOT_INT)]), wire.MALFORMED
    if how == "shape":
        return packed(draw(st.one_of(st.lists(st.integers(0, rounds - 1), min_size=2, max_size=3),
                                     st.just([]), st.integers(0, rounds - 1),
                                     st.dictionaries(st.text(max_size=2), INTS, max_size=2),
                                     ))), wire.MALFORMED
    return draw(st.binary(min_size=1).filter(_not_msgpack)), wire.MALFORMED


def _not_msgpack(b: bytes) -> bool:
    try:
        wire.unpack(b)
    except wire.WireError:
        return True
    return False


def medium_mutation(draw, net: Net, topic: str) -> tuple[bytes, str]:
    m = net.medium
    if topic == m.tick_key:
        return bad_tick(draw, net.rounds)
    K = m.k
    i = int(short(topic).split("/")[-1]) if topic in m.tx_keys else draw(st.integers(1, N))
    stray = topic not in m.tx_keys
    kinds = ["vector", "id", "stale", "future", "shape", "types", "garbage"]
    if i in m.got and not stray:
        kinds.append("duplicate")
    if K >= net.rounds and not stray:
        kinds.append("beyond")
    how = draw(st.sampled_from(kinds))
    q = vector(draw)
    if how == "vector":
        q, why = spoil(draw, q)
        # the shape and the range are checked before the ids, the key and the round
        return wire.tx(draw(st.integers(1, N)), draw(st.integers(0, 2 ** 32)), q), why
    if stray:  # any well-formed message on a key that is no player's
        return wire.tx(i, K, q), wire.ID_MISMATCH
    if how == "id":
        j = draw(st.one_of(st.integers(1, N).filter(lambda j: j != i),
                           st.integers(-2 ** 63, 0), st.integers(N + 1, 2 ** 64 - 1)))
        return wire.tx(j, K, q), wire.ID_MISMATCH
    if how == "stale":
        return wire.tx(i, draw(st.integers(-2 ** 63, K - 1)), q), wire.STALE
    if how == "future":
        return wire.tx(i, draw(st.integers(K + 1, 2 ** 64 - 1)), q), wire.FUTURE
    if how == "duplicate":  # a second message for the open round, with other integers
        first = m.got[i][0]
        q = draw(st.lists(IN_RANGE, min_size=N, max_size=N).filter(lambda v: v != first))
        return wire.tx(i, K, q), wire.DUPLICATE
    if how == "beyond":  # the run is over: a message for round `rounds` opens nothing
        return wire.tx(i, K, q), wire.OUT_OF_RANGE
    if how == "shape":
        return packed(draw(st.sampled_from([[i, K], [i, K, q, 0], [i], [], {"id": i}, i,
                                            [i, K, None], [i, K, {"0": 1}], None]))), \
            wire.MALFORMED
    if how == "types":
        v = [i, K, q]
        v[draw(st.integers(0, 1))] = draw(NOT_INT)
        return packed(v), wire.MALFORMED
    return draw(st.binary(min_size=1).filter(_not_msgpack)), wire.MALFORMED


def entry(draw, l: int) -> list:
    return [l, vector(draw)]


def player_mutation(draw, net: Net, topic: str) -> tuple[bytes, str]:
    node = net.node_of(topic)
    if topic == node.tick_key:
        return bad_tick(draw, net.rounds)
    if topic != node.rx_key:  # a stray key under player/I/*: anything is dropped
        return draw(st.one_of(ARBITRARY, st.just(wire.rx(node.k, None)))), wire.MALFORMED
    K, nbrs = node.k, sorted(node.neighbours)
    good = [entry(draw, l) for l in nbrs]  # a bundle that would do for round K
    kinds = ["future", "vector", "sender", "senders", "shape", "types", "garbage", "stretch"]
    if K > 0:
        kinds += ["stale", "again"]
    if K >= net.rounds:
        kinds.append("beyond")
    how = draw(st.sampled_from(kinds))
    if how == "stale":
        return wire.rx(draw(st.integers(0, K - 1)), draw(st.sampled_from([None, good]))), wire.STALE
    if how == "again":  # exactly what came last time: a duplicate is a stale round
        return net.rx[node.i][-1], wire.STALE
    if how == "future":
        return wire.rx(draw(st.integers(K + 1, 2 ** 64 - 1)),
                       draw(st.sampled_from([None, good]))), wire.FUTURE
    if how == "beyond":  # the run is over: round `rounds` does not exist
        return wire.rx(K, draw(st.sampled_from([None, good]))), wire.OUT_OF_RANGE
    if how == "stretch":  # the lockstep notice [k, None, count] of a stretch of DoS, spoilt
        which = draw(st.sampled_from(["count", "bundle", "beyond", "stale", "future"]))
        if which == "count":
            return packed([K, None, draw(st.one_of(st.integers(-2 ** 63, 0), NOT_INT))]), \
                wire.MALFORMED
        if which == "bundle":  # a stretch carries nothing
            return packed([K, good, draw(st.integers(1, 5))]), wire.MALFORMED
        if which == "beyond":  # past the last round
            return wire.rx(K, None, draw(st.integers(max(2, net.rounds - K + 1), 2 ** 32))), \
                wire.OUT_OF_RANGE
        if which == "stale" and K > 0:
            return wire.rx(draw(st.integers(0, K - 1)), None, draw(st.integers(2, 50))), wire.STALE
        return wire.rx(draw(st.integers(K + 1, 2 ** 63)), None, draw(st.integers(2, 50))), \
            wire.FUTURE
    if how == "vector":
        j = draw(st.integers(0, len(good) - 1))
        good[j][1], why = spoil(draw, good[j][1])
        return wire.rx(draw(st.integers(0, 2 ** 32)), good), why
    if how == "sender":  # a sender that is not a neighbour: a stranger, itself
        j = draw(st.integers(0, len(good) - 1))
        others = [l for l in range(1, N + 1) if l not in node.neighbours]
        good[j][0] = draw(st.sampled_from(others))
        extra = draw(st.booleans())
        b = good + [entry(draw, draw(st.sampled_from(others)))] if extra else good
        return wire.rx(K, b), wire.NON_NEIGHBOUR
    if how == "senders":  # a neighbour twice, one missing, nobody
        which = draw(st.sampled_from(["twice", "missing", "empty", "extra"]))
        if which == "twice":
            b = good + [entry(draw, draw(st.sampled_from(nbrs)))]
        elif which == "missing":
            b = good[:-1] if draw(st.booleans()) else good[1:]
        elif which == "empty":
            b = []
        else:
            b = good + [entry(draw, draw(st.sampled_from(
                [l for l in range(1, N + 1) if l not in node.neighbours])))]
        return wire.rx(K, draw(st.permutations(b)) if b else b), wire.NON_NEIGHBOUR
    if how == "shape":
        j = draw(st.integers(0, len(good) - 1))
        bad_entry = draw(st.sampled_from([[good[j][0]], good[j] + [0], good[j][1], 7, None,
                                          [0, good[j][1]], [N + 1, good[j][1]],
                                          [good[j][0], None]]))
        b = list(good)
        b[j] = bad_entry
        return packed(draw(st.sampled_from([[K, b], [K], [K, None, 0], [K, 3], [K, "x"],
                                            [K, {"1": 2}], [-1, None], [-5, good], [], K]))), \
            wire.MALFORMED
    if how == "types":
        which = draw(st.sampled_from(["k", "sender"]))
        if which == "k":
            return packed([draw(NOT_INT), draw(st.sampled_from([None, good]))]), wire.MALFORMED
        good[draw(st.integers(0, len(good) - 1))][0] = draw(NOT_INT)
        return packed([K, good]), wire.MALFORMED
    return draw(st.binary(min_size=1).filter(_not_msgpack)), wire.MALFORMED


# -- the player and the medium ----------------------------------------------------------------

def test_the_net_in_memory_is_the_run():
    """The harness itself: both configs run to the end, all rounds closed, DoS where the
    schedule says, and the states match Players run alone."""
    for name, cfg in CFGS.items():
        net = Net(cfg)
        net.finish()
        codes = codes_of(net.bundles)
        assert codes == [wire.JAMMED if j else wire.DELIVERED for j in cfg.jammed(ROUNDS)]
        assert (wire.JAMMED in codes) == (name == "dos")
        assert sorted(net.states) == [(i, k) for i in range(1, N + 1) for k in range(ROUNDS)]
        assert all(not p.drops.total for p in net.players.values()) and not net.medium.drops.total
        assert_same(result(net), reference(name))
        sim = simulate_in_process(cfg, ROUNDS)
        assert [float(p.me.x[0]) for p in net.players.values()] == sim["x_final"]
        assert {float(p.me.theta[0]) for p in net.players.values()} == {sim["theta_final"]}


@FUZZ
@given(name=st.sampled_from(sorted(CFGS)), at=st.integers(0, 500), data=st.data())
def test_arbitrary_messages_never_crash_and_either_drop_or_decode(name, at, data):
    net = Net(CFGS[name])
    net.run(at)
    topic = data.draw(st.sampled_from(targets(net)), "topic")
    msg = data.draw(ARBITRARY, "message")
    dropped, stopped = feed(net, topic, msg)
    if stopped:  # it was a stop tick [-1], spelt somehow
        assert wire.decode_tick(msg) == wire.STOP
        return
    if not dropped:
        # accepted: it must really be a valid message for that key
        k = short(topic)
        if k.endswith("/tick"):
            assert 0 <= wire.decode_tick(msg) <= ROUNDS
        else:
            # a delivery or a player's message for the open round, well formed by chance: it
            # is indistinguishable from the real one on an open bus (see test_secure.py), so
            # the run may well go another way from here
            if k.endswith("/rx"):
                rk, _, count = wire.decode_rx_range(msg, N, R)
                assert rk + count == net.node_of(topic).k  # it was taken for those rounds
            else:
                i, txk, _ = wire.decode_tx(msg, N, R)
                # taken for the open round (which it may have closed)
                assert topic == wire.tx_key(RUN, i) and txk in (net.medium.k, net.medium.k - 1)
            return
    # dropped, or a valid tick (early or repeated): the run ends exactly the same
    net.finish()
    assert_same(result(net), reference(name))


@FUZZ
@given(name=st.sampled_from(sorted(CFGS)), at=st.integers(0, 500), bursts=st.integers(1, 4),
       data=st.data())
def test_invalid_messages_are_dropped_counted_and_change_nothing(name, at, bursts, data):
    net = Net(CFGS[name])
    seen = []
    for _ in range(bursts):
        net.run(at // bursts)
        for _ in range(data.draw(st.integers(1, 4), "burst")):
            topic = data.draw(st.sampled_from(targets(net)), "topic")
            node = net.node_of(topic)
            mutate = medium_mutation if node is net.medium else player_mutation
            msg, reason = mutate(data.draw, net, topic)
            dropped, stopped = feed(net, topic, msg)
            assert not stopped
            assert dropped == {(short(topic), reason): 1}, (topic, msg, reason)
            seen.append(reason)
    net.finish()
    assert_same(result(net), reference(name))
    # every drop is in the totals, per key and reason
    nodes = [net.medium, *net.players.values()]
    total = sum(c for node in nodes for c in node.drops.total.values())
    assert total == len(seen)


@pytest.mark.parametrize("name", sorted(CFGS))
def test_every_kind_of_bad_message_at_every_round(name):
    """Deterministic and exhaustive where the fuzz is random: at every step of a whole run,
    one of each kind on each key, each dropped with its reason; the result is unchanged."""
    net, n_fed = Net(CFGS[name]), 0
    while True:
        m, K = net.medium, net.medium.k
        p3 = net.players[3]
        k3 = p3.k
        tx3, rx3, t3 = wire.tx_key(RUN, 3), wire.rx_key(RUN, 3), p3.tick_key
        z = [0] * N
        cases = [
            (tx3, b"\xc1", wire.MALFORMED), (tx3, wire.tx(3, K, z[:-1]), wire.MALFORMED),
            (tx3, wire.tx(3, K, [R + 1] + z[1:]), wire.OUT_OF_RANGE),
            (tx3, wire.tx(3, K, [True] + z[1:]), wire.MALFORMED),
            (tx3, wire.tx(3, K, [0.0] + z[1:]), wire.MALFORMED),
            (tx3, wire.tx(2, K, z), wire.ID_MISMATCH), (tx3, wire.tx(9, K, z), wire.ID_MISMATCH),
            (tx3, wire.tx(3, -1, z), wire.STALE), (tx3, wire.tx(3, K + 1, z), wire.FUTURE),
            (m.tick_key, wire.tick(ROUNDS + 1), wire.OUT_OF_RANGE),
            (m.tick_key, wire.tick(-2), wire.MALFORMED), (m.tick_key, b"", wire.MALFORMED),
            (rx3, b"\x92", wire.MALFORMED), (rx3, wire.rx(k3 + 1, None), wire.FUTURE),
            (rx3, wire.rx(k3, [[2, z], [5, z]]), wire.NON_NEIGHBOUR),
            (rx3, wire.rx(k3, [[2, z], [4, z], [3, z]]), wire.NON_NEIGHBOUR),
            (rx3, wire.rx(k3, [[2, z], [2, z]]), wire.NON_NEIGHBOUR),
            (rx3, wire.rx(k3, [[2, z]]), wire.NON_NEIGHBOUR),
            (rx3, wire.rx(k3, [[2, z], [4, [-R - 1] + z[1:]]]), wire.OUT_OF_RANGE),
            (rx3, wire.rx(k3, [[2, z], [4, z[1:]]]), wire.MALFORMED),
            (rx3, packed([k3, None, 0]), wire.MALFORMED),  # a stretch of no rounds
            (rx3, packed([k3, [[2, z], [4, z]], 2]), wire.MALFORMED),  # a stretch with data
            (rx3, wire.rx(k3, None, ROUNDS - k3 + 1), wire.OUT_OF_RANGE),  # past the end
            (rx3, wire.rx(k3 + 1, None, 2), wire.FUTURE),
            (t3, wire.tick(ROUNDS + 1), wire.OUT_OF_RANGE),
            (t3, wire.tick(2 ** 64 - 1), wire.OUT_OF_RANGE),
            (t3, packed([False]), wire.MALFORMED),
            (wire.key(RUN, "player", 3, "bogus"), wire.tick(0), wire.MALFORMED),
        ]
        if K > 0:
            cases.append((tx3, wire.tx(3, K - 1, z), wire.STALE))
        if k3 > 0:
            cases += [(rx3, wire.rx(k3 - 1, None), wire.STALE), (rx3, net.rx[3][-1], wire.STALE)]
        if 3 in m.got:
            other = list(m.got[3][0])
            other[0] = other[0] + 1 if other[0] < R else other[0] - 1
            cases.append((tx3, wire.tx(3, K, other), wire.DUPLICATE))
            # the very same message again (a resend after an outage): nothing new, no drop
            before = snapshot(m)
            assert net.deliver(tx3, m.got[3][1])
            assert_same(snapshot(m), before)
        if K >= ROUNDS:
            cases.append((tx3, wire.tx(3, K, z), wire.OUT_OF_RANGE))
        if k3 >= ROUNDS:
            cases.append((rx3, wire.rx(k3, [[2, z], [4, z]]), wire.OUT_OF_RANGE))
        for topic, msg, reason in cases:
            dropped, stopped = feed(net, topic, msg)
            assert not stopped and dropped == {(short(topic), reason): 1}, (topic, msg, reason)
            n_fed += 1
        if not net.queue:
            break
        net.run(1)
    net.finish()
    assert_same(result(net), reference(name))
    totals = {}
    for node in [net.medium, *net.players.values()]:
        for k, c in node.drops.total.items():
            totals[k] = totals.get(k, 0) + c
    assert sum(totals.values()) == n_fed
    assert {r for _, r in totals} == REASONS


def test_a_medium_in_real_time_takes_tick_rounds_and_drops_beyond():
    """Real time: the clock's last tick is `rounds` (it closes the last deadline), so the medium
    and the players take it; a tick beyond it is out of range."""
    m = Medium(NODOS, ROUNDS, RUN, realtime=True)
    p = PlayerNode(NODOS, ROUNDS, 1, RUN)
    assert m.on_message(m.tick_key, wire.tick(ROUNDS + 1)) == []
    assert m.drops.total == {("medium/tick", wire.OUT_OF_RANGE): 1} and m.ticked == -1
    closed = m.on_message(m.tick_key, wire.tick(ROUNDS))
    assert [c.k for c in closed] == list(range(ROUNDS))  # every deadline passed, nothing came
    assert all(wire.decode_round(c.bundle)[1] == wire.INCOMPLETE for c in closed)
    assert p.on_message(p.tick_key, wire.tick(ROUNDS))[0][0] == "tx" and not p.drops.total
    assert p.granted == ROUNDS
    out = p.on_message(p.tick_key, wire.tick(ROUNDS + 1))
    assert [k for k, _ in out] == ["drops"] and p.granted == ROUNDS
    assert p.drops.total == {("player/1/tick", wire.OUT_OF_RANGE): 1}


def test_the_medium_tells_the_recorder_whom_its_open_round_waits_on(tmp_path):
    """Every process is up but round 0 does not close: player 3 has not sent it (its game
    loops, say). The medium, asked for rounds again, says so; the coordinator takes that
    for its watchdog's line, and drops a malformed answer like any bad message."""
    m = Medium(NODOS, ROUNDS, RUN, realtime=False)
    players = {i: PlayerNode(NODOS, ROUNDS, i, RUN) for i in range(1, N + 1)}
    m.on_message(m.tick_key, wire.tick(3))
    for i, p in players.items():
        for kind, data in p.on_message(p.tick_key, wire.tick(3)) or []:
            if kind == "tx" and i != 3:
                assert m.on_message(wire.tx_key(RUN, i), data) == []  # round 0 stays open
    said = m.awaiting()
    assert said is not None and wire.decode_awaiting(said, ROUNDS, N) == (0, [3])
    assert Medium(NODOS, ROUNDS, RUN, realtime=True).awaiting() is None  # nobody waits there
    c = CoordinatorNode(NODOS, ROUNDS, "lockstep", RUN)
    for bad in (wire.pack([0, [N + 1]]), wire.pack([ROUNDS, [1]]), wire.pack("3"), b"\xc1"):
        c.on_message(wire.awaiting_key(RUN), bad, 0.0)
    assert c.awaited is None and c.drops.total == {("coordinator/awaiting", wire.MALFORMED): 4}
    c.on_message(wire.awaiting_key(RUN), said, 0.0)
    c.present = set(c.needed())
    assert c._stuck() == ("every process is here and round 0 waits on player/3 (its game "
                          "may be in a loop)")
    c.present.discard("player/2")
    assert c._stuck() == "missing: player/2"


# -- the coordinator --------------------------------------------------------------------------

class Fed:
    """A real CoordinatorNode, its effects carried out into a real Recorder and History
    (the loop's Carrier), fed by hand with the traffic of a Net's run: the medium's bundles
    and one state batch per player and round, the clock moved (on_ticked) as the real-time
    ticker would."""

    # what is not the run's state: presence, and the drop counters, which are checked on
    # their own (the recorded counts too: a drop is recorded); and the clocks (when, not what)
    NOT_STATE = {"dropped", "drops", "present", "lateness", "state_t", "progress_t", "t_wait",
                 "t_said", "t0", "asked_medium", "asked_players", "repair_deadline", "wall",
                 "counts", "sequence", "_now"}

    def __init__(self, path, cfg, net: Net):
        self.path = path
        self.rec = Recorder(path, cfg, net.rounds, "lockstep", RUN)
        self.history = History(cfg.n, net.rounds)
        self.c = CoordinatorNode(cfg, net.rounds, "lockstep", RUN, on_missing="wait")
        self.carry = Carrier(self.rec, self.history, lambda line: None, self.published)
        self.net = net
        self.starts = sorted(net.bundles)
        self.state_msgs = {k: [wire.states(i, [net.states[(i, k)]]) for i in range(1, N + 1)]
                           for k in range(net.rounds)}

    @staticmethod
    def published(key: str, data: bytes) -> None:
        raise AssertionError(f"published {key}")  # it answers nothing to these

    def handle(self, key: str, data: bytes) -> None:
        fx = self.c.on_message(key, data, now=0.0)
        assert not any(isinstance(e, Publish) for e in fx)
        self.carry(fx)
        # the node counts what it had recorded as the recorder does
        assert (self.c.counts, self.c.sequence) == (self.rec.counts, self.rec.sequence)

    def ticked(self, k: int) -> None:
        self.carry(self.c.on_ticked(k, 0))

    def feed(self, start: int) -> int:
        """The bundle that starts at round `start`, then every player's states for its
        rounds; the end of its rounds."""
        k, _, count = span(self.net.bundles[start])
        if k + count - 1 > self.c.last_tick:
            self.ticked(k + count - 1)
        self.handle(wire.round_key(RUN), self.net.bundles[start])
        for j in range(k, k + count):
            for i, b in enumerate(self.state_msgs[j], start=1):
                self.handle(wire.state_key(RUN, i), b)
        return k + count

    def snapshot(self) -> dict:
        """Every plain value and array of the coordinator (decisions, state_seen, finals,
        closed, contiguous, last_tick, what it keeps of recent rounds...), the recorder's
        counts but for drops, and the drops reported by others."""
        c = self.c
        out = {}
        for name, v in vars(c).items():
            if name not in self.NOT_STATE and isinstance(
                    v, (np.ndarray, dict, list, set, tuple, int, float, str, bytes)):
                try:
                    out[name] = copy.deepcopy(v)
                except TypeError:  # a list of publishers, say: not state
                    pass
        out["counts"] = {k: v for k, v in self.rec.counts.items() if k != "drops"}
        out["others"] = copy.deepcopy({a: d for a, d in c.dropped.items() if a != "coordinator"})
        return out

    def mine(self) -> dict:
        return {(k, r): n for k, d in self.c.dropped.get("coordinator", {}).items()
                for r, n in d.items()}

    def close(self) -> None:
        self.rec.close()
        self.history.close()


def trace(path) -> dict[str, list]:
    """Every message of a recording but the drops, per channel, in order (JSON decoded)."""
    out: dict[str, list] = {}
    for topic, enc, data in messages(path):
        if "/drops/" not in topic:
            out.setdefault(topic, []).append(json.loads(data) if enc == "json" else data)
    return out


def coordinator_mutation(draw, f: Fed, H: int) -> tuple[str, bytes, dict]:
    """An invalid message for the coordinator: (key, bytes, {reason: count}). Rounds < H are
    recorded, H..last_tick started and not recorded, the rest not started."""
    c, net, starts = f.c, f.net, f.starts
    rk, G = wire.round_key(RUN), c.last_tick
    kind = draw(st.sampled_from(["round", "state", "drops", "stray"]))
    if kind == "round":
        how = draw(st.sampled_from(["garbage", "duplicate", "future", "beyond", "inner",
                                    "shape"]))
        if how == "garbage":
            return rk, draw(st.binary(min_size=1).filter(_not_msgpack)), {wire.MALFORMED: 1}
        if how == "duplicate":  # a round already recorded, as it was or otherwise
            k = draw(st.integers(0, H - 1))
            m = msgpack.unpackb(net.bundles[draw(st.sampled_from(starts))])
            m[0] = k
            if len(m) == 5 and k + m[4] > ROUNDS:
                m[4] = ROUNDS - k
            return rk, packed(m), {wire.DUPLICATE: 1}
        if how == "future":  # a round not started yet (its genuine bytes, too early)
            k = draw(st.sampled_from([s for s in starts if s > G]))
            return rk, net.bundles[k], {wire.FUTURE: 1}
        if how == "beyond":  # rounds past the end
            m = msgpack.unpackb(net.bundles[draw(st.sampled_from(starts))])
            m[0] = draw(st.integers(ROUNDS - span(packed(m))[2] + 1, 2 ** 64 - 1))
            return rk, packed(m), {wire.OUT_OF_RANGE: 1}
        # a started round, not recorded yet, whose bytes do not add up
        k = draw(st.sampled_from([s for s in starts if H <= s <= G]))
        m = msgpack.unpackb(net.bundles[k])
        if how == "inner":
            which = draw(st.sampled_from(["tx_round", "tx_player", "rx_round", "decision",
                                          "rx_garbage", "count"]))
            j = draw(st.integers(0, N - 1))
            o = msgpack.unpackb(net.bundles[draw(st.sampled_from([s for s in starts if s != k]))])
            if which == "tx_round" and o[2][j] is not None and m[2][j] is not None:
                m[2][j] = o[2][j]
            elif which == "tx_player" and m[2][j] is not None:
                # the integers of player j + 1, sent as the next player's
                m[2][j] = wire.tx((j + 1) % N + 1, k, msgpack.unpackb(m[2][j])[2])
            elif which == "rx_round":
                m[3][j] = msgpack.packb([o[0], *msgpack.unpackb(m[3][j])[1:]])
            elif which == "decision":
                m[1] = wire.DELIVERED if m[1] != wire.DELIVERED else wire.JAMMED
            elif which == "count":  # an rx telling of another number of rounds than the bundle
                count = span(net.bundles[k])[2]
                m[3][j] = wire.rx(k, None, draw(st.integers(2, 9).filter(lambda c: c != count)))
            else:
                m[3][j] = draw(st.binary(max_size=6).filter(_not_msgpack))
            if m == msgpack.unpackb(net.bundles[k]):  # nothing changed: spoil the rx instead
                m[3][j] = b"\xc1"
            return rk, packed(m), {wire.MALFORMED: 1}
        shape = draw(st.sampled_from(["short", "long", "decision", "types", "count"]))
        if shape == "short":
            m[draw(st.sampled_from([2, 3]))].pop()
        elif shape == "long":
            m[draw(st.sampled_from([2, 3]))].append(None)
        elif shape == "decision":
            m[1] = draw(st.one_of(st.integers(3, 2 ** 32), st.integers(-2 ** 31, -1),
                                  st.just(True), st.just(0.0)))
        elif shape == "count":  # a stretch must be jammed and at least 2 rounds
            m = m[:4] + [draw(st.one_of(st.integers(-2 ** 63, 1), NOT_INT))]
            if draw(st.booleans()) and m[1] == wire.JAMMED:
                m[4], m[1] = 2, wire.DELIVERED
        else:
            m[draw(st.sampled_from([2, 3]))][draw(st.integers(0, N - 1))] = draw(st.one_of(
                st.integers(-2 ** 63, 2 ** 64 - 1), st.text(max_size=2),
                st.lists(st.integers(-9, 9), max_size=2)))
        return rk, packed(m), {wire.MALFORMED: 1}
    if kind == "state":
        i = draw(st.integers(1, N))
        key = wire.state_key(RUN, i)
        how = draw(st.sampled_from(["garbage", "id", "entries", "types", "single_id"]))
        e = lambda k: list(net.states[(i, k)])  # noqa: E731
        if how == "garbage":
            return key, draw(st.binary(min_size=1).filter(_not_msgpack)), {wire.MALFORMED: 1}
        if how == "id":
            j = draw(st.integers(-5, 2 ** 32).filter(lambda j: j != i))
            ks = draw(st.lists(st.integers(0, ROUNDS - 1), min_size=1, max_size=4))
            return key, wire.states(j, [e(k) for k in ks]), {wire.ID_MISMATCH: len(ks)}
        if how == "single_id":
            j = draw(st.integers(1, N).filter(lambda j: j != i))
            return key, wire.state(j, *net.states[(i, H)]), {wire.ID_MISMATCH: 1}
        if how == "entries":  # each entry out of range, not started, or already recorded
            out, want = [], {}
            for _ in range(draw(st.integers(1, 4))):
                r = draw(st.sampled_from([wire.OUT_OF_RANGE, wire.FUTURE, wire.DUPLICATE]))
                if r == wire.OUT_OF_RANGE:
                    k = draw(st.one_of(st.integers(ROUNDS, 2 ** 63 - 1),
                                       st.integers(-2 ** 63, -1)))
                elif r == wire.FUTURE:
                    k = draw(st.integers(G + 1, ROUNDS - 1))
                else:
                    k = draw(st.integers(0, H - 1))
                ent = e(min(max(k, 0), ROUNDS - 1))
                ent[0] = k
                out.append(ent)
                want[r] = want.get(r, 0) + 1
            return key, wire.states(i, out), want
        # types: one field of one entry of the wrong type, or the wrong length
        ks = draw(st.lists(st.integers(H, G), min_size=1, max_size=3))
        ents = [e(k) for k in ks]
        j = draw(st.integers(0, len(ents) - 1))
        field_ = draw(st.integers(0, len(ents[j])))
        if field_ == len(ents[j]):
            ents[j] = ents[j][:-1] if draw(st.booleans()) else ents[j] + [0]
        elif field_ in (1, 2):
            ents[j][field_] = draw(st.one_of(st.integers(-2 ** 63, 2 ** 64 - 1), st.none(),
                                             st.text(max_size=2)))
        else:
            ents[j][field_] = draw(st.one_of(st.floats(), st.booleans(), st.none()))
        return key, packed([i, ents]), {wire.MALFORMED: 1}
    if kind == "drops":
        key = wire.drops_key(RUN, draw(st.sampled_from(["jammer", "player2", "x"])))
        bad = draw(st.sampled_from([
            [["medium/tx/1", "stale", 0]], [["medium/tx/1", "stale", -3]],
            [["medium/tx/1", "stale", True]], [["medium/tx/1", "stale", 1.0]],
            [["medium/tx/1", 7, 1]], [[1, "stale", 1]], [["medium/tx/1", "stale"]],
            [["medium/tx/1", "stale", 1, 2]], {"medium/tx/1": 1}, "stale", 3, None,
            [["medium/tx/1", "stale", 2], "x"]]))
        data = draw(st.sampled_from([packed(bad), b"\xc1\x00", b"\x93\x01"]))
        return key, data, {wire.MALFORMED: 1}
    key = wire.key(RUN, "coordinator", draw(st.sampled_from(["bogus", "state/9", "state/x",
                                                            "round/1", "drops/a/b", "statex"])))
    return key, draw(ARBITRARY), {wire.MALFORMED: 1}


def test_coordinator_drops_bad_messages_and_records_the_run_unchanged(tmp_path):
    """A coordinator fed the run with junk in the middle ends as one fed the run alone: same
    state, same trace (but for its drops channel, which holds exactly the drops counted)."""
    net = Net(DOS)
    net.finish()
    f, ref = Fed(tmp_path / "fuzz.mcap", DOS, net), Fed(tmp_path / "ref.mcap", DOS, net)
    expected: dict = {}
    try:
        H = 0
        while H < 8:  # rounds 0..7 recorded before the junk
            H = f.feed(f.starts[[s >= H for s in f.starts].index(True)])
        G = H + 5  # rounds H..G started, not recorded: the DoS stretch too
        f.ticked(G)
        assert G < ROUNDS - 1 and not f.c.dropped
        assert any(span(net.bundles[s])[2] > 1 for s in f.starts if H <= s <= G)

        @settings(max_examples=400, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(data=st.data())
        def invalid(data):
            key, msg, want = coordinator_mutation(data.draw, f, H)
            before, mine = f.snapshot(), f.mine()
            n_drops = f.rec.counts.get("drops", 0)
            f.handle(key, msg)
            got = new_drops(mine, f.mine())
            assert got == {(short(key), r): c for r, c in want.items()}, (key, msg)
            assert_same(f.snapshot(), before)
            assert f.rec.counts.get("drops", 0) == n_drops + 1  # the drop is in the trace
            for (k, r), c in got.items():
                expected[(k, r)] = expected.get((k, r), 0) + c

        @settings(max_examples=300, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        @given(key=st.sampled_from([wire.round_key(RUN), wire.state_key(RUN, 2),
                                    wire.drops_key(RUN, "jammer"),
                                    wire.key(RUN, "coordinator", "q")]),
               msg=ARBITRARY)
        def arbitrary(key, msg):
            before, mine = f.snapshot(), f.mine()
            f.handle(key, msg)
            got = new_drops(mine, f.mine())
            if got:
                assert {k for k, _ in got} == {short(key)}
                assert_same(f.snapshot(), before)
                for kr, c in got.items():
                    expected[kr] = expected.get(kr, 0) + c
            else:  # accepted: only a drops report can be valid by chance, or an empty batch
                if key.endswith("/drops/jammer"):
                    wire.decode_drops(msg)
                else:
                    assert key == wire.state_key(RUN, 2) and wire.decode_states(msg) == [], msg
                after = f.snapshot()
                before.pop("others"), after.pop("others")
                assert_same(after, before)

        invalid()
        arbitrary()
        # a valid drops report is taken, per reporter, key and reason
        f.handle(wire.drops_key(RUN, "player4"), wire.drops([["player/4/rx", "stale", 2]]))
        assert f.c.dropped["player4"] == {"player/4/rx": {"stale": 2}}
        # the run goes on as if nothing had come
        for s in f.starts:
            if s >= H:
                f.feed(s)
        for s in ref.starts:
            if s == H:  # the same clock as the fuzzed coordinator's
                ref.ticked(G)
            ref.feed(s)
        c = f.c
        assert c.decisions.tolist() == codes_of(net.bundles)
        assert c.closed == c.contiguous == ROUNDS - 1 and c.state_seen.all()
        for i in range(1, N + 1):
            final = dict(zip(wire.STATE_FIELDS, [i, *net.states[(i, ROUNDS - 1)]]))
            assert_same(c.finals[i], final)
        mine, theirs = f.snapshot(), ref.snapshot()
        mine.pop("others"), theirs.pop("others")
        assert_same(mine, theirs)
        assert not ref.c.dropped
        assert f.mine() == expected and sum(expected.values()) >= 400
        assert {r for _, r in expected} >= {wire.MALFORMED, wire.OUT_OF_RANGE, wire.ID_MISMATCH,
                                            wire.FUTURE, wire.DUPLICATE}
        assert c.drops.total == expected
    finally:
        f.close()
        ref.close()
    # the trace: the coordinator's own drops, exactly as counted, on its drops channel
    traced: dict = {}
    for topic, enc, data in messages(f.path):
        if topic == wire.drops_key(RUN, "coordinator"):
            assert enc == "msgpack"
            for k, r, n in wire.decode_drops(data):
                traced[(k, r)] = traced.get((k, r), 0) + n
    assert traced == expected
    # and the rest of the trace is the run's, message for message: nothing of the junk
    got, want = trace(f.path), trace(ref.path)
    assert got.keys() == want.keys()
    for topic in want:
        assert_same(got[topic], want[topic], topic)
    assert len(want[wire.round_key(RUN)]) == ROUNDS
    assert len(want[wire.state_key(RUN, 1)]) == ROUNDS
