"""Parametric active-set homotopy of a local QP (pure numerics).

The local QP (regularized, strictly convex)::

    min 1/2 x'Hx + g'x   s.t.   bl <= C x <= bu,   C = [I; Aeq; A]

is followed while its data move linearly, ``g(t) = g0 + t dg``, ``bl(t) = bl0 + t
dbl``, ``bu(t) = bu0 + t dbu`` for ``t`` in ``[0, t_end]``: on a segment with a
fixed optimal active set the solution and the multipliers are affine in ``t``;
a segment ends where an inactive row reaches a bound (the row joins) or an
active inequality's multiplier reaches zero (the row leaves). This is the online
active-set strategy of qpOASES. Two uses:

* **lambda along a ray** (``dg = M' d``): the local dual ``g_i(lam + t d)`` is an
  exact one-dimensional piecewise quadratic; each segment reports the coupling
  image ``M x`` at its start and its rate ``M dx/dt``, and each change of the
  active set the rank-one change of the dual Hessian
  ``Q_new = Q_old + s v v'`` (``s = +1`` when a row joins, ``-1`` when one leaves);
* **a warm start** from any active set ``W``: with ``W``'s KKT point for the
  target data, an *artificial* problem (violated rows' bounds moved to the point,
  wrong-signed multipliers absorbed into the cost) has that point as its
  optimum; the homotopy from the artificial to the target data ends at the
  target's optimum. New MPC vectors, a new lambda, a shifted plan: all are such
  a homotopy from the last optimal active set.

The active set stays linearly independent: a row that joins while dependent on
the active rows is exchanged against the active row whose multiplier reaches
zero first (no change of the dual Hessian then).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from agents.qp.kkt import ActiveSetFactor, kink_kernels
from agents.qp.local_qp import LocalQP, SingularActiveSetError
from agents.qp.piece import KINK_STEP

__all__ = ["ActiveSetState", "FixedBounds", "HomotopyError", "PathSegment", "follow",
           "warm_start_data"]

#: Zero-length steps allowed per row before the homotopy gives up (anti-cycling).
_STALL_FACTOR = 2
#: Relative size of ``c' P c`` below which a joining row depends on the active rows.
_DEPENDENCE_TOL = 1e-10
#: Relative rounding of a row's rate ``c' dx`` (times ``|c|_1 max|dx|``).
_RATE_ROUNDING = 1e-12


class HomotopyError(RuntimeError):
    """The homotopy cannot continue (degenerate cycling, or infeasible data ahead)."""


@dataclass
class ActiveSetState:
    """An optimal active set with its factorization and its point.

    Attributes
    ----------
    kkt : ActiveSetFactor
        Factorization of the active set (updated in place by :func:`follow`).
    x, mu : ndarray
        Primal point and signed stacked multipliers at the current data.
    """

    kkt: ActiveSetFactor
    x: np.ndarray
    mu: np.ndarray

    @property
    def active(self) -> np.ndarray:
        return self.kkt.active

    @property
    def upper(self) -> np.ndarray:
        return self.kkt.upper

    def key(self) -> bytes:
        """Identity of the active set (rows and sides)."""
        return self.kkt.active.tobytes() + self.kkt.upper.tobytes()


@dataclass
class PathSegment:
    """One segment ``[t0, t1]`` of a homotopy with a constant active set.

    Attributes
    ----------
    t0, t1 : float
        Ends of the segment.
    coupling0 : ndarray
        ``M x(t0)``: the local dual gradient at the segment's start.
    coupling_rate : ndarray
        ``M dx/dt`` on the segment.
    value0 : float
        Local dual value at ``t0`` (for ray homotopies).
    updates : list of (float, ndarray)
        Rank-one changes ``(s, v)`` of the dual Hessian that lead into this segment.
    active : ndarray
        Active set of the segment (stacked rows), with ``upper``.
    upper : ndarray
        Active sides.
    """

    t0: float
    t1: float
    coupling0: np.ndarray
    coupling_rate: np.ndarray
    value0: float
    updates: list[tuple[float, np.ndarray]] = field(default_factory=list)
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    upper: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=bool))


@dataclass
class _Projection:
    """``H p + C_W' q = c``, ``C_W p = 0`` for one row ``c`` and the active set ``W``."""

    p: np.ndarray
    q: np.ndarray
    cpc: float
    Cp: np.ndarray
    Mp: np.ndarray
    dependent: bool

    def rank_one(self) -> np.ndarray:
        """``M p / sqrt(c'p)``: the rank-one change of the dual Hessian."""
        return self.Mp / np.sqrt(self.cpc)


