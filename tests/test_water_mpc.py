"""Water MPC: QP structure, feasibility, partition exactness, closed loop."""

from __future__ import annotations

import numpy as np
import piqp
import pytest
import scipy.sparse as sp

from plants.water import (
    MpcBuilder,
    MpcWeights,
    auto_partition,
    barcelona_network,
    build_centralized_size,
    build_mpc_problem,
    dwn3_network,
    manual_partition,
    medium_network,
    simulate_closed_loop,
)
from plants.water.data import load_dwn3_demand
from plants.water.plant import WaterPlant
from plants.water.profiles import nominal_demand
from protocol.problem import CoupledProblem, as_csr, as_dense
from protocol.validation import validate_problem

pytestmark = pytest.mark.timeout(120)

HORIZON = 6


def solve_stacked(problem: CoupledProblem, eps: float = 1e-10):
    """Centralized reference: stack all blocks into one sparse QP and solve it with PIQP."""
    subs = problem.subproblems
    sizes = [s.n_vars for s in subs]
    P = sp.block_diag([as_csr(s.H) for s in subs], format="csc")
    c = np.concatenate([s.f for s in subs])
    Aeq = sp.block_diag([as_csr(s.Aeq) for s in subs], format="csr")
    M = sp.hstack([as_csr(s.M) for s in subs], format="csr")
    A = sp.vstack([Aeq, M], format="csc")
    b = np.concatenate([*(s.beq for s in subs), problem.n])
    G = sp.block_diag([as_csr(s.A) for s in subs], format="csc")
    h = np.concatenate([s.b for s in subs])
    solver = piqp.SparseSolver()
    solver.settings.eps_abs = eps
    solver.settings.eps_rel = eps
    solver.setup(
        P,
        c,
        A,
        b,
        G,
        np.full(h.shape, -np.inf),
        h,
        np.concatenate([s.lb for s in subs]),
        np.concatenate([s.ub for s in subs]),
    )
    status = solver.solve()
    assert status == piqp.PIQP_SOLVED, f"PIQP status {status}"
    xs = np.split(solver.result.x.copy(), np.cumsum(sizes)[:-1])
    return xs, {"status": str(status), "iterations": int(solver.result.info.iter)}


def assert_feasible(problem: CoupledProblem, xs, tol: float = 1e-6) -> None:
    for s, x in zip(problem.subproblems, xs, strict=True):
        scale = max(1.0, float(np.max(np.abs(x))))
        assert np.max(np.abs(s.Aeq @ x - s.beq), initial=0.0) <= tol * scale, s.name
        assert np.max(s.A @ x - s.b, initial=-1.0) <= tol * scale, s.name
        assert np.all(x >= s.lb - tol * scale) and np.all(x <= s.ub + tol * scale), s.name
    assert np.max(np.abs(problem.coupling_residual(xs)), initial=0.0) <= tol


@pytest.fixture(scope="module")
def dwn3():
    return dwn3_network()


@pytest.fixture(scope="module")
def medium():
    return medium_network(0)


# ------------------------------------------------------------------ structure


def test_centralized_sizes(dwn3, medium, capsys):
    bcn = barcelona_network(0)
    for net in (dwn3, medium, bcn):
        for horizon in (10, 24):
            n_vars, n_cons = build_centralized_size(net, horizon)
            assert n_vars == horizon * (net.n_actuators + 2 * net.n_tanks)
            # dynamics + balances + safety + (some) source rows + one bound row per variable
            low = horizon * (2 * net.n_tanks + net.n_complex) + n_vars
            assert low <= n_cons <= low + horizon * net.n_sources
    out = capsys.readouterr().out
    assert "barcelona-0: horizon 10 h: 2450 variables" in out


def test_problem_is_valid_and_hessians_positive_definite(medium, dwn3):
    for net, groups in ((medium, 4), (dwn3, 3), (barcelona_network(1), 6)):
        problem, layout = build_mpc_problem(
            net, auto_partition(net, groups), None, None, None, horizon=HORIZON
        )
        if net.n_tanks < 20:  # keep validate_problem's dense eigendecompositions small
            validate_problem(problem)
        assert len(problem.subproblems) == groups
        for sub in problem.subproblems:
            H = as_dense(sub.H)
            np.testing.assert_allclose(H, H.T, atol=0)
            # the local agent's criterion: Cholesky pivot^2 > 1e-8 * max(1, max diag)
            L = np.linalg.cholesky(H)
            assert np.min(np.diag(L)) ** 2 > 1e-8 * max(1.0, float(np.max(np.diag(H)))), sub.name
        # coupling rows: copy_from - copy_to = 0, one row per interaction flow and step
        assert problem.n_coupling == HORIZON * layout.interactions.shape[0]
        np.testing.assert_array_equal(problem.n, 0.0)
        M = sp.hstack([as_csr(s.M) for s in problem.subproblems]).toarray()
        assert np.all(np.sort(M, axis=1)[:, [0, -1]] == [-1.0, 1.0])
        assert np.all(np.count_nonzero(M, axis=1) == 2)


