"""A second interior-point solver for an agent's active-set proposals: Clarabel.

PIQP proposes the active sets; on some badly scaled local QPs (a change of units
``x = 1e-3 y``: Hessian eigenvalues 1e-7 to 1e-6 beside bounds of 1e3) it reaches its
iteration limit whatever the limit and the cost scaling, where Clarabel converges. The
proposal is only a guess: the active set built from it is certified (or corrected) by
the homotopy, so the solver's tolerance never decides the answer.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from agents.qp.local_qp import LocalQP


def clarabel_point(qp: LocalQP, g: np.ndarray, bl: np.ndarray, bu: np.ndarray,
                   tol: float) -> tuple[np.ndarray, np.ndarray] | None:
    """Point and stacked multipliers of ``min 1/2 x'Hx + g'x`` s.t. ``bl <= [x; G x] <= bu``.

    Parameters
    ----------
    qp : LocalQP
        The local problem (``H``, the stacked rows ``G``: equalities first).
    g : (n,) ndarray
        Linear cost.
    bl, bu : (n + p + m,) ndarray
        Stacked bounds of the variables, the equality rows and the inequality rows.
    tol : float
        Clarabel's feasibility and gap tolerance.

    Returns
    -------
    (x, mu) or None
        ``mu`` in the agents' convention (positive where an upper side is active,
        negative where a lower one is, equality rows signed as PIQP's ``y``); ``None``
        when Clarabel does not solve the problem either.
    """
    import clarabel

    n, p = qp.n, qp.p
    G = sp.csr_matrix(qp.G)
    rows = sp.vstack([sp.identity(n, format="csr"), G], format="csr")
    eq = np.arange(n, n + p)
    up = np.flatnonzero(np.isfinite(bu))
    up = up[(up < n) | (up >= n + p)]
    lo = np.flatnonzero(np.isfinite(bl))
    lo = lo[(lo < n) | (lo >= n + p)]
    # Clarabel's form: A x + s = b with s in {0} for the equalities and s >= 0 otherwise.
    A = sp.vstack([rows[eq], rows[up], -rows[lo]], format="csc")
    b = np.concatenate([bu[eq], bu[up], -bl[lo]])
    cones = []
    if p:
        cones.append(clarabel.ZeroConeT(p))
    if up.size + lo.size:
        cones.append(clarabel.NonnegativeConeT(int(up.size + lo.size)))
    settings = clarabel.DefaultSettings()
    settings.verbose = False
    settings.max_iter = 500
    settings.tol_gap_abs = settings.tol_gap_rel = settings.tol_feas = tol
    solver = clarabel.DefaultSolver(sp.triu(sp.csc_matrix(qp.H), format="csc"),
                                    np.asarray(g, dtype=float), A, b, cones, settings)
    solution = solver.solve()
    if solution.status not in (clarabel.SolverStatus.Solved,
                               clarabel.SolverStatus.AlmostSolved):
        return None
    z = np.asarray(solution.z)
    mu = np.zeros(n + qp.G.shape[0])
    mu[eq] = z[:p]
    mu[up] += z[p : p + up.size]
    mu[lo] -= z[p + up.size :]
    return np.asarray(solution.x), mu
