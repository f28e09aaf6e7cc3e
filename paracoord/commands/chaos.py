"""``paracoord chaos``: the fault drill against local deployments of real processes.

``paracoord chaos [--json] [--cases A,B] [--list] [--budget SECONDS] [--keep-logs DIR]``
runs the fault matrix (agents killed, restarted and paused; the coordinator
killed and restarted in an MPC loop; an update reaching only some agents;
loss, delay, duplication, reordering and corruption; an agent host cut off
and healed in network namespaces; the router restarted), the bad-input cases
(malformed, mistyped and oversized messages; forged replies; bad problems;
live fuzzing) and the security cases, and prints one report: the counts of
solves by verdict (``solves_exact`` by the drill's own check against PIQP;
``wrong_results`` and ``hangs`` must be 0) and one entry per case with its
outcome and measured ``detection_s`` / ``recovery_s``. Exit code 0 when every
case passed (or was skipped for want of root), 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from paracoord.cli_args import EXIT_FAILED, EXIT_USAGE, report_error, writable_directory

__all__ = ["register"]


def _table(report: dict) -> str:
    lines = [f"{'case':<48} {'group':<10} {'outcome':<8} {'detect s':>9} {'recover s':>9}"]
    for c in report["cases"]:
        det = "" if c.get("detection_s") is None else f"{c['detection_s']:.3f}"
        rec = "" if c.get("recovery_s") is None else f"{c['recovery_s']:.3f}"
        lines.append(f"{c['name']:<48} {c['group']:<10} {c['outcome']:<8} {det:>9} {rec:>9}")
    lines.append("")
    lines.append(", ".join(f"{k} {report[k]}" for k in (
        "solves_attempted", "solves_exact", "solves_failed_clear", "wrong_results", "hangs")))
    lines.append(f"cases: {report['passed']} passed, {report['failed']} failed, "
                 f"{report['skipped']} skipped in {report['wall_time_s']:.0f} s")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from paracoord.chaos.runner import all_cases, run_drill

    if args.list:
        for case in all_cases():
            needs = f" (needs {case.needs})" if case.needs else ""
            print(f"{case.name:<48} {case.group}{needs}")
        return 0
    if args.budget <= 0:
        return report_error(args, "--budget must be positive", EXIT_USAGE)
    names = [n for n in (args.cases or "").split(",") if n] or None
    workdir = None
    if args.keep_logs:
        workdir = Path(args.keep_logs)
        workdir.mkdir(parents=True, exist_ok=True)
    try:
        report = run_drill(names, workdir, args.budget)
    except ValueError as exc:
        return report_error(args, str(exc), EXIT_USAGE)
    if args.json:
        print(json.dumps(report, default=str))
    else:
        print(_table(report))
    bad = report["failed"] or report["wrong_results"] or report["hangs"]
    return EXIT_FAILED if bad else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``paracoord chaos`` to a subparsers object."""
    p = subparsers.add_parser(
        "chaos", help="fault drill: crashes, lossy links, bad input, security",
        description=sys.modules[__name__].__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("--json", action="store_true", help="Print one JSON object.")
    p.add_argument("--cases", default=None, metavar="A,B",
                   help="Run only these cases (names from --list).")
    p.add_argument("--list", action="store_true", help="List the cases and exit.")
    p.add_argument("--budget", type=float, default=840.0, metavar="SECONDS",
                   help="Time budget: cases that would start later are skipped (default "
                   "840 s).")
    p.add_argument("--keep-logs", default=None, metavar="DIR", type=writable_directory,
                   help="Keep every process's log under DIR (default: a temporary folder).")
    p.set_defaults(func=_run)
