"""The second-order corrector of the interior-point start: the equations it solves,
checked by dense algebra of the test's own, and the rounds it saves."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import given
from hypothesis import strategies as st

import agents.qp.interior_point as interior_point
from agents.qp.interior_point import InteriorPointIterate
from agents.qp.local_qp import LocalQP
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.transport import InProcessTransport
from plants.water import auto_partition, barcelona_network, build_mpc_problem

pytestmark = pytest.mark.timeout(300)


def _random_qp(rng: np.random.Generator, n: int) -> LocalQP:
    A = sp.csr_matrix(rng.standard_normal((n // 2, n)) * (rng.random((n // 2, n)) < 0.4))
    Aeq = sp.csr_matrix(rng.standard_normal((1, n)))
    L = rng.standard_normal((n, n))
    H = L @ L.T / n + 0.1 * np.eye(n)
    M = rng.standard_normal((2, n))
    lb, ub = -1.0 - rng.random(n), 1.0 + rng.random(n)
    return LocalQP(H, M, Aeq, rng.standard_normal(1), A, 1.0 + rng.random(n // 2), lb, ub)


@given(seed=st.integers(0, 10_000), n=st.integers(4, 16))
def test_the_correction_moves_only_the_complementarity_products(seed, n):
    rng = np.random.default_rng(seed)
    qp = _random_qp(rng, n)
    it = InteriorPointIterate(qp, qp.bl, qp.bu, rng.standard_normal(n))
    # An interior iterate of the test's choosing (the start's own can sit near a bound).
    it.s = s = rng.uniform(0.5, 2.0, it.s.size)
    it.z = z = rng.uniform(0.5, 2.0, it.z.size)
    D = z / s
    term = rng.standard_normal(s.size)
    cx, cy, cs, cz = it.correction(it._factor(D), D, term)
    H, A, E = qp.H.toarray(), it.A.toarray(), it.E.toarray()
    scale = 1.0 + float(np.max(np.abs(term)))
    # Every linear residual unchanged, the coupling multipliers fixed: stationarity,
    # the equality rows (up to the static regularization of their block), the slack rows.
    assert np.max(np.abs(H @ cx + E.T @ cy + A.T @ cz)) <= 1e-9 * scale
    assert np.max(np.abs(E @ cx), initial=0.0) <= 1e-8 * scale
    assert np.max(np.abs(A @ cx + cs)) <= 1e-9 * scale
    # The products: z cs + s cz = -term.
    assert np.max(np.abs(z * cs + s * cz + term)) <= 1e-9 * scale


def test_each_corrector_saves_rounds_of_the_interior_point_start(monkeypatch):
    # The cold Barcelona-size 6 h MPC QP in 4 groups: 18 rounds of the start without the
    # correctors, 16 with the second-order one, 15 with the centrality one after it.
    net = barcelona_network(0)
    problem, _layout = build_mpc_problem(net, auto_partition(net, 4), None, None, None,
                                         horizon=6)
    settings = ParametricSettings(cold_start="interior_point")
    rounds = []
    for weight, centrality in ((0.0, 0), (interior_point.CORRECTOR_WEIGHT, 0),
                               (interior_point.CORRECTOR_WEIGHT, 1)):
        monkeypatch.setattr(interior_point, "CORRECTOR_WEIGHT", weight)
        monkeypatch.setattr(interior_point, "CENTRALITY_CORRECTORS", centrality)
        with InProcessTransport(problem) as transport:
            result = solve_parametric(transport, problem.n, settings)
        assert result.status == "optimal" and result.info["interior_converged"]
        rounds.append(result.info["interior_rounds"])
    assert rounds[0] > rounds[1] > rounds[2], rounds
