"""The local agent: pieces, rays and in-place updates are exact, checked against an
independent solver of the local QP (proxsuite at 1e-11) and a dense reference construction."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import scipy.linalg as sla
import scipy.sparse as sp

from agents.qp.errors import AgentError
from agents.qp.local_agent import AgentSettings, LocalAgent
from agents.qp.reference_piece import build_piece
from coordinator.baselines.centralized import solve_centralized
from plants.random_qp import random_problem
from plants.water import MpcBuilder, auto_partition, medium_network
from plants.water.mpc import stage_shift
from protocol.problem import CoupledProblem, Subproblem, as_dense

pytestmark = pytest.mark.timeout(300)

DEGENERATE = ["generic", "licq", "weakly_active", "redundant", "equality"]


def _agents(kind: str, seed: int, size: int = 12) -> list[LocalAgent]:
    problem = random_problem(3, size, 6, seed=seed, kind=kind)
    return [LocalAgent(s) for s in problem.subproblems]


def _local_dual(sub: Subproblem, rows: np.ndarray, lam: np.ndarray,
                large: bool = False) -> tuple[float, np.ndarray, np.ndarray]:
    """``g(lam) = min 1/2 x'Hx + (f + M'lam)'x`` over the local set, by an independent solver."""
    M = sp.csr_matrix(sub.M)[rows]
    f = np.asarray(sub.f) + M.T @ lam
    local = dataclasses.replace(sub, f=f, M=sp.csr_matrix((0, sub.n_vars)))
    ref = solve_centralized(CoupledProblem([local], np.zeros(0)),
                            solver="piqp" if large else "proxsuite",
                            tol=1e-11 if not large else 1e-10)
    assert ref.status == "optimal", ref.message
    x = ref.x[0]
    return float(sub.objective(x) + lam @ (M @ x)), M @ x, x


def _assert_exact(piece, sub: Subproblem, rows: np.ndarray, lam: np.ndarray) -> None:
    """The piece's value and gradient are the local dual's, by the independent solver."""
    value, grad, _x = _local_dual(sub, rows, lam)
    assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
    np.testing.assert_allclose(piece.gradient, grad, atol=1e-6 * (1 + np.abs(grad).max()))


def _two_mpc_steps(volume_scale: float, start_hour: int, horizon: int = 6
                   ) -> tuple[CoupledProblem, CoupledProblem]:
    """The medium network's MPC QP, and the one of a later step (new volumes and hour)."""
    net = medium_network(0)
    builder = MpcBuilder(net, auto_partition(net, 2), horizon=horizon)
    return builder.build(), builder.build(x0=net.initial_volumes() * volume_scale,
                                          start_hour=start_hour)


@pytest.mark.parametrize("kind", DEGENERATE)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_piece_is_the_local_dual_value_gradient_and_hessian(kind, seed):
    rng = np.random.default_rng(seed)
    for agent in _agents(kind, seed):
        lam = rng.normal(scale=2.0, size=agent.rows.size)
        piece = agent.piece(lam)
        value, grad, _x = _local_dual(agent.subproblem, agent.rows, lam)
        assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
        np.testing.assert_allclose(piece.gradient, grad, atol=1e-6 * (1 + np.abs(grad).max()))
        np.testing.assert_allclose(piece.Q, piece.Q.T, atol=1e-12)
        assert np.max(np.linalg.eigvalsh(piece.Q)) <= 1e-9 * (1 + np.abs(piece.Q).max())
        # Hessian along a direction: a central difference of independent gradients (the
        # step is small enough to stay on the piece unless a kink is right there).
        d = rng.normal(size=lam.size)
        h = 1e-6
        gp = _local_dual(agent.subproblem, agent.rows, lam + h * d)[1]
        gm = _local_dual(agent.subproblem, agent.rows, lam - h * d)[1]
        fd = (gp - gm) / (2 * h)
        if np.abs(fd - piece.Q @ d).max() > 1e-4 * (1 + np.abs(fd).max()):
            # A kink within h: the one-sided differences bracket it, each matches a piece.
            assert np.abs((gp - grad) / h - piece.Q @ d).max() <= 1e-4 * (
                1 + np.abs(fd).max()) or np.abs((grad - gm) / h - piece.Q @ d).max() <= 1e-4 * (
                1 + np.abs(fd).max())


