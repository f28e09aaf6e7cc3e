"""The UAV formation as processes over Zenoh (router, plant, one process per planner)."""

from __future__ import annotations

import numpy as np
import pytest

from agents.uav.nodes import UavResult
from agents.uav.scenario import load, safety_report
from paracoord.commands.uav_bus import _max_diff, run_bus
from plants.quadcopter import T_S

pytestmark = pytest.mark.timeout(240)


def test_processes_over_zenoh_kill_a_planner_mid_run():
    """Router, plant process (simulator and three linear MPCs) and three planner processes in
    wall time at real time; follower 1's planner is SIGKILLed at 7 s. Its vehicle holds the
    last set-point, nobody collides, and the trajectories are those of lock-step runs of the
    same nodes (the dead planner stopped after its last release):

    * of the plain lock-step run, exactly, up to the first timing fault a node reported (a
      planner answer later than the T_s / 4 before the linear MPC's release, a lost sample);
      after it they differ by real-time effects (3 cm measured on a quiet machine, 0.92 m
      once while CI loaded both cores and the simulator overran);
    * of the lock-step replay of every node's timing faults, over the whole run (up to a
      fault that cannot be replayed: a sample read ahead, a solve cut by its time limit),
      up to the rounding of Unix stamps in the planners' neighbour ages (1e-11 m measured).

    The process group is stopped in ``run_bus``'s ``finally`` whatever happens."""
    sc = load("formation")
    run = run_bus(sc, "formation", "decentralized", duration=12.0, scale=1.0,
                  kill=("plan-f1", 7.0), compare=True, startup_margin_s=10.0)
    rep = run.report
    # On a loaded 2-core machine the observer may drop a few samples (drop QoS).
    # (39 of 507 dropped once while two other jobs loaded both cores.)
    assert rep["missing_state_samples"] <= 0.25 * 3 * (12 * 14 + 1)
    assert rep["kill"]["last_release_s"] is not None
    assert 4.0 < rep["kill"]["last_release_s"] < 7.5
    lc, rc = rep["lockstep_compare"], rep["replay_compare"]
    assert lc["steps_compared"] == round(12.0 * 14) + 1
    assert lc["max_abs_position_diff_before_fault_m"] == 0.0, (lc, rep["timing"])
    if rc["exact_until_s"] is None:
        assert rc["steps_compared"] == lc["steps_compared"]
    assert rc["max_abs_position_diff_m"] < 1e-6, (rc, rep["timing"])
    res = run.result
    after = res.t > rep["kill"]["last_release_s"] + 0.1
    R = res.setpoints["f1"][after]
    assert np.all(R[0] == R)
    assert safety_report(sc, res.positions)["collisions"] == 0
    beats = rep["heartbeats"]
    assert beats["lmpc-leader"]["solves"] > 100 and beats["plan-leader"]["solves"] >= 7


def test_comparison_matches_steps_by_time():
    """A lock-step replay that skipped the simulator's releases 3 and 4 (as the bus run
    missed them) has no states there: the comparison matches the rest by their times."""
    sc = load("formation")
    grid = np.arange(10)
    bus = {v: np.zeros((10, 12)) for v in sc.names}
    for v in sc.names:
        bus[v][:, 3] = grid
    kept = np.array([0, 1, 2, 5, 6, 7, 8, 9])
    ref = {v: bus[v][kept].copy() for v in sc.names}

    def result(t, states):
        return UavResult(scenario=sc, planner="decentralized", t=t, states=states, volts={},
                         setpoints={}, wall_s=0.0)

    received = {v: np.ones(10, dtype=bool) for v in sc.names}
    a, b = result(kept * T_S, ref), result(grid * T_S, bus)
    assert _max_diff(a, b, received, sc.names, 10) == 0.0
    ref["f1"][4, 3] += 0.5  # step 6
    assert _max_diff(a, b, received, sc.names, 10) == 0.5
    assert _max_diff(a, b, received, sc.names, 6) == 0.0  # only steps before 6
    received["f1"][6] = False  # a state the observer missed is not compared
    assert _max_diff(a, b, received, sc.names, 10) == 0.0
