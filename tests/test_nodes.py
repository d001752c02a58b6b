"""The protocol, by example: the player and the medium as cores with no network (messages
in, messages out) on a fake clock, and the coordinator's clock decisions. Read top to
bottom, these say what each process does with each message (docs/emulation.md).
The coordinator's core returns its effects (what to publish, record, remember for restarted
players, say): no recorder, file or bus is needed to read what it does.

A round k in lockstep: the clock grants k (a tick), each player sends its integers Q_i(k)
(tx), the medium closes the round once every tx is in (or, jammed, with nothing), each
player gets its neighbours' integers (rx) and steps Algorithm 1, then reports its state."""

from __future__ import annotations

import numpy as np
import pytest

from qnash import wire
from qnash.config import load
from qnash.coordinator.node import (
    FINAL_WAIT,
    CoordinatorError,
    CoordinatorNode,
    Metadata,
    Phase,
    Publish,
    Record,
    RecordMany,
    Records,
    Remember,
    Say,
)
from qnash.jammer.medium import Medium
from qnash.players.process import BATCH_S, PlayerNode
from qnash.recording import REPAIR
from qnash.simulator.simulate import simulate
from qnash.wire import BATCH
from tests.conftest import CONFIGS

NODOS, PAPER = load(CONFIGS / "paper-nodos.toml"), load(CONFIGS / "paper.toml")
RUN = "t"


class Clock:
    """A monotonic clock that moves only when told."""

    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def player(i, cfg=NODOS, rounds=10, clock=None):
    return PlayerNode(cfg, rounds, i, RUN, clock=clock or Clock())


def tick(node: PlayerNode, k: int):
    return node.on_message(wire.key(RUN, "player", node.i, "tick"), wire.tick(k))


def kinds(out):
    return [kind for kind, _ in out]


# -- a player -----------------------------------------------------------------------------

def test_a_player_sends_round_k_once_the_clock_grants_it():
    p = player(1)
    assert p.poll() == []  # no grant, nothing to send
    out = tick(p, 0)
    assert out == [("tx", wire.tx(1, 0, [0] * NODOS.n))]  # round 0 carries zeros (eq. (7b))
    assert p.poll() == []  # sent once; the next round waits for round 0's rx


def test_a_repeated_tick_resends_the_same_bytes():
    """A tick the player has seen means something was lost (a process came back): the
    same message again, bit for bit, never a new encoding."""
    p = player(1)
    (sent,) = tick(p, 0)
    assert tick(p, 0) == [sent]


def test_a_stop_tick_ends_the_player():
    assert tick(player(1), wire.STOP) is None


def test_a_bad_message_is_dropped_and_counted_with_its_reason():
    p = player(1)
    (out,) = p.on_message(wire.rx_key(RUN, 1), b"\xc1 not msgpack")
    # the drop goes out at once, for the coordinator to count and record: key, reason, count
    assert out == ("drops", wire.pack([["player/1/rx", wire.MALFORMED, 1]]))
    (out,) = p.on_message(wire.key(RUN, "player", 1, "nonsense"), wire.tick(0))
    assert wire.unpack(out[1])[0][0] == "player/1/nonsense"
    assert p.k == 0  # the state did not move


def test_states_go_in_batches_of_BATCH_rounds_or_after_BATCH_S():
    clock = Clock()
    p = player(1, rounds=1000, clock=clock)
    tick(p, 999)  # lockstep grants rounds ahead: the player runs as fast as rx comes
    out = []
    for k in range(3):
        out += p.on_message(wire.rx_key(RUN, 1), wire.rx(k, None))
    assert "state" not in kinds(out) and p.k == 3  # 3 rounds: not a batch yet
    clock.now += BATCH_S  # a batch waits at most BATCH_S
    out = p.on_message(wire.rx_key(RUN, 1), wire.rx(3, None))
    (states,) = [d for kind, d in out if kind == "state"]
    assert [s["k"] for s in wire.decode_states(states)] == [0, 1, 2, 3]
    for k in range(4, 4 + BATCH):
        out = p.on_message(wire.rx_key(RUN, 1), wire.rx(k, None))
    assert kinds(out).count("state") == 1  # BATCH rounds: sent without waiting


def test_a_jammed_round_moves_nothing_but_the_clock():
    """k in H_q: theta holds (gamma2 = 1), the decoders hold, u = 0 (Algorithm 1)."""
    p = player(2, rounds=5)
    tick(p, 4)
    before = p.me.s.copy(), p.me.theta.copy()
    p.on_message(wire.rx_key(RUN, 2), wire.rx(0, None))
    assert p.k == 1
    assert np.array_equal(p.me.s, before[0]) and np.array_equal(p.me.theta, before[1])


