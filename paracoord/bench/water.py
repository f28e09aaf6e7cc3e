"""``paracoord bench water``: the report's water-network MPC study (section 5.6).

A closed loop of ``S`` hourly MPC steps (:func:`plants.water.simulate_closed_loop`)
is driven by the centralized reference solution (PIQP), so that every method solves
the same sequence of QPs; at every step each distributed method solves the
same QP as well:

- ``centralized``: PIQP on the stacked QP (the reference);
- ``lbfgs``: dual decomposition with L-BFGS, stopped at the report's criterion
  (maximum flow error below 0.01 m3/h against the centralized solution of the
  same step), warm-started from the previous step's multipliers;
- ``admm``: ADMM consensus at ``--tol`` (cold start: ADMM has no warm start);
- ``parametric``: parametric coordination (exact), warm-started from the
  previous step's multipliers shifted by one hour (the last hour's kept last,
  see :func:`shift_multipliers`).

Times per method and step:

- ``time_s``: sequential, agents in this process (``InProcessTransport``);
- ``parallel_time_s``: agents in ``--workers`` worker processes
  (``ProcessPoolTransport``; pool start-up excluded);
- ``critical_path_time_s``: a model, not a measurement: the in-process
  coordinator time plus, for every round, the slowest agent of that round.

Flow differences are ``max |flow - reference flow|`` over the whole planned
horizon and all steps (:meth:`plants.water.MpcLayout.flows`), in m3/h; the
reference is PIQP at tolerance 1e-12 (the timed centralized row is PIQP at
its default 1e-9, whose own flow error is reported too).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from tqdm import tqdm

from agents.qp.local_agent import LocalAgent
from coordinator.baselines.admm import AdmmSettings, solve_admm
from coordinator.baselines.centralized import WarmPIQP, solve_centralized
from coordinator.baselines.lbfgs import LbfgsSettings, solve_lbfgs
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.result import SolveResult
from coordinator.transport import AgentTransport, InProcessTransport, ProcessPoolTransport
from paracoord.bench.random_qp import machine_description
from paracoord.cli_args import (
    int_list,
    method_list,
    nonnegative_int,
    positive_float,
    positive_int,
    writable_directory,
)
from plants.water import (
    MpcLayout,
    MpcWeights,
    Network,
    build_centralized_size,
    simulate_closed_loop,
)
from plants.water.mpc import MpcBuilder, stage_shift
from plants.water.network_source import load_network_source, partition_network
from protocol.problem import CoupledProblem

NETWORKS = ("dwn3", "medium", "barcelona")
METHODS = ("centralized", "lbfgs", "admm", "parametric")
DISTRIBUTED = ("lbfgs", "admm", "parametric")
#: Agents (groups of tanks) per network when ``--agents`` is not given.
DEFAULT_AGENTS = {"dwn3": 2, "medium": 4, "barcelona": 8}
#: The report's L-BFGS stopping criterion: maximum flow error in m3/h.
FLOW_TOL = 0.01
#: Tolerance of the reference solution (PIQP) against which flows are compared.
REFERENCE_TOL = 1e-12
#: Warm PIQP instances kept across the loop; each step's timed baseline is the fastest.
#: A PIQP instance runs at one of two speeds, fixed when it is created: on the 24 h
#: Barcelona-size loop five instances fed the same steps took 0.43-0.54 s or 0.96-1.06 s
#: per warm step, two of the five the slow one; one instance alone made the baseline a
#: coin toss.
WARM_PIQP_INSTANCES = 3

CRITICAL_PATH_NOTE = (
    "model, not a measurement: in-process coordinator time plus the slowest agent of every "
    "round (agents timed one by one in this process)"
)


@dataclass(frozen=True)
class WaterBenchConfig:
    """What ``paracoord bench water`` runs (one typed table of defaults).

    Attributes
    ----------
    network : str
        ``dwn3``, ``medium`` or ``barcelona``.
    network_file : str or None
        A ``paracoord-water/1`` file or an EPANET ``.inp`` (overrides ``network``).
    scale : int or None
        If given, ``scaled_network(scale)`` (that many Barcelona-size copies).
    horizon : int
        MPC horizon ``N`` (h).
    steps : int
        Closed-loop MPC steps ``S``.
    agents : int or None
        Groups of tanks (default per network, times ``scale``).
    workers : int
        Worker processes of the parallel runs (0 or 1: no parallel runs).
    methods : tuple of str
        Methods to run (``centralized`` always runs: it is the reference).
    seed : int
        Network and demand seed.
    tol : float
        ADMM coupling tolerance.
    max_iterations : int
        Round limit of the parametric coordinator and of L-BFGS.
    admm_max_iterations : int
        Round limit of ADMM.
    cold_start : {"interior_point", "none"}
        How the parametric coordinator starts the cold first step
        (:class:`coordinator.parametric.ParametricSettings`): the distributed
        interior-point method, or the exact Newton steps from zeros.
    show_progress : bool
        Progress bar on stderr.
    """

    network: str = "medium"
    network_file: str | None = None
    scale: int | None = None
    horizon: int = 24
    steps: int = 3
    agents: int | None = None
    workers: int = 2
    methods: tuple[str, ...] = METHODS
    seed: int = 0
    tol: float = 1e-6
    max_iterations: int = 2000
    admm_max_iterations: int = 500
    cold_start: str = "interior_point"
    show_progress: bool = True

    def n_agents(self) -> int:
        """Agents used (the default scales with ``scale``)."""
        if self.agents is not None:
            return self.agents
        base = 8 if self.network_file else DEFAULT_AGENTS["barcelona" if self.scale else
                                                          self.network]
        return base * (self.scale or 1)


def shift_multipliers(lam: np.ndarray, layout: MpcLayout) -> np.ndarray:
    """Coupling multipliers of one MPC step moved one hour ahead, the last hour kept last.

    Coupling row ``t * n_int + i`` is interaction flow ``i`` at step ``t``
    (:class:`plants.water.MpcLayout`), so the warm start of the next step is
    ``lam[t + 1]`` at ``t``, except at the end: the last hour's multipliers carry the
    end of the horizon (they differ from the hours before), so they stay on the new
    last hour, and the new last-but-one hour, an inner hour now, repeats the previous
    last-but-one. Measured on the Barcelona-size 24 h loop (10 steps, the nine warm
    ones): 10,503 active-set changes, 14.9 rounds and 7.57 effective iterations per
    warm step, against 12,362, 16.4 and 8.21 with the last hour repeated (10 h, 8
    steps: 13.0 against 13.4 rounds).
    """
    n_int = layout.interactions.shape[0]
    if n_int == 0 or lam.size != layout.horizon * n_int:
        return np.asarray(lam, dtype=float).copy()
    grid = np.asarray(lam, dtype=float).reshape(layout.horizon, n_int)
    last = layout.horizon - 1
    if last == 0:
        return grid.ravel().copy()
    return np.vstack([grid[1:last], grid[last - 1 : last], grid[last:]]).ravel()


class TimedTransport(AgentTransport):
    """In-process agents called one by one, each call timed (for the critical-path model).

    ``rounds`` holds, for every :meth:`call`, the list of agent times in seconds;
    ``answer_times`` the times of every ``piece`` and ``trace`` answer.
    """

    def __init__(self, problem: CoupledProblem) -> None:
        self._inner = InProcessTransport(problem)
        self.rounds: list[list[float]] = []
        self.answer_times: list[float] = []

    @property
    def names(self) -> list[str]:
        return self._inner.names

    @property
    def rows(self) -> dict[str, np.ndarray]:
        return self._inner.rows

    def agent(self, name: str) -> LocalAgent:
        """The agent object named ``name``."""
        return self._inner.agent(name)

    def call(self, method: str, args: Mapping[str, Sequence[Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        times = []
        for name, a in args.items():
            t0 = time.perf_counter()
            out.update(self._inner.call(method, {name: a}))
            times.append(time.perf_counter() - t0)
        if method != "update":
            self.rounds.append(times)
        if method in ("piece", "trace"):
            self.answer_times.extend(times)
        return out

    def critical_path(self, total: float, since: int = 0) -> float:
        """Coordinator time (``total`` minus the agent time of rounds ``since..``) plus the
        slowest agent of each of those rounds."""
        rounds = self.rounds[since:]
        agent_sum = sum(sum(r) for r in rounds)
        slowest = sum(max(r) for r in rounds if r)
        return max(total - agent_sum, 0.0) + slowest


def _update_args(problem: CoupledProblem) -> dict[str, tuple]:
    """Per-agent arguments of the in-place ``update`` of an MPC step (vectors and shift)."""
    horizon = int(problem.meta.get("horizon", 0) or 0)
    out = {}
    for s in problem.subproblems:
        vectors: dict[str, Any] = {"f": s.f, "b": s.b, "beq": s.beq, "lb": s.lb, "ub": s.ub}
        if horizon:
            vectors["shift"] = stage_shift(s.n_vars, s.n_eq, s.n_ineq, horizon)
        out[s.name] = (vectors,)
    return out


@dataclass
class _MethodTrace:
    status: list[str] = field(default_factory=list)
    messages: list[str] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    effective_iterations: list[float] = field(default_factory=list)
    time_s: list[float] = field(default_factory=list)
    update_time_s: list[float] = field(default_factory=list)
    setup_time_s: list[float] = field(default_factory=list)
    parallel_time_s: list[float] = field(default_factory=list)
    parallel_iterations: list[int] = field(default_factory=list)
    critical_path_time_s: list[float] = field(default_factory=list)
    flow_diff: list[float] = field(default_factory=list)
    applied_flows: list[np.ndarray] = field(default_factory=list)
    first_plan: np.ndarray | None = None
    counts: dict[str, list[float]] = field(default_factory=dict)
    agent_stats: dict[str, float] = field(default_factory=dict)
    answer_times: list[float] = field(default_factory=list)
    #: Other timings of the centralized baseline per step (``cold_time_s``, ...).
    variant_times: dict[str, list[float]] = field(default_factory=dict)
    #: Parametric: per step, one entry per Newton step (see :func:`_newton_log`).
    newton: list[list[dict[str, float | int]]] = field(default_factory=list)

    def count(self, key: str, value: float) -> None:
        self.counts.setdefault(key, []).append(float(value))

    def summary(self) -> dict[str, Any]:
        def mean(values: Sequence[float]) -> float | None:
            return float(np.mean(values)) if len(values) else None

        statuses: dict[str, int] = {}
        for s in self.status:
            statuses[s] = statuses.get(s, 0) + 1
        out: dict[str, Any] = {
            "status": statuses,
            "mean_iterations": mean(self.iterations),
            "mean_effective_iterations": mean(self.effective_iterations),
            "mean_time_s": mean(self.time_s),
            "max_time_s": float(np.max(self.time_s)) if self.time_s else None,
            "parallel_time_s": mean(self.parallel_time_s),
            "critical_path_time_s": mean(self.critical_path_time_s),
            "max_flow_diff": _finite_max(self.flow_diff),
            "mean_setup_time_s": mean(self.setup_time_s),
            "mean_update_time_s": mean(self.update_time_s),
            "per_step": {
                "iterations": list(self.iterations),
                "effective_iterations": [round(v, 4) for v in self.effective_iterations],
                "time_s": list(self.time_s),
                "parallel_time_s": list(self.parallel_time_s),
                "critical_path_time_s": list(self.critical_path_time_s),
                "flow_diff": [v if np.isfinite(v) else None for v in self.flow_diff],
                **{k: list(v) for k, v in self.counts.items()},
            },
        }
        for key, values in self.variant_times.items():
            out[key] = mean(values)
            out["per_step"][key] = list(values)
        for key, values in self.counts.items():
            out[f"mean_{key}"] = mean(values)
        if len(self.iterations) > 1:
            # Step 1 starts cold; the later ones are the warm-started closed loop.
            out["warm_steps"] = {
                "steps": len(self.iterations) - 1,
                "mean_iterations": mean(self.iterations[1:]),
                "max_iterations": int(max(self.iterations[1:])),
                "mean_effective_iterations": mean(self.effective_iterations[1:]),
                "max_effective_iterations": float(max(self.effective_iterations[1:])),
                "mean_time_s": mean(self.time_s[1:]),
                "parallel_time_s": mean(self.parallel_time_s[1:]),
                "critical_path_time_s": mean(self.critical_path_time_s[1:]),
                **{f"mean_{k}": mean(v[1:]) for k, v in self.counts.items()},
            }
            for key, values in self.variant_times.items():
                out["warm_steps"][key] = mean(values[1:])
        if self.newton:
            out["per_step"]["newton"] = self.newton
        if any(self.messages):
            # Why a step did not end optimal, one line per step ("" for optimal steps).
            out["per_step"]["messages"] = list(self.messages)
        missing = int(np.sum(~np.isfinite(self.flow_diff))) if self.flow_diff else 0
        if missing:
            out["steps_without_solution"] = missing
        if self.parallel_iterations and self.parallel_iterations != self.iterations:
            out["per_step"]["parallel_iterations"] = list(self.parallel_iterations)
        if self.agent_stats:
            out["agent_per_step"] = dict(self.agent_stats)
        if self.answer_times:
            out["agent_time_per_piece_ms"] = 1e3 * float(np.mean(self.answer_times))
        served = self.counts.get("served_from_region")
        answers = self.counts.get("agent_answers")
        if served and answers and sum(answers):
            out["served_from_region_share"] = float(sum(served) / sum(answers))
        return out


#: Fields of a Newton step kept in ``per_step.newton``.
_NEWTON_FIELDS = ("residual", "t", "kinks", "flat_rows")


def _newton_log(trace: Sequence[Mapping[str, Any]]) -> list[dict[str, float | int]]:
    """The Newton steps of one parametric solve: coupling residual before the step, the
    step ``t`` on its ray, the kinks of the summed dual on the ray's traced part and the
    coupling rows without curvature in the Newton system; last, the residual where the
    solve stopped (that entry has only ``residual``)."""
    steps = [{key: entry[key] for key in _NEWTON_FIELDS} for entry in trace
             if all(key in entry for key in _NEWTON_FIELDS)]
    if trace and "residual" in trace[-1] and "t" not in trace[-1]:
        steps.append({"residual": trace[-1]["residual"]})
    return steps


def _finite_max(values: Sequence[float]) -> float | None:
    finite = [v for v in values if np.isfinite(v)]
    return float(np.max(finite)) if finite else None


def _flow_stop(layout: MpcLayout, reference: np.ndarray):
    def stop(xs: list[np.ndarray]) -> bool:
        return float(np.max(np.abs(layout.flows(xs) - reference))) < FLOW_TOL

    return stop


def _run_distributed(
    method: str,
    transport: AgentTransport,
    problem: CoupledProblem,
    layout: MpcLayout,
    reference_flows: np.ndarray,
    lam0: np.ndarray | None,
    cfg: WaterBenchConfig,
) -> SolveResult:
    if method == "parametric":
        settings = ParametricSettings(max_iterations=cfg.max_iterations,
                                      cold_start=cfg.cold_start)
        return solve_parametric(transport, problem.n, settings, lam0=lam0)
    if method == "lbfgs":
        settings_l = LbfgsSettings(tol=0.0, max_iterations=cfg.max_iterations)
        return solve_lbfgs(
            transport, problem.n, settings_l, lam0=lam0,
            primal_stop=_flow_stop(layout, reference_flows),
        )
    settings_a = AdmmSettings(tol=cfg.tol, max_iterations=cfg.admm_max_iterations)
    return solve_admm(transport, problem.n, settings_a)


def _flows_or_nan(layout: MpcLayout, result: SolveResult) -> np.ndarray | None:
    if not result.x:
        return None
    try:
        return layout.flows(result.x)
    except ValueError:
        return None


#: Per-step counters of the parametric method, copied from ``SolveResult.info``.
_PARAMETRIC_COUNTS = ("newton_steps", "extension_rounds", "agent_answers", "served_from_region",
                      "active_set_changes", "useful_changes", "coordinator_time_s",
                      "interior_rounds")
#: Agents' CPU phases and counts of interior-point proposals (all of them, and those made
#: because a shifted plan's set was farther than its budget), summed over the agents
#: (``LocalAgent.stats``), per step.
_AGENT_STATS = ("homotopy_s", "interior_point_s", "hessian_s", "rewind_s", "interior_point",
                "over_budget")


class _StepRunner:
    """The closed loop's solve callable: all methods on one QP; the centralized plan is applied.

    Every method keeps its state across the steps, as an MPC deployment would: the
    distributed methods keep their agents (each step an in-place update of the
    vectors, then a solve warm-started from the previous multipliers), PIQP keeps
    its setup (each step an update of the vectors, then a solve; the fastest of
    ``WARM_PIQP_INSTANCES`` instances is the timed baseline); a cold PIQP (setup and
    solve) is timed too.
    """

    def __init__(self, cfg: WaterBenchConfig, layout: MpcLayout, bar: tqdm) -> None:
        self.cfg = cfg
        self.layout = layout
        self.bar = bar
        self.methods = [m for m in DISTRIBUTED if m in cfg.methods]
        self.traces = {m: _MethodTrace() for m in ("centralized", *self.methods)}
        self.warm: dict[str, np.ndarray] = {}
        self.transports: dict[str, TimedTransport] = {}
        self.pools: dict[str, ProcessPoolTransport] = {}
        self.warm_piqp = [WarmPIQP() for _ in range(WARM_PIQP_INSTANCES)]
        self.warm_piqp_scaled = WarmPIQP(scale_cost=True)
        self.step = 0

    def close(self) -> None:
        """Stop the worker pools and collect the agents' CPU phases and proposals."""
        for method, transport in self.transports.items():
            totals: dict[str, float] = dict.fromkeys(_AGENT_STATS, 0.0)
            for name in transport.names:
                stats = transport.agent(name).stats
                for key in _AGENT_STATS:
                    totals[key] += float(stats.get(key, 0.0))
            self.traces[method].agent_stats = {k: v / max(1, self.step)
                                               for k, v in totals.items()}
        for pool in self.pools.values():
            pool.close()
        self.pools.clear()

    def __call__(self, problem: CoupledProblem, warm: Any = None) -> tuple[list[np.ndarray], dict]:
        layout = self.layout
        self.bar.set_postfix_str(f"step {self.step + 1} centralized")
        # The reference: PIQP at a tight tolerance (its default 1e-9 leaves flow errors
        # up to 1e-4 m3/h on the ill-conditioned dwn3 QPs). The timed rows are PIQP at
        # its default tolerance, as a user would run it: warm (set up once, vectors
        # updated) and cold (set up and solved every step).
        ref = solve_centralized(problem, solver="piqp", tol=REFERENCE_TOL)
        if ref.status != "optimal":
            ref = solve_centralized(problem, solver="piqp", tol=1e-10)
        if ref.status != "optimal":
            raise RuntimeError(f"centralized MPC step {self.step}: {ref.status} {ref.message}")
        ref_flows = layout.flows(ref.x)
        cold = solve_centralized(problem, solver="piqp")
        timed = min((piqp.solve(problem) for piqp in self.warm_piqp),
                    key=lambda r: (r.status != "optimal", r.solve_time_s))
        if timed.status != "optimal":
            timed = cold
        tr = self.traces["centralized"]
        tr.status.append(timed.status)
        tr.iterations.append(int(timed.iterations))
        tr.effective_iterations.append(float(timed.iterations))
        tr.time_s.append(float(timed.solve_time_s))
        scaled = self.warm_piqp_scaled.solve(problem)
        tr.variant_times.setdefault("cold_time_s", []).append(float(cold.solve_time_s))
        tr.variant_times.setdefault("scaled_cost_time_s", []).append(
            float(scaled.solve_time_s) if scaled.status == "optimal" else float("nan"))
        tr.parallel_time_s.append(float(timed.solve_time_s))
        tr.critical_path_time_s.append(float(timed.solve_time_s))
        timed_flows = _flows_or_nan(layout, timed)
        tr.flow_diff.append(
            float(np.max(np.abs(timed_flows - ref_flows))) if timed_flows is not None else np.nan
        )
        tr.applied_flows.append(ref_flows[0])
        if tr.first_plan is None:
            tr.first_plan = ref_flows
        self.bar.update(1)
        for method in self.methods:
            self.bar.set_postfix_str(f"step {self.step + 1} {method}")
            self._one(method, problem, ref_flows)
            self.bar.update(1)
        self.step += 1
        return ref.x, {}

    def _transport(self, method: str, problem: CoupledProblem, trace: _MethodTrace
                   ) -> tuple[TimedTransport, float]:
        """The method's agents for this step and the time of their in-place update."""
        transport = self.transports.get(method)
        if transport is None:
            t0 = time.perf_counter()
            transport = TimedTransport(problem)
            self.transports[method] = transport
            trace.setup_time_s.append(time.perf_counter() - t0)
            return transport, 0.0
        t0 = time.perf_counter()
        transport.call("update", _update_args(problem))
        return transport, time.perf_counter() - t0

    def _one(self, method: str, problem: CoupledProblem, ref_flows: np.ndarray) -> None:
        cfg, layout = self.cfg, self.layout
        tr = self.traces[method]
        lam0 = self.warm.get(method) if method != "admm" else None
        transport, update_s = self._transport(method, problem, tr)
        since = len(transport.rounds)
        answers = len(transport.answer_times)
        t0 = time.perf_counter()
        result = _run_distributed(method, transport, problem, layout, ref_flows, lam0, cfg)
        solve_s = time.perf_counter() - t0
        total = solve_s + update_s
        tr.status.append(result.status)
        tr.messages.append("" if result.status == "optimal" else str(result.message or ""))
        tr.iterations.append(int(result.iterations))
        tr.effective_iterations.append(float(result.effective_iterations))
        tr.time_s.append(total)
        tr.update_time_s.append(update_s)
        tr.critical_path_time_s.append(transport.critical_path(solve_s, since) + update_s)
        tr.answer_times.extend(transport.answer_times[answers:])
        if method == "parametric":
            for key in _PARAMETRIC_COUNTS:
                tr.count(key, result.info.get(key, 0.0))
            tr.newton.append(_newton_log(result.info.get("trace", [])))
        flows = _flows_or_nan(layout, result)
        if flows is None:
            tr.flow_diff.append(float("nan"))
            tr.applied_flows.append(np.full(layout.n_actuators, np.nan))
        else:
            tr.flow_diff.append(float(np.max(np.abs(flows - ref_flows))))
            tr.applied_flows.append(flows[0])
            if tr.first_plan is None:
                tr.first_plan = flows
        if result.lam is not None and method != "admm":
            self.warm[method] = shift_multipliers(result.lam, layout)
        if cfg.workers > 1:
            pool = self.pools.get(method)
            if pool is None:
                pool = ProcessPoolTransport(problem, cfg.workers)
                self.pools[method] = pool
                # Start the workers (spawn, imports, agent set-up) before the clock runs.
                pool.call("recenter", {name: () for name in pool.names})
                t0 = time.perf_counter()
            else:
                t0 = time.perf_counter()
                pool.call("update", _update_args(problem))
            par = _run_distributed(method, pool, problem, layout, ref_flows, lam0, cfg)
            tr.parallel_time_s.append(time.perf_counter() - t0)
            tr.parallel_iterations.append(int(par.iterations))


