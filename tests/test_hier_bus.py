"""The hierarchy on the node runtime: lock-step on the in-process bus, and processes over Zenoh."""

from __future__ import annotations

import numpy as np
import pytest

from agents.hierarchical.components import Stamped
from agents.hierarchical.nodes import make_nodes, simulate
from agents.hierarchical.scenario import SECTION2, SECTION3, components_for, make_setup
from paracoord.commands.hier_bus import BusRun, _compare, bus_violations, run_bus

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def setup2():
    return make_setup(SECTION2)


def _sequential(controller, setup):
    """The documented schedule by hand, no runner and no bus: at ``k T_L`` the setpoint
    source, then the lower layer; at ``k T_L + T_L / 2`` every upper layer whose period
    ``N_i`` divides ``k``. Each output is at once the newest sample of its topic."""
    comps, uppers = components_for(controller, setup)
    source, lower = comps[0], comps[1]
    dt = setup.loop.plant.dt
    newest: dict[str, Stamped] = {}
    seq: dict[str, int] = {}
    xs, rs = [], []

    def release(c, t):
        out = c.step(t, {topic: newest.get(topic) for topic in c.inputs})
        for topic, v in out.items():
            seq[topic] = seq.get(topic, -1) + 1
            newest[topic] = Stamped(np.asarray(v, dtype=float), t, c.name, seq[topic])
        return out

    for k in range(round(setup.scenario.t_end / dt) + 1):
        release(source, k * dt)
        out = release(lower, k * dt)
        xs.append(out["mass_spring/state"])
        rs.append(out["mass_spring/applied_reference"])
        for u in uppers:
            if k % u.N == 0 and k * dt + dt / 2 <= setup.scenario.t_end:
                release(u, k * dt + dt / 2)
    return np.array(xs), np.array(rs)


@pytest.mark.parametrize(("scenario", "controller"), [(SECTION2, "himpc"),
                                                      (SECTION3, "dhimpc")])
def test_lockstep_runner_equals_the_schedule_by_hand(scenario, controller):
    """The runtime's runner (heap of integer-ns release times, in-process bus, every sample
    encoded and decoded) gives the trajectory of the plain loop, bit for bit."""
    setup = make_setup(scenario)
    res = simulate(controller, setup)
    x, r = _sequential(controller, setup)
    np.testing.assert_array_equal(res.t, np.arange(len(x)) * setup.loop.plant.dt)
    np.testing.assert_array_equal(res.x, x)
    np.testing.assert_array_equal(res.r, r)
    assert np.abs(np.diff(r, axis=0)).max() > 0.1  # the uppers did act


def test_factory_builds_the_roles_and_rejects_bad_ones():
    plant = make_nodes("plant", "dhimpc", scenario="section3")
    assert [n.name for n in plant] == ["setpoint", "lower"]
    assert {n.kind for n in plant} == {"planner", "simulator"}
    upper = make_nodes("upper", "dhimpc", scenario="section3", index=1)
    assert [n.name for n in upper] == ["dhimpc2"] and upper[0].period_s == 32 * 0.25
    # The design options reach the processes' factory (the lower layer's plant here).
    ring = make_nodes("plant", "hinone", topology="ring")[1].component
    chain = make_nodes("plant", "hinone")[1].component
    assert abs(ring._loop.A[7, 0]) > 1e-3 > 1e-9 > abs(chain._loop.A[7, 0])  # 4 feels 1
    with pytest.raises(ValueError, match="role"):
        make_nodes("robot", "himpc")
    with pytest.raises(ValueError, match="index"):
        make_nodes("upper", "himpc", index=3)


def test_comparison_with_lockstep_can_fail(setup2):
    ref = simulate("hinone", setup2)
    run = BusRun(report={"controller": "hinone"}, t=ref.t.copy(), x=ref.x.copy(), r=ref.r.copy())
    assert _compare("hinone", setup2, run, SECTION2.t_end, None, None)["equal"]
    run.x[100, 3] += 1e-12
    assert not _compare("hinone", setup2, run, SECTION2.t_end, None, None)["equal"]