# -- the medium ---------------------------------------------------------------------------

def medium(cfg=NODOS, rounds=10):
    m = Medium(cfg, rounds, RUN, realtime=False)
    m.on_message(wire.key(RUN, "medium", "tick"), wire.tick(rounds - 1))
    return m


def tx(i, k, q):
    return wire.tx_key(RUN, i), wire.tx(i, k, q)


def test_the_medium_closes_a_round_once_every_player_has_sent():
    m, n = medium(), NODOS.n
    for i in range(1, n):
        assert m.on_message(*tx(i, 0, [i] * n)) == []  # player n has not sent
    (closed,) = m.on_message(*tx(n, 0, [n] * n))
    assert closed.k == 0 and closed.count == 1 and len(closed.rx) == n
    # each player gets its neighbours' integers, and only theirs (a ring: i - 1 and i + 1)
    k, bundle = wire.decode_rx(closed.rx[0], n, NODOS.algo.R, NODOS.width)
    assert k == 0 and sorted(l for l, _ in bundle) == NODOS.graph.neighbour_ids(1)
    assert all(q == [l] * n for l, q in bundle)
    code = wire.decode_bundle(closed.bundle, n)[1]
    assert code == wire.DELIVERED  # what the recorder is told of round 0


def test_a_stretch_of_dos_closes_in_one_notice():
    """Lockstep: in a jammed stretch nothing flows, so once every player has sent its first
    round the medium closes the whole stretch (up to wire.STRETCH rounds) at once."""
    jammed = PAPER.jammed(PAPER.rounds)
    k0 = int(np.flatnonzero(jammed)[0])
    end = k0 + int(np.argmin(jammed[k0:]))
    m, n = Medium(PAPER, PAPER.rounds, RUN, realtime=False), PAPER.n
    m.k = k0  # (as a medium resumed at round k0)
    closed = []
    for i in range(1, n + 1):
        closed += m.on_message(*tx(i, k0, [0] * n))
    (c,) = closed
    assert (c.k, c.count) == (k0, min(end - k0, wire.STRETCH))
    assert all(wire.decode_rx_range(r, n, PAPER.algo.R, PAPER.width)[1:] == (None, c.count)
               for r in c.rx)
    assert m.k == k0 + c.count


def test_a_forged_sender_is_dropped_with_its_reason():
    m, n = medium(), NODOS.n
    topic, _ = tx(1, 0, [0] * n)
    assert m.on_message(topic, wire.tx(2, 0, [0] * n)) == []  # player 2's id on 1's key
    assert m.on_message(*tx(1, 5, [0] * n)) == []  # a round not open yet
    dropped = wire.unpack(m.drops.take())  # [key, reason, count] each
    assert [reason for _, reason, _ in dropped] == [wire.ID_MISMATCH, wire.FUTURE]
    assert m.k == 0


def test_a_second_different_message_of_one_round_is_refused():
    m, n = medium(), NODOS.n
    m.on_message(*tx(1, 0, [1] * n))
    assert m.on_message(*tx(1, 0, [1] * n)) == []  # the same again (a resend): harmless
    assert m.on_message(*tx(1, 0, [2] * n)) == []
    assert [reason for _, reason, _ in wire.unpack(m.drops.take())] == [wire.DUPLICATE]
    assert m.got[1][0] == [1] * n  # the first stands


# -- all of them, wired by hand -----------------------------------------------------------

@pytest.mark.parametrize("cfg, rounds", [(NODOS, 300), (PAPER, 3000)])
def test_a_medium_and_n_players_wired_by_hand_are_the_simulator(cfg, rounds):
    """What the emulation's processes do over Zenoh, as a loop: the same bits as
    `qnash simulate` (and so as `qnash up`)."""
    n = cfg.n
    players = [PlayerNode(cfg, rounds, i, RUN, clock=Clock()) for i in range(1, n + 1)]
    m = Medium(cfg, rounds, RUN, realtime=False)
    m.on_message(wire.key(RUN, "medium", "tick"), wire.tick(rounds - 1))
    outbox = [(p.i, out) for p in players for out in tick(p, rounds - 1)]
    while outbox:
        i, (kind, data) = outbox.pop(0)
        if kind != "tx":
            continue  # states and drops go to the coordinator
        for closed in m.on_message(wire.tx_key(RUN, i), data):
            for p, rx in zip(players, closed.rx):
                outbox += [(p.i, out) for out in p.on_message(wire.rx_key(RUN, p.i), rx)]
    assert all(p.k == rounds for p in players)
    x = [float(p.me.x[0]) for p in players]
    assert x == simulate(cfg, rounds)["x_final"]


