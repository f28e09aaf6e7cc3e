"""The random problem generators: determinism, validity, and the promised structure."""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.sparse as sp

from coordinator.baselines.centralized import solve_centralized
from plants.random_qp import FEASIBLE_KINDS, INFEASIBLE_KINDS, KINDS, random_problem
from protocol.problem import CoupledProblem, Subproblem
from protocol.qpformat import dumps_msgpack
from protocol.validation import validate_problem

pytestmark = pytest.mark.timeout(120)


def local_only(sub: Subproblem) -> CoupledProblem:
    """``sub`` on its own, without coupling rows."""
    from dataclasses import replace

    return CoupledProblem([replace(sub, M=sp.csr_matrix((0, sub.n_vars)))], np.zeros(0))


def test_kind_lists() -> None:
    assert set(KINDS) == set(FEASIBLE_KINDS) | set(INFEASIBLE_KINDS)
    assert not set(FEASIBLE_KINDS) & set(INFEASIBLE_KINDS)
    assert "mixed" in FEASIBLE_KINDS and len(KINDS) == 10


@pytest.mark.parametrize("kind", KINDS)
def test_deterministic_per_seed(kind: str) -> None:
    a = random_problem(4, 5, 3, seed=7, kind=kind, size_jitter=0.4)
    b = random_problem(4, 5, 3, seed=7, kind=kind, size_jitter=0.4)
    c = random_problem(4, 5, 3, seed=8, kind=kind, size_jitter=0.4)
    assert dumps_msgpack(a) == dumps_msgpack(b)
    assert dumps_msgpack(a) != dumps_msgpack(c)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(("subsystems", "size", "coupling", "jitter"),
                         [(1, 1, 1, 0.0), (2, 1, 1, 0.0), (5, 7, 4, 0.5), (12, 3, 10, 0.0)])
def test_valid_and_structured(kind: str, subsystems: int, size: int, coupling: int,
                              jitter: float) -> None:
    p = random_problem(subsystems, size, coupling, seed=3, kind=kind, size_jitter=jitter)
    validate_problem(p)
    assert len(p.subproblems) == subsystems and p.n_coupling == coupling
    assert p.meta["generator"] == "random" and p.meta["kind"] == kind and p.meta["seed"] == 3
    assert p.meta["feasible"] == (kind in FEASIBLE_KINDS)
    if jitter == 0.0:
        assert all(s.n_vars == size for s in p.subproblems)
    touches = np.zeros((coupling, subsystems), dtype=bool)
    for i, s in enumerate(p.subproblems):
        assert sp.issparse(s.M)
        touches[s.touched_rows(), i] = True
    assert touches.any(axis=0).all(), "every subproblem touches a coupling row"
    assert (touches.sum(axis=1) >= min(2, subsystems)).all(), "each row touches >= 2"


def test_sizes_jitter() -> None:
    p = random_problem(30, 10, 5, seed=0, size_jitter=0.5)
    sizes = {s.n_vars for s in p.subproblems}
    assert len(sizes) > 3 and min(sizes) >= 5 and max(sizes) <= 15


