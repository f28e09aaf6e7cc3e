"""The coordinator's model of the dual: the pieces agents sent, summed (report eqs. 74-75).

Pure numerics. The model keeps a few recent pieces per agent; at any lambda it
uses, per agent, the newest piece whose region contains that lambda, and it
reports which agents have none (those must be re-solved).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agents.piece import DualPiece

# Above this many coupling rows the dual Hessian is assembled and factorized sparse.
SPARSE_THRESHOLD = 300


class DualModel:
    """Sum of local dual pieces minus ``lam' n``.

    Parameters
    ----------
    rows : mapping of str to int ndarray
        Coupling rows touched by each agent.
    n : (k,) ndarray
        Coupling right-hand side.
    region_tol : float
        Scaled tolerance of region membership.
    cache_size : int
        Pieces remembered per agent.
    """

    def __init__(
        self,
        rows: Mapping[str, np.ndarray],
        n: np.ndarray,
        region_tol: float = 1e-9,
        cache_size: int = 3,
    ) -> None:
        self.rows = {name: np.asarray(r, dtype=int) for name, r in rows.items()}
        self.n = np.asarray(n, dtype=float)
        self.k = self.n.shape[0]
        self.region_tol = region_tol
        self.cache_size = cache_size
        self._cache: dict[str, list[DualPiece]] = {name: [] for name in self.rows}

    def clear(self) -> None:
        """Forget all pieces (after the agents' problems changed)."""
        for pieces in self._cache.values():
            pieces.clear()

    def add(self, piece: DualPiece) -> None:
        """Remember a piece an agent sent."""
        cache = self._cache[piece.agent]
        cache.insert(0, piece)
        del cache[self.cache_size :]

    def newest(self, name: str) -> DualPiece:
        """The most recent piece of agent ``name``."""
        return self._cache[name][0]

    def piece_at(self, name: str, lam: np.ndarray) -> DualPiece | None:
        """Newest piece of agent ``name`` whose region contains ``lam`` (global coordinates)."""
        local = lam[self.rows[name]]
        for piece in self._cache[name]:
            if piece.contains(local, self.region_tol):
                return piece
        return None

    def pieces_at(self, lam: np.ndarray) -> tuple[dict[str, DualPiece], list[str]]:
        """Valid pieces at ``lam`` and the names of agents without one."""
        valid: dict[str, DualPiece] = {}
        missing: list[str] = []
        for name in self.rows:
            piece = self.piece_at(name, lam)
            if piece is None:
                missing.append(name)
            else:
                valid[name] = piece
        return valid, missing

    def value(self, pieces: Mapping[str, DualPiece], lam: np.ndarray) -> float:
        """Dual value ``sum_i g_i(lam) - lam'n``."""
        total = -float(lam @ self.n)
        for name, piece in pieces.items():
            total += piece.value(lam[self.rows[name]])
        return total

    def gradient(self, pieces: Mapping[str, DualPiece], lam: np.ndarray) -> np.ndarray:
        """Dual gradient ``sum_i M_i x_i(lam) - n`` (the coupling residual)."""
        grad = -self.n.copy()
        for name, piece in pieces.items():
            r = self.rows[name]
            grad[r] += piece.gradient(lam[r])
        return grad

    def negative_hessian(self, pieces: Mapping[str, DualPiece]) -> np.ndarray | sp.csc_matrix:
        """``-sum_i Q_i`` scattered to global rows (positive semidefinite)."""
        if self.k <= SPARSE_THRESHOLD:
            H = np.zeros((self.k, self.k))
            for name, piece in pieces.items():
                r = self.rows[name]
                H[np.ix_(r, r)] -= piece.Q
            return H
        rr, cc, vv = [], [], []
        for name, piece in pieces.items():
            r = self.rows[name]
            ii, jj = np.meshgrid(r, r, indexing="ij")
            rr.append(ii.ravel())
            cc.append(jj.ravel())
            vv.append(-piece.Q.ravel())
        if not rr:
            return sp.csc_matrix((self.k, self.k))
        return sp.csc_matrix(
            (np.concatenate(vv), (np.concatenate(rr), np.concatenate(cc))), shape=(self.k, self.k)
        )

    def curvature(self, pieces: Mapping[str, DualPiece], d: np.ndarray) -> float:
        """Second derivative ``d' (sum_i Q_i) d`` of the dual along ``d`` (<= 0)."""
        total = 0.0
        for name, piece in pieces.items():
            dl = d[self.rows[name]]
            total += float(dl @ (piece.Q @ dl))
        return total

    def max_step(self, pieces: Mapping[str, DualPiece], lam: np.ndarray, d: np.ndarray) -> float:
        """Largest ``t >= 0`` with ``lam + t d`` in every piece's region (``inf`` if unbounded)."""
        t_max = np.inf
        for name, piece in pieces.items():
            if piece.region_k.size == 0:
                continue
            r = self.rows[name]
            rate = piece.region_H @ d[r]
            slack = np.maximum(piece.slack(lam[r]), 0.0)
            moving = rate > 1e-14 * (1.0 + np.abs(piece.region_H) @ np.abs(d[r]))
            if np.any(moving):
                t_max = min(t_max, float(np.min(slack[moving] / rate[moving])))
        return t_max


def newton_direction(neg_hessian: np.ndarray | sp.csc_matrix, grad: np.ndarray, reg: float) -> np.ndarray:
    """Solve ``(-Q + delta I) d = grad`` for the ascent direction of the concave dual.

    ``delta = reg * max(1, max diag(-Q))`` keeps the system definite where some
    coupling direction has no curvature (coupled variables all at bounds); in
    the directions that do have curvature the step is the exact Newton step
    up to a relative ``reg``.

    Parameters
    ----------
    neg_hessian : (k, k) dense or sparse matrix
        ``-sum_i Q_i``.
    grad : (k,) ndarray
        Dual gradient.
    reg : float
        Relative regularization.

    Returns
    -------
    ndarray
        The direction ``d``.
    """
    k = grad.shape[0]
    if sp.issparse(neg_hessian):
        diag = neg_hessian.diagonal()
        delta = reg * max(1.0, float(np.max(diag, initial=0.0)))
        system = (neg_hessian + delta * sp.identity(k, format="csc")).tocsc()
        return spla.splu(system).solve(grad)
    diag = np.diag(neg_hessian)
    delta = reg * max(1.0, float(np.max(diag, initial=0.0)))
    system = neg_hessian + delta * np.eye(k)
    try:
        factor = sla.cho_factor(system, lower=True, check_finite=False)
        return sla.cho_solve(factor, grad, check_finite=False)
    except np.linalg.LinAlgError:
        return sla.solve(system, grad, assume_a="sym")
