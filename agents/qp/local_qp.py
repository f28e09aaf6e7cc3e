"""The data of one local QP in the stacked form every local solver of an agent uses.

Stacked rows ``C = [I; Aeq; A]``: the ``n`` bounds, the ``p`` equalities, the ``m``
inequalities, with ``bl <= C x <= bu``. Pure numerics.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["DENSE_OPERATORS", "DENSE_PRODUCTS", "LocalQP", "SingularActiveSetError"]

#: Problems with at most this many variables keep dense copies of their operators and
#: take the numpy kinks, the reference the tests check the compiled ones against. None
#: does by default: the compiled kinks on sparse operators took 0.69-0.94 of the numpy
#: kinks' time on dense operators at every size measured (random QPs of 4 to 140
#: variables per agent, the same rounds), where this bound was 150 before.
DENSE_OPERATORS = 0
#: Problems with at most this many variables multiply by dense copies of their operators
#: in the Python parts of a kink (the compiled kinks read the sparse ones): a sparse
#: product costs scipy several microseconds of dispatch, many times its work there.
DENSE_PRODUCTS = 150


class SingularActiveSetError(Exception):
    """The KKT matrix of an active set is singular (dependent active rows)."""


class LocalQP:
    """Sparse data of ``min 1/2 x'Hx + f'x + lam'Mx  s.t.  bl <= [I; Aeq; A] x <= bu``.

    Stacked rows: the ``n`` bounds, then the ``p`` equalities, then the ``m``
    inequalities (the stacking of :func:`build_piece`). Rows whose two sides
    coincide (equalities and variables with ``lb = ub``) are equality rows:
    their multipliers have no sign.

    Parameters
    ----------
    H : (n, n) matrix
        Hessian (already regularized, positive definite).
    M : (t, n) matrix
        Coupling rows the subproblem touches.
    Aeq, beq, A, b, lb, ub : matrices and vectors
        Local constraints ``Aeq x = beq``, ``A x <= b``, ``lb <= x <= ub``.
    """

    def __init__(
        self,
        H: sp.spmatrix | np.ndarray,
        M: sp.spmatrix | np.ndarray,
        Aeq: sp.spmatrix | np.ndarray,
        beq: np.ndarray,
        A: sp.spmatrix | np.ndarray,
        b: np.ndarray,
        lb: np.ndarray,
        ub: np.ndarray,
    ) -> None:
        H = sp.csr_matrix(H, dtype=float)
        n = H.shape[0]
        Aeq = sp.csr_matrix(Aeq, dtype=float)
        A = sp.csr_matrix(A, dtype=float)
        if Aeq.shape[1] != n:
            Aeq = sp.csr_matrix((0, n))
        if A.shape[1] != n:
            A = sp.csr_matrix((0, n))
        self.n = n
        #: Problems up to DENSE_OPERATORS variables keep dense operators and the numpy
        #: kinks; the others are sparse, with the compiled kinks of
        #: :mod:`agents.qp.kink_kernels`.
        self.dense = n <= DENSE_OPERATORS
        #: Dense copies of the operators for the products outside the compiled kernels.
        self.dense_products = self.dense or n <= DENSE_PRODUCTS
        self.p, self.m = Aeq.shape[0], A.shape[0]
        self.G = sp.vstack([Aeq, A], format="csr") if self.p + self.m else sp.csr_matrix((0, n))
        # Canonical storage: scipy sorts and merges entries in place on first use of some
        # operations (abs, for one), and the rounding of every product would then depend
        # on which ran first.
        self.G.sum_duplicates()
        self.G.sort_indices()
        self.GT = self.G.T.tocsr()
        #: ``|c|_1`` of every stacked row (the scale of the rounding of ``c' x``).
        self.row_l1 = np.concatenate([np.ones(n), abs(self.G).sum(axis=1).A1])
        #: ``|c|^2`` of every stacked row (the scale of ``c' P c`` in the dependence test).
        self.row_sq = np.concatenate([np.ones(n), self.G.multiply(self.G).sum(axis=1).A1])
        lb = np.asarray(lb, dtype=float)
        ub = np.asarray(ub, dtype=float)
        beq = np.asarray(beq, dtype=float)
        self.bl = np.concatenate([lb, beq, np.full(self.m, -np.inf)])
        self.bu = np.concatenate([ub, beq, np.asarray(b, dtype=float)])
        self.is_eq = np.zeros(self.n_rows, dtype=bool)
        self.is_eq[n : n + self.p] = True
        self.is_eq[:n] = np.isfinite(lb) & (lb == ub)
        self.M = sp.csr_matrix(M, dtype=float)
        self.MT = self.M.T.tocsr()
        self.set_hessian(H)
        # Operators of the numpy kinks' hot paths: dense, where the overhead of a sparse
        # product (about 10 us) is many times its work.
        dense = self.dense_products
        self.Gm = self.G.toarray() if dense else self.G
        self.GTm = self.GT.toarray() if dense else self.GT
        self.Mm = self.M.toarray() if dense else self.M
        self.MTm = self.MT.toarray() if dense else self.MT
        self._MT_dense: np.ndarray | None = None
        Gc = self.G.tocoo()
        self._G_coo = (Gc.row.astype(np.int64), Gc.col.astype(np.int64), Gc.data)

    def set_hessian(self, H: sp.spmatrix) -> None:
        """Replace the Hessian (same constraints), e.g. by ADMM's augmented one."""
        self.H = sp.csr_matrix(H, dtype=float)
        #: ``max |diag H|`` (floored above zero): the curvature scale of the dependence test.
        self.h_diag_max = max(float(np.max(np.abs(self.H.diagonal()), initial=0.0)), 1e-300)
        self.Hm = self.H.toarray() if self.dense_products else self.H
        Hc = self.H.tocoo()
        self._H_coo = (Hc.row.astype(np.int64), Hc.col.astype(np.int64), Hc.data)
        self._stack_operators()

    def _stack_operators(self) -> None:
        # One product instead of several: a sparse product costs scipy about 6 us of
        # dispatch before its few microseconds of work, and a homotopy makes several per
        # kink with the same vector.
        n, dense = self.n, self.dense_products
        C = sp.vstack([sp.identity(n, format="csr"), self.G], format="csr")
        images = sp.vstack([C, self.M, self.H], format="csr")
        self.Cm = C.toarray() if dense else C
        self._images_csr = images
        self._images = images.toarray() if dense else images

    def with_hessian(self, H: sp.spmatrix) -> LocalQP:
        """A copy sharing the constraints, with another Hessian."""
        other = object.__new__(LocalQP)
        other.__dict__.update(self.__dict__)
        other.set_hessian(H)
        return other

    @property
    def n_rows(self) -> int:
        """Number of stacked rows."""
        return int(self.bl.shape[0])

    @property
    def MT_dense(self) -> np.ndarray:
        """``M'`` as a dense ``(n, t)`` array (built on first use)."""
        if self._MT_dense is None:
            self._MT_dense = self.M.T.toarray()
        return self._MT_dense

    def rows_times(self, x: np.ndarray) -> np.ndarray:
        """Stacked ``C x = [x; G x]``."""
        return self.Cm @ x

    @property
    def images_operator(self) -> sp.csr_matrix:
        """The stacked operator ``[C; M; H]`` of :meth:`images` (sparse, for the kernels)."""
        return self._images_csr

    def images(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(C x, M x, H x)`` from one product."""
        out = self._images @ x
        rows, t = self.n_rows, self.M.shape[0]
        return out[:rows], out[rows : rows + t], out[rows + t :]

    def transpose_times(self, mu: np.ndarray) -> np.ndarray:
        """``C' mu`` for stacked multipliers ``mu``."""
        return mu[: self.n] + self.GTm @ mu[self.n :]

    def always_active(self) -> np.ndarray:
        """Rows active at every feasible point: equalities and fixed variables."""
        return np.flatnonzero(self.is_eq)
