"""Water networks: the real dwn3 network and seeded synthetic networks.

``dwn3_network()`` is built from the real RapidNet dwn3 model. The synthetic
generators reproduce the element counts of the report's examples exactly:

==================  =====  =====================  =======  =============  =======
network             tanks  pumps and valves       sources  complex nodes  demands
==================  =====  =====================  =======  =============  =======
``medium_network``     12  16                           3              3       15
``barcelona_net..``    67  111                         10             15       88
``scaled_network``   67 k  111 k + 2 (k - 1)         10 k           15 k     88 k
==================  =====  =====================  =======  =============  =======

Their topology and limits are generated; magnitudes are calibrated on real
data (``plants/data``, from RapidNet): the demand pattern is the dwn3 weekly
pattern (168 h, mean 1), electricity tariffs are the dwn3 (medium) or
Barcelona (Barcelona, scaled) 24 h actuator costs, water prices are the
Barcelona constant actuator costs, tank volumes and mean demands are drawn
from the Barcelona snapshot.

Construction (all randomness from ``numpy.random.default_rng(seed)``):

1. A spanning forest rooted at the sources: every tank and complex node gets
   one feeding actuator from a source or an already placed node (depth <= 5);
   every source feeds at least one node and every complex node feeds a tank.
2. The remaining actuators first join the supply trees in a chain (so the
   network is connected whenever the counts allow it: Barcelona is, while
   the medium network, with 18 nodes and 16 actuators, necessarily has two
   parts), then join random nodes of similar depth (loops and alternative
   supplies), never duplicating a pair of nodes.
3. Every tank and complex node has a demand point; extra demand points go to
   distinct tanks.
4. Capacities: a forest actuator carries up to ``U(1.6, 2.4)`` times the peak
   demand of the nodes it feeds (at least 36 m3/h = 0.01 m3/s); a source can
   deliver ``U(1.2, 1.6)`` times the peak demand of its forest; extra
   actuators get ``U(0.3, 0.8)`` of the target's feeding capacity. All minimum
   flows are 0, so the "each forest actuator carries the current demand of
   its subtree" schedule is feasible at every hour: the networks are
   feasible by construction.
5. Tanks: maximum volume ``snapshot / U(0.4, 0.85)`` (at least 300 m3 and 4 h
   of the tank's own peak demand), matched by rank to the tank's demand;
   ``v_min = U(0, 0.08) v_max``, safety ``v_min + U(0.2, 0.35)(v_max - v_min)``,
   initial volume = the snapshot volume clipped to ``[v_safe, v_max]``.
"""

from __future__ import annotations

from dataclasses import replace
from itertools import pairwise

import numpy as np

from plants.water.data import (
    SECONDS_PER_HOUR,
    dwn3_weekly_pattern,
    load_barcelona_partial,
    load_dwn3_cost,
    load_dwn3_demand,
    load_dwn3_model,
)
from plants.water.network import (
    Actuator,
    ComplexNode,
    Demand,
    Network,
    NetworkError,
    Source,
    Tank,
    validate_network,
)

#: Id of the weekly demand pattern shared by all generated networks.
WEEKLY_PATTERN = "dwn3-weekly"
#: Smallest actuator capacity of generated networks: 0.01 m3/s in m3/h.
MIN_CAPACITY = 36.0
#: Deepest level of the generated supply forest (sources are level 0).
MAX_DEPTH = 5

MEDIUM_COUNTS = {"tanks": 12, "actuators": 16, "sources": 3, "complex_nodes": 3, "demands": 15}
BARCELONA_COUNTS = {
    "tanks": 67,
    "actuators": 111,
    "sources": 10,
    "complex_nodes": 15,
    "demands": 88,
}
#: Inter-copy valves between consecutive copies of :func:`scaled_network`.
LINKS_PER_PAIR = 2


# --------------------------------------------------------------------------
# dwn3 (real)
# --------------------------------------------------------------------------


