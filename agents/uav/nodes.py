"""The UAV formation on the node runtime: simulator, linear MPCs and planners as nodes.

Topics (one per vehicle ``v``): ``uav/state/<v>`` (the 12 states, from the
simulator), ``uav/voltage/<v>`` (the four motor voltages, from the vehicle's
linear MPC), ``uav/setpoint/<v>`` (the position set-point, from the planner).

Timing. The simulator runs at phase 0 with period ``T_s``: at ``k T_s`` it
integrates the vehicles over ``[(k-1) T_s, k T_s]`` with the newest voltages and
publishes ``x(k)``. Each linear MPC runs at phase ``T_s / 2``: it reads
``x(k)`` and publishes the voltages for ``[k T_s, (k+1) T_s)`` (the computation
is taken to fit in the first half of the interval). Planners run at phase
``T_s / 4`` with period ``T_hyb``: they read ``x(k)`` and publish a set-point
that the linear MPC uses from its release at ``k T_s + T_s / 2`` on. The data
flow therefore does not depend on the order of nodes released together, and the
same nodes give the same trajectory in lock-step and (up to late samples) over
Zenoh in wall time.

Faults. A linear MPC always tracks the newest set-point it has: if its planner
dies, the vehicle goes to the last set-point and hovers there. A planner that
sees a neighbour's position ``age`` seconds old treats the neighbour as a ball
of radius ``vehicle_radius + neighbour_speed * max(0, age - T_s)`` (the
farthest it can have moved since), so a stale neighbour only ever makes the
planner more careful.

:func:`make_nodes` is the factory of ``paracoord node agents.uav.nodes:make_nodes``
(the process runs of ``paracoord uav simulate --bus``); :func:`simulate` runs the
same nodes under :class:`runtime.lockstep.LockstepRunner`.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from agents.hierarchical.components import Timebase
from agents.uav import hybrid
from agents.uav.geometry import vehicle_tetra
from agents.uav.linear_mpc import LinearMPC, LinearMPCTuning
from agents.uav.potential import reference
from agents.uav.scenario import Scenario, Vehicle, load
from plants.quadcopter import T_S, simulate_interval
from protocol.qos import SETPOINT, STATE
from protocol.samples import Payload, Vector, decode_sample
from runtime.lockstep import LockstepRunner
from runtime.node import Inputs, Node, Topic
from runtime.replay import TimingReplay

__all__ = ["PLANNERS", "CentralPlanner", "HybridPlanner", "PotentialPlanner", "Stabilizer",
           "UavResult", "UavSimulator", "make_nodes", "simulate", "topic"]

PLANNERS = ("decentralized", "centralized", "potential")


def topic(kind: str, vehicle: str) -> str:
    """Topic name ``uav/<kind>/<vehicle>`` (kind: state, voltage, setpoint)."""
    return f"uav/{kind}/{vehicle}"


def _state_topic(v: str) -> Topic[Vector]:
    return Topic(topic("state", v), Vector, STATE)


def _grid(ts: float) -> float:
    """Snap a scenario time to the ``T_s`` grid: Unix release times carry ~1e-7 s of rounding,
    which must not move a release that falls on a take-off time to the other side of it."""
    return round(ts / T_S) * T_S


def _vec(inputs: Inputs, port: str) -> np.ndarray | None:
    v = inputs.value(port)
    return None if v is None else np.asarray(v.values, dtype=float)


class UavSimulator(Node):
    """Integrates every vehicle (RK4, 10 substeps per ``T_s``) and publishes the states."""

    kind = "simulator"

    def __init__(self, sc: Scenario, timebase: Timebase | None = None, name: str = "sim") -> None:
        self.tb = tb = timebase or Timebase()
        period = tb.period(T_S)
        self.sc = sc
        self._s = {v.name: np.r_[np.zeros(3), v.start, np.zeros(6)] for v in sc.vehicles}
        self._k: int | None = None
        #: Intervals integrated without a release of their own (wall time, late simulator).
        self.skipped = 0
        super().__init__(name, period, tb.phase(0.0, period),
                         inputs={f"voltage.{v}": Topic(topic("voltage", v), Vector, SETPOINT)
                                 for v in sc.names},
                         outputs={f"state.{v}": _state_topic(v) for v in sc.names},
                         timing_from_s=tb.t0)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        ts = self.tb.scenario_time(t)
        if ts < -0.5 * T_S:
            # Before the start the vehicles stand at their start: publish it, so that a
            # planner released just after t = 0 has x(0) even while the t = 0 sample is
            # still on its way (over Zenoh it missed its first release that way).
            return {f"state.{v}": Vector(values=self._s[v].copy()) for v in self.sc.names}
        k = round(ts / T_S)
        if self._k is not None and k > self._k:
            # In wall time a late simulator skips releases; the vehicles fly on meanwhile, so
            # every elapsed interval is integrated (in lock-step there is always exactly one).
            steps = k - self._k
            self.skipped += steps - 1
            for v in self.sc.names:
                V = _vec(inputs, f"voltage.{v}")
                for _ in range(steps):
                    self._s[v] = simulate_interval(self._s[v], np.zeros(4) if V is None else V)
        self._k = k
        return {f"state.{v}": Vector(values=self._s[v].copy()) for v in self.sc.names}

    def status_fields(self) -> dict[str, Any]:
        return {"skipped_intervals": self.skipped}


class Stabilizer(Node):
    """One vehicle's linear MPC (48): motors off before take-off, then tracks the set-point."""

    kind = "stabilizer"

    def __init__(self, sc: Scenario, vehicle: str, tuning: LinearMPCTuning | None = None,
                 timebase: Timebase | None = None) -> None:
        self.tb = tb = timebase or Timebase()
        period = tb.period(T_S)
        self.vehicle = sc.vehicle(vehicle)
        self.mpc = LinearMPC(tuning)
        self._flying = False
        self._hold: np.ndarray | None = None
        #: Wall time of every MPC solve (s).
        self.times: list[float] = []
        super().__init__(f"lmpc-{vehicle}", period, tb.phase(0.5 * T_S, period),
                         inputs={"state": _state_topic(vehicle),
                                 "setpoint": Topic(topic("setpoint", vehicle), Vector, SETPOINT)},
                         outputs={"voltage": Topic(topic("voltage", vehicle), Vector, SETPOINT)},
                         timing_from_s=tb.t0)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        ts = _grid(self.tb.scenario_time(t) - 0.5 * T_S)
        s = _vec(inputs, "state")
        if ts < -0.5 * T_S or s is None:
            return {}
        if ts < self.vehicle.takeoff - 1e-9:
            return {"voltage": Vector(values=np.zeros(4))}
        if not self._flying:
            self._flying = True
            self.mpc.reset()  # motors spun up to hover voltage at take-off
            self._hold = s[3:6].copy()
        ref = _vec(inputs, "setpoint")
        t0 = time.perf_counter()
        u = self.mpc.control(s, self._hold if ref is None else ref)
        self.times.append(time.perf_counter() - t0)
        return {"voltage": Vector(values=u)}

    def status_fields(self) -> dict[str, Any]:
        return _time_fields(self.times)