def _project(qp: LocalQP, kkt: ActiveSetFactor, row: int) -> _Projection:
    proj = kkt.projection_full(row)
    return _Projection(proj.p, proj.q, proj.cpc, proj.Cp, proj.Mp,
                       proj.cpc <= _DEPENDENCE_TOL * float(qp.row_sq[row]) / qp.h_diag_max)


def follow(
    state: ActiveSetState,
    g0: np.ndarray,
    dg: np.ndarray,
    bl0: np.ndarray,
    dbl: np.ndarray,
    bu0: np.ndarray,
    dbu: np.ndarray,
    t_end: float,
    record: bool = False,
    max_changes: int | None = None,
    stop_slope: float | None = None,
    fixed: FixedBounds | None = None,
) -> tuple[ActiveSetState, list[PathSegment], float, int]:
    """Follow the optimal active set from ``t = 0`` (where ``state`` is optimal) to ``t_end``.

    Parameters
    ----------
    state : ActiveSetState
        Optimal active set and point for the data at ``t = 0``.
    g0, dg : ndarray
        Linear cost and its rate.
    bl0, dbl, bu0, dbu : ndarray
        Stacked row bounds and their rates (rates of infinite bounds must be 0).
    t_end : float
        End of the homotopy.
    record : bool
        Record the segments (coupling images, values, rank-one Hessian changes).
    max_changes : int, optional
        Stop after this many kinks (changes at distinct ``t``, more than
        :data:`agents.qp.piece.KINK_STEP` apart; degenerate changes at the same ``t``
        count once), the returned ``t`` tells where.
    stop_slope : float, optional
        Stop at the first change where ``dg' x(t) + stop_slope < 0``. For a ray in
        lambda (``dg = M' d``) ``dg' x`` is the local dual's slope; with
        ``stop_slope`` the others' slopes at ``t = 0`` (an upper bound of theirs
        further on, the dual being concave) the summed dual decreases beyond
        that point, so its maximizer lies before it.
    fixed : FixedBounds, optional
        ``bl0`` and ``bu0`` prepared for the ratio tests, when the bounds do not move
        (``dbl`` and ``dbu`` zero): a ray in lambda, a move of the cost.

    Returns
    -------
    state : ActiveSetState
        Optimal at the returned ``t``.
    segments : list of PathSegment
        The recorded segments (empty unless ``record``).
    t : float
        Where the homotopy stopped (``t_end`` unless ``max_changes`` was reached).
    changes : int
        Active-set changes made.

    Raises
    ------
    HomotopyError
        On degenerate cycling, or if the data become infeasible ahead.
    """
    qp = state.kkt.qp
    n_rows = qp.n_rows
    t = 0.0
    kkt, x, mu = state.kkt, state.x.copy(), state.mu.copy()
    segments: list[PathSegment] = []
    updates: list[tuple[float, np.ndarray]] = []
    changes = 0
    kinks = 0
    since_refresh = 0
    stalls = 0
    max_stalls = _STALL_FACTOR * n_rows + 10
    rays = _RayData(qp, bl0, dbl, bu0, dbu, dg) if fixed is None else fixed.ray(dg)
    in_active = np.zeros(n_rows, dtype=bool)
    in_active[kkt.active] = True
    Cx = qp.rows_times(x)
    direction: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
    refreshed = True
    step = slope = curvature = 0.0
    dx_max = 0.0
    while True:
        if direction is None:
            dx, dmu = kkt.solve(dg, kkt.active_values(dbl, dbu))
            Cdx, Mdx, _Hdx = qp.images(dx)
            dx_max = _max_abs(dx)
        else:
            dx, dmu, Cdx, Mdx = direction
        if record:
            if segments and not refreshed and not rays.moving_bounds:
                # Along the last segment the point moved by ``step dx``: the coupling image
                # is affine, and the local dual (slope dg'x, curvature dg'dx) quadratic.
                last = segments[-1]
                coupling0 = last.coupling0 + step * last.coupling_rate
                value0 = last.value0 + step * slope + 0.5 * step * step * curvature
            else:
                coupling0 = qp.Mm @ x
                value0 = float(0.5 * x @ (qp.Hm @ x) + (g0 + t * dg) @ x)
            slope, curvature = float(dg @ x), float(dg @ dx)
            segments.append(PathSegment(t, t_end, coupling0, Mdx, value0, updates,
                                        kkt.active.copy(), kkt.upper.copy()))
            updates = []
        stop = max_changes is not None and kinks >= max_changes
        if stop_slope is not None and changes and float(dg @ x) + stop_slope < 0.0:
            stop = True
        if stop:
            if record:
                segments[-1].t1 = t
            return ActiveSetState(kkt, x, mu), segments, t, changes
        # After a degenerate step the rates' rounding is measured on the active rows,
        # which the active set holds at their bounds' rates: an exact duplicate of an
        # active row has its twin's rate, above |c| max|dx| 1e-12 when the rows are large
        # beside the Hessian, and it traded places with its twin until the stall limit.
        size = dx_max if not stalls else max(dx_max, _active_rate_rounding(rays, kkt, Cdx))
        step, row, joins, upper = rays.ratio_test(kkt, in_active, Cx, Cdx, mu, dmu, t,
                                                  t_end - t, size)
        if row < 0:
            x = x + (t_end - t) * dx
            mu = mu + (t_end - t) * dmu
            if record:
                segments[-1].t1 = t_end
            return ActiveSetState(kkt, x, mu), segments, t_end, changes
        stalls = stalls + 1 if step <= 0.0 else 0
        kinks += step > KINK_STEP
        if stalls > max_stalls:
            raise HomotopyError(f"no progress after {stalls} degenerate steps at t={t:.6g}")
        t = t + step
        if record:
            segments[-1].t1 = t
        mu_bp = mu + step * dmu
        change, proj = _change(kkt, mu_bp, row, joins, upper)
        if change is not None:
            updates.append(change)
        changes += 1
        since_refresh += 1
        if proj is None:  # an exchange (or a dependent row): two rows may have changed
            in_active[:] = False
            in_active[kkt.active] = True
        else:
            in_active[row] = joins
        if proj is None or since_refresh >= _REFRESH_EVERY:
            # A fresh KKT solve: exact point on the path, and unique multipliers after an
            # exchange (they are not continuous where the active rows are dependent).
            x, mu = kkt.solve(g0 + t * dg, kkt.active_values(bl0 + t * dbl, bu0 + t * dbu))
            Cx = qp.rows_times(x)
            since_refresh = 0
            direction = None
            refreshed = True
            finite = math.isfinite(float(x.sum()))  # a NaN or an infinity anywhere
        else:
            refreshed = False
            mu = mu_bp
            mu[row] = 0.0
            # The new direction (and its images) from the old one and the projection of
            # the changed row.
            if joins:
                rate = (rays.dbu[row] if upper else rays.dbl[row]) - Cdx[row]
                alpha = rate / proj.cpc
            else:
                alpha = dmu[row]
            x, Cx, dx, dmu, Cdx, dx_max, finite = _advance(qp, x, Cx, dx, dmu, Cdx, step, row,
                                                           alpha, joins, proj)
            direction = (dx, dmu, Cdx, Mdx + alpha * proj.Mp)
        if not finite:
            raise HomotopyError("non-finite point after an active-set change")


