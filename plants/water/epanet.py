"""Import EPANET networks (``.inp``) into the mass-balance model of :mod:`plants.water.network`.

EPANET files are read by WNTR (``wntr.network.WaterNetworkModel``, which converts
everything to SI units) and, on request, skeletonized by ``wntr.morph.skeletonize``
(branch trimming, series and parallel pipe merging of the pipes up to a diameter).
:func:`network_from_wntr` then maps the hydraulic model onto the flow model of the
MPC, element by element:

=====================  =====================================================================
EPANET                 paracoord-water/1
=====================  =====================================================================
tank                   :class:`~plants.water.network.Tank`: volumes at the minimum, maximum
                       and initial levels (cylinder of the tank's diameter, ``MinVol`` as
                       EPANET uses it, or the volume curve); safety volume
                       ``v_min + safety_fraction (v_max - v_min)``
reservoir              :class:`~plants.water.network.Source`: capacity = sum of the flow
                       limits of the links leaving it; price ``water_price`` per m3
junction               :class:`~plants.water.network.ComplexNode`, plus one
                       :class:`~plants.water.network.Demand` per demand category with a
                       positive base demand
pump                   actuator ``kind="pump"``, ``q_min = 0``; ``q_max`` where the pump
                       curve (times the base speed) reaches zero head; energy per m3 from
                       the head and efficiency at half that flow; tariff from ``[ENERGY]``
valve                  actuator ``kind="valve"``; PRV, PSV, FCV one-way (``q_min = 0``),
                       PBV, TCV, GPV two-way; ``q_max`` from the diameter and
                       ``max_velocity`` (an FCV also by its flow setting)
pipe                   actuator ``kind="pipe"`` (no energy cost), two-way
                       ``q_min = -q_max`` (one-way with a check valve), ``q_max`` =
                       ``max_velocity`` times the cross-section
=====================  =====================================================================

Links at a reservoir are oriented out of it (``q_min = 0``: a source only supplies);
one-way links into a reservoir and links between two reservoirs are dropped.

Patterns: EPANET patterns are step functions of ``pattern_timestep`` seconds starting
at ``pattern_start``; each is averaged over every hour from EPANET time 0 (hour 0 of
the model) and kept for one *cycle*: the smallest whole number of hours holding whole
pattern periods (``pattern_hours`` overrides it). Demand patterns are normalized to
mean 1 and the mean goes into :attr:`Demand.mean`, so ``mean * pattern`` is EPANET's
``base demand * demand multiplier * pattern`` hour by hour.

Everything the flow model cannot represent (heads, pump curves beyond two numbers,
controls and rules, pressure settings, emitters, ...) is listed once in the
:class:`ImportReport`; nothing is dropped silently.

What EPANET refuses and WNTR reads silently is refused too, naming the section, line
and ID (:func:`check_inp_sections`): duplicate IDs, negative tank levels or diameters,
tanks of diameter 0, a pattern timestep of 0. So are files without a network (empty,
or no junctions, tanks or reservoirs) and imports that drop every node.

Defaults (all in :class:`ImportOptions`, all overridable):

- ``max_velocity`` = :data:`DEFAULT_MAX_VELOCITY` m/s;
- ``water_price`` = :data:`DEFAULT_WATER_PRICE` per m3 (every reservoir);
- energy price: EPANET's pump or global price when it is positive, else
  :data:`DEFAULT_ENERGY_PRICE` per kWh (or ``energy_price`` for every pump);
- energy pattern: EPANET's pump or global energy pattern, else
  :data:`DEFAULT_TARIFF_PATTERN` (night 0.5, day 1.0);
- efficiency: EPANET's pump efficiency curve or global efficiency (75 % when the file
  gives none);
- ``safety_fraction`` = :data:`DEFAULT_SAFETY_FRACTION`.

Units as everywhere in :mod:`plants.water`: m3, m3/h, hours; prices per m3, except
the energy price, which is per kWh (:attr:`Actuator.energy` is in kWh per m3).
"""

from __future__ import annotations

import contextlib
import math
import tempfile
import warnings
from collections.abc import Iterable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from plants.water.epanet_math import (
    SECONDS_PER_HOUR,
    flow_limit,
    hourly_pattern,
    pattern_cycle_hours,
    pump_curve_flow_head,
    tank_volume,
)
from plants.water.epanet_report import ImportReport, ReportItem, report_unrepresented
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
from plants.water.supply import check_supply

__all__ = [
    "DEFAULT_EFFICIENCY",
    "DEFAULT_ENERGY_PRICE",
    "DEFAULT_MAX_VELOCITY",
    "DEFAULT_SAFETY_FRACTION",
    "DEFAULT_TARIFF_PATTERN",
    "DEFAULT_WATER_PRICE",
    "EpanetImportError",
    "ImportOptions",
    "ImportReport",
    "ReportItem",
    "check_import",
    "check_inp_sections",
    "import_inp",
    "network_from_wntr",
    "read_inp",
    "skeletonize",
]

