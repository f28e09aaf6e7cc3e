"""The KKT system of one active set of a local QP, factorized as a band (pure numerics).

For an active set ``W`` = fixed variables ``F`` (active bounds and variables
with ``lb = ub``) and active general rows ``R`` (equalities and active
inequalities of ``[Aeq; A]``), the free variables ``z = x[free]`` and the row
multipliers ``nu`` solve::

    [H_ff  G_f'] [z ]   [-(g + H_:F x_F)_f]
    [G_f   0   ] [nu] = [ h_R - G_RF x_F  ]

where ``g`` is the linear cost (with the coupling term ``M' lam``) and ``h``
the values of the active rows. The multipliers of the fixed variables follow
from stationarity: ``mu_F = -(H x + g + G' nu)_F``. Only the free variables
enter the matrix.

The matrix is ordered by reverse Cuthill-McKee (the time stages of an MPC
problem come out as a band of a few dozen) and factorized with LAPACK's
banded LU (``dgbtrf``, partial pivoting): a factorization of an active set of
a water-network agent takes a fraction of a millisecond, so a change of the
active set is a refactorization, not an update. Solves are linear in
``(g, h)``, so the same call gives points and the directions of a homotopy.
"""

from __future__ import annotations

from types import ModuleType
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp
from scipy.linalg import lapack
from scipy.sparse.csgraph import reverse_cuthill_mckee

from agents.qp.local_qp import LocalQP, SingularActiveSetError

__all__ = [
    "BORDER_DROP", "BORDER_FIX", "BORDER_ROW", "BORDER_VAR", "ActiveSetFactor", "ReducedKKT",
    "RowProjection", "kink_kernels",
]

#: Relative pivot of the banded LU below which the active rows count as dependent.
_SINGULAR_PIVOT = 1e-12
#: KKT systems up to this size are factorized dense (no ordering, no band).
_DENSE_SIZE = 64


