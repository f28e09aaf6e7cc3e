"""Simulated water network: applies set-point flows for one step with the realized demand.

The controller sends flow set-points computed with a demand *forecast*; the
plant sees the *realized* demand. Two local mechanisms of real networks turn
the set-points into physically consistent flows:

- at a complex node (no storage) the flow controllers around it share the
  mismatch between forecast and realized demand, and
- level protection at the tanks (float / altitude valves, high- and
  low-level pump cut-off) keeps each tank within ``[v_min, v_max]``.

Both are modelled by one projection: the applied flows are the flows nearest
(least squares) to the clipped set-points that satisfy every complex-node
balance with the realized demand, the flow limits, the source capacities and
the tank limits at the end of the step. Only the tank-limit rows that the
set-points would violate are added (in rounds, until none is violated), and
the projection is computed by Dykstra's alternating projections. When the
constraints cannot all be met (e.g. a demand larger than everything the
network can deliver), the result is only approximately feasible; the caller
checks and reports the violation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plants.water.network import Network

#: Relative feasibility tolerance of the projection.
PROJECTION_TOL = 1e-9
#: Dykstra sweeps per round.
MAX_SWEEPS = 20000
#: Rounds of adding violated tank-limit rows.
MAX_ROUNDS = 10


@dataclass(frozen=True)
class PlantStep:
    """Outcome of one plant step.

    Attributes
    ----------
    flows : (n_actuators,) ndarray
        Applied flows (m3/h).
    volumes : (n_tanks,) ndarray
        Volumes at the end of the step, ``x + dt (B q + B_d d)`` (m3), not clipped.
    protected : (n_tanks,) ndarray of bool
        Tanks whose level protection had to act (the set-points would have
        taken them out of ``[v_min, v_max]``).
    """

    flows: np.ndarray
    volumes: np.ndarray
    protected: np.ndarray


class WaterPlant:
    """Mass-balance simulator of a network (see the module docstring).

    Parameters
    ----------
    net : Network
        The network.
    dt : float
        Step length (h).
    """

    def __init__(self, net: Network, dt: float = 1.0) -> None:
        inc = net.incidence()
        self.net = net
        self.dt = float(dt)
        self.B, self.Bd, self.E, self.Ed, self.S = inc.B, inc.Bd, inc.E, inc.Ed, inc.S
        self.q_min, self.q_max = net.flow_limits()
        self.v_min, self.v_max, _ = net.volume_limits()
        self.capacity = np.array([s.capacity for s in net.sources], dtype=float)
        self._E_pinv = np.linalg.pinv(self.E) if self.E.shape[0] else None

    def step(self, x: np.ndarray, setpoints: np.ndarray, demand: np.ndarray) -> PlantStep:
        """Apply ``setpoints`` for one step from volumes ``x`` under ``demand``.

        Parameters
        ----------
        x : (n_tanks,) ndarray
            Volumes at the start of the step (m3).
        setpoints : (n_actuators,) ndarray
            Requested flows (m3/h).
        demand : (n_demands,) ndarray
            Realized demand during the step (m3/h).

        Returns
        -------
        PlantStep
        """
        dt = self.dt
        q = np.clip(np.asarray(setpoints, dtype=float), self.q_min, self.q_max)
        rhs = -(self.Ed @ demand)
        drain = x + dt * (self.Bd @ demand)  # volume without any inflow
        hi_rhs = self.v_max - drain  # dt B q <= v_max - x - dt Bd d
        lo_rhs = drain - self.v_min  # -dt B q <= x + dt Bd d - v_min
        rows = [(self.S[i], self.capacity[i]) for i in range(self.S.shape[0]) if self.S[i].any()]
        n_t = self.B.shape[0]
        protected = np.zeros(n_t, dtype=bool)
        start = q.copy()
        for _ in range(MAX_ROUNDS):
            flow_in = dt * (self.B @ q)
            tol = PROJECTION_TOL * np.maximum(1.0, self.v_max)
            new = ((flow_in > hi_rhs + tol) | (-flow_in > lo_rhs + tol)) & ~protected
            balanced = self._balanced(q, rhs) and all(r @ q <= c + self._tol(c) for r, c in rows)
            if not new.any() and balanced:
                break
            protected |= new
            tank_rows = [(dt * self.B[j], hi_rhs[j]) for j in np.flatnonzero(protected)]
            tank_rows += [(-dt * self.B[j], lo_rhs[j]) for j in np.flatnonzero(protected)]
            q = self._project(start, rhs, rows + tank_rows)
        return PlantStep(
            flows=q, volumes=x + dt * (self.B @ q + self.Bd @ demand), protected=protected
        )

    @staticmethod
    def _tol(value: float | np.ndarray) -> float:
        return PROJECTION_TOL * max(1.0, float(np.max(np.abs(value), initial=0.0)))

    def _balanced(self, q: np.ndarray, rhs: np.ndarray) -> bool:
        if self.E.shape[0] == 0:
            return True
        limit = PROJECTION_TOL * np.maximum(1.0, np.abs(rhs))
        return bool(np.all(np.abs(self.E @ q - rhs) <= limit))

    def _project(
        self, u: np.ndarray, rhs: np.ndarray, rows: list[tuple[np.ndarray, float]]
    ) -> np.ndarray:
        """Dykstra projection of ``u`` onto balance, box and half-spaces ``r q <= c``."""
        lo, hi = self.q_min, self.q_max
        norms = [float(r @ r) for r, _ in rows]
        q = u.copy()
        p_aff = np.zeros_like(u)
        p_box = np.zeros_like(u)
        p_rows = [np.zeros_like(u) for _ in rows]
        for _ in range(MAX_SWEEPS):
            if self._E_pinv is not None:
                y = q + p_aff
                q = y - self._E_pinv @ (self.E @ y - rhs)
                p_aff = y - q
            y = q + p_box
            q = np.clip(y, lo, hi)
            p_box = y - q
            for k, ((r, c), n2) in enumerate(zip(rows, norms, strict=True)):
                if n2 == 0.0:
                    continue
                y = q + p_rows[k]
                excess = r @ y - c
                q = y - (excess / n2) * r if excess > 0 else y
                p_rows[k] = y - q
            in_box = np.all(q >= lo - self._tol(lo)) and np.all(q <= hi + self._tol(hi))
            if (
                in_box
                and self._balanced(q, rhs)
                and all(r @ q <= c + self._tol(c) for r, c in rows)
            ):
                break
        return np.clip(q, lo, hi)
