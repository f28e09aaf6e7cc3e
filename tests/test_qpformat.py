"""Round trips and error reporting of the paracoord-qp/1 format."""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import scipy.sparse as sp
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plants.random_qp import random_problem
from protocol.problem import CoupledProblem, make_subproblem
from protocol.qpformat import (
    FORMAT,
    dumps_json,
    dumps_msgpack,
    load_problem,
    loads_json,
    loads_msgpack,
    save_problem,
)
from protocol.validation import ProblemError
from tests.hypothesis_budget import examples

pytestmark = pytest.mark.timeout(120)

DATA = Path(__file__).parent / "data"
FIELDS = ("H", "A", "Aeq", "M")
VECTORS = ("f", "b", "beq", "lb", "ub")


def sample_problem() -> CoupledProblem:
    a = make_subproblem(
        "a", np.array([[2.0, 0.1], [0.1, 1.0]]), [0.1 + 0.2, -1 / 3], np.array([[1.0, 0.0],
                                                                              [0.0, 2.0]]),
        A=np.array([[1.0, 1.0]]), b=[2.0], Aeq=np.array([[1.0, -1.0]]), beq=[1e-300],
        lb=[-np.inf, 0.0], ub=[1.0, np.inf],
    )
    b = make_subproblem(
        "b", sp.diags([1.0, 2.0, 3.0]).tocsr(), [0.0, 1.0, -5.5],
        sp.csr_matrix(np.array([[0.0, 1.0, 1.0], [1.0, 0.0, 0.0]])),
        A=sp.csr_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])), b=[1.0, 1.0],
        lb=[-1.0, -np.inf, -1.0], ub=[1.0, 1.0, np.inf],
    )
    c = make_subproblem("c", np.zeros((1, 1)), [1.0], np.array([[0.0], [1.0]]),
                        lb=[0.0], ub=[3.0])
    return CoupledProblem([a, b, c], np.array([0.5, -2.0]), meta={"seed": 3, "tags": ["x"]})


def assert_same(p: CoupledProblem, q: CoupledProblem) -> None:
    assert len(p.subproblems) == len(q.subproblems)
    np.testing.assert_array_equal(p.n, q.n)
    assert p.meta == q.meta
    for s, t in zip(p.subproblems, q.subproblems, strict=True):
        assert s.name == t.name
        for field in FIELDS:
            x, y = getattr(s, field), getattr(t, field)
            if x.shape[0] > 0:  # empty blocks may come back dense
                assert sp.issparse(x) == sp.issparse(y), field
            dense_x = x.toarray() if sp.issparse(x) else np.asarray(x)
            dense_y = y.toarray() if sp.issparse(y) else np.asarray(y)
            assert dense_x.shape == dense_y.shape, field
            np.testing.assert_array_equal(dense_x, dense_y, err_msg=field)
        for field in VECTORS:
            np.testing.assert_array_equal(getattr(s, field), getattr(t, field), err_msg=field)


def test_json_round_trip_exact() -> None:
    p = sample_problem()
    assert_same(p, loads_json(dumps_json(p)))
    assert_same(p, loads_json(dumps_json(p, indent=2)))


def test_msgpack_round_trip_exact() -> None:
    p = sample_problem()
    assert_same(p, loads_msgpack(dumps_msgpack(p)))


def test_json_writes_null_for_infinite_bounds() -> None:
    doc = json.loads(dumps_json(sample_problem()))
    assert doc["format"] == FORMAT
    assert doc["subproblems"][0]["lb"] == [None, 0.0]
    assert doc["subproblems"][0]["ub"] == [1.0, None]
    assert doc["subproblems"][2]["A"] is None
    assert set(doc["subproblems"][1]["H"]) == {"shape", "rows", "cols", "vals"}


@pytest.mark.parametrize("kind", ["mixed", "equality", "psd"])
def test_random_problem_round_trip(kind: str) -> None:
    p = random_problem(5, 6, 4, seed=11, kind=kind, size_jitter=0.3)
    assert_same(p, loads_json(dumps_json(p)))
    assert_same(p, loads_msgpack(dumps_msgpack(p)))


@pytest.mark.parametrize("suffix", [".json", ".msgpack", ".pcqp", ".dat"])
def test_save_and_load_files(tmp_path: Path, suffix: str) -> None:
    p = sample_problem()
    path = tmp_path / f"problem{suffix}"
    save_problem(p, path)
    assert_same(p, load_problem(path))
    assert_same(p, load_problem(str(path)))


