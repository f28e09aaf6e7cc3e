"""Protocol fuzzing: 10,000 generated and mutated messages through the real decoder and every
handler (agent info, assign, update and solve; coordinator solve, update and status;
sample decoding), over the in-process bus.

Zero crashes: every request gets a reply that decodes as a message (never a
remote error, never a dead server). Zero wrong answers: a mutated request that
is still a valid piece or point request is answered with exactly what a fresh
agent computes at the multipliers the request carries, and a mutated problem
the coordinator accepts is solved to the independent optimum or refused clearly.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from agents.qp.local_agent import LocalAgent
from agents.qp.server import AgentServer
from coordinator.bus_transport import RetryPolicy
from coordinator.service import CoordinatorService, ServiceSettings
from coordinator.wire import result_from_msg
from paracoord.chaos.fuzz import mutate
from paracoord.chaos.verdict import check_exact, reference_solution
from plants.random_qp import random_problem
from protocol import keys
from protocol.bus import InProcessBus
from protocol.codec import ProtocolError, frame, packb
from protocol.convert import problem_from_msg, problem_to_msg, subproblem_to_msg
from protocol.messages import (
    AgentInfoRequest,
    AssignRequest,
    ErrorReply,
    Message,
    PieceReply,
    PointReply,
    SolveProblemRequest,
    SolveReply,
    SolveRequest,
    StatusRequest,
    UpdateProblemRequest,
    UpdateRequest,
    VectorUpdate,
    decode_message,
    encode_message,
)
from protocol.samples import Sample, decode_sample, encode_sample
from protocol.status import Heartbeat
from tests.hypothesis_budget import derandomized

pytestmark = pytest.mark.timeout(900)

FUZZ = settings(deadline=None, database=None,
                derandomize=derandomized(),
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])

# The counts add up to 10,000 messages.
AGENT_SOLVE, AGENT_CONTROL, COORDINATOR, SAMPLES = 5000, 2000, 2500, 500


def _doc(message: Message) -> dict:
    return message.model_dump(mode="python")


# Values a structured mutation puts into a field: every msgpack type, odd floats, arrays
# of the wrong dtype or shape, nested containers.
_leaf = st.one_of(
    st.none(), st.booleans(), st.integers(-2**63, 2**64 - 1),
    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12),
    st.binary(max_size=24),
    st.builds(lambda d, n, b: {"dtype": d, "shape": [n], "data": b},
              st.sampled_from(["<f8", "<i8", "|u1", "<c16", "<f4", "|b1", "O"]),
              st.integers(-1, 6), st.binary(max_size=64)),
)
_value = st.recursive(_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=6), inner, max_size=4)),
    max_leaves=8)


@st.composite
def mutated(draw, seeds: list[bytes], docs: list[dict]):
    """A byte-level mutation of a seed, or a seed whose field was replaced, dropped or added."""
    i = draw(st.integers(0, len(seeds) - 1))
    if draw(st.booleans()):
        rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
        return mutate(seeds[i], rng)
    doc = dict(docs[i])
    field = draw(st.sampled_from([*sorted(doc), "extra"]))
    action = draw(st.sampled_from(["replace", "drop"]))
    if action == "drop":
        doc.pop(field, None)
    else:
        doc[field] = draw(_value)
    try:
        return frame(packb(doc))
    except ProtocolError:
        return b"\x00"


def _reply(bus, key: str, payload: bytes) -> Message:
    """The server's reply, which must be a message (a crash would be a remote error)."""
    return decode_message(bus.request(key, payload, 30.0))


# ----------------------------------------------------------------- agents


@pytest.fixture(scope="module")
def agent_side():
    problem = random_problem(2, 6, 3, seed=90)
    sub = problem.subproblems[0]
    net = InProcessBus()
    # s0 answers solves under the problem id "preloaded"; a1 takes assignments and updates
    server = AgentServer(net.session(), "fz", ids=["a1"], agents=[LocalAgent(sub)],
                         heartbeat_period_s=None)
    bus = net.session()
    try:
        yield problem, sub, server, bus
    finally:
        server.close()
        net.close()


def _solve_seeds(sub, rows: int) -> list[SolveRequest]:
    lam = np.linspace(-1.0, 1.0, rows)
    base = {"problem_id": "preloaded", "subproblem": sub.name}
    return [
        SolveRequest(request_id="p", method="piece", lam=lam, **base),
        SolveRequest(request_id="q", method="point", lam=lam, **base),
        SolveRequest(request_id="t", method="trace", direction=np.ones(rows), t_end=1.0,
                     max_changes=5, **base),
        SolveRequest(request_id="r", method="primal", lam=lam, commit=0.5, **base),
        SolveRequest(request_id="s", method="support", lam=np.ones(rows), **base),
        SolveRequest(request_id="y", method="ray", lam=np.ones(sub.n_vars), **base),
        SolveRequest(request_id="c", method="recenter", **base),
    ]


