"""UAV nodes in lock-step: no collision, stale neighbours, a dead planner, the CLI."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.uav.nodes import CentralPlanner, HybridPlanner, make_nodes, simulate, topic
from agents.uav.potential import PotentialParams, reference
from agents.uav.scenario import indices, load, safety_report
from plants.quadcopter import T_S
from protocol.samples import Sample, Vector
from runtime.node import Inputs

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def formation():
    return load("formation")


@pytest.fixture(scope="module")
def short_run(formation):
    """30 s of the formation with the decentralized planners (past the first obstacle's edge)."""
    return simulate(formation, "decentralized", 30.0)


def test_short_formation_run_has_no_collision_and_takes_off(short_run, formation):
    rep = safety_report(formation, short_run.positions)
    assert rep["collisions"] == 0
    assert rep["min_distance_vehicles"] > 2 * formation.body_radius
    P = short_run.positions
    k25 = round(2.4 / T_S)
    # Followers wait on the ground for their take-off times; everybody climbs after.
    assert P["f1"][k25, 2] == 0.0 and P["f2"][round(4.9 / T_S), 2] == 0.0
    assert all(P[v][-1, 2] > 2.0 for v in P)
    assert np.linalg.norm(P["leader"][-1] - P["leader"][0]) > 5.0
    # The voltages stay in 0..11.1 V and the indices are finite.
    assert all(np.all((u >= 0) & (u <= 11.1)) for u in short_run.volts.values())
    ix = indices(formation, short_run.t, P, short_run.volts)
    assert np.isfinite(ix["J_tt"]) and ix["J_fpt"] > 0


def test_lockstep_is_deterministic(formation):
    a = simulate(formation, "centralized", 4.0)
    b = simulate(formation, "centralized", 4.0)
    for v in formation.names:
        np.testing.assert_array_equal(a.states[v], b.states[v])


def test_single_vehicle_avoids_the_three_obstacles():
    sc = load("single")
    res = simulate(sc, "decentralized", 40.0)
    rep = safety_report(sc, res.positions)
    assert rep["collisions"] == 0
    P = res.positions["leader"]
    target = sc.vehicles[0].target
    assert np.linalg.norm(P[-1] - target) < 0.5 * np.linalg.norm(target)
    # It went around: a straight line from the start to the target crosses obstacle 1.
    line = np.linspace(0, 1, 50)[:, None] * sc.vehicles[0].target
    assert any(sc.obstacles[0].tetra.contains(x) for x in line)


def _inputs(formation, t, ages, velocities=None):
    samples, stale = {}, {}
    pos = {"leader": [10.0, 10.0, 6.0], "f1": [4.0, 9.0, 6.0], "f2": [9.0, 4.0, 6.0]}
    for v in formation.names:
        s = np.zeros(12)
        s[3:6] = pos[v]
        s[9:12] = (velocities or {}).get(v, 0.0)
        samples[f"state.{v}"] = Sample(topic=topic("state", v), source="sim", seq=0,
                                       t=t - ages.get(v, 0.0), period_s=T_S,
                                       value=Vector(values=s))
        stale[f"state.{v}"] = False
    return Inputs(t, samples, stale)


def test_stale_neighbour_gets_a_growing_margin(formation):
    margins = []
    for age in (0.0, 1.0, 3.0):
        node = HybridPlanner(formation, "f1")
        t = 10.0 + 0.25 * T_S
        node.step(t, _inputs(formation, t, {"f2": age}))
        margins.append(node.margins["f2"])
        assert node.margins["leader"] == pytest.approx(formation.vehicle_radius)
    assert margins[0] == pytest.approx(formation.vehicle_radius)
    assert margins[0] < margins[1] < margins[2]
    assert margins[2] == pytest.approx(formation.vehicle_radius
                                       + formation.neighbour_speed * (3.0 - T_S))


def test_centralized_with_the_decentralized_references_plans_what_each_vehicle_plans(formation):
    """(58) with each follower's reference y_Ht = the leader's measured position minus the
    offset: with the vehicles apart the team's MIQP (pairs lazy) splits into the vehicles'
    own MIQPs, so each set-point is the decentralized planner's (both solved exactly)."""
    exact = dataclasses.replace(formation.hybrid, rel_subopt=0.0, time_limit=0.0)
    sc = dataclasses.replace(formation, hybrid=exact, central_formation="reference",
                             central=dataclasses.replace(exact, lazy_pairs=True))
    t = 10.0 + 0.25 * T_S
    moving = {"leader": [0.2, 0.15, 0.0]}  # the followers extrapolate the leader's velocity
    team = CentralPlanner(sc).step(t, _inputs(sc, t, {}, moving))
    for v in sc.names:
        own = HybridPlanner(sc, v).step(t, _inputs(sc, t, {}, moving))
        np.testing.assert_allclose(team[f"setpoint.{v}"].values, own["setpoint"].values,
                                   atol=1e-6)
    # The other reading of (58) (formation error on predicted positions) plans otherwise.
    coupled = dataclasses.replace(sc, central_formation="predicted")
    other = CentralPlanner(coupled).step(t, _inputs(sc, t, {}, moving))
    assert not np.allclose(other["setpoint.f1"].values, team["setpoint.f1"].values, atol=1e-3)


def test_dead_planner_leaves_its_vehicle_hovering_at_the_last_setpoint(formation):
    res = simulate(formation, "decentralized", 30.0, stop={"plan-f1": 12.0})
    t = res.t
    R = res.setpoints["f1"]
    after = t > 12.0
    assert np.all(R[after] == R[after][0])           # no set-point after the death
    assert not np.array_equal(R[after][0], R[0])      # it had moved before
    s = res.states["f1"][-1]
    assert np.linalg.norm(s[3:6] - R[-1]) < 0.1       # went there ...
    assert np.linalg.norm(s[9:12]) < 0.05             # ... and hovers
    assert safety_report(formation, res.positions)["collisions"] == 0
    # The others go on.
    assert not np.all(res.setpoints["leader"][after] == res.setpoints["leader"][after][0])


def test_potential_field_pushes_away_from_an_obstacle():
    prm = PotentialParams()
    far = reference(np.zeros(3), np.zeros(3), np.array([10.0, 0, 0]), [], [], prm)
    np.testing.assert_allclose(far, [1.5, 0, 0])
    near = reference(np.zeros(3), np.zeros(3), np.array([10.0, 0, 0]), [],
                     [(np.array([2.0, 0, 0]), 1.0)], prm)
    assert near[0] < far[0]


def test_factory_roles(formation):
    assert [n.name for n in make_nodes("plant", "decentralized")] == \
        ["sim", "lmpc-leader", "lmpc-f1", "lmpc-f2"]
    assert [n.name for n in make_nodes("planner", "centralized")] == ["plan-central"]
    assert [n.name for n in make_nodes("planner", "potential", index=2)] == ["pf-f2"]
    with pytest.raises(ValueError, match="planner"):
        make_nodes("planner", "magic")
    with pytest.raises(ValueError, match="index"):
        make_nodes("planner", "decentralized", index=3)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "paracoord.cli", "uav", *args],
                          capture_output=True, text=True, timeout=200)


