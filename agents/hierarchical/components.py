"""Periodic components of the hierarchical scheme (the node shape) and their messages.

Every component has ``name``, ``kind``, ``period_s``, ``phase_s``, ``inputs``,
``outputs`` and ``step(t, inputs) -> {topic: array}``; ``step`` reads no clock
and no global: everything comes from ``t``, the newest sample of each input
topic (a :class:`Stamped` or ``None``) and the component's own state, so the
same code runs in lock-step simulated time and in wall time over a bus.

Timing (one-step information delay). The lower layer runs at phase 0: at
``t = k T_L`` it publishes the measured state ``x(k)`` and applies, during
``[k T_L, (k+1) T_L)``, the newest reference it has received. Upper layers run
at phase ``T_L / 2``: at ``k N T_L + T_L / 2`` they read ``x(kN)`` and publish
a reference that the lower layer applies from ``(kN + 1) T_L`` on, for ``N``
lower steps until the next one arrives. The data flow therefore does not depend
on the order of components released at the same instant, and the model-based
upper layers predict the state one step ahead (with the reference still
applied) before optimizing. If an upper layer stops, the lower layer keeps its
last reference (safe by Theorems 1 and 2).

Time base. In lock-step runs the scenario starts at ``t = 0`` and one model step
takes ``T_L`` of simulated time. Over a bus in wall time, release instants are
Unix times: a :class:`Timebase` gives the scenario's start ``t0`` (every
component's phase is taken relative to it) and a ``scale`` (wall seconds per
simulated second, e.g. 0.2 to run five times faster than real time). The
numerics never see the difference: the model advances one ``T_L`` per lower
release either way.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from itertools import pairwise
from typing import Protocol

import numpy as np

from plants.mass_spring import T_L, ClosedLoop, MassSpringSimulator

TOPIC_STATE = "mass_spring/state"
TOPIC_APPLIED = "mass_spring/applied_reference"
TOPIC_SETPOINT = "mass_spring/setpoint"
TOPIC_REFERENCE = "mass_spring/reference"


def reference_topic(name: str | None = None) -> str:
    """Topic of the reference published by an upper layer (one per subsystem if named)."""
    return TOPIC_REFERENCE if name is None else f"{TOPIC_REFERENCE}/{name}"


@dataclass(frozen=True)
class Stamped:
    """One sample on a topic.

    Attributes
    ----------
    value : ndarray
        Payload.
    t : float
        The sample's own time stamp (s).
    source : str
        Name of the component that wrote it.
    seq : int
        Per-writer, per-topic sequence number.
    """

    value: np.ndarray
    t: float
    source: str
    seq: int


class Component(Protocol):
    """The shape of a periodic component (see the module docstring)."""

    name: str
    kind: str
    period_s: float
    phase_s: float
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]

    def step(self, t: float, inputs: Mapping[str, Stamped | None]) -> dict[str, np.ndarray]:
        """Run one release at time ``t``."""
        ...


@dataclass(frozen=True)
class Timebase:
    """Start and speed of a run (see the module docstring).

    Attributes
    ----------
    t0 : float
        Release time of the scenario's ``t = 0`` (0 in lock-step, a Unix time over a bus).
    scale : float
        Wall seconds per simulated second (1: real time).
    """

    t0: float = 0.0
    scale: float = 1.0

    def __post_init__(self) -> None:
        # Each field on its own: a t0 of 1e400 (inf) was reported as a bad 'scale' of 1.0.
        if not np.isfinite(self.t0):
            raise ValueError(f"field 't0': must be a finite time, got {self.t0!r}")
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"field 'scale': must be positive and finite, got {self.scale!r}")

    def period(self, simulated_s: float) -> float:
        """A period of ``simulated_s`` simulated seconds, in release-time units."""
        return simulated_s * self.scale

    def phase(self, simulated_s: float, period_s: float) -> float:
        """Phase in ``[0, period_s)``: releases at ``t0 + simulated_s * scale + k period_s``."""
        return float((self.t0 + simulated_s * self.scale) % period_s)

    def scenario_time(self, t: float) -> float:
        """Simulated scenario time of release time ``t``."""
        return (t - self.t0) / self.scale


def newest(sample: Stamped | None, t: float) -> Stamped | None:
    """The sample if its stamp is not later than ``t`` (a reader never uses the future)."""
    if sample is None or sample.t > t + 1e-9:
        return None
    return sample


@dataclass(frozen=True)
class ReferenceSlot:
    """Where the reference of one upper layer goes in the global reference vector.

    Attributes
    ----------
    topic : str
        Topic it arrives on.
    indices : tuple of int
        Components of ``r`` it sets.
    """

    topic: str
    indices: tuple[int, ...]


class LowerLayer:
    """Plant simulator and decentralized lower-layer controller ``u = K x + E r``.

    Parameters
    ----------
    loop : ClosedLoop
        Gains ``K, E`` and the sampled plant.
    slots : sequence of ReferenceSlot
        Reference topics and the components of ``r`` each one sets.
    r0 : ndarray, optional
        Reference applied until the first one arrives (zero: ``r_{-1} = 0``).
    x0 : ndarray, optional
        Initial state (zero).
    name : str
        Instance name.
    timebase : Timebase, optional
        Start and speed (lock-step default: 0 and 1).
    """

    kind = "simulator"

    def __init__(
        self,
        loop: ClosedLoop,
        slots: Sequence[ReferenceSlot],
        r0: np.ndarray | None = None,
        x0: np.ndarray | None = None,
        name: str = "lower",
        timebase: Timebase | None = None,
    ) -> None:
        tb = timebase or Timebase()
        self.name = name
        self.period_s = tb.period(loop.plant.dt)
        self.phase_s = tb.phase(0.0, self.period_s)
        self.slots = tuple(slots)
        self.inputs = tuple(s.topic for s in self.slots)
        self.outputs = (TOPIC_STATE, TOPIC_APPLIED)
        self._loop = loop
        self._sim = MassSpringSimulator(loop.plant, x0)
        m = loop.E.shape[1]
        self._r = np.zeros(m) if r0 is None else np.asarray(r0, dtype=float).copy()

    def step(self, t: float, inputs: Mapping[str, Stamped | None]) -> dict[str, np.ndarray]:
        for slot in self.slots:
            sample = newest(inputs.get(slot.topic), t)
            if sample is not None:
                self._r[list(slot.indices)] = sample.value
        x = self._sim.state
        u = self._loop.K @ x + self._loop.E @ self._r
        self._sim.step(u)
        return {TOPIC_STATE: x, TOPIC_APPLIED: self._r.copy()}


class SetpointSource:
    """Publishes the user's desired positions ``p(t)``, piecewise constant.

    Parameters
    ----------
    schedule : sequence of (time, p)
        Change times (s, increasing, the first at 0) and values.
    period_s : float
        Publishing period in simulated seconds (``T_L``).
    name : str
        Instance name.
    timebase : Timebase, optional
        Start and speed (lock-step default: 0 and 1).
    """

    kind = "planner"

    def __init__(
        self,
        schedule: Sequence[tuple[float, Sequence[float]]],
        period_s: float = T_L,
        name: str = "setpoint",
        timebase: Timebase | None = None,
    ) -> None:
        times = [float(tk) for tk, _ in schedule]
        if not times or times[0] != 0.0 or any(b <= a for a, b in pairwise(times)):
            raise ValueError("field 'schedule': change times must start at 0 and increase")
        self.timebase = timebase or Timebase()
        self.name = name
        self._dt = float(period_s)
        self.period_s = self.timebase.period(period_s)
        self.phase_s = self.timebase.phase(0.0, self.period_s)
        self.inputs: tuple[str, ...] = ()
        self.outputs = (TOPIC_SETPOINT,)
        self._times = np.array(times)
        self._values = [np.asarray(p, dtype=float) for _, p in schedule]

    def value(self, t: float) -> np.ndarray:
        """``p(t)`` at scenario time ``t``."""
        k = int(np.searchsorted(self._times, t + 1e-9, side="right")) - 1
        return self._values[max(k, 0)].copy()

    def step(self, t: float, inputs: Mapping[str, Stamped | None]) -> dict[str, np.ndarray]:
        ts = self.timebase.scenario_time(t)
        if ts < -0.5 * self._dt:
            return {}  # before the scenario starts (processes coming up)
        # Snap to the release grid: a Unix release time carries ~1e-7 s of rounding, which
        # must not move a release that falls on a change time to the old value.
        return {TOPIC_SETPOINT: self.value(round(ts / self._dt) * self._dt)}