def test_layout_maps_back(medium):
    part = auto_partition(medium, 3)
    _, layout = build_mpc_problem(medium, part, None, None, None, horizon=HORIZON)
    rng = np.random.default_rng(0)
    flows = rng.uniform(0, 100, (HORIZON, medium.n_actuators))
    volumes = rng.uniform(0, 100, (HORIZON, medium.n_tanks))
    slacks = rng.uniform(0, 1, (HORIZON, medium.n_tanks))
    xs = layout.pack(flows, volumes, slacks)
    np.testing.assert_array_equal(layout.flows(xs), flows)
    np.testing.assert_array_equal(layout.volumes(xs), volumes)
    np.testing.assert_array_equal(layout.slacks(xs), slacks)
    assert layout.copy_mismatch(xs) == 0.0
    with pytest.raises(ValueError, match="expected 3 solution vectors"):
        layout.flows(xs[:2])


def test_input_errors(dwn3):
    with pytest.raises(ValueError, match="x0 must have 3 entries"):
        build_mpc_problem(dwn3, None, np.zeros(2), None, None, horizon=HORIZON)
    with pytest.raises(ValueError, match=r"demand_forecast must have shape \(6, 4\)"):
        build_mpc_problem(dwn3, None, None, None, np.zeros((5, 4)), horizon=HORIZON)
    with pytest.raises(ValueError, match=r"MpcWeights\.storage must be > 0"):
        MpcWeights(storage=0.0)


# --------------------------------------------------------------- optimization


@pytest.mark.parametrize("name", ["dwn3", "medium"])
def test_mpc_is_feasible_and_solved_by_piqp(name, dwn3, medium):
    net = dwn3 if name == "dwn3" else medium
    problem, layout = build_mpc_problem(net, None, None, None, None, horizon=HORIZON)
    xs, info = solve_stacked(problem)
    assert info["status"].endswith("SOLVED")
    assert_feasible(problem, xs)
    flows, volumes = layout.flows(xs), layout.volumes(xs)
    inc = net.incidence()
    q_min, q_max = net.flow_limits()
    v_min, v_max, _ = net.volume_limits()
    assert np.all(flows >= q_min - 1e-6) and np.all(flows <= q_max + 1e-6)
    assert np.all(volumes >= v_min - 1e-6) and np.all(volumes <= v_max + 1e-6)
    # the plant equations hold along the prediction
    d = nominal_demand(net, 0, HORIZON)
    x = net.initial_volumes()
    for t in range(HORIZON):
        x = x + inc.B @ flows[t] + inc.Bd @ d[t]
        np.testing.assert_allclose(volumes[t], x, atol=1e-6 * max(1.0, v_max.max()))
        np.testing.assert_allclose(inc.E @ flows[t] + inc.Ed @ d[t], 0.0, atol=1e-6)


@pytest.mark.parametrize(
    ("name", "groups"),
    [("dwn3", 2), ("dwn3", 3), ("medium", 3), ("medium", 5), ("barcelona", 6)],
)
def test_partition_is_exact(name, groups, dwn3, medium):
    net = {"dwn3": dwn3, "medium": medium}.get(name) or barcelona_network(0)
    rng = np.random.default_rng(1)
    x0 = net.initial_volumes()
    u_prev = rng.uniform(0.0, 0.5) * net.flow_limits()[1] * 0.1
    whole, whole_layout = build_mpc_problem(net, None, x0, u_prev, None, horizon=HORIZON)
    split, split_layout = build_mpc_problem(
        net, auto_partition(net, groups), x0, u_prev, None, horizon=HORIZON
    )
    assert split.n_coupling > 0
    xs1, _ = solve_stacked(whole)
    xs2, _ = solve_stacked(split)
    obj1, obj2 = whole.objective(xs1), split.objective(xs2)
    assert abs(obj1 - obj2) <= 1e-6 * abs(obj1)
    f1, f2 = whole_layout.flows(xs1), split_layout.flows(xs2)
    assert np.max(np.abs(f1 - f2)) <= 1e-6 * max(1.0, float(np.max(np.abs(f1))))
    assert split_layout.copy_mismatch(xs2) <= 1e-6 * max(1.0, float(np.max(np.abs(f1))))
    # the unpartitioned point packed into the partitioned layout has the same objective
    packed = split_layout.pack(f1, whole_layout.volumes(xs1), whole_layout.slacks(xs1))
    assert split.objective(packed) == pytest.approx(obj1, rel=1e-9)


