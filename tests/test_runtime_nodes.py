"""The node runtime: three periodic nodes (0.25 s, 1 s, 1.5 s) in lock-step simulated time
and as separate processes over Zenoh in wall time, with the same node code."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from paracoord.nodes_demo import READER_PHASE_S, ProcessDemo, replay_check, run_process_demo
from protocol.bus import InProcessBus
from protocol.qos import STATE
from protocol.samples import Sample, Vector, encode_sample
from protocol.status import Heartbeat
from runtime.clock import SimulatedClock, WallClock
from runtime.examples import DEMO_PERIODS, SignalSource, Smoother, demo_nodes, make_node
from runtime.host import NodeHost
from runtime.lockstep import LockstepRunner
from runtime.node import Inputs, Node, NodeError, Topic
from runtime.wallclock import WallClockRunner
from tests.bus_helpers import wait_gone

pytestmark = pytest.mark.timeout(120)


def _run(seed: int, t_end: float = 12.0, stop: tuple[str, float] | None = None):
    runner = LockstepRunner(demo_nodes(seed=seed, phase_s=READER_PHASE_S))
    if stop is not None:
        runner.stop_node_at(*stop)
    result = runner.run(t_end)
    runner.close()
    return result


def test_lockstep_run_is_deterministic_bit_for_bit():
    a, b = _run(seed=5), _run(seed=5)
    assert len(a.samples) > 50
    assert [(s.key, s.payload) for s in a.samples] == [(s.key, s.payload) for s in b.samples]
    c = _run(seed=6)
    assert [s.payload for s in a.samples] != [s.payload for s in c.samples]


def test_lockstep_releases_and_data_flow():
    result = _run(seed=1, t_end=12.0)
    steps = {name: host.stats.steps for name, host in result.hosts.items()}
    # Releases at phase + k * period up to t_end inclusive.
    assert steps == {"signal": 49, "smoother": 12, "monitor": 8}
    hb = result.hosts["monitor"].heartbeat()
    assert [(i.port, i.received, i.gaps, i.reordered) for i in hb.inputs] == [
        ("signal", 49, 0, 0), ("smooth", 12, 0, 0)]
    # The monitor (phase 0.125 s) sees the signal sample stamped 0.125 s before each release,
    # and the smoother's sample of the last whole second.
    from protocol.samples import decode_sample

    summaries = [decode_sample(s.payload, Vector) for s in result.samples
                 if s.key.endswith("/demo/summary")]
    assert len(summaries) == 8
    for s in summaries:
        _sig, sig_age, _smooth, smooth_age = s.value.values
        assert sig_age == pytest.approx(READER_PHASE_S)
        assert smooth_age == pytest.approx((s.t - READER_PHASE_S) % 1.0)
    # The same node code, stepped by hand on the recorded inputs, gives the same outputs.
    signal = [decode_sample(s.payload, Vector) for s in result.samples
              if s.key.endswith("/demo/signal")]
    smooth = [decode_sample(s.payload, Vector) for s in result.samples
              if s.key.endswith("/demo/smooth")]
    node = Smoother(phase_s=READER_PHASE_S)
    for out in smooth:
        newest = [u for u in signal if u.t <= out.t][-1]
        got = node.step(out.t, Inputs(out.t, {"signal": newest}, {"signal": False}))
        assert np.array_equal(got["smooth"].values, out.value.values)


def test_lockstep_stopped_node_is_reported_stale_within_two_periods():
    result = _run(seed=1, t_end=16.0, stop=("smoother", 10.0))
    stale = [e for e in result.events if e.kind == "stale"]
    assert [(e.node, e.port, e.source) for e in stale] == [("monitor", "smooth", "smoother")]
    assert 10.0 < stale[0].t <= 10.0 + 2 * DEMO_PERIODS["smoother"]
    assert result.hosts["monitor"].heartbeat().inputs[1].stale
    assert result.hosts["smoother"].stats.steps == 10
    # Nobody else went stale: the signal kept publishing.
    assert not result.hosts["smoother"].heartbeat().inputs[0].stale


class _Slow(Node):
    kind = "planner"

    def __init__(self, name: str, period_s: float, work_s: float) -> None:
        super().__init__(name, period_s, outputs={"out": Topic(f"t/{name}", Vector, STATE)})
        self.work_s = work_s

    def step(self, t: float, inputs: Inputs):
        time.sleep(self.work_s)
        return {"out": Vector(values=[t])}


def test_wall_clock_overruns_are_counted_and_do_not_delay_other_nodes():
    bus = InProcessBus()
    clock = WallClock()
    slow = NodeHost(_Slow("slow", 0.1, 0.35), bus, "wall", clock)
    fast = NodeHost(_Slow("fast", 0.05, 0.0), bus.session(), "wall", clock)
    with WallClockRunner([slow, fast]):
        time.sleep(1.5)
    assert slow.stats.overruns >= 2 and slow.stats.missed >= slow.stats.overruns
    assert {e.kind for e in slow.events} == {"overrun"}
    hb = slow.heartbeat()
    assert hb.overruns == slow.stats.overruns and hb.missed == slow.stats.missed
    # The fast node in the same process kept its rate (about 30 releases in 1.5 s).
    assert fast.stats.steps >= 20 and fast.stats.overruns == 0
    bus.close()


def test_host_rejects_samples_of_another_type_and_counts_gaps():
    bus = InProcessBus()
    clock = SimulatedClock()
    host = NodeHost(Smoother(), bus, "d", clock, announce=False, status_period_s=None)
    key = host.node.inputs["signal"].key("d")
    hb = Heartbeat(kind="node", id="x", pid=1, host="h", uptime_s=0.0)
    bus.publish(key, encode_sample(Sample("demo/signal", "x", 0, 0.0, 0.25, hb)))
    bus.publish(key, b"\x00garbage")
    for seq in (0, 1, 4, 3):  # 2 and 3 skipped, then 3 arrives late
        bus.publish(key, encode_sample(Sample("demo/signal", "sig", seq, 0.25 * seq, 0.25,
                                              Vector(values=[float(seq)]))))
    st = host.heartbeat().inputs[0]
    assert (st.rejected, st.received, st.gaps, st.reordered) == (2, 3, 2, 1)
    assert host.snapshot(2.0)["signal"].seq == 4
    host.close()
    bus.close()


@pytest.mark.parametrize("kwargs, match", [
    ({"name": "a/b", "period_s": 1.0}, "invalid node name"),
    ({"name": "n", "period_s": 0.0}, "period_s must be positive"),
    ({"name": "n", "period_s": 1.0, "phase_s": 1.0}, "phase_s"),
    ({"name": "n", "period_s": 1.0, "phase_s": -0.1}, "phase_s"),
])
def test_node_declarations_are_checked(kwargs, match):
    with pytest.raises(NodeError, match=match):
        Smoother(**kwargs)
    with pytest.raises(NodeError, match="unknown node kind"):
        type("Robot", (Smoother,), {"kind": "robot"})()


@pytest.mark.parametrize("role, params, match", [
    ("smoother", {"gain": "x"}, "gain must be a number in"),
    ("smoother", {"gain": 1.5}, "gain must be a number in"),
    ("smoother", {"gain": float("nan")}, "gain must be a number in"),
    ("signal", {"noise": -0.1}, "noise must be a number in"),
    ("signal", {"seed": 1.5}, "seed must be an integer"),
    ("signal", {"seed": True}, "seed must be an integer"),
])
def test_the_demo_factory_checks_its_parameters(role, params, match):
    # The factory behind `paracoord node runtime.examples:make_node --params JSON`: a bad
    # value is refused when the node is made, not at its first step.
    with pytest.raises(ValueError, match=match):
        make_node(role, **params)
    assert make_node(role).name == role


def test_three_processes_over_zenoh_in_wall_time():
    """Every sample delivered in order with staleness below one period; a killed node is
    reported stale by its subscriber within two of its periods; the outputs equal what the
    same node code computes in this process."""
    demo = run_process_demo(duration_s=6.0, seed=3, kill=("smoother", 3.0))
    report = demo.report
    obs = report["observed"]
    assert set(obs) == {"demo/signal", "demo/smooth", "demo/summary"}
    for topic, o in obs.items():
        assert o["in_order"] and o["gaps"] == 0, topic
        assert o["max_arrival_age_s"] < o["period_s"], topic
    for name in ("signal", "monitor"):
        assert report["nodes"][name]["overruns"] == 0
    for inp in report["nodes"]["monitor"]["inputs"]:
        period = DEMO_PERIODS[inp["source"]]
        assert inp["gaps"] == 0 and inp["reordered"] == 0 and inp["rejected"] == 0
        assert inp["received"] > 0 and inp["max_arrival_age_s"] < period
    assert obs["demo/signal"]["samples"] >= 20 and obs["demo/smooth"]["samples"] >= 2
    kill = report["kill"]
    delay = kill["stale_detected_after_s"]["monitor.smooth"]
    assert 0 < delay <= 2 * DEMO_PERIODS["smoother"], kill
    assert kill["token_gone_after_s"] is not None and kill["token_gone_after_s"] < 2.0
    assert not [i for i in report["nodes"]["monitor"]["inputs"]
                if i["port"] == "signal" and i["stale"]]
    assert replay_check(demo) == {"signal": True, "smoother": True}
    assert wait_gone(report["deployment"]) == []


def test_replay_check_can_fail():
    """The equality check of the process test detects a changed value."""
    demo = ProcessDemo(report={"seed": 0})
    node = SignalSource(seed=0)
    node.start(0.0)
    samples = []
    for k in range(4):
        t = 0.25 * k
        samples.append(Sample("demo/signal", "signal", k, t, 0.25,
                              node.step(t, Inputs(t, {}, {}))["signal"]))
    demo.samples["demo/signal"] = samples
    assert replay_check(demo) == {"signal": True}
    samples[2] = Sample("demo/signal", "signal", 2, 0.5, 0.25, Vector(values=[9.0]))
    assert replay_check(demo) == {"signal": False}


def test_lockstep_and_wall_clock_threads_do_not_leak():
    before = threading.active_count()
    _run(seed=0, t_end=3.0)
    assert threading.active_count() <= before + 1
