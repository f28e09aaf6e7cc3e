"""Explicit loaders of the reference data shipped in ``plants/data/``.

Source of the data: the RapidNet project (GPUEngineering/RapidNet on GitHub,
LGPL-2.1), ``src/paser/dataSource/``; see ``plants/data/README.md`` for what
each file is and for its units. These functions are the only place where
:mod:`plants.water` reads files besides :mod:`plants.water.fileformat`; they
convert to the package's units (flows and demands in m3/h).
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

#: Seconds per hour: dwn3 stores flows and demands in m3/s.
SECONDS_PER_HOUR = 3600.0


def _read_text(name: str) -> str:
    return resources.files("plants").joinpath("data", name).read_text(encoding="utf-8")


def _read_csv(name: str) -> np.ndarray:
    rows = [
        [float(v) for v in line.split(",")]
        for line in _read_text(name).splitlines()
        if line.strip() and not line.startswith("#")
    ]
    return np.asarray(rows, dtype=float)


@lru_cache(maxsize=1)
def _dwn3_model() -> dict[str, Any]:
    return json.loads(_read_text("dwn3-model.json"))


def load_dwn3_model() -> dict[str, Any]:
    """The dwn3 model as stored (``dwn3-model.json``; flows in m3/s).

    Returns
    -------
    dict
        Keys ``A``, ``B``, ``Gd``, ``E``, ``Ed`` (lists of rows), ``xmin``,
        ``xmax``, ``xsafe`` (m3), ``umin``, ``umax`` (m3/s),
        ``alpha1_constant_cost``, ``description``, ``source``. A fresh copy.
    """
    return json.loads(json.dumps(_dwn3_model()))


@lru_cache(maxsize=1)
def _dwn3_demand() -> np.ndarray:
    return _read_csv("dwn3-demand-hourly.csv") * SECONDS_PER_HOUR


def load_dwn3_demand() -> np.ndarray:
    """One year of hourly dwn3 demand, converted to m3/h.

    The file header says m3/h but the values are m3/s (see the data README);
    they are multiplied by 3600 here.

    Returns
    -------
    (8760, 4) ndarray
        Demand in m3/h at demand points d1..d4, hour 0 first.
    """
    return _dwn3_demand().copy()


@lru_cache(maxsize=1)
def _dwn3_cost() -> np.ndarray:
    return _read_csv("dwn3-cost-hourly.csv")


def load_dwn3_cost() -> np.ndarray:
    """One year of hourly time-varying dwn3 actuator cost (price per m3).

    Returns
    -------
    (8760, 6) ndarray
        Cost of actuators u1..u6, hour 0 first (repeats every 24 h).
    """
    return _dwn3_cost().copy()


@lru_cache(maxsize=1)
def _barcelona() -> dict[str, Any]:
    return json.loads(_read_text("barcelona-partial.json"))


def load_barcelona_partial() -> dict[str, Any]:
    """Partial Barcelona figures, with the hourly costs reshaped.

    Returns
    -------
    dict
        ``alpha1`` (114,) constant actuator cost; ``alpha2`` (24, 114) hourly
        actuator cost, read hour-major (see the data README for why);
        ``tank_volumes`` (63,) m3; ``demands`` (88,) snapshot, most plausibly
        m3/h; ``n_tanks``, ``n_actuators``, ``n_demands``, ``horizon``.
    """
    raw = _barcelona()
    n_act = int(raw["n_actuators"])
    horizon = int(raw["horizon"])
    return {
        "alpha1": np.asarray(raw["alpha1_constant_cost"], dtype=float),
        "alpha2": np.asarray(raw["alpha2_hourly_cost_flat"], dtype=float).reshape(horizon, n_act),
        "tank_volumes": np.asarray(raw["tank_volumes_snapshot"], dtype=float),
        "demands": np.asarray(raw["demand_snapshot"], dtype=float),
        "n_tanks": int(raw["n_tanks"]),
        "n_actuators": n_act,
        "n_demands": int(raw["n_demands"]),
        "horizon": horizon,
    }


def dwn3_weekly_pattern() -> np.ndarray:
    """The dwn3 weekly demand pattern: mean of each hour of the week, mean 1.

    All four dwn3 demand columns have the same shape, so one pattern is
    returned, averaged over the 52 full weeks of the year and normalized.

    Returns
    -------
    (168,) ndarray
        Multiplicative factors for hours 0..167.
    """
    year = load_dwn3_demand()
    weeks = year[: 52 * 168].reshape(52, 168, -1)
    shape = weeks.mean(axis=0) / weeks.mean(axis=(0, 1))
    return shape.mean(axis=1)