@pytest.mark.parametrize("kind", DEGENERATE)
def test_ray_is_the_exact_local_dual_along_the_ray(kind):
    rng = np.random.default_rng(7)
    checked_kinks = 0
    for agent in _agents(kind, 3):
        lam = rng.normal(size=agent.rows.size)
        agent.piece(lam)
        d = rng.normal(scale=3.0, size=lam.size)
        trace = agent.trace(d, 1.0)
        assert trace.t[0] == 0.0 and trace.t_reached == 1.0
        assert np.all(np.diff(trace.t) >= 0)
        checked_kinks += trace.changes
        for t in np.linspace(0.0, 1.0, 9):
            j = int(np.searchsorted(trace.t, t, side="right") - 1)
            h = t - trace.t[j]
            grad = trace.coupling[j] + h * trace.rate[j]
            value = trace.value[j] + h * (trace.coupling[j] @ d) + 0.5 * h * h * (
                trace.rate[j] @ d)
            ref_value, ref_grad, _x = _local_dual(agent.subproblem, agent.rows, lam + t * d)
            np.testing.assert_allclose(grad, ref_grad, atol=1e-6 * (1 + np.abs(ref_grad).max()))
            assert value == pytest.approx(ref_value, rel=1e-8, abs=1e-7)
    assert checked_kinks > 0


def test_rank_one_changes_give_the_hessian_of_every_segment():
    rng = np.random.default_rng(11)
    for agent in _agents("generic", 5, size=20):
        lam = rng.normal(size=agent.rows.size)
        Q = agent.piece(lam).Q
        d = rng.normal(scale=4.0, size=lam.size)
        trace = agent.trace(d, 1.0)
        for j in range(trace.t.size):
            use = trace.segment == j
            Q = Q + (trace.V[:, use] * trace.sign[use]) @ trace.V[:, use].T
            # On the segment the coupling image moves at Q d.
            np.testing.assert_allclose(Q @ d, trace.rate[j],
                                       atol=1e-8 * (1 + np.abs(trace.rate[j]).max()))
        # And at the end the agent's own fresh piece has the same Hessian.
        agent.trace(np.zeros_like(d), 0.0, commit=1.0)
        end = agent.piece(lam + d)
        np.testing.assert_allclose(Q, end.Q, atol=1e-8 * (1 + np.abs(end.Q).max()))
        assert end.changes == 0  # the committed point already has its active set


def test_commit_puts_the_agent_on_the_chosen_segment():
    rng = np.random.default_rng(2)
    agent = _agents("generic", 8, size=25)[0]
    lam = rng.normal(size=agent.rows.size)
    agent.piece(lam)
    d = rng.normal(scale=5.0, size=lam.size)
    trace = agent.trace(d, 1.0)
    assert trace.changes >= 2
    t_star = 0.5 * (trace.t[1] + trace.t[2]) if trace.t.size > 2 else 0.5 * trace.t[1]
    report = agent.primal(lam + t_star * d, commit=t_star)
    _v, _g, x_ref = _local_dual(agent.subproblem, agent.rows, lam + t_star * d)
    np.testing.assert_allclose(report.x, x_ref, atol=1e-6 * (1 + np.abs(x_ref).max()))
    with pytest.raises(AgentError, match="outside the last ray"):
        agent.trace(d, 1.0)
        agent.piece(lam, commit=2.0)


def _twins(kind: str, seed: int, rng: np.random.Generator):
    """Pairs of identical agents of 20 variables with a random ``lam`` and ray ``d``, the
    first of each pair after a piece at ``lam``: ``(first, second, lam, d)``."""
    for first, second in zip(_agents(kind, seed, size=20), _agents(kind, seed, size=20),
                             strict=True):
        lam = rng.normal(size=first.rows.size)
        d = rng.normal(scale=4.0, size=lam.size)
        first.piece(lam)
        yield first, second, lam, d


@pytest.mark.parametrize("kind", DEGENERATE)
def test_an_extended_trace_is_the_trace_in_one_go(kind):
    rng = np.random.default_rng(13)
    extended_kinks = 0
    for one, parts, lam, d in _twins(kind, 4, rng):
        Q = parts.piece(lam).Q
        whole = one.trace(d, 1.0)
        trace = parts.trace(d, 1.0, max_changes=1)
        while trace.t_reached < 1.0:
            more = parts.trace(d, 1.0, max_changes=1, extend=True)
            assert more.t[0] == trace.t_reached
            extended_kinks += more.changes
            trace = trace.extended(more)
        # The same function of t (a degenerate detour may add zero-length segments) ...
        scale = 1 + np.abs(whole.coupling).max()
        for t in np.unique(np.concatenate([np.linspace(0, 1, 41), whole.t, trace.t])):
            for tr in (whole, trace):
                j = int(np.searchsorted(tr.t, t, side="right") - 1)
                if tr is whole:
                    ref = whole.coupling[j] + (t - whole.t[j]) * whole.rate[j]
                    ref_value = whole.value[j] + (t - whole.t[j]) * (whole.coupling[j] @ d) \
                        + 0.5 * (t - whole.t[j]) ** 2 * (whole.rate[j] @ d)
                    continue
                h = t - tr.t[j]
                np.testing.assert_allclose(tr.coupling[j] + h * tr.rate[j], ref,
                                           atol=1e-9 * scale)
                value = tr.value[j] + h * (tr.coupling[j] @ d) + 0.5 * h * h * (tr.rate[j] @ d)
                assert value == pytest.approx(ref_value, rel=1e-10, abs=1e-9)
        # ... and the merged rank-one changes give the Hessian of every segment.
        for j in range(trace.t.size):
            use = trace.segment == j
            Q = Q + (trace.V[:, use] * trace.sign[use]) @ trace.V[:, use].T
            np.testing.assert_allclose(Q @ d, trace.rate[j],
                                       atol=1e-8 * (1 + np.abs(trace.rate[j]).max()))
        # A commit anywhere on the whole ray puts the agent there (independent check).
        t_star = 0.5 * (trace.t[0] + trace.t[-1]) if trace.t.size > 1 else 0.5
        report = parts.primal(lam + t_star * d, commit=t_star)
        _v, _g, x_ref = _local_dual(parts.subproblem, parts.rows, lam + t_star * d)
        np.testing.assert_allclose(report.x, x_ref, atol=1e-6 * (1 + np.abs(x_ref).max()))
    assert extended_kinks > 0


