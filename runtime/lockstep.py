"""Deterministic execution of nodes in simulated time, in one process, on an in-process bus.

Every node gets its own bus session on one :class:`~protocol.bus.inprocess.InProcessNetwork`
(as if each were a process of its own) and a host on one shared
:class:`~runtime.clock.SimulatedClock`. The runner releases nodes at
``phase_s + k * period_s`` in time order; nodes released at the same instant
run in the order they were given. The in-process bus delivers a publication
synchronously, so a node released later at the same instant already sees it.
Stale inputs are watched at every event and at a fixed tick. Nothing depends
on the wall clock or on thread timing: the same nodes with the same seeds give
the same samples, bit for bit.

Times are kept as integer nanoseconds for ordering, so that release instants
that coincide in exact arithmetic (``3 * 0.25`` and ``0.75``) coincide here too.
"""

from __future__ import annotations

import heapq
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from protocol.bus.inprocess import InProcessNetwork
from protocol.codec import CodecLimits
from runtime.clock import SimulatedClock
from runtime.host import NodeEvent, NodeHost
from runtime.node import Node
from runtime.replay import TimingReplay

__all__ = ["LockstepResult", "LockstepRunner", "RecordedSample"]

_NS = 1_000_000_000


def _ns(t: float) -> int:
    return round(t * _NS)


@dataclass(frozen=True)
class RecordedSample:
    """One publication of a lock-step run, as it went over the bus."""

    key: str
    payload: bytes


@dataclass
class LockstepResult:
    """What a lock-step run produced.

    Attributes
    ----------
    t_end : float
        Last simulated time reached.
    samples : list of RecordedSample
        Every publication on a node topic, in publication order.
    events : list of NodeEvent
        Every event of every host, in order.
    hosts : dict
        Node name -> host (stats, heartbeats, inputs).
    """

    t_end: float
    samples: list[RecordedSample] = field(default_factory=list)
    events: list[NodeEvent] = field(default_factory=list)
    hosts: dict[str, NodeHost] = field(default_factory=dict)


class LockstepRunner:
    """Run ``nodes`` in simulated time.

    Parameters
    ----------
    nodes : sequence of Node
        The nodes; at equal release times they run in this order.
    deployment : str
        Deployment name of the in-process keys.
    watch_period_s : float, optional
        Tick of the staleness watch (default a quarter of the shortest period).
    status_period_s : float or None
        Heartbeats in simulated time (``None``: none; they carry wall-clock step
        times, which are not deterministic).
    limits : CodecLimits, optional
        Decode limits.
    t0 : float
        Start time.
    replay : mapping of str to TimingReplay, optional
        Node name -> the timing faults of a wall-time run to reproduce
        (:mod:`runtime.replay`).
    """

    def __init__(self, nodes: Sequence[Node], deployment: str = "lockstep", *,
                 watch_period_s: float | None = None, status_period_s: float | None = None,
                 limits: CodecLimits | None = None, t0: float = 0.0,
                 replay: Mapping[str, TimingReplay] | None = None) -> None:
        names = [n.name for n in nodes]
        if len(set(names)) != len(names):
            raise ValueError(f"node names must be unique, got {names}")
        if not nodes:
            raise ValueError("no nodes to run")
        self.nodes = list(nodes)
        self.clock = SimulatedClock(t0)
        self.network = InProcessNetwork()
        self.result = LockstepResult(t_end=t0)
        self._recorder = self.network.bus()
        self._recorder.subscribe(f"paracoord/{deployment}/topic/**", self._record)
        self.hosts = [NodeHost(n, self.network.bus(), deployment, self.clock, limits=limits,
                               status_period_s=status_period_s,
                               on_event=self.result.events.append,
                               replay=(replay or {}).get(n.name)) for n in self.nodes]
        self.result.hosts = {h.node.name: h for h in self.hosts}
        shortest = min(n.period_s for n in self.nodes)
        self.watch_period_s = watch_period_s or shortest / 4
        self._t0 = t0
        self._stops: dict[str, int] = {}
        self._dead: set[str] = set()
        self._queue: list[tuple[int, int, int, int]] = []
        for i, node in enumerate(self.nodes):
            k = self._first_release(node, t0)
            heapq.heappush(self._queue, (_ns(node.release_time(k)), i, k, 0))
        heapq.heappush(self._queue, (_ns(t0), len(self.nodes), 0, 1))

    @staticmethod
    def _first_release(node: Node, t0: float) -> int:
        k = 0
        while node.release_time(k) < t0 - 1e-12:
            k += 1
        return k

    def _record(self, key: str, payload: bytes) -> None:
        self.result.samples.append(RecordedSample(key, payload))

    def stop_node_at(self, name: str, t: float) -> None:
        """Let node ``name`` die at ``t``: no release at or after ``t``, its token withdrawn.

        Models a crashed process in simulated time (for tests of staleness handling).
        """
        if name not in self.result.hosts:
            raise KeyError(f"no node named {name!r}")
        self._stops[name] = _ns(t)

    def run(self, t_end: float) -> LockstepResult:
        """Advance simulated time to ``t_end`` (inclusive); returns the result so far."""
        end = _ns(t_end)
        watch = _ns(self.watch_period_s)
        while self._queue and self._queue[0][0] <= end:
            t_ns, index, k, is_watch = heapq.heappop(self._queue)
            t = t_ns / _NS
            self.clock.set(t)
            if is_watch:
                for host in self.hosts:
                    if host.node.name not in self._dead:
                        host.watch(t)
                heapq.heappush(self._queue, (t_ns + watch, index, k + 1, 1))
                continue
            host = self.hosts[index]
            stop = self._stops.get(host.node.name)
            if stop is not None and t_ns >= stop:
                host.close()
                self._dead.add(host.node.name)
                continue
            host.watch(t)
            host.release(t)
            heapq.heappush(self._queue, (_ns(host.node.release_time(k + 1)), index, k + 1, 0))
        self.clock.set(max(self.clock.now(), t_end))
        self.result.t_end = t_end
        return self.result

    def close(self) -> None:
        """Close every host and bus session."""
        for host in self.hosts:
            host.close()
            host.bus.close()
        self._recorder.close()

    def __enter__(self) -> LockstepRunner:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
