"""The report's simulation examples (sections 2.6.2 and 3.6.3) as components, and their designs.

Section 2.6.2 gives ``p_1 = 0.7`` at ``t = 0``, ``p_1 = 0.1, p_2 = 0.6`` at 49 s
(steady-state infeasible) and ``p_1 = 0.4, p_2 = 0.7`` at 98 s, from rest. It
does not give ``p_2(0)``, ``p_3`` or ``p_4``: we use ``p_2(0) = 0.7`` (the
text says ``p_2`` "is decreased to 0.6" at 49 s and the configuration is
"again" feasible at 98 s) and ``p_3 = p_4 = 0`` ("masses #3 and #4 track a
constant reference"). Section 3.6.3 gives only ``p(0) = [0.65, 0.8, 0, 0.2]``,
that ``p_2`` is out of ``R`` on ``[0, 45]`` and that ``p`` is infeasible for
masses 1 and 2 on ``86 < t < 144.5``; the other values below are our choice,
with steps on masses 3 and 4 so that the faster DHiMPC_2,3 show.

The components are run as runtime nodes by :func:`agents.hierarchical.nodes.simulate`
(lock-step, in-process bus) or as processes (``paracoord hier simulate --bus``);
:class:`SimulationResult` holds the trajectories either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from numbers import Integral

import numpy as np

from agents.hierarchical.components import (
    Component,
    LowerLayer,
    ReferenceSlot,
    SetpointSource,
    Timebase,
    reference_topic,
)
from agents.hierarchical.controllers import (
    SECTION2_TUNING,
    SECTION3_TUNING,
    HiNone,
    HiQP,
    MPCTuning,
    MPCUpper,
    UpperBase,
    resampled,
)
from agents.hierarchical.design import (
    SET_FAMILIES,
    CentralizedDesign,
    OutputConstraints,
    SetFamily,
    SubsystemDesign,
    centralized_design,
    decentralized_design,
    report_constraints,
    report_subsystems,
    report_tightening,
)
from agents.hierarchical.limits import MAX_RATIO
from agents.hierarchical.rate import RateResult, Timing, safe_reference_step
from plants.mass_spring import (
    ClosedLoop,
    MassSpringParams,
    closed_loop,
    discrete_plant,
    named_gain,
)

CONTROLLERS = ("himpc", "himpc-dc", "hiqp", "hinone", "dhimpc")
#: Tolerance above which a constraint value counts as a violation.
VIOLATION_TOL = 1e-9


@dataclass(frozen=True)
class Scenario:
    """One simulation example.

    Attributes
    ----------
    name : str
        ``"section2"`` or ``"section3"``.
    coupling : str
        Plant coupling (``"spring"`` or ``"damper"``).
    schedule : tuple of (float, tuple)
        Change times and values of ``p``.
    t_end : float
        Simulated time (s).
    delta0 : float
        Tightening scale ``Delta_0``.
    tuning : MPCTuning
        Upper-layer MPC horizons and weights.
    N : int
        Centralized upper period (lower steps).
    N_sub : tuple of int
        DHiMPC periods ``N_1, N_2, N_3``.
    """

    name: str
    coupling: str
    schedule: tuple[tuple[float, tuple[float, ...]], ...]
    t_end: float
    delta0: float
    tuning: MPCTuning
    N: int
    N_sub: tuple[int, ...] = ()


SECTION2 = Scenario(
    "section2",
    "spring",
    ((0.0, (0.7, 0.7, 0.0, 0.0)), (49.0, (0.1, 0.6, 0.0, 0.0)), (98.0, (0.4, 0.7, 0.0, 0.0))),
    t_end=147.0,
    delta0=0.3,
    tuning=SECTION2_TUNING,
    N=49,
)
SECTION3 = Scenario(
    "section3",
    "damper",
    (
        (0.0, (0.65, 0.8, 0.0, 0.2)),
        (45.0, (0.65, 0.6, 0.5, 0.2)),
        (86.0, (0.1, 0.6, 0.5, 0.6)),
        (144.5, (0.4, 0.5, 0.2, 0.6)),
    ),
    t_end=200.0,
    delta0=0.3,
    tuning=SECTION3_TUNING,
    N=42,
    N_sub=(51, 32, 25),
)
SCENARIOS = {"section2": SECTION2, "section3": SECTION3}


def lower_loop(coupling: str, gain: str = "report", *, topology: str = "chain",
               form: str = "dc-gain") -> ClosedLoop:
    """Closed lower loop for a coupling, a gain of :data:`plants.mass_spring.GAINS`, a
    topology and a form (:func:`plants.mass_spring.closed_loop`).

    Raises
    ------
    ValueError
        For an unknown name, or a gain that does not stabilize the plant.
    """
    plant = discrete_plant(MassSpringParams(coupling=coupling, topology=topology))
    return closed_loop(plant, named_gain(plant, gain), form=form)  # type: ignore[arg-type]


@dataclass
class Setup:
    """Designed hierarchy for a scenario (sets and safe reference steps).

    Attributes
    ----------
    scenario : Scenario
        The example.
    loop : ClosedLoop
        Lower layer.
    constraints : OutputConstraints
        ``Y``.
    timing : str
        MILP timing (``"switch"``: the report's (16)).
    N, N_sub : int, tuple of int
        Upper periods (centralized; DHiMPC).
    sets : {"translated", "augmented"}
        Family of ``Omega(r)`` of the centralized design (:data:`SetFamily`).
    literal_tightening : bool
        Use ``dK_y`` with the printed 0 (:func:`report_tightening`).
    central : CentralizedDesign or None
        Section 2 design (built on demand).
    central_rate : RateResult or None
        ``dr(N)`` of the centralized design.
    subs : list of SubsystemDesign
        Section 3 designs (built on demand).
    sub_rates : list of RateResult
        ``dr_i(N_i)``.
    """

    scenario: Scenario
    loop: ClosedLoop
    constraints: OutputConstraints
    timing: Timing
    N: int
    N_sub: tuple[int, ...]
    sets: SetFamily = "translated"
    literal_tightening: bool = False
    central: CentralizedDesign | None = None
    central_rate: RateResult | None = None
    subs: list[SubsystemDesign] = field(default_factory=list)
    sub_rates: list[RateResult] = field(default_factory=list)

    def ensure_central(self) -> None:
        if self.central is None:
            dK = report_tightening(self.scenario.delta0, literal=self.literal_tightening)
            self.central = centralized_design(self.loop, self.constraints, dK, sets=self.sets,
                                              allow_zero=self.literal_tightening)
            self.central_rate = safe_reference_step(
                self.central.problem(), self.N, timing=self.timing
            )

    def ensure_subs(self) -> None:
        if not self.subs:
            self.subs = decentralized_design(self.loop, report_subsystems(self.scenario.delta0))
            if len(self.N_sub) != len(self.subs):
                raise ValueError(f"field 'N_sub': expected {len(self.subs)} values")
            self.sub_rates = [
                safe_reference_step(d.problem(), Ni, timing=self.timing)
                for d, Ni in zip(self.subs, self.N_sub, strict=True)
            ]


def make_setup(
    scenario: Scenario,
    *,
    gain: str = "report",
    timing: Timing = "switch",
    N: int | None = None,
    N_sub: tuple[int, ...] | None = None,
    sets: SetFamily = "translated",
    topology: str = "chain",
    form: str = "dc-gain",
    literal_tightening: bool = False,
) -> Setup:
    """A :class:`Setup` whose designs are computed when a controller needs them.

    ``gain``, ``topology`` and ``form`` choose the lower layer (:func:`lower_loop`),
    ``timing``, ``sets`` and ``literal_tightening`` the centralized design; the
    defaults are the report's formulation as read in ``docs/hierarchical.md``.
    """
    if sets not in SET_FAMILIES:
        raise ValueError(f"field 'sets': expected one of {', '.join(SET_FAMILIES)}, "
                         f"got {sets!r}")
    # Bounded here too, for the node factory's params (the CLI's options check it first):
    # an unbounded ratio made the designs run for ever.
    for what, values in (("N", () if N is None else (N,)), ("Ni", N_sub or ())):
        if not all(isinstance(v, Integral) and not isinstance(v, bool) and 1 <= v <= MAX_RATIO
                   for v in values):
            raise ValueError(f"field '{what}': expected integers from 1 to {MAX_RATIO}, got "
                             f"{values[0] if what == 'N' else list(values)!r}")
    return Setup(
        scenario=scenario,
        loop=lower_loop(scenario.coupling, gain, topology=topology, form=form),
        constraints=report_constraints(),
        timing=timing,
        N=scenario.N if N is None else int(N),
        N_sub=scenario.N_sub if N_sub is None else tuple(int(n) for n in N_sub),
        sets=sets,
        literal_tightening=literal_tightening,
    )


def _dr(result: RateResult | None) -> float | None:
    # The certified lower bound is what the rate constraint may use; None = redundant.
    return None if result is None else result.lower_bound


def upper_components(
    controller: str, setup: Setup, timebase: Timebase | None = None
) -> list[UpperBase]:
    """The upper layer(s) of one controller."""
    tb = timebase
    loop = setup.loop
    m = loop.B.shape[1]
    r0 = np.zeros(m)
    tuning = setup.scenario.tuning
    if controller == "hinone":
        return [HiNone(setup.N, r0, timebase=tb)]
    if controller == "hiqp":
        return [HiQP(setup.N, r0, setup.constraints.H, setup.constraints.K, timebase=tb)]
    if controller in ("himpc", "himpc-dc"):
        setup.ensure_central()
        design = setup.central
        if controller == "himpc":
            A_H, B_H = resampled(loop.A, loop.B, setup.N)
            model = (A_H, B_H, loop.C)
            delay = (loop.A, loop.B)
        else:
            model = (np.zeros((m, m)), np.eye(m), np.eye(m))
            delay = None
        return [
            MPCUpper(controller, setup.N, r0, model, delay, None, tuple(range(m)), design.R,
                     _dr(setup.central_rate), tuning, reference_topic(), timebase=tb)
        ]
    if controller == "dhimpc":
        setup.ensure_subs()
        uppers: list[UpperBase] = []
        for k, (d, Ni, rate) in enumerate(zip(setup.subs, setup.N_sub, setup.sub_rates,
                                                strict=True)):
            A_H, B_H = resampled(d.A, d.B, Ni)
            C_i = np.eye(d.A.shape[0])[0::2]  # local positions
            uppers.append(
                MPCUpper(f"dhimpc{k + 1}", Ni, np.zeros(len(d.sub.refs)), (A_H, B_H, C_i),
                         (d.A, d.B), d.sub.states, d.sub.refs, d.R, _dr(rate), tuning,
                         reference_topic(d.sub.name), timebase=tb)
            )
        return uppers
    raise ValueError(f"field 'controller': expected one of {', '.join(CONTROLLERS)}, "
                     f"got {controller!r}")


def plant_components(
    controller: str, setup: Setup, timebase: Timebase | None = None
) -> list[Component]:
    """Setpoint source and lower layer (with the plant) wired for one controller."""
    if controller == "dhimpc":
        setup.ensure_subs()
        slots = [ReferenceSlot(reference_topic(d.sub.name), d.sub.refs) for d in setup.subs]
    else:
        slots = [ReferenceSlot(reference_topic(), tuple(range(setup.loop.B.shape[1])))]
    lower = LowerLayer(setup.loop, slots, timebase=timebase)
    source = SetpointSource(setup.scenario.schedule, period_s=setup.loop.plant.dt,
                            timebase=timebase)
    return [source, lower]


def components_for(
    controller: str, setup: Setup, timebase: Timebase | None = None
) -> tuple[list[Component], list[UpperBase]]:
    """Setpoint source, lower layer and upper layer(s) of one controller, in release order."""
    uppers = upper_components(controller, setup, timebase)
    return [*plant_components(controller, setup, timebase), *uppers], uppers


@dataclass
class SimulationResult:
    """Trajectories of one closed-loop run.

    Attributes
    ----------
    controller : str
        Controller name.
    t : ndarray
        Lower-layer sample times (s).
    x, y : ndarray
        States and mass positions at ``t``.
    r : ndarray
        Reference applied by the lower layer during ``[t, t + T_L)``.
    p : ndarray
        User reference at ``t``.
    constraint_values : ndarray
        ``H y - K`` per time and constraint row.
    constraint_names : tuple of str
        Row names.
    solve_times : dict of str to list of (float, float)
        Per upper layer: (release time, QP solve time in s).
    """

    controller: str
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    r: np.ndarray
    p: np.ndarray
    constraint_values: np.ndarray
    constraint_names: tuple[str, ...]
    solve_times: dict[str, list[tuple[float, float]]]

    def violations(self, tol: float = VIOLATION_TOL) -> dict[str, dict]:
        """Per constraint: ``max_violation`` (>= 0), its time, and the violation intervals."""
        out = {}
        dt = float(self.t[1] - self.t[0]) if self.t.size > 1 else 0.0
        for j, name in enumerate(self.constraint_names):
            v = self.constraint_values[:, j]
            k = int(np.argmax(v))
            bad = v > tol
            intervals = []
            start = None
            for i, b in enumerate(bad):
                if b and start is None:
                    start = i
                if start is not None and (not b or i == bad.size - 1):
                    end = i if b else i - 1
                    intervals.append([float(self.t[start]), float(self.t[end] + 0 * dt)])
                    start = None
            out[name] = {
                "max_violation": max(float(v[k]), 0.0),
                "time_of_max_s": float(self.t[k]) if v[k] > tol else None,
                "intervals_s": intervals,
            }
        return out
