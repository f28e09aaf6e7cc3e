"""Timing faults of a node host (late, lost, read-ahead samples, missed releases) and their
replay in lock-step: a wall-time run with late samples equals its lock-step replay exactly,
and differs from the plain lock-step run."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from protocol.bus import InProcessBus
from protocol.qos import STATE
from protocol.samples import Sample, Vector, decode_sample, encode_sample
from protocol.status import TimingFault
from runtime.clock import SimulatedClock, WallClock
from runtime.examples import demo_nodes
from runtime.host import NodeHost
from runtime.lockstep import LockstepRunner
from runtime.node import Inputs, Node, Topic
from runtime.replay import TimingRecords, TimingReplay
from runtime.wallclock import WallClockRunner

pytestmark = pytest.mark.timeout(60)

SOURCE = Topic("t/source", Vector, STATE)
DOUBLED = Topic("t/doubled", Vector, STATE)


class _Reader(Node):
    """Publishes twice the newest input and its stamp's distance to the release."""

    kind = "controller"

    def __init__(self, period_s: float = 1.0, phase_s: float = 0.5,
                 timing_from_s: float = -math.inf) -> None:
        super().__init__("reader", period_s, phase_s, inputs={"u": SOURCE},
                         outputs={"y": DOUBLED}, timing_from_s=timing_from_s)

    def step(self, t: float, inputs: Inputs):
        u = inputs["u"]
        if u is None:
            return {}
        return {"y": Vector(values=[2.0 * u.value.values[0], round((t - u.t) / 0.01)])}


class _Jittery(Node):
    """Publishes its release count; every other release (in wall time) publishes late."""

    kind = "simulator"

    def __init__(self, period_s: float, late_s: float) -> None:
        super().__init__("source", period_s, 0.0, outputs={"u": SOURCE})
        self.late_s = late_s
        self.n = 0
        self.first_t: float | None = None

    def step(self, t: float, inputs: Inputs):
        if self.first_t is None:
            self.first_t = t
        self.n += 1
        if self.late_s and self.n % 2 == 0:
            time.sleep(self.late_s)
        return {"u": Vector(values=[float(self.n)])}


def _send(bus, key, seq, t, value=0.0, source="src"):
    bus.publish(key, encode_sample(Sample("t/source", source, seq, t, 1.0,
                                          Vector(values=[value]))))


def _host(bus, deployment, clock, node=None, replay=None):
    return NodeHost(node or _Reader(), bus, deployment, clock, announce=False,
                    status_period_s=None, replay=replay)


def test_host_records_late_lost_and_read_ahead_samples_and_missed_releases():
    bus = InProcessBus()
    clock = SimulatedClock()
    host = _host(bus, "d", clock)
    key = SOURCE.key("d")
    clock.set(0.5)
    host.release(0.5)
    _send(bus, key, 0, 0.2)            # stamped before the release at 0.5: late
    clock.set(1.4)
    _send(bus, key, 1, 1.2)            # on time for 1.5
    host.release(1.5)
    _send(bus, key, 3, 2.2)            # seq 2 (stamped after 1.2) lost, after a release
    _send(bus, key, 4, 2.4)            # on time
    _send(bus, key, 5, 3.7)
    host.release(3.5)                  # a late release that reads a sample stamped 3.7
    host.skipped(4.5, 2, overrun=False)
    hb = host.heartbeat()
    st = hb.inputs[0]
    assert (st.late, st.gaps, st.read_ahead) == (1, 1, 1)
    assert hb.timing_faults == 5 and hb.first_timing_fault_t == 0.5
    kinds = [(f.kind, f.release_t, f.t, f.until_t) for f in hb.timing_record]
    assert kinds == [("late", 0.5, 0.2, 1.5), ("lost", 1.5, 1.2, 2.2),
                     ("read_ahead", 3.5, 3.7, None), ("missed", 4.5, None, None),
                     ("missed", 5.5, None, None)]
    host.close()
    # Before the node's timing_from_s nothing is recorded (a run waiting for its start).
    quiet = _host(bus, "e", SimulatedClock(), _Reader(timing_from_s=10.0))
    quiet.release(0.5)
    _send(bus, SOURCE.key("e"), 0, 0.2)
    assert quiet.heartbeat().timing_faults == 0 and quiet.heartbeat().inputs[0].late == 1
    quiet.close()
    bus.close()


