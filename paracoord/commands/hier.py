"""``paracoord hier``: design tables and closed-loop simulations of the hierarchical scheme.

``hier table`` computes the safe reference step ``dr(N)`` of the report's
Table 2 (section 2, MILP 16) or, with ``--section 3``, the per-subsystem
``dr_i(N_i)`` of Figure 11 (MILP 39), side by side with the published values,
with the time of each MILP, the Lemma 2 check and the ``N`` maximizing
``R(N) = dr(N) / N``. ``hier simulate`` runs the scenarios of sections 2.6.2
and 3.6.3 with HiMPC, HiMPC_DC, HiQP, HiNone or DHiMPC in lock-step simulated
time (the runtime's lock-step runner, in-process bus) or, with ``--bus``, as
processes over Zenoh in wall time, and prints the constraint violations and the
upper-layer solve times.

Exit codes: 0 done, 2 bad input (one line naming the field), 1 internal failure.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.hierarchical.limits import MAX_RATIO
from paracoord.cli_args import (
    EXIT_OK,
    check_bus_speed,
    guarded,
    node_at_time,
    output_file,
    positive_float,
    print_usage,
    writable_directory,
)

__all__ = ["main", "register"]


class UsageError(ValueError):
    """Bad command-line input (the message names the option)."""


#: Fastest ``--bus`` run: measured with ``hinone``, at x100 the bus run still equals the
#: lock-step replay of its timing faults; at x1000 most lower steps are lost and the replay
#: matches none (at x1e6 an empty trajectory failed with a ``matmul`` shape error).
MAX_BUS_SPEED = 100.0


def _int_list(text: str, option: str) -> list[int]:
    values: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(v) for v in part.split("-", 1))
                if b < a:
                    raise ValueError
            else:
                a = b = int(part)
        except ValueError:
            raise UsageError(f"{option}: expected positive integers or ranges like 1-60, "
                             f"got {text!r}") from None
        # Checked before a range is expanded: 1-100000000000 ran out of memory doing that.
        if a < 1 or b > MAX_RATIO:
            raise UsageError(f"{option}: expected integers from 1 to {MAX_RATIO}, got {text!r}")
        values.extend(range(a, b + 1))
    if not values:
        raise UsageError(f"{option}: expected positive integers, got {text!r}")
    return sorted(set(values))


def _periods(text: str) -> tuple[int, int, int]:
    """``--Ni N1,N2,N3``: the three subsystems' periods, in this order."""
    parts = [p.strip() for p in text.split(",")]
    try:
        values = tuple(int(p) for p in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or not all(1 <= v <= MAX_RATIO for v in values):
        raise UsageError(f"--Ni: expected three integers N1,N2,N3 from 1 to {MAX_RATIO}, "
                         f"got {text!r}")
    return values  # type: ignore[return-value]


def _controllers(text: str) -> list[str]:
    """``--controller``: known names, at least one, each once (a repeat ran twice)."""
    from agents.hierarchical.scenario import CONTROLLERS

    names = [c.strip() for c in text.split(",") if c.strip()]
    known = ", ".join(CONTROLLERS)
    if not names:
        raise UsageError(f"--controller names no controller; choose from {known}")
    for c in names:
        if c not in CONTROLLERS:
            raise UsageError(f"--controller: expected one of {known}, got {c!r}")
    repeated = sorted({c for c in names if names.count(c) > 1})
    if repeated:
        raise UsageError(f"--controller: {', '.join(repeated)} given more than once")
    return names


def _float_list(text: str, option: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option}: expected numbers separated by commas, got {text!r}") from None
    if not values:
        raise UsageError(f"{option}: expected at least one value")
    for v in values:
        if not 0.0 < v < 0.65:
            raise UsageError(f"{option}: Delta_0 must be in (0, 0.65), got {v:g}")
    return values


def _float_list_any(text: str, option: str, lo: float, hi: float) -> list[float]:
    """Numbers separated by commas, each in ``(lo, hi]``."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"{option}: expected numbers separated by commas, got {text!r}") from None
    if not values or not all(lo < v <= hi for v in values):
        raise UsageError(f"{option}: expected values in ({lo:g}, {hi:g}], got {text!r}")
    return values


def _key(d0: float) -> str:
    return f"{d0:g}"


def _fmt(v: float | None) -> str:
    return "*" if v is None else f"{v:.2f}"


def _progress(total: int, desc: str) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, disable=None, leave=False)


def _table(args: argparse.Namespace) -> int:
    from agents.hierarchical import report_values as rv
    from agents.hierarchical.scenario import lower_loop
    from agents.hierarchical.tables import centralized_table, decentralized_table

    if args.section == 2:
        delta0s = _float_list(args.delta0, "--delta0") if args.delta0 else list(rv.TABLE2_DELTA0)
        Ns = _int_list(args.N, "--N") if args.N else list(rv.TABLE2_N)
        loop = lower_loop("spring", args.gain, topology=args.topology)
        bar = _progress(len(delta0s) * len(Ns), "dr(N)")
        rows = centralized_table(loop, delta0s, Ns, timing=args.timing, method=args.method,
                                 sets=args.sets, literal_tightening=args.tightening == "printed",
                                 progress=lambda: bar.update())
        bar.close()
        out = _table_json(rows, Ns)
        out["report"] = {
            _key(d0): {str(N): rv.TABLE2.get(d0, {}).get(N, "not in report") for N in Ns}
            for d0 in delta0s
        }
        out["report_milp_time_s"] = {"N": rv.REPORT_N, "delta0": 0.3,
                                     "seconds": rv.REPORT_MILP_TIME_S}
        if args.transient:
            out["transient_excess"] = _transient(loop, rows, Ns)
    else:
        if args.sets != "translated" or args.tightening != "read" or args.transient:
            raise UsageError("--sets, --tightening and --transient apply to --section 2 only")
        delta0s = _float_list(args.delta0, "--delta0") if args.delta0 else [0.3]
        Ns = _int_list(args.N, "--N") if args.N else list(range(1, 61))
        loop = lower_loop("damper", args.gain, topology=args.topology)
        rows_by_d0 = {}
        bar = _progress(len(delta0s) * len(Ns) * 4, "dr_i(N)")
        for d0 in delta0s:
            rows_by_d0[d0] = decentralized_table(loop, d0, Ns, timing=args.timing,
                                                 method=args.method,
                                                 progress=lambda: bar.update())
        bar.close()
        out = _table3_json(rows_by_d0, Ns)
        # Not "sets": that key is the --sets option below (it overwrote these, and the text
        # output of every --section 3 table failed on it).
        out["set_info"] = _set_info(loop, delta0s)
        rows = rows_by_d0
    out.update({"section": args.section, "timing": args.timing, "method": args.method,
                "gain": args.gain, "topology": args.topology, "sets": args.sets,
                "tightening": args.tightening})
    if args.plots:
        from paracoord.commands import hier_plots

        os.makedirs(args.plots, exist_ok=True)
        out["plots"] = (hier_plots.table_plots(rows, args.plots) if args.section == 2
                        else hier_plots.section3_plots(rows, loop, args.plots))
    if args.json:
        print(json.dumps(out))
    else:
        _print_table(out, args.section)
    return EXIT_OK


def _transient(loop: Any, rows: dict[float, Any], Ns: Sequence[int]) -> dict[str, Any]:
    """Worst output excess during the N steps after an allowed step (switch timing)."""
    from agents.hierarchical.design import (
        centralized_design,
        report_constraints,
        report_tightening,
    )
    from agents.hierarchical.rate import worst_transient_excess

    cons = report_constraints()
    out: dict[str, Any] = {}
    for d0, row in rows.items():
        data = centralized_design(loop, cons, report_tightening(d0)).problem()
        cells = {}
        for N in Ns:
            res = row.results[N]
            dr = row.diameter if res.value is None else res.lower_bound
            worst = worst_transient_excess(data, loop.C, cons.H, cons.K, N, dr)
            cells[str(N)] = {"excess": worst["excess"], "t": worst["t"],
                             "constraint": cons.names[worst["row"]], "step": dr}
        out[_key(d0)] = cells
    return out


def _set_info(loop: Any, delta0s: Sequence[float]) -> dict[str, Any]:
    """Rows, determination indices, D_i bounds and (2-D) areas of MOARS and MOAS."""
    from agents.hierarchical.design import decentralized_design, report_subsystems
    from agents.hierarchical.sets import polytope_vertices

    def area(P: Any) -> float | None:
        if P.dim != 2:
            return None
        V = polytope_vertices(P)
        c = V.mean(axis=0)
        V = V[np.argsort(np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0]))]
        x, y = V[:, 0], V[:, 1]
        return float(0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))

    out: dict[str, Any] = {}
    for d0 in delta0s:
        info = {}
        for d in decentralized_design(loop, report_subsystems(d0)):
            n = d.A.shape[0]
            box = d.disturbance.support(np.vstack([np.eye(n), -np.eye(n)]))
            info[d.sub.name] = {
                "moars_rows": d.omega.polytope.n_rows,
                "moars_index": d.omega.determination_index,
                "moas_rows": d.omega_nominal.polytope.n_rows,
                "moas_index": d.omega_nominal.determination_index,
                "moars_area": area(d.omega.polytope),
                "moas_area": area(d.omega_nominal.polytope),
                "disturbance_bound": np.maximum(box[:n], box[n:]).tolist(),
            }
        out[_key(d0)] = info
    return out


def _row_json(row: Any, Ns: Sequence[int]) -> dict[str, Any]:
    holds, bad = row.lemma2()
    best_N, best_R = row.best_ratio()
    return {
        "table": {str(N): row.results[N].value for N in Ns},
        "lower_bound": {str(N): row.results[N].lower_bound for N in Ns},
        "milp_time_s": {str(N): row.results[N].solve_time_s + row.results[N].bigm_time_s
                        for N in Ns},
        "milp_solve_only_s": {str(N): row.results[N].solve_time_s for N in Ns},
        "n_binaries": {str(N): row.results[N].n_binaries for N in Ns},
        "lemma2": {"holds": holds, "violations": bad},
        "best_N": {"N": best_N, "R": best_R, "dr": row.results[best_N].value,
                   "diameter_R": row.diameter},
        "set_time_s": row.set_time_s,
    }


def _table_json(rows: dict[float, Any], Ns: Sequence[int]) -> dict[str, Any]:
    per = {_key(d0): _row_json(row, Ns) for d0, row in rows.items()}
    keys = ("table", "lower_bound", "milp_time_s", "milp_solve_only_s", "n_binaries", "lemma2",
            "best_N", "set_time_s")
    return {k: {d: per[d][k] for d in per} for k in keys}


def _table3_json(rows_by_d0: dict[float, dict[str, Any]], Ns: Sequence[int]) -> dict[str, Any]:
    from agents.hierarchical import report_values as rv

    keys = ("table", "lower_bound", "milp_time_s", "milp_solve_only_s", "n_binaries", "lemma2",
            "best_N", "set_time_s")
    out: dict[str, Any] = {k: {} for k in keys}
    out["at_report_N"] = {}
    for d0, rows in rows_by_d0.items():
        per = {name: _row_json(row, Ns) for name, row in rows.items()}
        for k in keys:
            out[k][_key(d0)] = {name: per[name][k] for name in per}
        at = {}
        for name, N in {**rv.REPORT_N_SUB, "centralized": rv.REPORT_N_CENTRAL_SECTION3}.items():
            if name in rows and N in rows[name].results:
                at[name] = {"N": N, "dr": rows[name].results[N].value,
                            "report_dr": rv.REPORT_DR_SUB.get(name,
                                                              rv.REPORT_DR_CENTRAL_SECTION3)}
        out["at_report_N"][_key(d0)] = at
    return out


def _print_table(out: dict[str, Any], section: int) -> None:
    if section == 2:
        d0s = list(out["table"])
        Ns = list(next(iter(out["table"].values())))
        print(f"dr(N), ours (report)   [MILP (16), timing={out['timing']}, method={out['method']},"
              f" gain={out['gain']}, topology={out['topology']}, sets={out['sets']}, "
              f"tightening={out['tightening']}]")
        print("   N " + "".join(f"| D0={d:<12}" for d in d0s))
        for N in Ns:
            cells = []
            for d in d0s:
                rep = out["report"][d][N]
                rep_s = "-" if rep == "not in report" else _fmt(rep)
                cells.append(f"| {_fmt(out['table'][d][N]):>5} ({rep_s:>4})  ")
            print(f"{N:>4} " + "".join(cells))
        if "transient_excess" in out:
            print("worst output excess during the N steps after an allowed step (switch):")
            for d in d0s:
                cells = out["transient_excess"][d]
                print(f"  D0={d}: " + ", ".join(
                    f"N={N}: {c['excess']:+.3f} ({c['constraint']}, t={c['t']})"
                    for N, c in cells.items()))
        times = [t for d in d0s for t in out["milp_time_s"][d].values()]
        print(f"time per dr(N) (big-M LPs 15 + MILP): max {max(times):.3f} s, mean "
              f"{np.mean(times):.3f} s (report: {out['report_milp_time_s']['seconds']} s at N=49,"
              " D0=0.3, CPLEX)")
        for d in d0s:
            lem = out["lemma2"][d]
            best = out["best_N"][d]
            verdict = "holds" if lem["holds"] else "FAILS: " + "; ".join(lem["violations"])
            print(f"D0={d}: Lemma 2 {verdict}; max R(N) at N={best['N']} (R={best['R']:.4f}, "
                  f"dr={_fmt(best['dr'])})")
        return
    for d, rows in out["table"].items():
        names = list(rows)
        Ns = list(next(iter(rows.values())))
        print(f"dr_i(N), D0={d}   [MILP (39)/(16), timing={out['timing']}, gain={out['gain']}, "
              f"topology={out['topology']}]")
        print("   N " + "".join(f"| {n:<12}" for n in names))
        for N in Ns:
            print(f"{N:>4} " + "".join(f"| {_fmt(rows[n][N]):>6}      " for n in names))
        for n in names:
            best = out["best_N"][d][n]
            lem = out["lemma2"][d][n]
            t = max(out["milp_time_s"][d][n].values())
            print(f"{n}: max R(N) at N={best['N']} (dr={_fmt(best['dr'])}); Lemma 2 "
                  f"{'holds' if lem['holds'] else 'FAILS'}; max time per MILP {t:.3f} s")
        for n, at in out["at_report_N"][d].items():
            print(f"{n}: at the report's N={at['N']}: dr={_fmt(at['dr'])} (report "
                  f"{at['report_dr']:.2f})")
        for n, info in out["set_info"][d].items():
            extra = ""
            if info["moas_area"] is not None:
                extra = (f", area MOARS/MOAS {info['moars_area']:.6f}/{info['moas_area']:.6f}")
            print(f"{n}: MOARS {info['moars_rows']} rows (index {info['moars_index']}), MOAS "
                  f"{info['moas_rows']} rows (index {info['moas_index']}), |d| <= "
                  f"{max(info['disturbance_bound']):.2e}{extra}")


#: Simulated seconds per wall second of a --bus run unless --speed says otherwise.
_BUS_SPEED = 5.0


def _simulate(args: argparse.Namespace) -> int:
    from agents.hierarchical.nodes import simulate
    from agents.hierarchical.scenario import SCENARIOS, make_setup

    controllers = _controllers(args.controller)
    # Each ratio option is read by some controllers only: refuse one that none of them reads
    # rather than run without it.
    if args.Ni and "dhimpc" not in controllers:
        raise UsageError("--Ni sets the periods of dhimpc only; it is not among the "
                         f"controllers ({', '.join(controllers)}): use --N")
    if args.N is not None and set(controllers) == {"dhimpc"}:
        raise UsageError("--N sets the period of himpc, himpc-dc, hiqp and hinone; dhimpc "
                         "takes --Ni N1,N2,N3")
    # Checked here, not as an argparse type, so that the refusal is one line.
    if args.N is not None and not 1 <= args.N <= MAX_RATIO:
        raise UsageError(f"--N: expected an integer from 1 to {MAX_RATIO}, got {args.N}")
    scenario_name = args.scenario or ("section3" if "dhimpc" in controllers else "section2")
    scenario = SCENARIOS[scenario_name]
    N_sub = _periods(args.Ni) if args.Ni else None
    if args.out and not args.out.endswith((".npz", ".json")):
        raise UsageError(f"--out: expected a file name ending in .npz or .json, got {args.out!r}")
    setup = make_setup(scenario, gain=args.gain, timing=args.timing, N=args.N, N_sub=N_sub,
                       sets=args.sets, topology=args.topology,
                       literal_tightening=args.tightening == "printed")
    if args.t_end is not None and not 0 < args.t_end <= scenario.t_end:
        raise UsageError(f"--t-end: must be in (0, {scenario.t_end:g}], got {args.t_end:g}")
    if args.bus:
        return _simulate_bus(args, controllers, setup, scenario_name)
    if args.kill or args.speed is not None:
        raise UsageError("--kill and --speed apply to --bus runs only")
    if args.t_end is not None:
        from dataclasses import replace

        setup.scenario = replace(scenario, t_end=float(args.t_end))
    results = []
    runs = []
    for c in controllers:
        res = simulate(c, setup)
        results.append(res)
        runs.append(_run_json(c, res, setup))
    if args.out:
        _write_trajectories(args.out, results)
    plots = []
    if args.plots:
        from paracoord.commands import hier_plots

        os.makedirs(args.plots, exist_ok=True)
        plots = hier_plots.simulation_plots(results, setup, args.plots)
    if args.json:
        if len(runs) == 1:
            out = {"scenario": scenario_name, **runs[0]}
        else:
            out = {"scenario": scenario_name, "runs": runs}
        if args.out:
            out["out"] = args.out
        if plots:
            out["plots"] = plots
        print(json.dumps(out))
    else:
        for run in runs:
            _print_run(scenario_name, run)
        if plots:
            print("plots: " + ", ".join(plots))
    return EXIT_OK


def _formulations(args: argparse.Namespace) -> int:
    from paracoord.commands.hier_formulations import run

    return run(args)


def _simulate_bus(args: argparse.Namespace, controllers: list[str], setup: Any,
                  scenario_name: str) -> int:
    from paracoord.commands.hier_bus import bus_violations, run_bus

    if len(controllers) != 1:
        raise UsageError("--bus: give exactly one controller")
    speed = _BUS_SPEED if args.speed is None else args.speed
    t_end = setup.scenario.t_end if args.t_end is None else args.t_end
    check_bus_speed(speed, t_end, "--t-end" if args.t_end is not None else "the scenario's",
                    fastest=MAX_BUS_SPEED)
    if args.kill and not args.kill[1] < t_end:
        raise UsageError(f"--kill: the time {args.kill[1]:g} s is not before the end of the "
                         f"run ({t_end:g} s, --t-end)")
    c = controllers[0]
    run = run_bus(c, setup, scale=1.0 / speed, t_end=args.t_end, kill=args.kill,
                  gain=args.gain, topology=args.topology)
    v = bus_violations(run, setup)
    out = {"scenario": scenario_name, "controller": c, "bus": run.report,
           "max_violation": {k: d["max_violation"] for k, d in v.items()},
           "time_of_max_violation_s": {k: d["time_of_max_s"] for k, d in v.items()},
           "violation_intervals_s": {k: d["intervals_s"] for k, d in v.items()}}
    if args.json:
        print(json.dumps(out))
    else:
        rep = run.report
        eq = rep["lockstep_equal"]
        print(f"{c} over the bus ({scenario_name}, {len(run.t)} lower steps, speed x{speed:g},"
              f" missing steps {rep['missing_steps']}):")
        for name, value in out["max_violation"].items():
            if value > 0:
                print(f"  {name:<12} violated by up to {value:.4f}")
        if not any(v > 0 for v in out["max_violation"].values()):
            print("  no constraint violated (max violation <= 1e-9)")
        if "kill" in rep:
            last = rep["kill"]["last_release_s"]
            last_s = "none" if last is None else f"{last:.3f} s"
            at = rep["kill"]["at_s"]
            # at_s is None if the run ended before the kill time came.
            at_s = "was not killed (the run ended first)" if at is None else \
                f"killed at {at:.2f} s"
            print(f"  {rep['kill']['node']} {at_s} (its last release at {last_s}); the lower "
                  "layer held its reference")
        print(f"  same trajectory as the lock-step run: {eq['equal']} ({eq['steps_compared']} "
              f"steps, max |dx| = {eq['max_abs_state_diff']:.3g})")
        rq = rep["replay_equal"]
        print(f"  same trajectory as the lock-step replay of its "
              f"{sum(rep['timing_faults'].values())} timing faults: {rq['equal']} "
              f"({rq['steps_compared']} steps, max |dx| = {rq['max_abs_state_diff']:.3g})")
    return EXIT_OK


def _run_json(controller: str, res: Any, setup: Any) -> dict[str, Any]:
    v = res.violations()
    times = {name: [s for _, s in st] for name, st in res.solve_times.items()}
    flat = [s for st in times.values() for s in st]
    info: dict[str, Any] = {
        "controller": controller,
        "max_violation": {k: d["max_violation"] for k, d in v.items()},
        "time_of_max_violation_s": {k: d["time_of_max_s"] for k, d in v.items()},
        "violation_intervals_s": {k: d["intervals_s"] for k, d in v.items()},
        "solve_times_s": times,
        # No upper step (a --t-end before the first release): null, not a 0 s "measured".
        "solve_time_stats_s": {"max": max(flat) if flat else None,
                               "mean": float(np.mean(flat)) if flat else None,
                               "steps": len(flat)},
    }
    if controller in ("himpc", "himpc-dc"):
        r = setup.central_rate
        info["N"] = setup.N
        info["dr"] = r.value
        info["dr_used"] = r.lower_bound
    elif controller == "dhimpc":
        info["N"] = list(setup.N_sub)
        info["dr"] = [r.value for r in setup.sub_rates]
        info["dr_used"] = [r.lower_bound for r in setup.sub_rates]
    else:
        info["N"] = setup.N
    return info


def _print_run(scenario: str, run: dict[str, Any]) -> None:
    print(f"{run['controller']} ({scenario}, N={run['N']}, dr used={run.get('dr_used', '-')}):")
    for name, value in run["max_violation"].items():
        if value > 0:
            spans = ", ".join(f"{a:g}-{b:g} s" for a, b in run["violation_intervals_s"][name])
            print(f"  {name:<12} violated by up to {value:.4f} at "
                  f"{run['time_of_max_violation_s'][name]:g} s ({spans})")
    if not any(v > 0 for v in run["max_violation"].values()):
        print("  no constraint violated (max violation <= 1e-9)")
    st = run["solve_time_stats_s"]
    if not st["steps"]:
        print("  upper-layer QP solve time: n/a (no upper-layer step before --t-end)")
        return
    print(f"  upper-layer QP solve time: max {st['max'] * 1e3:.3f} ms, mean "
          f"{st['mean'] * 1e3:.3f} ms over {st['steps']} steps")


def _write_trajectories(path: str, results: Sequence[Any]) -> None:
    arrays: dict[str, np.ndarray] = {}
    for res in results:
        pre = res.controller.replace("-", "_")
        arrays.update({f"{pre}_t": res.t, f"{pre}_x": res.x, f"{pre}_y": res.y,
                       f"{pre}_r": res.r, f"{pre}_p": res.p})
    if path.endswith(".npz"):
        np.savez_compressed(path, **arrays)
    else:
        with open(path, "w") as fh:
            json.dump({k: v.tolist() for k, v in arrays.items()}, fh)


def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timing", choices=("switch", "hold"), default="switch",
                   help="switch: the report's MILP (16)/(39), the new reference acts during the "
                        "N steps; hold: the old one is held (what Theorems 1-2 need)")
    from plants.mass_spring.model import GAINS, TOPOLOGIES

    p.add_argument("--gain", choices=GAINS, default="report",
                   help="lower-layer gain: the printed K (default; report-literal, -vz, "
                        "-blocks, -negated: other readings of it) or our decentralized LQR "
                        "with unit weights on all states (lqr) or on the outputs "
                        "(lqr-outputs)")
    p.add_argument("--topology", choices=TOPOLOGIES, default="chain",
                   help="coupling springs/dampers: chain 1-2-3-4 (default), walls at both "
                        "ends, or a ring")
    p.add_argument("--sets", choices=("translated", "augmented"), default="translated",
                   help="section 2 invariant sets: Omega(0) + G r as in (10)-(11) (default), "
                        "or sections of the reference-augmented MOAS")
    p.add_argument("--tightening", choices=("read", "printed"), default="read",
                   help="dK_y of section 2: the printed 0 in row 8 read as 1 (default) or "
                        "as printed")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--plots", metavar="DIR", type=writable_directory,
                   help="write PNG figures into DIR")


def register(subparsers: Any) -> None:
    """Add ``hier`` with ``table`` and ``simulate`` to an argparse subparsers object."""
    hier = subparsers.add_parser("hier", help="hierarchical multi-rate control (report 2-3)",
                                 description=__doc__.split("\n\n")[1])
    sub = hier.add_subparsers(dest="hier_command", metavar="SUBCOMMAND")
    t = sub.add_parser("table", help="safe reference steps dr(N) (Table 2, Figures 3, 4, 11)")
    t.add_argument("--delta0", help="tightening scales, e.g. 0.1,0.3 (default Table 2's)")
    t.add_argument("--N", help=f"ratios T_H/T_L from 1 to {MAX_RATIO}, e.g. 42,49 or 1-60 "
                   "(default Table 2's)")
    t.add_argument("--section", type=int, choices=(2, 3), default=2,
                   help="2: centralized MILP (16), spring plant; 3: per-subsystem MILP (39), "
                        "damper plant")
    t.add_argument("--method", choices=("milp", "lp"), default="milp",
                   help="milp: the MILP with HiGHS; lp: one LP per facet (exact check)")
    t.add_argument("--transient", action="store_true",
                   help="section 2: also the worst output excess during the N steps after an "
                        "allowed step (LPs), which (16) does not bound")
    _add_common(t)
    t.set_defaults(func=guarded(_table, "paracoord hier"))
    s = sub.add_parser("simulate", help="closed-loop scenario of section 2.6.2 or 3.6.3")
    s.add_argument("--controller", required=True,
                   help="himpc, himpc-dc, hiqp, hinone, dhimpc, or several separated by commas")
    s.add_argument("--scenario", choices=("section2", "section3"),
                   help="default: section3 if dhimpc is among the controllers, else section2")
    s.add_argument("--N", type=int, help="upper period in lower steps, 1 to "
                   f"{MAX_RATIO} (default 49; 42 in section 3)")
    s.add_argument("--Ni", help="DHiMPC periods N1,N2,N3, each 1 to "
                   f"{MAX_RATIO} (default 51,32,25)")
    s.add_argument("--out", metavar="FILE", type=output_file,
                   help="trajectories to FILE (.npz or .json)")
    s.add_argument("--t-end", type=float, help="simulated time to run (default the scenario's)")
    s.add_argument("--bus", action="store_true",
                   help="run the nodes as processes over Zenoh in wall time (a router, the "
                        "plant process and one process per upper layer) and compare with the "
                        "lock-step run")
    s.add_argument("--speed", type=positive_float, default=None,
                   help="--bus: simulated seconds per wall second, at most "
                        f"{MAX_BUS_SPEED:g} (default 5)")
    s.add_argument("--kill", metavar="NAME@SECONDS", type=node_at_time,
                   help="--bus: SIGKILL upper node NAME at that scenario time")
    _add_common(s)
    s.set_defaults(func=guarded(_simulate, "paracoord hier"))
    f = sub.add_parser("formulations",
                       help="tell-tales of each reading of the report's open modelling choices")
    f.add_argument("--only", metavar="KEY,...",
                   help="readings to compute (default all; keys as printed)")
    f.add_argument("--p2", metavar="P,...",
                   help="values of p2(0) in (0.6, 1] for the HiNone and HiQP runs (default 0.7)")
    f.add_argument("--table2", action="store_true",
                   help="also count the Table 2 cells each reading reproduces (40 MILPs each)")
    f.add_argument("--json", action="store_true", help="print one JSON object")
    f.set_defaults(func=guarded(_formulations, "paracoord hier"))
    hier.set_defaults(func=lambda args: print_usage(hier))


def _run(args: argparse.Namespace) -> int:
    return int(args.func(args))


def main(argv: list[str] | None = None) -> int:
    """Run ``hier`` alone (``python -m paracoord.commands.hier table ...``)."""
    parser = argparse.ArgumentParser(prog="paracoord")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "hier":
        argv = ["hier", *argv]
    args = parser.parse_args(argv)
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
