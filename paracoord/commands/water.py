"""``paracoord water``: import EPANET networks and size their MPC QPs.

Subcommands:

- ``paracoord water import NET.inp [-o NET.json] [--skeletonize D] [--max-velocity V]
  [--water-price P] [--energy-price P] [--horizon-pattern H|cycle] ...``: read an
  EPANET file with WNTR, optionally skeletonize it (``wntr.morph.skeletonize``), write a
  ``paracoord-water/1`` file and print the import report (what was defaulted and
  what the flow model does not represent);
- ``paracoord water list``: the standard EPANET networks that ship inside installed
  packages (:mod:`plants.water.epanet_library`), usable by name in ``import``;
- ``paracoord water qp NET.json|NET.inp [--groups G] [--horizon N] [--partition ...]
  [--solve centralized,parametric]``: the size of the network's MPC QP (variables,
  constraints, coupling rows of a G-group partition; ``N`` at most
  :data:`MAX_QP_HORIZON` hours, a week) and, with ``--solve``, the time of one solve
  per method (``coordinator.api.solve``).

Bad input gives one line ``paracoord: error: ...`` (or ``{"status": "error", ...}``
with ``--json``) and exit code 2, never a traceback.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from paracoord.cli_args import int_within, method_list, output_file, positive_int

if TYPE_CHECKING:
    from plants.water.network import Network

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
#: Length units accepted by ``--skeletonize`` and ``--min-diameter`` (metres per unit).
LENGTH_UNITS = {"m": 1.0, "mm": 1e-3, "cm": 1e-2, "in": 0.0254, "ft": 0.3048}
SOLVE_METHODS = ("centralized", "parametric", "lbfgs", "admm")
#: Longest ``water qp --horizon`` (hours): a week of hourly steps, beyond what an
#: operational MPC of a water network looks ahead (typically 24 to 72 h). Larger
#: horizons only reached memory errors (10^10 h) or integer overflows in NumPy.
MAX_QP_HORIZON = 7 * 24
PARTITIONS = ("auto", "metis", "kl", "bfs", "tanks")


def diameter(text: str) -> float:
    """argparse type: a length with an optional unit (``0.3``, ``300mm``, ``12in``), in m."""
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*([a-z]*)\s*", text)
    if not match or match.group(2) not in ("", *LENGTH_UNITS):
        raise argparse.ArgumentTypeError(
            f"expected a diameter such as 0.3 (m), 300mm or 12in, got {text!r}"
        )
    value = float(match.group(1)) * LENGTH_UNITS.get(match.group(2) or "m", 1.0)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"a diameter must be > 0, got {text!r}")
    return value


def horizon_hours(text: str) -> int:
    """argparse type of ``water qp --horizon``: whole hours, 1 to :data:`MAX_QP_HORIZON`."""
    return int_within(text, 1, MAX_QP_HORIZON,
                      f"whole hours from 1 to {MAX_QP_HORIZON} (a week)")


def _number(text: str) -> float:
    try:
        return float(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from err


def pattern_hours(text: str) -> int | None:
    """argparse type of ``--horizon-pattern``: ``cycle`` or a number of hours >= 1."""
    if text == "cycle":
        return None
    try:
        value = int(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"expected 'cycle' or a number of hours, got {text!r}"
        ) from err
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected at least 1 hour, got {text!r}")
    return value


def _error(args: argparse.Namespace, message: str, code: int = EXIT_USAGE) -> int:
    if getattr(args, "json", False):
        print(json.dumps({"status": "error", "message": message}))
    else:
        print(f"paracoord: error: {message}", file=sys.stderr)
    return code


# ------------------------------------------------------------------------- import


def _cmd_import(args: argparse.Namespace) -> int:
    try:
        from plants.water.epanet import EpanetImportError, ImportOptions, import_inp
    except ImportError as exc:  # wntr missing
        return _error(args, f"paracoord water import needs WNTR (pip install wntr): {exc}")
    from plants.water.epanet_library import resolve_inp
    from plants.water.fileformat import save_network
    from plants.water.network import NetworkError

    try:
        inp = resolve_inp(args.inp)
        opts = ImportOptions(
            max_velocity=args.max_velocity,
            water_price=args.water_price,
            energy_price=args.energy_price,
            efficiency=args.efficiency,
            safety_fraction=args.safety_fraction,
            skeletonize=args.skeletonize,
            pattern_hours=args.horizon_pattern,
            keep_closed=args.keep_closed,
            min_diameter=args.min_diameter,
            name=args.name,
        )
        net, report = import_inp(inp, opts)
    except (EpanetImportError, NetworkError) as exc:
        return _error(args, str(exc))
    out = Path(args.output) if args.output else Path(inp.stem + ".json")
    try:
        save_network(net, out)
    except OSError as exc:
        return _error(args, f"cannot write {str(out)!r}: {exc}")
    if args.json:
        print(json.dumps({"status": "ok", "output": str(out), "report": report.to_dict()}))
    else:
        print("\n".join(report.lines()))
        print(f"wrote {out}")
    return EXIT_OK


# ----------------------------------------------------------------------------- qp


def _partition(net: Any, groups: int, how: str) -> Any:
    from plants.water.graph_partition import graph_partition
    from plants.water.partition import auto_partition

    if how == "tanks":
        return auto_partition(net, groups)
    return graph_partition(net, groups, method=how)


def qp_figures(
    net: Any,
    groups: int,
    horizon: int,
    how: str,
    methods: tuple[str, ...],
    progress: bool,
    validate: bool = True,
) -> dict[str, Any]:
    """Size of the MPC QP of ``net`` and one timed solve per method (see the module doc).

    ``validate``: run :func:`protocol.validation.validate_problem` once (timed) before the
    solves; the solves themselves never validate again.
    """
    import numpy as np
    from tqdm import tqdm

    from coordinator.api import solve
    from plants.water.graph_partition import cut_size
    from plants.water.mpc import MpcBuilder, build_centralized_size
    from protocol.validation import validate_problem

    t0 = time.perf_counter()
    partition = _partition(net, groups, how)
    t_part = time.perf_counter() - t0
    t0 = time.perf_counter()
    builder = MpcBuilder(net, partition, horizon=horizon)
    problem = builder.build()
    t_build = time.perf_counter() - t0
    variables, constraints = build_centralized_size(net, horizon, verbose=False)
    out: dict[str, Any] = {
        "network": net.name,
        "counts": net.counts(),
        "actuator_kinds": {
            k: sum(a.kind == k for a in net.actuators) for k in ("pump", "valve", "pipe")
        },
        "horizon": horizon,
        "groups": partition.n_groups,
        "partition": how,
        "interaction_flows": cut_size(net, partition),
        "qp": {
            "variables": variables,
            "constraints": constraints,
            "distributed_variables": problem.n_vars,
            "distributed_constraints": problem.n_constraints,
            "coupling_rows": problem.n_coupling,
        },
        "group_variables": [int(s.n_vars) for s in problem.subproblems],
        "times_s": {"partition": t_part, "build": t_build},
        "solves": {},
    }
    if not methods:
        return out
    if validate:
        t0 = time.perf_counter()
        validate_problem(problem)
        out["times_s"]["validate"] = time.perf_counter() - t0
    flows: dict[str, Any] = {}
    for method in methods:
        bar = tqdm(desc=f"{method}", unit="round", disable=not progress, file=sys.stderr)

        def tick(_info: dict[str, Any], bar: tqdm = bar) -> None:
            bar.update(1)

        t0 = time.perf_counter()
        result = solve(
            problem, method, validate=False, progress=tick if method == "parametric" else None
        )
        wall = time.perf_counter() - t0
        bar.close()
        out["solves"][method] = {
            "status": result.status,
            "iterations": int(result.iterations),
            "effective_iterations": float(result.effective_iterations),
            "wall_time_s": wall,
            "solve_time_s": float(result.solve_time_s),
        }
        if result.x:
            flows[method] = builder.layout.flows(result.x)
    if "centralized" in flows:
        ref = flows["centralized"]
        span = float(np.ptp(ref)) or 1.0
        for method, f in flows.items():
            if method != "centralized":
                diff = float(np.max(np.abs(f - ref)))
                out["solves"][method]["max_flow_diff"] = diff
                out["solves"][method]["max_flow_diff_over_range"] = diff / span
    return out


def _format_qp(fig: dict[str, Any]) -> str:
    c, qp = fig["counts"], fig["qp"]
    kinds = fig["actuator_kinds"]
    lines = [
        f"{fig['network']}: {c['tanks']} tanks, {c['sources']} sources, {c['complex_nodes']} "
        f"complex nodes, {c['demands']} demands, {c['actuators']} actuators ({kinds['pipe']} "
        f"pipes, {kinds['pump']} pumps, {kinds['valve']} valves)",
        f"MPC QP, horizon {fig['horizon']} h: {qp['variables']} variables, "
        f"{qp['constraints']} constraints (centralized)",
        f"{fig['groups']} groups ({fig['partition']}): {fig['interaction_flows']} interaction "
        f"flows, {qp['coupling_rows']} coupling rows, {qp['distributed_variables']} variables "
        f"(group sizes {min(fig['group_variables'])}..{max(fig['group_variables'])})",
    ]
    times = fig["times_s"]
    lines.append(
        "times: " + ", ".join(f"{k} {v:.3f} s" for k, v in times.items())
    )
    for method, row in fig["solves"].items():
        extra = ""
        if "max_flow_diff" in row:
            extra = (
                f", max flow diff {row['max_flow_diff']:.2e} m3/h "
                f"({row['max_flow_diff_over_range']:.1e} of the range)"
            )
        lines.append(
            f"{method:<12} {row['status']}: {row['iterations']} iterations "
            f"({row['effective_iterations']:.2f} effective), {row['wall_time_s']:.3f} s wall, "
            f"{row['solve_time_s']:.3f} s solve{extra}"
        )
    return "\n".join(lines)


def _qp_network(text: str) -> Network:
    """The network of ``water qp NET``: a file, else a generated network by name."""
    from plants.water.network import NetworkError
    from plants.water.network_source import (
        GENERATED_NETWORKS,
        input_file_problem,
        load_network_source,
    )

    path = Path(text)
    if not path.exists() and text in GENERATED_NETWORKS:
        return load_network_source(text, None)
    problem = input_file_problem(path)
    if problem == "no such file":
        problem += f", and not a generated network ({', '.join(GENERATED_NETWORKS)})"
    if problem is not None:
        raise NetworkError(f"NET {text!r}: {problem}")
    return load_network_source(None, text)


def _cmd_qp(args: argparse.Namespace) -> int:
    from plants.water.network import NetworkError
    from plants.water.partition import PartitionError

    try:
        methods = () if args.solve is None else method_list(args.solve, SOLVE_METHODS, "--solve")
    except ValueError as err:
        return _error(args, str(err))
    try:
        net = _qp_network(args.network_file)
        fig = qp_figures(
            net, args.groups, args.horizon, args.partition, methods, not args.no_progress,
            validate=not args.no_validate,
        )
    except (NetworkError, PartitionError) as exc:
        return _error(args, str(exc))
    if args.json:
        print(json.dumps({"status": "ok", **fig}))
    else:
        print(_format_qp(fig))
    failed = [m for m, row in fig["solves"].items() if row["status"] != "optimal"]
    return EXIT_FAILED if failed else EXIT_OK


# ----------------------------------------------------------------------------- list


def _cmd_list(args: argparse.Namespace) -> int:
    from plants.water.epanet_library import SHIPPED, available

    found = available()
    rows = [
        {"name": name, "package": pkg, "path": str(found[name]) if name in found else None,
         "description": desc}
        for name, (pkg, _rel, desc) in SHIPPED.items()
    ]
    if args.json:
        print(json.dumps({"status": "ok", "networks": rows}))
        return EXIT_OK
    for row in rows:
        where = row["path"] or f"(pip install {row['package']})"
        print(f"{row['name']:<9} {row['description']}\n          {where}")
    return EXIT_OK


# ------------------------------------------------------------------------- parser


def _add_import(sub: argparse._SubParsersAction) -> None:
    from plants.water.epanet import (
        DEFAULT_MAX_VELOCITY,
        DEFAULT_SAFETY_FRACTION,
        DEFAULT_WATER_PRICE,
    )

    p = sub.add_parser(
        "import", help="EPANET .inp -> paracoord-water/1 JSON, with an import report"
    )
    p.add_argument("inp", metavar="NET.inp",
                   help="EPANET input file, or the name of a shipped network (water list)")
    p.add_argument("-o", "--output", default=None, type=output_file,
                   help="output file (default: NET.json in the current directory)")
    p.add_argument("--skeletonize", type=diameter, default=None, metavar="D",
                   help="skeletonize with wntr.morph.skeletonize: pipes up to diameter D "
                        "(metres, or with a unit: 300mm, 12in)")
    p.add_argument("--max-velocity", type=_number, default=DEFAULT_MAX_VELOCITY, metavar="V",
                   help=f"m/s; flow limit of pipes and valves (default {DEFAULT_MAX_VELOCITY})")
    p.add_argument("--water-price", type=_number, default=DEFAULT_WATER_PRICE, metavar="P",
                   help=f"per m3 at every reservoir (default {DEFAULT_WATER_PRICE})")
    p.add_argument("--energy-price", type=_number, default=None, metavar="P",
                   help="per kWh for every pump (default: the file's, else 0.1)")
    p.add_argument("--efficiency", type=_number, default=None, metavar="E",
                   help="pump efficiency in (0, 1] for every pump (default: the file's)")
    p.add_argument("--safety-fraction", type=_number, default=DEFAULT_SAFETY_FRACTION,
                   metavar="F", help="safety volume as a fraction of a tank's range "
                   f"(default {DEFAULT_SAFETY_FRACTION})")
    p.add_argument("--horizon-pattern", type=pattern_hours, default=None, metavar="H",
                   help="hours of every resampled EPANET pattern (demands, energy): 'cycle' "
                        "(default: the pattern's own cycle) or a number of hours from EPANET "
                        "time 0; the default night/day tariff stays 24 h")
    p.add_argument("--keep-closed", action="store_true",
                   help="keep pipes and valves that are closed and opened by no control")
    p.add_argument("--min-diameter", type=diameter, default=None, metavar="D",
                   help="thinner pipes and valves get diameter D for their flow limit "
                        "(placeholder pipes of design problems such as Anytown)")
    p.add_argument("--name", default=None, help="network name (default: the file's stem)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_import)


def _add_qp(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("qp", help="size of a network's MPC QP; optionally time one solve")
    p.add_argument("network_file", metavar="NET",
                   help="paracoord-water/1 JSON, EPANET .inp, or a generated network "
                   "(dwn3, medium, barcelona)")
    p.add_argument("--groups", type=positive_int, default=8, help="local MPC agents (8)")
    p.add_argument("--horizon", type=horizon_hours, default=24,
                   help=f"MPC horizon, hours (24; at most {MAX_QP_HORIZON})")
    p.add_argument("--partition", choices=PARTITIONS, default="auto",
                   help="graph partitioner (auto: METIS if installed), or 'tanks' for the "
                        "tank groups of the generated networks")
    p.add_argument("--solve", default=None, metavar="METHODS",
                   help=f"comma-separated methods to time once: {','.join(SOLVE_METHODS)}")
    p.add_argument("--no-validate", action="store_true",
                   help="skip the problem validation before --solve (its convexity check "
                        "computes each subproblem's smallest Hessian eigenvalue)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_qp)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``paracoord water`` (``import``, ``qp``, ``list``) to a subparsers object."""
    water = subparsers.add_parser("water", help="water networks: EPANET import, QP sizes")
    sub = water.add_subparsers(dest="water_command", metavar="SUBCOMMAND")
    _add_import(sub)
    _add_qp(sub)
    p = sub.add_parser("list", help="standard EPANET networks shipped with installed packages")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=_cmd_list)
    water.set_defaults(func=lambda args: _error(args, "give a subcommand: import, qp or list"))


def main(argv: list[str] | None = None) -> int:
    """Run ``paracoord water ...`` (``argv`` without the program name)."""
    parser = argparse.ArgumentParser(prog="paracoord")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    register(sub)
    args = parser.parse_args(argv)
    if not hasattr(args, "func"):
        parser.print_usage(sys.stderr)
        return EXIT_USAGE
    return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
