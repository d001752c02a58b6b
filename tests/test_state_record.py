"""A recorded state's bytes are json.dumps's of the state dict (wire.state_record writes
them by a template, and a stretch's by one template per player: held_state_jsons)."""

from __future__ import annotations

import json
import math

from hypothesis import given, settings
from hypothesis import strategies as st

from qnash import wire
from qnash.wire import STATE_FIELDS

INTS = st.integers(min_value=-(2**63), max_value=2**63 - 1)
# json.dumps's NaN, Infinity and -Infinity, and reprs like -0.0 and 5e-324, drawn often
FLOATS = st.one_of(st.sampled_from([math.nan, math.inf, -math.inf, -0.0, 5e-324, 1e16, 0.1]),
                   st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True))
DELTA = st.one_of(st.none(), st.floats(min_value=1e-9, max_value=1e3))


def _json(state: dict, Delta: float | None) -> bytes:
    """What the recorder wrote before the template: json.dumps of the dict."""
    if Delta is None:
        return json.dumps(state).encode()
    return json.dumps({"id": state["id"], "k": state["k"],
                       "t": wire.state_time(state["k"], Delta), **state}).encode()


def _state(i, k, x, theta, rest) -> dict:
    return dict(zip(STATE_FIELDS, [i, k, x, theta, *rest]))


@given(st.integers(1, 10**4), st.integers(0, 10**9), FLOATS, FLOATS, st.lists(INTS, min_size=9,
                                                                               max_size=9), DELTA)
def test_a_state_record_is_json_dumps(i, k, x, theta, rest, Delta):
    s = _state(i, k, x, theta, rest)
    assert wire.state_record(s, Delta) == _json(s, Delta)
    assert wire.state_json(i, k, x, theta, *rest, Delta=Delta) == _json(s, Delta)


@given(st.integers(1, 50), st.integers(0, 10**7), FLOATS, FLOATS,
       st.lists(st.integers(-(2**40), 2**40), min_size=9, max_size=9),
       st.lists(st.integers(0, 2**40), min_size=1, max_size=40), DELTA)
def test_a_stretchs_states_are_each_rounds_state(i, k, x, theta, rest, sats, Delta):
    out = wire.held_state_jsons(i, k, x, theta, rest, sats, wire.state_times(k, len(sats), Delta))
    s = STATE_FIELDS[4:].index("saturations")
    want = [_json(_state(i, k + j, x, theta, [*rest[:s], sat, *rest[s + 1:]]), Delta)
            for j, sat in enumerate(sats)]
    assert out == want


# a batch entry [k, x, theta, 9 ints] as a player sends it, or anything near it
ENTRY = st.one_of(
    st.builds(lambda k, x, th, rest: [k, x, th, *rest], st.integers(0, 10**9), FLOATS, FLOATS,
              st.lists(INTS, min_size=9, max_size=9)),
    st.lists(st.one_of(INTS, FLOATS, st.booleans(), st.none(), st.text(max_size=2)),
             max_size=13),
    st.builds(lambda k, rest: [k, 1, 2.0, *rest], st.integers(0, 9),  # x an int
              st.lists(INTS, min_size=9, max_size=9)),
)


@settings(max_examples=500)
@given(st.integers(1, 50), st.lists(ENTRY, max_size=8), DELTA)
def test_a_well_made_batch_is_recorded_as_state_by_state(i, entries, Delta):
    """The coordinator's batch path (well_made_entries, state_records) takes exactly what
    decode_states accepts of msgpack's bytes, and records the bytes state_record writes."""
    import msgpack

    data = msgpack.packb([i, entries])
    m = msgpack.unpackb(data)
    try:
        one_by_one = [wire.state_record(s, Delta) for s in wire.decode_states(data)]
    except wire.WireError:
        one_by_one = None
    if wire.well_made_entries(m[1]):
        assert wire.state_records(i, m[1], Delta) == one_by_one
    else:  # one that is not well made, the state-by-state path refuses too
        assert one_by_one is None