def test_an_extension_continues_only_the_last_ray():
    rng = np.random.default_rng(3)
    agent = _agents("generic", 8, size=25)[0]
    lam = rng.normal(size=agent.rows.size)
    with pytest.raises(AgentError, match="continues the last ray"):
        agent.trace(np.ones(lam.size), 1.0, extend=True)
    agent.piece(lam)
    d = rng.normal(scale=5.0, size=lam.size)
    trace = agent.trace(d, 1.0, max_changes=1)
    assert trace.t_reached < 1.0
    with pytest.raises(AgentError, match="continues the last ray"):
        agent.trace(2 * d, 1.0, extend=True)
    with pytest.raises(AgentError, match="before the ray's end"):
        agent.trace(d, 0.5 * trace.t_reached, extend=True)
    with pytest.raises(ValueError, match="does not continue"):
        trace.extended(trace)


def test_dense_reference_construction_agrees_above_the_size_threshold():
    """The banded KKT path against whitening with a dense Cholesky factor and QR."""
    from paracoord.launch import water_problem

    problem = water_problem("medium", 6, 2)
    for sub in problem.subproblems:
        agent = LocalAgent(sub)
        assert sub.n_vars >= 100
        lam = np.random.default_rng(0).normal(scale=0.05, size=agent.rows.size)
        piece = agent.piece(lam)
        st = agent._solver.state
        qp = agent._qp
        Hd = qp.H.toarray()
        L = np.linalg.cholesky(Hd)
        C = np.vstack([np.eye(qp.n), qp.G.toarray()])
        Md = qp.M.toarray()
        Cw = sla.solve_triangular(L, Md.T, lower=True)
        f = agent._f_eff
        Fw = sla.solve_triangular(L, f, lower=True)
        mu = np.zeros(qp.n_rows)
        mu[st.kkt.active] = np.where(st.kkt.upper, 1.0, -1.0)  # the active set and its sides
        ref = build_piece(L, Hd, f, C, qp.bl, qp.bu, qp.is_eq, Md, Cw, Fw, st.x, mu, 0.0, 1e-9)
        np.testing.assert_allclose(piece.Q, ref.Q, atol=1e-9 * (1 + np.abs(ref.Q).max()))
        np.testing.assert_allclose(piece.gradient, Md @ ref.law.x(lam),
                                   atol=1e-8 * (1 + np.abs(piece.gradient).max()))


def test_in_place_update_keeps_the_active_set_and_is_exact():
    rng = np.random.default_rng(4)
    problem = random_problem(2, 30, 5, seed=9)
    sub = problem.subproblems[0]
    agent = LocalAgent(sub)
    lam = rng.normal(size=agent.rows.size)
    agent.piece(lam)
    proposals = agent.stats["interior_point"]
    # The same vectors again: answered from the region, no change.
    agent.update_vectors(f=sub.f, b=sub.b, lb=sub.lb, ub=sub.ub)
    assert agent.piece(lam).changes == 0
    # New vectors: a homotopy from the last active set, no interior-point proposal.
    f_new = sub.f + rng.normal(scale=0.3, size=sub.n_vars)
    b_new = sub.b + rng.uniform(0.0, 0.2, size=sub.n_ineq)
    agent.update_vectors(f=f_new, b=b_new)
    piece = agent.piece(lam)
    assert agent.stats["interior_point"] == proposals
    updated = dataclasses.replace(sub, f=f_new, b=b_new)
    value, grad, _x = _local_dual(updated, agent.rows, lam)
    assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
    np.testing.assert_allclose(piece.gradient, grad, atol=1e-6 * (1 + np.abs(grad).max()))
    with pytest.raises(AgentError, match="shape"):
        agent.update_vectors(f=np.zeros(sub.n_vars + 1))


