"""Codec, messages, converters and key layout (no bus)."""

from __future__ import annotations

import dataclasses

import msgpack
import numpy as np
import pytest
import scipy.sparse as sp

from agents.qp.local_agent import AgentSettings, LocalAgent
from agents.qp.piece import DualPiece, DualPoint, PrimalReport
from agents.qp.wire import (
    piece_from_msg,
    piece_to_msg,
    point_from_msg,
    point_to_msg,
    primal_from_msg,
    primal_to_msg,
)
from coordinator.parametric import ParametricSettings
from coordinator.result import SolveResult
from coordinator.wire import result_from_msg, result_to_msg
from plants.random_qp import random_problem
from protocol import keys
from protocol.codec import CodecLimits, ProtocolError, decode_array, encode_array, frame, unframe
from protocol.convert import (
    apply_update,
    problem_from_msg,
    problem_to_msg,
    settings_from_dict,
    settings_to_dict,
    subproblem_digest,
    subproblem_from_msg,
    subproblem_to_msg,
)
from protocol.messages import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    ErrorReply,
    PieceMsg,
    PieceReply,
    PointMsg,
    PrimalMsg,
    SolveRequest,
    VectorUpdate,
    decode_message,
    encode_message,
)
from protocol.problem import as_dense

pytestmark = pytest.mark.timeout(60)


@pytest.mark.parametrize("dtype", ["<f8", "<f4", "<i8", "<i4", "|u1", "|b1"])
@pytest.mark.parametrize("shape", [(0,), (5,), (3, 4), (2, 0, 3)])
def test_array_round_trip(dtype, shape):
    rng = np.random.default_rng(0)
    arr = (rng.normal(size=shape) * 10).astype(np.dtype(dtype))
    back = decode_array(encode_array(arr))
    assert back.dtype == arr.dtype and back.shape == arr.shape
    np.testing.assert_array_equal(back, arr)
    assert back.flags.writeable


def test_array_is_bit_exact():
    arr = np.array([np.pi, -0.0, np.inf, -np.inf, 1e-310, np.nextafter(1.0, 2.0)])
    back = decode_array(encode_array(arr))
    assert back.tobytes() == arr.tobytes()
    with pytest.raises(ProtocolError, match="NaN"):
        decode_array(encode_array(np.array([1.0, np.nan])), field="lam")


def test_big_endian_is_normalised():
    arr = np.arange(4, dtype=">f8")
    enc = encode_array(arr)
    assert enc["dtype"] == "<f8"
    np.testing.assert_array_equal(decode_array(enc), arr)


@pytest.mark.parametrize("bad", [np.array(["a"]), np.array([1 + 2j]), np.array([None])])
def test_disallowed_dtypes_are_refused_on_encode(bad):
    with pytest.raises(ProtocolError, match="dtype"):
        encode_array(bad)


@pytest.mark.parametrize(
    ("mutate", "match"),
    [
        (lambda d: d.update(dtype="|O"), "not allowed"),
        (lambda d: d.update(dtype=">f8"), "not allowed"),
        (lambda d: d.update(shape=[4]), "has 24 bytes"),
        (lambda d: d.update(shape=[-3]), "non-negative"),
        (lambda d: d.update(shape=[1, 1, 1, 1, 3]), "at most 4"),
        (lambda d: d.update(shape="3"), "shape"),
        (lambda d: d.update(data="abc"), "bytes"),
        (lambda d: d.update(extra=1), "keys"),
        (lambda d: d.pop("shape"), "keys"),
    ],
)
def test_array_decode_checks(mutate, match):
    enc = encode_array(np.arange(3.0))
    mutate(enc)
    with pytest.raises(ProtocolError, match=match):
        decode_array(enc)


def test_array_size_limit():
    enc = encode_array(np.zeros(1000))
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_array(enc, CodecLimits(max_array_bytes=7999))
    decode_array(enc, CodecLimits(max_array_bytes=8000))


def test_message_round_trip_and_version():
    req = SolveRequest(request_id="r1", problem_id="p", subproblem="s0", method="piece",
                       lam=np.array([1.0, 2.0]))
    data = encode_message(req)
    back = decode_message(data, SolveRequest)
    assert isinstance(back, SolveRequest) and back.v == PROTOCOL_VERSION
    np.testing.assert_array_equal(back.lam, [1.0, 2.0])

    doc = msgpack.unpackb(unframe(data))
    doc["v"] = PROTOCOL_VERSION + 1
    with pytest.raises(ProtocolError, match="protocol version"):
        decode_message(frame(msgpack.packb(doc)))
    del doc["v"]
    with pytest.raises(ProtocolError, match="protocol version"):
        decode_message(frame(msgpack.packb(doc)))