def dwn3_network() -> Network:
    """The real dwn3 network of RapidNet (3 tanks, 6 actuators, 2 sources).

    Topology from the balance matrices ``B``, ``Gd``, ``E``, ``Ed`` of
    ``dwn3-model.json``: an actuator entering no tank/node row with a negative
    sign leaves a source (u1 and u4 do, giving sources S1 and S2). Flows are
    converted from m3/s to m3/h. Tanks: ``xmin``, ``xmax``, ``xsafe``; the
    source model has no initial volume, so ``v0`` is the middle of
    ``[v_safe, v_max]``. Actuators with a non-zero hourly cost in
    ``dwn3-cost-hourly.csv`` are pumps whose tariff is that cost's first 24 h
    (the series is 24 h periodic); the others are valves. The constant cost
    ``alpha1`` of an actuator leaving a source is that source's water price and
    the source capacity is that actuator's ``umax``. Demand means are the
    yearly means of ``dwn3-demand-hourly.csv`` (m3/s read, m3/h stored) and
    all demands follow the dwn3 weekly pattern.

    Returns
    -------
    Network
        Validated network named ``"dwn3"``.
    """
    model = load_dwn3_model()
    B = np.asarray(model["B"], dtype=float)
    Gd = np.asarray(model["Gd"], dtype=float)
    E = np.asarray(model["E"], dtype=float)
    Ed = np.asarray(model["Ed"], dtype=float)
    # m3/s -> m3/h, rounded to remove binary noise (12.97 * 3600 = 46691.999...)
    umin = np.round(np.asarray(model["umin"], dtype=float) * SECONDS_PER_HOUR, 6)
    umax = np.round(np.asarray(model["umax"], dtype=float) * SECONDS_PER_HOUR, 6)
    alpha1 = np.asarray(model["alpha1_constant_cost"], dtype=float)
    cost = load_dwn3_cost()[:24]
    demand_mean = load_dwn3_demand().mean(axis=0)
    n_tanks, n_act = B.shape
    n_cx, n_dem = Ed.shape

    tank_ids = [f"T{i + 1}" for i in range(n_tanks)]
    cx_ids = [f"N{i + 1}" for i in range(n_cx)]
    act_ids = [f"u{j + 1}" for j in range(n_act)]
    dem_ids = [f"d{k + 1}" for k in range(n_dem)]

    dem_node: dict[str, str] = {}
    for k in range(n_dem):
        rows_t = np.flatnonzero(Gd[:, k] < 0)
        rows_c = np.flatnonzero(Ed[:, k] < 0)
        dem_node[dem_ids[k]] = tank_ids[rows_t[0]] if rows_t.size else cx_ids[rows_c[0]]

    sources: list[Source] = []
    actuators: list[Actuator] = []
    tariffs: dict[str, tuple[float, ...]] = {}
    for j in range(n_act):
        into = [tank_ids[i] for i in np.flatnonzero(B[:, j] > 0)]
        into += [cx_ids[i] for i in np.flatnonzero(E[:, j] > 0)]
        out_of = [tank_ids[i] for i in np.flatnonzero(B[:, j] < 0)]
        out_of += [cx_ids[i] for i in np.flatnonzero(E[:, j] < 0)]
        if len(into) != 1 or len(out_of) > 1:
            raise NetworkError(f"dwn3 actuator {act_ids[j]!r}: cannot read its end nodes")
        if out_of:
            start = out_of[0]
        else:
            start = f"S{len(sources) + 1}"
            sources.append(Source(id=start, capacity=float(umax[j]), price=float(alpha1[j])))
        if alpha1[j] != 0 and not start.startswith("S"):
            raise NetworkError(f"dwn3 actuator {act_ids[j]!r}: constant cost on a non-source flow")
        is_pump = bool(np.any(cost[:, j] != 0))
        tariff = None
        if is_pump:
            tariff = f"dwn3-{act_ids[j]}"
            tariffs[tariff] = tuple(float(v) for v in cost[:, j])
        actuators.append(
            Actuator(
                id=act_ids[j],
                from_node=start,
                to_node=into[0],
                q_min=float(umin[j]),
                q_max=float(umax[j]),
                kind="pump" if is_pump else "valve",
                tariff=tariff,
            )
        )

    tanks = []
    for i, tid in enumerate(tank_ids):
        v_max, v_safe = float(model["xmax"][i]), float(model["xsafe"][i])
        tanks.append(
            Tank(
                id=tid,
                v_min=float(model["xmin"][i]),
                v_max=v_max,
                v_safe=v_safe,
                v0=0.5 * (v_safe + v_max),
                demands=tuple(d for d in dem_ids if dem_node[d] == tid),
            )
        )
    complex_nodes = [
        ComplexNode(id=cid, demands=tuple(d for d in dem_ids if dem_node[d] == cid))
        for cid in cx_ids
    ]
    demands = [
        Demand(id=did, node=dem_node[did], mean=float(demand_mean[k]), pattern=WEEKLY_PATTERN)
        for k, did in enumerate(dem_ids)
    ]
    net = Network(
        name="dwn3",
        tanks=tuple(tanks),
        actuators=tuple(actuators),
        sources=tuple(sources),
        complex_nodes=tuple(complex_nodes),
        demands=tuple(demands),
        tariffs=tariffs,
        patterns={WEEKLY_PATTERN: tuple(float(v) for v in dwn3_weekly_pattern())},
        description="RapidNet dwn3 network (GPUEngineering/RapidNet, LGPL-2.1), flows in m3/h",
    )
    validate_network(net)
    return net