def test_cli_json_and_bad_input(tmp_path):
    r = _cli("simulate", "--scenario", "formation", "--planner", "potential", "--duration",
             "6", "--json", "--plots", str(tmp_path))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out["indices"]) == {"J_tt", "J_fpt", "J_u"}
    assert out["collisions"] == 0
    assert {"linear_mean", "linear_max", "hybrid_mean", "hybrid_max"} <= set(out["step_time_ms"])
    assert all((tmp_path / p.split("/")[-1]).is_file() for p in out["plots"])
    for bad in (["--scenario", "mars"], ["--planner", "magic"], ["--duration", "-1"]):
        r = _cli("simulate", *bad)
        assert r.returncode == 2
        assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


@pytest.mark.parametrize(("field", "value"), [("central_formation", "psychic"),
                                              ("follower_prediction", "oracle")])
def test_scenario_with_an_unknown_reading_is_refused_in_one_line(tmp_path, field, value):
    data = json.loads((Path(__file__).parents[1] / "agents/uav/scenarios/formation.json")
                      .read_text())
    data[field] = value
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=field):
        load(str(path))
    r = _cli("simulate", "--scenario", str(path), "--duration", "3")
    assert r.returncode == 2
    assert "Traceback" not in r.stderr and field in r.stderr


def test_the_simulator_publishes_the_start_states_before_the_scenario_starts():
    # Over Zenoh a planner released just after t = 0 must not miss x(0) because the t = 0
    # sample is still on its way: before the start the simulator publishes the start states.
    from agents.hierarchical.components import Timebase
    from agents.uav.nodes import UavSimulator

    sc = load("formation")
    sim = UavSimulator(sc, Timebase(t0=100.0, scale=0.5))
    t_before = 100.0 - 3 * 0.5 * T_S
    before = sim.step(t_before, Inputs(t_before, {}, {}))
    assert set(before) == {f"state.{v}" for v in sc.names}
    for v in sc.vehicles:
        np.testing.assert_array_equal(before[f"state.{v.name}"].values[3:6], v.start)
        assert not np.any(before[f"state.{v.name}"].values[[0, 1, 2, 6, 7, 8, 9, 10, 11]])
    at_start = sim.step(100.0, Inputs(100.0, {}, {}))
    for v in sc.names:
        np.testing.assert_array_equal(at_start[f"state.{v}"].values, before[f"state.{v}"].values)