def test_message_type_checks():
    data = encode_message(SolveRequest(request_id="r", problem_id="p", subproblem="s",
                                       method="recenter"))
    with pytest.raises(ProtocolError, match="expected a message of type piece"):
        decode_message(data, PieceReply)
    err = encode_message(ErrorReply(kind="solver", detail="boom"))
    assert isinstance(decode_message(err, PieceReply), ErrorReply)  # errors always pass
    with pytest.raises(ProtocolError, match="unknown message type"):
        decode_message(frame(msgpack.packb({"v": PROTOCOL_VERSION, "type": "nope"})))
    with pytest.raises(ProtocolError, match="must be a map"):
        decode_message(frame(msgpack.packb([1, 2])))
    with pytest.raises(ProtocolError, match="malformed msgpack"):
        decode_message(frame(b"\xc1\xff\x00"))
    with pytest.raises(ProtocolError, match="bad frame header"):
        decode_message(b"\xc1\xff\x00")
    corrupted = bytearray(data)
    corrupted[-1] ^= 0x01
    with pytest.raises(ProtocolError, match="checksum mismatch"):
        decode_message(bytes(corrupted))
    with pytest.raises(ProtocolError, match="exceeds the limit"):
        decode_message(data, limits=CodecLimits(max_message_bytes=10))


def test_invalid_field_names_the_field():
    doc = msgpack.unpackb(unframe(encode_message(SolveRequest(
        request_id="r", problem_id="p", subproblem="s", method="piece", lam=np.zeros(3)))))
    doc["lam"]["shape"] = [4]
    with pytest.raises(ProtocolError) as info:
        decode_message(frame(msgpack.packb(doc)))
    assert info.value.field == "lam" and "needs 32" in str(info.value)
    doc["lam"]["shape"] = [3]
    doc["method"] = "explode"
    with pytest.raises(ProtocolError) as info:
        decode_message(frame(msgpack.packb(doc)))
    assert info.value.field == "method"
    doc["method"] = "piece"
    doc["surprise"] = 1
    with pytest.raises(ProtocolError, match=r"surprise|extra"):
        decode_message(frame(msgpack.packb(doc)))


def test_every_message_type_is_registered():
    assert {"solve", "piece", "point", "primal", "recenter", "error", "assign", "update",
            "agent_info", "sample", "progress", "solve_problem", "update_problem",
            "solve_reply", "coordinator_status"} <= set(MESSAGE_TYPES)


@pytest.fixture(scope="module")
def agent_outputs():
    problem = random_problem(2, 6, 3, seed=5)
    agent = LocalAgent(problem.subproblems[0])
    lam = np.linspace(-0.5, 0.5, agent.rows.size)
    return problem, agent.piece(lam), agent.point(lam), agent.primal(lam)


def test_converters_cover_every_dataclass_field():
    assert {f.name for f in dataclasses.fields(DualPiece)} == set(PieceMsg.model_fields)
    assert {f.name for f in dataclasses.fields(DualPoint)} == set(PointMsg.model_fields)
    assert {f.name for f in dataclasses.fields(PrimalReport)} == set(PrimalMsg.model_fields)


def _same_dataclass(a, b):
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            assert x.dtype == np.asarray(y).dtype and x.tobytes() == np.asarray(y).tobytes()
        else:
            assert x == y, f.name


def test_piece_point_primal_round_trip_exactly(agent_outputs):
    _problem, piece, point, primal = agent_outputs
    msg = decode_message(encode_message(PieceReply(request_id="x", piece=piece_to_msg(piece))))
    _same_dataclass(piece, piece_from_msg(msg.piece))
    _same_dataclass(point, point_from_msg(PointMsg.model_validate(point_to_msg(point)
                                                                  .model_dump())))
    _same_dataclass(primal, primal_from_msg(PrimalMsg.model_validate(primal_to_msg(primal)
                                                                     .model_dump())))