# --------------------------------------------------------------------------
# synthetic
# --------------------------------------------------------------------------


def medium_network(seed: int = 0) -> Network:
    """Seeded medium-scale network with the report's Example 1 counts.

    12 tanks, 16 pumps and valves, 3 sources, 3 complex nodes, 15 demand
    points (one per tank and per complex node). Tariffs: the three dwn3 pump
    tariffs. Demand means: Barcelona snapshot values between 5 and 300 m3/h.

    Parameters
    ----------
    seed : int
        Random seed.

    Returns
    -------
    Network
        Validated network.
    """
    bcn = load_barcelona_partial()
    cost = load_dwn3_cost()[:24]
    pump_cols = [j for j in range(cost.shape[1]) if np.any(cost[:, j] != 0)]
    tariffs = {f"dwn3-u{j + 1}": tuple(float(v) for v in cost[:, j]) for j in pump_cols}
    demands = bcn["demands"][(bcn["demands"] >= 5) & (bcn["demands"] <= 300)]
    volumes = bcn["tank_volumes"][bcn["tank_volumes"] >= 100]
    return _synthetic(
        name=f"medium-{seed}",
        rng=np.random.default_rng(seed),
        counts=MEDIUM_COUNTS,
        tariffs=tariffs,
        water_prices=bcn["alpha1"][bcn["alpha1"] > 0],
        demand_pool=demands,
        volume_pool=volumes,
        pump_fraction=0.5,
        description=f"synthetic medium-scale network (report Example 1 counts), seed {seed}",
    )


def barcelona_network(seed: int = 0) -> Network:
    """Seeded Barcelona-size network with the report's Example 2 counts.

    67 tanks, 111 pumps and valves, 10 sources, 15 complex nodes, 88 demand
    points. Tariffs: the Barcelona 24 h actuator costs; the pump share is the
    Barcelona share of actuators with a time-varying cost. Demand means: the
    88 Barcelona demand snapshot values (zeros replaced by 0.5-2 m3/h). Tank
    volumes: the 63 Barcelona snapshot volumes (plus 4 resampled).

    Parameters
    ----------
    seed : int
        Random seed.

    Returns
    -------
    Network
        Validated network.
    """
    return _barcelona_like(seed, prefix="", name=f"barcelona-{seed}")


