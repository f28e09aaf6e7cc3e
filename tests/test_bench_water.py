"""``paracoord bench water``: the JSON report of a short dwn3 closed loop."""

from __future__ import annotations

import json

import numpy as np
import pytest

from paracoord.bench.water import shift_multipliers
from paracoord.cli import main
from plants.water import auto_partition, dwn3_network
from plants.water.fileformat import save_network
from plants.water.mpc import MpcBuilder

pytestmark = pytest.mark.timeout(300)

METHOD_KEYS = (
    "mean_iterations",
    "mean_effective_iterations",
    "mean_time_s",
    "parallel_time_s",
    "critical_path_time_s",
    "max_flow_diff",
)


def test_dwn3_closed_loop_report(capsys, tmp_path):
    code = main([
        "bench", "water", "--network", "dwn3", "--horizon", "6", "--steps", "3",
        "--workers", "2", "--json", "--no-progress", "--plots", str(tmp_path),
    ])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    assert report["network"] == "dwn3"
    assert set(report["qp"]) >= {"variables", "constraints"}
    assert report["qp"]["variables"] > 0 and report["qp"]["constraints"] > 0
    assert report["machine"]["cpus"] >= 1 and report["machine"]["workers"] == 2
    assert set(report["methods"]) == {"centralized", "lbfgs", "admm", "parametric"}
    for name, row in report["methods"].items():
        for key in METHOD_KEYS:
            assert key in row, (name, key)
        assert len(row["per_step"]["time_s"]) == 3
    assert "model" in report["notes"]["critical_path_time_s"]
    param = report["methods"]["parametric"]
    assert param["status"] == {"optimal": 3}
    # The cold step starts with the interior-point method, the warm ones do not.
    interior = param["per_step"]["interior_rounds"]
    assert interior[0] >= 1 and not any(interior[1:])
    assert param["mean_effective_iterations"] <= param["mean_iterations"]
    assert param["max_flow_diff"] <= 1e-4 * report["flow_range"]
    # L-BFGS stops at the report's criterion: max flow error below 0.01 m3/h.
    assert report["methods"]["lbfgs"]["max_flow_diff"] < 0.01
    assert param["parallel_time_s"] > 0
    newton = param["per_step"]["newton"]
    assert len(newton) == 3
    for log, steps in zip(newton, param["per_step"]["newton_steps"], strict=True):
        assert [set(e) for e in log] == [{"residual", "t", "kinks", "flat_rows"}] * int(steps) \
            + [{"residual"}]
        assert all(0.0 <= e["t"] <= 1.0 and e["kinks"] >= 0 for e in log[:-1])
        # The solve stopped where the coupling residual is at rounding level.
        assert log[-1]["residual"] <= 1e-6 * report["flow_range"]
    assert {p.name for p in tmp_path.iterdir()} >= {"flows.png", "iterations_time.png",
                                                    "newton_convergence.png"}


def test_the_table_says_how_the_cold_step_started(capsys):
    args = ["bench", "water", "--network", "dwn3", "--horizon", "6", "--steps", "1",
            "--workers", "1", "--methods", "parametric", "--no-progress"]
    assert main(args) == 0
    assert "of them the interior-point start" in capsys.readouterr().out
    assert main([*args, "--cold-start", "none"]) == 0
    assert "interior-point start" not in capsys.readouterr().out


def test_multipliers_shift_by_one_hour():
    net = dwn3_network()
    layout = MpcBuilder(net, auto_partition(net, 2), horizon=4).layout
    n_int = layout.interactions.size
    lam = np.arange(4 * n_int, dtype=float)
    grid = lam.reshape(4, n_int)
    shifted = shift_multipliers(lam, layout).reshape(4, n_int)
    np.testing.assert_array_equal(shifted[:2], grid[1:3])
    # The last hour's multipliers stay last; the new last-but-one hour repeats the old one.
    np.testing.assert_array_equal(shifted[2], grid[2])
    np.testing.assert_array_equal(shifted[3], grid[3])


