"""Parametric solution of a local QP around one optimal active set (pure numerics).

For the local problem (after whitening with the Cholesky factor ``H = L L'``)

    g(lam) = min_x 1/2 x'Hx + f'x + lam' M x   s.t.  bl <= C x <= bu

and an optimal active set ``W`` with linearly independent rows ``G = C_W``, the
KKT system gives affine laws (``B = L^-1 G'``, ``B = Q_B R_B``, ``Cw = L^-1 M'``,
``Fw = L^-1 f``):

    x(lam)     = -L^-T (I - Q_B Q_B') (Fw + Cw lam) + L^-T Q_B R_B^-T h_W
    mu_W(lam)  = -R_B^-1 (R_B^-T h_W + Q_B' (Fw + Cw lam))

and on the critical region the local dual is the exact quadratic

    g(lam) = 1/2 lam' Q lam + q' lam + c,   Q = -(Cw'Cw - (Q_B'Cw)'(Q_B'Cw)),   q = M x0.

The region is primal feasibility of the rows outside ``W`` and the sign of the
multipliers of the inequality rows in ``W``. Rows of the region that do not
depend on ``lam`` are dropped (they hold at the computed point); the others
are scaled to unit norm so that a slack is a distance in lambda space.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla


@dataclass(frozen=True)
class AffineLaw:
    """Primal and multiplier laws of one active set.

    Attributes
    ----------
    X, x0 : (n, t), (n,) ndarray
        ``x(lam) = X lam + x0``.
    active : (w,) int ndarray
        Stacked-row indices of the independent active set.
    U, u0 : (w, t), (w,) ndarray
        Signed multipliers of the active rows, ``mu(lam) = U lam + u0``
        (positive: upper side active, negative: lower side active).
    """

    X: np.ndarray
    x0: np.ndarray
    active: np.ndarray
    U: np.ndarray
    u0: np.ndarray

    def x(self, lam: np.ndarray) -> np.ndarray:
        """Primal solution at ``lam``."""
        return self.X @ lam + self.x0

    def multipliers(self, lam: np.ndarray, n_rows: int) -> np.ndarray:
        """Signed multipliers of all ``n_rows`` stacked rows at ``lam`` (zero off the active set)."""
        mu = np.zeros(n_rows)
        mu[self.active] = self.U @ lam + self.u0
        return mu


@dataclass(frozen=True)
class PieceData:
    """The numbers of a dual piece (see :class:`agents.piece.DualPiece`) and its affine law."""

    Q: np.ndarray
    q: np.ndarray
    c: float
    region_H: np.ndarray
    region_k: np.ndarray
    law: AffineLaw


def independent_active_set(
    B: np.ndarray, order: np.ndarray, rank_tol: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pick a linearly independent subset of active rows, in priority order.

    In a Householder QR without pivoting ``|R_jj|`` is the norm of the part of
    column ``j`` orthogonal to the columns before it, so columns with a small
    ``|R_jj|`` depend on higher-priority ones and are dropped.

    Parameters
    ----------
    B : (n, w) ndarray
        Whitened active constraint normals as columns, already in ``order``.
    order : (w,) int ndarray
        Stacked-row index of each column of ``B``.
    rank_tol : float
        Relative threshold on ``|R_jj| / |B_j|``.

    Returns
    -------
    kept : (w',) int ndarray
        Stacked-row indices of the kept rows.
    Qb, Rb : ndarray
        Thin QR factors of the kept columns.
    """
    n, w = B.shape
    if w == 0:
        return np.zeros(0, dtype=int), np.zeros((n, 0)), np.zeros((0, 0))
    for _ in range(w):
        Qb, Rb = sla.qr(B, mode="economic", check_finite=False)
        diag = np.abs(np.diag(Rb))
        norms = np.linalg.norm(B[:, : diag.size], axis=0)
        dependent = diag <= rank_tol * np.maximum(norms, 1e-300)
        if diag.size < w:
            # More active rows than variables: the trailing ones are dependent.
            dependent = np.concatenate([dependent, np.ones(w - diag.size, dtype=bool)])
        if not np.any(dependent):
            return order, Qb, Rb
        # Dropping the first dependent column changes later residuals: drop and refactor.
        first = int(np.argmax(dependent))
        keep = np.ones(w, dtype=bool)
        keep[first] = False
        B, order, w = B[:, keep], order[keep], w - 1
        if w == 0:
            return np.zeros(0, dtype=int), np.zeros((n, 0)), np.zeros((0, 0))
    return order, Qb, Rb


