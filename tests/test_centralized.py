"""The centralized baseline: stacking, agreement of the three back ends, statuses, signs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.sparse as sp

from coordinator.baselines.centralized import SOLVERS, solve_centralized, stack_problem
from plants.random_qp import FEASIBLE_KINDS, INFEASIBLE_KINDS, random_problem
from protocol.problem import CoupledProblem, make_subproblem

pytestmark = pytest.mark.timeout(120)


def tiny_problem(rhs: float = 1.0) -> CoupledProblem:
    """min 1/2 x1^2 + x1 + x2^2  s.t.  x1 + x2 = rhs,  x1 <= 0.2,  x2 >= -5.

    At rhs = 1: x = (0.2, 0.8); stationarity of x2 gives 2 x2 + lam = 0, so
    lam = -1.6 under L = J + lam (x1 + x2 - rhs), and the multiplier of
    x1 <= 0.2 is mu = -(x1 + 1 + lam) = 0.4.
    """
    a = make_subproblem("a", np.eye(1), [1.0], np.array([[1.0]]), A=np.array([[1.0]]), b=[0.2])
    b = make_subproblem("b", 2 * np.eye(1), [0.0], np.array([[1.0]]), lb=[-5.0], ub=[np.inf])
    return CoupledProblem([a, b], np.array([rhs]))


def test_stack_problem_layout() -> None:
    p = random_problem(3, 4, 2, seed=5, kind="equality", size_jitter=0.5)
    qp = stack_problem(p)
    sizes = [s.n_vars for s in p.subproblems]
    assert qp.n_vars == sum(sizes)
    assert qp.P.shape == (qp.n_vars, qp.n_vars) and sp.isspmatrix_csc(qp.P)
    n_eq = sum(s.n_eq for s in p.subproblems)
    assert qp.A_eq.shape == (n_eq + p.n_coupling, qp.n_vars)
    assert qp.coupling_rows == slice(n_eq, n_eq + p.n_coupling)
    assert qp.G.shape == (sum(s.n_ineq for s in p.subproblems), qp.n_vars)
    for s, cols, eqs, ineqs in zip(p.subproblems, qp.var_slices, qp.eq_slices,
                                   qp.ineq_slices, strict=True):
        np.testing.assert_array_equal(qp.P[cols, cols].toarray(), np.asarray(s.H))
        np.testing.assert_array_equal(qp.A_eq[eqs, cols].toarray(), np.asarray(s.Aeq))
        np.testing.assert_array_equal(qp.G[ineqs, cols].toarray(), np.asarray(s.A))
        np.testing.assert_array_equal(qp.A_eq[qp.coupling_rows, cols].toarray(), s.M.toarray())
        np.testing.assert_array_equal(qp.lb[cols], s.lb)
    np.testing.assert_array_equal(qp.b_eq[qp.coupling_rows], p.n)
    xs = [np.arange(n, dtype=float) for n in sizes]
    assert [list(v) for v in qp.split(np.concatenate(xs))] == [list(v) for v in xs]


def test_stack_problem_without_constraints() -> None:
    sub = make_subproblem("only", np.eye(2), [1.0, 1.0], np.zeros((0, 2)))
    qp = stack_problem(CoupledProblem([sub], np.zeros(0)))
    assert qp.A_eq.shape == (0, 2) and qp.G.shape == (0, 2)
    for solver in SOLVERS:
        r = solve_centralized(CoupledProblem([sub], np.zeros(0)), solver)
        assert r.status == "optimal", (solver, r.message)
        np.testing.assert_allclose(r.x[0], [-1.0, -1.0], atol=1e-7)
        assert r.lam is not None and r.lam.shape == (0,)


@pytest.mark.parametrize("solver", SOLVERS)
def test_tiny_problem_known_solution(solver: str) -> None:
    r = solve_centralized(tiny_problem(), solver)
    assert r.status == "optimal" and r.method == "centralized"
    assert r.info["solver"] == solver
    np.testing.assert_allclose(np.concatenate(r.x), [0.2, 0.8], atol=1e-7)
    np.testing.assert_allclose(r.lam, [-1.6], atol=1e-6)
    np.testing.assert_allclose(r.info["ineq_multipliers"][0], [0.4], atol=1e-6)
    assert r.objective == pytest.approx(0.5 * 0.04 + 0.2 + 0.64, abs=1e-7)
    assert r.coupling_residual < 1e-8
    assert r.iterations > 0 and r.solve_time_s > 0.0 and r.info["solver_time_s"] >= 0.0


@pytest.mark.parametrize("solver", SOLVERS)
def test_lambda_sign_is_minus_gradient_of_optimal_value(solver: str) -> None:
    """Under L = J + lam'(sum M x - n) the envelope theorem gives d opt / d n = -lam."""
    p = random_problem(3, 4, 3, seed=2, kind="generic")
    base = solve_centralized(p, solver)
    assert base.status == "optimal"
    h = 1e-4
    for j in range(p.n_coupling):
        up, down = p.n.copy(), p.n.copy()
        up[j] += h
        down[j] -= h
        f_up = solve_centralized(dataclasses.replace(p, n=up), solver).objective
        f_down = solve_centralized(dataclasses.replace(p, n=down), solver).objective
        slope = (f_up - f_down) / (2 * h)
        assert slope == pytest.approx(-base.lam[j], rel=1e-4, abs=1e-5), (j, slope, base.lam)


def test_lambda_sign_on_tiny_problem_by_finite_difference() -> None:
    h = 1e-5
    slope = (solve_centralized(tiny_problem(1 + h)).objective
             - solve_centralized(tiny_problem(1 - h)).objective) / (2 * h)
    assert slope == pytest.approx(1.6, rel=1e-6)
    assert solve_centralized(tiny_problem()).lam[0] == pytest.approx(-slope, rel=1e-6)


