"""The medium's rule, once: a round is delivered whole to everyone, or to no one.

Round k is jammed when the DoS schedule covers k*Delta (Assumptions 3-4), incomplete when
some player's message is not in by its deadline; otherwise each player gets exactly its
neighbours' messages. Rounds are atomic, so theta stays synchronised in every player. The
medium (jammer/medium.py), the simulator (simulator/simulate.py) and the verifier
(traces/verify.py) all decide and deliver through these two functions.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from qnash import wire


def stretch_ends(jammed: NDArray[np.bool_]) -> NDArray[np.intp]:
    """The rounds not jammed, then len(jammed): where each stretch of DoS ends (for
    stretch)."""
    return np.append(np.flatnonzero(~jammed), len(jammed))


def stretch(ends: NDArray[np.intp], k: int) -> int:
    """The rounds a lockstep medium closes at once from jammed round k (ends from
    stretch_ends): up to the next round not jammed, at most wire.STRETCH; nothing flows in
    them, so one notice closes them all."""
    return min(wire.STRETCH, int(ends[np.searchsorted(ends, k)]) - k)


def decision(jammed: bool, complete: bool) -> int:
    """wire.JAMMED, wire.INCOMPLETE or wire.DELIVERED."""
    if jammed:
        return wire.JAMMED
    return wire.DELIVERED if complete else wire.INCOMPLETE


def deliveries(k: int, q: Mapping[int, Sequence[int]] | None,
               neighbours: Sequence[Sequence[int]], count: int = 1) -> list[bytes]:
    """What each player 1..N is sent: its neighbours' integers of round k (q by 1-based
    sender), or, when the round is not delivered (q None), that rounds k..k+count-1 are over
    with nothing for it."""
    if q is None:
        return [wire.rx(k, None, count)] * len(neighbours)
    return [wire.rx(k, [[l, q[l]] for l in nbrs]) for nbrs in neighbours]
