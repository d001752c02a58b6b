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


RX = st.one_of(
    st.builds(lambda k: wire.rx(k, None), st.integers(0, 2**32 - 1)),  # as recorded: jammed
    st.builds(lambda k, c: wire.rx(k, None, c), st.integers(0, 300), st.integers(2, 5)),
    st.builds(lambda k, q: wire.rx(k, [[2, q]]), st.integers(0, 300),
              st.lists(st.integers(-3, 3), min_size=2, max_size=2)),
    ROUND,
)


@settings(max_examples=400, deadline=None)
@given(datas=st.lists(RX, max_size=30))
def test_empty_rx_rounds_are_what_decode_rx_reads_as_nothing_delivered(datas):
    ks = wire.empty_rx_rounds(datas).tolist()
    for data, k in zip(datas, ks):
        try:
            got = wire.decode_rx(data, 2, 3)
        except wire.WireError:
            got = None
        if k >= 0:  # read in arrays: exactly decode_rx's (k, None)
            assert got == (k, None)
        elif got is not None and got[1] is None and len(msgpack.unpackb(data)) == 2:
            # left to decode_rx: not the canonical form, or k past 32 bits
            assert data != wire.rx(got[0], None) or got[0] >= 2**32
