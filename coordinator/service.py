"""The coordinator process: discovers agents, assigns subproblems, runs Newton over the bus.

Clients (:mod:`coordinator.client`) talk to it through three queryables
(keys in :mod:`protocol.keys`):

``coordinator/solve``
    A whole problem: it is validated, its subproblems are assigned to the
    live agent ids (kept where an agent already holds the same content), and
    :func:`~coordinator.parametric.solve_parametric` runs over a
    :class:`~coordinator.bus_transport.BusTransport`.
``coordinator/update``
    A parameter update of the assigned problem (new ``f``, ``b``, ``beq``,
    ``lb``, ``ub`` per subproblem, new ``n``): the agents update in place
    and the solve is warm-started from the previous multipliers (real-time MPC).
``coordinator/status``
    Agents seen, their heartbeat ages, the last result.

Every round's progress is published on ``coordinator/progress``. Requests are
idempotent by request id (a client retry after a lost reply gets the cached
reply, the problem is not solved twice).
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.qp.errors import AgentError
from agents.qp.local_agent import AgentSettings
from coordinator.bus_transport import (
    RECOVERABLE_KINDS,
    BusTransport,
    RetryPolicy,
    assign_problem,
    discover_agents,
    reassign,
    update_problem,
    usable_agents,
)
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.result import SolveResult
from coordinator.wire import result_to_msg
from protocol import keys
from protocol.bus.base import (
    Bus,
    BusTimeoutError,
    Declaration,
    ReplyCache,
    close_all,
)
from protocol.codec import CodecLimits, ProtocolError
from protocol.convert import (
    apply_update,
    problem_from_msg,
    settings_from_dict,
)
from protocol.messages import (
    AgentStatus,
    CoordinatorStatus,
    ErrorReply,
    Progress,
    SolveProblemRequest,
    SolveReply,
    StatusRequest,
    UpdateProblemRequest,
    decode_message,
    encode_message,
)
from protocol.problem import CoupledProblem
from protocol.qos import CONTROL, TELEMETRY
from protocol.rejections import RejectionLog
from protocol.status import Heartbeat
from protocol.validation import ProblemError, validate_problem
from runtime.heartbeat import HeartbeatNode, start_heartbeats
from runtime.latest import LatestSamples
from runtime.wallclock import WallClockRunner

__all__ = ["CoordinatorService", "ServiceSettings"]

log = logging.getLogger("paracoord.coordinator")


@dataclass(frozen=True)
class ServiceSettings:
    """Settings of the coordinator process.

    Attributes
    ----------
    name : str
        Name of this coordinator in the deployment (several may share one).
    policy : RetryPolicy
        Per-request timeout and retries towards agents.
    heartbeat_period_s : float or None
        Period of the coordinator's own heartbeat (``None``: none).
    stale_after_s : float
        Heartbeat age above which an agent is reported stale.
    limits : CodecLimits or None
        Decode limits.
    max_recoveries : int
        Times one solve may move the subproblems of lost agents and go on.
    max_discover_s : float
        Longest wait for agents a client may ask for.
    """

    name: str = keys.DEFAULT_COORDINATOR
    policy: RetryPolicy = field(default_factory=RetryPolicy)
    heartbeat_period_s: float | None = 1.0
    stale_after_s: float = 5.0
    limits: CodecLimits | None = None
    max_recoveries: int = 3
    max_discover_s: float = 600.0


class CoordinatorService:
    """Serve the coordinator's queryables on a bus.

    Parameters
    ----------
    bus : Bus
        The bus (not closed by the service).
    deployment : str
        Deployment name.
    settings : ServiceSettings, optional
        Service settings.
    """

    def __init__(self, bus: Bus, deployment: str, settings: ServiceSettings | None = None) -> None:
        self.bus = bus
        self.deployment = keys.check_name(deployment, "deployment")
        self.settings = settings or ServiceSettings()
        self.problem: CoupledProblem | None = None
        self.transport: BusTransport | None = None
        self.parametric = ParametricSettings()
        self.agent_settings = AgentSettings()
        self.lam: np.ndarray | None = None
        self.last: SolveResult | None = None
        self.solves = 0
        self._lock = threading.Lock()
        self._cache = ReplyCache(64)
        self.rejections = RejectionLog()
        self.name = keys.check_name(self.settings.name, "coordinator name")
        self._decls: list[Declaration | WallClockRunner | LatestSamples] = []
        d, name = self.deployment, self.name
        try:
            self._heartbeats = LatestSamples(bus, keys.agent_status_all(d), Heartbeat,
                                             limits=self.settings.limits)
            self._decls.append(self._heartbeats)
            for key, handler in ((keys.coordinator_solve(d, name), self._handle_solve),
                                 (keys.coordinator_update(d, name), self._handle_update),
                                 (keys.coordinator_status(d, name), self._handle_status)):
                self._decls.append(bus.serve(key, handler, qos=CONTROL))
            if self.settings.heartbeat_period_s:
                self._decls.append(start_heartbeats(bus, d, [HeartbeatNode(
                    "coordinator", name, self.settings.heartbeat_period_s,
                    self._heartbeat_fields)]))
            self._decls.append(bus.declare_alive(keys.alive_coordinator(d, name)))
        except Exception:
            self.close()
            raise

    # -- helpers -------------------------------------------------------------------------

    def _heartbeat_fields(self) -> dict[str, object]:
        return {
            "problem_id": None if self.transport is None else self.transport.problem_id,
            "subproblems": [] if self.problem is None else [s.name for s in
                                                            self.problem.subproblems],
            "solves": self.solves,
            **self.rejections.brief(),
            "rejected_replies": 0 if self.transport is None else self.transport.rejections.total,
        }

    def _rejected(self) -> dict[str, Any]:
        """Messages this coordinator refused: its own requests, and agents' replies."""
        own = self.rejections.summary()
        replies = self.transport.rejections.summary() if self.transport is not None else None
        return {"requests": own, "replies": replies}

    def _error(self, request_id: str | None, kind: str, detail: str) -> bytes:
        return encode_message(ErrorReply(request_id=request_id, agent=None, kind=kind,
                                         detail=detail))

    def _progress(self, request_id: str):
        key = keys.coordinator_progress(self.deployment, self.name)

        def publish(info: dict[str, Any]) -> None:
            try:
                self.bus.publish(key, encode_message(Progress(
                    request_id=request_id, iteration=int(info.get("iteration", 0)),
                    residual=float(info.get("residual", float("nan"))),
                    dual=float(info.get("dual", float("nan"))),
                    effective=float(info.get("effective", 0.0)),
                )), TELEMETRY)
            except Exception as exc:  # progress is best effort
                log.debug("progress publish failed: %s", exc)

        return publish

    def _reply(self, request_id: str, result: SolveResult) -> bytes:
        return encode_message(SolveReply(request_id=request_id, result=result_to_msg(result)))

    def _run(self, request_id: str, lam0: np.ndarray | None) -> SolveResult:
        """Solve on the assigned agents; move the subproblems of lost agents and go on.

        A solve that fails because an agent vanished, stopped answering or lost
        its state is not returned as such: the subproblems of that agent are
        rebuilt from this coordinator's copy on a spare (or restarted) agent and
        the solve continues from the last multipliers, at most
        ``max_recoveries`` times; with no agent left for them the result is a
        clear ``error`` naming the lost agent.
        """
        assert self.transport is not None and self.problem is not None
        t0 = time.perf_counter()
        stats_before = (self.transport.stats.requests, self.transport.stats.retries)
        recoveries: list[dict[str, Any]] = []
        excluded: set[str] = set()
        lam = lam0
        while True:
            result = solve_parametric(self.transport, self.problem.n, self.parametric, lam,
                                      progress=self._progress(request_id))
            kind = result.info.get("error_kind")
            if result.status != "error" or kind not in RECOVERABLE_KINDS:
                break
            if len(recoveries) >= self.settings.max_recoveries:
                result.message += f" (gave up after {len(recoveries)} recoveries)"
                break
            recovery = self._recover(str(result.info.get("failed_agent")), str(kind), excluded)
            recoveries.append(recovery)
            if not recovery["moved"]:
                result.message += f"; {recovery['detail']}"
                break
            lam = result.lam
        self.solves += 1
        if result.lam is not None and result.status == "optimal":
            self.lam = np.asarray(result.lam, dtype=float).copy()
        stats = self.transport.stats
        result.info["wall_time_s"] = time.perf_counter() - t0
        result.info["placement"] = dict(self.transport.placement)
        result.info["bus_requests"] = stats.requests - stats_before[0]
        result.info["bus_retries"] = stats.retries - stats_before[1]
        result.info["rejected_replies"] = self.transport.rejections.total
        result.info["warm_start"] = lam0 is not None
        result.info["recoveries"] = recoveries
        self.last = result
        return result

    def _recover(self, failed_subproblem: str, kind: str, excluded: set[str]
                 ) -> dict[str, Any]:
        """Move every subproblem of the failed agent (and of agents seen gone) elsewhere."""
        assert self.transport is not None and self.problem is not None
        transport = self.transport
        t0 = time.perf_counter()
        lost_at = transport.lost_agents()
        lost = set(lost_at)
        failed = transport.placement.get(failed_subproblem)
        if failed is not None and kind != "not_assigned":
            lost.add(failed)  # dead or unresponsive: not used again in this solve
        excluded |= lost
        names = [n for n, a in transport.placement.items() if a in lost]
        if kind == "not_assigned" and failed is not None:
            # alive but without its state (e.g. restarted under the same id): rebuild in place
            names = sorted(set(names) | {n for n, a in transport.placement.items()
                                         if a == failed})
        record: dict[str, Any] = {"kind": kind, "failed_agent": failed, "lost": sorted(lost),
                                  "lost_at_unix": lost_at, "detected_at_unix": time.time(),
                                  "subproblems": names, "moved": {}, "detail": ""}
        log.warning("agent %s (%s) failed with %s; moving %s", failed, failed_subproblem,
                    kind, names)
        for name in names:
            target = self._spare(excluded, prefer=failed if kind == "not_assigned" else None)
            if target is None:
                record["detail"] = (f"no live agent left for subproblem {name!r} (agents "
                                    f"{sorted(lost)} lost)")
                record["moved"] = {}
                break
            try:
                reassign(transport, self.problem, [name], target, self.agent_settings)
            except AgentError as err:
                excluded.add(target)
                record["detail"] = f"reassigning {name!r} to {target!r} failed: {err}"
                record["moved"] = {}
                break
            record["moved"][name] = target
        record["recovery_s"] = time.perf_counter() - t0
        return record

    def _roll_forward(self, stragglers: dict[str, AgentError]) -> dict[str, str]:
        """Rebuild the subproblems of agents that missed an update under the new problem id.

        The agent itself takes them again when it still answers; a lost one's go
        to a spare. What cannot be placed here is left to :meth:`_run`'s
        recovery, which sees the agent refuse the new problem id.
        """
        assert self.transport is not None and self.problem is not None
        moved: dict[str, str] = {}
        excluded: set[str] = set()
        for agent_id, err in stragglers.items():
            log.warning("agent %s missed the update (%s): rolling it forward", agent_id, err)
            names = [n for n, a in self.transport.placement.items() if a == agent_id]
            if err.kind == "agent_lost":
                excluded.add(agent_id)
            for target in (agent_id, None):
                if target is None:
                    excluded.add(agent_id)
                    target = self._spare(excluded)
                if target is None or target in excluded:
                    continue
                try:
                    reassign(self.transport, self.problem, names, target, self.agent_settings)
                except AgentError as exc:
                    log.warning("rolling %s forward on %s failed: %s", names, target, exc)
                    continue
                moved.update(dict.fromkeys(names, target))
                break
        return moved

    def _spare(self, excluded: set[str], prefer: str | None = None) -> str | None:
        """A live agent id for a moved subproblem: ``prefer`` if it is usable, else a spare
        that holds nothing of this problem, else the least loaded agent in use."""
        assert self.transport is not None
        usable: list[str] = []
        for attempt in range(3):  # a loaded machine can miss a liveliness or info reply
            usable = usable_agents(self.bus, self.deployment, self.name, excluded,
                                   policy=RetryPolicy(timeout_s=2.0 * (attempt + 1), retries=0),
                                   limits=self.settings.limits)
            if usable:
                break
            time.sleep(0.2)
        if prefer is not None and prefer in usable:
            return prefer
        placed = list(self.transport.placement.values())
        spares = [a for a in usable if a not in placed]
        if spares:
            return spares[0]
        if not usable:
            return None
        return min(usable, key=lambda a: (placed.count(a), a))

    # -- handlers -----------------------------------------------------------------------------

    def _handle_solve(self, payload: bytes) -> bytes:
        try:
            msg = decode_message(payload, SolveProblemRequest, self.settings.limits)
        except ProtocolError as exc:
            self.rejections.record(f"coordinator {self.name}", exc.sender,
                                   exc.field or "frame", exc.detail)
            return self._error(None, "protocol", str(exc))
        assert isinstance(msg, SolveProblemRequest)
        return self._cache.run(msg.request_id, lambda: self._guarded(msg, self._solve))

    def _guarded(self, msg: Any, handle: Any) -> bytes:
        """``handle(msg)``, with any unexpected failure turned into an ``internal`` error reply
        (the coordinator keeps serving)."""
        try:
            return handle(msg)
        except Exception as exc:
            log.exception("coordinator failed on %s %s", msg.type, msg.request_id)
            return self._error(msg.request_id, "internal", f"{type(exc).__name__}: {exc}")

    def _solve(self, msg: SolveProblemRequest) -> bytes:
        rid = msg.request_id
        try:
            problem = problem_from_msg(msg.problem)
            validate_problem(problem)
            if msg.lam0 is not None and (np.shape(msg.lam0) != problem.n.shape
                                         or not np.all(np.isfinite(msg.lam0))):
                raise ProtocolError(f"lam0 must be {problem.n.shape[0]} finite numbers, got "
                                    f"shape {np.shape(msg.lam0)}", "lam0")
            parametric = settings_from_dict(ParametricSettings, msg.settings)
            agent_settings = settings_from_dict(AgentSettings, msg.agent_settings)
        except ProblemError as exc:
            return self._error(rid, "invalid_problem", str(exc))
        except ProtocolError as exc:
            return self._error(rid, "protocol", str(exc))
        with self._lock:
            try:
                ids = discover_agents(self.bus, self.deployment, msg.agents,
                                      timeout_s=min(msg.discover_timeout_s,
                                                    self.settings.max_discover_s),
                                      owner=self.name,
                                      policy=self.settings.policy, limits=self.settings.limits)
            except BusTimeoutError as exc:
                return self._error(rid, "no_agents", str(exc))
            if msg.agents is not None:
                ids = ids[: max(msg.agents, 1)] if len(ids) > msg.agents else ids
            try:
                transport = assign_problem(self.bus, self.deployment, problem, ids,
                                           problem_id=uuid.uuid4().hex[:16], owner=self.name,
                                           settings=agent_settings, policy=self.settings.policy,
                                           limits=self.settings.limits)
            except AgentError as exc:
                return self._error(rid, exc.kind, str(exc))
            if self.transport is not None:
                self.transport.close()
            self.problem, self.transport, self.parametric = problem, transport, parametric
            self.agent_settings = agent_settings
            self.lam = None
            log.info("solving problem %s on agents %s", transport.problem_id, ids)
            result = self._run(rid, msg.lam0)
            return self._reply(rid, result)

    def _handle_update(self, payload: bytes) -> bytes:
        try:
            msg = decode_message(payload, UpdateProblemRequest, self.settings.limits)
        except ProtocolError as exc:
            self.rejections.record(f"coordinator {self.name}", exc.sender,
                                   exc.field or "frame", exc.detail)
            return self._error(None, "protocol", str(exc))
        assert isinstance(msg, UpdateProblemRequest)
        return self._cache.run(msg.request_id, lambda: self._guarded(msg, self._update))

    def _update(self, msg: UpdateProblemRequest) -> bytes:
        rid = msg.request_id
        with self._lock:
            if self.problem is None or self.transport is None:
                return self._error(rid, "not_assigned", "no problem has been solved yet: "
                                   "submit a whole problem first")
            problem = self.problem
            by_name = {s.name: s for s in problem.subproblems}
            try:
                subs = dict(by_name)
                for upd in msg.updates:
                    if upd.name not in subs:
                        raise ProtocolError(f"no subproblem named {upd.name!r} (have "
                                            f"{sorted(subs)})", "updates")
                    subs[upd.name] = apply_update(subs[upd.name], upd)
                n = problem.n if msg.n is None else np.asarray(msg.n, dtype=float)
                if n.shape != problem.n.shape:
                    raise ProtocolError(f"n has shape {n.shape}, expected {problem.n.shape}", "n")
                updated = CoupledProblem([subs[s.name] for s in problem.subproblems], n,
                                         dict(problem.meta))
                validate_problem(updated)
            except ProblemError as exc:
                return self._error(rid, "invalid_problem", str(exc))
            except ProtocolError as exc:
                return self._error(rid, "protocol", str(exc))
            t_update = time.perf_counter()
            try:
                _, stragglers = update_problem(self.transport, msg.updates)
            except AgentError as exc:
                return self._error(rid, exc.kind, str(exc))
            update_s = time.perf_counter() - t_update
            self.problem = updated
            rolled = self._roll_forward(stragglers)
            lam0 = self.lam if msg.warm_start else None
            result = self._run(rid, lam0)
            result.info["rolled_forward"] = rolled
            if stragglers:
                result.info["stragglers_detected_after_s"] = update_s
            return self._reply(rid, result)

    def _handle_status(self, payload: bytes) -> bytes:
        try:
            decode_message(payload, StatusRequest, self.settings.limits)
        except ProtocolError as exc:
            self.rejections.record(f"coordinator {self.name} status", exc.sender,
                                   exc.field or "frame", exc.detail)
            return self._error(None, "protocol", str(exc))
        return encode_message(self.status())

    def status(self) -> CoordinatorStatus:
        """What the coordinator knows now."""
        d = self.deployment
        try:
            alive = {keys.id_from_alive_key(d, k) for k in
                     self.bus.alive(keys.alive_agents_prefix(d), timeout=1.0)}
        except Exception:
            alive = set()
        alive.discard(None)
        seen = {k.rsplit("/", 1)[-1] for k in self._heartbeats.keys_seen()}
        agents = []
        for agent_id in sorted(alive | seen):
            key = keys.agent_status(d, agent_id)
            hb = self._heartbeats.get(key)
            subs = hb.value.fields.get("subproblems") if hb is not None else None
            agents.append(AgentStatus(
                id=agent_id, alive=agent_id in alive, heartbeat_age_s=self._heartbeats.age(key),
                subproblems=list(subs) if isinstance(subs, list) else [],
            ))
        return CoordinatorStatus(
            deployment=d, name=self.name, pid=os.getpid(),
            problem_id=None if self.transport is None else self.transport.problem_id,
            agents=agents, solves=self.solves,
            last_status=None if self.last is None else self.last.status,
            rejected=self._rejected(),
            lost_agents=[] if self.transport is None else sorted(self.transport.lost_agents()),
        )

    # -- lifetime ---------------------------------------------------------------------------

    def close(self) -> None:
        """Withdraw the liveliness token, stop serving (idempotent)."""
        decls, self._decls = self._decls, []
        close_all(decls)
        if self.transport is not None:
            self.transport.close()

    def __enter__(self) -> CoordinatorService:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ----------------------------------------------------------------- process entry