def _time_fields(times: list[float]) -> dict[str, Any]:
    if not times:
        return {"solves": 0}
    return {"solves": len(times), "solve_mean_ms": 1e3 * float(np.mean(times)),
            "solve_max_ms": 1e3 * float(np.max(times))}


def _time_limited(sol: hybrid.HybridSolution, params: hybrid.HybridParams) -> bool:
    """Whether the solve may have been cut by its time limit (it took nearly as long)."""
    return params.time_limit > 0 and sol.time_s >= 0.95 * params.time_limit


class _PlannerBase(Node):
    kind = "planner"

    def status_fields(self) -> dict[str, Any]:
        # A solve stopped by its time limit depends on the wall clock: a lock-step replay
        # of the run is exact only before it.
        bound = [st["t"] for st in self.stats if st.get("time_limited")]
        return {**_time_fields(self.times), "first_time_limited_s": min(bound, default=None)}

    def __init__(self, sc: Scenario, name: str, outputs: Mapping[str, Topic[Any]],
                 timebase: Timebase | None) -> None:
        self.tb = tb = timebase or Timebase()
        self.sc = sc
        period = tb.period(sc.T_hyb)
        #: Wall time of every planning step (s), and its MIQP statistics.
        self.times: list[float] = []
        self.stats: list[dict[str, Any]] = []
        super().__init__(name, period, tb.phase(0.25 * T_S, period),
                         inputs={f"state.{v}": _state_topic(v) for v in sc.names},
                         outputs=outputs, timing_from_s=tb.t0)

    def scenario_time(self, t: float) -> float:
        return _grid(self.tb.scenario_time(t) - 0.25 * T_S)

    def age(self, inputs: Inputs, v: str) -> float:
        """Age of vehicle ``v``'s newest state in scenario seconds (inf if none)."""
        a = inputs.age(f"state.{v}")
        return np.inf if a is None else a / self.tb.scale

    def margin(self, age: float) -> float:
        """Safety radius around a neighbour whose position is ``age`` s old."""
        return self.sc.vehicle_radius + self.sc.neighbour_speed * max(0.0, age - T_S)


