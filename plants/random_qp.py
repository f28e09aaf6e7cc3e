"""Seeded random decomposable QPs with controlled structure.

Feasible kinds are feasible by construction: a point ``x0_i`` is drawn per
subproblem and every constraint is built around it (``b = A x0 + slack`` with
some slacks exactly zero, ``beq = Aeq x0``, bounds around ``x0``,
``n = sum_i M_i x0_i``).  The kinds ``licq`` and ``weakly_active`` go one step
further and choose ``f`` from the KKT conditions, so that ``x0`` *is* the
unique optimum with a prescribed active set and coupling multiplier.

Kinds
-----
generic
    ``H = R'R + 0.1 I``, a few sparse inequality rows, box bounds (some
    one-sided).
licq
    Linearly dependent active rows at the optimum (duplicates and sums of
    active rows), all with positive multipliers.
weakly_active
    Rows active at the optimum with zero multiplier: the local minimizer of
    the Lagrangian lies exactly on them (plus one strongly active row).
psd
    ``H`` positive semidefinite of rank about ``n/2``; all variables bounded.
zero_hessian
    About a third of the variables have zero rows/columns in ``H``; all
    variables bounded.
redundant
    Copies of bounds as general rows and rows implied by sums of others.
equality
    Local equality constraints ``Aeq x = beq`` in addition to ``generic``.
mixed
    Each subproblem one of the kinds above, at random.
infeasible_local
    ``generic`` except that one subproblem has contradictory local rows.
infeasible_coupling
    Every subproblem locally feasible and fully bounded, but one coupling
    right-hand side lies beyond what the bounds allow.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.sparse as sp

from protocol.problem import CoupledProblem, Subproblem, make_subproblem

_LOCAL_KINDS = ("generic", "licq", "weakly_active", "psd", "zero_hessian", "redundant",
                "equality")
FEASIBLE_KINDS: tuple[str, ...] = (*_LOCAL_KINDS, "mixed")
INFEASIBLE_KINDS: tuple[str, ...] = ("infeasible_local", "infeasible_coupling")
KINDS: tuple[str, ...] = (*FEASIBLE_KINDS, *INFEASIBLE_KINDS)

# Fraction of general inequality rows made tight at x0 (degenerate when the cost
# pushes towards them).
_TIGHT_FRACTION = 0.3


def random_problem(
    subsystems: int,
    size: int,
    coupling: int,
    seed: int,
    kind: str = "generic",
    density: float = 0.3,
    size_jitter: float = 0.0,
) -> CoupledProblem:
    """Generate a random decomposable QP.

    Parameters
    ----------
    subsystems : int
        Number of subproblems (>= 1).
    size : int
        Nominal number of variables per subproblem (>= 1).
    coupling : int
        Number of coupling rows ``k`` (>= 0; >= 1 for ``infeasible_coupling``).
        Each row touches 2-4 subproblems (when there are at least 2), 1-3
        variables in each, and every subproblem touches at least one row.
    seed : int
        Seed of :func:`numpy.random.default_rng`; equal arguments give equal problems.
    kind : str
        One of :data:`KINDS` (see the module docstring).
    density : float
        Fraction of nonzeros in the local constraint rows, in (0, 1].
    size_jitter : float
        Relative spread of the subproblem sizes: ``n_i = round(size * (1 + u))``
        with ``u`` uniform in ``[-size_jitter, size_jitter]`` (at least 1).

    Returns
    -------
    CoupledProblem
        With ``meta = {"generator": "random", "kind", "seed", "subsystems",
        "size", "coupling", "density", "size_jitter", "feasible", ...}``;
        ``mixed`` adds ``"kinds"`` (per subproblem), ``infeasible_local`` adds
        ``"infeasible_subproblem"``, ``infeasible_coupling`` adds
        ``"infeasible_row"``.

    Raises
    ------
    ValueError
        On invalid arguments.
    """
    _check_arguments(subsystems, size, coupling, kind, density, size_jitter)
    rng = np.random.default_rng(seed)
    if size_jitter > 0:
        spread = rng.uniform(-size_jitter, size_jitter, subsystems)
        sizes = [max(1, round(size * (1.0 + u))) for u in spread]
    else:
        sizes = [size] * subsystems
    x0 = [rng.uniform(-1.0, 1.0, n) for n in sizes]
    blocks = _coupling_blocks(rng, sizes, coupling)
    lam0 = rng.normal(size=coupling)

    meta: dict = {
        "generator": "random", "kind": kind, "seed": int(seed),
        "subsystems": int(subsystems), "size": int(size), "coupling": int(coupling),
        "density": float(density), "size_jitter": float(size_jitter),
        "feasible": kind in FEASIBLE_KINDS,
    }
    if kind == "mixed":
        local_kinds = [str(k) for k in rng.choice(_LOCAL_KINDS, subsystems)]
        meta["kinds"] = local_kinds
    elif kind in INFEASIBLE_KINDS:
        local_kinds = ["generic"] * subsystems
    else:
        local_kinds = [kind] * subsystems
    bad_sub = int(rng.integers(subsystems)) if kind == "infeasible_local" else -1

    subs: list[Subproblem] = []
    for i, (n_i, x_i, m_i, local) in enumerate(zip(sizes, x0, blocks, local_kinds,
                                                   strict=True)):
        gen = _Gen(rng, n_i, x_i, m_i, lam0, density,
                   bounded=kind == "infeasible_coupling", contradictory=i == bad_sub)
        subs.append(_BUILDERS[local](gen, f"s{i}"))

    rhs = np.zeros(coupling)
    for m_i, x_i in zip(blocks, x0, strict=True):
        rhs += m_i @ x_i
    if kind == "infeasible_local":
        meta["infeasible_subproblem"] = subs[bad_sub].name
    if kind == "infeasible_coupling":
        row = int(rng.integers(coupling))
        reach = _max_reachable(subs, row)
        rhs[row] = reach + 1.0 + 0.1 * abs(reach)
        meta["infeasible_row"] = row
    return CoupledProblem(subproblems=subs, n=rhs, meta=meta)


def _check_arguments(subsystems: int, size: int, coupling: int, kind: str, density: float,
                     size_jitter: float) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown kind {kind!r}; choose one of {KINDS}")
    if subsystems < 1 or size < 1 or coupling < 0:
        raise ValueError("need subsystems >= 1, size >= 1, coupling >= 0")
    if kind == "infeasible_coupling" and coupling < 1:
        raise ValueError("kind 'infeasible_coupling' needs at least one coupling row")
    if not 0.0 < density <= 1.0:
        raise ValueError(f"density must be in (0, 1], got {density}")
    if not 0.0 <= size_jitter < 1.0:
        raise ValueError(f"size_jitter must be in [0, 1), got {size_jitter}")


def _coupling_blocks(rng: np.random.Generator, sizes: list[int], k: int) -> list[sp.csr_matrix]:
    n_subs = len(sizes)
    entries: list[list[tuple[int, np.ndarray, np.ndarray]]] = [[] for _ in sizes]
    touched = np.zeros(n_subs, dtype=bool)

    def add(row: int, sub: int, count: int) -> None:
        cols = rng.choice(sizes[sub], size=min(count, sizes[sub]), replace=False)
        coefs = rng.choice([-1.0, 1.0], cols.size) * rng.uniform(0.5, 1.5, cols.size)
        entries[sub].append((row, cols, coefs))
        touched[sub] = True

    for row in range(k):
        picks = rng.choice(n_subs, size=min(n_subs, int(rng.integers(2, 5))), replace=False)
        for sub in picks:
            add(row, int(sub), int(rng.integers(1, 4)))
    if k:
        for sub in np.flatnonzero(~touched):
            add(int(rng.integers(k)), int(sub), 1)

    blocks = []
    for sub, n_i in enumerate(sizes):
        if entries[sub]:
            rows = np.concatenate([np.full(c.size, r) for r, c, _ in entries[sub]])
            cols = np.concatenate([c for _, c, _ in entries[sub]])
            vals = np.concatenate([v for _, _, v in entries[sub]])
        else:
            rows = cols = np.zeros(0, dtype=int)
            vals = np.zeros(0)
        blocks.append(sp.csr_matrix((vals, (rows, cols)), shape=(k, n_i)))
    return blocks


def _max_reachable(subs: list[Subproblem], row: int) -> float:
    """Largest value of coupling row ``row`` over the boxes (all finite here)."""
    total = 0.0
    for s in subs:
        coefs = np.asarray(s.M[[row], :].toarray()).ravel()
        total += float(np.sum(np.where(coefs > 0, coefs * s.ub, coefs * s.lb)))
    return total


class _Gen:
    """Shared random pieces for building one subproblem around ``x0``."""

    def __init__(self, rng: np.random.Generator, n: int, x0: np.ndarray, M: sp.csr_matrix,
                 lam0: np.ndarray, density: float, bounded: bool,
                 contradictory: bool) -> None:
        self.rng, self.n, self.x0, self.M, self.lam0 = rng, n, x0, M, lam0
        self.density, self.bounded, self.contradictory = density, bounded, contradictory

    def pd_hessian(self, n: int | None = None) -> np.ndarray:
        n = self.n if n is None else n
        R = self.rng.normal(size=(n, n)) / np.sqrt(n)
        return R.T @ R + 0.1 * np.eye(n)

    def rows(self, m: int, dense: bool = False) -> np.ndarray:
        """``m`` random rows with the configured density (or full), none of them zero."""
        density = 1.0 if dense else self.density
        A = self.rng.normal(size=(m, self.n)) * (self.rng.random((m, self.n)) < density)
        for i in np.flatnonzero(~A.any(axis=1)):
            A[i, self.rng.integers(self.n)] = self.rng.choice([-1.0, 1.0])
        return A

    def slack(self, m: int, tight_fraction: float = _TIGHT_FRACTION) -> np.ndarray:
        s = self.rng.uniform(0.1, 1.0, m)
        s[self.rng.random(m) < tight_fraction] = 0.0
        return s

    def box(self, bounded: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Bounds strictly around ``x0``; some one-sided unless ``bounded``."""
        lb = self.x0 - self.rng.uniform(0.5, 2.0, self.n)
        ub = self.x0 + self.rng.uniform(0.5, 2.0, self.n)
        if not (bounded or self.bounded):
            lb[self.rng.random(self.n) < 0.15] = -np.inf
            ub[self.rng.random(self.n) < 0.15] = np.inf
        return lb, ub

    def cost(self) -> np.ndarray:
        return self.rng.normal(scale=2.0, size=self.n)

    def kkt_cost(self, H: np.ndarray, A_active: np.ndarray, mu: np.ndarray) -> np.ndarray:
        """``f`` making ``x0`` stationary: ``H x0 + f + A_act' mu + M' lam0 = 0``."""
        return -(H @ self.x0) - A_active.T @ mu - self.M.T @ self.lam0

    def finish(self, name: str, H: np.ndarray, f: np.ndarray, A: np.ndarray, b: np.ndarray,
               lb: np.ndarray, ub: np.ndarray, Aeq: np.ndarray | None = None,
               beq: np.ndarray | None = None) -> Subproblem:
        if self.contradictory:
            # a'x <= a'x0 together with a'x >= a'x0 + 1: empty local set.
            a = self.rows(1)
            edge = float(a[0] @ self.x0)
            A = np.vstack([A, a, -a])
            b = np.concatenate([b, [edge, -(edge + 1.0)]])
        order = self.rng.permutation(A.shape[0])
        return make_subproblem(name, H, f, self.M, A=A[order], b=b[order], Aeq=Aeq, beq=beq,
                               lb=lb, ub=ub)


