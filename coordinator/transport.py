"""The one interface through which coordinators talk to local agents.

A coordinator never touches a subproblem: it sends per-agent arguments (the
lambda components an agent touches, and so on) and receives what the agents
return (:class:`agents.qp.piece.DualPiece`, :class:`agents.qp.piece.DualPoint`,
:class:`agents.qp.piece.PrimalReport`). Three implementations share this
interface:

* :class:`InProcessTransport` - agents are objects in this process (the
  reference for every other transport);
* :class:`ProcessPoolTransport` - agents live in worker processes of a pool;
* ``coordinator.bus_transport.BusTransport`` - agents are processes on a Zenoh bus.

Methods an agent serves (the ``method`` argument of :meth:`AgentTransport.call`):

``"piece"``     args ``(lam, commit)``   -> DualPiece   (parametric coordination)
``"trace"``     args ``(d, t_end, commit, max_changes, slope_rest, extend)`` -> DualTrace
                (homotopy along a ray; ``extend``: continue the last ray)
``"update"``    args ``(vectors,)``      -> None        (new f, b, beq, lb, ub in place)
``"point"``     args ``(lam,)``          -> DualPoint   (gradient coordination)
``"augmented"`` args ``(target, rho)``   -> DualPoint   (ADMM: min J + rho/2 |M x - target|^2)
``"primal"``    args ``(lam, commit)``   -> PrimalReport
``"recenter"``  args ``()``              -> float       (proximal step: max |x - old centre|)
``"support"``   args ``(y,)``            -> float       (min y'M x over the local set)
``"ray"``       args ``(d,)``            -> float       (violation of d as a recession ray)
``"interior"``  args ``(lam, direction, mu[, piece_at])`` -> SchurBlock (interior-point
                cold start; with ``piece_at`` also the exact piece there)
"""

from __future__ import annotations

import multiprocessing as mp
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

import numpy as np

from agents.qp.errors import AgentError
from agents.qp.local_agent import AgentSettings, LocalAgent
from protocol.problem import CoupledProblem, Subproblem

AGENT_METHODS = ("piece", "trace", "update", "point", "augmented", "primal", "recenter",
                 "support", "ray", "interior")

__all__ = [
    "AGENT_METHODS",
    "AgentError",
    "AgentTransport",
    "InProcessTransport",
    "ProcessPoolTransport",
]


class AgentTransport(ABC):
    """Request/reply channel from a coordinator to a fixed set of agents."""

    @property
    @abstractmethod
    def names(self) -> list[str]:
        """Agent names, in the order of the problem's subproblems."""

    @property
    @abstractmethod
    def rows(self) -> dict[str, np.ndarray]:
        """Global coupling rows touched by each agent."""

    @abstractmethod
    def call(self, method: str, args: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
        """Call ``method`` on the named agents (all in parallel where possible).

        Parameters
        ----------
        method : str
            One of :data:`AGENT_METHODS`.
        args : mapping
            Agent name -> positional arguments for that agent.

        Returns
        -------
        dict
            Agent name -> result.

        Raises
        ------
        AgentError
            If any agent fails; the first failure is raised.
        """

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release resources (processes, sessions)."""

    def __enter__(self) -> AgentTransport:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _dispatch(agent: LocalAgent, method: str, args: Sequence[Any]) -> Any:
    if method not in AGENT_METHODS:
        raise AgentError(agent.name, "protocol", f"unknown method {method!r}")
    try:
        if method == "update":
            (vectors,) = args
            return agent.update_vectors(**vectors)
        return getattr(agent, method)(*args)
    except AgentError:
        raise
    except Exception as err:  # as an agent process answers it over the bus: an error reply
        raise AgentError(agent.name, "internal", f"{type(err).__name__}: {err}") from err


class InProcessTransport(AgentTransport):
    """Agents as plain objects in this process, called one after another.

    Parameters
    ----------
    problem : CoupledProblem
        The problem whose subproblems become agents.
    settings : AgentSettings, optional
        Local solver settings shared by all agents.
    """

    def __init__(self, problem: CoupledProblem, settings: AgentSettings | None = None) -> None:
        self._agents = {s.name: LocalAgent(s, settings) for s in problem.subproblems}

    @property
    def names(self) -> list[str]:
        return list(self._agents)

    @property
    def rows(self) -> dict[str, np.ndarray]:
        return {name: agent.rows for name, agent in self._agents.items()}

    def agent(self, name: str) -> LocalAgent:
        """The agent object named ``name`` (in-process only)."""
        return self._agents[name]

    def call(self, method: str, args: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
        return {name: _dispatch(self._agents[name], method, a) for name, a in args.items()}


# Worker-process state of ProcessPoolTransport: each worker holds the agents it was given.
_WORKER_AGENTS: dict[str, LocalAgent] = {}


def _worker_init(subproblems: list[Subproblem], settings: AgentSettings | None) -> None:
    _WORKER_AGENTS.clear()
    for s in subproblems:
        _WORKER_AGENTS[s.name] = LocalAgent(s, settings)


def _worker_call(method: str, batch: list[tuple[str, Sequence[Any]]]) -> list[tuple[str, Any]]:
    out = []
    for name, a in batch:
        try:
            out.append((name, _dispatch(_WORKER_AGENTS[name], method, a)))
        except AgentError as err:
            out.append((name, err))
    return out


class ProcessPoolTransport(AgentTransport):
    """Agents spread over worker processes; each worker owns a fixed group of agents.

    Agents keep their warm-start state because a worker always serves the
    same agents (one single-worker executor per group, started with ``spawn``).

    Parameters
    ----------
    problem : CoupledProblem
        The problem whose subproblems become agents.
    workers : int
        Number of worker processes.
    settings : AgentSettings, optional
        Local solver settings.
    """

    def __init__(
        self, problem: CoupledProblem, workers: int = 2, settings: AgentSettings | None = None
    ) -> None:
        subs = problem.subproblems
        workers = max(1, min(workers, len(subs)))
        groups = [subs[w::workers] for w in range(workers)]
        ctx = mp.get_context("spawn")
        self._names = [s.name for s in subs]
        self._rows = {s.name: s.touched_rows() for s in subs}
        self._owner = {s.name: w for w, g in enumerate(groups) for s in g}
        self._pools = [
            ProcessPoolExecutor(1, mp_context=ctx, initializer=_worker_init, initargs=(g, settings))
            for g in groups
        ]

    @property
    def names(self) -> list[str]:
        return list(self._names)

    @property
    def rows(self) -> dict[str, np.ndarray]:
        return dict(self._rows)

    def call(self, method: str, args: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
        batches: dict[int, list[tuple[str, Sequence[Any]]]] = {}
        for name, a in args.items():
            batches.setdefault(self._owner[name], []).append((name, a))
        futures = [self._pools[w].submit(_worker_call, method, b) for w, b in batches.items()]
        results: dict[str, Any] = {}
        for fut in futures:
            for name, value in fut.result():
                if isinstance(value, AgentError):
                    raise value
                results[name] = value
        return results

    def close(self) -> None:
        for pool in self._pools:
            pool.shutdown(wait=True, cancel_futures=True)
        self._pools = []
