"""The hierarchical components as runtime nodes: lock-step on the in-process bus, or processes.

:class:`ComponentNode` wraps a component of :mod:`agents.hierarchical.components`
/ :mod:`agents.hierarchical.controllers` (pure numerics, arrays in and out) as a
:class:`runtime.node.Node` whose ports carry :class:`protocol.samples.Vector`
samples; the wrapped ``step`` sees the newest sample of each input as a
:class:`~agents.hierarchical.components.Stamped`. :func:`make_nodes` is the node
factory of ``paracoord node agents.hierarchical.nodes:make_nodes`` (the process
runs of ``paracoord hier simulate --bus``), and :func:`simulate` runs the same
nodes under the runtime's :class:`runtime.lockstep.LockstepRunner`: one process,
in-process bus (every sample encoded and decoded as over Zenoh), simulated time,
deterministic. It is the only lock-step driver of the hierarchy.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from agents.hierarchical.components import (
    TOPIC_APPLIED,
    TOPIC_REFERENCE,
    TOPIC_SETPOINT,
    TOPIC_STATE,
    Component,
    Stamped,
    Timebase,
)
from agents.hierarchical.scenario import (
    CONTROLLERS,
    SCENARIOS,
    SetpointSource,
    Setup,
    SimulationResult,
    components_for,
    make_setup,
    plant_components,
    upper_components,
)
from protocol.qos import SETPOINT, STATE, TELEMETRY, QoS
from protocol.samples import Payload, Vector, decode_sample
from runtime.lockstep import LockstepRunner
from runtime.node import Inputs, Node, Topic
from runtime.replay import TimingReplay

__all__ = ["ComponentNode", "make_nodes", "port_of", "simulate"]


def port_of(topic: str) -> str:
    """Port name of a topic (``mass_spring/reference/sub1`` -> ``reference.sub1``)."""
    return topic.split("/", 1)[1].replace("/", ".")


def _qos(topic: str) -> QoS:
    if topic == TOPIC_STATE:
        return STATE
    if topic == TOPIC_APPLIED:
        return TELEMETRY
    if topic == TOPIC_SETPOINT or topic.startswith(TOPIC_REFERENCE):
        return SETPOINT
    raise ValueError(f"no traffic class for topic {topic!r}")


class ComponentNode(Node):
    """A hierarchical component as a periodic node.

    Parameters
    ----------
    component : Component
        The wrapped component (its name, kind, period, phase and topics are the node's).
    timing_from_s : float
        Release time from which the host records timing faults (the scenario start).
    """

    def __init__(self, component: Component, timing_from_s: float = -math.inf) -> None:
        self.component = component
        self._in = {port_of(t): t for t in component.inputs}
        self._out = {t: port_of(t) for t in component.outputs}
        super().__init__(
            component.name,
            component.period_s,
            component.phase_s,
            inputs={p: Topic(t, Vector, _qos(t)) for p, t in self._in.items()},
            outputs={p: Topic(t, Vector, _qos(t)) for t, p in self._out.items()},
            kind=component.kind,
            timing_from_s=timing_from_s,
        )

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        view: dict[str, Stamped | None] = {}
        for port, topic in self._in.items():
            s = inputs[port]
            view[topic] = (None if s is None else
                           Stamped(np.asarray(s.value.values, dtype=float), s.t, s.source, s.seq))
        out = self.component.step(t, view)
        return {self._out[topic]: Vector(values=np.asarray(v, dtype=float))
                for topic, v in out.items()}


def make_nodes(
    role: str,
    controller: str,
    scenario: str = "section2",
    t0: float = 0.0,
    scale: float = 1.0,
    N: int | None = None,
    Ni: Sequence[int] | None = None,
    timing: str = "switch",
    gain: str = "report",
    index: int | None = None,
    topology: str = "chain",
    sets: str = "translated",
    literal_tightening: bool = False,
) -> list[Node]:
    """Node factory: ``role="plant"`` (setpoint source and lower layer) or ``"upper"``.

    ``index`` selects one of several upper layers (DHiMPC_1..3 are 0..2), so that
    each can run, and be killed, as a process of its own.

    Every process builds its own part of the same :class:`Setup` (the upper
    process computes the invariant sets and ``dr(N)``), so all agree without
    sending any design data over the bus.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"field 'scenario': expected one of {sorted(SCENARIOS)}, "
                         f"got {scenario!r}")
    # The plant role does not look at the controller beyond a few names, so an unknown one
    # started a plant that no upper layer would ever drive.
    if controller not in CONTROLLERS:
        raise ValueError(f"field 'controller': expected one of {', '.join(CONTROLLERS)}, "
                         f"got {controller!r}")
    setup = make_setup(SCENARIOS[scenario], gain=gain, timing=timing, N=N,
                       N_sub=None if Ni is None else tuple(Ni), topology=topology,
                       sets=sets, literal_tightening=literal_tightening)  # type: ignore[arg-type]
    tb = Timebase(float(t0), float(scale))
    if role == "plant":
        comps: list[Any] = plant_components(controller, setup, tb)
    elif role == "upper":
        comps = upper_components(controller, setup, tb)
        if index is not None:
            if not 0 <= int(index) < len(comps):
                raise ValueError(f"field 'index': {controller} has {len(comps)} upper layer(s)")
            comps = [comps[int(index)]]
    else:
        raise ValueError(f"field 'role': expected 'plant' or 'upper', got {role!r}")
    return [ComponentNode(c, timing_from_s=tb.t0) for c in comps]