def _active_rate_rounding(rays: _RayData, kkt: ActiveSetFactor, Cdx: np.ndarray) -> float:
    """The ``dx`` size whose rounding (:data:`_RATE_ROUNDING` times ``|c|``) covers, ten
    times over, the active rows' deviation from their bounds' rates."""
    active = kkt.active
    if active.size == 0:
        return 0.0
    target = np.where(kkt.upper, rays.dbu[active], rays.dbl[active])
    off = np.abs(Cdx[active] - target) / np.maximum(rays.qp.row_l1[active], 1e-300)
    return 10.0 * float(np.max(off)) / _RATE_ROUNDING


#: Active-set changes between two fresh KKT solves of the path's point (in between the
#: point moves along the exact affine path; rounding is reset at every refresh).
_REFRESH_EVERY = 16


class FixedBounds:
    """Row bounds that a homotopy does not move, prepared once for the ratio tests of every
    ray on them (an agent answers many rays between two changes of its bounds)."""

    def __init__(self, qp: LocalQP, bl: np.ndarray, bu: np.ndarray) -> None:
        self.bl = bl
        self.bu = bu
        self.fin_up = np.isfinite(bu)
        self.fin_lo = np.isfinite(bl)
        self.bu0 = np.where(self.fin_up, bu, 0.0)
        self.bl0 = np.where(self.fin_lo, bl, 0.0)
        self.zero = np.zeros(qp.n_rows)
        self.ineq_rows = ~qp.is_eq
        self._qp = qp

    def ray(self, dg: np.ndarray) -> _RayData:
        """The ray data of a homotopy in the linear cost only (rate ``dg``)."""
        rays = _RayData.__new__(_RayData)
        rays.qp = self._qp
        rays.fin_up, rays.fin_lo = self.fin_up, self.fin_lo
        rays.bu0, rays.bl0 = self.bu0, self.bl0
        rays.dbu = rays.dbl = self.zero
        rays.dscale = 1.0 + float(np.max(np.abs(dg), initial=0.0))
        rays.ineq_rows = self.ineq_rows
        rays.moving_bounds = False
        return rays


