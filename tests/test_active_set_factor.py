"""The bordered factorization of a changing active set against dense KKT solves of the test's
own: after every join and leave, the projection of the changed row (the quantity a homotopy
kink needs), the point of a solve and the dual Hessian equal those of the dense system of
the current set.

Rows that leave are mostly those of the base factorization (a bound of a variable fixed in
the base, a general row of the base), whose base solves the factor knows without solving;
rows that join again after they left exercise the removal of a border."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import example, given
from hypothesis import strategies as st

from agents.qp.kkt import ActiveSetFactor
from agents.qp.local_qp import LocalQP

pytestmark = pytest.mark.timeout(120)


def _random_qp(rng: np.random.Generator, n: int) -> LocalQP:
    # A time-stage-like problem: tridiagonal H, rows on a few neighbouring variables.
    main = 2.0 + rng.random(n)
    off = -0.5 * rng.random(n - 1)
    H = sp.diags([off, main, off], [-1, 0, 1], format="csr")
    def rows(count: int) -> sp.csr_matrix:
        R = np.zeros((count, n))
        for i in range(count):
            start = int(rng.integers(0, n - 4))
            R[i, start : start + 4] = rng.standard_normal(4)
        return sp.csr_matrix(R)
    p, m = n // 10, n // 4
    lb, ub = -np.ones(n), np.ones(n)
    lb[0] = ub[0] = 0.25  # a fixed variable: an equality bound
    M = sp.csr_matrix(rng.standard_normal((3, n)) * (rng.random((3, n)) < 0.2))
    return LocalQP(H, M, rows(p), rng.standard_normal(p), rows(m), rng.random(m), lb, ub)


def _stacked_rows(qp: LocalQP) -> np.ndarray:
    return np.vstack([np.eye(qp.n), qp.G.toarray()])


def _kkt_matrix(qp: LocalQP, active: np.ndarray) -> np.ndarray:
    CW = _stacked_rows(qp)[active]
    w = active.size
    return np.block([[qp.H.toarray(), CW.T], [CW, np.zeros((w, w))]])


def _dense_projection(qp: LocalQP, active: np.ndarray, row: int) -> tuple[np.ndarray, np.ndarray]:
    """``p`` and stacked ``q`` with ``H p + C_W' q = c``, ``C_W p = 0`` (a dense solve)."""
    sol = np.linalg.solve(_kkt_matrix(qp, active),
                          np.concatenate([_stacked_rows(qp)[row], np.zeros(active.size)]))
    q = np.zeros(qp.n_rows)
    q[active] = sol[qp.n :]
    return sol[: qp.n], q


def _dense_dual_hessian(qp: LocalQP, active: np.ndarray) -> np.ndarray:
    """``-M P M'`` of the active set (``P M'`` from one dense KKT solve per coupling row)."""
    M = qp.M.toarray()
    rhs = np.vstack([M.T, np.zeros((active.size, M.shape[0]))])
    return -M @ np.linalg.solve(_kkt_matrix(qp, active), rhs)[: qp.n]


def _independent(qp: LocalQP, active: np.ndarray, row: int) -> bool:
    C = _stacked_rows(qp)
    rows = C[np.append(active, row)]
    return np.linalg.matrix_rank(rows, tol=1e-8) == rows.shape[0]


def _check_projection(kkt: ActiveSetFactor, qp: LocalQP, row: int) -> None:
    proj = kkt.projection_full(row)
    C = _stacked_rows(qp)
    c = C[row]
    # The factor's own answer solves the system (its backward error): within the relative
    # residual at which the factor's solves refactorize; 24,000 projections of 600 examples
    # reached 4.1e-11, 99.9 % of them below 5e-14.
    inactive = np.setdiff1d(np.arange(qp.n_rows), kkt.active)
    assert not np.any(proj.q[inactive])
    stationarity = qp.H @ proj.p + C.T @ proj.q - c
    size = 1.0 + np.max(np.abs(proj.p)) + np.max(np.abs(proj.q))
    assert np.max(np.abs(stationarity)) <= 1e-9 * size
    assert np.max(np.abs(C[kkt.active] @ proj.p), initial=0.0) <= 1e-9 * size
    assert proj.cpc == pytest.approx(float(c @ proj.p), rel=1e-11, abs=1e-11 * size)
    np.testing.assert_allclose(proj.Mp, qp.M @ proj.p, atol=1e-11 * size, rtol=0)
    _assert_near_dense(qp, kkt.active, (proj.p, proj.q), _dense_projection(qp, kkt.active, row))


