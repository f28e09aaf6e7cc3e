"""The schema of a UAV scenario file: every field's type and range, checked before use.

A scenario file (``paracoord uav simulate --scenario FILE``) is validated here
with pydantic before :func:`agents.uav.scenario.load` builds its obstacles and
planners, so that a mistyped or out-of-range field is one line naming it, not
a traceback from deep in the simulation or, worse, a run on nonsense (a
negative duration, a NaN radius, an obstacle scaled by a negative ``k``).
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, create_model, model_validator

from agents.uav.hybrid import HybridParams
from agents.uav.potential import PotentialParams

__all__ = ["ScenarioFile", "validate_scenario"]

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
Point = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Name = Annotated[str, Field(min_length=1)]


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
    {"N": Field(ge=1), "N_bin": _GE0, "delta": _GT0, "big_m": _GT0, "q_y": _GE0, "r": _GE0,
     "q_gamma": _GE0, "reg": _GE0, "rel_subopt": _GE0, "time_limit": _GE0},
    "``hybrid``: the fields of HybridParams, each in its range.")

#: ``potential``: Table 4 of the report (:class:`agents.uav.potential.PotentialParams`) and
#: the potential fields' ceiling ``z_max``.
PotentialSection = _section(
    PotentialParams, {"K_t": _GE0, "r_q": _GT0, "K_ca": _GE0, "K_oa": _GE0, "K_sav": _GE0},
    "``potential``: the fields of PotentialParams and z_max.", z_max=(Finite | None, None))


class VehicleEntry(_Section):
    """One quadcopter: the leader (first) has a target, a follower a leader and an offset."""

    name: Name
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
    vehicles: Annotated[list[VehicleEntry], Field(min_length=1)]
    obstacles: list[ObstacleEntry]

    @model_validator(mode="after")
    def _binary_horizon(self) -> ScenarioFile:
        if self.hybrid.N_bin > self.hybrid.N:
            raise ValueError(f"hybrid.N_bin ({self.hybrid.N_bin}) exceeds the horizon "
                             f"hybrid.N ({self.hybrid.N})")
        return self

    @model_validator(mode="after")
    def _central(self) -> ScenarioFile:
        try:
            HybridSection.model_validate({**self.hybrid.model_dump(), **self.central})
        except ValidationError as exc:
            err = exc.errors()[0]
            where = ".".join(str(p) for p in err["loc"])
            message = err["msg"].removeprefix("Value error, ")
            raise ValueError(f"central{'.' + where if where else ''}: {message}") from None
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
        return self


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
