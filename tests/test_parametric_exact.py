"""Parametric coordination is exact: property tests and fixed regression cases against PIQP."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import example, given
from hypothesis import strategies as st

from agents.qp.local_agent import LocalAgent
from agents.qp.local_qp import SingularActiveSetError
from coordinator.baselines.centralized import solve_centralized
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.transport import InProcessTransport
from plants.random_qp import FEASIBLE_KINDS, random_problem
from protocol.problem import CoupledProblem, as_dense, make_subproblem
from tests.engine_oracle import (
    UNIQUE_X_KINDS,
    assert_matches,
    max_local_violation,
    oracle,
    with_stiff_entry,
)

pytestmark = pytest.mark.timeout(600)


def _solve(problem):
    with InProcessTransport(problem) as transport:
        return solve_parametric(transport, problem.n)


def _optimal_as_clarabel(problem, rel_tol):
    """The engine's result on ``problem``, checked optimal with the objective of Clarabel
    at 1e-10 within ``rel_tol`` (relative)."""
    reference = solve_centralized(problem, "clarabel", tol=1e-10)
    result = _solve(problem)
    assert reference.status == "optimal" and result.status == "optimal", result.message
    assert abs(result.objective - reference.objective) <= rel_tol * (1 + abs(reference.objective))
    return result


@given(
    subsystems=st.integers(2, 8),
    size=st.integers(5, 30),
    coupling=st.integers(1, 20),
    seed=st.integers(0, 10_000),
    kind=st.sampled_from(FEASIBLE_KINDS),
)
# More general rows than variables: a variable's border once read its column of H at a
# row border's index (found by 600 examples a test).
@example(subsystems=5, size=5, coupling=19, seed=687, kind="mixed")
# proxsuite at 1e-11 calls this feasible instance infeasible: the oracle's third solver.
@example(subsystems=6, size=5, coupling=6, seed=2, kind="psd")
# A row 1.5e-5 x <= 4.6e-7: PIQP's default certificate called the local set infeasible.
@example(subsystems=5, size=5, coupling=8, seed=5, kind="mixed")
# proxsuite at 1e-11 never converges here (minutes): PIQP and Clarabel decide.
@example(subsystems=8, size=27, coupling=3, seed=405, kind="zero_hessian")
# proxsuite never returned (without its preconditioner here, with it on the next): the
# oracle leaves singular Hessians to PIQP and Clarabel.
@example(subsystems=6, size=28, coupling=1, seed=155, kind="zero_hessian")
@example(subsystems=5, size=23, coupling=5, seed=8565, kind="zero_hessian")
# One agent's solution slid down a face of constant slope by one proximal move a round:
# 132 rounds, beyond the limit of 100, until its centre went ahead by doubling strides.
@example(subsystems=4, size=20, coupling=4, seed=3584, kind="zero_hessian")
# Proximal rounds converging linearly (a move 0.7 to 0.8 of the last): 100 were not enough
# until the centre went to the limit of the series.
@example(subsystems=5, size=19, coupling=2, seed=448665, kind="zero_hessian")
def test_parametric_matches_centralized(subsystems, size, coupling, seed, kind):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    reference = oracle(problem)
    result = _solve(problem)
    assert_matches(result, reference, compare_x=kind in UNIQUE_X_KINDS)
    assert max_local_violation(problem, result.x) <= 1e-7
    cert = result.info["certificate"]
    assert abs(cert["duality_gap"]) <= 1e-6 * (1 + abs(reference.objective))


@pytest.mark.parametrize(
    ("subsystems", "size", "coupling", "kind", "seed"),
    [
        (2, 5, 1, "generic", 0),
        (2, 200, 1, "generic", 1),
        (50, 5, 100, "generic", 2),
        (10, 60, 100, "licq", 3),
        (20, 30, 40, "weakly_active", 4),
        (8, 40, 30, "redundant", 5),
        (8, 40, 30, "equality", 6),
        (6, 30, 10, "psd", 7),
        (6, 30, 10, "zero_hessian", 8),
        (12, 25, 30, "mixed", 9),
    ],
)
def test_fixed_regression_cases(subsystems, size, coupling, kind, seed):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    reference = oracle(problem)
    result = _solve(problem)
    assert_matches(result, reference, compare_x=kind in UNIQUE_X_KINDS)


@pytest.mark.slow
@pytest.mark.parametrize(("subsystems", "size", "coupling"), [(50, 200, 100), (50, 40, 100)])
def test_large_cases(subsystems, size, coupling):
    problem = random_problem(subsystems, size, coupling, seed=11, kind="generic")
    result = _solve(problem)
    assert_matches(result, oracle(problem, large=True), compare_x=True)


@pytest.mark.parametrize("kind", ["infeasible_local", "infeasible_coupling"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_infeasible_problems_are_reported(kind, seed):
    problem = random_problem(4, 10, 5, seed=seed, kind=kind)
    assert oracle(problem).status == "infeasible"
    result = _solve(problem)
    assert result.status == "infeasible", result.message
    assert result.message


def test_generic_problems_end_with_the_exact_newton_step():
    # The claim of the method: the last step is the undamped Newton step inside all regions.
    exact = 0
    for seed in range(5):
        result = _solve(random_problem(6, 15, 8, seed=seed))
        assert result.status == "optimal"
        exact += result.info["termination"] == "exact_newton_step"
    assert exact >= 4


def test_the_scaled_coupling_residual_is_the_residual_over_the_coupling_terms():
    problem = random_problem(5, 12, 6, seed=7)
    result = _solve(problem)
    terms = [sub.M @ x for sub, x in zip(problem.subproblems, result.x, strict=True)]
    residual = np.abs(sum(terms) - problem.n)
    scale = 1.0 + np.max(np.abs(problem.n)) + np.max(sum(np.abs(t) for t in terms))
    cert = result.info["certificate"]
    assert cert["coupling_residual"] == pytest.approx(residual.max(), rel=1e-6, abs=1e-15)
    assert cert["coupling_residual_scaled"] == pytest.approx(residual.max() / scale,
                                                             rel=1e-6, abs=1e-17)
    assert cert["coupling_residual_scaled"] <= 1e-9


def test_only_invalid_agents_are_resolved():
    problem = random_problem(20, 15, 20, seed=3)
    result = _solve(problem)
    assert result.status == "optimal"
    # Rounds re-solve a subset: the effective count is strictly below the round count,
    # and agent solves add up to the effective iterations times the agent count.
    assert result.effective_iterations < result.iterations
    assert result.info["agent_solves"] == pytest.approx(result.effective_iterations * 20)


def test_warm_start_from_the_optimum_needs_one_round():
    problem = random_problem(8, 15, 10, seed=4)
    first = _solve(problem)
    with InProcessTransport(problem) as transport:
        warm = solve_parametric(transport, problem.n, lam0=first.lam)
    assert warm.status == "optimal"
    assert warm.iterations == 1
    np.testing.assert_allclose(np.concatenate(warm.x), np.concatenate(first.x), atol=1e-9)


@pytest.mark.parametrize("kind", ["generic", "licq", "weakly_active", "redundant"])
@pytest.mark.parametrize("seed", [0, 1])
def test_rays_traced_lazily_take_the_same_newton_steps(kind, seed):
    # Agents that trace one kink at first and continue on request (within the same kink
    # limit per ray): the exact line search chooses the steps of traces made in one go.
    problem = random_problem(6, 25, 15, seed=seed, kind=kind)
    reference = oracle(problem)
    # A limit of 3 kinks per ray: chunks of 1 and 2 kinks reach it, a third must not pass it.
    settings = ParametricSettings(max_trace_changes=3, max_trace_growth=1)
    with InProcessTransport(problem) as transport:
        whole = solve_parametric(transport, problem.n, settings)
    with InProcessTransport(problem) as transport:
        lazy = solve_parametric(transport, problem.n, dataclasses.replace(
            settings, extend_rays=True, first_trace_changes=1))
    assert_matches(lazy, reference, compare_x=kind in UNIQUE_X_KINDS)
    assert lazy.info["extension_rounds"] > 0
    assert lazy.info["newton_steps"] == whole.info["newton_steps"]
    assert lazy.iterations == whole.iterations + lazy.info["extension_rounds"]
    np.testing.assert_allclose(lazy.lam, whole.lam, atol=1e-9 * (1 + np.abs(whole.lam).max()))


@pytest.mark.parametrize("subsystems", [10, 50])
def test_a_full_step_across_few_kinks_is_followed_by_an_undamped_one(subsystems):
    # The damping that follows the residual left the step after a full one across no or
    # few kinks short of the optimum by a factor of 1e-3 or so: one more round to polish.
    problem = random_problem(subsystems, 20, subsystems, seed=1)
    reference = oracle(problem)
    results = {}
    for after in (3, -1):
        with InProcessTransport(problem) as transport:
            results[after] = solve_parametric(transport, problem.n,
                                              ParametricSettings(undamped_after_kinks=after))
        assert_matches(results[after], reference, compare_x=True)
    assert results[3].iterations < results[-1].iterations
    assert results[3].info["termination"] == "exact_newton_step"


@pytest.mark.parametrize("seed", [0, 3])
def test_the_trace_counts_the_coupling_rows_without_curvature(seed):
    # Far from the optimum many coupled variables sit at bounds: their rows of the summed
    # dual Hessian vanish. The first Newton step is taken at lam0, so its count must be
    # the one of the agents' own pieces there, summed here.
    problem = random_problem(4, 10, 12, seed=seed)
    lam0 = np.full(problem.n.size, 50.0)
    lam0[::2] = -50.0
    with InProcessTransport(problem) as transport:
        curvature = np.zeros(problem.n.size)
        for name in transport.names:
            rows = transport.rows[name]
            curvature[rows] -= np.diag(transport.agent(name).piece(lam0[rows]).Q)
    expected = int(np.count_nonzero(curvature <= 1e-12 * curvature.max()))
    assert expected > 0
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n, lam0=lam0)
    assert result.status == "optimal"
    steps = [entry for entry in result.info["trace"] if "t" in entry]
    assert len(steps) == result.info["newton_steps"]
    assert steps[0]["flat_rows"] == expected
    assert all(0 <= entry["flat_rows"] <= problem.n.size for entry in steps)


@pytest.mark.parametrize("cost", [1e12, 1e15])
def test_large_costs_give_large_multipliers_not_an_infeasibility_verdict(cost):
    # min 1/2 x^2 + cost x, x <= 1 (and a free second agent's y), s.t. x + y = 0.5, y in [0, 0]:
    # feasible, x = 0.5, lambda = -(cost + 0.5) beyond the certificate trigger of 1e12.
    a = make_subproblem("a", np.eye(1), [cost], np.eye(1), ub=[1.0])
    b = make_subproblem("b", np.eye(1), [0.0], np.eye(1), lb=[0.0], ub=[0.0])
    p = CoupledProblem([a, b], np.array([0.5]))
    r = solve_parametric(InProcessTransport(p), p.n)
    assert r.status == "optimal", (r.status, r.message)
    assert r.x[0] == pytest.approx([0.5], abs=1e-9) and r.x[1] == pytest.approx([0.0], abs=0)
    assert r.lam[0] == pytest.approx(-(cost + 0.5), rel=1e-12)


@pytest.mark.parametrize("coupled", [False, True])
def test_a_cost_without_lower_bound_is_reported_unbounded(coupled):
    # Zero Hessians and free variables: min x + y with x - y = 0 (coupled: both fall along
    # x = y = -t), or min y with y not coupled at all. The test's own ray: feasible for
    # every t and the cost falls without bound.
    a = make_subproblem("a", np.zeros((1, 1)), [1.0], np.eye(1))
    b = make_subproblem("b", np.zeros((1, 1)), [1.0], -np.eye(1) if coupled else np.zeros((1, 1)))
    p = CoupledProblem([a, b], np.array([0.0 if coupled else 0.5]))
    for t in (1.0, 1e6):
        x = [np.array([-t]) if coupled else np.array([0.5]), np.array([-t])]
        assert np.allclose(p.coupling_residual(x), 0.0) and p.objective(x) <= 1.0 - t
    r = solve_parametric(InProcessTransport(p), p.n)
    assert r.status == "unbounded", (r.status, r.message)
    # Found by the first three proximal steps (x, 2x, 4x once the centre goes ahead of the
    # sliding solution), not after the stride stops doubling.
    assert r.info["proximal_rounds"] == 3


@pytest.mark.parametrize(("subsystems", "size", "coupling", "seed"),
                         [(6, 9, 3, 751861), (5, 8, 2, 556934)])
def test_linearly_converging_proximal_rounds_are_extrapolated(subsystems, size, coupling, seed):
    # One agent's proximal moves shrank by 0.68 to 0.79 a round: 45 and 63 rounds with the
    # centre on the solution, 15 and 10 with it at the limit of the series.
    problem = random_problem(subsystems, size, coupling, seed=seed, kind="psd")
    result = _solve(problem)
    assert_matches(result, oracle(problem), compare_x=False)
    assert result.info["proximal_rounds"] <= 20


def _coupling_in_units(problem, factor):
    return CoupledProblem([dataclasses.replace(s, M=as_dense(s.M) * factor)
                           for s in problem.subproblems], problem.n * factor, problem.meta)


@given(
    subsystems=st.integers(2, 6),
    size=st.integers(4, 20),
    coupling=st.integers(1, 9),
    seed=st.integers(0, 100_000),
    kind=st.sampled_from(FEASIBLE_KINDS),
    factor=st.sampled_from([1e-3, 1e3]),
)
# With the stopping tests relative to 1 + max|n|, coupling rows in units of 1e-3 were 1e-7
# loose and a singular agent's proximal centre moved by 1.5e-7 every round: 100 rounds,
# "did not settle" (a scaled bug hunt).
@example(subsystems=4, size=19, coupling=8, seed=55349, kind="zero_hessian", factor=1e-3)
def test_coupling_rows_in_other_units_are_solved_as_tightly(subsystems, size, coupling, seed,
                                                             kind, factor):
    problem = _coupling_in_units(random_problem(subsystems, size, coupling, seed=seed,
                                                kind=kind), factor)
    result = _solve(problem)
    assert_matches(result, oracle(problem), compare_x=False)
    terms = [sub.M @ x for sub, x in zip(problem.subproblems, result.x, strict=True)]
    magnitude = np.max(np.abs(problem.n)) + np.max(sum(np.abs(t) for t in terms))
    # Relative to the coupling's own magnitude: a floor of 1 would hide rows in small units.
    assert np.max(np.abs(sum(terms) - problem.n)) <= 1e-9 * magnitude


def _hessians_scaled(problem, factor):
    return CoupledProblem([dataclasses.replace(s, H=s.H * factor) for s in problem.subproblems],
                          problem.n)


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed"),
                         [("weakly_active", 5, 2, 7, 33061), ("mixed", 8, 2, 3, 534881),
                          ("equality", 2, 27, 7, 968270)])
def test_hessians_far_below_the_rows_are_no_infeasibility(kind, subsystems, size, coupling,
                                                          seed):
    # H times 1e-6: PIQP's default certificate called an agent's strongly convex QP
    # unbounded, and the agent reported its constraints infeasible.
    problem = _hessians_scaled(random_problem(subsystems, size, coupling, seed=seed, kind=kind),
                               1e-6)
    _optimal_as_clarabel(problem, 1e-8)


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed"),
                         [("weakly_active", 8, 4, 5, 911419), ("weakly_active", 6, 12, 3, 700000),
                          ("generic", 4, 2, 6, 700003), ("redundant", 7, 12, 7, 700009),
                          ("equality", 4, 10, 2, 700012)])
def test_hessians_far_above_the_rows_are_no_dependent_active_set(kind, subsystems, size,
                                                                  coupling, seed):
    # H times 1e6: the pivots of the rows are of the order |G|^2/|H| = 1e-6; judged against
    # the largest entry of the whole KKT matrix (1e6) they were called vanishing, and the
    # agents' refactorizations failed (156 of 300 such instances ended in an internal error).
    problem = _hessians_scaled(random_problem(subsystems, size, coupling, seed=seed, kind=kind),
                               1e6)
    _optimal_as_clarabel(problem, 1e-8)


def test_an_exception_inside_an_agent_is_an_error_status_not_a_traceback(monkeypatch):
    def broken_piece(self, *args, **kwargs):
        raise SingularActiveSetError("dependent active rows (vanishing pivot)")

    monkeypatch.setattr(LocalAgent, "piece", broken_piece)
    result = _solve(random_problem(3, 4, 2, seed=0))
    assert result.status == "error" and "internal" in result.message, result.message


def _rows_scaled(problem, factor):
    return CoupledProblem([dataclasses.replace(s, A=as_dense(s.A) * factor, b=s.b * factor,
                                               Aeq=as_dense(s.Aeq) * factor,
                                               beq=s.beq * factor)
                           for s in problem.subproblems], problem.n)


def _cost_scaled(problem, factor):
    return CoupledProblem([dataclasses.replace(s, H=as_dense(s.H) * factor, f=s.f * factor)
                           for s in problem.subproblems], problem.n)


@pytest.mark.parametrize("build", [
    lambda: _cost_scaled(random_problem(3, 6, 6, seed=80206, kind="licq"), 1e-3),
    lambda: _rows_scaled(random_problem(8, 12, 6, seed=70835, kind="mixed"), 1e3),
    lambda: _rows_scaled(random_problem(5, 16, 6, seed=75519, kind="licq"), 1e3),
], ids=["cost-1e-3", "rows-1e3-mixed", "rows-1e3-licq"])
def test_duplicate_rows_large_beside_the_hessian_do_not_cycle(build):
    # The licq family repeats a local row exactly. With rows 1e3 times the Hessian's scale
    # the inactive twin's rate (its active twin's rounding, 6.7e-13) passed the ratio test
    # as a rate: the twins traded places at the same t until "no progress after 37
    # degenerate steps" ended the solve with an error.
    problem = build()
    _optimal_as_clarabel(problem, 1e-8)


def _units_changed(problem, c):
    # x = c y: the same problem in other units of the variables.
    return CoupledProblem([dataclasses.replace(s, H=as_dense(s.H) * c * c, f=s.f * c,
                                               A=as_dense(s.A) * c, Aeq=as_dense(s.Aeq) * c,
                                               M=as_dense(s.M) * c, lb=s.lb / c, ub=s.ub / c)
                           for s in problem.subproblems], problem.n)


@pytest.mark.parametrize(("subsystems", "size", "coupling", "seed"),
                         [(2, 17, 4, 61707), (2, 9, 8, 53530), (7, 11, 4, 87192)])
def test_a_local_qp_piqp_cannot_solve_gets_its_proposal_from_clarabel(subsystems, size,
                                                                       coupling, seed):
    # In units of 1e-3 (Hessian eigenvalues 1e-7 to 1e-6 beside bounds of 1e3) PIQP reaches
    # its iteration limit on a local QP at any limit, and the solve ended in an error.
    problem = _units_changed(random_problem(subsystems, size, coupling, seed=seed,
                                            kind="equality"), 1e-3)
    reference = solve_centralized(problem, "piqp", tol=1e-10)
    result = _solve(problem)
    assert reference.status == "optimal" and result.status == "optimal", result.message
    assert abs(result.objective - reference.objective) <= 1e-8 * (1 + abs(reference.objective))


def test_a_solve_cut_short_returns_the_multipliers_it_reached():
    # At the round limit the result carried the starting multipliers (zeros), not the
    # last Newton iterate.
    problem = random_problem(6, 15, 8, seed=3)
    reference = oracle(problem)
    result = solve_parametric(InProcessTransport(problem), problem.n,
                              ParametricSettings(max_iterations=6))
    assert result.status == "max_iterations", result.message
    assert np.any(result.lam != 0.0)
    assert np.linalg.norm(result.lam - reference.lam) < np.linalg.norm(reference.lam)


def _rows_in_units(problem, seed):
    factors = 10 ** np.random.default_rng(seed).uniform(-3, 3, size=problem.n.size)
    return CoupledProblem([dataclasses.replace(s, M=factors[:, None] * as_dense(s.M))
                           for s in problem.subproblems], problem.n * factors)


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed"),
                         [("licq", 4, 7, 7, 455), ("mixed", 6, 6, 7, 486)])
def test_rows_in_units_far_apart_end_at_the_optimum(kind, subsystems, size, coupling, seed):
    # Coupling rows in units up to 1e6 apart: judged against the largest row, the smallest
    # stayed loose in its own units and the solve said "optimal" 7.3e-6 and 8.5e-6 above
    # the optimum (the duality gap of its solutions says so, whatever the units).
    problem = _rows_in_units(random_problem(subsystems, size, coupling, seed=seed, kind=kind),
                             seed)
    _optimal_as_clarabel(problem, 1e-8)


def test_a_ray_along_which_the_dual_stays_linear_is_lengthened():
    # Coupling rows in units 1e-3 to 1e3 apart: with the flat rows' damping at its floor
    # the full Newton steps gained their initial slope (the dual linear to the ray's end)
    # for 300 rounds, far short of the optimum.
    problem = _rows_in_units(random_problem(6, 5, 8, seed=191, kind="psd"), 191)
    result = _optimal_as_clarabel(problem, 1e-7)
    assert result.iterations <= 150


def test_the_reach_of_a_lengthened_ray_carries_into_the_next_directions():
    # Rows in units 1e-3 to 1e3 apart, one of them curved below the flat threshold: each
    # step's ray was lengthened from t = 1 to 8 or 16 again (four rounds a step, 0.012 of
    # the dual gained each), 450 rounds in all.
    problem = _rows_in_units(random_problem(5, 6, 5, seed=455, kind="zero_hessian"), 455)
    result = _optimal_as_clarabel(problem, 1e-8)
    assert result.iterations <= 250


def test_a_kink_at_the_start_of_a_ray_leaves_the_damping_as_it_was():
    # Optimal multipliers at 3e5 from zeros: full steps (the damping's scale grown) and
    # steps stopped by a kink 1e-9 into their ray (the scale shrunk again) alternated,
    # 87 of the 240,000 to climb gained every two rounds, no optimum in 500 rounds.
    problem = with_stiff_entry(random_problem(3, 4, 5, seed=20489, kind="mixed"), 0, 0)
    result = _optimal_as_clarabel(problem, 1e-8)
    assert result.iterations <= 150


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed"),
                         [("mixed", 2, 6, 8, 65358), ("psd", 2, 4, 9, 79008)])
def test_a_crawl_of_the_exact_steps_restarts_from_the_interior_point_method(
        kind, subsystems, size, coupling, seed):
    # Optimal multipliers at 1e4 to 1e5 from zeros: the steps crawled for 500 rounds
    # (the first reached a dual of 2.2e4 of 5.7e4, the second 1,077 of 12,885).
    problem = with_stiff_entry(random_problem(subsystems, size, coupling, seed=seed,
                                               kind=kind), 0, 0)
    result = _optimal_as_clarabel(problem, 1e-8)
    assert result.info["stall_restart"]
    assert result.iterations <= 250


@pytest.mark.parametrize(("kind", "subsystems", "size", "coupling", "seed", "stiff"),
                         [("psd", 5, 3, 8, 132581, (1, 1)),
                          ("zero_hessian", 4, 18, 2, 117415, (0, 0))])
def test_one_stiff_variable_does_not_slow_every_flat_direction(kind, subsystems, size,
                                                              coupling, seed, stiff):
    # One Hessian entry times 1e6 in a singular agent: with the proximal weight scaled by
    # the largest diagonal entry the flat directions moved by |slope| / 1e4 a round and
    # the proximal rounds did not settle after 100 (-10.50 against -10.86 for the first).
    problem = with_stiff_entry(random_problem(subsystems, size, coupling, seed=seed,
                                               kind=kind), *stiff)
    result = _optimal_as_clarabel(problem, 1e-7)
    assert result.info["proximal_rounds"] <= 30
