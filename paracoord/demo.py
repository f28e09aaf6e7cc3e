"""``paracoord demo`` (what ``make demo`` runs).

The main job: the 10 h MPC QP of a Barcelona-size water network solved by a
router, a coordinator and agent processes over Zenoh, checked against the
in-process solve (same rounds, same multipliers), then every method on the
same QP in this process, with ratios measured in one run.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from coordinator.parametric import ParametricSettings
from paracoord.launch import LaunchError, Terminated, launch, result_table, water_problem
from protocol.problem import CoupledProblem

__all__ = ["register", "run_demo"]


def run_demo(subsystems: int = 6, size: int = 10, agents: int = 2, seed: int = 1,
             problem: CoupledProblem | None = None,
             settings: ParametricSettings | None = None) -> int:
    """A problem solved by router, coordinator and agent processes; the exit code.

    ``problem`` defaults to a random one of ``subsystems`` x ``size``; ``settings`` are
    the coordinator's (both solves). Prints the result table and checks the answer
    against the in-process solve.
    """
    import numpy as np

    from coordinator.parametric import solve_parametric
    from coordinator.transport import InProcessTransport
    from plants.random_qp import random_problem

    if problem is None:
        problem = random_problem(subsystems, size, 2 * subsystems, seed)
    try:
        outcome = launch(problem, agents, progress=sys.stderr.isatty(), settings=settings)
    except KeyboardInterrupt:
        print("paracoord demo: interrupted; all processes stopped", file=sys.stderr)
        return 130
    except Terminated:
        return 143
    except (LaunchError, ValueError) as exc:
        print(f"paracoord demo: error: {exc}", file=sys.stderr)
        return 1
    print(result_table(outcome, problem))
    ref = solve_parametric(InProcessTransport(problem), problem.n, settings)
    res = outcome.result
    if res.lam is not None and ref.lam is not None and res.status == ref.status:
        diff = float(np.max(np.abs(np.asarray(res.lam) - ref.lam), initial=0.0))
        same = res.iterations == ref.iterations and diff <= 1e-9
        print(f"\nin-process check: {'same' if same else 'DIFFERENT'} rounds "
              f"({ref.iterations}) and multipliers (max |difference| {diff:.1e})")
        return 0 if same else 1
    print(f"\nin-process check: status {ref.status} in-process, {res.status} distributed")
    return 0 if res.status == ref.status == "optimal" else 1


def _cmd_demo(args: argparse.Namespace) -> int:
    from paracoord.bench.random_qp import compare_on_problem, print_report

    groups, agents, horizon = 8, 2, 10
    problem = water_problem("barcelona", horizon, groups)
    print(f"== Barcelona-size water network, {horizon} h MPC QP: {problem.n_vars} variables, "
          f"{groups} local MPC agents in {agents} processes, over Zenoh ==")
    # A cold MPC QP: the interior-point start (67 rounds without it, 25 with it).
    code = int(run_demo(agents=agents, problem=problem,
                        settings=ParametricSettings(cold_start="interior_point")))
    if code != 0:
        return code
    print("\n== The same QP, every method in this process (ratios in one run) ==")
    report = compare_on_problem(
        problem, methods=("centralized", "parametric", "lbfgs"), label=f"barcelona {horizon} h",
        cold_start="interior_point",
    )
    print_report(report, as_json=False)
    return code


def register(subparsers: Any) -> None:
    """Add ``demo`` to the top-level subparsers."""
    d = subparsers.add_parser("demo", help="the main job (what `make demo` runs)")
    d.set_defaults(func=_cmd_demo)