@pytest.mark.parametrize("kind", FEASIBLE_KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_feasible_kinds_are_optimal(kind: str, seed: int) -> None:
    p = random_problem(5, 6, 4, seed=seed, kind=kind, size_jitter=0.3)
    r = solve_centralized(p, "piqp")
    assert r.status == "optimal", r.message


@pytest.mark.parametrize("kind", INFEASIBLE_KINDS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_infeasible_kinds_are_infeasible(kind: str, seed: int) -> None:
    p = random_problem(5, 6, 4, seed=seed, kind=kind, size_jitter=0.3)
    for solver in ("piqp", "clarabel"):
        assert solve_centralized(p, solver).status == "infeasible", solver


@pytest.mark.parametrize("seed", [0, 1])
def test_infeasible_local_has_exactly_one_bad_subproblem(seed: int) -> None:
    p = random_problem(5, 4, 3, seed=seed, kind="infeasible_local")
    statuses = {s.name: solve_centralized(local_only(s)).status for s in p.subproblems}
    bad = [name for name, status in statuses.items() if status == "infeasible"]
    assert bad == [p.meta["infeasible_subproblem"]]
    assert all(status == "optimal" for name, status in statuses.items() if name not in bad)


@pytest.mark.parametrize("seed", [0, 1])
def test_infeasible_coupling_is_locally_feasible(seed: int) -> None:
    p = random_problem(5, 4, 3, seed=seed, kind="infeasible_coupling")
    for s in p.subproblems:
        assert np.all(np.isfinite(s.lb)) and np.all(np.isfinite(s.ub))
        assert solve_centralized(local_only(s)).status == "optimal"
    assert 0 <= p.meta["infeasible_row"] < p.n_coupling


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_licq_has_dependent_active_rows(seed: int) -> None:
    p = random_problem(4, 6, 3, seed=seed, kind="licq")
    r = solve_centralized(p, "piqp")
    assert r.status == "optimal"
    for s, x in zip(p.subproblems, r.x, strict=True):
        active = np.abs(s.A @ x - s.b) <= 1e-7 * (1 + np.abs(s.b))
        rows = s.A[active]
        assert rows.shape[0] >= 3, s.name
        assert np.linalg.matrix_rank(rows, tol=1e-8) < rows.shape[0], s.name


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_weakly_active_has_active_row_with_zero_multiplier(seed: int) -> None:
    p = random_problem(4, 6, 3, seed=seed, kind="weakly_active")
    # ProxQP lands exactly on the active set; interior-point solutions keep
    # weakly active rows ~sqrt(tol) away from it, so check them loosely.
    for solver, tight in (("proxsuite", 1e-7), ("piqp", 1e-3)):
        r = solve_centralized(p, solver)
        assert r.status == "optimal"
        for s, x, mu in zip(p.subproblems, r.x, r.info["ineq_multipliers"], strict=True):
            slack = s.b - s.A @ x
            weak = (np.abs(slack) <= tight) & (np.abs(mu) <= tight)
            assert weak.any(), (solver, s.name, slack, mu)
            # Independent of the solver's multipliers: on the exact solution,
            # stationarity must hold with zero weight on the weak rows.
            if solver == "proxsuite":
                active = np.abs(slack) <= tight
                assert np.all((x - s.lb > 1e-6) & (s.ub - x > 1e-6)), "bounds inactive"
                grad = s.H @ x + s.f + s.M.T @ r.lam
                coef, *_ = np.linalg.lstsq(s.A[active].T, -grad, rcond=None)
                assert np.linalg.norm(s.A[active].T @ coef + grad) < 1e-6
                assert np.min(np.abs(coef)) < 1e-6


def test_psd_kind_has_rank_deficient_bounded_hessian() -> None:
    p = random_problem(3, 8, 2, seed=0, kind="psd")
    for s in p.subproblems:
        eig = np.linalg.eigvalsh(np.asarray(s.H))
        assert np.sum(eig > 1e-9) == 4
        assert np.all(np.isfinite(s.lb)) and np.all(np.isfinite(s.ub))


def test_zero_hessian_kind() -> None:
    p = random_problem(3, 9, 2, seed=0, kind="zero_hessian")
    for s in p.subproblems:
        H = np.asarray(s.H)
        assert np.sum(~H.any(axis=0)) == 3
        assert np.all(np.isfinite(s.lb)) and np.all(np.isfinite(s.ub))


def test_redundant_kind_copies_bounds() -> None:
    p = random_problem(3, 6, 2, seed=0, kind="redundant")
    for s in p.subproblems:
        A = np.asarray(s.A)
        copies = 0
        for i in np.flatnonzero(np.count_nonzero(A, axis=1) == 1):
            j = int(np.flatnonzero(A[i])[0])
            copies += (A[i, j] == 1.0 and s.b[i] == s.ub[j]) or (
                A[i, j] == -1.0 and s.b[i] == -s.lb[j])
        assert copies >= 4, s.name


def test_equality_and_mixed_kinds() -> None:
    p = random_problem(4, 8, 2, seed=0, kind="equality")
    assert all(s.n_eq == 2 for s in p.subproblems)
    mixed = random_problem(20, 5, 6, seed=0, kind="mixed")
    assert len(mixed.meta["kinds"]) == 20 and len(set(mixed.meta["kinds"])) >= 3


def test_generation_is_fast() -> None:
    random_problem(200, 20, 100, seed=0, kind="mixed")  # warm-up (imports, caches)
    start = time.perf_counter()
    random_problem(200, 20, 100, seed=1, kind="mixed")
    # The target is < 0.5 s; allow slack for loaded CI machines.
    assert time.perf_counter() - start < 1.5


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "nope"}, "unknown kind"),
        ({"subsystems": 0}, "subsystems"),
        ({"coupling": 0, "kind": "infeasible_coupling"}, "coupling row"),
        ({"density": 0.0}, "density"),
        ({"size_jitter": 1.0}, "size_jitter"),
    ],
)
def test_argument_errors(kwargs: dict, match: str) -> None:
    args = {"subsystems": 3, "size": 4, "coupling": 2, "seed": 0, **kwargs}
    with pytest.raises(ValueError, match=match):
        random_problem(**args)
