"""``paracoord node`` (a process running periodic nodes) and ``paracoord nodes list|demo``."""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

from paracoord.cli_args import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    key_name,
    node_at_time,
    nonnegative_int,
    positive_seconds,
)
from protocol import keys

__all__ = ["register"]


def _node(args: argparse.Namespace) -> int:
    from runtime.node_process import run_node_process

    return run_node_process(args)


def _list(args: argparse.Namespace) -> int:
    from protocol.bus.base import BusError
    from protocol.bus.zenoh_bus import ZenohBus, zenoh_options_from_args
    from protocol.status import Heartbeat
    from runtime.latest import LatestSamples
    from runtime.process import DEFAULT_ENDPOINT

    try:
        keys.check_name(args.deployment, "deployment")
    except ValueError as exc:
        print(f"paracoord nodes list: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    options = zenoh_options_from_args(args, default_connect=[DEFAULT_ENDPOINT])
    try:
        with ZenohBus(options) as bus:
            beats = LatestSamples(bus, f"paracoord/{args.deployment}/status/**", Heartbeat)
            alive = bus.alive(keys.alive_prefix(args.deployment), timeout=args.wait)
            import time

            time.sleep(args.wait)  # let one round of heartbeats arrive
            rows = []
            for key in sorted(alive):
                parsed = keys.parse_alive_key(args.deployment, key)
                if parsed is None:
                    continue
                kind, name = parsed
                hb = beats.get(keys.status_key(args.deployment, kind, name))
                rows.append({"kind": kind, "id": name,
                             "heartbeat_age_s": beats.age(keys.status_key(args.deployment,
                                                                          kind, name)),
                             "period_s": None if hb is None else hb.value.period_s,
                             "steps": None if hb is None else hb.value.steps,
                             "overruns": None if hb is None else hb.value.overruns,
                             "timing_faults": None if hb is None else hb.value.timing_faults,
                             "stale_inputs": [] if hb is None else
                             [i.port for i in hb.value.inputs if i.stale]})
            beats.close()
    except BusError as exc:
        print(f"paracoord nodes list: error: {exc}", file=sys.stderr)
        return EXIT_FAILED
    if args.json:
        print(json.dumps({"deployment": args.deployment, "nodes": rows}))
    else:
        print(f"{'kind':<12} {'id':<20} {'period':>8} {'steps':>7} {'overruns':>8} "
              f"{'timing':>7} {'heartbeat':>10}  stale inputs")
        for r in rows:
            age = "-" if r["heartbeat_age_s"] is None else f"{r['heartbeat_age_s']:.1f} s"
            period = "-" if r["period_s"] is None else f"{r['period_s']:g} s"
            print(f"{r['kind']:<12} {r['id']:<20} {period:>8} {r['steps'] or '-':>7} "
                  f"{r['overruns'] if r['overruns'] is not None else '-':>8} "
                  f"{r['timing_faults'] if r['timing_faults'] is not None else '-':>7} {age:>10}  "
                  f"{','.join(r['stale_inputs']) or '-'}")
    return EXIT_OK


def _demo(args: argparse.Namespace) -> int:
    from paracoord.launch import LaunchError
    from paracoord.nodes_demo import run_lockstep_demo, run_process_demo

    duration = args.duration if args.duration is not None else (8.0 if args.bus else 30.0)
    if not args.bus:
        if args.kill:
            print("paracoord nodes demo: error: --kill needs --bus", file=sys.stderr)
            return EXIT_USAGE
        report = run_lockstep_demo(duration, args.seed)
    else:
        if args.kill and args.kill[1] >= duration:
            print(f"paracoord nodes demo: error: --kill at {args.kill[1]:g} s is not before "
                  f"the end of the run ({duration:g} s)", file=sys.stderr)
            return EXIT_USAGE
        try:
            report = run_process_demo(duration, args.seed, kill=args.kill).report
        except ValueError as exc:  # a bad --kill name
            print(f"paracoord nodes demo: error: {exc}", file=sys.stderr)
            return EXIT_USAGE
        except LaunchError as exc:
            print(f"paracoord nodes demo: error: {exc}", file=sys.stderr)
            return EXIT_FAILED
    if args.json:
        print(json.dumps(report, default=str))
    else:
        _print_demo(report)
    return EXIT_OK


def _print_demo(report: dict[str, Any]) -> None:
    print(f"mode: {report['mode']}, seed {report['seed']}")
    if "sha256" in report:
        print(f"{report['samples']} samples in {report['duration_s']:g} s simulated "
              f"({report['wall_time_s']:.3f} s wall), sha256 {report['sha256']}")
    for name, node in report["nodes"].items():
        print(f"  {name:<9} {node['kind']:<11} every {node['period_s']:g} s: {node['steps']} "
              f"steps, {node['overruns']} overruns, max step {node['max_step_ms']:.2f} ms")
        for inp in node["inputs"]:
            age = inp["max_arrival_age_s"]
            print(f"    input {inp['port']:<7} from {inp['source']}: {inp['received']} received, "
                  f"{inp['gaps']} gaps, {inp['reordered']} reordered, max age on arrival "
                  f"{'-' if age is None else f'{age * 1e3:.1f} ms'}"
                  + (f", stale (detected at {inp['stale_detected_t']:.3f})" if inp["stale"]
                     else ""))
    for topic, obs in report.get("observed", {}).items():
        print(f"  observed {topic}: {obs['samples']} samples, in order {obs['in_order']}, "
              f"max age on arrival {obs['max_arrival_age_s'] * 1e3:.1f} ms "
              f"(period {obs['period_s']:g} s)")
    if "replay_equal" in report:
        print(f"  same as the node code in this process: {report['replay_equal']}")
    if "kill" in report:
        k = report["kill"]
        detected = ", ".join(f"by {who} after {d:.3f} s"
                             for who, d in k["stale_detected_after_s"].items()) or "never"
        gone = k["token_gone_after_s"]
        print(f"  killed {k['node']} (every {k['period_s']:g} s) at +{k['at_s']:.2f} s: "
              f"reported stale {detected}; liveliness token gone after "
              f"{'-' if gone is None else f'{gone:.3f} s'}")


def register(subparsers: Any) -> None:
    """Add ``node`` and ``nodes`` to the top-level subparsers."""
    from paracoord.commands.service import guard
    from protocol.bus.zenoh_bus import add_zenoh_arguments
    from runtime.node_process import add_node_arguments

    p = subparsers.add_parser("node", help="Run periodic nodes (from a factory) over Zenoh.",
                              description="Run the nodes returned by MODULE:FUNCTION(**params) "
                              "in wall time over Zenoh: subscriptions, stamped samples, "
                              "heartbeats, liveliness by kind.")
    add_node_arguments(p)
    p.set_defaults(func=guard("node", _node))

    nodes = subparsers.add_parser("nodes", help="List live nodes of every kind; node demo.")
    sub = nodes.add_subparsers(dest="nodes_command", metavar="ACTION")
    sub.required = True
    p = sub.add_parser("list", help="Live roles of a deployment by kind, with heartbeats.")
    p.add_argument("--deployment", "-d", type=key_name,
                   default=os.environ.get("PARACOORD_DEPLOYMENT", "default"))
    p.add_argument("--wait", type=positive_seconds, default=1.5, metavar="SECONDS",
                   help="How long to listen for heartbeats (default 1.5 s).")
    p.add_argument("--json", action="store_true")
    add_zenoh_arguments(p)
    p.set_defaults(func=guard("nodes list", _list))

    p = sub.add_parser("demo", help="Three periodic nodes (0.25 s, 1 s, 1.5 s): lock-step, or "
                       "processes over Zenoh with --bus.")
    p.add_argument("--bus", action="store_true",
                   help="One process per node over Zenoh in wall time (default: lock-step).")
    p.add_argument("--duration", type=positive_seconds, default=None, metavar="SECONDS",
                   help="Simulated (default 30) or wall (default 8) seconds.")
    p.add_argument("--seed", type=nonnegative_int, default=0)
    p.add_argument("--kill", type=node_at_time, default=None, metavar="NAME@SECONDS",
                   help="With --bus: SIGKILL node NAME after SECONDS.")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=guard("nodes demo", _demo))
