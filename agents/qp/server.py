"""Serving local agents on a bus: one or several agent ids per process.

An *agent id* is one bus endpoint (keys in :mod:`protocol.keys`): it declares a
liveliness token, publishes a heartbeat, and answers ``info``, ``assign``,
``update`` and ``solve`` requests. It may hold several subproblems, each a
:class:`~agents.qp.local_agent.LocalAgent` that keeps its factorization and
daqp warm start between requests. Requests on one id are handled one at a
time, in arrival order; several ids in one process run on separate threads.

Idempotency: ``assign``, ``update`` and ``solve`` requests carry a request id;
a repeated id is answered from a cache of recent replies (and a repeat that
arrives while the first is being solved waits for it), so a coordinator may
retry after a lost reply without the agent solving or changing state twice.

No numerics here: the server decodes a request, calls the agent, encodes the reply.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from agents.qp.errors import AgentError
from agents.qp.fallback import LocalPlan, LocalPlanSample, advance_plan
from agents.qp.local_agent import AgentSettings, LocalAgent
from agents.qp.wire import block_to_msg, piece_to_msg, point_to_msg, primal_to_msg, trace_to_msg
from protocol import keys
from protocol.bus.base import Bus, Declaration, ReplyCache, close_all
from protocol.codec import CodecLimits, ProtocolError
from protocol.convert import (
    apply_update,
    settings_from_dict,
    subproblem_digest,
    subproblem_from_msg,
    subproblem_summary,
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
    SubproblemSummary,
    TraceReply,
    UpdateRequest,
    ValueReply,
    VectorUpdate,
    decode_message,
    encode_message,
)
from protocol.problem import Subproblem
from protocol.qos import CONTROL, SOLVE, STATE
from protocol.rejections import RejectionLog
from runtime.heartbeat import HeartbeatNode, start_heartbeats
from runtime.node import Topic
from runtime.wallclock import WallClockRunner

__all__ = ["AgentServer", "AgentSlot", "plan_topic"]

log = logging.getLogger("paracoord.agent")


def plan_topic(agent_id: str) -> Topic[LocalPlanSample]:
    """Topic on which agent ``agent_id`` publishes its local plans every heartbeat."""
    return Topic(f"plan/{agent_id}", LocalPlanSample, STATE)


@dataclass
class _Held:
    sub: Subproblem
    digest: str
    agent: LocalAgent
    summary: SubproblemSummary


@dataclass
class AgentSlot:
    """State of one agent id: its subproblems, their agents, the reply cache and the local
    plans it falls back on when its coordinator is gone."""

    agent_id: str
    problem_id: str | None = None
    owner: str | None = None
    settings: AgentSettings = field(default_factory=AgentSettings)
    held: dict[str, _Held] = field(default_factory=dict)
    cache: ReplyCache = field(default_factory=lambda: ReplyCache(256))
    lock: threading.Lock = field(default_factory=threading.Lock)
    solves: int = 0
    plans: dict[str, LocalPlan] = field(default_factory=dict)
    plan_at: float | None = None
    update_interval_s: float | None = None
    last_update_at: float | None = None

    def summaries(self) -> list[SubproblemSummary]:
        return [h.summary for h in self.held.values()]


def _hold(sub: Subproblem, settings: AgentSettings, digest: str | None = None) -> _Held:
    digest = digest or subproblem_digest(sub)
    return _Held(sub=sub, digest=digest, agent=LocalAgent(sub, settings),
                 summary=subproblem_summary(sub, digest))


class AgentServer:
    """Serve agent ids on a bus.

    Parameters
    ----------
    bus : Bus
        The bus (not closed by the server).
    deployment : str
        Deployment name (first chunk of every key).
    ids : sequence of str
        Agent ids that wait for an assignment from a coordinator.
    agents : sequence of LocalAgent
        Ready agents, each served on an id equal to its subproblem name, under
        ``problem_id``.
    problem_id : str
        Problem id of the ready ``agents`` (and of :meth:`preload`).
    heartbeat_period_s : float or None
        Heartbeat period (``None``: no heartbeat).
    limits : CodecLimits, optional
        Decode limits of incoming requests.
    """

    def __init__(
        self,
        bus: Bus,
        deployment: str,
        ids: Sequence[str] = (),
        agents: Sequence[LocalAgent] = (),
        problem_id: str = "preloaded",
        heartbeat_period_s: float | None = 1.0,
        limits: CodecLimits | None = None,
    ) -> None:
        self.bus = bus
        self.deployment = keys.check_name(deployment, "deployment")
        self.limits = limits
        self.heartbeat_period_s = heartbeat_period_s
        self.slots: dict[str, AgentSlot] = {}
        self._decls: list[Declaration | WallClockRunner] = []
        self._started = time.monotonic()
        self._host = socket.gethostname()
        self.rejections = RejectionLog()
        self._coordinators: set[str] = set()
        self._coordinators_seen = False
        self._lost_at: dict[str, float] = {}
        self._watch_lock = threading.Lock()
        for agent_id in ids:
            self._add_slot(agent_id)
        for agent in agents:
            slot = self._add_slot(agent.name)
            slot.problem_id = problem_id
            slot.settings = agent.settings
            digest = subproblem_digest(agent.subproblem)
            slot.held[agent.name] = _Held(agent.subproblem, digest, agent,
                                          subproblem_summary(agent.subproblem, digest))
        try:
            self._decls.append(bus.watch_alive(keys.alive_prefix(self.deployment, "coordinator"),
                                               self._on_coordinator))
            for slot in self.slots.values():
                self._serve(slot)
            if heartbeat_period_s:
                self._decls.insert(0, start_heartbeats(bus, self.deployment, [
                    HeartbeatNode("qp_agent", slot.agent_id, heartbeat_period_s,
                                  lambda slot=slot: self._heartbeat_fields(slot),
                                  outputs={"plan": plan_topic(slot.agent_id)},
                                  produce=lambda slot=slot: self._plan_outputs(slot))
                    for slot in self.slots.values()]))
        except Exception:
            self.close()
            raise

    # -- setup -----------------------------------------------------------------------------

    def _add_slot(self, agent_id: str) -> AgentSlot:
        keys.check_name(agent_id, "agent id")
        if agent_id in self.slots:
            raise ValueError(f"agent id {agent_id!r} given twice")
        slot = AgentSlot(agent_id)
        self.slots[agent_id] = slot
        return slot

    def preload(self, agent_id: str, subproblems: Sequence[Subproblem],
                settings: AgentSettings | None = None, problem_id: str = "preloaded") -> None:
        """Give an id its subproblems before any coordinator asks (e.g. read from a file)."""
        slot = self.slots[agent_id]
        with slot.lock:
            slot.settings = settings or slot.settings
            slot.held = {s.name: _hold(s, slot.settings) for s in subproblems}
            slot.problem_id = problem_id
            slot.cache.clear()

    def _serve(self, slot: AgentSlot) -> None:
        d, a = self.deployment, slot.agent_id
        self._decls.append(self.bus.serve(keys.agent_info(d, a), lambda p: self._info(slot, p),
                                          qos=CONTROL))
        self._decls.append(self.bus.serve(keys.agent_assign(d, a),
                                          lambda p: self._idempotent(slot, p, self._assign),
                                          qos=CONTROL))
        self._decls.append(self.bus.serve(keys.agent_update(d, a),
                                          lambda p: self._idempotent(slot, p, self._update),
                                          qos=CONTROL))
        self._decls.append(self.bus.serve(keys.agent_solve(d, a),
                                          lambda p: self._idempotent(slot, p, self._solve),
                                          qos=SOLVE))
        # The token goes last: whoever sees it can use every key above.
        self._decls.append(self.bus.declare_alive(keys.alive_agent(d, a)))

    # -- coordinator liveliness and the fallback plan ------------------------------------

    def _on_coordinator(self, key: str, alive: bool) -> None:
        parsed = keys.parse_alive_key(self.deployment, key)
        if parsed is None:
            return
        name = parsed[1]
        with self._watch_lock:
            if alive:
                self._coordinators.add(name)
                self._lost_at.pop(name, None)
            else:
                self._coordinators.discard(name)
                self._lost_at[name] = time.monotonic()
                log.warning("coordinator %r is gone: agents it owns keep their last plan", name)

    def coordinator_lost_s(self, slot: AgentSlot) -> float | None:
        """Seconds since the slot's coordinator vanished (``None`` while it lives or if none)."""
        with self._watch_lock:
            if slot.owner is None or slot.owner in self._coordinators:
                return None
            gone = self._lost_at.get(slot.owner)
        return None if gone is None else time.monotonic() - gone

    def _current_plans(self, slot: AgentSlot) -> tuple[str, float, dict[str, LocalPlan]]:
        """Mode, seconds without coordinator, and the plans moved on to now."""
        lost = self.coordinator_lost_s(slot)
        with slot.lock:
            plans = dict(slot.plans)
            if lost is None or slot.plan_at is None:
                return "coordinated", 0.0, plans
            period = slot.update_interval_s or self.heartbeat_period_s or 1.0
            steps = int((time.monotonic() - slot.plan_at) // period)
            slot.plans = plans = {n: advance_plan(p, steps) for n, p in plans.items()}
        return "fallback", lost, plans

    def _plan_outputs(self, slot: AgentSlot) -> dict[str, LocalPlanSample]:
        mode, lost, plans = self._current_plans(slot)
        if not plans:
            return {}
        names = list(plans)
        return {"plan": LocalPlanSample(
            mode=mode, problem_id=plans[names[0]].problem_id, names=names,
            sizes=[int(plans[n].x.size) for n in names],
            x=np.concatenate([plans[n].x for n in names]),
            steps_shifted=max(p.steps_shifted for p in plans.values()),
            coordinator_lost_s=lost)}

    def _heartbeat_fields(self, slot: AgentSlot) -> dict[str, object]:
        lost = self.coordinator_lost_s(slot)
        plans = slot.plans
        return {"problem_id": slot.problem_id, "owner": slot.owner,
                "subproblems": list(slot.held), "solves": slot.solves,
                "mode": "coordinated" if lost is None else
                        ("holding_last_plan" if plans else "idle_without_coordinator"),
                "coordinator_lost_s": lost,
                "plan_steps_shifted": max((p.steps_shifted for p in plans.values()), default=0),
                **self.rejections.brief()}

    def _remember_plan(self, slot: AgentSlot, name: str, x: np.ndarray) -> None:
        shift = slot.plans[name].shift if name in slot.plans else None
        slot.plans[name] = LocalPlan(problem_id=slot.problem_id or "", x=np.array(x, copy=True),
                                     shift=shift)
        slot.plan_at = time.monotonic()

    # -- request handling ----------------------------------------------------------------

    def _error(self, request_id: str | None, agent: str | None, kind: str, detail: str) -> bytes:
        return encode_message(ErrorReply(request_id=request_id, agent=agent, kind=kind,
                                         detail=detail))

    def _idempotent(self, slot: AgentSlot, payload: bytes, handle) -> bytes:
        try:
            msg = decode_message(payload, (AssignRequest, UpdateRequest, SolveRequest),
                                 self.limits)
        except ProtocolError as exc:
            self.rejections.record(f"agent {slot.agent_id}", exc.sender, exc.field or "frame",
                                   exc.detail)
            return self._error(None, slot.agent_id, "protocol", str(exc))
        request_id = getattr(msg, "request_id", None)
        if not request_id:
            return self._error(None, slot.agent_id, "protocol", "request without request_id")
        return slot.cache.run(request_id, lambda: self._guarded(slot, msg, handle))

    def _guarded(self, slot: AgentSlot, msg: Message, handle) -> bytes:
        request_id = getattr(msg, "request_id", None)
        try:
            with slot.lock:
                return encode_message(handle(slot, msg))
        except AgentError as err:
            if err.kind == "protocol":  # a well-formed message with unusable content
                self.rejections.record(f"agent {slot.agent_id}", msg.sender, "content",
                                       err.detail)
            return self._error(request_id, err.agent, err.kind, err.detail)
        except ProtocolError as err:
            self.rejections.record(f"agent {slot.agent_id}", msg.sender, err.field, err.detail)
            return self._error(request_id, slot.agent_id, "protocol", str(err))
        except Exception as err:  # never let a handler crash the process
            log.exception("agent %s failed on %s", slot.agent_id, msg.type)
            return self._error(request_id, slot.agent_id, "internal",
                               f"{type(err).__name__}: {err}")

    def _info(self, slot: AgentSlot, payload: bytes) -> bytes:
        try:
            decode_message(payload, AgentInfoRequest, self.limits)
        except ProtocolError as exc:
            self.rejections.record(f"agent {slot.agent_id} info", exc.sender,
                                   exc.field or "frame", exc.detail)
            return self._error(None, slot.agent_id, "protocol", str(exc))
        with slot.lock:
            return encode_message(AgentInfo(
                sender=slot.agent_id, agent_id=slot.agent_id, pid=os.getpid(), host=self._host,
                problem_id=slot.problem_id, owner=slot.owner, subproblems=slot.summaries(),
                solves=slot.solves,
            ))

    def _assign(self, slot: AgentSlot, msg: AssignRequest) -> AssignReply:
        settings = settings_from_dict(AgentSettings, msg.settings)
        new: dict[str, _Held] = {}
        for name in msg.keep:
            held = slot.held.get(name)
            if held is None or held.agent.settings != settings:
                raise ProtocolError(f"cannot keep subproblem {name!r}: this agent does not hold "
                                    "it with these settings; send it", "keep")
            new[name] = held
        for sub_msg in msg.subproblems:
            digest = subproblem_digest(sub_msg)
            held = slot.held.get(sub_msg.name)
            if held is not None and held.digest == digest and held.agent.settings == settings:
                new[sub_msg.name] = held  # same content: keep factorization and warm start
            else:
                new[sub_msg.name] = _hold(subproblem_from_msg(sub_msg), settings, digest)
        slot.held = new
        slot.plans = {n: p for n, p in slot.plans.items() if n in new}
        slot.settings = settings
        slot.problem_id = msg.problem_id
        slot.owner = msg.coordinator
        log.info("agent %s: assigned %s (problem %s)", slot.agent_id, sorted(new), msg.problem_id)
        return AssignReply(request_id=msg.request_id, agent_id=slot.agent_id,
                           problem_id=msg.problem_id, subproblems=slot.summaries())

    def _update(self, slot: AgentSlot, msg: UpdateRequest) -> AssignReply:
        if slot.problem_id != msg.problem_id:
            raise AgentError(slot.agent_id, "not_assigned",
                             f"holds problem {slot.problem_id!r}, update is for {msg.problem_id!r}")
        # Every update is checked before any agent changes, so that a bad one leaves
        # all of them as they were.
        updated: list[tuple[VectorUpdate, Subproblem]] = []
        for upd in msg.updates:
            held = slot.held.get(upd.name)
            if held is None:
                raise AgentError(slot.agent_id, "not_assigned",
                                 f"does not hold subproblem {upd.name!r}")
            updated.append((upd, apply_update(held.sub, upd)))
        changed: dict[str, _Held] = {}
        for upd, sub in updated:
            try:
                changed[upd.name] = self._rebuilt(slot.held[upd.name], sub, slot.settings,
                                                  upd.shift)
            except Exception:
                # The request fails as a whole, but the agents updated so far (and this
                # one, perhaps half) changed in place, and a later assignment of their
                # old content would keep them: fresh agents of the old content instead.
                for name in [*changed, upd.name]:
                    old = slot.held[name]
                    slot.held[name] = _hold(old.sub, slot.settings, old.digest)
                raise
        for upd, _sub in updated:
            if upd.shift is not None and upd.name in slot.plans:
                slot.plans[upd.name] = LocalPlan(slot.plans[upd.name].problem_id,
                                                 slot.plans[upd.name].x,
                                                 np.asarray(upd.shift, dtype=np.int64))
        slot.held.update(changed)
        slot.problem_id = msg.new_problem_id
        now = time.monotonic()
        if slot.last_update_at is not None:
            gap = now - slot.last_update_at
            slot.update_interval_s = gap if slot.update_interval_s is None else \
                0.8 * slot.update_interval_s + 0.2 * gap
        slot.last_update_at = now
        return AssignReply(request_id=msg.request_id, agent_id=slot.agent_id,
                           problem_id=slot.problem_id, subproblems=slot.summaries())

    @staticmethod
    def _rebuilt(held: _Held, sub: Subproblem, settings: AgentSettings,
                 shift: np.ndarray | None = None) -> _Held:
        """The held agent with new vectors, updated in place: its factorizations and its
        active set (moved by ``shift`` when given) are the warm start of the next answer."""
        held.agent.update_vectors(f=sub.f, b=sub.b, beq=sub.beq, lb=sub.lb, ub=sub.ub,
                                  shift=shift)
        digest = subproblem_digest(sub)
        return _Held(sub, digest, held.agent, subproblem_summary(sub, digest))

    def _solve(self, slot: AgentSlot, msg: SolveRequest) -> Message:
        if slot.problem_id != msg.problem_id:
            raise AgentError(slot.agent_id, "not_assigned",
                             f"holds problem {slot.problem_id!r}, request is for "
                             f"{msg.problem_id!r}")
        held = slot.held.get(msg.subproblem)
        if held is None:
            raise AgentError(slot.agent_id, "not_assigned",
                             f"does not hold subproblem {msg.subproblem!r}")
        agent = held.agent
        slot.solves += 1
        rid = msg.request_id
        method = msg.method
        if method in ("piece", "point", "primal"):
            if msg.lam is None:
                raise ProtocolError(f"{method} request without lam", "lam")
            lam = np.asarray(msg.lam, dtype=float)
            if method == "piece":
                return PieceReply(request_id=rid,
                                  piece=piece_to_msg(agent.piece(lam, msg.commit)))
            if method == "point":
                return PointReply(request_id=rid, point=point_to_msg(agent.point(lam)))
            report = agent.primal(lam, msg.commit)
            self._remember_plan(slot, msg.subproblem, report.x)
            return PrimalReply(request_id=rid, report=primal_to_msg(report))
        if method == "trace":
            if msg.direction is None or msg.t_end is None:
                raise ProtocolError("trace request needs direction and t_end", "direction")
            trace = agent.trace(np.asarray(msg.direction, dtype=float), float(msg.t_end),
                                msg.commit, msg.max_changes, msg.slope_rest, msg.extend)
            return TraceReply(request_id=rid, trace=trace_to_msg(trace))
        if method == "interior":
            if msg.lam is None:
                raise ProtocolError("interior request without lam", "lam")
            direction = None if msg.direction is None else np.asarray(msg.direction, dtype=float)
            piece_at = None if msg.piece_at is None else np.asarray(msg.piece_at, dtype=float)
            block = agent.interior(np.asarray(msg.lam, dtype=float), direction,
                                   0.0 if msg.mu is None else float(msg.mu), piece_at)
            return InteriorReply(request_id=rid, block=block_to_msg(block))
        if method == "augmented":
            if msg.target is None or msg.rho is None:
                raise ProtocolError("augmented request needs target and rho", "target")
            point = agent.augmented(np.asarray(msg.target, dtype=float), float(msg.rho))
            return PointReply(request_id=rid, point=point_to_msg(point))
        if method == "ray":
            if msg.lam is None:
                raise ProtocolError("ray request without direction", "lam")
            return ValueReply(request_id=rid, value=agent.ray(np.asarray(msg.lam, dtype=float)))
        if method == "support":
            if msg.lam is None:
                raise ProtocolError("support request without direction", "lam")
            return ValueReply(request_id=rid, value=agent.support(np.asarray(msg.lam, dtype=float)))
        return RecenterReply(request_id=rid, step=float(agent.recenter()))

    # -- lifetime ------------------------------------------------------------------------

    def close(self) -> None:
        """Withdraw the liveliness tokens first, then stop serving (idempotent)."""
        decls, self._decls = self._decls, []
        close_all(decls)

    def __enter__(self) -> AgentServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
