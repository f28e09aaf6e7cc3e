"""One agent's part of a distributed primal-dual interior-point method (the cold start).

From cold multipliers the exact Newton steps of parametric coordination cross thousands
of kinks (116 rounds for the Barcelona-size 24 h QP), where a path-following method
crosses none. The coupled problem ``min sum J_i(x_i)`` subject to the local constraints
and ``sum M_i x_i = n`` is solved by primal-dual path following whose Newton system is
reduced to the coupling multipliers: agent ``i`` contributes its block ``M_i P_i M_i'``
of the Schur complement (``P_i`` the ``x`` block of the inverse of its barrier KKT
matrix) and the images under ``M_i`` of its Newton direction for a fixed coupling
multiplier; the coordinator sums them, solves for the direction of the multipliers and
sends each agent its part. Every agent then steps with its own step lengths (the
fraction to the boundary of its own slacks and multipliers), so one iteration costs one
round; the coordinator keeps the views consistent (:class:`SchurBlock` carries the
multipliers each block was formed at). A step cut short by the boundary takes local
correctors (Mehrotra's second-order one and Gondzio's centrality one, at fixed
coupling multipliers: no round) where they lengthen it. The exact engine starts from the multipliers
this reaches and certifies the answer: this method only shortens the way there.

Local problem in the stacked form of :class:`agents.qp.local_qp.LocalQP`,
``bl <= [I; Aeq; A] x <= bu``: the equality rows (``bl = bu``) stay equalities, every
finite side of the others becomes a row ``a'x + s = beta`` with a slack ``s > 0`` and a
multiplier ``z > 0``. Pure numerics.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agents.qp.local_qp import LocalQP
from agents.qp.piece import DualPiece

__all__ = ["FRACTION_TO_BOUNDARY", "BarrierBlock", "InteriorPointIterate", "SchurBlock"]

#: Part of the distance to the boundary a step may cover (slacks and multipliers).
FRACTION_TO_BOUNDARY = 0.995
#: Local centring before the first block: down to this part of the start's mean
#: complementarity (0.003 to 0.03 gave the same rounds on the Barcelona-size QPs, 0.001
#: and below more), in at most CENTRE_ITERATIONS steps.
CENTRE_FRACTION = 0.01
CENTRE_ITERATIONS = 20
#: Static regularization of the KKT matrix, relative to the largest diagonal entry of
#: ``H`` (at least 1): the equality block gets ``-delta``, so dependent equality rows
#: leave it nonsingular.
_STATIC_REG = 1e-11
#: Weight of the second-order term ``ds dz`` in the corrector of a coupled step (see
#: :meth:`InteriorPointIterate.step`). On six cold water-network QPs the start took
#: 24, 18, 14, 17, 14 and 18 rounds without a corrector, 19, 20, 12, 15, 14 and 16
#: with the whole term, and 19, 15, 13, 13, 14 and 16 with half of it (0.4 and 0.6
#: within a round of that). 0 turns both correctors off.
CORRECTOR_WEIGHT = 0.5
#: Gondzio's centrality correctors after it, each while the last one lengthened the
#: step: the products at the step lengthened by CENTRALITY_REACH are pulled into
#: ``[CENTRALITY_BOX mu, mu / CENTRALITY_BOX]``. On the same QPs one gave 16, 15, 12, 12,
#: 13 and 15 rounds, two 16, 14, 12, 13, 15 and 14, three 17, 15, 12, 15, 16 and 15.
CENTRALITY_CORRECTORS = 1
CENTRALITY_REACH = 0.2
CENTRALITY_BOX = 0.1


@dataclass(frozen=True)
class SchurBlock:
    """One agent's block of the reduced Newton system of an interior-point iteration.

    The agent's Newton direction for the multiplier change ``dlam`` (its own rows) and
    the centring target ``mu`` has coupling image
    ``M dx = shift + mu * centring - hessian @ dlam``, ``dlam`` counted from ``lam``.

    Attributes
    ----------
    agent : str
        Subproblem name.
    rows : (t,) int ndarray
        Global coupling rows touched.
    lam : (t,) ndarray
        Multipliers the block was formed at (the agent's dual variables follow its own
        dual step, so they can differ from the coordinator's).
    hessian : (t, t) ndarray
        ``M P M'``, symmetric positive semidefinite.
    shift, centring : (t,) ndarray
        See above.
    coupling : (t,) ndarray
        ``M x`` at the current iterate.
    gap : float
        ``s'z`` (complementarity) of the current iterate.
    pairs : int
        Number of slack and multiplier pairs.
    residual : float
        Largest residual of the local equations (stationarity, equality and slack
        rows), each relative to ``1 +`` the largest entry of its data.
    cost : float
        Local cost at the current iterate (the scale of the gap).
    primal_step, dual_step : float
        Step lengths of the step that led here (1 for a start).
    piece : DualPiece or None
        The exact dual piece at the multipliers the request named (``piece_at`` of
        :meth:`agents.qp.local_agent.LocalAgent.interior`), when it named them: the
        coordinator's first piece round after the start, answered ahead.
    """

    agent: str
    rows: np.ndarray
    lam: np.ndarray
    hessian: np.ndarray
    shift: np.ndarray
    centring: np.ndarray
    coupling: np.ndarray
    gap: float
    pairs: int
    residual: float
    cost: float
    primal_step: float
    dual_step: float
    piece: DualPiece | None = None


class BarrierBlock(NamedTuple):
    """What the factorized barrier KKT system of one iterate gives :class:`SchurBlock`
    (the fields of the same names)."""

    hessian: np.ndarray
    shift: np.ndarray
    centring: np.ndarray
    coupling: np.ndarray
    gap: float
    residual: float
    cost: float


def _fraction_to_boundary(v: np.ndarray, dv: np.ndarray) -> float:
    """Longest step in [0, 1] keeping ``v + a dv`` positive, shortened by the fraction."""
    falling = dv < 0
    if not falling.any():
        return 1.0
    return min(1.0, FRACTION_TO_BOUNDARY * float(np.min(-v[falling] / dv[falling])))


class InteriorPointIterate:
    """A primal-dual iterate of one local QP and its factorized barrier KKT system.

    Parameters
    ----------
    qp : LocalQP
        The local problem (its Hessian, rows, coupling rows ``M``).
    bl, bu : (n + p + m,) ndarray
        Current sides of the stacked rows (an MPC step moves them in place).
    g : (n,) ndarray
        Linear cost at the starting multipliers (``f + M' lam``).
    """

    def __init__(self, qp: LocalQP, bl: np.ndarray, bu: np.ndarray, g: np.ndarray) -> None:
        n = qp.n
        C = sp.vstack([sp.identity(n, format="csr"), qp.G], format="csr")
        eq = qp.is_eq
        upper = ~eq & np.isfinite(bu)
        lower = ~eq & np.isfinite(bl)
        self.n = n
        self.H = sp.csr_matrix(qp.H)
        self.M = sp.csr_matrix(qp.M)
        self.E = sp.csr_matrix(C[np.flatnonzero(eq)])
        self.e = np.asarray(bu[eq], dtype=float)
        # Every finite side of a non-equality row as ``a'x <= beta``.
        self.A = sp.vstack([C[np.flatnonzero(upper)], -C[np.flatnonzero(lower)]], format="csr")
        self.beta = np.concatenate([bu[upper], -bl[lower]])
        self.AT = self.A.T.tocsr()
        self.ET = self.E.T.tocsr()
        self._MT = self.M.T.toarray()
        self._h_scale = max(1.0, float(np.max(np.abs(self.H.diagonal()), initial=0.0)))
        self._e_scale = 1.0 + float(np.max(np.abs(self.e), initial=0.0))
        self._beta_scale = 1.0 + float(np.max(np.abs(self.beta), initial=0.0))
        m, p = self.A.shape[0], self.E.shape[0]
        self._p = p
        # Start: least squares on the inequality rows within the equalities, slacks and
        # multipliers at least 1 (the usual start of infeasible path following).
        lu = self._factor(np.ones(m))
        sol = lu.solve(np.concatenate([-g + self.AT @ self.beta, self.e]))
        self.x, self.y = sol[:n], sol[n:]
        self.s = np.maximum(self.beta - self.A @ self.x, 1.0)
        self.z = np.ones(m)
        self._cache: tuple | None = None
        self._centre(g)

    def _centre(self, g: np.ndarray) -> None:
        """Local path following at fixed multipliers, before the first block (no rounds).

        From the least-squares start the first rounds went to the local residuals, with
        steps of 0.01 of the direction; centred first, down to CENTRE_FRACTION of the
        start's mean complementarity, the cold Barcelona-size QPs took 21 rounds
        instead of 25 (10 h) and 26 instead of 31 (24 h).
        """
        m = self.s.size
        if not m:
            return
        target = CENTRE_FRACTION * float(self.s @ self.z) / m
        zero = np.zeros(self.M.shape[0])
        for _ in range(CENTRE_ITERATIONS):
            residual = self._residuals(g)[3]
            mean = float(self.s @ self.z) / m
            if residual <= 1e-8 and mean <= 1.5 * target:
                return
            self._solve(g, coupling=False)
            self.step(zero, max(0.1 * mean, target))

    def _residuals(self, g: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Stationarity, equality and slack residuals, and the largest relative one."""
        x, s, z = self.x, self.s, self.z
        rd = self.H @ x + g + self.ET @ self.y + self.AT @ z
        re = self.E @ x - self.e
        rp = self.A @ x + s - self.beta
        residual = max(
            float(np.max(np.abs(rd), initial=0.0)) / (1.0 + float(np.max(np.abs(g), initial=0.0))),
            float(np.max(np.abs(re), initial=0.0)) / self._e_scale,
            float(np.max(np.abs(rp), initial=0.0)) / self._beta_scale,
        )
        return rd, re, rp, residual

    def _solve(self, g: np.ndarray, coupling: bool) -> tuple[np.ndarray, float]:
        """Factorize at the current iterate and solve for the direction's parts: the base,
        the unit centring target and (with ``coupling``) one column per coupling row;
        also the largest relative residual of the iterate."""
        s, z, p = self.s, self.z, self._p
        rd, re, rp, residual = self._residuals(g)
        D = z / s
        lu = self._factor(D)
        # Direction for target mu: rhs = base + mu * unit - [M' dlam; 0].
        base = np.concatenate([-rd - self.AT @ (z * rp / s - z), -re])
        unit = np.concatenate([-self.AT @ (1.0 / s), np.zeros(p)])
        rhs = np.column_stack([base, unit])
        if coupling:
            coupling_columns = np.vstack([self._MT, np.zeros((p, self._MT.shape[1]))])
            rhs = np.column_stack([rhs, coupling_columns])
        # Without the coupling columns (local centring) the multipliers cannot move.
        sol = lu.solve(rhs)
        self._cache = (sol, rp, D, lu)
        return sol, residual

    def _factor(self, D: np.ndarray) -> spla.SuperLU:
        Kxx = (self.H + self.AT @ sp.diags(D) @ self.A).tocsc()
        # Relative to H, not to the barrier terms: those grow without bound as slacks
        # reach zero, and a regularization that grew with them left equality residuals
        # of 1e-4 where bounds and an equality were nearly dependent.
        delta = _STATIC_REG * self._h_scale
        K = sp.bmat([[Kxx, self.ET], [self.E, -delta * sp.identity(self._p)]], format="csc")
        return spla.splu(K)

    def block(self, g: np.ndarray) -> BarrierBlock:
        """Factorize the barrier KKT system at the current iterate with linear cost ``g``.

        Returns
        -------
        BarrierBlock
            Its parts of :class:`SchurBlock`.
        """
        x = self.x
        sol, residual = self._solve(g, coupling=True)
        X = sol[: self.n]
        hessian = np.asarray(self.M @ X[:, 2:])
        hessian = 0.5 * (hessian + hessian.T)
        cost = float(0.5 * x @ (self.H @ x) + g @ x)
        return BarrierBlock(hessian=hessian, shift=np.asarray(self.M @ X[:, 0]),
                            centring=np.asarray(self.M @ X[:, 1]),
                            coupling=np.asarray(self.M @ x), gap=float(self.s @ self.z),
                            residual=residual, cost=cost)

    def step(self, dlam: np.ndarray, mu: float) -> tuple[float, float]:
        """Step along the direction for multiplier change ``dlam`` and target ``mu``.

        A coupled step (after :meth:`block`) that the boundary cuts short takes the
        correction of ``CORRECTOR_WEIGHT`` times its products ``ds dz``
        (:meth:`correction`) when that lengthens the shorter of its two step lengths,
        then Gondzio's centrality correction (``CENTRALITY_REACH``) on the same terms.

        Parameters
        ----------
        dlam : (t,) ndarray
            Change of the coupling multipliers, counted from those of the last block.
        mu : float
            Centring target of the complementarity products.

        Returns
        -------
        primal_step, dual_step : float
            The step lengths taken (fraction to the boundary of ``s`` and of ``z``).
        """
        if self._cache is None:
            raise RuntimeError("step before block")
        sol, rp, D, lu = self._cache
        self._cache = None
        full = sol[:, 0] + mu * sol[:, 1]
        coupled = sol.shape[1] > 2
        if coupled:
            full -= sol[:, 2:] @ dlam
        dx, dy = full[: self.n], full[self.n :]
        s, z = self.s, self.z
        Adx = self.A @ dx
        ds = -rp - Adx
        dz = (mu - s * z + z * rp) / s + D * Adx
        primal, dual = _fraction_to_boundary(s, ds), _fraction_to_boundary(z, dz)
        if coupled and CORRECTOR_WEIGHT > 0.0:
            (dx, dy, ds, dz), (primal, dual) = self._corrected(
                lu, D, mu, (dx, dy, ds, dz), (primal, dual))
        self.x = self.x + primal * dx
        self.s = s + primal * ds
        self.y = self.y + dual * dy
        self.z = z + dual * dz
        return primal, dual

    def _corrected(self, lu: spla.SuperLU, D: np.ndarray, mu: float,
                   direction: tuple[np.ndarray, ...], steps: tuple[float, float]
                   ) -> tuple[tuple[np.ndarray, ...], tuple[float, float]]:
        """The direction ``(dx, dy, ds, dz)`` and its step lengths after the second-order
        and the centrality correctors, each kept only where it lengthens the shorter step
        (a centrality corrector by more than 1 %)."""
        s, z = self.s, self.z
        for k in range(1 + CENTRALITY_CORRECTORS):
            shorter = min(steps)
            if shorter >= 1.0:
                break
            ds, dz = direction[2], direction[3]
            if k == 0:
                term, gain = CORRECTOR_WEIGHT * ds * dz, 1.0
            else:
                trial = min(1.0, shorter + CENTRALITY_REACH)
                products = (s + trial * ds) * (z + trial * dz)
                term = products - np.clip(products, CENTRALITY_BOX * mu, mu / CENTRALITY_BOX)
                gain = 1.01
            change = self.correction(lu, D, term)
            candidate = tuple(d + c for d, c in zip(direction, change, strict=True))
            longer = (_fraction_to_boundary(s, candidate[2]),
                      _fraction_to_boundary(z, candidate[3]))
            if min(longer) > gain * shorter:
                direction, steps = candidate, longer
            elif k > 0:
                break
        return direction, steps

    def correction(self, lu: spla.SuperLU, D: np.ndarray, term: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The change of a step that moves ``term`` to the right of its complementarity
        equations (Mehrotra's second-order correction, at fixed coupling multipliers).

        The step solves ``z ds + s dz = mu - s z`` linearized; with ``ds dz`` its products
        would be exact. The correction ``(cx, cy, cs, cz)`` solves the same KKT system
        with every residual zero but ``z cs + s cz = -term``: the local rows stay as the
        step leaves them, and the change of the coupling image ``M cx`` goes into the
        coupling residual of the next block, which the coordinator's next direction
        removes (kept out with a change of the agent's multipliers, the start took 44
        rounds instead of 24 on the cold Barcelona-size 24 h QP; left in, 19).

        Parameters
        ----------
        lu : SuperLU
            The barrier KKT system factorized at this iterate.
        D : (m,) ndarray
            ``z / s`` at this iterate.
        term : (m,) ndarray
            The products moved to the right-hand side (the step's ``ds dz``, weighted).

        Returns
        -------
        cx, cy, cs, cz : ndarray
            The correction of ``x``, of the equality multipliers, of ``s`` and of ``z``.
        """
        w = term / self.s
        sol = lu.solve(np.concatenate([self.AT @ w, np.zeros(self._p)]))
        cx, cy = sol[: self.n], sol[self.n :]
        Acx = self.A @ cx
        return cx, cy, -Acx, -w + D * Acx

    @property
    def pairs(self) -> int:
        """Number of slack and multiplier pairs."""
        return int(self.s.size)