# -- the coordinator: its clock, and what it records, as effects ---------------------------

@pytest.fixture
def coordinator():
    """A coordinator of 10 lockstep rounds, granting 4 at a time. It holds no recorder, bus
    or clock: every time comes in with the event (`now`), and what it does comes back as
    effects, in the order its loop carries them out."""
    return CoordinatorNode(NODOS, 10, wire.Mode.lockstep.value, RUN, window=4, wait_s=5.0)


def puts(fx):
    return [e for e in fx if isinstance(e, Publish)]


def lines(fx):
    return [e.line for e in fx if isinstance(e, Say)]


def everyone(node, now=0.0):
    for role in node.needed():
        assert node.on_presence(role, True, now) == []  # while waiting: nothing to do


def ticks(k):
    """The clock's tick k: recorded on each tick key, then sent on each (the medium first)."""
    keys, data = wire.tick_keys(RUN, NODOS.n), wire.tick(k)
    return [Records([(key, "tick", data) for key in keys])] + [Publish(key, data) for key in keys]


def running(c):
    everyone(c)
    c.on_clock(0.0)
    assert c.phase is Phase.RUNNING
    return c


def close_round(m, k, n=NODOS.n):
    """Every player's round-k integers (player i sends [i] * n) into the medium m: the round
    it closes."""
    closed = [cl for i in range(1, n + 1) for cl in m.on_message(*tx(i, k, [i] * n))]
    (cl,) = closed
    return cl


def test_the_coordinator_waits_for_everyone_then_grants_a_window(coordinator):
    c, n = coordinator, NODOS.n
    players = ", ".join(f"player/{i}" for i in range(1, n + 1))
    assert c.on_clock(0.0) == [Say(f"coordinator: run 't' waiting for {players}, jammer")]
    assert c.phase is Phase.WAITING
    assert c.on_clock(1.0) == []  # a line every 2 s, not at each heartbeat
    everyone(c)
    fx = c.on_clock(1.1)
    assert c.phase is Phase.RUNNING
    # lockstep: rounds 0 .. window-1 granted at once, to the medium and every player; the
    # ticks are recorded (their time: when the loop records them) before they go out
    assert fx == [Say(f"coordinator: run 't': all {n} players and the jammer are here; "
                      "10 rounds, lockstep"), *ticks(3)]
    assert (c.counts, c.sequence) == ({"tick": n + 1}, n + 1)  # what the recorder will hold


def test_the_coordinator_gives_up_naming_who_never_came(coordinator):
    c = coordinator
    c.on_presence("jammer", True, 0.0)
    c.on_clock(0.0)
    with pytest.raises(CoordinatorError, match=r"gave up after 5 s; missing: player/1"):
        c.on_clock(5.1)


def test_a_closed_round_is_recorded_in_one_effect_and_remembered(coordinator):
    """The medium's bundle of round 0: each player's tx as the medium got it, each player's
    rx as the medium sent it, the decision, recorded in this order (one effect: a round is
    ~2n+1 messages); and what each player was sent, remembered for the history."""
    c, n = running(coordinator), NODOS.n
    cl = close_round(medium(rounds=10), 0)
    fx = c.on_message(wire.round_key(RUN), cl.bundle, 0.1)
    assert fx == [
        Records([(wire.tx_key(RUN, i), "tx", wire.tx(i, 0, [i] * n)) for i in range(1, n + 1)]
                + [(wire.rx_key(RUN, i), "rx", cl.rx[i - 1]) for i in range(1, n + 1)]
                + [(wire.round_key(RUN), "round", wire.round_(0, wire.DELIVERED))]),
        Remember(0, cl.rx),
    ]
    assert c.contiguous == 0 and c.decisions[0] == wire.DELIVERED
    # a restarted player asking now is served rounds 0..0 (from the loop's History, which
    # holds every Remember so far), and its states up to none: none is recorded yet
    assert c.history_at(1) == (0, -1)
    assert c.counts == {"tick": n + 1, "tx": n, "rx": n, "round": 1}


