"""The ``paracoord`` command line.

``paracoord solve FILE`` solves a ``paracoord-qp/1`` file, ``paracoord bench ...``
prints comparison tables, ``paracoord demo`` runs the main job; the service
commands (``agent``, ``coordinator``, ``router``, ``launch``, ``submit``) come
from :mod:`coordinator.service_cli`. Errors are reported as one clear line
(or a JSON object with ``--json``) and a non-zero exit code, never a
traceback; set ``PARACOORD_DEBUG=1`` to see tracebacks of internal errors.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import sys
from collections.abc import Sequence

from coordinator.api import CENTRALIZED_SOLVERS, METHODS, solve
from coordinator.bench_random import BENCH_METHODS, print_report, run_random_bench
from coordinator.cli_args import int_list, positive_int
from protocol.validation import ProblemError

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2

# Modules that add their own subcommands: (module, function adding top-level commands,
# function adding `bench` targets). Each is optional so that a partial install still works.
_PLUGINS = (
    ("coordinator.service_cli", "register", "register_bench"),
    ("coordinator.bench_water", None, "register_bench"),
)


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
        )
    except (ProblemError, OSError) as err:
        return _report_error(args, str(err), EXIT_USAGE)
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print(f"status:            {result.status}")
        if result.objective is not None:
            print(f"objective:         {result.objective:.10g}")
        effective = result.effective_iterations
        print(f"iterations:        {result.iterations} ({effective:.2f} effective)")
        print(f"solve time:        {result.solve_time_s:.4f} s")
        print(f"coupling residual: {result.coupling_residual:.3e}")
        if result.message:
            print(f"message:           {result.message}")
    return EXIT_OK if result.status == "optimal" else EXIT_FAILED


def _cmd_bench_random(args: argparse.Namespace) -> int:
    methods = tuple(m for m in args.methods.split(",") if m)
    unknown = [m for m in methods if m not in BENCH_METHODS]
    if unknown:
        return _report_error(args, f"unknown method(s): {', '.join(unknown)}", EXIT_USAGE)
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


def _cmd_demo(args: argparse.Namespace) -> int:
    """The main job: Barcelona-size water MPC (10 h) over the bus, then every method in-process."""
    from coordinator.bench_random import compare_on_problem
    from coordinator.launcher import run_demo, water_problem

    groups, agents, horizon = 8, 2, 10
    problem = water_problem("barcelona", horizon, groups)
    print(f"== Barcelona-size water network, {horizon} h MPC QP: {problem.n_vars} variables, "
          f"{groups} local MPC agents in {agents} processes, over Zenoh ==")
    code = int(run_demo(agents=agents, problem=problem))
    if code != EXIT_OK:
        return code
    print("\n== The same QP, every method in this process (ratios in one run) ==")
    report = compare_on_problem(
        problem, methods=("centralized", "parametric", "lbfgs"), label=f"barcelona {horizon} h"
    )
    print_report(report, as_json=False)
    return code


def _report_error(args: argparse.Namespace, message: str, code: int) -> int:
    if getattr(args, "json", False):
        print(json.dumps({"status": "error", "message": message}))
    else:
        print(f"paracoord: error: {message}", file=sys.stderr)
    return code


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every subcommand registered."""
    parser = argparse.ArgumentParser(
        prog="paracoord",
        description="Distributed QP / MPC solving by parametric coordination.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("solve", help="solve a paracoord-qp/1 file (JSON or msgpack)")
    p.add_argument("file", help="problem file (.json or .msgpack)")
    p.add_argument("--method", choices=METHODS, default="parametric")
    p.add_argument("--solver", choices=CENTRALIZED_SOLVERS, default="piqp",
                   help="centralized solver (method centralized)")
    p.add_argument("--workers", type=positive_int, default=1,
                   help="agent processes (1: agents in this process)")
    p.add_argument("--tol", type=float, default=1e-6,
                   help="scaled coupling tolerance of lbfgs/admm")
    p.add_argument("--max-iterations", type=positive_int, default=None)
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_solve)

    bench = sub.add_parser("bench", help="benchmarks (comparison tables)")
    bench_sub = bench.add_subparsers(dest="target", metavar="TARGET")
    b = bench_sub.add_parser("random", help="all methods on seeded random decomposable QPs")
    b.add_argument("--subsystems", type=int_list, default=[10, 50, 200],
                   help="subsystem counts, comma separated (default 10,50,200)")
    b.add_argument("--size", type=positive_int, default=20, help="variables per subsystem")
    b.add_argument("--coupling", type=positive_int, default=None,
                   help="coupling rows (default: the subsystem count)")
    b.add_argument("--seed", type=int, default=1)
    b.add_argument("--kind", default="generic", help="random family (plants.random_qp.KINDS)")
    b.add_argument("--methods", default=",".join(BENCH_METHODS))
    b.add_argument("--tol", type=float, default=1e-6)
    b.add_argument("--max-iterations", type=positive_int, default=5000)
    b.add_argument("--json", action="store_true")
    b.add_argument("--no-progress", action="store_true")
    b.set_defaults(func=_cmd_bench_random)

    d = sub.add_parser("demo", help="the main job (what `make demo` runs)")
    d.set_defaults(func=_cmd_demo)

    for module_name, top, bench_fn in _PLUGINS:
        try:
            module = importlib.import_module(module_name)
        except ImportError:
            continue
        if top and hasattr(module, top):
            getattr(module, top)(sub)
        if bench_fn and hasattr(module, bench_fn):
            getattr(module, bench_fn)(bench_sub)
    parser.set_defaults(func=None, _parser=parser, _bench=bench)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``paracoord`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.func is None:
        (args._bench if args.command == "bench" else parser).print_help()
        return EXIT_USAGE
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("paracoord: interrupted", file=sys.stderr)
        return 130
    except ProblemError as err:
        return _report_error(args, str(err), EXIT_USAGE)
    except Exception as err:  # last resort: one line, not a traceback
        if os.environ.get("PARACOORD_DEBUG"):
            raise
        return _report_error(args, f"internal error: {type(err).__name__}: {err}", EXIT_FAILED)


if __name__ == "__main__":
    sys.exit(main())
