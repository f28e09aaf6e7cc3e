"""Run the drill: every fault, bad-input and security case, within a time budget, one report."""

from __future__ import annotations

import platform
import sys
import tempfile
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from paracoord.chaos.context import Case, CaseContext, case_record
from paracoord.chaos.verdict import Tally

__all__ = ["all_cases", "run_drill"]


def all_cases() -> list[Case]:
    """Every case of the drill, in the order it runs."""
    from paracoord.chaos.bad_input import BAD_INPUT_CASES
    from paracoord.chaos.faults import FAULT_CASES
    from paracoord.chaos.netns import NETNS_CASES
    from paracoord.chaos.security import SECURITY_CASES

    return [*FAULT_CASES, *NETNS_CASES, *BAD_INPUT_CASES, *SECURITY_CASES]


def run_drill(names: Sequence[str] | None = None, workdir: Path | None = None,
              budget_s: float = 840.0, say: Callable[[str], None] | None = None
              ) -> dict[str, Any]:
    """Run the cases (all, or those named) and return the report.

    Parameters
    ----------
    names : sequence of str, optional
        Cases to run (default all).
    workdir : Path, optional
        Where logs go (default a temporary folder, removed afterwards).
    budget_s : float
        Time budget; cases that would start after it are reported ``skipped``.
    say : callable, optional
        Progress lines.

    Returns
    -------
    dict
        ``solves_attempted``, ``solves_exact``, ``solves_failed_clear``,
        ``wrong_results``, ``hangs``, ``cases``, ``passed``, ``failed``, ``skipped``,
        ``skipped_budget`` (cases not started because the budget ran out) and
        ``wall_time_s``.
    """
    say = say or (lambda msg: print(msg, file=sys.stderr, flush=True))
    cases = all_cases()
    if names:
        known = {c.name for c in cases}
        unknown = [n for n in names if n not in known]
        if unknown:
            raise ValueError(f"unknown case(s) {unknown}; known: {sorted(known)}")
        cases = [c for c in cases if c.name in set(names)]
    tmp = None
    if workdir is None:
        tmp = tempfile.TemporaryDirectory(prefix="paracoord-chaos-")
        workdir = Path(tmp.name)
    tally = Tally()
    records: list[dict[str, Any]] = []
    start = time.monotonic()
    try:
        for i, case in enumerate(cases, start=1):
            elapsed = time.monotonic() - start
            if elapsed > budget_s:
                records.append(case_record(case.name, case.group, "skipped",
                                           detail=f"time budget of {budget_s:g} s used up",
                                           budget_used_up=True))
                continue
            say(f"chaos [{i}/{len(cases)}] {case.name} ...")
            ctx = CaseContext(workdir / case.name, tally, say)
            ctx.workdir.mkdir(parents=True, exist_ok=True)
            t0 = time.monotonic()
            try:
                got = case.run(ctx)
            except Exception as exc:  # a broken case is reported, the drill goes on
                got = case_record(case.name, case.group, "error",
                                  detail=f"{type(exc).__name__}: {exc}",
                                  traceback=traceback.format_exc(limit=6))
            batch = got if isinstance(got, list) else [got]
            wall = round(time.monotonic() - t0, 2)
            for record in batch:
                record.setdefault("wall_s", wall if len(batch) == 1 else None)
            records.extend(batch)
            outcomes = [r["outcome"] for r in batch]
            say(f"chaos [{i}/{len(cases)}] {case.name}: "
                f"{', '.join(f'{outcomes.count(o)} {o}' for o in dict.fromkeys(outcomes))} "
                f"({wall:.1f} s)")
    finally:
        if tmp is not None:
            tmp.cleanup()
    report = tally.as_dict()
    report["cases"] = records
    report["passed"] = sum(r["outcome"] == "pass" for r in records)
    report["failed"] = sum(r["outcome"] in ("fail", "error") for r in records)
    report["skipped"] = sum(r["outcome"] == "skipped" for r in records)
    # Told apart from the skips for want of root: these cases were not run at all.
    report["skipped_budget"] = sum(bool(r.get("budget_used_up")) for r in records)
    report["wall_time_s"] = round(time.monotonic() - start, 1)
    report["machine"] = {"python": platform.python_version(), "system": platform.platform()}
    if tally.wrong_details:
        report["wrong_details"] = tally.wrong_details
    return report
