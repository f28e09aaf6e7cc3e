"""PIQP's stopping tolerances set in one place (the agents' proposals and the baselines)."""

from __future__ import annotations

from typing import Any

__all__ = ["set_piqp_tolerance"]

#: The settings that make up PIQP's stopping test: primal and dual residuals, and the
#: duality gap, each absolute and relative.
_TOLERANCES = ("eps_abs", "eps_rel", "eps_duality_gap_abs", "eps_duality_gap_rel")


def set_piqp_tolerance(settings: Any, tol: float) -> None:
    """Set every stopping tolerance of a PIQP solver's ``settings`` to ``tol``.

    Parameters
    ----------
    settings : piqp settings object
        ``solver.settings`` of a ``piqp.SparseSolver`` or ``piqp.DenseSolver``.
    tol : float
        Absolute and relative tolerance of the residuals and of the duality gap.
    """
    for attr in _TOLERANCES:
        setattr(settings, attr, tol)