def series(samples: Sequence[Any], topic: str, deployment: str) -> tuple[np.ndarray, np.ndarray]:
    """Stamps and values of ``topic`` among recorded ``(key, payload)`` samples."""
    key = f"paracoord/{deployment}/topic/{topic}"
    items = [decode_sample(s.payload, Vector) for s in samples if s.key == key]
    if not items:
        return np.zeros(0), np.zeros((0, 0))
    return np.array([s.t for s in items]), np.vstack([np.asarray(s.value.values) for s in items])


def simulate(
    controller: str,
    setup: Setup,
    *,
    stop: Mapping[str, float] | None = None,
    t_end: float | None = None,
    reverse: bool = False,
    replay: Mapping[str, TimingReplay] | None = None,
) -> SimulationResult:
    """Run one controller on the setup's scenario under the runtime's lock-step runner.

    The setpoint source, the lower layer and the upper layer(s) become
    :class:`ComponentNode` s on one in-process network; the runner releases them
    at ``phase + k period`` in simulated time (nodes released together in list
    order: source, lower, uppers). The trajectory is read back from the samples
    the lower layer published, decoded as any subscriber would.

    Parameters
    ----------
    controller : str
        Controller name.
    setup : Setup
        Design (built on demand and shared with the caller).
    stop : mapping, optional
        Node name -> simulated time from which it makes no release (a dead node).
    t_end : float, optional
        Last time (default the scenario's).
    reverse : bool
        Give the runner the nodes in reverse order (the trajectory must not change:
        the phases, not the order, separate writers from readers).
    replay : mapping, optional
        Node name -> timing faults of a wall-time run to reproduce (:mod:`runtime.replay`).

    Returns
    -------
    SimulationResult

    Raises
    ------
    RuntimeError
        If a node's step failed (the host would only log it and go on).
    """
    comps, uppers = components_for(controller, setup)
    source = comps[0]
    assert isinstance(source, SetpointSource)
    nodes = [ComponentNode(c) for c in comps]
    if reverse:
        nodes.reverse()
    deployment = "hier-lockstep"
    end = setup.scenario.t_end if t_end is None else float(t_end)
    # Staleness is only watched for the events it records; once per lower step is enough
    # (the default, a quarter of the shortest period, quadruples the watch events).
    with LockstepRunner(nodes, deployment, watch_period_s=setup.loop.plant.dt,
                        replay=replay) as runner:
        for name, t in (stop or {}).items():
            runner.stop_node_at(name, t)
        result = runner.run(end)
        failed = [e for e in result.events if e.kind == "failed"]
        if failed:
            raise RuntimeError(f"node {failed[0].node} failed at t={failed[0].t:g}: "
                               f"{failed[0].detail}")
        t, x = series(result.samples, TOPIC_STATE, deployment)
        _, r = series(result.samples, TOPIC_APPLIED, deployment)
    y = x @ setup.loop.C.T
    p = np.vstack([source.value(tk) for tk in t])
    return SimulationResult(
        controller=controller,
        t=t,
        x=x,
        y=y,
        r=r,
        p=p,
        constraint_values=setup.constraints.values(y),
        constraint_names=setup.constraints.names,
        solve_times={u.name: list(u.solve_times) for u in uppers},
    )
