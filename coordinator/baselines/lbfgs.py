"""Dual decomposition with L-BFGS coordination (the report's state-of-the-art baseline).

Every evaluation of the dual is one coordination round in which all agents
solve their local QP at the current prices and return value and gradient
(:meth:`agents.qp.local_agent.LocalAgent.point`). The coordinator maximizes the
concave dual with scipy's L-BFGS-B (unconstrained), stopping when every
coupling row's residual is below ``tol`` times the row's scale or when a
caller-given primal criterion holds (the report stops water-network runs at a maximum flow error of
0.01 m3/h against the centralized solution).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.optimize as so

from agents.qp.errors import AgentError
from agents.qp.piece import DualPoint
from coordinator.baselines.coupling_test import row_scales, scaled_violation
from coordinator.baselines.proximal import recentre, unsettled_message
from coordinator.infeasibility import DivergenceWatch, certify_stalled_ascent
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport

PrimalStop = Callable[[list[np.ndarray]], bool]


@dataclass(frozen=True)
class LbfgsSettings:
    """Settings of L-BFGS coordination.

    Attributes
    ----------
    tol : float
        Stop when every coupling row's residual ``|sum_i (M_i x_i)_j - n_j|`` is at
        most ``tol`` times its scale ``1 + |n_j| + sum_i |(M_i x_i)_j|``
        (:mod:`coordinator.baselines.coupling_test`).
    max_iterations : int
        Maximum coordination rounds (dual evaluations).
    memory : int
        L-BFGS memory.
    max_prox_rounds : int
        Proximal rounds when some agent's Hessian is singular
        (:mod:`coordinator.baselines.proximal`): the run is restarted from its
        multipliers after each move of the centres, until no centre moves by more
        than ``tol`` (relative to ``1 + max|x|``), at most ``max_prox_rounds`` times.
    max_restarts : int
        Restarts from the best multipliers, with an empty memory, when L-BFGS-B
        stops on its own short of the tolerance (its line search stalls at the
        dual's kinks), for as long as each restart lowers the worst row's residual.
    """

    tol: float = 1e-6
    max_iterations: int = 5000
    memory: int = 20
    max_prox_rounds: int = 100
    max_restarts: int = 10


class _StopError(Exception):
    """Raised inside the objective to end scipy's loop on our own stopping rule."""


def solve_lbfgs(
    transport: AgentTransport,
    n: np.ndarray,
    settings: LbfgsSettings | None = None,
    lam0: np.ndarray | None = None,
    primal_stop: PrimalStop | None = None,
) -> SolveResult:
    """Maximize the dual with L-BFGS, one all-agent round per evaluation.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents.
    n : (k,) ndarray
        Coupling right-hand side.
    settings : LbfgsSettings, optional
        Stopping rule and memory.
    lam0 : ndarray, optional
        Warm start.
    primal_stop : callable, optional
        Extra stopping rule on the per-subproblem primal points.

    Returns
    -------
    SolveResult
        ``x`` are the local minimizers at the last prices (feasible locally,
        coupling satisfied only up to ``coupling_residual``).
    """
    s = settings or LbfgsSettings()
    n = np.asarray(n, dtype=float)
    names = transport.names
    rows = transport.rows
    state: dict = {"rounds": 0, "points": None, "lam": np.zeros_like(n), "residual": np.inf,
                   "violation": np.inf}
    start = time.perf_counter()
    divergence = DivergenceWatch()

    def negative_dual(lam: np.ndarray) -> tuple[float, np.ndarray]:
        if state["rounds"] >= s.max_iterations:
            raise _StopError
        points: dict[str, DualPoint] = transport.call(
            "point", {name: (lam[rows[name]],) for name in names}
        )
        state["rounds"] += 1
        value = -float(lam @ n)
        grad = -n.copy()
        for name, p in points.items():
            value += p.value
            grad[rows[name]] += p.gradient
        residual = float(np.max(np.abs(grad), initial=0.0))
        violation = scaled_violation(
            grad, row_scales(n, rows, {name: p.gradient for name, p in points.items()}))
        state["last"] = (lam.copy(), grad)
        if divergence.due(lam):
            certified = _certified(transport, n, state, start)
            if certified is not None:
                state["certified"] = certified
                raise _StopError
        if violation < state["violation"] or primal_stop is not None:
            state.update(points=points, lam=lam.copy(), residual=residual, violation=violation)
        xs = [points[name].x for name in names]
        if violation <= s.tol or (primal_stop is not None and primal_stop(xs)):
            state.update(points=points, lam=lam.copy(), residual=residual, violation=violation,
                         converged=True)
            raise _StopError
        return -value, -grad

    x0 = np.zeros_like(n) if lam0 is None else np.asarray(lam0, dtype=float)
    message = ""
    try:
        for prox_round in range(s.max_prox_rounds + 1):
            message = _run_with_restarts(negative_dual, x0, s, state)
            if not state.get("converged", False):
                break
            if recentre(transport, (p.x for p in state["points"].values()), s.tol):
                break
            if prox_round == s.max_prox_rounds:
                state["converged"] = False
                message = unsettled_message(prox_round + 1)
                break
            # The solutions of the re-centred problem: the last round's are stale.
            x0 = state["lam"].copy()
            state.update(converged=False, residual=np.inf, violation=np.inf)
    except AgentError as err:
        status = "infeasible" if err.kind == "infeasible" else "error"
        certified = _certified(transport, n, state, start) if err.kind == "solver" else None
        return certified or SolveResult(
            method="lbfgs", status=status, message=str(err), iterations=state["rounds"],
            effective_iterations=float(state["rounds"]), solve_time_s=time.perf_counter() - start,
        )
    if "certified" in state:
        return state["certified"]
    points = state["points"]
    converged = state.get("converged", False)
    if not converged:
        certified = _certified(transport, n, state, start)
        if certified is not None:
            return certified
    xs = [points[name].x for name in names] if points else []
    objective = None
    if points:
        lam_best = state["lam"]
        objective = float(
            sum(_local_objective(lam_best[rows[name]], p) for name, p in points.items())
        )
    return SolveResult(
        method="lbfgs",
        status="optimal" if converged else "max_iterations",
        objective=objective,
        x=xs,
        lam=state["lam"],
        iterations=state["rounds"],
        effective_iterations=float(state["rounds"]),
        solve_time_s=time.perf_counter() - start,
        coupling_residual=state["residual"],
        message="" if converged else (message or "iteration limit reached"),
    )


def _certified(transport: AgentTransport, n: np.ndarray, state: dict,
               start: float) -> SolveResult | None:
    """The infeasible result when the last multipliers or gradient are a Farkas direction."""
    if "last" not in state:
        return None
    lam, grad = state["last"]
    certificate, rounds = certify_stalled_ascent(transport, n, (grad, lam))
    state["rounds"] += rounds
    if certificate is None:
        return None
    return certificate.result("lbfgs", lam, state["rounds"], time.perf_counter() - start)


def _run_lbfgs(negative_dual: Callable[[np.ndarray], tuple[float, np.ndarray]],
               x0: np.ndarray, s: LbfgsSettings) -> str:
    """One L-BFGS-B run from ``x0``; its message when it stops on its own."""
    try:
        res = so.minimize(
            negative_dual,
            x0,
            jac=True,
            method="L-BFGS-B",
            options={
                "maxcor": s.memory,
                "gtol": 0.0,
                "ftol": 0.0,
                "maxiter": s.max_iterations,
                "maxfun": s.max_iterations,
            },
        )
    except _StopError:
        return ""
    return f"L-BFGS-B stopped: {res.message}"


def _run_with_restarts(negative_dual: Callable[[np.ndarray], tuple[float, np.ndarray]],
                       x0: np.ndarray, s: LbfgsSettings, state: dict) -> str:
    """L-BFGS-B from ``x0``, restarted from the best multipliers while that helps."""
    message = _run_lbfgs(negative_dual, x0, s)
    for _ in range(s.max_restarts):
        if not message:
            break
        before = state["violation"]
        message = _run_lbfgs(negative_dual, state["lam"].copy(), s)
        if state["violation"] >= before:
            break
    return message


def _local_objective(lam: np.ndarray, point: DualPoint) -> float:
    # J_i(x) = g_i(lam) - lam' M_i x, recovered from what the agent sent; a regularized
    # agent's value adds eps/2 |x - x_c|^2, which the settled proximal rounds make vanish.
    return float(point.value - lam @ point.gradient)
