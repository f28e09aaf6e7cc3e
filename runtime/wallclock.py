"""Execution of nodes in wall time on any bus (Zenoh in deployments).

One scheduler thread per process releases every hosted node at the Unix
times ``phase_s + k * period_s`` (so nodes in different processes and on
hosts with synced clocks share one grid of release instants), and each node
steps on a worker thread of its own, so a slow planner never delays a fast
stabilizer in the same process. A release that finds the node's previous step
still running is an **overrun**: it is skipped, counted (with every further
release missed) and logged, and reported in the node's heartbeat, never dropped
silently. The scheduler also watches for stale inputs every ``watch_period_s``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
from collections.abc import Sequence

from runtime.clock import WallClock
from runtime.host import NodeHost

__all__ = ["WallClockRunner"]

log = logging.getLogger("paracoord.node")


class _Worker:
    def __init__(self, host: NodeHost) -> None:
        self.host = host
        self.busy = threading.Event()
        self._queue: queue.Queue[float | None] = queue.Queue()
        self._thread = threading.Thread(target=self._loop, name=f"node-{host.node.name}",
                                        daemon=True)
        self._thread.start()

    def submit(self, t: float) -> None:
        self.busy.set()
        self._queue.put(t)

    def _loop(self) -> None:
        while True:
            t = self._queue.get()
            if t is None:
                return
            try:
                self.host.release(t)
            finally:
                self.busy.clear()

    def close(self, timeout: float = 5.0) -> None:
        self._queue.put(None)
        if self._thread is not threading.current_thread():
            self._thread.join(timeout)


class WallClockRunner:
    """Release ``hosts`` in wall time until :meth:`close`.

    Parameters
    ----------
    hosts : sequence of NodeHost
        Hosts whose clock is a :class:`~runtime.clock.WallClock`.
    watch_period_s : float, optional
        Tick of the staleness watch (default a quarter of the shortest period,
        at most 50 ms).
    """

    def __init__(self, hosts: Sequence[NodeHost], watch_period_s: float | None = None) -> None:
        if not hosts:
            raise ValueError("no nodes to run")
        clocks = {type(h.clock) for h in hosts}
        if clocks != {WallClock}:
            raise ValueError("a wall-clock runner needs hosts on a WallClock")
        self.hosts = list(hosts)
        self.clock: WallClock = hosts[0].clock  # type: ignore[assignment]
        shortest = min(h.node.period_s for h in hosts)
        self.watch_period_s = watch_period_s or min(0.05, shortest / 4)
        self._stop = threading.Event()
        self._workers = [_Worker(h) for h in self.hosts]
        self._thread: threading.Thread | None = None

    def start(self) -> WallClockRunner:
        """Start releasing (the first release of each node is its next grid instant)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._loop, name="node-scheduler",
                                            daemon=True)
            self._thread.start()
        return self

    def _loop(self) -> None:
        now = self.clock.now()
        ks = [h.node.release_after(now) for h in self.hosts]
        next_watch = now
        while not self._stop.is_set():
            due = [h.node.release_time(k) for h, k in zip(self.hosts, ks, strict=True)]
            t_next = min(min(due), next_watch)
            if not self.clock.wait_until(t_next, self._stop):
                return
            now = self.clock.now()
            if now >= next_watch:
                for host in self.hosts:
                    host.watch(now)
                next_watch = now + self.watch_period_s
            for i, (host, worker) in enumerate(zip(self.hosts, self._workers, strict=True)):
                t_rel = due[i]
                if t_rel > now:
                    continue
                # Releases that passed while we were late or the node was busy are missed.
                behind = math.floor((now - t_rel) / host.node.period_s)
                if worker.busy.is_set():
                    host.skipped(t_rel, 1 + behind, overrun=True)
                elif behind > 0:
                    host.skipped(t_rel, behind, overrun=False)
                    worker.submit(host.node.release_time(ks[i] + behind))
                else:
                    worker.submit(t_rel)
                ks[i] += 1 + behind

    def close(self) -> None:
        """Stop releasing, let running steps finish, close every host (idempotent)."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        for worker in self._workers:
            worker.close()
        for host in self.hosts:
            host.close()

    def __enter__(self) -> WallClockRunner:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()