def test_a_dependent_suggested_set_falls_back_to_the_next_one():
    rng = np.random.default_rng(5)
    sub = random_problem(2, 30, 5, seed=9).subproblems[0]
    agent, fresh = LocalAgent(sub), LocalAgent(sub)
    lam = rng.normal(size=agent.rows.size)
    agent.piece(lam)
    proposals = agent.stats["interior_point"]
    f_new = sub.f + rng.normal(scale=0.3, size=sub.n_vars)
    fresh.update_vectors(f=f_new)
    reference = fresh.piece(lam)
    # The new optimum's active set, suggested after a dependent one (every row active).
    optimal = (fresh._solver.state.kkt.active.copy(), fresh._solver.state.kkt.upper.copy())
    agent.update_vectors(f=f_new)
    every = np.arange(agent._solver.qp.n_rows)
    agent._solver.suggest(every, np.ones(every.size, dtype=bool), optimal)
    piece = agent.piece(lam)
    assert any("suggested active set" in f for f in agent._solver.stats.failures)
    assert piece.changes == 0  # started from the second suggestion, already optimal
    assert agent.stats["interior_point"] == proposals
    value, grad, _x = _local_dual(dataclasses.replace(sub, f=f_new), agent.rows, lam)
    assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
    np.testing.assert_allclose(piece.gradient, grad, atol=1e-6 * (1 + np.abs(grad).max()))
    np.testing.assert_allclose(piece.Q, reference.Q, atol=1e-8 * (1 + np.abs(reference.Q).max()))


def test_a_shifted_update_keeps_the_new_last_stage_bounds_and_is_exact():
    # Receding horizon: the new last stage has no predecessor; its variables keep their
    # values in the shifted plan, and the first suggested set keeps their bound activity.
    horizon = 6
    first, after = _two_mpc_steps(0.95, 1, horizon)
    rng = np.random.default_rng(1)
    kept = 0
    unlimited = AgentSettings(shifted_start_kinks=None)
    for sub, new in zip(first.subproblems, after.subproblems, strict=True):
        agent = LocalAgent(sub, unlimited)
        lam = rng.normal(scale=1e-3, size=agent.rows.size)
        agent.piece(lam)
        before = agent._solver.state.kkt.active
        per = sub.n_vars // horizon
        last = np.arange(sub.n_vars - per, sub.n_vars)
        was_bound = np.intersect1d(before, last)
        shift = stage_shift(sub.n_vars, sub.n_eq, sub.n_ineq, horizon)
        agent.update_vectors(f=new.f, b=new.b, beq=new.beq, lb=new.lb, ub=new.ub, shift=shift)
        guesses = agent._solver._guesses
        assert len(guesses) == 2
        np.testing.assert_array_equal(np.intersect1d(guesses[0][0], last), was_bound)
        assert np.intersect1d(guesses[1][0], last).size == 0
        kept += was_bound.size
        proposals = agent.stats["interior_point"]
        piece = agent.piece(lam)
        assert agent.stats["interior_point"] == proposals
        _assert_exact(piece, new, agent.rows, lam)
    assert kept > 0


@pytest.mark.parametrize("budget", [0, 3])
def test_a_shifted_start_far_from_the_optimum_gives_way_to_an_interior_point_proposal(budget):
    # The shifted plan's active set needs many changes at this size (6 stages, the
    # demand one hour on): past the budget the agent asks for a proposal instead, and the
    # answer is exact all the same; with no budget it follows the shifted set.
    horizon = 6
    first, after = _two_mpc_steps(0.5, 3, horizon)
    rng = np.random.default_rng(3)
    for sub, new in zip(first.subproblems, after.subproblems, strict=True):
        shift = stage_shift(sub.n_vars, sub.n_eq, sub.n_ineq, horizon)
        lam = rng.normal(scale=1e-3, size=sub.touched_rows().size)
        changes = {}
        for limit in (budget, None):
            agent = LocalAgent(sub, AgentSettings(shifted_start_kinks=limit))
            agent.piece(lam)
            proposals = agent.stats["interior_point"]
            agent.update_vectors(f=new.f, b=new.b, beq=new.beq, lb=new.lb, ub=new.ub,
                                 shift=shift)
            piece = agent.piece(lam)
            changes[limit] = piece.changes
            _assert_exact(piece, new, agent.rows, lam)
            if limit is None:
                assert agent.stats["interior_point"] == proposals
                assert agent.stats["over_budget"] == 0
            else:
                assert agent.stats["interior_point"] == proposals + 1
                assert agent.stats["over_budget"] == 1
        assert changes[None] > budget + 1