def scaled_network(k: int, seed: int = 0) -> Network:
    """``k`` Barcelona-size networks joined by a few inter-copy valves.

    Copy ``i`` is ``barcelona_network(seed + i)`` with ids prefixed by
    ``"c{i}."``; consecutive copies ``i, i + 1`` are joined by two valves, one
    in each direction, between random tanks, with a capacity of 100-500 m3/h.
    ``scaled_network(1, seed)`` equals ``barcelona_network(seed)`` up to the
    id prefix.

    Parameters
    ----------
    k : int
        Number of copies (>= 1).
    seed : int
        Random seed.

    Returns
    -------
    Network
        Validated network with ``67 k`` tanks, ``111 k + 2 (k - 1)``
        actuators, ``10 k`` sources, ``15 k`` complex nodes and ``88 k``
        demand points.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    rng = np.random.default_rng([seed, k])
    copies = [_barcelona_like(seed + i, prefix=f"c{i}.", name="") for i in range(k)]
    links: list[Actuator] = []
    for i in range(k - 1):
        for direction in range(LINKS_PER_PAIR):
            a, b = (copies[i], copies[i + 1]) if direction % 2 == 0 else (copies[i + 1], copies[i])
            src = a.tanks[int(rng.integers(a.n_tanks))].id
            dst = b.tanks[int(rng.integers(b.n_tanks))].id
            links.append(
                Actuator(
                    id=f"L{i}-{direction}",
                    from_node=src,
                    to_node=dst,
                    q_min=0.0,
                    q_max=float(np.round(rng.uniform(100.0, 500.0))),
                    kind="valve",
                )
            )
    tariffs: dict[str, tuple[float, ...]] = {}
    patterns: dict[str, tuple[float, ...]] = {}
    for c in copies:
        tariffs.update(c.tariffs)
        patterns.update(c.patterns)
    net = Network(
        name=f"scaled-{k}x-{seed}",
        tanks=tuple(t for c in copies for t in c.tanks),
        actuators=tuple(a for c in copies for a in c.actuators) + tuple(links),
        sources=tuple(s for c in copies for s in c.sources),
        complex_nodes=tuple(n for c in copies for n in c.complex_nodes),
        demands=tuple(d for c in copies for d in c.demands),
        tariffs=tariffs,
        patterns=patterns,
        description=f"{k} Barcelona-size copies (seeds {seed}..{seed + k - 1}) joined by valves",
    )
    validate_network(net)
    return net


def _barcelona_like(seed: int, prefix: str, name: str) -> Network:
    bcn = load_barcelona_partial()
    alpha2 = bcn["alpha2"]
    cols = [j for j in range(alpha2.shape[1]) if np.any(alpha2[:, j] != 0)]
    tariffs = {f"bcn-a{j + 1:03d}": tuple(float(v) for v in alpha2[:, j]) for j in cols}
    demands = bcn["demands"].copy()
    net = _synthetic(
        name=name or f"barcelona-{seed}",
        rng=np.random.default_rng(seed),
        counts=BARCELONA_COUNTS,
        tariffs=tariffs,
        water_prices=bcn["alpha1"][bcn["alpha1"] > 0],
        demand_pool=demands,
        volume_pool=bcn["tank_volumes"],
        pump_fraction=len(cols) / alpha2.shape[1],
        description=f"synthetic Barcelona-size network (report Example 2 counts), seed {seed}",
        exact_pools=True,
        prefix=prefix,
    )
    return net


def _draw(pool: np.ndarray, n: int, rng: np.random.Generator, exact: bool) -> np.ndarray:
    """``n`` values from ``pool``: a permutation of it (plus resamples) when ``exact``."""
    if exact:
        base = rng.permutation(pool)
        if n <= base.size:
            return base[:n]
        return np.concatenate([base, rng.choice(pool, size=n - base.size)])
    return rng.choice(pool, size=n, replace=True)


def _synthetic(
    name: str,
    rng: np.random.Generator,
    counts: dict[str, int],
    tariffs: dict[str, tuple[float, ...]],
    water_prices: np.ndarray,
    demand_pool: np.ndarray,
    volume_pool: np.ndarray,
    pump_fraction: float,
    description: str,
    exact_pools: bool = False,
    prefix: str = "",
) -> Network:
    n_t, n_a = counts["tanks"], counts["actuators"]
    n_s, n_c, n_d = counts["sources"], counts["complex_nodes"], counts["demands"]
    if n_a < n_t + n_c or n_c > n_t or n_s > n_t + n_c:
        raise ValueError(f"cannot build a connected network with counts {counts}")
    pattern = dwn3_weekly_pattern()
    peak = float(pattern.max())

    src = [f"{prefix}S{i + 1:02d}" for i in range(n_s)]
    cxs = [f"{prefix}N{i + 1:02d}" for i in range(n_c)]
    tks = [f"{prefix}T{i + 1:02d}" for i in range(n_t)]

    # 1. spanning forest: units are (complex node, its first tank) pairs or single tanks
    units: list[tuple[str, ...]] = [(c, tks[i]) for i, c in enumerate(cxs)]
    units += [(t,) for t in tks[n_c:]]
    order = [node for pos in rng.permutation(len(units)) for node in units[pos]]
    parent: dict[str, str] = {}
    depth: dict[str, int] = dict.fromkeys(src, 0)
    placed: list[str] = []
    unfed = list(src)
    is_cx = set(cxs)
    for node in order:
        pair_head = next((u[0] for u in units if len(u) == 2 and u[1] == node), None)
        if pair_head is not None:
            par = pair_head
        elif unfed:
            par = unfed.pop(0)
        else:
            cands = src + [p for p in placed if depth[p] < MAX_DEPTH]
            weights = np.array([1.5 if c in is_cx else 1.0 for c in cands])
            par = cands[int(rng.choice(len(cands), p=weights / weights.sum()))]
        parent[node] = par
        depth[node] = depth[par] + 1
        placed.append(node)
    if unfed:
        raise ValueError(f"{counts}: not enough nodes to give every source an outflow")

    # 3. demands (before capacities, which depend on them)
    holders = tks + cxs
    extra = n_d - len(holders)
    dem_nodes = holders[: min(n_d, len(holders))]
    if extra > 0:
        dem_nodes += [tks[int(i)] for i in rng.choice(n_t, size=extra, replace=extra > n_t)]
    means = _draw(demand_pool, n_d, rng, exact_pools)
    zero = means <= 0
    means[zero] = rng.uniform(0.5, 2.0, size=int(zero.sum()))
    dem_ids = [f"{prefix}D{k + 1:02d}" for k in range(n_d)]
    own_peak = dict.fromkeys(holders, 0.0)
    for node, m in zip(dem_nodes, means, strict=True):
        own_peak[node] += float(m) * peak

    children: dict[str, list[str]] = {}
    for node in placed:
        children.setdefault(parent[node], []).append(node)
    sub_peak: dict[str, float] = {}
    for node in reversed(placed):  # children are placed after their parent
        sub_peak[node] = own_peak[node] + sum(sub_peak[c] for c in children.get(node, []))

    # 2 + 4. actuators: forest edges, then extra edges
    edges: list[tuple[str, str, float]] = []
    for node in placed:
        cap = max(MIN_CAPACITY, float(np.ceil(rng.uniform(1.6, 2.4) * sub_peak[node])))
        edges.append((parent[node], node, cap))
    feed_cap = {dst: cap for _, dst, cap in edges}
    linked = {frozenset((a, b)) for a, b, _ in edges}
    all_nodes = src + placed
    # first extra actuators join the supply trees (a city network is one network)
    root: dict[str, str] = {sid: sid for sid in src}
    for node in placed:
        root[node] = root[parent[node]]
    trees = [src[i] for i in rng.permutation(n_s)]
    for a_root, b_root in pairwise(trees):
        if len(edges) >= n_a:
            break
        dst_pool = [n for n in placed if root[n] == b_root]
        dst = dst_pool[int(rng.integers(len(dst_pool)))]
        pool = [u for u in all_nodes if root[u] == a_root]
        near = [u for u in pool if abs(depth[u] - depth[dst]) <= 1] or pool
        start = near[int(rng.integers(len(near)))]
        cap = max(MIN_CAPACITY, float(np.ceil(rng.uniform(0.3, 0.8) * feed_cap[dst])))
        edges.append((start, dst, cap))
        linked.add(frozenset((start, dst)))
    attempts = 0
    while len(edges) < n_a:
        attempts += 1
        if attempts > 100 * n_a:
            raise ValueError(f"{counts}: could not place {n_a - len(edges)} extra actuators")
        dst = placed[int(rng.integers(len(placed)))]
        near = [
            u
            for u in all_nodes
            if u != dst and abs(depth[u] - depth[dst]) <= 1 and frozenset((u, dst)) not in linked
        ]
        if not near:
            continue
        start = near[int(rng.integers(len(near)))]
        cap = max(MIN_CAPACITY, float(np.ceil(rng.uniform(0.3, 0.8) * feed_cap[dst])))
        edges.append((start, dst, cap))
        linked.add(frozenset((start, dst)))

    tariff_ids = sorted(tariffs)
    used_tariffs: set[str] = set()
    actuators: list[Actuator] = []
    n_pump = n_valve = 0
    for start, dst, cap in edges:
        if rng.uniform() < pump_fraction:
            n_pump += 1
            tariff = tariff_ids[int(rng.integers(len(tariff_ids)))]
            used_tariffs.add(tariff)
            aid, kind = f"{prefix}P{n_pump:02d}", "pump"
        else:
            n_valve += 1
            tariff, aid, kind = None, f"{prefix}V{n_valve:02d}", "valve"
        actuators.append(
            Actuator(
                id=aid, from_node=start, to_node=dst, q_min=0.0, q_max=cap, kind=kind, tariff=tariff
            )  # type: ignore[arg-type]
        )

    prices = _draw(water_prices, n_s, rng, exact=n_s <= water_prices.size)
    sources = []
    for i, sid in enumerate(src):
        forest_peak = sum(sub_peak[c] for c in children.get(sid, []))
        cap = float(np.ceil(rng.uniform(1.2, 1.6) * forest_peak))
        sources.append(Source(id=sid, capacity=max(cap, MIN_CAPACITY), price=float(prices[i])))

    # 5. tanks, volumes matched by rank to the tank's own peak demand
    snap = _draw(volume_pool, n_t, rng, exact_pools)
    fill = rng.uniform(0.4, 0.85, size=n_t)
    v_max = np.maximum(300.0, np.round(snap / fill, -1))
    by_size = np.argsort(v_max, kind="stable")
    by_demand = np.argsort([own_peak[t] for t in tks], kind="stable")
    tanks = []
    dem_at: dict[str, list[str]] = {}
    for did, node in zip(dem_ids, dem_nodes, strict=True):
        dem_at.setdefault(node, []).append(did)
    slot = dict(zip(by_demand.tolist(), by_size.tolist(), strict=True))
    for i, tid in enumerate(tks):
        j = slot[i]
        vmax = float(max(v_max[j], np.ceil(4.0 * own_peak[tid])))
        vmin = float(np.round(rng.uniform(0.0, 0.08) * vmax))
        vsafe = float(np.round(vmin + rng.uniform(0.2, 0.35) * (vmax - vmin)))
        v0 = float(np.clip(np.round(snap[j]), vsafe, vmax))
        tanks.append(
            Tank(
                id=tid,
                v_min=vmin,
                v_max=vmax,
                v_safe=vsafe,
                v0=v0,
                demands=tuple(dem_at.get(tid, ())),
            )
        )
    complex_nodes = [ComplexNode(id=c, demands=tuple(dem_at.get(c, ()))) for c in cxs]
    demands = [
        Demand(id=did, node=node, mean=float(np.round(m, 4)), pattern=WEEKLY_PATTERN)
        for did, node, m in zip(dem_ids, dem_nodes, means, strict=True)
    ]
    net = Network(
        name=name,
        tanks=tuple(tanks),
        actuators=tuple(actuators),
        sources=tuple(sources),
        complex_nodes=tuple(complex_nodes),
        demands=tuple(demands),
        tariffs={k: tariffs[k] for k in sorted(used_tariffs)},
        patterns={WEEKLY_PATTERN: tuple(float(v) for v in pattern)},
        description=description,
    )
    validate_network(net)
    return net


def with_initial_volumes(net: Network, volumes: np.ndarray) -> Network:
    """Copy of ``net`` with new initial tank volumes (m3, in tank order)."""
    vols = np.asarray(volumes, dtype=float).reshape(-1)
    if vols.shape[0] != net.n_tanks:
        raise ValueError(f"expected {net.n_tanks} volumes, got {vols.shape[0]}")
    tanks = tuple(replace(t, v0=float(v)) for t, v in zip(net.tanks, vols, strict=True))
    return replace(net, tanks=tanks)
