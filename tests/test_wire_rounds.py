"""wire.decode_rounds (the round messages of a recording in a few array operations) gives
what decode_round gives one message at a time, for any bytes; Trace.decisions with it."""

import msgpack
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from qnash import wire

INT = st.one_of(st.integers(0, 300), st.integers(0, 2**33), st.integers(-5, -1),
                st.integers(2**63, 2**64 - 1))
ROUND = st.one_of(
    st.builds(lambda k, d: wire.round_(k, d), INT, st.integers(-1, 3)),  # as recorded
    st.builds(lambda m: msgpack.packb(m), st.lists(st.one_of(INT, st.none(), st.text(max_size=2)),
                                                   max_size=6)),
    st.builds(lambda k, d, w: b"\x92" + bytes([0xCC + w]) + k.to_bytes(1 << w, "big")
              + bytes([d]), st.integers(0, 255), st.integers(0, 255), st.integers(0, 3)),
    st.builds(lambda k, d: b"\x92\xd2" + k.to_bytes(4, "big") + bytes([d]),  # int32: not canonical
              st.integers(0, 2**31 - 1), st.integers(0, 2)),
    st.binary(max_size=12),
)


def one_by_one(datas):
    out = []
    for data in datas:
        try:
            k, d = wire.decode_round(data)
        except wire.WireError:
            k = d = -1
        out.append((k, d) if k < 2**63 else (-1, -1))
    return out


@settings(max_examples=400, deadline=None)
@given(datas=st.lists(ROUND, max_size=30))
def test_decode_rounds_is_decode_round_on_each(datas):
    k, d = wire.decode_rounds(datas)
    assert list(zip(k.tolist(), d.tolist())) == one_by_one(datas)


def test_decode_rounds_of_a_recording_is_decode_round_on_each():
    datas = [wire.round_(k, k % 3) for k in range(70_000)]
    k, d = wire.decode_rounds(datas)
    assert k.tolist() == list(range(70_000)) and d.tolist() == [k % 3 for k in range(70_000)]
    assert np.array_equal(k[:5], [0, 1, 2, 3, 4])