def test_failed_proposals_after_an_abandoned_shifted_start_fall_back_to_its_homotopy(
        monkeypatch):
    """PIQP at its iteration limit for the proposal of a warm MPC step (Barcelona-size
    24 h loop): the agent follows the abandoned shifted set without a budget, exactly."""
    from agents.qp.path_solver import PathSolver

    horizon = 6
    first, after = _two_mpc_steps(0.5, 3, horizon)
    sub, new = first.subproblems[0], after.subproblems[0]
    agent = LocalAgent(sub, AgentSettings(shifted_start_kinks=0))
    lam = np.random.default_rng(3).normal(scale=1e-3, size=agent.rows.size)
    agent.piece(lam)

    def out_of_iterations(self, g, tol=None):
        raise AgentError(self.name, "solver",
                         "interior-point solver failed (Status.PIQP_MAX_ITER_REACHED)")

    monkeypatch.setattr(PathSolver, "_interior_point", out_of_iterations)
    agent.update_vectors(f=new.f, b=new.b, beq=new.beq, lb=new.lb, ub=new.ub,
                         shift=stage_shift(sub.n_vars, sub.n_eq, sub.n_ineq, horizon))
    piece = agent.piece(lam)
    assert agent.stats["over_budget"] == 1
    assert piece.changes > 1
    _assert_exact(piece, new, agent.rows, lam)
    # With no warm start to fall back to, the failure is reported clearly.
    fresh = LocalAgent(sub, AgentSettings(shifted_start_kinks=0))
    with pytest.raises(AgentError, match=r"no optimal active set found .*MAX_ITER"):
        fresh.piece(lam)


def test_a_shifted_set_that_is_optimal_as_it_stands_needs_no_proposal():
    sub = _two_mpc_steps(1.0, 0)[0].subproblems[0]
    agent = LocalAgent(sub, AgentSettings(shifted_start_kinks=0))
    lam = np.zeros(agent.rows.size)
    agent.piece(lam)
    proposals = agent.stats["interior_point"]
    # The same problem and the identity as shift: the suggested set is the optimal one.
    agent.update_vectors(f=sub.f, shift=np.arange(agent._solver.qp.n_rows))
    assert agent.piece(lam).changes == 0
    assert agent.stats["interior_point"] == proposals
    assert agent.stats["over_budget"] == 0


def test_singular_hessian_is_regularized_and_reported():
    problem = random_problem(2, 10, 3, seed=5, kind="psd")
    agent = LocalAgent(problem.subproblems[0])
    assert agent.regularized
    assert agent.proximal_weight > 0
    assert agent.piece(np.zeros(agent.rows.size)).regularized


def test_positive_definiteness_is_judged_relative_to_the_hessian():
    """A PD Hessian with small entries (water MPC costs are ~1e-3) is not regularized,
    and a singular one is, at any scale. Scaling cost and lambda by ``s`` scales the
    dual by ``s`` and keeps its gradient: the small problem's piece must show it."""
    problem = random_problem(2, 10, 3, seed=2, kind="generic")
    sub = problem.subproblems[0]
    H = as_dense(sub.H)
    assert np.linalg.eigvalsh(H)[0] > 1e-3 * np.max(np.diag(H))
    agent = LocalAgent(sub)
    lam = np.full(agent.rows.size, 0.1)
    value, grad, _x = _local_dual(sub, agent.rows, lam)
    piece = agent.piece(lam)
    assert abs(piece.value - value) <= 1e-8 * (1.0 + abs(value))
    for scale in (1e-4, 1e-11):
        small = dataclasses.replace(sub, H=scale * H, f=scale * np.asarray(sub.f))
        agent = LocalAgent(small)
        assert not agent.regularized, scale
        assert agent.proximal_weight == 0.0
        small_piece = agent.piece(scale * lam)
        assert abs(small_piece.value - scale * value) <= 1e-8 * scale * (1.0 + abs(value))
        assert np.allclose(small_piece.gradient, grad, rtol=1e-7, atol=1e-8)
    singular = random_problem(2, 10, 3, seed=5, kind="psd").subproblems[0]
    tiny = dataclasses.replace(singular, H=1e-11 * as_dense(singular.H))
    assert LocalAgent(tiny).regularized


def test_bad_requests_are_clear_errors():
    agent = _agents("generic", 0)[0]
    with pytest.raises(AgentError, match="lambda has shape"):
        agent.piece(np.zeros(agent.rows.size + 1))
    with pytest.raises(AgentError, match="non-finite"):
        agent.piece(np.full(agent.rows.size, np.nan))
    with pytest.raises(AgentError, match="a trace needs a piece first"):
        agent.trace(np.ones(agent.rows.size), 1.0)


def test_infeasible_local_problem_is_reported():
    problem = random_problem(5, 4, 3, seed=0, kind="infeasible_local")
    bad = problem.meta["infeasible_subproblem"]
    sub = next(s for s in problem.subproblems if s.name == bad)
    with pytest.raises(AgentError) as info:
        LocalAgent(sub).piece(np.zeros(sub.touched_rows().size))
    assert info.value.kind == "infeasible"
    assert as_dense(sub.H).shape[0] == sub.n_vars


