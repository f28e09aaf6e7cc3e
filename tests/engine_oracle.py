"""Compare a paracoord result with an independent centralized solver (the test oracle)."""

from __future__ import annotations

import dataclasses

import numpy as np

from coordinator.baselines.centralized import solve_centralized
from coordinator.result import SolveResult
from protocol.problem import CoupledProblem, as_dense

# Kinds whose optimal x is unique (strictly convex locally): x is compared too.
UNIQUE_X_KINDS = ("generic", "licq", "weakly_active", "redundant", "equality")
# ProxQP's outer iterations for the x oracle: 40 random instances of every kind (6
# subsystems of 12) converged within 20, and on some zero-Hessian instances ProxQP at
# 1e-11 never converges, at about 0.1 s per outer iteration; past this budget PIQP and
# Clarabel decide.
_PROXSUITE_ITERATIONS = 50


def oracle(problem: CoupledProblem, large: bool = False) -> SolveResult:
    """An independent centralized solution at tight tolerance.

    proxsuite (augmented Lagrangian) is the x oracle, cross-checked against
    PIQP on the objective: on degenerate instances (weakly active
    constraints) the interior-point solvers stop with x errors around 1e-5
    although their objective is accurate to 1e-10. For large instances
    (``large=True``, thousands of variables) proxsuite is too slow at this
    tolerance, and where a Hessian is singular (x not unique) it may never return:
    then PIQP is cross-checked against Clarabel instead. When the two
    disagree on the status (also when proxsuite stops at its iteration budget
    without a verdict), a third solver decides by majority.
    """
    # ProxQP 0.8 can loop forever inside one solve when a Hessian is singular, whatever its
    # iteration limits: random_problem(5, 23, 5, seed=8565, kind="zero_hessian") with its
    # preconditioner, seed 155 without. x is not unique there, so PIQP and Clarabel decide.
    singular = not large and any(_singular(as_dense(s.H)) for s in problem.subproblems)
    if large or singular:
        reference = solve_centralized(problem, solver="piqp", tol=1e-10)
        other = solve_centralized(problem, solver="clarabel", tol=1e-10)
    else:
        reference = solve_centralized(problem, solver="proxsuite", tol=1e-11,
                                      max_iter=_PROXSUITE_ITERATIONS)
        other = solve_centralized(problem, solver="piqp", tol=1e-10)
    if other.status != reference.status:
        assert not singular, ("PIQP and Clarabel disagree on a singular-Hessian instance",
                              reference.status, other.status)
        # A third solver decides: proxsuite at 1e-11 once called a feasible PSD instance
        # (PIQP and Clarabel optimal, at the same objective) primal infeasible.
        third = solve_centralized(problem, solver="proxsuite", tol=1e-9) if large \
            else solve_centralized(problem, solver="clarabel", tol=1e-10)
        agreeing = [r for r in (reference, other) if r.status == third.status]
        assert agreeing, (reference.status, other.status, third.status)
        reference, other = agreeing[0], third
    if reference.status == "optimal":
        assert abs(other.objective - reference.objective) <= 1e-7 * (1 + abs(other.objective))
    return reference


def _singular(H: np.ndarray) -> bool:
    """Whether the symmetric ``H`` is singular (to rounding)."""
    if H.size == 0:
        return False
    return float(np.linalg.eigvalsh(H).min()) <= 1e-12 * max(1.0, float(np.abs(H).max()))


def max_local_violation(problem: CoupledProblem, xs: list[np.ndarray]) -> float:
    """Largest violation of any local constraint (bounds, equalities, inequalities)."""
    worst = 0.0
    for s, x in zip(problem.subproblems, xs, strict=True):
        worst = max(worst, float(np.max(np.maximum(s.lb - x, 0.0), initial=0.0)))
        worst = max(worst, float(np.max(np.maximum(x - s.ub, 0.0), initial=0.0)))
        if s.n_ineq:
            worst = max(worst, float(np.max(as_dense(s.A) @ x - s.b, initial=0.0)))
        if s.n_eq:
            worst = max(worst, float(np.max(np.abs(as_dense(s.Aeq) @ x - s.beq), initial=0.0)))
    return worst


def assert_matches(result: SolveResult, reference: SolveResult, compare_x: bool) -> None:
    """The engine's acceptance criteria: 1e-6 relative objective, 1e-5 scaled x."""
    assert result.status == "optimal", result.message
    assert reference.status == "optimal"
    scale = 1.0 + abs(reference.objective)
    assert abs(result.objective - reference.objective) <= 1e-6 * scale, (
        result.objective,
        reference.objective,
    )
    assert result.coupling_residual <= 1e-6
    if compare_x:
        for mine, theirs in zip(result.x, reference.x, strict=True):
            x_scale = 1.0 + float(np.max(np.abs(theirs), initial=0.0))
            assert float(np.max(np.abs(mine - theirs), initial=0.0)) <= 1e-5 * x_scale


def with_stiff_entry(problem: CoupledProblem, i: int, j: int) -> CoupledProblem:
    """``problem`` with entry ``(j, j)`` of agent ``i``'s Hessian times 1e6 (1e6 if 0)."""
    H = as_dense(problem.subproblems[i].H).copy()
    H[j, j] = H[j, j] * 1e6 if H[j, j] else 1e6
    subs = list(problem.subproblems)
    subs[i] = dataclasses.replace(subs[i], H=H)
    return CoupledProblem(subs, problem.n)
