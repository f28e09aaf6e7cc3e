"""A local-solver agent: one subproblem, its optimal active set and its answers.

The agent is pure numerics (no I/O): transports call its methods.

* :meth:`LocalAgent.piece` - the exact quadratic piece of the local dual at
  ``lam``: value, gradient ``M x(lam)`` and Hessian ``Q = -M P M'``;
* :meth:`LocalAgent.trace` - the local dual along the coordinator's ray
  ``lam + t d``: an exact one-dimensional piecewise quadratic with the rank-one
  changes of the Hessian at its kinks (the homotopy line search);
* ``commit=t`` on any request - the coordinator chose ``lam + t d`` on the last
  ray: the agent puts its active set there (no solve);
* :meth:`LocalAgent.interior` - one iteration of the distributed interior-point
  cold start (:mod:`agents.qp.interior_point`): a step along the coordinator's
  direction and the agent's block of the next reduced Newton system;
* :meth:`LocalAgent.update_vectors` - new ``f``, ``b``, ``beq``, ``lb``, ``ub``
  (an MPC step): the factorizations and the active set are kept and the next
  answer starts from them (served from the region when still optimal).

The local QP is solved by following its optimal active set
(:class:`~agents.qp.path_solver.PathSolver`): a request is a homotopy from the
last answer, and an interior-point proposal is used only when there is no
active set yet, a homotopy fails, or a new MPC step's shifted active set is not
optimal as it stands (``AgentSettings.shifted_start_kinks``).

Positive semidefinite Hessians
------------------------------
The dual method needs a unique local minimizer for every lambda. When ``H`` is
singular the agent adds a proximal term ``eps/2 |x - x_c|^2`` with
``eps = prox_eps`` times the median nonzero ``|diag H|`` (:func:`_proximal_scale`)
and centre ``x_c`` (initially 0). Every piece is then exact for the regularized
problem. The coordinator removes the regularization by proximal-point
iterations: after each exact solve it calls :meth:`LocalAgent.recenter` (centre
:= solution, or further along a move that repeats) and solves again, warm
started, until the centre stops moving; a fixed point is an exact minimizer of the
original problem.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from agents.qp.errors import AgentError
from agents.qp.homotopy import PathSegment
from agents.qp.interior_point import InteriorPointIterate, SchurBlock
from agents.qp.local_qp import LocalQP
from agents.qp.path_solver import PathSolver
from agents.qp.piece import DualPiece, DualPoint, DualTrace, PrimalReport
from agents.qp.support import coupling_support
from protocol.linalg import is_positive_definite
from protocol.problem import Subproblem, as_csr


@dataclass(frozen=True)
class AgentSettings:
    """Local solver settings (one typed table of defaults).

    Attributes
    ----------
    prox_eps : float
        Relative proximal weight added to singular Hessians.
    pd_tol : float
        Relative smallest Cholesky pivot below which ``H`` counts as singular.
    verify_tol : float
        Relative feasibility and multiplier-sign tolerance of an optimal active set.
    ipm_tol : float
        Tolerance of the interior-point proposal (it only proposes an active set).
    max_borders : int
        Active-set changes absorbed as borders before the KKT matrix is refactorized.
    max_trace_changes : int
        Active-set changes one ray may cross before the agent stops it there
        (the coordinator then searches the shorter ray).
    shifted_start_kinks : int or None
        Kinks the homotopy from a shifted plan's active set (``update_vectors`` with
        ``shift``) may take before the agent drops it for an interior-point proposal;
        ``None``: no limit, ``0``: the shifted set only if it is optimal as it stands.
    """

    prox_eps: float = 1e-2
    pd_tol: float = 1e-10
    verify_tol: float = 1e-9
    ipm_tol: float = 1e-8
    max_borders: int = 24
    max_trace_changes: int = 400
    shifted_start_kinks: int | None = 0


#: Relative difference below which two proximal moves count as the same move.
_SLIDE_TOL = 1e-6
#: Relative distance from the last move's line below which a shorter move counts as a
#: step of a geometric series (the proximal rounds' linear convergence).
_GEOMETRIC_TOL = 1e-2
#: Largest ratio of such a series that the centre extrapolates (9 moves ahead): nearer 1 a
#: turning move is a slide (an unbounded one among them), not a converging series.
_MAX_GEOMETRIC_RATIO = 0.9
#: Largest number of moves the proximal centre is placed ahead of a sliding solution.
_MAX_STRIDE = 1024


def _move_ratio(move: np.ndarray, last: np.ndarray | None, step: float) -> tuple[float, float]:
    """``r`` with ``move`` close to ``r last``, and how close: ``max|move - r last|`` over
    ``max|move|`` (``(0, inf)`` without a last move)."""
    if last is None or step == 0.0:
        return 0.0, np.inf
    norm = float(last @ last)
    ratio = float(move @ last) / norm if norm > 0.0 else 0.0
    return ratio, float(np.max(np.abs(move - ratio * last))) / step


def _diagonal_scale(H: sp.spmatrix) -> float:
    """``max |diag H|`` (1 for an empty or zero diagonal).

    Relative to ``H`` itself, not floored at 1: the water MPC's costs are of order
    1e-3 (EPANET ky12), and an absolute floor declared such Hessians singular and
    gave them a proximal weight of 0.01, above most of their entries.
    """
    top = float(np.max(np.abs(H.diagonal()), initial=0.0)) if H.shape[0] else 0.0
    return top if top > 0.0 else 1.0


#: Smallest proximal scale relative to the largest diagonal entry (``H + eps I`` then has a
#: condition number of at most 1e8 with the default ``prox_eps``).
_MIN_PROXIMAL_SCALE = 1e-6


def _proximal_scale(H: sp.spmatrix) -> float:
    """The median of the nonzero ``|diag H|``, at least :data:`_MIN_PROXIMAL_SCALE` of the
    largest (1 for a zero diagonal): the scale of the proximal weight.

    Not the largest entry: one variable with a curvature of 1e6 beside entries of 1 made
    the weight 1e4, the flat directions' moves of ``|slope| / eps`` a round tiny, and 216
    of 300 such instances ran out of proximal rounds (5 of 300 with the median; on 600
    PSD and zero-Hessian instances at most 15 rounds instead of 22).
    """
    diagonal = np.abs(H.diagonal()) if H.shape[0] else np.zeros(0)
    nonzero = diagonal[diagonal > 0.0]
    if nonzero.size == 0:
        return 1.0
    return max(float(np.median(nonzero)), _MIN_PROXIMAL_SCALE * float(np.max(nonzero)))


def _is_positive_definite(H: sp.spmatrix, pd_tol: float) -> bool:
    return is_positive_definite(H, pd_tol * _diagonal_scale(H))


@dataclass
class _PendingRay:
    lam: np.ndarray
    d: np.ndarray
    segments: list[PathSegment]
    t_reached: float


class LocalAgent:
    """Solver agent of one subproblem.

    Parameters
    ----------
    subproblem : Subproblem
        The local QP and its coupling block.
    settings : AgentSettings, optional
        Solver settings.
    """

    def __init__(self, subproblem: Subproblem, settings: AgentSettings | None = None) -> None:
        self.settings = settings or AgentSettings()
        self.subproblem = subproblem
        self.name = subproblem.name
        self.rows = subproblem.touched_rows()
        n = subproblem.n_vars
        self._n = n
        H = as_csr(subproblem.H)
        self._H = H
        self._f = np.asarray(subproblem.f, dtype=float)
        self._M = as_csr(subproblem.M)[self.rows]
        self.regularized = not _is_positive_definite(H, self.settings.pd_tol)
        self._eps = self.settings.prox_eps * _proximal_scale(H) if self.regularized else 0.0
        self._Hreg = sp.csr_matrix(H + self._eps * sp.identity(n, format="csr"))
        self._qp = LocalQP(self._Hreg, self._M, subproblem.Aeq, subproblem.beq, subproblem.A,
                           subproblem.b, subproblem.lb, subproblem.ub)
        self._centre = np.zeros(n)
        # The last proximal move (solution minus its centre) and how far the centre was
        # then placed ahead of the solution along it, in moves (see recenter).
        self._last_move: np.ndarray | None = None
        self._stride = 1
        self._set_linear_cost()
        self._solver = self._new_solver(self._qp)
        self._lam: np.ndarray | None = None
        self._pending: _PendingRay | None = None
        self._aug: tuple[float, LocalQP, PathSolver] | None = None
        self._last_x: np.ndarray | None = None
        # The interior-point cold start's iterate and the multipliers of its last block.
        self._interior: tuple[InteriorPointIterate, np.ndarray] | None = None
        self.solves = 0

    def _new_solver(self, qp: LocalQP) -> PathSolver:
        s = self.settings
        return PathSolver(qp, self.name, verify_tol=s.verify_tol, ipm_tol=s.ipm_tol,
                          max_borders=s.max_borders)

    # -- cost ------------------------------------------------------------------------------

    def _set_linear_cost(self) -> None:
        # J + eps/2 |x - c|^2 = 1/2 x'(H + eps I)x + (f - eps c)'x + eps/2 |c|^2.
        self._f_eff = self._f - self._eps * self._centre
        self._prox_constant = 0.5 * self._eps * float(self._centre @ self._centre)

    def _g(self, lam: np.ndarray) -> np.ndarray:
        return self._f_eff + self._qp.MTm @ lam if lam.size else self._f_eff.copy()

    def _check_lam(self, lam: np.ndarray, what: str = "lambda") -> np.ndarray:
        lam = np.asarray(lam, dtype=float)
        if lam.shape != (self.rows.size,):
            raise AgentError(self.name, "protocol",
                             f"{what} has shape {lam.shape}, expected ({self.rows.size},)")
        if not np.all(np.isfinite(lam)):
            raise AgentError(self.name, "protocol", f"{what} has non-finite entries")
        return lam

    # -- moves -----------------------------------------------------------------------------

    def _commit(self, t: float | None) -> None:
        """Put the active set at ``lam + t d`` of the last ray (the coordinator's choice)."""
        pending, self._pending = self._pending, None
        if t is None or pending is None:
            return
        t = float(t)
        if not 0.0 <= t <= pending.t_reached:
            raise AgentError(self.name, "protocol", f"commit at t={t} outside the last ray "
                             f"[0, {pending.t_reached}]")
        segs = pending.segments
        j = len(segs) - 1
        while j > 0 and segs[j].t0 > t:
            j -= 1
        lam = pending.lam + t * pending.d
        self._solver.rewind(segs[j], self._g(lam))
        self._lam = lam

    def _move(self, lam: np.ndarray) -> int:
        changes = self._solver.move(self._g(lam))
        self._lam = lam.copy()
        if changes:
            self.solves += 1
        return changes

    def _value_gradient(self) -> tuple[float, np.ndarray]:
        st, g = self._solver.state, self._solver.g
        assert st is not None and g is not None
        x = st.x
        value = float(0.5 * x @ (self._Hreg @ x) + g @ x) + self._prox_constant
        return value, self._M @ x

    # -- agent methods -----------------------------------------------------------------------

    def piece(self, lam: np.ndarray, commit: float | None = None) -> DualPiece:
        """The exact dual piece at ``lam``.

        Parameters
        ----------
        lam : (t,) ndarray
            Multipliers of the coupling rows this agent touches.
        commit : float, optional
            Point chosen by the coordinator on the last ray (see :meth:`trace`).

        Returns
        -------
        DualPiece
        """
        lam = self._check_lam(lam)
        self._commit(commit)
        changes = self._move(lam)
        value, gradient = self._value_gradient()
        return DualPiece(agent=self.name, rows=self.rows, lam=lam.copy(), value=value,
                         gradient=gradient, Q=self._solver.dual_hessian(), changes=changes,
                         regularized=self.regularized)

    def trace(self, d: np.ndarray, t_end: float, commit: float | None = None,
              max_changes: int | None = None, slope_rest: float | None = None,
              extend: bool = False) -> DualTrace:
        """The local dual along ``lam + t d`` from the current point, ``t`` in ``[0, t_end]``.

        Parameters
        ----------
        d : (t,) ndarray
            Direction in the agent's coupling coordinates.
        t_end : float
            End of the ray.
        commit : float, optional
            Point chosen on the previous ray, applied first.
        max_changes : int, optional
            Stop after this many active-set changes (default from the settings).
        slope_rest : float, optional
            The other agents' summed slope at ``t = 0`` minus ``d'n``: the agent
            stops where its own slope plus this falls below zero (the summed dual,
            concave, decreases from there on).
        extend : bool
            Continue the last ray, same ``d``, from where it stopped up to ``t_end``
            (no ``commit``): the returned trace starts at that point, and a later
            ``commit`` may choose any point of the whole ray.

        Returns
        -------
        DualTrace
        """
        d = self._check_lam(d, "direction")
        if not (np.isfinite(t_end) and t_end >= 0):
            raise AgentError(self.name, "protocol", f"invalid ray end {t_end}")
        limit = self.settings.max_trace_changes if max_changes is None else int(max_changes)
        rest = None if slope_rest is None else float(slope_rest)
        if extend:
            return self._extend(d, float(t_end), commit, limit, rest)
        self._commit(commit)
        if self._lam is None:
            raise AgentError(self.name, "protocol", "a trace needs a piece first")
        segments, t_reached = self._solver.ray(self._qp.MTm @ d, float(t_end), limit, rest)
        self._pending = _PendingRay(self._lam.copy(), d.copy(), segments, t_reached)
        if len(segments) > 1:
            self.solves += 1
        self._lam = self._lam + t_reached * d
        return self._dual_trace(segments, t_reached)

    def _extend(self, d: np.ndarray, t_end: float, commit: float | None, limit: int,
                slope_rest: float | None) -> DualTrace:
        """Continue the pending ray from its end (see :meth:`trace`)."""
        pending = self._pending
        if pending is None or commit is not None or not np.array_equal(pending.d, d):
            raise AgentError(self.name, "protocol", "an extension continues the last ray: "
                             "same direction, no commit in between")
        start = pending.t_reached
        if t_end < start:
            raise AgentError(self.name, "protocol",
                             f"extension to t={t_end} before the ray's end {start}")
        segments, reached = self._solver.ray(self._qp.MTm @ d, t_end - start, limit,
                                             slope_rest)
        for seg in segments:
            seg.t0 += start
            seg.t1 += start
        # The extension's first segment continues the ray's last one (same active set).
        pending.segments[-1].t1 = segments[0].t1
        pending.segments.extend(segments[1:])
        pending.t_reached = start + reached
        if len(segments) > 1:
            self.solves += 1
        self._lam = self._lam + reached * d
        return self._dual_trace(segments, pending.t_reached)

    def _dual_trace(self, segments: list[PathSegment], t_reached: float) -> DualTrace:
        m = len(segments)
        updates = [(j, s, v) for j, seg in enumerate(segments) for s, v in seg.updates]
        t = self.rows.size
        # np.array of the lists, not np.vstack: the same arrays without the Python layers of
        # vstack, a tenth of an answer of a small agent.
        V = np.ascontiguousarray(np.array([v for _j, _s, v in updates], dtype=float)
                                 .reshape(-1, t).T) if updates else np.zeros((t, 0))
        return DualTrace(
            agent=self.name, rows=self.rows,
            t=np.array([seg.t0 for seg in segments]),
            coupling=np.array([seg.coupling0 for seg in segments], dtype=float).reshape(m, t),
            rate=np.array([seg.coupling_rate for seg in segments], dtype=float).reshape(m, t),
            value=np.array([seg.value0 + self._prox_constant for seg in segments]),
            V=V, sign=np.array([s for _j, s, _v in updates]),
            segment=np.array([j for j, _s, _v in updates], dtype=np.int64),
            t_reached=float(t_reached),
        )

    def point(self, lam: np.ndarray) -> DualPoint:
        """Solve at ``lam`` and return the local dual value and gradient only."""
        lam = self._check_lam(lam)
        self._pending = None
        self._move(lam)
        value, gradient = self._value_gradient()
        assert self._solver.state is not None
        x = self._solver.state.x.copy()
        self._last_x = x
        return DualPoint(agent=self.name, rows=self.rows, value=value, gradient=gradient, x=x)

    def primal(self, lam: np.ndarray, commit: float | None = None) -> PrimalReport:
        """Local primal solution at ``lam`` with its KKT residual for the original problem."""
        lam = self._check_lam(lam)
        self._commit(commit)
        if not self._move(lam):
            # A move that changed the set solved its point afresh; without a change the
            # point may be the last ray's end, carried along the ray with its rounding.
            self._solver.resolve()
        st = self._solver.state
        assert st is not None
        x, mu = st.x.copy(), st.mu
        qp = self._qp
        self._last_x = x
        stationarity = self._H @ x + self._f + self._M.T @ lam + qp.transpose_times(mu)
        Cx = qp.rows_times(x)
        bl, bu = self._solver.bl, self._solver.bu
        with np.errstate(invalid="ignore"):
            infeasibility = np.maximum(np.where(np.isfinite(bu), Cx - bu, 0.0),
                                       np.where(np.isfinite(bl), bl - Cx, 0.0))
        residual = max(float(np.max(np.abs(stationarity), initial=0.0)),
                       float(np.max(np.maximum(infeasibility, 0.0), initial=0.0)))
        return PrimalReport(agent=self.name, x=x, objective=self.subproblem.objective(x),
                            coupling=self._M @ x, kkt_residual=residual)

    def interior(self, lam: np.ndarray, direction: np.ndarray | None = None,
                 mu: float = 0.0, piece_at: np.ndarray | None = None) -> SchurBlock:
        """One iteration of the distributed interior-point cold start.

        Parameters
        ----------
        lam : (t,) ndarray
            Without ``direction``: the multipliers to start at (a new iterate). With
            it: the coordinator's multipliers (checked, not used: the step is counted
            from the last block's).
        direction : (t,) ndarray, optional
            Change of the multipliers from those of the last block; the agent steps
            along its Newton direction for it and for ``mu``.
        mu : float
            Centring target of the step.
        piece_at : (t,) ndarray, optional
            Multipliers at which to answer the exact dual piece as well (``piece`` of
            the block): the coordinator names them when it expects this block to end
            the start, and its first piece round after it is then answered ahead.

        Returns
        -------
        SchurBlock
            The block of the reduced Newton system at the new iterate.

        Raises
        ------
        AgentError
            ``protocol`` for a step without a start or with a wrong shape, ``solver``
            when the KKT system cannot be factorized or the iterate is not finite.
        """
        lam = self._check_lam(lam)
        if piece_at is not None:
            piece_at = self._check_lam(piece_at, "piece_at")
        primal = dual = 1.0
        if direction is not None:
            direction = self._check_lam(direction, "direction")
            mu = float(mu)
            if self._interior is None or not np.isfinite(mu) or mu < 0.0:
                raise AgentError(self.name, "protocol", "interior-point step without a "
                                 "start, or with a centring target that is not >= 0")
        try:
            if direction is None:
                it = InteriorPointIterate(self._qp, self._solver.bl, self._solver.bu,
                                          self._g(lam))
                view = lam.copy()
            else:
                assert self._interior is not None
                it, last = self._interior
                primal, dual = it.step(direction, mu)
                view = last + dual * direction
            parts = it.block(self._g(view))
        except RuntimeError as err:  # SuperLU: the KKT matrix is singular
            self._interior = None
            raise AgentError(self.name, "solver", f"interior-point start: {err}") from err
        if not (np.all(np.isfinite(parts.hessian))
                and np.isfinite(parts.gap + parts.residual + parts.cost)):
            self._interior = None
            raise AgentError(self.name, "solver", "interior-point start: the iterate is not "
                             "finite")
        self._interior = (it, view)
        piece = None if piece_at is None else self.piece(piece_at)
        return SchurBlock(agent=self.name, rows=self.rows, lam=view, pairs=it.pairs,
                          primal_step=primal, dual_step=dual, piece=piece, **parts._asdict())

    def augmented(self, target: np.ndarray, rho: float) -> DualPoint:
        """Solve ``min J(x) + rho/2 |M x - target|^2`` over the local set (for ADMM).

        Returns a :class:`DualPoint` whose ``value`` is the local cost ``J(x)``
        and whose ``gradient`` is ``M x``.
        """
        target = self._check_lam(target, "target")
        rho = float(rho)
        if self._aug is None or self._aug[0] != rho:
            qp = self._qp.with_hessian(self._Hreg + rho * (self._M.T @ self._M))
            solver = self._new_solver(qp)
            solver.set_bounds(self._solver.bl, self._solver.bu)
            if self._solver.state is not None:
                solver.suggest(self._solver.state.kkt.active, self._solver.state.kkt.upper)
            self._aug = (rho, qp, solver)
        _rho, qp, solver = self._aug
        if solver.move(self._f_eff - rho * (self._M.T @ target)):
            self.solves += 1
        assert solver.state is not None
        x = solver.state.x.copy()
        self._last_x = x
        return DualPoint(agent=self.name, rows=self.rows, value=self.subproblem.objective(x),
                         gradient=self._M @ x, x=x)

    def recenter(self) -> float:
        """Move the proximal centre to the last primal solution, or ahead of it along a
        move that repeats (a solution sliding down a face of constant slope).

        Returns
        -------
        float
            ``max |x - old centre|``; 0 when the agent is not regularized.
        """
        if not self.regularized or self._last_x is None:
            return 0.0
        move = self._last_x - self._centre
        step = float(np.max(np.abs(move), initial=0.0))
        ratio, off = _move_ratio(move, self._last_move, step)
        # Where the centre settles, on the solution, is what makes the answer exact, not
        # the path: a move along the last one goes ahead of the solution.
        # - The same move again (ratio 1): the solution slides along a face where the cost
        #   falls at a constant slope, one move of |slope|/eps a round. The centre goes
        #   ahead by a doubling number of moves (at most _MAX_STRIDE): the slide takes a
        #   logarithmic number of rounds.
        # - A move shrunk by a constant ratio r < 1: the proximal rounds converge
        #   linearly (r near 1 where the curvature along the move is small next to eps),
        #   their direction turning a little as the other agents move. The centre goes to
        #   the limit of that geometric series, r / (1 - r) moves ahead.
        # Any other move puts the centre on the solution.
        ahead = 0.0
        if ratio >= 1.0 - _SLIDE_TOL and off <= _SLIDE_TOL:
            self._stride = min(2 * self._stride, _MAX_STRIDE)
            ahead = self._stride - 1.0
        else:
            self._stride = 1
            if 0.0 < ratio <= _MAX_GEOMETRIC_RATIO and off <= _GEOMETRIC_TOL:
                ahead = ratio / (1.0 - ratio)
        self._last_move = move
        self._centre = self._last_x + ahead * move
        self._set_linear_cost()
        self._pending = None
        return step

    def support(self, y: np.ndarray) -> float:
        """``min y' M_i x`` over the local feasible set, for infeasibility certificates.

        Parameters
        ----------
        y : (t,) ndarray
            Direction in the agent's coupling coordinates.

        Returns
        -------
        float
            ``-inf`` when the local problem is unbounded along ``-M_i' y``.
        """
        return coupling_support(self.subproblem, self.rows, self._check_lam(y, "direction"))

    def ray(self, d: np.ndarray) -> float:
        """How far ``d`` is from a direction of unbounded descent room of the local problem.

        Returns the largest violation, relative to ``max |d|``, of ``H d = 0``,
        ``Aeq d = 0``, ``A d <= 0`` and the bounds' recession cone (``d_j <= 0``
        where ``ub_j`` is finite, ``d_j >= 0`` where ``lb_j`` is): 0 when every
        point ``x + t d``, ``t >= 0``, of a feasible ``x`` stays feasible with
        the same curvature.
        """
        sub = self.subproblem
        d = np.asarray(d, dtype=float)
        if d.shape != (sub.n_vars,):
            raise AgentError(self.name, "protocol", f"ray has shape {d.shape}, expected "
                             f"({sub.n_vars},)")
        size = float(np.max(np.abs(d), initial=0.0))
        if size == 0.0 or not np.all(np.isfinite(d)):
            return float("inf")
        worst = float(np.max(np.abs(as_csr(sub.H) @ d), initial=0.0))
        if sub.n_eq:
            worst = max(worst, float(np.max(np.abs(as_csr(sub.Aeq) @ d), initial=0.0)))
        if sub.n_ineq:
            worst = max(worst, float(np.max(as_csr(sub.A) @ d, initial=0.0)))
        worst = max(worst, float(np.max(np.where(np.isfinite(sub.ub), d, 0.0), initial=0.0)),
                    float(np.max(np.where(np.isfinite(sub.lb), -d, 0.0), initial=0.0)))
        return worst / size

    def update_vectors(self, f: np.ndarray | None = None, b: np.ndarray | None = None,
                       beq: np.ndarray | None = None, lb: np.ndarray | None = None,
                       ub: np.ndarray | None = None, shift: np.ndarray | None = None) -> None:
        """New vectors of the subproblem (``None`` keeps one), in place.

        The matrices, the factorizations and the active set are kept: the next
        answer starts from the last optimal active set. The pattern of infinite
        bounds and of fixed variables (``lb = ub``) must stay the same.

        ``shift`` (optional, for receding-horizon problems) gives for every stacked
        row (bounds, then equalities, then inequalities) the row of the previous
        problem that plays its part now (e.g. the same constraint one stage later),
        or ``-1`` for a row without one: the previous active set moved by it is
        tried first (a variable without a predecessor keeping its bound activity,
        as it keeps its value in the shifted plan), then the same without that, and
        the last one (unmoved) if both fail. A shifted set whose homotopy would take
        more than ``settings.shifted_start_kinks`` kinks gives way to an
        interior-point proposal (by default any shifted set that is not optimal as it
        stands: on the Barcelona-size 24 h network every agent's shifted set needed 15
        to 166 changes, and a proposal plus its few changes cost a quarter of that).

        Raises
        ------
        AgentError
            If a vector has the wrong shape, or the bound pattern changes.
        """
        import dataclasses

        sub = self.subproblem
        sizes = {"f": sub.n_vars, "b": sub.n_ineq, "beq": sub.n_eq, "lb": sub.n_vars,
                 "ub": sub.n_vars}
        given = {"f": f, "b": b, "beq": beq, "lb": lb, "ub": ub}
        changes = {}
        for field_name, value in given.items():
            if value is None:
                continue
            vec = np.asarray(value, dtype=float)
            if vec.shape != (sizes[field_name],):
                raise AgentError(self.name, "protocol", f"update: {field_name} has shape "
                                 f"{vec.shape}, expected ({sizes[field_name]},)")
            changes[field_name] = vec
        new = dataclasses.replace(sub, **changes)
        n = new.n_vars
        bl = np.concatenate([new.lb, new.beq, np.full(new.n_ineq, -np.inf)])
        bu = np.concatenate([new.ub, new.beq, new.b])
        old_bl, old_bu = self._solver.bl, self._solver.bu
        same = (np.array_equal(np.isfinite(bl), np.isfinite(old_bl))
                and np.array_equal(np.isfinite(bu), np.isfinite(old_bu))
                and np.array_equal(np.isfinite(new.lb) & (new.lb == new.ub), self._qp.is_eq[:n]))
        if not same:
            raise AgentError(self.name, "protocol", "update changes which bounds are finite or "
                             "which variables are fixed; assign the subproblem again")
        self.subproblem = new
        self._f = new.f
        # A new problem: its first proximal move says nothing of a slide in the old one.
        self._last_move, self._stride = None, 1
        self._set_linear_cost()
        self._solver.set_bounds(bl, bu)
        if shift is not None:
            self._suggest_shifted(np.asarray(shift, dtype=np.int64))
        self._pending = None
        self._aug = None
        self._interior = None

    def _suggest_shifted(self, shift: np.ndarray) -> None:
        qp = self._qp
        if shift.shape != (qp.n_rows,) or shift.min(initial=0) < -1 or \
                shift.max(initial=0) >= qp.n_rows:
            raise AgentError(self.name, "protocol", f"update: shift must map each of the "
                             f"{qp.n_rows} stacked rows to one of them or to -1")
        st = self._solver.state
        if st is None:
            return
        was = np.zeros(qp.n_rows, dtype=bool)
        was[st.kkt.active] = True
        side = np.zeros(qp.n_rows, dtype=bool)
        side[st.kkt.active] = st.kkt.upper
        known = shift >= 0
        rows = np.arange(qp.n_rows)
        guesses = []
        # First a variable without a predecessor (in the new last stage) keeps its bound
        # activity, as it keeps its value in the shifted plan; if that set is dependent,
        # or its homotopy fails, every row without a predecessor starts inactive. (Its
        # general rows are not repeated: with them the set was dependent for 12 of 16
        # Barcelona-size 24 h agent updates, and slower to follow when it was not.)
        for src, keep in ((np.where(known, shift, rows), known | (rows < qp.n)),
                          (np.where(known, shift, 0), known)):
            now = (was[src] & keep) | qp.is_eq
            active = np.flatnonzero(now)
            guesses.append((active, (side[src] & keep)[active] | qp.is_eq[active]))
        self._solver.suggest(*guesses[0], guesses[1], budget=self.settings.shifted_start_kinks)

    @property
    def proximal_weight(self) -> float:
        """Weight ``eps`` of the proximal term (0 when ``H`` is positive definite)."""
        return self._eps

    @property
    def stats(self) -> dict[str, float | int]:
        """Counts and CPU seconds of the local solver (requests, answers served without a
        change, changes, interior-point proposals, per-phase times)."""
        out = self._solver.stats.as_dict()
        out["factorizations"] = self._factorizations()
        return out

    def _factorizations(self) -> int:
        st = self._solver.state
        return 0 if st is None else int(st.kkt.refactorizations)
