"""``paracoord uav simulate --bus``: the formation as OS processes over Zenoh, in wall time.

A Zenoh router; one process with the simulator and every vehicle's linear MPC
(``role="plant"``); one process per planner node (one per vehicle for the
decentralized and potential-field planners, one for the centralized planner),
all started through ``paracoord node agents.uav.nodes:make_nodes`` with the same
scenario start ``t0`` (a Unix time a few seconds ahead) and speed ``scale``
(wall seconds per simulated second), so that their releases fall on the
instants of the lock-step run. An observer here records every sample and
heartbeat; optionally one planner process is SIGKILLed mid-run (its vehicle
then holds its last set-point). With ``compare`` the same nodes also run in
lock-step here (the killed node stopped after the releases it made) and the
trajectories are compared: over every step, and over the steps before the first
timing fault that a node reported (a late or lost sample, a late or missed
release; see :mod:`runtime.host`), up to which the bus run must equal the
lock-step run exactly. The nodes' heartbeats list those faults; a second
lock-step run replays them (:mod:`runtime.replay`: late samples held back until
the release that saw them, lost ones dropped, missed releases skipped) and must
equal the bus run over the whole run, up to the first fault that cannot be
replayed (a sample read ahead, a planner solve cut by its time limit, a release
of the killed node after its last heartbeat).
"""

from __future__ import annotations

import math
import os
import sys
import tempfile
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from agents.uav.nodes import UavResult, hold_series, planner_nodes, simulate, topic
from agents.uav.scenario import Scenario
from plants.quadcopter import T_S
from protocol.samples import Sample, Vector, decode_sample
from protocol.status import Heartbeat
from runtime.replay import TimingReplay

__all__ = ["BusRun", "run_bus"]


@dataclass
class BusRun:
    """What :func:`run_bus` observed: the trajectories and a report."""

    result: UavResult
    report: dict[str, Any]
    samples: dict[str, list[Sample[Vector]]] = field(default_factory=dict)