#: Largest flow velocity in pipes and valves (m/s): the flow limit of a link is this
#: velocity times its cross-section. 2 m/s is a common design limit in distribution.
DEFAULT_MAX_VELOCITY = 2.0
#: Water price per m3 taken from any reservoir (currency units per m3).
DEFAULT_WATER_PRICE = 0.1
#: Electricity price per kWh when the file gives none (or 0).
DEFAULT_ENERGY_PRICE = 0.1
#: Hourly factors on the energy price when the file gives no energy pattern: a
#: two-period tariff, 0.5 from 22:00 to 07:00 and 1.0 from 07:00 to 22:00.
DEFAULT_TARIFF_PATTERN: tuple[float, ...] = tuple([0.5] * 7 + [1.0] * 15 + [0.5] * 2)
#: Pump efficiency when the file gives none (EPANET's own default).
DEFAULT_EFFICIENCY = 0.75
#: Safety volume as a fraction of ``[v_min, v_max]`` above ``v_min``.
DEFAULT_SAFETY_FRACTION = 0.2
#: Longest resampled pattern (hours) accepted without ``pattern_hours``.
MAX_PATTERN_HOURS = 24 * 366

#: Water density (kg/m3) times gravity (m/s2), and J per kWh: energy = RHO_G H / eta J/m3.
RHO_G = 1000.0 * 9.81
J_PER_KWH = 3.6e6
#: Link kinds whose EPANET valve type lets flow pass in one direction only.
ONE_WAY_VALVES = ("PRV", "PSV", "FCV")


class EpanetImportError(NetworkError):
    """An EPANET file that cannot be read or imported; the message names file or element."""


# --------------------------------------------------------------------------- options


@dataclass(frozen=True)
class ImportOptions:
    """Settings of an EPANET import (defaults: the module docstring).

    Attributes
    ----------
    max_velocity : float
        Largest velocity in pipes and valves (m/s), > 0.
    water_price : float
        Water price per m3 of every reservoir, >= 0.
    energy_price : float or None
        Electricity price per kWh of every pump; ``None``: the file's price where it
        is positive, else :data:`DEFAULT_ENERGY_PRICE`.
    efficiency : float or None
        Pump efficiency in ``(0, 1]`` for every pump; ``None``: the file's.
    safety_fraction : float
        Safety volume as a fraction of the tank's range, in ``[0, 1]``.
    skeletonize : float or None
        Pipe diameter threshold (m) for ``wntr.morph.skeletonize``; ``None``: no
        skeletonization.
    pattern_hours : int or None
        Length (hours) of every resampled EPANET pattern (demand and energy patterns);
        ``None``: each pattern's cycle. The default tariff pattern stays 24 h.
    keep_closed : bool
        Keep pipes and valves that are closed in the file and that no control or rule
        opens (by default they are dropped: the utility keeps them shut).
    min_diameter : float or None
        Pipes and valves thinner than this (m) get this diameter for their flow limit.
        Design problems ship candidate pipes with a placeholder diameter (Anytown's six
        new pipes have 0.0001 in) that the flow model would take literally.
    name : str or None
        Network name; default the file's stem.
    """

    max_velocity: float = DEFAULT_MAX_VELOCITY
    water_price: float = DEFAULT_WATER_PRICE
    energy_price: float | None = None
    efficiency: float | None = None
    safety_fraction: float = DEFAULT_SAFETY_FRACTION
    skeletonize: float | None = None
    pattern_hours: int | None = None
    keep_closed: bool = False
    min_diameter: float | None = None
    name: str | None = None

    def __post_init__(self) -> None:
        def bad(field_name: str, detail: str) -> EpanetImportError:
            value = getattr(self, field_name)
            return EpanetImportError(f"option {field_name!r} = {value!r}: {detail}")

        if not (math.isfinite(self.max_velocity) and self.max_velocity > 0):
            raise bad("max_velocity", "must be a finite number > 0 (m/s)")
        if not (math.isfinite(self.water_price) and self.water_price >= 0):
            raise bad("water_price", "must be a finite number >= 0 (per m3)")
        if self.energy_price is not None and not (
            math.isfinite(self.energy_price) and self.energy_price >= 0
        ):
            raise bad("energy_price", "must be a finite number >= 0 (per kWh)")
        if self.efficiency is not None and not 0 < self.efficiency <= 1:
            raise bad("efficiency", "must be in (0, 1]")
        if not 0 <= self.safety_fraction <= 1:
            raise bad("safety_fraction", "must be in [0, 1]")
        if self.skeletonize is not None and not (
            math.isfinite(self.skeletonize) and self.skeletonize > 0
        ):
            raise bad("skeletonize", "must be a pipe diameter > 0 (m)")
        if self.min_diameter is not None and not (
            math.isfinite(self.min_diameter) and self.min_diameter > 0
        ):
            raise bad("min_diameter", "must be a diameter > 0 (m)")
        if self.pattern_hours is not None and not (
            isinstance(self.pattern_hours, int) and self.pattern_hours >= 1
        ):
            raise bad("pattern_hours", "must be an integer >= 1 (hours)")


# ------------------------------------------------------------------------ reading


