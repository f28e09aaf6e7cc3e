"""The baselines' coupling test: every coupling row against its own scale.

A single tolerance ``tol (1 + max|n|)`` lets a row whose entries are a thousand
times smaller than the largest right-hand side stop far from feasible in its own
units (an L-BFGS run stopped "optimal" 0.14 % below the optimum so). Each row ``j``
is judged against ``1 + |n_j| + sum_i |(M_i x_i)_j|``, the size of the terms it
sums, which the coordinator knows from the agents' answers alone.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def row_scales(n: np.ndarray, rows: Mapping[str, np.ndarray],
               contributions: Mapping[str, np.ndarray]) -> np.ndarray:
    """Scale of each coupling row: ``1 + |n_j| + sum_i |(M_i x_i)_j|``.

    Parameters
    ----------
    n : (k,) ndarray
        Coupling right-hand side.
    rows : mapping of str to int ndarray
        The global coupling rows of each agent (each row once per agent).
    contributions : mapping of str to ndarray
        Each agent's ``M_i x_i`` on its rows.

    Returns
    -------
    (k,) ndarray
        Positive scales, at least 1.
    """
    scale = 1.0 + np.abs(np.asarray(n, dtype=float))
    for name, contribution in contributions.items():
        scale[rows[name]] += np.abs(contribution)
    return scale


def scaled_violation(residual: np.ndarray, scale: np.ndarray) -> float:
    """Largest ``|residual_j| / scale_j`` (0 for no rows).

    Parameters
    ----------
    residual : (k,) ndarray
        A residual per coupling row (or per row of one agent).
    scale : (k,) ndarray
        The rows' scales, from :func:`row_scales`.

    Returns
    -------
    float
    """
    return float(np.max(np.abs(residual) / scale, initial=0.0))