def build_piece(
    L: np.ndarray,
    Hmat: np.ndarray,
    f: np.ndarray,
    C: np.ndarray,
    bl: np.ndarray,
    bu: np.ndarray,
    is_eq: np.ndarray,
    M: np.ndarray,
    Cw: np.ndarray,
    Fw: np.ndarray,
    x: np.ndarray,
    mu: np.ndarray,
    active_tol: float,
    rank_tol: float,
) -> PieceData:
    """Build the exact dual piece of the local QP around a solver's optimal point.

    Parameters
    ----------
    L : (n, n) ndarray
        Lower Cholesky factor of the (regularized) Hessian ``Hmat``.
    Hmat, f : ndarray
        Hessian and linear cost of the local QP (without the lambda term).
    C, bl, bu : ndarray
        Stacked constraint rows ``bl <= C x <= bu`` (bounds, equalities, inequalities).
    is_eq : (r,) bool ndarray
        Which stacked rows are equalities.
    M : (t, n) ndarray
        Coupling rows this subproblem touches.
    Cw, Fw : ndarray
        ``L^-1 M'`` (n x t) and ``L^-1 f``.
    x, mu : ndarray
        Solver's optimal point and signed multipliers at the current lambda;
        only the active set is taken from them, all numbers are recomputed.
    active_tol : float
        Multipliers with ``|mu| > active_tol * (1 + max|mu|)`` count as active.
    rank_tol : float
        Relative tolerance of the linear independence test.

    Returns
    -------
    PieceData
    """
    r = C.shape[0]
    mu_scale = 1.0 + (np.max(np.abs(mu)) if mu.size else 0.0)
    strong = np.abs(mu) > active_tol * mu_scale
    candidates = np.flatnonzero(is_eq | strong)
    # Equalities first, then strongest multipliers: dependent rows dropped last-come.
    priority = np.lexsort((-np.abs(mu[candidates]), ~is_eq[candidates]))
    order = candidates[priority]
    B = sla.solve_triangular(L, C[order].T, lower=True, check_finite=False) if order.size else np.zeros((L.shape[0], 0))
    active, Qb, Rb = independent_active_set(B, order, rank_tol)

    upper_side = mu[active] > 0.0
    h = np.where(upper_side | is_eq[active], bu[active], bl[active])

    QtC = Qb.T @ Cw
    QtF = Qb.T @ Fw
    proj_C = Cw - Qb @ QtC
    proj_F = Fw - Qb @ QtF
    if active.size:
        Rinv_t_h = sla.solve_triangular(Rb, h, trans="T", check_finite=False)
        shift = Qb @ Rinv_t_h
        U = -sla.solve_triangular(Rb, QtC, check_finite=False)
        u0 = -sla.solve_triangular(Rb, Rinv_t_h + QtF, check_finite=False)
    else:
        shift = np.zeros_like(Fw)
        U = np.zeros((0, Cw.shape[1]))
        u0 = np.zeros(0)
    X = -sla.solve_triangular(L, proj_C, lower=True, trans="T", check_finite=False)
    x0 = sla.solve_triangular(L, shift - proj_F, lower=True, trans="T", check_finite=False)

    Q = -(Cw.T @ Cw - QtC.T @ QtC)
    Q = 0.5 * (Q + Q.T)
    q = M @ x0
    c = float(0.5 * x0 @ (Hmat @ x0) + f @ x0)

    inactive = np.ones(r, dtype=bool)
    inactive[active] = False
    CX = C @ X
    Cx0 = C @ x0
    rows_H = []
    rows_k = []
    up = inactive & np.isfinite(bu)
    lo = inactive & np.isfinite(bl)
    rows_H.append(CX[up])
    rows_k.append(bu[up] - Cx0[up])
    rows_H.append(-CX[lo])
    rows_k.append(Cx0[lo] - bl[lo])
    ineq_active = ~is_eq[active]
    up_act = ineq_active & upper_side
    lo_act = ineq_active & ~upper_side
    rows_H.append(-U[up_act])
    rows_k.append(u0[up_act])
    rows_H.append(U[lo_act])
    rows_k.append(-u0[lo_act])
    region_H = np.vstack(rows_H)
    region_k = np.concatenate(rows_k)
    norms = np.linalg.norm(region_H, axis=1)
    coef_scale = max(1.0, float(np.max(norms))) if norms.size else 1.0
    keep = norms > 1e-12 * coef_scale
    region_H = region_H[keep] / norms[keep, None]
    region_k = region_k[keep] / norms[keep]
    law = AffineLaw(X=X, x0=x0, active=active, U=U, u0=u0)
    return PieceData(Q=Q, q=q, c=c, region_H=region_H, region_k=region_k, law=law)


