"""ADMM consensus on the coupling constraint (a classic decomposition baseline).

With copies ``z_i = M_i x_i`` of each agent's coupling contribution the problem
becomes ``min sum_i J_i(x_i)  s.t.  M_i x_i = z_i,  sum_i E_i' z_i = n`` and
scaled-form ADMM iterates

    x_i <- argmin J_i(x_i) + rho/2 |M_i x_i - z_i + u_i|^2      (agents, in parallel)
    z   <- projection of (M_i x_i + u_i) onto sum_i E_i' z_i = n (row-wise averaging)
    u_i <- u_i + M_i x_i - z_i

The coupling multipliers are ``lam = rho u``. ``rho`` is adapted by residual
balancing (Boyd et al. 2011, sec. 3.4.1) every few rounds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from agents.qp.errors import AgentError
from coordinator.baselines.coupling_test import row_scales, scaled_violation
from coordinator.baselines.proximal import recentre, unsettled_message
from coordinator.infeasibility import StallWatch, certify_stalled_ascent
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport


@dataclass(frozen=True)
class AdmmSettings:
    """Settings of ADMM coordination.

    Attributes
    ----------
    tol : float
        Stop when the coupling and primal residuals of every coupling row are below
        ``tol`` times the row's scale ``1 + |n_j| + sum_i |(M_i x_i)_j|``
        (:mod:`coordinator.baselines.coupling_test`) and the dual residual (in the
        multipliers' units) below ``tol * (1 + max|lambda|)``.
    max_iterations : int
        Maximum rounds.
    rho : float
        Initial penalty.
    adapt_every : int
        Rounds between penalty updates (0 disables).
    max_prox_rounds : int
        Proximal rounds when some agent's Hessian is singular
        (:mod:`coordinator.baselines.proximal`): after each convergence the centres
        move and the iteration goes on, until no centre moves by more than
        ``tol`` (relative to ``1 + max|x|``), at most ``max_prox_rounds`` times.
    """

    tol: float = 1e-6
    max_iterations: int = 5000
    rho: float = 1.0
    adapt_every: int = 10
    max_prox_rounds: int = 100


def solve_admm(
    transport: AgentTransport,
    n: np.ndarray,
    settings: AdmmSettings | None = None,
) -> SolveResult:
    """Solve by ADMM consensus, one all-agent round per iteration.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents.
    n : (k,) ndarray
        Coupling right-hand side.
    settings : AdmmSettings, optional
        Penalty and stopping rule.

    Returns
    -------
    SolveResult
    """
    s = settings or AdmmSettings()
    n = np.asarray(n, dtype=float)
    names = transport.names
    rows = transport.rows
    counts = np.zeros(n.shape[0])
    for name in names:
        counts[rows[name]] += 1
    counts = np.maximum(counts, 1)
    rho = s.rho
    z = {name: np.zeros(rows[name].size) for name in names}
    u = {name: np.zeros(rows[name].size) for name in names}
    start = time.perf_counter()
    xs: dict[str, np.ndarray] = {}
    objective = np.nan
    coupling = np.inf
    rounds = prox_rounds = 0
    unsettled = converged = False
    total = np.zeros(n.shape[0])
    failure: AgentError | None = None
    stall = StallWatch()
    certificate = None
    support_rounds = 0
    try:
        for rounds in range(1, s.max_iterations + 1):
            points = transport.call("augmented", {nm: (z[nm] - u[nm], rho) for nm in names})
            total = -n.copy()
            v = {}
            for nm, p in points.items():
                xs[nm] = p.x
                v[nm] = p.gradient + u[nm]
                total[rows[nm]] += p.gradient
            coupling = float(np.max(np.abs(total), initial=0.0))
            scale = row_scales(n, rows, {nm: p.gradient for nm, p in points.items()})
            coupling_violation = scaled_violation(total, scale)
            objective = float(sum(p.value for p in points.values()))
            v_total = -n.copy()
            for nm in names:
                v_total[rows[nm]] += v[nm]
            correction = v_total / counts
            primal_res = primal_violation = 0.0
            dual_res = 0.0
            for nm in names:
                z_new = v[nm] - correction[rows[nm]]
                dual_res = max(dual_res, rho * float(np.max(np.abs(z_new - z[nm]), initial=0.0)))
                z[nm] = z_new
                r = points[nm].gradient - z_new
                primal_res = max(primal_res, float(np.max(np.abs(r), initial=0.0)))
                primal_violation = max(primal_violation, scaled_violation(r, scale[rows[nm]]))
                u[nm] = u[nm] + r
            lam = _multipliers(u, rho, rows, n.shape[0])
            if coupling_violation > s.tol and stall.due(coupling, lam):
                certificate, spent = certify_stalled_ascent(transport, n, (total, lam))
                support_rounds += spent
                if certificate is not None:
                    break
            # The dual residual is in the multipliers' units (rho times a change of z): its
            # test follows their size, as each coupling row's follows the row's scale
            # (against tol (1 + max|n|), a coupling scaled by 1e3 loosened it a
            # millionfold: 'optimal' 25 % off).
            dual_tol = s.tol * (1.0 + float(np.max(np.abs(lam), initial=0.0)))
            if coupling_violation <= s.tol and primal_violation <= s.tol \
                    and dual_res <= dual_tol:
                if recentre(transport, xs.values(), s.tol):
                    converged = True
                    break
                prox_rounds += 1
                if prox_rounds > s.max_prox_rounds:
                    unsettled = True
                    break
            if s.adapt_every and rounds % s.adapt_every == 0:
                factor = 1.0
                if primal_res > 10 * dual_res:
                    factor = 2.0
                elif dual_res > 10 * primal_res:
                    factor = 0.5
                if factor != 1.0:
                    rho *= factor
                    for nm in names:
                        u[nm] = u[nm] / factor
        else:
            rounds = s.max_iterations
    except AgentError as err:
        failure = err
    rounds += support_rounds
    lam = _multipliers(u, rho, rows, n.shape[0])
    if certificate is None and (failure is not None or not converged):
        # An infeasible coupling makes u grow without bound along a Farkas direction.
        certificate, spent = (None, 0) if failure is not None and failure.kind != "solver" \
            else certify_stalled_ascent(transport, n, (total, lam))
        rounds += spent
    if certificate is not None:
        return certificate.result("admm", lam, rounds, time.perf_counter() - start,
                                  {"rho": rho})
    if failure is not None:
        return SolveResult(
            method="admm", status="infeasible" if failure.kind == "infeasible" else "error",
            message=str(failure), iterations=rounds, effective_iterations=float(rounds),
            solve_time_s=time.perf_counter() - start,
        )
    message = ""
    if unsettled:
        message = unsettled_message(prox_rounds)
    elif not converged:
        message = f"ADMM stopped after {rounds} rounds"
    return SolveResult(
        method="admm",
        status="optimal" if converged else "max_iterations",
        objective=objective,
        x=[xs[nm] for nm in names],
        lam=lam,
        iterations=rounds,
        effective_iterations=float(rounds),
        solve_time_s=time.perf_counter() - start,
        coupling_residual=coupling,
        message=message,
        info={"rho": rho},
    )


def _multipliers(u: dict[str, np.ndarray], rho: float, rows: dict[str, np.ndarray],
                 k: int) -> np.ndarray:
    """The coupling multipliers ``rho u`` in the coupling rows' order."""
    lam = np.zeros(k)
    for name, rows_i in rows.items():
        lam[rows_i] = rho * u[name]
    return lam