def test_load_detects_content_over_suffix(tmp_path: Path) -> None:
    p = sample_problem()
    binary = tmp_path / "really_msgpack.json"
    binary.write_bytes(dumps_msgpack(p))
    assert_same(p, load_problem(binary))
    text = tmp_path / "really_json.pcqp"
    text.write_text("\n  " + dumps_json(p), encoding="utf-8")
    assert_same(p, load_problem(text))


def test_example_file_loads() -> None:
    p = load_problem(DATA / "small_coupled.json")
    assert [s.name for s in p.subproblems] == ["tank1", "tank2", "pump"]
    assert [s.n_vars for s in p.subproblems] == [2, 3, 1]
    assert p.n_coupling == 2
    tank1, tank2, pump = p.subproblems
    assert tank1.lb[1] == -np.inf and tank2.ub[2] == np.inf
    assert sp.issparse(tank2.H) and sp.issparse(tank2.M)
    assert tank2.n_eq == 1 and tank1.n_ineq == 1
    assert np.all(np.isinf(pump.lb)) and pump.n_ineq == 0
    assert p.meta["units"] == "none"


# ------------------------------------------------------------------ errors


def doc() -> dict[str, Any]:
    return json.loads(dumps_json(sample_problem()))


def error_of(document: Any) -> ProblemError:
    text = document if isinstance(document, str) else json.dumps(document)
    with pytest.raises(ProblemError) as info:
        loads_json(text)
    return info.value


def test_malformed_json_has_line_and_column() -> None:
    err = error_of('{\n  "format": "paracoord-qp/1",\n  "subproblems": [1,,]\n}')
    assert err.field == "document"
    assert "line 3, column" in str(err)


def test_unknown_format() -> None:
    d = doc()
    d["format"] = "paracoord-qp/2"
    err = error_of(d)
    assert err.field == "format"
    assert "unknown format 'paracoord-qp/2'; this version reads 'paracoord-qp/1'" in str(err)


def test_missing_format() -> None:
    d = doc()
    del d["format"]
    err = error_of(d)
    assert err.field == "format" and "missing format" in str(err)


def test_not_an_object() -> None:
    assert error_of([1, 2]).field == "document"
    assert error_of('"text"').field == "document"


@pytest.mark.parametrize("key", ["subproblems", "coupling"])
def test_missing_top_level_key(key: str) -> None:
    d = doc()
    del d[key]
    err = error_of(d)
    assert err.field == key and "missing" in str(err)


@pytest.mark.parametrize("key", ["name", "H", "f"])
def test_missing_subproblem_key(key: str) -> None:
    d = doc()
    del d["subproblems"][1][key]
    err = error_of(d)
    assert err.field == key
    assert err.index == 1
    assert "subproblem #1" in str(err)


def test_message_names_position_and_name() -> None:
    d = doc()
    d["subproblems"][1]["lb"] = [0.0, 1.0]
    err = error_of(d)
    assert str(err) == "subproblem #1 ('b'): field 'lb': expected a list of 3 numbers, got 2"
    assert (err.field, err.subproblem, err.index) == ("lb", "b", 1)


Mutation = tuple[str, str, Any, str, str]