class _VehiclePlanner(_PlannerBase):
    """A planner of one vehicle, publishing its set-point."""

    def __init__(self, sc: Scenario, vehicle: str, prefix: str,
                 timebase: Timebase | None) -> None:
        self.vehicle = sc.vehicle(vehicle)
        super().__init__(sc, f"{prefix}-{vehicle}",
                         {"setpoint": Topic(topic("setpoint", vehicle), Vector, SETPOINT)},
                         timebase)

    def flying_state(self, t: float, inputs: Inputs) -> np.ndarray | None:
        """The vehicle's newest state once it has taken off (``None`` before, or with none)."""
        s = _vec(inputs, f"state.{self.vehicle.name}")
        if self.scenario_time(t) < self.vehicle.takeoff - 1e-9:
            return None
        return s


def follower_reference(sc: Scenario, follower: Vehicle, leader_state: np.ndarray, N: int
                       ) -> np.ndarray:
    """The position a follower tracks: the leader's measured one minus the offset.

    With ``follower_prediction == "constant_velocity"`` the leader's measured
    velocity is extrapolated over the ``N`` predicted steps (the report's remark
    after (53)); shape ``(N, 3)``, else ``(3,)``.
    """
    if sc.follower_prediction == "constant_velocity":
        steps = np.arange(1, N + 1)[:, None] * sc.T_hyb
        return leader_state[3:6] + steps * leader_state[9:12] - follower.offset
    return leader_state[3:6] - follower.offset


class HybridPlanner(_VehiclePlanner):
    """Decentralized hybrid MPC of one vehicle: obstacles and neighbours, leader-follower."""

    def __init__(self, sc: Scenario, vehicle: str, timebase: Timebase | None = None,
                 params: hybrid.HybridParams | None = None) -> None:
        self.params = params or sc.hybrid
        self._r: np.ndarray | None = None
        self._plan: np.ndarray | None = None
        #: Neighbour -> safety radius used at the last release.
        self.margins: dict[str, float] = {}
        super().__init__(sc, vehicle, "plan", timebase)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        me = self.vehicle
        s = self.flying_state(t, inputs)
        if s is None:
            return {}
        p0 = s[3:6]
        if self._r is None:
            self._r = p0.copy()  # what the linear MPC holds until the first set-point
        if me.leader is None:
            target = me.target
        else:
            sl = _vec(inputs, f"state.{me.leader}")
            target = p0 if sl is None else follower_reference(self.sc, me, sl, self.params.N)
        obstacles = [(0, o.planned, o.safety) for o in self.sc.obstacles]
        self.margins = {}
        for v in self.sc.names:
            sv = _vec(inputs, f"state.{v}")
            if v == me.name or sv is None:
                continue
            rad = self.margin(self.age(inputs, v))
            self.margins[v] = rad
            obstacles.append((0, vehicle_tetra(sv[3:6], rad), None))
        prob = hybrid.HybridProblem(
            p0=p0[None], r_prev=self._r[None],
            tracking=[hybrid.Tracking(((0, 1.0),), np.asarray(target))],
            obstacles=obstacles, previous=self._plan)
        t0 = time.perf_counter()
        sol = hybrid.solve(prob, self.params)
        self.times.append(time.perf_counter() - t0)
        self.stats.append({"t": self.scenario_time(t), "status": sol.status, "n_bin": sol.n_bin,
                           "nodes": sol.nodes, "time_limited": _time_limited(sol, self.params)})
        self._plan = sol.dR
        self._r = sol.r[0].copy()
        return {"setpoint": Vector(values=self._r.copy())}


