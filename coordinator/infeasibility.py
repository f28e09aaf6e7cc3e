"""Farkas certificates of infeasible coupling from the agents' support values.

With ``h_i(y) = min {y' M_i x : x in C_i}`` (each agent's support value,
method ``support``), a direction ``y`` with ``sum_i h_i(y) > y'n`` shows that
no ``x`` meets ``sum_i M_i x_i = n``: for every locally feasible ``x``,
``y' sum_i M_i x_i >= sum_i h_i(y) > y'n``. A dual ascent on an infeasible
problem diverges along such a ``y``, so its multipliers and its coupling
residual are the candidates every coordination method tries.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from agents.qp.errors import AgentError
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport

_MARGIN = 1e-9


@dataclass(frozen=True)
class FarkasCertificate:
    """A direction proving the coupling constraints infeasible.

    Attributes
    ----------
    direction : (k,) ndarray
        ``y``, scaled to ``max|y| = 1``.
    support_sum : float
        ``sum_i min {y' M_i x : x in C_i}``.
    target : float
        ``y'n``, below ``support_sum``.
    """

    direction: np.ndarray
    support_sum: float
    target: float

    def message(self) -> str:
        """The sentence a solve result carries for this certificate."""
        return ("the coupling constraints cannot be met: for the direction y in "
                f"info['farkas_direction'], sum_i min y'M_i x_i = {self.support_sum:.6g} > "
                f"y'n = {self.target:.6g}")

    def result(self, method: str, lam: np.ndarray, rounds: int, solve_time_s: float,
               info: dict[str, Any] | None = None) -> SolveResult:
        """The ``infeasible`` result of a baseline (one round per agent answer set).

        Parameters
        ----------
        method : str
            The method's name.
        lam : (k,) ndarray
            The multipliers the ascent reached.
        rounds : int
            Coordination rounds, the certificate's included.
        solve_time_s : float
            Time of the whole solve.
        info : dict, optional
            More of the method's details; ``farkas_direction`` is added.
        """
        return SolveResult(method=method, status="infeasible", message=self.message(), lam=lam,
                           iterations=rounds, effective_iterations=float(rounds),
                           solve_time_s=solve_time_s,
                           info={**(info or {}), "farkas_direction": self.direction})


def farkas_certificate(transport: AgentTransport, n: np.ndarray,
                       candidates: Iterable[np.ndarray]) -> tuple[FarkasCertificate | None, int]:
    """Try each candidate direction until the agents' support values prove infeasibility.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents (one ``support`` round per nonzero candidate tried).
    n : (k,) ndarray
        Coupling right-hand side.
    candidates : iterable of (k,) ndarray
        Directions to try, in order (zero and non-finite ones are skipped).

    Returns
    -------
    certificate : FarkasCertificate or None
        The first candidate that proves infeasibility, if any.
    rounds : int
        The ``support`` rounds spent.
    """
    rows = transport.rows
    rounds = 0
    for y in candidates:
        y = np.asarray(y, dtype=float)
        norm = float(np.max(np.abs(y), initial=0.0))
        if norm == 0.0 or not np.isfinite(norm):
            continue
        y = y / norm
        values = transport.call("support", {name: (y[rows[name]],) for name in transport.names})
        rounds += 1
        total = float(sum(values.values()))
        target = float(y @ n)
        scale = 1.0 + abs(target) + float(sum(abs(v) for v in values.values()))
        if np.isfinite(total) and total > target + _MARGIN * scale:
            return FarkasCertificate(direction=y, support_sum=total, target=target), rounds
    return None, rounds


def certify_stalled_ascent(transport: AgentTransport, n: np.ndarray,
                           candidates: Iterable[np.ndarray]
                           ) -> tuple[FarkasCertificate | None, int]:
    """:func:`farkas_certificate` for a baseline that ended without an optimum.

    The baselines end on an infeasible problem by running out of rounds or by an
    agent's failure at huge multipliers; the certificate then tells infeasibility
    apart from a slow or failed solve. An agent that cannot answer the ``support``
    round leaves the ending as it was (``None``).

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents.
    n : (k,) ndarray
        Coupling right-hand side.
    candidates : iterable of (k,) ndarray
        The last multipliers and coupling residual of the ascent.

    Returns
    -------
    certificate : FarkasCertificate or None
    rounds : int
        The ``support`` rounds spent (counted also when an agent failed).
    """
    spent = 0
    for y in candidates:
        try:
            certificate, rounds = farkas_certificate(transport, n, (y,))
        except AgentError:
            return None, spent + 1
        spent += rounds
        if certificate is not None:
            return certificate, spent
    return None, spent


class DivergenceWatch:
    """When the multipliers of a dual ascent grow past a bound: time for a certificate.

    Large multipliers alone prove nothing (a cost of 1e12 per unit of a coupled flow
    gives multipliers of that size), so each certificate request that does not prove
    infeasibility raises the bound a thousandfold.

    Parameters
    ----------
    bound : float
        First ``max|lambda|`` that calls for a certificate.
    """

    GROWTH = 1e3

    def __init__(self, bound: float = 1e12) -> None:
        self.bound = bound

    def due(self, lam: np.ndarray) -> bool:
        """Whether ``lam`` passed the bound (which then grows)."""
        if not float(np.max(np.abs(lam), initial=0.0)) > self.bound:
            return False
        self.bound *= self.GROWTH
        return True


class StallWatch:
    """When a coupling residual stalls while the multipliers grow: time for a certificate.

    On an infeasible coupling ADMM's residual tends to the smallest infeasibility,
    not to zero, while its multipliers grow linearly; on a feasible one that
    converges slowly the multipliers settle. The checks come at rounds ``first``,
    ``2 first``, ``4 first``, ... (a certificate round costs an LP per agent), and one
    is due when since the last check the residual fell by less than 1 % and the
    multipliers grew by half.

    Parameters
    ----------
    first : int
        Round of the first check.
    """

    def __init__(self, first: int = 50) -> None:
        self._next = first
        self._rounds = 0
        self._residual = np.inf
        self._size = np.inf

    def due(self, residual: float, lam: np.ndarray) -> bool:
        """Whether this round's ``residual`` and multipliers call for a certificate."""
        self._rounds += 1
        if self._rounds < self._next:
            return False
        self._next *= 2
        size = float(np.max(np.abs(lam), initial=0.0))
        due = residual > 0.99 * self._residual and size > 1.5 * self._size
        self._residual, self._size = residual, size
        return due
