"""Demand series: seeded synthetic realizations and forecasts from history.

Hours are absolute: row ``h`` of a demand series is hour ``h`` (hour 0 is
index 0 of every pattern), so the hour of the week of row ``h`` is ``h mod 168``.
"""

from __future__ import annotations

import numpy as np

from plants.water.network import Network
from plants.water.profiles import nominal_demand

HOURS_PER_DAY = 24
HOURS_PER_WEEK = 168


def synthetic_demand(
    net: Network,
    hours: int,
    seed: int = 0,
    noise: float = 0.08,
    correlation: float = 0.7,
    start_hour: int = 0,
) -> np.ndarray:
    """Realized demand: the nominal pattern times ``1 + e_t`` with AR(1) noise.

    ``e_t = correlation * e_{t-1} + sqrt(1 - correlation^2) * noise * z_t``
    with ``z_t`` standard normal, independent per demand point (stationary
    standard deviation ``noise``); the result is clipped at 0.

    Parameters
    ----------
    net : Network
        The network.
    hours : int
        Number of hours.
    seed : int
        Random seed.
    noise : float
        Relative standard deviation of the noise.
    correlation : float
        Hour-to-hour correlation of the noise, in ``[0, 1)``.
    start_hour : int
        Absolute hour of row 0.

    Returns
    -------
    (hours, n_demands) ndarray
        Demand in m3/h.
    """
    if not 0.0 <= correlation < 1.0:
        raise ValueError(f"correlation must be in [0, 1), got {correlation}")
    if noise < 0:
        raise ValueError(f"noise must be >= 0, got {noise}")
    rng = np.random.default_rng(seed)
    # The initial state first, then one row per hour: hour h gets the same noise
    # however many hours are asked for.
    prev = noise * rng.standard_normal(net.n_demands)
    z = rng.standard_normal((hours, net.n_demands))
    e = np.empty_like(z)
    gain = np.sqrt(1.0 - correlation**2) * noise
    for h in range(hours):
        prev = correlation * prev + gain * z[h]
        e[h] = prev
    return np.maximum(nominal_demand(net, start_hour, hours) * (1.0 + e), 0.0)


def forecast_demand(
    history: np.ndarray,
    start_hour: int,
    horizon: int,
    weeks: int = 3,
    days: int = 7,
    weekly_weight: float = 0.5,
) -> np.ndarray:
    """Forecast from history: same hour on previous weeks and previous days.

    For every future hour ``h = start_hour + k`` the weekly estimate is the
    mean of ``history[h - 168 j]`` over ``j = 1..weeks`` and the daily
    estimate the mean of ``history[h - 24 j]`` over ``j = 1..days``, both
    using only hours before ``start_hour``; the forecast is
    ``weekly_weight * weekly + (1 - weekly_weight) * daily`` (the available
    one when the other has no data).

    Parameters
    ----------
    history : (H, n_demands) ndarray
        Observed demand for absolute hours ``0 .. H-1`` (only rows before
        ``start_hour`` are read).
    start_hour : int
        Absolute hour of the first forecast row.
    horizon : int
        Number of forecast rows.
    weeks, days : int
        How many previous weeks / days to average.
    weekly_weight : float
        Weight of the weekly estimate, in ``[0, 1]``.

    Returns
    -------
    (horizon, n_demands) ndarray
        Forecast demand.

    Raises
    ------
    ValueError
        If the history does not contain the same hour of any previous day.
    """
    history = np.asarray(history, dtype=float)
    if history.ndim != 2:
        raise ValueError("history must be a 2-D array (hours x demands)")
    if start_hour > history.shape[0]:
        raise ValueError(f"history has {history.shape[0]} hours, start_hour is {start_hour}")
    if not 0.0 <= weekly_weight <= 1.0:
        raise ValueError(f"weekly_weight must be in [0, 1], got {weekly_weight}")
    out = np.empty((horizon, history.shape[1]))
    for k in range(horizon):
        h = start_hour + k
        weekly = _mean_of(history, h, HOURS_PER_WEEK, weeks, start_hour)
        daily = _mean_of(history, h, HOURS_PER_DAY, days, start_hour)
        if weekly is None and daily is None:
            raise ValueError(f"no history for hour {h}: need at least one day before {start_hour}")
        if weekly is None:
            out[k] = daily
        elif daily is None:
            out[k] = weekly
        else:
            out[k] = weekly_weight * weekly + (1.0 - weekly_weight) * daily
    return out


def _mean_of(history: np.ndarray, h: int, period: int, count: int, start: int) -> np.ndarray | None:
    rows = [h - period * j for j in range(1, count + 1 + h // period)]
    rows = [r for r in rows if 0 <= r < start][:count]
    if not rows:
        return None
    return history[rows].mean(axis=0)