class ReducedKKT:
    """Banded LU of the KKT matrix of one active set, active bounds eliminated.

    Parameters
    ----------
    qp : LocalQP
        The local problem (its matrices; the bounds and the cost are passed to
        each solve, so the factorization survives any change of the vectors).
    active : (w,) int ndarray
        Stacked indices of the active rows, sorted ascending.
    upper : (w,) bool ndarray
        Which side of each active row is active (ignored for equality rows).

    Raises
    ------
    SingularActiveSetError
        If the active rows are linearly dependent (more rows than free
        variables, or a vanishing pivot).
    """

    def __init__(self, qp: LocalQP, active: np.ndarray, upper: np.ndarray) -> None:
        n = qp.n
        self.qp = qp
        self.active = np.asarray(active, dtype=np.int64)
        self.upper = np.asarray(upper, dtype=bool) | qp.is_eq[self.active]
        bmask = self.active < n
        self.F = self.active[bmask]
        self.gen = self.active[~bmask] - n
        free = np.ones(n, dtype=bool)
        free[self.F] = False
        self.free = free
        self.fi = np.flatnonzero(free)
        self.nf = int(self.fi.size)
        self.w = int(self.gen.size)
        self._factor()

    # -- factorization ---------------------------------------------------------------------

    def _factor(self) -> None:
        qp, n = self.qp, self.qp.n
        nf, w = self.nf, self.w
        size = nf + w
        self.size = size
        self._dense_lu = None
        if size == 0:
            return
        if w > nf:
            raise SingularActiveSetError(f"{w} active rows on {nf} free variables")
        pos = np.full(n, -1, dtype=np.int64)
        pos[self.fi] = np.arange(nf)
        row_pos = np.full(qp.G.shape[0], -1, dtype=np.int64)
        row_pos[self.gen] = nf + np.arange(w)
        hr, hc, hv = qp._H_coo
        keep = self.free[hr] & self.free[hc]
        gr, gc, gv = qp._G_coo
        gkeep = (row_pos[gr] >= 0) & self.free[gc]
        gi, gj, gval = row_pos[gr[gkeep]], pos[gc[gkeep]], gv[gkeep]
        if w and np.bincount(gi - nf, minlength=w).min() == 0:
            raise SingularActiveSetError("an active row has no free variable")
        rows = np.concatenate([pos[hr[keep]], gi, gj])
        cols = np.concatenate([pos[hc[keep]], gj, gi])
        vals = np.concatenate([hv[keep], gval, gval])
        # Each pivot is judged against its own column: the rows' pivots are of the order
        # |G|^2 / |H|, so one scale for the whole matrix calls a well-posed set with a
        # Hessian of 1e6 beside rows of 1 dependent.
        colmax = np.zeros(size)
        np.maximum.at(colmax, cols, np.abs(vals))
        colmax = np.maximum(colmax, 1e-300)
        self._dense_lu: tuple[np.ndarray, np.ndarray] | None = None
        if size <= _DENSE_SIZE:
            K = np.zeros((size, size))
            K[rows, cols] = vals
            lu, piv, info = lapack.dgetrf(K)
            if info != 0 or not np.all(np.abs(np.diag(lu)) > _SINGULAR_PIVOT * colmax):
                raise SingularActiveSetError("dependent active rows (vanishing pivot)")
            self._dense_lu = (lu, piv)
            return
        pattern = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(size, size))
        perm = reverse_cuthill_mckee(pattern, symmetric_mode=True).astype(np.int64)
        inv = np.empty(size, dtype=np.int64)
        inv[perm] = np.arange(size)
        pr, pc = inv[rows], inv[cols]
        band = int(np.max(np.abs(pr - pc))) if rows.size else 0
        ab = np.zeros((3 * band + 1, size))
        np.add.at(ab, (2 * band + pr - pc, pc), vals)
        lub, piv, info = lapack.dgbtrf(ab, band, band)
        if info < 0:
            raise RuntimeError(f"dgbtrf: illegal argument {-info}")
        pivots = np.abs(lub[2 * band])
        if info > 0 or not np.all(pivots > _SINGULAR_PIVOT * colmax[perm]):
            raise SingularActiveSetError("dependent active rows (vanishing pivot)")
        self._band = band
        self._lub = lub
        self._piv = piv
        self._perm = perm

    def solve_reduced(self, rhs: np.ndarray) -> np.ndarray:
        """Solve the reduced KKT system for one or several right-hand sides (rows = unknowns)."""
        if self.size == 0:
            return rhs
        if self._dense_lu is not None:
            sol, info = lapack.dgetrs(self._dense_lu[0], self._dense_lu[1],
                                      np.asarray(rhs, dtype=float))
            return sol
        permuted = np.asarray(rhs, dtype=float)[self._perm]
        sol, info = lapack.dgbtrs(self._lub, self._band, self._band, permuted, self._piv)
        if info != 0:
            raise RuntimeError(f"dgbtrs failed with {info}")
        out = np.empty_like(sol)
        out[self._perm] = sol
        return out

    # -- points and directions -------------------------------------------------------------

    def active_values(self, bl: np.ndarray, bu: np.ndarray) -> np.ndarray:
        """Values ``h`` of the active rows (their active side of ``[bl, bu]``)."""
        return np.where(self.upper, bu[self.active], bl[self.active])

    def solve(self, g: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Primal point and signed stacked multipliers for cost ``g`` and active values ``h``.

        The map is linear in ``(g, h)``: with the rates ``(dg, dh)`` it gives the
        direction of a homotopy.
        """
        qp, n = self.qp, self.qp.n
        bmask = self.active < n
        x = np.zeros(n)
        x[self.F] = h[bmask]
        rhs = np.concatenate([-(g + qp.Hm @ x)[self.fi], h[~bmask] - (qp.Gm @ x)[self.gen]])
        sol = self.solve_reduced(rhs)
        x[self.fi] = sol[: self.nf]
        mu = np.zeros(qp.n_rows)
        mu[n + self.gen] = sol[self.nf :]
        mu[self.F] = -(qp.Hm @ x + g + qp.transpose_times(mu))[self.F]
        return x, mu

    def projection(self, row: int) -> tuple[np.ndarray, float]:
        """``p = P c`` for stacked row ``row`` (``P`` the null-space projector of the active
        rows in the ``H^-1`` metric) and ``c' P c``.

        ``c' P c`` is zero exactly when the row depends on the active rows;
        ``M p / sqrt(c' P c)`` is the rank-one change of the dual Hessian when
        the row joins (or, for the new active set, leaves) the active set.
        """
        qp, n = self.qp, self.qp.n
        a = np.zeros(n)
        if row < n:
            a[row] = 1.0
        else:
            start, end = qp.G.indptr[row - n], qp.G.indptr[row - n + 1]
            a[qp.G.indices[start:end]] = qp.G.data[start:end]
        p = np.zeros(n)
        if self.nf:
            rhs = np.concatenate([a[self.fi], np.zeros(self.w)])
            p[self.fi] = self.solve_reduced(rhs)[: self.nf]
        return p, float(a @ p)

    def coupling_sensitivity(self) -> tuple[np.ndarray, np.ndarray]:
        """``(cols, Xc)``: the coupling columns that reach a free variable and
        ``Xc = -P M'[:, cols]`` (the sensitivity ``dx/dlam`` on those columns).

        The dual Hessian of this active set is ``Q[:, cols] = M Xc`` (zero elsewhere).
        """
        qp, n = self.qp, self.qp.n
        MT = qp.MT_dense
        cols = np.flatnonzero(np.any(MT[self.fi] != 0.0, axis=0)) if self.nf else np.zeros(0, int)
        X = np.zeros((n, cols.size))
        if cols.size:
            rhs = np.zeros((self.size, cols.size))
            rhs[: self.nf] = -MT[np.ix_(self.fi, cols)]
            X[self.fi] = self.solve_reduced(rhs)[: self.nf]
        return cols, X

    def dual_hessian(self) -> np.ndarray:
        """The dual Hessian ``Q = -M P M'`` of this active set (symmetric, <= 0)."""
        qp = self.qp
        t = qp.M.shape[0]
        cols, X = self.coupling_sensitivity()
        Q = np.zeros((t, t))
        if cols.size:
            Q[:, cols] = qp.Mm @ X
            Q = 0.5 * (Q + Q.T)
        return Q


#: Relative KKT residual of a bordered solve beyond which the set is refactorized.
_RESIDUAL_TOL = 1e-9

#: Kinds of the borders of :class:`ActiveSetFactor` (the compiled kernels use the same).
BORDER_FIX, BORDER_VAR, BORDER_ROW, BORDER_DROP = 0, 1, 2, 3
_FIX, _VAR, _ROW, _DROP = BORDER_FIX, BORDER_VAR, BORDER_ROW, BORDER_DROP


class RowProjection(NamedTuple):
    """Projection of one stacked row ``c`` on the null space of the active rows.

    Attributes
    ----------
    p : ndarray
        ``P c`` (``H p + C_W' q = c``, ``C_W p = 0``).
    q : ndarray
        Stacked multipliers that make up the rest of ``c``.
    cpc : float
        ``c' p`` (zero exactly when the row depends on the active rows).
    Cp, Mp : ndarray
        Images of ``p`` under the stacked rows and the coupling rows.
    """

    p: np.ndarray
    q: np.ndarray
    cpc: float
    Cp: np.ndarray
    Mp: np.ndarray


class ActiveSetFactor:
    """The KKT system of a changing active set: a banded base factorization plus borders.

    A change of the active set (a row joins or leaves, a variable is fixed at a
    bound or freed) adds a border to the base factorization of
    :class:`ReducedKKT` instead of refactorizing (the Schur-complement method of
    Gill, Murray, Saunders and Wright). Each border costs one solve with the base
    factors; after ``max_borders`` borders the base is refactorized for the
    current active set. Borders by kind, relative to the base:

    ``fix``  a base-free variable fixed at a bound: constraint ``e_j' x = value``;
    ``var``  a base-fixed variable freed: a new unknown with its columns of ``H``, ``G``;
    ``row``  a general row joins: a new constraint;
    ``drop`` a base general row leaves: its multiplier is forced to zero.

    Parameters
    ----------
    qp : LocalQP
        The local problem.
    active, upper : ndarray
        Initial active set (sorted) and sides.
    max_borders : int
        Borders before the base is refactorized.

    Raises
    ------
    SingularActiveSetError
        If the initial active set is linearly dependent.
    """

    def __init__(self, qp: LocalQP, active: np.ndarray, upper: np.ndarray,
                 max_borders: int = 24) -> None:
        self.qp = qp
        self.max_borders = max_borders
        self.refactorizations = 0
        self._hdiag = qp.H.diagonal()
        self._rebase(np.asarray(active, dtype=np.int64), np.asarray(upper, dtype=bool))

    # -- state -------------------------------------------------------------------------------

    def _rebase(self, active: np.ndarray, upper: np.ndarray) -> None:
        qp = self.qp
        self.base = ReducedKKT(qp, active, upper)
        self.refactorizations += 1
        base = self.base
        self._base_pos = np.full(qp.n, -1, dtype=np.int64)
        self._base_pos[base.fi] = np.arange(base.nf)
        self._row_pos = np.full(qp.G.shape[0], -1, dtype=np.int64)
        self._row_pos[base.gen] = base.nf + np.arange(base.w)
        self._base_fixed = np.zeros(qp.n, dtype=bool)
        self._base_fixed[base.F] = True
        cap = self.max_borders + 2
        # Border columns and their base solves stored as rows: contiguous for the products.
        self._Bt = np.zeros((cap, base.size))
        self._Yt = np.zeros((cap, base.size))
        self._kind = np.zeros(cap, dtype=np.int64)
        self._idx = np.zeros(cap, dtype=np.int64)
        self._nb = 0
        #: ``(kind, index)`` of every border, in order (a list: searched at every change).
        self._keys: list[tuple[int, int]] = []
        #: The borders' Schur complement in its leading ``nb x nb`` block.
        self._S = np.zeros((cap, cap))
        self._S_lu: tuple[np.ndarray, np.ndarray] | None = None
        #: ``(stacked row, refactorizations, base solve)`` of the last projection.
        self._base_solve: tuple[int, int, np.ndarray] | None = None
        self._set_active(active, base.upper)

    def _set_active(self, active: np.ndarray, upper: np.ndarray) -> None:
        n = self.qp.n
        self.active = active
        self.upper = upper | self.qp.is_eq[active]
        bmask = active < n
        self._bmask = bmask
        self._fixed = np.zeros(n, dtype=bool)
        self._fixed[active[bmask]] = True
        # Fixed in the base and still fixed: their values are known in every solve.
        self._known = bmask.copy()
        self._known[bmask] = self._base_fixed[active[bmask]]

    @property
    def borders(self) -> int:
        """Borders on the current base."""
        return self._nb

    def active_values(self, bl: np.ndarray, bu: np.ndarray) -> np.ndarray:
        """Values of the active rows on their active side."""
        return np.where(self.upper, bu[self.active], bl[self.active])

    # -- borders -------------------------------------------------------------------------------

    def _column(self, kind: int, index: int,
                var_columns: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        """The border column of a new border (``var_columns``: see :meth:`_var_columns`)."""
        qp, base = self.qp, self.base
        b = np.zeros(base.size)
        if kind == _FIX:
            b[self._base_pos[index]] = 1.0
        elif kind == _DROP:
            b[self._row_pos[index]] = 1.0
        elif kind == _ROW:
            start, end = qp.G.indptr[index], qp.G.indptr[index + 1]
            pos = self._base_pos[qp.G.indices[start:end]]
            ok = pos >= 0
            b[pos[ok]] = qp.G.data[start:end][ok]
        else:  # var: its column of H on base-free variables and of G on base rows
            assert var_columns is not None
            col_h, col_g = var_columns
            b[: base.nf] = col_h[base.fi]
            b[base.nf :] = col_g[base.gen]
        return b

    def _var_columns(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Variable ``index``'s columns of ``H`` and of ``G`` (dense; computed once for the
        border column and the border-border block of a ``var`` border)."""
        qp = self.qp
        return _column_of(qp.H, index, qp.n), _column_of(qp.GT, index, qp.G.shape[0])

    def _cross(self, kind: int, index: int,
               var_columns: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        """Entries of the border-border block between a new border and the existing ones."""
        qp, nb = self.qp, self._nb
        out = np.zeros(nb + 1)
        if kind not in (_VAR, _ROW):
            return out
        kinds, idx = self._kind[:nb], self._idx[:nb]
        # A border's index is a variable's or a general row's, by its kind: each column is
        # read only at the indices of its own kind (there may be more rows than variables).
        var = kinds == _VAR
        if kind == _VAR:
            assert var_columns is not None
            col_h, col_g = var_columns
            row = kinds == _ROW
            out[:nb][var] = col_h[idx[var]]
            out[:nb][row] = col_g[idx[row]]
            out[nb] = self._hdiag[index]
        else:
            out[:nb][var] = _column_of(qp.G, index, qp.n)[idx[var]]
        return out

    def _add_border(self, kind: int, index: int) -> None:
        nb = self._nb
        if nb == self._Bt.shape[0]:
            raise RuntimeError("border capacity exceeded")
        qp = self.qp
        if qp.dense:
            var_columns = self._var_columns(index) if kind == _VAR else None
            b = self._column(kind, index, var_columns)
            cross = self._cross(kind, index, var_columns)
        else:
            H, G, GT = qp.H, qp.G, qp.GT
            b, cross = kink_kernels().border_column(
                kind, index, self.base.size, qp.n, self._base_pos, self._row_pos, H.indptr,
                H.indices, H.data, G.indptr, G.indices, G.data, GT.indptr, GT.indices,
                GT.data, nb, self._kind, self._idx, self._hdiag)
        stacked = index if kind == _FIX else self.qp.n + index if kind == _ROW else -1
        cached = self._base_solve
        if stacked >= 0 and cached is not None and cached[0] == stacked \
                and cached[1] == self.refactorizations:
            # The projection of a joining row solved the base with this very column.
            y = cached[2]
        else:
            y = self.base.solve_reduced(b)
        if qp.dense:
            S = self._S
            if nb:
                S[nb, :nb] = S[:nb, nb] = cross[:nb] - self._Bt[:nb] @ y
            S[nb, nb] = cross[nb] - float(b @ y)
            self._Bt[nb] = b
            self._Yt[nb] = y
        else:
            kink_kernels().extend_borders(self._S, nb, cross, self._Bt, self._Yt, b, y)
        self._kind[nb] = kind
        self._idx[nb] = index
        self._keys.append((kind, index))
        self._nb = nb + 1
        self._S_lu = None

    def _find(self, kind: int, index: int) -> int:
        try:
            return self._keys.index((kind, index))
        except ValueError:
            return -1

    def _remove_border(self, k: int) -> None:
        nb = self._nb
        last = nb - 1
        if k != last:
            for arr in (self._Bt, self._Yt):
                arr[k:last] = arr[k + 1 : nb]
            self._kind[k:last] = self._kind[k + 1 : nb]
            self._idx[k:last] = self._idx[k + 1 : nb]
            S = self._S  # numpy buffers the overlapping copies
            S[k:last, :nb] = S[k + 1 : nb, :nb]
            S[:last, k:last] = S[:last, k + 1 : nb]
        del self._keys[k]
        self._nb = last
        self._S_lu = None

    def join(self, row: int, upper: bool) -> None:
        """Make stacked ``row`` active on the given side."""
        n = self.qp.n
        if row < n:
            k = self._find(_VAR, row)
            self._remove_border(k) if k >= 0 else self._add_border(_FIX, row)
        else:
            k = self._find(_DROP, row - n)
            self._remove_border(k) if k >= 0 else self._add_border(_ROW, row - n)
        pos = int(self.active.searchsorted(row))
        bound = row < n
        # Slices, not np.insert: this runs at every kink, and np.insert costs 20 us.
        active = _inserted(self.active, pos, row)
        sides = _inserted(self.upper, pos, bool(upper) or bool(self.qp.is_eq[row]))
        if self._nb > self.max_borders:
            self._rebase(active, sides)
            return
        self.active, self.upper = active, sides
        self._bmask = _inserted(self._bmask, pos, bound)
        self._known = _inserted(self._known, pos, bound and bool(self._base_fixed[row]))
        if bound:
            self._fixed[row] = True

    def leave(self, row: int) -> None:
        """Make stacked ``row`` inactive."""
        n = self.qp.n
        if row < n:
            k = self._find(_FIX, row)
            self._remove_border(k) if k >= 0 else self._add_border(_VAR, row)
        else:
            k = self._find(_ROW, row - n)
            self._remove_border(k) if k >= 0 else self._add_border(_DROP, row - n)
        pos = int(self.active.searchsorted(row))
        if pos == self.active.size or self.active[pos] != row:
            raise ValueError(f"row {row} is not active")
        active, sides = _removed(self.active, pos), _removed(self.upper, pos)
        if self._nb > self.max_borders:
            self._rebase(active, sides)
            return
        self.active, self.upper = active, sides
        self._bmask = _removed(self._bmask, pos)
        self._known = _removed(self._known, pos)
        if row < n:
            self._fixed[row] = False

    # -- solves ----------------------------------------------------------------------------------

    def _bordered(self, r0: np.ndarray, s: np.ndarray, row: int = -1,
                  z0: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        if z0 is None:
            z0 = self.base.solve_reduced(r0)
            if row >= 0:
                self._base_solve = (row, self.refactorizations, z0)
        nb = self._nb
        if not nb:
            return z0.copy(), np.zeros(0)
        lu, piv = self._border_lu()
        rhs = s - self._Bt[:nb] @ z0
        y, _info = lapack.dgetrs(lu, piv, rhs)
        return z0 - y @ self._Yt[:nb], y

    def _border_lu(self) -> tuple[np.ndarray, np.ndarray]:
        """LU factors of the borders' Schur complement (computed once per set of borders)."""
        if self._S_lu is None:
            lu, piv, info = lapack.dgetrf(self._S[: self._nb, : self._nb])
            if info != 0:
                raise np.linalg.LinAlgError("singular borders")
            self._S_lu = (lu, piv)
        return self._S_lu

    def _border_lu_kernel(self) -> tuple[np.ndarray, np.ndarray]:
        """The borders' LU factors as the kernels take them: transposed, and a placeholder
        when there are no borders.

        The transpose of dgetrf's Fortran-ordered factors is C-ordered at every size (a
        1 x 1 array is both orders): one compiled version of each kernel.
        """
        if not self._nb:
            return _NO_BORDERS
        lu, piv = self._border_lu()
        return lu.T, piv

    def _rhs(self, xrhs: np.ndarray, rowrhs: np.ndarray, fix_values: np.ndarray | None
             ) -> tuple[np.ndarray, np.ndarray]:
        base, nb = self.base, self._nb
        r0 = np.concatenate([xrhs[base.fi], rowrhs[base.gen]])
        kinds, idx = self._kind[:nb], self._idx[:nb]
        s = np.zeros(nb)
        var = kinds == _VAR
        s[var] = xrhs[idx[var]]
        row = kinds == _ROW
        s[row] = rowrhs[idx[row]]
        if fix_values is not None:
            fix = kinds == _FIX
            s[fix] = fix_values[idx[fix]]
        return r0, s

    def _assemble(self, z: np.ndarray, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        base, nb = self.base, self._nb
        x[base.fi] = z[: base.nf]
        nu = np.zeros(self.qp.G.shape[0])
        nu[base.gen] = z[base.nf :]
        if nb:
            kinds, idx = self._kind[:nb], self._idx[:nb]
            var = kinds == _VAR
            x[idx[var]] = y[var]
            row = kinds == _ROW
            nu[idx[row]] = y[row]
            drop = kinds == _DROP
            nu[idx[drop]] = 0.0
        return nu

    def solve(self, g: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Primal point and signed stacked multipliers for cost ``g`` and active values ``h``.

        Linear in ``(g, h)``.

        Raises
        ------
        SingularActiveSetError
            If the active set is linearly dependent.
        """
        try:
            x, mu = self._solve(g, h)
        except np.linalg.LinAlgError:
            # Singular borders: refactorize (raises SingularActiveSetError if dependent).
            self._rebase(self.active, self.upper)
            return self._solve(g, h)
        if self._nb and not self._accurate(g, h, x, mu):
            # Borders on a base of nearly dependent rows carry its conditioning into every
            # solve after those rows left (stationarity 1e-8 where a fresh factorization of
            # the same, well-conditioned set gives 1e-16): refactorize the current set.
            self._rebase(self.active, self.upper)
            x, mu = self._solve(g, h)
        return x, mu

    def _accurate(self, g: np.ndarray, h: np.ndarray, x: np.ndarray, mu: np.ndarray) -> bool:
        """Whether ``(x, mu)`` solves the active set's KKT system to rounding level."""
        qp = self.qp
        if not qp.dense:
            H, G, GT = qp.H, qp.G, qp.GT
            worst = kink_kernels().kkt_residual(
                x, mu, np.ascontiguousarray(g, dtype=float), np.ascontiguousarray(h, dtype=float),
                qp.n, self.active, H.indptr, H.indices, H.data, G.indptr, G.indices, G.data,
                GT.indptr, GT.indices, GT.data)
            return worst <= _RESIDUAL_TOL
        Hx, Cmu = qp.Hm @ x, qp.transpose_times(mu)
        stationarity = np.abs(Hx + g + Cmu) / (1.0 + np.abs(Hx) + np.abs(g) + np.abs(Cmu))
        Cx = qp.rows_times(x)[self.active]
        primal = np.abs(Cx - h) / (1.0 + np.abs(Cx) + np.abs(h))
        return max(float(np.max(stationarity, initial=0.0)),
                   float(np.max(primal, initial=0.0))) <= _RESIDUAL_TOL

    def _solve(self, g: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        qp, n = self.qp, self.qp.n
        if not qp.dense:
            return self._solve_compiled(np.ascontiguousarray(g, dtype=float),
                                        np.ascontiguousarray(h, dtype=float))
        bmask = self._bmask
        x = np.zeros(n)
        known = self.active[self._known]
        x[known] = h[self._known]
        values = np.zeros(n)
        values[self.active[bmask]] = h[bmask]
        rowvals = np.zeros(qp.G.shape[0])
        rowvals[self.active[~bmask] - n] = h[~bmask]
        r0, s = self._rhs(-(g + qp.Hm @ x), rowvals - qp.Gm @ x, values)
        z, y = self._bordered(r0, s)
        nu = self._assemble(z, y, x)
        mu = np.zeros(qp.n_rows)
        mu[n:] = nu
        fixed = self.active[bmask]
        mu[fixed] = -(qp.Hm @ x + g + qp.GTm @ nu)[fixed]
        return x, mu

    def _solve_compiled(self, g: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_solve` of a sparse problem: the base solve here, the rest compiled."""
        qp, base, nb = self.qp, self.base, self._nb
        kernels = kink_kernels()
        H, G, GT = qp.H, qp.G, qp.GT
        x, r0, s = kernels.solve_rhs(g, h, qp.n, self.active, self._bmask, self._known, base.fi,
                                     base.gen, H.indptr, H.indices, H.data, G.indptr,
                                     G.indices, G.data, nb, self._kind, self._idx)
        z0 = base.solve_reduced(r0)
        lu_t, piv = self._border_lu_kernel()
        return kernels.solve_point(z0, s, x, g, qp.n, qp.n_rows, self.active, self._bmask,
                                   base.fi, base.gen, nb, self._Bt, self._Yt, lu_t, piv,
                                   self._kind, self._idx, H.indptr, H.indices, H.data,
                                   GT.indptr, GT.indices, GT.data)

    def projection(self, row: int) -> tuple[np.ndarray, float]:
        """``p = P c`` of stacked ``row`` for the current active set, and ``c' P c``."""
        proj = self.projection_full(row)
        return proj.p, proj.cpc

    def projection_full(self, row: int) -> RowProjection:
        """``p`` and ``q`` with ``H p + C_W' q = c`` and ``C_W p = 0`` (``q`` stacked),
        ``c'p`` and the images ``C p`` and ``M p``.

        ``p`` is ``P c``; ``q`` are the multipliers that make up the rest of ``c``. They
        move the direction of a homotopy (and its images) across a change of the active
        set without a new solve.
        """
        try:
            return self._projection(row)
        except np.linalg.LinAlgError:
            self._rebase(self.active, self.upper)
            return self._projection(row)

    def _projection(self, row: int) -> RowProjection:
        if not self.qp.dense:
            return self._projection_compiled(row)
        qp, n = self.qp, self.qp.n
        a = _stacked_row(qp, row)
        r0, s = self._rhs(a, np.zeros(qp.G.shape[0]), None)
        z, y = self._bordered(r0, s, row, self._known_base_solve(row))
        p = np.zeros(n)
        nu = self._assemble(z, y, p)
        p[self._fixed] = 0.0
        Cp, Mp, Hp = qp.images(p)
        q = np.zeros(qp.n_rows)
        q[n:] = nu
        fixed = self.active[self._bmask]
        q[fixed] = (a - Hp - qp.GTm @ nu)[fixed]
        return RowProjection(p, q, float(a @ p), Cp, Mp)

    def _projection_compiled(self, row: int) -> RowProjection:
        """:meth:`_projection` of a sparse problem: the base solve here, the rest compiled."""
        qp, base, nb = self.qp, self.base, self._nb
        z0 = self._known_base_solve(row)
        if z0 is None:
            a = _stacked_row(qp, row)
            z0 = base.solve_reduced(np.concatenate([a[base.fi], np.zeros(base.w)]))
            self._base_solve = (row, self.refactorizations, z0)
        lu_t, piv = self._border_lu_kernel()
        img, G, GT = qp.images_operator, qp.G, qp.GT
        p, q, cpc, Cp, Mp = kink_kernels().project_row(
            row, qp.n, G.indptr, G.indices, G.data, base.fi, base.gen, z0, nb, self._Bt,
            self._Yt, lu_t, piv, self._kind, self._idx, self._fixed, self.active[self._bmask],
            img.indptr, img.indices, img.data, qp.n_rows, qp.M.shape[0], GT.indptr,
            GT.indices, GT.data)
        return RowProjection(p, q, float(cpc), Cp, Mp)

    def _known_base_solve(self, row: int) -> np.ndarray | None:
        """The base solve of stacked ``row``'s projection where it is known without a solve.

        A bound of a variable fixed in the base has no part in the base system (its
        right-hand side is zero), and a general row of the base is the base matrix's own
        column of its multiplier (the solve is that unit vector). These are the rows that
        leave the active set at most kinks: each saves a banded solve.
        """
        if row < self.qp.n:
            if self._base_pos[row] < 0:
                return np.zeros(self.base.size)
            return None
        k = self._row_pos[row - self.qp.n]
        if k < 0:
            return None
        z0 = np.zeros(self.base.size)
        z0[k] = 1.0
        return z0

    def dependence(self, row: int) -> np.ndarray:
        """``alpha`` (stacked) with ``c_row = sum_k alpha_k c_k`` over the active rows (valid when
        the row depends on them)."""
        fresh = ReducedKKT(self.qp, self.active, self.upper)
        qp, n = self.qp, self.qp.n
        a = _stacked_row(qp, row)
        sol = fresh.solve_reduced(np.concatenate([a[fresh.fi], np.zeros(fresh.w)]))
        alpha = np.zeros(qp.n_rows)
        alpha[n + fresh.gen] = sol[fresh.nf :]
        alpha[fresh.F] = a[fresh.F] - (qp.GTm @ alpha[n:])[fresh.F]
        return alpha

    def dual_hessian(self) -> np.ndarray:
        """Dual Hessian of the current active set.

        Without borders the base factorization is that of the current set (the sides
        of its rows do not enter the matrix); with borders a fresh factorization, whose
        solves carry no border's rounding into the piece.
        """
        if self._nb == 0:
            return self.base.dual_hessian()
        return ReducedKKT(self.qp, self.active, self.upper).dual_hessian()


def _inserted(values: np.ndarray, pos: int, value: int | bool) -> np.ndarray:
    """``values`` with ``value`` inserted at ``pos`` (a new array)."""
    out = np.empty(values.size + 1, dtype=values.dtype)
    out[:pos] = values[:pos]
    out[pos] = value
    out[pos + 1 :] = values[pos:]
    return out


def _removed(values: np.ndarray, pos: int) -> np.ndarray:
    """``values`` without entry ``pos`` (a new array)."""
    return np.concatenate([values[:pos], values[pos + 1 :]])


#: The factors passed for an empty Schur complement (unused).
_NO_BORDERS = (np.zeros((2, 2)), np.zeros(2, dtype=np.int32))


_KERNELS: list[ModuleType] = []


def kink_kernels() -> ModuleType:
    """The compiled kernels (:mod:`agents.qp.kink_kernels`), imported on first use.

    numba's import and the load of the cached kernels take most of a second: only the
    processes that follow a homotopy on a sparse problem pay it. (Kept here after the
    import: an import statement costs microseconds at every kink.)
    """
    if not _KERNELS:
        from agents.qp import kink_kernels as kernels

        _KERNELS.append(kernels)
    return _KERNELS[0]


def _stacked_row(qp: LocalQP, row: int) -> np.ndarray:
    """Stacked row ``row`` of ``[I; G]`` as a dense vector."""
    if row < qp.n:
        a = np.zeros(qp.n)
        a[row] = 1.0
        return a
    return _column_of(qp.G, row - qp.n, qp.n)


def _column_of(matrix: sp.csr_matrix, j: int, size: int) -> np.ndarray:
    """Row ``j`` of a CSR matrix as a dense vector (a column, for a symmetric matrix)."""
    out = np.zeros(size)
    start, end = matrix.indptr[j], matrix.indptr[j + 1]
    out[matrix.indices[start:end]] = matrix.data[start:end]
    return out
