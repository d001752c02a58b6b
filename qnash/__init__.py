"""qnash: quantized distributed Nash equilibrium seeking under DoS attacks, emulated.

The roles live in top-level folders of the repository (players/, jammer/, coordinator/,
traces/); qnash/players & co. are symlinks to them, so they are qnash.players,
qnash.jammer, qnash.coordinator and qnash.traces to Python and to every tool, in a checkout
and installed alike.
"""