@pytest.mark.parametrize("sparse", [False, True])
def test_subproblem_round_trip(sparse):
    problem = random_problem(3, 5, 4, seed=1, kind="equality")
    if sparse:
        problem = dataclasses.replace(problem, subproblems=[
            dataclasses.replace(s, H=sp.coo_matrix(as_dense(s.H)), M=sp.csc_matrix(as_dense(s.M)),
                                A=sp.csr_matrix(as_dense(s.A)))
            for s in problem.subproblems])
    msg = problem_to_msg(problem)
    back = problem_from_msg(msg.model_validate(msg.model_dump()))
    np.testing.assert_array_equal(back.n, problem.n)
    for a, b in zip(problem.subproblems, back.subproblems, strict=True):
        assert a.name == b.name
        for name in ("H", "A", "Aeq", "M"):
            assert sp.issparse(getattr(b, name)) == sp.issparse(getattr(a, name))
            np.testing.assert_array_equal(as_dense(getattr(a, name)), as_dense(getattr(b, name)))
        for name in ("f", "b", "beq", "lb", "ub"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        np.testing.assert_array_equal(a.touched_rows(), b.touched_rows())
        assert subproblem_digest(a) == subproblem_digest(b)


def test_subproblem_shape_checks():
    sub = random_problem(1, 4, 2, seed=0).subproblems[0]
    msg = subproblem_to_msg(sub)
    bad = msg.model_copy(update={"lb": np.zeros(3)})
    with pytest.raises(ProtocolError, match="lb has shape"):
        subproblem_from_msg(bad)
    csr = sp.csr_matrix(np.eye(4))
    m = subproblem_to_msg(dataclasses.replace(sub, H=csr)).H
    with pytest.raises(ProtocolError, match="column index"):
        from protocol.convert import matrix_from_msg

        matrix_from_msg(m.model_copy(update={"indices": np.array([0, 1, 2, 9])}))


def test_digest_changes_with_content():
    sub = random_problem(1, 4, 2, seed=0).subproblems[0]
    changed = dataclasses.replace(sub, f=sub.f + 1e-12)
    assert subproblem_digest(sub) != subproblem_digest(changed)


def test_apply_update():
    sub = random_problem(1, 4, 2, seed=0).subproblems[0]
    new = apply_update(sub, VectorUpdate(name=sub.name, f=np.ones(4), ub=np.full(4, 9.0)))
    np.testing.assert_array_equal(new.f, np.ones(4))
    np.testing.assert_array_equal(new.ub, np.full(4, 9.0))
    np.testing.assert_array_equal(new.lb, sub.lb)
    with pytest.raises(ProtocolError, match="f has shape"):
        apply_update(sub, VectorUpdate(name=sub.name, f=np.ones(5)))


def test_result_and_settings_round_trip():
    res = SolveResult(method="parametric", status="optimal", objective=1.5,
                      x=[np.arange(3.0)], lam=np.ones(2), iterations=4,
                      info={"trace": [{"iteration": np.int64(1), "dual": np.float64(2.0)}],
                            "arr": np.arange(2)})
    back = result_from_msg(result_to_msg(res).model_validate(result_to_msg(res).model_dump()))
    assert back.status == "optimal" and back.iterations == 4
    assert back.info["trace"] == [{"iteration": 1, "dual": 2.0}] and back.info["arr"] == [0, 1]
    s = ParametricSettings(max_iterations=7)
    assert settings_from_dict(ParametricSettings, settings_to_dict(s)) == s
    assert settings_from_dict(AgentSettings, {}) == AgentSettings()
    with pytest.raises(ProtocolError, match="unknown ParametricSettings"):
        settings_from_dict(ParametricSettings, {"max_iter": 3})
    # A lazy ray whose chunks trace no kink would never move: refused in one line.
    with pytest.raises(ProtocolError, match="first_trace_changes must be >= 1"):
        settings_from_dict(ParametricSettings, {"first_trace_changes": 0})
    with pytest.raises(ProtocolError, match="stall_restart must be >= 0"):
        settings_from_dict(ParametricSettings, {"stall_restart": -1})


def test_key_layout():
    assert keys.agent_solve("d1", "a0") == "paracoord/d1/agent/a0/solve"
    assert keys.alive_agent("d1", "a0") == "paracoord/d1/alive/qp_agent/a0"
    assert keys.id_from_alive_key("d1", "paracoord/d1/alive/qp_agent/a0") == "a0"
    assert keys.id_from_alive_key("d1", "paracoord/d2/alive/qp_agent/a0") is None
    # Another kind is never taken for a QP agent, whatever its name.
    planner = keys.alive_key("d1", "planner", "a0")
    assert keys.parse_alive_key("d1", planner) == ("planner", "a0")
    assert keys.id_from_alive_key("d1", planner) is None
    assert not keys.matches(keys.alive_agents_prefix("d1") + "/*", planner)
    with pytest.raises(keys.KeyExprError, match="unknown node kind"):
        keys.alive_key("d1", "robot", "x")
    assert keys.coordinator_solve("d1") == "paracoord/d1/coordinator/main/solve"
    assert keys.coordinator_solve("d1", "plantB") == "paracoord/d1/coordinator/plantB/solve"
    assert keys.agent_status("d1", "a0") == "paracoord/d1/status/qp_agent/a0"
    assert keys.topic("d1", "uav", "*", "state") == "paracoord/d1/topic/uav/*/state"
    for bad in ("a/b", "a*", "", "x y", "$x"):
        with pytest.raises(keys.KeyExprError):
            keys.agent_solve("d", bad)
    assert keys.matches("a/*/c", "a/b/c") and not keys.matches("a/*/c", "a/b/d/c")
    assert keys.matches("a/**", "a") and keys.matches("a/**/c", "a/x/y/c")
    assert not keys.matches("a/b", "a/b/c")
