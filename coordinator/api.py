"""One call to solve a coupled problem with any method: validation, transport, dispatch."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from agents.qp.local_agent import AgentSettings
from coordinator.baselines.admm import AdmmSettings, solve_admm
from coordinator.baselines.centralized import solve_centralized
from coordinator.baselines.lbfgs import LbfgsSettings, solve_lbfgs
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport, InProcessTransport, ProcessPoolTransport
from protocol.problem import CoupledProblem
from protocol.validation import validate_problem

METHODS = ("parametric", "lbfgs", "admm", "centralized")
CENTRALIZED_SOLVERS = ("piqp", "proxsuite", "clarabel")


def make_transport(
    problem: CoupledProblem,
    workers: int = 1,
    settings: AgentSettings | None = None,
) -> AgentTransport:
    """In-process agents (``workers <= 1``) or a pool of ``workers`` agent processes."""
    if workers <= 1:
        return InProcessTransport(problem, settings)
    return ProcessPoolTransport(problem, workers, settings)


def solve(
    problem: CoupledProblem,
    method: str = "parametric",
    *,
    workers: int = 1,
    tol: float = 1e-6,
    solver: str = "piqp",
    max_iterations: int | None = None,
    lam0: np.ndarray | None = None,
    progress: Callable[[dict[str, Any]], None] | None = None,
    validate: bool = True,
    cold_start: str = "none",
) -> SolveResult:
    """Validate ``problem`` and solve it with ``method``.

    Parameters
    ----------
    problem : CoupledProblem
        The decomposable QP.
    method : str
        ``parametric`` (exact), ``lbfgs``, ``admm`` or ``centralized``.
    workers : int
        Agent processes for the distributed methods (1: agents in this process).
    tol : float
        Coupling-residual tolerance of the iterative baselines, each row against its
        scale ``1 + |n_j| + sum_i |(M_i x_i)_j|``; the parametric method is exact
        and ignores it.
    solver : str
        Centralized solver: ``piqp``, ``proxsuite`` or ``clarabel``.
    max_iterations : int, optional
        Round limit of the distributed methods; the centralized solver's iteration limit.
    lam0 : ndarray, optional
        Warm start of the coupling multipliers (parametric, lbfgs).
    progress : callable, optional
        Per-round progress callback (parametric).
    validate : bool
        Check the problem first (raises :class:`protocol.validation.ProblemError`).
    cold_start : {"none", "interior_point"}
        Start of the parametric method without ``lam0``
        (:class:`coordinator.parametric.ParametricSettings`).

    Returns
    -------
    SolveResult
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if validate:
        validate_problem(problem)
    if method == "centralized":
        if solver not in CENTRALIZED_SOLVERS:
            raise ValueError(
                f"unknown solver {solver!r}; choose one of {', '.join(CENTRALIZED_SOLVERS)}"
            )
        limit = {} if max_iterations is None else {"max_iter": max_iterations}
        return solve_centralized(problem, solver=solver, **limit)
    limit = {} if max_iterations is None else {"max_iterations": max_iterations}
    with make_transport(problem, workers) as transport:
        if method == "parametric":
            return solve_parametric(
                transport, problem.n, ParametricSettings(cold_start=cold_start, **limit),
                lam0=lam0, progress=progress
            )
        if method == "lbfgs":
            return solve_lbfgs(transport, problem.n, LbfgsSettings(tol=tol, **limit), lam0=lam0)
        return solve_admm(transport, problem.n, AdmmSettings(tol=tol, **limit))