AGREEMENT = [(kind, seed) for kind in FEASIBLE_KINDS for seed in (0, 1)]


@pytest.mark.parametrize(("kind", "seed"), AGREEMENT)
def test_solvers_agree(kind: str, seed: int) -> None:
    p = random_problem(5, 6, 4, seed=seed, kind=kind, size_jitter=0.3 * seed)
    results = {solver: solve_centralized(p, solver) for solver in SOLVERS}
    for solver, r in results.items():
        assert r.status == "optimal", (solver, r.message)
        assert r.coupling_residual < 1e-6, solver
        assert [x.shape[0] for x in r.x] == [s.n_vars for s in p.subproblems]
    ref = results["piqp"].objective
    for solver, r in results.items():
        assert abs(r.objective - ref) <= 1e-6 * max(1.0, abs(ref)), (solver, r.objective, ref)
    # Multipliers agree less tightly: weakly active rows make interior-point
    # duals converge like sqrt(tol).
    lam_ref = results["clarabel"].lam
    for solver, r in results.items():
        np.testing.assert_allclose(r.lam, lam_ref, atol=1e-3, err_msg=solver)


_PROXSUITE_IN_A_CHILD = """
import json, sys
from coordinator.baselines.centralized import solve_centralized
from plants.random_qp import random_problem
shape, seed = json.loads(sys.argv[1])
r = solve_centralized(random_problem(*shape, seed=seed, kind="zero_hessian"), "proxsuite")
print(json.dumps({"status": r.status, "objective": r.objective,
                  "coupling_residual": r.coupling_residual, "message": r.message}))
"""


@pytest.mark.parametrize(("shape", "seed"), [((5, 23, 5), 8565), ((6, 28, 1), 155)])
def test_proxsuite_on_zero_hessian_instances_agrees_with_piqp(
    shape: tuple[int, int, int], seed: int
) -> None:
    # ProxQP's sparse back end never returned on the first instance and called the
    # second one infeasible: small problems go to its dense back end. The solve runs in a
    # child process: a loop inside ProxQP holds the GIL, so no timeout of this process
    # could end it.
    import json
    import subprocess
    import sys

    child = subprocess.run([sys.executable, "-c", _PROXSUITE_IN_A_CHILD,
                            json.dumps([list(shape), seed])],
                           capture_output=True, text=True, timeout=60)
    assert child.returncode == 0, child.stderr
    r = json.loads(child.stdout)
    ref = solve_centralized(random_problem(*shape, seed=seed, kind="zero_hessian"), "piqp",
                            tol=1e-10)
    assert ref.status == "optimal" and r["status"] == "optimal", r
    assert abs(r["objective"] - ref.objective) <= 1e-8 * max(1.0, abs(ref.objective))
    assert r["coupling_residual"] < 1e-8


@pytest.mark.parametrize("dense_entries", [0, 10**9])
def test_proxsuite_sparse_and_dense_back_ends_agree(
    dense_entries: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    import coordinator.baselines.centralized as centralized

    monkeypatch.setattr(centralized, "_PROXQP_DENSE_ENTRIES", dense_entries)
    p = random_problem(5, 6, 4, seed=2, kind="generic")
    ref = solve_centralized(p, "piqp", tol=1e-10)
    r = solve_centralized(p, "proxsuite")
    assert r.status == "optimal", r.message
    assert abs(r.objective - ref.objective) <= 1e-7 * max(1.0, abs(ref.objective))
    np.testing.assert_allclose(np.concatenate(r.x), np.concatenate(ref.x), atol=1e-5)


@pytest.mark.parametrize("solver", SOLVERS)
@pytest.mark.parametrize("kind", INFEASIBLE_KINDS)
@pytest.mark.parametrize("seed", [0, 3])
def test_infeasible_kinds(solver: str, kind: str, seed: int) -> None:
    r = solve_centralized(random_problem(4, 5, 3, seed=seed, kind=kind), solver)
    assert r.status == "infeasible", (r.status, r.message)
    assert r.x == [] and r.objective is None and r.message


@pytest.mark.parametrize("solver", SOLVERS)
def test_unbounded(solver: str) -> None:
    a = make_subproblem("a", np.zeros((1, 1)), [1.0], np.array([[1.0]]))
    b = make_subproblem("b", np.zeros((1, 1)), [0.0], np.array([[1.0]]))
    r = solve_centralized(CoupledProblem([a, b], np.zeros(1)), solver)
    assert r.status == "unbounded", r.message


@pytest.mark.parametrize("solver", SOLVERS)
def test_iteration_limit(solver: str) -> None:
    r = solve_centralized(random_problem(4, 6, 3, seed=1), solver, max_iter=1)
    assert r.status == "max_iterations", (r.status, r.message)
    assert len(r.x) == 4 and "iteration limit" in r.message


def test_unknown_solver() -> None:
    with pytest.raises(ValueError, match="unknown solver"):
        solve_centralized(tiny_problem(), "cplex")


def test_result_json_is_serializable() -> None:
    out = solve_centralized(tiny_problem()).to_json()
    assert out["method"] == "centralized" and out["status"] == "optimal"
    assert out["lambda"] == pytest.approx([-1.6], abs=1e-6)


def test_piqp_tolerance_sets_every_stopping_tolerance() -> None:
    import piqp

    from agents.qp.piqp_settings import set_piqp_tolerance

    settings = piqp.SparseSolver().settings
    set_piqp_tolerance(settings, 3e-11)
    assert [settings.eps_abs, settings.eps_rel, settings.eps_duality_gap_abs,
            settings.eps_duality_gap_rel] == [3e-11] * 4
