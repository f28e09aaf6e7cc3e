"""``paracoord bench random``: all methods on seeded random decomposable QPs, one table.

Every method runs on the same problem in the same process, one after another,
so the ratios compare like with like on a shared machine. The iterative
baselines stop at the same scaled coupling residual; the parametric method
stops at its exact optimum. Accuracy is reported against PIQP.
"""

from __future__ import annotations

import json
import platform
import sys
from typing import Any

import numpy as np
from tqdm import tqdm

from coordinator.api import solve
from coordinator.result import SolveResult
from plants.random_qp import random_problem
from protocol.problem import CoupledProblem

BENCH_METHODS = ("centralized", "parametric", "lbfgs", "admm")
# Largest problem the benchmark builds (variables, or coupling rows): beyond it numpy
# fails to allocate or to index, long after the command line was accepted.
MAX_VARIABLES = 10_000_000


def machine_description() -> dict[str, Any]:
    """Where a benchmark ran (printed with every table)."""
    import os

    return {
        "python": platform.python_version(),
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
    }


def _row(result: SolveResult, reference: SolveResult) -> dict[str, Any]:
    rel = None
    if result.objective is not None and reference.objective is not None:
        rel = abs(result.objective - reference.objective) / (1.0 + abs(reference.objective))
    dx = None
    if result.x and reference.x:
        dx = max(
            float(np.max(np.abs(a - b), initial=0.0))
            / (1.0 + float(np.max(np.abs(b), initial=0.0)))
            for a, b in zip(result.x, reference.x, strict=True)
        )
    return {
        "status": result.status,
        "iterations": result.iterations,
        "effective_iterations": round(result.effective_iterations, 3),
        "time_s": result.solve_time_s,
        "objective_rel_error": rel,
        "x_error_scaled": dx,
        "coupling_residual": result.coupling_residual,
    }