def test_fuzz_agent_solve_handler(agent_side):
    _problem, sub, server, bus = agent_side
    rows = int(sub.touched_rows().size)
    seeds_msg = _solve_seeds(sub, rows)
    seeds = [encode_message(m) for m in seeds_msg]
    docs = [_doc(m) for m in seeds_msg]
    key = keys.agent_solve("fz", sub.name)
    reference = LocalAgent(sub)
    counter = iter(range(10**9))
    stats = {"answers": 0, "checked": 0, "refused": 0}

    @settings(FUZZ, max_examples=AGENT_SOLVE)
    @given(payload=mutated(seeds, docs))
    def run(payload: bytes) -> None:
        try:
            request = decode_message(payload, SolveRequest)
        except ProtocolError:
            request = None
        if isinstance(request, SolveRequest):  # fresh id: an answer is computed, not cached
            request = request.model_copy(update={"request_id": f"fz-{next(counter)}"})
            payload = encode_message(request)
        reply = _reply(bus, key, payload)
        if isinstance(reply, ErrorReply):
            stats["refused"] += 1
            return
        stats["answers"] += 1
        assert isinstance(request, SolveRequest), "a payload that is no request was answered"
        assert reply.request_id == request.request_id
        if isinstance(reply, PieceReply):
            lam = np.asarray(request.lam, dtype=float)
            np.testing.assert_array_equal(reply.piece.lam, lam)
            ref = reference.piece(lam)
            scale = 1.0 + abs(ref.value)
            assert abs(reply.piece.value - ref.value) <= 1e-8 * scale
            np.testing.assert_allclose(reply.piece.gradient, ref.gradient, atol=1e-8 * scale)
            stats["checked"] += 1
        elif isinstance(reply, PointReply) and request.method == "point":
            ref_point = reference.point(np.asarray(request.lam, dtype=float))
            scale = 1.0 + abs(ref_point.value)
            assert abs(reply.point.value - ref_point.value) <= 1e-8 * scale
            stats["checked"] += 1

    run()
    assert stats["answers"] + stats["refused"] == AGENT_SOLVE
    assert stats["checked"] > 50 and stats["refused"] > AGENT_SOLVE // 2, stats
    assert server.rejections.total > 0


@pytest.mark.parametrize("method", ["piece", "point", "primal", "support"])
@pytest.mark.parametrize("bad_lam", [lambda rows: np.float64(1.0), lambda rows: np.ones(rows - 1),
                                     lambda rows: np.full(rows, np.nan)],
                         ids=["scalar", "short", "nan"])
def test_agent_refuses_a_lam_of_the_wrong_shape_as_a_protocol_error(agent_side, method, bad_lam,
                                                                     caplog):
    _problem, sub, _server, bus = agent_side
    rows = int(sub.touched_rows().size)
    lam = bad_lam(rows)
    request = SolveRequest(request_id=f"bad-{method}-{lam.size}-{np.isnan(lam).any()}",
                           method=method, lam=lam, problem_id="preloaded", subproblem=sub.name)
    with caplog.at_level("ERROR"):
        reply = _reply(bus, keys.agent_solve("fz", sub.name), encode_message(request))
    assert isinstance(reply, ErrorReply) and reply.kind == "protocol", reply
    assert ("shape" in reply.detail) != bool(np.isnan(lam).any()), reply.detail
    crashes = [r for r in caplog.records if r.name == "paracoord.agent"]
    assert not crashes  # refused, not a crash logged with its traceback
    good = request.model_copy(update={"request_id": f"good-{method}", "lam": np.ones(rows)})
    assert not isinstance(_reply(bus, keys.agent_solve("fz", sub.name), encode_message(good)),
                          ErrorReply)


