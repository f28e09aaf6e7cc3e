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
from agents.qp.piece import DualPiece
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
#: The agents' local residuals at the hand-over may be this many times the tolerance:
#: the start hands over multipliers, and the iterates whose residuals these are are
#: dropped. On the cold Barcelona-size 24 h QP the coupling and the gap met 1e-5 a
#: round before the slowest agent's residual (1.4e-4): 15 rounds in all with 100 (or
#: none), 16 with 1 or 10; five other water QPs and 120 random ones the same with each.
LOCAL_RESIDUAL_FACTOR = 100.0
#: With the gap of a round's blocks within this many times the tolerance, the
#: next round also asks each agent for its exact piece at the multipliers of the full
#: step: if those blocks end the start, the exact engine needs no piece round of its own.
#: On six cold water QPs (31 agents) 35 pieces were asked for and every start saved its
#: round; with the largest of the three measures within 10 tolerances instead, the
#: coupling residual, which a full step removes at once, kept three of them from it.
PIECES_AHEAD = 10.0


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
    pieces : dict of str to DualPiece, optional
        Every agent's exact piece at ``lam``, answered with the last blocks (the engine's
        first piece round, ahead); ``None`` when the last round did not ask for them.
    """

    lam: np.ndarray
    converged: bool
    rounds: int
    message: str
    coordinator_time_s: float = 0.0
    agent_wall_s: float = 0.0
    pieces: dict[str, DualPiece] | None = None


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
        ``call("interior", args)`` sends one round (per agent ``(lam, direction, mu)``,
        with ``piece_at`` appended when the round asks for pieces ahead) and returns the
        blocks; it counts the round.
    rows : mapping of str to int ndarray
        Every agent's coupling rows.
    n : (k,) ndarray
        Coupling right-hand side.
    lam0 : (k,) ndarray
        Starting multipliers.
    max_rounds : int
        Rounds at most.
    tol : float
        Relative tolerance of the coupling residual and of the total complementarity gap
        (relative to the total cost); the agents' residuals may be
        ``LOCAL_RESIDUAL_FACTOR`` times as large.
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
    # The multipliers of the full step whose pieces the last round asked for.
    target: np.ndarray | None = None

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
            if residual <= LOCAL_RESIDUAL_FACTOR * tol or stalled:
                coordinator_s += time.perf_counter() - t1
                message = "converged" if residual <= LOCAL_RESIDUAL_FACTOR * tol else \
                    f"converged (local residuals stalled at {residual:.1e})"
                pieces = None
                if target is not None and all(b.piece is not None for b in blocks.values()):
                    lam, pieces = target, {name: b.piece for name, b in blocks.items()}
                return InteriorStart(lam, True, rounds, message, coordinator_s, wall_s,
                                     pieces)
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
        target = lam + d if gap <= PIECES_AHEAD * tol else None
        args = {name: (lam[r], lam[r] + d[r] - blocks[name].lam, mu)
                + (() if target is None else (target[r],)) for name, r in rows.items()}
