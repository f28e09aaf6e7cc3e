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
case passed (or was skipped for want of root), 1 when a case failed or a solve
was wrong or hung, 2 for bad flags, 3 when none failed but the time budget ran
out before every case ran (those are skipped: the drill is incomplete).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from paracoord.cli_args import (
    EXIT_FAILED,
    EXIT_USAGE,
    positive_seconds,
    report_error,
    writable_directory,
)

__all__ = ["EXIT_INCOMPLETE", "case_names", "register"]

#: Exit code of a drill in which nothing failed but the time budget ran out before some
#: cases started: they proved nothing, so this is not the 0 of a complete drill.
EXIT_INCOMPLETE = 3


def case_names(text: str) -> list[str]:
    """argparse type: case names separated by commas (stray commas ignored).

    Parameters
    ----------
    text : str
        The value of ``--cases``, e.g. ``"bad_problems,router_restarted"``.

    Returns
    -------
    list of str
        At least one name: an empty selection is refused, not read as "every case".
    """
    names = [n.strip() for n in text.split(",") if n.strip()]
    if not names:
        raise argparse.ArgumentTypeError(
            f"expected case names separated by commas (see --list), got {text!r}")
    return names


def _table(report: dict) -> str:
    lines = [f"{'case':<48} {'group':<10} {'outcome':<8} {'detect s':>9} {'recover s':>9}"]
    for c in report["cases"]:
        det = "" if c.get("detection_s") is None else f"{c['detection_s']:.3f}"
        rec = "" if c.get("recovery_s") is None else f"{c['recovery_s']:.3f}"
        lines.append(f"{c['name']:<48} {c['group']:<10} {c['outcome']:<8} {det:>9} {rec:>9}")
    lines.append("")
    lines.append(", ".join(f"{k} {report[k]}" for k in (
        "solves_attempted", "solves_exact", "solves_failed_clear", "wrong_results", "hangs")))
    unrun = (f" ({report['skipped_budget']} because the time budget ran out)"
             if report.get("skipped_budget") else "")
    lines.append(f"cases: {report['passed']} passed, {report['failed']} failed, "
                 f"{report['skipped']} skipped{unrun} in {report['wall_time_s']:.0f} s")
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    from paracoord.chaos.runner import all_cases, run_drill

    if args.list:
        for case in all_cases():
            needs = f" (needs {case.needs})" if case.needs else ""
            print(f"{case.name:<48} {case.group}{needs}")
        return 0
    names = args.cases  # None: every case (case_names never returns an empty list)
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
    if bad:
        return EXIT_FAILED
    # A case skipped for want of root is expected on most machines; one skipped because the
    # budget ran out was simply not run.
    return EXIT_INCOMPLETE if report["skipped_budget"] else 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``paracoord chaos`` to a subparsers object."""
    p = subparsers.add_parser(
        "chaos", help="fault drill: crashes, lossy links, bad input, security",
        description=sys.modules[__name__].__doc__.split("\n\n")[1] if __doc__ else None)
    p.add_argument("--json", action="store_true", help="Print one JSON object.")
    p.add_argument("--cases", default=None, metavar="A,B", type=case_names,
                   help="Run only these cases (names from --list; at least one).")
    p.add_argument("--list", action="store_true", help="List the cases and exit.")
    p.add_argument("--budget", type=positive_seconds, default=840.0, metavar="SECONDS",
                   help="Time budget, more than 0 and at most a week: cases that would start "
                   "later are skipped and the exit code is 3 (default 840 s).")
    p.add_argument("--keep-logs", default=None, metavar="DIR", type=writable_directory,
                   help="Keep every process's log under DIR (default: a temporary folder).")
    p.set_defaults(func=_run)
