"""The local QP solved by following its optimal active set (pure numerics).

:class:`PathSolver` keeps an optimal active set, its factorization and its
point for the current data ``(g, bl, bu)`` of one :class:`~agents.qp.local_qp.LocalQP`.
Every new request is a homotopy from there (:mod:`agents.qp.homotopy`):

* new data (a new lambda, new MPC vectors, a new proximal centre): the active
  set of the last answer is tried first; if it is still optimal the answer
  needs no change (*served from its region*), otherwise an artificial problem
  makes it optimal and the homotopy walks to the target;
* a ray ``g + t dg`` (the coordinator's Newton direction): the homotopy is
  recorded segment by segment.

Only when there is no active set yet, a homotopy fails (degenerate cycling,
dependent rows with no exchange), or a suggested set is farther from the target
than its budget of kinks, an interior-point solve (PIQP at a loose tolerance)
proposes an active set, and the homotopy from that proposal
certifies and corrects it. Exactness comes from the active set (its KKT point
is primal feasible and has correctly signed multipliers, checked within
``verify_tol``), never from a solver tolerance.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
from scipy.sparse.csgraph import maximum_bipartite_matching

from agents.qp.clarabel_proposal import clarabel_point
from agents.qp.errors import AgentError
from agents.qp.homotopy import (
    ActiveSetState,
    FixedBounds,
    HomotopyError,
    PathSegment,
    follow,
    warm_start_data,
)
from agents.qp.kkt import ActiveSetFactor, _stacked_row, kink_kernels
from agents.qp.local_qp import LocalQP, SingularActiveSetError
from agents.qp.piqp_settings import set_piqp_tolerance

__all__ = ["PathSolver", "PathStats"]


@dataclass
class PathStats:
    """What the solver did (counts and CPU seconds per phase).

    ``homotopy_s`` is the active-set homotopies of the moves and rays without the
    interior-point proposals (``interior_point_s``); ``rewind_s`` puts the state back
    on a ray at the point the coordinator chose (``rewinds`` of them).
    """

    requests: int = 0
    served: int = 0
    changes: int = 0
    interior_point: int = 0
    over_budget: int = 0
    homotopy_s: float = 0.0
    interior_point_s: float = 0.0
    hessian_s: float = 0.0
    hessians: int = 0
    rewind_s: float = 0.0
    rewinds: int = 0
    failures: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, float | int]:
        return {"requests": self.requests, "served": self.served, "changes": self.changes,
                "interior_point": self.interior_point,
                "over_budget": self.over_budget, "homotopy_s": self.homotopy_s,
                "interior_point_s": self.interior_point_s, "hessian_s": self.hessian_s,
                "hessians": self.hessians, "rewind_s": self.rewind_s, "rewinds": self.rewinds}


class PathSolver:
    """Optimal active set of one local QP, kept across changes of its data.

    Parameters
    ----------
    qp : LocalQP
        The problem's matrices (the vectors are passed to :meth:`move`).
    name : str
        Agent name, for errors.
    verify_tol : float
        Feasibility and multiplier-sign tolerance of an optimal active set.
    ipm_tol : float
        Tolerance of the interior-point proposal.
    max_borders : int
        Borders before a refactorization (:class:`~agents.qp.kkt.ActiveSetFactor`).

    The three have no defaults here: they come from
    :class:`~agents.qp.local_agent.AgentSettings`, the one table of defaults.
    """

    def __init__(self, qp: LocalQP, name: str, *, verify_tol: float, ipm_tol: float,
                 max_borders: int) -> None:
        self.qp = qp
        self.name = name
        self.verify_tol = verify_tol
        self.ipm_tol = ipm_tol
        self.max_borders = max_borders
        self.state: ActiveSetState | None = None
        self.g: np.ndarray | None = None
        self.bl = qp.bl.copy()
        self.bu = qp.bu.copy()
        self._fixed: FixedBounds | None = None
        self.stats = PathStats()
        self._ipm = None
        self._tight_certificates = False  # PIQP's infeasibility certificates at 1e-12
        self._guesses: list[tuple[np.ndarray, np.ndarray]] = []
        self._guess_budget: int | None = None
        if not qp.dense:
            kink_kernels().warm_up()  # here, not in the first answer's deadline

    # -- data ------------------------------------------------------------------------------

    def set_bounds(self, bl: np.ndarray, bu: np.ndarray) -> None:
        """New row bounds (same finite pattern); the next :meth:`move` starts from the last set."""
        self.bl = np.asarray(bl, dtype=float).copy()
        self.bu = np.asarray(bu, dtype=float).copy()
        self._fixed = None
        self.g = None  # the state is no longer known optimal

    def _fixed_bounds(self) -> FixedBounds:
        """The current bounds prepared for the ratio tests of rays and cost moves."""
        if self._fixed is None:  # reset by set_bounds
            self._fixed = FixedBounds(self.qp, self.bl, self.bu)
        return self._fixed

    def suggest(self, active: np.ndarray, upper: np.ndarray,
                *alternatives: tuple[np.ndarray, np.ndarray], budget: int | None = None
                ) -> None:
        """Active sets to try first at the next :meth:`move` (e.g. a shifted plan), in order:
        ``(active, upper)``, then each of ``alternatives`` when the ones before are
        dependent or their homotopy fails.

        With ``budget``, a suggested set's homotopy that has not reached the target
        after ``budget`` kinks is abandoned for an interior-point proposal (a guess that
        far from the optimum costs more to follow than a proposal costs to make).
        """
        self._guesses = [(np.asarray(a, dtype=np.int64), np.asarray(u, dtype=bool))
                         for a, u in ((active, upper), *alternatives)]
        self._guess_budget = budget

    # -- moves -----------------------------------------------------------------------------

    def move(self, g: np.ndarray) -> int:
        """Make the state optimal for linear cost ``g`` and the current bounds.

        Returns
        -------
        int
            Active-set changes made (0: the last active set was still optimal).

        Raises
        ------
        AgentError
            If the local problem is infeasible or no solver finds its optimum.
        """
        self.stats.requests += 1
        t0 = time.process_time()
        proposals_s = self.stats.interior_point_s
        try:
            with self._restored_on_failure():
                changes = self._move(g)
        finally:
            self.stats.homotopy_s += time.process_time() - t0 - (self.stats.interior_point_s
                                                                 - proposals_s)
        if changes == 0:
            self.stats.served += 1
        self.stats.changes += changes
        return changes

    def _move(self, g: np.ndarray) -> int:
        if self.state is not None and self.g is not None and not self._guesses:
            if np.array_equal(g, self.g):
                return 0
            zero = np.zeros(self.qp.n_rows)
            try:
                state, _segments, _t, changes = follow(self.state, self.g, g - self.g, self.bl,
                                                       zero, self.bu, zero, 1.0,
                                                       fixed=self._fixed_bounds())
                self._accept(state, g)
                return changes
            except (HomotopyError, SingularActiveSetError) as err:
                self.stats.failures.append(f"ray: {err}")
        guesses, self._guesses = self._guesses, []
        budget, self._guess_budget = self._guess_budget, None
        spent = 0
        abandoned: ActiveSetFactor | None = None
        start = self._start_set(guesses)
        while start is not None:
            try:
                return self._from(start, g, budget)
            except _OverBudgetError as over:
                # Far from the optimum: the interior-point proposal below.
                spent = over.changes
                self.stats.over_budget += 1
                abandoned = start
                break
            except (HomotopyError, SingularActiveSetError) as err:
                self.stats.failures.append(f"warm start: {err}")
            # The next suggested set, then the last optimal one (once).
            tried_last = self.state is not None and start is self.state.kkt
            start = self._start_set(guesses, last=not tried_last)
        reason = ""
        for tol in (None, 1e-3 * self.ipm_tol):
            # A loose interior point can propose an active set whose homotopy meets
            # nearly dependent rows; a tight one lands next to the optimal face.
            try:
                return spent + self._from(self._interior_point(g, tol=tol), g) + 1
            except (HomotopyError, SingularActiveSetError) as err:
                reason = f"interior-point start: {err}"
            except AgentError as err:
                if err.kind == "infeasible":
                    raise
                reason = err.detail
            self.stats.failures.append(reason)
        if abandoned is not None:
            # The proposals failed (PIQP at its iteration limit on the Barcelona-size 24 h
            # loop): the homotopy from the abandoned warm start is exact, only longer.
            try:
                return spent + self._from(abandoned, g)
            except (HomotopyError, SingularActiveSetError) as err:
                reason = f"{reason}; warm start without budget: {err}"
        raise AgentError(self.name, "solver", f"no optimal active set found ({reason})")

    def _start_set(self, guesses: list[tuple[np.ndarray, np.ndarray]], last: bool = True
                   ) -> ActiveSetFactor | None:
        """The first of ``guesses`` that factorizes (taken from the list), else (with
        ``last``) the last optimal active set."""
        while guesses:
            active, upper = guesses.pop(0)
            try:
                return ActiveSetFactor(self.qp, active, upper, self.max_borders)
            except SingularActiveSetError as err:
                self.stats.failures.append(f"suggested active set: {err}")
        if last and self.state is not None:
            return self.state.kkt
        return None

    def _from(self, kkt: ActiveSetFactor, g: np.ndarray, budget: int | None = None) -> int:
        """Warm start from ``kkt``'s active set: artificial problem, then homotopy to the
        target (abandoned with :class:`_OverBudgetError` after ``budget`` kinks)."""
        state, g_a, bl_a, bu_a, optimal = warm_start_data(kkt, g, self.bl, self.bu,
                                                          self.verify_tol)
        if optimal:
            self._accept(state, g)
            return 0
        if budget == 0:
            raise _OverBudgetError(0)  # without the homotopy's first direction solve
        dbl = np.zeros_like(bl_a)
        dbu = np.zeros_like(bu_a)
        fin_l, fin_u = np.isfinite(self.bl), np.isfinite(self.bu)
        dbl[fin_l] = self.bl[fin_l] - bl_a[fin_l]
        dbu[fin_u] = self.bu[fin_u] - bu_a[fin_u]
        state, _segments, t, changes = follow(state, g_a, g - g_a, bl_a, dbl, bu_a, dbu, 1.0,
                                              max_changes=budget)
        if t < 1.0:
            raise _OverBudgetError(changes)
        self._accept(state, g)
        return max(1, changes)

    def resolve(self) -> None:
        """The current point solved afresh on the current active set and linear cost."""
        if self.state is not None and self.g is not None:
            self.state = self._solved(self.state.kkt, self.g)

    def _solved(self, kkt: ActiveSetFactor, g: np.ndarray) -> ActiveSetState:
        """The point and multipliers of ``kkt``'s active set at linear cost ``g``."""
        x, mu = kkt.solve(g, kkt.active_values(self.bl, self.bu))
        return ActiveSetState(kkt, x, mu)

    def _accept(self, state: ActiveSetState, g: np.ndarray) -> None:
        # The point of the final active set solved afresh: a homotopy's point is carried
        # along its path, and over a long one (from multipliers of 1e43 back to 1, as a
        # fuzzed request did) its rounding is that of the path's largest data.
        state = self._solved(state.kkt, g)
        self._check(state, g)
        self.state = state
        self.g = np.array(g, dtype=float)

    def _check(self, state: ActiveSetState, g: np.ndarray) -> None:
        """The certificate: the active set's point is feasible with correctly signed multipliers."""
        qp, tol = self.qp, self.verify_tol
        Cx = qp.rows_times(state.x)
        with np.errstate(invalid="ignore"):
            over = np.where(np.isfinite(self.bu), (Cx - self.bu) / (1 + np.abs(self.bu)), 0.0)
            under = np.where(np.isfinite(self.bl), (self.bl - Cx) / (1 + np.abs(self.bl)), 0.0)
        scale = 1.0 + float(np.max(np.abs(state.mu), initial=0.0))
        kkt = state.kkt
        ineq = ~qp.is_eq[kkt.active]
        signed = np.where(kkt.upper[ineq], state.mu[kkt.active[ineq]],
                          -state.mu[kkt.active[ineq]])
        worst_p = max(float(np.max(over, initial=0.0)), float(np.max(under, initial=0.0)))
        worst_d = max(0.0, -float(np.min(signed, initial=0.0))) / scale
        if worst_p > 100 * tol or worst_d > 100 * tol:
            raise HomotopyError(f"active set not optimal after the homotopy (primal "
                                f"{worst_p:.2e}, dual {worst_d:.2e})")

    # -- rays --------------------------------------------------------------------------------

    def ray(self, dg: np.ndarray, t_end: float, max_changes: int,
            stop_slope: float | None = None) -> tuple[list[PathSegment], float]:
        """Follow ``g + t dg`` from the current state to ``t_end`` (or ``max_changes`` changes).

        The state moves to the end; the segments are returned for :meth:`rewind`.
        """
        if self.state is None or self.g is None:
            raise AgentError(self.name, "protocol", "a ray needs a solved point first")
        zero = np.zeros(self.qp.n_rows)
        t0 = time.process_time()
        self.stats.requests += 1
        try:
            with self._restored_on_failure():
                state, segments, t, _changes = follow(self.state, self.g, dg, self.bl, zero,
                                                      self.bu, zero, t_end, record=True,
                                                      max_changes=max_changes,
                                                      stop_slope=stop_slope,
                                                      fixed=self._fixed_bounds())
        except (HomotopyError, SingularActiveSetError) as err:
            self.stats.failures.append(f"trace: {err}")
            raise AgentError(self.name, "solver", f"homotopy along the ray failed: {err}") \
                from None
        finally:
            self.stats.homotopy_s += time.process_time() - t0
        changes = len(segments) - 1
        self.stats.changes += changes
        if changes == 0:
            self.stats.served += 1
        self.state = state
        self.g = self.g + t * dg
        return segments, t

    @contextlib.contextmanager
    def _restored_on_failure(self) -> Iterator[None]:
        """On an exception, the state put back on the active set it had on entry.

        The homotopies change the factorization in place: a failed move or ray must not
        leave the last point on another active set (the next move, or a report of the
        same point, would read it there).
        """
        start = self.state
        if start is None:
            yield
            return
        active, upper = start.kkt.active.copy(), start.kkt.upper.copy()
        try:
            yield
        except Exception:
            if self.state is start:
                self._restore(start, active, upper)
            raise

    def _restore(self, start: ActiveSetState, active: np.ndarray, upper: np.ndarray) -> None:
        """Put the state back at ``start``'s point on its active set ``(active, upper)``."""
        kkt = start.kkt
        if np.array_equal(kkt.active, active) and np.array_equal(kkt.upper, upper):
            return
        try:
            kkt = ActiveSetFactor(self.qp, active, upper, self.max_borders)
        except SingularActiveSetError:
            self.g = None  # not known optimal any more: the next move starts afresh
            return
        self.state = ActiveSetState(kkt, start.x, start.mu)

    def rewind(self, segment: PathSegment, g: np.ndarray) -> None:
        """Put the state on ``segment`` (of the last ray) at linear cost ``g``.

        The active set is moved back by undoing the changes after the segment on the
        current factorization (borders), or refactorized when there are many; the point
        is solved afresh there.
        """
        t0 = time.process_time()
        try:
            self._rewind(segment, g)
        except SingularActiveSetError as err:
            # The undoing may have changed the factorization in place before it failed:
            # no point is known optimal any more, the next move starts afresh.
            self.g = None
            raise AgentError(self.name, "solver", f"rewind to the chosen point failed: {err}") \
                from None
        finally:
            self.stats.rewind_s += time.process_time() - t0
            self.stats.rewinds += 1

    def _rewind(self, segment: PathSegment, g: np.ndarray) -> None:
        kkt = self.state.kkt if self.state is not None else None
        if kkt is not None and not (np.array_equal(kkt.active, segment.active)
                                    and np.array_equal(kkt.upper, segment.upper)):
            # Rows with their sides as sorted keys ``2 row + upper``: set differences of
            # arrays, not Python loops over every active row (a third of a rewind at 24 h).
            now = 2 * kkt.active + kkt.upper
            then = 2 * segment.active + segment.upper
            leave = (_sorted_difference(now, then) // 2).tolist()
            joining = _sorted_difference(then, now)
            join = list(zip((joining // 2).tolist(), (joining % 2 == 1).tolist(), strict=True))
            if len(leave) + len(join) <= self.max_borders // 2:
                try:
                    for r in leave:
                        kkt.leave(r)
                    for r, side in join:
                        kkt.join(r, side)
                except SingularActiveSetError:
                    kkt = None
            else:
                kkt = None
        if kkt is None:
            kkt = ActiveSetFactor(self.qp, segment.active, segment.upper, self.max_borders)
        self.state = self._solved(kkt, g)
        self.g = np.array(g, dtype=float)

    # -- values ------------------------------------------------------------------------------

    def dual_hessian(self) -> np.ndarray:
        """``Q = -M P M'`` of the current active set."""
        assert self.state is not None
        t0 = time.process_time()
        Q = self.state.kkt.dual_hessian()
        self.stats.hessian_s += time.process_time() - t0
        self.stats.hessians += 1
        return Q

    # -- interior-point proposals -----------------------------------------------------------------

    def _interior_point(self, g: np.ndarray, tol: float | None = None) -> ActiveSetFactor:
        """An independent active set proposed by PIQP at ``g`` (at ``tol``, default loose)."""
        import piqp

        qp, n, p = self.qp, self.qp.n, self.qp.p
        t0 = time.process_time()
        self.stats.interior_point += 1
        tol = self.ipm_tol if tol is None else tol
        try:
            if self._ipm is None:
                self._ipm = self._new_ipm(g, scale_cost=False)
            else:
                vectors = {"c": g, "x_l": self.bl[:n], "x_u": self.bu[:n]}
                if p:
                    vectors["b"] = self.bu[n : n + p]
                if qp.m:
                    vectors["h_u"] = self.bu[n + p :]
                self._ipm.update(**vectors)
            status = self._ipm_solve(tol)
            if status == piqp.PIQP_MAX_ITER_REACHED and \
                    not self._ipm.settings.preconditioner_scale_cost:
                # Costs far below the bounds' scale (EPANET Net6, 24 h: 250 iterations
                # without, 17 with) need PIQP's cost scaling; kept from then on.
                self._ipm = self._new_ipm(g, scale_cost=True)
                status = self._ipm_solve(tol)
            if status == piqp.PIQP_DUAL_INFEASIBLE and not self._tight_certificates:
                # The local QP is strongly convex, never unbounded: with a Hessian of 1e-6
                # beside costs of 1 its minimizer lies far out, and PIQP's default
                # certificate (1e-4) took that for a ray. Tight certificates, kept.
                self._tight_certificates = True
                _tighten_certificates(self._ipm.settings)
                status = self._ipm_solve(tol)
            if status == piqp.PIQP_PRIMAL_INFEASIBLE and not self._tight_certificates:
                # PIQP accepts an infeasibility certificate at 1e-4 by default, and a badly
                # scaled row (1.5e-5 x <= 4.6e-7) made it call a feasible set infeasible.
                # An LP decides; a feasible set is solved again with tight certificates.
                if not _feasible(qp, self.bl, self.bu):
                    raise AgentError(self.name, "infeasible", "local constraints are infeasible")
                self._tight_certificates = True
                _tighten_certificates(self._ipm.settings)
                status = self._ipm_solve(tol)
        finally:
            self.stats.interior_point_s += time.process_time() - t0
        if status == piqp.PIQP_PRIMAL_INFEASIBLE and not _feasible(qp, self.bl, self.bu):
            raise AgentError(self.name, "infeasible", "local constraints are infeasible")
        if status in (piqp.PIQP_PRIMAL_INFEASIBLE, piqp.PIQP_DUAL_INFEASIBLE):
            # The local QP is strongly convex (a singular Hessian has its proximal term)
            # and, by the LP, feasible: PIQP's verdict is a numerical failure (Hessians of
            # 1e-6 next to constraint rows of 1), not a certificate.
            verdict = "infeasible" if status == piqp.PIQP_PRIMAL_INFEASIBLE else "unbounded"
            raise AgentError(self.name, "solver", "the interior-point solver called a "
                             f"feasible, strongly convex local QP {verdict}")
        if status == piqp.PIQP_SOLVED:
            res = self._ipm.result
            x = np.asarray(res.x)
            mu = np.concatenate([np.asarray(res.z_bu) - np.asarray(res.z_bl),
                                 np.asarray(res.y), np.asarray(res.z_u) - np.asarray(res.z_l)])
        else:
            t0 = time.process_time()
            point = clarabel_point(qp, g, self.bl, self.bu, tol)
            self.stats.interior_point_s += time.process_time() - t0
            if point is None:
                raise AgentError(self.name, "solver", f"interior-point solver failed ({status}; "
                                 "Clarabel did not solve the local QP either)")
            self.stats.failures.append(f"PIQP {status}: the proposal came from Clarabel")
            x, mu = point
        Cx = qp.rows_times(x)
        with np.errstate(invalid="ignore"):
            slack_up = np.where(np.isfinite(self.bu), (self.bu - Cx) / (1 + np.abs(self.bu)),
                                np.inf)
            slack_lo = np.where(np.isfinite(self.bl), (Cx - self.bl) / (1 + np.abs(self.bl)),
                                np.inf)
        upper = slack_up <= slack_lo
        slack = np.minimum(slack_up, slack_lo)
        weight = np.abs(mu) / (1.0 + float(np.max(np.abs(mu), initial=0.0)))
        strong = (weight > slack) & ~qp.is_eq
        base = np.flatnonzero(qp.is_eq)
        cand = np.flatnonzero(strong)
        cand = cand[np.argsort(-weight[cand], kind="stable")]
        active = np.sort(np.concatenate([base, cand]))
        try:
            return ActiveSetFactor(qp, active, upper[active], self.max_borders)
        except SingularActiveSetError:
            pass
        # Dependent proposals (EPANET ky12) mostly hold more active rows than their
        # free variables can carry, a structural fact that a bipartite matching finds
        # in a millisecond, where the greedy builder costs a solve per candidate.
        freed = _structurally_independent(qp, active, weight)
        if freed.size < active.size:
            try:
                return ActiveSetFactor(qp, freed, upper[freed], self.max_borders)
            except SingularActiveSetError:
                pass
        return self._independent(base, cand, upper)

    def _new_ipm(self, g: np.ndarray, scale_cost: bool) -> Any:
        """A PIQP solver set up for the local QP at linear cost ``g``."""
        import piqp

        qp, n, p = self.qp, self.qp.n, self.qp.p
        solver = piqp.SparseSolver()
        solver.settings.verbose = False
        solver.settings.preconditioner_scale_cost = scale_cost
        if self._tight_certificates:
            _tighten_certificates(solver.settings)
        G = qp.G
        solver.setup(sp.csc_matrix(qp.H), g, sp.csc_matrix(G[:p]), self.bu[n : n + p],
                     sp.csc_matrix(G[p:]), np.full(qp.m, -np.inf), self.bu[n + p :],
                     self.bl[:n], self.bu[:n])
        return solver

    def _ipm_solve(self, tol: float) -> Any:
        """Solve with the interior-point solver at tolerance ``tol``; PIQP's status."""
        set_piqp_tolerance(self._ipm.settings, tol)
        return self._ipm.solve()

    def _independent(self, base: np.ndarray, cand: np.ndarray, upper: np.ndarray
                     ) -> ActiveSetFactor:
        """Greedy independent subset: the equalities (rank-revealing), then candidates in order."""
        qp = self.qp
        try:
            kkt = ActiveSetFactor(qp, base, np.ones(base.size, dtype=bool), self.max_borders)
        except SingularActiveSetError:
            base = _independent_rows(qp, base)
            kkt = ActiveSetFactor(qp, base, np.ones(base.size, dtype=bool), self.max_borders)
        hdiag = np.abs(qp.H.diagonal())
        for row in cand.tolist():
            _p, cpc = kkt.projection(row)
            a = _stacked_row(qp, row)
            # The row's projection against the curvature of its own variables: the largest
            # of the whole Hessian (1e6 on the variables an ADMM penalty couples, 1 on the
            # others) let a nearly dependent row on the others in, which the set's
            # refactorization then refused.
            support = np.flatnonzero(a)
            h_row = max(float(np.min(hdiag[support], initial=np.inf)), 1e-300) \
                if support.size else 1.0
            if cpc > 1e-9 * float(a @ a) / h_row:
                try:
                    kkt.join(row, bool(upper[row]))
                except SingularActiveSetError:
                    continue
        return kkt


def _sorted_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Entries of ``a`` not in ``b``, both sorted without repeats (the active rows' keys).

    A binary search of ``a`` in ``b``: 3.6 against 24 us for ``np.setdiff1d`` on sets of
    20 rows, two calls in every rewind that changes the active set.
    """
    if b.size == 0:
        return a
    pos = np.minimum(b.searchsorted(a), b.size - 1)
    return a[b[pos] != a]


class _OverBudgetError(Exception):
    """A warm start's homotopy used up its budget of kinks (``changes`` made so far)."""

    def __init__(self, changes: int) -> None:
        super().__init__(f"over budget after {changes} changes")
        self.changes = changes


#: PIQP's tolerance of its infeasibility certificates once its default (1e-4) misled it.
_TIGHT_CERTIFICATE = 1e-12


def _tighten_certificates(settings: Any) -> None:
    settings.eps_primal_inf = _TIGHT_CERTIFICATE
    settings.eps_dual_inf = _TIGHT_CERTIFICATE


def _feasible(qp: LocalQP, bl: np.ndarray, bu: np.ndarray) -> bool:
    """Whether the local constraints ``[bl, bu]`` hold a point (an LP solved by HiGHS)."""
    import scipy.optimize as so

    n, p = qp.n, qp.p
    G = sp.csr_matrix(qp.G)
    bounds = [(lo if np.isfinite(lo) else None, hi if np.isfinite(hi) else None)
              for lo, hi in zip(bl[:n], bu[:n], strict=True)]
    res = so.linprog(np.zeros(n), A_ub=G[p:] if qp.m else None,
                     b_ub=bu[n + p :] if qp.m else None, A_eq=G[:p] if p else None,
                     b_eq=bu[n : n + p] if p else None, bounds=bounds, method="highs")
    return res.status != 2


def _structurally_independent(qp: LocalQP, active: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """``active`` with structurally independent rows: the active general rows must be
    matched to distinct free variables (a bipartite matching); for each row left
    unmatched, the weakest (by ``weight``) of the inequality bounds fixing one of its
    variables leaves the set (or the row itself, when it is an inequality and it has
    no such bound)."""
    n = qp.n
    fixed = np.zeros(n, dtype=bool)
    fixed[active[active < n]] = True
    rows = active[active >= n] - n
    if rows.size == 0:
        return active
    pattern = qp.G[rows]
    nonzero = pattern.data != 0.0
    entry_row = np.repeat(np.arange(rows.size), np.diff(pattern.indptr))
    drop: list[int] = []
    dropped_rows = np.zeros(rows.size, dtype=bool)
    for _round in range(8):
        # Edges row -> free variable (stored entries are edges, so only those are kept).
        edge = nonzero & ~fixed[pattern.indices] & ~dropped_rows[entry_row]
        indptr = np.concatenate([[0], np.cumsum(np.bincount(entry_row[edge],
                                                            minlength=rows.size))])
        graph = sp.csr_matrix((np.ones(int(edge.sum())), pattern.indices[edge], indptr),
                              shape=pattern.shape)
        match = maximum_bipartite_matching(graph, perm_type="column")
        unmatched = np.flatnonzero((match < 0) & ~dropped_rows)
        if unmatched.size == 0:
            break
        for k in unmatched.tolist():
            lo, hi = pattern.indptr[k], pattern.indptr[k + 1]
            cols = pattern.indices[lo:hi][nonzero[lo:hi]]
            loose = cols[fixed[cols] & ~qp.is_eq[cols]]
            if loose.size:
                j = int(loose[np.argmin(weight[loose])])
                fixed[j] = False
                drop.append(j)
            elif not qp.is_eq[n + rows[k]]:
                dropped_rows[k] = True
                drop.append(n + int(rows[k]))
            else:
                return active  # an equality without a way out: the greedy builder decides
    return np.setdiff1d(active, np.asarray(drop, dtype=np.int64)) if drop else active


def _independent_rows(qp: LocalQP, rows: np.ndarray) -> np.ndarray:
    """A linearly independent subset of stacked ``rows`` (QR with column pivoting)."""
    if rows.size == 0:
        return rows
    A = np.vstack([_stacked_row(qp, int(r)) for r in rows])
    _q, R, piv = sla.qr(A.T, mode="economic", pivoting=True)
    diag = np.abs(np.diag(R))
    rank = int(np.sum(diag > 1e-10 * max(1.0, float(diag[0]) if diag.size else 1.0)))
    return np.sort(rows[piv[:rank]])
