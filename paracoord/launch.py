"""``paracoord launch FAMILY ...``: router, coordinator and agents as OS processes on loopback.

The launcher builds a :class:`~protocol.problem.CoupledProblem` with the
family's builder, starts a router, a coordinator and ``--agents`` agent
processes (each serving one or more agent ids), submits the problem through
the client API, shows progress, prints the result table and shuts everything
down: also on Ctrl-C, on SIGTERM and on an error. Children run with
``--parent-pid`` so that they exit by themselves if the launcher is killed.

Adding a problem family is one entry in :data:`FAMILIES`::

    register_family(Family("water", "Water network MPC", add_water_arguments, build_water))

where ``add_water_arguments(parser)`` adds the family's flags and
``build_water(args) -> CoupledProblem`` builds the problem.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from coordinator.parametric import ParametricSettings
from coordinator.result import SolveResult
from paracoord.cli_args import (
    nonnegative_int,
    port_number,
    positive_float,
    positive_int,
    writable_directory,
)
from protocol.problem import CoupledProblem

__all__ = [
    "FAMILIES",
    "Family",
    "LaunchError",
    "LaunchOutcome",
    "ProcessGroup",
    "Terminated",
    "child_argv",
    "launch",
    "register_family",
    "result_table",
    "run_launch",
    "water_problem",
]

#: Module whose ``__main__`` runs the paracoord subcommands in child processes.
CHILD_MODULE = "paracoord.cli"


class LaunchError(RuntimeError):
    """A child process failed to start or died."""


# ----------------------------------------------------------------- problem families


@dataclass(frozen=True)
class Family:
    """A problem family the launcher can build.

    Attributes
    ----------
    name : str
        Subcommand name (``paracoord launch NAME``).
    help : str
        One-line description.
    add_arguments : callable
        ``add_arguments(parser)`` adds the family's own flags.
    build : callable
        ``build(args) -> CoupledProblem``.
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    build: Callable[[argparse.Namespace], CoupledProblem]


#: Problem families by name.
FAMILIES: dict[str, Family] = {}


def register_family(family: Family) -> None:
    """Add (or replace) a family in :data:`FAMILIES`."""
    FAMILIES[family.name] = family


def _random_arguments(parser: argparse.ArgumentParser) -> None:
    from plants.random_qp import KINDS

    parser.add_argument("--subsystems", "-s", type=positive_int, default=4,
                        help="Subproblems (default 4).")
    parser.add_argument("--size", type=positive_int, default=10, help="Variables per subproblem "
                        "(default 10).")
    parser.add_argument("--coupling", type=nonnegative_int, default=None,
                        help="Coupling rows (default: 2 per subproblem).")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="Seed (default 0).")
    parser.add_argument("--kind", default="generic", choices=KINDS,
                        help="Generator kind (default generic).")


def _random_build(args: argparse.Namespace) -> CoupledProblem:
    from plants.random_qp import random_problem

    coupling = args.coupling if args.coupling is not None else 2 * args.subsystems
    return random_problem(args.subsystems, args.size, coupling, args.seed, kind=args.kind)


def _file_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("problem", metavar="FILE", help="A paracoord-qp file (.json, .msgpack).")


def _file_build(args: argparse.Namespace) -> CoupledProblem:
    from protocol.qpformat import load_problem

    return load_problem(args.problem)


WATER_NETWORKS = ("dwn3", "medium", "barcelona")


def _water_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--network", choices=WATER_NETWORKS, default="barcelona",
                        help="Network (default barcelona).")
    parser.add_argument("--network-file", default=None, metavar="FILE",
                        help="A paracoord-water/1 file (paracoord water import) or an EPANET "
                        ".inp; overrides --network.")
    parser.add_argument("--scale", type=positive_int, default=1,
                        help="Copies of the Barcelona-size network (default 1).")
    parser.add_argument("--horizon", type=positive_int, default=24, help="MPC horizon in hours "
                        "(default 24).")
    parser.add_argument("--groups", type=positive_int, default=None,
                        help="Local MPC agents (tank groups; default: one per agent process).")
    parser.add_argument("--seed", type=nonnegative_int, default=0,
                        help="Network generator seed.")


