"""Players: games, graphs, the quantizer q_R and the Player state machine of Algorithm 1."""

