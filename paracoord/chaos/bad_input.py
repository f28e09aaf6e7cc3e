"""Bad input: malformed, mistyped, oversized and forged messages, and bad problems.

Every message case is sent, raw, to a live agent and to the live coordinator of
a local deployment; each must be refused with an error naming the field,
counted in the process's status, and the process must go on serving (a valid
request right after it is answered). Forged replies come from a rogue agent
that answers with pieces for the wrong request, subproblem or multipliers, of
the wrong size, or holding NaN: the coordinator must refuse them, count them
against that agent, move its subproblem to a spare and still return the exact
optimum. Bad problems must come back with a clear status.
"""

from __future__ import annotations

import itertools
import json
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from agents.qp.server import AgentServer
from paracoord.chaos.context import Case, CaseContext, case_record
from paracoord.chaos.deployment import DeploymentSpec, LocalDeployment
from paracoord.chaos.verdict import reference_solution
from plants.random_qp import random_problem
from protocol import keys
from protocol.codec import encode_array, frame, packb
from protocol.messages import (
    PROTOCOL_VERSION,
    AgentInfo,
    AgentInfoRequest,
    CoordinatorStatus,
    ErrorReply,
    Message,
    PieceReply,
    SolveRequest,
    StatusRequest,
    TraceReply,
    decode_message,
    encode_message,
)
from protocol.problem import CoupledProblem

__all__ = ["BAD_INPUT_CASES"]

INTRUDER = "chaos-intruder"
LIMIT_MB = 4


def _doc(message: Message) -> dict[str, Any]:
    return message.model_dump(mode="python")


def _framed(doc: Any) -> bytes:
    return frame(packb(doc))


class _Target:
    """A live agent id or the coordinator, with the status counter of what it refused."""

    def __init__(self, dep: LocalDeployment, bus: Any, agent_id: str | None) -> None:
        self.dep, self.bus, self.agent_id = dep, bus, agent_id
        d = dep.deployment
        self.key = keys.agent_solve(d, agent_id) if agent_id else keys.coordinator_solve(d)
        if agent_id:
            info = decode_message(bus.request(keys.agent_info(d, agent_id),
                                              encode_message(AgentInfoRequest()), 10.0),
                                  AgentInfo)
            assert isinstance(info, AgentInfo)
            self.problem_id = info.problem_id or ""
            summary = info.subproblems[0]
            self.subproblem, self.t = summary.name, int(np.size(summary.rows))

    def valid(self, rid: str) -> bytes:
        """A request the target must answer normally."""
        if self.agent_id:
            return encode_message(SolveRequest(
                request_id=rid, problem_id=self.problem_id, subproblem=self.subproblem,
                method="piece", lam=np.zeros(self.t), sender=INTRUDER))
        return encode_message(StatusRequest(sender=INTRUDER))

    def valid_key(self) -> str:
        return self.key if self.agent_id else keys.coordinator_status(self.dep.deployment)

    def refused(self) -> int:
        """What the target has refused so far, from its own status."""
        if self.agent_id:  # an agent's counts travel in its heartbeats
            return _agent_rejections(self.bus, self.dep.deployment, self.agent_id)
        reply = decode_message(self.bus.request(keys.coordinator_status(self.dep.deployment),
                                                encode_message(StatusRequest()), 10.0),
                               CoordinatorStatus)
        assert isinstance(reply, CoordinatorStatus)
        return int((reply.rejected.get("requests") or {}).get("total", 0))


def _agent_rejections(bus: Any, deployment: str, agent_id: str, wait_s: float = 3.0) -> int:
    """The ``rejected`` count of the agent's next heartbeat."""
    from protocol.samples import decode_sample
    from protocol.status import Heartbeat

    got: list[int] = []

    def on_status(_key: str, payload: bytes) -> None:
        try:
            hb = decode_sample(payload, Heartbeat).value
        except Exception:
            return
        got.append(int(hb.fields.get("rejected") or 0))

    sub = bus.subscribe(keys.agent_status(deployment, agent_id), on_status)
    deadline = time.monotonic() + wait_s
    try:
        while not got and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        sub.close()
    return got[-1] if got else -1