class _RayData:
    """The bounds of a homotopy and their rates, prepared once for its ratio tests."""

    def __init__(self, qp: LocalQP, bl0: np.ndarray, dbl: np.ndarray, bu0: np.ndarray,
                 dbu: np.ndarray, dg: np.ndarray) -> None:
        self.qp = qp
        self.fin_up = np.isfinite(bu0)
        self.fin_lo = np.isfinite(bl0)
        self.bu0 = np.where(self.fin_up, bu0, 0.0)
        self.bl0 = np.where(self.fin_lo, bl0, 0.0)
        self.dbu = np.where(self.fin_up, dbu, 0.0)
        self.dbl = np.where(self.fin_lo, dbl, 0.0)
        self.dscale = 1.0 + float(np.max(np.abs(dg), initial=0.0)) + float(
            np.max(np.abs(self.dbu), initial=0.0)) + float(np.max(np.abs(self.dbl), initial=0.0))
        self.ineq_rows = ~qp.is_eq
        self.moving_bounds = bool(np.any(self.dbu) or np.any(self.dbl))

    def ratio_test(self, kkt: ActiveSetFactor, in_active: np.ndarray, Cx: np.ndarray,
                   Cdx: np.ndarray, mu: np.ndarray, dmu: np.ndarray, t: float, room: float,
                   dx_size: float = 0.0) -> tuple[float, int, bool, bool]:
        """First event within ``room``: ``(step, row, joins, upper_side)`` (``row = -1``: none).

        The candidates of each kind of event (a row reaching its upper or lower bound,
        an active inequality's multiplier reaching zero) are the rows moving towards
        it; their steps are computed on those rows only. A row's rate below the
        rounding of ``C dx`` (``|c| max|dx|``) is no rate: a row that the active set
        holds at its bound (dependent on the active rows) has such a rate, and
        taking it for one made two such rows trade places forever (EPANET ky12, 24 h).
        """
        if not self.qp.dense:
            return kink_kernels().ratio_test(
                in_active, self.fin_up, self.fin_lo, self.bu0, self.bl0, self.dbu, self.dbl,
                self.moving_bounds, Cx, Cdx, self.dscale, self.qp.row_l1, _RATE_ROUNDING * dx_size,
                t, room, kkt.active, kkt.upper, self.ineq_rows, mu, dmu)
        return self.ratio_test_numpy(kkt, in_active, Cx, Cdx, mu, dmu, t, room, dx_size)

    def ratio_test_numpy(self, kkt: ActiveSetFactor, in_active: np.ndarray, Cx: np.ndarray,
                         Cdx: np.ndarray, mu: np.ndarray, dmu: np.ndarray, t: float,
                         room: float, dx_size: float = 0.0) -> tuple[float, int, bool, bool]:
        """:meth:`ratio_test` in numpy (small, dense problems; the reference of the kernel)."""
        absC = np.abs(Cdx)
        tol_rate = 1e-13 * (self.dscale + absC) + (_RATE_ROUNDING * dx_size) * self.qp.row_l1
        inactive = ~in_active
        if self.moving_bounds:
            rate_up = Cdx - self.dbu
            rate_lo = self.dbl - Cdx
        else:
            rate_up, rate_lo = Cdx, -Cdx
        best, row, joins, upper = np.inf, -1, True, True
        up = (inactive & self.fin_up & (rate_up > tol_rate)).nonzero()[0]
        if up.size:
            gap = self.bu0[up] - Cx[up]
            if self.moving_bounds:
                gap += t * self.dbu[up]
            steps = np.maximum(gap, 0.0) / rate_up[up]
            i = int(steps.argmin())
            best, row = float(steps[i]), int(up[i])
        lo = (inactive & self.fin_lo & (rate_lo > tol_rate)).nonzero()[0]
        if lo.size:
            gap = Cx[lo] - self.bl0[lo]
            if self.moving_bounds:
                gap -= t * self.dbl[lo]
            steps = np.maximum(gap, 0.0) / rate_lo[lo]
            i = int(steps.argmin())
            if steps[i] < best:
                best, row, upper = float(steps[i]), int(lo[i]), False
        ineq = self.ineq_rows[kkt.active]
        if ineq.any():
            act = kkt.active[ineq]
            sign = kkt.upper[ineq] * 2.0 - 1.0  # +1 upper, -1 lower side
            dm = sign * dmu[act]
            mu_tol = 1e-13 * (1.0 + _max_abs(mu) + np.abs(dm))
            # The signed multiplier (>= 0 on the active side) leaves when it falls to 0.
            falling = (dm < -mu_tol).nonzero()[0]
            if falling.size:
                m = sign[falling] * mu[act[falling]]
                steps = np.maximum(m, 0.0) / -dm[falling]
                i = int(steps.argmin())
                if steps[i] < best:
                    best, row, joins = float(steps[i]), int(act[falling[i]]), False
        if not np.isfinite(best) or best > room:
            return room, -1, False, False
        return best, row, joins, upper


