"""``paracoord uav``: the UAV formation of report section 4 (hybrid MPC, linear MPC, fields).

``paracoord uav simulate --scenario single|formation --planner
decentralized|centralized|potential [--bus] [--duration S] [--plots DIR] --json``
runs the simulator, every vehicle's linear MPC and the planner(s) as nodes, in
lock-step simulated time (default; deterministic, faster than real time) or as
processes over Zenoh in wall time (``--bus``), and prints the indices of report
4.6.3, minimum distances, collisions and per-step times.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

import numpy as np

from paracoord.cli_args import (
    EXIT_OK,
    check_bus_speed,
    guarded,
    node_at_time,
    positive_float,
    print_usage,
    writable_directory,
)

__all__ = ["register", "run_report"]


def _ms(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    return 1e3 * float(np.mean(values)), 1e3 * float(np.max(values))


#: Shortest ``--duration``: about one simulator step ``T_s = 1/14 s`` (rounded down, so that
#: the 0.0714 of the message is accepted); a shorter run times no linear MPC solve and left
#: nothing to report (a ``None`` then failed to print).
MIN_DURATION_S = 0.0714
#: Fastest ``--bus`` run: measured on ``single``, at x16 the bus run still equals the
#: lock-step replay of its timing faults, at x32 it no longer does, and at x1e6 no state
#: reached the observer at all.
MAX_BUS_SPEED = 16.0


def check_duration(value: float, flag: str = "--duration") -> float:
    """``value`` if it is a number of simulated seconds from :data:`MIN_DURATION_S` (one step
    ``T_s``) to :data:`agents.uav.scenario_file.MAX_DURATION_S` (an hour of flight).

    Checked after parsing, not as an argparse type, so that the refusal is one line.

    Parameters
    ----------
    value : float
        The flag's value.
    flag : str
        The flag, for the message.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        One line naming ``flag`` and the range.
    """
    from agents.uav.scenario_file import MAX_DURATION_S

    if not MIN_DURATION_S <= value <= MAX_DURATION_S:  # NaN fails too
        raise ValueError(f"{flag}: expected simulated seconds from {MIN_DURATION_S:g} (one "
                         f"step T_s = 1/14 s) to {MAX_DURATION_S:g} (an hour of flight, "
                         f"longer than a battery lasts), got {value:g}")
    return value


def _indices(res: Any) -> tuple[dict[str, float | None], str | None]:
    """The indices of report 4.6.3 and, if the run ends before ``indices_from``, ``None`` for
    each with a note why (a sum over no sample is 0, which read as a perfect run)."""
    from agents.uav.scenario import indices

    sc = res.scenario
    end = float(res.t[-1]) if len(res.t) else 0.0
    if end < sc.indices_from:
        note = (f"n/a: the indices are summed from indices_from = {sc.indices_from:g} s "
                f"(report 4.6.3) and the run ends at {end:g} s")
        return {"J_tt": None, "J_fpt": None, "J_u": None}, note
    return indices(sc, res.t, res.positions, res.volts), None


def run_report(res: Any) -> dict[str, Any]:
    """The JSON report of a run (lock-step or bus)."""
    from agents.uav.scenario import safety_report

    sc = res.scenario
    lin = [x for v in res.linear_times.values() for x in v]
    hyb = [x for v in res.planner_times.values() for x in v]
    lm, lx = _ms(lin)
    hm, hx = _ms(hyb)
    ix, note = _indices(res)
    out: dict[str, Any] = {
        "status": "ok",
        "scenario": sc.name,
        "planner": res.planner,
        "duration_s": float(res.t[-1]) if len(res.t) else 0.0,
        "indices": ix,
        **({"indices_note": note} if note else {}),
        **safety_report(sc, res.positions, spheres=res.planner == "potential"),
        "step_time_ms": {"linear_mean": lm, "linear_max": lx, "hybrid_mean": hm,
                         "hybrid_max": hx},
        "step_time_ms_per_node": {n: dict(zip(("mean", "max"), _ms(v), strict=True))
                                  for n, v in {**res.linear_times, **res.planner_times}.items()},
        "wall_s": res.wall_s,
        "speed_vs_real_time": (float(res.t[-1]) / res.wall_s
                               if len(res.t) and res.wall_s > 0 else None),
        "final_positions": {v: P[-1].round(4).tolist() for v, P in res.positions.items()},
    }
    st = [s for v in res.planner_stats.values() for s in v]
    if st:
        out["planner_steps"] = {k: sum(1 for s in st if s["status"] == k)
                                for k in ("optimal", "time_limit", "incumbent", "hold")}
        out["binaries_max"] = max(s["n_bin"] for s in st)
        out["bnb_nodes_max"] = max(s["nodes"] for s in st)
        # Steps where a relaxed plan violated a vehicle pair and pairs were added (lazy pairs).
        out["steps_with_pairs_added"] = sum(1 for s in st if s.get("pairs_added", 0) > 0)
    return out


#: Simulated seconds per wall second of a --bus run unless --speed says otherwise.
_BUS_SPEED = 4.0


def _simulate(args: argparse.Namespace) -> int:
    from agents.uav.nodes import PLANNERS, simulate
    from agents.uav.scenario import load

    if args.planner not in PLANNERS:
        raise ValueError(f"--planner: expected one of {list(PLANNERS)}")
    sc = load(args.scenario)
    duration = sc.duration if args.duration is None else check_duration(args.duration)
    for flag, at in (("--stop", args.stop), ("--kill", args.kill)):
        # A time at or after the end never takes effect: the run would silently have none.
        if at is not None and not at[1] < duration:
            raise ValueError(f"{flag}: the time {at[1]:g} s is not before the end of the run "
                             f"({duration:g} s)")
    if args.bus:
        from paracoord.commands.uav_bus import run_bus

        if args.stop:
            raise ValueError("--stop applies to lock-step runs (a --bus run takes "
                             "--kill NAME@SECONDS)")
        speed = _BUS_SPEED if args.speed is None else args.speed
        check_bus_speed(speed, duration, "--duration" if args.duration is not None
                        else "the scenario's duration", fastest=MAX_BUS_SPEED)
        run = run_bus(sc, args.scenario, args.planner, duration=duration,
                      scale=1.0 / speed, kill=args.kill, compare=args.compare)
        from paracoord.commands.uav_bus import bus_step_times

        res = run.result
        out = run_report(res)
        out.update(run.report)
        # The solves ran in the node processes: their times come with the heartbeats.
        out["step_time_ms"] = bus_step_times(run.report["heartbeats"])
        out["speed_vs_real_time"] = 1.0 / run.report["scale"]  # wall time is paced by the clock
        out.pop("step_time_ms_per_node", None)
    else:
        if args.kill:
            raise ValueError("--kill needs --bus (lock-step runs take --stop NAME@SECONDS)")
        if args.speed is not None or args.compare:
            raise ValueError("--speed and --compare apply to --bus runs only")
        stop = {}
        if args.stop:
            name, at = args.stop
            names = node_names(sc, args.planner)
            if name not in names:
                raise ValueError(f"--stop: no node named {name!r} (have {', '.join(names)})")
            stop = {name: at}
        bar = None
        try:
            from tqdm import tqdm

            bar = tqdm(total=round(duration), unit="sim s", file=sys.stderr,
                       disable=not sys.stderr.isatty() and not args.progress, leave=False)
        except ImportError:  # pragma: no cover - tqdm is a dependency
            pass

        def progress(t: float) -> None:
            if bar is not None:
                bar.update(round(t) - bar.n)

        res = simulate(sc, args.planner, duration, stop=stop, progress=progress)
        if bar is not None:
            bar.close()
        out = run_report(res)
        out["mode"] = "lockstep"
    if args.plots:
        from paracoord.commands.uav_plots import write_plots

        out["plots"] = write_plots(res, args.plots, f"{sc.name}_{args.planner}")
    if args.json:
        print(json.dumps(out))
    else:
        print(summary_line(out, sc.name, args.planner))
        if "lockstep_compare" in out:
            print(compare_line(out))
    return EXIT_OK


def node_names(sc: Any, planner: str) -> list[str]:
    """Names of the nodes of a lock-step run (what ``--stop`` may name)."""
    from agents.uav.nodes import planner_nodes

    return ["sim", *[f"lmpc-{v}" for v in sc.names], *[n.name for n in planner_nodes(sc, planner)]]


def _num(value: float | None, spec: str, unit: str = "") -> str:
    """``value`` formatted, or ``n/a`` for a quantity the run did not produce."""
    return "n/a" if value is None else f"{value:{spec}}{unit}"


def summary_line(out: dict[str, Any], scenario: str, planner: str) -> str:
    """The one-line text summary of a run report (``n/a`` for what the run did not measure).

    Parameters
    ----------
    out : dict
        :func:`run_report` of the run.
    scenario, planner : str
        Names for the line.

    Returns
    -------
    str
    """
    ix = out["indices"]
    t = out["step_time_ms"]
    if "indices_note" in out:
        head = f"indices {out['indices_note']}"
    else:
        head = f"J_tt={ix['J_tt']:.6g} J_fpt={ix['J_fpt']:.6g} J_u={ix['J_u']:.6g}"
    return (f"{scenario} / {planner}: {head}; collisions {out['collisions']}, min distance to "
            f"obstacles {_num(out['min_distance_obstacles'], '.3f', ' m')}; linear MPC "
            f"{_num(t['linear_mean'], '.3f', ' ms')} mean; planner "
            f"{_num(t['hybrid_mean'], '.3f', ' ms')} mean; "
            f"{_num(out['speed_vs_real_time'], '.1f', 'x')} real time")


def compare_line(out: dict[str, Any]) -> str:
    """One line on how the bus run compares with lock-step and with its replay."""
    lc, rc = out["lockstep_compare"], out["replay_compare"]
    fault = out["timing"]["first_fault_s"]
    first = "no timing fault" if fault is None else f"first timing fault at {fault:.3f} s"
    until = "the whole run" if rc["exact_until_s"] is None else \
        f"{rc['steps_compared']} steps (up to {rc['exact_until_s']:.3f} s)"
    return (f"bus against lock-step: max position difference "
            f"{lc['max_abs_position_diff_m']:.3g} m ({first}; "
            f"{lc['max_abs_position_diff_before_fault_m']:.3g} m before it); against the "
            f"lock-step replay of its {rc['faults_replayed']} timing faults: "
            f"{rc['max_abs_position_diff_m']:.3g} m over {until}")


def register(subparsers: Any) -> None:
    """Add ``paracoord uav``."""
    uav = subparsers.add_parser("uav", help="UAV formation: hybrid MPC + linear MPC (report 4)",
                                description=__doc__.split("\n\n")[0])
    sub = uav.add_subparsers(dest="uav_command", metavar="COMMAND")
    s = sub.add_parser("simulate", help="closed-loop scenario of report 4.4 or 4.6")
    s.add_argument("--scenario", default="formation",
                   help="single, formation, formation_nbin6 (shorter binary horizon), "
                   "formation_predicted (centralized on predicted formation errors), or a "
                   "scenario JSON file (default formation)")
    s.add_argument("--planner", default="decentralized",
                   help="decentralized, centralized or potential (default decentralized)")
    s.add_argument("--duration", type=float,
                   help="simulated seconds, 1/14 to 3600 (default the scenario's)")
    s.add_argument("--bus", action="store_true",
                   help="processes over Zenoh in wall time (router, plant, planners)")
    s.add_argument("--speed", type=positive_float, default=None,
                   help="with --bus: simulated seconds per wall second, at most "
                        f"{MAX_BUS_SPEED:g} (default 4)")
    s.add_argument("--kill", metavar="NODE@SECONDS", type=node_at_time,
                   help="with --bus: SIGKILL a planner process at this simulated time")
    s.add_argument("--stop", metavar="NODE@SECONDS", type=node_at_time,
                   help="lock-step: the node makes no release from this time on")
    s.add_argument("--compare", action="store_true",
                   help="with --bus: also run lock-step and compare the trajectories")
    s.add_argument("--plots", metavar="DIR", type=writable_directory,
                   help="write PNG figures into DIR")
    s.add_argument("--progress", action="store_true",
                   help="progress bar on stderr even when it is not a terminal")
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.set_defaults(func=guarded(_simulate, "paracoord uav"))
    uav.set_defaults(func=lambda args: print_usage(uav))
