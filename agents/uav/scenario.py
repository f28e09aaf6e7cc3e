"""UAV scenarios (report 4.4 and 4.6) from the JSON files of this package, and their indices.

A scenario fixes the vehicles (start, take-off time, target or leader and
offset), the obstacles (corner and scaling ``k`` of each tetrahedron, radius of
the sphere that replaces it for potential fields), the hybrid MPC tuning and
the radii used for safety and for counting collisions.

Collisions are counted on the simulated trajectory at every ``T_s``: a vehicle
(a ball of ``body_radius``) touching an obstacle (the tetrahedron for the
hybrid planners, the sphere for potential fields), or two vehicles closer than
``2 body_radius``. The planners keep larger margins (``vehicle_radius`` between
vehicles, the safety areas around obstacles).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from agents.uav.geometry import Tetra, obstacle, point_tetra_distance, safety_area
from agents.uav.hybrid import HybridParams
from agents.uav.potential import PotentialParams
from agents.uav.scenario_file import validate_scenario
from plants.quadcopter import T_S
from protocol.json_file import read_json_file

__all__ = ["SCENARIOS", "Obstacle", "Scenario", "Vehicle", "indices", "load", "safety_report"]

SCENARIOS = ("single", "formation", "formation_nbin6", "formation_predicted")


@dataclass(frozen=True)
class Vehicle:
    """One quadcopter of a scenario."""

    name: str
    start: np.ndarray
    takeoff: float
    target: np.ndarray | None = None
    leader: str | None = None
    offset: np.ndarray | None = None


@dataclass(frozen=True)
class Obstacle:
    """A tetrahedral obstacle (corner, scaling) with its safety area and its sphere.

    ``planned`` is the tetrahedron the hybrid planners keep out of: the obstacle
    with every face pushed out by the scenario's ``planner_margin``, because the
    vehicle follows the abstract model (49) only roughly and (55) holds only at
    the planning instants.
    """

    corner: np.ndarray
    k: float
    sphere_radius: float
    tetra: Tetra
    safety: Tetra
    planned: Tetra

    @property
    def sphere(self) -> tuple[np.ndarray, float]:
        """Centre (the tetrahedron's centroid) and radius of the potential-field sphere."""
        return self.tetra.centroid, self.sphere_radius


@dataclass(frozen=True)
class Scenario:
    """A UAV scenario (see the module docstring)."""

    name: str
    duration: float
    T_hyb: float
    hybrid: HybridParams
    central: HybridParams
    vehicles: tuple[Vehicle, ...]
    obstacles: tuple[Obstacle, ...]
    vehicle_radius: float
    body_radius: float
    neighbour_speed: float
    indices_from: float
    potential: PotentialParams = field(default_factory=PotentialParams)
    z_max_potential: float = np.inf
    follower_prediction: str = "hold"
    central_formation: str = "predicted"
    description: str = ""

    @property
    def names(self) -> list[str]:
        """Vehicle names, leader first."""
        return [v.name for v in self.vehicles]

    def vehicle(self, name: str) -> Vehicle:
        """The vehicle called ``name``."""
        for v in self.vehicles:
            if v.name == name:
                return v
        raise KeyError(name)

    @property
    def steps_per_plan(self) -> int:
        """Linear-MPC steps per planning step (``T_hyb / T_s``)."""
        return round(self.T_hyb / T_S)


def _vec(point: list[float] | None) -> np.ndarray | None:
    return None if point is None else np.asarray(point, dtype=float)


#: Largest scenario file read (bytes): the shipped ones have about 2 kB.
MAX_FILE_BYTES = 1 << 20


def load(name_or_path: str) -> Scenario:
    """Load a scenario by name (``single``, ``formation``) or from a JSON path.

    Raises
    ------
    ValueError
        Unknown name, or a file that is malformed or out of range
        (:mod:`agents.uav.scenario_file`): one clear line.
    """
    if name_or_path in SCENARIOS:
        d = json.loads(
            resources.files("agents.uav").joinpath(f"scenarios/{name_or_path}.json").read_text())
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(f"field 'scenario': expected one of {list(SCENARIOS)} or a JSON "
                             f"file, got {name_or_path!r}")
        d = read_json_file(path, "scenario", max_bytes=MAX_FILE_BYTES)
    doc = validate_scenario(d, name_or_path)
    obstacles = tuple(
        Obstacle(corner=np.asarray(o.corner, dtype=float), k=o.k, sphere_radius=o.sphere_radius,
                 tetra=obstacle(o.corner, o.k), safety=safety_area(o.corner, o.k, doc.safety_grow),
                 planned=obstacle(o.corner, o.k).inflated(doc.planner_margin))
        for o in doc.obstacles)
    vehicles = tuple(
        Vehicle(name=v.name, start=np.asarray(v.start, dtype=float), takeoff=v.takeoff,
                target=_vec(v.target), leader=v.leader, offset=_vec(v.offset))
        for v in doc.vehicles)
    hybrid = doc.hybrid.model_dump()
    potential = doc.potential.model_dump()
    z_max = potential.pop("z_max")
    sc = Scenario(name=doc.name, duration=doc.duration, T_hyb=doc.T_hyb,
                  hybrid=HybridParams(**hybrid), central=HybridParams(**{**hybrid, **doc.central}),
                  vehicles=vehicles, obstacles=obstacles, vehicle_radius=doc.vehicle_radius,
                  body_radius=doc.body_radius, neighbour_speed=doc.neighbour_speed,
                  indices_from=doc.indices_from, potential=PotentialParams(**potential),
                  z_max_potential=np.inf if z_max is None else z_max,
                  follower_prediction=doc.follower_prediction,
                  central_formation=doc.central_formation, description=doc.description)
    if abs(sc.steps_per_plan * T_S - sc.T_hyb) > 1e-9:
        raise ValueError(f"scenario {name_or_path!r}: T_hyb must be a multiple of T_s = 1/14 s")
    points = [(f"vehicle {v.name!r} starts", v.start) for v in sc.vehicles]
    points.append((f"the target of {sc.vehicles[0].name!r} lies", sc.vehicles[0].target))
    for what, point in points:
        for i, o in enumerate(sc.obstacles):
            if point_tetra_distance(point, o.tetra) <= 0.0:
                raise ValueError(f"scenario {name_or_path!r}: {what} inside obstacle #{i}")
    return sc


def indices(sc: Scenario, t: np.ndarray, pos: dict[str, np.ndarray],
            volts: dict[str, np.ndarray]) -> dict[str, float]:
    """Indices of report 4.6.3 over ``[indices_from, duration]`` (samples 350..4200).

    ``J_tt``: leader's squared distance to its target; ``J_fpt``: followers'
    squared formation errors ``|p_L - p_F - p_d|^2``; ``J_u``: sum over every
    vehicle of ``|u(k) - u(k-1)|_1`` of the voltages.
    """
    k0 = round(sc.indices_from / T_S)
    sel = np.round(t / T_S).astype(int) >= k0
    lead = sc.vehicles[0]
    J_tt = float(np.sum(np.sum((pos[lead.name][sel] - lead.target) ** 2, axis=1)))
    J_fpt = 0.0
    for v in sc.vehicles[1:]:
        e = pos[v.leader][sel] - pos[v.name][sel] - v.offset
        J_fpt += float(np.sum(e ** 2))
    J_u = 0.0
    for u in volts.values():
        du = np.abs(np.diff(u, axis=0)).sum(axis=1)
        J_u += float(du[sel[1:len(du) + 1]].sum())
    return {"J_tt": J_tt, "J_fpt": J_fpt, "J_u": J_u}


def safety_report(sc: Scenario, pos: dict[str, np.ndarray], spheres: bool = False
                  ) -> dict[str, Any]:
    """Minimum distances and collision counts of a trajectory (module docstring)."""
    names = list(pos)
    min_obs = np.inf
    obs_hits = 0
    for n in names:
        P = pos[n]
        for o in sc.obstacles:
            if spheres:
                c, r = o.sphere
                d = np.linalg.norm(P - c, axis=1) - r
            else:
                # Only samples near the tetrahedron need the exact projection.
                c = o.tetra.centroid
                rad = float(np.max(np.linalg.norm(o.tetra.vertices - c, axis=1)))
                rough = np.linalg.norm(P - c, axis=1) - rad
                d = rough.copy()
                near = np.nonzero(rough < 2.0)[0]
                for i in near:
                    d[i] = point_tetra_distance(P[i], o.tetra)
            min_obs = min(min_obs, float(d.min()))
            obs_hits += int(np.sum(d < sc.body_radius))
    min_veh = np.inf
    veh_hits = 0
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            m = min(len(pos[a]), len(pos[b]))
            d = np.linalg.norm(pos[a][:m] - pos[b][:m], axis=1)
            min_veh = min(min_veh, float(d.min()))
            veh_hits += int(np.sum(d < 2 * sc.body_radius))
    return {"min_distance_obstacles": min_obs,
            "min_distance_vehicles": None if not np.isfinite(min_veh) else min_veh,
            "collisions": obs_hits + veh_hits, "collision_samples_obstacles": obs_hits,
            "collision_samples_vehicles": veh_hits}
