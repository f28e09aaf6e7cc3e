"""Hybrid MPC (49)-(58) for UAV navigation as an MIQP, solved by daqp's branch and bound.

One problem covers ``V`` vehicles (``V = 1``: the decentralized planner of one
vehicle; ``V > 1``: the centralized macromodel of the team). Per vehicle, the
abstract model (49) ``p(k+1) = alpha p(k) + beta (r(k-1) + Delta r(k))`` with
``|Delta r| <= Delta`` (50) is condensed over ``N_H`` steps into
``P = Phi + G dR``. Decision vector (daqp order, every variable with a simple bound):

    z = [dR (3 N V) | sigma (binaries) | gamma (continuous, >= 0)]

Obstacles (hard, (51)-(55)): for every obstacle and predicted position that the
horizon can reach, one binary per face, ``sigma_f = 1`` => the position is
beyond face ``f`` (big-M), and ``sum_f sigma_f >= 1``. Safety areas (soft,
(56)): binaries of the larger tetrahedron and ``gamma >= 1 - sum_f sigma_f``,
``gamma >= 0``, penalized by ``Q_gamma``; at the optimum ``gamma`` is 1 exactly
when the position is inside the safety area. Vehicle pairs of the centralized
problem: the relative position of two vehicles is kept outside a tetrahedron
around the origin whose inscribed ball has the safety radius.

Levers (DESIGN.md, measured in docs/uav.md): big-M per face and step from the
reachable box of the horizon (exact, the model is separable and monotone);
binaries only where that box meets the obstacle (or its safety area); the
shifted previous plan, completed with its binaries, as incumbent
(``fval_bound``). Binaries get a tiny regularization ``1e-6`` on the diagonal
of ``H`` (daqp wants it positive definite); it changes the optimal cost by at
most ``1e-6`` per binary.

Pure numerics: arrays in, arrays out.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import daqp
import numpy as np

from agents.uav.geometry import Tetra

__all__ = [
    "MIQP",
    "HybridParams",
    "HybridProblem",
    "HybridSolution",
    "Tracking",
    "build",
    "evaluate_plan",
    "solve",
]

_INF = 1e30
_BIN = 16


@dataclass(frozen=True)
class HybridParams:
    """Tuning of the hybrid MPC (report 4.6).

    Attributes
    ----------
    alpha, beta : float
        Abstract closed-loop model (49).
    N : int
        Horizon ``N_H``.
    delta : float
        Bound (50) on every reference increment (``T_hyb / 5``).
    q_y, r, q_gamma : float
        Diagonal weights ``Q_y``, ``R``, ``Q_gamma``.
    tight_big_m : bool
        Big-M per face and step from the reachable box (else a fixed ``big_m``).
    prune : bool
        Binaries only where the reachable box meets the set.
    big_m : float
        The loose big-M when ``tight_big_m`` is off.
    incumbent : bool
        Use the shifted previous plan as ``fval_bound``.
    reg : float
        Diagonal regularization of the binaries.
    rel_subopt : float
        daqp's relative suboptimality tolerance of branch and bound (0: exact; 1 % by
        default, the lever that paid most, docs/uav.md).
    N_bin : int
        Binary horizon: sets are only imposed on the first ``N_bin`` predicted
        positions (0: all ``N``); DESIGN.md's "shorter binary horizon" lever.
    time_limit : float
        daqp's time limit (s, 0: none); on expiry the best plan found so far is
        used if it is feasible (status ``"time_limit"``). With ``lazy_pairs`` it is
        the limit of the whole step, shared by its MIQPs.
    lazy_pairs : bool
        Vehicle pairs as lazy constraints: solve without them, add the (pair, step)
        constraints the plan violates, solve again until it violates none; vehicles
        that no tracking term and no added pair links are solved as separate MIQPs.
        Exact (the optimum of a relaxation that is feasible is optimal).
    """

    alpha: float = 0.6
    beta: float = 0.4
    N: int = 10
    delta: float = 0.3
    q_y: float = 0.01
    r: float = 0.1
    q_gamma: float = 10.0
    tight_big_m: bool = True
    prune: bool = True
    big_m: float = 200.0
    incumbent: bool = True
    reg: float = 1e-6
    rel_subopt: float = 0.01
    time_limit: float = 0.0
    N_bin: int = 0
    lazy_pairs: bool = False


@dataclass(frozen=True)
class Tracking:
    """A tracking term ``sum_j || sum_v c_v p_v(j+1) - target ||^2_{Q_y}``.

    Attributes
    ----------
    coefs : tuple of (int, float)
        Vehicle index and coefficient.
    target : ndarray, shape (3,) or (N, 3)
        Target (e.g. the leader's target, or ``-p_d`` for a follower tracking the
        predicted leader with coefficients ``(F, 1), (L, -1)``), constant or one
        per predicted step.
    """

    coefs: tuple[tuple[int, float], ...]
    target: np.ndarray


@dataclass
class HybridProblem:
    """Data of one planning step.

    Attributes
    ----------
    p0 : ndarray, shape (V, 3)
        Measured positions.
    r_prev : ndarray, shape (V, 3)
        References of the previous step ``r(k-1)``.
    tracking : list of Tracking
    obstacles : list of (int, Tetra, Tetra or None)
        Vehicle index, hard obstacle, optional safety area.
    pairs : list of (int, int, Tetra)
        Vehicles ``a, b`` whose relative position ``p_a - p_b`` must stay outside the
        tetrahedron (around the origin).
    previous : ndarray, optional
        The previous plan ``dR`` (shape ``(V, N, 3)``), for the incumbent.
    pair_steps : set of (int, int), optional
        Only these (index into ``pairs``, predicted step) constraints are imposed
        (None: every one); set by the lazy-pair solve.
    """

    p0: np.ndarray
    r_prev: np.ndarray
    tracking: list[Tracking]
    obstacles: list[tuple[int, Tetra, Tetra | None]] = field(default_factory=list)
    pairs: list[tuple[int, int, Tetra]] = field(default_factory=list)
    previous: np.ndarray | None = None
    pair_steps: set[tuple[int, int]] | None = None


@dataclass
class MIQP:
    """The MIQP ``min 0.5 z'Hz + f'z`` s.t. ``bl <= [z; A z] <= bu``, binaries by ``sense``.

    Attributes
    ----------
    H, f, A, bu, bl, sense : ndarray
    n_dr, n_bin, n_gamma : int
        Sizes of the three blocks of ``z``.
    const : float
        Constant term of the cost (so that ``0.5 z'Hz + f'z + const`` is the cost (58)).
    hard, soft : list
        ``(rows, bins)`` index lists of each hard (at least one face) and soft
        (gamma) group, with their map ``(kind, data)`` to positions for the incumbent.
    """

    H: np.ndarray
    f: np.ndarray
    A: np.ndarray
    bu: np.ndarray
    bl: np.ndarray
    sense: np.ndarray
    n_dr: int
    n_bin: int
    n_gamma: int
    const: float
    groups: list[dict]


@dataclass
class HybridSolution:
    """Result of one planning step.

    Attributes
    ----------
    dR : ndarray, shape (V, N, 3)
        Planned reference increments.
    r : ndarray, shape (V, 3)
        The new references ``r(k-1) + dR[:, 0]``.
    cost : float
        Cost (58) of the plan returned.
    status : str
        ``"optimal"`` (within ``rel_subopt``), ``"time_limit"`` (daqp's best plan
        at its time limit), ``"incumbent"`` (daqp found nothing better than the
        shifted plan), ``"hold"`` (infeasible, references held).
    n_bin : int
    nodes : int
        Branch-and-bound nodes.
    time_s : float
        Wall time of build and solve.
    solves : int
        MIQPs solved (more than one with ``lazy_pairs``).
    pairs_added : int
        (pair, step) constraints that the lazy-pair solve had to add.
    """

    dR: np.ndarray
    r: np.ndarray
    cost: float
    status: str
    n_bin: int
    nodes: int
    time_s: float
    solves: int = 1
    pairs_added: int = 0


def _model(p: HybridParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per axis: ``p(j+1) = a_j p0 + c_j r_prev + (L dr)_j`` for ``j = 0..N-1``."""
    N, a, b = p.N, p.alpha, p.beta
    ap = np.zeros(N)
    cr = np.zeros(N)
    L = np.zeros((N, N))
    pa, pc, row = 1.0, 0.0, np.zeros(N)
    S = np.tril(np.ones((N, N)))  # r(j) = r_prev + sum_{l<=j} dr_l
    for j in range(N):
        pa, pc = a * pa, a * pc + b
        row = a * row + b * S[j]
        ap[j], cr[j], L[j] = pa, pc, row
    return ap, cr, L