@pytest.mark.parametrize(("network", "horizon", "steps"), [("medium", 6, 3), ("barcelona", 4, 2)])
def test_parametric_flows_match_centralized_every_step(capsys, network, horizon, steps):
    code = main([
        "bench", "water", "--network", network, "--horizon", str(horizon), "--steps",
        str(steps), "--methods", "centralized,parametric", "--workers", "1", "--json",
        "--no-progress",
    ])
    assert code == 0
    report = json.loads(capsys.readouterr().out)
    param = report["methods"]["parametric"]
    assert param["status"] == {"optimal": steps}
    diffs = param["per_step"]["flow_diff"]
    assert len(diffs) == steps
    assert max(diffs) <= 1e-4 * report["flow_range"], diffs
    assert param["max_flow_diff_over_range"] <= 1e-4
    warm = param["warm_steps"]
    assert warm["steps"] == steps - 1
    assert warm["mean_effective_iterations"] <= warm["mean_iterations"]
    assert report["closed_loop"]["hard_violations"] == 0


def test_medium_24h_step_on_a_degenerate_boundary_is_solved(capsys):
    # Step 10 of this loop once left the line search shrinking towards a region
    # boundary at the rounding level of the dual value, without asking any agent.
    code = main([
        "bench", "water", "--network", "medium", "--horizon", "24", "--steps", "10",
        "--methods", "centralized,parametric", "--workers", "1", "--json", "--no-progress",
    ])
    assert code == 0
    param = json.loads(capsys.readouterr().out)["methods"]["parametric"]
    assert param["status"] == {"optimal": 10}
    assert max(param["per_step"]["iterations"]) < 100


def test_the_timed_piqp_step_is_the_fastest_warm_instance(capsys, monkeypatch):
    # A PIQP instance runs at one of two speeds fixed when it is created: the timed
    # baseline of a step is the fastest of the warm instances, each solving that step.
    from coordinator.baselines import centralized
    from paracoord.bench import water

    solve = centralized.WarmPIQP.solve
    speeds: dict[int, float] = {}

    def timed_solve(self, problem):
        result = solve(self, problem)
        if not self.scale_cost:
            # 3.0, 1.0, 2.0, ... seconds: the second instance created is the fastest.
            speeds.setdefault(id(self), (3.0, 1.0, 2.0)[len(speeds) % 3])
            result.solve_time_s = speeds[id(self)]
        return result

    monkeypatch.setattr(centralized.WarmPIQP, "solve", timed_solve)
    code = main([
        "bench", "water", "--network", "dwn3", "--horizon", "4", "--steps", "2",
        "--methods", "centralized", "--json", "--no-progress",
    ])
    assert code == 0
    assert water.WARM_PIQP_INSTANCES >= 2
    central = json.loads(capsys.readouterr().out)["methods"]["centralized"]
    assert len(speeds) == water.WARM_PIQP_INSTANCES
    assert central["per_step"]["time_s"] == [1.0, 1.0]


@pytest.mark.parametrize("flags", [
    ["--network", "dwn3", "--scale", "1"],
    ["--network", "medium", "--scale-sweep", "1"],
    ["--network-file", "{dwn3}", "--scale-sweep", "1,2"],
    ["--scale", "1", "--scale-sweep", "1"],
    ["--methods", ","],
])
def test_flags_that_would_be_ignored_are_refused(flags, capsys, tmp_path):
    # --network dwn3 --scale 1 ran the scaled Barcelona-size copies; a sweep of a file ran
    # its first case before failing; an empty method list ran the centralized one only.
    save_network(dwn3_network(), tmp_path / "dwn3.json")
    flags = [flag.format(dwn3=tmp_path / "dwn3.json") for flag in flags]
    code = main(["bench", "water", *flags, "--horizon", "2", "--steps", "1", "--workers", "1",
                 "--no-progress"])
    assert code == 2
    err = capsys.readouterr().err
    assert err.startswith("paracoord: error: ") and len(err.strip().splitlines()) == 1
