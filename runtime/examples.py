"""Three small nodes that exercise the runtime (``paracoord nodes demo``).

* ``signal`` (simulator, every 0.25 s): a seeded noisy sine on ``demo/signal``;
* ``smoother`` (controller, every 1 s): exponential smoothing of the newest
  signal sample on ``demo/smooth``;
* ``monitor`` (node, every 1.5 s): the newest of both and their ages on
  ``demo/summary``.

They read no clock and draw their noise from their own seeded generator, so a
lock-step run is deterministic, and the same nodes run as processes over Zenoh.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from protocol.qos import SETPOINT, STATE, TELEMETRY
from protocol.samples import Payload, Vector
from runtime.node import Inputs, Node, Topic

__all__ = ["DEMO_PERIODS", "Monitor", "SignalSource", "Smoother", "demo_nodes", "make_node"]

SIGNAL = Topic("demo/signal", Vector, STATE)
SMOOTH = Topic("demo/smooth", Vector, SETPOINT)
SUMMARY = Topic("demo/summary", Vector, TELEMETRY)

#: Periods of the three demo nodes (s).
DEMO_PERIODS = {"signal": 0.25, "smoother": 1.0, "monitor": 1.5}


def _number(node: str, field: str, value: object, low: float, high: float) -> float:
    """``value`` as a finite number in ``[low, high]`` (a node parameter from JSON)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) \
            or not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"node {node!r}: {field} must be a number in [{low:g}, {high:g}], "
                         f"got {value!r}")
    return float(value)


class SignalSource(Node):
    """A noisy sine ``sin(2 pi t / 10) + N(0, noise^2)`` sampled every ``period_s``."""

    kind = "simulator"

    def __init__(self, name: str = "signal", period_s: float = 0.25, seed: int = 0,
                 noise: float = 0.05) -> None:
        super().__init__(name, period_s, outputs={"signal": SIGNAL})
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"node {name!r}: seed must be an integer >= 0, got {seed!r}")
        self.seed = seed
        self.noise = _number(name, "noise", noise, 0.0, math.inf)
        self._rng = np.random.default_rng(seed)

    def start(self, t: float) -> None:
        self._rng = np.random.default_rng(self.seed)

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        value = np.sin(2 * np.pi * t / 10.0) + self.noise * self._rng.standard_normal()
        return {"signal": Vector(values=np.array([value]))}


class Smoother(Node):
    """Exponential smoothing ``y := y + a (u - y)`` of the newest signal sample."""

    kind = "controller"

    def __init__(self, name: str = "smoother", period_s: float = 1.0, gain: float = 0.5,
                 phase_s: float = 0.0) -> None:
        super().__init__(name, period_s, phase_s, inputs={"signal": SIGNAL},
                         outputs={"smooth": SMOOTH})
        self.gain = _number(name, "gain", gain, 0.0, 1.0)
        self._y = 0.0

    def start(self, t: float) -> None:
        self._y = 0.0

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        raw = inputs.value("signal")
        if raw is None or inputs.is_stale("signal"):
            return {}  # hold: publish nothing new when the input is missing or stale
        self._y += self.gain * (float(raw.values[0]) - self._y)
        return {"smooth": Vector(values=np.array([self._y]))}


class Monitor(Node):
    """The newest signal and smoothed values with their ages at each release."""

    kind = "node"

    def __init__(self, name: str = "monitor", period_s: float = 1.5, phase_s: float = 0.0
                 ) -> None:
        super().__init__(name, period_s, phase_s, inputs={"signal": SIGNAL, "smooth": SMOOTH},
                         outputs={"summary": SUMMARY})

    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        row = []
        for port in ("signal", "smooth"):
            sample = inputs[port]
            row += ([np.nan, np.nan] if sample is None
                    else [float(sample.value.values[0]), sample.age(t)])
        return {"summary": Vector(values=np.array(row))}


def demo_nodes(seed: int = 0, phase_s: float = 0.0) -> list[Node]:
    """The three demo nodes (``phase_s`` offsets the readers from the signal's instants)."""
    return [SignalSource(seed=seed), Smoother(phase_s=phase_s), Monitor(phase_s=phase_s)]


def make_node(role: str, **params: Any) -> Node:
    """One demo node by role (``signal``, ``smoother`` or ``monitor``): a node factory."""
    classes: dict[str, type[Node]] = {"signal": SignalSource, "smoother": Smoother,
                                      "monitor": Monitor}
    if role not in classes:
        raise ValueError(f"unknown demo role {role!r}; choose one of {sorted(classes)}")
    return classes[role](**params)
