"""A node on a bus: subscriptions, stamping, publication, staleness and the heartbeat.

:class:`NodeHost` is the only place where a :class:`~runtime.node.Node` meets a
:class:`~protocol.bus.base.Bus` and a :class:`~runtime.clock.Clock`:

* every input topic is subscribed; each sample is decoded with the topic's
  payload model (a sample that fails is counted as rejected and logged, never
  handed to the node), its sequence number is checked per source (gaps counted,
  an old or repeated sample ignored and counted as reordered) and its age on
  arrival measured from its own time;
* releases whose inputs may differ from what a lock-step run of the same nodes
  would have shown them are counted as timing faults, with the earliest one's
  time: a sample that arrived after a release stamped later than it (late), a
  release that read a sample stamped after its own time (read ahead), a sample
  lost while a release that wanted it ran, a missed release. A wall-time run
  with none of these equals the lock-step run; the heartbeat lists them, and a
  lock-step host given that list as a :class:`~runtime.replay.TimingReplay`
  sees what the wall-time node saw;
* :meth:`release` runs ``step`` on a snapshot of the newest samples and
  publishes each output stamped with the release time and a per-topic sequence
  number, in the topic's traffic class;
* :meth:`watch` marks an input stale when its newest sample is older than
  ``node.stale_after`` periods of its publisher, logs it once, counts it and
  records when it was detected; the input becomes fresh again with the next sample;
* the heartbeat (:class:`~protocol.status.Heartbeat`) with all of these counts
  is published on ``status/<kind>/<name>`` at most every ``status_period_s``
  after a release, and a liveliness token ``alive/<kind>/<name>`` is held while
  the host lives (``announce=False`` leaves the token to the caller).

No numerics here, and no scheduling: runners decide when to release and watch.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from protocol import keys
from protocol.bus.base import Bus, Declaration, close_all
from protocol.codec import CodecLimits, ProtocolError
from protocol.qos import TELEMETRY
from protocol.samples import Sample, decode_sample, encode_sample
from protocol.status import TIMING_RECORD_WINDOW, Heartbeat, InputStatus, TimingFault
from runtime.clock import Clock
from runtime.node import Inputs, Node
from runtime.replay import TimingReplay

__all__ = ["NodeEvent", "NodeHost", "StepStats"]

log = logging.getLogger("paracoord.node")

#: Timing faults a host keeps at most (beyond, they are counted only).
MAX_RECORDED_FAULTS = 50_000


@dataclass(frozen=True)
class NodeEvent:
    """Something a host noticed: an input went ``stale`` or became ``fresh``, a step
    ``failed``, a release was skipped because of an ``overrun`` or a ``late`` scheduler.

    Attributes
    ----------
    t : float
        When (on the host's clock).
    node : str
        The host's node.
    kind : str
        ``"stale"``, ``"fresh"``, ``"failed"``, ``"overrun"`` or ``"late"``.
    port : str or None
        Input port concerned (stale / fresh).
    source : str or None
        Publisher of the newest sample on that port.
    detail : str
        Human-readable detail.
    """

    t: float
    node: str
    kind: str
    port: str | None = None
    source: str | None = None
    detail: str = ""


@dataclass
class StepStats:
    """Counts of a node's releases."""

    steps: int = 0
    overruns: int = 0
    missed: int = 0
    failures: int = 0
    total_step_s: float = 0.0
    max_step_s: float = 0.0
    timing_faults: int = 0
    first_timing_fault_t: float | None = None


@dataclass
class _Port:
    name: str
    topic: Any
    newest: Sample[Any] | None = None
    last_seq: dict[str, int] = field(default_factory=dict)
    last_t: dict[str, float] = field(default_factory=dict)
    status: InputStatus = field(default_factory=lambda: InputStatus(port="", topic=""))


class NodeHost:
    """Bind ``node`` to ``bus`` in ``deployment``, with ``clock`` for stamps and ages.

    Parameters
    ----------
    node : Node
        The node.
    bus : Bus
        Its bus (not closed by the host).
    deployment : str
        Deployment name.
    clock : Clock
        Stamps published samples, measures ages and staleness.
    limits : CodecLimits, optional
        Decode limits of incoming samples.
    announce : bool
        Declare the liveliness token ``alive/<kind>/<name>``.
    status_period_s : float or None
        Least time between two heartbeats (``None``: no heartbeat).
    on_event : callable, optional
        Called with every :class:`NodeEvent` (on the thread that noticed it).
    replay : TimingReplay, optional
        Timing faults of a wall-time run to reproduce (lock-step hosts only).
    """

    def __init__(self, node: Node, bus: Bus, deployment: str, clock: Clock, *,
                 limits: CodecLimits | None = None, announce: bool = True,
                 status_period_s: float | None = 1.0,
                 on_event: Callable[[NodeEvent], None] | None = None,
                 replay: TimingReplay | None = None) -> None:
        self.node = node
        self.bus = bus
        self.deployment = keys.check_name(deployment, "deployment")
        self.clock = clock
        self.limits = limits
        self.status_period_s = status_period_s
        self.on_event = on_event
        self.stats = StepStats()
        self.events: list[NodeEvent] = []
        self._lock = threading.Lock()
        self._ports = {port: _Port(port, topic, status=InputStatus(port=port, topic=topic.name))
                       for port, topic in node.inputs.items()}
        self._out_seq = dict.fromkeys(node.outputs, 0)
        self._out_keys = {port: topic.key(self.deployment) for port, topic in node.outputs.items()}
        self._status_key = keys.status_key(self.deployment, node.kind, node.name)
        self._last_status: float | None = None
        self._status_seq = 0
        self._started_wall = time.monotonic()
        self._host = socket.gethostname()
        self._decls: list[Declaration] = []
        self.started = False
        #: Time of the newest release whose inputs were taken.
        self._released_t: float | None = None
        self._record: list[TimingFault] = []
        self._unseen: list[int] = []  # late samples (record indices) not yet released
        self._replay = replay
        self._held: list[tuple[float, str, Sample[Any]]] = []
        try:
            for port, topic in node.inputs.items():
                self._decls.append(bus.subscribe(
                    topic.key(self.deployment),
                    lambda _key, data, port=port: self._on_sample(port, data)))
            if announce:
                self._decls.append(bus.declare_alive(
                    keys.alive_key(self.deployment, node.kind, node.name)))
        except Exception:
            self.close()
            raise

    # -- inputs --------------------------------------------------------------------------

    def _on_sample(self, port_name: str, data: bytes) -> None:
        port = self._ports[port_name]
        try:
            sample = decode_sample(data, port.topic.payload, self.limits)
        except ProtocolError as exc:
            with self._lock:
                port.status.rejected += 1
            log.warning("node %s: rejected a sample on %s: %s", self.node.name,
                        port.topic.name, exc)
            return
        if self._replay is not None:
            intercepted, visible = self._replay.intercept(port_name, sample.source, sample.t)
            if intercepted:
                if visible is not None:
                    with self._lock:
                        self._held.append((visible, port_name, sample))
                return
        self._accept(port_name, sample)

    def _accept(self, port_name: str, sample: Sample[Any]) -> None:
        port = self._ports[port_name]
        now = self.clock.now()
        fresh_again = False
        with self._lock:
            st = port.status
            last = port.last_seq.get(sample.source)
            if last is not None and sample.seq <= last:
                st.reordered += 1
                return
            released = self._released_t
            if last is not None and sample.seq > last + 1:
                st.gaps += sample.seq - last - 1
                before = port.last_t[sample.source]
                if released is not None and released > before:
                    # A release since the previous sample may have wanted a lost one.
                    self._timing_fault(TimingFault(
                        kind="lost", release_t=self._release_after(before), port=port_name,
                        source=sample.source, t=before, until_t=sample.t))
            port.last_seq[sample.source] = sample.seq
            port.last_t[sample.source] = sample.t
            late = released is not None and sample.t < released
            index = None
            if late:
                st.late += 1
                index = self._timing_fault(TimingFault(
                    kind="late", release_t=self._release_after(sample.t), port=port_name,
                    source=sample.source, t=sample.t))
            if port.newest is not None and sample.t < port.newest.t:
                st.reordered += 1  # another source's older sample: keep the newest
                return
            if late and index is not None:
                self._unseen.append(index)
            port.newest = sample
            st.received += 1
            st.last_t = sample.t
            st.source = sample.source
            age = max(0.0, now - sample.t)
            st.max_arrival_age_s = age if st.max_arrival_age_s is None else max(
                st.max_arrival_age_s, age)
            if st.stale:
                st.stale = False
                fresh_again = True
        if fresh_again:
            self._event(NodeEvent(now, self.node.name, "fresh", port_name, sample.source,
                                  f"sample {sample.seq} at t={sample.t:.3f}"))

    def timing_record(self) -> list[TimingFault]:
        """Every timing fault recorded so far (the heartbeat lists only the newest)."""
        with self._lock:
            return list(self._record)

    def _release_after(self, t: float) -> float:
        """The node's first release time after ``t``."""
        return self.node.release_time(self.node.release_after(t))

    def _timing_fault(self, fault: TimingFault) -> int | None:
        """Count and list (under the lock) a release whose inputs may differ from
        lock-step's; the fault's index in the record (``None`` if not listed)."""
        t = fault.release_t
        if t < self.node.timing_from_s:
            return None
        s = self.stats
        s.timing_faults += 1
        if s.first_timing_fault_t is None or t < s.first_timing_fault_t:
            s.first_timing_fault_t = t
        if len(self._record) >= MAX_RECORDED_FAULTS:
            return None
        self._record.append(fault)
        return len(self._record) - 1

    def _take_inputs(self, t: float) -> Inputs:
        """The inputs of the release at ``t``, checked for samples stamped after it."""
        with self._lock:
            due = t + (self._replay.tolerance_s if self._replay is not None else 0.0)
            held = sorted((h for h in self._held if h[0] <= due), key=lambda h: h[2].t)
            self._held = [h for h in self._held if h[0] > due]
        for _, port_name, sample in held:  # replay: the late samples this release saw
            self._accept(port_name, sample)
        with self._lock:
            for i in self._unseen:
                self._record[i] = self._record[i].model_copy(update={"until_t": t})
            self._unseen.clear()
            for name, port in self._ports.items():
                if port.newest is not None and port.newest.t > t:
                    port.status.read_ahead += 1
                    self._timing_fault(TimingFault(kind="read_ahead", release_t=t, port=name,
                                                   source=port.newest.source,
                                                   t=port.newest.t))
            if self._released_t is None or t > self._released_t:
                self._released_t = t
            return self._inputs(t)

    def _bound(self, port: _Port) -> float | None:
        newest = port.newest
        return None if newest is None else self.node.stale_after * newest.period_s

    def watch(self, now: float) -> None:
        """Mark inputs whose newest sample is older than their bound as stale (once each)."""
        noticed = []
        with self._lock:
            for port in self._ports.values():
                bound = self._bound(port)
                if bound is None or port.status.stale or port.newest is None:
                    continue
                age = now - port.newest.t
                if age > bound:
                    port.status.stale = True
                    port.status.stale_detected_t = now
                    port.status.stale_events += 1
                    noticed.append(NodeEvent(
                        now, self.node.name, "stale", port.name, port.newest.source,
                        f"newest sample of {port.topic.name!r} from {port.newest.source!r} "
                        f"is {age:.3f} s old (bound {bound:.3f} s)"))
        for event in noticed:
            log.warning("node %s: input %s stale: %s", self.node.name, event.port, event.detail)
            self._event(event)

    def snapshot(self, t: float) -> Inputs:
        """The inputs as the node would see them at ``t``."""
        with self._lock:
            return self._inputs(t)

    def _inputs(self, t: float) -> Inputs:
        samples = {name: port.newest for name, port in self._ports.items()}
        stale = {name: port.status.stale for name, port in self._ports.items()}
        return Inputs(t, samples, stale)

    # -- releases ------------------------------------------------------------------------

    def release(self, t: float) -> bool:
        """Run one step at release time ``t`` and publish its outputs; ``False`` if it failed.

        A failing step is logged, counted and reported as an event; it never
        stops the host.
        """
        if self._replay is not None and self._replay.skips(t):
            with self._lock:
                self.stats.missed += 1
            return True
        if not self.started:
            self.node.start(t)
            self.started = True
        inputs = self._take_inputs(t)
        t0 = time.perf_counter()
        try:
            outputs = self.node.step(t, inputs)
            unknown = set(outputs) - set(self.node.outputs)
            if unknown:
                raise ValueError(f"step returned unknown output port(s) {sorted(unknown)}")
            payloads = [(port, outputs[port]) for port in self.node.outputs if port in outputs]
            for port, value in payloads:
                expected = self.node.outputs[port].payload
                if not isinstance(value, expected):
                    raise TypeError(f"output {port!r} must be a {expected.__name__}, got "
                                    f"{type(value).__name__}")
        except Exception as exc:  # a node's bug must not kill its host
            self.stats.failures += 1
            log.exception("node %s: step at t=%.3f failed", self.node.name, t)
            self._event(NodeEvent(self.clock.now(), self.node.name, "failed",
                                  detail=f"{type(exc).__name__}: {exc}"))
            return False
        finally:
            elapsed = time.perf_counter() - t0
            self.stats.steps += 1
            self.stats.total_step_s += elapsed
            self.stats.max_step_s = max(self.stats.max_step_s, elapsed)
        for port, value in payloads:
            topic = self.node.outputs[port]
            seq = self._out_seq[port]
            self._out_seq[port] = seq + 1
            sample = Sample(topic=topic.name, source=self.node.name, seq=seq, t=t,
                            period_s=self.node.period_s, value=value)
            try:
                self.bus.publish(self._out_keys[port], encode_sample(sample), topic.qos)
            except Exception as exc:  # a closed bus or an unencodable value
                log.warning("node %s: publishing %s failed: %s", self.node.name, topic.name,
                            exc)
        self._maybe_publish_status(t)
        return True

    def skipped(self, t: float, missed: int, overrun: bool) -> None:
        """Record ``missed`` releases skipped at ``t``: an overrun (the previous step was
        still running) or a late scheduler (the process was paused or starved)."""
        with self._lock:
            self.stats.missed += missed
            self.stats.overruns += overrun
            for i in range(missed):
                self._timing_fault(TimingFault(kind="missed",
                                               release_t=t + i * self.node.period_s))
        what = "overran" if overrun else "was late"
        if self.stats.missed == missed or self.stats.missed % 10 < missed:
            log.warning("node %s: release at t=%.3f %s (%d overruns, %d releases missed so "
                        "far)", self.node.name, t, what, self.stats.overruns, self.stats.missed)
        self._event(NodeEvent(t, self.node.name, "overrun" if overrun else "late",
                              detail=f"{missed} release(s) missed"))

    # -- status ----------------------------------------------------------------------------

    def heartbeat(self) -> Heartbeat:
        """The current status."""
        with self._lock:
            inputs = [port.status.model_copy() for port in self._ports.values()]
            faults, first_fault = self.stats.timing_faults, self.stats.first_timing_fault_t
            start = max(0, len(self._record) - TIMING_RECORD_WINDOW)
            window = self._record[start:]
        s = self.stats
        fields = {k: v for k, v in self.node.status_fields().items()}
        fields.setdefault("failures", s.failures)
        return Heartbeat(
            kind=self.node.kind, id=self.node.name, pid=os.getpid(), host=self._host,
            uptime_s=time.monotonic() - self._started_wall, period_s=self.node.period_s,
            steps=s.steps, overruns=s.overruns, missed=s.missed, max_step_s=s.max_step_s,
            mean_step_s=s.total_step_s / s.steps if s.steps else 0.0, inputs=inputs,
            fields=fields, timing_faults=faults, first_timing_fault_t=first_fault,
            timing_record=window, timing_record_start=start,
        )

    def _maybe_publish_status(self, t: float) -> None:
        period = self.status_period_s
        if period is None or (self._last_status is not None and t - self._last_status
                              < period - 1e-9):
            return
        self._last_status = t
        sample = Sample(topic=f"status/{self.node.kind}/{self.node.name}", source=self.node.name,
                        seq=self._status_seq, t=t, period_s=max(period, self.node.period_s),
                        value=self.heartbeat())
        self._status_seq += 1
        try:
            self.bus.publish(self._status_key, encode_sample(sample), TELEMETRY)
        except Exception as exc:
            log.debug("node %s: heartbeat failed: %s", self.node.name, exc)

    def _event(self, event: NodeEvent) -> None:
        with self._lock:
            self.events.append(event)
        if self.on_event is not None:
            try:
                self.on_event(event)
            except Exception:  # an observer must not break the host
                log.exception("node %s: event callback failed", self.node.name)

    # -- lifetime ----------------------------------------------------------------------------

    def close(self) -> None:
        """Withdraw the token and the subscriptions (idempotent)."""
        decls, self._decls = self._decls, []
        close_all(decls)