def read_inp(path: str | Path) -> tuple[Any, list[str]]:
    """Read an EPANET file with WNTR.

    Before WNTR's model is used, the file's lines are checked for what EPANET refuses
    and WNTR lets through (:func:`check_inp_sections`): duplicate IDs (EPANET error
    215), negative tank dimensions (error 209), tanks of diameter 0 and a pattern
    timestep of 0.

    Parameters
    ----------
    path : str or Path
        The ``.inp`` file.

    Returns
    -------
    wn : wntr.network.WaterNetworkModel
        The model (SI units).
    warnings : list of str
        Warnings WNTR raised while reading.

    Raises
    ------
    EpanetImportError
        Missing, empty or non-regular file, or a file WNTR cannot parse or EPANET would
        refuse; the message names the file and, where known, the section, line and ID.
    """
    import wntr

    from plants.water.network_source import input_file_problem

    p = Path(path)
    problem = input_file_problem(p)
    if problem is not None:
        raise EpanetImportError(f"{p}: {problem}")
    # what wntr.network.WaterNetworkModel(path) does, keeping the reader: its sections
    # hold every line with its number, also when parsing fails half-way
    wn = wntr.network.WaterNetworkModel()
    reader = wntr.epanet.InpFile()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            reader.read(str(p), wn=wn)
        except Exception as exc:  # WNTR raises many types for malformed files
            # a duplicate ID or a bad tank line often makes WNTR fail further on: name
            # the cause rather than its consequence
            try:
                check_inp_sections(reader.sections)
            except EpanetImportError as cause:
                raise EpanetImportError(f"{p}: {cause}") from exc
            raise EpanetImportError(
                f"{p}: not a readable EPANET file: {_read_failure(p, reader, exc)}"
            ) from exc
    wn._inpfile = reader  # as wntr.network.io.read_inpfile leaves it
    try:
        check_inp_sections(reader.sections)
    except EpanetImportError as exc:
        raise EpanetImportError(f"{p}: {exc}") from exc
    return wn, _warning_texts(caught)


#: Sections whose entries share EPANET's node ID space, and the link ID space.
_NODE_SECTIONS = {"[JUNCTIONS]": "junction", "[RESERVOIRS]": "reservoir", "[TANKS]": "tank"}
_LINK_SECTIONS = {"[PIPES]": "pipe", "[PUMPS]": "pump", "[VALVES]": "valve"}
#: [TANKS] fields that EPANET requires to be >= 0 (error 209), by position.
_TANK_FIELDS = {2: "initial level", 3: "minimum level", 4: "maximum level", 5: "diameter",
                6: "minimum volume"}


def check_inp_sections(sections: dict[str, list[tuple[int, str]]]) -> None:
    """Refuse what EPANET refuses, or reads differently, and WNTR reads silently.

    - duplicate IDs among the nodes (junctions, reservoirs, tanks) or among the links
      (pipes, pumps, valves): EPANET error 215; WNTR keeps the last entry;
    - a negative tank level, diameter or minimum volume: EPANET error 209; the cylinder
      volume squares the diameter, so a negative one would pass as positive;
    - a tank of diameter 0: EPANET makes it a fixed-level reservoir, which the flow
      model would take for a tank that holds nothing;
    - a ``[TIMES] Pattern Timestep`` of 0 or less: WNTR makes it 1 s, which averages every
      pattern to a constant (EPANET silently takes 1:00 instead).

    Parameters
    ----------
    sections : dict
        Section name (``"[TANKS]"``) to ``(line number, line)`` pairs, as
        ``wntr.epanet.InpFile.sections`` holds them.

    Raises
    ------
    EpanetImportError
        The first problem, naming the section, the line and the ID.
    """
    for group in (_NODE_SECTIONS, _LINK_SECTIONS):
        first: dict[str, tuple[str, int]] = {}
        for section, kind in group.items():
            for lnum, words in _entries(sections, section):
                name = words[0]
                if name in first:
                    other, other_line = first[name]
                    raise EpanetImportError(
                        f"{section} line {lnum}: duplicate ID {name!r} (the {other} at line "
                        f"{other_line} has it; EPANET error 215)"
                    )
                first[name] = (kind, lnum)
    for lnum, words in _entries(sections, "[TANKS]"):
        for index, what in _TANK_FIELDS.items():
            if index >= len(words):
                break  # too few fields: WNTR's own error names the line
            try:
                value = float(words[index])
            except ValueError:
                break
            if value < 0:
                detail = f"{what} {words[index]} is negative (EPANET error 209)"
            elif index == 5 and value == 0:
                detail = (
                    "diameter 0 (EPANET makes it a reservoir of fixed level; here it would "
                    "hold no water): give its diameter, or list it under [RESERVOIRS]"
                )
            else:
                continue
            raise EpanetImportError(f"[TANKS] line {lnum}: tank {words[0]!r}: {detail}")
    for lnum, words in _entries(sections, "[TIMES]"):
        if len(words) >= 3 and [w.upper() for w in words[:2]] == ["PATTERN", "TIMESTEP"]:
            seconds = _time_seconds(words[2])
            if seconds is not None and seconds <= 0:
                raise EpanetImportError(
                    f"[TIMES] line {lnum}: Pattern Timestep {words[2]} must be positive"
                )


def _entries(
    sections: dict[str, list[tuple[int, str]]], section: str
) -> Iterable[tuple[int, list[str]]]:
    """The ``(line number, fields)`` of a section's entries (comments cut off)."""
    for lnum, line in sections.get(section, []):
        words = line.split(";", 1)[0].split()
        if words:
            yield lnum, words


