"""The coordinator's dual model: summed pieces, the exact line search along the agents'
traces, and the move to the chosen point, checked against independent evaluations."""

from __future__ import annotations

from collections import OrderedDict

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agents.qp.local_agent import LocalAgent
from coordinator import dual_model
from coordinator.dual_model import SPARSE_THRESHOLD, DualModel, newton_direction
from plants.random_qp import random_problem

pytestmark = pytest.mark.timeout(300)


def _setup(seed: int, subsystems: int = 4, size: int = 10, coupling: int = 6):
    problem = random_problem(subsystems, size, coupling, seed=seed)
    agents = {s.name: LocalAgent(s) for s in problem.subproblems}
    rows = {name: a.rows for name, a in agents.items()}
    return problem, agents, DualModel(rows, problem.n)


def _dual(agents, rows, n, lam) -> float:
    """The dual value by fresh, independent agents (one solve each, no history)."""
    total = -float(lam @ n)
    for name, agent in agents.items():
        fresh = LocalAgent(agent.subproblem)
        total += fresh.point(lam[rows[name]]).value
    return total


@given(seed=st.integers(0, 500))
def test_line_search_finds_the_maximizer_along_the_ray(seed):
    problem, agents, model = _setup(seed)
    rng = np.random.default_rng(seed)
    lam = rng.normal(size=problem.n_coupling)
    for name, agent in agents.items():
        model.set_piece(agent.piece(lam[model.rows[name]]))
    d = rng.normal(scale=3.0, size=problem.n_coupling)
    traces = {name: agent.trace(d[model.rows[name]], 1.0) for name, agent in agents.items()}
    search = model.line_search(d, traces)
    # Brute force on a grid with fresh agents: nothing on the ray beats the chosen point.
    grid = np.linspace(0.0, 1.0, 41)
    values = [_dual(agents, model.rows, problem.n, lam + t * d) for t in grid]
    best = _dual(agents, model.rows, problem.n, lam + search.t * d)
    base = values[0]
    assert best >= max(values) - 1e-7 * (1 + abs(base))
    assert search.gain == pytest.approx(best - base, rel=1e-7, abs=1e-7)


def test_advance_gives_the_gradient_value_and_hessian_at_the_chosen_point():
    problem, agents, model = _setup(3, subsystems=3, size=15, coupling=8)
    rng = np.random.default_rng(3)
    lam = rng.normal(size=problem.n_coupling)
    for name, agent in agents.items():
        model.set_piece(agent.piece(lam[model.rows[name]]))
    d = rng.normal(scale=4.0, size=problem.n_coupling)
    traces = {name: agent.trace(d[model.rows[name]], 1.0) for name, agent in agents.items()}
    t = model.line_search(d, traces).t
    moved = model.advance(d, t, traces)
    assert 0 <= moved <= len(agents)
    new = lam + t * d
    for name, agent in agents.items():
        fresh = LocalAgent(agent.subproblem).piece(new[model.rows[name]])
        np.testing.assert_allclose(model.grad[name], fresh.gradient,
                                   atol=1e-7 * (1 + np.abs(fresh.gradient).max()))
        assert model.value[name] == pytest.approx(fresh.value, rel=1e-9, abs=1e-8)
        np.testing.assert_allclose(model.Q[name], fresh.Q,
                                   atol=1e-8 * (1 + np.abs(fresh.Q).max()))
    expected = -problem.n.copy()
    for name in agents:
        expected[model.rows[name]] += model.grad[name]
    np.testing.assert_allclose(model.gradient(), expected)