class CentralPlanner(_PlannerBase):
    """Centralized hybrid MPC: one MIQP for every flying vehicle (the macromodel)."""

    def __init__(self, sc: Scenario, timebase: Timebase | None = None,
                 params: hybrid.HybridParams | None = None) -> None:
        self.params = params or sc.central
        self._r: dict[str, np.ndarray] = {}
        self._plan: tuple[tuple[str, ...], np.ndarray] | None = None
        super().__init__(sc, "plan-central",
                         {f"setpoint.{v}": Topic(topic("setpoint", v), Vector, SETPOINT)
                          for v in sc.names}, timebase)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        ts = self.scenario_time(t)
        states = {v: sv for v in self.sc.names if (sv := _vec(inputs, f"state.{v}")) is not None}
        pos = {v: sv[3:6] for v, sv in states.items()}
        flying = tuple(v.name for v in self.sc.vehicles
                       if ts >= v.takeoff - 1e-9 and v.name in pos)
        if not flying:
            return {}
        idx = {v: i for i, v in enumerate(flying)}
        for v in flying:
            self._r.setdefault(v, pos[v].copy())
        tracking = []
        for v in flying:
            veh = self.sc.vehicle(v)
            if veh.leader is None:
                tracking.append(hybrid.Tracking(((idx[v], 1.0),), veh.target))
            elif self.sc.central_formation == "reference" and veh.leader in states:
                # (58) with the decentralized planners' reference y_Ht for each follower.
                tracking.append(hybrid.Tracking(
                    ((idx[v], 1.0),),
                    follower_reference(self.sc, veh, states[veh.leader], self.params.N)))
            elif veh.leader in idx:
                tracking.append(hybrid.Tracking(((idx[v], 1.0), (idx[veh.leader], -1.0)),
                                                -veh.offset))
            else:
                tracking.append(hybrid.Tracking(((idx[v], 1.0),), pos[veh.leader] - veh.offset))
        obstacles = [(i, o.planned, o.safety) for i in range(len(flying))
                     for o in self.sc.obstacles]
        for g in self.sc.names:
            if g not in idx and g in pos:  # on the ground: a fixed obstacle
                rad = self.margin(self.age(inputs, g))
                obstacles += [(i, vehicle_tetra(pos[g], rad), None) for i in range(len(flying))]
        pair = vehicle_tetra(np.zeros(3), self.sc.vehicle_radius)
        pairs = [(i, j, pair) for i in range(len(flying)) for j in range(i + 1, len(flying))]
        prev = self._plan[1] if self._plan is not None and self._plan[0] == flying else None
        prob = hybrid.HybridProblem(p0=np.array([pos[v] for v in flying]),
                                    r_prev=np.array([self._r[v] for v in flying]),
                                    tracking=tracking, obstacles=obstacles, pairs=pairs,
                                    previous=prev)
        t0 = time.perf_counter()
        sol = hybrid.solve(prob, self.params)
        self.times.append(time.perf_counter() - t0)
        self.stats.append({"t": ts, "status": sol.status, "n_bin": sol.n_bin,
                           "nodes": sol.nodes, "pairs_added": sol.pairs_added,
                           "time_limited": _time_limited(sol, self.params)})
        self._plan = (flying, sol.dR)
        out = {}
        for v in flying:
            self._r[v] = sol.r[idx[v]].copy()
            out[f"setpoint.{v}"] = Vector(values=self._r[v].copy())
        return out