def _qp_size(net: Network, cfg: WaterBenchConfig, problem_vars: int, coupling: int) -> dict:
    variables, constraints = build_centralized_size(net, cfg.horizon, verbose=False)
    return {
        "variables": variables,
        "constraints": constraints,
        "distributed_variables": problem_vars,
        "coupling_rows": coupling,
    }


def run_water_bench(cfg: WaterBenchConfig) -> tuple[dict[str, Any], dict[str, Any]]:
    """Run the closed loop of ``cfg`` with every method.

    Returns
    -------
    report : dict
        The JSON report: ``network``, ``qp``, ``machine``, ``methods`` and notes.
    raw : dict
        Trajectories for the plots (``flows`` per method, ``traces``, ``layout``).
    """
    unknown = [m for m in cfg.methods if m not in METHODS]
    if unknown:
        raise ValueError(
            f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(METHODS)}"
        )
    net = load_network_source(cfg.network, cfg.network_file, cfg.scale, cfg.seed)
    n_agents = cfg.n_agents()
    partition = partition_network(net, n_agents)
    builder = MpcBuilder(net, partition, horizon=cfg.horizon, weights=MpcWeights())
    layout = builder.layout
    sample = builder.build()
    per_step = 1 + len([m for m in DISTRIBUTED if m in cfg.methods])
    bar = tqdm(
        total=cfg.steps * per_step, disable=not cfg.show_progress, file=sys.stderr,
        desc=f"bench water {net.name} N={cfg.horizon}",
    )
    runner = _StepRunner(cfg, layout, bar)
    start = time.perf_counter()
    try:
        loop = simulate_closed_loop(
            net, runner, hours=cfg.steps, horizon=cfg.horizon, partition=partition,
            seed=cfg.seed
        )
    finally:
        runner.close()
    wall = time.perf_counter() - start
    bar.close()
    machine = machine_description()
    machine.update(
        {
            "workers": cfg.workers,
            "OPENBLAS_NUM_THREADS": os.environ.get("OPENBLAS_NUM_THREADS"),
            "note": "shared machine: timings are noisy, compare methods as ratios of one run",
        }
    )
    methods = {m: runner.traces[m].summary() for m in runner.traces}
    ref_time = methods["centralized"]["mean_time_s"] or float("nan")
    ref_warm = methods["centralized"].get("warm_steps", {}).get("mean_time_s") or ref_time
    for m in DISTRIBUTED:
        if m in methods and methods[m]["mean_time_s"] is not None:
            row = methods[m]
            row["time_over_centralized"] = row["mean_time_s"] / ref_time
            warm = row.get("warm_steps")
            if warm:
                warm["time_over_centralized"] = warm["mean_time_s"] / ref_warm
                if warm.get("critical_path_time_s") is not None:
                    warm["critical_path_over_centralized"] = \
                        warm["critical_path_time_s"] / ref_warm
    flows_ref = np.array(runner.traces["centralized"].applied_flows)
    flow_range = float(np.ptp(flows_ref)) if flows_ref.size else 0.0
    for summary in methods.values():
        diff = summary["max_flow_diff"]
        if diff is not None and flow_range > 0:
            summary["max_flow_diff_over_range"] = diff / flow_range
    report = {
        "network": net.name,
        "horizon": cfg.horizon,
        "steps": cfg.steps,
        "agents": n_agents,
        "qp": _qp_size(net, cfg, sample.n_vars, sample.n_coupling),
        "machine": machine,
        "methods": methods,
        "flow_range": flow_range,
        "closed_loop": {
            "cost": loop.cost,
            "hard_violations": loop.hard_count,
            "level_protection": loop.protection_count,
            "wall_time_s": wall,
        },
        "notes": {
            "time_s": "sequential: agents in this process, one after another",
            "parallel_time_s": (
                f"agents in {cfg.workers} worker processes (ProcessPoolTransport) on "
                f"{machine['cpus']} cores; pool start-up excluded"
                if cfg.workers > 1 else "not measured (--workers 1)"
            ),
            "critical_path_time_s": CRITICAL_PATH_NOTE,
            "max_flow_diff": (
                "max |flow - reference flow| over the planned horizon of every step, m3/h; "
                f"reference: PIQP at tol {REFERENCE_TOL:g} (it also drives the plant)"
            ),
            "centralized": (
                "PIQP at its default tolerance (1e-9), the timed baseline: set up once, then "
                "every step an update of its vectors and a solve (time_s: the fastest of "
                f"{WARM_PIQP_INSTANCES} instances kept so, as an instance runs at one of two "
                "speeds fixed when it is created); cold_time_s: set "
                "up and solved every step; scaled_cost_time_s: warm as time_s, with PIQP's "
                "cost scaling (preconditioner_scale_cost), faster on some networks (EPANET "
                "ky12), slower on others (Net6)"),
            "distributed": (
                "agents kept across steps: every step an in-place update of their vectors "
                "(update time included in time_s), then the solve"),
            "agent_per_step": (
                "per MPC step, summed over the agents: CPU seconds of the homotopies "
                "(moves and rays, without the proposals), the interior-point proposals, the "
                "dual Hessians and the rewinds to the chosen points; interior_point: proposals "
                "made, over_budget: those made because the shifted plan's active set was more "
                "than AgentSettings.shifted_start_kinks kinks from the optimum (default 0: "
                "not optimal as it stood)"),
            "agent_time_per_piece_ms": (
                "parametric: mean wall time of one agent answer (piece or ray), in this "
                "process"),
            "served_from_region_share": (
                "parametric: share of agent answers that needed no change of the active set"),
            "newton": (
                "parametric per_step.newton: per MPC step, per Newton step the coupling "
                "residual before it, the step t on its ray (1: the full Newton step), the "
                "kinks of the summed dual on the traced ray and flat_rows, the coupling rows "
                "without curvature in its Newton system (every coupled variable at a bound); "
                "last, the residual where the solve stopped"),
            "lbfgs": f"stopped at max flow error < {FLOW_TOL} m3/h (report criterion)",
            "admm": f"stopped at scaled residuals <= {cfg.tol} or {cfg.admm_max_iterations} rounds",
            "warm_start": "parametric and lbfgs: previous step's multipliers shifted by one "
                          "hour, the last hour's kept last",
        },
    }
    raw = {
        "layout": layout,
        "traces": runner.traces,
        "net": net,
    }
    return report, raw


