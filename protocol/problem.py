"""Typed model of a decomposable QP.

The problem solved by every method in paracoord is

    min  sum_i 1/2 x_i' H_i x_i + f_i' x_i
    s.t. A_i x_i <= b_i,  Aeq_i x_i = beq_i,  lb_i <= x_i <= ub_i   (local, per subproblem)
         sum_i M_i x_i = n                                          (coupling, k rows)

Matrices may be dense ``numpy`` arrays or ``scipy.sparse`` matrices. Missing
constraint blocks are stored as empty (0 x n) matrices, missing bounds as
``-inf`` / ``+inf`` so that numerical code never branches on ``None``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

Matrix = np.ndarray | sp.spmatrix | sp.sparray


def as_dense(matrix: Matrix) -> np.ndarray:
    """Return ``matrix`` as a dense float64 array (no copy when already dense).

    Parameters
    ----------
    matrix : ndarray or scipy.sparse matrix
        Any 2-D matrix.

    Returns
    -------
    ndarray
        Dense 2-D float64 array.
    """
    if sp.issparse(matrix):
        return np.asarray(matrix.toarray(), dtype=float)
    return np.asarray(matrix, dtype=float)


def as_csr(matrix: Matrix) -> sp.csr_matrix:
    """Return ``matrix`` as a ``scipy.sparse.csr_matrix`` of float64."""
    return sp.csr_matrix(matrix, dtype=float)


@dataclass(frozen=True)
class Subproblem:
    """One local QP block of a decomposable problem.

    Attributes
    ----------
    name : str
        Unique name, used in messages and errors.
    H : (n, n) matrix
        Symmetric positive semidefinite Hessian.
    f : (n,) ndarray
        Linear cost.
    A, b : (m, n) matrix, (m,) ndarray
        Local inequalities ``A x <= b`` (``m`` may be 0).
    Aeq, beq : (p, n) matrix, (p,) ndarray
        Local equalities ``Aeq x = beq`` (``p`` may be 0).
    lb, ub : (n,) ndarray
        Bounds; ``-inf`` / ``+inf`` where unbounded.
    M : (k, n) matrix
        This subproblem's block of the coupling constraint ``sum_i M_i x_i = n``.
    """

    name: str
    H: Matrix
    f: np.ndarray
    A: Matrix
    b: np.ndarray
    Aeq: Matrix
    beq: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    M: Matrix

    @property
    def n_vars(self) -> int:
        """Number of local variables."""
        return int(self.f.shape[0])

    @property
    def n_ineq(self) -> int:
        """Number of general inequality rows (bounds excluded)."""
        return int(self.b.shape[0])

    @property
    def n_eq(self) -> int:
        """Number of equality rows."""
        return int(self.beq.shape[0])

    def touched_rows(self) -> np.ndarray:
        """Indices of the coupling rows in which ``M_i`` has a nonzero entry."""
        if sp.issparse(self.M):
            csr = as_csr(self.M)
            csr.eliminate_zeros()
            return np.flatnonzero(np.diff(csr.indptr) > 0)
        return np.flatnonzero(np.any(np.asarray(self.M) != 0.0, axis=1))

    def objective(self, x: np.ndarray) -> float:
        """Local cost ``1/2 x'Hx + f'x`` at ``x``."""
        return float(0.5 * x @ (self.H @ x) + self.f @ x)


@dataclass(frozen=True)
class CoupledProblem:
    """A decomposable QP: subproblems plus the coupling right-hand side.

    Attributes
    ----------
    subproblems : list of Subproblem
        The local blocks, each carrying its coupling block ``M``.
    n : (k,) ndarray
        Coupling right-hand side.
    meta : dict
        Free-form description (generator, seed, network name...), carried
        through files and results but never used by numerics.
    """

    subproblems: list[Subproblem]
    n: np.ndarray
    meta: dict = field(default_factory=dict)

    @property
    def n_coupling(self) -> int:
        """Number of coupling rows ``k``."""
        return int(self.n.shape[0])

    @property
    def n_vars(self) -> int:
        """Total number of variables."""
        return sum(s.n_vars for s in self.subproblems)

    @property
    def n_constraints(self) -> int:
        """Constraint rows: local inequalities, equalities, finite bounds and coupling rows."""
        rows = self.n_coupling
        for s in self.subproblems:
            rows += s.n_ineq + s.n_eq
            rows += int(np.sum(np.isfinite(s.lb) | np.isfinite(s.ub)))
        return rows

    def objective(self, xs: list[np.ndarray]) -> float:
        """Total cost at the per-subproblem points ``xs``."""
        return float(sum(s.objective(x) for s, x in zip(self.subproblems, xs, strict=True)))

    def coupling_residual(self, xs: list[np.ndarray]) -> np.ndarray:
        """``sum_i M_i x_i - n`` at the per-subproblem points ``xs``."""
        total = -np.asarray(self.n, dtype=float).copy()
        for s, x in zip(self.subproblems, xs, strict=True):
            total += s.M @ x
        return total


def make_subproblem(
    name: str,
    H: Matrix,
    f: np.ndarray,
    M: Matrix,
    A: Matrix | None = None,
    b: np.ndarray | None = None,
    Aeq: Matrix | None = None,
    beq: np.ndarray | None = None,
    lb: np.ndarray | None = None,
    ub: np.ndarray | None = None,
) -> Subproblem:
    """Build a :class:`Subproblem`, filling missing blocks with empty ones.

    No validation happens here; call :func:`protocol.validation.validate_problem`
    on the assembled :class:`CoupledProblem`.

    Parameters
    ----------
    name : str
        Subproblem name.
    H, f : matrix, array
        Cost ``1/2 x'Hx + f'x``.
    M : matrix
        Coupling block (k x n).
    A, b, Aeq, beq, lb, ub : optional
        Constraints; ``None`` means absent (bounds: unbounded).

    Returns
    -------
    Subproblem
    """
    f = np.asarray(f, dtype=float).reshape(-1)
    n = f.shape[0]
    if A is None:
        A = np.zeros((0, n))
        b = np.zeros(0)
    if Aeq is None:
        Aeq = np.zeros((0, n))
        beq = np.zeros(0)
    lb = np.full(n, -np.inf) if lb is None else np.asarray(lb, dtype=float).reshape(-1)
    ub = np.full(n, np.inf) if ub is None else np.asarray(ub, dtype=float).reshape(-1)
    return Subproblem(
        name=name,
        H=H,
        f=f,
        A=A,
        b=np.asarray(b, dtype=float).reshape(-1),
        Aeq=Aeq,
        beq=np.asarray(beq, dtype=float).reshape(-1),
        lb=lb,
        ub=ub,
        M=M,
    )
