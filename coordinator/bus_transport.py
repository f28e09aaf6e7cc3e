"""The coordinator's side of the bus: an :class:`AgentTransport` over any :class:`Bus`.

:class:`BusTransport` sends each agent its request (the lambda components it
touches, nothing else), all at once (concurrent requests), waits for the
replies with a per-request timeout, and retries a request that got no reply
with the *same request id* (so a server that did answer, but whose reply was
lost, answers again from its cache instead of solving twice). After the last
retry it raises :class:`AgentError` with ``kind="timeout"``.

:func:`discover_agents`, :func:`assign_problem` and :func:`update_problem`
set up and change what the agents hold.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.qp.errors import AgentError
from agents.qp.local_agent import AgentSettings
from agents.qp.wire import (
    block_from_msg,
    piece_from_msg,
    point_from_msg,
    primal_from_msg,
    trace_from_msg,
)
from coordinator.reply_check import ReplyMismatchError, check_answer
from coordinator.transport import AGENT_METHODS, AgentTransport
from protocol import keys
from protocol.bus.base import (
    WAIT_WATCHER,
    Bus,
    BusTimeoutError,
    Declaration,
    PendingReply,
    RemoteError,
)
from protocol.codec import CodecLimits, ProtocolError
from protocol.convert import (
    settings_to_dict,
    subproblem_digest,
    subproblem_to_msg,
)
from protocol.messages import (
    AgentInfo,
    AgentInfoRequest,
    AssignReply,
    AssignRequest,
    ErrorReply,
    InteriorReply,
    Message,
    PieceReply,
    PointReply,
    PrimalReply,
    RecenterReply,
    SolveRequest,
    TraceReply,
    UpdateRequest,
    ValueReply,
    VectorUpdate,
    decode_message,
    encode_message,
)
from protocol.problem import CoupledProblem
from protocol.qos import CONTROL, SOLVE, QoS
from protocol.rejections import RejectionLog

log = logging.getLogger("paracoord.coordinator")

__all__ = [
    "RECOVERABLE_KINDS",
    "BusTransport",
    "RetryPolicy",
    "ServerLostError",
    "TransportStats",
    "assign_problem",
    "discover_agents",
    "new_request_ids",
    "reassign",
    "request_with_retries",
    "update_problem",
    "usable_agents",
]

_REPLY_TYPES: dict[str, type[Message]] = {
    "piece": PieceReply,
    "trace": TraceReply,
    "point": PointReply,
    "augmented": PointReply,
    "primal": PrimalReply,
    "recenter": RecenterReply,
    "support": ValueReply,
    "ray": ValueReply,
    "interior": InteriorReply,
}


@dataclass(frozen=True)
class RetryPolicy:
    """Per-request timeout and bounded retries.

    Attributes
    ----------
    timeout_s : float
        Deadline of one attempt.
    retries : int
        Extra attempts after the first (same request id).
    backoff_s : float
        Pause before the first retry; doubled for each further one (capped at 1 s).
    """

    timeout_s: float = 30.0
    retries: int = 3
    backoff_s: float = 0.05

    def pause(self, attempt: int) -> float:
        return min(1.0, self.backoff_s * (2 ** max(0, attempt - 1)))


@dataclass
class TransportStats:
    """Counters of a transport (for benchmarks and status)."""

    requests: int = 0
    attempts: int = 0
    retries: int = 0
    timeouts: int = 0
    bytes_out: int = 0
    bytes_in: int = 0
    latencies_s: list[float] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        lat = np.asarray(self.latencies_s) if self.latencies_s else np.zeros(0)
        return {
            "requests": self.requests, "attempts": self.attempts, "retries": self.retries,
            "timeouts": self.timeouts, "bytes_out": self.bytes_out, "bytes_in": self.bytes_in,
            "latency_p50_ms": float(np.percentile(lat, 50) * 1e3) if lat.size else None,
        }


def new_request_ids(prefix: str | None = None):
    """An endless iterator of unique request ids ``<random prefix>-<counter>``."""
    prefix = prefix or uuid.uuid4().hex[:12]
    return (f"{prefix}-{i}" for i in itertools.count())


class _Call:
    """One request with its retries.

    ``lost()`` (optional) names why the server is known to be gone (its
    liveliness token vanished); the wait then ends at once instead of at the
    deadline.
    """

    def __init__(self, bus: Bus, key: str, payload: bytes, policy: RetryPolicy,
                 qos: QoS = CONTROL, lost: Callable[[], str | None] | None = None) -> None:
        self.bus = bus
        self.key = key
        self.payload = payload
        self.policy = policy
        self.qos = qos
        self.lost = lost
        self.attempts = 0
        self.start = time.perf_counter()
        self.pending: PendingReply = self._send()

    def _send(self) -> PendingReply:
        self.attempts += 1
        return self.bus.request_async(self.key, self.payload, self.policy.timeout_s, self.qos)

    def can_retry(self) -> bool:
        return self.attempts <= self.policy.retries

    def resend(self) -> None:
        """Send the same payload (same request id) again, after the policy's pause."""
        time.sleep(self.policy.pause(self.attempts))
        self.pending = self._send()

    def _why_lost(self) -> str | None:
        return self.lost() if self.lost is not None else None

    def result(self) -> bytes:
        while True:
            try:
                if self.lost is None:
                    return self.pending.result()
                # The watcher ends the blocked wait as soon as the server is known gone.
                with WAIT_WATCHER.watching(lambda: self._why_lost() is not None,
                                           self.pending.cancel):
                    return self.pending.result()
            except BusTimeoutError:
                if (why := self._why_lost()) is not None:
                    raise ServerLostError(why) from None
                if not self.can_retry():
                    raise
                self.resend()