def run_scale_sweep(cfg: WaterBenchConfig, scales: Sequence[int]) -> dict[str, Any]:
    """:func:`run_water_bench` on ``scaled_network(k)`` for each ``k`` (report Figure 27)."""
    cases = []
    for k in scales:
        report, _ = run_water_bench(replace(cfg, scale=k, agents=None if cfg.agents is None
                                            else cfg.agents * k))
        report["scale"] = k
        cases.append(report)
    return {"sweep": cases, "machine": cases[0]["machine"] if cases else machine_description()}


# -- command line ---------------------------------------------------------------------------


def _format_table(report: dict[str, Any]) -> str:
    lines = [
        f"{report['network']}: horizon {report['horizon']} h, {report['steps']} steps, "
        f"{report['agents']} agents, QP {report['qp']['variables']} variables / "
        f"{report['qp']['constraints']} constraints",
    ]
    head = (
        f"{'method':<12} {'iters':>8} {'eff.':>8} {'seq. [s]':>9} {'par. [s]':>9} "
        f"{'crit.* [s]':>10} {'max dflow':>10} {'warm eff.':>9}  status"
    )
    lines += [head, "-" * len(head)]

    def fmt(value: float | None, spec: str) -> str:
        return "-" if value is None else format(value, spec)

    for name, row in report["methods"].items():
        lines.append(
            f"{name:<12} {fmt(row['mean_iterations'], '.1f'):>8} "
            f"{fmt(row['mean_effective_iterations'], '.1f'):>8} "
            f"{fmt(row['mean_time_s'], '.4f'):>9} "
            f"{fmt(row['parallel_time_s'], '.4f'):>9} "
            f"{fmt(row['critical_path_time_s'], '.4f'):>10} "
            f"{fmt(row['max_flow_diff'], '.1e'):>10} "
            f"{fmt(row.get('warm_steps', {}).get('mean_effective_iterations'), '.1f'):>9}  "
            f"{row['status']}"
        )
    lines.append(f"* critical path: {CRITICAL_PATH_NOTE}")
    per_step = report["methods"].get("parametric", {}).get("per_step", {})
    if per_step.get("interior_rounds") and per_step["interior_rounds"][0]:
        lines.append(
            f"parametric step 1: {int(per_step['iterations'][0])} rounds, "
            f"{int(per_step['interior_rounds'][0])} of them the interior-point start "
            "(--cold-start none: exact Newton steps from zeros)"
        )
    lines.append(
        f"flow range {report['flow_range']:.4g} m3/h; warm eff.: mean over steps 2.. "
        "(warm-started from the shifted multipliers)"
    )
    m = report["machine"]
    lines.append(
        f"machine: {m['processor']}, {m['cpus']} cpus, {m['workers']} workers, {m['platform']}"
    )
    return "\n".join(lines)