def test_failed_homotopy_from_a_loose_interior_point_restarts_from_a_tight_one(monkeypatch):
    """The last fallback of a local solve: a tight interior point, then a clear error."""
    from agents.qp.homotopy import HomotopyError
    from agents.qp.path_solver import PathSolver

    agent = _agents("generic", 4)[0]
    lam = np.random.default_rng(4).normal(size=agent.rows.size)
    tolerances: list[float | None] = []
    loose_point = PathSolver._interior_point

    def spy(self, g, tol=None):
        tolerances.append(tol)
        return loose_point(self, g, tol)

    real_from = PathSolver._from
    failures = {"left": 1}

    def flaky_from(self, kkt, g):
        # Every warm start fails, and the homotopy from the first interior point too.
        if self.state is not None or failures["left"] > 0:
            if self.state is None:
                failures["left"] -= 1
            raise HomotopyError("planted failure")
        return real_from(self, kkt, g)

    monkeypatch.setattr(PathSolver, "_interior_point", spy)
    monkeypatch.setattr(PathSolver, "_from", flaky_from)
    piece = agent.piece(lam)
    assert len(tolerances) == 2 and tolerances[0] is None and tolerances[1] < agent._solver.ipm_tol
    value, grad, _x = _local_dual(agent.subproblem, agent.rows, lam)
    assert piece.value == pytest.approx(value, rel=1e-8, abs=1e-8)
    np.testing.assert_allclose(piece.gradient, grad, atol=1e-6 * (1 + np.abs(grad).max()))

    fresh = _agents("generic", 4)[0]
    monkeypatch.setattr(PathSolver, "_from",
                        lambda self, kkt, g: (_ for _ in ()).throw(HomotopyError("planted")))
    with pytest.raises(AgentError, match="no optimal active set found"):
        fresh.piece(lam)


def test_interior_point_that_runs_out_of_iterations_retries_with_cost_scaling(monkeypatch):
    """PIQP without cost scaling ran out of iterations on EPANET Net6's agents (costs
    ~1e-3, bounds ~1e3); the proposal is then asked again with PIQP's cost scaling."""
    import piqp

    from agents.qp.path_solver import PathSolver

    agent = _agents("generic", 3)[0]
    lam = np.random.default_rng(3).normal(size=agent.rows.size)
    seen: list[bool] = []
    real_solve = PathSolver._ipm_solve

    def unscaled_runs_out(self, tol):
        scaled = bool(self._ipm.settings.preconditioner_scale_cost)
        seen.append(scaled)
        return real_solve(self, tol) if scaled else piqp.PIQP_MAX_ITER_REACHED

    monkeypatch.setattr(PathSolver, "_ipm_solve", unscaled_runs_out)
    piece = agent.piece(lam)
    assert seen == [False, True]
    value, grad, _x = _local_dual(agent.subproblem, agent.rows, lam)
    assert abs(piece.value - value) <= 1e-8 * (1.0 + abs(value))
    assert np.allclose(piece.gradient, grad, rtol=1e-7, atol=1e-8)


def test_phase_times_are_disjoint(monkeypatch):
    """The CPU phases add up without overlap: a move's homotopy time leaves out the
    interior-point proposal inside it, and a rewind counts apart from the ray after it."""
    import agents.qp.path_solver as path_solver

    clock = [0.0]
    monkeypatch.setattr(path_solver.time, "process_time", lambda: clock[0])

    def costing(method, seconds):
        def run(self, *args, **kwargs):
            clock[0] += seconds
            return method(self, *args, **kwargs)
        return run

    solver_cls = path_solver.PathSolver
    monkeypatch.setattr(solver_cls, "_ipm_solve", costing(solver_cls._ipm_solve, 10.0))
    monkeypatch.setattr(solver_cls, "_from", costing(solver_cls._from, 3.0))
    monkeypatch.setattr(solver_cls, "_rewind", costing(solver_cls._rewind, 7.0))
    problem = random_problem(2, 20, 5, seed=3)
    agent = LocalAgent(problem.subproblems[0])
    rng = np.random.default_rng(0)
    agent.piece(rng.normal(size=agent.rows.size))  # cold: one proposal, then its homotopy
    stats = agent.stats
    assert stats["interior_point"] >= 1
    assert stats["interior_point_s"] == pytest.approx(10.0 * stats["interior_point"])
    assert stats["homotopy_s"] == pytest.approx(3.0 * stats["interior_point"])
    assert stats["rewinds"] == 0 and stats["rewind_s"] == 0.0
    agent.trace(rng.normal(size=agent.rows.size), 1.0)
    agent.trace(rng.normal(size=agent.rows.size), 1.0, commit=0.5)
    stats = agent.stats
    assert stats["rewinds"] == 1
    assert stats["rewind_s"] == pytest.approx(7.0)


