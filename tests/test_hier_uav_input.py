"""Bad input to ``paracoord hier``, ``paracoord uav`` and ``paracoord bench uav``: one line
naming the flag or the file's field and exit code 2, never a hang, a traceback or a silently
empty or wrong result. Every case here once hung, failed with an internal error, or ran on
nonsense; each is refused before any long computation or process starts."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import pytest

from agents.hierarchical.components import Timebase
from agents.hierarchical.limits import MAX_RATIO
from agents.hierarchical.nodes import make_nodes
from agents.hierarchical.scenario import SCENARIOS, make_setup
from paracoord.bench.uav import register_bench
from paracoord.commands import hier, uav

pytestmark = pytest.mark.timeout(30)

SCENARIO_DIR = Path(__file__).parents[1] / "agents" / "uav" / "scenarios"


def _one_line_error(code: int, err: str, needle: str) -> None:
    assert code == 2, err
    assert needle in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "internal error" not in err


def _hier(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    code = hier.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="paracoord")
    sub = parser.add_subparsers(dest="command")
    uav.register(sub)
    bench = sub.add_parser("bench").add_subparsers(dest="bench_command")
    register_bench(bench)
    return parser


def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    """``paracoord uav|bench ...`` in this process: (exit code, stdout, stderr)."""
    try:
        args = _parser().parse_args(argv)
        code = int(args.func(args))
    except SystemExit as exc:  # argparse refused an option
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    return code, out, err


# --- hier: ratios, controllers, bus runs --------------------------------------------------

@pytest.mark.parametrize(("argv", "needle"), [
    (["simulate", "--controller", "himpc", "--N", "99999999999999999999", "--t-end", "1"],
     "--N"),
    (["simulate", "--controller", "himpc", "--N", str(MAX_RATIO + 1)], "--N"),
    (["simulate", "--controller", "dhimpc", "--Ni", "1,1,99999999999999999999"], "--Ni"),
    (["table", "--N", "100000000000", "--delta0", "0.3"], "--N"),
    (["table", "--N", "1-100000000000"], "--N"),
    (["simulate", "--controller", ""], "--controller names no controller"),
    (["simulate", "--controller", ",,"], "--controller names no controller"),
    (["simulate", "--controller", "himpc,himpc"], "himpc given more than once"),
    (["simulate", "--controller", "himpc", "--Ni", "1,1,1"], "--Ni sets the periods of dhimpc"),
    (["simulate", "--controller", "dhimpc", "--N", "3"], "dhimpc takes --Ni"),
    (["simulate", "--controller", "hinone", "--bus", "--t-end", "2", "--kill", "hinone@1000"],
     "--kill: the time 1000 s is not before the end"),
    (["simulate", "--controller", "hinone", "--bus", "--t-end", "1", "--speed", "1e6"],
     "--speed: at most 100"),
    (["simulate", "--controller", "hinone", "--bus", "--t-end", "1", "--speed", "1e-6"],
     "more than a week"),
])
def test_hier_bad_input_is_one_line_exit_2(argv, needle, capsys):
    code, _, err = _hier(argv, capsys)
    _one_line_error(code, err, needle)


def test_hier_ratio_bound_is_the_setups(capsys):
    assert hier.MAX_RATIO == MAX_RATIO
    for kw in ({"N": 10 ** 20}, {"N_sub": (1, 1, 10 ** 20)}, {"N": 49.5}):
        with pytest.raises(ValueError, match="field 'N"):
            make_setup(SCENARIOS["section3"], **kw)


def test_hier_node_factory_checks_controller_and_t0():
    with pytest.raises(ValueError, match=r"field 'controller'.*'zz'"):
        make_nodes("plant", "zz")
    with pytest.raises(ValueError, match="field 't0'"):
        make_nodes("plant", "hinone", t0=math.inf)
    with pytest.raises(ValueError, match="field 'scale'"):
        Timebase(0.0, -1.0)


def test_hier_table_section3_prints_text(capsys):
    # Its set information was overwritten by the --sets option: the text output failed.
    code, out, err = _hier(["table", "--section", "3", "--N", "3", "--delta0", "0.3"], capsys)
    assert code == 0, err
    assert "sub1: MOARS" in out


def test_hier_run_without_upper_step_says_n_a(capsys):
    code, out, err = _hier(["simulate", "--controller", "hinone", "--t-end", "1e-9"], capsys)
    assert code == 0, err
    assert "n/a (no upper-layer step" in out and "0.000 ms" not in out
    code, out, _ = _hier(["simulate", "--controller", "hinone", "--t-end", "1e-9", "--json"],
                         capsys)
    assert json.loads(out)["solve_time_stats_s"] == {"max": None, "mean": None, "steps": 0}


def test_hier_bus_line_of_a_kill_that_did_not_happen(monkeypatch, capsys):
    # A node that was never killed (the run ended first) has no kill time: it failed to print.
    from paracoord.commands import hier_bus

    report = {"lockstep_equal": {"equal": True, "steps_compared": 1, "max_abs_state_diff": 0.0},
              "replay_equal": {"equal": True, "steps_compared": 1, "max_abs_state_diff": 0.0},
              "missing_steps": 0, "timing_faults": {},
              "kill": {"node": "hinone", "at_s": None, "last_release_s": None}}
    run = hier_bus.BusRun(report=report)
    monkeypatch.setattr(hier_bus, "run_bus", lambda *a, **k: run)
    monkeypatch.setattr(hier_bus, "bus_violations", lambda *a, **k: {})
    code, out, err = _hier(["simulate", "--controller", "hinone", "--bus", "--t-end", "2",
                            "--kill", "hinone@1"], capsys)
    assert code == 0, err
    assert "hinone was not killed (the run ended first)" in out


# --- uav simulate and bench uav -----------------------------------------------------------

@pytest.mark.parametrize(("argv", "needle"), [
    (["uav", "simulate", "--scenario", "single", "--duration", "1e9"], "--duration"),
    (["uav", "simulate", "--scenario", "single", "--duration", "0.01"], "--duration"),
    (["uav", "simulate", "--scenario", "single", "--duration", "1e-9"], "--duration"),
    (["uav", "simulate", "--scenario", "single", "--duration", "nan"], "--duration"),
    (["bench", "uav", "--no-levers", "--duration", "1e9"], "--duration"),
    (["bench", "uav", "--no-levers", "--duration", "0.01"], "--duration"),
    (["bench", "uav", "--no-levers", "--planners", "potential,potential"], "more than once"),
    (["uav", "simulate", "--scenario", "single", "--duration", "3", "--stop", "zz@1"],
     "--stop: no node named 'zz'"),
    (["uav", "simulate", "--scenario", "single", "--duration", "3", "--stop", "plan-leader@3"],
     "--stop: the time 3 s is not before the end"),
    (["uav", "simulate", "--scenario", "single", "--duration", "2", "--bus", "--kill",
      "plan-leader@9"], "--kill: the time 9 s"),
    (["uav", "simulate", "--scenario", "single", "--duration", "2", "--bus", "--speed", "1e6"],
     "--speed: at most 16"),
    (["uav", "simulate", "--scenario", "single", "--duration", "2", "--bus", "--speed", "1e-9"],
     "more than a week"),
])
def test_uav_bad_input_is_one_line_exit_2(argv, needle, capsys):
    code, _, err = _cli(argv, capsys)
    _one_line_error(code, err, needle)


def test_uav_run_shorter_than_indices_from_says_n_a(capsys):
    code, out, err = _cli(["uav", "simulate", "--scenario", "single", "--duration", "1"], capsys)
    assert code == 0, err
    assert "indices n/a" in out and "indices_from = 25 s" in out and "J_tt=0" not in out
    code, out, _ = _cli(["uav", "simulate", "--scenario", "single", "--duration", "0.0714",
                         "--json"], capsys)
    data = json.loads(out)
    assert data["indices"] == {"J_tt": None, "J_fpt": None, "J_u": None}
    assert "indices_from" in data["indices_note"]


def test_bench_uav_shortest_duration_runs(capsys):
    code, out, err = _cli(["bench", "uav", "--no-levers", "--planners", "potential",
                           "--duration", "0.0714", "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["runs"]["potential"]["linear_mean_ms"] > 0


def test_uav_summary_line_prints_n_a_for_what_was_not_measured():
    out = {"indices": {"J_tt": 1.0, "J_fpt": 0.0, "J_u": 2.0}, "collisions": 0,
           "min_distance_obstacles": 1.0, "speed_vs_real_time": None,
           "step_time_ms": {"linear_mean": None, "hybrid_mean": None}}
    line = uav.summary_line(out, "single", "decentralized")
    assert "linear MPC n/a mean; planner n/a mean; n/a real time" in line
