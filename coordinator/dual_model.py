"""The coordinator's model of the dual: what the agents sent, summed (report eqs. 74-75).

Pure numerics. Per agent the model keeps the current piece at the current
multipliers: the local dual value, its gradient ``M_i x_i`` and its Hessian
``Q_i``. A Newton direction comes from the summed Hessian; the agents answer a
ray with their exact one-dimensional pieces (:class:`agents.qp.piece.DualTrace`);
:meth:`DualModel.line_search` maximizes the exact sum along the ray, and
:meth:`DualModel.advance` moves every agent's piece to the chosen point, applying
the rank-one Hessian changes up to it. Only the agents' own pieces are used:
the coordinator never sees a local problem.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Mapping

import numpy as np
import scipy.linalg as sla
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from agents.qp.piece import DualPiece, DualTrace

__all__ = ["SPARSE_THRESHOLD", "DualModel", "HessianPattern", "LineSearch", "diagonal_positions",
           "flat_rows", "hessian_pattern", "newton_direction"]

#: Above this many coupling rows the dual Hessian is assembled and factorized sparse.
SPARSE_THRESHOLD = 300


class LineSearch:
    """The exact maximizer of the summed dual along one ray.

    Attributes
    ----------
    t : float
        The chosen step.
    t_limit : float
        End of the ray every agent traced.
    slope0 : float
        Directional derivative at ``t = 0``.
    gain : float
        Increase of the dual from ``0`` to ``t``.
    breakpoints : int
        Kinks of the summed dual on ``[0, t_limit]``.
    bounded : bool
        The slope falls to zero within ``[0, t_limit]``: ``t`` is the maximizer on the
        whole ray, not only on its traced part.
    """

    def __init__(self, t: float, t_limit: float, slope0: float, gain: float,
                 breakpoints: int, bounded: bool = False) -> None:
        self.t = t
        self.t_limit = t_limit
        self.slope0 = slope0
        self.gain = gain
        self.breakpoints = breakpoints
        self.bounded = bounded


class DualModel:
    """Sum of local dual pieces minus ``lam' n``.

    Parameters
    ----------
    rows : mapping of str to int ndarray
        Coupling rows touched by each agent (global indices).
    n : (k,) ndarray
        Coupling right-hand side.
    """

    def __init__(self, rows: Mapping[str, np.ndarray], n: np.ndarray) -> None:
        self.names = list(rows)
        self.rows = {name: np.asarray(r, dtype=int) for name, r in rows.items()}
        self.n = np.asarray(n, dtype=float)
        self.k = self.n.shape[0]
        self.Q: dict[str, np.ndarray] = {}
        self.grad: dict[str, np.ndarray] = {}
        self.value: dict[str, float] = {}
        self.regularized: dict[str, bool] = {}
        self._pattern = hessian_pattern(self.rows, self.k) if self.k > SPARSE_THRESHOLD \
            else None
        #: The values of all agents' blocks, raveled in order (see :meth:`negative_hessian`).
        self._values: np.ndarray | None = None

    # -- pieces ----------------------------------------------------------------------------

    def set_piece(self, piece: DualPiece) -> None:
        """Make ``piece`` the current piece of its agent."""
        self.Q[piece.agent] = np.asarray(piece.Q, dtype=float)
        self.grad[piece.agent] = np.asarray(piece.gradient, dtype=float)
        self.value[piece.agent] = float(piece.value)
        self.regularized[piece.agent] = bool(piece.regularized)

    def complete(self) -> bool:
        """Whether every agent has a current piece."""
        return all(name in self.Q for name in self.names)

    def clear(self) -> None:
        """Forget all pieces (after the agents' problems changed)."""
        self.Q.clear()
        self.grad.clear()
        self.value.clear()

    # -- evaluation -------------------------------------------------------------------------

    def gradient(self) -> np.ndarray:
        """Dual gradient ``sum_i M_i x_i - n`` (the coupling residual) at the current point."""
        g = -self.n.copy()
        for name in self.names:
            g[self.rows[name]] += self.grad[name]
        return g

    def dual_value(self, lam: np.ndarray) -> float:
        """``sum_i g_i - lam'n`` at the current point ``lam``."""
        return float(sum(self.value.values()) - lam @ self.n)

    def term_scale(self) -> float:
        """Size of the terms summed into the gradient (its rounding level is eps times this)."""
        s = np.zeros(self.k)
        for name in self.names:
            s[self.rows[name]] += np.abs(self.grad[name])
        return float(np.max(s, initial=0.0))

    @property
    def diagonal_positions(self) -> np.ndarray | None:
        """Positions of the diagonal in the data of :meth:`negative_hessian` (sparse only)."""
        return self._pattern.diagonal if self._pattern is not None else None

    def negative_hessian(self) -> np.ndarray | sp.csc_matrix:
        """``-sum_i Q_i`` scattered to global rows (positive semidefinite)."""
        if self._pattern is not None:
            if self._values is None:
                self._values = np.empty(self._pattern.all_positions.size)
            # Into one buffer kept with the model: fresh arrays of this size (2.3 MB at 24 h)
            # cost page faults, 8-10 ms against 0.7 ms a sum in a probe of these sizes.
            np.concatenate([self.Q[name].ravel() for name in self.names], out=self._values)
            return self._pattern.assemble(self._values, negate=True)
        neg = np.zeros((self.k, self.k))
        for name in self.names:
            r = self.rows[name]
            neg[np.ix_(r, r)] -= self.Q[name]
        return neg

    # -- rays -------------------------------------------------------------------------------

    def line_search(self, d: np.ndarray, traces: Mapping[str, DualTrace]) -> LineSearch:
        """Maximize ``sum_i g_i(lam + t d) - (lam + t d)'n`` exactly over the traced ray.

        The summed dual is concave and piecewise quadratic along the ray: its slope
        is continuous and piecewise linear, nonincreasing. The maximizer is where
        the slope crosses zero, or the end of the ray.
        """
        t_limit = min(tr.t_reached for tr in traces.values())
        starts, slopes, curvs, ends = self._ray_pieces(d, traces)
        all_t = np.concatenate(starts)
        grid = np.unique(np.concatenate([[0.0], all_t[all_t < t_limit], [t_limit]]))
        dn = float(d @ self.n)
        total = _summed_slope(grid, starts, slopes, curvs, ends, dn)
        slope0 = float(total[0])
        bounded = bool(np.any(total <= 0.0))
        t = _first_zero(grid, total, float(t_limit))
        gain = self._gain(t, starts, slopes, curvs, dn)
        return LineSearch(t, float(t_limit), slope0, gain, int(grid.size - 2), bounded=bounded)

    def maximizer_bound(self, d: np.ndarray, traces: Mapping[str, DualTrace],
                        t_end: float) -> float:
        """A ``t`` beyond which the summed dual along ``d`` decreases (``t_end`` if none).

        Beyond the end of its trace an agent's slope is at most its slope there (its
        dual is concave); the sum of these bounds is nonincreasing and piecewise
        linear, and where it reaches zero the summed slope is at most zero.
        """
        starts, slopes, curvs, ends = self._ray_pieces(d, traces)
        all_t = np.concatenate([*starts, np.asarray(ends)])
        grid = np.unique(np.concatenate([[0.0], all_t[all_t < t_end], [t_end]]))
        total = _summed_slope(grid, starts, slopes, curvs, ends, float(d @ self.n))
        return _first_zero(grid, total, float(t_end))

    def slope_bound(self, d: np.ndarray, traces: Mapping[str, DualTrace], t: np.ndarray
                    ) -> np.ndarray:
        """The summed slope along ``d`` at the points ``t``, each agent's taken at the end of
        its trace beyond it (an upper bound there, exact where every trace reaches)."""
        starts, slopes, curvs, ends = self._ray_pieces(d, traces)
        return _summed_slope(np.asarray(t, dtype=float), starts, slopes, curvs, ends,
                             float(d @ self.n))

    def _ray_pieces(self, d: np.ndarray, traces: Mapping[str, DualTrace]
                    ) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray], list[float]]:
        """Per agent: segment starts, slopes at them and curvatures along ``d``, trace end."""
        starts, slopes, curvs, ends = [], [], [], []
        for name in self.names:
            tr = traces[name]
            di = d[self.rows[name]]
            starts.append(tr.t)
            slopes.append(tr.coupling @ di)
            curvs.append(tr.rate @ di)
            ends.append(tr.t_reached)
        return starts, slopes, curvs, ends

    @staticmethod
    def _gain(t: float, starts: list[np.ndarray], slopes: list[np.ndarray],
              curvs: list[np.ndarray], dn: float) -> float:
        """Increase of the summed dual from 0 to ``t`` (integral of the slope)."""
        gain = -dn * t
        for s_i, a_i, b_i in zip(starts, slopes, curvs, strict=True):
            ends = np.append(s_i[1:], np.inf)
            lo = np.minimum(s_i, t)
            hi = np.minimum(ends, t)
            h = hi - lo
            gain += float(np.sum(a_i * h + 0.5 * b_i * h * h))
        return gain

    def advance(self, d: np.ndarray, t: float, traces: Mapping[str, DualTrace]) -> int:
        """Move every agent's piece to ``lam + t d`` on its traced ray.

        Gradient and value come from the segment that contains ``t`` (the later one
        at a kink, as the agents choose when they commit); the Hessian gets every
        rank-one change up to that segment.

        Returns
        -------
        int
            Agents whose piece at ``t`` is another one than at the ray's start.
        """
        moved = 0
        self.useful_changes = 0
        for name in self.names:
            tr = traces[name]
            j = tr.segment_at(t)
            h = t - tr.t[j]
            di = d[self.rows[name]]
            self.grad[name] = tr.coupling[j] + h * tr.rate[j]
            self.value[name] = float(tr.value[j] + h * (tr.coupling[j] @ di)
                                     + 0.5 * h * h * (tr.rate[j] @ di))
            moved += j > 0
            self.useful_changes += j
            use = tr.segment <= j
            if np.any(use):
                V = tr.V[:, use]
                self.Q[name] = self.Q[name] + (V * tr.sign[use]) @ V.T
        return moved


