"""Periodic nodes: declared topics, a period and a phase, and one step function.

A node is do-mpc's one stepping verb on a clock::

    class Smoother(Node):
        kind = "controller"

        def __init__(self) -> None:
            super().__init__("smoother", period_s=1.0,
                             inputs={"raw": Topic("demo/signal", Vector, STATE)},
                             outputs={"smooth": Topic("demo/smooth", Vector, SETPOINT)})

        def step(self, t: float, inputs: Inputs) -> dict[str, Payload]:
            raw = inputs.value("raw")
            ...
            return {"smooth": Vector(values=...)}

The node never touches the bus or a clock: a :class:`~runtime.host.NodeHost`
subscribes its inputs, stamps and publishes its outputs, and measures
staleness from the samples' own times; a runner releases it at
``phase_s + k * period_s`` in simulated lock-step time
(:mod:`runtime.lockstep`) or in wall time (:mod:`runtime.wallclock`). The same
node code runs in both.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

from protocol import keys
from protocol.qos import STATE, QoS
from protocol.samples import Payload, Sample

__all__ = ["Inputs", "Node", "NodeError", "Topic"]

P = TypeVar("P", bound=Payload)


class NodeError(ValueError):
    """An invalid node declaration (the message names the node and the field)."""


@dataclass(frozen=True)
class Topic(Generic[P]):
    """A periodic topic: its name, the payload model of its samples and its traffic class.

    Attributes
    ----------
    name : str
        Chunks separated by ``/`` (e.g. ``"mass_spring/state"``); each chunk is a
        valid key name.
    payload : type
        The :class:`~protocol.samples.Payload` subclass of every sample.
    qos : QoS
        Traffic class (:mod:`protocol.qos`).
    """

    name: str
    payload: type[P]
    qos: QoS = STATE

    def __post_init__(self) -> None:
        for chunk in self.name.split("/"):
            keys.check_name(chunk, f"chunk of topic {self.name!r}")
        if not (isinstance(self.payload, type) and issubclass(self.payload, Payload)):
            raise NodeError(f"topic {self.name!r}: payload must be a Payload subclass")

    def key(self, deployment: str) -> str:
        """The topic's key in ``deployment``."""
        return keys.topic(deployment, *self.name.split("/"))


class Inputs(Mapping[str, Sample[Any] | None]):
    """What a node sees at a release: the newest sample of each input port.

    Parameters
    ----------
    t : float
        The release time.
    samples : mapping
        Port -> newest sample (``None`` if none yet).
    stale : mapping
        Port -> whether the port is stale (no sample within its bound).
    """

    def __init__(self, t: float, samples: Mapping[str, Sample[Any] | None],
                 stale: Mapping[str, bool]) -> None:
        self.t = t
        self._samples = dict(samples)
        self._stale = dict(stale)

    def __getitem__(self, port: str) -> Sample[Any] | None:
        return self._samples[port]

    def __iter__(self) -> Iterator[str]:
        return iter(self._samples)

    def __len__(self) -> int:
        return len(self._samples)

    def value(self, port: str) -> Any:
        """Payload of the newest sample on ``port`` (``None`` if none yet)."""
        sample = self._samples[port]
        return None if sample is None else sample.value

    def age(self, port: str) -> float | None:
        """Age of the newest sample on ``port`` at the release time (``None`` if none)."""
        sample = self._samples[port]
        return None if sample is None else sample.age(self.t)

    def is_stale(self, port: str) -> bool:
        """Whether ``port`` has had no sample within its staleness bound."""
        return self._stale[port]


class Node(ABC):
    """A periodic node. Subclasses set :attr:`kind`, declare their ports through
    ``inputs`` / ``outputs`` and implement :meth:`step`.

    Parameters
    ----------
    name : str
        Instance name (a key chunk), unique among the nodes of a deployment.
    period_s : float
        Release period.
    phase_s : float
        First release time offset, in ``[0, period_s)``: releases are at
        ``phase_s + k * period_s``.
    stale_after : float
        An input is stale when its newest sample is older than ``stale_after``
        times its publisher's period.
    inputs, outputs : mapping of str to Topic
        Port name -> topic read / written.
    kind : str, optional
        Overrides the class's :attr:`kind` for this instance.
    timing_from_s : float
        Release time from which the host records timing faults (releases whose
        inputs may differ from a lock-step run's); before it, while a distributed
        run waits for its start, inputs may come and go without harm.
    """

    #: Kind of node (:data:`protocol.keys.NODE_KINDS`); a subclass sets its own.
    kind: str = "node"

    def __init__(self, name: str, period_s: float, phase_s: float = 0.0,
                 stale_after: float = 1.5, *, inputs: Mapping[str, Topic[Any]] | None = None,
                 outputs: Mapping[str, Topic[Any]] | None = None, kind: str | None = None,
                 timing_from_s: float = -math.inf) -> None:
        self.name = name
        if kind is not None:
            self.kind = kind
        self.period_s = float(period_s)
        self.phase_s = float(phase_s)
        self.stale_after = float(stale_after)
        self.timing_from_s = float(timing_from_s)
        #: Input ports: port name -> topic.
        self.inputs: dict[str, Topic[Any]] = dict(inputs or {})
        #: Output ports: port name -> topic.
        self.outputs: dict[str, Topic[Any]] = dict(outputs or {})
        self.validate()

    def validate(self) -> None:
        """Check the declaration.

        Raises
        ------
        NodeError
            On an invalid name, kind, period, phase or port.
        """
        try:
            keys.check_name(self.name, "node name")
            keys.check_kind(self.kind)
        except keys.KeyExprError as exc:
            raise NodeError(str(exc)) from None
        if not (math.isfinite(self.period_s) and self.period_s > 0):
            raise NodeError(f"node {self.name!r}: period_s must be positive, got {self.period_s}")
        if not (math.isfinite(self.phase_s) and 0 <= self.phase_s < self.period_s):
            raise NodeError(f"node {self.name!r}: phase_s must be in [0, period_s), got "
                            f"{self.phase_s}")
        if not (math.isfinite(self.stale_after) and self.stale_after >= 1):
            raise NodeError(f"node {self.name!r}: stale_after must be >= 1 period")
        for what, ports in (("input", self.inputs), ("output", self.outputs)):
            for port, topic in ports.items():
                if not isinstance(topic, Topic):
                    raise NodeError(f"node {self.name!r}: {what} {port!r} is not a Topic")

    def release_time(self, k: int) -> float:
        """Time of release ``k`` (``phase_s + k * period_s``)."""
        return self.phase_s + k * self.period_s

    def release_after(self, t: float) -> int:
        """Number ``k`` of the first release strictly after ``t``."""
        return math.floor((t - self.phase_s) / self.period_s) + 1

    def start(self, t: float) -> None:  # noqa: B027 - optional hook
        """Called once before the first release at ``t`` (e.g. to reset state)."""

    @abstractmethod
    def step(self, t: float, inputs: Inputs) -> Mapping[str, Payload]:
        """Compute the outputs at release time ``t``.

        Parameters
        ----------
        t : float
            Release time (simulated or Unix time).
        inputs : Inputs
            Newest sample of every input port.

        Returns
        -------
        mapping
            Output port -> payload, for the ports that publish at this release
            (a port may be left out).
        """

    def status_fields(self) -> dict[str, Any]:
        """Role-specific values for the heartbeat (plain data)."""
        return {}
