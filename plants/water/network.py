"""Typed model of a drinking-water network and its validation.

A network is a directed graph whose nodes are

- **tanks** (storage, volume ``v`` in m3 with hard limits ``[v_min, v_max]``
  and a soft safety level ``v_safe``),
- **complex nodes** (junctions without storage: inflow = outflow + demand),
- **sources** (water supply with a capacity in m3/h and a water price),

and whose edges are **actuators** (pumps, valves and pipes) carrying a flow ``q``
in m3/h between ``q_min`` and ``q_max``. A pipe is a passive arc of the mass
balance (imported EPANET networks): no energy cost, usually two-way
(``q_min = -q_max``). **Demand points** draw water from a tank
or a complex node; demand ``d(t) = mean * pattern[t mod len(pattern)]`` in
m3/h. Pumps pay an electricity price ``energy * tariff[t mod len(tariff)]`` per
m3 pumped; every m3 leaving a source costs the source's water price.

Units, everywhere in :mod:`plants.water`: volumes m3, flows and demands m3/h,
time in hours (hour 0 is index 0 of every tariff and demand pattern), prices in
currency units per m3.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

ActuatorKind = Literal["pump", "valve", "pipe"]
NodeKind = Literal["tank", "complex", "source"]
ACTUATOR_KINDS: tuple[str, ...] = ("pump", "valve", "pipe")
#: Absolute tolerance (m3/h) of the complex-node balance feasibility check.
BALANCE_TOL = 1e-9


class NetworkError(ValueError):
    """An invalid water network; the message names the offending element."""


@dataclass(frozen=True)
class Tank:
    """A storage tank.

    Attributes
    ----------
    id : str
        Unique id.
    v_min, v_max : float
        Hard volume limits (m3).
    v_safe : float
        Safety volume (m3), in ``[v_min, v_max]``; staying below it is penalized.
    v0 : float
        Initial volume (m3), in ``[v_min, v_max]``.
    demands : tuple of str
        Ids of the demand points drawing from this tank (must agree with
        :attr:`Demand.node`).
    """

    id: str
    v_min: float
    v_max: float
    v_safe: float
    v0: float
    demands: tuple[str, ...] = ()


@dataclass(frozen=True)
class Actuator:
    """A pump, a valve or a pipe: a flow from one node to another.

    Attributes
    ----------
    id : str
        Unique id.
    from_node, to_node : str
        Ids of the nodes the flow leaves and enters (a positive flow goes
        ``from_node -> to_node``; ``to_node`` cannot be a source).
    q_min, q_max : float
        Flow limits (m3/h); ``q_min < 0`` means the actuator can reverse.
    kind : {"pump", "valve", "pipe"}
        Pumps pay electricity and must name a tariff; valves and pipes pay none
        (a pipe is a passive arc, e.g. of an imported EPANET network).
    tariff : str or None
        Id of the electricity tariff in :attr:`Network.tariffs` (pumps only
        pay it; a valve may name one for bookkeeping but is not charged).
    energy : float
        Multiplier on the tariff (e.g. kWh per m3 if the tariff is per kWh);
        ``1.0`` when the tariff is already a price per m3 pumped.
    """

    id: str
    from_node: str
    to_node: str
    q_min: float
    q_max: float
    kind: ActuatorKind
    tariff: str | None = None
    energy: float = 1.0


@dataclass(frozen=True)
class Source:
    """A water source (well, river intake, treatment plant).

    Attributes
    ----------
    id : str
        Unique id.
    capacity : float
        Largest total outflow (m3/h).
    price : float
        Water price per m3 taken from this source.
    """

    id: str
    capacity: float
    price: float


@dataclass(frozen=True)
class ComplexNode:
    """A junction without storage: sum of inflows = sum of outflows + demands.

    Attributes
    ----------
    id : str
        Unique id.
    demands : tuple of str
        Ids of the demand points at this node.
    """

    id: str
    demands: tuple[str, ...] = ()


@dataclass(frozen=True)
class Demand:
    """A point of consumption.

    Attributes
    ----------
    id : str
        Unique id.
    node : str
        Id of the tank or complex node it draws from.
    mean : float
        Mean demand (m3/h); the demand at hour ``t`` is
        ``mean * patterns[pattern][t mod len]``.
    pattern : str
        Id of the demand pattern in :attr:`Network.patterns`.
    """

    id: str
    node: str
    mean: float
    pattern: str


@dataclass(frozen=True)
class Network:
    """A drinking-water network.

    Attributes
    ----------
    name : str
        Network name.
    tanks, actuators, sources, complex_nodes, demands : tuple
        The elements; their order defines the order of states, inputs and
        demands everywhere (MPC matrices, forecasts, results).
    tariffs : dict of str to tuple of float
        Electricity tariffs: price per m3 pumped (times :attr:`Actuator.energy`)
        for hours ``0, 1, ...``, repeated periodically.
    patterns : dict of str to tuple of float
        Demand patterns: hourly multiplicative factors on :attr:`Demand.mean`
        for hours ``0, 1, ...``, repeated periodically (mean 1 by convention).
    description : str
        Free text (origin, calibration).
    """

    name: str
    tanks: tuple[Tank, ...]
    actuators: tuple[Actuator, ...]
    sources: tuple[Source, ...]
    complex_nodes: tuple[ComplexNode, ...]
    demands: tuple[Demand, ...]
    tariffs: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    patterns: Mapping[str, tuple[float, ...]] = field(default_factory=dict)
    description: str = ""

    # ----------------------------------------------------------------- sizes
    @property
    def n_tanks(self) -> int:
        """Number of tanks."""
        return len(self.tanks)

    @property
    def n_actuators(self) -> int:
        """Number of actuators (pumps, valves and pipes)."""
        return len(self.actuators)

    @property
    def n_sources(self) -> int:
        """Number of sources."""
        return len(self.sources)

    @property
    def n_complex(self) -> int:
        """Number of complex nodes."""
        return len(self.complex_nodes)

    @property
    def n_demands(self) -> int:
        """Number of demand points."""
        return len(self.demands)

    def counts(self) -> dict[str, int]:
        """Element counts, keyed like the report's tables."""
        return {
            "tanks": self.n_tanks,
            "actuators": self.n_actuators,
            "sources": self.n_sources,
            "complex_nodes": self.n_complex,
            "demands": self.n_demands,
        }

    # --------------------------------------------------------------- lookups
    def node_kind(self, node_id: str) -> NodeKind:
        """Kind of node ``node_id``.

        Raises
        ------
        NetworkError
            If no tank, complex node or source has this id.
        """
        kinds = _node_kinds(self)
        if node_id not in kinds:
            raise NetworkError(f"unknown node {node_id!r}")
        return kinds[node_id]

    def tank_index(self) -> dict[str, int]:
        """Map tank id to its position in :attr:`tanks`."""
        return {t.id: i for i, t in enumerate(self.tanks)}

    def actuator_index(self) -> dict[str, int]:
        """Map actuator id to its position in :attr:`actuators`."""
        return {a.id: i for i, a in enumerate(self.actuators)}

    def demand_index(self) -> dict[str, int]:
        """Map demand id to its position in :attr:`demands`."""
        return {d.id: i for i, d in enumerate(self.demands)}

    def node_ids(self) -> list[str]:
        """All node ids: tanks, then complex nodes, then sources."""
        return (
            [t.id for t in self.tanks]
            + [c.id for c in self.complex_nodes]
            + [s.id for s in self.sources]
        )

    # ------------------------------------------------------------- vectors
    def volume_limits(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(v_min, v_max, v_safe)`` arrays over tanks (m3)."""
        return (
            np.array([t.v_min for t in self.tanks], dtype=float),
            np.array([t.v_max for t in self.tanks], dtype=float),
            np.array([t.v_safe for t in self.tanks], dtype=float),
        )

    def initial_volumes(self) -> np.ndarray:
        """Initial volumes ``v0`` over tanks (m3)."""
        return np.array([t.v0 for t in self.tanks], dtype=float)

    def flow_limits(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q_min, q_max)`` arrays over actuators (m3/h)."""
        return (
            np.array([a.q_min for a in self.actuators], dtype=float),
            np.array([a.q_max for a in self.actuators], dtype=float),
        )

    def incidence(self) -> Incidence:
        """Balance matrices of the network (see :class:`Incidence`)."""
        return _incidence(self)


@dataclass(frozen=True)
class Incidence:
    """Dense balance matrices of a network (rows follow the element order).

    Attributes
    ----------
    B : (n_tanks, n_actuators) ndarray
        ``+1`` where the actuator enters the tank, ``-1`` where it leaves it.
    Bd : (n_tanks, n_demands) ndarray
        ``-1`` where the demand draws from the tank.
    E : (n_complex, n_actuators) ndarray
        Same convention for complex nodes; balance ``E q + Ed d = 0``.
    Ed : (n_complex, n_demands) ndarray
        ``-1`` where the demand draws from the complex node.
    S : (n_sources, n_actuators) ndarray
        ``+1`` where the actuator leaves the source (source outflow ``S q``).
    """

    B: np.ndarray
    Bd: np.ndarray
    E: np.ndarray
    Ed: np.ndarray
    S: np.ndarray


def _node_kinds(net: Network) -> dict[str, NodeKind]:
    kinds: dict[str, NodeKind] = {}
    for t in net.tanks:
        kinds[t.id] = "tank"
    for c in net.complex_nodes:
        kinds[c.id] = "complex"
    for s in net.sources:
        kinds[s.id] = "source"
    return kinds


def _incidence(net: Network) -> Incidence:
    tix = net.tank_index()
    cix = {c.id: i for i, c in enumerate(net.complex_nodes)}
    six = {s.id: i for i, s in enumerate(net.sources)}
    na, nd = net.n_actuators, net.n_demands
    B = np.zeros((net.n_tanks, na))
    E = np.zeros((net.n_complex, na))
    S = np.zeros((net.n_sources, na))
    Bd = np.zeros((net.n_tanks, nd))
    Ed = np.zeros((net.n_complex, nd))
    for j, a in enumerate(net.actuators):
        for node, sign in ((a.from_node, -1.0), (a.to_node, 1.0)):
            if node in tix:
                B[tix[node], j] += sign
            elif node in cix:
                E[cix[node], j] += sign
            elif node in six:
                S[six[node], j] -= sign
    for k, d in enumerate(net.demands):
        if d.node in tix:
            Bd[tix[d.node], k] = -1.0
        elif d.node in cix:
            Ed[cix[d.node], k] = -1.0
    return Incidence(B=B, Bd=Bd, E=E, Ed=Ed, S=S)


# --------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------


def validate_network(net: Network) -> None:
    """Check that ``net`` is a consistent, feasible water network.

    Checks, in order: at least one node (tank, complex node or source); non-empty
    unique ids over all elements; actuators
    reference known nodes, do not enter a source, do not loop, have a known
    kind and (pumps) a known tariff; demands reference a known tank or complex
    node and a known pattern and are listed by that node; tariffs and patterns
    are non-empty and finite (patterns non-negative); limits: ``q_min <= q_max``,
    ``v_min < v_max``, ``v_safe`` and ``v0`` in ``[v_min, v_max]``, source
    capacity and demand means non-negative, actuators leaving a source have
    ``q_min >= 0`` and their minimum flows fit the capacity; every source has
    an outgoing actuator; every tank and demand is reachable from a source
    (along actuators in a direction their limits allow); every complex node can
    balance its demand range with its flow limits.

    Parameters
    ----------
    net : Network
        Network to check.

    Raises
    ------
    NetworkError
        On the first problem found; the message names the element.
    """
    if not net.node_ids():
        # An MPC of no nodes has no variables: its partition failed with "n_groups must be
        # an integer in [1, 0]".
        raise NetworkError("the network has no tanks, sources or complex nodes")
    _check_ids(net)
    _check_profiles(net)
    _check_references(net)
    _check_limits(net)
    _check_reachability(net)
    _check_complex_balance(net)


def _check_ids(net: Network) -> None:
    seen: dict[str, str] = {}
    groups = (
        ("tank", net.tanks),
        ("complex node", net.complex_nodes),
        ("source", net.sources),
        ("actuator", net.actuators),
        ("demand", net.demands),
    )
    for kind, elements in groups:
        for el in elements:
            if not isinstance(el.id, str) or not el.id:
                raise NetworkError(f"{kind} with empty or non-string id {el.id!r}")
            if el.id in seen:
                raise NetworkError(f"duplicate id {el.id!r} (used by a {seen[el.id]} and a {kind})")
            seen[el.id] = kind


def _check_profiles(net: Network) -> None:
    for label, table in (("tariff", net.tariffs), ("demand pattern", net.patterns)):
        for key, values in table.items():
            arr = np.asarray(values, dtype=float)
            if arr.ndim != 1 or arr.size == 0:
                raise NetworkError(f"{label} {key!r} must be a non-empty list of numbers")
            if not np.all(np.isfinite(arr)):
                raise NetworkError(f"{label} {key!r} contains NaN or Inf")
            if label == "demand pattern" and np.any(arr < 0):
                raise NetworkError(f"{label} {key!r} has negative factors")


def _check_references(net: Network) -> None:
    kinds = _node_kinds(net)
    for a in net.actuators:
        for end, node in (("from_node", a.from_node), ("to_node", a.to_node)):
            if node not in kinds:
                raise NetworkError(f"actuator {a.id!r}: unknown node {node!r} in {end}")
        if kinds[a.to_node] == "source":
            raise NetworkError(f"actuator {a.id!r}: to_node {a.to_node!r} is a source")
        if a.from_node == a.to_node:
            raise NetworkError(f"actuator {a.id!r}: from_node and to_node are both {a.to_node!r}")
        if a.kind not in ACTUATOR_KINDS:
            raise NetworkError(
                f"actuator {a.id!r}: kind {a.kind!r} is not 'pump', 'valve' or 'pipe'"
            )
        if a.kind == "pump" and a.tariff is None:
            raise NetworkError(f"actuator {a.id!r}: a pump needs an electricity tariff")
        if a.tariff is not None and a.tariff not in net.tariffs:
            raise NetworkError(f"actuator {a.id!r}: unknown tariff {a.tariff!r}")
    listed: dict[str, str] = {}
    for holder in (*net.tanks, *net.complex_nodes):
        for dem in holder.demands:
            listed[dem] = holder.id
    demand_ids = {d.id for d in net.demands}
    for dem, holder_id in listed.items():
        if dem not in demand_ids:
            raise NetworkError(f"node {holder_id!r} lists unknown demand {dem!r}")
    for d in net.demands:
        if d.node not in kinds:
            raise NetworkError(f"demand {d.id!r}: unknown node {d.node!r}")
        if kinds[d.node] == "source":
            raise NetworkError(f"demand {d.id!r}: node {d.node!r} is a source")
        if d.pattern not in net.patterns:
            raise NetworkError(f"demand {d.id!r}: unknown demand pattern {d.pattern!r}")
        if listed.get(d.id) != d.node:
            where = listed.get(d.id)
            got = "no node" if where is None else f"node {where!r}"
            raise NetworkError(
                f"demand {d.id!r} is at node {d.node!r} but {got} lists it in its demands"
            )


def _finite(*values: float) -> bool:
    return bool(np.all(np.isfinite(np.asarray(values, dtype=float))))


def _check_limits(net: Network) -> None:
    for t in net.tanks:
        if not _finite(t.v_min, t.v_max, t.v_safe, t.v0):
            raise NetworkError(f"tank {t.id!r}: volumes must be finite")
        if t.v_min > t.v_max:
            raise NetworkError(f"tank {t.id!r}: v_min = {t.v_min:g} > v_max = {t.v_max:g}")
        if t.v_min == t.v_max:
            # Its storage cost divides by v_max - v_min: a Hessian entry of 1e9 or more,
            # beside entries near 1, which the parametric solve did not finish in 500 rounds.
            raise NetworkError(f"tank {t.id!r}: v_min = v_max = {t.v_min:g}: a tank that "
                               "cannot change its volume stores nothing (make it a complex "
                               "node)")
        if not t.v_min <= t.v_safe <= t.v_max:
            raise NetworkError(
                f"tank {t.id!r}: safety volume {t.v_safe:g} outside [v_min, v_max] = "
                f"[{t.v_min:g}, {t.v_max:g}]"
            )
        if not t.v_min <= t.v0 <= t.v_max:
            raise NetworkError(
                f"tank {t.id!r}: initial volume {t.v0:g} outside [v_min, v_max] = "
                f"[{t.v_min:g}, {t.v_max:g}]"
            )
    kinds = _node_kinds(net)
    for a in net.actuators:
        if not _finite(a.q_min, a.q_max, a.energy):
            raise NetworkError(f"actuator {a.id!r}: q_min, q_max and energy must be finite")
        if a.q_min > a.q_max:
            raise NetworkError(f"actuator {a.id!r}: q_min = {a.q_min:g} > q_max = {a.q_max:g}")
        if a.energy < 0:
            raise NetworkError(f"actuator {a.id!r}: negative energy factor {a.energy:g}")
        if kinds[a.from_node] == "source" and a.q_min < 0:
            raise NetworkError(
                f"actuator {a.id!r}: leaves source {a.from_node!r} but q_min = {a.q_min:g} < 0"
            )
    for s in net.sources:
        if not _finite(s.capacity, s.price):
            raise NetworkError(f"source {s.id!r}: capacity and price must be finite")
        if s.capacity < 0:
            raise NetworkError(f"source {s.id!r}: negative capacity {s.capacity:g}")
        outs = [a for a in net.actuators if a.from_node == s.id]
        if not outs:
            raise NetworkError(f"source {s.id!r} has no outgoing actuator")
        q_min_total = sum(a.q_min for a in outs)
        if q_min_total > s.capacity + BALANCE_TOL:
            raise NetworkError(
                f"source {s.id!r}: minimum outflow {q_min_total:g} m3/h exceeds capacity "
                f"{s.capacity:g} m3/h"
            )
    for d in net.demands:
        if not _finite(d.mean) or d.mean < 0:
            raise NetworkError(f"demand {d.id!r}: mean must be finite and >= 0, got {d.mean!r}")


def _check_reachability(net: Network) -> None:
    succ: dict[str, list[str]] = {n: [] for n in net.node_ids()}
    for a in net.actuators:
        if a.q_max > 0:
            succ[a.from_node].append(a.to_node)
        if a.q_min < 0:
            succ[a.to_node].append(a.from_node)
    capacity = {s.id: s.capacity for s in net.sources}
    queue = deque(s.id for s in net.sources if capacity[s.id] > 0)
    reached = set(queue)
    while queue:
        node = queue.popleft()
        for nxt in succ[node]:
            if nxt not in reached:
                reached.add(nxt)
                queue.append(nxt)
    for d in net.demands:
        if d.node not in reached:
            raise NetworkError(
                f"disconnected demand {d.id!r}: node {d.node!r} is not reachable from any source"
            )
    for t in net.tanks:
        if t.id not in reached:
            raise NetworkError(f"tank {t.id!r} is not reachable from any source")


def _check_complex_balance(net: Network) -> None:
    dem = {d.id: d for d in net.demands}
    # one pass over the actuators (imported networks have thousands of nodes and arcs)
    lo: dict[str, float] = {c.id: 0.0 for c in net.complex_nodes}
    hi: dict[str, float] = dict(lo)
    for a in net.actuators:
        if a.to_node in lo:
            lo[a.to_node] += a.q_min
            hi[a.to_node] += a.q_max
        if a.from_node in lo:
            lo[a.from_node] -= a.q_max
            hi[a.from_node] -= a.q_min
    for c in net.complex_nodes:
        in_min, in_max = lo[c.id], hi[c.id]
        d_lo = d_hi = 0.0
        for did in c.demands:
            d = dem[did]
            pattern = np.asarray(net.patterns[d.pattern], dtype=float)
            d_lo += d.mean * float(pattern.min())
            d_hi += d.mean * float(pattern.max())
        if in_max < d_hi - BALANCE_TOL or in_min > d_lo + BALANCE_TOL:
            raise NetworkError(
                f"complex node {c.id!r}: mass balance infeasible: the net inflow allowed by the "
                f"flow limits lies in [{in_min:g}, {in_max:g}] m3/h but its demand ranges over "
                f"[{d_lo:g}, {d_hi:g}] m3/h"
            )