def _advance(qp: LocalQP, x: np.ndarray, Cx: np.ndarray, dx: np.ndarray, dmu: np.ndarray,
             Cdx: np.ndarray, step: float, row: int, alpha: float, joined: bool,
             proj: _Projection) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                         np.ndarray, float, bool]:
    """Move the point by ``step`` along ``dx`` and the direction by ``alpha`` times the
    changed row's projection.

    Returns ``(x, Cx, dx, dmu, Cdx, max |dx|, finite)``. A sparse problem's arrays change
    in place (the homotopy owns them); a dense problem's are new.
    """
    if qp.dense:
        x = x + step * dx
        Cx = Cx + step * Cdx
        dmu = dmu + alpha * proj.q
        dmu[row] = -alpha if joined else 0.0
        dx = dx + alpha * proj.p
        return (x, Cx, dx, dmu, Cdx + alpha * proj.Cp, _max_abs(dx),
                math.isfinite(float(x.sum())))
    dx_max, finite = kink_kernels().advance(x, Cx, dx, dmu, Cdx, step, row, alpha, joined,
                                            proj.p, proj.q, proj.Cp)
    return x, Cx, dx, dmu, Cdx, dx_max, finite


def _max_abs(v: np.ndarray) -> float:
    """``max |v|`` (0 for an empty ``v``).

    Array methods, not numpy's functions, in the kinks' hot path: a function's dispatch
    costs some microseconds, as much as its work on a few thousand rows.
    """
    return float(np.abs(v).max()) if v.size else 0.0


