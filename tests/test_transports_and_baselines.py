"""Transports give identical answers; the iterative baselines reach their tolerance."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import linprog

from coordinator.baselines.admm import AdmmSettings, solve_admm
from coordinator.baselines.lbfgs import LbfgsSettings, solve_lbfgs
from coordinator.parametric import solve_parametric
from coordinator.transport import InProcessTransport, ProcessPoolTransport
from plants.random_qp import random_problem
from protocol.problem import CoupledProblem, make_subproblem
from tests.engine_oracle import oracle

pytestmark = pytest.mark.timeout(300)


def test_process_pool_gives_the_in_process_iterates():
    problem = random_problem(6, 12, 8, seed=2)
    with InProcessTransport(problem) as transport:
        reference = solve_parametric(transport, problem.n)
    with ProcessPoolTransport(problem, workers=2) as transport:
        pooled = solve_parametric(transport, problem.n)
    assert pooled.iterations == reference.iterations
    assert pooled.effective_iterations == pytest.approx(reference.effective_iterations)
    np.testing.assert_allclose(pooled.lam, reference.lam, atol=1e-9)
    for a, b in zip(pooled.x, reference.x, strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1])
def test_lbfgs_and_admm_reach_the_coupling_tolerance(seed):
    problem = random_problem(5, 10, 6, seed=seed)
    reference = oracle(problem)
    scale = 1 + abs(reference.objective)
    with InProcessTransport(problem) as transport:
        lbfgs = solve_lbfgs(transport, problem.n, LbfgsSettings(tol=1e-7))
    assert lbfgs.status == "optimal"
    assert lbfgs.coupling_residual <= 1e-7 * (1 + np.max(np.abs(problem.n)))
    assert abs(lbfgs.objective - reference.objective) <= 1e-4 * scale
    with InProcessTransport(problem) as transport:
        admm = solve_admm(transport, problem.n, AdmmSettings(tol=1e-7))
    assert admm.status == "optimal"
    assert abs(admm.objective - reference.objective) <= 1e-4 * scale


def test_lbfgs_primal_stop_rule_ends_early():
    problem = random_problem(4, 10, 5, seed=3)
    reference = oracle(problem)
    calls = []

    def close_enough(xs):
        calls.append(1)
        return max(np.max(np.abs(a - b)) for a, b in zip(xs, reference.x, strict=True)) < 1e-2

    with InProcessTransport(problem) as transport:
        result = solve_lbfgs(transport, problem.n, primal_stop=close_enough)
    assert result.status == "optimal"
    assert len(calls) == result.iterations


def test_infeasible_reported_by_every_method():
    problem = random_problem(3, 8, 4, seed=0, kind="infeasible_local")
    for solver in (solve_parametric, solve_lbfgs, solve_admm):
        with InProcessTransport(problem) as transport:
            assert solver(transport, problem.n).status == "infeasible"


def _support_value(sub, y: np.ndarray) -> float:
    """min y'M x over the subproblem's constraints, by HiGHS (independent of the agents)."""
    res = linprog(np.asarray(sub.M.T @ y).ravel(),
                  A_ub=_dense(sub.A) if sub.n_ineq else None, b_ub=sub.b if sub.n_ineq else None,
                  A_eq=_dense(sub.Aeq) if sub.n_eq else None, b_eq=sub.beq if sub.n_eq else None,
                  bounds=list(zip(sub.lb, sub.ub, strict=True)), method="highs")
    assert res.status == 0, res.message
    return float(res.fun)


def _dense(matrix) -> np.ndarray:
    return matrix.toarray() if hasattr(matrix, "toarray") else np.asarray(matrix)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_infeasible_coupling_is_certified_by_the_baselines(seed):
    # The baselines ended these with an agent's failure at multipliers near 1e11
    # ("no optimal active set found") or at their round limit of 5000 (L-BFGS on seed 0,
    # ADMM on seed 2): the multipliers' growth (L-BFGS) or the residual's stall (ADMM)
    # now asks for the certificate on the way.
    problem = random_problem(3, 6, 4, seed=seed, kind="infeasible_coupling")
    for solver in (solve_lbfgs, solve_admm):
        with InProcessTransport(problem) as transport:
            result = solver(transport, problem.n)
        assert result.status == "infeasible", (solver.__name__, result.message)
        assert result.iterations <= 200, (solver.__name__, result.iterations)
        y = result.info["farkas_direction"]
        # Every locally feasible x has y' sum_i M_i x_i >= sum_i h_i(y) > y'n.
        support = sum(_support_value(sub, y) for sub in problem.subproblems)
        assert support > float(y @ problem.n) + 1e-6, solver.__name__


@pytest.mark.parametrize(("kind", "seed"), [("psd", 66303), ("redundant", 80253)])
def test_admm_is_optimal_only_when_right_with_a_coupling_scaled_by_1e3(kind, seed):
    # ADMM's dual residual (in the multipliers' units) was tested against tol (1 + max|n|):
    # with M and n times 1e3 it stopped 'optimal' 25 % (8.6 %) above the optimum.
    base = random_problem(2, 12, 6, seed=seed, kind=kind)
    problem = CoupledProblem([dataclasses.replace(s, M=s.M * 1e3) for s in base.subproblems],
                             base.n * 1e3)
    reference = oracle(problem)
    with InProcessTransport(problem) as transport:
        result = solve_admm(transport, problem.n, AdmmSettings(max_iterations=1500))
    if result.status == "optimal":
        own = problem.objective(result.x)
        assert abs(own - reference.objective) <= 1e-4 * (1 + abs(reference.objective)), own
    else:
        assert result.status == "max_iterations", result.message


@pytest.mark.parametrize(("solver", "kind", "subsystems", "size", "seed", "spread"),
                         [(solve_lbfgs, "zero_hessian", 5, 12, 122162, 3.0),
                          (solve_lbfgs, "psd", 4, 10, 13, 1.5),
                          (solve_admm, "weakly_active", 4, 10, 2, 1.5)])
def test_baselines_stop_on_every_coupling_row_in_its_own_scale(solver, kind, subsystems, size,
                                                               seed, spread):
    # Rows scaled by 10**U(-spread, spread): against tol (1 + max|n|) the row of scale 8.8e-3
    # stopped L-BFGS "optimal" with a residual of 0.057 in its own units, 0.14 % below the
    # optimum; ADMM stopped with 1.7e-4 in a row's units, 2.2e-5 off. With the rows' own
    # scales L-BFGS-B's line search stalls at the psd dual's kinks (seed 13: 1.7e-6 against
    # 1e-6 on the row of scale 0.054) unless it restarts from its best multipliers.
    base = random_problem(subsystems, size, 5, seed=seed, kind=kind)
    factors = 10.0 ** np.random.default_rng(seed).uniform(-spread, spread, base.n_coupling)
    problem = CoupledProblem(
        [dataclasses.replace(s, M=sp.diags(factors) @ sp.csr_matrix(s.M))
         for s in base.subproblems], base.n * factors)
    reference = oracle(problem)
    with InProcessTransport(problem) as transport:
        result = solver(transport, problem.n)
    assert result.status == "optimal", result.message
    in_own_units = np.abs(problem.coupling_residual(result.x)) / factors
    assert np.max(in_own_units) <= 1e-4, in_own_units
    own = problem.objective(result.x)
    assert abs(own - reference.objective) <= 1e-5 * (1 + abs(reference.objective)), own


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed"),
                         [("redundant", 3, 12, 2, 55056), ("licq", 3, 12, 2, 56154),
                          ("mixed", 3, 9, 4, 70635)])
def test_admm_penalties_far_above_the_local_hessian_are_no_agent_error(kind, subsystems, size,
                                                                        coupling, seed):
    # With M times 1e3 an agent's augmented Hessian is 1e6 on its coupled variables and
    # 1 on the others; the greedy independent set judged every row against the largest
    # curvature, took in a nearly dependent one, and the agent failed in round 1.
    base = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    problem = CoupledProblem([dataclasses.replace(s, M=s.M * 1e3) for s in base.subproblems],
                             base.n * 1e3)
    with InProcessTransport(problem) as transport:
        result = solve_admm(transport, problem.n, AdmmSettings(max_iterations=500))
    assert result.status in ("optimal", "max_iterations"), result.message
    if result.status == "optimal":
        reference = oracle(problem)
        own = problem.objective(result.x)
        assert abs(own - reference.objective) <= 1e-4 * (1 + abs(reference.objective)), own


def test_a_baseline_cut_short_on_a_feasible_problem_is_not_called_infeasible():
    problem = random_problem(3, 6, 4, seed=1)
    runs = ((solve_lbfgs, LbfgsSettings(max_iterations=3)),
            (solve_admm, AdmmSettings(max_iterations=3)))
    for solver, settings in runs:
        with InProcessTransport(problem) as transport:
            result = solver(transport, problem.n, settings)
        assert result.status == "max_iterations", (solver.__name__, result.message)


@pytest.mark.parametrize(("kind", "seed"), [("psd", 3), ("zero_hessian", 1), ("zero_hessian", 4)])
def test_lbfgs_and_admm_solve_the_problem_not_its_regularization(kind, seed):
    # Agents with singular Hessians add eps/2 |x - x_c|^2; a baseline that stopped at the
    # first convergence reported the optimum of that regularized problem.
    problem = random_problem(4, 8, 5, seed=seed, kind=kind)
    reference = oracle(problem)
    scale = 1 + abs(reference.objective)
    for solver in (solve_lbfgs, solve_admm):
        with InProcessTransport(problem) as transport:
            result = solver(transport, problem.n)
        assert result.status == "optimal", (solver.__name__, result.message)
        own = problem.objective(result.x)
        # At the default tolerance 1e-6 the solutions are within 2e-7; those of the
        # regularized problem were 2.7e-5 to 1.1e-4 off on these instances.
        assert abs(own - reference.objective) <= 5e-6 * scale, (solver.__name__, own)
        assert abs(result.objective - own) <= 1e-6 * scale, (solver.__name__, result.objective)


def test_lbfgs_and_admm_do_not_call_an_unbounded_problem_optimal():
    a = make_subproblem("a", np.eye(1), [0.0], np.eye(1))
    b = make_subproblem("b", np.zeros((1, 1)), [1.0], np.zeros((1, 1)))  # min y, y free
    problem = CoupledProblem([a, b], np.array([0.5]))
    for solver in (solve_lbfgs, solve_admm):
        with InProcessTransport(problem) as transport:
            result = solver(transport, problem.n)
        assert result.status != "optimal", solver.__name__
        assert "proximal rounds did not settle" in result.message
