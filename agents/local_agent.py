"""A local-solver agent: one subproblem, its daqp workspace and its warm-start state.

The agent is pure numerics (no I/O): transports call its methods. It solves
the local QP for a given lambda with daqp, warm-started from the previous
active set (daqp keeps its working set across ``update`` calls), and builds
the exact dual piece of the optimal active set (:mod:`agents.parametric`).

Positive semidefinite Hessians
------------------------------
The dual method needs a unique local minimizer for every lambda. When ``H`` is
singular the agent adds a proximal term ``eps/2 |x - x_c|^2`` with
``eps = prox_eps * max(1, max|diag H|)`` and centre ``x_c`` (initially 0). Every
piece is then exact for the regularized problem. The coordinator removes the
regularization by proximal-point iterations: after each exact solve it calls
:meth:`LocalAgent.recenter` (centre := solution) and solves again, warm
started, until the centre stops moving. A fixed point of this map is an exact
minimizer of the original problem (for QPs the iteration converges, and for
LPs it terminates finitely); with the small default ``eps`` the first pass is
usually already exact (exact Tikhonov regularization of polyhedral problems).
"""

from __future__ import annotations

from dataclasses import dataclass

import daqp
import numpy as np
import scipy.linalg as sla

from agents.errors import AgentError
from agents.parametric import AffineLaw, build_piece
from agents.piece import DualPiece, DualPoint, PrimalReport
from protocol.problem import Subproblem, as_dense

_DAQP_INF = 1e30
_EQ_SENSE = 5


@dataclass(frozen=True)
class AgentSettings:
    """Local solver settings (one typed table of defaults).

    Attributes
    ----------
    active_tol : float
        Relative multiplier magnitude above which a constraint counts as active.
    rank_tol : float
        Relative tolerance for dropping linearly dependent active rows.
    prox_eps : float
        Relative proximal weight added to singular Hessians.
    pd_tol : float
        Relative smallest Cholesky pivot below which ``H`` counts as singular.
    primal_tol, dual_tol : float
        daqp feasibility tolerances (only used to identify the active set).
    iter_limit : int
        daqp iteration limit.
    """

    active_tol: float = 1e-11
    rank_tol: float = 1e-9
    prox_eps: float = 1e-2
    pd_tol: float = 1e-8
    primal_tol: float = 1e-10
    dual_tol: float = 1e-12
    iter_limit: int = 100000


