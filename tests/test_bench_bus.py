"""``paracoord bench bus --json``: one JSON object with the promised fields (small settings)."""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.bus_helpers import ROOT, child_env, cli, wait_gone

pytestmark = pytest.mark.timeout(120)

FIELDS = ("latency_p50_ms", "latency_p99_ms", "pieces_per_s", "mb_per_s",
          "rounds_per_s", "newton_steps", "distributed_over_inprocess", "problem")


def test_bench_bus_json():
    p = subprocess.Popen(cli("bench", "bus", "--json", "--requests", "40", "--window", "4",
                             "--lambda-size", "24", "--segments", "8", "--subsystems", "2",
                             "--size", "5", "--coupling", "3", "--max-seconds", "10"),
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=child_env(),
                         cwd=str(ROOT))
    try:
        out, err = p.communicate(timeout=110)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, err.decode()
    assert wait_gone(f"bench-{p.pid}-") == []  # router, echo and agents all stopped
    doc = json.loads(out)
    for field in FIELDS:
        assert field in doc, field
    assert 0 < doc["latency_p50_ms"] <= doc["latency_p99_ms"]
    assert doc["pieces_per_s"] > 0 and doc["mb_per_s"] > 0
    assert doc["rounds_per_s"] > 0 and doc["newton_steps"] <= doc["rounds"]
    assert doc["distributed_over_inprocess"] > 0
    assert doc["problem"]["subsystems"] == 2 and doc["problem"]["status"] == "optimal"
    assert doc["same_iterations"] is True and doc["max_lambda_diff"] <= 1e-9
    assert doc["piece"]["reply_bytes"] > 24 * (2 * 8 + 7) * 8  # coupling, rate and V arrays