class PotentialPlanner(_VehiclePlanner):
    """Potential-field planner (59)-(65) of one vehicle, at the planning period ``T_hyb``."""

    def __init__(self, sc: Scenario, vehicle: str, timebase: Timebase | None = None) -> None:
        super().__init__(sc, vehicle, "pf", timebase)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        me = self.vehicle
        s = self.flying_state(t, inputs)
        if s is None:
            return {}
        if me.leader is None:
            target = me.target
        else:
            sl = _vec(inputs, f"state.{me.leader}")
            target = (s[3:6] if sl is None else sl[3:6]) - me.offset
        others = [v[3:6] for n in self.sc.names if n != me.name
                  and (v := _vec(inputs, f"state.{n}")) is not None]
        t0 = time.perf_counter()
        r = reference(s[3:6], s[9:12], target, others, [o.sphere for o in self.sc.obstacles],
                      self.sc.potential)
        self.times.append(time.perf_counter() - t0)
        return {"setpoint": Vector(values=r)}


def lmpc_tuning(sc: Scenario, planner: str) -> LinearMPCTuning:
    """Linear MPC tuning of a run: report 4.6, with ``z <= 22.4`` for potential fields."""
    if planner == "potential" and np.isfinite(sc.z_max_potential):
        return LinearMPCTuning(z_max=sc.z_max_potential)
    return LinearMPCTuning()


def planner_nodes(sc: Scenario, planner: str, tb: Timebase | None = None) -> list[Node]:
    """The planner node(s) of ``planner``."""
    if planner == "decentralized":
        return [HybridPlanner(sc, v, tb) for v in sc.names]
    if planner == "centralized":
        return [CentralPlanner(sc, tb)]
    if planner == "potential":
        return [PotentialPlanner(sc, v, tb) for v in sc.names]
    raise ValueError(f"field 'planner': expected one of {list(PLANNERS)}, got {planner!r}")


def plant_nodes(sc: Scenario, planner: str, tb: Timebase | None = None) -> list[Node]:
    """Simulator and every vehicle's linear MPC."""
    tuning = lmpc_tuning(sc, planner)
    return [UavSimulator(sc, tb), *[Stabilizer(sc, v, tuning, tb) for v in sc.names]]


def make_nodes(role: str, planner: str, scenario: str = "formation", t0: float = 0.0,
               scale: float = 1.0, index: int | None = None) -> list[Node]:
    """Node factory: ``role="plant"`` (simulator and linear MPCs) or ``"planner"``.

    ``index`` picks one planner node (one vehicle's, for the decentralized and
    potential-field planners) so that each runs, and can be killed, as a process.
    """
    if planner not in PLANNERS:
        raise ValueError(f"field 'planner': expected one of {list(PLANNERS)}, got {planner!r}")
    sc = load(scenario)
    tb = Timebase(float(t0), float(scale))
    if role == "plant":
        return plant_nodes(sc, planner, tb)
    if role == "planner":
        nodes = planner_nodes(sc, planner, tb)
        if index is not None:
            if not 0 <= int(index) < len(nodes):
                raise ValueError(f"field 'index': {planner} has {len(nodes)} planner node(s)")
            nodes = [nodes[int(index)]]
        return nodes
    raise ValueError(f"field 'role': expected 'plant' or 'planner', got {role!r}")


@dataclass
class UavResult:
    """A run's trajectories (at every ``T_s``) and step times.

    Attributes
    ----------
    t : ndarray
        Sample times (s).
    states, volts, setpoints : dict of ndarray
        Per vehicle: states ``(K, 12)``, voltages applied in ``[t_k, t_k+1)``
        ``(K, 4)``, set-point in force ``(K, 3)``.
    linear_times, planner_times : dict of list
        Per node, wall time of every solve (s).
    planner_stats : dict of list
    wall_s : float
        Wall time of the run.
    """

    scenario: Scenario
    planner: str
    t: np.ndarray
    states: dict[str, np.ndarray]
    volts: dict[str, np.ndarray]
    setpoints: dict[str, np.ndarray]
    linear_times: dict[str, list[float]] = field(default_factory=dict)
    planner_times: dict[str, list[float]] = field(default_factory=dict)
    planner_stats: dict[str, list[dict[str, Any]]] = field(default_factory=dict)
    wall_s: float = 0.0

    @property
    def positions(self) -> dict[str, np.ndarray]:
        """Per vehicle, positions ``(K, 3)``."""
        return {v: s[:, 3:6] for v, s in self.states.items()}