def _time_seconds(text: str) -> float | None:
    """A ``[TIMES]`` value in seconds as WNTR reads it (hours, or ``H:MM[:SS]``); ``None``
    if WNTR could not read it either (its own error then names the line)."""
    try:
        return float(text) * SECONDS_PER_HOUR
    except ValueError:
        pass
    try:
        from wntr.epanet.io import _str_time_to_sec  # the parser WNTR's reader uses

        return float(_str_time_to_sec(text))
    except Exception:  # a WNTR without that helper, or a value it cannot read either
        return None


#: Sections of keywords and values rather than elements with IDs.
_KEYWORD_SECTIONS = ("[OPTIONS]", "[TIMES]", "[REPORT]", "[ENERGY]", "[REACTIONS]")


def _read_failure(path: Path, reader: Any, exc: BaseException) -> str:
    """What went wrong where, for an exception of WNTR's reader.

    WNTR wraps its own errors (which name the line) in a generic "error 200", and lets
    other exceptions through bare (``KeyError: '9'``): the section and line come from
    the traceback's innermost frame of one of the reader's ``_read_<section>`` methods,
    which loop over ``(lnum, line)``.
    """
    from wntr.epanet.exceptions import EpanetException

    inner: BaseException = exc
    if isinstance(exc, EpanetException) and exc.__cause__ is not None:
        inner = exc.__cause__
    where = ""
    tb = inner.__traceback__
    while tb is not None:
        frame = tb.tb_frame
        if frame.f_code.co_name.startswith("_read_") and frame.f_locals.get("self") is reader:
            section = "[" + frame.f_code.co_name.removeprefix("_read_").upper() + "]"
            lnum, line = frame.f_locals.get("lnum"), frame.f_locals.get("line")
            where = section if section in reader.sections else ""
            if isinstance(lnum, int) and isinstance(line, str):
                text = " ".join(line.split(";", 1)[0].split())
                where = f"{where} line {lnum} ({text[:60]!r})".lstrip()
        tb = tb.tb_next
    if isinstance(inner, EpanetException):
        # its message names the line already; str() of its KeyError kind adds quotes
        what = " ".join(str(inner.args[0] if inner.args else inner).split())
        where = where.split(" line ")[0]
    elif reader.flow_units is None and isinstance(inner, AttributeError):
        # WNTR converts every value from the flow units of [OPTIONS] Units; without
        # them it fails on the first number (EPANET would assume GPM)
        what = "the file gives no flow units: add 'Units GPM' (or LPS, CMH, ...) to [OPTIONS]"
        if not _has_end(path):
            what += "; it also has no [END] line: is it cut short?"
    elif isinstance(inner, KeyError) and where.startswith(_KEYWORD_SECTIONS):
        # a keyword WNTR looks up in an enumeration (Units FOO)
        what = f"unknown value {inner.args[0]!r}" if inner.args else "unknown value"
    elif isinstance(inner, KeyError):
        what = f"ID {inner.args[0]!r} is not defined in the file" if inner.args else "unknown ID"
    elif isinstance(inner, IndexError):
        what = "too few fields"
    else:
        what = str(inner) or type(inner).__name__
    return f"{where}: {what}" if where else what


def _has_end(path: Path) -> bool:
    with path.open(encoding="utf-8", errors="replace") as fh:
        return any(line.strip().upper().startswith("[END") for line in fh)


def _warning_texts(caught: Iterable[warnings.WarningMessage]) -> list[str]:
    return list(dict.fromkeys(str(w.message) for w in caught))


def skeletonize(wn: Any, diameter: float) -> tuple[Any, list[str]]:
    """``wntr.morph.skeletonize`` of ``wn`` for pipes up to ``diameter`` (m).

    WNTR runs one EPANET hydraulic simulation to merge pipes; its scratch files go to a
    temporary directory, not to the working directory.

    Returns
    -------
    wn : wntr.network.WaterNetworkModel
        A skeletonized copy.
    warnings : list of str
        Warnings WNTR raised.
    """
    import wntr

    with (
        tempfile.TemporaryDirectory(prefix="paracoord-skel-") as tmp,
        contextlib.chdir(tmp),
        warnings.catch_warnings(record=True) as caught,
    ):
        warnings.simplefilter("always")
        try:
            out = wntr.morph.skeletonize(wn, diameter, return_copy=True)
        except Exception as exc:
            raise EpanetImportError(f"skeletonization at {diameter:g} m failed: {exc}") from exc
    return out, _warning_texts(caught)


def import_inp(
    path: str | Path, options: ImportOptions | None = None, validate: bool = True
) -> tuple[Network, ImportReport]:
    """Read, optionally skeletonize, and convert an EPANET file.

    Parameters
    ----------
    path : str or Path
        The ``.inp`` file.
    options : ImportOptions, optional
        Import settings; default :class:`ImportOptions()`.
    validate : bool
        Run :func:`~plants.water.network.validate_network` and the import checks.

    Returns
    -------
    network : Network
    report : ImportReport

    Raises
    ------
    EpanetImportError
        Unreadable file, or an imported network that fails validation (the message
        names the element).
    """
    opts = options or ImportOptions()
    wn, read_warnings = read_inp(path)
    if opts.name is None:
        opts = replace(opts, name=Path(path).stem)
    net, report = network_from_wntr(wn, opts, source=str(path), validate=validate)
    report.warnings = list(dict.fromkeys(read_warnings + report.warnings))
    return net, report


# ----------------------------------------------------------------------- conversion