def _message_cases(target: _Target) -> list[tuple[str, str, bytes]]:
    """(case, field expected in the refusal, payload) for one target."""
    good = _doc(SolveRequest(request_id="bad-1", problem_id=getattr(target, "problem_id", "p"),
                             subproblem=getattr(target, "subproblem", "s0"), method="piece",
                             lam=np.zeros(getattr(target, "t", 3)), sender=INTRUDER))
    if not target.agent_id:
        good["type"] = "solve_problem"
        good = {"v": PROTOCOL_VERSION, "type": "solve_problem", "request_id": "bad-1",
                "sender": INTRUDER, "problem": {"subproblems": [], "n": encode_array(
                    np.zeros(1))}}
    t = getattr(target, "t", 3)
    ids = itertools.count(2)

    def fresh(doc: dict[str, Any], **change: Any) -> bytes:
        """``doc`` changed, under a request id of its own (a repeated id is answered from
        the agent's cache, not handled again)."""
        return _framed({**doc, "request_id": f"bad-{next(ids)}", **change})

    cases: list[tuple[str, str, bytes]] = [
        ("malformed_msgpack", "frame", b"\x93\x01\x02 not a paracoord message"),
        ("malformed_msgpack_in_frame", "msgpack", frame(b"\xc1\xc1\xc1")),
        ("wrong_schema", "request_id" if target.agent_id else "problem",
         _framed({k: v for k, v in good.items() if k != "request_id"}) if target.agent_id
         else _framed({**good, "problem": {"n": good["problem"]["n"]}})),
        ("wrong_protocol_version", "v", fresh(good, v=PROTOCOL_VERSION - 1)),
        ("oversized_payload", "limit", b"\x00" * ((LIMIT_MB + 1) * 1024 * 1024)),
    ]
    if target.agent_id:
        complex_lam = {"dtype": "<c16", "shape": [t], "data": b"\x00" * (16 * t)}
        short = {"dtype": "<f8", "shape": [t + 2], "data": b"\x00" * (8 * t)}
        nan = encode_array(np.full(t, np.nan))
        cases += [
            ("wrong_dtype", "lam", fresh(good, lam=complex_lam)),
            ("wrong_shape", "lam", fresh(good, lam=short)),
            ("wrong_length_for_subproblem", "shape",
             fresh(good, lam=encode_array(np.zeros(t + 1)))),
            ("nan_multipliers", "lam", fresh(good, lam=nan)),
            ("inf_multipliers", "finite", fresh(good, lam=encode_array(np.full(t, np.inf)))),
        ]
    return cases


def _probe(ctx: CaseContext, dep: LocalDeployment, target: _Target, tag: str
           ) -> list[dict[str, Any]]:
    records = []
    for case, field, payload in _message_cases(target):
        name = f"{case}_to_{tag}"
        before = target.refused()
        t0 = time.monotonic()
        try:
            reply = decode_message(target.bus.request(target.key, payload, 10.0))
        except Exception as exc:  # no reply at all is a failure of the case
            records.append(case_record(name, "bad_input", "fail",
                                       detail=f"no error reply: {type(exc).__name__}: {exc}"))
            continue
        detection = time.monotonic() - t0
        ok_reply = isinstance(reply, ErrorReply) and field.lower() in reply.detail.lower()
        served = target.bus.request(target.valid_key(), target.valid(f"ok-{name}"), 10.0)
        answer = decode_message(served)
        still = not isinstance(answer, ErrorReply)
        after = target.refused()
        counted = after >= before + 1
        ok = ok_reply and still and counted
        detail = (f"refused: {reply.kind}: {reply.detail[:120]}"
                  if isinstance(reply, ErrorReply) else f"answered {reply.type}")
        records.append(case_record(
            name, "bad_input", "pass" if ok else "fail", detection, None,
            f"{detail}; counted in status ({before} -> {after}); next valid request "
            f"{'answered' if still else 'REFUSED'}"))
        ctx.say(f"  {name}: {'pass' if ok else 'fail'}")
    return records


def bad_messages(ctx: CaseContext) -> list[dict[str, Any]]:
    """Malformed and mistyped requests to a live agent and to the live coordinator."""
    # a small message limit, to test it cheaply
    spec = DeploymentSpec(agents=("a0", "a1"), extra_args=("--max-message-mb", str(LIMIT_MB)))
    problem = random_problem(2, 10, 4, seed=31)
    reference = reference_solution(problem)
    with LocalDeployment(spec, ctx.workdir / "bad_messages") as dep:
        dep.start()
        client = dep.client()
        first = ctx.tally.judge(problem, reference, lambda: client.solve(problem),
                                60.0)[0]
        bus = client.bus
        records = _probe(ctx, dep, _Target(dep, bus, "a0"), "agent")
        records += _probe(ctx, dep, _Target(dep, bus, None), "coordinator")
        last = ctx.tally.judge(problem, reference, lambda: client.solve(problem), 60.0)[0]
    records.append(case_record(
        "service_after_bad_messages", "bad_input",
        "pass" if first == last == "exact" else "fail", None, None,
        f"a solve before the bad messages {first}, after them {last}"))
    return records


# ----------------------------------------------------------------- forged replies