@pytest.mark.parametrize("mark_in_mask", [True, False])
def test_sparse_hessian_equals_the_dense_sum(monkeypatch, mark_in_mask):
    # Both ways of building the pattern: a mask of the k x k entries, and a sort of the keys.
    monkeypatch.setattr(dual_model, "_MASK_ENTRIES", 1 << 24 if mark_in_mask else 0)
    monkeypatch.setattr(dual_model, "_pattern_cache", OrderedDict())
    k = SPARSE_THRESHOLD + 20
    rng = np.random.default_rng(0)
    rows = {f"a{i}": np.sort(rng.choice(k, size=30, replace=False)) for i in range(8)}
    blocks = {}
    for name, r in rows.items():
        B = rng.normal(size=(r.size, r.size))
        blocks[name] = -(B @ B.T)
    dense = DualModel(rows, np.zeros(k))
    dense._pattern = None
    sparse = DualModel(rows, np.zeros(k))
    assert sparse._pattern is not None
    for model in (dense, sparse):
        for name, r in rows.items():
            model.Q[name], model.grad[name], model.value[name] = blocks[name], np.zeros(r.size), 0
    expected = np.zeros((k, k))
    for name, r in rows.items():
        expected[np.ix_(r, r)] -= blocks[name]
    np.testing.assert_allclose(dense.negative_hessian(), expected, atol=1e-9)
    np.testing.assert_allclose(sparse.negative_hessian().toarray(), expected, atol=1e-9)


def test_models_on_the_same_rows_share_one_pattern_and_sum_correctly(monkeypatch):
    monkeypatch.setattr(dual_model, "_pattern_cache", OrderedDict())
    k = SPARSE_THRESHOLD + 10
    rng = np.random.default_rng(1)

    def random_rows():
        return {f"a{i}": np.sort(rng.choice(k, size=25, replace=False)) for i in range(6)}

    rows, other_rows = random_rows(), random_rows()
    first, again = DualModel(rows, np.zeros(k)), DualModel(dict(rows), np.zeros(k))
    other = DualModel(other_rows, np.zeros(k))
    assert again._pattern is first._pattern
    assert other._pattern is not first._pattern
    for model, model_rows in ((again, rows), (other, other_rows)):
        expected = np.zeros((k, k))
        for name, r in model_rows.items():
            B = rng.normal(size=(r.size, r.size))
            model.Q[name], model.grad[name], model.value[name] = -(B @ B.T), np.zeros(r.size), 0
            expected[np.ix_(r, r)] += B @ B.T
        hessian = model.negative_hessian()
        np.testing.assert_allclose(hessian.toarray(), expected, atol=1e-9)
        if hessian.indices.flags.writeable:  # what a caller does to its matrix stays there
            hessian.indices[:] = 0
            hessian.indptr[:] = 0
        np.testing.assert_allclose(model.negative_hessian().toarray(), expected, atol=1e-9)


@pytest.mark.parametrize("scale", [1e-6, 1e-2, 1e3])
@pytest.mark.parametrize("flat", [0.0, 1e-3])
def test_newton_direction_does_not_depend_on_the_units_of_the_curvature(scale, flat):
    """Costs c times larger make the dual's curvature c times smaller and its multipliers c
    times larger: the direction must scale by 1/c exactly, also along rows without
    curvature (an absolute floor on the largest curvature broke this below 1)."""
    rng = np.random.default_rng(3)
    B = rng.normal(size=(6, 4))
    neg_q = B @ B.T
    neg_q[:, 4:] = neg_q[4:, :] = 0.0  # rows 4 and 5 without curvature
    grad = rng.normal(size=6)
    base = newton_direction(neg_q, grad, 1e-6, flat)
    scaled = newton_direction(scale * neg_q, grad, 1e-6, flat)
    np.testing.assert_allclose(scaled, base / scale, rtol=1e-9)


