"""The schema of a UAV scenario file: every field's type and range, checked before use.

A scenario file (``paracoord uav simulate --scenario FILE``) is validated here
with pydantic before :func:`agents.uav.scenario.load` builds its obstacles and
planners, so that a mistyped or out-of-range field is one line naming it, not
a traceback from deep in the simulation or, worse, a run on nonsense (a
negative duration, a NaN radius, an obstacle scaled by a negative ``k``).
"""

from __future__ import annotations

import dataclasses
import re
import typing
from typing import Annotated, Any, Literal

from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    create_model,
    model_validator,
)

from agents.uav.hybrid import HybridParams
from agents.uav.potential import PotentialParams

__all__ = ["MAX_DURATION_S", "MAX_HORIZON", "MAX_VEHICLES", "ScenarioFile", "validate_scenario"]

#: Longest simulated run (s), of a file's ``duration`` and of ``--duration``: an hour of
#: flight, longer than a battery of the report's quadcopter lasts. A run keeps every sample
#: of its 14 steps per second (50 400 in an hour) and the formation simulates at a few times
#: real time, so much longer runs could not finish (1e9 s ran for ever).
MAX_DURATION_S = 3600.0
#: Largest hybrid MPC horizon ``N``: the report's is 10; at 30 every MIQP already stops at its
#: time limit, at 100 one planning step took 17 s and 400 MB (and 10**9 ran out of memory).
MAX_HORIZON = 30
#: Most vehicles of a scenario: the report flies 3; with 20 a lock-step run of the formation
#: is down to about real time (the planners' MIQPs grow with every neighbour), with 203 it
#: made no visible progress, and a --bus run starts one planner process per vehicle.
MAX_VEHICLES = 20

#: Characters of a vehicle name: it is a chunk of the bus topics (``uav/state/<name>``).
_NAME_CHARS = re.compile(r"^[A-Za-z0-9_.\-]+$")


def _name_chars(name: str) -> str:
    if not _NAME_CHARS.match(name):
        raise ValueError(f"use letters, digits, '_', '.' and '-' only (the name is part of "
                         f"the bus topics), got {name!r}")
    return name


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Name = Annotated[str, Field(min_length=1)]
VehicleName = Annotated[str, Field(min_length=1, max_length=64), AfterValidator(_name_chars)]


class _Section(BaseModel):
    # Strict: a number in quotes or a boolean for a count is a mistake in the file.
    model_config = ConfigDict(extra="forbid", strict=True)


def _section(params: type, ranges: dict[str, Any], doc: str, **extra: Any) -> type[_Section]:
    """A section with the fields, types and defaults of the dataclass ``params``, each
    number finite and in its range of ``ranges``, plus the ``extra`` fields."""
    hints = typing.get_type_hints(params)
    fields: dict[str, Any] = {}
    for f in dataclasses.fields(params):
        kind = Finite if hints[f.name] is float else hints[f.name]
        if f.name in ranges:
            kind = Annotated[kind, ranges[f.name]]
        fields[f.name] = (kind, f.default)
    return create_model(f"{params.__name__}Section", __base__=_Section, __doc__=doc,
                        **fields, **extra)


_GE0, _GT0 = Field(ge=0), Field(gt=0)

#: ``hybrid``: the fields of :class:`agents.uav.hybrid.HybridParams`.
HybridSection = _section(
    HybridParams,
    # alpha, beta: the abstract closed loop (49) of a vehicle, a stable first-order lag
    # (a negative or huge alpha overflowed and every MIQP ran into its time limit).
    {"alpha": Field(ge=0, lt=1), "beta": Field(gt=0, le=1),
     "N": Field(ge=1), "N_bin": _GE0, "delta": _GT0, "big_m": _GT0, "q_y": _GE0, "r": _GE0,
     "q_gamma": _GE0, "reg": _GE0, "rel_subopt": _GE0, "time_limit": _GE0},
    "``hybrid``: the fields of HybridParams, each in its range.")

#: ``potential``: Table 4 of the report (:class:`agents.uav.potential.PotentialParams`) and
#: the potential fields' ceiling ``z_max``.
PotentialSection = _section(
    PotentialParams, {"K_t": _GE0, "r_q": _GT0, "K_ca": _GE0, "K_oa": _GE0, "K_sav": _GE0},
    "``potential``: the fields of PotentialParams and z_max.", z_max=(Finite | None, None))


class VehicleEntry(_Section):
    """One quadcopter: the leader (first) has a target, a follower a leader and an offset."""

    name: VehicleName
    start: Point
    takeoff: NonNegative = 0.0
    target: Point | None = None
    leader: Name | None = None
    offset: Point | None = None


class ObstacleEntry(_Section):
    """A tetrahedron: first vertex ``corner``, the reference shape scaled by ``1 / k``."""

    corner: Point
    k: Positive
    sphere_radius: Positive = 2.5