def _summed_slope(grid: np.ndarray, starts: list[np.ndarray], slopes: list[np.ndarray],
                  curvs: list[np.ndarray], ends: list[float], dn: float) -> np.ndarray:
    """Slope of the summed dual at every grid point: each agent on its segment containing
    it, and beyond the end of its trace its slope there (a bound, the dual being concave)."""
    total = np.full(grid.size, -dn)
    for s_i, a_i, b_i, e_i in zip(starts, slopes, curvs, ends, strict=True):
        at = np.minimum(grid, e_i)
        seg = np.searchsorted(s_i, at, side="right") - 1
        total += a_i[seg] + (at - s_i[seg]) * b_i[seg]
    return total


def _first_zero(grid: np.ndarray, slope: np.ndarray, default: float) -> float:
    """Where a nonincreasing piecewise-linear slope on ``grid`` first reaches zero
    (``default`` if it stays positive)."""
    below = np.flatnonzero(slope <= 0.0)
    if below.size == 0:
        return default
    k = int(below[0])
    if k == 0:
        return float(grid[0])
    t_lo, t_hi, s_lo, s_hi = grid[k - 1], grid[k], slope[k - 1], slope[k]
    t = float(t_lo + (t_hi - t_lo) * s_lo / (s_lo - s_hi)) if s_lo > s_hi else float(t_hi)
    return min(max(t, float(t_lo)), float(t_hi))