def request_with_retries(bus: Bus, key: str, payload: bytes, policy: RetryPolicy,
                         qos: QoS = CONTROL, lost: Callable[[], str | None] | None = None
                         ) -> bytes:
    """One request with timeout and retries (same payload, hence same request id).

    ``lost()`` names why the server is known to be gone; the wait then ends at
    once with :class:`ServerLostError`.
    """
    return _Call(bus, key, payload, policy, qos, lost).result()


class ServerLostError(BusTimeoutError):
    """The server's liveliness token vanished while a request to it was in flight."""


#: Error kinds after which the coordinator may move the subproblem and solve again.
RECOVERABLE_KINDS = frozenset({"agent_lost", "timeout", "not_assigned", "bad_reply"})


def _control_reply(call: _Call, expected: type[Message], limits: CodecLimits | None,
                   agent_id: str, rejections: RejectionLog | None = None) -> Message:
    """The decoded reply of a set-up request (info, assign, update), asked again while it
    arrives damaged or the agent could not read the request (same request id).

    Raises
    ------
    BusTimeoutError, RemoteError
        From the bus, after the policy's retries.
    ProtocolError
        If the reply is still undecodable after the last retry.
    """
    while True:
        data = call.result()
        try:
            reply = decode_message(data, expected, limits)
        except ProtocolError as exc:
            problem: tuple[str, str] | None = (exc.field or "frame", exc.detail)
            if not call.can_retry():
                raise
        else:
            if not (isinstance(reply, ErrorReply) and reply.request_id is None
                    and reply.kind == "protocol"):
                return reply
            problem = ("request", f"agent could not decode the request: {reply.detail}")
            if not call.can_retry():
                return reply
        if rejections is not None and problem is not None:
            rejections.record(f"reply of agent {agent_id!r} to {expected.__name__}",
                              agent_id, *problem)
        else:
            log.warning("reply of agent %s damaged (%s), asking again", agent_id, problem)
        call.resend()


def _raise_error_reply(reply: ErrorReply, default_agent: str) -> None:
    raise AgentError(reply.agent or default_agent, reply.kind, reply.detail)


