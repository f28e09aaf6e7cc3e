"""Coordinator service, client API, launcher end to end, clean shutdown (also on signals)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from agents.qp.server import AgentServer
from coordinator.client import Client, ServiceError
from coordinator.parametric import ParametricSettings, solve_parametric
from coordinator.service import CoordinatorService
from coordinator.transport import InProcessTransport
from plants.random_qp import random_problem
from protocol.bus import InProcessBus
from protocol.problem import CoupledProblem
from tests.bus_helpers import (
    ROOT,
    Processes,
    assert_same_solution,
    child_env,
    cli,
    live_children,
    processes_matching,
    read_line_with,
    unique,
    wait_gone,
)

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def procs():
    p = Processes()
    try:
        yield p
    finally:
        p.stop_all()


def _with_f(problem: CoupledProblem, name: str, f: np.ndarray) -> CoupledProblem:
    subs = [dataclasses.replace(s, f=f) if s.name == name else s for s in problem.subproblems]
    return dataclasses.replace(problem, subproblems=subs)


# ----------------------------------------------------------------- service on the in-process bus


@pytest.fixture
def service():
    net = InProcessBus()
    agents = AgentServer(net.session(), "svc", ids=["a0", "a1", "a2"], heartbeat_period_s=0.05)
    coord = CoordinatorService(net.session(), "svc")
    client = Client(net.session(), "svc", timeout_s=60)
    try:
        yield client, agents, coord
    finally:
        coord.close()
        agents.close()
        net.close()


def test_client_solve_and_warm_started_update(service):
    client, _agents, _coord = service
    problem = random_problem(3, 6, 4, seed=40)
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    client.wait_ready(5, agents=3)
    res = client.solve(problem, agents=3)
    assert_same_solution(res, ref)
    assert res.info["placement"] == {"s0": "a0", "s1": "a1", "s2": "a2"}

    # MPC step: new linear cost of one subproblem, new coupling rhs; warm start from lambda.
    f_new = problem.subproblems[1].f + 0.05
    n_new = problem.n * 1.01
    step = dataclasses.replace(_with_f(problem, "s1", f_new), n=n_new)
    ref2 = solve_parametric(InProcessTransport(step), step.n, lam0=ref.lam)
    res2 = client.update({"s1": {"f": f_new}}, n=n_new)
    assert res2.info["warm_start"] is True
    assert_same_solution(res2, ref2)
    cold = solve_parametric(InProcessTransport(step), step.n)
    assert res2.iterations <= cold.iterations

    status = client.status()
    assert status.solves == 2 and status.last_status == "optimal"
    assert [a.id for a in status.agents] == ["a0", "a1", "a2"]
    assert all(a.alive and a.heartbeat_age_s is not None for a in status.agents)


def test_service_errors_are_clear(service):
    client, _agents, _coord = service
    with pytest.raises(ServiceError) as info:
        client.update({"s0": {"f": [1.0]}})
    assert info.value.kind == "not_assigned"
    problem = random_problem(2, 4, 2, seed=1)
    bad = dataclasses.replace(problem, n=np.zeros(3))
    with pytest.raises(ServiceError) as info:
        client.solve(bad)
    assert info.value.kind in ("invalid_problem", "protocol")
    with pytest.raises(ServiceError) as info:
        client.solve(problem, agents=5, discover_timeout_s=0.3)
    assert info.value.kind == "no_agents" and "5 needed" in info.value.detail
    client.solve(problem)
    with pytest.raises(ServiceError) as info:
        client.update({"nope": {"f": [1.0]}})
    assert info.value.kind == "protocol" and "nope" in info.value.detail


def test_client_without_coordinator_times_out():
    bus = InProcessBus()
    client = Client(bus, "nobody", timeout_s=0.2, retries=1)
    with pytest.raises(ServiceError) as info:
        client.solve(random_problem(1, 3, 1, seed=0), discover_timeout_s=0.5)
    assert info.value.kind == "timeout"
    bus.close()


# ----------------------------------------------------------------- launcher as processes


def _launch_argv(deployment: str, *extra: str) -> list[str]:
    return cli("launch", "random", "--subsystems", "3", "--size", "6", "--coupling", "4",
               "--seed", "7", "--agents", "2", "--deployment", deployment, "--no-progress",
               *extra)


def test_launch_end_to_end_equals_inprocess(procs):
    deployment = unique("launch")
    p = procs.start(_launch_argv(deployment, "--json"))
    out, err = p.communicate(timeout=90)
    assert p.returncode == 0, err.decode()
    doc = json.loads(out.decode().strip().splitlines()[-1])
    problem = random_problem(3, 6, 4, seed=7)
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    res = doc["result"]
    assert res["status"] == "optimal" and res["iterations"] == ref.iterations
    for a, b in zip(res["x"], ref.x, strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res["lambda"], ref.lam, rtol=0, atol=1e-9)
    assert len(doc["pids"]) == 4  # router, coordinator, 2 agent processes
    assert "Traceback" not in err.decode()
    assert wait_gone(deployment) == []
    for pid in doc["pids"]:
        assert not os.path.exists(f"/proc/{pid}") or " Z " in Path(f"/proc/{pid}/stat").read_text()


def test_result_table():
    from coordinator.result import SolveResult
    from paracoord.launch import LaunchOutcome, result_table

    problem = random_problem(2, 3, 2, seed=0)
    res = SolveResult(method="parametric", status="optimal", objective=1.25, iterations=3,
                      coupling_residual=1e-12, info={"placement": {"s0": "a00", "s1": "a01"},
                                                     "agent_solves": 5, "newton_steps": 2})
    text = result_table(LaunchOutcome(res, "d", "tcp/127.0.0.1:1", [["a00"], ["a01"]], 0.5,
                                      1.0, []), problem)
    assert "optimal" in text and "a01" in text and "1.25" in text and "agent solves" in text
    assert "coordination rounds     3" in text and "Newton steps            2" in text


def test_hold_submit_update_status_then_sigint(procs, tmp_path):
    from protocol.qpformat import save_problem

    deployment = unique("hold")
    # Started with SIGINT ignored, as a background job of a non-interactive shell is (a
    # test run started that way once hung here): SIGINT must stop it all the same.
    p = procs.start(_launch_argv(deployment, "--json", "--hold"),
                    preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))
    line = read_line_with(p, '"result"', 90)
    doc = json.loads(line)
    endpoint = doc["endpoint"]
    assert len(processes_matching(deployment)) >= 4

    # A second problem through the submit CLI, then an update and the status.
    problem = random_problem(2, 5, 3, seed=9)
    path = tmp_path / "p.json"
    save_problem(problem, path)
    common = ["--deployment", deployment, "--connect", endpoint, "--json"]
    # With the interior-point start (a setting that travels with the problem): the same
    # rounds and multipliers as in process.
    sub = subprocess.run(cli("submit", str(path), *common, "--cold-start", "interior_point"),
                         capture_output=True, timeout=60, env=procs_env(), cwd=str(root()))
    assert sub.returncode == 0, sub.stderr.decode()
    interior = solve_parametric(InProcessTransport(problem), problem.n,
                                ParametricSettings(cold_start="interior_point"))
    got = json.loads(sub.stdout)
    assert got["interior_start"]["rounds"] == interior.info["interior_rounds"] >= 1
    assert got["iterations"] == interior.iterations
    np.testing.assert_allclose(got["lambda"], interior.lam, rtol=0, atol=1e-9)
    sub = subprocess.run(cli("submit", str(path), *common), capture_output=True, timeout=60,
                         env=procs_env(), cwd=str(root()))
    assert sub.returncode == 0, sub.stderr.decode()
    ref = solve_parametric(InProcessTransport(problem), problem.n)
    got = json.loads(sub.stdout)
    np.testing.assert_allclose(got["lambda"], ref.lam, rtol=0, atol=1e-9)

    f_new = (problem.subproblems[0].f - 0.1).tolist()
    upd = tmp_path / "u.json"
    upd.write_text(json.dumps({"updates": {"s0": {"f": f_new}}}))
    sub = subprocess.run(cli("submit", "--update", str(upd), *common), capture_output=True,
                         timeout=60, env=procs_env(), cwd=str(root()))
    assert sub.returncode == 0, sub.stderr.decode()
    step = _with_f(problem, "s0", np.array(f_new))
    ref2 = solve_parametric(InProcessTransport(step), step.n, lam0=ref.lam)
    np.testing.assert_allclose(json.loads(sub.stdout)["lambda"], ref2.lam, rtol=0, atol=1e-9)

    st = subprocess.run(cli("submit", "--status", *common), capture_output=True, timeout=30,
                        env=procs_env(), cwd=str(root()))
    assert st.returncode == 0, st.stderr.decode()
    status = json.loads(st.stdout)
    assert status["solves"] == 4 and len(status["agents"]) == 3

    # Updates the coordinator refuses are the input's fault: exit 2, with the field.
    for fields, needle in (({"f": [1.0]}, "shape"), ({"f": [1e308] * len(f_new)}, "1e+20")):
        upd.write_text(json.dumps({"updates": {"s0": fields}}))
        sub = subprocess.run(cli("submit", "--update", str(upd), *common), capture_output=True,
                             timeout=60, env=procs_env(), cwd=str(root()))
        assert sub.returncode == 2 and needle in sub.stderr.decode(), sub.stderr.decode()

    p.send_signal(signal.SIGINT)
    try:
        _out, err = p.communicate(timeout=30)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGUSR1)  # every thread's stack to stderr (faulthandler)
        time.sleep(1.0)
        p.kill()
        _out, err = p.communicate(timeout=10)
        pytest.fail("launch --hold did not stop 30 s after SIGINT; its threads:\n"
                    + err.decode(errors="replace")[-6000:])
    assert p.returncode == 130, err.decode()
    assert "interrupted" in err.decode() and "Traceback" not in err.decode()
    assert wait_gone(deployment) == []


def test_sigterm_during_startup_stops_everything(procs):
    deployment = unique("term")
    p = procs.start(_launch_argv(deployment))
    read_line_with(p, "launch: router on", 60, stream="stderr")
    p.send_signal(signal.SIGTERM)
    _out, err = p.communicate(timeout=30)
    assert p.returncode in (143, 130), err.decode()
    assert "Traceback" not in err.decode()
    assert wait_gone(deployment) == []


def test_killed_launcher_leaves_no_orphans(procs):
    deployment = unique("kill")
    p = procs.start(_launch_argv(deployment, "--hold"))
    read_line_with(p, "launch: holding", 90, stream="stderr")
    children = processes_matching(deployment)
    assert len(children) >= 4
    p.kill()
    p.wait(10)
    # Children watch their parent and stop by themselves.
    assert wait_gone(deployment, 15.0) == []


def test_cli_errors_are_messages_not_tracebacks(tmp_path):
    env, cwd = procs_env(), str(root())
    r = subprocess.run(cli("submit", "--status", "--deployment", "x", "--connect",
                           "tcp/127.0.0.1:1", "--timeout", "2"), capture_output=True,
                       timeout=60, env=env, cwd=cwd)
    assert r.returncode == 1 and b"error" in r.stderr and b"Traceback" not in r.stderr
    r = subprocess.run(cli("agent", "--deployment", "x"), capture_output=True, timeout=30,
                       env=env, cwd=cwd)
    assert r.returncode == 2 and b"--id" in r.stderr
    r = subprocess.run(cli("launch", "random", "--agents", "0"), capture_output=True,
                       timeout=30, env=env, cwd=cwd)
    assert r.returncode == 2 and b"argument --agents" in r.stderr and b"Traceback" not in r.stderr
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    r = subprocess.run(cli("agent", "--id", "s0", "--problem", str(bad), "--connect",
                           "tcp/127.0.0.1:1"), capture_output=True, timeout=30, env=env, cwd=cwd)
    assert r.returncode == 2 and b"Traceback" not in r.stderr


def procs_env():
    return child_env()


def root():
    return ROOT


def test_a_client_session_that_does_not_close_does_not_keep_launch_from_stopping(capsys):
    from paracoord.launch import _close_within

    closed = []
    _close_within(lambda: closed.append(True), 5.0, "the test session")
    assert closed == [True] and capsys.readouterr().err == ""
    t0 = time.monotonic()
    _close_within(lambda: time.sleep(30.0), 0.3, "the test session")
    assert time.monotonic() - t0 < 5.0
    assert "did not close within 0.3 s" in capsys.readouterr().err


def test_sigusr1_prints_every_thread_of_a_paracoord_process(procs):
    from paracoord.router import free_port, wait_for_port

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    p = procs.start(cli("router", "--listen", endpoint, "--deployment", unique("usr1")))
    assert wait_for_port(endpoint, 30.0)
    p.send_signal(signal.SIGUSR1)
    time.sleep(1.0)
    p.terminate()
    _out, err = p.communicate(timeout=30)
    assert "Current thread" in err.decode() or "Thread 0x" in err.decode(), err.decode()


def test_no_leaked_children_at_the_end():
    time.sleep(0.2)
    leftovers = [pid for pid in live_children()
                 if "coordinator." in Path(f"/proc/{pid}/cmdline").read_text(errors="replace")]
    assert leftovers == []


def test_a_solve_request_waits_for_an_absent_coordinator_no_longer_than_its_deadline():
    # The wait for the coordinator's token took the discovery timeout (30 s by default)
    # even when the request's own deadline was 1 s.
    net = InProcessBus()
    client = Client(net.session(), "nobody", timeout_s=1.0, retries=0)
    start = time.monotonic()
    with pytest.raises(ServiceError) as info:
        client.solve(random_problem(2, 4, 2, seed=1), discover_timeout_s=30.0)
    assert info.value.kind == "timeout"
    assert time.monotonic() - start < 10.0
    net.close()