class ScenarioFile(_Section):
    """A whole scenario file (see :mod:`agents.uav.scenario`)."""

    name: Name
    description: str = ""
    duration: Positive
    T_hyb: Positive
    hybrid: HybridSection  # type: ignore[valid-type]
    #: Fields of ``hybrid`` that the centralized planner sets otherwise.
    central: dict[str, Any] = Field(default_factory=dict)
    safety_grow: NonNegative = 0.75
    planner_margin: NonNegative = 0.0
    vehicle_radius: Positive
    body_radius: Positive
    neighbour_speed: NonNegative
    indices_from: NonNegative = 25.0
    potential: PotentialSection = Field(  # type: ignore[valid-type]
        default_factory=PotentialSection)
    follower_prediction: Literal["hold", "constant_velocity"] = "hold"
    central_formation: Literal["predicted", "reference"] = "predicted"
    vehicles: Annotated[list[VehicleEntry], Field(min_length=1, max_length=MAX_VEHICLES)]
    obstacles: list[ObstacleEntry]

    @model_validator(mode="after")
    def _times(self) -> ScenarioFile:
        if self.duration > MAX_DURATION_S:
            raise ValueError(f"duration ({self.duration:g} s) exceeds {MAX_DURATION_S:g} s, an "
                             "hour of flight (longer than a battery lasts; a run keeps every "
                             "sample of its 14 steps per second)")
        if self.T_hyb > self.duration:
            raise ValueError(f"T_hyb ({self.T_hyb:g} s) exceeds the duration "
                             f"({self.duration:g} s): not one planning period would end")
        if self.indices_from >= self.duration:
            raise ValueError(f"indices_from ({self.indices_from:g} s) is not before the end "
                             f"of the run (duration {self.duration:g} s): the indices of "
                             "report 4.6.3 would sum nothing")
        return self

    @model_validator(mode="after")
    def _binary_horizon(self) -> ScenarioFile:
        _check_horizon(self.hybrid.N, self.hybrid.N_bin, "hybrid")
        return self

    @model_validator(mode="after")
    def _central(self) -> ScenarioFile:
        try:
            merged = HybridSection.model_validate({**self.hybrid.model_dump(), **self.central})
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"])
            message = err["msg"].removeprefix("Value error, ")
            raise ValueError(f"central{'.' + where if where else ''}: {message}") from None
        # The centralized planner's horizons, as those of hybrid (its N_bin <= N was only
        # checked for hybrid, so central {"N_bin": 50} with N = 10 passed).
        _check_horizon(merged.N, merged.N_bin, "central")
        return self

    @model_validator(mode="after")
    def _ceiling(self) -> ScenarioFile:
        z_max = self.potential.z_max
        highest = max(v.start[2] for v in self.vehicles)
        if z_max is not None and not z_max > highest:
            raise ValueError(f"potential.z_max ({z_max:g}) must lie above every vehicle's "
                             f"start (the highest is at z = {highest:g})")
        return self

    @model_validator(mode="after")
    def _formation(self) -> ScenarioFile:
        names = [v.name for v in self.vehicles]
        if len(set(names)) < len(names):
            raise ValueError(f"vehicle names must differ, got {names}")
        leader, *followers = self.vehicles
        if leader.target is None or leader.leader is not None:
            raise ValueError(f"the first vehicle ({leader.name!r}) needs a target and no leader")
        for v in followers:
            if v.leader is None or v.offset is None:
                raise ValueError(f"vehicle {v.name!r} needs a leader and an offset")
            if v.leader == v.name or v.leader not in names:
                raise ValueError(f"vehicle {v.name!r}: leader {v.leader!r} is not another "
                                 "vehicle of the scenario")
            if v.target is not None:
                # A follower tracks its leader; its target would be silently ignored.
                raise ValueError(f"vehicle {v.name!r} follows {v.leader!r}: only the first "
                                 "vehicle has a target")
        # Every chain of leaders must end at the first vehicle (f1 -> f2 -> f1 never does).
        leader_of = {v.name: v.leader for v in followers}
        for v in followers:
            seen = [v.name]
            while (up := leader_of.get(seen[-1])) is not None:
                if up in seen:
                    cycle = " -> ".join(repr(n) for n in [*seen[seen.index(up):], up])
                    raise ValueError(f"vehicle {v.name!r}: its leaders go round in a cycle "
                                     f"({cycle}) and never reach {leader.name!r}")
                seen.append(up)
        return self


def _check_horizon(N: int, N_bin: int, section: str) -> None:
    """Refuse a horizon above :data:`MAX_HORIZON` or a binary horizon longer than it."""
    if N > MAX_HORIZON:
        raise ValueError(f"{section}.N ({N}) exceeds {MAX_HORIZON}: the report's horizon is "
                         "10, and the MIQPs grow with it (at 30 each already stops at its "
                         "time limit)")
    if N_bin > N:
        raise ValueError(f"{section}.N_bin ({N_bin}) exceeds the horizon {section}.N ({N})")


def validate_scenario(doc: Any, where: str) -> ScenarioFile:
    """The checked scenario document ``doc``, or :class:`ValueError` naming the first bad field.

    Parameters
    ----------
    doc : object
        The parsed JSON of a scenario file.
    where : str
        The file's name, for the message.
    """
    if not isinstance(doc, dict):
        raise ValueError(f"scenario {where!r}: a scenario file holds one JSON object")
    try:
        return ScenarioFile.model_validate(doc)
    except ValidationError as exc:
        err = exc.errors()[0]
        path = ".".join(str(p) for p in err["loc"])
        field = f"field '{path}': " if path else ""
        message = err["msg"].removeprefix("Value error, ")
        raise ValueError(f"scenario {where!r}: {field}{message}") from None
