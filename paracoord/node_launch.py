"""Node processes of a scenario run over Zenoh: start them, wait for them, kill one on cue.

Shared by the bus runs of the hierarchical controllers and of the UAV formation:
every role is one ``paracoord node FACTORY --params JSON`` process, released on
the Unix-time grid from ``t0``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, TextIO

from paracoord.launch import Child, LaunchError, ProcessGroup, child_argv
from protocol import keys
from protocol.bus.zenoh_bus import ZenohBus
from protocol.samples import Sample, decode_sample
from protocol.status import Heartbeat
from runtime.replay import TimingRecords, TimingReplay

__all__ = ["HeartbeatLog", "quiet_nodes", "run_until", "start_roles", "start_router",
           "wait_until_alive"]


class HeartbeatLog:
    """The heartbeats of a run's nodes as an observer receives them: each node's newest
    (by its uptime) with its stamp, and the merged timing-fault records."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._records = TimingRecords()
        self._newest: dict[str, Sample[Heartbeat]] = {}

    def subscribe(self, bus: ZenohBus, deployment: str, kinds: dict[str, str]) -> None:
        """Receive the heartbeats of node name -> kind."""
        for name, kind in kinds.items():
            bus.subscribe(keys.status_key(deployment, kind, name), self._on_status)

    def _on_status(self, key: str, data: bytes) -> None:
        try:
            beat = decode_sample(data, Heartbeat)
        except Exception:
            return  # not a heartbeat: nothing to learn from it
        with self._lock:
            self._records.add(beat.value)
            newest = self._newest.get(beat.value.id)
            if newest is None or newest.value.uptime_s <= beat.value.uptime_s:
                self._newest[beat.value.id] = beat

    def newest(self) -> dict[str, Sample[Heartbeat]]:
        """Node name -> its newest heartbeat sample."""
        with self._lock:
            return dict(self._newest)

    def replays(self, t0: float, scale: float) -> dict[str, TimingReplay]:
        """Node name -> its timing faults as a lock-step replay (scenario time)."""
        with self._lock:
            return {n: self._records.replay(n, t0, scale) for n in self._records.nodes()}

    def fault_counts(self) -> dict[str, int]:
        """Node name -> timing faults received."""
        with self._lock:
            return {n: len(self._records.record(n)[0]) for n in self._records.nodes()}

    def unreported_release(self, node: str, last_release_s: float | None, t0: float,
                           scale: float) -> float | None:
        """``last_release_s`` (scenario time) if the killed ``node`` made that release after
        its last heartbeat: its timing faults are known only up to that heartbeat."""
        newest = self.newest().get(node)
        last_beat = -math.inf if newest is None else (newest.t - t0) / scale
        if last_release_s is not None and last_release_s > last_beat + 1e-6:
            return last_release_s
        return None


@contextmanager
def quiet_nodes() -> Iterator[None]:
    """Mute the node warnings (stale inputs) of lock-step reference runs: they repeat what
    the bus run's nodes logged themselves; a failing step still raises."""
    logger = logging.getLogger("paracoord.node")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def start_router(group: ProcessGroup, endpoint: str, deployment: str,
                 startup_margin_s: float) -> None:
    """Start the scenario's router on ``endpoint`` and wait until it listens.

    Raises
    ------
    LaunchError
        If the router process died before listening.
    """
    from paracoord.router import wait_for_port

    group.start("router", child_argv("router", "--listen", endpoint, "--deployment",
                                     deployment, "--parent-pid", str(os.getpid())))
    if not wait_for_port(endpoint, startup_margin_s):
        group.check()


def start_roles(group: ProcessGroup, factory: str, roles: dict[str, dict[str, Any]],
                base: dict[str, Any], t0: float, deployment: str, endpoint: str,
                status_period_s: float | None = None) -> dict[str, Child]:
    """Start one node process per role, with ``{**base, **role, "t0": t0}`` as parameters.

    Parameters
    ----------
    group : ProcessGroup
        Where the processes go (stopped with it).
    factory : str
        ``module:function`` returning the role's nodes.
    roles : dict
        Process name -> its own parameters.
    base : dict
        Parameters common to every role.
    t0 : float
        Unix time of scenario time 0.
    deployment, endpoint : str
        Deployment and router endpoint.
    status_period_s : float, optional
        Least time between two heartbeats of a node (the processes' default if ``None``).

    Returns
    -------
    dict
        Process name -> started child.
    """
    children = {}
    period = [] if status_period_s is None else ["--status-period", repr(status_period_s)]
    for name, extra in roles.items():
        params = {**base, **extra, "t0": t0}
        children[name] = group.start(name, child_argv(
            "node", factory, "--params", json.dumps(params), "--deployment", deployment,
            "--connect", endpoint, "--parent-pid", str(os.getpid()), *period))
    return children


def wait_until_alive(bus: ZenohBus, group: ProcessGroup, deployment: str,
                     kinds: dict[str, str], t0: float, startup_margin_s: float) -> None:
    """Wait until every node of ``kinds`` (name -> kind) holds its liveliness token.

    Raises
    ------
    LaunchError
        If a process died, or the nodes are not up half a second before ``t0``.
    """
    want = {keys.alive_key(deployment, kind, n) for n, kind in kinds.items()}
    while not want <= bus.alive(keys.alive_prefix(deployment), timeout=0.5):
        group.check()
        if time.time() > t0 - 0.5:
            raise LaunchError(f"node processes not up {startup_margin_s:g} s after launch; "
                              "raise the startup margin")
        time.sleep(0.05)


def run_until(end: float, t0: float, scale: float, kill: tuple[str, float] | None,
              children: dict[str, Child], status: TextIO, label: str) -> float | None:
    """Sleep until Unix time ``end``; SIGKILL ``kill[0]`` at scenario time ``kill[1]``.

    Returns
    -------
    float or None
        Scenario time of the kill (``None``: nothing killed).
    """
    killed_at = None
    while time.time() < end:
        if kill is not None and killed_at is None and time.time() >= t0 + kill[1] * scale:
            children[kill[0]].popen.kill()
            killed_at = (time.time() - t0) / scale
            print(f"{label}: SIGKILL {kill[0]} at scenario time {killed_at:.2f} s",
                  file=status, flush=True)
        time.sleep(0.005)
    return killed_at
