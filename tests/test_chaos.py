"""The fault drill's cases, each against its own deployment of real processes over Zenoh.

Every case judges its solves with the drill's independent check (PIQP at tight
tolerance, local constraints and coupling recomputed from ``x``) and asserts its
bounds (detection within 2 s of a kill, recovery, the process kept serving);
here each case must pass and no solve may be wrong or hang. The security cases
run in tests/test_security.py.
"""

from __future__ import annotations

import json
import subprocess

import pytest

from paracoord.chaos import bad_input, faults, netns
from paracoord.chaos.context import CaseContext
from paracoord.chaos.verdict import Tally
from tests.bus_helpers import ROOT, child_env, cli, wait_gone

pytestmark = pytest.mark.timeout(240)


@pytest.fixture
def ctx(tmp_path):
    tally = Tally()
    yield CaseContext(tmp_path, tally)
    assert tally.wrong_results == 0, tally.wrong_details
    assert tally.hangs == 0
    assert wait_gone("chaos-") == []


def _passed(records):
    records = records if isinstance(records, list) else [records]
    bad = [r for r in records if r["outcome"] != "pass"]
    assert not bad, json.dumps(bad, indent=1, default=str)
    return records


def test_agent_killed_mid_solve_moves_its_subproblem_to_a_spare(ctx):
    (rec,) = _passed(faults.agent_killed(ctx))
    assert rec["detection_s"] <= 2.0 and rec["moved"] == {"s1": "a3"}
    assert ctx.tally.solves_exact == ctx.tally.solves_attempted == 2


def test_agent_killed_and_restarted(ctx):
    _passed(faults.agent_killed_restarted(ctx))
    assert ctx.tally.solves_exact == 3


def test_only_agent_killed_fails_clearly_in_time(ctx):
    (rec,) = _passed(faults.agent_killed_no_spare(ctx))
    assert "no live agent left" in rec["detail"]
    assert ctx.tally.solves_failed_clear == 1


@pytest.mark.slow
def test_agent_paused_is_detected_by_deadline_and_replaced(ctx):
    (rec,) = _passed(faults.agent_paused(ctx))
    assert 1.9 <= rec["detection_s"] <= 10.0  # two attempts of 1 s, then the move


@pytest.mark.slow
def test_coordinator_restart_in_an_mpc_loop(ctx):
    (rec,) = _passed(faults.coordinator_restarted(ctx))
    assert min(rec["plan_stages_shifted"]) >= 1
    assert rec["client_detection_s"] < 2.0


def test_update_reaching_some_agents_is_rolled_forward(ctx):
    _passed(faults.update_partial(ctx))


@pytest.mark.slow
def test_lossy_links_both_directions(ctx):
    (rec,) = _passed(faults.lossy_links(ctx))
    assert rec["verdicts"] == ["exact"] * 6


def test_router_restart(ctx):
    _passed(faults.router_restarted(ctx))


@pytest.mark.netns
def test_agent_host_cut_off_and_healed(ctx):
    reason = netns.netns_unavailable()
    if reason:
        pytest.skip(reason)
    (rec,) = _passed(netns.link_cut_and_healed(ctx))
    assert rec["detection_s"] <= 3.0


def test_bad_messages_are_refused_counted_and_survived(ctx):
    records = _passed(bad_input.bad_messages(ctx))
    names = {r["name"] for r in records}
    for case in ("malformed_msgpack", "wrong_schema", "wrong_protocol_version",
                 "oversized_payload"):
        assert {f"{case}_to_agent", f"{case}_to_coordinator"} <= names
    for case in ("wrong_dtype", "wrong_shape", "nan_multipliers", "inf_multipliers"):
        assert f"{case}_to_agent" in names


def test_forged_replies_are_refused_and_their_agent_replaced(ctx):
    records = _passed(bad_input.forged_replies(ctx))
    assert len(records) == len(bad_input.FORGERIES)
    assert ctx.tally.solves_exact == len(bad_input.FORGERIES)


def test_bad_problems_get_clear_statuses(ctx):
    records = _passed(bad_input.bad_problems(ctx))
    assert {r["name"] for r in records} >= {"indefinite_hessian", "infeasible_local_qp",
                                            "infeasible_coupling_unbounded_dual",
                                            "unbounded_cost"}


def test_live_fuzz_keeps_processes_serving(ctx):
    _passed(bad_input.live_fuzz(ctx, count=400))


def test_chaos_cli_runs_a_case_and_prints_one_json_object(tmp_path):
    r = subprocess.run(cli("chaos", "--json", "--cases", "router_restarted"),
                       capture_output=True, text=True, timeout=200, env=child_env(),
                       cwd=str(ROOT))
    assert r.returncode == 0, r.stderr[-2000:]
    report = json.loads(r.stdout)
    for key in ("solves_attempted", "solves_exact", "solves_failed_clear", "wrong_results",
                "hangs", "cases"):
        assert key in report
    assert report["wrong_results"] == report["hangs"] == 0
    (case,) = report["cases"]
    assert case["name"] == "router_restarted" and case["outcome"] == "pass"
    assert case["recovery_s"] is not None


def test_chaos_cli_refuses_unknown_cases():
    r = subprocess.run(cli("chaos", "--cases", "nope"), capture_output=True, text=True,
                       timeout=60, env=child_env(), cwd=str(ROOT))
    assert r.returncode == 2 and "unknown case" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize("flags, word", [
    (["--cases", ","], "expected case names"),  # was read as "every case"
    (["--cases", ""], "expected case names"),
    (["--budget", "nan"], "a number of seconds > 0"),  # was an unlimited budget
    (["--budget", "inf"], "a number of seconds > 0"),
    (["--budget", "0"], "a number of seconds > 0"),
])
def test_chaos_cli_refuses_empty_selections_and_unbounded_budgets(capsys, flags, word):
    from paracoord.cli import build_parser

    with pytest.raises(SystemExit) as exit_:
        build_parser().parse_args(["chaos", *flags])
    assert exit_.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("paracoord chaos: error: argument --") and word in err


def test_chaos_cli_budget_used_up_is_not_a_complete_drill(capsys):
    from paracoord.cli import build_parser
    from paracoord.commands.chaos import EXIT_INCOMPLETE

    # 1e-9 s is used up before the first case starts: nothing runs, nothing fails.
    args = build_parser().parse_args(["chaos", "--json", "--cases", "bad_problems,bad_messages",
                                      "--budget", "1e-9"])
    assert args.func(args) == EXIT_INCOMPLETE == 3
    report = json.loads(capsys.readouterr().out)
    assert report["passed"] == report["failed"] == 0
    assert report["skipped"] == report["skipped_budget"] == 2
    assert all(c["budget_used_up"] for c in report["cases"])