def _water_build(args: argparse.Namespace) -> CoupledProblem:
    groups = args.groups or max(2, getattr(args, "agents", 2) or 2)
    return water_problem(args.network, args.horizon, groups, seed=args.seed, scale=args.scale,
                         network_file=args.network_file)


def water_problem(
    network: str, horizon: int, groups: int, seed: int = 0, scale: int = 1,
    network_file: str | None = None,
) -> CoupledProblem:
    """The MPC QP of a generated water network, partitioned into ``groups`` tank groups.

    Parameters
    ----------
    network : str
        ``dwn3``, ``medium`` or ``barcelona`` (``scale > 1``: copies of Barcelona).
    horizon : int
        MPC horizon (hours).
    groups : int
        Local MPC agents.
    seed : int
        Network generator seed.
    scale : int
        Copies of the Barcelona-size network.
    network_file : str, optional
        A ``paracoord-water/1`` file or an EPANET ``.inp`` (overrides ``network``).

    Returns
    -------
    CoupledProblem
    """
    from plants.water import build_mpc_problem
    from plants.water.network_source import load_network_source, partition_network

    if network_file is None and network not in WATER_NETWORKS:
        raise ValueError(f"unknown network {network!r}; choose one of {', '.join(WATER_NETWORKS)}")
    net = load_network_source(network, network_file, scale if scale > 1 else None, seed)
    problem, _layout = build_mpc_problem(
        net, partition_network(net, groups), None, None, None, horizon=horizon
    )
    return problem


register_family(Family("water", "Water-network MPC QP (plants.water), in tank groups.",
                       _water_arguments, _water_build))
register_family(Family("random", "Seeded random decomposable QP (plants.random_qp).",
                       _random_arguments, _random_build))
register_family(Family("file", "A problem read from a paracoord-qp file.",
                       _file_arguments, _file_build))


# ----------------------------------------------------------------- child processes


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parent.parent)
    parts = [root] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
    env["PYTHONPATH"] = os.pathsep.join(dict.fromkeys(parts))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@dataclass
class Child:
    """One started process and its log file."""

    name: str
    popen: subprocess.Popen
    log_path: Path

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(text[-lines:])


