"""Centralized baseline: stack the coupled problem into one sparse QP and solve it.

Used as the reference ("oracle") for every distributed method, so all three
back ends are set up with tight tolerances.

Multiplier sign convention
--------------------------
``SolveResult.lam`` are the multipliers of the coupling rows in the Lagrangian

    L(x, lam) = J(x) + lam' (sum_i M_i x_i - n) + (local terms),

so that at an optimum ``H_i x_i + f_i + M_i' lam + (local multiplier terms) = 0``
and, by the envelope theorem, ``d opt / d n = -lam``.  PIQP, ProxQP and
Clarabel all report equality multipliers in exactly this sign (checked by
finite differences in ``tests/test_centralized.py``), so no flip is needed.
Local inequality multipliers (``info['ineq_multipliers']``) follow the same
convention: ``mu >= 0`` in ``L = J + mu' (A x - b)``; local equality
multipliers are in ``info['eq_multipliers']``.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp

from agents.qp.piqp_settings import set_piqp_tolerance
from coordinator.result import SolveResult
from protocol.problem import CoupledProblem

SOLVERS = ("piqp", "proxsuite", "clarabel")

__all__ = ["SOLVERS", "StackedQP", "WarmPIQP", "solve_centralized", "stack_problem"]
# Stand-in for infinite row bounds in ProxQP (Clarabel and PIQP rows are built
# without them).
_BIG = 1e20
# First-pass ProxQP infeasibility tolerance (its default), and the iteration
# budget of the run that confirms an infeasibility verdict (feasible test
# problems converge in well under 100 iterations).
_PROXQP_EPS_INF = 1e-4
_PROXQP_CONFIRM_ITER = 1000
# Largest problem (entries of the dense H, A and C together) handed to ProxQP's
# dense back end: 32 MB of matrices.  The sparse back end never returned on
# small zero-Hessian instances that the dense one solves in tens of iterations
# (ProxQP 0.8; random_problem(5, 23, 5, seed=8565, kind="zero_hessian")), and
# ProxQP's authors recommend the dense one for small or dense problems.
_PROXQP_DENSE_ENTRIES = 4_000_000


@dataclass(frozen=True)
class StackedQP:
    """One QP equivalent to a :class:`~protocol.problem.CoupledProblem`.

    ``min 1/2 x'Px + q'x  s.t.  A_eq x = b_eq,  G x <= h,  lb <= x <= ub``
    with ``x`` the concatenation of the subproblem variables.

    Attributes
    ----------
    P : csc_matrix
        Block-diagonal Hessian (both triangles).
    q : ndarray
        Stacked linear cost.
    A_eq : csc_matrix
        Local equality rows of every subproblem, then the ``k`` coupling rows.
    b_eq : ndarray
        Right-hand side of ``A_eq``.
    G : csc_matrix
        Local general inequality rows of every subproblem (bounds excluded).
    h : ndarray
        Right-hand side of ``G``.
    lb, ub : ndarray
        Variable bounds (``-inf`` / ``+inf`` where absent).
    var_slices : list of slice
        Columns of each subproblem.
    eq_slices : list of slice
        Rows of ``A_eq`` holding each subproblem's local equalities.
    ineq_slices : list of slice
        Rows of ``G`` holding each subproblem's local inequalities.
    coupling_rows : slice
        Rows of ``A_eq`` holding the coupling constraint (the last ``k``).
    """

    P: sp.csc_matrix
    q: np.ndarray
    A_eq: sp.csc_matrix
    b_eq: np.ndarray
    G: sp.csc_matrix
    h: np.ndarray
    lb: np.ndarray
    ub: np.ndarray
    var_slices: list[slice]
    eq_slices: list[slice]
    ineq_slices: list[slice]
    coupling_rows: slice

    @property
    def n_vars(self) -> int:
        """Number of stacked variables."""
        return int(self.q.shape[0])

    def split(self, x: np.ndarray) -> list[np.ndarray]:
        """Cut a stacked vector into per-subproblem pieces (copies)."""
        return [np.array(x[s], dtype=float) for s in self.var_slices]


def _ranges(sizes: list[int]) -> list[slice]:
    ends = np.cumsum([0, *sizes])
    return [slice(int(a), int(b)) for a, b in itertools.pairwise(ends)]


def stack_problem(problem: CoupledProblem) -> StackedQP:
    """Assemble the single sparse QP equivalent to ``problem``.

    Parameters
    ----------
    problem : CoupledProblem
        A (valid) decomposable problem.

    Returns
    -------
    StackedQP
    """
    subs = problem.subproblems
    var_slices = _ranges([s.n_vars for s in subs])
    eq_slices = _ranges([s.n_eq for s in subs])
    ineq_slices = _ranges([s.n_ineq for s in subs])
    n_local_eq = eq_slices[-1].stop if subs else 0
    k = problem.n_coupling

    P = sp.block_diag([sp.csc_matrix(s.H, dtype=float) for s in subs], format="csc")
    aeq_local = sp.block_diag([sp.csc_matrix(s.Aeq, dtype=float) for s in subs], format="csc")
    coupling = sp.hstack([sp.csc_matrix(s.M, dtype=float) for s in subs], format="csc")
    A_eq = sp.vstack([aeq_local, coupling], format="csc")
    G = sp.block_diag([sp.csc_matrix(s.A, dtype=float) for s in subs], format="csc")
    n_total = var_slices[-1].stop if subs else 0
    # block_diag of all-empty blocks loses the column count; restore it.
    A_eq = _with_cols(A_eq, n_total)
    G = _with_cols(G, n_total)
    return StackedQP(
        P=_with_cols(P, n_total),
        q=np.concatenate([np.asarray(s.f, dtype=float) for s in subs]),
        A_eq=A_eq,
        b_eq=np.concatenate([*(np.asarray(s.beq, dtype=float) for s in subs),
                             np.asarray(problem.n, dtype=float)]),
        G=G,
        h=np.concatenate([np.asarray(s.b, dtype=float) for s in subs]),
        lb=np.concatenate([np.asarray(s.lb, dtype=float) for s in subs]),
        ub=np.concatenate([np.asarray(s.ub, dtype=float) for s in subs]),
        var_slices=var_slices,
        eq_slices=eq_slices,
        ineq_slices=ineq_slices,
        coupling_rows=slice(n_local_eq, n_local_eq + k),
    )


def _with_cols(mat: sp.spmatrix, n_cols: int) -> sp.csc_matrix:
    if mat.shape[1] == n_cols:
        return sp.csc_matrix(mat)
    return sp.csc_matrix((mat.shape[0], n_cols))


@dataclass
class _Raw:
    """Solver-independent view of one solve."""

    status: str
    raw_status: str
    x: np.ndarray | None
    y_eq: np.ndarray | None  # multipliers of A_eq rows, L = J + y'(A_eq x - b_eq)
    z_ineq: np.ndarray | None  # multipliers of G rows, >= 0, L = J + z'(G x - h)
    iterations: int
    solver_time_s: float
    wall_s: float


def solve_centralized(
    problem: CoupledProblem,
    solver: str = "piqp",
    tol: float = 1e-9,
    max_iter: int = 10000,
) -> SolveResult:
    """Solve ``problem`` as one QP with an off-the-shelf sparse solver.

    Parameters
    ----------
    problem : CoupledProblem
        Problem to solve (assumed valid, see :func:`protocol.validation.validate_problem`).
    solver : {"piqp", "proxsuite", "clarabel"}
        Back end: PIQP (sparse interior point), ProxQP (proximal ALM; dense
        back end for small problems, sparse otherwise)
        or Clarabel (interior point).
    tol : float
        Absolute and relative feasibility/optimality tolerance passed to the
        back end (also its duality-gap tolerance).
    max_iter : int
        Iteration limit of the back end.

    Returns
    -------
    SolveResult
        ``method="centralized"``; ``status`` is ``optimal``, ``infeasible``
        (primal infeasible), ``unbounded`` (dual infeasible),
        ``max_iterations`` or ``error``.  ``x``, ``lam``, ``objective`` and
        ``coupling_residual`` are filled when a primal point is available
        (``optimal`` and ``max_iterations``).  ``lam`` follows
        ``L = J + lam'(sum M x - n)``, i.e. ``d opt / d n = -lam``.
        ``solve_time_s`` is the wall time of the back end's setup and solve
        calls only (stacking and result assembly excluded);
        ``info['solver_time_s']`` is the time the back end reports itself.
        ``info`` also has ``solver``, ``raw_status``, ``ineq_multipliers`` and
        ``eq_multipliers`` (per subproblem, same sign convention).

    Notes
    -----
    ProxQP's own infeasibility verdicts are unreliable on degenerate feasible
    problems, so a ``proxsuite`` infeasible/unbounded verdict is re-checked by
    a second run with a tight infeasibility tolerance (at most 1000
    iterations); the reported time and iterations cover both runs.  ProxQP
    runs its dense back end up to 4e6 matrix entries (H, A and C): its sparse
    one never returned on some small zero-Hessian instances.  Sparse ProxQP
    also scales poorly (seconds at ~1000 variables with dense local
    blocks); prefer PIQP or Clarabel for large instances.
    """
    if solver not in SOLVERS:
        raise ValueError(f"unknown solver {solver!r}; choose one of {SOLVERS}")
    stacked = stack_problem(problem)
    try:
        raw = _BACKENDS[solver](stacked, tol, max_iter)
    except Exception as exc:  # a crashing back end is a result, not a crash of the caller
        return SolveResult(
            method="centralized", status="error",
            message=f"{solver} failed: {type(exc).__name__}: {exc}",
            info={"solver": solver, "solver_time_s": float("nan"), "raw_status": "exception"},
        )
    info: dict[str, Any] = {
        "solver": solver,
        "solver_time_s": raw.solver_time_s,
        "raw_status": raw.raw_status,
    }
    result = SolveResult(
        method="centralized",
        status=raw.status,
        iterations=int(raw.iterations),
        solve_time_s=raw.wall_s,
        info=info,
    )
    if raw.status not in ("optimal", "max_iterations") or raw.x is None:
        result.message = f"{solver} returned {raw.raw_status}"
        return result
    xs = stacked.split(raw.x)
    result.x = xs
    result.objective = problem.objective(xs)
    result.coupling_residual = float(np.max(np.abs(problem.coupling_residual(xs)), initial=0.0))
    if raw.y_eq is not None:
        result.lam = np.array(raw.y_eq[stacked.coupling_rows], dtype=float)
        info["eq_multipliers"] = [np.array(raw.y_eq[s]) for s in stacked.eq_slices]
    if raw.z_ineq is not None:
        info["ineq_multipliers"] = [np.array(raw.z_ineq[s]) for s in stacked.ineq_slices]
    if raw.status == "max_iterations":
        result.message = f"{solver} stopped at the iteration limit ({max_iter})"
    elif raw.raw_status.startswith("Almost"):
        result.message = f"{solver} reached only its reduced accuracy ({raw.raw_status})"
    return result


# ---------------------------------------------------------------- back ends


def _solve_piqp(qp: StackedQP, tol: float, max_iter: int) -> _Raw:
    import piqp

    solver = piqp.SparseSolver()
    s = solver.settings
    set_piqp_tolerance(s, tol)
    s.check_duality_gap = True
    s.max_iter = max_iter
    s.verbose = False
    s.compute_timings = True
    n_in = qp.G.shape[0]
    start = time.perf_counter()
    solver.setup(
        qp.P, qp.q, qp.A_eq, qp.b_eq,
        qp.G, np.full(n_in, -np.inf), qp.h,
        qp.lb, qp.ub,
    )
    status = solver.solve()
    wall = time.perf_counter() - start
    res = solver.result
    mapping = {
        piqp.PIQP_SOLVED: "optimal",
        piqp.PIQP_PRIMAL_INFEASIBLE: "infeasible",
        piqp.PIQP_DUAL_INFEASIBLE: "unbounded",
        piqp.PIQP_MAX_ITER_REACHED: "max_iterations",
    }
    return _Raw(
        status=mapping.get(status, "error"),
        raw_status=str(getattr(status, "name", status)),
        x=np.array(res.x),
        y_eq=np.array(res.y),
        # PIQP splits two-sided rows into z_l (lower) and z_u (upper); only
        # the upper side is finite here.
        z_ineq=np.array(res.z_u) - np.array(res.z_l),
        iterations=int(res.info.iter),
        solver_time_s=float(res.info.run_time),
        wall_s=wall,
    )


def _solve_proxsuite(qp: StackedQP, tol: float, max_iter: int) -> _Raw:
    raw = _proxsuite_once(qp, tol, max_iter, precondition=True, eps_inf=_PROXQP_EPS_INF)
    if raw.status in ("infeasible", "unbounded"):
        # ProxQP's infeasibility test gives false verdicts on degenerate
        # feasible problems (PSD or zero Hessians, tiny LPs), with or without
        # its preconditioner.  Confirm with a tight infeasibility tolerance,
        # which never triggers falsely but rarely triggers at all: if that run
        # converges the verdict was wrong; if it runs out of iterations the
        # verdict stands.  The confirming run keeps the preconditioner: without it
        # ProxQP 0.8 never returned from its fifth outer iteration on a zero-Hessian
        # instance (random_problem(6, 28, 1, seed=155, kind="zero_hessian"), whatever
        # its inner-iteration limit).
        check = _proxsuite_once(qp, tol, min(max_iter, _PROXQP_CONFIRM_ITER),
                                precondition=True, eps_inf=max(tol, 1e-12))
        if check.status == "optimal":
            check.iterations += raw.iterations
            check.solver_time_s += raw.solver_time_s
            check.wall_s += raw.wall_s
            return check
        raw.iterations += check.iterations
        raw.solver_time_s += check.solver_time_s
        raw.wall_s += check.wall_s
    return raw


def _proxsuite_once(qp: StackedQP, tol: float, max_iter: int, precondition: bool,
                    eps_inf: float) -> _Raw:
    from proxsuite import proxqp

    n = qp.n_vars
    # Finite bounds become rows of C (the sparse back end has no box constraints).
    bounded = np.flatnonzero(np.isfinite(qp.lb) | np.isfinite(qp.ub))
    eye_rows = sp.csc_matrix(
        (np.ones(bounded.size), (np.arange(bounded.size), bounded)), shape=(bounded.size, n)
    )
    C = sp.vstack([qp.G, eye_rows], format="csc")
    lower = np.concatenate([np.full(qp.G.shape[0], -_BIG), _clip(qp.lb[bounded])])
    upper = np.concatenate([qp.h, _clip(qp.ub[bounded])])
    n_eq, n_in = qp.A_eq.shape[0], C.shape[0]
    dense = (n + n_eq + n_in) * n <= _PROXQP_DENSE_ENTRIES
    solver = (proxqp.dense if dense else proxqp.sparse).QP(n, n_eq, n_in)
    s = solver.settings
    s.eps_abs = tol
    s.eps_rel = 0.0
    s.check_duality_gap = True
    s.eps_duality_gap_abs = tol
    s.eps_duality_gap_rel = 0.0
    s.eps_primal_inf = eps_inf
    s.eps_dual_inf = eps_inf
    s.max_iter = max_iter
    s.verbose = False
    s.compute_timings = True
    start = time.perf_counter()
    matrix = _dense_array if dense else sp.csc_matrix
    solver.init(
        matrix(qp.P), qp.q,
        matrix(qp.A_eq) if n_eq else None, qp.b_eq if n_eq else None,
        matrix(C) if n_in else None, lower if n_in else None, upper if n_in else None,
        compute_preconditioner=precondition,
    )
    solver.solve()
    wall = time.perf_counter() - start
    res = solver.results
    out = proxqp.QPSolverOutput
    mapping = {
        out.PROXQP_SOLVED: "optimal",
        out.PROXQP_PRIMAL_INFEASIBLE: "infeasible",
        out.PROXQP_DUAL_INFEASIBLE: "unbounded",
        out.PROXQP_MAX_ITER_REACHED: "max_iterations",
    }
    z = np.array(res.z)
    return _Raw(
        status=mapping.get(res.info.status, "error"),
        raw_status=str(getattr(res.info.status, "name", res.info.status)),
        x=np.array(res.x),
        y_eq=np.array(res.y) if n_eq else np.zeros(0),
        z_ineq=z[: qp.G.shape[0]] if n_in else np.zeros(0),
        iterations=int(res.info.iter),
        # ProxQP reports microseconds.
        solver_time_s=float(res.info.run_time) * 1e-6,
        wall_s=wall,
    )


def _dense_array(matrix: Any) -> np.ndarray:
    return matrix.toarray() if sp.issparse(matrix) else np.asarray(matrix, dtype=float)


def _solve_clarabel(qp: StackedQP, tol: float, max_iter: int) -> _Raw:
    import clarabel

    n = qp.n_vars
    lb_rows = np.flatnonzero(np.isfinite(qp.lb))
    ub_rows = np.flatnonzero(np.isfinite(qp.ub))

    def selector(idx: np.ndarray, sign: float) -> sp.csc_matrix:
        return sp.csc_matrix(
            (np.full(idx.size, sign), (np.arange(idx.size), idx)), shape=(idx.size, n)
        )

    # Clarabel form: A x + s = b, s in K (zero cone for equalities, then R+).
    A = sp.vstack([qp.A_eq, qp.G, selector(lb_rows, -1.0), selector(ub_rows, 1.0)],
                  format="csc")
    b = np.concatenate([qp.b_eq, qp.h, -qp.lb[lb_rows], qp.ub[ub_rows]])
    n_eq = qp.A_eq.shape[0]
    n_ineq = A.shape[0] - n_eq
    cones = []
    if n_eq:
        cones.append(clarabel.ZeroConeT(n_eq))
    if n_ineq:
        cones.append(clarabel.NonnegativeConeT(n_ineq))
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.max_iter = max_iter
    s.tol_gap_abs = tol
    s.tol_gap_rel = tol
    s.tol_feas = tol
    s.tol_ktratio = min(1e-6, tol * 1e3)
    s.tol_infeas_abs = max(tol, 1e-12)
    s.tol_infeas_rel = max(tol, 1e-12)
    start = time.perf_counter()
    solver = clarabel.DefaultSolver(sp.triu(qp.P, format="csc"), qp.q, A, b, cones, s)
    sol = solver.solve()
    wall = time.perf_counter() - start
    st = clarabel.SolverStatus
    mapping = {
        st.Solved: "optimal",
        st.AlmostSolved: "optimal",
        st.PrimalInfeasible: "infeasible",
        st.AlmostPrimalInfeasible: "infeasible",
        st.DualInfeasible: "unbounded",
        st.AlmostDualInfeasible: "unbounded",
        st.MaxIterations: "max_iterations",
    }
    z = np.array(sol.z)
    return _Raw(
        status=mapping.get(sol.status, "error"),
        raw_status=str(sol.status),
        x=np.array(sol.x),
        y_eq=z[:n_eq],
        z_ineq=z[n_eq : n_eq + qp.G.shape[0]],
        iterations=int(sol.iterations),
        solver_time_s=float(sol.solve_time),
        wall_s=wall,
    )


def _clip(values: np.ndarray) -> np.ndarray:
    return np.clip(values, -_BIG, _BIG)


class WarmPIQP:
    """PIQP kept across the steps of an MPC loop: set up once, then only the vectors change.

    The matrices of every problem passed to :meth:`solve` must equal the first
    one's (an MPC loop changes ``f``, ``b``, ``beq``, ``lb``, ``ub`` only); PIQP
    then keeps its symbolic factorization and its settings. ``solve_time_s`` of
    the result is the wall time of the update (or the first setup) and the solve.

    Parameters
    ----------
    tol : float
        PIQP tolerance.
    scale_cost : bool
        PIQP's cost scaling (``preconditioner_scale_cost``).
    """

    def __init__(self, tol: float = 1e-9, scale_cost: bool = False) -> None:
        self.tol = tol
        self.scale_cost = scale_cost
        self._solver = None

    def solve(self, problem: CoupledProblem) -> SolveResult:
        """Solve ``problem`` (update of the vectors after the first call)."""
        import piqp

        qp = stack_problem(problem)
        n_in = qp.G.shape[0]
        start = time.perf_counter()
        if self._solver is None:
            solver = piqp.SparseSolver()
            st = solver.settings
            set_piqp_tolerance(st, self.tol)
            st.verbose = False
            st.preconditioner_scale_cost = self.scale_cost
            solver.setup(qp.P, qp.q, qp.A_eq, qp.b_eq, qp.G, np.full(n_in, -np.inf), qp.h,
                         qp.lb, qp.ub)
            self._solver = solver
        else:
            self._solver.update(c=qp.q, b=qp.b_eq, h_u=qp.h, x_l=qp.lb, x_u=qp.ub)
        status = self._solver.solve()
        wall = time.perf_counter() - start
        res = self._solver.result
        x = np.array(res.x)
        xs = [x[sl] for sl in qp.var_slices]
        result = SolveResult(
            method="centralized",
            status="optimal" if status == piqp.PIQP_SOLVED else "error",
            objective=float(sum(s.objective(xi) for s, xi in zip(problem.subproblems, xs,
                                                                  strict=True))),
            x=xs, lam=np.array(res.y)[qp.coupling_rows], iterations=int(res.info.iter),
            info={"solver": "piqp", "warm": True},
        )
        result.solve_time_s = wall
        return result


_BACKENDS = {"piqp": _solve_piqp, "proxsuite": _solve_proxsuite, "clarabel": _solve_clarabel}