def test_a_players_states_are_recorded_as_one_batch(coordinator):
    c = running(coordinator)
    c.on_message(wire.round_key(RUN), close_round(medium(rounds=10), 0).bundle, 0.1)
    st = [0, 0.5, 1.0, 1, 0, 0, 0, 0, 0, 0, 0, 0]  # round 0's state: [k, x, theta, ...]
    fx = c.on_message(wire.state_key(RUN, 1), wire.states(1, [st]), 0.2)
    assert fx == [RecordMany(wire.state_key(RUN, 1), "state",
                             wire.state_records(1, [st], NODOS.Delta))]
    assert c.history_at(1) == (0, 0)  # round 0 and its state: a restart resumes after it


def test_a_bad_message_is_dropped_and_the_drop_recorded(coordinator):
    c = running(coordinator)
    # a line (a few, then how many more: a flood cannot bury the terminal), and the drop in
    # the recording, on the coordinator's drops channel: key, reason, count
    assert c.on_message(wire.round_key(RUN), b"\xc1 not msgpack", 0.1) == [
        Say("coordinator: dropped a message on qnash/t/coordinator/round (not msgpack "
            "(FormatError))"),
        Record(wire.drops_key(RUN, "coordinator"), "drops",
               wire.pack([["coordinator/round", wire.MALFORMED, 1]]))]
    assert c.decisions[0] == -1  # nothing of it recorded as the round


def test_recorded_rounds_move_the_grant_on(coordinator):
    """Grants follow what is recorded: once half the window is, the next window goes out."""
    c = running(coordinator)
    m = medium(rounds=10)
    for k in range(3):
        assert puts(c.on_message(wire.round_key(RUN), close_round(m, k).bundle, 0.1)) == []
    assert c.contiguous == 2
    assert c.on_clock(0.2) == ticks(6)


def test_a_round_recorded_twice_is_dropped_not_recorded_again(coordinator):
    c = running(coordinator)
    cl = close_round(medium(rounds=10), 0)
    c.on_message(wire.round_key(RUN), cl.bundle, 0.1)
    fx = c.on_message(wire.round_key(RUN), cl.bundle, 20.0)
    assert [type(e) for e in fx] == [Say, Record] and fx[-1].kind == "drops"
    assert c.dropped and wire.DUPLICATE in str(c.dropped)
    assert c.decisions[0] == wire.DELIVERED and (c.decisions[1:] == -1).all()


def test_at_the_end_missing_states_are_asked_for_again_after_a_repair_mark(coordinator):
    """Every round recorded, no player's states: after FINAL_WAIT the coordinator repairs.
    What comes now is recorded out of round order, so first a REPAIR metadata record names
    the sequence number it starts at (`replay --verify` reads from there apart); then each
    player is asked for the rounds it lacks."""
    c, n = running(coordinator), NODOS.n
    m, t = medium(rounds=10), 0.0
    for k in range(10):
        t += 0.1
        c.on_message(wire.round_key(RUN), close_round(m, k).bundle, t)
        c.on_clock(t)  # the next grants, as the recording moves on
    assert c.closed == 9 and c.phase is Phase.RUNNING
    assert c.on_clock(t) == []  # the final states may be on their way
    fx = c.on_clock(FINAL_WAIT + 1.0)
    assert c.phase is Phase.REPAIRING
    assert fx[0] == Metadata(REPAIR, {"sequence": str(c.sequence + 1)})
    assert puts(fx) == [Publish(wire.resend_key(RUN, i), wire.resend([[0, 9]]))
                        for i in range(1, n + 1)]
    assert len(lines(fx)) == n and "lacks 10 state(s) of player 1" in lines(fx)[0]
    # a state that comes now is the first message of the repaired part
    st = [3, 0.5, 1.0, 1, 0, 0, 0, 0, 0, 0, 0, 0]
    first = c.sequence + 1
    (rec,) = c.on_message(wire.state_key(RUN, 2), wire.states(2, [st]), FINAL_WAIT + 1.5)
    assert isinstance(rec, RecordMany) and c.sequence == first and c.repaired == {2: 1}


def test_a_call_that_raises_leaves_what_it_did_before_for_the_loop():
    """--on-missing stop: a player leaves mid-run and the run stops. The line the node had
    said before it raised is left in take(), for the loop to carry out before the error
    goes on (it publishes nothing of such a call)."""
    c = running(CoordinatorNode(NODOS, 10, wire.Mode.lockstep.value, RUN, on_missing="stop",
                                window=4))
    with pytest.raises(CoordinatorError, match=r"player 2 left with round 0 open; stopped"):
        c.on_presence("player/2", False, 1.0)
    assert c.take() == [Say("coordinator: player 2 left with round 0 open")]
    assert c.take() == []  # taken once