def _counts(wn: Any) -> dict[str, int]:
    return {
        "junctions": wn.num_junctions,
        "tanks": wn.num_tanks,
        "reservoirs": wn.num_reservoirs,
        "pipes": wn.num_pipes,
        "pumps": wn.num_pumps,
        "valves": wn.num_valves,
        "patterns": wn.num_patterns,
        "curves": wn.num_curves,
        "controls": len(wn.control_name_list),
    }


def network_from_wntr(
    wn: Any,
    options: ImportOptions | None = None,
    source: str | None = None,
    validate: bool = True,
) -> tuple[Network, ImportReport]:
    """Convert a WNTR ``WaterNetworkModel`` into a :class:`~plants.water.network.Network`.

    Parameters
    ----------
    wn : wntr.network.WaterNetworkModel
        The hydraulic model (not modified; skeletonization works on a copy).
    options : ImportOptions, optional
        Import settings.
    source : str, optional
        Name of the origin for the report and the description.
    validate : bool
        Run :func:`~plants.water.network.validate_network` and the import checks.

    Returns
    -------
    network : Network
    report : ImportReport

    Raises
    ------
    EpanetImportError
        If the result fails validation; the message names the element.
    """
    opts = options or ImportOptions()
    label = source or getattr(wn, "name", None) or "model"
    if wn.num_nodes == 0:
        # WNTR reads a blank file, or one with only [TITLE] or [END], as an empty model
        raise EpanetImportError(f"{label}: no junctions, tanks or reservoirs: nothing to import")
    report = ImportReport(source=label, epanet=_counts(wn))
    if opts.skeletonize is not None:
        wn, skel_warnings = skeletonize(wn, opts.skeletonize)
        report.skeletonized = _counts(wn)
        report.warnings += skel_warnings
    builder = _Builder(wn, opts, report)
    net = builder.build(name=opts.name or Path(label).stem, description=_description(label, opts))
    if validate:
        try:
            check_import(net)
        except EpanetImportError as exc:
            raise EpanetImportError(_with_hint(str(exc), opts)) from exc
    return net, report


def _with_hint(message: str, opts: ImportOptions) -> str:
    """An import error in EPANET's words, with what the user can change."""
    text = message.replace("complex node ", "junction ", 1)
    if "mass balance infeasible" in text or "flow limits deliver" in text:
        return (
            f"{text} (flow limits: pipe and valve diameters at max velocity "
            f"{opts.max_velocity:g} m/s; raise max_velocity / --max-velocity, or set "
            "min_diameter / --min-diameter for placeholder pipes)"
        )
    if "reachable" in text:
        return f"{text} (the flow model needs a reservoir that can feed every demand and tank)"
    return text


def _description(label: str, opts: ImportOptions) -> str:
    skel = f", skeletonized at {opts.skeletonize:g} m" if opts.skeletonize is not None else ""
    return (
        f"imported from EPANET file {Path(label).name}{skel} by plants.water.epanet "
        f"(max velocity {opts.max_velocity:g} m/s, water price {opts.water_price:g} per m3)"
    )


def check_import(net: Network) -> None:
    """Validate an imported network, with the checks an EPANET import needs first.

    Before :func:`~plants.water.network.validate_network`: the network has a node (all
    can have been dropped as idle; the partition of no nodes would fail later with an
    obscure message), and every tank has a link that can bring water in
    (else ``tank 'T' has no inflow``); after it, every hour's demand
    can pass the flow limits (:func:`~plants.water.supply.check_supply`, a max-flow
    check that names the bottleneck links). Errors name the element.

    Raises
    ------
    EpanetImportError
    """
    if not net.node_ids():
        raise EpanetImportError(
            "nothing left to import: no tanks, and every reservoir and junction was dropped "
            "as idle (no link leaves a reservoir, or no junction connects to a reservoir, "
            "tank or demand)"
        )
    can_fill: set[str] = set()
    for a in net.actuators:
        if a.q_max > 0:
            can_fill.add(a.to_node)
        if a.q_min < 0:
            can_fill.add(a.from_node)
    for t in net.tanks:
        if t.id not in can_fill:
            raise EpanetImportError(
                f"tank {t.id!r} has no inflow: no link can carry water into it"
            )
    try:
        validate_network(net)
        check_supply(net)
    except NetworkError as exc:
        raise EpanetImportError(str(exc)) from exc