def _config_from_args(args: argparse.Namespace) -> WaterBenchConfig:
    scaled = args.scale is not None or args.scale_sweep is not None
    if args.scale is not None and args.scale_sweep is not None:
        raise ValueError("give --scale or --scale-sweep, not both")
    if scaled and args.network_file is not None:
        raise ValueError("--scale and --scale-sweep copy the generated Barcelona-size "
                         "network; they do not apply to --network-file")
    if scaled and args.network not in (None, "barcelona"):
        raise ValueError("--scale and --scale-sweep copy the generated Barcelona-size "
                         f"network; --network {args.network} does not apply")
    methods = method_list(args.methods, METHODS, "--methods")
    if "centralized" not in methods:
        methods = ("centralized", *methods)
    return WaterBenchConfig(
        network=args.network or "medium",
        network_file=args.network_file,
        scale=args.scale,
        horizon=args.horizon,
        steps=args.steps,
        agents=args.agents,
        workers=args.workers,
        methods=methods,
        seed=args.seed,
        tol=args.tol,
        max_iterations=args.max_iterations,
        admm_max_iterations=args.admm_max_iterations,
        cold_start=args.cold_start,
        show_progress=not args.no_progress,
    )


def _cmd_bench_water(args: argparse.Namespace) -> int:
    try:
        cfg = _config_from_args(args)
        if args.scale_sweep:
            report = run_scale_sweep(cfg, args.scale_sweep)
            raws = None
        else:
            report, raw = run_water_bench(cfg)
            raws = raw
    except ValueError as err:
        if args.json:
            print(json.dumps({"status": "error", "message": str(err)}))
        else:
            print(f"paracoord: error: {err}", file=sys.stderr)
        return 2
    if args.plots:
        from paracoord.bench import water_plots

        paths = (
            water_plots.plot_scale_sweep(report, args.plots)
            if args.scale_sweep
            else water_plots.write_plots(report, raws, args.plots)
        )
        print(f"plots: {', '.join(str(p) for p in paths)}", file=sys.stderr)
    if args.json:
        print(json.dumps(report, indent=2, default=_json_default))
    elif args.scale_sweep:
        print("\n\n".join(_format_table(case) for case in report["sweep"]))
    else:
        print(_format_table(report))
    return 0


