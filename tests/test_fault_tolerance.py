"""Fault tolerance on the in-process bus: reply checks, retries of damaged messages, lost
agents moved, stragglers rolled forward, fallback plans, unbounded costs certified.

Every solve here is checked against the in-process transport (same rounds,
same multipliers) or against an independent solver.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from agents.qp.fallback import LocalPlan, advance_plan, shift_variables
from agents.qp.piece import DualPiece, DualTrace, PrimalReport
from agents.qp.server import AgentServer
from coordinator.baselines.centralized import solve_centralized
from coordinator.bus_transport import assign_problem, update_problem
from coordinator.client import Client
from coordinator.parametric import solve_parametric
from coordinator.reply_check import ReplyMismatchError, check_answer
from coordinator.service import CoordinatorService, ServiceSettings
from coordinator.transport import InProcessTransport
from paracoord.chaos.verdict import check_exact, reference_solution
from plants.random_qp import random_problem
from protocol.bus import InProcessBus
from protocol.bus.faults import FaultSettings, FaultyBus
from protocol.messages import VectorUpdate
from protocol.problem import CoupledProblem
from protocol.rejections import RejectionLog

pytestmark = pytest.mark.timeout(120)


# ----------------------------------------------------------------- reply checks


def _piece(t: int = 3, **change) -> DualPiece:
    base = dict(agent="s1", rows=np.arange(t), lam=np.ones(t), value=1.0,
                gradient=np.zeros(t), Q=-np.eye(t))
    base.update(change)
    return DualPiece(**base)


@pytest.mark.parametrize(("change", "field"), [
    ({"agent": "s0"}, "agent"),
    ({"rows": np.array([0, 1, 5])}, "rows"),
    ({"lam": np.array([1.0, 1.0, 1.5])}, "lam"),
    ({"gradient": np.zeros(4)}, "gradient"),
    ({"Q": -np.eye(2)}, "Q"),
    ({"Q": np.array([[-1.0, 0.5, 0], [0, -1, 0], [0, 0, -1]])}, "Q"),
    ({"value": float("inf")}, "value"),
    ({"gradient": np.array([0.0, np.inf, 0.0])}, "gradient"),
])
def test_piece_that_does_not_fit_its_request_is_refused_naming_the_field(change, field):
    request = {"lam": np.ones(3)}
    check_answer("s1", np.arange(3), 5, "piece", request, _piece())  # the good one passes
    with pytest.raises(ReplyMismatchError) as err:
        check_answer("s1", np.arange(3), 5, "piece", request, _piece(**change))
    assert err.value.field == field


def test_trace_and_primal_checks():
    t = 2
    trace = DualTrace(agent="s1", rows=np.arange(t), t=np.array([0.0, 0.5]),
                      coupling=np.zeros((2, t)), rate=np.zeros((2, t)), value=np.zeros(2),
                      V=np.zeros((t, 1)), sign=np.ones(1), segment=np.array([1]), t_reached=1.0)
    req = {"direction": np.ones(t), "t_end": 1.0}
    check_answer("s1", np.arange(t), 4, "trace", req, trace)
    for change, field in (({"t_reached": 2.0}, "t"), ({"t": np.array([0.0, -0.5])}, "t"),
                          ({"segment": np.array([2])}, "segment"),
                          ({"coupling": np.zeros((2, 3))}, "coupling"),
                          ({"V": np.zeros((t, 2))}, "V")):
        with pytest.raises(ReplyMismatchError) as err:
            check_answer("s1", np.arange(t), 4, "trace", req, dataclasses.replace(trace, **change))
        assert err.value.field == field
    report = PrimalReport(agent="s1", x=np.zeros(4), objective=0.0, coupling=np.zeros(t),
                          kkt_residual=0.0)
    check_answer("s1", np.arange(t), 4, "primal", {"lam": np.zeros(t)}, report)
    with pytest.raises(ReplyMismatchError, match="x"):
        check_answer("s1", np.arange(t), 5, "primal", {"lam": np.zeros(t)}, report)
    with pytest.raises(ReplyMismatchError, match="value"):
        check_answer("s1", np.arange(t), 5, "support", {}, float("nan"))


def test_rejection_log_counts_by_field_and_sender():
    log = RejectionLog(keep=2)
    for i in range(3):
        log.record("k", "a1" if i else None, "lam", f"bad {i}")
    summary = log.summary()
    assert summary["total"] == 3 and summary["by_field"] == {"lam": 3}
    assert summary["by_sender"] == {"unknown": 1, "a1": 2}
    assert len(log.recent()) == 2 and log.brief()["rejected"] == 3
    assert "a1" in log.brief()["rejected_last"]


# ----------------------------------------------------------------- damaged messages retried


def _served(problem: CoupledProblem, ids: list[str], net: InProcessBus) -> AgentServer:
    return AgentServer(net.session(), "ft", ids=ids, heartbeat_period_s=None)


@pytest.mark.parametrize("seed", [1, 2])
def test_corrupted_requests_and_replies_are_refused_and_asked_again(seed):
    problem = random_problem(3, 8, 4, seed=20 + seed)
    net = InProcessBus()
    server = _served(problem, ["a0", "a1", "a2"], net)
    bus = FaultyBus(net.session(), FaultSettings(corrupt_request=0.15, corrupt_reply=0.15,
                                                 duplicate=0.2, seed=seed))
    try:
        transport = assign_problem(bus, "ft", problem, ["a0", "a1", "a2"])
        transport.policy = dataclasses.replace(transport.policy, retries=8)
        res = solve_parametric(transport, problem.n)
        ref = solve_parametric(InProcessTransport(problem), problem.n)
        assert res.status == "optimal" and res.iterations == ref.iterations
        np.testing.assert_array_equal(res.lam, ref.lam)
        assert bus.stats.corrupted > 0
        # every damaged reply was refused and counted; damaged requests were refused by agents
        refused = transport.rejections.total
        assert refused > 0
        assert server.rejections.total > 0
    finally:
        transport.close()
        server.close()
        bus.close()
        net.close()


# ----------------------------------------------------------------- lost agents, stragglers


@pytest.fixture
def deployment():
    net = InProcessBus()
    servers = {a: AgentServer(net.session(), "ft", ids=[a], heartbeat_period_s=0.05)
               for a in ("a0", "a1", "a2", "a3")}
    coordinator = CoordinatorService(net.session(), "ft", ServiceSettings(heartbeat_period_s=None))
    client = Client(net.session(), "ft", timeout_s=60.0, retries=0)
    try:
        yield net, servers, coordinator, client
    finally:
        client.close()
        coordinator.close()
        for s in servers.values():
            s.close()
        net.close()


def test_lost_agent_is_replaced_by_a_spare_and_the_solve_is_exact(deployment):
    _net, servers, _coordinator, client = deployment
    problem = random_problem(3, 10, 5, seed=33)
    first = client.solve(problem, agents=3)
    assert first.info["placement"] == {"s0": "a0", "s1": "a1", "s2": "a2"}
    servers["a1"].close()  # its token goes; its requests fail at once
    res = client.update({})  # same agents, same problem: a1's part must move
    assert res.status == "optimal", res.message
    assert res.info["rolled_forward"] == {"s1": "a3"}
    assert res.info["placement"] == {"s0": "a0", "s1": "a3", "s2": "a2"}
    ok, why = check_exact(res, problem, reference_solution(problem))
    assert ok, why


def test_no_agent_left_fails_clearly(deployment):
    _net, servers, _coordinator, client = deployment
    problem = random_problem(2, 6, 3, seed=34)
    client.solve(problem, agents=4)
    for a in ("a0", "a1", "a2", "a3"):
        servers[a].close()
    res = client.update({})
    assert res.status == "error" and "no live agent left" in res.message


def test_update_straggler_is_rolled_forward(deployment):
    _net, servers, coordinator, client = deployment
    problem = random_problem(3, 10, 5, seed=35)
    client.solve(problem, agents=3)
    transport = coordinator.transport
    assert transport is not None
    # one agent misses every update request: it is a straggler, rebuilt under the new id
    coordinator.transport.bus = FaultyBus(transport.bus, FaultSettings(
        drop_request=1.0, only_keys=("paracoord/ft/agent/a1/update",)))
    transport.policy = dataclasses.replace(transport.policy, timeout_s=0.2, retries=0)
    f = problem.subproblems[1].f + 0.5
    res = client.update({"s1": {"f": f}})
    assert res.status == "optimal"
    assert res.info["rolled_forward"] == {"s1": "a1"}
    updated = dataclasses.replace(problem, subproblems=[
        dataclasses.replace(s, f=f) if s.name == "s1" else s for s in problem.subproblems])
    ok, why = check_exact(res, updated, reference_solution(updated))
    assert ok, why
    assert len({s.problem_id for a in ("a0", "a1", "a2")
                for s in servers[a].slots.values()}) == 1


def test_update_problem_reports_stragglers_instead_of_raising():
    problem = random_problem(2, 6, 3, seed=36)
    net = InProcessBus()
    server = _served(problem, ["a0", "a1"], net)
    bus = net.session()
    try:
        transport = assign_problem(bus, "ft", problem, ["a0", "a1"])
        transport.bus = FaultyBus(bus, FaultSettings(drop_request=1.0,
                                                     only_keys=("paracoord/ft/agent/a0/update",)))
        transport.policy = dataclasses.replace(transport.policy, timeout_s=0.2, retries=1)
        new, stragglers = update_problem(transport, [VectorUpdate(name="s1", f=np.zeros(
            problem.subproblems[1].n_vars))])
        assert set(stragglers) == {"a0"} and stragglers["a0"].kind == "timeout"
        assert server.slots["a1"].problem_id == new != server.slots["a0"].problem_id
    finally:
        transport.close()
        server.close()
        net.close()


# ----------------------------------------------------------------- fallback plans


def test_shifted_plan_moves_one_stage_and_holds_the_last():
    x = np.arange(6.0)  # 3 stages of 2 variables
    shift = np.array([2, 3, 4, 5, -1, -1, 0, 1])  # variable rows first, then others
    np.testing.assert_array_equal(shift_variables(x, shift), [2, 3, 4, 5, 4, 5])
    np.testing.assert_array_equal(shift_variables(x, None), x)
    plan = LocalPlan("p", x, shift)
    two = advance_plan(plan, 2)
    assert two.steps_shifted == 2
    np.testing.assert_array_equal(two.x, [4, 5, 4, 5, 4, 5])
    assert advance_plan(two, 1) is not two and advance_plan(two, 1).steps_shifted == 2


# ----------------------------------------------------------------- unbounded cost


def _free_first(problem: CoupledProblem, bound: float = np.inf) -> CoupledProblem:
    s = problem.subproblems[0]
    n = s.n_vars
    free = dataclasses.replace(s, H=np.zeros((n, n)), lb=np.full(n, -bound),
                               ub=np.full(n, bound), A=np.zeros((0, n)), b=np.zeros(0),
                               Aeq=np.zeros((0, n)), beq=np.zeros(0), f=np.ones(n))
    return CoupledProblem([free, *problem.subproblems[1:]], problem.n)


def test_unbounded_cost_is_certified_by_the_agents():
    problem = _free_first(random_problem(2, 5, 3, seed=1))
    res = solve_parametric(InProcessTransport(problem), problem.n)
    assert res.status == "unbounded" and "recession" in res.message


@pytest.mark.parametrize(("subsystems", "size", "coupling", "seed", "kind"), [
    (2, 3, 2, 433126, "mixed"), (4, 9, 1, 113672, "psd"), (3, 9, 4, 218715, "psd"),
    (3, 10, 5, 657652, "mixed"),
])
def test_unbounded_cost_is_certified_beside_agents_that_follow_at_rounding(
        subsystems, size, coupling, seed, kind):
    # The other agents' solutions moved by 1e-8 of the step at the rounding of their
    # solves, and their ray check failed: max_iterations after 100 proximal rounds.
    problem = _free_first(random_problem(subsystems, size, coupling, seed=seed, kind=kind))
    assert solve_centralized(problem, "piqp").status == "unbounded"
    res = solve_parametric(InProcessTransport(problem), problem.n)
    assert res.status == "unbounded" and "recession" in res.message, res.message


def test_far_but_bounded_optimum_is_not_called_unbounded():
    problem = _free_first(random_problem(2, 5, 3, seed=1), bound=1e4)
    res = solve_parametric(InProcessTransport(problem), problem.n)
    assert res.status != "unbounded"
    if res.status == "optimal":
        ok, why = check_exact(res, problem, reference_solution(problem))
        assert ok, why
