"""``paracoord bench bus``: what the bus costs.

Measured, all on loopback through one router process:

latency
    Round trip of a ray request (``t`` lambda components) answered by an echo
    agent process with a realistic reply of one Newton step (the agent's dual
    along the ray: ``S`` segments with their coupling images and rates, ``S - 1``
    rank-one Hessian changes), one request at a time: p50, p99, mean, and the
    reply's size in bytes.
throughput
    The same requests with a window of several in flight, through one
    coordinator session: pieces/s and MB/s (request plus reply bytes).
end to end
    One problem solved by parametric coordination twice: in-process
    (:class:`~coordinator.transport.InProcessTransport`) and over the bus with
    the agents as separate processes (this process acts as the coordinator).
    Reported: Newton iterations/s of the distributed solve and
    ``distributed_over_inprocess`` = distributed wall time / in-process wall
    time (solves only; agent set-up excluded on both sides), and whether both
    gave the same multipliers.

Everything is bounded in count (``--requests``) and in time (``--max-seconds``
per measurement loop).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from paracoord.cli_args import int_within, nonnegative_int, positive_int, positive_seconds

__all__ = ["add_bench_arguments", "run_bench", "run_bench_cli"]

ECHO_ID = "echo"


#: Most requests a latency or throughput loop sends (about 10 minutes at 1 ms each).
MAX_REQUESTS = 1_000_000


def _request_count(text: str) -> int:
    return int_within(text, 1, MAX_REQUESTS, f"a number of requests (1-{MAX_REQUESTS})")


def add_bench_arguments(parser: argparse.ArgumentParser) -> None:
    """Flags of ``paracoord bench bus``."""
    parser.add_argument("--json", action="store_true", help="Print one JSON object.")
    parser.add_argument("--requests", type=_request_count, default=300,
                        help="Requests per latency / throughput loop (default 300).")
    parser.add_argument("--window", type=positive_int, default=8,
                        help="Requests in flight in the throughput loop (default 8).")
    parser.add_argument("--lambda-size", type=positive_int, default=64, metavar="T",
                        help="Lambda components of the echo reply (default 64).")
    parser.add_argument("--segments", type=nonnegative_int, default=10, metavar="S",
                        help="Segments of the echo reply: the agent's dual along a ray "
                        "with S - 1 kinks (default 10).")
    parser.add_argument("--subsystems", type=positive_int, default=8,
                        help="Subproblems of the end-to-end problem (default 8).")
    parser.add_argument("--size", type=positive_int, default=300,
                        help="Variables per subproblem (default 300: Barcelona-like size).")
    parser.add_argument("--coupling", type=nonnegative_int, default=200,
                        help="Coupling rows (default 200).")
    parser.add_argument("--seed", type=nonnegative_int, default=0, help="Seed (default 0).")
    parser.add_argument("--network", choices=("random", "dwn3", "medium", "barcelona"),
                        default="random",
                        help="End-to-end problem: random (default) or a water-network MPC QP "
                        "in --subsystems tank groups.")
    parser.add_argument("--horizon", type=positive_int, default=10,
                        help="MPC horizon of a water problem (default 10 h).")
    parser.add_argument("--agents", type=positive_int, default=None,
                        help="Agent processes of the end-to-end solve (default: one per "
                        "subproblem).")
    parser.add_argument("--max-seconds", type=positive_seconds, default=30.0,
                        help="Time bound of each measurement loop (default 30 s).")
    parser.add_argument("--skip-solve", action="store_true",
                        help="Only latency and throughput.")


def _echo_trace(t: int, segments: int, seed: int = 0) -> Any:
    """A realistic reply of one Newton step: an agent's dual along a ray with ``segments``
    segments (and as many rank-one Hessian changes less one) on ``t`` coupling rows."""
    from protocol.messages import TraceMsg

    rng = np.random.default_rng(seed)
    m = max(1, segments)
    return TraceMsg(agent=ECHO_ID, rows=np.arange(t, dtype=np.int64),
                    t=np.sort(rng.uniform(0, 1, m)) * np.r_[0.0, np.ones(m - 1)],
                    coupling=rng.normal(size=(m, t)), rate=rng.normal(size=(m, t)),
                    value=rng.normal(size=m), V=rng.normal(size=(t, m - 1)),
                    sign=np.sign(rng.normal(size=m - 1)),
                    segment=np.arange(1, m, dtype=np.int64), t_reached=1.0)


def serve_echo(endpoint: str, deployment: str, t: int, r: int, parent_pid: int | None) -> int:
    """Echo agent: answers every solve request with the same realistic piece (decode + encode)."""
    from protocol import keys
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions
    from protocol.messages import SolveRequest, TraceReply, decode_message, encode_message
    from protocol.qos import SOLVE
    from runtime.process import ProcessRuntime

    runtime = ProcessRuntime(parent_pid).install()
    trace = _echo_trace(t, r)

    def handle(payload: bytes) -> bytes:
        req = decode_message(payload, SolveRequest)
        return encode_message(TraceReply(request_id=req.request_id, trace=trace))

    with ZenohBus(ZenohOptions(mode="client", connect=[endpoint])) as bus:
        # The agents' own traffic class (express, data_high): the path a real piece takes.
        bus.serve(keys.agent_solve(deployment, ECHO_ID), handle, qos=SOLVE)
        bus.declare_alive(keys.alive_agent(deployment, ECHO_ID))
        print("echo ready", flush=True)
        runtime.wait()
        runtime.exit_deadline()
    return 0


def _percentile_ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q) * 1e3) if values else float("nan")


def run_bench(
    requests: int = 300,
    window: int = 8,
    lambda_size: int = 64,
    segments: int = 10,
    subsystems: int = 8,
    size: int = 300,
    coupling: int = 200,
    seed: int = 0,
    agents: int | None = None,
    max_seconds: float = 30.0,
    skip_solve: bool = False,
    status: Any = None,
    network: str = "random",
    horizon: int = 10,
) -> dict[str, Any]:
    """Run the benchmark; returns the JSON-ready result."""
    from paracoord.launch import LaunchError, ProcessGroup
    from paracoord.router import free_port, wait_for_port
    from protocol import keys
    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions
    from protocol.messages import SolveRequest, encode_message
    from protocol.qos import SOLVE

    status = status or sys.stderr
    deployment = f"bench-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    parent = str(os.getpid())
    py = [sys.executable, "-m"]
    out: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="paracoord-bench-") as logs:
        group = ProcessGroup(Path(logs))
        try:
            group.start("router", [*py, "paracoord.cli", "router", "--listen",
                                   endpoint, "--deployment", deployment, "--parent-pid", parent])
            if not wait_for_port(endpoint, 30.0):
                group.check()
                raise LaunchError("router did not start")
            group.start("echo", [*py, "paracoord.bench.bus", "--serve-echo", endpoint,
                                 deployment, str(lambda_size), str(segments), parent])
            with ZenohBus(ZenohOptions(mode="client", connect=[endpoint])) as bus:
                _wait_alive(bus, deployment, [ECHO_ID], group)
                key = keys.agent_solve(deployment, ECHO_ID)

                def payload(i: int) -> bytes:
                    return encode_message(SolveRequest(
                        request_id=f"bench-{i}", problem_id="bench", subproblem=ECHO_ID,
                        method="trace", direction=np.full(lambda_size, 0.5), t_end=1.0))

                for i in range(20):  # warm-up
                    bus.request(key, payload(-1 - i), 10.0, SOLVE)
                print(f"bench: latency over {requests} sequential requests", file=status,
                      flush=True)
                lat: list[float] = []
                reply_bytes = 0
                t_end = time.perf_counter() + max_seconds
                for i in range(requests):
                    data = payload(i)
                    t0 = time.perf_counter()
                    reply = bus.request(key, data, 10.0, SOLVE)
                    lat.append(time.perf_counter() - t0)
                    reply_bytes = len(reply)
                    if time.perf_counter() > t_end:
                        break
                req_bytes = len(payload(0))
                print(f"bench: throughput, {window} in flight", file=status, flush=True)
                done = 0
                moved = 0
                t0 = time.perf_counter()
                t_end = t0 + max_seconds
                inflight: list[Any] = []
                i = 0
                while done < requests and time.perf_counter() < t_end:
                    while len(inflight) < window and i < requests:
                        data = payload(10_000 + i)
                        inflight.append((bus.request_async(key, data, 10.0, SOLVE), len(data)))
                        i += 1
                    pending, nbytes = inflight.pop(0)
                    moved += len(pending.result()) + nbytes
                    done += 1
                for pending, nbytes in inflight:
                    moved += len(pending.result()) + nbytes
                    done += 1
                elapsed = time.perf_counter() - t0
                out.update({
                    "latency_p50_ms": _percentile_ms(lat, 50),
                    "latency_p99_ms": _percentile_ms(lat, 99),
                    "latency_mean_ms": float(np.mean(lat) * 1e3),
                    "latency_requests": len(lat),
                    "piece": {"lambda_components": lambda_size, "segments": segments,
                              "reply_bytes": reply_bytes, "request_bytes": req_bytes},
                    "pieces_per_s": done / elapsed,
                    "mb_per_s": moved / elapsed / 1e6,
                    "throughput_requests": done,
                    "throughput_window": window,
                })
                if not skip_solve:
                    out.update(_end_to_end(bus, deployment, endpoint, group, subsystems, size,
                                           coupling, seed, agents, parent, status, network,
                                           horizon))
        finally:
            group.stop()
    out["machine"] = {"cpus": os.cpu_count(), "python": platform.python_version(),
                      "platform": platform.platform(), "zenoh": _zenoh_version()}
    return out


def _zenoh_version() -> str:
    try:
        from importlib.metadata import version

        return version("eclipse-zenoh")
    except Exception:
        return "unknown"


def _wait_alive(bus: Any, deployment: str, ids: list[str], group: Any,
                timeout_s: float = 60.0) -> None:
    from paracoord.launch import LaunchError
    from protocol import keys

    deadline = time.monotonic() + timeout_s
    want = {keys.alive_agent(deployment, i) for i in ids}
    while True:
        group.check()
        have = bus.alive(keys.alive_agents_prefix(deployment), timeout=0.5)
        if want <= have:
            return
        if time.monotonic() > deadline:
            raise LaunchError(f"agents {sorted(want - have)} not alive after {timeout_s:g} s")
        time.sleep(0.1)


def _end_to_end(bus: Any, deployment: str, endpoint: str, group: Any, subsystems: int,
                size: int, coupling: int, seed: int, agents: int | None, parent: str,
                status: Any, network: str = "random", horizon: int = 10) -> dict[str, Any]:
    from coordinator.bus_transport import RetryPolicy, assign_problem
    from coordinator.parametric import solve_parametric
    from coordinator.transport import InProcessTransport
    from paracoord.launch import _split_ids as split_ids
    from paracoord.launch import water_problem
    from plants.random_qp import random_problem

    if network == "random":
        problem = random_problem(subsystems, size, coupling, seed)
        described = {"generator": "plants.random_qp.random_problem", "kind": "generic",
                     "size": size, "coupling": coupling}
    else:
        problem = water_problem(network, horizon, subsystems, seed=seed)
        described = {"generator": "plants.water", "network": network, "horizon_h": horizon,
                     "coupling": problem.n_coupling}
    print(f"bench: end-to-end problem {problem.n_vars} variables in {subsystems} subproblems, "
          f"{problem.n_coupling} coupling rows; in-process solve", file=status, flush=True)
    inproc = InProcessTransport(problem)
    t0 = time.perf_counter()
    ref = solve_parametric(inproc, problem.n)
    t_in = time.perf_counter() - t0
    processes = agents or subsystems
    groups = split_ids(subsystems, processes)
    for p, ids in enumerate(groups):
        group.start(f"agent-{p}", [sys.executable, "-m", "paracoord.cli", "agent",
                                   "--ids", ",".join(ids), "--deployment", deployment,
                                   "--connect", endpoint, "--heartbeat", "0",
                                   "--parent-pid", parent])
    all_ids = [i for g in groups for i in g]
    _wait_alive(bus, deployment, all_ids, group)
    print(f"bench: distributed solve over {len(groups)} agent process(es)", file=status,
          flush=True)
    transport = assign_problem(bus, deployment, problem, sorted(all_ids),
                               policy=RetryPolicy(timeout_s=60.0, retries=2))
    t0 = time.perf_counter()
    dist = solve_parametric(transport, problem.n)
    t_dist = time.perf_counter() - t0
    same = (dist.status == ref.status and dist.iterations == ref.iterations
            and ref.lam is not None and dist.lam is not None)
    lam_diff = float(np.max(np.abs(dist.lam - ref.lam), initial=0.0)) if same else None
    return {
        "problem": {
            **described, "subsystems": subsystems, "seed": seed,
            "variables": problem.n_vars, "constraint_rows": problem.n_constraints,
            "agent_processes": len(groups), "status": dist.status,
        },
        "rounds": dist.iterations,
        "newton_steps": dist.info.get("newton_steps"),
        "agent_solves": dist.info.get("agent_solves"),
        "rounds_per_s": dist.iterations / t_dist if t_dist > 0 else None,
        "distributed_wall_s": t_dist,
        "inprocess_wall_s": t_in,
        "distributed_over_inprocess": t_dist / t_in if t_in > 0 else None,
        "same_iterations": dist.iterations == ref.iterations,
        "max_lambda_diff": lam_diff,
        "bus_bytes": {"out": transport.stats.bytes_out, "in": transport.stats.bytes_in},
        "bus_retries": transport.stats.retries,
    }


def run_bench_cli(args: argparse.Namespace) -> int:
    """Entry of ``paracoord bench bus``."""
    from paracoord.launch import LaunchError
    from protocol.bus.base import BusError

    try:
        out = run_bench(args.requests, args.window, args.lambda_size, args.segments,
                        args.subsystems, args.size, args.coupling, args.seed, args.agents,
                        args.max_seconds, args.skip_solve, network=args.network,
                        horizon=args.horizon)
    except (LaunchError, BusError) as exc:
        print(f"paracoord bench bus: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    if len(sys.argv) == 7 and sys.argv[1] == "--serve-echo":
        _, _, ep, dep, t_arg, r_arg, parent_arg = sys.argv
        sys.exit(serve_echo(ep, dep, int(t_arg), int(r_arg), int(parent_arg)))
    print("usage: paracoord bench bus (this module is not a command)", file=sys.stderr)
    sys.exit(2)


def register_bench(bench_subparsers: Any) -> None:
    """Add ``bus`` under ``paracoord bench``."""
    from paracoord.commands.service import guard

    p = bench_subparsers.add_parser("bus", help="Benchmark the bus: latency, throughput, "
                                    "distributed vs in-process solve.",
                                    description="Round-trip latency of a solve request with a "
                                    "realistic piece reply, pieces/s and MB/s through one "
                                    "coordinator, and a full solve distributed vs in-process.")
    add_bench_arguments(p)
    p.set_defaults(func=guard("bench bus", run_bench_cli))