def _rows(samples: list[Sample[Vector]], t0: float, scale: float, shift: float,
          n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    ks, vals = [], []
    for s in samples:
        ts = (s.t - t0) / scale - shift
        k = round(ts / T_S)
        if ts >= -1e-6 and k < n_steps:
            ks.append(k)
            vals.append(np.asarray(s.value.values, dtype=float))
    if not ks:
        return np.zeros(0, dtype=int), np.zeros((0, 0))
    return np.array(ks), np.vstack(vals)


def run_bus(sc: Scenario, scenario_arg: str, planner: str, *, duration: float,
            scale: float = 0.25, kill: tuple[str, float] | None = None, compare: bool = False,
            startup_margin_s: float = 12.0, status: TextIO | None = None) -> BusRun:
    """Run the formation's nodes as processes over Zenoh (see the module docstring).

    Parameters
    ----------
    sc : Scenario
        The scenario (the processes load it again from ``scenario_arg``).
    scenario_arg : str
        Scenario name or JSON path, as given on the command line.
    planner : str
        Planner family.
    duration : float
        Simulated seconds.
    scale : float
        Wall seconds per simulated second.
    kill : (str, float), optional
        SIGKILL planner node ``name`` at this simulated time.
    compare : bool
        Also run lock-step and compare.
    startup_margin_s : float
        Wall time for the processes to come up before ``t0``.
    status : text stream, optional
        Progress lines (default stderr).
    """
    from paracoord import node_launch
    from paracoord.launch import ProcessGroup
    from paracoord.router import free_port
    from protocol import keys
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

    status = status or sys.stderr
    planners = [n.name for n in planner_nodes(sc, planner)]
    if kill is not None and kill[0] not in planners:
        raise ValueError(f"--kill: no planner node named {kill[0]!r} (have {planners})")
    deployment = f"uav-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    report: dict[str, Any] = {"mode": "processes", "deployment": deployment, "scale": scale}
    lock = threading.Lock()
    samples: dict[str, list[Sample[Vector]]] = {}
    beats = node_launch.HeartbeatLog()

    def on_sample(key: str, data: bytes) -> None:
        try:
            s = decode_sample(data, Vector)
        except Exception:
            return
        with lock:
            samples.setdefault(s.topic, []).append(s)

    kinds = {"sim": "simulator", **{f"lmpc-{v}": "stabilizer" for v in sc.names},
             **{n: "planner" for n in planners}}
    base = {"planner": planner, "scenario": scenario_arg, "scale": scale}
    w0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="paracoord-uav-") as logs:
        group = ProcessGroup(Path(logs))
        try:
            node_launch.start_router(group, endpoint, deployment, startup_margin_s)
            with ZenohBus(ZenohOptions(mode="client", connect=[endpoint])) as bus:
                bus.subscribe(keys.topic(deployment, "uav", "**"), on_sample)
                beats.subscribe(bus, deployment, kinds)
                t0 = math.ceil(time.time() + startup_margin_s)
                report["t0"] = t0
                roles: dict[str, dict[str, Any]] = {"plant": {"role": "plant"}}
                for i, name in enumerate(planners):
                    roles[name] = {"role": "planner", "index": i}
                # A heartbeat after every planner release, so that a killed planner's
                # timing faults are known up to its last release.
                children = node_launch.start_roles(
                    group, "agents.uav.nodes:make_nodes", roles, base, t0, deployment, endpoint,
                    status_period_s=min(1.0, sc.T_hyb * scale))
                node_launch.wait_until_alive(bus, group, deployment, kinds, t0, startup_margin_s)
                print(f"uav bus: router and {len(roles)} node processes up; scenario starts in "
                      f"{t0 - time.time():.1f} s and lasts {duration * scale:.1f} s",
                      file=status, flush=True)
                end = t0 + (duration + 0.5 * T_S) * scale
                w0 = time.perf_counter() + (t0 - time.time())
                killed_at = node_launch.run_until(end, t0, scale, kill, children, status, "uav bus")
                time.sleep(0.3 + 2 * scale)  # the last heartbeats
        finally:
            group.stop()
    wall = time.perf_counter() - w0
    n_steps = round(duration / T_S) + 1
    with lock:
        got = {k: list(v) for k, v in samples.items()}
    hb = {n: b.value for n, b in beats.newest().items()}
    states, volts, sets = {}, {}, {}
    grid = np.arange(n_steps)
    missing = 0
    for v in sc.names:
        ks, X = _rows(got.get(topic("state", v), []), t0, scale, 0.0, n_steps)
        full = np.full((n_steps, 12), np.nan)
        if len(ks):
            full[ks] = X
        missing += int(np.isnan(full[:, 0]).sum())
        states[v] = full
        kv, U = _rows(got.get(topic("voltage", v), []), t0, scale, 0.5 * T_S, n_steps)
        volts[v] = hold_series(kv * T_S, U, grid * T_S, np.zeros(4)) if len(kv) else \
            np.zeros((n_steps, 4))
        tr = [((s.t - t0) / scale, np.asarray(s.value.values)) for s in
              got.get(topic("setpoint", v), []) if (s.t - t0) / scale > -1e-6]
        sets[v] = hold_series(np.array([a for a, _ in tr]) + 0.25 * T_S if tr else np.zeros(0),
                              np.array([b for _, b in tr]) if tr else np.zeros((0, 3)),
                              grid * T_S, sc.vehicle(v).start)
    # A state the observer missed is filled from its neighbours for the indices (and left
    # out of the comparison with lock-step).
    received = {v: ~np.isnan(states[v][:, 0]) for v in sc.names}
    for v in sc.names:
        X = states[v]
        bad = np.isnan(X[:, 0])
        if bad.all():
            raise RuntimeError(f"no state of vehicle {v!r} received over the bus")
        if bad.any():
            good = np.nonzero(~bad)[0]
            for j in range(12):
                X[bad, j] = np.interp(np.nonzero(bad)[0], good, X[good, j])
    res = UavResult(scenario=sc, planner=planner, t=grid * T_S, states=states, volts=volts,
                    setpoints=sets, wall_s=wall)
    report["missing_state_samples"] = missing
    report["heartbeats"] = {n: h.fields for n, h in hb.items()}
    stop_after = None
    last: float | None = None
    if kill is not None:
        made = []
        for topic_name, lst in got.items():
            if topic_name.startswith("uav/setpoint/"):
                made += [(s.t - t0) / scale for s in lst if s.source == kill[0]]
        last = max(made) if made else None
        report["kill"] = {"node": kill[0], "at_s": killed_at, "last_release_s": last}
        stop_after = (last if last is not None else -1.0) + 1e-3
    report["timing"] = timing_report(hb, t0, scale)
    unreported = None if kill is None else beats.unreported_release(kill[0], last, t0, scale)
    if unreported is not None:  # that release may have had faults of its own
        first = report["timing"]["first_fault_s"]
        report["timing"]["first_fault_s"] = unreported if first is None else min(first,
                                                                                 unreported)
        report["timing"]["unreported_release_s"] = unreported
    if compare:
        stop = None if kill is None else {kill[0]: stop_after}
        with node_launch.quiet_nodes():
            ref = simulate(sc, planner, duration, stop=stop)
        m = min(len(ref.t), n_steps)
        fault = report["timing"]["first_fault_s"]
        m_exact = m if fault is None else min(m, math.ceil(fault / T_S - 1e-6))
        report["lockstep_compare"] = {
            "steps_compared": m,
            "max_abs_position_diff_m": _max_diff(ref, res, received, sc.names, m),
            "steps_before_first_timing_fault": m_exact,
            "max_abs_position_diff_before_fault_m":
                _max_diff(ref, res, received, sc.names, m_exact),
            "compared_on": "the states the observer received"}
        replays = beats.replays(t0, scale)
        exact_until = replay_exact_until(replays, hb)
        if unreported is not None:
            exact_until = min(exact_until, unreported)
        with node_launch.quiet_nodes():
            rep = simulate(sc, planner, duration, stop=stop, replay=replays)
        m_replay = m if math.isinf(exact_until) else min(m, math.ceil(exact_until / T_S - 1e-6))
        report["replay_compare"] = {
            "exact_until_s": None if math.isinf(exact_until) else exact_until,
            "steps_compared": m_replay,
            "max_abs_position_diff_m": _max_diff(rep, res, received, sc.names, m_replay),
            "faults_replayed": sum(len(r.faults) for r in replays.values())}
    return BusRun(result=res, report=report, samples=got)