def _assert_near_dense(qp: LocalQP, active: np.ndarray, actual: tuple[np.ndarray, ...],
                       dense: tuple[np.ndarray, ...]) -> None:
    """Each array within 1e-9 of the dense solve's (scaled by its size), or within rounding
    times the KKT system's condition number on a nearly dependent set: the rows'
    independence test admits singular values down to 1e-8, and on systems of condition
    2e10 and 7e11 two exact solves differed by 2e-9 (a projection's q) and 1.3e-7 (a
    dual Hessian), the factor's answer as near to a refined solve as the dense one."""
    errors = [float(np.max(np.abs(a - d), initial=0.0)) / (1.0 + float(np.max(np.abs(d))))
              for a, d in zip(actual, dense, strict=True)]
    tol = 1e-9
    if max(errors) > tol:
        tol = max(tol, 1e-15 * float(np.linalg.cond(_kkt_matrix(qp, active))))
    assert max(errors) <= tol, (errors, tol)


@given(seed=st.integers(0, 2**32 - 1), n=st.sampled_from([24, 90, 200]),
       max_borders=st.sampled_from([3, 24]))
# The first set holds nearly dependent rows (smallest singular value 1.6e-5); once they
# left, solves on borders over that base had stationarity 1e-8 instead of 1e-16.
@example(seed=4661031, n=90, max_borders=24)
# A set of condition 2.2e10 after a leave: two exact projections' q 2.3e-9 apart.
@example(seed=476157, n=200, max_borders=3)
# A first set of condition 6.9e11: the dense and the factor's dual Hessians 1.3e-7 apart.
@example(seed=29737, n=90, max_borders=24)
def test_projections_and_solves_follow_every_change_of_the_active_set(
        seed: int, n: int, max_borders: int) -> None:
    # n = 24: the dense base; n = 90: the banded base (its KKT system above 64 unknowns);
    # 3 borders: the base is refactorized often, and the base rows change with it.
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, n)
    bounds = rng.choice(np.arange(1, n), size=n // 6, replace=False)
    general = n + rng.choice(np.arange(qp.G.shape[0]), size=qp.G.shape[0] // 3, replace=False)
    active = np.array([0], dtype=np.int64)
    for row in np.concatenate([n + np.arange(qp.p), bounds, general]):
        if row not in active and _independent(qp, active, int(row)):
            active = np.sort(np.append(active, row))
    upper = rng.random(active.size) < 0.5
    kkt = ActiveSetFactor(qp, active, upper, max_borders=max_borders)
    # No borders yet: from the base itself.
    _assert_near_dense(qp, kkt.active, (kkt.dual_hessian(),),
                       (_dense_dual_hessian(qp, kkt.active),))
    left: list[int] = []
    base_leaves = 0
    for _ in range(40):
        inequality = kkt.active[~qp.is_eq[kkt.active]]
        if (rng.random() < 0.5 or not left) and inequality.size:
            row = int(rng.choice(inequality))
            base_leaves += bool(np.isin(row, kkt.base.active))
            kkt.leave(row)
            _check_projection(kkt, qp, row)  # the row that just left, as at a kink
            left.append(row)
        else:
            # A row that left before (its border goes), or one never active.
            inactive = np.setdiff1d(np.flatnonzero(~qp.is_eq), kkt.active)
            row = int(rng.choice(left) if rng.random() < 0.7 else rng.choice(inactive))
            if row in kkt.active or not _independent(qp, kkt.active, row):
                continue
            _check_projection(kkt, qp, row)  # before it joins, as at a kink
            kkt.join(row, bool(rng.random() < 0.5))
            if row in left:
                left.remove(row)
        g = rng.standard_normal(n)
        h = rng.standard_normal(kkt.active.size)
        h[kkt.active == 0] = 0.25
        x, mu = kkt.solve(g, h)
        C = _stacked_rows(qp)
        np.testing.assert_allclose(C[kkt.active] @ x, h, atol=1e-9 * (1.0 + np.max(np.abs(x))))
        stationarity = qp.H @ x + g + C.T @ mu
        assert np.max(np.abs(stationarity)) <= 1e-8 * (1.0 + np.max(np.abs(mu)))
        inactive_rows = np.setdiff1d(np.arange(qp.n_rows), kkt.active)
        assert not np.any(mu[inactive_rows])
        # The piece's Hessian: from the base factorization when there are no borders.
        _assert_near_dense(qp, kkt.active, (kkt.dual_hessian(),),
                           (_dense_dual_hessian(qp, kkt.active),))
    assert base_leaves  # rows of the base factorization left (the solves known without one)
