"""Reading and writing the interchange format ``paracoord-qp/1``.

JSON form::

    {
      "format": "paracoord-qp/1",
      "subproblems": [
        {"name": "a", "H": [[...], ...], "f": [...],
         "A": [[...]] | null, "b": [...] | null,
         "Aeq": [[...]] | null, "beq": [...] | null,
         "lb": [...] | null, "ub": [...] | null},
        ...
      ],
      "coupling": {"M": [M_1, M_2, ...], "n": [...]},
      "meta": {...}
    }

Rules:

* ``name``, ``H`` and ``f`` are required; the other subproblem keys may be
  omitted, which means the same as ``null`` (no such constraint block, or
  unbounded).  ``A`` and ``b`` (``Aeq`` and ``beq``) come together.
* A matrix is a list of rows (``[]`` is a matrix with zero rows), or, as an
  extension, a sparse triplet object
  ``{"shape": [r, c], "rows": [...], "cols": [...], "vals": [...]}`` with
  0-based indices; duplicate ``(row, col)`` entries are summed.
* ``null`` inside ``lb`` (``ub``) means ``-inf`` (``+inf``); a ``null`` list
  means unbounded everywhere.
* ``coupling.M`` has one ``k x n_i`` matrix per subproblem, in order, where
  ``k = len(coupling.n)``.  ``meta`` is optional and free-form.
* Unknown keys are rejected (a misspelt ``"Ub"`` must not silently vanish);
  extra information belongs in ``meta``.

The msgpack form (files ``.msgpack`` / ``.pcqp``) has the same keys.  Vectors
and dense matrices are written as raw arrays
``{"dtype": "<f8", "shape": [...], "data": <little-endian bytes>}`` and sparse
matrices as triplets whose ``rows``/``cols`` (``<i8``) and ``vals`` (``<f8``)
are raw arrays; infinite bounds are stored as IEEE infinities.  The reader
also accepts the JSON-style lists there.

Every failure, including unreadable files and malformed documents, raises
:class:`~protocol.validation.ProblemError` naming the field and subproblem;
parsed problems are passed through
:func:`~protocol.validation.validate_problem`.
"""

from __future__ import annotations

import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import scipy.sparse as sp

from protocol.json_file import DuplicateKeyError, unique_keys
from protocol.problem import CoupledProblem, Matrix, Subproblem, make_subproblem
from protocol.validation import ProblemError, validate_problem

FORMAT = "paracoord-qp/1"
BINARY_SUFFIXES = (".msgpack", ".pcqp")

_TOP_KEYS = {"format", "subproblems", "coupling", "meta"}
_SUB_KEYS = {"name", "H", "f", "A", "b", "Aeq", "beq", "lb", "ub"}
_COUPLING_KEYS = {"M", "n"}
_RAW_KEYS = {"dtype", "shape", "data"}
# Largest dimension of a raw array (numpy's index range on every platform we run on).
_MAX_RAW_DIMENSION = 2**31 - 1
_TRIPLET_KEYS = {"shape", "rows", "cols", "vals"}


# ---------------------------------------------------------------- public API