class _Builder:
    """One conversion (state shared by the element mappers)."""

    def __init__(self, wn: Any, opts: ImportOptions, report: ImportReport) -> None:
        self.wn = wn
        self.opts = opts
        self.report = report
        self.time = wn.options.time
        self.reservoirs = set(wn.reservoir_name_list)
        self.tariffs: dict[str, tuple[float, ...]] = {}
        self.patterns: dict[str, tuple[float, ...]] = {}
        self._hourly: dict[str | None, np.ndarray] = {}
        self.defaults_used: set[str] = set()
        self.kept_links: set[str] = set()

    # -- patterns ----------------------------------------------------------------
    def hourly(self, name: str | None) -> np.ndarray:
        """Resampled pattern ``name`` (``None``: constant 1)."""
        if name not in self._hourly:
            if name is None:
                self._hourly[name] = np.ones(self.opts.pattern_hours or 1)
            else:
                pat = self.wn.get_pattern(name)
                step = float(self.time.pattern_timestep)
                hours = self.opts.pattern_hours or pattern_cycle_hours(len(pat.multipliers), step)
                if hours > MAX_PATTERN_HOURS:
                    raise EpanetImportError(
                        f"pattern {name!r}: its cycle is {hours} h; give pattern_hours "
                        "(--horizon-pattern) to cut it"
                    )
                self._hourly[name] = hourly_pattern(
                    pat.multipliers, step, float(self.time.pattern_start), hours
                )
        return self._hourly[name]

    # -- elements ----------------------------------------------------------------
    def build(self, name: str, description: str) -> Network:
        rep = self.report
        links = self._links()
        tanks = self._tanks()
        sources = self._sources(links)
        supply = {t.id for t in tanks} | {s.id for s in sources}
        dropped_nodes = self._dead_nodes(links, supply)
        complex_nodes, demands = self._junctions(dropped_nodes)
        # an actuator needs its end nodes in the network
        kept = supply | {c.id for c in complex_nodes}
        lost = [a.id for a in links if a.from_node not in kept or a.to_node not in kept]
        rep.add("links at removed nodes", lost, "dropped with their end node")
        actuators = tuple(a for a in links if a.from_node in kept and a.to_node in kept)
        report_unrepresented(self.wn, self.report, self.kept_links)
        rep.defaults = sorted(self.defaults_used)
        kinds = [a.kind for a in actuators]
        rep.network = {
            "tanks": len(tanks),
            "sources": len(sources),
            "complex nodes": len(complex_nodes),
            "demands": len(demands),
            "pipes": kinds.count("pipe"),
            "pumps": kinds.count("pump"),
            "valves": kinds.count("valve"),
        }
        return Network(
            name=name,
            tanks=tuple(tanks),
            actuators=actuators,
            sources=tuple(sources),
            complex_nodes=tuple(complex_nodes),
            demands=tuple(demands),
            tariffs=dict(self.tariffs),
            patterns=dict(self.patterns),
            description=description,
        )

    def _dead_nodes(self, links: list[Actuator], supply: set[str]) -> set[str]:
        """Junctions in parts of the imported graph with no source, no tank and no demand.

        Such a part adds only balance rows ``0 = 0`` to the QP (rank-deficient equality
        constraints), so it is dropped; parts are taken after links were dropped.
        """
        junctions = list(self.wn.junction_name_list)
        adj: dict[str, set[str]] = {n: set() for n in junctions} | {n: set() for n in supply}
        for a in links:
            if a.from_node in adj and a.to_node in adj:
                adj[a.from_node].add(a.to_node)
                adj[a.to_node].add(a.from_node)
        seen: set[str] = set()
        dead: list[str] = []
        for start in junctions:
            if start in seen:
                continue
            part, stack = [start], [start]
            seen.add(start)
            while stack:
                for nxt in adj[stack.pop()]:
                    if nxt not in seen:
                        seen.add(nxt)
                        part.append(nxt)
                        stack.append(nxt)
            if not any(n in supply or self._has_demand(n) for n in part):
                dead += part
        self.report.add(
            "idle parts",
            dead,
            "junctions in parts of the network without reservoir, tank or demand: dropped",
        )
        return set(dead)

    def _has_demand(self, junction: str) -> bool:
        node = self.wn.get_node(junction)
        return any(ts.base_value != 0 for ts in node.demand_timeseries_list)

    def _tanks(self) -> list[Tank]:
        out = []
        clipped = []
        curve_tanks = []
        frac = self.opts.safety_fraction
        for name, t in self.wn.tanks():
            v_min, v_max = tank_volume(t, t.min_level), tank_volume(t, t.max_level)
            v0 = tank_volume(t, t.init_level)
            if t.vol_curve is not None:
                curve_tanks.append(name)
            if v_max < v_min:
                raise EpanetImportError(
                    f"tank {name!r}: volume at the maximum level {v_max:g} m3 is below the "
                    f"volume at the minimum level {v_min:g} m3"
                )
            if not v_min <= v0 <= v_max:
                clipped.append(name)
                v0 = min(max(v0, v_min), v_max)
            out.append(
                Tank(
                    id=name,
                    v_min=v_min,
                    v_max=v_max,
                    v_safe=v_min + frac * (v_max - v_min),
                    v0=v0,
                )
            )
        if out:
            self.defaults_used.add(
                f"safety volume of every tank: v_min + {frac:g} (v_max - v_min)"
            )
        self.report.add(
            "initial tank levels", clipped, "outside [min, max] level: clipped to the range"
        )
        self.report.add("tank volume curves", curve_tanks, "used for the volume limits")
        return out

    def _junctions(self, dropped: set[str]) -> tuple[list[ComplexNode], list[Demand]]:
        mult = float(self.wn.options.hydraulic.demand_multiplier)
        default = self.wn.options.hydraulic.pattern
        known = set(self.wn.pattern_name_list)
        if default not in known:
            default = None
        nodes: list[ComplexNode] = []
        demands: list[Demand] = []
        negative: list[str] = []
        zero_pattern: list[str] = []
        neg_factor: list[str] = []
        for name, j in self.wn.junctions():
            if name in dropped:
                continue
            ids: list[str] = []
            # one demand point per pattern: categories with the same pattern add up
            # (skeletonization moves trimmed junctions' demands as extra categories)
            by_pattern: dict[str | None, float] = {}
            for ts in j.demand_timeseries_list:
                # EPANET: no pattern means the default pattern, else a constant 1
                pat = ts.pattern_name or default
                if pat not in known:
                    pat = None
                by_pattern[pat] = by_pattern.get(pat, 0.0) + float(ts.base_value)
            categories = [(p, b) for p, b in by_pattern.items() if b != 0]
            for k, (pat_name, base_value) in enumerate(categories):
                base = base_value * mult * SECONDS_PER_HOUR
                if base < 0:
                    negative.append(name)
                    continue
                hourly = self.hourly(pat_name)
                if np.any(hourly < 0):
                    neg_factor.append(pat_name or "")
                    hourly = np.maximum(hourly, 0.0)
                mean = float(hourly.mean())
                if mean <= 0:
                    zero_pattern.append(name)
                    continue
                pid = self._demand_pattern(pat_name, hourly / mean)
                did = f"demand:{name}" if k == 0 else f"demand:{name}:{k}"
                demands.append(Demand(id=did, node=name, mean=base * mean, pattern=pid))
                ids.append(did)
            nodes.append(ComplexNode(id=name, demands=tuple(ids)))
        rep = self.report
        rep.add("negative demands", negative, "inflows at junctions: dropped")
        rep.add("zero demand patterns", zero_pattern, "demands whose pattern is all 0: dropped")
        rep.add(
            "negative pattern factors", sorted(set(neg_factor)), "clipped to 0 in demand patterns"
        )
        return nodes, demands

    def _demand_pattern(self, name: str | None, values: np.ndarray) -> str:
        key = "constant" if name is None else name
        tup = tuple(float(v) for v in values)
        while key in self.patterns and self.patterns[key] != tup:
            key += "'"
        self.patterns[key] = tup
        return key

    # -- links -------------------------------------------------------------------
    def _links(self) -> list[Actuator]:
        wn, rep = self.wn, self.report
        controlled = _control_targets(wn)
        pumps, valves, pipes = [], [], []
        closed: list[str] = []
        into_reservoir: list[str] = []
        widened: list[str] = []
        v = self.opts.max_velocity
        for name, link in wn.links():
            kind = link.link_type  # 'Pipe', 'Pump', 'Valve'
            if (
                kind != "Pump"
                and str(link.initial_status) == "Closed"
                and name not in controlled
                and not self.opts.keep_closed
            ):
                closed.append(name)
                continue
            if kind == "Pump":
                act = self._pump(name, link)
                one_way = True
            elif kind == "Valve":
                vt = str(link.valve_type)
                one_way = vt in ONE_WAY_VALVES
                q_max = self._link_limit(name, link.diameter, widened)
                setting = float(link.initial_setting or 0.0) * SECONDS_PER_HOUR
                if vt == "FCV" and name not in controlled:
                    # a fixed flow setting is a flow limit; one that controls change is not
                    q_max = min(q_max, setting)
                act = Actuator(
                    id=f"valve:{name}",
                    from_node=link.start_node_name,
                    to_node=link.end_node_name,
                    q_min=0.0 if one_way else -q_max,
                    q_max=q_max,
                    kind="valve",
                )
            else:
                one_way = bool(link.check_valve)
                q_max = self._link_limit(name, link.diameter, widened)
                act = Actuator(
                    id=f"pipe:{name}",
                    from_node=link.start_node_name,
                    to_node=link.end_node_name,
                    q_min=0.0 if one_way else -q_max,
                    q_max=q_max,
                    kind="pipe",
                )
            act = self._orient(act, one_way, into_reservoir)
            if act is None:
                continue
            {"Pump": pumps, "Valve": valves}.get(kind, pipes).append(act)
            self.kept_links.add(name)
        if valves or pipes:
            self.defaults_used.add(
                f"flow limit of pipes and valves: max velocity {v:g} m/s times the cross-section"
            )
        rep.add(
            "closed links",
            closed,
            "pipes and valves closed in the file and opened by no control: dropped "
            "(keep_closed / --keep-closed keeps them)",
        )
        rep.add(
            "links into reservoirs",
            into_reservoir,
            "one-way links into a reservoir, or between two reservoirs: dropped "
            "(a source only supplies)",
        )
        rep.add(
            "thin links",
            widened,
            f"diameter below min_diameter = {self.opts.min_diameter} m: flow limit from "
            "min_diameter",
        )
        self._fill_power_pumps(pumps, pipes + valves)
        return pumps + valves + pipes

    def _link_limit(self, name: str, diameter: float, widened: list[str]) -> float:
        d_min = self.opts.min_diameter
        if d_min is not None and diameter < d_min:
            widened.append(name)
            diameter = d_min
        return flow_limit(diameter, self.opts.max_velocity)

    def _orient(self, act: Actuator, one_way: bool, lost: list[str]) -> Actuator | None:
        """Orient a link out of its reservoir (``q_min = 0``); ``None`` if it cannot supply."""
        res = self.reservoirs
        if act.from_node in res and act.to_node in res:
            lost.append(act.id)
            return None
        if act.to_node in res:
            if one_way:
                lost.append(act.id)
                return None
            act = replace(
                act, from_node=act.to_node, to_node=act.from_node, q_min=-act.q_max,
                q_max=-act.q_min,
            )
        if act.from_node in res and act.q_min < 0:
            act = replace(act, q_min=0.0)
        return act

    def _pump(self, name: str, pump: Any) -> Actuator:
        speed = float(pump.base_speed or 1.0)
        if pump.pump_type == "POWER":
            # A constant-power pump has no curve: its flow limit comes from the links at its
            # ends (filled in later) and its energy per m3 from the power at half that flow.
            q_max = float("nan")
            head = float("nan")
        else:
            try:
                q_s, head = pump_curve_flow_head(pump.get_pump_curve().points)
            except ValueError as exc:
                raise EpanetImportError(f"pump {name!r}: {exc}") from exc
            # affinity laws: flow scales with the speed, head with its square
            q_max = q_s * speed * SECONDS_PER_HOUR
            head *= speed**2
        eta = self._efficiency(pump, q_max / 2.0 / SECONDS_PER_HOUR)
        energy = RHO_G * head / (eta * J_PER_KWH) if math.isfinite(head) else float("nan")
        return Actuator(
            id=f"pump:{name}",
            from_node=pump.start_node_name,
            to_node=pump.end_node_name,
            q_min=0.0,
            q_max=q_max,
            kind="pump",
            tariff=self._tariff(pump),
            energy=energy,
        )

    def _fill_power_pumps(self, pumps: list[Actuator], others: list[Actuator]) -> None:
        largest: dict[str, float] = {}
        for a in others:
            for node in (a.from_node, a.to_node):
                largest[node] = max(largest.get(node, 0.0), a.q_max)
        filled = []
        for i, a in enumerate(pumps):
            if math.isfinite(a.q_max):
                continue
            pump = self.wn.get_link(a.id.removeprefix("pump:"))
            q_max = max(largest.get(a.from_node, 0.0), largest.get(a.to_node, 0.0))
            if q_max <= 0:
                raise EpanetImportError(
                    f"pump {pump.name!r}: a POWER pump needs a pipe or valve at one of its "
                    "ends to bound its flow"
                )
            power_kw = float(pump.power) / 1000.0  # WNTR keeps power in W
            pumps[i] = replace(a, q_max=q_max, energy=power_kw / (q_max / 2.0))
            filled.append(pump.name)
        self.report.add(
            "POWER pumps",
            filled,
            "flow limit = the largest limit of the links at their ends; energy per m3 = "
            "power / half that flow",
        )

    def _efficiency(self, pump: Any, q_op: float) -> float:
        if self.opts.efficiency is not None:
            return self.opts.efficiency
        # WNTR >= 1.3 names it efficiency_curve (efficiency is a deprecated alias)
        curve = getattr(pump, "efficiency_curve", None)
        if curve is not None and math.isfinite(q_op) and len(curve.points) > 0:
            pts = np.asarray(curve.points, dtype=float)
            eta = float(np.interp(q_op, pts[:, 0], pts[:, 1])) / 100.0
            if eta > 0:
                return min(eta, 1.0)
        glob = self.wn.options.energy.global_efficiency
        if glob is not None and glob > 0:
            return min(float(glob) / 100.0, 1.0)
        self.defaults_used.add(f"pump efficiency {DEFAULT_EFFICIENCY:g}")
        return DEFAULT_EFFICIENCY

    def _tariff(self, pump: Any) -> str:
        energy = self.wn.options.energy
        price = self.opts.energy_price
        if price is None:
            for candidate in (pump.energy_price, energy.global_price):
                if candidate is not None and candidate > 0:
                    price = float(candidate)
                    break
        if price is None:
            price = DEFAULT_ENERGY_PRICE
            self.defaults_used.add(
                f"energy price {DEFAULT_ENERGY_PRICE:g} per kWh (the file gives none)"
            )
        pattern = pump.energy_pattern or energy.global_pattern
        if pattern is not None and pattern in self.wn.pattern_name_list:
            factors = self.hourly(pattern)
            key = f"energy:{pattern}@{price:g}"
        else:
            factors = np.asarray(DEFAULT_TARIFF_PATTERN)
            key = f"energy:default@{price:g}"
            self.defaults_used.add(
                "energy pattern: night 0.5 (22:00-07:00), day 1.0 (the file gives none)"
            )
        self.tariffs.setdefault(key, tuple(float(price * f) for f in factors))
        return key

    # -- sources -----------------------------------------------------------------
    def _sources(self, links: list[Actuator]) -> list[Source]:
        out = []
        idle = []
        for name in self.wn.reservoir_name_list:
            cap = sum(a.q_max for a in links if a.from_node == name)
            if cap <= 0:
                idle.append(name)
                continue
            out.append(Source(id=name, capacity=cap, price=self.opts.water_price))
        if out:
            self.defaults_used.add(
                f"water price {self.opts.water_price:g} per m3 at every reservoir; capacity = "
                "sum of the flow limits of the links leaving it"
            )
        self.report.add("idle reservoirs", idle, "no link can leave them: dropped")
        return out



def _control_targets(wn: Any) -> set[str]:
    """Names of the links that some control or rule acts on."""
    out: set[str] = set()
    for name in wn.control_name_list:
        ctl = wn.get_control(name)
        actions = list(ctl.actions())
        actions += list(getattr(ctl, "_else_actions", []) or [])
        for act in actions:
            with contextlib.suppress(Exception):
                obj, _attr = act.target()
                out.add(obj.name)
    return out
