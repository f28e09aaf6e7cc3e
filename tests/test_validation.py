"""Every check of protocol.validation reports the right field and subproblem."""

from __future__ import annotations

import dataclasses
import json
import pickle
from collections.abc import Callable

import numpy as np
import pytest
import scipy.sparse as sp

from protocol.problem import CoupledProblem, make_subproblem
from protocol.qpformat import dumps_json, loads_json
from protocol.validation import ProblemError, validate_problem

pytestmark = pytest.mark.timeout(120)


def base_problem() -> CoupledProblem:
    """Two valid subproblems ('tank1' dense, 'tank2' sparse) and one coupling row."""
    a = make_subproblem(
        "tank1", np.array([[2.0, 0.5], [0.5, 1.0]]), [1.0, -1.0], np.array([[1.0, 0.0]]),
        A=np.array([[1.0, 1.0]]), b=[2.0], Aeq=np.array([[1.0, -1.0]]), beq=[0.0],
        lb=[-np.inf, 0.0], ub=[1.0, np.inf],
    )
    b = make_subproblem(
        "tank2", sp.diags([1.0, 2.0, 3.0]).tocsr(), [0.0, 1.0, 0.0],
        sp.csr_matrix(np.array([[0.0, 1.0, 1.0]])),
        A=sp.csr_matrix(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])), b=[1.0, 1.0],
        lb=[-1.0, -1.0, -1.0], ub=[1.0, 1.0, 1.0],
    )
    return CoupledProblem([a, b], np.array([0.5]), meta={"case": "base"})


def with_sub(problem: CoupledProblem, index: int, **changes: object) -> CoupledProblem:
    subs = list(problem.subproblems)
    subs[index] = dataclasses.replace(subs[index], **changes)
    return dataclasses.replace(problem, subproblems=subs)


def expect(problem: CoupledProblem, field: str, sub: str | None, fragment: str) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        validate_problem(problem)
    err = info.value
    assert err.field == field, str(err)
    assert err.subproblem == sub, str(err)
    text = str(err)
    assert f"field '{field}'" in text
    if sub is not None:
        assert f"'{sub}'" in text
    assert fragment in text, text
    return err


def test_valid_problem_passes() -> None:
    validate_problem(base_problem())


def test_near_symmetric_and_near_psd_pass() -> None:
    H = np.array([[1.0, 1.0], [1.0 + 1e-12, 1.0]])  # min eig ~ 0, asymmetry within tolerance
    p = with_sub(base_problem(), 0, H=H)
    validate_problem(p)


Case = tuple[str, Callable[[CoupledProblem], CoupledProblem], str, str | None, str]

P0, P1 = "tank1", "tank2"

