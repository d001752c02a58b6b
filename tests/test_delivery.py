"""The medium's rules that the simulator, the medium and the verifier share (one owner:
jammer/delivery.py; the graph's ids: players/graph.py)."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from qnash import wire
from qnash.config import load
from qnash.jammer.delivery import stretch, stretch_ends
from tests.conftest import CONFIGS


@given(st.lists(st.booleans(), min_size=1, max_size=3000), st.data())
def test_a_stretch_runs_to_the_next_free_round_or_stretch_rounds(jammed, data):
    j = np.array(jammed)
    ks = np.flatnonzero(j)
    if not len(ks):
        return
    k = int(data.draw(st.sampled_from(ks.tolist())))
    count = stretch(stretch_ends(j), k)
    assert 1 <= count <= wire.STRETCH
    assert j[k:k + count].all()  # every round it closes is jammed
    assert count == wire.STRETCH or k + count == len(j) or not j[k + count]


def test_neighbour_ids_are_the_graphs_neighbours_named_as_on_the_bus():
    g = load(CONFIGS / "aggregative.toml").graph  # a path of 8
    assert g.neighbour_ids(1) == [2] and g.neighbour_ids(8) == [7]
    assert g.neighbour_ids(4) == [3, 5]
    assert all(g.neighbour_ids(i) == [j + 1 for j in g.neighbours(i - 1)] for i in range(1, 9))