def _is_positive_definite(H: np.ndarray, pd_tol: float) -> bool:
    scale = max(1.0, float(np.max(np.abs(np.diag(H))))) if H.size else 1.0
    try:
        L = np.linalg.cholesky(H)
    except np.linalg.LinAlgError:
        return False
    return bool(np.min(np.diag(L)) ** 2 > pd_tol * scale)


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
        self._H = as_dense(subproblem.H)
        self._f = np.asarray(subproblem.f, dtype=float)
        self._M = as_dense(subproblem.M)[self.rows]
        Aeq = as_dense(subproblem.Aeq)
        A = as_dense(subproblem.A)
        self._C = np.vstack([np.eye(n), Aeq, A])
        self._bl = np.concatenate([subproblem.lb, subproblem.beq, np.full(A.shape[0], -np.inf)])
        self._bu = np.concatenate([subproblem.ub, subproblem.beq, subproblem.b])
        self._is_eq = np.zeros(self._C.shape[0], dtype=bool)
        self._is_eq[n : n + Aeq.shape[0]] = True
        self.regularized = not _is_positive_definite(self._H, self.settings.pd_tol)
        diag_scale = max(1.0, float(np.max(np.abs(np.diag(self._H))))) if n else 1.0
        self._eps = self.settings.prox_eps * diag_scale if self.regularized else 0.0
        self._Hreg = self._H + self._eps * np.eye(n)
        self._L = np.linalg.cholesky(self._Hreg)
        self._Cw = sla.solve_triangular(self._L, self._M.T, lower=True)
        self._centre = np.zeros(n)
        self._set_linear_cost()
        self._model = daqp.Model()
        sense = np.where(self._is_eq, _EQ_SENSE, 0).astype(np.int32)
        self._sense = sense
        bu = np.clip(self._bu, -_DAQP_INF, _DAQP_INF)
        bl = np.clip(self._bl, -_DAQP_INF, _DAQP_INF)
        flag = self._model.setup(self._Hreg, self._f_eff, np.vstack([Aeq, A]), bu, bl, sense)
        flag = flag[0] if isinstance(flag, tuple) else flag
        if flag < 0:
            raise AgentError(self.name, "solver", f"daqp setup failed (exit flag {flag})")
        s = self.settings
        self._model.settings = {
            "primal_tol": s.primal_tol,
            "dual_tol": s.dual_tol,
            "iter_limit": s.iter_limit,
            "eps_prox": 0.0,
        }
        self._last_law: AffineLaw | None = None
        self._last_piece: DualPiece | None = None
        self._last_x: np.ndarray | None = None
        self.solves = 0

    def _set_linear_cost(self) -> None:
        # J + eps/2 |x - c|^2 = 1/2 x'(H + eps I)x + (f - eps c)'x + eps/2 |c|^2.
        self._f_eff = self._f - self._eps * self._centre
        self._prox_constant = 0.5 * self._eps * float(self._centre @ self._centre)
        self._Fw = sla.solve_triangular(self._L, self._f_eff, lower=True)

    def _solve(self, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lam = np.asarray(lam, dtype=float)
        if lam.shape != (self.rows.size,):
            raise AgentError(
                self.name, "protocol", f"lambda has shape {lam.shape}, expected ({self.rows.size},)"
            )
        self._model.update(f=self._f_eff + self._M.T @ lam)
        x, _fval, flag, info = self._model.solve()
        self.solves += 1
        if flag < 0:
            # A warm start far from the new optimum can stall daqp; a cold start decides.
            self._model.update(sense=self._sense)
            x, _fval, flag, info = self._model.solve()
        if flag == -1:
            raise AgentError(self.name, "infeasible", "local constraints are infeasible")
        if flag < 0:
            raise AgentError(self.name, "solver", f"daqp failed with exit flag {flag}")
        return np.asarray(x, dtype=float), np.asarray(info["lam"], dtype=float)

    def piece(self, lam: np.ndarray) -> DualPiece:
        """Solve at ``lam`` and return the exact dual piece of the optimal active set.

        Parameters
        ----------
        lam : (t,) ndarray
            Multipliers of the coupling rows this agent touches.

        Returns
        -------
        DualPiece
        """
        lam = np.asarray(lam, dtype=float)
        x, mu = self._solve(lam)
        data = build_piece(
            self._L,
            self._Hreg,
            self._f_eff,
            self._C,
            self._bl,
            self._bu,
            self._is_eq,
            self._M,
            self._Cw,
            self._Fw,
            x,
            mu,
            self.settings.active_tol,
            self.settings.rank_tol,
        )
        self._last_law = data.law
        piece = DualPiece(
            agent=self.name,
            rows=self.rows,
            Q=data.Q,
            q=data.q,
            c=data.c + self._prox_constant,
            region_H=data.region_H,
            region_k=data.region_k,
            lam=lam.copy(),
            active_set=data.law.active,
            regularized=self.regularized,
        )
        self._last_piece = piece
        return piece

    def point(self, lam: np.ndarray) -> DualPoint:
        """Solve at ``lam`` and return the local dual value and gradient only."""
        lam = np.asarray(lam, dtype=float)
        x, _mu = self._solve(lam)
        Mx = self._M @ x
        value = float(0.5 * x @ (self._Hreg @ x) + self._f_eff @ x + lam @ Mx) + self._prox_constant
        self._last_x = x
        return DualPoint(agent=self.name, rows=self.rows, value=value, gradient=Mx, x=x)

    def augmented(self, target: np.ndarray, rho: float) -> DualPoint:
        """Solve ``min J(x) + rho/2 |M x - target|^2`` over the local set (for ADMM).

        Returns a :class:`DualPoint` whose ``value`` is the local cost ``J(x)``
        and whose ``gradient`` is ``M x``.
        """
        target = np.asarray(target, dtype=float)
        model = self._augmented_model(float(rho))
        model.update(f=self._f_eff - rho * (self._M.T @ target))
        x, _fval, flag, _info = model.solve()
        self.solves += 1
        if flag == -1:
            raise AgentError(self.name, "infeasible", "local constraints are infeasible")
        if flag < 0:
            raise AgentError(self.name, "solver", f"daqp failed with exit flag {flag}")
        x = np.asarray(x, dtype=float)
        self._last_x = x
        return DualPoint(
            agent=self.name,
            rows=self.rows,
            value=self.subproblem.objective(x),
            gradient=self._M @ x,
            x=x,
        )

    def _augmented_model(self, rho: float) -> daqp.Model:
        cached = getattr(self, "_aug", None)
        if cached is not None and cached[0] == rho:
            return cached[1]
        n = self._H.shape[0]
        model = daqp.Model()
        sense = np.where(self._is_eq[n:], _EQ_SENSE, 0).astype(np.int32)
        sense = np.concatenate([np.zeros(n, dtype=np.int32), sense])
        model.setup(
            self._Hreg + rho * (self._M.T @ self._M),
            self._f_eff,
            self._C[n:],
            np.clip(self._bu, -_DAQP_INF, _DAQP_INF),
            np.clip(self._bl, -_DAQP_INF, _DAQP_INF),
            sense,
        )
        model.settings = {"primal_tol": self.settings.primal_tol, "eps_prox": 0.0}
        self._aug = (rho, model)
        return model

    def primal(self, lam: np.ndarray) -> PrimalReport:
        """Local primal solution at ``lam`` with its KKT residual for the original problem.

        Uses the affine law of the last piece when ``lam`` is in its region
        (no solve), otherwise solves again.
        """
        lam = np.asarray(lam, dtype=float)
        piece = self._last_piece
        if piece is None or not piece.contains(lam, 1e-9):
            self.piece(lam)
        assert self._last_law is not None
        law = self._last_law
        x = law.x(lam)
        mu = law.multipliers(lam, self._C.shape[0])
        self._last_x = x
        stationarity = self._H @ x + self._f + self._M.T @ lam + self._C.T @ mu
        # Multiplier signs hold by construction inside the region, so stationarity
        # (of the original, unregularized problem) and feasibility are what is left.
        Cx = self._C @ x
        infeasibility = np.maximum(np.maximum(Cx - self._bu, self._bl - Cx), 0.0)
        residual = max(
            float(np.max(np.abs(stationarity), initial=0.0)),
            float(np.max(infeasibility, initial=0.0)),
        )
        return PrimalReport(
            agent=self.name,
            x=x,
            objective=self.subproblem.objective(x),
            coupling=self._M @ x,
            kkt_residual=residual,
        )

    def recenter(self) -> float:
        """Move the proximal centre to the last primal solution.

        Returns
        -------
        float
            ``max |x - old centre|``; 0 when the agent is not regularized.
        """
        if not self.regularized or self._last_x is None:
            return 0.0
        step = float(np.max(np.abs(self._last_x - self._centre), initial=0.0))
        self._centre = self._last_x.copy()
        self._set_linear_cost()
        self._last_piece = None
        self._last_law = None
        return step

    @property
    def proximal_weight(self) -> float:
        """Weight ``eps`` of the proximal term (0 when ``H`` is positive definite)."""
        return self._eps