CASES: list[Case] = [
    ("H shape", lambda p: with_sub(p, 0, H=np.eye(3)), "H", P0, "expected shape (2, 2)"),
    ("H 1-D", lambda p: with_sub(p, 0, H=np.ones(2)), "H", P0, "2-D"),
    ("f 2-D", lambda p: with_sub(p, 0, f=np.ones((2, 1))), "f", P0, "1-D"),
    ("A cols", lambda p: with_sub(p, 0, A=np.ones((1, 3))), "A", P0, "expected shape (1, 2)"),
    ("A vs b", lambda p: with_sub(p, 0, b=np.ones(2)), "A", P0, "len(b) x n"),
    ("Aeq vs beq", lambda p: with_sub(p, 0, beq=np.ones(3)), "Aeq", P0, "(3, 2)"),
    ("lb length", lambda p: with_sub(p, 1, lb=np.zeros(2)), "lb", P1, "expected length 3"),
    ("ub length", lambda p: with_sub(p, 1, ub=np.zeros(4)), "ub", P1, "expected length 3"),
    ("M cols", lambda p: with_sub(p, 1, M=sp.csr_matrix((1, 2))), "M", P1, "(1, 3)"),
    ("M rows vs n", lambda p: with_sub(p, 0, M=np.ones((2, 2))), "M", P0, "k = len(problem.n)"),
    ("NaN in H", lambda p: with_sub(p, 0, H=np.array([[np.nan, 0], [0, 1.0]])), "H", P0,
     "NaN or Inf at (0, 0)"),
    ("Inf in f", lambda p: with_sub(p, 0, f=np.array([0.0, np.inf])), "f", P0,
     "NaN or Inf at index 1"),
    ("NaN in b", lambda p: with_sub(p, 0, b=np.array([np.nan])), "b", P0, "NaN or Inf"),
    ("Inf in A", lambda p: with_sub(p, 0, A=np.array([[1.0, -np.inf]])), "A", P0, "(0, 1)"),
    ("NaN in beq", lambda p: with_sub(p, 0, beq=np.array([np.nan])), "beq", P0, "NaN"),
    ("Inf in Aeq", lambda p: with_sub(p, 0, Aeq=np.array([[np.inf, 1.0]])), "Aeq", P0, "Inf"),
    ("NaN in M", lambda p: with_sub(p, 0, M=np.array([[np.nan, 0.0]])), "M", P0, "NaN"),
    ("NaN in sparse A", lambda p: with_sub(p, 1, A=sp.csr_matrix(np.array(
        [[1.0, 0.0, 0.0], [0.0, 0.0, np.nan]]))), "A", P1, "(1, 2)"),
    ("Inf in sparse M", lambda p: with_sub(p, 1, M=sp.csr_matrix(np.array(
        [[0.0, np.inf, 1.0]]))), "M", P1, "(0, 1)"),
    ("lb +inf", lambda p: with_sub(p, 0, lb=np.array([np.inf, 0.0])), "lb", P0,
     "only -inf is allowed"),
    ("lb NaN", lambda p: with_sub(p, 0, lb=np.array([0.0, np.nan])), "lb", P0, "index 1"),
    ("ub -inf", lambda p: with_sub(p, 0, ub=np.array([1.0, -np.inf])), "ub", P0,
     "only +inf is allowed"),
    ("ub NaN", lambda p: with_sub(p, 0, ub=np.array([np.nan, 1.0])), "ub", P0, "index 0"),
    ("lb > ub", lambda p: with_sub(p, 1, lb=np.array([-1.0, 2.0, -1.0])), "lb", P1,
     "lb > ub at index 1"),
    ("asymmetric H", lambda p: with_sub(p, 0, H=np.array([[2.0, 0.8], [0.5, 1.0]])), "H", P0,
     "not symmetric (max |H - H'| = 0.3)"),
    ("asymmetric sparse H", lambda p: with_sub(p, 1, H=sp.csr_matrix(np.array(
        [[1.0, 0.1, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]))), "H", P1, "not symmetric"),
    ("indefinite H", lambda p: with_sub(p, 0, H=np.array([[1.0, 2.0], [2.0, 1.0]])), "H", P0,
     "not positive semidefinite (min eigenvalue = -1)"),
    ("indefinite sparse H", lambda p: with_sub(p, 1, H=sp.diags([1.0, -1e-3, 1.0]).tocsr()),
     "H", P1, "not positive semidefinite"),
    ("duplicate name", lambda p: with_sub(p, 1, name=P0), "name", P0, "duplicate"),
    ("n has NaN", lambda p: dataclasses.replace(p, n=np.array([np.nan])), "n", None, "NaN"),
    ("n 2-D", lambda p: dataclasses.replace(p, n=np.ones((1, 1))), "n", None, "1-D"),
    ("no subproblems", lambda p: dataclasses.replace(p, subproblems=[]), "subproblems", None,
     "no subproblems"),
    ("huge f", lambda p: with_sub(p, 0, f=np.array([1e308, 0.0])), "f", P0,
     "entry 1e+308 at index 0 is beyond 1e+20"),
    ("huge n", lambda p: dataclasses.replace(p, n=np.array([-1e21])), "n", None, "beyond 1e+20"),
    ("huge finite ub", lambda p: with_sub(p, 0, ub=np.array([1.0, 1e30])), "ub", P0,
     "write inf for a missing bound"),
    ("huge lb", lambda p: with_sub(p, 0, lb=np.array([-1e300, 0.0])), "lb", P0, "index 0"),
    ("huge H", lambda p: with_sub(p, 0, H=np.array([[1e21, 0], [0, 1.0]])), "H", P0,
     "at (0, 0)"),
    ("huge sparse M", lambda p: with_sub(p, 1, M=sp.csr_matrix(np.array(
        [[0.0, 1e25, 1.0]]))), "M", P1, "at (0, 1)"),
    ("no variables", lambda p: with_sub(p, 1, H=np.zeros((0, 0)), f=np.zeros(0),
                                         M=np.zeros((1, 0)), A=np.zeros((0, 0)), b=np.zeros(0),
                                         lb=np.zeros(0), ub=np.zeros(0)),
     "f", P1, "no variables"),
]


@pytest.mark.parametrize(("label", "mutate", "field", "sub", "fragment"), CASES,
                         ids=[c[0] for c in CASES])
def test_errors(label: str, mutate: Callable[[CoupledProblem], CoupledProblem], field: str,
                sub: str | None, fragment: str) -> None:
    expect(mutate(base_problem()), field, sub, fragment)


def test_empty_name_reports_position() -> None:
    err = expect(with_sub(base_problem(), 1, name=""), "name", None, "subproblem #1")
    assert err.index == 1


def test_message_format_matches_documented_example() -> None:
    H = np.array([[2.0, 0.8], [0.5, 1.0]])
    sub = dataclasses.replace(base_problem().subproblems[0], name="tank3", H=H)
    p = dataclasses.replace(base_problem(), subproblems=[sub, base_problem().subproblems[1]])
    with pytest.raises(ProblemError) as info:
        validate_problem(p)
    assert str(info.value) == "subproblem 'tank3': field 'H': not symmetric (max |H - H'| = 0.3)"


def test_problem_level_message_and_type() -> None:
    with pytest.raises(ValueError, match=r"^problem: field 'subproblems': no subproblems"):
        validate_problem(dataclasses.replace(base_problem(), subproblems=[]))


def test_error_pickles_with_attributes() -> None:
    err = ProblemError("bad", "lb", "s1", 3)
    back = pickle.loads(pickle.dumps(err))
    assert (back.field, back.subproblem, back.index, str(back)) == ("lb", "s1", 3, str(err))


def test_large_sparse_hessian_uses_eigsh() -> None:
    n = 3001
    diag = np.linspace(1.0, 2.0, n)
    ok = make_subproblem("big", sp.diags(diag).tocsr(), np.zeros(n), sp.csr_matrix((1, n)))
    validate_problem(CoupledProblem([ok], np.zeros(1)))
    diag[17] = -0.5
    bad = dataclasses.replace(ok, H=sp.diags(diag).tocsr())
    expect(CoupledProblem([bad], np.zeros(1)), "H", "big", "min eigenvalue = -0.5")


def test_zero_hessian_is_psd() -> None:
    p = with_sub(base_problem(), 0, H=np.zeros((2, 2)))
    validate_problem(p)


# ------------------------------------------------------------------ through JSON


def base_document() -> dict:
    return json.loads(dumps_json(base_problem()))


def json_error(doc: dict) -> ProblemError:
    with pytest.raises(ProblemError) as info:
        loads_json(json.dumps(doc))
    return info.value


def test_json_asymmetric_hessian() -> None:
    doc = base_document()
    doc["subproblems"][0]["H"] = [[2.0, 0.8], [0.5, 1.0]]
    err = json_error(doc)
    assert (err.field, err.subproblem) == ("H", "tank1")
    assert "not symmetric" in str(err)


def test_json_indefinite_sparse_hessian() -> None:
    doc = base_document()
    doc["subproblems"][1]["H"] = {"shape": [3, 3], "rows": [0, 1, 2], "cols": [0, 1, 2],
                                  "vals": [1.0, -1.0, 1.0]}
    err = json_error(doc)
    assert (err.field, err.subproblem) == ("H", "tank2")
    assert "positive semidefinite" in str(err)


def test_json_crossed_bounds() -> None:
    doc = base_document()
    doc["subproblems"][1]["lb"] = [0.0, 2.0, 0.0]
    err = json_error(doc)
    assert (err.field, err.subproblem) == ("lb", "tank2")


def test_json_duplicate_names() -> None:
    doc = base_document()
    doc["subproblems"][1]["name"] = "tank1"
    err = json_error(doc)
    assert (err.field, err.subproblem) == ("name", "tank1")
    assert "duplicate" in str(err)


def test_json_infinite_cost_literal() -> None:
    doc_text = dumps_json(base_problem()).replace('"f": [1.0, -1.0]', '"f": [Infinity, -1.0]')
    with pytest.raises(ProblemError) as info:
        loads_json(doc_text)
    assert (info.value.field, info.value.subproblem) == ("f", "tank1")


def test_json_zero_subproblems() -> None:
    doc = base_document()
    doc["subproblems"] = []
    doc["coupling"]["M"] = []
    err = json_error(doc)
    assert (err.field, err.subproblem) == ("subproblems", None)