@dataclass
class ProcessGroup:
    """Children started by the launcher; :meth:`stop` ends them all, in reverse start order.

    Parameters
    ----------
    log_dir : Path
        Where each child's stdout and stderr go (``<name>.log``).
    """

    log_dir: Path
    children: list[Child] = field(default_factory=list)

    def start(self, name: str, argv: Sequence[str]) -> Child:
        log_path = self.log_dir / f"{name}.log"
        with open(log_path, "wb") as log_file:
            popen = subprocess.Popen(
                list(argv), stdin=subprocess.DEVNULL, stdout=log_file, stderr=subprocess.STDOUT,
                env=_child_env(), start_new_session=True, close_fds=True,
            )
        child = Child(name, popen, log_path)
        self.children.append(child)
        return child

    def check(self) -> None:
        """Raise :class:`LaunchError` if a child has exited."""
        for child in self.children:
            code = child.popen.poll()
            if code is not None:
                raise LaunchError(f"{child.name} exited with code {code}:\n{child.tail()}")

    @property
    def pids(self) -> list[int]:
        return [c.popen.pid for c in self.children]

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM every child, the router last; wait, SIGKILL what is left; reap all."""
        routers = [c for c in self.children if c.name == "router"]
        others = [c for c in reversed(self.children) if c.name != "router"]
        for batch in (others, routers):
            for child in batch:
                if child.popen.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        child.popen.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + timeout_s
            for child in batch:
                try:
                    child.popen.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        child.popen.kill()
                    child.popen.wait()


def child_argv(*args: str) -> list[str]:
    return [sys.executable, "-m", CHILD_MODULE, *args]


def _split_ids(n_ids: int, processes: int) -> list[list[str]]:
    width = max(2, len(str(max(0, n_ids - 1))))
    ids = [f"a{i:0{width}d}" for i in range(n_ids)]
    return [ids[p::processes] for p in range(processes) if ids[p::processes]]


# ----------------------------------------------------------------- launching


@dataclass
class LaunchOutcome:
    """What :func:`launch` returns."""

    result: SolveResult
    deployment: str
    endpoint: str
    agents: list[list[str]]
    wall_time_s: float
    startup_s: float
    pids: list[int]


class Terminated(BaseException):
    """SIGTERM received by the launcher."""


def launch(
    problem: CoupledProblem,
    agents: int,
    *,
    ids_per_agent: int | None = None,
    deployment: str | None = None,
    port: int | None = None,
    progress: bool = False,
    timeout_s: float = 600.0,
    request_timeout_s: float = 30.0,
    startup_timeout_s: float = 60.0,
    hold: bool = False,
    log_dir: str | None = None,
    status: TextIO | None = None,
    on_started: Callable[[ProcessGroup], None] | None = None,
    on_result: Callable[[LaunchOutcome], None] | None = None,
    settings: ParametricSettings | None = None,
) -> LaunchOutcome:
    """Start router, coordinator and agent processes, solve ``problem``, stop everything.

    Parameters
    ----------
    problem : CoupledProblem
        The problem.
    agents : int
        Agent processes.
    ids_per_agent : int, optional
        Agent ids per process (default: one id per subproblem, spread round-robin
        over the processes).
    deployment : str, optional
        Deployment name (default a fresh unique one).
    port : int, optional
        Router port on 127.0.0.1 (default a free one).
    progress : bool
        Show a tqdm progress bar on stderr.
    timeout_s : float
        Deadline of the solve.
    request_timeout_s : float
        Deadline of one coordinator -> agent request.
    startup_timeout_s : float
        Deadline for all processes to come up.
    hold : bool
        After the solve, keep everything running until Ctrl-C / SIGTERM.
    log_dir : str, optional
        Keep the children's logs here (default a temporary directory, removed).
    status : text stream, optional
        Where to print one-line status messages (default stderr).
    on_started : callable, optional
        Called with the :class:`ProcessGroup` once every process is up (tests).
    on_result : callable, optional
        Called with the :class:`LaunchOutcome` as soon as the solve returned
        (before holding).
    settings : ParametricSettings, optional
        Coordinator settings sent with the problem.

    Raises
    ------
    LaunchError
        If a process fails to start or dies.
    KeyboardInterrupt
        On Ctrl-C (after everything was stopped).
    """
    from coordinator.client import Client, ServiceError
    from paracoord.router import free_port, wait_for_port

    status = status or sys.stderr
    if agents < 1:
        raise ValueError("--agents must be at least 1")
    n_sub = len(problem.subproblems)
    n_ids = ids_per_agent * agents if ids_per_agent else max(n_sub, agents)
    groups = _split_ids(n_ids, agents)
    deployment = deployment or f"launch-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    port = port or free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    parent = str(os.getpid())

    tmp = None
    if log_dir is None:
        tmp = tempfile.TemporaryDirectory(prefix="paracoord-launch-")
        logs = Path(tmp.name)
    else:
        logs = Path(log_dir)
        logs.mkdir(parents=True, exist_ok=True)
    group = ProcessGroup(logs)
    previous = signal.getsignal(signal.SIGTERM)

    def on_term(_signum: int, _frame: object) -> None:
        raise Terminated

    in_main = _in_main_thread()
    if in_main:
        signal.signal(signal.SIGTERM, on_term)
    client = None
    start = time.perf_counter()
    try:
        group.start("router", child_argv("router", "--listen", endpoint, "--deployment", deployment,
                                   "--parent-pid", parent))
        if not wait_for_port(endpoint, startup_timeout_s):
            group.check()
            raise LaunchError(f"router did not listen on {endpoint} within "
                              f"{startup_timeout_s:g} s")
        group.check()
        common = ["--deployment", deployment, "--connect", endpoint, "--parent-pid", parent]
        group.start("coordinator", child_argv("coordinator", *common,
                                        "--request-timeout", str(request_timeout_s)))
        for p, ids in enumerate(groups):
            group.start(f"agent-{p}", child_argv("agent", "--ids", ",".join(ids), *common))
        n_ids = sum(len(g) for g in groups)
        print(f"launch: router on {endpoint}, 1 coordinator, {len(groups)} agent process(es) "
              f"with {n_ids} agent id(s), deployment {deployment!r}", file=status, flush=True)
        client = Client.connect(endpoint, deployment, timeout_s=timeout_s, retries=1)
        deadline = time.monotonic() + startup_timeout_s
        while True:
            group.check()
            try:
                client.wait_ready(timeout_s=1.0, agents=n_ids)
                break
            except ServiceError:
                if time.monotonic() > deadline:
                    raise LaunchError(f"processes not ready after {startup_timeout_s:g} s") \
                        from None
        startup = time.perf_counter() - start
        print(f"launch: all processes up after {startup:.2f} s; solving "
              f"{n_sub} subproblems, {problem.n_vars} variables, {problem.n_coupling} "
              f"coupling rows", file=status, flush=True)
        if on_started is not None:
            on_started(group)
        with _progress_bar(client, progress):
            t0 = time.perf_counter()
            result = client.solve(problem, settings, agents=n_ids,
                                  discover_timeout_s=startup_timeout_s)
            wall = time.perf_counter() - t0
        result.info.setdefault("wall_time_s", wall)
        outcome = LaunchOutcome(result, deployment, endpoint, groups, wall, startup, group.pids)
        if on_result is not None:
            on_result(outcome)
        if hold:
            print(f"launch: holding; submit with --deployment {deployment} --connect "
                  f"{endpoint}; Ctrl-C stops", file=status, flush=True)
            while True:
                group.check()
                time.sleep(0.2)
        return outcome
    except ServiceError as exc:
        with contextlib.suppress(LaunchError):
            group.check()
        raise LaunchError(f"solve failed: {exc}") from None
    finally:
        if client is not None:
            _close_within(client.close, _CLIENT_CLOSE_S, "the client's bus session")
        group.stop()
        if in_main:
            signal.signal(signal.SIGTERM, previous)
        if tmp is not None:
            tmp.cleanup()


#: How long the launcher waits for its client's session to close before stopping the
#: processes anyway.
_CLIENT_CLOSE_S = 5.0


def _close_within(close: Callable[[], None], timeout_s: float, what: str) -> None:
    """Call ``close`` on a helper thread and give up waiting after ``timeout_s``.

    A bus session that does not close must not keep Ctrl-C (or SIGTERM) from
    stopping the processes.
    """
    done = threading.Event()

    def run() -> None:
        with contextlib.suppress(Exception):
            close()
        done.set()

    threading.Thread(target=run, name="launch-close", daemon=True).start()
    if not done.wait(timeout_s):
        print(f"paracoord launch: {what} did not close within {timeout_s:g} s; stopping the "
              "processes anyway", file=sys.stderr, flush=True)


def _in_main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


@contextlib.contextmanager
def _progress_bar(client: Any, enabled: bool):
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(desc="coordination", unit=" round", file=sys.stderr, leave=True)
    last = [0]

    def on_progress(msg: Any) -> None:
        step = max(0, msg.iteration - last[0])
        last[0] = max(last[0], msg.iteration)
        bar.update(step)
        bar.set_postfix(residual=f"{msg.residual:.2e}", refresh=False)

    sub = client.on_progress(on_progress)
    try:
        yield bar
    finally:
        sub.close()
        bar.close()


# ----------------------------------------------------------------- output


def result_table(outcome: LaunchOutcome, problem: CoupledProblem) -> str:
    """Human-readable result table."""
    r = outcome.result
    cert = r.info.get("certificate") or {}
    rows = [
        ("status", r.status),
        ("objective", "-" if r.objective is None else f"{r.objective:.10g}"),
        ("coordination rounds", str(r.iterations)),
        ("Newton steps", str(r.info.get("newton_steps", "-"))),
        ("effective rounds", f"{r.effective_iterations:.2f}"),
        ("agent solves", str(r.info.get("agent_solves", "-"))),
        ("coupling residual", f"{r.coupling_residual:.3e}" + (
            f" ({cert['coupling_residual_scaled']:.1e} scaled by the coupling terms)"
            if "coupling_residual_scaled" in cert else "")),
        ("duality gap", "-" if "duality_gap" not in cert else f"{cert['duality_gap']:.3e}"),
        ("bus requests / retries", f"{r.info.get('bus_requests', '-')} / "
                                   f"{r.info.get('bus_retries', '-')}"),
        ("solve wall time", f"{outcome.wall_time_s:.3f} s"),
        ("startup time", f"{outcome.startup_s:.3f} s"),
        ("problem", f"{len(problem.subproblems)} subproblems, {problem.n_vars} variables, "
                    f"{problem.n_coupling} coupling rows"),
        ("processes", f"router, coordinator, {len(outcome.agents)} agent process(es)"),
    ]
    if r.message:
        rows.append(("message", r.message))
    width = max(len(k) for k, _ in rows)
    lines = [f"{k:<{width}}  {v}" for k, v in rows]
    placement = r.info.get("placement") or {}
    if placement:
        lines.append("")
        lines.append(f"{'subproblem':<12}  {'agent id':<10}  variables")
        for sub in problem.subproblems:
            lines.append(f"{sub.name:<12}  {placement.get(sub.name, '-'):<10}  {sub.n_vars}")
    return "\n".join(lines)


def add_launch_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags shared by every ``paracoord launch FAMILY``."""
    parser.add_argument("--agents", "-a", type=positive_int, default=2,
                        help="Agent processes (default 2).")
    parser.add_argument("--ids-per-agent", type=positive_int, default=None,
                        help="Agent ids per process (default: one subproblem per id).")
    parser.add_argument("--deployment", "-d", default=None,
                        help="Deployment name (default: a fresh unique one).")
    parser.add_argument("--port", type=port_number, default=None,
                        help="Router port on 127.0.0.1 (default: a free one).")
    parser.add_argument("--json", action="store_true",
                        help="Print the result as one JSON object instead of a table.")
    parser.add_argument("--progress", dest="progress", action="store_true", default=None,
                        help="Show a progress bar (default when stderr is a terminal).")
    parser.add_argument("--no-progress", dest="progress", action="store_false")
    parser.add_argument("--timeout", type=positive_float, default=600.0, metavar="SECONDS",
                        help="Deadline of the solve (default 600 s).")
    parser.add_argument("--request-timeout", type=positive_float, default=30.0, metavar="SECONDS",
                        help="Deadline of one request to an agent (default 30 s).")
    parser.add_argument("--hold", action="store_true",
                        help="Keep everything running after the solve until Ctrl-C.")
    parser.add_argument("--log-dir", default=None, type=writable_directory,
                        help="Keep the processes' logs in this directory.")


