"""The interior-point cold start: near-optimal multipliers by an independent check, the
oracle's answer after it, a clear fallback where it cannot converge, and its blocks
checked on arrival."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from agents.qp.wire import block_from_msg, block_to_msg
from coordinator.baselines.centralized import solve_centralized
from coordinator.interior_start import interior_point_start
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.reply_check import ReplyMismatchError, check_answer
from coordinator.transport import InProcessTransport
from plants.random_qp import FEASIBLE_KINDS, random_problem
from plants.water import auto_partition, barcelona_network, build_mpc_problem
from protocol.problem import CoupledProblem, as_dense, make_subproblem
from tests.engine_oracle import UNIQUE_X_KINDS, assert_matches, max_local_violation, oracle

pytestmark = pytest.mark.timeout(600)

INTERIOR = ParametricSettings(cold_start="interior_point")
#: Kinds whose Hessians are positive definite: no proximal term, so the start's
#: multipliers are those of the problem itself.
_DEFINITE_KINDS = ("generic", "licq", "weakly_active", "redundant", "equality")
#: Sizes of the random instances.
_SIZES = {
    "subsystems": st.integers(2, 6),
    "size": st.integers(5, 25),
    "coupling": st.integers(1, 12),
    "seed": st.integers(0, 10_000),
}


def _dual_value(problem: CoupledProblem, lam: np.ndarray) -> float:
    """``sum_i min_x (J_i(x) + lam' M_i x) - lam' n``, each local QP solved by PIQP."""
    total = -float(lam @ problem.n)
    for sub in problem.subproblems:
        M = as_dense(sub.M)
        local = make_subproblem(sub.name, sub.H, sub.f + M.T @ lam, np.zeros((0, sub.n_vars)),
                                sub.A, sub.b, sub.Aeq, sub.beq, sub.lb, sub.ub)
        result = solve_centralized(CoupledProblem([local], np.zeros(0)), solver="piqp",
                                   tol=1e-11)
        assert result.status == "optimal", result.message
        total += float(result.objective)
    return total


def _start(problem: CoupledProblem):
    with InProcessTransport(problem) as transport:
        return interior_point_start(transport.call, transport.rows, problem.n,
                                    np.zeros(problem.n.size), max_rounds=80,
                                    tol=INTERIOR.interior_tol,
                                    centring=INTERIOR.interior_centring,
                                    divergence_bound=1e12)


@given(**_SIZES, kind=st.sampled_from(_DEFINITE_KINDS))
def test_the_start_reaches_multipliers_of_nearly_optimal_dual_value(subsystems, size,
                                                                     coupling, seed, kind):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    reference = oracle(problem)
    start = _start(problem)
    assert start.converged, start.message
    gap = reference.objective - _dual_value(problem, start.lam)
    scale = 1.0 + abs(reference.objective)
    # Weak duality holds at any multipliers; the start's are optimal to its tolerance.
    assert -1e-8 * scale <= gap <= INTERIOR.interior_tol * scale


@given(**_SIZES, kind=st.sampled_from(FEASIBLE_KINDS))
def test_solves_started_by_the_interior_point_method_match_the_oracle(subsystems, size,
                                                                      coupling, seed, kind):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    reference = oracle(problem)
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n, INTERIOR)
    assert result.info["interior_rounds"] >= 1
    assert_matches(result, reference, compare_x=kind in UNIQUE_X_KINDS)
    assert max_local_violation(problem, result.x) <= 1e-7


@pytest.mark.parametrize("kind", ["infeasible_local", "infeasible_coupling"])
@pytest.mark.parametrize("seed", [0, 1])
def test_infeasible_problems_are_still_reported_after_the_start(kind, seed):
    problem = random_problem(4, 10, 5, seed=seed, kind=kind)
    assert oracle(problem).status == "infeasible"
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n, INTERIOR)
    assert result.status == "infeasible", result.message
    assert not result.info["interior_converged"]


def test_the_start_saves_rounds_where_the_exact_steps_cross_many_kinks():
    # The cold Barcelona-size 10 h MPC QP (8 groups): nearly linear costs, whose exact
    # Newton steps from zeros cross many kinks; path following crosses none.
    net = barcelona_network(0)
    problem, _layout = build_mpc_problem(net, auto_partition(net, 8), None, None, None,
                                         horizon=10)
    reference = oracle(problem, large=True)
    results = {}
    for mode in ("interior_point", "none"):
        with InProcessTransport(problem) as transport:
            results[mode] = solve_parametric(transport, problem.n,
                                             ParametricSettings(cold_start=mode))
        assert_matches(results[mode], reference, compare_x=True)
    assert results["interior_point"].info["interior_converged"]
    assert results["none"].info["interior_rounds"] == 0
    assert results["interior_point"].iterations < 0.5 * results["none"].iterations
    # The answer after the start is exact to rounding: the coupling residual of its x,
    # computed here, against the coupling terms.
    terms = [as_dense(sub.M) @ x for sub, x in zip(problem.subproblems,
                                                  results["interior_point"].x, strict=True)]
    residual = np.max(np.abs(sum(terms) - problem.n))
    scale = 1.0 + np.max(np.abs(problem.n)) + np.max(sum(np.abs(t) for t in terms))
    assert residual <= 1e-13 * scale


def test_the_default_starts_at_zeros():
    problem = random_problem(4, 10, 5, seed=0, kind="generic")
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n)
    assert result.info["interior_rounds"] == 0


def _first_block(*piece_shift: float):
    """The first interior block of one agent of a small instance (with its piece at
    ``lam`` plus the shift, when given), the agent's name, rows, ``lam`` and size."""
    problem = random_problem(3, 8, 4, seed=2, kind="generic")
    with InProcessTransport(problem) as transport:
        name = transport.names[0]
        rows = transport.rows[name]
        lam = np.linspace(-1.0, 1.0, rows.size)
        extra = tuple(lam + shift for shift in piece_shift)
        block = transport.call("interior", {name: (lam, None, 0.0, *extra)})[name]
        return block, name, rows, lam, transport.agent(name).subproblem.n_vars


def test_a_block_travels_exactly_and_a_wrong_one_is_rejected():
    block, name, rows, lam, n_vars = _first_block()
    back = block_from_msg(block_to_msg(block))
    for field in dataclasses.fields(block):
        assert np.array_equal(getattr(back, field.name), getattr(block, field.name))
    request = {"lam": lam, "direction": None, "mu": 0.0}
    check_answer(name, rows, n_vars, "interior", request, back)
    bad_cases = {
        "hessian": dataclasses.replace(back, hessian=back.hessian[:-1]),
        "lam": dataclasses.replace(back, lam=back.lam + 1.0),
        "gap": dataclasses.replace(back, gap=-1.0),
        "coupling": dataclasses.replace(back, coupling=np.full(rows.size, np.nan)),
    }
    for field, bad in bad_cases.items():
        with pytest.raises(ReplyMismatchError) as err:
            check_answer(name, rows, n_vars, "interior", request, bad)
        assert err.value.field == field


def test_a_block_with_its_piece_travels_and_a_piece_not_asked_for_is_rejected():
    block, name, rows, lam, n_vars = _first_block(0.5)
    assert block.piece is not None
    back = block_from_msg(block_to_msg(block))
    for field in dataclasses.fields(block.piece):
        assert np.array_equal(getattr(back.piece, field.name), getattr(block.piece, field.name))
    asked = {"lam": lam, "direction": None, "mu": 0.0, "piece_at": lam + 0.5}
    check_answer(name, rows, n_vars, "interior", asked, back)
    bad_cases = [
        ({**asked, "piece_at": None}, back, "piece"),
        (asked, dataclasses.replace(back, piece=None), "piece"),
        ({**asked, "piece_at": lam}, back, "lam"),
    ]
    for request, answer, field in bad_cases:
        with pytest.raises(ReplyMismatchError) as err:
            check_answer(name, rows, n_vars, "interior", request, answer)
        assert err.value.field == field


@given(**_SIZES, kind=st.sampled_from(_DEFINITE_KINDS))
def test_the_last_blocks_carry_the_exact_pieces_of_the_hand_over(subsystems, size,
                                                                  coupling, seed, kind):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    start = _start(problem)
    assume(start.converged and start.pieces is not None)
    # The pieces the exact engine starts from are those of fresh agents at the hand-over.
    with InProcessTransport(problem) as fresh:
        pieces = fresh.call("piece", {name: (start.lam[r], None)
                                      for name, r in fresh.rows.items()})
    for name, piece in pieces.items():
        handed = start.pieces[name]
        assert np.array_equal(handed.lam, start.lam[fresh.rows[name]])
        scale = 1.0 + np.max(np.abs(piece.Q), initial=0.0)
        assert np.max(np.abs(handed.Q - piece.Q), initial=0.0) <= 1e-8 * scale
        assert np.max(np.abs(handed.gradient - piece.gradient), initial=0.0) <= 1e-8 * (
            1.0 + np.max(np.abs(piece.gradient), initial=0.0))
        assert abs(handed.value - piece.value) <= 1e-8 * (1.0 + abs(piece.value))


def test_the_exact_engine_takes_no_piece_round_of_its_own_after_the_start():
    problem = random_problem(4, 10, 5, seed=0, kind="generic")
    with InProcessTransport(problem) as transport:
        result = solve_parametric(transport, problem.n, INTERIOR)
    assert result.status == "optimal" and result.info["interior_converged"]
    # Every round after the start is a ray: its first piece round came with the blocks.
    assert result.iterations == (result.info["interior_rounds"] + result.info["newton_steps"]
                                 + result.info["extension_rounds"])


def test_a_step_without_a_start_is_a_protocol_error():
    from agents.qp.errors import AgentError

    problem = random_problem(2, 6, 2, seed=1, kind="generic")
    with InProcessTransport(problem) as transport:
        name = transport.names[0]
        t = transport.rows[name].size
        with pytest.raises(AgentError) as err:
            transport.call("interior", {name: (np.zeros(t), np.zeros(t), 0.1)})
    assert err.value.kind == "protocol"