MUTATIONS: list[Mutation] = [
    ("f string", "f", "abc", "f", "expected a list of numbers"),
    ("f entry string", "f", [1.0, "2"], "f", "entry 1 is a string"),
    ("f entry bool", "f", [1.0, True], "f", "entry 1 is a boolean"),
    ("H ragged", "H", [[2.0, 0.1], [0.1]], "H", "ragged matrix: row 1 has 1 entries"),
    ("H wrong rows", "H", [[2.0, 0.1]], "H",
     "expected a 2 x 2 (len(f) x len(f)) matrix, got 1 rows"),
    ("H row not list", "H", [[2.0, 0.1], 3.0], "H", "row 1 is float"),
    ("H entry null", "H", [[2.0, None], [0.1, 1.0]], "H", "entry (0, 1) is null"),
    ("H number", "H", 7, "H", "list of rows"),
    ("A wrong cols", "A", [[1.0, 1.0, 1.0]], "A", "ragged matrix"),
    ("b length", "b", [1.0, 2.0], "A", "expected a 2 x 2 (len(b) x len(f)) matrix, got 1 rows"),
    ("b without A", "A", None, "b", "given without 'A'"),
    ("lb object", "lb", {"x": 1}, "lb", "got an object"),
    ("ub entry string", "ub", [1.0, "inf"], "ub", "entry 1"),
    ("unknown key", "Ub", [1.0, 2.0], "subproblems", "unknown key(s) ['Ub']"),
    ("triplet bad index", "H", {"shape": [2, 2], "rows": [0, 2], "cols": [0, 1],
                                "vals": [1.0, 1.0]}, "H", "row index out of range"),
    ("triplet lengths", "H", {"shape": [2, 2], "rows": [0], "cols": [0, 1],
                              "vals": [1.0, 1.0]}, "H", "differ in length"),
    ("triplet shape", "H", {"shape": [2], "rows": [], "cols": [], "vals": []}, "H",
     "sparse 'shape'"),
    ("triplet wrong shape", "H", {"shape": [3, 2], "rows": [], "cols": [], "vals": []}, "H",
     "expected a 2 x 2 (len(f) x len(f)) matrix, got shape (3, 2)"),
    ("triplet huge shape", "A", {"shape": [10**12, 2], "rows": [], "cols": [], "vals": []},
     "A", "got shape (1000000000000, 2)"),
    ("b not numbers", "b", ["x"], "b", "entry 0 is a string"),
    ("triplet float index", "H", {"shape": [2, 2], "rows": [0.5], "cols": [0],
                                  "vals": [1.0]}, "H", "list of integers"),
    ("triplet missing vals", "H", {"shape": [2, 2], "rows": [0], "cols": [0]}, "H",
     "missing key 'vals'"),
    ("huge number", "f", [10**400, 1.0], "f", "out of range"),
]


@pytest.mark.parametrize(("label", "key", "value", "field", "fragment"), MUTATIONS,
                         ids=[m[0] for m in MUTATIONS])
def test_subproblem_field_errors(label: str, key: str, value: Any, field: str,
                                 fragment: str) -> None:
    d = doc()
    d["subproblems"][0][key] = value
    err = error_of(d)
    assert err.field == field, str(err)
    assert err.index == 0 and err.subproblem == "a", str(err)
    assert fragment in str(err), str(err)


def test_m_list_length() -> None:
    d = doc()
    d["coupling"]["M"] = d["coupling"]["M"][:2]
    err = error_of(d)
    assert err.field == "M" and err.subproblem is None
    assert "expected a list of 3 matrices (one per subproblem), got 2" in str(err)


def test_m_block_rows_must_match_n() -> None:
    d = doc()
    d["coupling"]["M"][2] = [[1.0]]
    err = error_of(d)
    assert (err.field, err.subproblem, err.index) == ("M", "c", 2)


def test_coupling_n_not_numbers() -> None:
    d = doc()
    d["coupling"]["n"] = [1.0, None]
    err = error_of(d)
    assert err.field == "n" and err.subproblem is None


def test_meta_must_be_object() -> None:
    d = doc()
    d["meta"] = [1]
    assert error_of(d).field == "meta"


def test_subproblem_not_object() -> None:
    d = doc()
    d["subproblems"][2] = "c"
    err = error_of(d)
    assert err.index == 2 and err.field == "subproblems"


def test_null_entries_in_bounds_are_unbounded() -> None:
    d = doc()
    d["subproblems"][0]["lb"] = [None, None]
    d["subproblems"][0]["ub"] = None
    p = loads_json(json.dumps(d))
    assert np.all(p.subproblems[0].lb == -np.inf) and np.all(p.subproblems[0].ub == np.inf)


def test_missing_optional_keys_mean_absent() -> None:
    d = doc()
    for key in ("A", "b", "Aeq", "beq", "lb", "ub"):
        del d["subproblems"][0][key]
    del d["meta"]
    p = loads_json(json.dumps(d))
    s = p.subproblems[0]
    assert s.n_ineq == 0 and s.n_eq == 0 and p.meta == {}


def test_missing_file() -> None:
    with pytest.raises(ProblemError) as info:
        load_problem("/nonexistent/problem.json")
    assert info.value.field == "file"


def test_msgpack_garbage() -> None:
    with pytest.raises(ProblemError) as info:
        loads_msgpack(b"\x81\xc1\xff")
    assert info.value.field == "document"