def test_replay_holds_drops_and_skips():
    bus = InProcessBus()
    clock = SimulatedClock()
    plan = TimingReplay([TimingFault(kind="late", release_t=0.5, port="u", source="src", t=0.2,
                                     until_t=2.5),
                         TimingFault(kind="lost", release_t=1.5, port="u", source="src", t=0.2,
                                     until_t=2.2),
                         TimingFault(kind="missed", release_t=3.5)])
    host = _host(bus, "r", clock, replay=plan)
    key = SOURCE.key("r")
    seen = []
    bus.subscribe(DOUBLED.key("r"), lambda _k, d: seen.append(decode_sample(d, Vector)))
    for seq, t in enumerate((0.2, 1.2, 1.4, 2.2, 3.2)):
        _send(bus, key, seq, t, value=seq)
        release = t + 0.3 if t < 3 else 3.5
        clock.set(release)
        host.release(release)
    # 0.2 held until 2.5 (after 2.2 came: ignored as older), 1.2 and 1.4 dropped, 3.5 skipped.
    assert [(s.t, s.value.values[0] / 2) for s in seen] == [(2.5, 3.0)]
    assert host.stats.missed == 1
    host.close()
    bus.close()


def test_records_merged_from_heartbeat_windows_with_drops():
    bus = InProcessBus()
    clock = SimulatedClock()
    host = _host(bus, "d", clock)
    key = SOURCE.key("d")
    beats = []
    for k in range(200):  # every sample stamped before the release it misses: 200 late
        clock.set(k + 0.5)
        host.release(k + 0.5)
        _send(bus, key, k, k + 0.2)
        if k % 20 == 19:
            beats.append(host.heartbeat())
    full = host.timing_record()
    assert len(full) == 200 and host.heartbeat().timing_record_start == 200 - 64
    for order in (beats, beats[::-1]):  # in any order; one dropped (a gap of 40 < 64)
        merged = TimingRecords()
        for hb in order:
            if hb is not beats[4]:
                merged.add(hb)
        record, complete = merged.record("reader")
        assert complete and record == full
    # Every late sample's release was filled in by a later heartbeat.
    assert [f.until_t for f in record[:-1]] == [k + 1.5 for k in range(199)]
    holes = TimingRecords()
    for hb in beats[:2] + beats[6:]:  # 80 faults between two received windows: a hole
        holes.add(hb)
    record, complete = holes.record("reader")
    assert not complete and len(record) < 200
    assert holes.replay("reader").exact_until == 0.5  # exact only before the first fault
    host.close()
    bus.close()


def test_lockstep_runs_have_no_timing_faults():
    runner = LockstepRunner(demo_nodes(seed=1, phase_s=0.125))
    result = runner.run(12.0)
    runner.close()
    assert {n: h.heartbeat().timing_faults for n, h in result.hosts.items()} == {
        "signal": 0, "smoother": 0, "monitor": 0}


def test_wall_time_run_with_late_samples_equals_its_lockstep_replay():
    # The source publishes every 0.1 s, every other sample 0.03 s late; the reader reads at
    # 0.02 and 0.07 s past the source's releases: a late sample is seen 0.05 s later.
    period, late = 0.05, 0.03
    bus = InProcessBus()
    clock = WallClock()
    source, reader = _Jittery(2 * period, late), _Reader(period, 0.02)
    got = []
    bus.subscribe(DOUBLED.key("w"), lambda _k, d: got.append(decode_sample(d, Vector)))
    hosts = [NodeHost(source, bus.session(), "w", clock), NodeHost(reader, bus.session(), "w",
                                                                    clock)]
    with WallClockRunner(hosts):
        time.sleep(1.5)
    hb = hosts[1].heartbeat()
    assert hb.inputs[0].late >= 5, hb.inputs[0]
    t0 = source.first_t
    assert t0 is not None

    def series(samples, shift):
        return {round((s.t - shift - 0.02) / period): tuple(s.value.values) for s in samples}

    bus_y = series([s for s in got if s.t > t0], t0)

    def lockstep(replay):
        runner = LockstepRunner([_Jittery(2 * period, 0.0), _Reader(period, 0.02)], "l",
                                replay=replay)
        result = runner.run(1.5)
        runner.close()
        return series([decode_sample(s.payload, Vector) for s in result.samples
                       if s.key.endswith("t/doubled")], 0.0)

    replayed = lockstep({"reader": TimingReplay.from_record(hb.timing_record, t0)})
    plain = lockstep(None)
    common = sorted(set(bus_y) & set(replayed))
    assert len(common) >= 20
    assert [bus_y[k] for k in common] == [replayed[k] for k in common]
    assert [bus_y[k] for k in common] != [plain[k] for k in common]
    # The sample's age at each read (in 0.01 s): 2 and 7 on time, 12 when one came late.
    assert {bus_y[k][1] for k in common} == {2.0, 7.0, 12.0}
    assert np.isfinite([v for k in common for v in bus_y[k]]).all()
    bus.close()
