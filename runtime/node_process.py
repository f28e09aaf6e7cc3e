"""A process running periodic nodes in wall time over Zenoh (``paracoord node FACTORY``).

The nodes come from a factory, ``MODULE:FUNCTION`` called with the keyword
arguments of ``--params`` (a JSON object); it returns one
:class:`~runtime.node.Node` or a list of them. Every family of periodic agents
(the demo nodes of :mod:`runtime.examples`, hierarchical controllers, UAV
planners and stabilizers, simulators) runs through this one entry, so each
node is one OS process (or several nodes share one) with the same code as in
a lock-step simulation.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from collections.abc import Callable
from typing import Any

from protocol import keys
from runtime.arg_types import key_name, positive_seconds
from runtime.node import Node, NodeError
from runtime.process import (
    DEFAULT_ENDPOINT,
    ProcessRuntime,
    add_limit_arguments,
    add_runtime_arguments,
    announce_ready,
    limits_from_args,
    setup_logging,
)

__all__ = ["add_node_arguments", "load_factory", "make_nodes", "run_node_process"]

log = logging.getLogger("paracoord.node")


def load_factory(spec: str) -> Callable[..., Any]:
    """The callable named by ``MODULE:FUNCTION``.

    Raises
    ------
    ValueError
        If the spec is malformed, the module cannot be imported or has no such callable.
    """
    module_name, sep, func_name = spec.partition(":")
    if not sep or not module_name or not func_name:
        raise ValueError(f"node factory {spec!r}: expected MODULE:FUNCTION")
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise ValueError(f"node factory {spec!r}: cannot import {module_name!r}: {exc}") from None
    factory = getattr(module, func_name, None)
    if not callable(factory):
        raise ValueError(f"node factory {spec!r}: {module_name!r} has no callable {func_name!r}")
    return factory


def make_nodes(spec: str, params: dict[str, Any]) -> list[Node]:
    """Call the factory ``spec`` with ``params``; the nodes it returns.

    Raises
    ------
    ValueError
        If the factory fails or returns something that is not a node.
    """
    factory = load_factory(spec)
    try:
        made = factory(**params)
    except (TypeError, ValueError, NodeError) as exc:
        raise ValueError(f"node factory {spec!r} with {params}: {exc}") from None
    nodes = list(made) if isinstance(made, list | tuple) else [made]
    if not nodes or not all(isinstance(n, Node) for n in nodes):
        raise ValueError(f"node factory {spec!r} must return a Node or a list of Nodes")
    return nodes


def add_node_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``paracoord node``."""
    from protocol.bus.zenoh_bus import add_zenoh_arguments

    parser.add_argument("factory", metavar="MODULE:FUNCTION",
                        help="Node factory, e.g. runtime.examples:make_node.")
    parser.add_argument("--params", default="{}", metavar="JSON",
                        help='Keyword arguments of the factory, e.g. \'{"role": "signal"}\'.')
    parser.add_argument("--deployment", "-d", type=key_name,
                        default=os.environ.get("PARACOORD_DEPLOYMENT", "default"),
                        help="Deployment name (default $PARACOORD_DEPLOYMENT or 'default').")
    parser.add_argument("--status-period", type=positive_seconds, default=1.0, metavar="SECONDS",
                        help="Least time between two heartbeats of a node (default 1 s).")
    add_limit_arguments(parser)
    add_zenoh_arguments(parser)
    add_runtime_arguments(parser)


def run_node_process(args: argparse.Namespace) -> int:
    """Entry of ``paracoord node`` (returns the exit code)."""
    from protocol.bus.base import BusError
    from protocol.bus.zenoh_bus import ZenohBus, zenoh_options_from_args
    from runtime.clock import WallClock
    from runtime.host import NodeHost
    from runtime.wallclock import WallClockRunner

    setup_logging(args.log_level)
    runtime = ProcessRuntime(args.parent_pid).install()
    try:
        try:
            params = json.loads(args.params)
        except json.JSONDecodeError as err:
            raise ValueError(f"--params: not valid JSON: {err}") from None
        if not isinstance(params, dict):
            raise ValueError("--params must be a JSON object")
        keys.check_name(args.deployment, "deployment")
        nodes = make_nodes(args.factory, params)
        limits = limits_from_args(args)
        if args.status_period <= 0:
            raise ValueError("--status-period must be positive")
    except (ValueError, json.JSONDecodeError) as exc:
        print(f"paracoord node: error: {exc}", file=sys.stderr)
        return 2
    options = zenoh_options_from_args(args, default_connect=[DEFAULT_ENDPOINT])
    clock = WallClock()
    try:
        with ZenohBus(options) as bus:
            hosts: list[NodeHost] = []
            try:
                hosts = [NodeHost(n, bus, args.deployment, clock, limits=limits,
                                  status_period_s=args.status_period) for n in nodes]
                runner = WallClockRunner(hosts).start()
            except Exception:
                for host in hosts:
                    host.close()
                raise
            try:
                names = ", ".join(f"{n.name} ({n.kind}, every {n.period_s:g} s)" for n in nodes)
                announce_ready("node", f"running {names} in deployment {args.deployment!r} "
                                       f"via {options.describe()}")
                reason = runtime.wait()
                log.info("node process stopping: %s", reason)
            finally:
                runtime.exit_deadline()
                runner.close()
    except BusError as exc:
        print(f"paracoord node: error: {exc}", file=sys.stderr)
        return 1
    return 0
