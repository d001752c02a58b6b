"""replay --verify's channel-by-channel path (traces/verify.py: _whole) against its
round-by-round one (_by_round): the first says "verified" only where the second would, and
otherwise leaves the naming of the difference to it."""

from __future__ import annotations

import json

import pytest

from qnash import wire
from qnash.config import load
from qnash.coordinator.recorder import Recorder
from qnash.coordinator.summary import first_below
from qnash.output import json_safe
from qnash.recording import SUMMARY
from qnash.simulator.simrecord import play, record
from qnash.simulator.simulate import team_summary
from qnash.traces import verify as v
from qnash.traces.trace import Trace
from tests.conftest import CONFIGS


def _no_round_by_round(*_a, **_k):
    raise AssertionError("took the round-by-round path")


@pytest.mark.parametrize("config, rounds", [("paper.toml", 3000), ("paper-nodos.toml", 300),
                                            ("paper-reconstructed.toml", 200)])
def test_a_lockstep_recording_verifies_channel_by_channel(tmp_path, monkeypatch, config,
                                                          rounds):
    out = tmp_path / "r.mcap"
    record(load(CONFIGS / config), rounds, out)
    slow = v._by_round(Trace(out), load(CONFIGS / config))
    monkeypatch.setattr(v, "_by_round", _no_round_by_round)
    assert v.verify(Trace(out)) == slow  # the same figures, by the other path


def _recorded(tmp_path, cfg, rounds, emit_wrap):
    """A lockstep recording of play's messages, passed through emit_wrap(emit) first, with
    the summary a finished run writes."""
    out = tmp_path / "w.mcap"
    rec = Recorder(out, cfg, rounds, "lockstep", "default")

    def emit(topic, kind, k, datas):
        rec.record_many(topic, kind, datas)

    try:
        team, decisions, rows = play(cfg, rounds, "default", emit_wrap(emit))
        res = team_summary(cfg, rounds, team, 1.0, first_below(rows, cfg.game.x_star))
        res.update(mode="lockstep", decisions=wire.tally(decisions), messages=dict(rec.counts))
        emit_wrap.flush(emit)
        rec.metadata(SUMMARY, {"json": json.dumps(json_safe(res))})
    finally:
        rec.close()
    return out


class _Late:
    """Player 3's states, each recorded `by` rounds after its round (in their order)."""

    def __init__(self, by: int):
        self.by, self.held = by, []

    def __call__(self, emit):
        def wrapped(topic, kind, k, datas):
            if kind == "state" and topic.endswith("/3"):
                self.held.append((topic, kind, k, datas))
            else:
                emit(topic, kind, k, datas)
            while self.held and self.held[0][2] < k - self.by:
                emit(*self.held.pop(0))
        return wrapped

    def flush(self, emit):
        for m in self.held:
            emit(*m)


def test_a_state_recorded_far_behind_its_round_is_named_by_either_path(tmp_path, monkeypatch):
    cfg = load(CONFIGS / "paper-nodos.toml")
    out = _recorded(tmp_path, cfg, v.LAG + 300, _Late(v.LAG + 100))
    calls = []
    by_round = v._by_round

    def spy(*a):
        calls.append(1)
        return by_round(*a)

    monkeypatch.setattr(v, "_by_round", spy)
    with pytest.raises(v.NotVerified) as e:  # each channel in order, the file's order not
        v.verify(Trace(out))
    assert e.value.player == 3, e.value
    assert calls  # the channel-by-channel path did not say verified


def test_a_changed_state_is_left_to_the_round_by_round_path_to_name(tmp_path):
    cfg = load(CONFIGS / "paper-nodos.toml")

    class Flip(_Late):
        def __call__(self, emit):
            def wrapped(topic, kind, k, datas):
                if kind == "state" and topic.endswith("/2") and k == 40:
                    datas = [datas[0].replace(b'"successes": ', b'"successes": 1')]
                emit(topic, kind, k, datas)
            return wrapped

    out = _recorded(tmp_path, cfg, 120, Flip(10**9))
    with pytest.raises(v.NotVerified) as e:
        v.verify(Trace(out))
    assert (e.value.k, e.value.player, e.value.field) == (40, 2, "state.successes")