#: Largest ``k * k`` for which :class:`HessianPattern` marks entries in a dense mask.
_MASK_ENTRIES = 1 << 24
#: Patterns kept for the next solves (an MPC loop solves with the same rows every step).
_PATTERN_CACHE_SIZE = 4
_pattern_cache: OrderedDict[tuple, HessianPattern] = OrderedDict()
_pattern_lock = threading.Lock()


def hessian_pattern(rows: Mapping[str, np.ndarray], k: int) -> HessianPattern:
    """The :class:`HessianPattern` of ``rows``, built once for the same rows (the dual
    model's Newton systems and the interior-point start's reduced systems)."""
    key = (k, tuple((name, r.tobytes()) for name, r in rows.items()))
    with _pattern_lock:  # coordinators of one process may solve in several threads
        pattern = _pattern_cache.get(key)
        if pattern is not None:
            _pattern_cache.move_to_end(key)
            return pattern
    pattern = HessianPattern(rows, k)
    with _pattern_lock:
        _pattern_cache[key] = pattern
        while len(_pattern_cache) > _PATTERN_CACHE_SIZE:
            _pattern_cache.popitem(last=False)
    return pattern


class HessianPattern:
    """The fixed sparsity of ``-sum_i Q_i``: the union of the blocks ``rows_i x rows_i``.

    Every agent's block lands on precomputed positions of one CSC data array, so
    summing the current pieces is one ``bincount`` instead of a sort of triplets.
    """

    def __init__(self, rows: Mapping[str, np.ndarray], k: int) -> None:
        names = list(rows)
        keys = [
            np.tile(r, r.size) * k + np.repeat(r, r.size) for r in (rows[n] for n in names)
        ]  # column-major key of entry (rows[a], rows[b]), a the slow index
        flat = np.concatenate(keys) if keys else np.zeros(0, dtype=np.int64)
        if k * k <= _MASK_ENTRIES:
            # A mark per entry of the k x k matrix instead of a sort of the keys: the
            # blocks of a 24 h water MPC hold 0.3 M keys, whose np.unique took 20 ms
            # of every MPC step.
            mask = np.zeros(k * k, dtype=bool)
            mask[flat] = True
            unique = np.flatnonzero(mask)
            rank = np.cumsum(mask, dtype=np.int32) - 1
            inverse = rank[flat].astype(np.int64)
        else:
            unique, inverse = np.unique(flat, return_inverse=True)
        self.k = k
        # scipy's own index type for this size: a CSC matrix then uses these arrays as
        # they are instead of converting them at every Newton step.
        index_type = np.int32 if unique.size < np.iinfo(np.int32).max else np.int64
        self.indices = (unique % k).astype(index_type)
        self.indptr = np.searchsorted(unique // k, np.arange(k + 1)).astype(index_type)
        offsets = np.cumsum([0] + [key.size for key in keys])
        self.positions = {
            name: inverse[offsets[i] : offsets[i + 1]] for i, name in enumerate(names)
        }
        #: The positions of all blocks, in the order of ``rows`` (a model's agents' order).
        #: Left writeable, unlike the arrays below (nothing changes it either): np.bincount
        #: reads a read-only index array 10-30 % slower.
        self.all_positions = inverse.copy()
        self.diagonal = diagonal_positions(self.indices, self.indptr, k)
        # A cached pattern serves the next solves too: nothing may change it in place.
        for array in (self.indices, self.indptr, inverse, self.diagonal):
            array.setflags(write=False)

    def assemble(self, values: np.ndarray, negate: bool = False) -> sp.csc_matrix:
        """The CSC matrix of the sum of ``values`` (every block raveled, in the order of the
        pattern's ``rows``) at :attr:`all_positions`, negated with ``negate``."""
        data = np.bincount(self.all_positions, weights=values, minlength=self.indices.size)
        if negate:
            np.negative(data, out=data)
        matrix = sp.csc_matrix((data, self.indices, self.indptr), shape=(self.k, self.k))
        matrix.has_sorted_indices = True  # the keys were sorted (column, then row)
        return matrix


def diagonal_positions(indices: np.ndarray, indptr: np.ndarray, k: int) -> np.ndarray:
    """Position of every diagonal entry in the data of a CSC pattern without duplicate
    entries (-1 for a column without a stored diagonal)."""
    counts = np.diff(indptr)
    cols = np.repeat(np.arange(k), counts)
    hits = np.flatnonzero(indices == cols)
    out = np.full(k, -1, dtype=np.int64)
    out[cols[hits]] = hits
    return out


def flat_rows(diag: np.ndarray) -> np.ndarray:
    """Mask of the coupling rows without curvature, given ``diag(-Q)`` of the summed dual.

    A row is flat when its curvature is at most ``1e-12`` of the largest (zero up to
    rounding): every coupled variable of the row is at a bound, and the dual is linear
    along the row up to its next kink.
    """
    top = float(np.max(diag, initial=0.0))
    if not top > 0.0:
        top = 1.0
    return diag <= 1e-12 * top


def newton_direction(
    neg_hessian: np.ndarray | sp.csc_matrix, grad: np.ndarray, reg: float, flat: float = 0.0,
    diagonal: np.ndarray | None = None,
) -> np.ndarray:
    """Solve ``(-Q + D) d = grad`` for the ascent direction of the concave dual.

    ``D = diag(reg * diag(-Q))`` (Marquardt's scaling) keeps the step the exact
    Newton step up to a relative ``reg`` in every row, however its curvature
    compares to the largest: a uniform ``reg * max diag(-Q)`` made the step
    gradient-like on networks whose coupling curvatures span decades (EPANET
    Net6: 33 rounds against 10 at 12 steps). The rows without any curvature
    (``diag(-Q) <= 1e-12 max diag``: coupled variables all at bounds) get
    ``reg * max diag`` so that the system stays definite, or ``flat * max diag``
    with ``flat > 0``: there the dual is locally linear, and an undamped step
    would shoot far along them and make the line search stop at their first
    kink.

    Parameters
    ----------
    neg_hessian : (k, k) dense or sparse matrix
        ``-sum_i Q_i``.
    grad : (k,) ndarray
        Dual gradient.
    reg : float
        Relative regularization.
    flat : float
        Relative damping of the rows without curvature.
    diagonal : (k,) int ndarray, optional
        For a sparse ``neg_hessian`` without duplicate entries: the positions of its diagonal
        entries in its data (:func:`diagonal_positions`, kept by the model with its
        pattern); found here when not given.

    Returns
    -------
    ndarray
        The direction ``d``.
    """
    sparse = sp.issparse(neg_hessian)
    stored = False
    if sparse:
        if neg_hessian.format != "csc":
            neg_hessian = neg_hessian.tocsc()
        if diagonal is None:
            if not neg_hessian.has_canonical_format:
                neg_hessian = neg_hessian.copy()  # the caller's matrix stays as it was
                neg_hessian.sum_duplicates()  # one stored entry per position
            diagonal = diagonal_positions(neg_hessian.indices, neg_hessian.indptr,
                                          neg_hessian.shape[0])
        # A row that no agent touches has no stored diagonal: then the general sum below.
        stored = bool(np.all(diagonal >= 0))
        diag = neg_hessian.data[diagonal] if stored else neg_hessian.diagonal()
    else:
        diag = np.diag(neg_hessian)
    # Relative to the largest curvature, whatever its units (an absolute floor of 1 made
    # the steps of problems whose dual curvatures are all below 1 depend on the costs' scale).
    top = float(np.max(diag, initial=0.0))
    if not top > 0.0:
        top = 1.0
    delta = reg * np.maximum(diag, 0.0)
    no_curvature = flat_rows(diag)
    delta[no_curvature] = (flat if flat > 0.0 else reg) * top
    if sparse:
        if stored:
            # The damping goes onto the stored diagonal: adding a sparse diagonal matrix
            # merged the two patterns (4.15-4.21 against 3.55-4.04 ms a direction at the
            # 696 rows of a 24 h water MPC).
            data = neg_hessian.data.copy()
            data[diagonal] += delta
            system = sp.csc_matrix((data, neg_hessian.indices.copy(),
                                    neg_hessian.indptr.copy()), shape=neg_hessian.shape)
            # The pattern's stored zeros (blocks' entries without curvature) would make
            # SuperLU factorize a denser matrix: with them a warm step of the 24 h water
            # MPC took 0.64-0.67 s instead of 0.50-0.54 s.
            system.eliminate_zeros()
        else:
            system = (neg_hessian + sp.diags(delta, format="csc")).tocsc()
        # The system is symmetric: a minimum-degree order of A' + A fills less than
        # SuperLU's default (2.5 against 3.0 ms for the 696 rows of a 24 h water MPC).
        return spla.splu(system, permc_spec="MMD_AT_PLUS_A").solve(grad)
    system = neg_hessian + np.diag(delta)
    try:
        factor = sla.cho_factor(system, lower=True, check_finite=False)
        return sla.cho_solve(factor, grad, check_finite=False)
    except np.linalg.LinAlgError:
        return sla.solve(system, grad, assume_a="sym")