def loads_json(text: str | bytes) -> CoupledProblem:
    """Parse a ``paracoord-qp/1`` JSON document.

    Parameters
    ----------
    text : str or bytes
        JSON text (bytes are decoded as UTF-8).

    Returns
    -------
    CoupledProblem
        The validated problem.

    Raises
    ------
    ProblemError
        On malformed JSON (with line and column), a wrong layout or an
        invalid problem.
    """
    if isinstance(text, bytes | bytearray):
        try:
            text = bytes(text).decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise ProblemError(f"not UTF-8 text ({exc})", "document") from exc
    if not isinstance(text, str):
        raise ProblemError(f"expected JSON text, got {type(text).__name__}", "document")
    try:
        doc = json.loads(text, object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise ProblemError(f"duplicate key {exc.key!r} in one object", "document") from exc
    except json.JSONDecodeError as exc:
        raise ProblemError(
            f"malformed JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}", "document"
        ) from exc
    except RecursionError as exc:
        raise ProblemError("malformed JSON: nested too deeply", "document") from exc
    except ValueError as exc:  # an integer beyond Python's 4300-digit limit
        raise ProblemError(f"a value cannot be read ({exc})", "document") from exc
    return _from_document(doc, binary=False)


def loads_msgpack(data: bytes) -> CoupledProblem:
    """Parse the msgpack form of ``paracoord-qp/1``.

    Parameters
    ----------
    data : bytes
        One msgpack-encoded map.

    Returns
    -------
    CoupledProblem
        The validated problem.

    Raises
    ------
    ProblemError
        On undecodable data, a wrong layout or an invalid problem.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise ProblemError(f"expected bytes, got {type(data).__name__}", "document")
    try:
        doc = msgpack.unpackb(bytes(data), raw=False, object_pairs_hook=unique_keys)
    except DuplicateKeyError as exc:
        raise ProblemError(f"duplicate key {exc.key!r} in one map", "document") from exc
    except Exception as exc:  # msgpack raises many unrelated exception types
        raise ProblemError(f"malformed msgpack data ({exc})", "document") from exc
    return _from_document(doc, binary=True)


def dumps_json(problem: CoupledProblem, indent: int | None = None) -> str:
    """Serialize ``problem`` as ``paracoord-qp/1`` JSON text.

    Sparse matrices are written as triplet objects, dense ones as lists of
    rows, infinite bounds as ``null``, empty constraint blocks as ``null``.

    Parameters
    ----------
    problem : CoupledProblem
        Problem to write (not re-validated).
    indent : int, optional
        Passed to :func:`json.dumps`; ``None`` writes compact text.

    Returns
    -------
    str

    Raises
    ------
    ProblemError
        If a value cannot be represented (NaN or Inf outside ``lb``/``ub``,
        non-serializable ``meta``).
    """
    doc = _to_document(problem, binary=False)
    try:
        return json.dumps(doc, indent=indent, allow_nan=False, default=_plain)
    except (TypeError, ValueError) as exc:
        raise ProblemError(f"cannot be written as JSON ({exc})", "meta") from exc


def dumps_msgpack(problem: CoupledProblem) -> bytes:
    """Serialize ``problem`` in the msgpack form of ``paracoord-qp/1``.

    Parameters
    ----------
    problem : CoupledProblem
        Problem to write (not re-validated).

    Returns
    -------
    bytes

    Raises
    ------
    ProblemError
        If ``meta`` holds values msgpack cannot represent.
    """
    doc = _to_document(problem, binary=True)
    try:
        return msgpack.packb(doc, use_bin_type=True, default=_plain)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ProblemError(f"cannot be written as msgpack ({exc})", "meta") from exc


def load_problem(path: str | os.PathLike[str]) -> CoupledProblem:
    """Read a problem file, JSON or msgpack.

    The form is detected from the content (a msgpack map header versus JSON
    text starting with ``{``); when the first byte is neither, the suffix
    decides (``.msgpack``/``.pcqp`` binary, anything else JSON).

    Parameters
    ----------
    path : str or path-like
        File to read.

    Returns
    -------
    CoupledProblem
        The validated problem.

    Raises
    ------
    ProblemError
        Also when the file cannot be read (``field == 'file'``).
    """
    path = Path(path)
    try:
        mode = path.stat().st_mode
        if stat.S_ISCHR(mode) or stat.S_ISBLK(mode):
            # /dev/zero would be read until memory runs out; a pipe (/dev/stdin) is fine.
            raise ProblemError(f"{str(path)!r} is a device, not a problem file", "file")
        data = path.read_bytes()
    except OSError as exc:
        raise ProblemError(f"cannot read {str(path)!r}: {exc.strerror or exc}", "file") from exc
    if _looks_binary(data, path.suffix.lower()):
        return loads_msgpack(data)
    return loads_json(data)


def save_problem(problem: CoupledProblem, path: str | os.PathLike[str]) -> None:
    """Write ``problem`` to ``path``: msgpack for ``.msgpack``/``.pcqp``, JSON otherwise.

    Parameters
    ----------
    problem : CoupledProblem
        Problem to write.
    path : str or path-like
        Destination; overwritten.

    Raises
    ------
    ProblemError
        If the problem cannot be represented.
    OSError
        If the file cannot be written.
    """
    path = Path(path)
    if path.suffix.lower() in BINARY_SUFFIXES:
        path.write_bytes(dumps_msgpack(problem))
    else:
        path.write_text(dumps_json(problem, indent=None), encoding="utf-8")


def _looks_binary(data: bytes, suffix: str) -> bool:
    if data:
        first = data[0]
        if 0x80 <= first <= 0x8F or first in (0xDE, 0xDF):
            return True
        stripped = data.lstrip(b" \t\r\n")
        if stripped.startswith((b"{", b"\xef\xbb\xbf")):
            return False
    return suffix in BINARY_SUFFIXES


# ---------------------------------------------------------------- reading


@dataclass(frozen=True)
class _Where:
    """Location used in error messages."""

    index: int | None = None
    name: str | None = None

    def error(self, detail: str, field: str) -> ProblemError:
        return ProblemError(detail, field, self.name, self.index)


_TOP = _Where()


def _from_document(doc: Any, binary: bool) -> CoupledProblem:
    try:
        problem = _parse_document(doc, binary)
    except ProblemError:
        raise
    except (KeyError, TypeError, IndexError, AttributeError, OverflowError) as exc:
        # Defence in depth: the parser checks every access, but a malformed
        # document must never surface as a bare Python error.
        raise ProblemError(f"malformed document ({type(exc).__name__}: {exc})",
                           "document") from exc
    validate_problem(problem)
    return problem


def _parse_document(doc: Any, binary: bool) -> CoupledProblem:
    if not isinstance(doc, dict):
        raise _TOP.error(f"top level must be an object, got {_kind(doc)}", "document")
    if "format" not in doc:
        raise _TOP.error(f"missing format version; this version reads {FORMAT!r}", "format")
    if doc["format"] != FORMAT:
        raise _TOP.error(
            f"unknown format {doc['format']!r}; this version reads {FORMAT!r}", "format"
        )
    _check_keys(doc, _TOP_KEYS, {"format", "subproblems", "coupling"}, _TOP, "document")

    subs_doc = doc["subproblems"]
    if not isinstance(subs_doc, list):
        raise _TOP.error(f"expected a list of subproblem objects, got {_kind(subs_doc)}",
                         "subproblems")
    coupling = doc["coupling"]
    if not isinstance(coupling, dict):
        raise _TOP.error(f"expected an object with keys 'M' and 'n', got {_kind(coupling)}",
                         "coupling")
    _check_keys(coupling, _COUPLING_KEYS, _COUPLING_KEYS, _TOP, "coupling")
    rhs = _parse_vector(coupling["n"], "n", _TOP, None, binary)
    k = rhs.shape[0]
    m_list = coupling["M"]
    if not isinstance(m_list, list) or len(m_list) != len(subs_doc):
        got = f"{len(m_list)}" if isinstance(m_list, list) else _kind(m_list)
        raise _TOP.error(
            f"expected a list of {len(subs_doc)} matrices (one per subproblem), got {got}", "M"
        )

    meta = doc.get("meta", {})
    if meta is None:
        meta = {}
    if not isinstance(meta, dict):
        raise _TOP.error(f"expected an object, got {_kind(meta)}", "meta")

    subs = [
        _parse_subproblem(sub_doc, m_doc, pos, k, binary)
        for pos, (sub_doc, m_doc) in enumerate(zip(subs_doc, m_list, strict=True))
    ]
    return CoupledProblem(subproblems=subs, n=rhs, meta=dict(meta))


def _parse_subproblem(doc: Any, m_doc: Any, pos: int, k: int, binary: bool) -> Subproblem:
    where = _Where(index=pos)
    if not isinstance(doc, dict):
        raise where.error(f"expected a subproblem object, got {_kind(doc)}", "subproblems")
    name = doc.get("name")
    if not isinstance(name, str) or not name:
        raise where.error(f"expected a non-empty string, got {name!r:.60}", "name")
    where = _Where(index=pos, name=name)
    _check_keys(doc, _SUB_KEYS, {"name", "H", "f"}, where, "subproblems")

    f = _parse_vector(doc["f"], "f", where, None, binary)
    n = f.shape[0]
    H = _parse_matrix(doc["H"], "H", where, n, n, binary, "len(f) x len(f)")
    A, b = _parse_block(doc, "A", "b", where, n, binary)
    Aeq, beq = _parse_block(doc, "Aeq", "beq", where, n, binary)
    lb = _parse_bound(doc.get("lb"), "lb", where, n, -np.inf, binary)
    ub = _parse_bound(doc.get("ub"), "ub", where, n, np.inf, binary)
    M = _parse_matrix(m_doc, "M", where, k, n, binary, "len(coupling.n) x len(f)")
    return make_subproblem(name, H, f, M, A=A, b=b, Aeq=Aeq, beq=beq, lb=lb, ub=ub)


def _parse_block(
    doc: dict, mat_key: str, rhs_key: str, where: _Where, n: int, binary: bool
) -> tuple[Matrix | None, np.ndarray | None]:
    mat_doc, rhs_doc = doc.get(mat_key), doc.get(rhs_key)
    if mat_doc is None and rhs_doc is None:
        return None, None
    if mat_doc is None:
        raise where.error(f"given without {mat_key!r}", rhs_key)
    if rhs_doc is None:
        raise where.error(f"given without {rhs_key!r}", mat_key)
    # The right-hand side fixes the row count, so a sparse matrix claiming a
    # huge shape is rejected before anything of that size is allocated.
    rhs = _parse_vector(rhs_doc, rhs_key, where, None, binary)
    mat = _parse_matrix(mat_doc, mat_key, where, rhs.shape[0], n, binary,
                        f"len({rhs_key}) x len(f)")
    return mat, rhs


def _check_keys(doc: dict, allowed: set[str], required: set[str], where: _Where,
                field: str, inner: str | None = None) -> None:
    """Check keys of an object; ``inner`` names a sub-object of ``field`` (triplet, raw array)."""
    for key in sorted(required):
        if key not in doc:
            if inner is None:
                raise where.error("missing", key)
            raise where.error(f"{inner} is missing key {key!r}", field)
    unknown = sorted(str(key) for key in doc if key not in allowed)
    if unknown:
        raise where.error(f"unknown key(s) {unknown}; allowed: {sorted(allowed)}", field)


def _is_number(value: Any) -> bool:
    # bool is an int subclass; true/false in a matrix is a mistake, not 1/0.
    return type(value) is float or type(value) is int


def _to_float_array(values: Any, field: str, where: _Where) -> np.ndarray:
    try:
        return np.array(values, dtype=float)
    except OverflowError as exc:
        raise where.error("number out of range for float64", field) from exc


def _parse_vector(
    value: Any, field: str, where: _Where, length: int | None, binary: bool,
    fill: float | None = None,
) -> np.ndarray:
    want = "a list of numbers" if length is None else f"a list of {length} numbers"
    if isinstance(value, dict) and binary:
        vec = _parse_raw(value, field, where)
        if vec.ndim != 1:
            raise where.error(f"expected {want}, got an array of shape {vec.shape}", field)
    elif isinstance(value, list):
        for i, entry in enumerate(value):
            if not _is_number(entry) and not (entry is None and fill is not None):
                raise where.error(f"expected {want}; entry {i} is {_kind(entry)}", field)
        if fill is not None:
            value = [fill if entry is None else entry for entry in value]
        vec = _to_float_array(value, field, where).reshape(-1)
    else:
        raise where.error(f"expected {want}, got {_kind(value)}", field)
    if length is not None and vec.shape[0] != length:
        raise where.error(f"expected {want}, got {vec.shape[0]}", field)
    return vec


def _parse_bound(
    value: Any, field: str, where: _Where, n: int, fill: float, binary: bool
) -> np.ndarray:
    if value is None:
        return np.full(n, fill)
    return _parse_vector(value, field, where, n, binary, fill=fill)


def _parse_matrix(
    value: Any, field: str, where: _Where, rows: int, cols: int, binary: bool, rule: str
) -> Matrix:
    shape_text = f"{rows} x {cols} ({rule})"
    if isinstance(value, dict):
        if binary and "data" in value:
            mat = _parse_raw(value, field, where)
            if mat.ndim != 2:
                raise where.error(f"expected a {shape_text} matrix, got shape {mat.shape}",
                                  field)
        elif "rows" in value or "vals" in value or "cols" in value:
            mat = _parse_triplet(value, field, where, binary, rows, cols, shape_text)
        else:
            raise where.error("expected a list of rows or a sparse triplet object "
                              "{shape, rows, cols, vals}", field)
        got = tuple(mat.shape)
        if got != (rows, cols):
            raise where.error(f"expected a {shape_text} matrix, got shape {got}", field)
        return mat
    if not isinstance(value, list):
        raise where.error(f"expected a {shape_text} matrix (list of rows), got {_kind(value)}",
                          field)
    if len(value) != rows:
        raise where.error(f"expected a {shape_text} matrix, got {len(value)} rows", field)
    for i, row in enumerate(value):
        if not isinstance(row, list):
            raise where.error(f"row {i} is {_kind(row)}, expected a list of {cols} numbers",
                              field)
        if len(row) != cols:
            raise where.error(
                f"ragged matrix: row {i} has {len(row)} entries, expected {cols}", field
            )
        if not all(map(_is_number, row)):
            j = next(j for j, entry in enumerate(row) if not _is_number(entry))
            raise where.error(f"entry ({i}, {j}) is {_kind(row[j])}, expected a number", field)
    if not value:
        return np.zeros((0, cols))
    return _to_float_array(value, field, where).reshape(len(value), cols)


def _parse_triplet(value: dict, field: str, where: _Where, binary: bool, want_rows: int,
                   want_cols: int, shape_text: str) -> sp.csr_matrix:
    _check_keys(value, _TRIPLET_KEYS, _TRIPLET_KEYS, where, field, inner="sparse triplet")
    shape = value["shape"]
    if (not isinstance(shape, list) or len(shape) != 2
            or not all(type(d) is int and d >= 0 for d in shape)):
        raise where.error(f"sparse 'shape' must be [rows, cols] of non-negative integers, "
                          f"got {shape!r:.60}", field)
    r, c = shape
    if (r, c) != (want_rows, want_cols):
        raise where.error(f"expected a {shape_text} matrix, got shape {(r, c)}", field)
    rows = _parse_index_array(value["rows"], "rows", field, where, binary)
    cols = _parse_index_array(value["cols"], "cols", field, where, binary)
    vals = _parse_vector(value["vals"], field, where, None, binary)
    if not rows.shape[0] == cols.shape[0] == vals.shape[0]:
        raise where.error(
            f"sparse 'rows', 'cols', 'vals' differ in length "
            f"({rows.shape[0]}, {cols.shape[0]}, {vals.shape[0]})", field
        )
    if rows.size and (rows.min() < 0 or rows.max() >= r):
        raise where.error(f"sparse row index out of range for {r} rows", field)
    if cols.size and (cols.min() < 0 or cols.max() >= c):
        raise where.error(f"sparse column index out of range for {c} columns", field)
    return sp.csr_matrix((vals, (rows, cols)), shape=(r, c))


def _parse_index_array(value: Any, key: str, field: str, where: _Where,
                       binary: bool) -> np.ndarray:
    if isinstance(value, dict) and binary:
        arr = _parse_raw(value, field, where)
        if arr.ndim != 1 or not np.all(arr == np.round(arr)):
            raise where.error(f"sparse {key!r} must be a 1-D array of integers", field)
        return arr.astype(np.int64)
    if not isinstance(value, list) or not all(type(v) is int for v in value):
        raise where.error(f"sparse {key!r} must be a list of integers", field)
    try:
        return np.array(value, dtype=np.int64).reshape(-1)
    except OverflowError as exc:
        raise where.error(f"sparse {key!r} index out of range", field) from exc


def _parse_raw(value: dict, field: str, where: _Where) -> np.ndarray:
    _check_keys(value, _RAW_KEYS, _RAW_KEYS, where, field, inner="raw array")
    dtype_text, shape, data = value["dtype"], value["shape"], value["data"]
    try:
        dtype = np.dtype(dtype_text) if isinstance(dtype_text, str) else None
    except TypeError:
        dtype = None
    if dtype is None or dtype.kind not in "fiu" or dtype.byteorder == ">":
        raise where.error(f"raw array dtype must be a little-endian numeric type such as "
                          f"'<f8', got {dtype_text!r:.40}", field)
    if not isinstance(shape, list) or not all(type(d) is int and d >= 0 for d in shape):
        raise where.error(f"raw array shape must be a list of non-negative integers, "
                          f"got {shape!r:.60}", field)
    if not isinstance(data, bytes):
        raise where.error(f"raw array data must be bytes, got {_kind(data)}", field)
    if any(d > _MAX_RAW_DIMENSION for d in shape):
        raise where.error(f"raw array shape {shape!r:.60} has a dimension above "
                          f"{_MAX_RAW_DIMENSION}", field)
    # Python integers: numpy's product wraps around (2**32 * 2**32 is 0 in int64).
    count = math.prod(shape)
    if len(data) != count * dtype.itemsize:
        raise where.error(f"raw array data has {len(data)} bytes, shape {shape} of "
                          f"{dtype.str} needs {count * dtype.itemsize}", field)
    return np.frombuffer(data, dtype=dtype).reshape(shape).astype(float)


def _kind(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, str):
        return f"a string {value!r:.40}"
    if isinstance(value, list):
        return f"a list of length {len(value)}"
    if isinstance(value, dict):
        return "an object"
    if isinstance(value, bytes):
        return "binary data"
    return type(value).__name__


# ---------------------------------------------------------------- writing


def _to_document(problem: CoupledProblem, binary: bool) -> dict[str, Any]:
    subs = []
    coupling_m = []
    for sub in problem.subproblems:
        where = _Where(name=sub.name)
        entry: dict[str, Any] = {
            "name": sub.name,
            "H": _write_matrix(sub.H, "H", where, binary),
            "f": _write_vector(sub.f, "f", where, binary),
        }
        for mat_key, rhs_key in (("A", "b"), ("Aeq", "beq")):
            mat, rhs = getattr(sub, mat_key), getattr(sub, rhs_key)
            if mat.shape[0] == 0:
                entry[mat_key] = entry[rhs_key] = None
            else:
                entry[mat_key] = _write_matrix(mat, mat_key, where, binary)
                entry[rhs_key] = _write_vector(rhs, rhs_key, where, binary)
        entry["lb"] = _write_bound(sub.lb, "lb", -np.inf, where, binary)
        entry["ub"] = _write_bound(sub.ub, "ub", np.inf, where, binary)
        subs.append(entry)
        coupling_m.append(_write_matrix(sub.M, "M", where, binary))
    return {
        "format": FORMAT,
        "subproblems": subs,
        "coupling": {"M": coupling_m, "n": _write_vector(problem.n, "n", _TOP, binary)},
        "meta": dict(problem.meta),
    }


def _raw(array: np.ndarray, dtype: str) -> dict[str, Any]:
    arr = np.ascontiguousarray(array, dtype=np.dtype(dtype))
    return {"dtype": dtype, "shape": list(arr.shape), "data": arr.tobytes()}


def _write_vector(vec: np.ndarray, field: str, where: _Where, binary: bool) -> Any:
    vec = np.asarray(vec, dtype=float).reshape(-1)
    if binary:
        return _raw(vec, "<f8")
    if not np.all(np.isfinite(vec)):
        raise where.error("NaN or Inf cannot be written to JSON", field)
    return vec.tolist()


def _write_bound(vec: np.ndarray, field: str, unbounded: float, where: _Where,
                 binary: bool) -> Any:
    vec = np.asarray(vec, dtype=float).reshape(-1)
    free = vec == unbounded
    if np.all(free):
        return None
    if binary:
        return _raw(vec, "<f8")
    if not np.all(np.isfinite(vec) | free):
        raise where.error("NaN or wrong-signed Inf cannot be written to JSON", field)
    return [None if is_free else value for value, is_free in zip(vec.tolist(), free, strict=True)]


def _write_matrix(mat: Matrix, field: str, where: _Where, binary: bool) -> Any:
    if sp.issparse(mat):
        coo = sp.coo_matrix(mat)
        shape = [int(coo.shape[0]), int(coo.shape[1])]
        if binary:
            return {"shape": shape, "rows": _raw(coo.row, "<i8"), "cols": _raw(coo.col, "<i8"),
                    "vals": _raw(coo.data, "<f8")}
        vals = np.asarray(coo.data, dtype=float)
        if not np.all(np.isfinite(vals)):
            raise where.error("NaN or Inf cannot be written to JSON", field)
        return {"shape": shape, "rows": coo.row.tolist(), "cols": coo.col.tolist(),
                "vals": vals.tolist()}
    dense = np.asarray(mat, dtype=float)
    if binary:
        return _raw(dense, "<f8")
    if not np.all(np.isfinite(dense)):
        raise where.error("NaN or Inf cannot be written to JSON", field)
    return dense.tolist()


def _plain(value: Any) -> Any:
    """Convert numpy scalars and arrays in ``meta`` to plain Python values."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not serializable")
