"""``paracoord solve FILE``: solve a ``paracoord-qp/1`` file with any method, in this process."""

from __future__ import annotations

import argparse
import json
from typing import Any

from coordinator.api import CENTRALIZED_SOLVERS, METHODS, solve
from paracoord.cli_args import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    positive_float,
    positive_int,
    report_error,
)
from protocol.validation import ProblemError

__all__ = ["register"]


def _cmd_solve(args: argparse.Namespace) -> int:
    from protocol.qpformat import load_problem

    try:
        problem = load_problem(args.file)
        result = solve(
            problem,
            args.method,
            workers=args.workers,
            tol=args.tol,
            solver=args.solver,
            max_iterations=args.max_iterations,
            cold_start=args.cold_start,
        )
    except (ProblemError, OSError) as err:
        return report_error(args, str(err), EXIT_USAGE)
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print(f"status:            {result.status}")
        if result.objective is not None:
            print(f"objective:         {result.objective:.10g}")
        effective = result.effective_iterations
        print(f"iterations:        {result.iterations} ({effective:.2f} effective)")
        if result.info.get("interior_rounds"):
            when = ", after the exact steps stalled" if result.info.get("stall_restart") else ""
            print(f"interior start:    {result.info['interior_rounds']} of those rounds "
                  f"({result.info['interior_message']}{when})")
        print(f"solve time:        {result.solve_time_s:.4f} s")
        print(f"coupling residual: {result.coupling_residual:.3e}")
        if result.message:
            print(f"message:           {result.message}")
    return EXIT_OK if result.status == "optimal" else EXIT_FAILED


def register(subparsers: Any) -> None:
    """Add ``solve`` to the top-level subparsers."""
    p = subparsers.add_parser("solve", help="solve a paracoord-qp/1 file (JSON or msgpack)")
    p.add_argument("file", help="problem file (.json or .msgpack)")
    p.add_argument("--method", choices=METHODS, default="parametric")
    p.add_argument("--solver", choices=CENTRALIZED_SOLVERS, default="piqp",
                   help="centralized solver (method centralized)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="agent processes (1: agents in this process)")
    p.add_argument("--tol", type=positive_float, default=1e-6,
                   help="scaled coupling tolerance of lbfgs/admm")
    p.add_argument("--max-iterations", type=positive_int, default=None,
                   help="round limit of the distributed methods, iteration limit of the "
                   "centralized solver")
    p.add_argument("--cold-start", choices=("none", "interior_point"), default="none",
                   help="start of the parametric method: exact Newton steps from zeros "
                   "(default) or the distributed interior-point method first")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_solve)
