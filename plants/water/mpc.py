r"""MPC of a water network as a decomposable QP (:class:`~protocol.problem.CoupledProblem`).

Sampling ``dt`` = 1 h, horizon ``N`` (24 h by default, 10 h in the report's
Barcelona example). For every group ``g`` of a :class:`~plants.water.partition.Partition`
and every step ``t = 0 .. N-1`` the subproblem has the variables

- ``u_t`` : flows of the actuators incident to the group's nodes (m3/h); an
  interaction actuator (end nodes in two groups) has one copy in each group,
- ``x_{t+1}`` : volumes of the group's tanks at the end of step ``t`` (m3),
- ``s_{t+1}`` : safety slacks of those tanks (m3),

ordered time-major: block ``t`` is ``[u_t, x_{t+1}, s_{t+1}]``.

Constraints (all hard except the safety level):

- dynamics ``x_{t+1} = x_t + dt (B u_t + B_d d_t)`` with ``x_0`` given,
- complex node balance ``E u_t + E_d d_t = 0``,
- source capacity ``S u_t <= capacity`` (only rows that can bind),
- ``q_min <= u_t <= q_max``, ``v_min <= x_{t+1} <= v_max``,
- soft safety level ``x_{t+1} + s_{t+1} >= v_safe``, ``0 <= s <= v_safe - v_min``,
- coupling (between groups): ``u_t[a]^{from group} - u_t[a]^{to group} = 0``
  for every interaction actuator ``a`` and step ``t`` (``n = 0``).

Cost, summed over ``t`` (``p_ref`` = :func:`~plants.water.profiles.reference_price`,
so that the weights of :class:`MpcWeights` are dimensionless):

.. math::

    \sum_a \mathrm{price}_t[a]\, dt\, u_t[a]
    + \sum_a c^{du}_a (u_t[a] - u_{t-1}[a])^2
    + \sum_j c^{x}_j (x_{t+1,j} - x^{tgt}_j)^2
    + \sum_j (c^{s,1}_j s_{t+1,j} + c^{s,2}_j s_{t+1,j}^2)

- ``price_t[a]`` : electricity (pumps) plus water price (actuators leaving a
  source) per m3, :func:`~plants.water.profiles.actuator_prices`;
- ``c^du_a = du * p_ref / (q_max - q_min)``: a full-range step costs as much as
  ``du`` hours of full flow at the reference price; ``u_{-1}`` is the
  previously applied input, so this term alone makes the Hessian in ``u``
  positive definite (a first-difference operator with a fixed start is
  invertible);
- ``c^x_j = storage * p_ref / (v_max - v_min)``, ``x^tgt = v_safe +
  storage_target (v_max - v_safe)``: the long-storage penalty. Above the
  target it penalises water kept high for long (chlorination); below it, it
  acts as a small value of stored water that prevents draining the tanks at
  the end of the horizon. It is also the strictly convex regularization of
  the volumes;
- ``c^{s,1}_j = safety_linear * p_ref`` per m3 below safety and hour (an exact
  penalty when larger than the marginal supply cost), ``c^{s,2}_j =
  safety_quadratic * p_ref / (v_safe - v_min)`` (strict convexity in ``s``).

Every cost term of an interaction actuator is split half/half between its
two copies, so the total objective equals the unpartitioned one and each
copy keeps a positive definite Hessian: **every subproblem Hessian is
positive definite** when ``du``, ``storage`` and ``safety_quadratic`` are
positive. The objective omits the constant ``sum_a c^du_a u_{-1}[a]^2`` and
the constants of the storage squares; it is multiplied by ``cost_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from plants.water.network import Network
from plants.water.partition import Partition, interaction_actuators, single_group
from plants.water.profiles import actuator_prices, nominal_demand, reference_price
from protocol.problem import CoupledProblem, Subproblem, make_subproblem

#: Sampling period in hours.
DEFAULT_DT = 1.0
#: Default prediction horizon in hours.
DEFAULT_HORIZON = 24


@dataclass(frozen=True)
class MpcWeights:
    """Dimensionless weights of the MPC cost (see the module docstring).

    Attributes
    ----------
    du : float
        Flow-change weight; a full-range step of an actuator costs ``du``
        hours of its full flow at the reference price. Must be > 0.
    storage : float
        Long-storage weight; must be > 0 (it regularizes the volumes).
    storage_target : float
        Target level as a fraction of ``[v_safe, v_max]``.
    safety_linear : float
        Linear penalty per m3 below the safety level and hour, in multiples
        of the reference price.
    safety_quadratic : float
        Quadratic penalty on the safety slack; must be > 0.
    cost_scale : float
        Factor on the whole objective (changes only the scale of the duals).
    """

    du: float = 1.0
    storage: float = 0.05
    storage_target: float = 0.5
    safety_linear: float = 10.0
    safety_quadratic: float = 10.0
    cost_scale: float = 1.0

    def __post_init__(self) -> None:
        for name in ("du", "storage", "safety_quadratic", "cost_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MpcWeights.{name} must be > 0, got {getattr(self, name)}")
        if self.safety_linear < 0:
            raise ValueError(f"MpcWeights.safety_linear must be >= 0, got {self.safety_linear}")


@dataclass(frozen=True)
class GroupLayout:
    """Variable layout of one subproblem (one group).

    Attributes
    ----------
    name : str
        Subproblem name.
    tanks, complex_nodes, sources : ndarray of int
        Indices (into the network's element tuples) of the group's nodes.
    actuators : ndarray of int
        Actuator index of each flow copy in ``u_t``.
    shares : ndarray of float
        Cost share of each copy (1 local, 0.5 interaction).
    horizon : int
        Number of steps ``N``.
    """

    name: str
    tanks: np.ndarray
    complex_nodes: np.ndarray
    sources: np.ndarray
    actuators: np.ndarray
    shares: np.ndarray
    horizon: int

    @property
    def n_u(self) -> int:
        """Flow copies per step."""
        return int(self.actuators.shape[0])

    @property
    def n_x(self) -> int:
        """Tanks of the group."""
        return int(self.tanks.shape[0])

    @property
    def block(self) -> int:
        """Variables per step: ``n_u + 2 n_x``."""
        return self.n_u + 2 * self.n_x

    @property
    def n_vars(self) -> int:
        """Total variables ``N * block``."""
        return self.horizon * self.block

    def u_index(self) -> np.ndarray:
        """``(N, n_u)`` variable indices of the flow copies."""
        return np.arange(self.horizon)[:, None] * self.block + np.arange(self.n_u)[None, :]

    def x_index(self) -> np.ndarray:
        """``(N, n_x)`` variable indices of the volumes ``x_1 .. x_N``."""
        steps = np.arange(self.horizon)[:, None] * self.block
        return steps + self.n_u + np.arange(self.n_x)[None, :]

    def s_index(self) -> np.ndarray:
        """``(N, n_x)`` variable indices of the safety slacks."""
        return self.x_index() + self.n_x


@dataclass(frozen=True)
class MpcLayout:
    """Where each flow, volume and slack lives in the subproblems' variables.

    Attributes
    ----------
    horizon : int
        Number of steps ``N``.
    n_actuators, n_tanks : int
        Network sizes.
    groups : tuple of GroupLayout
        One per subproblem, in subproblem order.
    interactions : ndarray of int
        Actuator indices of the interaction flows (coupling row
        ``t * len(interactions) + i`` is actuator ``interactions[i]`` at step ``t``).
    primary : (n_actuators, 2) ndarray of int
        ``(group, position in u_t)`` of the copy reported by :meth:`flows`
        (the copy in the group of the actuator's ``from_node``).
    secondary : (n_actuators, 2) ndarray of int
        The other copy of interaction actuators, ``(-1, -1)`` for local ones.
    tank_slot : (n_tanks, 2) ndarray of int
        ``(group, position in x_t)`` of each tank.
    """

    horizon: int
    n_actuators: int
    n_tanks: int
    groups: tuple[GroupLayout, ...]
    interactions: np.ndarray
    primary: np.ndarray
    secondary: np.ndarray
    tank_slot: np.ndarray

    def _check(self, xs: list[np.ndarray]) -> None:
        if len(xs) != len(self.groups):
            raise ValueError(f"expected {len(self.groups)} solution vectors, got {len(xs)}")
        for g, (x, lay) in enumerate(zip(xs, self.groups, strict=True)):
            if np.asarray(x).shape != (lay.n_vars,):
                raise ValueError(
                    f"solution {g} ({lay.name}) has shape {np.shape(x)}, expected ({lay.n_vars},)"
                )

    def copy_flows(self, xs: list[np.ndarray]) -> list[np.ndarray]:
        """Flow copies of every group, ``(N, n_u)`` each (m3/h)."""
        self._check(xs)
        return [np.asarray(x)[lay.u_index()] for x, lay in zip(xs, self.groups, strict=True)]

    def flows(self, xs: list[np.ndarray]) -> np.ndarray:
        """Actuator flows ``(N, n_actuators)`` in m3/h (primary copies)."""
        copies = self.copy_flows(xs)
        out = np.empty((self.horizon, self.n_actuators))
        for a, (g, p) in enumerate(self.primary):
            out[:, a] = copies[g][:, p]
        return out

    def copy_mismatch(self, xs: list[np.ndarray]) -> float:
        """Largest ``|copy_A - copy_B|`` over interaction flows and steps (m3/h)."""
        copies = self.copy_flows(xs)
        worst = 0.0
        for a in self.interactions:
            (g1, p1), (g2, p2) = self.primary[a], self.secondary[a]
            worst = max(worst, float(np.max(np.abs(copies[g1][:, p1] - copies[g2][:, p2]))))
        return worst

    def _tank_values(self, xs: list[np.ndarray], slacks: bool) -> np.ndarray:
        self._check(xs)
        out = np.empty((self.horizon, self.n_tanks))
        for j, (g, p) in enumerate(self.tank_slot):
            lay = self.groups[g]
            idx = lay.s_index() if slacks else lay.x_index()
            out[:, j] = np.asarray(xs[g])[idx[:, p]]
        return out

    def volumes(self, xs: list[np.ndarray]) -> np.ndarray:
        """Predicted volumes ``x_1 .. x_N`` as ``(N, n_tanks)`` in m3."""
        return self._tank_values(xs, slacks=False)

    def slacks(self, xs: list[np.ndarray]) -> np.ndarray:
        """Safety slacks ``(N, n_tanks)`` in m3."""
        return self._tank_values(xs, slacks=True)

    def pack(
        self, flows: np.ndarray, volumes: np.ndarray, slacks: np.ndarray | None = None
    ) -> list[np.ndarray]:
        """Per-subproblem vectors from network-level trajectories (e.g. a warm start).

        Parameters
        ----------
        flows : (N, n_actuators) ndarray
            Flows; both copies of an interaction flow get the same value.
        volumes : (N, n_tanks) ndarray
            Volumes ``x_1 .. x_N``.
        slacks : (N, n_tanks) ndarray, optional
            Safety slacks; default 0.

        Returns
        -------
        list of ndarray
            One vector per subproblem.
        """
        flows = np.asarray(flows, dtype=float)
        volumes = np.asarray(volumes, dtype=float)
        slacks = np.zeros_like(volumes) if slacks is None else np.asarray(slacks, dtype=float)
        out = []
        for g, lay in enumerate(self.groups):
            x = np.zeros(lay.n_vars)
            x[lay.u_index()] = flows[:, lay.actuators]
            tanks = [j for j in range(self.n_tanks) if self.tank_slot[j, 0] == g]
            pos = self.tank_slot[tanks, 1]
            x[lay.x_index()[:, pos]] = volumes[:, tanks]
            x[lay.s_index()[:, pos]] = slacks[:, tanks]
            out.append(x)
        return out


@dataclass
class _GroupMatrices:
    H: sp.csr_matrix
    A: sp.csr_matrix
    Aeq: sp.csr_matrix
    M: sp.csr_matrix
    lb: np.ndarray
    ub: np.ndarray
    b: np.ndarray
    f_const: np.ndarray
    du_coef: np.ndarray  # per copy, for the u_{-1} term
    tank_rows: int
    cx_rows: int
    Bd: np.ndarray  # (n_x, n_demands)
    Ed: np.ndarray  # (n_c, n_demands)


@dataclass
class MpcBuilder:
    """Builds the MPC QP of a network repeatedly (matrices cached, vectors updated).

    Parameters
    ----------
    net : Network
        The network (assumed validated).
    partition : Partition, optional
        Groups; default one group (centralized).
    horizon : int
        Number of steps ``N``.
    weights : MpcWeights, optional
        Cost weights.
    dt : float
        Sampling period in hours.

    Attributes
    ----------
    layout : MpcLayout
        Variable layout, the same for every :meth:`build`.
    p_ref : float
        Reference price used by the weights.
    """

    net: Network
    partition: Partition | None = None
    horizon: int = DEFAULT_HORIZON
    weights: MpcWeights = field(default_factory=MpcWeights)
    dt: float = DEFAULT_DT
    layout: MpcLayout = field(init=False)
    p_ref: float = field(init=False)
    _mats: list[_GroupMatrices] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        if not self.dt > 0:
            raise ValueError(f"dt must be > 0, got {self.dt}")
        if self.partition is None:
            self.partition = single_group(self.net)
        self.p_ref = reference_price(self.net)
        self.layout = self._make_layout()
        self._mats = [self._group_matrices(g) for g in range(len(self.layout.groups))]

    # ---------------------------------------------------------------- layout
    def _make_layout(self) -> MpcLayout:
        net, part = self.net, self.partition
        assert part is not None
        where = part.group_of()
        missing = [n for n in net.node_ids() if n not in where]
        if missing:
            raise ValueError(f"partition does not cover node {missing[0]!r}")
        inter = interaction_actuators(net, part)
        inter_set = set(inter)
        tix = net.tank_index()
        cix = {c.id: i for i, c in enumerate(net.complex_nodes)}
        six = {s.id: i for i, s in enumerate(net.sources)}
        groups = []
        for g, members in enumerate(part.groups):
            mem = set(members)
            acts = [
                j for j, a in enumerate(net.actuators) if a.from_node in mem or a.to_node in mem
            ]
            groups.append(
                GroupLayout(
                    name=part.names[g],
                    tanks=np.array([tix[n] for n in members if n in tix], dtype=int),
                    complex_nodes=np.array([cix[n] for n in members if n in cix], dtype=int),
                    sources=np.array([six[n] for n in members if n in six], dtype=int),
                    actuators=np.array(acts, dtype=int),
                    shares=np.array([0.5 if j in inter_set else 1.0 for j in acts]),
                    horizon=self.horizon,
                )
            )
        primary = np.full((net.n_actuators, 2), -1, dtype=int)
        secondary = np.full((net.n_actuators, 2), -1, dtype=int)
        for j, a in enumerate(net.actuators):
            g_from, g_to = where[a.from_node], where[a.to_node]
            p_from = int(np.flatnonzero(groups[g_from].actuators == j)[0])
            primary[j] = (g_from, p_from)
            if g_to != g_from:
                secondary[j] = (g_to, int(np.flatnonzero(groups[g_to].actuators == j)[0]))
        tank_slot = np.full((net.n_tanks, 2), -1, dtype=int)
        for g, lay in enumerate(groups):
            for p, j in enumerate(lay.tanks):
                tank_slot[j] = (g, p)
        return MpcLayout(
            horizon=self.horizon,
            n_actuators=net.n_actuators,
            n_tanks=net.n_tanks,
            groups=tuple(groups),
            interactions=np.array(inter, dtype=int),
            primary=primary,
            secondary=secondary,
            tank_slot=tank_slot,
        )

    # -------------------------------------------------------------- matrices
    def _group_matrices(self, g: int) -> _GroupMatrices:
        net, lay, w, N, dt = self.net, self.layout.groups[g], self.weights, self.horizon, self.dt
        inc = net.incidence()
        q_min, q_max = net.flow_limits()
        v_min, v_max, v_safe = net.volume_limits()
        nu, nx, m = lay.n_u, lay.n_x, lay.block
        acts, tanks = lay.actuators, lay.tanks
        scale = w.cost_scale

        # selection matrices from per-kind time-major vectors into the full vector
        u_sel = sp.csr_matrix(
            (np.ones(N * nu), (lay.u_index().ravel(), np.arange(N * nu))), shape=(N * m, N * nu)
        )
        x_sel = sp.csr_matrix(
            (np.ones(N * nx), (lay.x_index().ravel(), np.arange(N * nx))), shape=(N * m, N * nx)
        )
        s_sel = sp.csr_matrix(
            (np.ones(N * nx), (lay.s_index().ravel(), np.arange(N * nx))), shape=(N * m, N * nx)
        )

        # cost
        q_range = np.maximum(q_max[acts] - q_min[acts], 1e-9)
        du_coef = scale * w.du * self.p_ref / q_range * lay.shares
        D = sp.eye(N, format="csr") - sp.eye(N, k=-1, format="csr")
        H_u = sp.kron(D.T @ D, sp.diags(2.0 * du_coef))
        span = np.maximum(v_max[tanks] - v_min[tanks], 1e-9)
        x_coef = scale * w.storage * self.p_ref / span
        x_tgt = v_safe[tanks] + w.storage_target * (v_max[tanks] - v_safe[tanks])
        safety_room = np.maximum(v_safe[tanks] - v_min[tanks], 1.0)
        s_quad = scale * w.safety_quadratic * self.p_ref / safety_room
        s_lin = np.full(nx, scale * w.safety_linear * self.p_ref)
        H = (
            u_sel @ H_u @ u_sel.T
            + x_sel @ sp.diags(np.tile(2.0 * x_coef, N)) @ x_sel.T
            + s_sel @ sp.diags(np.tile(2.0 * s_quad, N)) @ s_sel.T
        )
        f_const = x_sel @ np.tile(-2.0 * x_coef * x_tgt, N) + s_sel @ np.tile(s_lin, N)

        # equalities: per step [tank dynamics; complex balance]
        Bg = inc.B[np.ix_(tanks, acts)]
        Eg = inc.E[np.ix_(lay.complex_nodes, acts)]
        nc = Eg.shape[0]
        I_N = sp.eye(N, format="csr")
        dyn = (
            sp.kron(I_N, sp.csr_matrix(-dt * Bg)) @ u_sel.T
            + x_sel.T
            - sp.kron(sp.eye(N, k=-1, format="csr"), sp.eye(nx, format="csr")) @ x_sel.T
        )
        bal = sp.kron(I_N, sp.csr_matrix(Eg)) @ u_sel.T
        Aeq = _interleave_rows([dyn, bal], [nx, nc], N)

        # inequalities: per step [safety; binding source capacities]
        safety = -(x_sel.T + s_sel.T)
        src_rows = []
        caps = []
        for i in lay.sources:
            row = inc.S[i, acts]
            if q_max[acts] @ (row > 0) > net.sources[i].capacity:
                src_rows.append(row)
                caps.append(net.sources[i].capacity)
        ns = len(src_rows)
        S_g = np.array(src_rows).reshape(ns, nu)
        cap = sp.kron(I_N, sp.csr_matrix(S_g)) @ u_sel.T
        A = _interleave_rows([safety.tocsr(), cap], [nx, ns], N)
        b = np.tile(np.concatenate([-v_safe[tanks], np.array(caps, dtype=float)]), N)

        lb = np.zeros(N * m)
        ub = np.zeros(N * m)
        lb[lay.u_index()] = q_min[acts]
        ub[lay.u_index()] = q_max[acts]
        lb[lay.x_index()] = v_min[tanks]
        ub[lay.x_index()] = v_max[tanks]
        lb[lay.s_index()] = 0.0
        ub[lay.s_index()] = v_safe[tanks] - v_min[tanks]

        # coupling rows t * n_int + i: +1 from-group copy, -1 to-group copy
        inter = self.layout.interactions
        n_int = inter.shape[0]
        rows, cols, vals = [], [], []
        u_idx = lay.u_index()
        for i, a in enumerate(inter):
            for (gg, p), sign in ((self.layout.primary[a], 1.0), (self.layout.secondary[a], -1.0)):
                if gg == g:
                    rows.extend(np.arange(N) * n_int + i)
                    cols.extend(u_idx[:, p])
                    vals.extend([sign] * N)
        M = sp.csr_matrix((vals, (rows, cols)), shape=(N * n_int, N * m))

        return _GroupMatrices(
            H=sp.csr_matrix(H),
            A=sp.csr_matrix(A),
            Aeq=sp.csr_matrix(Aeq),
            M=M,
            lb=lb,
            ub=ub,
            b=b,
            f_const=np.asarray(f_const, dtype=float),
            du_coef=du_coef,
            tank_rows=nx,
            cx_rows=nc,
            Bd=inc.Bd[tanks],
            Ed=inc.Ed[lay.complex_nodes],
        )

    # ----------------------------------------------------------------- build
    def build(
        self,
        x0: np.ndarray | None = None,
        u_prev: np.ndarray | None = None,
        demand_forecast: np.ndarray | None = None,
        prices: np.ndarray | None = None,
        start_hour: int = 0,
    ) -> CoupledProblem:
        """The MPC QP for one time step.

        Parameters
        ----------
        x0 : (n_tanks,) ndarray, optional
            Current volumes (m3); default the network's initial volumes.
        u_prev : (n_actuators,) ndarray, optional
            Previously applied flows (m3/h); default 0.
        demand_forecast : (N, n_demands) ndarray, optional
            Demand forecast (m3/h); default the nominal demand from ``start_hour``.
        prices : (N, n_actuators) ndarray, optional
            Price per m3 of each actuator's flow; default
            :func:`~plants.water.profiles.actuator_prices` from ``start_hour``.
        start_hour : int
            Absolute hour of step 0 (only used for the defaults and ``meta``).

        Returns
        -------
        CoupledProblem
            One subproblem per group; ``meta`` holds ``plant``, ``network``,
            ``horizon``, ``dt``, ``start_hour``, ``groups``, ``interactions``.
        """
        net, N = self.net, self.horizon
        x0 = net.initial_volumes() if x0 is None else _vec(x0, net.n_tanks, "x0")
        u_prev = (
            np.zeros(net.n_actuators) if u_prev is None else _vec(u_prev, net.n_actuators, "u_prev")
        )
        if demand_forecast is None:
            demand_forecast = nominal_demand(net, start_hour, N)
        d = _mat(demand_forecast, (N, net.n_demands), "demand_forecast")
        if prices is None:
            prices = actuator_prices(net, start_hour, N)
        price = _mat(prices, (N, net.n_actuators), "prices")

        subs: list[Subproblem] = []
        for lay, mats in zip(self.layout.groups, self._mats, strict=True):
            f = mats.f_const.copy()
            u_idx = lay.u_index()
            f[u_idx] += self.weights.cost_scale * self.dt * price[:, lay.actuators] * lay.shares
            f[u_idx[0]] += -2.0 * mats.du_coef * u_prev[lay.actuators]
            beq_t = np.hstack([self.dt * d @ mats.Bd.T, -(d @ mats.Ed.T)])  # (N, nx + nc)
            beq_t[0, : mats.tank_rows] += x0[lay.tanks]
            subs.append(
                make_subproblem(
                    name=lay.name,
                    H=mats.H,
                    f=f,
                    M=mats.M,
                    A=mats.A,
                    b=mats.b,
                    Aeq=mats.Aeq,
                    beq=beq_t.ravel(),
                    lb=mats.lb,
                    ub=mats.ub,
                )
            )
        meta = {
            "plant": "water",
            "network": net.name,
            "horizon": N,
            "dt": self.dt,
            "start_hour": int(start_hour),
            "groups": [lay.name for lay in self.layout.groups],
            "interactions": [net.actuators[a].id for a in self.layout.interactions],
        }
        return CoupledProblem(
            subproblems=subs, n=np.zeros(N * self.layout.interactions.shape[0]), meta=meta
        )


def stage_shift(n_vars: int, n_eq: int, n_ineq: int, horizon: int) -> np.ndarray:
    """Stacked-row map of a one-stage shift of a time-major MPC subproblem.

    Rows are stacked as the local agents stack them: the ``n_vars`` variable
    bounds, the ``n_eq`` equalities, the ``n_ineq`` inequalities, each time-major
    with the same count per stage. Entry ``r`` is the row of the previous step's
    problem that row ``r`` continues: the same constraint one stage later; ``-1``
    for the new last stage, which has no predecessor (repeating the previous last
    stage's active rows there tends to make the guess linearly dependent; the
    agents repeat only its active variable bounds, see
    :meth:`agents.qp.local_agent.LocalAgent.update_vectors`).

    Parameters
    ----------
    n_vars, n_eq, n_ineq : int
        Sizes of the subproblem (multiples of ``horizon``).
    horizon : int
        Number of stages ``N``.

    Returns
    -------
    (n_vars + n_eq + n_ineq,) int ndarray

    Raises
    ------
    ValueError
        If a size is not a multiple of the horizon.
    """
    out = []
    offset = 0
    for size in (n_vars, n_eq, n_ineq):
        if size % horizon:
            raise ValueError(f"{size} rows are not {horizon} equal stages")
        per = size // horizon
        idx = np.arange(size).reshape(horizon, per)
        shifted = np.vstack([offset + idx[1:], np.full((1, per), -1)])
        out.append(shifted.ravel())
        offset += size
    return np.concatenate(out)


def _interleave_rows(blocks: list[sp.spmatrix], sizes: list[int], N: int) -> sp.csr_matrix:
    """Stack row blocks so that step ``t`` rows of every block are contiguous."""
    total = sum(sizes)
    ncols = blocks[0].shape[1]
    if total == 0:
        return sp.csr_matrix((0, ncols))
    perm_rows = []
    offset = 0
    for size in sizes:
        perm_rows.append(
            (np.arange(N)[:, None] * total + offset + np.arange(size)[None, :]).ravel()
        )
        offset += size
    stacked = sp.vstack([sp.csr_matrix(b) for b in blocks], format="csr")
    order = np.concatenate(perm_rows)
    P = sp.csr_matrix(
        (np.ones(order.shape[0]), (order, np.arange(order.shape[0]))), shape=(N * total, N * total)
    )
    return sp.csr_matrix(P @ stacked)


def _vec(value: np.ndarray, n: int, name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def _mat(value: np.ndarray, shape: tuple[int, int], name: str) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or Inf")
    return arr


def build_mpc_problem(
    net: Network,
    partition: Partition | None,
    x0: np.ndarray | None,
    u_prev: np.ndarray | None,
    demand_forecast: np.ndarray | None,
    prices: np.ndarray | None = None,
    horizon: int = DEFAULT_HORIZON,
    weights: MpcWeights | None = None,
    start_hour: int = 0,
    dt: float = DEFAULT_DT,
) -> tuple[CoupledProblem, MpcLayout]:
    """The MPC QP of ``net`` for one time step (see the module docstring).

    Parameters
    ----------
    net : Network
        The network.
    partition : Partition or None
        Groups of local agents; ``None`` for one group (centralized).
    x0 : (n_tanks,) ndarray or None
        Current volumes (m3); ``None`` for the network's initial volumes.
    u_prev : (n_actuators,) ndarray or None
        Previously applied flows (m3/h); ``None`` for 0.
    demand_forecast : (horizon, n_demands) ndarray or None
        Demand forecast (m3/h); ``None`` for the nominal demand.
    prices : (horizon, n_actuators) ndarray, optional
        Price per m3 of each actuator's flow; default from the network.
    horizon : int
        Number of 1 h steps.
    weights : MpcWeights, optional
        Cost weights.
    start_hour : int
        Absolute hour of step 0 (for the default demand and prices).
    dt : float
        Sampling period (h).

    Returns
    -------
    problem : CoupledProblem
    layout : MpcLayout
    """
    builder = MpcBuilder(net, partition, horizon=horizon, weights=weights or MpcWeights(), dt=dt)
    problem = builder.build(x0, u_prev, demand_forecast, prices, start_hour=start_hour)
    return problem, builder.layout


def build_centralized_size(
    net: Network, horizon: int = DEFAULT_HORIZON, verbose: bool = True
) -> tuple[int, int]:
    """Size of the centralized (one group) MPC QP of ``net``.

    Constraints count every general row (dynamics, balances, safety, source
    capacities) plus one row per variable with a finite bound, as
    :attr:`~protocol.problem.CoupledProblem.n_constraints` does.

    Parameters
    ----------
    net : Network
        The network.
    horizon : int
        Number of 1 h steps.
    verbose : bool
        Print a one-line summary.

    Returns
    -------
    (variables, constraints) : tuple of int
    """
    problem, _ = build_mpc_problem(net, None, None, None, None, horizon=horizon)
    sub = problem.subproblems[0]
    variables, constraints = problem.n_vars, problem.n_constraints
    if verbose:
        print(
            f"{net.name}: horizon {horizon} h: {variables} variables, {constraints} constraints "
            f"({sub.n_eq} equalities, {sub.n_ineq} inequalities, "
            f"{constraints - sub.n_eq - sub.n_ineq} bounded variables)"
        )
    return variables, constraints