def run_random_bench(
    subsystems: list[int],
    size: int,
    coupling: int | None,
    seed: int,
    methods: tuple[str, ...] = BENCH_METHODS,
    tol: float = 1e-6,
    kind: str = "generic",
    max_iterations: int = 5000,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Run every method on one random problem per subsystem count.

    Parameters
    ----------
    subsystems : list of int
        Subsystem counts ``S``.
    size : int
        Variables per subsystem.
    coupling : int, optional
        Coupling rows (default ``S``).
    seed : int
        Generator seed.
    methods : tuple of str
        Methods to run (``centralized`` is always run, as the reference).
    tol : float
        Scaled coupling tolerance of the iterative baselines.
    kind : str
        Random family (see :mod:`plants.random_qp`).
    max_iterations : int
        Round limit of the iterative methods.
    show_progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    dict
        ``{"machine": ..., "cases": [{"subsystems", "size", "coupling", "variables",
        "methods": {...}, "ratios": {...}}]}``.
    """
    cases = []
    jobs = [(s, m) for s in subsystems for m in methods]
    bar = tqdm(total=len(jobs), disable=not show_progress, file=sys.stderr, desc="bench random")
    for S in subsystems:
        k = coupling if coupling is not None else S
        problem = random_problem(S, size, k, seed=seed, kind=kind)
        reference = solve(problem, "centralized")
        rows: dict[str, Any] = {}
        for method in methods:
            bar.set_postfix_str(f"S={S} {method}")
            result = reference if method == "centralized" else solve(
                problem, method, tol=tol, max_iterations=max_iterations
            )
            rows[method] = _row(result, reference)
            bar.update(1)
        cases.append(
            {
                "subsystems": S,
                "size": size,
                "coupling": k,
                "variables": problem.n_vars,
                "constraints": problem.n_constraints,
                "methods": rows,
                "ratios": _ratios(rows),
            }
        )
    bar.close()
    return {
        "machine": machine_description(), "seed": seed, "kind": kind, "tol": tol, "cases": cases
    }


def compare_on_problem(
    problem: CoupledProblem,
    methods: tuple[str, ...] = BENCH_METHODS,
    tol: float = 1e-6,
    max_iterations: int = 5000,
    label: str = "",
    cold_start: str = "none",
) -> dict[str, Any]:
    """Every method on one given problem, as a one-case report for :func:`format_table`
    (``cold_start``: that of the parametric method)."""
    reference = solve(problem, "centralized")
    rows = {
        method: _row(
            reference if method == "centralized"
            else solve(problem, method, tol=tol, max_iterations=max_iterations,
                       cold_start=cold_start),
            reference,
        )
        for method in methods
    }
    case = {
        "subsystems": len(problem.subproblems), "label": label, "variables": problem.n_vars,
        "constraints": problem.n_constraints, "coupling": problem.n_coupling, "methods": rows,
        "ratios": _ratios(rows),
    }
    return {"machine": machine_description(), "tol": tol, "cases": [case]}


def _ratios(rows: dict[str, Any]) -> dict[str, float | None]:
    def ratio(a: str, b: str, key: str) -> float | None:
        if a in rows and b in rows and rows[b][key]:
            return rows[a][key] / rows[b][key]
        return None

    return {
        "lbfgs_over_parametric_iterations": ratio("lbfgs", "parametric", "iterations"),
        "lbfgs_over_parametric_time": ratio("lbfgs", "parametric", "time_s"),
        "admm_over_parametric_iterations": ratio("admm", "parametric", "iterations"),
        "parametric_over_centralized_time": ratio("parametric", "centralized", "time_s"),
    }


def format_table(report: dict[str, Any]) -> str:
    """Plain-text table of a :func:`run_random_bench` report."""
    lines = []
    head = f"{'S':>4} {'vars':>6} {'method':<12} {'status':<15} {'iters':>6} {'eff.':>7} " \
           f"{'time [s]':>9} {'rel.obj.err':>11} {'coupling':>9}"
    lines.append(head)
    lines.append("-" * len(head))
    for case in report["cases"]:
        for method, row in case["methods"].items():
            rel = row["objective_rel_error"]
            lines.append(
                f"{case['subsystems']:>4} {case['variables']:>6} {method:<12} {row['status']:<15} "
                f"{row['iterations']:>6} {row['effective_iterations']:>7.2f} {row['time_s']:>9.4f} "
                f"{(f'{rel:.1e}' if rel is not None else '-'):>11} {row['coupling_residual']:>9.1e}"
            )
        r = case["ratios"]
        parts = [f"{k}={v:.2f}" for k, v in r.items() if v is not None]
        lines.append("     ratios: " + ", ".join(parts))
    m = report["machine"]
    lines.append(
        f"machine: {m['processor']}, {m['cpus']} cpus, {m['platform']}, Python {m['python']}"
    )
    return "\n".join(lines)


def print_report(report: dict[str, Any], as_json: bool) -> None:
    """Print the report as one JSON object or as a table."""
    if as_json:
        print(json.dumps(report, indent=2, default=float))
    else:
        print(format_table(report))


def _cmd_bench_random(args: Any) -> int:
    from paracoord.cli_args import EXIT_OK, EXIT_USAGE, method_list, report_error

    try:
        methods = method_list(args.methods, BENCH_METHODS, "--methods")
    except ValueError as err:
        return report_error(args, str(err), EXIT_USAGE)
    largest = max(args.subsystems) * args.size
    if largest > MAX_VARIABLES or (args.coupling or 0) > MAX_VARIABLES:
        return report_error(args, f"{max(args.subsystems)} subsystems of {args.size} variables "
                            f"and {args.coupling or max(args.subsystems)} coupling rows: at most "
                            f"{MAX_VARIABLES:,} of each", EXIT_USAGE)
    report = run_random_bench(
        args.subsystems,
        args.size,
        args.coupling,
        args.seed,
        methods=methods,
        tol=args.tol,
        kind=args.kind,
        max_iterations=args.max_iterations,
        show_progress=not args.no_progress,
    )
    print_report(report, args.json)
    return EXIT_OK


def register_bench(bench_subparsers: Any) -> None:
    """Add ``random`` under ``paracoord bench``."""
    from paracoord.cli_args import int_list, nonnegative_int, positive_float, positive_int
    from plants.random_qp import KINDS

    b = bench_subparsers.add_parser("random", help="all methods on seeded random decomposable QPs")
    b.add_argument("--subsystems", type=int_list, default=[10, 50, 200],
                   help="subsystem counts, comma separated (default 10,50,200)")
    b.add_argument("--size", type=positive_int, default=20, help="variables per subsystem")
    b.add_argument("--coupling", type=positive_int, default=None,
                   help="coupling rows (default: the subsystem count)")
    b.add_argument("--seed", type=nonnegative_int, default=1)
    b.add_argument("--kind", default="generic", choices=KINDS, help="random family")
    b.add_argument("--methods", default=",".join(BENCH_METHODS))
    b.add_argument("--tol", type=positive_float, default=1e-6)
    b.add_argument("--max-iterations", type=positive_int, default=5000)
    b.add_argument("--json", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_cmd_bench_random)
