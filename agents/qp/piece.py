"""Results that a local agent returns: dual pieces, dual traces along a ray, plain points.

All arrays are in the agent's own coupling coordinates: entry ``j`` refers to
the global coupling row ``rows[j]``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DualPiece:
    """The exact quadratic piece of a local dual function at one point.

    Around ``lam`` the local dual contribution is
    ``g_i(lam + e) = value + gradient'e + 1/2 e'Q e`` for every ``e`` that keeps the
    optimal active set (report eq. 73); the agent keeps that set, its
    factorization and its critical region, and answers ratio tests along any
    direction itself (:class:`DualTrace`).

    Attributes
    ----------
    agent : str
        Subproblem name.
    rows : (t,) int ndarray
        Global coupling rows this subproblem touches.
    lam : (t,) ndarray
        The point.
    value : float
        ``g_i(lam)``.
    gradient : (t,) ndarray
        ``M_i x_i(lam)``.
    Q : (t, t) ndarray
        Hessian of ``g_i`` on the piece (symmetric negative semidefinite).
    changes : int
        Active-set changes the agent made to answer (0: answered from its piece).
    regularized : bool
        A proximal term was added to a singular Hessian; the piece is exact for
        the regularized problem.
    """

    agent: str
    rows: np.ndarray
    lam: np.ndarray
    value: float
    gradient: np.ndarray
    Q: np.ndarray
    changes: int = 0
    regularized: bool = False


#: Steps along a ray (in its parameter ``t``, the Newton step at 1) at most this long are
#: degenerate changes at one point, not kinks: a change at ``t = 1.7e-15`` counted as a kink
#: by rounding cut one ray at its kink limit where the same ray traced lazily went on.
KINK_STEP = 1e-12


@dataclass(frozen=True)
class DualTrace:
    """The local dual along a ray ``lam + t d``, ``t`` in ``[0, t_reached]``: a 1-D piecewise
    quadratic with the changes of the Hessian at its kinks.

    Segment ``j`` starts at ``t[j]`` (``t[0] = 0``) and ends at ``t[j + 1]`` (the last
    one at ``t_reached``). On it ``M_i x_i(lam + s d) = coupling[j] + (s - t[j]) rate[j]``;
    the Hessian of the segment is the previous one plus the rank-one terms
    ``sign[r] * V[:, r] V[:, r]'`` with ``segment[r] == j``.

    Attributes
    ----------
    agent : str
        Subproblem name.
    rows : (t,) int ndarray
        Global coupling rows.
    t : (m,) ndarray
        Segment starts.
    coupling : (m, t) ndarray
        Coupling image at each segment start.
    rate : (m, t) ndarray
        Its rate on each segment.
    value : (m,) ndarray
        ``g_i`` at each segment start.
    V : (t, r) ndarray
        Rank-one factors of the Hessian changes.
    sign : (r,) ndarray
        Their signs.
    segment : (r,) int ndarray
        Segment each change leads into.
    t_reached : float
        Where the trace ends (the requested end, or earlier when the agent
        stopped after its change limit).
    """

    agent: str
    rows: np.ndarray
    t: np.ndarray
    coupling: np.ndarray
    rate: np.ndarray
    value: np.ndarray
    V: np.ndarray
    sign: np.ndarray
    segment: np.ndarray
    t_reached: float

    @property
    def changes(self) -> int:
        """Active-set changes along the ray."""
        return int(self.t.size - 1)

    def extended(self, more: DualTrace) -> DualTrace:
        """This trace followed by ``more``, the same ray continued from ``t_reached``.

        ``more`` starts where this trace ends, on the same active set (its first
        segment carries no Hessian change), so its first segment continues this
        trace's last one and is dropped.

        Raises
        ------
        ValueError
            If ``more`` is not a continuation of this trace.
        """
        if more.agent != self.agent or more.t.size == 0 or more.t[0] != self.t_reached \
                or np.any(more.segment == 0):
            raise ValueError(f"trace of {more.agent} does not continue the ray of {self.agent} "
                             f"at t={self.t_reached}")
        m = self.t.size
        return DualTrace(
            agent=self.agent, rows=self.rows,
            t=np.concatenate([self.t, more.t[1:]]),
            coupling=np.vstack([self.coupling, more.coupling[1:]]),
            rate=np.vstack([self.rate, more.rate[1:]]),
            value=np.concatenate([self.value, more.value[1:]]),
            V=np.hstack([self.V, more.V]),
            sign=np.concatenate([self.sign, more.sign]),
            segment=np.concatenate([self.segment, more.segment + (m - 1)]),
            t_reached=more.t_reached,
        )

    def segment_at(self, t: float) -> int:
        """Index of the segment that contains ``t`` (the later one at a kink)."""
        return int(np.searchsorted(self.t, t, side="right") - 1)

    def slope(self, d: np.ndarray, t: float) -> float:
        """Slope of the local dual along ``d`` at ``min(t, t_reached)``."""
        t = min(t, self.t_reached)
        j = self.segment_at(t)
        return float(self.coupling[j] @ d + (t - self.t[j]) * (self.rate[j] @ d))

    def kinks(self) -> int:
        """Kinks crossed: segment starts more than :data:`KINK_STEP` after the last one."""
        return int(np.count_nonzero(np.diff(self.t) > KINK_STEP))


@dataclass(frozen=True)
class DualPoint:
    """Value and gradient of a local dual function at one point (for gradient methods).

    Attributes
    ----------
    agent : str
        Subproblem name.
    rows : (t,) int ndarray
        Global coupling rows touched.
    value : float
        ``g_i(lam)``.
    gradient : (t,) ndarray
        ``M_i x_i(lam)``.
    x : (n,) ndarray
        Local minimizer at ``lam``.
    """

    agent: str
    rows: np.ndarray
    value: float
    gradient: np.ndarray
    x: np.ndarray


@dataclass(frozen=True)
class PrimalReport:
    """Local primal solution and its local optimality residuals.

    Attributes
    ----------
    agent : str
        Subproblem name.
    x : (n,) ndarray
        Local primal solution.
    objective : float
        Local cost ``1/2 x'Hx + f'x`` (without the ``lam`` term).
    coupling : (t,) ndarray
        ``M_i x`` on the touched rows.
    kkt_residual : float
        Max of local stationarity, primal feasibility and complementarity
        residuals (infinity norm, unscaled).
    """

    agent: str
    x: np.ndarray
    objective: float
    coupling: np.ndarray
    kkt_residual: float