# ---------------------------------------------------------------------------------------------
# Sparse active-set KKT with the active bounds eliminated (the fast path).
#
# For an active set W = (F, R) of fixed variables F (active bounds, and variables with
# lb = ub) and general rows R (equalities and active inequalities), the free variables
# z = x[f] solve
#
#     [H_ff  G_f'] [z ]   [-(f_f + M_f' lam + H_fF x_F)]
#     [G_f   0   ] [nu] = [ h_R - G_F x_F               ]
#
# with G = C_R (rows of [Aeq; A]); the multipliers of the fixed variables follow from
# stationarity, mu_F = -(H x + f + M' lam + G' nu)_F. One sparse LU of this matrix gives
# both the point solution at one lambda and the affine law (t + 1 right-hand sides).
# ---------------------------------------------------------------------------------------------

#: KKT systems up to this size (or denser than ``_DENSE_FILL``) use dense LU.
_DENSE_KKT = 160
_DENSE_FILL = 0.15
#: Relative LU pivot below which an active set counts as linearly dependent.
_SINGULAR_PIVOT = 1e-13


class SingularActiveSet(Exception):
    """The KKT matrix of an active set is singular (dependent active rows)."""


@dataclass(frozen=True)
class LocalQP:
    """Sparse data of ``min 1/2 x'Hx + f'x + lam'Mx  s.t.  bl <= [I; Aeq; A] x <= bu``.

    Stacked rows: the ``n`` bounds, then the ``p`` equalities, then the ``m`` inequalities
    (the same stacking as :func:`build_piece`).

    Attributes
    ----------
    H : (n, n) csr_matrix
        Hessian (already regularized, positive definite).
    M : (t, n) csr_matrix
        Coupling rows the subproblem touches.
    G : (p + m, n) csr_matrix
        General rows ``[Aeq; A]``.
    bl, bu : (n + p + m,) ndarray
        Stacked lower and upper bounds (``-inf`` / ``inf`` where absent).
    is_eq : (n + p + m,) bool ndarray
        Rows whose two sides coincide (equalities and fixed variables): their
        multipliers have no sign.
    """

    H: sp.csr_matrix
    M: sp.csr_matrix
    G: sp.csr_matrix
    bl: np.ndarray
    bu: np.ndarray
    is_eq: np.ndarray

    @classmethod
    def create(
        cls,
        H: sp.spmatrix | np.ndarray,
        M: sp.spmatrix | np.ndarray,
        Aeq: sp.spmatrix | np.ndarray,
        beq: np.ndarray,
        A: sp.spmatrix | np.ndarray,
        b: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
    ) -> LocalQP:
        """Stack the local constraints (bounds, equalities, inequalities)."""
        H = sp.csr_matrix(H, dtype=float)
        n = H.shape[0]
        Aeq = sp.csr_matrix(Aeq, dtype=float).reshape((-1, n)) if n else sp.csr_matrix((0, 0))
        A = sp.csr_matrix(A, dtype=float).reshape((-1, n)) if n else sp.csr_matrix((0, 0))
        p, m = Aeq.shape[0], A.shape[0]
        G = sp.vstack([Aeq, A], format="csr") if p + m else sp.csr_matrix((0, n))
        lb = np.asarray(lb, dtype=float)
        ub = np.asarray(ub, dtype=float)
        beq = np.asarray(beq, dtype=float)
        bl = np.concatenate([lb, beq, np.full(m, -np.inf)])
        bu = np.concatenate([ub, beq, np.asarray(b, dtype=float)])
        is_eq = np.zeros(n + p + m, dtype=bool)
        is_eq[n : n + p] = True
        is_eq[:n] = np.isfinite(lb) & (lb == ub)
        return cls(H=H, M=sp.csr_matrix(M, dtype=float), G=G, bl=bl, bu=bu, is_eq=is_eq)

    @property
    def n(self) -> int:
        """Number of variables."""
        return int(self.H.shape[0])

    @property
    def n_rows(self) -> int:
        """Number of stacked rows."""
        return int(self.bl.shape[0])

    def with_hessian(self, H: sp.spmatrix) -> LocalQP:
        """The same constraints with another Hessian (e.g. ADMM's augmented one)."""
        return LocalQP(sp.csr_matrix(H), self.M, self.G, self.bl, self.bu, self.is_eq)

    def rows_times(self, x: np.ndarray) -> np.ndarray:
        """Stacked ``C x = [x; G x]``."""
        return np.concatenate([x, self.G @ x])

    def transpose_times(self, mu: np.ndarray) -> np.ndarray:
        """``C' mu`` for stacked multipliers ``mu``."""
        n = self.n
        return mu[:n] + self.G.T @ mu[n:]

    def always_active(self) -> np.ndarray:
        """Rows active in every feasible point: equalities and fixed variables."""
        return np.flatnonzero(self.is_eq)