def _max_diff(ref: UavResult, res: UavResult, received: dict[str, np.ndarray],
              names: list[str], m: int) -> float:
    """Largest position difference over the first ``m`` steps the observer received, matched
    by time (a replayed missed release leaves its step out of the lock-step series)."""
    k = np.round(ref.t / T_S).astype(int)
    rows = np.nonzero(k < m)[0]
    diffs = []
    for v in names:
        got = rows[received[v][k[rows]]]
        diffs.append(np.abs(ref.positions[v][got] - res.positions[v][k[got]]))
    return max((float(d.max()) for d in diffs if d.size), default=0.0)


def replay_exact_until(replays: dict[str, TimingReplay], hb: dict[str, Heartbeat]) -> float:
    """Scenario time up to which the nodes' replays are exact (``inf``: all of it): a
    replay's own end, or a planner solve cut by its time limit."""
    ends = [r.exact_until for r in replays.values() if r.exact_until is not None]
    ends += [float(v) for h in hb.values()
             if isinstance(v := h.fields.get("first_time_limited_s"), int | float)]
    return min(ends, default=math.inf)


def timing_report(hb: dict[str, Heartbeat], t0: float, scale: float) -> dict[str, Any]:
    """Timing faults of the nodes' last heartbeats, in scenario seconds.

    ``first_fault_s`` is the earliest release (over every node) whose inputs may
    differ from the lock-step run's; ``None`` if no node reported one.
    """
    by_node = {n: {"faults": h.timing_faults,
                   "first_fault_s": None if h.first_timing_fault_t is None
                   else (h.first_timing_fault_t - t0) / scale,
                   "late_samples": sum(i.late for i in h.inputs),
                   "lost_samples": sum(i.gaps for i in h.inputs),
                   "read_ahead": sum(i.read_ahead for i in h.inputs),
                   "missed_releases": h.missed}
               for n, h in sorted(hb.items()) if h.timing_faults}
    firsts = [f["first_fault_s"] for f in by_node.values() if f["first_fault_s"] is not None]
    return {"first_fault_s": min(firsts) if firsts else None, "by_node": by_node}


def bus_step_times(hb: dict[str, dict[str, Any]]) -> dict[str, float | None]:
    """Mean and max solve times by layer from the nodes' last heartbeats."""
    out: dict[str, float | None] = {}
    for layer, prefix in (("linear", "lmpc-"), ("hybrid", "")):
        rows = [f for n, f in hb.items() if f.get("solves") and
                (n.startswith(prefix) if prefix else not n.startswith("lmpc-"))]
        if rows:
            n = sum(r["solves"] for r in rows)
            out[f"{layer}_mean"] = sum(r["solve_mean_ms"] * r["solves"] for r in rows) / n
            out[f"{layer}_max"] = max(r["solve_max_ms"] for r in rows)
        else:
            out[f"{layer}_mean"] = out[f"{layer}_max"] = None
    return out