def add_coordinator_arguments(parser: Any) -> None:
    """Flags of ``paracoord coordinator``."""
    from protocol.bus.faults import add_fault_arguments
    from protocol.bus.zenoh_bus import add_zenoh_arguments
    from runtime.process import add_limit_arguments, add_runtime_arguments

    parser.add_argument("--deployment", "-d",
                        default=os.environ.get("PARACOORD_DEPLOYMENT", "default"),
                        help="Deployment name (default $PARACOORD_DEPLOYMENT or 'default').")
    parser.add_argument("--name", default=keys.DEFAULT_COORDINATOR,
                        help="Name of this coordinator: several coordinators (one per plant "
                        f"or layer) share a deployment under distinct names (default "
                        f"{keys.DEFAULT_COORDINATOR!r}).")
    parser.add_argument("--request-timeout", type=float, default=30.0, metavar="SECONDS",
                        help="Deadline of one request to an agent (default 30 s).")
    parser.add_argument("--retries", type=int, default=3,
                        help="Retries of a request that got no reply (default 3).")
    parser.add_argument("--heartbeat", type=float, default=1.0, metavar="SECONDS",
                        help="Heartbeat period (default 1 s; 0 disables).")
    parser.add_argument("--max-recoveries", type=int, default=3,
                        help="Times one solve may move the subproblems of lost agents to "
                        "other agents and go on (default 3).")
    add_fault_arguments(parser)
    add_limit_arguments(parser)
    add_zenoh_arguments(parser)
    add_runtime_arguments(parser)


