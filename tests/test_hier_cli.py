"""``paracoord hier``: JSON shape, files, plots, and clear errors for bad input."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agents.hierarchical.design import centralized_design, report_constraints, report_tightening
from agents.hierarchical.rate import safe_reference_step_lp
from paracoord.commands import hier

pytestmark = pytest.mark.timeout(180)
ROOT = Path(__file__).resolve().parents[1]


def _run(argv, capsys):
    code = hier.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_table_json_keys_values_and_null_for_star(capsys):
    code, out, _ = _run(["table", "--delta0", "0.3", "--N", "42,49", "--json"], capsys)
    assert code == 0
    data = json.loads(out)
    assert set(data["table"]) == {"0.3"} and set(data["table"]["0.3"]) == {"42", "49"}
    assert data["table"]["0.3"]["49"] is None  # our "*"
    assert data["report"]["0.3"]["49"] == 0.70
    from agents.hierarchical.scenario import lower_loop

    design = centralized_design(lower_loop("spring"), report_constraints(),
                                report_tightening(0.3))
    ref = safe_reference_step_lp(design.problem(), 42).value
    assert abs(data["table"]["0.3"]["42"] - ref) <= 1e-4 + 1e-7
    assert data["milp_time_s"]["0.3"]["42"] > 0
    assert data["lemma2"]["0.3"]["holds"] is True


def test_simulate_json_out_file_and_plots(tmp_path, capsys):
    out_file = tmp_path / "traj.npz"
    code, out, _ = _run(["simulate", "--controller", "hinone", "--json", "--out", str(out_file),
                         "--plots", str(tmp_path)], capsys)
    assert code == 0
    data = json.loads(out)
    assert data["controller"] == "hinone" and data["scenario"] == "section2"
    assert set(data["max_violation"]) >= {"y1_max", "y2_minus_y1"}
    assert data["max_violation"]["y2_minus_y1"] > 0.1
    first = data["violation_intervals_s"]["y2_minus_y1"][0][0]
    assert data["time_of_max_violation_s"]["y2_minus_y1"] >= first > 49
    assert len(data["solve_times_s"]["hinone"]) == 12
    arrays = np.load(out_file)
    assert arrays["hinone_y"].shape == (len(arrays["hinone_t"]), 4)
    for name in ("hier_fig5_positions.png", "hier_fig6_references.png", "hier_fig7_zoom.png"):
        assert (tmp_path / name).stat().st_size > 1000


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["table", "--N", "4x"], "--N"),
        (["table", "--delta0", "0.9"], "--delta0"),
        (["simulate", "--controller", "pid"], "--controller"),
        (["simulate", "--controller", "himpc", "--out", "x.txt"], "--out"),
        (["simulate", "--controller", "hinone,hiqp", "--bus"], "exactly one controller"),
        (["simulate", "--controller", "hinone", "--kill", "hinone@3"], "--bus runs only"),
        (["table", "--section", "3", "--sets", "augmented"], "--section 2 only"),
        (["simulate", "--controller", "hinone", "--gain", "report-negated"], "not Schur"),
        (["formulations", "--only", "nope"], "--only"),
        (["formulations", "--p2", "0.5"], "--p2"),
        (["simulate", "--controller", "dhimpc", "--Ni", "51,32"], "--Ni"),
        (["simulate", "--controller", "dhimpc", "--Ni", "51,0,25"], "--Ni"),
    ],
)
def test_bad_input_one_line_exit_2(argv, needle, capsys):
    code, _, err = _run(argv, capsys)
    assert code == 2
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


@pytest.mark.parametrize("periods", ["51,25,32", "40,40,40"])
def test_ni_gives_each_subsystem_its_period_in_order(periods, capsys):
    # --Ni once went through the parser of --N lists, which sorts and merges its values:
    # 51,32,25 ran as 25,32,51, and 40,40,40 was refused as one value.
    code, out, _ = _run(["simulate", "--controller", "dhimpc", "--Ni", periods, "--t-end", "10",
                         "--json"], capsys)
    assert code == 0, out
    assert json.loads(out)["N"] == [int(v) for v in periods.split(",")]


def test_bad_input_json_error_object(capsys):
    code, out, _ = _run(["table", "--N", "0", "--json"], capsys)
    assert code == 2 and json.loads(out)["status"] == "error"


def test_module_entry_point_prints_only_json():
    proc = subprocess.run(
        [sys.executable, "-m", "paracoord.commands.hier", "table", "--delta0", "0.55", "--N",
         "21", "--json"],
        cwd=ROOT, capture_output=True, text=True, timeout=120, check=False,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)  # nothing else on stdout (e.g. no solver banner)
    assert data["table"]["0.55"]["21"] < 1e-4
