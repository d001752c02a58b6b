"""`qnash monitor`'s View fed as the bus feeds it (no bus here): players' batches out of step,
the medium's bundles, a replay's one message per round and per state."""

from __future__ import annotations

from qnash import wire
from qnash.coordinator.summary import error
from qnash.traces.monitor import View
from tests.conftest import CONFIGS

N = 5
TOML = (CONFIGS / "paper.toml").read_text()


def view(rounds: int = 150000) -> View:
    v = View("t")
    v.on_config(TOML, rounds, "lockstep")
    return v


def x_of(i: int, k: int) -> float:
    return 10.0 * i + 1.0 / (k + 1)


def batch(i: int, ks: range | list[int]) -> bytes:
    return wire.states(i, [wire.state_entry(k, x_of(i, k), 0.5, k, 1, 1, 0, 0, 0, 0, 0, 0)
                           for k in ks])


def feed_out_of_step(v: View, tops: dict[int, int], skip: dict[int, set[int]] | None = None
                     ) -> None:
    """Each player sends its rounds 0..tops[i] in batches of BATCH, round robin, a player
    that is further ahead sending proportionally more batches each turn (as players out of
    step do: one runs ~1000 rounds ahead of another)."""
    skip = skip or {}
    sent = {i: 0 for i in tops}
    low = min(tops.values()) + 1
    while any(sent[i] <= tops[i] for i in tops):
        for i, top in tops.items():
            for _ in range(max(1, round((top + 1) / low))):
                if sent[i] > top:
                    break
                ks = [k for k in range(sent[i], min(sent[i] + wire.BATCH, top + 1))
                      if k not in skip.get(i, set())]
                v.on_state(batch(i, ks))
                sent[i] += wire.BATCH


def expected(v: View, k: int) -> float:
    assert v.cfg is not None
    return error([x_of(i, k) for i in range(1, N + 1)], v.cfg.game.x_star)


def test_error_shown_with_players_out_of_step():
    v = view()
    tops = {1: 3007, 2: 2011, 3: 2100, 4: 2500, 5: 2700}  # player 1 ~1000 rounds ahead of 2
    feed_out_of_step(v, tops)
    s = v.snapshot()
    assert s["error_round"] == 2011
    assert s["error"] == expected(v, 2011)
    assert s["x"] == [x_of(i, 2011) for i in range(1, N + 1)]


def test_error_at_the_latest_round_all_have():
    v = view()
    # player 3 lost its states of rounds 2000..2011 (player 2's last is 2011)
    feed_out_of_step(v, {1: 3007, 2: 2011, 3: 2100, 4: 2500, 5: 2700},
                     skip={3: set(range(2000, 2012))})
    s = v.snapshot()
    assert s["error_round"] == 1999 and s["error"] == expected(v, 1999)


def test_memory_stays_bounded():
    v = view(200000)
    feed_out_of_step(v, {i: 20000 + 64 * i for i in range(1, N + 1)})
    assert all(len(xs) <= 4096 for xs in v._x.values())
    assert v.snapshot()["error_round"] == 20064


def test_a_replay_one_state_a_message():
    """`qnash replay`: [k, decision] per round, then each state alone, a player's batch and
    then the next player's."""
    v = view(300)
    for k0 in range(0, 300, wire.BATCH):
        ks = range(k0, min(k0 + wire.BATCH, 300))
        for k in ks:
            v.on_round(wire.round_(k, wire.DELIVERED))
        for i in range(1, N + 1):
            for k in ks:
                v.on_state(wire.state(i, k, x_of(i, k), 0.5, k, 1, 1, 0, 0, 0, 0, 0, 0))
    s = v.snapshot()
    assert s["error_round"] == 299 and s["error"] == expected(v, 299)


def bundle(k: int, decision: int, count: int = 1) -> bytes:
    """A round as the medium publishes it in lockstep (jammer/medium.py)."""
    return wire.bundle(k, decision, [None] * N, [wire.rx(k, None, count)] * N, count)


def test_seen_counts_the_rounds_a_bundle_closes():
    v = view()
    v.on_round(bundle(0, wire.DELIVERED))
    v.on_round(bundle(1, wire.JAMMED, 1024))  # rounds 1..1024 jammed, closed at once
    v.on_round(bundle(1025, wire.JAMMED, 7))
    v.on_round(bundle(1032, wire.DELIVERED))
    s = v.snapshot()
    assert s["seen"] == {"delivered": 2, "jammed": 1031, "incomplete": 0}
    assert s["round"] == 1032
    v.on_round(bundle(1033, wire.JAMMED, 500))
    s = v.snapshot()
    assert s["round"] == 1532 and s["dos"] == "jammed" and s["seen"]["jammed"] == 1531
    assert sum(s["seen"].values()) == s["round"] + 1


def screen(s: dict) -> str:
    from rich.console import Console

    from qnash.traces.monitor import table

    c = Console(record=True, width=200)
    c.print(table(s))
    return c.export_text()


def test_a_replay_ends_finished():
    v = view(300)
    for k in range(300):
        v.on_round(wire.round_(k, wire.DELIVERED))
    for i in range(1, N + 1):
        for k in range(300 if i != 3 else 299):  # player 3's state of round 299 yet to come
            v.on_state(wire.state(i, k, x_of(i, k), 0.5, k, 1, 1, 0, 0, 0, 0, 0, 0))
    s = v.snapshot()
    assert not s["finished"] and "finished" not in screen(s)
    assert "300 / 300 decided (k = 299)" in screen(s)
    v.on_state(wire.state(3, 299, x_of(3, 299), 0.5, 299, 1, 1, 0, 0, 0, 0, 0, 0))
    s = v.snapshot()
    assert s["finished"] and s["error_round"] == 299 and "finished" in screen(s)


def test_a_live_run_ends_finished_without_the_coordinator_leaving():
    v = view(3000)
    v.on_round(bundle(0, wire.DELIVERED))
    v.on_round(bundle(1, wire.JAMMED, 2999))
    feed_out_of_step(v, {i: 2999 for i in range(1, N + 1)})
    s = v.snapshot()
    assert s["finished"] and s["round"] == 2999 and s["seen"]["jammed"] == 2999


def test_quiet_is_shown(monkeypatch):
    import time

    v = view()
    s = v.snapshot()
    assert s["quiet_s"] is None and "quiet" not in screen(s)
    v.on_round(bundle(0, wire.DELIVERED))
    time.sleep(0.01)
    v.on_round(bundle(1, wire.DELIVERED))
    assert "quiet" not in screen(v.snapshot()) and v.snapshot()["rounds_per_s"] > 0
    now = time.monotonic()
    monkeypatch.setattr(time, "monotonic", lambda: now + 12.2)
    s = v.snapshot()
    assert s["quiet_s"] >= 12 and not s["finished"] and s["rounds_per_s"] is None
    assert "quiet for 12 s: the run ended, or its router went away" in screen(s)


def test_saturations_of_a_player_not_heard_yet():
    v = view()
    v.on_state(batch(3, range(0, 4)))
    s = v.snapshot()
    assert s["saturations"] == [None, None, 0, None, None]
    assert "1: -, 2: -, 3: 0, 4: -, 5: -" in screen(s) and "None" not in screen(s)