class BusTransport(AgentTransport):
    """Agents reached over a bus.

    Every answer is decoded with the configured limits and checked against its
    request (:func:`~coordinator.reply_check.check_answer`: agent, rows,
    multipliers, shapes, finiteness) before it is used; a reply that fails
    either check is counted in :attr:`rejections`, logged with the agent and
    field, and asked for again with the same request id. The transport watches
    the agents' liveliness tokens: a request to an agent whose token vanished
    fails at once with kind ``"agent_lost"`` instead of waiting for its deadline.

    Parameters
    ----------
    bus : Bus
        The bus (not closed by the transport).
    deployment : str
        Deployment name.
    placement : mapping of str to str
        Subproblem name -> agent id serving it, in the problem's subproblem order.
    rows : mapping of str to int ndarray
        Coupling rows touched by each subproblem.
    problem_id : str
        Id of the assignment the agents hold (a request for another id is refused).
    policy : RetryPolicy, optional
        Timeout and retries.
    limits : CodecLimits, optional
        Decode limits of replies.
    n_vars : mapping of str to int, optional
        Variables of each subproblem (checked in primal answers).
    sender : str, optional
        Name put in the requests' ``sender`` field.
    """

    def __init__(
        self,
        bus: Bus,
        deployment: str,
        placement: Mapping[str, str],
        rows: Mapping[str, np.ndarray],
        problem_id: str,
        policy: RetryPolicy | None = None,
        limits: CodecLimits | None = None,
        n_vars: Mapping[str, int] | None = None,
        sender: str | None = None,
    ) -> None:
        self.bus = bus
        self.deployment = deployment
        self.placement = dict(placement)
        self._rows = {name: np.asarray(rows[name], dtype=int) for name in self.placement}
        self.n_vars = dict(n_vars or {})
        self.problem_id = problem_id
        self.policy = policy or RetryPolicy()
        self.limits = limits
        self.sender = sender
        self.stats = TransportStats()
        self.rejections = RejectionLog()
        self._ids = new_request_ids()
        self._lock = threading.Lock()
        self._lost: dict[str, tuple[float, float]] = {}  # id -> (monotonic, unix) time
        self._watch: Declaration | None = None
        try:
            self._watch = bus.watch_alive(keys.alive_agents_prefix(deployment), self._on_alive)
        except Exception as exc:  # a bus without liveliness: deadlines still hold
            log.debug("no liveliness watch: %s", exc)

    @property
    def names(self) -> list[str]:
        return list(self.placement)

    @property
    def rows(self) -> dict[str, np.ndarray]:
        return dict(self._rows)

    # -- liveliness ---------------------------------------------------------------------

    def _on_alive(self, key: str, alive: bool) -> None:
        agent_id = keys.id_from_alive_key(self.deployment, key)
        if agent_id is None:
            return
        with self._lock:
            if alive:
                self._lost.pop(agent_id, None)
            else:
                self._lost.setdefault(agent_id, (time.monotonic(), time.time()))
                if agent_id in self.placement.values():
                    log.warning("agent %s is gone (liveliness token withdrawn)", agent_id)

    def lost_agents(self) -> dict[str, float]:
        """Agent ids whose token vanished -> Unix time at which that was seen."""
        with self._lock:
            return {a: unix for a, (_, unix) in self._lost.items()}

    def _lost_reason(self, agent_id: str) -> Callable[[], str | None]:
        def reason() -> str | None:
            with self._lock:
                gone = self._lost.get(agent_id)
            if gone is None:
                return None
            return f"liveliness token of agent {agent_id!r} vanished " \
                   f"{time.monotonic() - gone[0]:.3f} s ago"
        return reason

    def move(self, name: str, agent_id: str) -> None:
        """Serve subproblem ``name`` from ``agent_id`` from now on (after it was assigned there)."""
        if name not in self.placement:
            raise KeyError(name)
        self.placement[name] = agent_id

    def close(self) -> None:
        """Stop watching liveliness (idempotent)."""
        watch, self._watch = self._watch, None
        if watch is not None:
            watch.close()

    # -- requests -----------------------------------------------------------------------

    def _request(self, name: str, method: str, args: Sequence[Any]
                 ) -> tuple[str, SolveRequest, dict[str, Any]]:
        if method not in AGENT_METHODS:
            raise AgentError(name, "protocol", f"unknown method {method!r}")
        if name not in self.placement:
            raise AgentError(name, "protocol", "no agent holds this subproblem")
        with self._lock:
            rid = next(self._ids)
        fields: dict[str, Any] = {}
        if method in ("piece", "primal"):
            lam, *rest = args
            commit = rest[0] if rest else None
            fields["lam"] = np.asarray(lam, dtype=float)
            fields["commit"] = None if commit is None else float(commit)
        elif method == "trace":
            d, t_end, commit, max_changes, slope_rest, extend = \
                (*args, None, None, None, False)[:6]
            fields["direction"] = np.asarray(d, dtype=float)
            fields["t_end"] = float(t_end)
            fields["commit"] = None if commit is None else float(commit)
            fields["max_changes"] = None if max_changes is None else int(max_changes)
            fields["slope_rest"] = None if slope_rest is None else float(slope_rest)
            fields["extend"] = bool(extend)
        elif method in ("point", "support", "ray"):
            (lam,) = args
            fields["lam"] = np.asarray(lam, dtype=float)
        elif method == "interior":
            lam, direction, mu, piece_at = (*args, None)[:4]
            fields["lam"] = np.asarray(lam, dtype=float)
            fields["direction"] = None if direction is None else np.asarray(direction, dtype=float)
            fields["mu"] = float(mu)
            fields["piece_at"] = None if piece_at is None else np.asarray(piece_at, dtype=float)
        elif method == "augmented":
            target, rho = args
            fields["target"] = np.asarray(target, dtype=float)
            fields["rho"] = float(rho)
        req = SolveRequest(request_id=rid, problem_id=self.problem_id, subproblem=name,
                           method=method, sender=self.sender, **fields)
        return rid, req, fields

    def call(self, method: str, args: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
        calls: dict[str, tuple[str, dict[str, Any], _Call]] = {}
        for name, a in args.items():
            rid, req, fields = self._request(name, method, a)
            payload = encode_message(req)
            agent_id = self.placement[name]
            key = keys.agent_solve(self.deployment, agent_id)
            calls[name] = (rid, fields, _Call(self.bus, key, payload, self.policy, SOLVE,
                                              lost=self._lost_reason(agent_id)))
            self.stats.bytes_out += len(payload)
        results: dict[str, Any] = {}
        first_error: AgentError | None = None
        for name, (rid, fields, call) in calls.items():
            try:
                results[name] = self._collect(name, method, rid, fields, call)
            except AgentError as err:
                if first_error is None:
                    first_error = err
        if first_error is not None:
            raise first_error
        return results

    def _collect(self, name: str, method: str, rid: str, fields: Mapping[str, Any],
                 call: _Call) -> Any:
        agent_id = self.placement[name]
        self.stats.requests += 1
        try:
            while True:
                data = self._receive(name, agent_id, call)
                answer, problem = self._accept(name, method, rid, fields, data)
                if problem is None:
                    break
                self.rejections.record(f"reply of agent {agent_id!r} to {method} "
                                       f"{rid}", agent_id, *problem)
                if not call.can_retry():
                    raise AgentError(name, "bad_reply",
                                     f"agent {agent_id!r} answered {call.attempts} time(s) "
                                     f"with an unusable reply; last: {problem[0]}: "
                                     f"{problem[1]}")
                call.resend()
        finally:
            self.stats.attempts += call.attempts
            self.stats.retries += call.attempts - 1
        self.stats.latencies_s.append(time.perf_counter() - call.start)
        return answer

    def _receive(self, name: str, agent_id: str, call: _Call) -> bytes:
        try:
            data = call.result()
        except ServerLostError as exc:
            raise AgentError(name, "agent_lost", f"agent {agent_id!r}: {exc}") from None
        except BusTimeoutError as exc:
            self.stats.timeouts += 1
            if (why := self._lost_reason(agent_id)()) is not None:
                raise AgentError(name, "agent_lost", f"agent {agent_id!r}: {why}") from None
            raise AgentError(name, "timeout",
                             f"no reply from agent {agent_id!r} after "
                             f"{call.attempts} attempt(s) of {self.policy.timeout_s:g} s "
                             f"({exc})") from None
        except RemoteError as exc:
            raise AgentError(name, "protocol", f"agent server failed: {exc}") from None
        self.stats.bytes_in += len(data)
        return data

    def _accept(self, name: str, method: str, rid: str, fields: Mapping[str, Any],
                data: bytes) -> tuple[Any, tuple[str, str] | None]:
        """The answer in ``data``, or why it cannot be used (field, detail)."""
        try:
            reply = decode_message(data, _REPLY_TYPES[method], self.limits)
        except ProtocolError as exc:
            return None, (exc.field or "frame", exc.detail)
        if isinstance(reply, ErrorReply):
            if reply.request_id is None and reply.kind == "protocol":
                # the agent could not read the request: damaged on the way, send it again
                return None, ("request", f"agent could not decode the request: {reply.detail}")
            _raise_error_reply(reply, name)
        if reply.request_id != rid:
            return None, ("request_id", f"reply for request {reply.request_id!r}, "
                                        f"expected {rid!r}")
        answer = _answer(reply)
        try:
            check_answer(name, self._rows[name], self.n_vars.get(name), method, fields, answer)
        except ReplyMismatchError as exc:
            return None, (exc.field, exc.detail)
        return answer, None


def _answer(reply: Message) -> Any:
    if isinstance(reply, PieceReply):
        return piece_from_msg(reply.piece)
    if isinstance(reply, TraceReply):
        return trace_from_msg(reply.trace)
    if isinstance(reply, PointReply):
        return point_from_msg(reply.point)
    if isinstance(reply, PrimalReply):
        return primal_from_msg(reply.report)
    if isinstance(reply, ValueReply):
        return float(reply.value)
    if isinstance(reply, InteriorReply):
        return block_from_msg(reply.block)
    assert isinstance(reply, RecenterReply)
    return float(reply.step)


# ----------------------------------------------------------------- set-up helpers


def _agent_infos(bus: Bus, deployment: str, agent_ids: Sequence[str], policy: RetryPolicy,
                 limits: CodecLimits | None, tolerant: bool = False) -> dict[str, AgentInfo]:
    """Ask every agent id who it is (concurrently).

    With ``tolerant``, ids that do not answer properly are left out instead.

    Raises
    ------
    AgentError
        If an agent does not answer or answers with an error (unless ``tolerant``).
    """
    calls = {a: _Call(bus, keys.agent_info(deployment, a), encode_message(AgentInfoRequest()),
                      policy) for a in agent_ids}
    infos: dict[str, AgentInfo] = {}
    for a, call in calls.items():
        try:
            msg = _control_reply(call, AgentInfo, limits, a)
            if isinstance(msg, ErrorReply):
                _raise_error_reply(msg, a)
        except (BusTimeoutError, RemoteError, ProtocolError, AgentError) as exc:
            if tolerant:
                continue
            if isinstance(exc, AgentError):
                raise
            raise AgentError(a, "timeout" if isinstance(exc, BusTimeoutError) else "protocol",
                             f"agent info failed: {exc}") from None
        infos[a] = msg  # type: ignore[assignment]
    return infos


def _live_coordinators(bus: Bus, deployment: str) -> set[str]:
    return {parsed[1] for k in bus.alive(keys.alive_prefix(deployment, "coordinator"), 1.0)
            if (parsed := keys.parse_alive_key(deployment, k)) is not None}


def _claimable(bus: Bus, deployment: str, ids: list[str], owner: str,
               policy: RetryPolicy, limits: CodecLimits | None) -> list[str]:
    """The ids that are free, already ``owner``'s, or held by a coordinator no longer alive."""
    infos = _agent_infos(bus, deployment, ids, policy, limits)
    live = _live_coordinators(bus, deployment)
    return [a for a in ids
            if infos[a].owner in (None, owner) or infos[a].owner not in live]


def usable_agents(bus: Bus, deployment: str, owner: str, exclude: set[str] | frozenset = (),
                  policy: RetryPolicy | None = None, limits: CodecLimits | None = None
                  ) -> list[str]:
    """Live QP agent ids, not in ``exclude``, that answer now and that ``owner`` may claim.

    Unlike :func:`discover_agents` this never waits: an agent that does not
    answer its info request within the policy's deadline is left out.
    """
    prefix = keys.alive_agents_prefix(deployment)
    policy = policy or RetryPolicy(timeout_s=2.0, retries=0)
    ids = sorted(i for k in bus.alive(prefix, timeout=policy.timeout_s)
                 if (i := keys.id_from_alive_key(deployment, k)) and i not in exclude)
    infos = _agent_infos(bus, deployment, ids, policy, limits, tolerant=True)
    live = _live_coordinators(bus, deployment)
    return [a for a in ids if a in infos
            and (infos[a].owner in (None, owner) or infos[a].owner not in live)]


def discover_agents(bus: Bus, deployment: str, count: int | None = None,
                    timeout_s: float = 30.0, poll_s: float = 0.2, owner: str | None = None,
                    policy: RetryPolicy | None = None, limits: CodecLimits | None = None
                    ) -> list[str]:
    """QP agent ids alive on the bus, sorted; waits until ``count`` (or at least one) are alive.

    Only liveliness tokens of kind ``qp_agent`` count: a planner, a controller or
    any other node alive in the deployment is never returned. With ``owner``
    (a coordinator's name), agents that another live coordinator holds are
    left out, so that several coordinators can share a deployment.

    Raises
    ------
    BusTimeoutError
        If fewer than ``count`` (or no) agents are available after ``timeout_s``.
    """
    want = max(1, count or 1)
    prefix = keys.alive_agents_prefix(deployment)
    deadline = time.monotonic() + timeout_s
    policy = policy or RetryPolicy(timeout_s=5.0, retries=1)
    found: list[str] = []
    while True:
        ids = {keys.id_from_alive_key(deployment, k) for k in bus.alive(prefix, timeout=1.0)}
        found = sorted(i for i in ids if i)
        if owner is not None and len(found) >= want:
            try:
                found = _claimable(bus, deployment, found, owner, policy, limits)
            except AgentError:
                found = []  # an agent vanished while we asked: look again
        if len(found) >= want:
            return found
        if time.monotonic() >= deadline:
            raise BusTimeoutError(
                f"{len(found)} agent(s) available in deployment {deployment!r} after "
                f"{timeout_s:g} s, {want} needed" + (f": {found}" if found else ""))
        time.sleep(poll_s)


def _placement(problem: CoupledProblem, agent_ids: Sequence[str],
               held: Mapping[str, Mapping[str, str]]) -> dict[str, str]:
    """Subproblem -> agent id: where it is already held (same digest), else least loaded."""
    load = dict.fromkeys(agent_ids, 0)
    placement: dict[str, str] = {}
    digests = {s.name: subproblem_digest(s) for s in problem.subproblems}
    for sub in problem.subproblems:
        holder = next((a for a in agent_ids if held.get(a, {}).get(sub.name) == digests[sub.name]
                       and a not in placement.values()), None)
        if holder is not None:
            placement[sub.name] = holder
            load[holder] += 1
    for sub in problem.subproblems:
        if sub.name not in placement:
            target = min(agent_ids, key=lambda a: (load[a], list(agent_ids).index(a)))
            placement[sub.name] = target
            load[target] += 1
    return {s.name: placement[s.name] for s in problem.subproblems}


def assign_problem(
    bus: Bus,
    deployment: str,
    problem: CoupledProblem,
    agent_ids: Sequence[str],
    problem_id: str | None = None,
    settings: AgentSettings | None = None,
    policy: RetryPolicy | None = None,
    limits: CodecLimits | None = None,
    owner: str | None = None,
) -> BusTransport:
    """Give the problem's subproblems to the agent ids and return a transport to them.

    ``owner`` (the assigning coordinator's name) is recorded by the agents and
    reported in their info, so that other coordinators leave them alone.

    Subproblems an agent already holds with the same content (e.g. read from a
    file) are kept, not resent.

    Raises
    ------
    AgentError
        If an agent refuses or does not answer, or reports other coupling rows.
    """
    if not agent_ids:
        raise AgentError("-", "no_agents", "no agent ids to assign to")
    policy = policy or RetryPolicy()
    problem_id = problem_id or uuid.uuid4().hex[:16]
    agent_ids = list(agent_ids)
    ids = new_request_ids()

    infos = _agent_infos(bus, deployment, agent_ids, policy, limits)
    held = {a: {s.name: s.digest for s in info.subproblems} for a, info in infos.items()}
    placement = _placement(problem, agent_ids, held)
    by_agent: dict[str, list] = {a: [] for a in agent_ids}
    for sub in problem.subproblems:
        by_agent[placement[sub.name]].append(sub)

    settings_dict = settings_to_dict(settings or AgentSettings())
    calls: dict[str, tuple[str, _Call]] = {}
    for a, subs in by_agent.items():
        send, keep = [], []
        for sub in subs:
            msg = subproblem_to_msg(sub)
            if held[a].get(sub.name) == subproblem_digest(msg):
                keep.append(sub.name)
            else:
                send.append(msg)
        rid = next(ids)
        req = AssignRequest(request_id=rid, problem_id=problem_id, coordinator=owner,
                            sender=owner, subproblems=send, settings=settings_dict, keep=keep)
        calls[a] = (rid, _Call(bus, keys.agent_assign(deployment, a), encode_message(req), policy))
    rows: dict[str, np.ndarray] = {}
    for a, (rid, call) in calls.items():
        reply = _assign_reply(a, rid, call, limits)
        rows.update(_check_summaries(a, by_agent[a], reply))
    return BusTransport(bus, deployment, placement, rows, problem_id, policy, limits,
                        n_vars={s.name: s.n_vars for s in problem.subproblems}, sender=owner)


def _check_summaries(agent_id: str, subs: Sequence[Any], reply: AssignReply
                     ) -> dict[str, np.ndarray]:
    """Coupling rows of ``subs`` after checking the agent reports them as sent."""
    got = {s.name: s for s in reply.subproblems}
    rows: dict[str, np.ndarray] = {}
    for sub in subs:
        summary = got.get(sub.name)
        if summary is None:
            raise AgentError(agent_id, "protocol", f"agent does not report {sub.name!r} after "
                             "assignment")
        local_rows = sub.touched_rows()
        if not np.array_equal(np.asarray(summary.rows), local_rows) \
                or summary.digest != subproblem_digest(sub):
            raise AgentError(agent_id, "protocol", f"agent reports other content for "
                             f"{sub.name!r}")
        rows[sub.name] = local_rows
    return rows


def reassign(transport: BusTransport, problem: CoupledProblem, names: Sequence[str],
             agent_id: str, settings: AgentSettings | None = None) -> None:
    """Rebuild subproblems ``names`` on ``agent_id`` from the coordinator's copy in ``problem``.

    The agent keeps what the transport already places on it and takes the new
    subproblems under the transport's problem id; afterwards the transport
    sends their requests there. Used when an agent died, stopped answering or
    lost its state.

    Raises
    ------
    AgentError
        If the agent refuses, does not answer or reports other content.
    """
    by_name = {s.name: s for s in problem.subproblems}
    keep = [n for n, a in transport.placement.items() if a == agent_id and n not in names]
    rid = next(new_request_ids())
    req = AssignRequest(request_id=rid, problem_id=transport.problem_id,
                        coordinator=transport.sender, sender=transport.sender,
                        subproblems=[subproblem_to_msg(by_name[n]) for n in names],
                        settings=settings_to_dict(settings or AgentSettings()), keep=keep)
    call = _Call(transport.bus, keys.agent_assign(transport.deployment, agent_id),
                 encode_message(req), transport.policy,
                 lost=transport._lost_reason(agent_id))
    reply = _assign_reply(agent_id, rid, call, transport.limits)
    _check_summaries(agent_id, [by_name[n] for n in [*keep, *names]], reply)
    for name in names:
        transport.move(name, agent_id)


def _assign_reply(agent_id: str, rid: str, call: _Call, limits: CodecLimits | None
                  ) -> AssignReply:
    try:
        reply = _control_reply(call, AssignReply, limits, agent_id)
    except ServerLostError as exc:
        raise AgentError(agent_id, "agent_lost", str(exc)) from None
    except BusTimeoutError as exc:
        raise AgentError(agent_id, "timeout", f"no reply to the assignment: {exc}") from None
    except (RemoteError, ProtocolError) as exc:
        raise AgentError(agent_id, "protocol", f"assignment failed: {exc}") from None
    if isinstance(reply, ErrorReply):
        _raise_error_reply(reply, agent_id)
    if reply.request_id != rid:
        raise AgentError(agent_id, "protocol", "assignment reply for another request")
    return reply


def update_problem(transport: BusTransport, updates: Sequence[VectorUpdate],
                   new_problem_id: str | None = None) -> tuple[str, dict[str, AgentError]]:
    """Send parameter updates to the agents holding the subproblems.

    Every agent id of the transport moves to the new problem id (agents without
    an update get an empty one), so that no agent answers for stale data. An
    agent that does not confirm (after the policy's retries) is a straggler:
    it is returned, not raised, so that the caller can roll it forward
    (:func:`reassign` rebuilds its subproblems under the new id) instead of
    leaving the agents on two problem ids.

    Returns
    -------
    new_problem_id : str
        The id every confirmed agent now holds (also the transport's).
    stragglers : dict of str to AgentError
        Agent id -> why it did not confirm.
    """
    new_problem_id = new_problem_id or uuid.uuid4().hex[:16]
    by_agent: dict[str, list[VectorUpdate]] = {a: [] for a in transport.placement.values()}
    for upd in updates:
        agent_id = transport.placement.get(upd.name)
        if agent_id is None:
            raise AgentError(upd.name, "protocol", "update for a subproblem nobody holds")
        by_agent[agent_id].append(upd)
    ids = new_request_ids()
    calls = {}
    for a, ups in by_agent.items():
        rid = next(ids)
        req = UpdateRequest(request_id=rid, problem_id=transport.problem_id,
                            new_problem_id=new_problem_id, updates=ups,
                            sender=transport.sender)
        calls[a] = (rid, _Call(transport.bus, keys.agent_update(transport.deployment, a),
                               encode_message(req), transport.policy,
                               lost=transport._lost_reason(a)))
    stragglers: dict[str, AgentError] = {}
    for a, (rid, call) in calls.items():
        try:
            _assign_reply(a, rid, call, transport.limits)
        except AgentError as err:
            stragglers[a] = err
    transport.problem_id = new_problem_id
    return new_problem_id, stragglers
