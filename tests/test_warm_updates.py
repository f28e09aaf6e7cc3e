"""Warm solves after in-place updates of running agents are exact (property test).

The MPC path: every agent keeps its factorizations and active set across ``update``
(new linear costs, right-hand sides, bounds) and the coordinator starts from the last
multipliers. Each solve is judged against an independent solver on the updated
problem, with the coupling residual and local violations computed here.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from coordinator.parametric import solve_parametric
from coordinator.transport import InProcessTransport
from plants.random_qp import FEASIBLE_KINDS, random_problem
from protocol.problem import CoupledProblem, Subproblem, as_dense
from tests.engine_oracle import max_local_violation, oracle
from tests.hypothesis_budget import examples

pytestmark = pytest.mark.timeout(600)

UPDATES = 3


def _updated(sub: Subproblem, rng: np.random.Generator) -> tuple[Subproblem, dict]:
    """A new MPC step's vectors for ``sub``: costs moved, some rows and bounds loosened
    (loosened, so that a feasible problem stays feasible)."""
    vectors: dict[str, np.ndarray] = {
        "f": sub.f + rng.normal(scale=0.3 * (1.0 + float(np.abs(sub.f).mean())), size=sub.n_vars)}
    if sub.n_ineq and rng.random() < 0.7:
        vectors["b"] = sub.b + rng.uniform(0.0, 0.3, size=sub.n_ineq) * (1.0 + np.abs(sub.b))
    if rng.random() < 0.3:
        ub = sub.ub.copy()
        finite = np.isfinite(ub)
        ub[finite] += rng.uniform(0.0, 0.3, size=int(finite.sum()))
        vectors["ub"] = ub
    return dataclasses.replace(sub, **vectors), vectors


def _objective(problem: CoupledProblem, xs: list[np.ndarray]) -> float:
    return sum(0.5 * x @ (as_dense(s.H) @ x) + s.f @ x
               for s, x in zip(problem.subproblems, xs, strict=True))


def _coupling_residual(problem: CoupledProblem, xs: list[np.ndarray]) -> float:
    """``max|sum M_i x_i - n|`` over the magnitude of the coupling terms."""
    total = -np.asarray(problem.n, dtype=float)
    size = np.abs(total)
    for s, x in zip(problem.subproblems, xs, strict=True):
        terms = as_dense(s.M) * x
        total = total + terms.sum(axis=1)
        size = size + np.abs(terms).sum(axis=1)
    return float(np.max(np.abs(total) / (1.0 + size), initial=0.0))


@settings(max_examples=examples(20))
@given(
    subsystems=st.integers(2, 6),
    size=st.integers(5, 24),
    coupling=st.integers(1, 14),
    seed=st.integers(0, 100_000),
    kind=st.sampled_from(FEASIBLE_KINDS),
)
def test_warm_solves_after_in_place_updates_match_the_oracle(subsystems, size, coupling,
                                                             seed, kind):
    problem = random_problem(subsystems, size, coupling, seed=seed, kind=kind)
    rng = np.random.default_rng(seed)
    with InProcessTransport(problem) as transport:
        agents = {name: transport.agent(name) for name in transport.names}
        lam = solve_parametric(transport, problem.n).lam
        for _ in range(UPDATES):
            pairs = [_updated(s, rng) for s in problem.subproblems]
            problem = dataclasses.replace(problem, subproblems=[s for s, _v in pairs])
            reference = oracle(problem)
            if reference.status != "optimal":
                break
            transport.call("update", {s.name: (v,) for s, v in pairs})
            result = solve_parametric(transport, problem.n, lam0=lam)
            assert result.status == "optimal", result.message
            assert abs(_objective(problem, result.x) - reference.objective) \
                <= 1e-8 * (1.0 + abs(reference.objective))
            assert _coupling_residual(problem, result.x) <= 1e-9
            assert max_local_violation(problem, result.x) <= 1e-7
            lam = result.lam
        # Updated in place: the same agent objects answered every step.
        assert all(transport.agent(name) is agent for name, agent in agents.items())