def _json_default(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value).__name__}")


def register_bench(bench_subparsers: argparse._SubParsersAction) -> None:
    """Add the ``water`` target to ``paracoord bench``."""
    b = bench_subparsers.add_parser(
        "water", help="closed-loop water-network MPC: all methods per step (report sec. 5.6)"
    )
    b.add_argument("--network", choices=NETWORKS, default=None,
                   help="generated network (default medium; with --scale or --scale-sweep "
                   "only barcelona, whose copies they make)")
    b.add_argument("--network-file", default=None, metavar="FILE",
                   help="a paracoord-water/1 file (paracoord water import) or an EPANET .inp; "
                   "overrides --network")
    b.add_argument("--scale", type=positive_int, default=None,
                   help="use scaled_network(K): K Barcelona-size copies")
    b.add_argument("--horizon", type=positive_int, default=24, help="MPC horizon in hours")
    b.add_argument("--steps", type=positive_int, default=3, help="closed-loop MPC steps")
    b.add_argument("--agents", type=positive_int, default=None,
                   help="groups of tanks (default: dwn3 2, medium 4, barcelona 8 per copy)")
    b.add_argument("--workers", type=positive_int, default=2,
                   help="worker processes of the parallel runs (1: skip them)")
    b.add_argument("--methods", default=",".join(METHODS))
    b.add_argument("--seed", type=nonnegative_int, default=0)
    b.add_argument("--tol", type=positive_float, default=1e-6, help="ADMM tolerance")
    b.add_argument("--max-iterations", type=positive_int, default=2000,
                   help="round limit of parametric and L-BFGS")
    b.add_argument("--admm-max-iterations", type=positive_int, default=500)
    b.add_argument("--cold-start", choices=("interior_point", "none"), default="interior_point",
                   help="start of the parametric coordinator's cold first step: the "
                        "distributed interior-point method (default) or exact Newton steps "
                        "from zeros")
    b.add_argument("--scale-sweep", type=int_list, default=None,
                   help="run scaled_network(k) for each k (Figure 27), e.g. 1,2,4")
    b.add_argument("--plots", default=None, type=writable_directory,
                   help="directory for PNG plots")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_cmd_bench_water)
