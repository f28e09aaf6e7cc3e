"""Solving over BusTransport equals solving in-process: same iterates, same solution.

On the in-process bus (agents as server objects), through a lossy fault bus
(retries by request id, no double solves), and on Zenoh with the agents as
separate OS processes.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from agents.qp.errors import AgentError
from agents.qp.server import AgentServer
from coordinator.bus_transport import (
    RetryPolicy,
    assign_problem,
    discover_agents,
    update_problem,
)
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.transport import InProcessTransport
from plants.random_qp import random_problem
from protocol import keys
from protocol.bus import FaultSettings, FaultyBus, InProcessBus
from protocol.messages import ErrorReply, SolveRequest, decode_message, encode_message
from tests.bus_helpers import (
    Processes,
    Recording,
    assert_same_calls,
    assert_same_solution,
    cli,
    unique,
    wait_gone,
)

pytestmark = pytest.mark.timeout(120)

PROBLEMS = [(3, 6, 4, 11), (4, 8, 6, 12)]


def _reference(problem, settings=None):
    rec = Recording(InProcessTransport(problem))
    return rec, solve_parametric(rec, problem.n, settings)


def _over_zenoh(zenoh_env, problem, settings=None):
    """The same solve on the three agent processes of ``zenoh_env``, recorded."""
    bus, deployment, _router, _procs = zenoh_env
    transport = assign_problem(bus, deployment, problem, ["a00", "a01", "a02"],
                               policy=RetryPolicy(timeout_s=20.0, retries=2))
    rec = Recording(transport)
    return rec, solve_parametric(rec, problem.n, settings), transport


@pytest.mark.parametrize(("subs", "size", "coupling", "seed"), PROBLEMS)
def test_inprocess_bus_equals_inprocess_transport(subs, size, coupling, seed):
    problem = random_problem(subs, size, coupling, seed)
    ref_rec, ref = _reference(problem)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0", "a1"], heartbeat_period_s=None)
    bus = net.session()
    try:
        ids = discover_agents(bus, "d", 2, timeout_s=5)
        transport = assign_problem(bus, "d", problem, ids)
        rec = Recording(transport)
        res = solve_parametric(rec, problem.n)
        assert_same_solution(res, ref)
        assert_same_calls(rec, ref_rec)
        assert transport.stats.retries == 0
    finally:
        server.close()
        net.close()


def _agent_solves(server: AgentServer) -> int:
    return sum(h.agent.solves for slot in server.slots.values() for h in slot.held.values())


def test_lossy_bus_gives_the_same_answer_without_double_solves():
    problem = random_problem(3, 6, 4, seed=21)
    ref_transport = InProcessTransport(problem)
    ref = solve_parametric(ref_transport, problem.n)
    ref_solves = sum(ref_transport.agent(n).solves for n in ref_transport.names)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0", "a1", "a2"], heartbeat_period_s=None)
    faulty = FaultyBus(net.session(), FaultSettings(drop_request=0.15, drop_reply=0.15,
                                                    duplicate=0.2, delay_s=(0.0, 0.01), seed=3),
                       own_inner=True)
    try:
        transport = assign_problem(faulty, "d", problem, ["a0", "a1", "a2"],
                                   policy=RetryPolicy(timeout_s=0.15, retries=10,
                                                      backoff_s=0.0))
        res = solve_parametric(transport, problem.n)
        assert_same_solution(res, ref)
        st = faulty.stats
        assert st.dropped_requests > 0 and st.dropped_replies > 0 and st.duplicates > 0
        assert transport.stats.retries > 0
        # Lost replies and duplicates were answered from the cache, not solved again.
        assert _agent_solves(server) == ref_solves
    finally:
        server.close()
        faulty.close()


def test_timeout_after_the_last_retry():
    problem = random_problem(2, 4, 2, seed=1)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0"], heartbeat_period_s=None)
    bus = net.session()
    transport = assign_problem(bus, "d", problem, ["a0"])
    dead = FaultyBus(bus, FaultSettings(drop_request=1.0))
    transport.bus = dead
    transport.policy = RetryPolicy(timeout_s=0.1, retries=2, backoff_s=0.01)
    try:
        t0 = time.monotonic()
        with pytest.raises(AgentError) as info:
            transport.call("piece", {"s0": (np.zeros(transport.rows["s0"].size),)})
        assert info.value.kind == "timeout" and "3 attempt" in info.value.detail
        assert time.monotonic() - t0 < 2.0
        result = solve_parametric(transport, problem.n)
        assert result.status == "error" and "timeout" in result.message
    finally:
        dead.close()
        server.close()
        net.close()


def test_agent_errors_travel_back():
    problem = random_problem(3, 5, 3, seed=4, kind="infeasible_local")
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0", "a1"], heartbeat_period_s=None)
    bus = net.session()
    try:
        transport = assign_problem(bus, "d", problem, ["a0", "a1"])
        res = solve_parametric(transport, problem.n)
        assert res.status == ref.status == "infeasible"
        # A request for a problem the agent does not hold is refused, not answered wrongly.
        req = SolveRequest(request_id="x1", problem_id="other", subproblem="s0",
                           method="piece", lam=np.zeros(transport.rows["s0"].size))
        reply = decode_message(bus.request(keys.agent_solve("d", "a0"), encode_message(req),
                                           5.0))
        assert isinstance(reply, ErrorReply) and reply.kind == "not_assigned"
        garbage = decode_message(bus.request(keys.agent_solve("d", "a0"), b"\x93junk", 5.0))
        assert isinstance(garbage, ErrorReply) and garbage.kind == "protocol"
    finally:
        server.close()
        net.close()


def test_update_keeps_ids_consistent():
    problem = random_problem(2, 5, 3, seed=8)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0", "a1"], heartbeat_period_s=None)
    bus = net.session()
    try:
        transport = assign_problem(bus, "d", problem, ["a0", "a1"])
        old = transport.problem_id
        from protocol.messages import VectorUpdate

        new, stragglers = update_problem(
            transport, [VectorUpdate(name="s0", f=problem.subproblems[0].f * 2)])
        assert stragglers == {}
        assert new != old and transport.problem_id == new
        assert {s.problem_id for s in server.slots.values()} == {new}
        res = solve_parametric(transport, problem.n)
        assert res.status == "optimal"
    finally:
        server.close()
        net.close()


def test_a_failed_update_leaves_every_agent_as_it_was():
    # An update of s0 and s1 whose second part is bad: s0 was updated in place before s1
    # failed, the request failed, and the agent answered for s0's new vectors under the
    # old problem (and kept doing so when that problem was assigned again).
    from agents.qp.local_agent import LocalAgent
    from protocol.messages import VectorUpdate

    problem = random_problem(2, 5, 3, seed=8)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0"], heartbeat_period_s=None)
    bus = net.session()
    try:
        transport = assign_problem(bus, "d", problem, ["a0"])
        bad = [VectorUpdate(name="s0", f=problem.subproblems[0].f * 2),
               VectorUpdate(name="s1", f=np.ones(problem.subproblems[1].n_vars + 1))]
        _new, stragglers = update_problem(transport, bad)
        assert "a0" in stragglers
        held = server.slots["a0"].held["s0"]
        lam = np.linspace(-1.0, 1.0, transport.rows["s0"].size)
        fresh = LocalAgent(problem.subproblems[0])
        assert held.agent.point(lam).value == pytest.approx(fresh.point(lam).value, rel=1e-12)
    finally:
        server.close()
        net.close()


# ----------------------------------------------------------------- Zenoh, agents as processes


@pytest.fixture(scope="module")
def zenoh_env():
    """Embedded router in this process, a client bus, and agent processes (3 ids in 2 processes)."""
    from paracoord.router import EmbeddedRouter
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

    deployment = unique("bt")
    procs = Processes()
    router = EmbeddedRouter()
    bus = None
    try:
        common = ["--deployment", deployment, "--connect", router.endpoint, "--heartbeat", "0"]
        procs.start(cli("agent", "--ids", "a00,a02", *common))
        procs.start(cli("agent", "--id", "a01", *common))
        bus = ZenohBus(ZenohOptions(mode="client", connect=[router.endpoint]))
        ids = discover_agents(bus, deployment, 3, timeout_s=30)
        assert ids == ["a00", "a01", "a02"]
        yield bus, deployment, router, procs
    finally:
        if bus is not None:
            bus.close()
        procs.stop_all()
        router.close()
        assert wait_gone(deployment) == []


@pytest.mark.parametrize(("subs", "size", "coupling", "seed"), PROBLEMS)
def test_zenoh_processes_equal_inprocess(zenoh_env, subs, size, coupling, seed):
    problem = random_problem(subs, size, coupling, seed)
    ref_rec, ref = _reference(problem)
    rec, res, transport = _over_zenoh(zenoh_env, problem)
    assert_same_solution(res, ref)
    assert_same_calls(rec, ref_rec)
    assert set(transport.placement.values()) == {"a00", "a01", "a02"}


def test_continued_rays_travel_over_the_bus(zenoh_env):
    # Rays traced one kink at first and continued on request: the same requests and the
    # same answer over Zenoh as in process.
    problem = random_problem(3, 12, 6, 21, kind="weakly_active")
    settings = ParametricSettings(extend_rays=True, first_trace_changes=1)
    ref_rec, ref = _reference(problem, settings)
    rec, res, _transport = _over_zenoh(zenoh_env, problem, settings)
    assert ref.info["extension_rounds"] > 0
    assert_same_solution(res, ref)
    assert_same_calls(rec, ref_rec)


def test_the_interior_point_start_travels_over_the_bus(zenoh_env):
    # Its blocks (dense Schur blocks, steps, gaps) over Zenoh: the same requests and the
    # same answer as in process.
    problem = random_problem(3, 12, 6, 22, kind="generic")
    settings = ParametricSettings(cold_start="interior_point")
    ref_rec, ref = _reference(problem, settings)
    rec, res, _transport = _over_zenoh(zenoh_env, problem, settings)
    assert ref.info["interior_converged"] and res.info["interior_converged"]
    assert sum(method == "interior" for method, _ in rec.calls) == ref.info["interior_rounds"]
    assert_same_solution(res, ref)
    assert_same_calls(rec, ref_rec)


def test_agent_from_file_is_kept_not_resent(zenoh_env, tmp_path):
    from protocol.qpformat import save_problem

    bus, deployment, router, procs = zenoh_env
    problem = random_problem(2, 5, 3, seed=30)
    path = tmp_path / "p.json"
    save_problem(problem, path)
    d2 = deployment + "-file"
    procs.start(cli("agent", "--ids", "s0,s1", "--problem", str(path), "--deployment", d2,
                    "--connect", router.endpoint, "--heartbeat", "0"))
    ids = discover_agents(bus, d2, 2, timeout_s=30)
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    transport = assign_problem(bus, d2, problem, list(reversed(ids)))
    assert transport.placement == {"s0": "s0", "s1": "s1"}  # placed where already held
    res = solve_parametric(transport, problem.n)
    assert_same_solution(res, ref)


def _handled(bus, deployment, ids) -> int:
    from protocol.messages import AgentInfo, AgentInfoRequest

    total = 0
    for agent_id in ids:
        data = bus.request(keys.agent_info(deployment, agent_id),
                           encode_message(AgentInfoRequest()), 10.0)
        info = decode_message(data, AgentInfo)
        total += info.solves
    return total


def test_zenoh_lossy_faults_same_answer_no_double_work(zenoh_env):
    bus, deployment, _router, _procs = zenoh_env
    ids = ["a00", "a01", "a02"]
    problem = random_problem(3, 6, 4, seed=61)
    ref_rec, ref = _reference(problem)
    requests = sum(len(args) for _method, args in ref_rec.calls)
    faulty = FaultyBus(bus, FaultSettings(drop_request=0.1, drop_reply=0.1, duplicate=0.2,
                                          seed=5))
    try:
        transport = assign_problem(faulty, deployment, problem, ids,
                                   policy=RetryPolicy(timeout_s=0.5, retries=10, backoff_s=0.0))
        before = _handled(bus, deployment, ids)
        res = solve_parametric(transport, problem.n)
        assert_same_solution(res, ref)
        assert transport.stats.retries > 0
        # Every distinct request was handled exactly once by the agent processes.
        assert _handled(bus, deployment, ids) - before == requests
    finally:
        faulty.close()


def test_server_of_ready_local_agents():
    """AgentServer(agents=[LocalAgent, ...]): each agent on its own id, no assignment needed."""
    from agents.qp.local_agent import LocalAgent
    from coordinator.bus_transport import BusTransport

    problem = random_problem(3, 5, 3, seed=70)
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", agents=[LocalAgent(s) for s in problem.subproblems],
                         problem_id="p1", heartbeat_period_s=None)
    bus = net.session()
    try:
        names = [s.name for s in problem.subproblems]
        assert discover_agents(bus, "d", 3, timeout_s=2) == names
        transport = BusTransport(bus, "d", {n: n for n in names},
                                 {s.name: s.touched_rows() for s in problem.subproblems}, "p1")
        assert_same_solution(solve_parametric(transport, problem.n), ref)
    finally:
        server.close()
        net.close()


@pytest.mark.parametrize("kind", ["infeasible_coupling", "psd"])
def test_certificates_and_proximal_rounds_travel_over_the_bus(kind):
    # Support values (Farkas certificate) and recentring are agent methods too.
    problem = random_problem(3, 6, 4, 0, kind=kind)
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    net = InProcessBus()
    server = AgentServer(net.session(), "d", ids=["a0", "a1"], heartbeat_period_s=None)
    bus = net.session()
    try:
        transport = assign_problem(bus, "d", problem, discover_agents(bus, "d", 2, timeout_s=5))
        res = solve_parametric(transport, problem.n)
        assert res.status == ref.status
        assert res.iterations == ref.iterations
        if ref.status == "optimal":
            assert_same_solution(res, ref)
        else:
            assert res.status == "infeasible"
            np.testing.assert_allclose(
                res.info["farkas_direction"], ref.info["farkas_direction"], atol=1e-12
            )
    finally:
        server.close()
        net.close()
