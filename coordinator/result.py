"""The result every solve method returns, and its JSON form for the CLI."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

STATUSES = ("optimal", "infeasible", "unbounded", "max_iterations", "error")


@dataclass
class SolveResult:
    """Outcome of one solve by any method.

    Attributes
    ----------
    method : str
        ``parametric``, ``lbfgs``, ``admm`` or ``centralized`` (with solver in ``info``).
    status : str
        One of :data:`STATUSES`.
    objective : float or None
        Primal objective ``sum_i J_i(x_i)``.
    x : list of ndarray
        Primal solution per subproblem (empty when unavailable).
    lam : ndarray or None
        Coupling multipliers.
    iterations : int
        Coordination rounds (for centralized: the solver's own iterations).
    effective_iterations : float
        Sum over rounds of the fraction of agents that were re-solved.
    solve_time_s : float
        Wall time of the solve.
    coupling_residual : float
        ``max |sum_i M_i x_i - n|``.
    message : str
        Explanation when not optimal (and notes otherwise).
    info : dict
        Method-specific extras (certificate, per-iteration trace, timings).
    """

    method: str
    status: str
    objective: float | None = None
    x: list[np.ndarray] = field(default_factory=list)
    lam: np.ndarray | None = None
    iterations: int = 0
    effective_iterations: float = 0.0
    solve_time_s: float = 0.0
    coupling_residual: float = float("nan")
    message: str = ""
    info: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict with the fields the CLI promises (``message`` only when not optimal)."""
        out: dict[str, Any] = {
            "method": self.method,
            "status": self.status,
            "objective": _finite_or_none(self.objective),
            "x": [np.asarray(x, dtype=float).tolist() for x in self.x],
            "lambda": None if self.lam is None else np.asarray(self.lam, dtype=float).tolist(),
            "iterations": int(self.iterations),
            "effective_iterations": float(self.effective_iterations),
            "solve_time_s": float(self.solve_time_s),
            "coupling_residual": _finite_or_none(self.coupling_residual),
        }
        if self.status != "optimal" or self.message:
            out["message"] = self.message
        if self.info.get("placement"):
            out["placement"] = self.info["placement"]
        if self.info.get("recoveries"):
            out["recoveries"] = self.info["recoveries"]
        if self.info.get("rolled_forward"):
            out["rolled_forward"] = self.info["rolled_forward"]
        if self.info.get("interior_rounds"):
            out["interior_start"] = {"rounds": int(self.info["interior_rounds"]),
                                     "converged": bool(self.info["interior_converged"]),
                                     "message": str(self.info["interior_message"]),
                                     "after_stall": bool(self.info.get("stall_restart"))}
        cert = self.info.get("certificate")
        if cert is not None:
            out["certificate"] = {k: _finite_or_none(v) for k, v in cert.items()}
        return out


def _finite_or_none(value: float | None) -> float | None:
    if value is None:
        return None
    value = float(value)
    return value if np.isfinite(value) else None