def reachable_box(p: HybridParams, p0: np.ndarray, r_prev: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Exact per-axis bounds of the predicted positions, shape ``(N, 3)`` each."""
    lo, hi = np.zeros((p.N, 3)), np.zeros((p.N, 3))
    pl = ph = np.asarray(p0, dtype=float)
    for j in range(p.N):
        pl = p.alpha * pl + p.beta * (r_prev - (j + 1) * p.delta)
        ph = p.alpha * ph + p.beta * (r_prev + (j + 1) * p.delta)
        lo[j], hi[j] = pl, ph
    return lo, hi


def _min_over_box(a: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(np.where(a > 0, a * lo, a * hi).sum())


def _meets(t: Tetra, lo: np.ndarray, hi: np.ndarray) -> bool:
    """False if the box is certainly disjoint from the tetrahedron."""
    if np.any(hi < t.lo) or np.any(lo > t.hi):
        return False
    return all(_min_over_box(t.A[f], lo, hi) <= t.b[f] for f in range(4))


def build(prob: HybridProblem, p: HybridParams) -> MIQP:
    """Assemble the MIQP of one planning step (see the module docstring)."""
    V = prob.p0.shape[0]
    N = p.N
    ap, cr, L1 = _model(p)
    n_dr = 3 * N * V
    # Position of vehicle v at step j, axis i: Phi[v, j, i] + Gm[(j, i)] . dR_v (dR_v by (l, i)).
    Gm = np.kron(L1, np.eye(3))  # (3N, 3N)
    Phi = (ap[None, :, None] * prob.p0[:, None, :] + cr[None, :, None] * prob.r_prev[:, None, :])

    def sel(v: int) -> slice:
        return slice(3 * N * v, 3 * N * (v + 1))

    H = np.zeros((n_dr, n_dr))
    f = np.zeros(n_dr)
    const = 0.0
    for term in prob.tracking:
        # e = sum_v c_v (Phi_v + Gm dR_v) - target  over all steps
        Lz = np.zeros((3 * N, n_dr))
        tgt = np.asarray(term.target, dtype=float)
        e0 = -(np.tile(tgt, N) if tgt.ndim == 1 else tgt.ravel())
        for v, c in term.coefs:
            Lz[:, sel(v)] += c * Gm
            e0 += c * Phi[v].ravel()
        H += 2.0 * p.q_y * Lz.T @ Lz
        f += 2.0 * p.q_y * Lz.T @ e0
        const += p.q_y * float(e0 @ e0)
    H += 2.0 * p.r * np.eye(n_dr)
    boxes = [reachable_box(p, prob.p0[v], prob.r_prev[v]) for v in range(V)]
    rows: list[tuple[np.ndarray, float]] = []  # (coefs over z, upper bound), added after sizes
    groups: list[dict] = []
    n_bin = 0
    n_gamma = 0
    pending: list[tuple[str, list[tuple[np.ndarray, float, float]], int, dict]] = []

    def face_rows(t: Tetra, coefs: list[tuple[int, float]], j: int, lo: np.ndarray,
                  hi: np.ndarray) -> list[tuple[np.ndarray, float, float]] | None:
        """Rows ``a.q >= b - M (1 - sigma)`` for q = sum c_v p_v(j+1); None if unreachable."""
        if p.prune and not _meets(t, lo, hi):
            return None
        out = []
        for fi in range(4):
            a = t.A[fi]
            if p.prune and -_min_over_box(-a, lo, hi) < t.b[fi]:
                # The horizon cannot get beyond this face: its binary would be 0 anyway.
                continue
            coef = np.zeros(n_dr)
            off = 0.0
            for v, c in coefs:
                coef[sel(v)] += c * (a @ Gm[3 * j:3 * j + 3])
                off += c * float(a @ Phi[v, j])
            M = (max(t.b[fi] - _min_over_box(a, lo, hi), 0.0) + 1e-6 if p.tight_big_m
                 else p.big_m)
            out.append((fi, coef, off, M))
        if not out:
            # The whole box is inside: no face can be crossed. Keep every face (the MIQP is
            # then infeasible for a hard set, gamma = 1 for a safety area).
            return face_rows_all(t, coefs, j, lo, hi)
        return out

    def face_rows_all(t: Tetra, coefs: list[tuple[int, float]], j: int, lo: np.ndarray,
                      hi: np.ndarray) -> list[tuple[int, np.ndarray, float, float]]:
        out = []
        for fi in range(4):
            a = t.A[fi]
            coef = np.zeros(n_dr)
            off = 0.0
            for v, c in coefs:
                coef[sel(v)] += c * (a @ Gm[3 * j:3 * j + 3])
                off += c * float(a @ Phi[v, j])
            out.append((fi, coef, off, max(t.b[fi] - _min_over_box(a, lo, hi), 0.0) + 1e-6))
        return out

    def add(kind: str, t: Tetra, coefs: list[tuple[int, float]], lo: np.ndarray,
            hi: np.ndarray, j: int, info: dict) -> None:
        r = face_rows(t, coefs, j, lo, hi)
        if r is not None:
            pending.append((kind, r, j, {**info, "tetra": t, "coefs": coefs}))

    for j in range(min(N, p.N_bin or N)):
        for v, hard, soft in prob.obstacles:
            lo, hi = boxes[v][0][j], boxes[v][1][j]
            add("hard", hard, [(v, 1.0)], lo, hi, j, {})
            if soft is not None:
                add("soft", soft, [(v, 1.0)], lo, hi, j, {})
        for k, (a_, b_, t) in enumerate(prob.pairs):
            if prob.pair_steps is not None and (k, j) not in prob.pair_steps:
                continue
            lo = boxes[a_][0][j] - boxes[b_][1][j]
            hi = boxes[a_][1][j] - boxes[b_][0][j]
            add("hard", t, [(a_, 1.0), (b_, -1.0)], lo, hi, j, {})
    n_bin = sum(len(face) for _, face, _, _ in pending)
    n_gamma = sum(1 for k, *_ in pending if k == "soft")
    nz = n_dr + n_bin + n_gamma
    Hz = np.zeros((nz, nz))
    Hz[:n_dr, :n_dr] = H
    Hz[n_dr:n_dr + n_bin, n_dr:n_dr + n_bin] = np.eye(n_bin) * p.reg
    Hz[n_dr + n_bin:, n_dr + n_bin:] = np.eye(n_gamma) * 2.0 * p.q_gamma
    fz = np.r_[f, np.zeros(n_bin + n_gamma)]
    g = 0
    nb = n_dr
    for kind, face, j, info in pending:
        bins = list(range(nb, nb + len(face)))
        nb += len(face)
        for (fi, coef, off, M), bidx in zip(face, bins, strict=True):
            # a.q >= b - M (1 - s)  <=>  -a.G dR + M s <= M - b + a.Phi
            row = np.zeros(nz)
            row[:n_dr] = -coef
            row[bidx] = M
            rows.append((row, M - info["tetra"].b[fi] + off))
        row = np.zeros(nz)
        row[bins] = -1.0
        gidx = None
        if kind == "soft":
            gidx = n_dr + n_bin + g
            row[gidx] = -1.0  # gamma >= 1 - sum sigma
            g += 1
        rows.append((row, -1.0))
        groups.append({"kind": kind, "j": j, "bins": bins, "faces": [fc[0] for fc in face],
                       "gamma": gidx,
                       "tetra": info["tetra"], "coefs": info["coefs"]})
    A = np.array([r for r, _ in rows]) if rows else np.zeros((0, nz))
    bu_rows = np.array([b for _, b in rows])
    bu = np.r_[np.full(n_dr, p.delta), np.ones(n_bin), np.full(n_gamma, _INF), bu_rows]
    bl = np.r_[np.full(n_dr, -p.delta), np.zeros(n_bin), np.zeros(n_gamma),
               np.full(len(rows), -_INF)]
    sense = np.zeros(nz + len(rows), dtype=np.int32)
    sense[n_dr:n_dr + n_bin] = _BIN
    return MIQP(H=Hz, f=fz, A=A, bu=bu, bl=bl, sense=sense, n_dr=n_dr, n_bin=n_bin,
                n_gamma=n_gamma, const=const, groups=groups)


def positions(prob: HybridProblem, p: HybridParams, dR: np.ndarray) -> np.ndarray:
    """Predicted positions ``(V, N, 3)`` of a plan ``dR`` (shape ``(V, N, 3)``)."""
    ap, cr, L1 = _model(p)
    return (ap[None, :, None] * prob.p0[:, None, :] + cr[None, :, None] * prob.r_prev[:, None, :]
            + np.einsum("jl,vli->vji", L1, dR))


def evaluate_plan(q: MIQP, prob: HybridProblem, p: HybridParams, dR: np.ndarray
                  ) -> tuple[np.ndarray, float] | None:
    """Complete a plan with its binaries and gammas; ``(z, cost)`` or None if infeasible."""
    if np.any(np.abs(dR) > p.delta + 1e-12):
        return None
    P = positions(prob, p, dR)
    z = np.zeros(q.n_dr + q.n_bin + q.n_gamma)
    z[:q.n_dr] = dR.ravel()
    for g in q.groups:
        pos = sum(c * P[v, g["j"]] for v, c in g["coefs"])
        t: Tetra = g["tetra"]
        slack = t.A[g["faces"]] @ pos - t.b[g["faces"]]  # > 0: beyond that face
        fi = int(np.argmax(slack))
        if slack[fi] >= -1e-6:  # on the face counts as beyond it (daqp tolerance)
            z[g["bins"][fi]] = 1.0
        elif g["kind"] == "hard":
            return None
        else:
            z[g["gamma"]] = 1.0
    viol = q.A @ z - q.bu[len(z):]
    if viol.size and viol.max() > 1e-6:
        return None
    return z, float(0.5 * z @ q.H @ z + q.f @ z)


def solve(prob: HybridProblem, p: HybridParams) -> HybridSolution:
    """Build and solve the MIQP of one planning step.

    If daqp finds no plan (infeasible: a vehicle pushed inside a set by model
    mismatch) the shifted previous plan is used if it is feasible, otherwise the
    references are held (``dR = 0``) and ``status`` is ``"hold"``. With
    ``p.lazy_pairs`` the vehicle pairs are added only where a plan violates them
    (see :class:`HybridParams`).
    """
    if p.lazy_pairs and prob.pairs and prob.pair_steps is None:
        return _solve_lazy_pairs(prob, p)
    return _solve_once(prob, p)


_STATUS_RANK = {"optimal": 0, "time_limit": 1, "incumbent": 2, "hold": 3}


def _pair_violations(prob: HybridProblem, p: HybridParams, dR: np.ndarray
                     ) -> set[tuple[int, int]]:
    """(pair, step) whose relative position of the plan lies inside the pair's set."""
    P = positions(prob, p, dR)
    out = set()
    for k, (a, b, t) in enumerate(prob.pairs):
        for j in range(min(p.N, p.N_bin or p.N)):
            if np.max(t.A @ (P[a, j] - P[b, j]) - t.b) < -1e-6:
                out.add((k, j))
    return out


def _components(prob: HybridProblem, pair_steps: set[tuple[int, int]]) -> list[list[int]]:
    """Vehicles linked by a tracking term or an imposed pair, as sorted groups."""
    V = prob.p0.shape[0]
    root = list(range(V))

    def find(v: int) -> int:
        while root[v] != v:
            root[v] = root[root[v]]
            v = root[v]
        return v

    links = [[v for v, _ in term.coefs] for term in prob.tracking]
    links += [[prob.pairs[k][0], prob.pairs[k][1]] for k, _ in pair_steps]
    for group in links:
        for v in group[1:]:
            root[find(v)] = find(group[0])
    comps: dict[int, list[int]] = {}
    for v in range(V):
        comps.setdefault(find(v), []).append(v)
    return list(comps.values())


def _restrict(prob: HybridProblem, vehicles: list[int], pair_steps: set[tuple[int, int]]
              ) -> HybridProblem:
    """The sub-problem of ``vehicles`` (re-indexed) with the imposed pairs among them."""
    new = {v: i for i, v in enumerate(vehicles)}
    pairs, steps = [], set()
    for k, (a, b, t) in enumerate(prob.pairs):
        if a in new and b in new:
            steps |= {(len(pairs), j) for kk, j in pair_steps if kk == k}
            pairs.append((new[a], new[b], t))
    return HybridProblem(
        p0=prob.p0[vehicles], r_prev=prob.r_prev[vehicles],
        tracking=[Tracking(tuple((new[v], c) for v, c in term.coefs), term.target)
                  for term in prob.tracking if term.coefs[0][0] in new],
        obstacles=[(new[v], h, s) for v, h, s in prob.obstacles if v in new],
        pairs=pairs, pair_steps=steps,
        previous=None if prob.previous is None else prob.previous[vehicles])


def _solve_lazy_pairs(prob: HybridProblem, p: HybridParams) -> HybridSolution:
    t0 = time.perf_counter()
    V = prob.p0.shape[0]
    imposed: set[tuple[int, int]] = set()
    # A component whose vehicles and imposed pairs did not change keeps its plan.
    solved: dict[tuple[tuple[int, ...], frozenset[tuple[int, int]]], HybridSolution] = {}
    solves = nodes = n_bin = 0
    while True:
        dR = np.zeros((V, p.N, 3))
        cost, status, n_bin = 0.0, "optimal", 0
        for comp in _components(prob, imposed):
            key = (tuple(comp), frozenset(kj for kj in imposed if prob.pairs[kj[0]][0] in comp))
            sol = solved.get(key)
            if sol is None:
                budget = p
                if p.time_limit > 0:
                    # One time limit for the whole planning step, shared by its MIQPs.
                    left = p.time_limit - (time.perf_counter() - t0)
                    budget = replace(p, time_limit=max(left, 1e-3))
                sol = solved[key] = _solve_once(_restrict(prob, comp, imposed), budget)
                nodes += sol.nodes
                solves += 1
            dR[comp] = sol.dR
            cost += sol.cost
            n_bin += sol.n_bin
            status = max(status, sol.status, key=_STATUS_RANK.__getitem__)
        missing = _pair_violations(prob, p, dR) - imposed
        if not missing:
            break
        imposed |= missing
    return HybridSolution(dR=dR, r=prob.r_prev + dR[:, 0], cost=cost, status=status,
                          n_bin=n_bin, nodes=nodes, time_s=time.perf_counter() - t0,
                          solves=solves, pairs_added=len(imposed))


def _solve_once(prob: HybridProblem, p: HybridParams) -> HybridSolution:
    t0 = time.perf_counter()
    V, N = prob.p0.shape[0], p.N
    q = build(prob, p)
    inc = None
    if p.incumbent and prob.previous is not None:
        shifted = np.concatenate([prob.previous[:, 1:], np.zeros((V, 1, 3))], axis=1)
        inc = evaluate_plan(q, prob, p, shifted)
    kw = {}
    if inc is not None:
        # daqp compares the bound with its internal objective 0.5 |R x + R^-T f|^2, which is
        # the cost plus 0.5 f' H^-1 f (measured, see tests); slightly above the incumbent, so
        # that daqp only explores nodes that may beat it.
        shift = 0.5 * float(q.f @ np.linalg.solve(q.H, q.f))
        kw["fval_bound"] = inc[1] + shift + 1e-9 * (1.0 + abs(inc[1]))
    if p.rel_subopt > 0:
        kw["rel_subopt"] = p.rel_subopt
    if p.time_limit > 0:
        kw["time_limit"] = p.time_limit
    x, _, flag, info = daqp.solve(q.H, q.f, q.A, q.bu, q.bl, q.sense, **kw)
    nodes = int(info.get("nodes", 0))
    found = None
    if flag not in (1, 2) and x is not None and np.all(np.isfinite(x)):
        # Stopped early (time limit): keep daqp's best plan if it is really feasible.
        found = evaluate_plan(q, prob, p, np.asarray(x)[:q.n_dr].reshape(V, N, 3))
    if flag in (1, 2) and x is not None:
        z, status = np.asarray(x), "optimal"
    elif found is not None and (inc is None or found[1] <= inc[1]):
        z, status = found[0], "time_limit"
    elif inc is not None:
        z, status = inc[0], "incumbent"
    else:
        z, status = np.zeros(q.n_dr + q.n_bin + q.n_gamma), "hold"
    dR = z[:q.n_dr].reshape(V, N, 3)
    cost = float(0.5 * z @ q.H @ z + q.f @ z + q.const)
    return HybridSolution(dR=dR, r=prob.r_prev + dR[:, 0], cost=cost, status=status,
                          n_bin=q.n_bin, nodes=nodes, time_s=time.perf_counter() - t0)


def obstacle_list(tetras: Sequence[tuple[Tetra, Tetra | None]], vehicles: Sequence[int]
                  ) -> list[tuple[int, Tetra, Tetra | None]]:
    """Every obstacle (with its safety area) for every vehicle index."""
    return [(v, h, s) for v in vehicles for h, s in tetras]
