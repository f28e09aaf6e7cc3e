"""Compiled kernels of a homotopy's kinks on sparse local QPs (pure numerics).

A kink of :func:`agents.qp.homotopy.follow` is a ratio test over all stacked rows, a
change of the bordered factorization, the projection of the row that changes and a
step along the ray, with a KKT solve now and then; in numpy each is some twenty calls
of a few microseconds, more than their arithmetic. Each kernel here is one loop
(numba, compiled on first use and cached beside this file); the LAPACK solves with the
banded base factorization stay with scipy. The numpy versions in
:mod:`agents.qp.homotopy` and :mod:`agents.qp.kkt` serve the small, dense problems
and are the reference of the tests.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import scipy.sparse as sp

from agents.qp.kkt import BORDER_DROP as _DROP
from agents.qp.kkt import BORDER_FIX as _FIX
from agents.qp.kkt import BORDER_ROW as _ROW
from agents.qp.kkt import BORDER_VAR as _VAR

__all__ = [
    "advance", "border_column", "extend_borders", "kkt_residual", "project_row", "ratio_test",
    "solve_point", "solve_rhs", "warm_up",
]

#: Arrays of every kernel (numba types them by their dtype and layout at the first call).
Array = np.ndarray



@numba.njit(cache=True, nogil=True)
def ratio_test(in_active: Array, fin_up: Array, fin_lo: Array, bu0: Array, bl0: Array,
               dbu: Array, dbl: Array, moving: bool, Cx: Array, Cdx: Array, dscale: float,
               row_l1: Array, rate_rounding: float, t: float, room: float, active: Array,
               upper: Array, ineq_rows: Array, mu: Array, dmu: Array
               ) -> tuple[float, int, bool, bool]:
    """First event within ``room``: ``(step, row, joins, upper_side)``, ``row = -1`` for none.

    The rule of :meth:`agents.qp.homotopy._RayData.ratio_test_numpy`: the same tolerances and
    the same first minimum of each kind of event, in one pass over the rows.
    ``rate_rounding`` is the rounding scale of a rate times ``max |dx|``.
    """
    best_up, row_up = math.inf, -1
    best_lo, row_lo = math.inf, -1
    for i in range(Cx.shape[0]):
        if in_active[i]:
            continue
        c = Cdx[i]
        if moving:
            r_up = c - dbu[i]
            r_lo = dbl[i] - c
        else:
            r_up = c
            r_lo = -c
        if r_up <= 0.0 and r_lo <= 0.0:
            continue
        tol = 1e-13 * (dscale + abs(c)) + rate_rounding * row_l1[i]
        if r_up > tol and fin_up[i]:
            gap = bu0[i] - Cx[i]
            if moving:
                gap += t * dbu[i]
            s = max(gap, 0.0) / r_up
            if s < best_up:
                best_up, row_up = s, i
        if r_lo > tol and fin_lo[i]:
            gap = Cx[i] - bl0[i]
            if moving:
                gap -= t * dbl[i]
            s = max(gap, 0.0) / r_lo
            if s < best_lo:
                best_lo, row_lo = s, i
    best, row, joins, up_side = math.inf, -1, True, True
    if row_up >= 0:
        best, row = best_up, row_up
    if row_lo >= 0 and best_lo < best:
        best, row, up_side = best_lo, row_lo, False
    has_ineq = False
    for k in range(active.shape[0]):
        if ineq_rows[active[k]]:
            has_ineq = True
            break
    if has_ineq:
        mu_max = 0.0
        for i in range(mu.shape[0]):
            mu_max = max(mu_max, abs(mu[i]))
        best_mu, row_mu = math.inf, -1
        for k in range(active.shape[0]):
            j = active[k]
            if not ineq_rows[j]:
                continue
            sign = 1.0 if upper[k] else -1.0
            dm = sign * dmu[j]
            if dm < -1e-13 * (1.0 + mu_max + abs(dm)):
                s = max(sign * mu[j], 0.0) / -dm
                if s < best_mu:
                    best_mu, row_mu = s, j
        if row_mu >= 0 and best_mu < best:
            best, row, joins = best_mu, row_mu, False
    if not math.isfinite(best) or best > room:
        return room, -1, False, False
    return best, row, joins, up_side


@numba.njit(cache=True, nogil=True)
def _row_dot(indptr: Array, indices: Array, data: Array, i: int, v: Array) -> float:
    """Row ``i`` of a CSR matrix times ``v`` (its entries in stored order, as scipy sums)."""
    acc = 0.0
    for k in range(indptr[i], indptr[i + 1]):
        acc += data[k] * v[indices[k]]
    return acc


@numba.njit(cache=True, nogil=True)
def kkt_residual(x: Array, mu: Array, g: Array, h: Array, n: int, active: Array,
                 H_indptr: Array, H_indices: Array, H_data: Array, G_indptr: Array,
                 G_indices: Array, G_data: Array, GT_indptr: Array, GT_indices: Array,
                 GT_data: Array) -> float:
    """Largest relative residual of an active set's KKT system at ``(x, mu)``.

    Stationarity ``H x + g + C' mu`` and the active rows ``C_W x - h``, each entry over
    ``1 +`` the sum of its terms' magnitudes (what rounding alone can leave).
    """
    worst = 0.0
    for j in range(n):
        hx = _row_dot(H_indptr, H_indices, H_data, j, x)
        cmu = mu[j]
        for k in range(GT_indptr[j], GT_indptr[j + 1]):
            cmu += GT_data[k] * mu[n + GT_indices[k]]
        r = abs(hx + g[j] + cmu) / (1.0 + abs(hx) + abs(g[j]) + abs(cmu))
        if r > worst:
            worst = r
    for k in range(active.size):
        a = active[k]
        cx = x[a] if a < n else _row_dot(G_indptr, G_indices, G_data, a - n, x)
        r = abs(cx - h[k]) / (1.0 + abs(cx) + abs(h[k]))
        if r > worst:
            worst = r
    return worst


@numba.njit(cache=True, nogil=True)
def _assemble(z: Array, y: Array, fi: Array, gen: Array, nb: int, kinds: Array, idx: Array,
              x: Array, m: int) -> Array:
    """The bordered solution ``(z, y)`` as a point (into ``x``) and row multipliers ``nu``
    (returned): :meth:`agents.qp.kkt.ActiveSetFactor._assemble`."""
    nf = fi.shape[0]
    for i in range(nf):
        x[fi[i]] = z[i]
    nu = np.zeros(m)
    for i in range(gen.shape[0]):
        nu[gen[i]] = z[nf + i]
    for k in range(nb):
        if kinds[k] == _VAR:
            x[idx[k]] = y[k]
        elif kinds[k] == _ROW:
            nu[idx[k]] = y[k]
        elif kinds[k] == _DROP:
            nu[idx[k]] = 0.0
    return nu


@numba.njit(cache=True, nogil=True)
def _border_solve(z0: Array, s: Array, nb: int, Bt: Array, Yt: Array, lu_t: Array,
                  piv: Array) -> tuple[Array, Array]:
    """The bordered system from its base solve ``z0``: ``y = S^-1 (s - B' z0)``,
    ``z = z0 - Y y`` (``S`` by its transposed LU factors ``lu_t`` and 0-based pivots)."""
    size = z0.shape[0]
    z = z0.copy()
    y = np.zeros(nb)
    if nb == 0:
        return z, y
    for k in range(nb):
        acc = 0.0
        for i in range(size):
            acc += Bt[k, i] * z0[i]
        y[k] = s[k] - acc
    for k in range(nb):  # the row interchanges of dgetrf, then L (unit) and U
        j = piv[k]
        if j != k:
            y[k], y[j] = y[j], y[k]
    for k in range(nb):
        acc = y[k]
        for j in range(k):
            acc -= lu_t[j, k] * y[j]
        y[k] = acc
    for k in range(nb - 1, -1, -1):
        acc = y[k]
        for j in range(k + 1, nb):
            acc -= lu_t[j, k] * y[j]
        y[k] = acc / lu_t[k, k]
    for k in range(nb):
        yk = y[k]
        for i in range(size):
            z[i] -= Yt[k, i] * yk
    return z, y


@numba.njit(cache=True, nogil=True)
def solve_rhs(g: Array, h: Array, n: int, active: Array, bmask: Array, known: Array,
              fi: Array, gen: Array, H_indptr: Array, H_indices: Array, H_data: Array,
              G_indptr: Array, G_indices: Array, G_data: Array, nb: int, kinds: Array,
              idx: Array) -> tuple[Array, Array, Array]:
    """The right-hand sides of :meth:`agents.qp.kkt.ActiveSetFactor._solve` for cost ``g``
    and active values ``h``: ``(x, r0, s)``, ``x`` holding the values of the variables
    fixed in the base and still fixed, ``r0`` the base system's side, ``s`` the borders'."""
    m = G_indptr.shape[0] - 1
    x = np.zeros(n)
    values = np.zeros(n)
    rowvals = np.zeros(m)
    for k in range(active.shape[0]):
        j = active[k]
        if known[k]:
            x[j] = h[k]
        if bmask[k]:
            values[j] = h[k]
        else:
            rowvals[j - n] = h[k]
    xr = np.empty(n)
    for i in range(n):
        xr[i] = -(g[i] + _row_dot(H_indptr, H_indices, H_data, i, x))
    rr = np.empty(m)
    for i in range(m):
        rr[i] = rowvals[i] - _row_dot(G_indptr, G_indices, G_data, i, x)
    nf = fi.shape[0]
    r0 = np.empty(nf + gen.shape[0])
    for i in range(nf):
        r0[i] = xr[fi[i]]
    for i in range(gen.shape[0]):
        r0[nf + i] = rr[gen[i]]
    s = np.zeros(nb)
    for k in range(nb):
        if kinds[k] == _VAR:
            s[k] = xr[idx[k]]
        elif kinds[k] == _ROW:
            s[k] = rr[idx[k]]
        elif kinds[k] == _FIX:
            s[k] = values[idx[k]]
    return x, r0, s


@numba.njit(cache=True, nogil=True)
def solve_point(z0: Array, s: Array, x: Array, g: Array, n: int, n_rows: int, active: Array,
                bmask: Array, fi: Array, gen: Array, nb: int, Bt: Array, Yt: Array,
                lu_t: Array, piv: Array, kinds: Array, idx: Array, H_indptr: Array,
                H_indices: Array, H_data: Array, GT_indptr: Array, GT_indices: Array,
                GT_data: Array) -> tuple[Array, Array]:
    """The point and the signed stacked multipliers of :meth:`agents.qp.kkt.ActiveSetFactor.
    _solve` from the base solve ``z0`` of :func:`solve_rhs`'s ``r0`` (``x`` in place)."""
    z, y = _border_solve(z0, s, nb, Bt, Yt, lu_t, piv)
    nu = _assemble(z, y, fi, gen, nb, kinds, idx, x, n_rows - n)
    mu = np.zeros(n_rows)
    mu[n:] = nu
    for k in range(active.shape[0]):
        if bmask[k]:
            j = active[k]
            hx = _row_dot(H_indptr, H_indices, H_data, j, x)
            mu[j] = -(hx + g[j] + _row_dot(GT_indptr, GT_indices, GT_data, j, nu))
    return x, mu


@numba.njit(cache=True, nogil=True)
def project_row(row: int, n: int, G_indptr: Array, G_indices: Array, G_data: Array,
                fi: Array, gen: Array, z0: Array, nb: int, Bt: Array, Yt: Array, lu_t: Array,
                piv: Array, kinds: Array, idx: Array, fixed: Array, fixed_rows: Array,
                img_indptr: Array, img_indices: Array, img_data: Array, n_rows: int,
                n_coupling: int, GT_indptr: Array, GT_indices: Array, GT_data: Array
                ) -> tuple[Array, Array, float, Array, Array]:
    """Projection of stacked ``row`` from its base solve ``z0``: ``(p, q, c'p, C p, M p)``.

    The computation of :meth:`agents.qp.kkt.ActiveSetFactor._projection` after the
    base solve: the borders' Schur complement (``lu_t``, ``piv``: the transpose of the
    factors of LAPACK's ``dgetrf``, C-ordered, and its 0-based pivots; ``Bt``, ``Yt`` the
    border columns and their base
    solves as rows), the point, its images under the stacked operator ``[C; M; H]``
    (CSR arrays ``img_*``) and the stacked multipliers ``q`` of the fixed variables.
    """
    a = np.zeros(n)
    if row < n:
        a[row] = 1.0
    else:
        r = row - n
        for k in range(G_indptr[r], G_indptr[r + 1]):
            a[G_indices[k]] = G_data[k]
    s = np.zeros(nb)
    for k in range(nb):
        if kinds[k] == _VAR:
            s[k] = a[idx[k]]
    z, y = _border_solve(z0, s, nb, Bt, Yt, lu_t, piv)
    p = np.zeros(n)
    nu = _assemble(z, y, fi, gen, nb, kinds, idx, p, G_indptr.shape[0] - 1)
    for i in range(n):
        if fixed[i]:
            p[i] = 0.0
    out = np.empty(img_indptr.shape[0] - 1)
    for i in range(out.shape[0]):
        out[i] = _row_dot(img_indptr, img_indices, img_data, i, p)
    q = np.zeros(n_rows)
    q[n:] = nu
    h0 = n_rows + n_coupling
    for k in range(fixed_rows.shape[0]):
        j = fixed_rows[k]
        q[j] = a[j] - out[h0 + j] - _row_dot(GT_indptr, GT_indices, GT_data, j, nu)
    cpc = 0.0
    for i in range(n):
        cpc += a[i] * p[i]
    return p, q, cpc, out[:n_rows], out[n_rows:h0]


@numba.njit(cache=True, nogil=True)
def _scatter(indptr: Array, indices: Array, data: Array, i: int, size: int, pos: Array,
             b: Array) -> Array:
    """Row ``i`` of a CSR matrix as a dense vector of ``size``; each entry ``j`` also goes to
    ``b[pos[j]]`` where ``pos[j] >= 0``."""
    dense = np.zeros(size)
    for k in range(indptr[i], indptr[i + 1]):
        j = indices[k]
        dense[j] = data[k]
        if pos[j] >= 0:
            b[pos[j]] = data[k]
    return dense


@numba.njit(cache=True, nogil=True)
def border_column(kind: int, index: int, size: int, n: int, base_pos: Array, row_pos: Array,
                  H_indptr: Array, H_indices: Array, H_data: Array, G_indptr: Array,
                  G_indices: Array, G_data: Array, GT_indptr: Array, GT_indices: Array,
                  GT_data: Array, nb: int, kinds: Array, idx: Array, h_diag: Array
                  ) -> tuple[Array, Array]:
    """The column ``b`` of a new border and its entries ``cross`` against the ``nb`` borders.

    The rule of :meth:`agents.qp.kkt.ActiveSetFactor._column` and ``_cross``: ``fix``
    and ``drop`` borders are unit columns; a ``row`` border is its row of ``G`` on the
    base-free variables; a ``var`` border its column of ``H`` on them and of ``G`` on the
    base rows. Only ``var`` and ``row`` borders meet each other outside the base.
    """
    b = np.zeros(size)
    cross = np.zeros(nb + 1)
    if kind == _FIX:
        b[base_pos[index]] = 1.0
    elif kind == _DROP:
        b[row_pos[index]] = 1.0
    elif kind == _ROW:
        row = _scatter(G_indptr, G_indices, G_data, index, n, base_pos, b)
        for k in range(nb):
            if kinds[k] == _VAR:
                cross[k] = row[idx[k]]
    else:  # var
        col_h = _scatter(H_indptr, H_indices, H_data, index, n, base_pos, b)
        col_g = _scatter(GT_indptr, GT_indices, GT_data, index, G_indptr.shape[0] - 1, row_pos,
                         b)
        for k in range(nb):
            if kinds[k] == _VAR:
                cross[k] = col_h[idx[k]]
            elif kinds[k] == _ROW:
                cross[k] = col_g[idx[k]]
        cross[nb] = h_diag[index]
    return b, cross


@numba.njit(cache=True, nogil=True)
def extend_borders(S: Array, nb: int, cross: Array, Bt: Array, Yt: Array, b: Array,
                   y: Array) -> None:
    """Append border ``nb`` (column ``b``, base solve ``y``) to the Schur complement ``S``
    and to the stored borders, in place (the buffers hold room for it)."""
    size = b.shape[0]
    for k in range(nb):
        acc = 0.0
        for i in range(size):
            acc += Bt[k, i] * y[i]
        S[nb, k] = S[k, nb] = cross[k] - acc
    acc = 0.0
    for i in range(size):
        acc += b[i] * y[i]
    S[nb, nb] = cross[nb] - acc
    Bt[nb, :] = b
    Yt[nb, :] = y


@numba.njit(cache=True, nogil=True)
def advance(x: Array, Cx: Array, dx: Array, dmu: Array, Cdx: Array, step: float, row: int,
            alpha: float, joined: bool, p: Array, q: Array, Cp: Array) -> tuple[float, bool]:
    """One kink of a homotopy, in place: the point moves by ``step`` along the old
    direction, the direction takes ``alpha`` times the changed row's projection.

    Returns ``max |dx|`` of the new direction and whether the new point is finite.
    """
    for i in range(x.shape[0]):
        x[i] += step * dx[i]
    for i in range(Cx.shape[0]):
        Cx[i] += step * Cdx[i]
    for i in range(dmu.shape[0]):
        dmu[i] += alpha * q[i]
    dmu[row] = -alpha if joined else 0.0
    dx_max = 0.0
    finite = True
    for i in range(dx.shape[0]):
        dx[i] += alpha * p[i]
        dx_max = max(dx_max, abs(dx[i]))
        finite = finite and math.isfinite(x[i])
    for i in range(Cdx.shape[0]):
        Cdx[i] += alpha * Cp[i]
    return dx_max, finite


_WARM: list[bool] = []


def warm_up() -> None:
    """Load (or compile) every kernel for the argument types of the kinks, once a process.

    The first call of a kernel loads its machine code from numba's cache (compiles it
    when there is none): an agent does this when it is built, not inside its first
    answer. The arguments are tiny arrays of the very types the kinks pass (scipy's
    CSR index arrays).
    """
    if _WARM:
        return
    # A problem of two variables, no general rows, no coupling: n_rows = 2, images [I; H].
    G = sp.csr_matrix((0, 2))
    GT = G.T.tocsr()
    img = sp.csr_matrix(np.vstack([np.eye(2), np.eye(2)]))
    f2, i2, b2 = np.zeros(2), np.zeros(2, dtype=np.int64), np.zeros(2, dtype=bool)
    none = np.zeros(0, dtype=np.int64)
    m2 = np.zeros((2, 2))
    lu_t = np.eye(2)
    piv = np.zeros(2, dtype=np.int32)
    ratio_test(b2, b2, b2, f2, f2, f2, f2, False, f2, f2, 1.0, f2, 0.0, 0.0, 1.0, i2, b2, b2,
               f2, f2)
    project_row(0, 2, G.indptr, G.indices, G.data, i2, none, f2, 0, m2, m2, lu_t, piv, i2, i2,
                b2, none, img.indptr, img.indices, img.data, 2, 0, GT.indptr, GT.indices,
                GT.data)
    border_column(0, 0, 2, 2, i2, none, img.indptr, img.indices, img.data, G.indptr,
                  G.indices, G.data, GT.indptr, GT.indices, GT.data, 0, i2, i2, f2)
    extend_borders(m2, 0, f2, m2, m2, f2, f2)
    x, _r0, s0 = solve_rhs(f2, f2, 2, i2, b2, b2, i2, none, img.indptr, img.indices, img.data,
                           G.indptr, G.indices, G.data, 0, i2, i2)
    solve_point(f2, s0, x, f2, 2, 2, i2, b2, i2, none, 0, m2, m2, lu_t, piv, i2, i2,
                img.indptr, img.indices, img.data, GT.indptr, GT.indices, GT.data)
    advance(f2, f2, f2, f2, f2, 0.0, 0, 0.0, False, f2, f2, f2)
    kkt_residual(f2, f2, f2, f2, 2, i2, img.indptr, img.indices, img.data, G.indptr, G.indices,
                 G.data, GT.indptr, GT.indices, GT.data)
    _WARM.append(True)