def test_wall_time_run_with_missed_releases_equals_its_replay(setup2):
    """The plant and HiMPC nodes in wall time on the in-process bus (20x real time); the
    lower layer's release at 20 s stalls for three periods, so the next three are missed
    and every later state is three steps behind the lock-step run's. The replay of the
    nodes' timing faults skips the same releases and gives every state the bus run
    published, bit for bit, matched by time."""
    import math
    import time

    from agents.hierarchical.components import TOPIC_STATE
    from protocol.bus import InProcessBus
    from protocol.samples import Vector, decode_sample
    from runtime.clock import WallClock
    from runtime.host import NodeHost
    from runtime.replay import TimingRecords
    from runtime.wallclock import WallClockRunner

    scale = 0.05
    t0 = math.ceil(time.time() + 3.0)
    nodes = make_nodes("plant", "himpc", t0=t0, scale=scale) + make_nodes(
        "upper", "himpc", t0=t0, scale=scale)
    lower = next(n for n in nodes if n.name == "lower")
    step = lower.step

    def stalling_step(t, inputs):
        if abs((t - t0) / scale - 20.0) < 1e-3:  # Unix stamps carry ~1e-5 s of rounding here
            time.sleep(3 * lower.period_s)
        return step(t, inputs)

    lower.step = stalling_step
    bus = InProcessBus()
    states = []
    bus.subscribe(f"paracoord/w/topic/{TOPIC_STATE}",
                  lambda _k, d: states.append(decode_sample(d, Vector)))
    hosts = [NodeHost(n, bus.session(), "w", WallClock()) for n in nodes]
    with WallClockRunner(hosts):
        # Releases before the runner starts are not made, and not faults: start before t0
        # (on a loaded machine a 1 s margin was not always enough).
        assert time.time() < t0 - 0.1
        time.sleep(t0 - time.time() + 40.0 * scale)
    records = TimingRecords()
    for h in hosts:
        records.add(h.heartbeat())
    bus.close()
    faults, complete = records.record("lower")
    # The three releases after the stall are missed (a loaded machine may add other faults).
    missed = [round((f.release_t - t0) / scale, 3) for f in faults if f.kind == "missed"]
    assert complete and {20.25, 20.5, 20.75} <= set(missed), faults
    dt = setup2.loop.plant.dt
    got = [s for s in states if s.t >= t0 - 1e-6]
    run = BusRun(report={}, t=np.array([round((s.t - t0) / scale / dt) * dt for s in got]),
                 x=np.vstack([s.value.values for s in got]))
    replays = {n: records.replay(n, t0, scale) for n in records.nodes()}
    ends = [r.exact_until for r in replays.values() if r.exact_until is not None]
    replayed = _compare("himpc", setup2, run, 40.0, None, None, replays, min(ends, default=None))
    plain = _compare("himpc", setup2, run, 40.0, None, None)
    kinds = {n: [(f.kind, round((f.release_t - t0) / scale, 3)) for f in records.record(n)[0]]
             for n in records.nodes()}
    assert replayed["equal"] and replayed["steps_compared"] >= 150, (replayed, kinds)
    assert not plain["equal"]


@pytest.mark.slow
def test_processes_over_zenoh_kill_the_upper_layer_mid_run(setup2):
    """Router, plant process and HiMPC process in wall time (5x); HiMPC is SIGKILLed at 52 s,
    after it has answered the infeasible request of 49 s and before its release of 61.375 s:
    the lower layer holds the last reference, nothing is violated, and every state equals
    the lock-step replay of the nodes' timing faults (and, with none, the lock-step run)."""
    run = run_bus("himpc", setup2, scale=0.2, t_end=62.0, kill=("himpc", 52.0),
                  startup_margin_s=10.0)
    rep = run.report
    assert rep["missing_steps"] == 0 and rep["in_order"]
    assert rep["kill"]["last_release_s"] == pytest.approx(49.125, abs=1e-3)
    # Equal to its lock-step replay (the nodes' timing faults replayed), and with no timing
    # fault (a quiet machine: none measured) to the plain lock-step run.
    if not any(rep["timing_faults"].values()):
        assert rep["lockstep_equal"]["equal"], rep["lockstep_equal"]
        assert rep["lockstep_equal"]["steps_compared"] == 249
    else:  # faults that changed the trajectory: then its replay must give it
        assert rep["lockstep_equal"]["equal"] or rep["replay_equal"]["equal"], (
            rep["lockstep_equal"], rep["replay_equal"], rep["timing_faults"])
    after = run.t > 49.25 + 1e-9
    assert np.all(run.r[after] == run.r[after][0])
    assert not np.array_equal(run.r[after][0], run.r[0])  # it had moved before dying
    v = bus_violations(run, setup2)
    assert max(d["max_violation"] for d in v.values()) <= 1e-9


def test_setpoint_change_lands_on_its_release_with_unix_times():
    """Release times phase + k period on a Unix clock carry rounding; the change at 49 s
    must still be seen at the release of 49 s (found by the process test)."""
    from agents.hierarchical.components import TOPIC_SETPOINT, SetpointSource, Timebase

    tb = Timebase(t0=1_797_405_199.0, scale=0.2)
    src = SetpointSource(SECTION2.schedule, timebase=tb)
    for change, p in SECTION2.schedule[1:]:
        k = round((tb.t0 + change * tb.scale - src.phase_s) / src.period_s)
        t = src.phase_s + k * src.period_s  # how the runner computes it
        np.testing.assert_array_equal(src.step(t, {})[TOPIC_SETPOINT], p)
        before = src.step(t - src.period_s, {})[TOPIC_SETPOINT]
        assert not np.array_equal(before, p)
