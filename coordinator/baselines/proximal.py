"""Proximal-point rounds of the gradient baselines (L-BFGS, ADMM).

An agent with a singular Hessian adds ``eps/2 |x - x_c|^2`` to its cost
(:mod:`agents.qp.local_agent`), so a baseline that converges has solved the
regularized problem, not the user's. Moving every centre to its agent's last
solution and converging again, until no centre moves, ends at a minimizer of the
original problem (a proximal-point method); the parametric coordinator does the
same in its own loop.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from coordinator.transport import AgentTransport


def recentre(transport: AgentTransport, xs: Iterable[np.ndarray], prox_tol: float) -> bool:
    """Move the agents' proximal centres to their last solutions.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents (one ``recenter`` round).
    xs : iterable of ndarray
        The agents' last solutions, for the scale of the test.
    prox_tol : float
        Largest centre move, relative to ``1 + max|x|``, that counts as settled.

    Returns
    -------
    bool
        Whether no centre moved by more than ``prox_tol * (1 + max|x|)``: the last
        solutions then solve the original problem (always true when no agent is
        regularized).
    """
    moves = transport.call("recenter", {name: () for name in transport.names})
    x_scale = 1.0 + max((float(np.max(np.abs(x), initial=0.0)) for x in xs), default=0.0)
    return max(moves.values(), default=0.0) <= prox_tol * x_scale


def unsettled_message(rounds: int) -> str:
    """The message of a baseline whose proximal rounds ran out."""
    return (f"proximal rounds did not settle after {rounds}: the agents with singular "
            "Hessians keep moving (the cost may have no lower bound)")