def run_launch(args: argparse.Namespace) -> int:
    """Entry of ``paracoord launch FAMILY`` (returns the exit code)."""
    from protocol.validation import ProblemError

    family = FAMILIES[args.family]
    try:
        problem = family.build(args)
    except (ProblemError, ValueError, OSError) as exc:
        print(f"paracoord launch {family.name}: error: cannot build the problem: {exc}",
              file=sys.stderr)
        return 2
    progress = sys.stderr.isatty() if args.progress is None else args.progress

    def show(outcome: LaunchOutcome) -> None:
        if args.json:
            doc = {"result": outcome.result.to_json(), "deployment": outcome.deployment,
                   "endpoint": outcome.endpoint, "agents": outcome.agents,
                   "wall_time_s": outcome.wall_time_s,
                   "startup_s": outcome.startup_s, "pids": outcome.pids,
                   "placement": outcome.result.info.get("placement"),
                   "trace": outcome.result.info.get("trace")}
            print(json.dumps(doc), flush=True)
        else:
            print(result_table(outcome, problem), flush=True)

    try:
        outcome = launch(problem, args.agents, ids_per_agent=args.ids_per_agent,
                         deployment=args.deployment, port=args.port, progress=progress,
                         timeout_s=args.timeout, request_timeout_s=args.request_timeout,
                         hold=args.hold, log_dir=args.log_dir, on_result=show)
    except KeyboardInterrupt:
        print("paracoord launch: interrupted; all processes stopped", file=sys.stderr)
        return 130
    except Terminated:
        print("paracoord launch: terminated; all processes stopped", file=sys.stderr)
        return 143
    except (LaunchError, ValueError) as exc:
        print(f"paracoord launch: error: {exc}", file=sys.stderr)
        return 1
    return 0 if outcome.result.status == "optimal" else 3
