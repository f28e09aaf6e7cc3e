"""Closed-loop (receding-horizon) simulation of a water network under MPC.

Every hour the controller forecasts the demand from history
(:func:`~plants.water.forecast.forecast_demand`), builds the MPC QP with the
measured volumes (:class:`~plants.water.mpc.MpcBuilder`, matrices cached),
calls the solver, applies the first flows and the plant moves with the
*realized* demand.

The solver is any callable ``solve(problem) -> (xs, info)`` taking a
:class:`~protocol.problem.CoupledProblem` and returning one solution vector
per subproblem and an info dict; the plant code does not depend on any
coordinator. Warm start: if ``info`` contains the key ``"warm"``, its value (an
opaque object) is passed back at the next step as ``solve(problem, warm=...)``.

Plant model (:class:`~plants.water.plant.WaterPlant`): the step-0 flows
are clipped to the actuator limits, then the complex-node controllers share
the mismatch between forecast and realized demand and the tanks' level
protection keeps every tank within its limits (one least-squares projection).
The run reports how often the protection had to act; a hard violation is a
limit that even the protected plant cannot meet (volume, complex-node
balance, source capacity) or a solver flow outside the actuator limits.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plants.water.forecast import HOURS_PER_WEEK, forecast_demand, synthetic_demand
from plants.water.mpc import DEFAULT_DT, MpcBuilder, MpcWeights
from plants.water.network import Network
from plants.water.partition import Partition
from plants.water.plant import WaterPlant
from plants.water.profiles import actuator_prices
from protocol.problem import CoupledProblem

SolveFn = Callable[..., tuple[list[np.ndarray], dict[str, Any]]]
#: Key of ``info`` whose value is handed back to the solver at the next step.
WARM_KEY = "warm"
#: Relative tolerance for hard-constraint checks (times max(1, |limit|)).
HARD_TOL = 1e-6


@dataclass
class ClosedLoopResult:
    """Trajectories and performance of a closed-loop run.

    Attributes
    ----------
    start_hour : int
        Absolute hour of the first step.
    volumes : (T + 1, n_tanks) ndarray
        Tank volumes, initial first (m3).
    flows : (T, n_actuators) ndarray
        Applied flows (m3/h).
    planned : (T, n_actuators) ndarray
        Step-0 flows returned by the solver (before the plant's correction).
    demand : (T, n_demands) ndarray
        Realized demand (m3/h).
    forecast : (T, n_demands) ndarray
        Forecast of each step's demand made at that step (m3/h).
    cost : float
        Realized economic cost: electricity plus water (currency units).
    electricity_cost, water_cost : float
        Its two parts.
    safety_count : int
        Tank-hours ending below the safety volume.
    safety_amount : float
        Sum over tank-hours of the volume below safety (m3 h).
    protection_count : int
        Tank-hours in which the plant's level protection had to change the
        flows (the set-points would have emptied or overflowed the tank).
    hard_count : int
        Hard-constraint violations (volume limits, flow limits in the solver
        output, complex-node balance, source capacity), each tank/actuator/node
        and hour counted once.
    hard_amount : float
        Largest hard violation (m3 or m3/h).
    hard_messages : list of str
        One line per hard violation (capped at 100).
    solve_times : list of float
        Wall time of each solver call (s).
    infos : list of dict
        Solver infos, without the warm-start object.
    """

    start_hour: int
    volumes: np.ndarray
    flows: np.ndarray
    planned: np.ndarray
    demand: np.ndarray
    forecast: np.ndarray
    cost: float
    electricity_cost: float
    water_cost: float
    safety_count: int
    safety_amount: float
    protection_count: int
    hard_count: int
    hard_amount: float
    hard_messages: list[str] = field(default_factory=list)
    solve_times: list[float] = field(default_factory=list)
    infos: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> str:
        """One-line summary."""
        return (
            f"{self.flows.shape[0]} h: cost {self.cost:.2f} (electricity "
            f"{self.electricity_cost:.2f}, water {self.water_cost:.2f}); safety violations "
            f"{self.safety_count} ({self.safety_amount:.1f} m3 h); level protection "
            f"{self.protection_count}; hard violations "
            f"{self.hard_count}; mean solve {np.mean(self.solve_times or [0.0]):.3f} s"
        )


def simulate_closed_loop(
    net: Network,
    solve: SolveFn,
    hours: int = 72,
    horizon: int = 24,
    partition: Partition | None = None,
    weights: MpcWeights | None = None,
    seed: int = 0,
    noise: float = 0.08,
    history_weeks: int = 3,
    realized_demand: np.ndarray | None = None,
    start_hour: int | None = None,
    x0: np.ndarray | None = None,
    u_prev: np.ndarray | None = None,
    dt: float = DEFAULT_DT,
) -> ClosedLoopResult:
    """Simulate ``hours`` hours of receding-horizon MPC.

    Parameters
    ----------
    net : Network
        The network (plant and model are the same network).
    solve : callable
        ``solve(problem) -> (xs, info)``; called as ``solve(problem, warm=w)``
        when the previous ``info`` had a ``"warm"`` entry ``w``.
    hours : int
        Simulated hours (the report's studies use at least 72).
    horizon : int
        MPC horizon ``N``.
    partition : Partition, optional
        Groups of the distributed MPC; default one group.
    weights : MpcWeights, optional
        MPC weights.
    seed : int
        Seed of the synthetic realized demand.
    noise : float
        Relative noise of the synthetic realized demand.
    history_weeks : int
        Weeks of history before the first step (forecast input).
    realized_demand : (H, n_demands) ndarray, optional
        Realized demand for absolute hours ``0 .. H-1`` (m3/h), e.g. the real
        dwn3 year; default :func:`~plants.water.forecast.synthetic_demand`.
        Must cover ``start_hour + hours`` rows.
    start_hour : int, optional
        Absolute hour of the first step; default ``168 * history_weeks``.
    x0 : (n_tanks,) ndarray, optional
        Initial volumes; default the network's.
    u_prev : (n_actuators,) ndarray, optional
        Flows applied before the first step (the start of the flow-change
        penalty); default 0.
    dt : float
        Sampling period (h).

    Returns
    -------
    ClosedLoopResult
    """
    start = HOURS_PER_WEEK * history_weeks if start_hour is None else int(start_hour)
    if start < 24:
        raise ValueError("at least 24 h of history are needed before the first step")
    if realized_demand is None:
        realized = synthetic_demand(net, start + hours, seed=seed, noise=noise)
    else:
        realized = np.asarray(realized_demand, dtype=float)
        if realized.shape[0] < start + hours or realized.shape[1] != net.n_demands:
            raise ValueError(
                f"realized_demand must have >= {start + hours} rows and {net.n_demands} "
                f"columns, got {realized.shape}"
            )
    builder = MpcBuilder(net, partition, horizon=horizon, weights=weights or MpcWeights(), dt=dt)
    layout = builder.layout
    plant = WaterPlant(net, dt=dt)
    inc = net.incidence()
    q_min, q_max = net.flow_limits()
    v_min, v_max, v_safe = net.volume_limits()
    capacity = np.array([s.capacity for s in net.sources])
    water_price = np.array([s.price for s in net.sources])

    x = net.initial_volumes() if x0 is None else np.asarray(x0, dtype=float).copy()
    u_last = np.zeros(net.n_actuators) if u_prev is None else np.asarray(u_prev, float).copy()
    volumes = [x.copy()]
    flows, planned, demand, forecasts = [], [], [], []
    infos: list[dict[str, Any]] = []
    times: list[float] = []
    messages: list[str] = []
    hard_count = 0
    hard_amount = 0.0
    safety_count = 0
    safety_amount = 0.0
    protection_count = 0
    electricity = water = 0.0
    warm: Any = None

    def hard(msg: str, amount: float) -> None:
        nonlocal hard_count, hard_amount
        hard_count += 1
        hard_amount = max(hard_amount, amount)
        if len(messages) < 100:
            messages.append(msg)

    for step in range(hours):
        h = start + step
        fc = forecast_demand(realized, h, horizon)
        prices = actuator_prices(net, h, horizon)
        problem: CoupledProblem = builder.build(x, u_last, fc, prices, start_hour=h)
        t0 = time.perf_counter()
        xs, info = solve(problem) if warm is None else solve(problem, warm=warm)
        times.append(time.perf_counter() - t0)
        info = dict(info or {})
        warm = info.pop(WARM_KEY, None)
        infos.append(info)

        plan = layout.flows(xs)[0]
        for j in np.flatnonzero(plan < q_min - HARD_TOL * np.maximum(1.0, np.abs(q_min))):
            amount = float(q_min[j] - plan[j])
            hard(f"hour {h}: solver flow {net.actuators[j].id} = {plan[j]:.6g} < q_min", amount)
        for j in np.flatnonzero(plan > q_max + HARD_TOL * np.maximum(1.0, np.abs(q_max))):
            amount = float(plan[j] - q_max[j])
            hard(f"hour {h}: solver flow {net.actuators[j].id} = {plan[j]:.6g} > q_max", amount)
        d = realized[h]
        moved = plant.step(x, plan, d)
        u, x_next = moved.flows, moved.volumes
        protection_count += int(np.count_nonzero(moved.protected))
        resid = inc.E @ u + inc.Ed @ d
        for c in np.flatnonzero(np.abs(resid) > HARD_TOL * np.maximum(1.0, np.abs(inc.Ed @ d))):
            hard(
                f"hour {h}: complex node {net.complex_nodes[c].id} unbalanced by "
                f"{resid[c]:.6g} m3/h",
                float(abs(resid[c])),
            )
        out = inc.S @ u
        for s in np.flatnonzero(out > capacity + HARD_TOL * np.maximum(1.0, capacity)):
            hard(
                f"hour {h}: source {net.sources[s].id} delivers {out[s]:.6g} > capacity",
                float(out[s] - capacity[s]),
            )
        tol_v = HARD_TOL * np.maximum(1.0, v_max)
        for j in np.flatnonzero(x_next < v_min - tol_v):
            hard(
                f"hour {h}: tank {net.tanks[j].id} volume {x_next[j]:.6g} < v_min",
                float(v_min[j] - x_next[j]),
            )
        for j in np.flatnonzero(x_next > v_max + tol_v):
            hard(
                f"hour {h}: tank {net.tanks[j].id} volume {x_next[j]:.6g} > v_max",
                float(x_next[j] - v_max[j]),
            )
        x_next = np.clip(x_next, v_min, v_max)
        below = np.maximum(v_safe - x_next, 0.0)
        below[below <= tol_v] = 0.0
        safety_count += int(np.count_nonzero(below))
        safety_amount += float(below.sum()) * dt

        price_now = prices[0]
        total = float(price_now @ u) * dt
        w = float(water_price @ out) * dt
        water += w
        electricity += total - w

        x = x_next
        u_last = u
        volumes.append(x.copy())
        flows.append(u)
        planned.append(plan)
        demand.append(d.copy())
        forecasts.append(fc[0])

    return ClosedLoopResult(
        start_hour=start,
        volumes=np.array(volumes),
        flows=np.array(flows).reshape(hours, net.n_actuators),
        planned=np.array(planned).reshape(hours, net.n_actuators),
        demand=np.array(demand).reshape(hours, net.n_demands),
        forecast=np.array(forecasts).reshape(hours, net.n_demands),
        cost=electricity + water,
        electricity_cost=electricity,
        water_cost=water,
        safety_count=safety_count,
        safety_amount=safety_amount,
        protection_count=protection_count,
        hard_count=hard_count,
        hard_amount=hard_amount,
        hard_messages=messages,
        solve_times=times,
        infos=infos,
    )