def _series(samples: list[Any], key: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    items = [decode_sample(s.payload, Vector) for s in samples if s.key == key]
    if not items:
        return np.zeros(0), np.zeros((0, n))
    return (np.array([s.t for s in items]),
            np.vstack([np.asarray(s.value.values, dtype=float) for s in items]))


def hold_series(t_src: np.ndarray, v_src: np.ndarray, t: np.ndarray, default: np.ndarray
                ) -> np.ndarray:
    """The newest value of ``(t_src, v_src)`` at or before each ``t`` (``default`` before any)."""
    out = np.tile(default, (len(t), 1)).astype(float)
    if len(t_src):
        i = np.searchsorted(t_src, t + 1e-9, side="right") - 1
        ok = i >= 0
        out[ok] = v_src[i[ok]]
    return out


def simulate(sc: Scenario, planner: str, duration: float | None = None, *,
             stop: Mapping[str, float] | None = None,
             progress: Callable[[float], None] | None = None,
             chunk_s: float = 10.0,
             replay: Mapping[str, TimingReplay] | None = None) -> UavResult:
    """Run the formation's nodes in lock-step simulated time on the in-process bus.

    Parameters
    ----------
    sc : Scenario
    planner : str
        One of :data:`PLANNERS`.
    duration : float, optional
        Simulated seconds (default the scenario's).
    stop : mapping, optional
        Node name -> simulated time from which it makes no release (a dead node).
    progress : callable, optional
        Called with the simulated time reached after every chunk.
    chunk_s : float
        Simulated seconds between progress calls.
    replay : mapping, optional
        Node name -> timing faults of a wall-time run to reproduce (the bus run
        of the same nodes, :func:`paracoord.commands.uav_bus.run_bus`).

    Raises
    ------
    RuntimeError
        If a node's step failed.
    """
    end = sc.duration if duration is None else float(duration)
    nodes = [*plant_nodes(sc, planner), *planner_nodes(sc, planner)]
    deployment = "uav-lockstep"
    w0 = time.perf_counter()
    with LockstepRunner(nodes, deployment, watch_period_s=T_S, replay=replay) as runner:
        for name, t_stop in (stop or {}).items():
            runner.stop_node_at(name, t_stop)
        t = 0.0
        while t < end - 1e-12:
            t = min(end, t + chunk_s)
            result = runner.run(t)
            failed = [e for e in result.events if e.kind == "failed"]
            if failed:
                raise RuntimeError(f"node {failed[0].node} failed at t={failed[0].t:g}: "
                                   f"{failed[0].detail}")
            if progress is not None:
                progress(t)
        samples = result.samples
    wall = time.perf_counter() - w0
    return collect(sc, planner, samples, deployment, nodes, end, wall)


def collect(sc: Scenario, planner: str, samples: list[Any], deployment: str,
            nodes: list[Node], end: float, wall: float) -> UavResult:
    """Trajectories of recorded ``(key, payload)`` samples (lock-step runs)."""
    pre = f"paracoord/{deployment}/topic/"
    states, volts, sets = {}, {}, {}
    t_grid = None
    for v in sc.names:
        ts, X = _series(samples, pre + topic("state", v), 12)
        keep = ts <= end + 1e-9
        ts, X = ts[keep], X[keep]
        t_grid = ts if t_grid is None else t_grid
        states[v] = X
        tv, U = _series(samples, pre + topic("voltage", v), 4)
        # The voltage published at k T_s + T_s / 2 acts on [k T_s, (k+1) T_s).
        volts[v] = hold_series(tv - 0.5 * T_S, U, ts, np.zeros(4))
        tr, R = _series(samples, pre + topic("setpoint", v), 3)
        sets[v] = hold_series(tr + 0.25 * T_S, R, ts, sc.vehicle(v).start)
    res = UavResult(scenario=sc, planner=planner, t=t_grid if t_grid is not None else np.zeros(0),
                    states=states, volts=volts, setpoints=sets, wall_s=wall)
    for n in nodes:
        if isinstance(n, Stabilizer):
            res.linear_times[n.name] = list(n.times)
        elif isinstance(n, _PlannerBase):
            res.planner_times[n.name] = list(n.times)
            res.planner_stats[n.name] = list(n.stats)
    return res
