"""Games (Section II): an affine pseudo-gradient P(x) = M x + b (`Game`), or the user's own
Python (`PythonGame`, docs/games.md)."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from qnash.errors import BAD_INPUT, QnashError, brief

from . import gamemodule


@dataclass(frozen=True)
class Game:
    """A game whose pseudo-gradient (eq. (2)) is P(x) = M x + b; row i is df_i/dx_i."""

    M: NDArray[np.float64]
    b: NDArray[np.float64]
    x0: NDArray[np.float64]

    @property
    def n(self) -> int:
        return len(self.b)

    @property
    def x_star(self) -> NDArray[np.floating[Any]]:
        """The unique NE: P(x*) = 0."""
        return np.linalg.solve(self.M, -self.b)

    @property
    def mu(self) -> float:
        """Assumption 2's strong monotonicity constant: lambda_min(sym M)."""
        return float(np.linalg.eigvalsh((self.M + self.M.T) / 2).min())

    @property
    def l(self) -> float:
        """Assumption 1's Lipschitz constant of P: ||M||_2."""
        return float(np.linalg.norm(self.M, 2))

    @classmethod
    def hvac(cls, rho: ArrayLike, xd: ArrayLike, p0: float, q0: float, x0: ArrayLike) -> "Game":
        """f_i = rho_i (x_i - xd_i)^2 + (p0 sum_j x_j + q0) x_i  (Section V).

        df_i/dx_i = 2 rho_i (x_i - xd_i) + p0 sum_j x_j + p0 x_i + q0.
        """
        rho, xd = np.asarray(rho, float), np.asarray(xd, float)
        n = len(rho)
        M = np.full((n, n), float(p0)) + np.diag(2 * rho + p0)
        b = -2 * rho * xd + q0
        return cls(M, b, np.asarray(x0, float))

    @classmethod
    def quadratic(cls, M: ArrayLike, b: ArrayLike, x0: ArrayLike) -> "Game":
        return cls(np.asarray(M, float), np.asarray(b, float), np.asarray(x0, float))


class GameError(QnashError, ValueError, exit_code=BAD_INPUT):
    """A python game's gradient failed (raised, or returned what is not a finite float):
    one line naming the player and the round, exit code 2 (the run is a pure function of
    the config: it would fail again)."""


class GameEnded(GameError):
    """A python game's gradient tried to end its process (sys.exit, os._exit, a
    KeyboardInterrupt of its own: players.gamemodule.ending): a failed run, said as a
    GameError is; a sweep stops at it rather than taking it as one point's failure."""


# x*: Newton on P(x) = 0 (central-difference Jacobian, halving the step until ||P|| drops),
# until ||P(x)||_2 <= X_STAR_TOL (1 + ||P(x0)||_2); a game whose P cannot be brought below
# X_STAR_ACCEPT so is refused. The residual reached is reported (design: x_star_residual).
X_STAR_TOL, X_STAR_ACCEPT, X_STAR_ITERATIONS = 1e-13, 1e-8, 200
SAMPLES_NEAR, SAMPLES_BOX = 16, 48  # Jacobians sampled around x* and in [game].box
MONOTONE_MIN = 1e-9  # lambda_min(sym J) at a sample must exceed this times max(1, max |J_ij|)


@dataclass(frozen=True)
class Estimate:
    """A constant of Assumptions 1-2 for a python game: the config's, or sampled."""

    value: float
    sampled: float  # what the samples give: min lambda_min(sym J) (mu), max ||J||_2 (l)
    given: bool  # the config gave it (else it is the sample's: not a guarantee)