def _assert_next_ray_exact(agent: LocalAgent, start: np.ndarray,
                           rng: np.random.Generator) -> None:
    """A ray from ``start`` ends where the independent solver says (the agent followed the
    right active set from there)."""
    e = rng.normal(scale=2.0, size=start.size)
    ray = agent.trace(e, 1.0)
    _value, ref_grad, _x = _local_dual(agent.subproblem, agent.rows, start + e)
    grad = ray.coupling[-1] + (1.0 - ray.t[-1]) * ray.rate[-1]
    np.testing.assert_allclose(grad, ref_grad, atol=1e-6 * (1 + np.abs(ref_grad).max()))


def _fails_after_one_change(monkeypatch, call) -> None:
    """``call()`` with every homotopy failing after its first change (in place)."""
    import agents.qp.path_solver as path_solver
    from agents.qp.homotopy import HomotopyError

    real = path_solver.follow

    def failing(*args, **kwargs):
        real(*args, **{**kwargs, "max_changes": 1})
        raise HomotopyError("injected after one change")

    monkeypatch.setattr(path_solver, "follow", failing)
    try:
        with pytest.raises(AgentError, match="injected"):
            call()
    finally:
        monkeypatch.setattr(path_solver, "follow", real)


@pytest.mark.parametrize("kind", DEGENERATE)
def test_a_commit_on_the_last_segment_is_exact(kind):
    """A point chosen on a ray's last segment (the agent's state is at the ray's end, on
    that segment's set): the agent's point, piece and next ray there are exact
    (independent solver)."""
    rng = np.random.default_rng(21)
    checked = 0
    for probe, agent, lam, d in _twins(kind, 6, rng):
        kinks = probe.trace(d, 1.0).t
        if kinks.size < 2:
            continue
        # A ray that ends inside its second segment: its last segment has a length.
        t_end = 0.5 * (kinks[1] + (kinks[2] if kinks.size > 2 else 1.0))
        agent.piece(lam)
        trace = agent.trace(d, t_end)
        assert trace.t_reached == t_end and trace.t[-1] < t_end
        t_star = trace.t[-1] + 0.4 * (t_end - trace.t[-1])
        mid = lam + t_star * d
        report = agent.primal(mid, commit=t_star)
        _v, _g, x_ref = _local_dual(agent.subproblem, agent.rows, mid)
        np.testing.assert_allclose(report.x, x_ref, atol=1e-6 * (1 + np.abs(x_ref).max()))
        _assert_exact(agent.piece(mid), agent.subproblem, agent.rows, mid)
        _assert_next_ray_exact(agent, mid, rng)
        checked += 1
    assert checked > 0


def _on_a_ray(seed: int, rng: np.random.Generator):
    """Generic agents of 20 variables, each after a piece at a random ``lam`` and a ray
    along a random ``d`` to ``t = 1``: ``(agent, lam, d, trace)``."""
    for agent in _agents("generic", seed, size=20):
        lam = rng.normal(size=agent.rows.size)
        d = rng.normal(scale=4.0, size=lam.size)
        agent.piece(lam)
        yield agent, lam, d, agent.trace(d, 1.0)


def test_a_commit_after_a_point_request_is_still_exact():
    """A point request between a ray and a commit on it moves the agent elsewhere: the
    commit is then void and the next answer is exact."""
    rng = np.random.default_rng(5)
    checked = 0
    for agent, lam, d, trace in _on_a_ray(7, rng):
        agent.point(lam + rng.normal(scale=3.0, size=lam.size))
        t_star = trace.t[-1] + 0.5 * (trace.t_reached - trace.t[-1])
        mid = lam + t_star * d
        _assert_exact(agent.piece(mid, commit=t_star), agent.subproblem, agent.rows, mid)
        checked += 1
    assert checked > 0


def test_a_commit_after_a_failed_extension_is_still_exact(monkeypatch):
    """An extension that fails after a change has changed the factorization of the ray's
    end in place: a commit on the ray's last segment must still land exactly, and the
    next ray must follow the right active set."""
    rng = np.random.default_rng(8)
    checked = 0
    for probe, agent, lam, d in _twins("generic", 9, rng):
        kinks = probe.trace(d, 1.0).t
        if kinks.size < 3:
            continue
        t_end = 0.5 * (kinks[1] + kinks[2])
        agent.piece(lam)
        trace = agent.trace(d, t_end)
        _fails_after_one_change(monkeypatch, lambda a=agent, d=d: a.trace(d, 1.0, extend=True))
        t_star = trace.t[-1] + 0.5 * (t_end - trace.t[-1])
        mid = lam + t_star * d
        _assert_exact(agent.piece(mid, commit=t_star), agent.subproblem, agent.rows, mid)
        _assert_next_ray_exact(agent, mid, rng)
        checked += 1
    assert checked > 0


