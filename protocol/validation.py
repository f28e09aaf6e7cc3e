"""Structural and numerical checks of a :class:`~protocol.problem.CoupledProblem`.

Every violation is reported as a :class:`ProblemError` naming the offending
field and subproblem, so that a user can fix the input without reading code.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from protocol.linalg import is_positive_definite
from protocol.problem import CoupledProblem, Matrix, Subproblem

#: Largest ``n`` for which the PSD check uses a dense eigendecomposition.
DENSE_EIG_LIMIT = 3000
#: Relative symmetry tolerance (times ``max |H|``, plus :data:`SYM_ABS_TOL`).
SYM_REL_TOL = 1e-9
SYM_ABS_TOL = 1e-12
#: ``H`` is indefinite when ``min eig(H) < -PSD_TOL * max(1, max |H|)``.
PSD_TOL = 1e-9
#: Largest magnitude of a finite entry. Beyond it the solvers' products overflow or lose
#: every digit of the other entries (an update with ``f = 1e308`` left an agent's
#: interior-point solver unable to converge on any later vectors).
MAX_MAGNITUDE = 1e20


class ProblemError(ValueError):
    """An invalid problem description.

    Parameters
    ----------
    detail : str
        What is wrong (without the location prefix).
    field : str
        Offending field (``'H'``, ``'lb'``, ``'M'``, ``'name'``, ``'n'``,
        ``'subproblems'``, ``'format'``, ...).
    subproblem : str or None
        Name of the offending subproblem, or ``None`` for a problem-level error.
    index : int or None
        0-based position of the subproblem, used when the error comes from a
        file (where the name may be missing or duplicated).

    Attributes
    ----------
    field : str
    subproblem : str or None
    index : int or None
    detail : str
    """

    def __init__(
        self,
        detail: str,
        field: str,
        subproblem: str | None = None,
        index: int | None = None,
    ) -> None:
        self.detail = detail
        self.field = field
        self.subproblem = subproblem
        self.index = index
        super().__init__(f"{_location(subproblem, index)}field '{field}': {detail}")

    def __reduce__(self) -> tuple[Any, ...]:
        # Exceptions are pickled through their args by default; ours has more.
        return (type(self), (self.detail, self.field, self.subproblem, self.index))


def _location(subproblem: str | None, index: int | None) -> str:
    if index is not None and subproblem is not None:
        return f"subproblem #{index} ({subproblem!r}): "
    if index is not None:
        return f"subproblem #{index}: "
    if subproblem is not None:
        return f"subproblem {subproblem!r}: "
    return "problem: "


def validate_problem(problem: CoupledProblem) -> None:
    """Check that ``problem`` is a well-formed convex decomposable QP.

    Checks, in order: at least one subproblem; non-empty unique names; the
    coupling right-hand side ``n`` is a finite vector; for every subproblem
    at least one variable, the shapes of ``H`` (n x n), ``f`` (n), ``A``/``b`` (m x n, m),
    ``Aeq``/``beq`` (p x n, p), ``lb``/``ub`` (n) and ``M`` (k x n with
    ``k = len(problem.n)``); no NaN or Inf anywhere except ``lb = -inf`` and
    ``ub = +inf``; no finite entry beyond 1e20 in magnitude (:data:`MAX_MAGNITUDE`);
    ``lb <= ub``; ``H`` symmetric (``max |H - H'| <= 1e-9 max |H|
    + 1e-12``) and positive semidefinite (``min eig(H) >= -1e-9 max(1, max |H|)``:
    decided by a banded Cholesky factorization of ``H + 1e-9 max(1, max|H|) I``
    (:func:`protocol.linalg.is_positive_definite`); only when that fails is the
    smallest eigenvalue computed for the message, dense ``eigvalsh`` for
    n <= 3000, otherwise ARPACK ``eigsh``).

    Parameters
    ----------
    problem : CoupledProblem
        Problem to check; dense numpy and ``scipy.sparse`` matrices are accepted.

    Raises
    ------
    ProblemError
        On the first violation found; ``field`` and ``subproblem`` locate it.
    """
    subs = list(problem.subproblems)
    if not subs:
        raise ProblemError("no subproblems; at least one is required", "subproblems")
    seen: set[str] = set()
    for pos, sub in enumerate(subs):
        name = sub.name
        if not isinstance(name, str) or not name:
            raise ProblemError(f"empty or non-string name {name!r}", "name", index=pos)
        if name in seen:
            raise ProblemError("duplicate subproblem name", "name", name)
        seen.add(name)
    n_rhs = _vector(problem.n, "n", None)
    if not np.all(np.isfinite(n_rhs)):
        raise ProblemError(f"contains NaN or Inf at index {_first_bad(n_rhs)}", "n")
    _check_magnitude(n_rhs, "n", None)
    k = n_rhs.shape[0]
    for sub in subs:
        _validate_subproblem(sub, k)


def _validate_subproblem(sub: Subproblem, k: int) -> None:
    name = sub.name
    f = _vector(sub.f, "f", name)
    n = f.shape[0]
    if n == 0:
        # Such an agent has nothing to decide; its coupling block M is k x 0, so it
        # only drops out of the sum, and a user who wrote one most likely lost data.
        raise ProblemError("no variables (len(f) = 0); a subproblem needs at least one",
                           "f", name)
    H = _matrix(sub.H, "H", name, (n, n), "n x n with n = len(f)")
    b = _vector(sub.b, "b", name)
    _matrix(sub.A, "A", name, (b.shape[0], n), "len(b) x n")
    beq = _vector(sub.beq, "beq", name)
    _matrix(sub.Aeq, "Aeq", name, (beq.shape[0], n), "len(beq) x n")
    lb = _vector(sub.lb, "lb", name, length=n)
    ub = _vector(sub.ub, "ub", name, length=n)
    _matrix(sub.M, "M", name, (k, n), "k x n with k = len(problem.n)")

    for field_name in ("H", "A", "Aeq", "M"):
        _check_finite_matrix(getattr(sub, field_name), field_name, name)
    for field_name, vec in (("f", f), ("b", b), ("beq", beq)):
        if not np.all(np.isfinite(vec)):
            raise ProblemError(f"contains NaN or Inf at index {_first_bad(vec)}", field_name, name)
    for field_name, vec in (("f", f), ("b", b), ("beq", beq), ("lb", lb), ("ub", ub)):
        _check_magnitude(vec, field_name, name)
    bad_lb = np.isnan(lb) | (lb == np.inf)
    if np.any(bad_lb):
        i = int(np.flatnonzero(bad_lb)[0])
        raise ProblemError(f"NaN or +inf at index {i} (only -inf is allowed)", "lb", name)
    bad_ub = np.isnan(ub) | (ub == -np.inf)
    if np.any(bad_ub):
        i = int(np.flatnonzero(bad_ub)[0])
        raise ProblemError(f"NaN or -inf at index {i} (only +inf is allowed)", "ub", name)
    crossed = lb > ub
    if np.any(crossed):
        i = int(np.flatnonzero(crossed)[0])
        raise ProblemError(f"lb > ub at index {i} (lb = {lb[i]:g}, ub = {ub[i]:g})", "lb", name)
    _check_convex(H, name)


def _vector(
    value: Any, field_name: str, sub: str | None, length: int | None = None
) -> np.ndarray:
    if sp.issparse(value):
        raise ProblemError("expected a 1-D array, got a sparse matrix", field_name, sub)
    try:
        vec = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"not a numeric array ({exc})", field_name, sub) from exc
    if vec.ndim != 1:
        raise ProblemError(f"expected a 1-D array, got shape {vec.shape}", field_name, sub)
    if length is not None and vec.shape[0] != length:
        raise ProblemError(
            f"expected length {length} (= len(f)), got {vec.shape[0]}", field_name, sub
        )
    return vec


def _matrix(
    value: Any, field_name: str, sub: str, shape: tuple[int, int], rule: str
) -> Matrix:
    if sp.issparse(value):
        got = tuple(int(d) for d in value.shape)
        if value.dtype.kind not in "biuf":
            raise ProblemError(f"non-numeric dtype {value.dtype}", field_name, sub)
    else:
        try:
            value = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ProblemError(f"not a numeric matrix ({exc})", field_name, sub) from exc
        if value.ndim != 2:
            raise ProblemError(f"expected a 2-D matrix, got shape {value.shape}", field_name, sub)
        got = tuple(value.shape)
    if got != shape:
        raise ProblemError(
            f"expected shape {shape} ({rule}), got {got}", field_name, sub
        )
    return value


def _check_finite_matrix(value: Matrix, field_name: str, sub: str) -> None:
    if sp.issparse(value):
        coo = sp.coo_matrix(value)
        bad = ~np.isfinite(coo.data)
        if np.any(bad):
            j = int(np.flatnonzero(bad)[0])
            where = (int(coo.row[j]), int(coo.col[j]))
            raise ProblemError(f"contains NaN or Inf at {where}", field_name, sub)
        big = np.abs(coo.data) > MAX_MAGNITUDE
        if np.any(big):
            j = int(np.flatnonzero(big)[0])
            where = (int(coo.row[j]), int(coo.col[j]))
            raise ProblemError(_too_large(float(coo.data[j]), str(where)), field_name, sub)
        return
    dense = np.asarray(value, dtype=float)
    bad = ~np.isfinite(dense)
    if np.any(bad):
        where = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ProblemError(f"contains NaN or Inf at {where}", field_name, sub)
    big = np.abs(dense) > MAX_MAGNITUDE
    if np.any(big):
        where = tuple(int(i) for i in np.argwhere(big)[0])
        raise ProblemError(_too_large(float(dense[where]), str(where)), field_name, sub)


def _check_magnitude(values: np.ndarray, field_name: str, sub: str | None) -> None:
    """Refuse finite entries beyond :data:`MAX_MAGNITUDE` (infinite bounds pass)."""
    big = np.isfinite(values) & (np.abs(values) > MAX_MAGNITUDE)
    if np.any(big):
        j = int(np.flatnonzero(big)[0])
        raise ProblemError(_too_large(float(values[j]), f"index {j}"), field_name, sub)


def _too_large(value: float, where: str) -> str:
    return (f"entry {value:.3g} at {where} is beyond {MAX_MAGNITUDE:.0e} in magnitude: no "
            "solver computes with it (write inf for a missing bound, or rescale the units)")


def _check_convex(H: Matrix, sub: str) -> None:
    n = H.shape[0]
    if n == 0:
        return
    if sp.issparse(H):
        Hs = sp.csr_matrix(H, dtype=float)
        scale = float(abs(Hs).max()) if Hs.nnz else 0.0
        asym = float(abs(Hs - Hs.T).max()) if Hs.nnz else 0.0
    else:
        Hd = np.asarray(H, dtype=float)
        scale = float(np.max(np.abs(Hd)))
        asym = float(np.max(np.abs(Hd - Hd.T)))
    if asym > SYM_REL_TOL * scale + SYM_ABS_TOL:
        raise ProblemError(f"not symmetric (max |H - H'| = {asym:.3g})", "H", sub)
    if scale == 0.0:
        return
    tol = PSD_TOL * max(1.0, scale)
    if is_positive_definite(H, -tol):
        return  # H + tol I has a Cholesky factor: min eig(H) > -tol
    min_eig = _min_eigenvalue(H)
    if min_eig is None or min_eig < -tol:
        raise ProblemError(
            "not positive semidefinite (min eigenvalue = "
            f"{'?' if min_eig is None else format(min_eig, '.3g')})", "H", sub
        )


def _min_eigenvalue(H: Matrix) -> float | None:
    n = H.shape[0]
    if n <= DENSE_EIG_LIMIT:
        dense = H.toarray() if sp.issparse(H) else np.asarray(H, dtype=float)
        return float(np.linalg.eigvalsh(dense)[0])
    try:
        vals = spla.eigsh(sp.csr_matrix(H, dtype=float), k=1, which="SA",
                          return_eigenvectors=False)
    except spla.ArpackNoConvergence as exc:
        # Without a converged value there is nothing to judge; do not guess.
        return float(np.min(exc.eigenvalues)) if len(exc.eigenvalues) else None
    return float(vals[0])


def _first_bad(vec: np.ndarray) -> int:
    return int(np.flatnonzero(~np.isfinite(vec))[0])