def test_msgpack_raw_array_errors() -> None:
    good = msgpack.unpackb(dumps_msgpack(sample_problem()), raw=False)
    bad = dict(good)
    bad["subproblems"] = [dict(s) for s in good["subproblems"]]
    bad["subproblems"][0]["f"] = {"dtype": "<f8", "shape": [2], "data": b"\x00" * 15}
    with pytest.raises(ProblemError, match="needs 16") as info:
        loads_msgpack(msgpack.packb(bad, use_bin_type=True))
    assert (info.value.field, info.value.subproblem) == ("f", "a")
    bad["subproblems"][0]["f"] = {"dtype": ">f8", "shape": [2], "data": b"\x00" * 16}
    with pytest.raises(ProblemError, match="little-endian"):
        loads_msgpack(msgpack.packb(bad, use_bin_type=True))
    bad["subproblems"][0]["f"] = {"dtype": "nonsense", "shape": [2], "data": b"\x00" * 16}
    with pytest.raises(ProblemError, match="dtype"):
        loads_msgpack(msgpack.packb(bad, use_bin_type=True))


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62, 4], [0, 2**62], [2**63, 0]])
def test_msgpack_raw_array_shape_beyond_index_range(shape: list[int]) -> None:
    # 2**32 * 2**32 wraps to 0 in int64: an empty buffer must not pass the size check.
    good = msgpack.unpackb(dumps_msgpack(sample_problem()), raw=False)
    good["subproblems"][0]["H"] = {"dtype": "<f8", "shape": shape, "data": b""}
    with pytest.raises(ProblemError, match="dimension above") as info:
        loads_msgpack(msgpack.packb(good, use_bin_type=True))
    assert (info.value.field, info.value.subproblem) == ("H", "a")


def test_duplicate_keys_are_refused_not_overwritten() -> None:
    text = dumps_json(sample_problem())
    inner = text.replace('"name": "a",', '"name": "a", "ub": [0.1, 0.1],', 1)
    assert inner != text
    with pytest.raises(ProblemError, match="duplicate key 'ub'"):
        loads_json(inner)
    top = text.replace('"format":', '"coupling": {}, "format":', 1)
    with pytest.raises(ProblemError, match="duplicate key 'coupling'"):
        loads_json(top)
    pairs = msgpack.packb({"format": "x"}, use_bin_type=True)
    # A map of two entries with the same key, written byte by byte (a dict cannot hold it).
    twice = b"\x82" + pairs[1:] + pairs[1:]
    with pytest.raises(ProblemError, match="duplicate key 'format'"):
        loads_msgpack(twice)


def test_msgpack_accepts_json_style_lists() -> None:
    p = sample_problem()
    doc_json = json.loads(dumps_json(p))
    assert_same(p, loads_msgpack(msgpack.packb(doc_json, use_bin_type=True)))


def test_dumps_rejects_nan_in_json() -> None:
    p = sample_problem()
    sub = p.subproblems[0]
    bad = CoupledProblem([dataclasses.replace(sub, f=np.array([np.nan, 0.0])),
                          *p.subproblems[1:]], p.n)
    with pytest.raises(ProblemError) as info:
        dumps_json(bad)
    assert (info.value.field, info.value.subproblem) == ("f", "a")


# ------------------------------------------------------------------ fuzzing

_json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-5, 5) | st.floats(allow_nan=False, width=32)
    | st.text(max_size=3),
    lambda children: st.lists(children, max_size=3)
    | st.dictionaries(st.sampled_from(["shape", "rows", "cols", "vals", "x"]), children,
                      max_size=4),
    max_leaves=8,
)


def _paths(value: Any, prefix: tuple = ()) -> list[tuple]:
    out = [prefix]
    if isinstance(value, dict):
        for k, v in value.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(value, list):
        for i, v in enumerate(value):
            out += _paths(v, (*prefix, i))
    return out


BASE_DOC = json.loads(dumps_json(sample_problem()))
BASE_PATHS = _paths(BASE_DOC)[1:]


def _set(document: Any, path: tuple, value: Any) -> Any:
    node = document
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return document


@settings(max_examples=examples(300), deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.sampled_from(BASE_PATHS), _json_values)
def test_fuzz_json_only_problem_errors(path: tuple, value: Any) -> None:
    document = _set(json.loads(json.dumps(BASE_DOC)), path, value)
    with contextlib.suppress(ProblemError):
        loads_json(json.dumps(document))


@settings(max_examples=examples(200), deadline=None)
@given(st.binary(max_size=64))
def test_fuzz_msgpack_bytes(data: bytes) -> None:
    with contextlib.suppress(ProblemError):
        loads_msgpack(data)


@settings(max_examples=examples(200), deadline=None)
@given(st.text(max_size=40))
def test_fuzz_json_text(text: str) -> None:
    with contextlib.suppress(ProblemError):
        loads_json(text)