def _tamper(mode: str, reply: Message) -> Message:
    """The rogue agent's answer: ``reply`` changed as ``mode`` says."""
    if mode == "wrong_request":
        return reply.model_copy(update={"request_id": f"forged-{reply.request_id}"})
    if isinstance(reply, PieceReply):
        piece = reply.piece
        change = {
            "wrong_subproblem": {"agent": "s0"},
            "wrong_multipliers": {"lam": piece.lam + 1.0},
            "wrong_size": {"gradient": np.zeros(piece.gradient.size + 1)},
            "nan_in_piece": {"Q": np.full_like(piece.Q, np.nan)},
        }[mode]
        return reply.model_copy(update={"piece": piece.model_copy(update=change)})
    if isinstance(reply, TraceReply):
        trace = reply.trace
        change = {
            "wrong_subproblem": {"agent": "s0"},
            "wrong_multipliers": {"t": trace.t + 0.5},
            "wrong_size": {"coupling": np.zeros((trace.coupling.shape[0],
                                                 trace.coupling.shape[1] + 1))},
            "nan_in_piece": {"value": np.full_like(trace.value, np.nan)},
        }[mode]
        return reply.model_copy(update={"trace": trace.model_copy(update=change)})
    return reply


class RogueAgentServer(AgentServer):
    """An agent that holds its subproblems properly but answers solves with forged pieces."""

    mode = "wrong_request"

    def _solve(self, slot, msg):  # type: ignore[no-untyped-def]
        return _tamper(self.mode, super()._solve(slot, msg))


FORGERIES = {
    "wrong_request": "request_id",
    "wrong_subproblem": "agent",
    "wrong_multipliers": "lam",
    "wrong_size": "gradient",
    "nan_in_piece": "NaN",
}


def forged_replies(ctx: CaseContext) -> list[dict[str, Any]]:
    """A rogue agent (a2) answers with forged pieces; a3 is a spare."""
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

    spec = DeploymentSpec(agents=("a0", "a1", "a3"))
    records = []
    with LocalDeployment(spec, ctx.workdir / "forged") as dep:
        dep.start()
        rogue_bus = ZenohBus(ZenohOptions(mode="client", connect=[dep.endpoint]))
        rogue = RogueAgentServer(rogue_bus, dep.deployment, ids=["a2"], heartbeat_period_s=0.25)
        try:
            dep.wait_ready(4, 30.0)
            client = dep.client()
            for k, (mode, field) in enumerate(FORGERIES.items()):
                RogueAgentServer.mode = mode
                problem = random_problem(3, 12, 5, seed=40 + k)
                reference = reference_solution(problem)
                before = ((client.status().rejected.get("replies") or {})
                          .get("by_sender", {}).get("a2", 0))
                # The coordinator takes the first three live agents it sees: a2 is one of
                # them unless its liveliness token was not seen in that moment, and then
                # the rogue was never asked; the solve is run again (at most twice more).
                for _attempt in range(3):
                    verdict, result, detail, elapsed = ctx.tally.judge(
                        problem, reference, lambda p=problem: client.solve(p, agents=3), 90.0)
                    status = client.status()
                    replies = status.rejected.get("replies") or {}
                    by_sender = replies.get("by_sender", {})
                    last = (replies.get("last") or {})
                    rec = next((r for r in (result.info.get("recoveries", []) if result
                                            else []) if r.get("failed_agent") == "a2"), None)
                    if rec is not None or by_sender.get("a2", 0) > before:
                        break
                named = by_sender.get("a2", 0) > 0 and field.lower() in \
                    (last.get("field", "") + last.get("detail", "")).lower()
                ok = verdict == "exact" and named and rec is not None and \
                    rec.get("kind") == "bad_reply"
                records.append(case_record(
                    f"forged_piece_{mode}", "bad_input", "pass" if ok else "fail", None,
                    elapsed,
                    f"rogue a2 answered with {mode.replace('_', ' ')}: refused "
                    f"{by_sender.get('a2', 0)} replies from a2 so far (last: field "
                    f"{last.get('field')!r}: {str(last.get('detail'))[:80]}); its subproblem "
                    f"moved to {rec.get('moved') if rec else None}; solve {verdict}"
                    + (f": {detail}" if not ok else "")))
                ctx.say(f"  forged_piece_{mode}: {records[-1]['outcome']}")
        finally:
            rogue.close()
            rogue_bus.close()
    return records


# ----------------------------------------------------------------- bad problems


def _indefinite(problem: CoupledProblem) -> CoupledProblem:
    s = problem.subproblems[0]
    H = np.asarray(s.H.todense() if hasattr(s.H, "todense") else s.H, dtype=float).copy()
    H[0, 0] = -abs(H[0, 0]) - 1.0
    return CoupledProblem([replace(s, H=H), *problem.subproblems[1:]], problem.n,
                          dict(problem.meta))