class ActiveSetKKT:
    """LU factorization of the KKT system of one active set, active bounds eliminated.

    Parameters
    ----------
    qp : LocalQP
        The local problem.
    active : (w,) int ndarray
        Stacked indices of the active rows, sorted ascending.
    upper : (w,) bool ndarray
        Which side of each active row is active (ignored for equality rows).

    Raises
    ------
    SingularActiveSet
        If the active rows are linearly dependent on the free variables.
    """

    def __init__(self, qp: LocalQP, active: np.ndarray, upper: np.ndarray) -> None:
        n = qp.n
        self.qp = qp
        self.active = np.asarray(active, dtype=int)
        self.upper = np.asarray(upper, dtype=bool)
        bmask = self.active < n
        self.F = self.active[bmask]
        self.gen = self.active[~bmask] - n
        self.xF = np.where(self.upper[bmask], qp.bu[self.F], qp.bl[self.F])
        free = np.ones(n, dtype=bool)
        free[self.F] = False
        self.fi = np.flatnonzero(free)
        self.nf = self.fi.size
        self.w = self.gen.size
        H_f = qp.H[self.fi]
        H_F = qp.H[self.F]
        self.Hff = H_f[:, self.fi].tocsc()
        self.HfF = H_f[:, self.F].tocsr()
        self.HFf = H_F[:, self.fi].tocsr()
        self.HFF = H_F[:, self.F].tocsr()
        Gw = qp.G[self.gen]
        self.Gf = Gw[:, self.fi].tocsr()
        self.GF = Gw[:, self.F].tocsr()
        gen_rows = n + self.gen
        self.hG = np.where(self.upper[~bmask], qp.bu[gen_rows], qp.bl[gen_rows]) - self.GF @ self.xF
        self._factor()

    def _factor(self) -> None:
        nf, w = self.nf, self.w
        size = nf + w
        self._dense = None
        self._lu = None
        if size == 0:
            return
        if w > nf:
            raise SingularActiveSet(f"{w} active rows on {nf} free variables")
        if w:
            K = sp.bmat([[self.Hff, self.Gf.T], [self.Gf, None]], format="csc")
        else:
            K = self.Hff
        if size <= _DENSE_KKT or K.nnz > _DENSE_FILL * size * size:
            Kd = K.toarray()
            lu, piv = sla.lu_factor(Kd, check_finite=False)
            pivots = np.abs(np.diag(lu))
            scale = max(float(np.max(np.abs(Kd))), 1e-300)
            if not np.all(pivots > _SINGULAR_PIVOT * scale):
                raise SingularActiveSet("dependent active rows (dense LU pivot)")
            self._dense = (lu, piv)
            return
        try:
            lu = spla.splu(K, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.1)
        except RuntimeError as err:  # exactly singular
            raise SingularActiveSet(str(err)) from err
        pivots = np.abs(lu.U.diagonal())
        scale = max(float(np.max(np.abs(K.data))), 1e-300) if K.nnz else 1.0
        if not np.all(pivots > _SINGULAR_PIVOT * scale):
            raise SingularActiveSet("dependent active rows (sparse LU pivot)")
        self._lu = lu

    def _solve(self, rhs: np.ndarray) -> np.ndarray:
        if rhs.shape[0] == 0:
            return rhs
        if self._dense is not None:
            return sla.lu_solve(self._dense, rhs, check_finite=False)
        assert self._lu is not None
        return self._lu.solve(np.asfortranarray(rhs))

    def point(self, f: np.ndarray, lam: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Solution and signed stacked multipliers of the equality-constrained QP at ``lam``."""
        qp, n = self.qp, self.qp.n
        g = f if lam is None or lam.size == 0 else f + qp.M.T @ lam
        rhs = np.concatenate([-(g[self.fi] + self.HfF @ self.xF), self.hG])
        sol = self._solve(rhs)
        x = np.empty(n)
        x[self.fi] = sol[: self.nf]
        x[self.F] = self.xF
        nu = sol[self.nf :]
        mu = np.zeros(qp.n_rows)
        mu[n + self.gen] = nu
        mu[self.F] = -(self.HFf @ x[self.fi] + self.HFF @ self.xF + g[self.F] + self.GF.T @ nu)
        return x, mu

    def law(self, f: np.ndarray) -> AffineLaw:
        """The affine primal and multiplier laws of this active set."""
        qp, n = self.qp, self.qp.n
        t = qp.M.shape[0]
        nf, w = self.nf, self.w
        MT = qp.M.T.tocsr()
        top = np.empty((nf, t + 1))
        top[:, :t] = -MT[self.fi].toarray()
        top[:, t] = -(f[self.fi] + self.HfF @ self.xF)
        bot = np.zeros((w, t + 1))
        bot[:, t] = self.hG
        sol = self._solve(np.vstack([top, bot]))
        Z, z0 = sol[:nf, :t], sol[:nf, t]
        UG, uG0 = sol[nf:, :t], sol[nf:, t]
        X = np.zeros((n, t))
        X[self.fi] = Z
        x0 = np.empty(n)
        x0[self.fi] = z0
        x0[self.F] = self.xF
        MF = MT[self.F].toarray()
        GFt = self.GF.T.tocsr()
        UF = -(self.HFf @ Z + MF + GFt @ UG)
        uF0 = -(self.HFf @ z0 + self.HFF @ self.xF + f[self.F] + GFt @ uG0)
        U = np.vstack([UF, UG])
        u0 = np.concatenate([uF0, uG0])
        return AffineLaw(X=X, x0=x0, active=self.active, U=U, u0=u0)


def kkt_piece(
    kkt: ActiveSetKKT, f: np.ndarray, tol: float
) -> tuple[PieceData, bool]:
    """The dual piece of a factorized active set (sparse counterpart of :func:`build_piece`).

    Parameters
    ----------
    kkt : ActiveSetKKT
        Factorized active set.
    f : (n,) ndarray
        Linear cost (without the lambda term).
    tol : float
        Tolerance of the consistency test of the region rows that do not depend on
        ``lam`` (they must hold: ``k >= -tol (1 + |bound|)``).

    Returns
    -------
    piece : PieceData
    consistent : bool
        Whether every lambda-independent region row holds. A piece whose constant rows
        fail is empty (the active set is not optimal for any lambda).
    """
    qp, n = kkt.qp, kkt.qp.n
    law = kkt.law(f)
    X, x0 = law.X, law.x0
    fi = kkt.fi
    Z = X[fi]
    Q = qp.M @ X
    Q = 0.5 * (Q + Q.T)
    q = qp.M @ x0
    c = float(0.5 * x0 @ (qp.H @ x0) + f @ x0)

    # inactive rows: free-variable bounds, then general rows outside the active set (stacked order)
    inactive_gen = np.ones(qp.G.shape[0], dtype=bool)
    inactive_gen[kkt.gen] = False
    ig = np.flatnonzero(inactive_gen)
    Gi = qp.G[ig]
    CX = np.vstack([Z, Gi[:, fi] @ Z]) if ig.size else Z
    Cx0 = np.concatenate([x0[fi], Gi @ x0])
    rows = np.concatenate([fi, n + ig])
    bu, bl = qp.bu[rows], qp.bl[rows]
    up = np.isfinite(bu)
    lo = np.isfinite(bl)
    act_ineq = ~qp.is_eq[kkt.active]
    up_act = act_ineq & kkt.upper
    lo_act = act_ineq & ~kkt.upper
    region_H = np.vstack([CX[up], -CX[lo], -law.U[up_act], law.U[lo_act]])
    region_k = np.concatenate([bu[up] - Cx0[up], Cx0[lo] - bl[lo], law.u0[up_act], -law.u0[lo_act]])
    bound_scale = np.concatenate([bu[up], bl[lo], np.zeros(int(up_act.sum() + lo_act.sum()))])
    norms = np.linalg.norm(region_H, axis=1)
    coef_scale = max(1.0, float(np.max(norms))) if norms.size else 1.0
    keep = norms > 1e-12 * coef_scale
    const_k = region_k[~keep]
    consistent = bool(np.all(const_k >= -tol * (1.0 + np.abs(bound_scale[~keep]))))
    region_H = region_H[keep] / norms[keep, None]
    region_k = region_k[keep] / norms[keep]
    piece = PieceData(Q=Q, q=q, c=c, region_H=region_H, region_k=region_k, law=law)
    return piece, consistent


def region_contains(piece: PieceData, lam: np.ndarray, tol: float) -> bool:
    """Whether ``lam`` lies in the piece's region (the test of :meth:`DualPiece.contains`)."""
    if piece.region_k.size == 0:
        return True
    scale = 1.0 + float(np.sqrt(lam @ lam)) + np.abs(piece.region_k)
    return bool(np.all(piece.region_k - piece.region_H @ lam >= -tol * scale))


def kkt_violations(
    qp: LocalQP,
    x: np.ndarray,
    mu: np.ndarray,
    in_active: np.ndarray,
    upper: np.ndarray,
    primal_tol: float,
    dual_tol: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows that violate optimality of an equality-constrained solution.

    Parameters
    ----------
    qp : LocalQP
        The local problem.
    x, mu : ndarray
        Solution and signed stacked multipliers of the active set.
    in_active : (r,) bool ndarray
        Active rows.
    upper : (r,) bool ndarray
        Active side (meaningful on active rows).
    primal_tol : float
        Feasibility tolerance, relative to ``1 + |bound|``.
    dual_tol : float
        Sign tolerance of the multipliers, relative to ``1 + max|mu|``.

    Returns
    -------
    above, below : (r,) bool ndarray
        Inactive rows above their upper / below their lower bound.
    wrong_sign : (r,) bool ndarray
        Active inequality rows whose multiplier has the wrong sign.
    """
    Cx = qp.rows_times(x)
    with np.errstate(invalid="ignore"):
        above = ~in_active & (Cx - qp.bu > primal_tol * (1.0 + np.abs(qp.bu)))
        below = ~in_active & (qp.bl - Cx > primal_tol * (1.0 + np.abs(qp.bl)))
    mu_tol = dual_tol * (1.0 + float(np.max(np.abs(mu), initial=0.0)))
    ineq = in_active & ~qp.is_eq
    wrong = ineq & ((upper & (mu < -mu_tol)) | (~upper & (mu > mu_tol)))
    return above, below, wrong
