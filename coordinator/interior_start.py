"""The cold start of parametric coordination: a distributed primal-dual interior-point method.

From cold multipliers the exact Newton steps cross thousands of kinks of the local duals
(116 rounds on the Barcelona-size 24 h QP); path following crosses none. Each round the
agents step along the coordinator's last direction and send their blocks of the reduced
Newton system (:class:`agents.qp.interior_point.SchurBlock`); the coordinator sums them,
solves for the multipliers' direction and sends every agent its part, counted from the
multipliers its block was formed at. The multipliers reached are only a start: the
exact engine goes on from them and certifies the answer, and when this method does not
converge (an infeasible coupling, a singular local system) the engine starts where it
would have started without it. The loop talks to the agents only through the ``call``
it is given; the numerics here are pure functions of the blocks.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agents.qp.errors import AgentError
from agents.qp.interior_point import SchurBlock
from coordinator.dual_model import hessian_pattern

__all__ = ["InteriorStart", "centring_target", "interior_point_start", "reduced_direction"]

#: Error kinds of an agent's interior-point answer after which the exact engine starts
#: where it would have started without this method (other kinds end the solve).
_FALLBACK_KINDS = ("solver", "internal")
#: Regularization of the reduced system relative to its largest diagonal entry. Where the
#: coupling rows are dependent (the optimal multipliers not unique) the rounding of the
#: right-hand side in the null space of ``sum S_i`` moved the multipliers by 70 a round
#: with 1e-12 (a weakly active random instance); with 1e-8 they settle.
DUAL_REG = 1e-8
#: Rounds without the local residuals halving after which a start whose coupling residual
#: and gap meet the tolerance counts as converged.
STALL_ROUNDS = 5


@dataclass
class InteriorStart:
    """What the interior-point cold start reached.

    Attributes
    ----------
    lam : (k,) ndarray
        Multipliers for the exact engine (the start it was given unless converged).
    converged : bool
        Whether the method met its tolerance.
    rounds : int
        Rounds it took.
    message : str
        Why it stopped.
    coordinator_time_s : float
        Time of the coordinator's numerics.
    agent_wall_s : float
        Wall time of the rounds.
    """

    lam: np.ndarray
    converged: bool
    rounds: int
    message: str
    coordinator_time_s: float = 0.0
    agent_wall_s: float = 0.0


def centring_target(blocks: Mapping[str, SchurBlock], centring: float, tol: float) -> float:
    """``centring`` times the mean complementarity product of all agents (0 without pairs).

    Below a tenth of the tolerated gap (``tol`` times the total cost) the target stays
    put: the steps then only remove the residuals (pushed further, the products reached
    1e-24 and the barrier systems broke down before the rounding of the residuals did).
    """
    pairs = sum(b.pairs for b in blocks.values())
    if not pairs:
        return 0.0
    floor = 0.1 * tol * (1.0 + sum(abs(b.cost) for b in blocks.values()))
    return max(centring * sum(b.gap for b in blocks.values()), floor) / pairs


def reduced_direction(blocks: Mapping[str, SchurBlock], rows: Mapping[str, np.ndarray],
                      n: np.ndarray, lam: np.ndarray, mu: float) -> np.ndarray:
    """The multipliers' Newton direction from the agents' blocks.

    Agent ``i``'s direction for a change ``D`` of its multipliers, counted from its
    block's ``lam_i``, has coupling image ``shift_i + mu centring_i - S_i D``; with
    ``D = lam + d - lam_i`` the coupling ``sum M_i (x_i + dx_i) = n`` gives
    ``(sum S_i) d = sum (M_i x_i + shift_i + mu centring_i - S_i (lam - lam_i)) - n``.

    Parameters
    ----------
    blocks : mapping of str to SchurBlock
        Every agent's block.
    rows : mapping of str to int ndarray
        Every agent's coupling rows (the order of the summed pattern).
    n : (k,) ndarray
        Coupling right-hand side.
    lam : (k,) ndarray
        The coordinator's multipliers.
    mu : float
        Centring target.

    Returns
    -------
    (k,) ndarray
        ``d``. Rows on which no agent has curvature (their coupled variables all
        fixed) get 0.
    """
    k = n.shape[0]
    rhs = -np.asarray(n, dtype=float).copy()
    for b in blocks.values():
        r = b.rows
        rhs[r] += b.coupling + b.shift + mu * b.centring - b.hessian @ (lam[r] - b.lam)
    # The blocks summed on the fixed pattern of the rows, as the dual model sums pieces.
    S = hessian_pattern(rows, k).assemble(
        np.concatenate([blocks[name].hessian.ravel() for name in rows]))
    diag = S.diagonal()
    scale = float(np.max(diag, initial=0.0))
    flat = diag <= 1e-14 * scale if scale > 0 else np.ones(k, dtype=bool)
    # Static regularization, and a unit diagonal (zero right-hand side) on flat rows.
    reg = np.where(flat, 1.0, DUAL_REG * scale)
    rhs[flat] = 0.0
    S = (S + sp.diags(reg)).tocsc()
    try:
        d = spla.splu(S, permc_spec="MMD_AT_PLUS_A").solve(rhs)
    except RuntimeError:
        d = spla.lsqr(S, rhs, atol=1e-14, btol=1e-14)[0]
    return d


def _measures(blocks: Mapping[str, SchurBlock], n: np.ndarray) -> tuple[float, float, float]:
    """Coupling residual, total gap (each relative to its scale) and the largest local
    residual of the current iterates."""
    coupling = -np.asarray(n, dtype=float).copy()
    size = np.zeros_like(coupling)
    for b in blocks.values():
        coupling[b.rows] += b.coupling
        size[b.rows] += np.abs(b.coupling)
    scale = 1.0 + float(np.max(np.abs(n), initial=0.0)) + float(np.max(size, initial=0.0))
    gap = sum(b.gap for b in blocks.values())
    cost = sum(abs(b.cost) for b in blocks.values())
    return (float(np.max(np.abs(coupling), initial=0.0)) / scale, gap / (1.0 + cost),
            max((b.residual for b in blocks.values()), default=0.0))


def interior_point_start(
    call: Callable[[str, dict[str, tuple]], dict[str, SchurBlock]],
    rows: Mapping[str, np.ndarray],
    n: np.ndarray,
    lam0: np.ndarray,
    max_rounds: int,
    tol: float,
    centring: float,
    divergence_bound: float,
) -> InteriorStart:
    """Run the distributed interior-point method from ``lam0``.

    Parameters
    ----------
    call : callable
        ``call("interior", args)`` sends one round (per agent ``(lam, direction, mu)``)
        and returns the blocks; it counts the round.
    rows : mapping of str to int ndarray
        Every agent's coupling rows.
    n : (k,) ndarray
        Coupling right-hand side.
    lam0 : (k,) ndarray
        Starting multipliers.
    max_rounds : int
        Rounds at most.
    tol : float
        Relative tolerance of the coupling residual, of the agents' residuals and of
        the total complementarity gap (relative to the total cost).
    centring : float
        Each step aims at this times the mean complementarity product.
    divergence_bound : float
        ``max|lam|`` beyond which the method gives up (an infeasible coupling).

    Returns
    -------
    InteriorStart
    """
    lam = np.asarray(lam0, dtype=float).copy()
    d = np.zeros_like(lam)
    residuals: list[float] = []
    coordinator_s = wall_s = 0.0
    rounds = 0

    def give_up(message: str) -> InteriorStart:
        return InteriorStart(np.asarray(lam0, dtype=float).copy(), False, rounds, message,
                             coordinator_s, wall_s)

    args: dict[str, tuple] = {name: (lam[r], None, 0.0) for name, r in rows.items()}
    while True:
        t0 = time.perf_counter()
        try:
            blocks = call("interior", args)
        except AgentError as err:
            if err.kind not in _FALLBACK_KINDS:
                raise
            wall_s += time.perf_counter() - t0
            rounds += 1
            return give_up(f"agent {err.agent}: {err.detail}")
        t1 = time.perf_counter()
        wall_s += t1 - t0
        rounds += 1
        if rounds > 1:
            # The coordinator's multipliers follow the shortest dual step of the agents.
            lam = lam + min(b.dual_step for b in blocks.values()) * d
        coupling, gap, residual = _measures(blocks, n)
        if coupling <= tol and gap <= tol:
            # Nearly dependent local rows can hold a local residual above the tolerance
            # (the static regularization of the equality block keeps what the rows
            # cannot meet together): once it no longer halves in STALL_ROUNDS rounds,
            # the multipliers are as good as they get.
            residuals.append(residual)
            stalled = (len(residuals) > STALL_ROUNDS
                       and residual > 0.5 * residuals[-1 - STALL_ROUNDS])
            if residual <= tol or stalled:
                coordinator_s += time.perf_counter() - t1
                message = "converged" if residual <= tol else \
                    f"converged (local residuals stalled at {residual:.1e})"
                return InteriorStart(lam, True, rounds, message, coordinator_s, wall_s)
        else:
            residuals.clear()
        if rounds >= max_rounds:
            coordinator_s += time.perf_counter() - t1
            return give_up(f"not converged in {rounds} rounds")
        mu = centring_target(blocks, centring, tol)
        d = reduced_direction(blocks, rows, n, lam, mu)
        coordinator_s += time.perf_counter() - t1
        if not (np.all(np.isfinite(d))
                and float(np.max(np.abs(lam + d), initial=0.0)) <= divergence_bound):
            return give_up("the multipliers diverge")
        args = {name: (lam[r], lam[r] + d[r] - blocks[name].lam, mu)
                for name, r in rows.items()}
