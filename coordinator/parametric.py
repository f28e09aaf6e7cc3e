"""Parametric coordination: Newton on the piecewise-quadratic dual with an exact line search
(report sec. 5.3-5.4).

The coordinator sees only what agents send. The first round asks every agent
for its exact piece at the starting multipliers (value, gradient ``M_i x_i``,
Hessian ``Q_i``). Then every Newton step: the summed pieces give the (lightly
damped) Newton direction ``d``; every agent follows its own optimal active set
along ``lam + t d`` (a parametric QP in one parameter, the homotopy line search
of qpDUNES) and returns its dual along the ray as an exact one-dimensional
piecewise quadratic; the coordinator maximizes the exact sum along the ray, and
with the next request tells the agents where it stopped (``commit``). The
agents trace a ray in chunks of kinks: a first round of a few kinks, and
further rounds for the agents that stopped short of the maximizer (most of a
long trace lay past it). An agent whose active set does not change on the ray
does no solve. When the coupling residual at the new point is at rounding level the
point is the exact dual optimum, and the agents' affine laws give the exact
primal solution.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.sparse as sp

from agents.qp.errors import AgentError
from agents.qp.piece import DualPiece, DualTrace, PrimalReport
from coordinator.dual_model import DualModel, LineSearch, flat_rows, newton_direction
from coordinator.infeasibility import DivergenceWatch, farkas_certificate
from coordinator.interior_start import InteriorStart, interior_point_start
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport

#: How far from 1 the last step may be and still count as the (undamped) Newton step.
_NEWTON_STEP_TOL = 1e-6
# Part of a proximal step below which an agent's move counts as rounding (unbounded rays).
_RAY_NOISE = 1e-6
#: A step that a kink stops within this part of its ray leaves the damping's scale as it
#: was: the point sat on the kink, whatever the damping. Divided there, the scale of a
#: stiff instance (one Hessian entry times 1e6) fell after every such step and grew after
#: every full one, and the two alternated for 500 rounds, 87 of 240,000 gained in each
#: pair; kept, 60 rounds.
_DOORSTEP = 1e-6


@dataclass(frozen=True)
class ParametricSettings:
    """Settings of the parametric coordinator.

    Attributes
    ----------
    max_iterations : int
        Maximum coordination rounds (piece and ray requests).
    gradient_tol : float
        Coupling residual, relative to ``max|n|`` plus the size of the summed terms,
        accepted as zero (rounding level).
    hessian_reg, max_hessian_reg : float
        Floor and ceiling of the relative damping of the dual Hessian; in between
        it equals the scaled coupling residual.
    t_max : float
        End of every ray (the full Newton step is ``t = 1``).
    max_trial_ratio : float
        A ray moves lambda by at most this times ``1 + max|lambda| + last step``
        (a trust region; it matters where the damped Hessian is nearly singular).
    radius_growth : float
        With a positive value, a trust radius: the next ray reaches at most this
        times the last step (after a step that used the whole ray; the last step
        itself otherwise). 0 (the default) keeps only ``max_trial_ratio``: with the
        exact line search a short ray only costs rounds (measured on the
        Barcelona-size closed loop).
    max_trace_changes : int
        Kinks an agent may cross on one ray before it stops there (0: the agent's own
        limit). Doubled (up to ``max_trace_growth`` times) after a step that this limit
        cut short, halved back otherwise.
    max_trace_growth : int
        See ``max_trace_changes``.
    extend_rays : bool
        Trace each ray lazily: the agents first cross at most ``first_trace_changes``
        kinks; while the summed dual's maximizer lies beyond the traced part, the
        agents that stopped short continue the same ray in another round (as many
        kinks again as they traced), within the ray's limit of kinks (see
        ``max_trace_changes``). The steps are those of traces made in one go; the
        agents trace fewer kinks past the maximizer, and a ray can take several
        rounds (``info["extension_rounds"]``).
    first_trace_changes : int
        Kinks of a ray's first chunk (see ``extend_rays``). Measured on the
        Barcelona-size 24 h closed loop in process (warm step CPU time, rounds): one
        go 1.28-1.34 s, 12.4 rounds; chunks of 8 0.79-0.80 s, 23.0 rounds; of 16
        0.90-0.96 s, 15.4 rounds. Over Zenoh (Barcelona-size 10 h, cold) every
        extra round costs a round trip: 16 was the fastest of the three there.
    certificate_every : int
        While the residual stalls, ask the agents for an infeasibility
        certificate (support values) every this many rounds, first and then only
        after ``max|lambda|`` has grown by ``certificate_growth``.
    certificate_growth : float
        See ``certificate_every``.
    max_prox_rounds : int
        Proximal re-centring rounds when some agent's Hessian is singular.
    prox_tol : float
        Centre movement (scaled) below which proximal rounds stop.
    divergence_bound : float
        ``max|lambda|`` beyond which the agents are asked for an infeasibility
        certificate (support values) whether or not the residual stalls; the bound
        then grows a thousandfold.
    max_resyncs : int
        Fresh pieces requested when the exact final residual (from the agents'
        primal solutions) is not at rounding level, before giving up.
    flat_damping : float
        Relative damping of the coupling rows without any curvature in the Newton
        system (see :func:`coordinator.dual_model.newton_direction`); 0: the
        damping of the other rows.
    damping_shrink, max_damping_shrink : float
        The damping of the Newton system (``hessian_reg`` to ``max_hessian_reg``,
        and ``flat_damping``) is divided by a scale that grows by ``damping_shrink``
        (up to ``max_damping_shrink``) after every step whose exact line search ended
        at the end of its ray, and shrinks by it after any other that a kink did not
        stop at its very start (Levenberg and Marquardt's rule). Along the directions
        without curvature (coupled variables all at bounds) the dual is linear up to
        their next kink, and a damped step crawls there: on EPANET Net6 (24 h) three
        such rows kept the residual at 2.4e3 for 500 full steps, each moving them by
        0.07, and a combination of curved rows did the same at 5e2.
    gap_tol : float
        Largest duality gap ``sum_j |lambda_j r_j|`` of the agents' solutions (``r``
        the coupling residual), relative to the size of the Lagrangian's terms
        (``sum_i |J_i(x_i)|`` plus ``sum_j |lambda_j|`` times row ``j``'s scale), with
        which a solve of positive definite agents ends optimal. Above it the Newton
        steps go on with ``gradient_tol`` a thousandth as large (at most
        ``max_resyncs`` times): the stopping test judges every row against the largest
        row's scale, and a row in units 1e5 times smaller stayed 2e-6 loose of its own,
        the objective 1.6e-6 off (the gap 1.3e-7 of the terms; the Barcelona-size 24 h
        QP ends at 2.6e-12 from zeros, 1.2e-14 after the interior-point start).
    linear_ray_slope : float
        Once the damping of the rows without curvature is at its floor
        (``max_damping_shrink``), a ray that crossed no kink up to the full Newton
        step and has the summed slope there still at least this part of its initial
        slope (the dual linear along it) is lengthened, its end doubled in one more
        round each time, up to the reach of ``max_trial_ratio``; 0 never lengthens.
        Coupling rows in units 1e-3 to 1e3 apart made such rays gain their initial
        slope for hundreds of rounds: lengthened, 3 of 8 such instances that had no
        optimum in 300 rounds took 50-87, and of 1,600 solves of scaled hunt instances
        5 ended without an optimum in 500 rounds instead of 7; 150 random instances of
        every family took 1,881 rounds either way, the Barcelona-size 24 h loop the
        same rounds.
        Lengthened before the damping's floor, an instance of Hessians times 1e-6
        took more than 500 rounds instead of 38. The factor a lengthened ray reached
        divides the flat rows' damping of the next directions (until a step ends short
        of its ray): without it every step doubled its way out again from ``t = 1``,
        four rounds a step, and a row-scaled zero-Hessian instance took 450 rounds
        instead of 157.
    undamped_after_kinks : int
        After a full Newton step (``t = 1``) that crossed at most this many kinks,
        the next direction's curved rows get only ``hessian_reg``, not the damping
        that follows the residual (the flat rows keep theirs); -1: never. On 150
        random instances of every family 1,510 rounds instead of 1,667 (3; 1,559
        with 0), one round fewer in each of ``paracoord bench random``'s sizes, the
        same rounds on the Barcelona-size closed loops.
    cold_start : {"none", "interior_point"}
        ``"interior_point"``: without a warm start, first run the distributed
        interior-point method of :mod:`coordinator.interior_start` and start the exact
        Newton steps from the multipliers it reaches (from zeros when it does not
        converge). ``"none"`` (the default): start them at zeros. Path following
        crosses no kinks, so it pays where the exact steps cross many: on the cold
        Barcelona-size 24 h MPC QP (nearly linear costs, 735 variables per agent) 26
        rounds instead of 116 at about the same time in process; on random QPs of 200
        variables per agent (few kinks) 16 rounds instead of 11 at 3 times the time.
    interior_max_rounds : int
        Rounds of the interior-point start at most.
    interior_tol : float
        Its relative tolerance (coupling and local residuals, complementarity gap). With
        the local correctors of :mod:`agents.qp.interior_point`, on six cold water QPs
        1e-8, 1e-7, 1e-6, 1e-5, 1e-4 and 1e-3 took 103, 95, 90, 85, 89 and 107 rounds in
        all (the exact engine's included), and 120 random QPs of every definite and
        singular kind 2,133 at 1e-7 against 1,875 at 1e-5.
    interior_centring : float
        Its centring parameter (each step aims at this times the mean complementarity).
    stall_restart : int
        After this many Newton steps without the coupling residual falling below 0.99
        of its best, restart once from the multipliers the interior-point method
        reaches from the current ones (0: never). Path following crosses no kinks:
        from zeros two hunt instances with one Hessian entry times 1e6 (optimal
        multipliers 1e4 to 1e5) crawled for 500 rounds and are optimal in 79 and 217
        with it (49 and 64 after 20 steps, 129 and 261 after 100); of 600 more such
        instances it changed two (177 rounds to 85; a failed resync after 269 rounds
        to one after 148). When it came (commit 1ddc2e1) no other solve measured
        changed: 150 random instances of every family, 4,800 scaled hunt solves, 600
        infeasible ones, the Barcelona-size closed loops.
    """

    max_iterations: int = 500
    gradient_tol: float = 1e-10
    hessian_reg: float = 1e-9
    max_hessian_reg: float = 1e-2
    t_max: float = 1.0
    max_trial_ratio: float = 10.0
    radius_growth: float = 0.0
    max_trace_changes: int = 100
    max_trace_growth: int = 16
    extend_rays: bool = True
    first_trace_changes: int = 16
    certificate_every: int = 8
    certificate_growth: float = 2.0
    max_prox_rounds: int = 100
    prox_tol: float = 1e-8
    divergence_bound: float = 1e12
    max_resyncs: int = 3
    gap_tol: float = 1e-9
    flat_damping: float = 0.0
    damping_shrink: float = 4.0
    max_damping_shrink: float = 1e4
    linear_ray_slope: float = 0.99
    undamped_after_kinks: int = 3
    cold_start: str = "none"
    interior_max_rounds: int = 60
    interior_tol: float = 1e-5
    interior_centring: float = 0.1
    stall_restart: int = 50

    def __post_init__(self) -> None:
        if self.max_trace_changes < 0 or self.max_trace_growth < 1:
            raise ValueError("max_trace_changes must be >= 0 and max_trace_growth >= 1, got "
                             f"{self.max_trace_changes} and {self.max_trace_growth}")
        if self.cold_start not in ("none", "interior_point"):
            raise ValueError(f"cold_start must be 'none' or 'interior_point', got "
                             f"{self.cold_start!r}")
        if self.first_trace_changes < 1:
            raise ValueError(f"first_trace_changes must be >= 1 (a chunk of no kinks traces "
                             f"nothing), got {self.first_trace_changes}")
        if self.stall_restart < 0:
            raise ValueError(f"stall_restart must be >= 0 (0: never), got {self.stall_restart}")


@dataclass
class _Counters:
    rounds: int = 0
    effective: float = 0.0
    agent_solves: int = 0
    agent_answers: int = 0
    served: int = 0
    active_set_changes: int = 0
    useful_changes: int = 0
    coordinator_time_s: float = 0.0
    agent_wall_s: float = 0.0
    newton_steps: int = 0
    extension_rounds: int = 0
    breakpoints: int = 0
    termination: str = ""
    dual_value: float = float("nan")
    trace: list[dict[str, Any]] = field(default_factory=list)


def _equal_steps(rounds: list[dict[str, PrimalReport]]) -> bool:
    """Three proximal rounds whose solutions step along the same nonzero direction, the
    second step ``r`` times the first with ``r`` times its cost decrease (the candidate of
    a descent ray; ``r`` is 1, or 2 once the agents place their centres ahead of a
    solution that slides, :meth:`agents.qp.local_agent.LocalAgent.recenter`)."""
    if len(rounds) < 3:
        return False
    names = list(rounds[0])
    xs = [np.concatenate([r[n].x for n in names]) for r in rounds]
    costs = [sum(r[n].objective for n in names) for r in rounds]
    d1, d2 = xs[1] - xs[0], xs[2] - xs[1]
    step1 = float(np.max(np.abs(d1), initial=0.0))
    step = float(np.max(np.abs(d2), initial=0.0))
    scale = 1.0 + float(np.max(np.abs(xs[2]), initial=0.0))
    if not (step > 1e-6 * scale and step1 > 0.0):
        return False
    ratio = step / step1
    drop1, drop2 = costs[1] - costs[0], costs[2] - costs[1]
    cost_scale = 1.0 + abs(costs[2])
    return (float(np.max(np.abs(d2 - ratio * d1))) <= 1e-6 * step
            and drop2 < -1e-9 * cost_scale and abs(drop2 - ratio * drop1) <= 1e-6 * abs(drop2))


class _InfeasibleError(Exception):
    """The dual is unbounded: the coupled problem is infeasible."""


class _IterationLimitError(Exception):
    """The round limit was reached, or the search cannot progress (the message says which)."""


ProgressCallback = Callable[[dict[str, Any]], None]


class ParametricCoordinator:
    """Coordinator of one problem over one transport.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents.
    n : (k,) ndarray
        Coupling right-hand side.
    settings : ParametricSettings, optional
        Coordinator settings.
    progress : callable, optional
        Called with a dict after every round (``iteration``, ``residual``,
        ``dual``, ``effective``).
    """

    def __init__(self, transport: AgentTransport, n: np.ndarray,
                 settings: ParametricSettings | None = None,
                 progress: ProgressCallback | None = None) -> None:
        self.transport = transport
        self.settings = settings or ParametricSettings()
        self.names = transport.names
        self.model = DualModel(transport.rows, n)
        self.n = self.model.n
        self.progress = progress
        # The stopping tests are relative to the coupling's own magnitude (no ``1 +``):
        # coupling rows in units of 1e-3 then take the same steps as in units of 1, where
        # a floor of 1 left their coupling 1e-7 loose and the proximal centres of singular
        # agents moving by that much every round (2 of 300 scaled hunt instances).
        self._n_scale = float(np.max(np.abs(self.n), initial=0.0))
        self._tol_factor = 1.0
        self._commit: float | None = None
        self._trace_limit = self.settings.max_trace_changes or None
        self._radius: float | None = None
        self._last_step = 0.0
        self._shrink = 1.0
        self._flat_reach = 1.0
        self._last_kinks: int | None = None
        self._farkas_direction: np.ndarray | None = None
        self._certified_size: float | None = None
        self._divergence = DivergenceWatch(self.settings.divergence_bound)
        # The multipliers of the last Newton step: what a solve cut short has reached.
        self._reached: np.ndarray | None = None
        self._interior: InteriorStart | None = None
        self._restarted = False

    # -- rounds ------------------------------------------------------------------------------

    def _call(self, method: str, args: dict[str, tuple], counters: _Counters) -> dict[str, Any]:
        """One round to the agents: the round limit checked, the round and its wall time
        counted (also when an agent fails)."""
        if counters.rounds >= self.settings.max_iterations:
            raise _IterationLimitError
        t0 = time.perf_counter()
        try:
            return self.transport.call(method, args)
        finally:
            counters.agent_wall_s += time.perf_counter() - t0
            counters.rounds += 1

    def _round(self, method: str, args: dict[str, tuple], counters: _Counters) -> dict[str, Any]:
        replies = self._call(method, args, counters)
        self._tally(method, replies, counters)
        return replies

    def _tally(self, method: str, replies: dict[str, Any], counters: _Counters) -> None:
        """Count the answers of a round (those served from the last piece, the active-set
        changes and, for pieces, the solves)."""
        changed = sum(1 for r in replies.values() if r.changes > 0)
        counters.agent_answers += len(replies)
        counters.served += len(replies) - changed
        counters.active_set_changes += sum(r.changes for r in replies.values())
        if method == "piece":
            self._count_solves(changed, counters)

    def _count_solves(self, solved: int, counters: _Counters) -> None:
        """An agent solves in a round when its piece at the accepted point is a new one."""
        counters.effective += solved / len(self.names)
        counters.agent_solves += solved

    def _pieces(self, lam: np.ndarray, counters: _Counters) -> None:
        rows = self.model.rows
        replies: dict[str, DualPiece] = self._round(
            "piece", {name: (lam[rows[name]], self._commit) for name in self.names}, counters)
        self._commit = None
        for piece in replies.values():
            self.model.set_piece(piece)

    def _interior_round(self, method: str, args: dict[str, tuple],
                        counters: _Counters) -> dict[str, Any]:
        replies = self._call(method, args, counters)
        # Every agent solves a barrier KKT system: a round is one effective iteration.
        counters.agent_answers += len(replies)
        self._count_solves(len(replies), counters)
        return replies

    def _interior_start(self, lam: np.ndarray, counters: _Counters) -> InteriorStart:
        s = self.settings
        start = interior_point_start(
            lambda method, args: self._interior_round(method, args, counters),
            self.model.rows, self.n, lam, s.interior_max_rounds, s.interior_tol,
            s.interior_centring, s.divergence_bound)
        counters.coordinator_time_s += start.coordinator_time_s
        return start

    def _from_interior_point(self, lam: np.ndarray, counters: _Counters) -> np.ndarray:
        """Run the interior-point method from ``lam`` and return the multipliers it reached
        (``lam`` when it did not converge), with every agent's piece there; the Newton
        steps' state starts afresh."""
        self._interior = self._interior_start(lam, counters)
        pieces = self._interior.pieces
        if pieces is not None:
            # Answered with the last blocks: the piece round, ahead (no round of its own).
            self._commit = None
            self._tally("piece", pieces, counters)
            for piece in pieces.values():
                self.model.set_piece(piece)
        else:
            self._pieces(self._interior.lam, counters)
        if self._interior.converged:
            # Its multipliers are optimal to its tolerance: the first Newton direction is
            # undamped on the curved rows, as after a full step across no kink (damped, it
            # stopped at 3e-11 of the coupling terms on the Barcelona-size 10 h QP instead
            # of at rounding level).
            self._last_kinks = 0
            self._last_step = float(np.max(np.abs(self._interior.lam - lam), initial=0.0))
            self._shrink = self._flat_reach = 1.0
            self._radius = None
        return self._interior.lam

    # -- Newton loop -------------------------------------------------------------------------

    def _newton(self, lam: np.ndarray, counters: _Counters) -> np.ndarray:
        s = self.settings
        model = self.model
        rows = model.rows
        best, stalled = np.inf, 0
        last_full_newton = False
        while True:
            t0 = time.perf_counter()
            grad = model.gradient()
            residual = float(np.max(np.abs(grad), initial=0.0))
            scale = self._n_scale + model.term_scale()
            value = model.dual_value(lam)
            counters.trace.append({"iteration": counters.rounds, "dual": value,
                                   "residual": residual})
            if self.progress is not None:
                self.progress({"iteration": counters.rounds, "dual": value,
                               "residual": residual, "effective": counters.effective})
            if residual <= s.gradient_tol * self._tol_factor * scale:
                counters.coordinator_time_s += time.perf_counter() - t0
                # The claim of the method: the last step is the undamped Newton step.
                counters.termination = ("exact_newton_step" if last_full_newton
                                        else "coupling_residual")
                return lam
            if residual < 0.99 * best:
                best, stalled = residual, 0
            else:
                stalled += 1
            if stalled and stalled % s.certificate_every == 0 and self._may_diverge(lam):
                counters.coordinator_time_s += time.perf_counter() - t0
                self._certify_infeasible(lam, grad, counters)
                t0 = time.perf_counter()
            if s.stall_restart and stalled >= s.stall_restart and not self._restarted:
                # A crawl: the exact steps have stopped gaining, path following crosses
                # no kinks (see ``ParametricSettings.stall_restart``).
                self._restarted = True
                counters.coordinator_time_s += time.perf_counter() - t0
                lam = self._from_interior_point(lam, counters)
                best, stalled = np.inf, 0
                last_full_newton = False
                continue
            neg_hess = model.negative_hessian()
            # The damping keeps the floor of 1 that the stopping test dropped: without it
            # the Barcelona-size 24 h loop took 5.40 effective iterations per warm step
            # instead of 5.30 (the same rounds).
            reg = min(s.max_hessian_reg, max(s.hessian_reg, residual / (1.0 + scale)))
            # After a full Newton step across at most a few kinks the pieces' quadratic
            # model held along nearly all of it: the damping of the curved rows, which
            # follows the residual, would only cost a last polishing step.
            undamped = self._last_kinks is not None \
                and self._last_kinks <= s.undamped_after_kinks
            flat = (s.flat_damping or reg) / (self._shrink * self._flat_reach)
            d = newton_direction(neg_hess, grad,
                                 s.hessian_reg if undamped else max(s.hessian_reg,
                                                                    reg / self._shrink),
                                 flat, model.diagonal_positions)
            if undamped and float(np.max(np.abs(d), initial=0.0)) > 1000 * self._last_step:
                # Near the optimum Newton's steps shrink; a longer one says the curvature
                # is nearly singular (Hessians 1e-6 times the rows: it shot 1e8 times too
                # far, and the damped steps after it alternated across one kink).
                undamped = False
                d = newton_direction(neg_hess, grad, max(s.hessian_reg, reg / self._shrink),
                                     flat, model.diagonal_positions)
            diag = neg_hess.diagonal() if sp.issparse(neg_hess) else np.diag(neg_hess)
            counters.trace[-1]["flat_rows"] = int(np.count_nonzero(flat_rows(diag)))
            if not float(grad @ d) > 0.0:
                top = float(np.max(diag, initial=0.0))
                d = grad / (top if top > 0.0 else 1.0)
            d_norm = float(np.max(np.abs(d), initial=0.0))
            reach = s.max_trial_ratio * (1.0 + float(np.max(np.abs(lam), initial=0.0))
                                         + self._last_step)
            if self._radius is not None and s.radius_growth > 0:
                reach = min(reach, self._radius)
            t_reach = reach / d_norm if d_norm > 0 else s.t_max
            t_end = min(s.t_max, t_reach)
            counters.newton_steps += 1
            counters.coordinator_time_s += time.perf_counter() - t0
            budget = self._trace_limit
            lazy = s.extend_rays and budget is not None and s.first_trace_changes < budget
            limit = s.first_trace_changes if lazy else budget
            slopes = {name: float(d[rows[name]] @ model.grad[name]) for name in self.names}
            total = sum(slopes.values()) - float(d @ self.n)
            traces: dict[str, DualTrace] = self._round(
                "trace", {name: (d[rows[name]], t_end, self._commit, limit,
                                 total - slopes[name]) for name in self.names}, counters)
            t0 = time.perf_counter()
            search = model.line_search(d, traces)
            while (end := self._ray_end(d, t_end, t_reach, traces, search, lazy,
                                        budget)) is not None:
                counters.coordinator_time_s += time.perf_counter() - t0
                longer = self._extend(d, end, traces, search.t_limit, budget, counters)
                t0 = time.perf_counter()
                if longer is None:
                    break
                traces, t_end = longer, end
                search = model.line_search(d, traces)
            counters.breakpoints += search.breakpoints
            if s.max_trace_changes:
                # An agent that stopped at its kink limit cut the ray short; when that cut
                # decided the step, the next rays may go further.
                cut = search.t_limit < t_end and search.t >= search.t_limit * (1 - 1e-9)
                self._trace_limit = min(s.max_trace_growth * s.max_trace_changes,
                                        2 * self._trace_limit) \
                    if cut else max(s.max_trace_changes, self._trace_limit // 2)
            counters.trace[-1].update(t=search.t, t_end=t_end, t_limit=search.t_limit,
                                      kinks=search.breakpoints, slope0=search.slope0,
                                      gain=search.gain)
            t = search.t
            if s.damping_shrink > 1.0:
                at_ray_end = t_end >= s.t_max * (1 - 1e-12) and t >= t_end * (1 - 1e-12)
                if at_ray_end:
                    self._shrink = min(s.max_damping_shrink, self._shrink * s.damping_shrink)
                    if t > s.t_max:
                        # A ray lengthened to t: the flat rows' steps were t times short.
                        self._flat_reach *= t / s.t_max
                elif t >= _DOORSTEP * t_end:
                    self._shrink = max(1.0, self._shrink / s.damping_shrink)
                    self._flat_reach = 1.0
            self._count_solves(model.advance(d, t, traces), counters)
            counters.useful_changes += model.useful_changes
            self._commit = t
            # Near the optimum the slope along the ray is at rounding level, so the exact
            # line search puts t within rounding of 1 rather than at 1: a step that crossed
            # no kink of any agent's piece is the Newton step of the exact quadratic.
            at_full_step = abs(t - 1.0) <= _NEWTON_STEP_TOL
            last_full_newton = search.breakpoints == 0 and at_full_step
            # At a full step every trace reaches t = 1: its kinks are those the step crossed.
            # Kept into the next proximal round, whose first step starts where this one
            # ended, near the re-centred optimum (1,510 rounds on the 150 instances of the
            # settings' note; 1,552 when every proximal round starts damped).
            self._last_kinks = search.breakpoints if at_full_step else None
            lam = lam + t * d
            self._reached = lam
            self._last_step = t * d_norm
            full = t >= search.t_limit * (1 - 1e-12)
            self._radius = (s.radius_growth if full else 1.0) * max(self._last_step, 1e-300) \
                if t > 0 else 0.5 * t_end * d_norm
            counters.coordinator_time_s += time.perf_counter() - t0
            if self._divergence.due(lam):
                # The agents' support values decide, and the solve goes on if they do not
                # prove infeasibility (coordinator.infeasibility.DivergenceWatch).
                self._certify_infeasible(lam, d, counters)

    def _ray_end(self, d: np.ndarray, t_end: float, t_reach: float,
                 traces: dict[str, DualTrace], search: LineSearch, lazy: bool,
                 budget: int | None) -> float | None:
        """Where the traces of the ray go on in one more round, or ``None``: to ``t_end``
        while the summed dual's maximizer lies beyond the lazily traced part; to twice
        ``t_end`` (within the ray's reach ``t_reach``) when the dual is linear up to the
        ray's end once the flat rows' damping is at its floor (``linear_ray_slope``)."""
        s = self.settings
        if lazy and not search.bounded and search.t_limit < t_end:
            return t_end
        if (s.linear_ray_slope > 0 and budget is not None and not search.bounded
                and self._shrink >= s.max_damping_shrink and search.slope0 > 0.0
                and search.breakpoints == 0 and search.t_limit >= t_end * (1 - 1e-12)
                and float(self.model.slope_bound(d, traces, np.array([t_end]))[0])
                >= s.linear_ray_slope * search.slope0):
            longer_end = min(2.0 * t_end, t_reach)
            return longer_end if longer_end > t_end else None
        return None

    def _extend(self, d: np.ndarray, t_end: float, traces: dict[str, DualTrace],
                t_limit: float, budget: int, counters: _Counters
                ) -> dict[str, DualTrace] | None:
        """One more round on the same ray: the agents that stopped short of the summed dual's
        maximizer continue their traces, each within ``budget`` kinks on this ray.

        ``None`` when an agent that ends the traced part (at ``t_limit``) has used its
        budget: the ray ends there, as it would have with traces of ``budget`` kinks in
        one go. The slope of an agent beyond the end of its trace is at most its slope
        there (concavity); with that bound for every agent the summed slope falls to
        zero by ``t_bound``, so the maximizer lies before it: only the traces that end
        earlier are continued, each told the bound of the others' slopes, with as
        many kinks again as it has traced (at least the first chunk).
        """
        t0 = time.perf_counter()
        s = self.settings
        rows = self.model.rows
        kinks = {name: traces[name].kinks() for name in self.names}
        if any(kinks[name] >= budget for name in self.names
               if traces[name].t_reached <= t_limit):
            counters.coordinator_time_s += time.perf_counter() - t0
            return None
        t_bound = self.model.maximizer_bound(d, traces, t_end)
        short = [name for name in self.names
                 if traces[name].t_reached < t_bound and kinks[name] < budget]
        # The others' slopes from where each short trace ends: all agents' bounds summed
        # there at once, less the agent's own slope.
        starts = np.array([traces[name].t_reached for name in short])
        summed = self.model.slope_bound(d, traces, starts)
        args = {}
        for name, start, total in zip(short, starts, summed, strict=True):
            rest = float(total) - traces[name].slope(d[rows[name]], float(start))
            chunk = min(max(kinks[name], s.first_trace_changes), budget - kinks[name])
            args[name] = (d[rows[name]], t_bound, None, chunk, rest, True)
        counters.coordinator_time_s += time.perf_counter() - t0
        if not args:
            return None
        counters.extension_rounds += 1
        more: dict[str, DualTrace] = self._round("trace", args, counters)
        return {name: traces[name].extended(more[name]) if name in more else traces[name]
                for name in self.names}

    def _may_diverge(self, lam: np.ndarray) -> bool:
        """Whether a certificate request is due: the first one, or lambda grew since the last."""
        size = 1.0 + float(np.max(np.abs(lam), initial=0.0))
        last = self._certified_size
        if last is not None and size < self.settings.certificate_growth * last:
            return False
        self._certified_size = size
        return True

    def _certify_infeasible(self, lam: np.ndarray, grad: np.ndarray, counters: _Counters) -> None:
        """Raise if the agents' support values prove the coupling infeasible.

        The stalled dual ascent points along a Farkas direction
        (:mod:`coordinator.infeasibility`): the gradient and the multipliers
        themselves are tried.
        """
        certificate, rounds = farkas_certificate(self.transport, self.n, (grad, lam))
        counters.rounds += rounds
        counters.effective += float(rounds)
        counters.agent_solves += rounds * len(self.names)
        if certificate is not None:
            self._farkas_direction = certificate.direction
            raise _InfeasibleError(certificate.message())

    def _primal(self, lam: np.ndarray) -> dict[str, PrimalReport]:
        rows = self.model.rows
        reports = self.transport.call(
            "primal", {name: (lam[rows[name]], self._commit) for name in self.names})
        self._commit = None
        return reports

    def _coupling_rows(self, reports: dict[str, PrimalReport]) -> tuple[np.ndarray, np.ndarray]:
        """Per coupling row, the residual ``sum_i M_i x_i - n`` of the agents' solutions and
        the summed ``|M_i x_i|`` of its terms."""
        coupling = -self.n.copy()
        terms = np.zeros(self.model.k)
        for name, rep in reports.items():
            coupling[self.model.rows[name]] += rep.coupling
            terms[self.model.rows[name]] += np.abs(rep.coupling)
        return coupling, terms

    def _relative_gap(self, lam: np.ndarray, reports: dict[str, PrimalReport]) -> float:
        """``sum_j |lambda_j r_j|`` of the agents' solutions over the size of the
        Lagrangian's terms (see ``ParametricSettings.gap_tol``); invariant to the units of
        the coupling rows, unlike the coupling residual."""
        coupling, terms = self._coupling_rows(reports)
        size = sum(abs(rep.objective) for rep in reports.values()) \
            + float(np.abs(lam) @ (np.abs(self.n) + terms))
        gap = float(np.abs(lam) @ np.abs(coupling))
        return gap / size if size > 0.0 else gap

    def _exact_residual(self, reports: dict[str, PrimalReport]) -> tuple[float, float]:
        """Coupling residual of the agents' solutions and the magnitude of the coupling
        (``max|n|`` plus the largest summed ``|M_i x_i|`` of a row)."""
        coupling, terms = self._coupling_rows(reports)
        return float(np.max(np.abs(coupling), initial=0.0)), \
            self._n_scale + float(np.max(terms, initial=0.0))

    # -- public entry ------------------------------------------------------------------------

    def solve(self, lam0: np.ndarray | None = None) -> SolveResult:
        """Run the coordination to the exact optimum (or a clear failure status).

        Parameters
        ----------
        lam0 : (k,) ndarray, optional
            Warm start of the coupling multipliers (default zeros).

        Returns
        -------
        SolveResult
        """
        start = time.perf_counter()
        counters = _Counters()
        self._reached = None
        lam = np.zeros(self.model.k) if lam0 is None else np.asarray(lam0, dtype=float).copy()
        reports: dict[str, PrimalReport] = {}
        prox_rounds = resyncs = tightenings = 0
        self._tol_factor = 1.0
        ray: list[dict[str, PrimalReport]] = []
        self._interior = None
        self._restarted = False
        try:
            if lam0 is None and self.settings.cold_start == "interior_point":
                lam = self._from_interior_point(lam, counters)
            else:
                self._pieces(lam, counters)
            while True:
                lam = self._newton(lam, counters)
                counters.dual_value = self.model.dual_value(lam)
                regularized = any(self.model.regularized.values())
                reports = self._primal(lam)
                exact, scale = self._exact_residual(reports)
                if exact > 10 * self.settings.gradient_tol * scale:
                    # The pieces drifted from the agents' exact solutions: fresh pieces.
                    resyncs += 1
                    if resyncs > self.settings.max_resyncs:
                        return self._finish(
                            "max_iterations", lam, reports, counters, start,
                            f"the coupling residual {exact:.3e} of the agents' solutions is "
                            "not at rounding level after fresh pieces")
                    self._pieces(lam, counters)
                    continue
                settled = not regularized
                if regularized:
                    moves = self.transport.call("recenter", {name: () for name in self.names})
                    x_scale = 1.0 + max(float(np.max(np.abs(r.x), initial=0.0))
                                        for r in reports.values())
                    prox_rounds += 1
                    settled = max(moves.values()) <= self.settings.prox_tol * x_scale
                if settled:
                    gap = self._relative_gap(lam, reports)
                    if gap <= self.settings.gap_tol:
                        break
                    tightenings += 1
                    if tightenings > self.settings.max_resyncs:
                        return self._finish(
                            "max_iterations", lam, reports, counters, start,
                            f"the duality gap of the agents' solutions ({gap:.1e} of the "
                            "Lagrangian's terms) is not at rounding level with the coupling "
                            f"residual at {self._tol_factor:.0e} of the tolerance")
                    self._tol_factor *= 1e-3
                    if regularized:
                        self.model.clear()
                    self._pieces(lam, counters)
                    continue
                ray.append(reports)
                if self._is_unbounded_ray(ray[-3:]):
                    result = self._finish(
                        "unbounded", lam, reports, counters, start,
                        "the cost has no lower bound: the agents' solutions step along a ray "
                        "d that every agent certifies as a recession direction of its "
                        "constraints with H d = 0, that keeps the coupling (sum M d = 0), and "
                        "along which the cost falls")
                    result.info["proximal_rounds"] = prox_rounds
                    return result
                if prox_rounds >= self.settings.max_prox_rounds:
                    return self._finish("max_iterations", lam, reports, counters, start,
                                        f"proximal rounds did not settle after {prox_rounds}")
                self.model.clear()
                self._pieces(lam, counters)
        except AgentError as err:
            status = "infeasible" if err.kind == "infeasible" else "error"
            result = self._finish(status, lam, {}, counters, start, str(err))
            result.info["failed_agent"] = err.agent
            result.info["error_kind"] = err.kind
            return result
        except _InfeasibleError as err:
            return self._finish("infeasible", lam, {}, counters, start, str(err))
        except _IterationLimitError as err:
            # The round limit falls inside a Newton loop: its last iterate, not its start.
            reached = lam if self._reached is None else self._reached
            result = self._finish(
                "max_iterations", reached, {}, counters, start,
                str(err) or f"no exact optimum within {self.settings.max_iterations} rounds")
            result.info["proximal_rounds"] = prox_rounds
            return result
        result = self._finish("optimal", lam, reports, counters, start, "")
        result.info["proximal_rounds"] = prox_rounds
        result.info["resyncs"] = resyncs
        result.info["tightenings"] = tightenings
        return result

    def _is_unbounded_ray(self, rounds: list[dict[str, PrimalReport]]) -> bool:
        """Whether the last proximal steps certify a primal ray of unbounded descent.

        Candidate: equal steps with equal cost drops (:func:`_equal_steps`).
        Certificate: every agent whose part ``d_i`` is more than a millionth of the step
        confirms it is a recession direction of its constraints with ``H_i d_i = 0``
        (method ``ray``), and
        ``sum M_i d_i = 0`` from the reported coupling images. From the current
        feasible point every ``x + t d`` is then feasible and the cost, linear
        along ``d``, falls without bound.
        """
        if not _equal_steps(rounds):
            return False
        prev, last = rounds[-2], rounds[-1]
        d = {n: last[n].x - prev[n].x for n in self.names}
        coupling = np.zeros_like(self.n, dtype=float)
        size = 0.0
        for n in self.names:
            dm = last[n].coupling - prev[n].coupling
            coupling[self.model.rows[n]] += dm
            size = max(size, float(np.max(np.abs(dm), initial=0.0)))
        step = max(float(np.max(np.abs(v), initial=0.0)) for v in d.values())
        if float(np.max(np.abs(coupling), initial=0.0)) > 1e-8 * (step + size):
            return False
        # An agent whose part is below a millionth of the step only follows the others at
        # the rounding of their solves (1e-8 of it with a centre ahead of a sliding
        # solution): its part of the ray is zero.
        moving = {n: (v,) for n, v in d.items()
                  if float(np.max(np.abs(v), initial=0.0)) > _RAY_NOISE * step}
        violations = self.transport.call("ray", moving)
        return all(v <= 1e-9 for v in violations.values())

    def _finish(self, status: str, lam: np.ndarray, reports: dict[str, PrimalReport],
                counters: _Counters, start: float, message: str) -> SolveResult:
        info: dict[str, Any] = {
            "agent_solves": counters.agent_solves,
            "agent_answers": counters.agent_answers,
            "served_from_region": counters.served,
            "active_set_changes": counters.active_set_changes,
            "useful_changes": counters.useful_changes,
            "coordinator_time_s": counters.coordinator_time_s,
            "agent_wall_s": counters.agent_wall_s,
            "newton_steps": counters.newton_steps,
            "extension_rounds": counters.extension_rounds,
            "breakpoints": counters.breakpoints,
            "termination": counters.termination,
            "farkas_direction": self._farkas_direction,
            "trace": counters.trace,
            "interior_rounds": self._interior.rounds if self._interior else 0,
            "interior_converged": bool(self._interior and self._interior.converged),
            "interior_message": self._interior.message if self._interior else "",
            "stall_restart": self._restarted,
        }
        result = SolveResult(method="parametric", status=status, lam=lam,
                             iterations=counters.rounds,
                             effective_iterations=counters.effective, message=message,
                             info=info)
        if reports:
            residual, scale = self._exact_residual(reports)
            objective = sum(rep.objective for rep in reports.values())
            result.x = [reports[name].x for name in self.names]
            result.objective = float(objective)
            result.coupling_residual = residual
            info["certificate"] = {
                "coupling_residual": result.coupling_residual,
                # relative to 1 + max|n| + the largest summed |M_i x_i| of a row
                "coupling_residual_scaled": residual / (1.0 + scale),
                "duality_gap": float(objective - counters.dual_value),
                "kkt_residual": max(max(rep.kkt_residual for rep in reports.values()),
                                    result.coupling_residual),
            }
        result.solve_time_s = time.perf_counter() - start
        return result


def solve_parametric(transport: AgentTransport, n: np.ndarray,
                     settings: ParametricSettings | None = None,
                     lam0: np.ndarray | None = None,
                     progress: ProgressCallback | None = None) -> SolveResult:
    """Solve a coupled problem by parametric coordination over ``transport``.

    Parameters
    ----------
    transport : AgentTransport
        Channel to the agents (in-process, process pool or bus).
    n : (k,) ndarray
        Coupling right-hand side.
    settings : ParametricSettings, optional
        Coordinator settings.
    lam0 : ndarray, optional
        Warm start.
    progress : callable, optional
        Per-round progress callback.

    Returns
    -------
    SolveResult
    """
    return ParametricCoordinator(transport, n, settings, progress).solve(lam0)
