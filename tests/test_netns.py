"""Multi-host: router, coordinator and agents in separate Linux network namespaces.

Topology (veth pairs; no traffic leaves the namespaces this test creates)::

    [ns C: coordinator, client] 10.77.1.2 --- 10.77.1.1 [ns R: router]
                                            [ns R: router] 10.77.2.1 --- 10.77.2.2 [ns A: agents]

The router listens on ``tcp/0.0.0.0:7447`` (the multi-host command line); the
coordinator and the agents only reach it through their own link. Then the
agents' link is cut (``ip link set DEV down`` inside ns A) and the next solve
must fail with a clear message instead of hanging. Skips, saying why, when
network namespaces are not permitted.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid

import numpy as np
import pytest

from coordinator.parametric import solve_parametric
from coordinator.transport import InProcessTransport
from plants.random_qp import random_problem
from tests.bus_helpers import ROOT, Processes, child_env, cli, read_line_with, unique, wait_gone

pytestmark = [pytest.mark.timeout(120), pytest.mark.netns]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=20, check=check)


def _netns_unavailable() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 ('ip') is not installed"
    if os.geteuid() != 0:
        return "network namespaces need root"
    probe = f"pcp{uuid.uuid4().hex[:6]}"
    r = _ip("netns", "add", probe, check=False)
    if r.returncode != 0:
        return f"'ip netns add' is not permitted here: {r.stderr.strip()}"
    _ip("netns", "del", probe, check=False)
    return None


@pytest.fixture
def namespaces():
    reason = _netns_unavailable()
    if reason:
        pytest.skip(reason)
    tag = uuid.uuid4().hex[:5]
    ns = {"R": f"pc{tag}R", "C": f"pc{tag}C", "A": f"pc{tag}A"}
    links = {"C": (f"v{tag}rc", f"v{tag}cr", "10.77.1.1", "10.77.1.2"),
             "A": (f"v{tag}ra", f"v{tag}ar", "10.77.2.1", "10.77.2.2")}
    created: list[str] = []
    try:
        for name in ns.values():
            _ip("netns", "add", name)
            created.append(name)
            _ip("-n", name, "link", "set", "lo", "up")
        for side, (r_dev, o_dev, r_ip, o_ip) in links.items():
            _ip("link", "add", r_dev, "type", "veth", "peer", "name", o_dev)
            _ip("link", "set", r_dev, "netns", ns["R"])
            _ip("link", "set", o_dev, "netns", ns[side])
            _ip("-n", ns["R"], "addr", "add", f"{r_ip}/24", "dev", r_dev)
            _ip("-n", ns[side], "addr", "add", f"{o_ip}/24", "dev", o_dev)
            _ip("-n", ns["R"], "link", "set", r_dev, "up")
            _ip("-n", ns[side], "link", "set", o_dev, "up")
        yield ns, links
    finally:
        for name in created:  # deleting a namespace deletes its veth ends
            _ip("netns", "del", name, check=False)


def _in(ns: str, argv: list[str]) -> list[str]:
    return ["ip", "netns", "exec", ns, *argv]


def test_solve_across_namespaces_then_cut_link(namespaces, tmp_path):
    from protocol.qpformat import save_problem

    ns, links = namespaces
    deployment = unique("netns")
    procs = Processes()
    try:
        router = procs.start(_in(ns["R"], cli("router", "--listen", "tcp/0.0.0.0:7447",
                                                     "--deployment", deployment)))
        read_line_with(router, "listening", 30)
        to_c = f"tcp/{links['C'][2]}:7447"
        to_a = f"tcp/{links['A'][2]}:7447"
        common_a = ["--deployment", deployment, "--connect", to_a]
        procs.start(_in(ns["A"], cli("agent", "--ids", "a0,a2", *common_a)))
        procs.start(_in(ns["A"], cli("agent", "--id", "a1", *common_a)))
        procs.start(_in(ns["C"], cli("coordinator", "--deployment", deployment, "--connect",
                                     to_c, "--request-timeout", "1", "--retries", "1")))

        problem = random_problem(3, 6, 4, seed=50)
        path = tmp_path / "p.json"
        save_problem(problem, path)
        submit = cli("submit", str(path), "--deployment", deployment, "--connect", to_c,
                     "--agents", "3", "--discover-timeout", "30", "--json", "--timeout", "60")
        r = subprocess.run(_in(ns["C"], submit), capture_output=True, timeout=90,
                           env=child_env(), cwd=str(ROOT))
        assert r.returncode == 0, r.stderr.decode()
        got = json.loads(r.stdout)
        ref = solve_parametric(InProcessTransport(problem), problem.n)
        assert got["status"] == "optimal" and got["iterations"] == ref.iterations
        np.testing.assert_allclose(got["lambda"], ref.lam, rtol=0, atol=1e-9)

        # The coordinator's namespace has no route to the agents: only the router joins them.
        assert _ip("-n", ns["C"], "route", "get", links["A"][3], check=False).returncode != 0

        # Cut the agents' link: the next solve fails clearly, within its deadlines.
        _ip("-n", ns["A"], "link", "set", links["A"][1], "down")
        submit[submit.index("--discover-timeout") + 1] = "3"
        r = subprocess.run(_in(ns["C"], submit), capture_output=True, timeout=90,
                           env=child_env(), cwd=str(ROOT))
        assert r.returncode != 0
        err = r.stderr.decode()
        assert "error" in err and "Traceback" not in err
        assert any(word in err for word in ("timeout", "no_agents", "no reply")), err
    finally:
        procs.stop_all()
        assert wait_gone(deployment) == []
