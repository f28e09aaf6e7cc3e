"""The compiled kinks of sparse local QPs against the numpy ones and an independent solver.

Problems above :data:`~agents.qp.local_qp.DENSE_OPERATORS` variables (all, by default)
follow their homotopies with the kernels of :mod:`agents.qp.kink_kernels`; the numpy
kinks are their reference. Here the ratio test of each is asked the same questions (the
same events, bit for bit), whole rays are traced both ways on the same agent (the same
kinks and pieces), and coordinated solves of degenerate families at sizes that take the
compiled path are checked against the independent oracle, both for agents whose Python
parts multiply by dense copies of the operators (up to
:data:`~agents.qp.local_qp.DENSE_PRODUCTS` variables) and for larger ones."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agents.qp.homotopy import FixedBounds, _RayData
from agents.qp.kkt import kink_kernels
from agents.qp.local_agent import LocalAgent
from agents.qp.local_qp import DENSE_OPERATORS, DENSE_PRODUCTS, LocalQP
from coordinator.parametric import solve_parametric
from coordinator.transport import InProcessTransport
from plants.random_qp import random_problem
from tests.engine_oracle import UNIQUE_X_KINDS, assert_matches, max_local_violation, oracle
from tests.hypothesis_budget import examples
from tests.test_active_set_factor import _random_qp, _stacked_rows

pytestmark = pytest.mark.timeout(300)

SPARSE = DENSE_OPERATORS + 50
#: Agents whose Python parts multiply by the sparse operators too (above DENSE_PRODUCTS).
LARGE = max(DENSE_OPERATORS, DENSE_PRODUCTS) + 30


def _ray_data(rng: np.random.Generator, qp: LocalQP, moving: bool) -> _RayData:
    bl, bu = qp.bl.copy(), qp.bu.copy()
    dbl = np.where(np.isfinite(bl), rng.standard_normal(qp.n_rows), 0.0) if moving else None
    dbu = np.where(np.isfinite(bu), rng.standard_normal(qp.n_rows), 0.0) if moving else None
    zero = np.zeros(qp.n_rows)
    return _RayData(qp, bl, zero if dbl is None else dbl, bu, zero if dbu is None else dbu,
                    rng.standard_normal(qp.n))


@settings(max_examples=examples(20), deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_the_compiled_kkt_residual_is_the_dense_one(seed):
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, SPARSE)
    assert not qp.dense
    active = np.sort(np.concatenate([[0], rng.choice(np.arange(1, qp.n_rows), 20,
                                                     replace=False)])).astype(np.int64)
    x, g = rng.standard_normal(qp.n), rng.standard_normal(qp.n)
    mu, h = rng.standard_normal(qp.n_rows), rng.standard_normal(active.size)
    H, G, GT = qp.H, qp.G, qp.GT
    compiled = kink_kernels().kkt_residual(x, mu, g, h, qp.n, active, H.indptr, H.indices,
                                           H.data, G.indptr, G.indices, G.data, GT.indptr,
                                           GT.indices, GT.data)
    C = _stacked_rows(qp)
    Hx, Cmu, Cx = H.toarray() @ x, C.T @ mu, C[active] @ x
    stationarity = np.abs(Hx + g + Cmu) / (1 + np.abs(Hx) + np.abs(g) + np.abs(Cmu))
    primal = np.abs(Cx - h) / (1 + np.abs(Cx) + np.abs(h))
    assert compiled == pytest.approx(max(stationarity.max(), primal.max()), rel=1e-12)


@settings(max_examples=examples(60), deadline=None)
@given(seed=st.integers(0, 2**32 - 1), moving=st.booleans(), ties=st.booleans())
def test_the_compiled_ratio_test_finds_the_events_of_the_numpy_one(seed, moving, ties):
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, SPARSE)
    assert not qp.dense
    bounds = rng.choice(np.arange(1, qp.n), size=qp.n // 5, replace=False)
    active = np.sort(np.concatenate([[0], bounds, qp.n + np.arange(qp.p)])).astype(np.int64)
    # The ratio test reads only the active rows and their sides.
    kkt = SimpleNamespace(active=active, upper=(rng.random(active.size) < 0.5) | qp.is_eq[active])
    rays = _ray_data(rng, qp, moving)
    in_active = np.zeros(qp.n_rows, dtype=bool)
    in_active[kkt.active] = True
    Cx = np.clip(rng.standard_normal(qp.n_rows), qp.bl, qp.bu)
    Cdx = rng.standard_normal(qp.n_rows)
    mu = rng.standard_normal(qp.n_rows)
    dmu = rng.standard_normal(qp.n_rows)
    if ties:
        # Degenerate data: rows at their bounds (zero steps), rates of zero or at the
        # rounding tolerance, equal steps on several rows, multipliers at zero.
        at_bound = rng.random(qp.n_rows) < 0.3
        Cx = np.where(at_bound & np.isfinite(qp.bu), qp.bu, Cx)
        Cdx[rng.random(qp.n_rows) < 0.3] = 0.0
        Cdx[rng.random(qp.n_rows) < 0.05] = 1e-13
        Cdx[:20] = Cdx[0]
        mu[rng.random(qp.n_rows) < 0.3] = 0.0
    for t, room in [(0.0, 1.0), (0.3, 0.7), (0.0, 1e-9), (0.0, np.inf)]:
        for dx_size in [0.0, 1.0, 1e6]:
            compiled = rays.ratio_test(kkt, in_active, Cx, Cdx, mu, dmu, t, room, dx_size)
            reference = rays.ratio_test_numpy(kkt, in_active, Cx, Cdx, mu, dmu, t, room,
                                              dx_size)
            assert compiled == reference


@settings(max_examples=examples(30), deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_fixed_bounds_give_the_ray_data_of_zero_rates(seed):
    # The bounds an agent prepares once for all its rays: the same data, and the same
    # events in the ratio test, as bounds prepared with zero rates for each ray.
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, SPARSE)
    bl, bu = qp.bl.copy(), qp.bu.copy()
    free = ~qp.is_eq & (rng.random(qp.n_rows) < 0.3)  # one-sided and free rows too
    bl[free & (rng.random(qp.n_rows) < 0.7)] = -np.inf
    bu[free & (rng.random(qp.n_rows) < 0.7)] = np.inf
    fixed = FixedBounds(qp, bl, bu)
    zero = np.zeros(qp.n_rows)
    for _ray in range(3):
        dg = rng.standard_normal(qp.n) * 10.0 ** rng.integers(-3, 4)
        got, want = fixed.ray(dg), _RayData(qp, bl, zero, bu, zero, dg)
        for name in ("fin_up", "fin_lo", "bu0", "bl0", "dbu", "dbl", "ineq_rows"):
            np.testing.assert_array_equal(getattr(got, name), getattr(want, name), name)
        assert (got.dscale, got.moving_bounds) == (want.dscale, want.moving_bounds)
        active = np.sort(rng.choice(qp.n_rows, size=qp.n // 4, replace=False)).astype(np.int64)
        kkt = SimpleNamespace(active=active, upper=rng.random(active.size) < 0.5)
        in_active = np.zeros(qp.n_rows, dtype=bool)
        in_active[active] = True
        Cx = np.clip(rng.standard_normal(qp.n_rows), bl, bu)
        Cdx, mu, dmu = (rng.standard_normal(qp.n_rows) for _ in range(3))
        assert got.ratio_test(kkt, in_active, Cx, Cdx, mu, dmu, 0.0, 1.0, 1.0) == \
            want.ratio_test(kkt, in_active, Cx, Cdx, mu, dmu, 0.0, 1.0, 1.0)


def _agent(kind: str, seed: int, size: int) -> LocalAgent:
    problem = random_problem(2, size, 12, seed=seed, kind=kind)
    return LocalAgent(problem.subproblems[0])


@pytest.mark.parametrize("size", [SPARSE, LARGE])
@pytest.mark.parametrize("kind", ["generic", "licq", "weakly_active", "redundant", "psd"])
def test_rays_traced_with_the_kernels_equal_rays_traced_in_numpy(kind, size):
    rng = np.random.default_rng(3)
    traces = []
    for compiled in (True, False):
        agent = _agent(kind, seed=5, size=size)
        assert not agent._qp.dense
        assert agent._qp.dense_products == (size <= DENSE_PRODUCTS)
        agent._qp.dense = not compiled  # the numpy kinks on the same sparse problem
        lam = rng.standard_normal(agent.rows.size) if not traces else traces[0][0]
        d = rng.standard_normal(agent.rows.size) if not traces else traces[0][1]
        piece = agent.piece(lam)
        trace = agent.trace(d, 4.0, max_changes=10_000)
        end = agent.piece(lam + trace.t_reached * d, commit=trace.t_reached)
        traces.append((lam, d, piece, trace, end))
    (_, _, p1, t1, e1), (_, _, p2, t2, e2) = traces
    assert t1.changes == t2.changes and t1.changes > 0
    np.testing.assert_allclose(t1.t, t2.t, rtol=0, atol=1e-9)
    scale = 1.0 + np.abs(t2.coupling).max()
    np.testing.assert_allclose(t1.coupling, t2.coupling, rtol=0, atol=1e-9 * scale)
    np.testing.assert_allclose(t1.value, t2.value, rtol=1e-10, atol=1e-9)
    np.testing.assert_array_equal(t1.sign, t2.sign)
    np.testing.assert_array_equal(t1.segment, t2.segment)
    for a, b in [(p1, p2), (e1, e2)]:
        np.testing.assert_allclose(a.gradient, b.gradient, atol=1e-9 * scale)
        np.testing.assert_allclose(a.Q, b.Q, atol=1e-9 * (1.0 + np.abs(b.Q).max()))


@settings(max_examples=examples(12), deadline=None)
@given(seed=st.integers(0, 10_000),
       kind=st.sampled_from(["generic", "licq", "weakly_active", "redundant", "equality",
                             "psd", "mixed"]),
       size=st.sampled_from([SPARSE, LARGE]))
def test_coordinated_solves_on_the_compiled_path_match_the_oracle(seed, kind, size):
    problem = random_problem(2, size, 8, seed=seed, kind=kind)
    reference = oracle(problem)
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n)
    assert_matches(result, reference, compare_x=kind in UNIQUE_X_KINDS)
    assert max_local_violation(problem, result.x) <= 1e-7