class PythonGame:
    """A game whose pseudo-gradient is the user's own Python (docs/games.md).

    gradient(i, z, **params) -> float: df_i/dx_i at z (z[i] = x_i, z[j] = y_ij), i 0-based;
    gradient_batch(i, Z, **params) -> P floats: the same for rows Z[p] of players i[p]
    (int array). Players, players/reference.py and players/unquantized.py all evaluate the
    pseudo-gradient through gradients() below, with the batch function when there is one
    (a player process with a one-row batch): the same expression on the same bits, so that
    a player process and the simulator agree bit for bit."""

    def __init__(self, n: int, x0: ArrayLike, gradient: Callable[..., Any],
                 gradient_batch: Callable[..., Any] | None, params: dict[str, Any],
                 source: str, origin: dict[str, str], box: NDArray[np.float64] | None = None,
                 mu: float | None = None, l: float | None = None) -> None:
        self._n, self.x0 = n, np.asarray(x0, float)
        self._f, self._fb, self.params = gradient, gradient_batch, dict(params)
        self.source = source  # what the config names: "path ../games/cournot.py: gradient"
        self.origin = origin  # {"base": dir relative paths resolve from, "digest": sha256}
        self.box = box  # (N, 2) bounds the constants are sampled on, or None
        self._all = np.arange(n)
        self.x_star, self.x_star_residual = self._solve()
        if gradient_batch is not None:
            self._agree()
        self._mu_l = self._constants(mu, l)

    @property
    def n(self) -> int:
        return self._n

    @property
    def digest(self) -> str:
        return self.origin["digest"]

    @property
    def mu(self) -> float:
        return self._mu_l[0].value

    @property
    def l(self) -> float:
        return self._mu_l[1].value

    @property
    def estimates(self) -> tuple[Estimate, Estimate]:
        """(mu, l) and whether each was given or sampled (design warns on a sampled one)."""
        return self._mu_l

    def gradients(self, ids: NDArray[np.int64], Z: NDArray[np.float64],
                  out: NDArray[np.float64] | None = None, k: int | None = None
                  ) -> NDArray[np.float64]:
        """df_i/dx_i at Z[p] for i = ids[p]: P finite floats (into out), else GameError naming
        the player (1-based, as everywhere but in the user's function) and the round k."""
        out = np.empty(len(ids)) if out is None else out
        p = 0
        gamemodule.running(True)  # the user's code: it must not end the process
        try:
            if self._fb is not None:
                out[:] = self._batch(ids, Z)
            else:
                f = self._f
                for p, i in enumerate(ids.tolist()):
                    out[p] = _real(f(i, Z[p], **self.params))
        except GameError as e:
            raise type(e)(f"{self._where(k)}{e}") from None
        except _NotReal as e:
            who = (f"gradient_batch ({self.source})" if self._fb is not None else
                   f"the gradient of player {int(ids[p]) + 1} ({self.source})")
            raise GameError(f"{self._where(k)}{who} returned {e}, not a float"
                            + ("" if self._fb is not None else f", at z = {_vec(Z[p])}")) from None
        except Exception as e:  # the user's code: any exception is the game's failure
            if self._fb is not None:  # which row: each alone, in order (the first that fails)
                p = next((q for q in range(len(ids))
                          if not self._works(ids[q:q + 1], Z[q:q + 1])), 0)
            hint = (" (i is 0-based: player 1 is i = 0)"
                    if isinstance(e, (TypeError, IndexError)) else "")
            raise GameError(f"{self._where(k)}the gradient of player {int(ids[p]) + 1} "
                            f"({self.source}) raised {type(e).__name__}: {brief(e)}"
                            f"{hint}") from None
        except BaseException as e:  # SystemExit, os._exit trapped, its own KeyboardInterrupt
            what = gamemodule.ending(e)
            if what is None:
                raise  # the user's Ctrl-C
            if self._fb is not None:
                p = next((q for q in range(len(ids))
                          if not self._works(ids[q:q + 1], Z[q:q + 1])), 0)
            raise GameEnded(f"{self._where(k)}the gradient of player {int(ids[p]) + 1} "
                            f"({self.source}) tried to end the process ({what}); a "
                            "gradient must return a float") from None
        finally:
            gamemodule.running(False)
        bad = ~np.isfinite(out)
        if bad.any():
            p = int(np.flatnonzero(bad)[0])
            raise GameError(f"{self._where(k)}the gradient of player {int(ids[p]) + 1} "
                            f"({self.source}) returned {float(out[p])!r} at z = {_vec(Z[p])}")
        return out

    def P(self, x: ArrayLike) -> NDArray[np.float64]:
        """The pseudo-gradient (eq. (2)) at the action profile x: every z = x."""
        x = np.asarray(x, float)
        return self.gradients(self._all, np.tile(x, (self._n, 1)))

    def jacobian(self, x: ArrayLike) -> NDArray[np.float64]:
        """dP/dx at x by central differences (steps 1e-6 (1 + |x_j|))."""
        x = np.asarray(x, float)
        J = np.empty((self._n, self._n))
        for j in range(self._n):
            e = np.zeros(self._n)
            e[j] = 1e-6 * (1 + abs(x[j]))
            J[:, j] = (self.P(x + e) - self.P(x - e)) / (2 * e[j])
        return J

    def linearized(self) -> Game:
        """The affine game with P's Jacobian at x*: design's closed loop rho(A), locally."""
        M = self.jacobian(self.x_star)
        return Game(M, -M @ self.x_star, self.x0)

    def _solve(self) -> tuple[NDArray[np.float64], float]:
        x = self.x0.copy()
        r = self.P(x)
        tol = X_STAR_TOL * (1 + float(np.linalg.norm(r)))
        for _ in range(X_STAR_ITERATIONS):
            if np.linalg.norm(r) <= tol:
                break
            try:
                d = np.linalg.solve(self.jacobian(x), -r)
            except np.linalg.LinAlgError:
                break
            t = 1.0
            while t > 1e-10:  # damped: the full Newton step may overshoot far from x*
                xn = x + t * d
                try:
                    rn = self.P(xn)
                except GameError:  # outside the gradient's domain: a shorter step
                    rn = None
                if rn is not None and np.linalg.norm(rn) < np.linalg.norm(r):
                    break
                t /= 2
            else:
                break  # no step reduces ||P||: as close as this float64 Newton gets
            if rn is None:
                break
            x, r = xn, rn
        res = float(np.linalg.norm(r))
        if not res <= X_STAR_ACCEPT:
            raise GameError(f"no Nash equilibrium found: Newton on P(x) = 0 from x0 stops at "
                            f"x = {_vec(x)} with ||P(x)|| = {res:.3g} > {X_STAR_ACCEPT:g}")
        return x, res

    def _agree(self) -> None:
        """gradient_batch is gradient, row by row (to 1e-9 relative), at x* and near it: one
        function the runs use, the other what the user reads as the game."""
        rng = np.random.default_rng(1)
        xs = self.x_star
        for z in [xs, *(xs + 0.1 * (1 + np.abs(xs)) * rng.uniform(-1, 1, (4, self._n)))]:
            Z = np.tile(z, (self._n, 1))
            b = self.gradients(self._all, Z)
            for i in range(self._n):
                gamemodule.running(True)
                try:
                    g = _real(self._f(i, Z[i].copy(), **self.params))
                except _NotReal as e:
                    raise GameError(f"the gradient of player {i + 1} ({self.source}) returned "
                                    f"{e}, not a float") from None
                except Exception as e:
                    raise GameError(f"the gradient of player {i + 1} ({self.source}) raised "
                                    f"{type(e).__name__}: {brief(e)}") from None
                except BaseException as e:
                    if (what := gamemodule.ending(e)) is None:
                        raise  # the user's Ctrl-C
                    raise GameEnded(f"the gradient of player {i + 1} ({self.source}) tried "
                                    f"to end the process ({what})") from None
                finally:
                    gamemodule.running(False)
                if not abs(g - b[i]) <= 1e-9 * (1 + abs(g)):
                    raise GameError(f"gradient_batch disagrees with gradient for player {i + 1} "
                                    f"at x = {_vec(z)}: {b[i]!r} against {g!r} ({self.source})")

    def _constants(self, mu: float | None, l: float | None) -> tuple[Estimate, Estimate]:
        """mu and l: min lambda_min(sym J) and max ||J||_2 over Jacobians sampled around x*
        (within 0.1 (1 + |x*|)) and in the box; a sample with lambda_min <= 0 is an error
        naming the point. Seeded: the same samples every time."""
        rng = np.random.default_rng(0)
        xs = self.x_star
        near = xs + 0.1 * (1 + np.abs(xs)) * rng.uniform(-1, 1, (SAMPLES_NEAR, self._n))
        pts = [xs, *near]
        if self.box is not None:
            pts += list(rng.uniform(self.box[:, 0], self.box[:, 1], (SAMPLES_BOX, self._n)))
        lo, hi = math.inf, 0.0
        for z in pts:
            J = self.jacobian(z)
            lam = float(np.linalg.eigvalsh((J + J.T) / 2).min())
            if not lam > MONOTONE_MIN * max(1.0, float(np.abs(J).max())):
                raise GameError(f"the game is not strongly monotone (Assumption 2) where "
                                f"sampled: at x = {_vec(z)}, lambda_min(sym dP/dx) = {lam:.4g}")
            lo, hi = min(lo, lam), max(hi, float(np.linalg.norm(J, 2)))
        return (Estimate(lo if mu is None else mu, lo, mu is not None),
                Estimate(hi if l is None else l, hi, l is not None))

    def _batch(self, ids: NDArray[np.int64], Z: NDArray[np.float64]) -> NDArray[np.float64]:
        assert self._fb is not None
        r = np.asarray(self._fb(ids, Z, **self.params))
        if r.dtype.kind not in "fiu":  # numpy would make floats of "1.5", True and None
            raise _NotReal(f"an array of {r.dtype}")
        g = r.astype(float)
        if g.shape != (len(ids),):
            raise GameError(f"gradient_batch ({self.source}) returned shape {g.shape}, "
                            f"expected ({len(ids)},): one float per row of Z")
        return g

    def _works(self, ids: NDArray[np.int64], Z: NDArray[np.float64]) -> bool:
        """Whether the batch function returns on these rows (rather than raising or ending
        the process)."""
        try:
            self._batch(ids, Z)
        except Exception:
            return False
        except BaseException as e:
            if gamemodule.ending(e) is None:
                raise  # the user's Ctrl-C
            return False
        return True

    @staticmethod
    def _where(k: int | None) -> str:
        return "" if k is None else f"round {k}: "


class _NotReal(TypeError):
    """A gradient returned what is not a real number: str() says what it returned."""


def _real(v: object) -> float:
    """v, a gradient's value, as a float: an int or a float (numpy's too, or a 0-d array of
    one), never a bool, a string or None, which float() or numpy would take ("1.5" as 1.5,
    True as 1.0, None as nan)."""
    if isinstance(v, (float, int, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_)):
        return float(v)
    if isinstance(v, np.ndarray) and v.shape == () and v.dtype.kind in "fiu":
        return float(v)
    raise _NotReal(f"{type(v).__name__} {v!r:.40}")


def _vec(x: ArrayLike) -> str:
    return "[" + ", ".join(f"{v:.6g}" for v in np.asarray(x, float).ravel().tolist()) + "]"