def run_coordinator(args: Any) -> int:
    """Entry of ``paracoord coordinator`` (returns the exit code)."""
    import sys

    from protocol.bus.base import BusError
    from protocol.bus.faults import FaultSettings, with_faults
    from protocol.bus.zenoh_bus import ZenohBus, zenoh_options_from_args
    from runtime.process import (
        DEFAULT_ENDPOINT,
        ProcessRuntime,
        announce_ready,
        limits_from_args,
        setup_logging,
    )

    setup_logging(args.log_level)
    runtime = ProcessRuntime(args.parent_pid).install()
    if args.request_timeout <= 0 or args.retries < 0 or args.max_recoveries < 0:
        print("paracoord coordinator: error: --request-timeout must be positive, "
              "--retries and --max-recoveries non-negative", file=sys.stderr)
        return 2
    try:
        keys.check_name(args.deployment, "deployment")
        keys.check_name(args.name, "coordinator name")
        limits = limits_from_args(args)
        if args.faults:
            FaultSettings.from_json(args.faults)
    except ValueError as exc:
        print(f"paracoord coordinator: error: {exc}", file=sys.stderr)
        return 2
    settings = ServiceSettings(
        name=args.name,
        policy=RetryPolicy(timeout_s=args.request_timeout, retries=args.retries),
        heartbeat_period_s=args.heartbeat or None,
        limits=limits,
        max_recoveries=args.max_recoveries,
    )
    options = zenoh_options_from_args(args, default_connect=[DEFAULT_ENDPOINT])
    try:
        with with_faults(ZenohBus(options), args.faults) as bus, \
                CoordinatorService(bus, args.deployment, settings):
            announce_ready("coordinator", f"{args.name!r} serving deployment "
                                          f"{args.deployment!r} via {options.describe()}")
            reason = runtime.wait()
            log.info("coordinator stopping: %s", reason)
            runtime.exit_deadline()
    except BusError as exc:
        print(f"paracoord coordinator: error: {exc}", file=sys.stderr)
        return 1
    return 0