def _unbounded(problem: CoupledProblem) -> CoupledProblem:
    s = problem.subproblems[0]
    n = s.n_vars
    free = replace(s, H=np.zeros((n, n)), lb=np.full(n, -np.inf), ub=np.full(n, np.inf),
                   A=np.zeros((0, n)), b=np.zeros(0), Aeq=np.zeros((0, n)), beq=np.zeros(0),
                   f=np.ones(n))
    return CoupledProblem([free, *problem.subproblems[1:]], problem.n, dict(problem.meta))


def bad_problems(ctx: CaseContext) -> list[dict[str, Any]]:
    """Indefinite H, infeasible local QP, infeasible coupling, unbounded cost."""
    spec = DeploymentSpec(agents=("a0", "a1", "a2"))
    base = random_problem(3, 8, 4, seed=51)
    cases: list[tuple[str, CoupledProblem, str, str]] = [
        ("indefinite_hessian", _indefinite(base), "invalid_problem", "positive semidefinite"),
        ("infeasible_local_qp", random_problem(3, 8, 4, seed=52, kind="infeasible_local"),
         "infeasible", "infeasible"),
        ("infeasible_coupling_unbounded_dual",
         random_problem(3, 8, 4, seed=53, kind="infeasible_coupling"), "infeasible",
         "infeasible"),
        ("unbounded_cost", _unbounded(base), "unbounded", "no lower bound"),
    ]
    records = []
    with LocalDeployment(spec, ctx.workdir / "bad_problems") as dep:
        dep.start()
        client = dep.client()
        for name, problem, status, words in cases:
            solve: Callable[[], Any] = lambda p=problem: client.solve(p)  # noqa: E731
            verdict, result, detail, elapsed = ctx.tally.judge(None, None, solve, 120.0,
                                                               expect=status)
            got = detail.lower()
            ok = verdict == "failed_clear" and words in got and (
                status in got if result is None else result.status == status)
            records.append(case_record(name, "bad_input", "pass" if ok else "fail", None,
                                       elapsed, f"{verdict}: {detail[:200]}"))
            ctx.say(f"  {name}: {records[-1]['outcome']}")
        good = random_problem(3, 8, 4, seed=54)
        after = ctx.tally.judge(good, reference_solution(good), lambda: client.solve(good),
                                60.0)[0]
    records.append(case_record("service_after_bad_problems", "bad_input",
                               "pass" if after == "exact" else "fail", None, None,
                               f"a valid problem right after them: {after}"))
    return records


# ----------------------------------------------------------------- live fuzzing


def live_fuzz(ctx: CaseContext, count: int = 1500) -> dict[str, Any]:
    """Mutated valid messages (bit flips, truncation, splices) against live processes."""
    from paracoord.chaos.fuzz import mutations

    spec = DeploymentSpec(agents=("a0", "a1"))
    problem = random_problem(2, 10, 4, seed=61)
    reference = reference_solution(problem)
    with LocalDeployment(spec, ctx.workdir / "fuzz") as dep:
        dep.start()
        client = dep.client()
        first = ctx.tally.judge(problem, reference, lambda: client.solve(problem), 60.0)[0]
        bus = client.bus
        target = _Target(dep, bus, "a0")
        seeds = [target.valid(f"fz-{i}") for i in range(4)]
        t0 = time.monotonic()
        kinds: dict[str, int] = {}
        crashes = 0
        for i, payload in enumerate(mutations(seeds, count, seed=5)):
            key = target.key if i % 2 == 0 else keys.coordinator_solve(dep.deployment)
            try:
                reply = decode_message(bus.request(key, payload, 10.0))
                kinds[reply.type] = kinds.get(reply.type, 0) + 1
            except Exception as exc:
                kinds[type(exc).__name__] = kinds.get(type(exc).__name__, 0) + 1
        for role in ("coordinator", "a0"):
            crashes += dep.roles[role].popen.poll() is not None
        last = ctx.tally.judge(problem, reference, lambda: client.solve(problem), 60.0)[0]
        elapsed = time.monotonic() - t0
    ok = crashes == 0 and first == last == "exact" and set(kinds) <= {"error", "piece"}
    return case_record(
        "live_fuzz", "bad_input", "pass" if ok else "fail", None, None,
        f"{count} mutated messages to a live agent and the coordinator in {elapsed:.1f} s: "
        f"replies by type {json.dumps(kinds)}; processes crashed: {crashes}; solve before "
        f"{first}, after {last}")


BAD_INPUT_CASES = [
    Case("bad_messages", "bad_input", bad_messages),
    Case("forged_replies", "bad_input", forged_replies),
    Case("bad_problems", "bad_input", bad_problems),
    Case("live_fuzz", "bad_input", live_fuzz),
]
