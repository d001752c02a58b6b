"""Undirected, connected communication graphs (Section II)."""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class Graph:
    A: NDArray[np.float64]  # adjacency a_ij, symmetric, zero diagonal

    @property
    def n(self) -> int:
        return len(self.A)

    def neighbours(self, i: int) -> list[int]:
        """N_i in increasing order (0-based)."""
        return [int(j) for j in np.flatnonzero(self.A[i])]

    def neighbour_ids(self, i: int) -> list[int]:
        """The ids of player i's neighbours as the bus names players (1..N; i 1-based too),
        in increasing order: whom the medium delivers to, whose integers i decodes."""
        return [j + 1 for j in self.neighbours(i - 1)]

    @property
    def max_degree(self) -> int:
        return int((self.A > 0).sum(axis=1).max())

    @property
    def laplacian(self) -> NDArray[np.float64]:
        return np.diag(self.A.sum(axis=1)) - self.A

    def is_connected(self) -> bool:
        seen, todo = {0}, [0]
        while todo:
            for j in self.neighbours(todo.pop()):
                if j not in seen:
                    seen.add(j)
                    todo.append(j)
        return len(seen) == self.n

    @classmethod
    def from_edges(cls, n: int, edges: Iterable[tuple[int, int]],
                   weights: Sequence[float] | NDArray[np.float64] | None = None) -> "Graph":
        """edges: 0-based pairs."""
        A = np.zeros((n, n))
        for e, (i, j) in enumerate(edges):
            A[i, j] = A[j, i] = 1.0 if weights is None else float(weights[e])
        return cls(A)

    @classmethod
    def named(cls, kind: str, n: int) -> "Graph":
        if kind == "ring":
            edges = [(i, (i + 1) % n) for i in range(n)] if n > 2 else [(0, 1)][: n - 1]
        elif kind == "path":
            edges = [(i, i + 1) for i in range(n - 1)]
        elif kind == "complete":
            edges = [(i, j) for i in range(n) for j in range(i + 1, n)]
        elif kind == "star":
            edges = [(0, j) for j in range(1, n)]
        else:
            raise ValueError(kind)
        return cls.from_edges(n, edges)