@pytest.mark.parametrize("positions", ["model", "found", "missing_row"])
def test_sparse_newton_direction_solves_the_damped_system(monkeypatch, positions):
    """The damping goes onto the stored diagonal of the sparse Hessian: the direction
    solves ``(-Q + D) d = grad`` with ``D`` built here from its definition (Marquardt's
    ``reg * diag``, rows without curvature ``flat * max diag``), whether the positions of
    the diagonal come from the model's pattern, are found from the matrix, or a row no
    agent touches has no stored diagonal at all."""
    import scipy.sparse as sp

    monkeypatch.setattr(dual_model, "_pattern_cache", OrderedDict())
    k = SPARSE_THRESHOLD + 12
    rng = np.random.default_rng(5)
    untouched = k - 1 if positions == "missing_row" else -1
    pool = np.array([i for i in range(k) if i != untouched])
    rows = {f"a{i}": np.sort(rng.choice(pool, size=40, replace=False)) for i in range(8)}
    rows["a8"] = pool  # every other row touched at least once
    model = DualModel(rows, np.zeros(k))
    flat_rows = rng.choice(pool, size=5, replace=False)
    for name, r in rows.items():
        B = rng.normal(size=(r.size, 3 if name == "a8" else r.size))
        B[np.isin(r, flat_rows)] = 0.0  # those rows get no curvature from any agent
        model.Q[name], model.grad[name], model.value[name] = -(B @ B.T), np.zeros(r.size), 0
    neg_q = model.negative_hessian()
    grad = rng.normal(size=k)
    reg, flat = 1e-3, 1e-2
    dense = neg_q.toarray()
    diag = np.diag(dense)
    top = diag.max()
    damping = reg * np.maximum(diag, 0.0)
    damping[diag <= 1e-12 * top] = flat * top
    expected = np.linalg.solve(dense + np.diag(damping), grad)
    given_positions = model.diagonal_positions if positions == "model" else None
    if positions == "missing_row":
        assert given_positions is None and sp.csc_matrix(neg_q)[untouched].nnz == 0
    d = newton_direction(neg_q, grad, reg, flat, given_positions)
    np.testing.assert_allclose(d, expected, rtol=1e-8, atol=1e-10 * np.abs(expected).max())
    np.testing.assert_allclose(neg_q.toarray(), dense)  # the caller's matrix is unchanged


def test_sparse_newton_direction_with_duplicate_entries_leaves_the_matrix_as_it_was():
    """A CSC matrix that stores one position twice (a valid scipy matrix: the entries
    add up) gives the direction of its sum, and the caller's arrays are not touched."""
    import scipy.sparse as sp

    rng = np.random.default_rng(7)
    B = rng.normal(size=(6, 6))
    dense = B @ B.T
    coo = sp.coo_matrix(dense)
    # Every entry stored twice, halves of it.
    rows = np.concatenate([coo.row, coo.row])
    cols = np.concatenate([coo.col, coo.col])
    vals = np.concatenate([0.5 * coo.data, 0.5 * coo.data])
    order = np.lexsort((rows, cols))
    indptr = np.searchsorted(cols[order], np.arange(7))
    matrix = sp.csc_matrix((vals[order], rows[order], indptr), shape=(6, 6))
    assert not matrix.has_canonical_format
    before = (matrix.data.copy(), matrix.indices.copy(), matrix.indptr.copy())
    grad = rng.normal(size=6)
    d = newton_direction(matrix, grad, 1e-3)
    damped = dense + np.diag(1e-3 * np.diag(dense))
    np.testing.assert_allclose(d, np.linalg.solve(damped, grad), rtol=1e-9)
    for now, was in zip((matrix.data, matrix.indices, matrix.indptr), before, strict=True):
        np.testing.assert_array_equal(now, was)


def test_the_maximizer_bound_of_short_traces_lies_beyond_the_maximizer():
    # Traces cut after a few kinks bound the summed dual's maximizer on the whole ray.
    informative = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        problem = random_problem(4, 20, 10, seed=seed)
        whole = [LocalAgent(s) for s in problem.subproblems]
        model = DualModel({a.name: a.rows for a in whole}, problem.n)
        lam = rng.normal(size=problem.n.size)
        for a in whole:
            model.set_piece(a.piece(lam[a.rows]))
        ascent = model.gradient()
        d = 20.0 * ascent / np.max(np.abs(ascent))
        search = model.line_search(d, {a.name: a.trace(d[a.rows], 1.0) for a in whole})
        assert 0.0 < search.t < 1.0
        for kinks in (1, 4, 8, 12):
            short = [LocalAgent(s) for s in problem.subproblems]
            for b in short:
                b.piece(lam[b.rows])
            cut = {b.name: b.trace(d[b.rows], 1.0, max_changes=kinks) for b in short}
            bound = model.maximizer_bound(d, cut, 1.0)
            assert search.t <= bound + 1e-12
            informative += bound < 1.0
            within = model.line_search(d, cut)
            if within.bounded:
                assert within.t == pytest.approx(search.t, abs=1e-12)
    assert informative >= 3