def test_fuzz_agent_info_assign_update_handlers(agent_side):
    problem, _sub, _server, bus = agent_side
    other = problem.subproblems[1]
    seeds_msg: list[tuple[str, Message]] = [
        (keys.agent_info("fz", "a1"), AgentInfoRequest()),
        (keys.agent_assign("fz", "a1"), AssignRequest(
            request_id="a", problem_id="P1", coordinator="main",
            subproblems=[subproblem_to_msg(other)])),
        (keys.agent_update("fz", "a1"), UpdateRequest(
            request_id="u", problem_id="P1", new_problem_id="P1",
            updates=[VectorUpdate(name=other.name, f=other.f + 1.0)])),
    ]
    seeds = [encode_message(m) for _, m in seeds_msg]
    docs = [_doc(m) for _, m in seeds_msg]
    counter = iter(range(10**9))

    @settings(FUZZ, max_examples=AGENT_CONTROL)
    @given(which=st.integers(0, 2), payload=st.data())
    def run(which: int, payload) -> None:
        data = payload.draw(mutated([seeds[which]], [docs[which]]))
        try:
            msg = decode_message(data)
            if hasattr(msg, "request_id"):
                data = encode_message(msg.model_copy(update={"request_id":
                                                             f"fz-{next(counter)}"}))
        except ProtocolError:
            pass
        reply = _reply(bus, seeds_msg[which][0], data)
        assert reply.type in ("error", "agent_info", "assign_reply")
        seen[reply.type] = seen.get(reply.type, 0) + 1

    seen: dict[str, int] = {}
    run()
    assert sum(seen.values()) == AGENT_CONTROL and seen.get("error", 0) > AGENT_CONTROL // 3
    # the server still answers a valid request on every key after all of it
    info = _reply(bus, keys.agent_info("fz", "a1"), encode_message(AgentInfoRequest()))
    assert info.type == "agent_info"


# ----------------------------------------------------------------- coordinator


@pytest.fixture(scope="module")
def coordinator_side():
    net = InProcessBus()
    agents = AgentServer(net.session(), "fc", ids=["a0", "a1"], heartbeat_period_s=None)
    service = CoordinatorService(net.session(), "fc", ServiceSettings(
        heartbeat_period_s=None, max_discover_s=0.2,
        policy=RetryPolicy(timeout_s=5.0, retries=0)))
    bus = net.session()
    try:
        yield service, bus
    finally:
        service.close()
        agents.close()
        net.close()


def test_fuzz_coordinator_handlers(coordinator_side):
    service, bus = coordinator_side
    problem = random_problem(2, 4, 2, seed=91)
    solve = SolveProblemRequest(request_id="s", problem=problem_to_msg(problem),
                                discover_timeout_s=0.2)
    update = UpdateProblemRequest(request_id="u", updates=[VectorUpdate(
        name="s0", f=problem.subproblems[0].f + 1.0)])
    seeds_msg: list[tuple[str, Message]] = [
        (keys.coordinator_solve("fc"), solve),
        (keys.coordinator_update("fc"), update),
        (keys.coordinator_status("fc"), StatusRequest()),
    ]
    _reply(bus, keys.coordinator_solve("fc"), encode_message(solve))  # something to update
    seeds = [encode_message(m) for _, m in seeds_msg]
    docs = [_doc(m) for _, m in seeds_msg]
    counter = iter(range(10**9))
    solved = {"optimal": 0, "refused": 0, "all": 0}

    @settings(FUZZ, max_examples=COORDINATOR)
    @given(which=st.integers(0, 2), payload=st.data())
    def run(which: int, payload) -> None:
        data = payload.draw(mutated([seeds[which]], [docs[which]]))
        request = None
        try:
            request = decode_message(data)
            if hasattr(request, "request_id"):
                request = request.model_copy(update={"request_id": f"fz-{next(counter)}"})
                data = encode_message(request)
        except ProtocolError:
            request = None
        reply = _reply(bus, seeds_msg[which][0], data)
        assert reply.type in ("error", "solve_reply", "coordinator_status")
        if isinstance(reply, SolveReply) and isinstance(request, SolveProblemRequest) \
                and reply.result.status == "optimal":
            mutated_problem = problem_from_msg(request.problem)
            result = result_from_msg(reply.result)
            ok, why = check_exact(result, mutated_problem, reference_solution(mutated_problem))
            assert ok, why
            solved["optimal"] += 1
        elif isinstance(reply, ErrorReply):
            solved["refused"] += 1
        solved["all"] += 1

    run()
    assert solved["all"] == COORDINATOR and solved["refused"] > COORDINATOR // 2
    assert service.rejections.total > 0


# ----------------------------------------------------------------- samples


def test_fuzz_sample_decoder():
    hb = Heartbeat(kind="qp_agent", id="a0", pid=1, host="h", uptime_s=1.0,
                   fields={"problem_id": "p", "solves": 3})
    seed = encode_sample(Sample(topic="t", source="a0", seq=3, t=1.0, period_s=0.5, value=hb))
    seeds = [seed]
    docs = [decode_message(seed).model_dump(mode="python")]

    @settings(FUZZ, max_examples=SAMPLES)
    @given(payload=mutated(seeds, docs))
    def run(payload: bytes) -> None:
        count["all"] += 1
        try:
            sample = decode_sample(payload, Heartbeat)
        except ProtocolError:
            return
        assert isinstance(sample.value, Heartbeat)

    count = {"all": 0}
    run()
    assert count["all"] == SAMPLES
