"""Players: games, graphs, the quantizer q_R and the Player state machine of Algorithm 1."""

from .game import Game
from .graph import Graph
from .player import Algorithm, Players
from .quantizer import q_R

__all__ = ["Game", "Graph", "Algorithm", "Players", "q_R"]