def _change(kkt: ActiveSetFactor, mu: np.ndarray, row: int, joins: bool, upper: bool
            ) -> tuple[tuple[float, np.ndarray] | None, _Projection | None]:
    """Apply one event to ``kkt`` in place.

    Returns the rank-one Hessian change (``None`` if none) and the projection of the
    changed row (w.r.t. the active set without it), ``None`` after an exchange.
    """
    qp = kkt.qp
    if not joins:
        kkt.leave(row)
        proj = _project(qp, kkt, row)
        if proj.dependent:
            return None, None
        return (-1.0, proj.rank_one()), proj
    proj = _project(qp, kkt, row)
    if not proj.dependent:
        try:
            kkt.join(row, upper)
            return (1.0, proj.rank_one()), proj
        except SingularActiveSetError:
            pass
    # Dependent row: exchange it against the active row whose multiplier reaches zero
    # first when the new row's multiplier grows (the span, and Q, stay the same).
    alpha = kkt.dependence(row)
    sigma = 1.0 if upper else -1.0
    ineq = ~qp.is_eq[kkt.active]
    act, sides = kkt.active[ineq], kkt.upper[ineq]
    rate = sigma * alpha[act]  # d mu_k / ds = -rate
    shrinking = np.where(sides, rate > 1e-12, rate < -1e-12)
    if not np.any(shrinking):
        raise HomotopyError(f"row {row} joins dependent on the active rows with no row to "
                            "leave: the data become infeasible ahead")
    s = np.where(sides, mu[act], -mu[act])[shrinking] / np.abs(rate[shrinking])
    leave = int(act[shrinking][int(np.argmin(s))])
    try:
        kkt.leave(leave)
        kkt.join(row, upper)
    except SingularActiveSetError as err:
        raise HomotopyError(f"exchange of row {leave} for {row} failed: {err}") from None
    return None, None


def warm_start_data(
    kkt: ActiveSetFactor, g: np.ndarray, bl: np.ndarray, bu: np.ndarray, tol: float
) -> tuple[ActiveSetState, np.ndarray, np.ndarray, np.ndarray, bool]:
    """An artificial problem whose optimum is the KKT point of ``kkt`` for ``(g, bl, bu)``.

    Returns ``(state, g_art, bl_art, bu_art, optimal)``: ``state`` is optimal for the
    artificial data, which equal the target data wherever the point is already
    feasible and sign-correct; ``optimal`` says that no change was needed (the
    active set is optimal for the target itself, within ``tol``).
    """
    qp = kkt.qp
    x, mu = kkt.solve(g, kkt.active_values(bl, bu))
    Cx = qp.rows_times(x)
    in_active = np.zeros(qp.n_rows, dtype=bool)
    in_active[kkt.active] = True
    with np.errstate(invalid="ignore"):
        over = ~in_active & np.isfinite(bu) & (Cx - bu > tol * (1.0 + np.abs(bu)))
        under = ~in_active & np.isfinite(bl) & (bl - Cx > tol * (1.0 + np.abs(bl)))
    mu_tol = tol * (1.0 + float(np.max(np.abs(mu), initial=0.0)))
    ineq = kkt.active[~qp.is_eq[kkt.active]]
    sides = kkt.upper[~qp.is_eq[kkt.active]]
    wrong = ineq[np.where(sides, mu[ineq] < -mu_tol, mu[ineq] > mu_tol)]
    optimal = not (over.any() or under.any() or wrong.size)
    bu_a = np.where(over, Cx, bu)
    bl_a = np.where(under, Cx, bl)
    g_a = g.copy()
    mu_a = mu.copy()
    if wrong.size:
        w_mu = np.zeros(qp.n_rows)
        w_mu[wrong] = mu[wrong]
        g_a = g + qp.transpose_times(w_mu)
        mu_a[wrong] = 0.0
    return ActiveSetState(kkt, x, mu_a), g_a, bl_a, bu_a, optimal
