"""``paracoord hier simulate --bus``: the hierarchy as OS processes over Zenoh, in wall time.

A Zenoh router, one process with the setpoint source and the lower layer (plant
simulator + ``u = K x + E r``), and one process per upper layer, all started
through ``paracoord node agents.hierarchical.nodes:make_nodes``. Every process
gets the same scenario start ``t0`` (a Unix time a few seconds ahead) and speed
``scale`` (wall seconds per simulated second), so their releases fall on the
same instants as in the lock-step run. An observer in this process records
every sample; optionally one upper process is SIGKILLed mid-run. The result is
compared, sample for sample, with the lock-step run of the same code in this
process (with the killed node stopped after the same number of releases).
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
from itertools import pairwise
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from agents.hierarchical.components import TOPIC_APPLIED, TOPIC_STATE
from agents.hierarchical.nodes import simulate
from agents.hierarchical.scenario import SCENARIOS, Setup, make_setup, upper_components
from protocol.samples import Sample, Vector, decode_sample
from runtime.replay import TimingReplay

__all__ = ["BusRun", "run_bus"]


@dataclass
class BusRun:
    """What :func:`run_bus` observed and how it compares with the lock-step run."""

    report: dict[str, Any]
    samples: dict[str, list[Sample[Vector]]] = field(default_factory=dict)
    t: np.ndarray = field(default_factory=lambda: np.zeros(0))
    x: np.ndarray = field(default_factory=lambda: np.zeros((0, 8)))
    r: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))


def _scenario_rows(samples: list[Sample[Vector]], t0: float, scale: float, dt: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    ks, vals = [], []
    for s in samples:
        ts = (s.t - t0) / scale
        if ts < -1e-6:
            continue  # published while the processes were coming up (at rest)
        ks.append(round(ts / dt))
        vals.append(np.asarray(s.value.values, dtype=float))
    return np.array(ks, dtype=int), (np.vstack(vals) if vals else np.zeros((0, 0)))


def run_bus(
    controller: str,
    setup: Setup,
    *,
    scale: float = 0.2,
    t_end: float | None = None,
    kill: tuple[str, float] | None = None,
    gain: str = "report",
    topology: str = "chain",
    startup_margin_s: float = 12.0,
    status: TextIO | None = None,
) -> BusRun:
    """Run one controller's nodes as processes over Zenoh and compare with lock-step.

    Parameters
    ----------
    controller : str
        Controller name.
    setup : Setup
        Scenario and design options (the processes rebuild the same design).
    scale : float
        Wall seconds per simulated second (0.2: five times faster than real time).
    t_end : float, optional
        Simulated time to run (default the scenario's).
    kill : (str, float), optional
        SIGKILL the upper node ``name`` at this simulated time.
    gain, topology : str
        Lower-layer gain and plant topology the processes use (those ``setup`` was
        made with).
    startup_margin_s : float
        Wall time given to the processes to come up before ``t0``.
    status : text stream, optional
        Progress lines (default stderr).
    """
    from paracoord import node_launch
    from paracoord.launch import ProcessGroup
    from paracoord.router import free_port
    from protocol import keys
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

    status = status or sys.stderr
    t_end = setup.scenario.t_end if t_end is None else float(t_end)
    uppers = upper_components(controller, setup)
    upper_names = [u.name for u in uppers]
    if kill is not None and kill[0] not in upper_names:
        raise ValueError(f"--kill: no upper node named {kill[0]!r} (have {upper_names})")
    deployment = f"hier-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run = BusRun(report={"mode": "processes", "deployment": deployment, "scale": scale,
                         "controller": controller, "scenario": setup.scenario.name})
    lock = threading.Lock()

    def on_sample(key: str, data: bytes) -> None:
        try:
            sample = decode_sample(data, Vector)
        except Exception:
            return
        with lock:
            run.samples.setdefault(sample.topic, []).append(sample)

    beats = node_launch.HeartbeatLog()

    base = {"controller": controller, "scenario": setup.scenario.name, "scale": scale,
            "N": setup.N, "Ni": list(setup.N_sub), "timing": setup.timing,
            "gain": gain, "topology": topology, "sets": setup.sets,
            "literal_tightening": setup.literal_tightening}
    kinds = {"setpoint": "planner", "lower": "simulator", **{n: "controller" for n in upper_names}}
    with tempfile.TemporaryDirectory(prefix="paracoord-hier-") as logs:
        group = ProcessGroup(Path(logs))
        try:
            node_launch.start_router(group, endpoint, deployment, startup_margin_s)
            with ZenohBus(ZenohOptions(mode="client", connect=[endpoint])) as bus:
                bus.subscribe(keys.topic(deployment, "mass_spring", "**"), on_sample)
                beats.subscribe(bus, deployment, kinds)
                t0 = math.ceil(time.time() + startup_margin_s)
                run.report["t0"] = t0
                roles = {"plant": {"role": "plant"}}
                for i, name in enumerate(upper_names):
                    roles[name] = {"role": "upper", "index": i}
                children = node_launch.start_roles(
                    group, "agents.hierarchical.nodes:make_nodes", roles, base, t0, deployment,
                    endpoint)
                node_launch.wait_until_alive(bus, group, deployment, kinds, t0, startup_margin_s)
                print(f"hier bus: router and {len(roles)} node processes up; scenario starts "
                      f"in {t0 - time.time():.1f} s and lasts {t_end * scale:.1f} s",
                      file=status, flush=True)
                end = t0 + (t_end + 0.5 * setup.loop.plant.dt) * scale
                killed_at = node_launch.run_until(end, t0, scale, kill, children, status,
                                                  "hier bus")
                # The heartbeats after the end (an upper's after its next release: a late
                # input of its last release is counted after that release has run).
                time.sleep(1.2 + max(u.period_s for u in uppers) * scale)
        finally:
            group.stop()
    dt = setup.loop.plant.dt
    with lock:
        states = list(run.samples.get(TOPIC_STATE, []))
        applied = list(run.samples.get(TOPIC_APPLIED, []))
    ks, x = _scenario_rows(states, t0, scale, dt)
    _, r = _scenario_rows(applied, t0, scale, dt)
    n_steps = round(t_end / dt) + 1
    # State and applied reference are published together by the lower layer.
    n = min(len(ks), len(r))
    keep = ks[:n] < n_steps
    ks, x, r = ks[:n][keep], x[:n][keep], r[:n][keep]
    run.t, run.x, run.r = ks * dt, x, r
    seqs = [s.seq for s in states]
    run.report["state_samples"] = len(ks)
    run.report["missing_steps"] = int(n_steps - len(set(ks.tolist())))
    run.report["in_order"] = all(b == a + 1 for a, b in pairwise(seqs))
    # The same code in lock-step: stop the killed node after the releases it made.
    stop_after = None
    if kill is not None:
        ref_topic = uppers[upper_names.index(kill[0])].outputs[0]
        made = [(s.t - t0) / scale for s in run.samples.get(ref_topic, [])
                if (s.t - t0) / scale > -1e-6]
        stop_after = (max(made) if made else -1.0) + 1e-3
        run.report["kill"] = {"node": kill[0], "at_s": killed_at,
                              "last_release_s": max(made) if made else None}
    replays = beats.replays(t0, scale)
    run.report["timing_faults"] = beats.fault_counts()
    ends = [r.exact_until for r in replays.values() if r.exact_until is not None]
    if kill is not None:
        ends.append(beats.unreported_release(kill[0], run.report["kill"]["last_release_s"],
                                             t0, scale))
    until = min((e for e in ends if e is not None), default=None)
    with node_launch.quiet_nodes():
        run.report["lockstep_equal"] = _compare(controller, setup, run, t_end, kill,
                                                stop_after)
        run.report["replay_equal"] = _compare(controller, setup, run, t_end, kill, stop_after,
                                              replays, until)
    run.report["replay_equal"]["exact_until_s"] = until
    return run


def _compare(controller: str, setup: Setup, run: BusRun, t_end: float,
             kill: tuple[str, float] | None, stop_after: float | None,
             replay: dict[str, TimingReplay] | None = None, until: float | None = None
             ) -> dict[str, Any]:
    """The bus trajectory against a lock-step run (or replay) of the same nodes, on the
    lower steps both published (before ``until``), matched by their times: a replayed
    missed release leaves its step out of the lock-step series too."""
    stop = None if kill is None else {kill[0]: stop_after}
    ref = simulate(controller, setup, stop=stop, replay=replay)
    dt = setup.loop.plant.dt
    row = {k: i for i, k in enumerate(np.round(ref.t / dt).astype(int).tolist())}
    k = np.round(run.t / dt).astype(int).tolist()
    n = math.inf if until is None else math.ceil(until / dt - 1e-6)
    pairs = [(i, row[kk]) for i, kk in enumerate(k) if kk in row and kk < n]
    if not pairs:
        return {"steps_compared": 0, "max_abs_state_diff": float("inf"), "equal": False}
    mine, theirs = (list(c) for c in zip(*pairs, strict=True))
    diff = float(np.abs(run.x[mine] - ref.x[theirs]).max())
    return {"steps_compared": len(pairs), "max_abs_state_diff": diff, "equal": diff == 0.0}


def bus_violations(run: BusRun, setup: Setup) -> dict[str, Any]:
    """Constraint values of the bus trajectory (same shape as the in-process report)."""
    from agents.hierarchical.scenario import SimulationResult

    y = run.x @ setup.loop.C.T
    res = SimulationResult(controller=run.report["controller"], t=run.t, x=run.x, y=y,
                           r=run.r, p=np.zeros_like(y),
                           constraint_values=setup.constraints.values(y),
                           constraint_names=setup.constraints.names, solve_times={})
    return res.violations()


def scenario_setup(controller: str, scenario: str | None, **kw: Any) -> Setup:
    name = scenario or ("section3" if controller == "dhimpc" else "section2")
    return make_setup(SCENARIOS[name], **kw)
