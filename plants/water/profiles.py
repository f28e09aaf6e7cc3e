"""Time series of a network: nominal demands and actuator prices.

Hour ``t`` (an integer, possibly larger than a pattern's length) maps to index
``t mod len`` of every demand pattern and tariff.
"""

from __future__ import annotations

import numpy as np

from plants.water.network import Network


def _periodic(values: tuple[float, ...], start_hour: int, hours: int) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    idx = (start_hour + np.arange(hours)) % arr.shape[0]
    return arr[idx]


def nominal_demand(net: Network, start_hour: int, hours: int) -> np.ndarray:
    """Nominal (noise-free) demand ``mean * pattern`` of every demand point.

    Parameters
    ----------
    net : Network
        The network.
    start_hour : int
        Absolute hour of the first row.
    hours : int
        Number of rows.

    Returns
    -------
    (hours, n_demands) ndarray
        Demand in m3/h.
    """
    out = np.empty((hours, net.n_demands))
    for k, d in enumerate(net.demands):
        out[:, k] = d.mean * _periodic(net.patterns[d.pattern], start_hour, hours)
    return out


def actuator_prices(net: Network, start_hour: int, hours: int) -> np.ndarray:
    """Price per m3 of flow through each actuator, hour by hour.

    The price is the electricity price ``energy * tariff(t)`` for pumps plus
    the water price of the source for actuators leaving a source. Valves pay
    no electricity.

    Parameters
    ----------
    net : Network
        The network.
    start_hour : int
        Absolute hour of the first row.
    hours : int
        Number of rows.

    Returns
    -------
    (hours, n_actuators) ndarray
        Currency units per m3.
    """
    water = {s.id: s.price for s in net.sources}
    out = np.zeros((hours, net.n_actuators))
    for j, a in enumerate(net.actuators):
        if a.kind == "pump" and a.tariff is not None:
            out[:, j] += a.energy * _periodic(net.tariffs[a.tariff], start_hour, hours)
        if a.from_node in water:
            out[:, j] += water[a.from_node]
    return out


def reference_price(net: Network) -> float:
    """Typical price per m3: the mean positive actuator price over one day.

    Used to express the MPC's non-economic weights in currency units; ``1.0``
    when the network has no positive price.
    """
    prices = actuator_prices(net, 0, 24)
    positive = prices[prices > 0]
    return float(positive.mean()) if positive.size else 1.0
