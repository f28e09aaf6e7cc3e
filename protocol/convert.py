"""Converters between the problem model (:mod:`protocol.problem`) and its wire models.

Conversions of the algorithms' own types live with the side that owns them:
pieces, points and primal reports in :mod:`agents.qp.wire`, solve results in
:mod:`coordinator.wire`.

Round trips are exact: arrays travel as raw little-endian bytes, so a piece
decoded by the coordinator is bit-for-bit the piece the agent computed.
Matrices keep their kind (dense stays dense, sparse becomes CSR), so an agent
built from a received subproblem computes exactly what an in-process agent
computes.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, TypeVar

import numpy as np
import scipy.sparse as sp

from protocol.codec import ProtocolError, packb
from protocol.messages import (
    MatrixMsg,
    ProblemMsg,
    SubproblemMsg,
    SubproblemSummary,
    VectorUpdate,
)
from protocol.problem import CoupledProblem, Matrix, Subproblem

__all__ = [
    "apply_update",
    "matrix_from_msg",
    "matrix_to_msg",
    "plain",
    "problem_from_msg",
    "problem_to_msg",
    "settings_from_dict",
    "settings_to_dict",
    "subproblem_digest",
    "subproblem_from_msg",
    "subproblem_summary",
    "subproblem_to_msg",
]


# ----------------------------------------------------------------- matrices


def matrix_to_msg(matrix: Matrix) -> MatrixMsg:
    """Dense arrays stay dense; any scipy.sparse matrix travels as CSR."""
    if sp.issparse(matrix):
        csr = sp.csr_matrix(matrix, dtype=float)
        return MatrixMsg(
            format="csr",
            shape=(int(csr.shape[0]), int(csr.shape[1])),
            indptr=np.asarray(csr.indptr, dtype=np.int64),
            indices=np.asarray(csr.indices, dtype=np.int64),
            data=np.asarray(csr.data, dtype=float),
        )
    dense = np.asarray(matrix, dtype=float)
    if dense.ndim != 2:
        raise ProtocolError(f"a matrix must be 2-D, got shape {dense.shape}")
    return MatrixMsg(format="dense", shape=(int(dense.shape[0]), int(dense.shape[1])),
                     dense=dense)


def matrix_from_msg(msg: MatrixMsg, field: str = "matrix") -> Matrix:
    """Rebuild a matrix, checking that the CSR arrays are consistent with the shape."""
    rows, cols = msg.shape
    if rows < 0 or cols < 0:
        raise ProtocolError(f"negative shape {msg.shape}", field)
    if msg.format == "dense":
        if msg.dense is None or msg.dense.shape != (rows, cols):
            got = None if msg.dense is None else msg.dense.shape
            raise ProtocolError(f"dense data of shape {got}, declared {msg.shape}", field)
        return np.asarray(msg.dense, dtype=float)
    indptr, indices, data = msg.indptr, msg.indices, msg.data
    if indptr is None or indices is None or data is None:
        raise ProtocolError("CSR matrix needs indptr, indices and data", field)
    if indptr.ndim != 1 or indptr.size != rows + 1:
        raise ProtocolError(f"CSR indptr has {indptr.size} entries, expected {rows + 1}", field)
    if indptr.dtype.kind not in "iu" or indices.dtype.kind not in "iu":
        raise ProtocolError("CSR indptr and indices must be integers", field)
    nnz = int(indptr[-1]) if indptr.size else 0
    if indptr[0] != 0 or np.any(np.diff(indptr) < 0):
        raise ProtocolError("CSR indptr must start at 0 and not decrease", field)
    if indices.shape != (nnz,) or data.shape != (nnz,):
        raise ProtocolError(f"CSR has {indices.size} indices and {data.size} values, "
                            f"indptr says {nnz}", field)
    if nnz and (indices.min() < 0 or indices.max() >= cols):
        raise ProtocolError(f"CSR column index out of range [0, {cols})", field)
    return sp.csr_matrix((data.astype(float), indices.astype(np.int64), indptr.astype(np.int64)),
                         shape=(rows, cols))


# ----------------------------------------------------------------- problems


def subproblem_to_msg(sub: Subproblem) -> SubproblemMsg:
    """Wire form of a subproblem."""
    return SubproblemMsg(
        name=sub.name,
        H=matrix_to_msg(sub.H),
        f=np.asarray(sub.f, dtype=float),
        A=matrix_to_msg(sub.A),
        b=np.asarray(sub.b, dtype=float),
        Aeq=matrix_to_msg(sub.Aeq),
        beq=np.asarray(sub.beq, dtype=float),
        lb=np.asarray(sub.lb, dtype=float),
        ub=np.asarray(sub.ub, dtype=float),
        M=matrix_to_msg(sub.M),
    )


def _vector(value: np.ndarray, size: int, field: str, name: str) -> np.ndarray:
    vec = np.asarray(value, dtype=float)
    if vec.shape != (size,):
        raise ProtocolError(f"subproblem {name!r}: {field} has shape {vec.shape}, "
                            f"expected ({size},)", field)
    return vec


def subproblem_from_msg(msg: SubproblemMsg) -> Subproblem:
    """Rebuild a subproblem, checking all block shapes against each other."""
    name = msg.name
    n = msg.f.shape[0] if msg.f.ndim == 1 else -1
    if n < 0:
        raise ProtocolError(f"subproblem {name!r}: f must be a vector", "f")
    H = matrix_from_msg(msg.H, "H")
    A = matrix_from_msg(msg.A, "A")
    Aeq = matrix_from_msg(msg.Aeq, "Aeq")
    M = matrix_from_msg(msg.M, "M")
    for field, mat, want in (("H", H, (n, n)), ("A", A, (None, n)), ("Aeq", Aeq, (None, n)),
                             ("M", M, (None, n))):
        if mat.shape[1] != want[1] or (want[0] is not None and mat.shape[0] != want[0]):
            raise ProtocolError(f"subproblem {name!r}: {field} has shape {mat.shape}, "
                                f"expected {want}", field)
    return Subproblem(
        name=name,
        H=H,
        f=_vector(msg.f, n, "f", name),
        A=A,
        b=_vector(msg.b, A.shape[0], "b", name),
        Aeq=Aeq,
        beq=_vector(msg.beq, Aeq.shape[0], "beq", name),
        lb=_vector(msg.lb, n, "lb", name),
        ub=_vector(msg.ub, n, "ub", name),
        M=M,
    )


def subproblem_digest(sub: Subproblem | SubproblemMsg) -> str:
    """SHA-256 of the encoded subproblem (equal content, equal digest)."""
    msg = sub if isinstance(sub, SubproblemMsg) else subproblem_to_msg(sub)
    return hashlib.sha256(packb(msg.model_dump(mode="python"))).hexdigest()


def subproblem_summary(sub: Subproblem, digest: str | None = None) -> SubproblemSummary:
    """Name, digest, touched rows and size of a subproblem."""
    return SubproblemSummary(
        name=sub.name,
        digest=digest or subproblem_digest(sub),
        rows=np.asarray(sub.touched_rows(), dtype=np.int64),
        n_vars=sub.n_vars,
    )


def apply_update(sub: Subproblem, update: VectorUpdate) -> Subproblem:
    """The subproblem with the vectors of ``update`` replaced (shapes checked)."""
    if update.name != sub.name:
        raise ProtocolError(f"update for {update.name!r} applied to {sub.name!r}", "name")
    changes: dict[str, np.ndarray] = {}
    sizes = {"f": sub.n_vars, "b": sub.n_ineq, "beq": sub.n_eq, "lb": sub.n_vars,
             "ub": sub.n_vars}
    for field, size in sizes.items():
        value = getattr(update, field)
        if value is not None:
            changes[field] = _vector(value, size, field, sub.name)
    return dataclasses.replace(sub, **changes)


def problem_to_msg(problem: CoupledProblem) -> ProblemMsg:
    """Wire form of a coupled problem (``meta`` reduced to plain data)."""
    return ProblemMsg(
        subproblems=[subproblem_to_msg(s) for s in problem.subproblems],
        n=np.asarray(problem.n, dtype=float),
        meta=plain(problem.meta),
    )


def problem_from_msg(msg: ProblemMsg) -> CoupledProblem:
    """Rebuild a coupled problem (call ``protocol.validation.validate_problem`` on it)."""
    n = np.asarray(msg.n, dtype=float)
    if n.ndim != 1:
        raise ProtocolError("coupling right-hand side n must be a vector", "n")
    subs = [subproblem_from_msg(s) for s in msg.subproblems]
    for s in subs:
        if s.M.shape[0] != n.shape[0]:
            raise ProtocolError(f"subproblem {s.name!r}: M has {s.M.shape[0]} rows, "
                                f"n has {n.shape[0]}", "M")
    return CoupledProblem(subproblems=subs, n=n, meta=dict(msg.meta))


# ----------------------------------------------------------------- settings


def settings_to_dict(settings: Any) -> dict[str, float | int | bool]:
    """Fields of a settings dataclass (``None`` gives ``{}``)."""
    if settings is None:
        return {}
    return {f.name: getattr(settings, f.name) for f in dataclasses.fields(settings)}


S = TypeVar("S")


def settings_from_dict(cls: type[S], values: dict[str, Any] | None) -> S:
    """Settings dataclass ``cls`` from a dict; unknown keys raise :class:`ProtocolError`."""
    values = dict(values or {})
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ProtocolError(f"unknown {cls.__name__} field(s) {unknown}; known: {sorted(known)}",
                            "settings")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise ProtocolError(f"invalid {cls.__name__}: {exc}", "settings") from exc


def plain(value: Any) -> Any:
    """Reduce a tree to msgpack/JSON-safe data (numpy scalars and arrays to Python)."""
    if isinstance(value, dict):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, bool | int | str) or value is None:
        return value
    if isinstance(value, float):
        return value
    try:
        return json.loads(json.dumps(value))
    except (TypeError, ValueError):
        return str(value)