def test_the_next_piece_after_a_failed_ray_is_exact(monkeypatch):
    """A ray that fails after a change leaves the factorization changed in place: the
    agent's next ray (rays carry no certificate) and its next piece must still be exact."""
    rng = np.random.default_rng(12)
    for agent in _agents("generic", 10, size=20):
        lam = rng.normal(size=agent.rows.size)
        agent.piece(lam)
        d = rng.normal(scale=4.0, size=lam.size)
        _fails_after_one_change(monkeypatch, lambda a=agent, d=d: a.trace(d, 1.0))
        _assert_next_ray_exact(agent, lam, rng)
        agent.trace(np.zeros_like(lam), 0.0, commit=0.0)  # back at lam
        other = lam + rng.normal(scale=2.0, size=lam.size)
        _assert_exact(agent.piece(other), agent.subproblem, agent.rows, other)
        _assert_next_ray_exact(agent, other, rng)


def test_a_piece_after_huge_multipliers_is_exact():
    """From multipliers of 1e43 back to 1 (a request the fuzzer sent): the point of the
    final active set is solved afresh, not carried along the long path."""
    sub = random_problem(2, 6, 3, seed=90).subproblems[0]
    agent = LocalAgent(sub)
    rows = agent.rows.size
    agent.piece(np.linspace(-1.0, 1.0, rows))
    huge = np.full(rows, 1.0)
    huge[0] = 2.2300745198530623e43
    try:
        agent.piece(huge)  # answered, or refused with a clear error: either may happen
    except AgentError as err:
        assert err.kind == "solver"
    for lam in (np.linspace(-1.0, 1.0, rows), np.array([-8.636e-78, 0.0, 1.0])[:rows]):
        _assert_exact(agent.piece(lam), sub, agent.rows, lam)


def test_a_failed_move_leaves_the_agent_where_it_was(monkeypatch):
    """A move whose homotopies all fail after a change (a piece at multipliers of 1e284,
    as the fuzzer sent, ran PIQP out of iterations) changed the factorization in place:
    the agent must still answer exactly at its last point, and elsewhere."""
    import agents.qp.path_solver as path_solver
    from agents.qp.homotopy import HomotopyError

    rng = np.random.default_rng(14)
    for agent in _agents("generic", 11, size=20):
        lam = rng.normal(size=agent.rows.size)
        agent.piece(lam)
        far = lam + rng.normal(scale=8.0, size=lam.size)
        # The first homotopy changes the set once and fails, every fallback fails.
        real = path_solver.follow

        def failing(*args, real=real, **kwargs):
            real(*args, **{**kwargs, "max_changes": 1})
            raise HomotopyError("injected after one change")

        def no_start(self, kkt, g, budget=None):
            raise HomotopyError("injected: no warm start")

        monkeypatch.setattr(path_solver, "follow", failing)
        monkeypatch.setattr(path_solver.PathSolver, "_from", no_start)
        with pytest.raises(AgentError, match="injected"):
            agent.piece(far)
        monkeypatch.undo()
        report = agent.primal(lam)  # no move: the point on the current set, solved again
        _v, _g, x_ref = _local_dual(agent.subproblem, agent.rows, lam)
        np.testing.assert_allclose(report.x, x_ref, atol=1e-6 * (1 + np.abs(x_ref).max()))
        _assert_exact(agent.piece(lam), agent.subproblem, agent.rows, lam)
        _assert_exact(agent.piece(far), agent.subproblem, agent.rows, far)


def test_a_failed_rewind_is_a_clear_error_and_the_next_piece_is_exact(monkeypatch):
    """A rewind whose set no longer factorizes (after undoing some changes in place)
    answers a solver error; the agent's next piece starts afresh and is exact."""
    import agents.qp.kkt as kkt_module
    import agents.qp.path_solver as path_solver
    from agents.qp.local_qp import SingularActiveSetError

    def singular(*args, **kwargs):
        raise SingularActiveSetError("injected")

    rng = np.random.default_rng(15)
    checked = 0
    for agent, lam, d, trace in _on_a_ray(12, rng):
        if trace.t.size < 3:
            continue
        monkeypatch.setattr(kkt_module.ActiveSetFactor, "join", singular)
        monkeypatch.setattr(kkt_module.ActiveSetFactor, "leave", singular)
        monkeypatch.setattr(path_solver, "ActiveSetFactor", singular)
        with pytest.raises(AgentError, match="rewind") as err:
            agent.piece(lam + 0.5 * trace.t[1] * d, commit=0.5 * trace.t[1])
        assert err.value.kind == "solver"
        monkeypatch.undo()
        other = lam + rng.normal(scale=2.0, size=lam.size)
        _assert_exact(agent.piece(other), agent.subproblem, agent.rows, other)
        checked += 1
    assert checked > 0
