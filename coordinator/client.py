"""Python client of a running coordinator: submit a problem or a parameter update, get the result.

Example
-------
>>> with Client.connect("tcp/127.0.0.1:7447", deployment="demo") as client:  # doctest: +SKIP
...     first = client.solve(problem)              # assigns subproblems, solves
...     nxt = client.update({"s0": {"f": f_new}})  # new vectors, warm-started solve

Real-time MPC reuses structure: :meth:`Client.update` sends only the new
vectors (``f``, ``b``, ``beq``, ``lb``, ``ub`` per subproblem, and ``n``); the
agents keep their subproblems, the coordinator warm-starts from the previous
multipliers.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from agents.qp.local_agent import AgentSettings
from coordinator.bus_transport import (
    RetryPolicy,
    ServerLostError,
    new_request_ids,
    request_with_retries,
)
from coordinator.parametric import ParametricSettings
from coordinator.result import SolveResult
from coordinator.wire import result_from_msg
from protocol import keys
from protocol.bus.base import Bus, BusError, BusTimeoutError, Declaration, RemoteError
from protocol.codec import CodecLimits, ProtocolError
from protocol.convert import apply_update, problem_to_msg, settings_to_dict
from protocol.messages import (
    CoordinatorStatus,
    ErrorReply,
    Message,
    Progress,
    SolveProblemRequest,
    SolveReply,
    StatusRequest,
    UpdateProblemRequest,
    VectorUpdate,
    decode_message,
    encode_message,
)
from protocol.problem import CoupledProblem

__all__ = ["Client", "ServiceError"]

UpdateSpec = Mapping[str, Mapping[str, Any]] | Sequence[VectorUpdate]


class ServiceError(RuntimeError):
    """The coordinator refused or failed a request, or did not answer.

    Attributes
    ----------
    kind : str
        ``"timeout"``, ``"no_agents"``, ``"invalid_problem"``, ``"protocol"``, ...
    detail : str
        Explanation.
    """

    def __init__(self, kind: str, detail: str) -> None:
        super().__init__(f"{kind}: {detail}")
        self.kind = kind
        self.detail = detail


class Client:
    """Client of one coordinator of a deployment.

    Parameters
    ----------
    bus : Bus
        Bus to use (closed by :meth:`close` only when ``own_bus``).
    deployment : str
        Deployment name.
    coordinator : str
        Name of the coordinator (several may share a deployment).
    timeout_s : float
        Deadline of one attempt of a solve (a solve may take long).
    retries : int
        Retries after no reply (same request id: the coordinator does not solve twice).
    own_bus : bool
        Close ``bus`` with the client.
    limits : CodecLimits, optional
        Decode limits of replies.
    """

    def __init__(self, bus: Bus, deployment: str, timeout_s: float = 600.0, retries: int = 2,
                 own_bus: bool = False, limits: CodecLimits | None = None,
                 coordinator: str = keys.DEFAULT_COORDINATOR) -> None:
        self.bus = bus
        self.deployment = keys.check_name(deployment, "deployment")
        self.coordinator = keys.check_name(coordinator, "coordinator name")
        self.policy = RetryPolicy(timeout_s=timeout_s, retries=retries, backoff_s=0.1)
        self.own_bus = own_bus
        self.limits = limits
        self._ids = new_request_ids()
        self._lock = threading.Lock()
        # What was last submitted, kept up to date by updates: re-submitted when a
        # restarted coordinator no longer holds it.
        self._submitted: tuple[CoupledProblem, dict[str, Any]] | None = None
        self._last_lam: np.ndarray | None = None
        # The coordinator's liveliness: a request in flight fails at once when it vanishes.
        self._coordinator_gone: float | None = None
        self._watch: Declaration | None = None
        try:
            self._watch = bus.watch_alive(keys.alive_coordinator(self.deployment,
                                                                 self.coordinator),
                                          self._on_coordinator)
        except BusError:
            self._watch = None

    @classmethod
    def connect(cls, endpoints: str | Sequence[str] = "tcp/127.0.0.1:7447",
                deployment: str = "default", mode: str = "client", **kwargs: Any) -> Client:
        """A client on its own Zenoh session connected to ``endpoints``."""
        from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

        eps = [endpoints] if isinstance(endpoints, str) else list(endpoints)
        bus = ZenohBus(ZenohOptions(mode=mode, connect=eps))
        try:
            return cls(bus, deployment, own_bus=True, **kwargs)
        except Exception:
            bus.close()
            raise

    def _on_coordinator(self, _key: str, alive: bool) -> None:
        self._coordinator_gone = None if alive else time.monotonic()

    def _lost(self) -> str | None:
        gone = self._coordinator_gone
        if gone is None:
            return None
        return f"coordinator {self.coordinator!r} vanished {time.monotonic() - gone:.3f} s ago"

    def _next_id(self) -> str:
        with self._lock:
            return next(self._ids)

    def _call(self, key: str, message: Message, expected: type[Message],
              policy: RetryPolicy | None = None) -> Message:
        try:
            data = request_with_retries(self.bus, key, encode_message(message),
                                        policy or self.policy, lost=self._lost)
        except ServerLostError as exc:
            raise ServiceError("coordinator_lost", f"{exc}; the request may not have been "
                               "completed") from None
        except BusTimeoutError as exc:
            raise ServiceError("timeout", f"no reply from coordinator {self.coordinator!r} of "
                               f"deployment {self.deployment!r} ({exc}); is it running?") from None
        except RemoteError as exc:
            raise ServiceError("internal", str(exc)) from None
        except BusError as exc:
            raise ServiceError("bus", str(exc)) from None
        try:
            reply = decode_message(data, expected, self.limits)
        except ProtocolError as exc:
            raise ServiceError("protocol", str(exc)) from None
        if isinstance(reply, ErrorReply):
            raise ServiceError(reply.kind, reply.detail)
        return reply

    # -- requests --------------------------------------------------------------------------

    def wait_ready(self, timeout_s: float = 30.0, agents: int = 0) -> None:
        """Wait until the coordinator (and ``agents`` agent ids) are alive.

        Raises
        ------
        ServiceError
            With ``kind="timeout"`` if they are not alive in time.
        """

        deadline = time.monotonic() + timeout_s
        d = self.deployment
        while True:
            coord = bool(self.bus.alive(keys.alive_coordinator(d, self.coordinator), timeout=0.5))
            n = len(self.bus.alive(keys.alive_agents_prefix(d), timeout=0.5)) if agents else 0
            if coord and n >= agents:
                return
            if time.monotonic() >= deadline:
                raise ServiceError("timeout", f"after {timeout_s:g} s: coordinator "
                                   f"{self.coordinator!r} {'alive' if coord else 'not alive'}, "
                                   f"{n}/{agents} agents")
            time.sleep(0.1)

    def _await_coordinator(self, timeout_s: float) -> None:
        """Wait until the coordinator's token is alive (a process just started may not be up)."""

        deadline = time.monotonic() + timeout_s
        token = keys.alive_coordinator(self.deployment, self.coordinator)
        while not self.bus.alive(token, timeout=0.5):
            if time.monotonic() >= deadline:
                raise ServiceError("timeout", f"coordinator {self.coordinator!r} of deployment "
                                   f"{self.deployment!r} is not alive after {timeout_s:g} s; "
                                   "is it running?")
            time.sleep(0.1)

    def solve(
        self,
        problem: CoupledProblem,
        settings: ParametricSettings | None = None,
        agent_settings: AgentSettings | None = None,
        lam0: np.ndarray | None = None,
        agents: int | None = None,
        discover_timeout_s: float = 30.0,
    ) -> SolveResult:
        """Assign ``problem`` to the deployment's agents and solve it.

        Parameters
        ----------
        problem : CoupledProblem
            The problem.
        settings : ParametricSettings, optional
            Coordinator settings.
        agent_settings : AgentSettings, optional
            Local solver settings.
        lam0 : ndarray, optional
            Warm start.
        agents : int, optional
            Wait for (and use) this many agent ids.
        discover_timeout_s : float
            How long the coordinator waits for the agents.

        Returns
        -------
        SolveResult

        Raises
        ------
        ServiceError
            On refusal (invalid problem, no agents) or no reply.
        """
        req = SolveProblemRequest(
            request_id=self._next_id(), problem=problem_to_msg(problem),
            settings=settings_to_dict(settings), agent_settings=settings_to_dict(agent_settings),
            lam0=None if lam0 is None else np.asarray(lam0, dtype=float), agents=agents,
            discover_timeout_s=discover_timeout_s,
        )
        # The request's deadline bounds the whole call, the wait for the coordinator too.
        self._await_coordinator(min(discover_timeout_s, self.policy.timeout_s))
        reply = self._call(keys.coordinator_solve(self.deployment, self.coordinator), req,
                           SolveReply)
        assert isinstance(reply, SolveReply)
        self._submitted = (problem, {"settings": settings, "agent_settings": agent_settings,
                                     "agents": agents, "discover_timeout_s": discover_timeout_s})
        return self._remember(result_from_msg(reply.result))

    def _remember(self, result: SolveResult) -> SolveResult:
        if result.status == "optimal" and result.lam is not None:
            self._last_lam = np.asarray(result.lam, dtype=float)
        return result

    def update(self, updates: UpdateSpec = (), n: np.ndarray | None = None,
               warm_start: bool = True) -> SolveResult:
        """New vectors for the assigned problem, then a warm-started solve.

        Parameters
        ----------
        updates : mapping or sequence of VectorUpdate
            ``{"s0": {"f": ..., "ub": ...}, ...}`` or :class:`VectorUpdate` objects.
        n : ndarray, optional
            New coupling right-hand side.
        warm_start : bool
            Start from the previous multipliers.
        """
        if isinstance(updates, Mapping):
            ups = [VectorUpdate(name=name, **{
                k: np.asarray(v, dtype=np.int64 if k == "shift" else float)
                for k, v in fields.items()}) for name, fields in updates.items()]
        else:
            ups = list(updates)
        req = UpdateProblemRequest(request_id=self._next_id(), updates=ups,
                                   n=None if n is None else np.asarray(n, dtype=float),
                                   warm_start=warm_start)
        updated = None
        if self._submitted is not None:
            problem = self._submitted[0]
            by_name = {sub.name: sub for sub in problem.subproblems}
            for upd in ups:
                if upd.name in by_name:
                    by_name[upd.name] = apply_update(by_name[upd.name], upd)
            updated = CoupledProblem([by_name[sub.name] for sub in problem.subproblems],
                                     problem.n if n is None else np.asarray(n, dtype=float),
                                     dict(problem.meta))
        try:
            self._await_coordinator(self.policy.timeout_s)
            reply = self._call(keys.coordinator_update(self.deployment, self.coordinator), req,
                               SolveReply)
        except ServiceError as err:
            if err.kind != "not_assigned" or updated is None:
                raise
            # The coordinator does not hold the problem (it was restarted): submit it whole,
            # the agents keep what they already hold with the same content.
            assert self._submitted is not None
            options = self._submitted[1]
            result = self.solve(updated, lam0=self._last_lam if warm_start else None, **options)
            result.info["resubmitted"] = True
            return result
        assert isinstance(reply, SolveReply)
        if updated is not None:
            self._submitted = (updated, self._submitted[1])  # type: ignore[index]
        return self._remember(result_from_msg(reply.result))

    def status(self, timeout_s: float = 10.0) -> CoordinatorStatus:
        """The coordinator's status."""
        reply = self._call(keys.coordinator_status(self.deployment, self.coordinator),
                           StatusRequest(),
                           CoordinatorStatus, RetryPolicy(timeout_s=timeout_s, retries=1))
        assert isinstance(reply, CoordinatorStatus)
        return reply

    def on_progress(self, callback: Callable[[Progress], None]) -> Declaration:
        """Call ``callback(Progress)`` for every coordination round (close the result to stop)."""

        def on_sample(_key: str, payload: bytes) -> None:
            try:
                msg = decode_message(payload, Progress, self.limits)
            except ProtocolError:
                return
            if isinstance(msg, Progress):
                callback(msg)

        return self.bus.subscribe(keys.coordinator_progress(self.deployment, self.coordinator),
                                  on_sample)

    def close(self) -> None:
        """Stop watching the coordinator; close the bus if the client owns it."""
        watch, self._watch = self._watch, None
        if watch is not None:
            watch.close()
        if self.own_bus:
            self.bus.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
