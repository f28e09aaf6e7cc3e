"""Subcommands of the distributed service: ``agent``, ``coordinator``, ``router``, ``launch``
and ``submit``.

:func:`register` adds them to the ``paracoord`` subparsers. Every subparser sets
``func=handler`` where ``handler(args) -> int`` returns the exit code; handlers
print clear messages, never a traceback (:func:`guard`).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Callable
from typing import Any

from paracoord.cli_args import agent_count, key_name, positive_seconds
from protocol import keys

__all__ = ["guard", "register"]

Handler = Callable[[argparse.Namespace], int]


def guard(name: str, handler: Handler) -> Handler:
    """Run ``handler``; an unexpected exception becomes a one-line message and exit code 1."""

    def run(args: argparse.Namespace) -> int:
        try:
            return int(handler(args) or 0)
        except KeyboardInterrupt:
            print(f"paracoord {name}: interrupted", file=sys.stderr)
            return 130
        except Exception as exc:
            print(f"paracoord {name}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1

    return run


# ----------------------------------------------------------------- handlers


def _agent(args: argparse.Namespace) -> int:
    from agents.qp.process import run_agent

    return run_agent(args)


def _coordinator(args: argparse.Namespace) -> int:
    from coordinator.service import run_coordinator

    return run_coordinator(args)


def _router(args: argparse.Namespace) -> int:
    from paracoord.router import run_router

    return run_router(args)


def _launch(args: argparse.Namespace) -> int:
    from paracoord.launch import run_launch

    return run_launch(args)


def _read_updates(path: str) -> tuple[dict[str, dict[str, Any]], list[float] | None, bool]:
    """``{"updates": {"s0": {"f": [...], "ub": [...]}}, "n": [...], "warm_start": true}``."""
    from protocol.json_file import read_json_file

    doc = read_json_file(path, "--update file")
    if not isinstance(doc, dict):
        raise ValueError("--update: an update file holds one JSON object")
    unknown = set(doc) - {"updates", "n", "warm_start"}
    if unknown:
        raise ValueError(f"unknown key(s) {sorted(unknown)} in {path} "
                         "(allowed: updates, n, warm_start)")
    updates = doc.get("updates", {})
    if not isinstance(updates, dict):
        raise ValueError("'updates' maps subproblem names to {field: vector}")
    for name, fields in updates.items():
        if not isinstance(fields, dict):
            raise ValueError(f"updates[{name!r}] must map field names to vectors")
        bad = set(fields) - {"f", "b", "beq", "lb", "ub"}
        if bad:
            raise ValueError(f"updates[{name!r}]: unknown field(s) {sorted(bad)} "
                             "(allowed: f, b, beq, lb, ub)")
        for field, vector in fields.items():
            _check_numbers(vector, f"updates[{name!r}][{field!r}]")
    if doc.get("n") is not None:
        _check_numbers(doc["n"], "'n'")
    warm = doc.get("warm_start", True)
    if not isinstance(warm, bool):
        raise ValueError(f"'warm_start' must be true or false, got {warm!r}")
    return updates, doc.get("n"), warm


def _check_numbers(vector: Any, where: str) -> None:
    """A vector of an update file is a list of numbers (``null`` would become NaN)."""
    if not isinstance(vector, list):
        raise ValueError(f"{where} must be a list of numbers, got {type(vector).__name__}")
    for i, value in enumerate(vector):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ValueError(f"{where}[{i}] must be a number, got {json.dumps(value)}")


#: Kinds of a coordinator's refusal that are the input's fault (exit 2, as for a bad file).
_INPUT_REFUSALS = frozenset({"invalid_problem", "protocol", "not_assigned"})


def _submit(args: argparse.Namespace) -> int:
    import numpy as np

    from coordinator.client import Client, ServiceError
    from protocol.bus.base import BusError
    from protocol.bus.zenoh_bus import ZenohBus, zenoh_options_from_args
    from runtime.process import DEFAULT_ENDPOINT

    problem = None
    updates: dict[str, dict[str, Any]] = {}
    n = None
    warm = True
    try:
        if args.problem:
            from protocol.qpformat import load_problem

            problem = load_problem(args.problem)
        elif args.update:
            updates, n, warm = _read_updates(args.update)
    except (OSError, ValueError) as exc:
        print(f"paracoord submit: error: {exc}", file=sys.stderr)
        return 2
    options = zenoh_options_from_args(args, default_connect=[DEFAULT_ENDPOINT])
    try:
        with ZenohBus(options) as bus, Client(bus, args.deployment, timeout_s=args.timeout,
                                              coordinator=args.coordinator) as client:
            if args.status:
                st = client.status()
                print(json.dumps(st.model_dump(mode="json")) if args.json else _status_text(st))
                return 0
            if problem is not None:
                from coordinator.parametric import ParametricSettings

                settings = ParametricSettings(cold_start=args.cold_start)
                result = client.solve(problem, settings, agents=args.agents,
                                      discover_timeout_s=args.discover_timeout)
            else:
                result = client.update(updates, None if n is None else np.asarray(n, float),
                                       warm_start=warm)
    except ServiceError as exc:
        print(f"paracoord submit: error: {exc}", file=sys.stderr)
        return 2 if exc.kind in _INPUT_REFUSALS else 1
    except BusError as exc:
        print(f"paracoord submit: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result.to_json()))
    else:
        print(f"status: {result.status}\nobjective: {result.objective}\n"
              f"rounds: {result.iterations}\ncoupling residual: {result.coupling_residual:.3e}\n"
              f"solve time: {result.solve_time_s:.3f} s"
              + (f"\nmessage: {result.message}" if result.message else ""))
    return 0 if result.status == "optimal" else 3


def _status_text(st: Any) -> str:
    lines = [f"deployment {st.deployment}: coordinator pid {st.pid}, problem {st.problem_id}, "
             f"{st.solves} solve(s), last status {st.last_status}"]
    for a in st.agents:
        age = "-" if a.heartbeat_age_s is None else f"{a.heartbeat_age_s:.1f} s"
        lines.append(f"  agent {a.id}: {'alive' if a.alive else 'gone'}, heartbeat {age}, "
                     f"subproblems {','.join(a.subproblems) or '-'}")
    return "\n".join(lines)


# ----------------------------------------------------------------- registration


def register(subparsers: Any) -> None:
    """Add ``agent``, ``coordinator``, ``router``, ``launch`` and ``submit`` to ``subparsers``."""
    from agents.qp.process import add_agent_arguments
    from coordinator.service import add_coordinator_arguments
    from paracoord.launch import FAMILIES, add_launch_arguments
    from protocol.bus.zenoh_bus import add_zenoh_arguments
    from runtime.process import add_runtime_arguments

    p = subparsers.add_parser("agent", help="Serve local agents on the bus.",
                              description="Serve one or several agent ids on the bus: "
                              "liveliness token, queryables, heartbeat, warm-start cache.")
    add_agent_arguments(p)
    p.set_defaults(func=guard("agent", _agent))

    p = subparsers.add_parser("coordinator", help="Run the coordinator service.",
                              description="Discover agents by liveliness, assign subproblems, "
                              "run the Newton loop over the bus, serve client requests.")
    add_coordinator_arguments(p)
    p.set_defaults(func=guard("coordinator", _coordinator))

    p = subparsers.add_parser("router", help="Run a Zenoh router (no zenohd needed).",
                              description="A Zenoh session in router mode, multicast "
                              "scouting off, explicit listen endpoints.")
    add_zenoh_arguments(
        p, modes=(),
        listen_help="Listen endpoint (repeatable; default tcp/127.0.0.1:7447; use "
        "tcp/0.0.0.0:7447 for multi-host).",
        connect_help="Other router to connect to (repeatable).",
        config_help="A Zenoh JSON5 configuration file (e.g. docker/zenoh-router.json5).")
    p.add_argument("--deployment", "-d", type=key_name, default=None,
                   help="Declare the router alive in this deployment.")
    add_runtime_arguments(p)
    p.set_defaults(func=guard("router", _router))

    p = subparsers.add_parser("launch", help="Start router, coordinator and agents; solve.",
                              description="Start router, coordinator and agents as separate "
                              "processes on loopback, solve one problem, print the result, stop "
                              "everything (also on Ctrl-C).")
    fams = p.add_subparsers(dest="family", metavar="FAMILY")
    fams.required = True
    for fam in FAMILIES.values():
        fp = fams.add_parser(fam.name, help=fam.help, description=fam.help)
        fam.add_arguments(fp)
        add_launch_arguments(fp)
        fp.set_defaults(func=guard(f"launch {fam.name}", _launch))

    p = subparsers.add_parser("submit", help="Submit a problem or an update to a coordinator.",
                              description="Submit a problem file, or a parameter update of the "
                              "assigned problem, to a running coordinator; print the result.")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("problem", nargs="?", default=None, metavar="FILE",
                      help="A paracoord-qp problem file.")
    what.add_argument("--update", metavar="JSON", default=None,
                      help='Update file: {"updates": {"s0": {"f": [...]}}, "n": [...]}.')
    what.add_argument("--status", action="store_true", help="Print the coordinator's status.")
    p.add_argument("--deployment", "-d", type=key_name,
                   default=os.environ.get("PARACOORD_DEPLOYMENT", "default"),
                   help="Deployment name (default $PARACOORD_DEPLOYMENT or 'default').")
    p.add_argument("--coordinator", type=key_name, default=keys.DEFAULT_COORDINATOR,
                   help=f"Name of the coordinator (default {keys.DEFAULT_COORDINATOR!r}).")
    p.add_argument("--agents", type=agent_count, default=None,
                   help="Wait for this many agent ids.")
    p.add_argument("--discover-timeout", type=positive_seconds, default=30.0,
                   metavar="SECONDS",
                   help="How long the coordinator waits for agents (default 30 s).")
    p.add_argument("--timeout", type=positive_seconds, default=600.0, metavar="SECONDS",
                   help="Deadline of the request (default 600 s).")
    p.add_argument("--cold-start", choices=("none", "interior_point"), default="none",
                   help="Start of a submitted problem's solve: exact Newton steps from zeros "
                        "(default) or the distributed interior-point method first.")
    p.add_argument("--json", action="store_true", help="Print JSON.")
    add_zenoh_arguments(p)
    p.set_defaults(func=guard("submit", _submit))
