"""The interior-point proposal's active set: rows its free variables cannot carry (found
by a bipartite matching) lose a bound, so that the set factorizes without the greedy
builder; what is dropped is checked by hand on small problems."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from agents.qp.kkt import ActiveSetFactor
from agents.qp.local_qp import LocalQP, SingularActiveSetError
from agents.qp.path_solver import _structurally_independent

pytestmark = pytest.mark.timeout(60)


def _qp(Aeq: np.ndarray, A: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> LocalQP:
    n = lb.size
    return LocalQP(sp.identity(n), sp.csr_matrix((0, n)), sp.csr_matrix(Aeq),
                   np.ones(Aeq.shape[0]), sp.csr_matrix(A), np.ones(A.shape[0]), lb, ub)


def _factorizes(qp: LocalQP, active: np.ndarray) -> bool:
    try:
        ActiveSetFactor(qp, active, np.ones(active.size, dtype=bool))
    except SingularActiveSetError:
        return False
    return True


def test_a_row_whose_variables_are_all_at_a_bound_loses_the_weakest_bound():
    # x0 + x1 - x2 = 1 with all three at a bound: one bound must go, the weakest.
    qp = _qp(np.array([[1.0, 1.0, -1.0, 0.0]]), np.array([[0.0, 0.0, 1.0, 1.0]]),
             np.zeros(4), np.ones(4))
    weight = np.array([0.5, 0.05, 0.3, 0.9, 1.0, 1.0])
    active = np.array([0, 1, 2, 4])  # stacked: bounds 0..3, equality 4, inequality 5
    assert not _factorizes(qp, active)
    out = _structurally_independent(qp, active, weight)
    np.testing.assert_array_equal(out, [0, 2, 4])
    assert _factorizes(qp, out)


def test_two_rows_sharing_their_only_free_variable_free_one_more():
    # x0 + x1 = 1 and x1 + x2 = 1 with x0 and x2 at a bound: x1 cannot carry both rows.
    qp = _qp(np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 1.0]]), np.zeros((0, 3)),
             np.zeros(3), np.ones(3))
    weight = np.array([0.2, 0.0, 0.7, 1.0, 1.0])
    active = np.array([0, 2, 3, 4])
    assert not _factorizes(qp, active)
    out = _structurally_independent(qp, active, weight)
    assert out.size == active.size - 1
    assert set(active) - set(out) <= {0, 2}  # a bound went, both equalities stayed
    assert _factorizes(qp, out)


def test_an_inequality_on_fixed_variables_leaves_the_set():
    # x0 is fixed (lb = ub, an equality bound that cannot go); the inequality x0 <= 1
    # on it alone depends on it and leaves.
    lb, ub = np.array([0.5, 0.0]), np.array([0.5, 1.0])
    qp = _qp(np.zeros((0, 2)), np.array([[1.0, 0.0], [0.0, 1.0]]), lb, ub)
    weight = np.ones(4)
    active = np.array([0, 2])
    assert not _factorizes(qp, active)
    np.testing.assert_array_equal(_structurally_independent(qp, active, weight), [0])


def test_an_independent_set_is_left_as_it_is():
    qp = _qp(np.array([[1.0, 1.0, 0.0]]), np.array([[0.0, 1.0, 1.0]]), np.zeros(3),
             np.ones(3))
    active = np.array([0, 3, 4])
    assert _factorizes(qp, active)
    np.testing.assert_array_equal(_structurally_independent(qp, active, np.ones(5)), active)


@pytest.mark.parametrize("seed", [0, 3, 5])
def test_a_proposal_with_redundant_rows_is_made_independent_without_the_greedy_builder(
        seed, monkeypatch):
    # The "redundant" family repeats rows: PIQP's proposal holds both copies. The
    # matching frees them; the piece is exact (an independent solver of the local QP).
    import dataclasses

    from agents.qp.local_agent import LocalAgent
    from agents.qp.path_solver import PathSolver
    from coordinator.baselines.centralized import solve_centralized
    from plants.random_qp import random_problem
    from protocol.problem import CoupledProblem

    def no_greedy(self, *args):
        raise AssertionError("the greedy builder was needed")

    monkeypatch.setattr(PathSolver, "_independent", no_greedy)
    for sub in random_problem(3, 12, 6, seed=seed, kind="redundant").subproblems[:1]:
        agent = LocalAgent(sub)
        lam = np.zeros(agent.rows.size)
        piece = agent.piece(lam)
        assert agent.stats["interior_point"] == 1
        M = sp.csr_matrix(sub.M)[agent.rows]
        local = dataclasses.replace(sub, f=np.asarray(sub.f) + M.T @ lam,
                                    M=sp.csr_matrix((0, sub.n_vars)))
        ref = solve_centralized(CoupledProblem([local], np.zeros(0)), solver="proxsuite",
                                tol=1e-11)
        assert ref.status == "optimal"
        value = float(sub.objective(ref.x[0]))
        assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
        np.testing.assert_allclose(piece.gradient, M @ ref.x[0], atol=1e-6)