def test_manual_partition_is_exact(dwn3):
    part = manual_partition(dwn3, [["T1"], ["T2", "T3"]])
    whole, wl = build_mpc_problem(dwn3, None, None, None, None, horizon=HORIZON)
    split, sl = build_mpc_problem(dwn3, part, None, None, None, horizon=HORIZON)
    assert split.n_coupling == HORIZON  # one interaction flow (u2)
    xs1, _ = solve_stacked(whole)
    xs2, _ = solve_stacked(split)
    assert split.objective(xs2) == pytest.approx(whole.objective(xs1), rel=1e-6)
    np.testing.assert_allclose(sl.flows(xs2), wl.flows(xs1), atol=1e-6 * 46692)


def test_builder_reuses_structure(medium):
    builder = MpcBuilder(medium, auto_partition(medium, 2), horizon=HORIZON)
    p1 = builder.build()
    p2 = builder.build(x0=medium.initial_volumes() * 0.9, start_hour=7)
    for s1, s2 in zip(p1.subproblems, p2.subproblems, strict=True):
        assert s1.H is s2.H and s1.Aeq is s2.Aeq and s1.M is s2.M
        assert not np.array_equal(s1.beq, s2.beq)


# ----------------------------------------------------------------- closed loop


class RecordingSolver:
    """Centralized PIQP solve that hands back a warm-start token and records it."""

    def __init__(self) -> None:
        self.received: list[object] = []

    def __call__(self, problem, warm=None):
        self.received.append(warm)
        xs, info = solve_stacked(problem)
        info["warm"] = ("token", len(self.received))
        return xs, info


@pytest.mark.parametrize("name", ["dwn3", "medium"])
def test_closed_loop_has_no_hard_violations(name, dwn3, medium):
    net = dwn3 if name == "dwn3" else medium
    solver = RecordingSolver()
    realized = load_dwn3_demand() if name == "dwn3" else None
    result = simulate_closed_loop(
        net, solver, hours=24, horizon=HORIZON, realized_demand=realized, seed=4
    )
    assert result.hard_count == 0, result.hard_messages
    assert result.flows.shape == (24, net.n_actuators)
    assert result.volumes.shape == (25, net.n_tanks)
    assert result.cost > 0 and result.electricity_cost >= 0 and result.water_cost > 0
    assert result.cost == pytest.approx(result.electricity_cost + result.water_cost)
    assert result.safety_count >= 0 and result.safety_amount >= 0
    # warm start: nothing at the first step, then the previous step's token
    assert solver.received[0] is None
    assert solver.received[1:] == [("token", k) for k in range(1, 24)]
    assert all("warm" not in info for info in result.infos)
    # the plant respects the complex-node balance with the realized demand
    inc = net.incidence()
    resid = result.flows @ inc.E.T + result.demand @ inc.Ed.T
    assert np.max(np.abs(resid), initial=0.0) < 1e-6
    v_min, v_max, _ = net.volume_limits()
    assert np.all(result.volumes >= v_min) and np.all(result.volumes <= v_max)


def test_closed_loop_partitioned_matches_centralized(medium):
    part = auto_partition(medium, 3)
    a = simulate_closed_loop(medium, solve_stacked, hours=6, horizon=HORIZON, seed=2)
    b = simulate_closed_loop(
        medium, solve_stacked, hours=6, horizon=HORIZON, seed=2, partition=part
    )
    assert b.hard_count == 0
    np.testing.assert_allclose(a.flows, b.flows, atol=1e-5 * medium.flow_limits()[1].max())
    assert a.cost == pytest.approx(b.cost, rel=1e-6)


def test_plant_balances_complex_nodes_and_protects_tanks(dwn3):
    inc = dwn3.incidence()
    q_min, q_max = dwn3.flow_limits()
    v_min, v_max, _ = dwn3.volume_limits()
    plant = WaterPlant(dwn3)
    u = np.array([100.0, 40.0, 30.0, 10.0, 10.0, 20.0])
    d = np.array([20.0, 50.0, 10.0, 140.0])
    x = np.array([200.0, 400.0, 1500.0])
    step = plant.step(x, u, d)
    np.testing.assert_allclose(inc.E @ step.flows + inc.Ed @ d, 0.0, atol=1e-7)
    assert np.all(step.flows >= q_min) and np.all(step.flows <= q_max)
    assert step.flows[3] == u[3]  # u4 (S2 -> T1) touches no complex node
    assert not step.protected.any()
    # T1 nearly full and asked to take 500 m3/h more: the protection throttles its inflow
    x_full = np.array([460.0, 400.0, 1500.0])
    u_over = u.copy()
    u_over[3] = 500.0
    step = plant.step(x_full, u_over, d)
    assert step.protected[0] and not step.protected[1:].any()
    assert step.volumes[0] <= v_max[0] + 1e-6
    np.testing.assert_allclose(inc.E @ step.flows + inc.Ed @ d, 0.0, atol=1e-6)
    assert np.all(step.volumes >= v_min)
