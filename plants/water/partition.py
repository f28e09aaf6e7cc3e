"""Partition of a water network into local MPC agents.

A :class:`Partition` assigns every node (tank, complex node, source) to one
group; each group becomes one subproblem of the distributed MPC. An actuator
whose two end nodes lie in different groups is an *interaction flow*: both
groups own a copy of it and coupling rows force the copies to be equal (see
:mod:`plants.water.mpc`).

Sources and complex nodes that a user does not place explicitly go to the
group of the nearest tank (fewest actuators away; ties go to the group with
the most tanks adjacent to the node, then to the lower group index), so that
a source or junction sits with the tank it feeds.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from plants.water.network import Network

#: Largest connected part whose Fiedler vector is computed with dense ``eigh``.
DENSE_LIMIT = 3000


class PartitionError(ValueError):
    """An invalid partition; the message names the offending node or group."""


@dataclass(frozen=True)
class Partition:
    """Groups of node ids, one group per local MPC agent.

    Attributes
    ----------
    groups : tuple of tuple of str
        Node ids of each group (tanks, complex nodes and sources); every node
        of the network is in exactly one group.
    names : tuple of str
        Group names (subproblem names).
    """

    groups: tuple[tuple[str, ...], ...]
    names: tuple[str, ...]

    @property
    def n_groups(self) -> int:
        """Number of groups."""
        return len(self.groups)

    def group_of(self) -> dict[str, int]:
        """Map node id to the index of its group."""
        return {node: g for g, members in enumerate(self.groups) for node in members}


def interaction_actuators(net: Network, partition: Partition) -> list[int]:
    """Indices of the actuators whose end nodes lie in two different groups."""
    where = partition.group_of()
    return [j for j, a in enumerate(net.actuators) if where[a.from_node] != where[a.to_node]]


def single_group(net: Network, name: str = "g0") -> Partition:
    """The trivial partition: the whole network in one group (centralized MPC)."""
    return Partition(groups=(tuple(net.node_ids()),), names=(name,))


def _adjacency(net: Network) -> tuple[list[str], dict[str, list[str]]]:
    nodes = net.node_ids()
    order = {n: i for i, n in enumerate(nodes)}
    adj: dict[str, set[str]] = {n: set() for n in nodes}
    for a in net.actuators:
        adj[a.from_node].add(a.to_node)
        adj[a.to_node].add(a.from_node)
    return nodes, {n: sorted(adj[n], key=order.__getitem__) for n in nodes}


def _bfs(adj: dict[str, list[str]], start: str) -> dict[str, int]:
    dist = {start: 0}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for nxt in adj[node]:
            if nxt not in dist:
                dist[nxt] = dist[node] + 1
                queue.append(nxt)
    return dist


def _multi_bfs(adj: dict[str, list[str]], starts: list[str]) -> dict[str, int]:
    dist = dict.fromkeys(starts, 0)
    queue = deque(starts)
    while queue:
        node = queue.popleft()
        for nxt in adj[node]:
            if nxt not in dist:
                dist[nxt] = dist[node] + 1
                queue.append(nxt)
    return dist


def _attach_free_nodes(
    net: Network, adj: dict[str, list[str]], assign: dict[str, int]
) -> dict[str, int]:
    """Assign every node missing from ``assign`` to the group of its nearest tank."""
    tank_ids = {t.id for t in net.tanks}
    n_groups = max(assign.values()) + 1 if assign else 1
    seeds: list[list[str]] = [[] for _ in range(n_groups)]
    for node, g in assign.items():
        if node in tank_ids:
            seeds[g].append(node)
    dist = [_multi_bfs(adj, seeds[g]) for g in range(n_groups)]
    out = dict(assign)
    for node in net.node_ids():
        if node in out:
            continue
        best: tuple[float, int, int] | None = None
        for g in range(n_groups):
            if node not in dist[g]:
                continue
            neighbours = sum(1 for n in adj[node] if n in tank_ids and assign.get(n) == g)
            key = (dist[g][node], -neighbours, g)
            if best is None or key < best:
                best = key
        # a node that reaches no tank even undirected joins the first group
        out[node] = 0 if best is None else best[2]
    return out


def _make(net: Network, assign: dict[str, int], names: Sequence[str] | None, n: int) -> Partition:
    groups: list[list[str]] = [[] for _ in range(n)]
    for node in net.node_ids():
        groups[assign[node]].append(node)
    labels = tuple(names) if names is not None else tuple(f"g{i}" for i in range(n))
    if len(labels) != n:
        raise PartitionError(f"{len(labels)} names given for {n} groups")
    if len(set(labels)) != n:
        raise PartitionError("group names must be unique")
    return Partition(groups=tuple(tuple(g) for g in groups), names=labels)


def manual_partition(
    net: Network, groups: Sequence[Sequence[str]], names: Sequence[str] | None = None
) -> Partition:
    """A partition from user-given groups of node ids.

    Parameters
    ----------
    net : Network
        The network.
    groups : sequence of sequence of str
        One list of ids per group. Every tank must appear in exactly one group;
        complex nodes and sources may be listed, otherwise they join the group
        of their nearest tank.
    names : sequence of str, optional
        Group names; default ``g0, g1, ...``.

    Returns
    -------
    Partition

    Raises
    ------
    PartitionError
        Unknown or repeated id, empty group, or a tank in no group.
    """
    known = set(net.node_ids())
    assign: dict[str, int] = {}
    for g, members in enumerate(groups):
        if len(members) == 0:
            raise PartitionError(f"group {g} is empty")
        for node in members:
            if node not in known:
                raise PartitionError(f"group {g}: unknown node {node!r}")
            if node in assign:
                raise PartitionError(f"node {node!r} is in groups {assign[node]} and {g}")
            assign[node] = g
    for t in net.tanks:
        if t.id not in assign:
            raise PartitionError(f"tank {t.id!r} is in no group")
    _, adj = _adjacency(net)
    return _make(net, _attach_free_nodes(net, adj, assign), names, len(groups))


def _components(nodes: list[str], adj: dict[str, list[str]]) -> list[list[str]]:
    seen: set[str] = set()
    out = []
    for node in nodes:
        if node not in seen:
            reach = _bfs(adj, node)
            comp = [v for v in nodes if v in reach]
            seen.update(comp)
            out.append(comp)
    return out


def _fiedler_order(nodes: list[str], adj: dict[str, list[str]]) -> list[str]:
    """Nodes of one connected part sorted by the Fiedler vector of its Laplacian."""
    n = len(nodes)
    if n <= 2:
        return list(nodes)
    pos = {v: i for i, v in enumerate(nodes)}
    rows, cols = [], []
    for v in nodes:
        for w in adj[v]:
            if w in pos:
                rows.append(pos[v])
                cols.append(pos[w])
    W = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, n))
    L = sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W
    if n <= DENSE_LIMIT:
        _, vecs = np.linalg.eigh(L.toarray())
        vec = vecs[:, 1]
    else:
        v0 = np.linspace(1.0, 2.0, n)
        _, vecs = spla.eigsh(L.tocsc(), k=2, sigma=-1e-6, which="LM", v0=v0)
        vec = vecs[:, 1]
    big = int(np.argmax(np.abs(vec)))
    if vec[big] < 0:
        vec = -vec
    key = np.round(vec / max(np.max(np.abs(vec)), 1e-300), 9)
    return [nodes[i] for i in sorted(range(n), key=lambda i: (key[i], i))]


def _bisect(
    nodes: list[str],
    k: int,
    first_group: int,
    adj: dict[str, list[str]],
    tank_set: set[str],
    assign: dict[str, int],
) -> None:
    """Split ``nodes`` into ``k`` groups of (nearly) equal tank counts, recursively."""
    if k == 1:
        assign.update(dict.fromkeys(nodes, first_group))
        return
    members = set(nodes)
    sub_adj = {v: [w for w in adj[v] if w in members] for v in nodes}
    # a 1-D order: connected parts (largest first), each sorted by its Fiedler vector
    parts = sorted(_components(nodes, sub_adj), key=lambda c: -len(c))
    line = [v for part in parts for v in _fiedler_order(part, sub_adj)]
    k_left = k // 2
    n_tanks = sum(v in tank_set for v in line)
    target = round(n_tanks * k_left / k)
    target = min(max(target, k_left), n_tanks - (k - k_left))
    seen = 0
    cut = len(line)
    for i, v in enumerate(line):
        if v in tank_set:
            seen += 1
            if seen == target:
                cut = i + 1
                break
    _bisect(line[:cut], k_left, first_group, adj, tank_set, assign)
    _bisect(line[cut:], k - k_left, first_group + k_left, adj, tank_set, assign)


def auto_partition(net: Network, n_groups: int, names: Sequence[str] | None = None) -> Partition:
    """Deterministic automatic partition into ``n_groups`` groups of tanks.

    Recursive spectral bisection of the undirected network graph (one edge
    per actuator), balanced by tank count:

    1. the nodes are laid on a line: connected parts of the graph largest
       first, each part sorted by the Fiedler vector (second eigenvector of
       its graph Laplacian; sign fixed so that its largest entry is positive;
       ties by node order);
    2. the line is cut where the left side holds ``round(n_tanks k_l / k)``
       tanks, with ``k_l = k // 2`` groups for the left side and ``k - k_l``
       for the right side, and both sides are split again;
    3. sources and complex nodes are then re-assigned to the group of their
       nearest tank (see the module docstring).

    Group tank counts differ by at most one per bisection level. Dense
    ``eigh`` is used for parts of up to :data:`DENSE_LIMIT` nodes, ARPACK
    (fixed start vector) above.

    Parameters
    ----------
    net : Network
        The network.
    n_groups : int
        Number of groups, ``1 <= n_groups <= n_tanks``.
    names : sequence of str, optional
        Group names; default ``g0, g1, ...``.

    Returns
    -------
    Partition
        Every group has at least one tank.
    """
    if not 1 <= n_groups <= net.n_tanks:
        raise PartitionError(f"n_groups must be in [1, {net.n_tanks}], got {n_groups}")
    nodes, adj = _adjacency(net)
    tank_set = {t.id for t in net.tanks}
    assign: dict[str, int] = {}
    _bisect(nodes, n_groups, 0, adj, tank_set, assign)
    tank_assign = {t.id: assign[t.id] for t in net.tanks}
    return _make(net, _attach_free_nodes(net, adj, tank_assign), names, n_groups)
