"""``paracoord bench uav``: per-step times of each UAV layer, B&B levers, simulation speed.

Layers: the linear MPC (one solve per vehicle and ``T_s``), the decentralized
hybrid MPC (one MIQP per vehicle and ``T_hyb``), the centralized hybrid MPC
(one MIQP per ``T_hyb``) and the potential fields, each measured inside a
lock-step run of the formation (the node records the wall time of its solver
call only). Speed vs real time: simulated seconds per wall second of the whole
lock-step run (simulator, three linear MPCs, planners, in-process bus with every
sample encoded and decoded). Levers: the leader's planning problem alone on the
abstract model (49) along the formation's obstacle course, with each lever of
DESIGN.md switched off in turn; the centralized planner is also run with every
vehicle pair in one MIQP (its lazy-pair lever off).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

__all__ = ["lever_table", "register_bench"]


def lever_table(steps: int = 130) -> list[dict[str, Any]]:
    """Leader's MIQP on the abstract model only (no plant), each lever varied in turn."""
    from agents.uav import hybrid
    from agents.uav.scenario import load

    sc = load("formation")
    base = sc.hybrid
    variants = [
        ("all levers (tight big-M, pruning, incumbent, rel_subopt 1 %)", base),
        ("rel_subopt 0 (exact B&B)", replace(base, rel_subopt=0.0)),
        ("rel_subopt 5 %", replace(base, rel_subopt=0.05)),
        ("no incumbent (fval_bound)", replace(base, incumbent=False)),
        ("loose big-M 200", replace(base, tight_big_m=False)),
        ("no pruning of unreachable sets and faces, big-M 200",
         replace(base, prune=False, tight_big_m=False)),
    ]
    rows = []
    lead = sc.vehicles[0]
    obstacles = [(0, o.planned, o.safety) for o in sc.obstacles]
    for name, p in variants:
        pos = lead.start.copy()
        r = lead.start.copy()
        prev = None
        times, nbin, cost = [], [], 0.0
        for _ in range(steps):
            prob = hybrid.HybridProblem(p0=pos[None], r_prev=r[None],
                                        tracking=[hybrid.Tracking(((0, 1.0),), lead.target)],
                                        obstacles=obstacles, previous=prev)
            sol = hybrid.solve(prob, p)
            prev, r = sol.dR, sol.r[0]
            pos = p.alpha * pos + p.beta * r
            times.append(sol.time_s)
            nbin.append(sol.n_bin)
            cost += float(np.sum((pos - lead.target) ** 2))
        rows.append({"variant": name, "mean_ms": 1e3 * float(np.mean(times)),
                     "max_ms": 1e3 * float(np.max(times)), "binaries_max": int(max(nbin)),
                     "closed_loop_tracking_cost": cost})
    return rows


def _cmd(args: argparse.Namespace) -> int:
    from agents.uav.linear_mpc import LinearMPC
    from agents.uav.nodes import PLANNERS, simulate
    from agents.uav.scenario import load
    from paracoord.cli_args import EXIT_USAGE, report_error
    from paracoord.commands.uav import check_duration
    from plants.quadcopter import T_S, simulate_interval

    names = args.planners.split(",")
    bad = [p for p in names if p not in PLANNERS]
    if bad:
        return report_error(args, f"--planners: unknown {bad}, expected some of "
                            f"{list(PLANNERS)}", EXIT_USAGE)
    try:
        # Bounded like uav simulate --duration: 1e9 ran for ever, 0.01 timed nothing (and
        # failed with a zero-size array).
        check_duration(args.duration)
    except ValueError as exc:
        return report_error(args, str(exc), EXIT_USAGE)
    if len(set(names)) < len(names):  # the second run's times would overwrite the first's
        return report_error(args, f"--planners: a planner given more than once: "
                            f"{args.planners}", EXIT_USAGE)
    sc = load("formation")
    out: dict[str, Any] = {"status": "ok", "duration_s": args.duration}
    # Linear MPC alone: a closed-loop step response on the nonlinear plant.
    c = LinearMPC()
    s = np.zeros(12)
    ts = []
    for _ in range(round(30 / T_S)):
        t0 = time.perf_counter()
        u = c.control(s, np.array([5.0, -4.0, 6.0]))
        ts.append(time.perf_counter() - t0)
        s = simulate_interval(s, u)
    out["linear_mpc_alone_ms"] = {"mean": 1e3 * float(np.mean(ts)),
                                  "max": 1e3 * float(np.max(ts)), "steps": len(ts)}
    runs = {}
    planners = [(p, p, sc) for p in names]
    if "centralized" in names and not args.no_levers:
        # The lazy-pair lever, measured in the same run: every pair in one team MIQP.
        planners.append(("centralized_all_pairs", "centralized",
                         replace(sc, central=replace(sc.central, lazy_pairs=False))))
    for name, planner, scenario in planners:
        print(f"bench uav: {name}, {args.duration:g} s simulated ...", file=sys.stderr,
              flush=True)
        res = simulate(scenario, planner, args.duration)
        lin = [x for v in res.linear_times.values() for x in v]
        hyb = [x for v in res.planner_times.values() for x in v]
        runs[name] = {
            # None if no vehicle took off within the run (nothing was timed).
            "linear_mean_ms": 1e3 * float(np.mean(lin)) if lin else None,
            "linear_max_ms": 1e3 * float(np.max(lin)) if lin else None,
            "planner_mean_ms": 1e3 * float(np.mean(hyb)) if hyb else None,
            "planner_max_ms": 1e3 * float(np.max(hyb)) if hyb else None,
            "planner_solves": len(hyb),
            "wall_s": res.wall_s, "speed_vs_real_time": args.duration / res.wall_s,
        }
    out["runs"] = runs
    if not args.no_levers:
        print("bench uav: levers ...", file=sys.stderr, flush=True)
        out["levers"] = lever_table()
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in runs.items():
            lin_s, plan_s = ("n/a" if x is None else f"{x:.3f} ms"
                             for x in (v["linear_mean_ms"], v["planner_mean_ms"]))
            print(f"{k:14s} linear {lin_s}, planner {plan_s} mean, "
                  f"{v['speed_vs_real_time']:.1f}x real time")
        for row in out.get("levers", []):
            print(f"  {row['variant']:55s} {row['mean_ms']:8.1f} ms mean {row['max_ms']:8.1f} max")
    return 0


def register_bench(bench_subparsers: Any) -> None:
    """Add ``uav`` under ``paracoord bench``."""
    b = bench_subparsers.add_parser("uav", help="UAV formation: per-layer step times, levers, "
                                    "speed vs real time")
    b.add_argument("--duration", type=float, default=300.0,
                   help="simulated seconds per run, 1/14 to 3600 (default 300)")
    b.add_argument("--planners", default="decentralized,centralized,potential")
    b.add_argument("--no-levers", action="store_true", help="skip the lever table")
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd)