def _n_rows(n: int) -> int:
    return max(1, n // 2)


def _generic(g: _Gen, name: str) -> Subproblem:
    A = g.rows(_n_rows(g.n))
    lb, ub = g.box()
    return g.finish(name, g.pd_hessian(), g.cost(), A, A @ g.x0 + g.slack(A.shape[0]), lb, ub)


def _licq(g: _Gen, name: str) -> Subproblem:
    # Dense base rows: independent of each other, so the only dependencies
    # among the active rows are the designed ones.
    base = g.rows(2, dense=True)
    # Duplicate of row 0 and the sum of rows 0 and 1: dependent, all tight at x0.
    active = np.vstack([base, base[[0]], base[[0]] + base[[1]]])
    mu = g.rng.uniform(0.5, 1.5, active.shape[0])
    extra = g.rows(_n_rows(g.n))
    H = g.pd_hessian()
    f = g.kkt_cost(H, active, mu)
    A = np.vstack([active, extra])
    b = np.concatenate([active @ g.x0, extra @ g.x0 + g.rng.uniform(0.1, 1.0, extra.shape[0])])
    # Bounds strictly inactive so that x0 stays the optimum.
    lb, ub = g.box()
    return g.finish(name, H, f, A, b, lb, ub)


def _weakly_active(g: _Gen, name: str) -> Subproblem:
    n_weak = max(1, g.n // 4)
    n_strong = 1 if g.n >= 3 else 0
    # Dense tight rows keep the active set linearly independent, so the zero
    # multipliers are unique rather than one of many splittings.
    weak, strong = g.rows(n_weak, dense=True), g.rows(n_strong, dense=True)
    extra = g.rows(_n_rows(g.n))
    H = g.pd_hessian()
    f = g.kkt_cost(H, strong, g.rng.uniform(0.5, 1.5, n_strong))
    A = np.vstack([weak, strong, extra])
    b = np.concatenate([weak @ g.x0, strong @ g.x0,
                        extra @ g.x0 + g.rng.uniform(0.1, 1.0, extra.shape[0])])
    lb, ub = g.box()
    return g.finish(name, H, f, A, b, lb, ub)


def _psd(g: _Gen, name: str) -> Subproblem:
    R = g.rng.normal(size=(max(1, g.n // 2), g.n)) / np.sqrt(g.n)
    A = g.rows(_n_rows(g.n))
    lb, ub = g.box(bounded=True)
    return g.finish(name, R.T @ R, g.cost(), A, A @ g.x0 + g.slack(A.shape[0]), lb, ub)


def _zero_hessian(g: _Gen, name: str) -> Subproblem:
    zero = g.rng.choice(g.n, size=max(1, g.n // 3), replace=False)
    keep = np.setdiff1d(np.arange(g.n), zero)
    H = np.zeros((g.n, g.n))
    if keep.size:
        H[np.ix_(keep, keep)] = g.pd_hessian(keep.size)
    A = g.rows(_n_rows(g.n))
    lb, ub = g.box(bounded=True)
    return g.finish(name, H, g.cost(), A, A @ g.x0 + g.slack(A.shape[0]), lb, ub)


def _redundant(g: _Gen, name: str) -> Subproblem:
    A = g.rows(_n_rows(g.n))
    b = A @ g.x0 + g.slack(A.shape[0])
    lb, ub = g.box(bounded=True)
    picks = g.rng.choice(g.n, size=min(2, g.n), replace=False)
    eye = np.eye(g.n)[picks]
    # Copies of bounds as general rows: x_j <= ub_j and -x_j <= -lb_j.
    copies = np.vstack([eye, -eye])
    copies_rhs = np.concatenate([ub[picks], -lb[picks]])
    # Rows implied by others: sum of two rows with the summed right-hand side
    # plus a slack that is sometimes zero.
    p, q = g.rng.integers(A.shape[0], size=2)
    implied = A[[p]] + A[[q]]
    implied_rhs = np.array([b[p] + b[q] + g.slack(1, 0.5)[0]])
    return g.finish(name, g.pd_hessian(), g.cost(), np.vstack([A, copies, implied]),
                    np.concatenate([b, copies_rhs, implied_rhs]), lb, ub)


def _equality(g: _Gen, name: str) -> Subproblem:
    A = g.rows(_n_rows(g.n))
    lb, ub = g.box()
    p = max(1, g.n // 4) if g.n >= 2 else 0
    Aeq = g.rows(p)
    return g.finish(name, g.pd_hessian(), g.cost(), A, A @ g.x0 + g.slack(A.shape[0]), lb, ub,
                    Aeq=Aeq, beq=Aeq @ g.x0)


_BUILDERS: dict[str, Callable[[_Gen, str], Subproblem]] = {
    "generic": _generic,
    "licq": _licq,
    "weakly_active": _weakly_active,
    "psd": _psd,
    "zero_hessian": _zero_hessian,
    "redundant": _redundant,
    "equality": _equality,
}
