"""EPANET import (WNTR), graph partition and the MPC on imported networks.

Net1, Net3 and Anytown come from the installed ``wntr`` package (its model library and
its test files), not from this repository. Reference values come from WNTR itself
(element counts, ``Tank.get_volume``, ``HeadPump.get_head_curve_coefficients``,
``wntr.metrics.expected_demand``), from brute-force sampling, or from an independent
solver (PIQP on the stacked QP).
"""

from __future__ import annotations

import json
import math
import re
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

wntr = pytest.importorskip("wntr")

from coordinator.api import solve  # noqa: E402
from coordinator.baselines.centralized import solve_centralized  # noqa: E402
from paracoord.commands.water import MAX_QP_HORIZON  # noqa: E402
from paracoord.commands.water import main as water_main  # noqa: E402
from plants.water import (  # noqa: E402
    bfs_partition,
    cut_size,
    dwn3_network,
    graph_partition,
    load_network,
    load_network_source,
    medium_network,
    nominal_demand,
    partition_network,
    simulate_closed_loop,
    validate_network,
)
from plants.water.epanet import (  # noqa: E402
    EpanetImportError,
    ImportOptions,
    import_inp,
    network_from_wntr,
)
from plants.water.epanet_library import shipped_inp  # noqa: E402
from plants.water.epanet_math import (  # noqa: E402
    hourly_pattern,
    pattern_cycle_hours,
    pump_curve_flow_head,
    tank_volume,
)
from plants.water.fileformat import dumps, loads  # noqa: E402
from plants.water.mpc import MpcBuilder  # noqa: E402
from plants.water.network import Network, NetworkError  # noqa: E402
from plants.water.partition import PartitionError  # noqa: E402
from tests.hypothesis_budget import examples  # noqa: E402

pytestmark = pytest.mark.timeout(300)

#: Anytown's six new pipes have a placeholder diameter of 0.0001 in; they get the
#: smallest diameter of the existing Anytown pipes (8 in) for their flow limit.
ANYTOWN = ImportOptions(min_diameter=8 * 0.0254, max_velocity=3.0)
OPTIONS = {"Net1": ImportOptions(), "Net3": ImportOptions(), "Anytown": ANYTOWN}


def _wn(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return wntr.network.WaterNetworkModel(str(shipped_inp(name)))


@pytest.fixture(scope="module")
def imported():
    return {name: import_inp(shipped_inp(name), OPTIONS[name]) for name in OPTIONS}


# ------------------------------------------------------------------------ import


@pytest.mark.parametrize("name", list(OPTIONS))
def test_import_counts_match_wntr(imported, name):
    net, report = imported[name]
    wn = _wn(name)
    validate_network(net)
    kinds = [a.kind for a in net.actuators]
    assert net.n_tanks == wn.num_tanks == report.network["tanks"]
    assert net.n_sources == wn.num_reservoirs
    assert net.n_complex == wn.num_junctions
    assert kinds.count("pump") == wn.num_pumps
    assert kinds.count("valve") == wn.num_valves
    assert kinds.count("pipe") == wn.num_pipes
    assert len(net.node_ids()) == wn.num_nodes
    assert net.n_actuators == wn.num_links
    # every EPANET link joins the same two nodes (a reservoir link may be reversed)
    ends = {a.id.split(":", 1)[1]: {a.from_node, a.to_node} for a in net.actuators}
    for link_name, link in wn.links():
        assert ends[link_name] == {link.start_node_name, link.end_node_name}
    with_demand = {n for n, j in wn.junctions() if any(
        d.base_value > 0 for d in j.demand_timeseries_list)}
    assert {d.node for d in net.demands} == with_demand


@pytest.mark.parametrize("name", list(OPTIONS))
def test_hourly_demand_equals_wntr_expected_demand(imported, name):
    net, _ = imported[name]
    wn = _wn(name)
    hours = 48
    expected = wntr.metrics.expected_demand(wn, start_time=0, end_time=(hours - 1) * 3600,
                                            timestep=3600)
    ours = nominal_demand(net, 0, hours)
    col = {d.id: k for k, d in enumerate(net.demands)}
    for node in expected.columns:
        want = expected[node].to_numpy() * 3600.0  # m3/s -> m3/h
        got = sum((ours[:, col[d]] for d in col if net.demands[col[d]].node == node),
                  np.zeros(hours))
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9, err_msg=node)


def test_tank_volumes_match_wntr(imported):
    net, _ = imported["Net3"]
    wn = _wn("Net3")
    tanks = {t.id: t for t in net.tanks}
    for name, t in wn.tanks():
        assert tanks[name].v_min == pytest.approx(t.get_volume(t.min_level))
        assert tanks[name].v_max == pytest.approx(t.get_volume(t.max_level))
        assert tanks[name].v0 == pytest.approx(t.get_volume(t.init_level))
        assert tank_volume(t, t.max_level) == pytest.approx(math.pi / 4 * t.diameter**2
                                                            * t.max_level)


@pytest.mark.parametrize(("name", "pump"), [("Net1", "9"), ("Net3", "10"), ("Net3", "335")])
def test_pump_limit_is_zero_head_of_epanet_curve(imported, name, pump):
    # 1- and 3-point curves: EPANET's H = A - B Q^C; WNTR computes A, B, C itself.
    net, _ = imported[name]
    p = _wn(name).get_link(pump)
    a, b, c = p.get_head_curve_coefficients()
    q_zero = (a / b) ** (1.0 / c) * 3600.0
    act = next(x for x in net.actuators if x.id == f"pump:{pump}")
    assert act.q_max == pytest.approx(q_zero, rel=1e-9)
    assert act.q_min == 0.0 and act.kind == "pump" and act.tariff in net.tariffs
    head = a - b * (q_zero / 2 / 3600.0) ** c
    eff = _wn(name).options.energy.global_efficiency / 100.0
    assert act.energy == pytest.approx(1000 * 9.81 * head / eff / 3.6e6, rel=1e-9)


def test_multipoint_curve_extends_its_last_segment():
    pts = [(0.0, 300.0), (2000.0, 292.0), (4000.0, 270.0), (6000.0, 230.0), (8000.0, 181.0)]
    q_max, head = pump_curve_flow_head(pts)
    slope, intercept = np.polyfit([6000.0, 8000.0], [230.0, 181.0], 1)
    assert q_max == pytest.approx(-intercept / slope)
    assert head == pytest.approx(np.interp(q_max / 2, *zip(*pts, strict=True)))


@settings(max_examples=examples(40), deadline=None)
@given(
    values=st.lists(st.floats(0.0, 5.0), min_size=1, max_size=9),
    step=st.sampled_from([600, 900, 1800, 2700, 3600, 5400, 7200]),
    start=st.sampled_from([0, 900, 3600, 4500]),
)
def test_hourly_pattern_is_the_mean_of_every_second(values, step, start):
    hours = pattern_cycle_hours(len(values), step)
    got = hourly_pattern(values, step, start, hours)
    seconds = np.arange(hours * 3600) + start
    brute = np.asarray(values)[(seconds // step) % len(values)].reshape(hours, 3600).mean(1)
    np.testing.assert_allclose(got, brute, rtol=1e-12, atol=1e-12)
    # a cycle holds whole pattern periods
    assert (hours * 3600) % (len(values) * step) == 0


def test_report_lists_each_unrepresented_topic_once(imported):
    _, report = imported["Net3"]
    topics = [item.topic for item in report.items]
    assert len(topics) == len(set(topics))
    by_topic = {item.topic: item for item in report.items}
    assert by_topic["controls and rules"].count == len(_wn("Net3").control_name_list) == 18
    assert by_topic["pump curves"].count == 2
    assert any("energy price" in d for d in report.defaults)
    text = "\n".join(report.lines())
    assert text.count("controls and rules") == 1


def test_pipe_networks_round_trip_through_the_file_format(imported):
    net, _ = imported["Net3"]
    assert any(a.kind == "pipe" and a.q_min == -a.q_max for a in net.actuators)
    assert loads(dumps(net)) == net


# --------------------------------------------------------------------- bad input


def test_anytown_placeholder_pipes_are_named():
    with pytest.raises(EpanetImportError, match=r"junction '5'.*--min-diameter"):
        import_inp(shipped_inp("Anytown"))


def test_network_without_reservoir_is_rejected_naming_an_element():
    with pytest.raises(EpanetImportError, match=r"not reachable from any source"):
        import_inp(shipped_inp("Net2"))


def test_tank_without_inflow_is_named():
    wn = _wn("Net1")
    wn.get_link("110").check_valve = True  # tank 2 -> junction 12 only
    with pytest.raises(EpanetImportError, match=r"tank '2' has no inflow"):
        network_from_wntr(wn)


def test_unreadable_file_names_the_file(tmp_path):
    bad = tmp_path / "bad.inp"
    bad.write_text("[JUNCTIONS]\n J1 garbage here\n")
    with pytest.raises(EpanetImportError, match=r"bad.inp"):
        import_inp(bad)
    with pytest.raises(EpanetImportError, match="max_velocity"):
        ImportOptions(max_velocity=0)


# ------------------------------------------------------------------ bad input files


def _net1_edit(tmp_path, pattern, replacement):
    """Net1 with one regular-expression edit (it must match exactly once)."""
    text, n = re.subn(pattern, replacement, shipped_inp("Net1").read_text(), count=1,
                      flags=re.MULTILINE)
    assert n == 1, pattern
    path = tmp_path / "net1-edited.inp"
    path.write_text(text)
    return path


NOTHING = "no junctions, tanks or reservoirs: nothing to import"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("", "the file is empty"),
        ("\n\n  \n", NOTHING),
        ("[END]\n", NOTHING),
        ("[TITLE]\nx\n[END]\n", NOTHING),
        # a reservoir no link leaves is dropped as idle: nothing is left
        ("[RESERVOIRS]\n R1 50 ;\n[OPTIONS]\n Units CMH\n[END]\n", "nothing left to import"),
    ],
)
def test_inp_without_a_network_is_refused(tmp_path, text, message):
    path = tmp_path / "e.inp"
    path.write_text(text)
    with pytest.raises(EpanetImportError, match=re.escape(message)):
        import_inp(path)


@pytest.mark.parametrize(
    ("value", "message"),
    [
        ("-50.5", "diameter -50.5 is negative (EPANET error 209)"),
        ("0", "diameter 0 (EPANET makes it a reservoir of fixed level"),
    ],
)
def test_tank_diameter_must_be_positive(tmp_path, value, message):
    path = _net1_edit(tmp_path, r"^( 2\s+850\s+120\s+100\s+150\s+)50\.5", rf"\g<1>{value}")
    with pytest.raises(EpanetImportError, match=r"\[TANKS\] line 24: tank '2': "
                       + re.escape(message)):
        import_inp(path)


def test_duplicate_ids_are_refused_as_epanet_does(tmp_path):
    path = _net1_edit(tmp_path, r"^( 32\s+710\s+100.*)$", "\\1\n\\1")
    with pytest.raises(EpanetImportError, match=r"\[JUNCTIONS\] line 17: duplicate ID '32' "
                       r"\(the junction at line 16 has it; EPANET error 215\)"):
        import_inp(path)
    # junctions and tanks share one ID space; renaming tank 2 leaves pipe 110 at an
    # unknown node, which makes WNTR fail: the duplicate is still what is named
    path = _net1_edit(tmp_path, r"^ 2(\s+850)", r" 32\1")
    with pytest.raises(EpanetImportError, match=r"\[TANKS\] line 24: duplicate ID '32'"):
        import_inp(path)


def test_pattern_timestep_must_be_positive(tmp_path):
    # WNTR reads 0:00 as 1 s, which averaged Net1's 12-factor pattern to a constant 1
    path = _net1_edit(tmp_path, r"(Pattern Timestep\s+)2:00", r"\g<1>0:00")
    with pytest.raises(EpanetImportError,
                       match=r"\[TIMES\] line 119: Pattern Timestep 0:00 must be positive"):
        import_inp(path)


def test_truncated_and_inconsistent_files_name_section_line_and_id(tmp_path):
    truncated = tmp_path / "truncated.inp"
    truncated.write_text("\n".join(shipped_inp("Net1").read_text().splitlines()[:33]))
    with pytest.raises(EpanetImportError, match=r"\[JUNCTIONS\] line 8 \('10 710 0'\): the "
                       r"file gives no flow units.*no \[END\] line: is it cut short\?"):
        import_inp(truncated)
    # reservoir 9 deleted: pump 9 starts at a node the file no longer defines
    path = _net1_edit(tmp_path, r"^ 9\s+800.*$", "")
    with pytest.raises(EpanetImportError, match=r"\[PUMPS\] line 43 \('9 9 10 HEAD 1'\): "
                       r"ID '9' is not defined in the file"):
        import_inp(path)
    path = _net1_edit(tmp_path, r"(Units\s+)GPM", r"\g<1>FOO")
    with pytest.raises(EpanetImportError,
                       match=r"\[OPTIONS\] line \d+ \('Units FOO'\): unknown value 'FOO'"):
        import_inp(path)
    # WNTR's own errors (wrapped as "error 200") keep their section and line
    bad = tmp_path / "bad.inp"
    bad.write_text("[OPTIONS]\n Units CMH\n[JUNCTIONS]\n J1 10 0 ;\n[PIPES]\n"
                   " P1 J1 J9 100 300 100 0 Open ;\n")
    with pytest.raises(EpanetImportError, match=r"\[PIPES\]: \(Error 203\) undefined node, "
                       r"'J9', at line 6"):
        import_inp(bad)


def test_cli_names_what_is_wrong_with_the_input_file(tmp_path, capsys):
    empty_inp = tmp_path / "empty.inp"
    empty_inp.write_text("")
    empty_net = tmp_path / "empty.json"  # as imports wrote it before they were refused
    empty_net.write_text(dumps(Network("empty", (), (), (), (), ())))
    cases = [
        (["import", "/dev/null"], "/dev/null: not a regular file"),
        (["import", str(tmp_path)], "is a directory, not a file"),
        (["import", str(empty_inp)], "the file is empty"),
        (["qp", "/dev/null"], "NET '/dev/null': not a regular file"),
        (["qp", str(tmp_path)], "is a directory, not a file"),
        (["qp", str(empty_inp)], "the file is empty"),
        (["qp", str(empty_net)], "the network has no tanks, sources or complex nodes"),
    ]
    for argv, message in cases:
        extra = ["-o", str(tmp_path / "x.json")] if argv[0] == "import" else ["--no-progress"]
        assert water_main(["water", *argv, *extra]) == 2, argv
        err = capsys.readouterr().err.strip()
        assert message in err and err.startswith("paracoord: error:") and "\n" not in err


@pytest.mark.parametrize("horizon", [str(MAX_QP_HORIZON + 1), "10000000000",
                                     "99999999999999999999999"])
def test_cli_qp_horizon_is_bounded(horizon, capsys):
    # without the bound: a MemoryError, a ValueError from NumPy, or a week-plus QP
    with pytest.raises(SystemExit) as info:
        water_main(["water", "qp", "dwn3", "--groups", "2", "--horizon", horizon,
                    "--no-progress"])
    assert info.value.code == 2
    assert f"argument --horizon: expected whole hours from 1 to {MAX_QP_HORIZON}" in (
        capsys.readouterr().err)


# ------------------------------------------------------------------- partition


def _check_cover(net, part, groups):
    nodes = [n for g in part.groups for n in g]
    assert sorted(nodes) == sorted(net.node_ids()) and part.n_groups == groups
    assert all(part.groups)


@pytest.mark.parametrize(("name", "groups"), [("Net3", 2), ("Net3", 4), ("Net3", 8),
                                              ("Anytown", 3), ("Net1", 2)])
def test_graph_partition_cuts_no_more_than_the_bfs_baseline(imported, name, groups):
    net, _ = imported[name]
    part = graph_partition(net, groups)
    base = bfs_partition(net, groups)
    _check_cover(net, part, groups)
    _check_cover(net, base, groups)
    assert cut_size(net, part) <= cut_size(net, base)
    # coupling rows = horizon x interaction flows, counted on the QP itself
    problem = MpcBuilder(net, part, horizon=3).build()
    assert problem.n_coupling == 3 * cut_size(net, part)


def test_kl_partition_without_metis_is_valid(imported):
    net, _ = imported["Net3"]
    part = graph_partition(net, 4, method="kl")
    _check_cover(net, part, 4)
    assert cut_size(net, part) <= cut_size(net, bfs_partition(net, 4))


def test_partition_errors(imported):
    net, _ = imported["Net1"]
    with pytest.raises(PartitionError, match=r"n_groups must be an integer in \[1, 11\]"):
        graph_partition(net, 12)
    with pytest.raises(PartitionError, match="unknown partition method"):
        graph_partition(net, 2, method="spectral")


def test_partition_network_keeps_tank_groups_for_generated_networks(imported):
    med = medium_network(0)
    from plants.water import auto_partition

    assert partition_network(med, 4) == auto_partition(med, 4)
    net, _ = imported["Net3"]
    assert partition_network(net, 8).n_groups == 8  # more groups than tanks


@pytest.mark.slow
def test_skeletonized_net6_partition_beats_baseline():
    net, report = import_inp(shipped_inp("Net6"), ImportOptions(skeletonize=0.3048))
    assert report.skeletonized["junctions"] < report.epanet["junctions"] == 3323
    assert net.n_complex == report.skeletonized["junctions"]
    part = graph_partition(net, 8)
    assert cut_size(net, part) <= cut_size(net, bfs_partition(net, 8))


# ----------------------------------------------------------------- closed loop


class _BothSolvers:
    """Closed-loop solve callable: PIQP (tight) drives the plant, parametric must match."""

    def __init__(self, layout):
        self.layout = layout
        self.diffs: list[float] = []
        self.ranges: list[float] = []
        self.statuses: list[str] = []

    def __call__(self, problem, warm=None):
        ref = solve_centralized(problem, solver="piqp", tol=1e-12)
        assert ref.status == "optimal", ref.message
        par = solve(problem, "parametric")
        self.statuses.append(par.status)
        ref_flows = self.layout.flows(ref.x)
        self.diffs.append(float(np.max(np.abs(self.layout.flows(par.x) - ref_flows))))
        self.ranges.append(float(np.ptp(ref_flows)))
        return ref.x, {}


@pytest.mark.parametrize(("name", "groups"), [("Net1", 2), ("Net3", 3), ("Anytown", 3)])
def test_closed_loop_parametric_equals_piqp_every_step(imported, name, groups):
    net, _ = imported[name]
    part = graph_partition(net, groups)
    horizon, steps = 6, 3
    runner = _BothSolvers(MpcBuilder(net, part, horizon=horizon).layout)
    loop = simulate_closed_loop(net, runner, hours=steps, horizon=horizon, partition=part)
    assert runner.statuses == ["optimal"] * steps
    flow_range = max(runner.ranges)
    assert flow_range > 0
    assert max(runner.diffs) <= 1e-6 * flow_range, (runner.diffs, flow_range)
    assert loop.hard_count == 0, loop.hard_messages


@pytest.mark.slow
def test_skeletonized_ky12_day_ahead_qp_is_exact_without_proximal_rounds():
    """A network of the standard set (Kentucky 12, 2,347 junctions): its MPC costs are of
    order 1e-3, and agents once judged such Hessians singular and crawled through
    proximal rounds (500 rounds without an optimum); the parametric flows must equal
    PIQP's at 1e-6 of the flow range."""
    net, _ = import_inp(shipped_inp("ky12"), ImportOptions(skeletonize=0.3048))
    part = graph_partition(net, 8)
    builder = MpcBuilder(net, part, horizon=24)
    problem = builder.build()
    ref = solve_centralized(problem, solver="piqp", tol=1e-10)  # 1e-12: no convergence
    assert ref.status == "optimal", ref.message
    par = solve(problem, "parametric", max_iterations=150)
    assert par.status == "optimal", par.message
    assert par.info.get("proximal_rounds", 0) == 0
    ref_flows = builder.layout.flows(ref.x)
    diff = float(np.max(np.abs(builder.layout.flows(par.x) - ref_flows)))
    assert diff <= 1e-6 * float(np.ptp(ref_flows))


# ------------------------------------------------------------------- CLI, sources


def test_cli_import_writes_a_loadable_file(tmp_path, capsys):
    out = tmp_path / "net3.json"
    assert water_main(["water", "import", "Net3", "-o", str(out), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["status"] == "ok" and doc["report"]["network"]["tanks"] == 3
    net, _ = import_inp(shipped_inp("Net3"))
    assert load_network(out) == net


def test_cli_import_options_reach_the_network(tmp_path, capsys):
    out = tmp_path / "net1.json"
    code = water_main(["water", "import", str(shipped_inp("Net1")), "-o", str(out),
                       "--max-velocity", "1.5", "--water-price", "0.3", "--energy-price",
                       "0.2", "--horizon-pattern", "48", "--skeletonize", "8in"])
    assert code == 0
    assert "skeletonized:" in capsys.readouterr().out
    net = load_network(out)
    pipe = _wn("Net1").get_link("10")
    act = next(a for a in net.actuators if a.id == "pipe:10")
    assert act.q_max == pytest.approx(1.5 * math.pi / 4 * pipe.diameter**2 * 3600)
    assert {s.price for s in net.sources} == {0.3}
    assert all(len(p) == 48 for p in net.patterns.values())
    assert all(max(t) == pytest.approx(0.2) for t in net.tariffs.values())


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["water", "import", "/no/such.inp"], "no such file"),
        (["water", "import", "Anytown"], "junction '5'"),
        (["water", "import", "Net1", "--max-velocity", "-1"], "max_velocity"),
        (["water", "qp", "/no/such.json"], "no such file"),
        (["water", "qp", "nope"], "not a generated network (dwn3, medium, barcelona)"),
    ],
)
def test_cli_bad_input_exits_2_with_one_line(argv, message, capsys, tmp_path):
    assert water_main([*argv, "-o", str(tmp_path / "x.json")] if argv[1] == "import"
                      else argv) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and err.startswith("paracoord: error:") and "\n" not in err


def test_cli_qp_counts_coupling_rows(tmp_path, capsys):
    out = tmp_path / "net1.json"
    assert water_main(["water", "import", "Net1", "-o", str(out)]) == 0
    capsys.readouterr()
    code = water_main(["water", "qp", str(out), "--groups", "2", "--horizon", "4",
                       "--solve", "centralized,parametric", "--json", "--no-progress"])
    assert code == 0
    fig = json.loads(capsys.readouterr().out)
    assert fig["qp"]["coupling_rows"] == 4 * fig["interaction_flows"] > 0
    assert fig["solves"]["parametric"]["max_flow_diff_over_range"] <= 1e-6


def test_cli_qp_takes_a_generated_network_by_name(capsys):
    code = water_main(["water", "qp", "dwn3", "--groups", "2", "--horizon", "3", "--json",
                       "--no-progress"])
    assert code == 0
    fig = json.loads(capsys.readouterr().out)
    assert fig["qp"]["coupling_rows"] == 3 * fig["interaction_flows"] > 0


def test_load_network_source(tmp_path):
    assert load_network_source("dwn3", None) == dwn3_network()
    assert load_network_source("medium", None, None, 3) == medium_network(3)
    path = tmp_path / "n.json"
    path.write_text(dumps(dwn3_network()))
    assert load_network_source("barcelona", path) == dwn3_network()  # the file wins
    net, _ = import_inp(shipped_inp("Net1"))
    assert load_network_source(None, shipped_inp("Net1")) == net
    for args, message in [
        (("nope", None), "unknown network 'nope'"),
        ((None, tmp_path / "missing.json"), "no such file"),
        ((None, tmp_path), "is a directory, not a file"),
        ((None, path, 2), "--scale applies to generated networks"),
        ((None, None), "give a network name"),
    ]:
        with pytest.raises(NetworkError, match=message):
            load_network_source(*args)


# ------------------------------------------------------------------ supply check


def _random_network(seed):
    from plants.water.network import Actuator, ComplexNode, Demand, Network, Source, Tank

    rng = np.random.default_rng(seed)
    nodes = ["S", "T", "A", "B", "C", "D"]
    acts, pairs = [], set()
    while len(acts) < 8:
        u, v = rng.choice(len(nodes), 2, replace=False)
        if nodes[v] == "S" or (u, v) in pairs:
            continue
        pairs.add((u, v))
        cap = float(rng.integers(5, 60))
        two_way = nodes[u] != "S" and rng.random() < 0.5
        acts.append(Actuator(f"a{len(acts)}", nodes[u], nodes[v], -cap if two_way else 0.0,
                             cap, "pipe"))
    demands = [Demand(f"d{c}", c, float(rng.integers(0, 40)), "flat") for c in "ABCD"]
    return Network(
        name=f"random-{seed}",
        tanks=(Tank("T", 0.0, 100.0, 20.0, 50.0),),
        actuators=tuple(acts),
        sources=(Source("S", float(rng.integers(20, 120)), 0.1),),
        complex_nodes=tuple(ComplexNode(c, (f"d{c}",)) for c in "ABCD"),
        demands=tuple(demands),
        patterns={"flat": (1.0,)},
    )


def _lp_feasible(net):
    from scipy.optimize import linprog

    inc = net.incidence()
    q_min, q_max = net.flow_limits()
    d = nominal_demand(net, 0, 1)[0]
    res = linprog(
        np.zeros(net.n_actuators), A_ub=inc.S, b_ub=[s.capacity for s in net.sources],
        A_eq=inc.E, b_eq=-(inc.Ed @ d), bounds=list(zip(q_min, q_max, strict=True)),
        method="highs",
    )
    return res.status == 0


def _lp_max_delivery(net):
    """Largest total demand an LP can serve (0 <= served <= demand at every node)."""
    from scipy.optimize import linprog

    inc = net.incidence()
    q_min, q_max = net.flow_limits()
    d = -(inc.Ed @ nominal_demand(net, 0, 1)[0])  # demand per complex node
    n_a, n_c = net.n_actuators, net.n_complex
    res = linprog(
        np.concatenate([np.zeros(n_a), -np.ones(n_c)]),
        A_ub=np.hstack([inc.S, np.zeros((net.n_sources, n_c))]),
        b_ub=[s.capacity for s in net.sources],
        A_eq=np.hstack([inc.E, -np.eye(n_c)]), b_eq=np.zeros(n_c),
        bounds=[*zip(q_min, q_max, strict=True), *((0.0, x) for x in d)], method="highs",
    )
    assert res.status == 0
    return -res.fun


def test_supply_check_agrees_with_an_lp_on_random_networks():
    from plants.water.supply import supply_shortfalls

    verdicts = []
    for seed in range(40):
        net = _random_network(seed)
        short = supply_shortfalls(net)
        assert (not short) == _lp_feasible(net), seed
        verdicts.append(bool(short))
        for s in short:  # the max flow is the LP's largest delivery; it names who is short
            assert s.deliverable == pytest.approx(_lp_max_delivery(net), abs=1e-6)
            assert s.deliverable < s.demand and s.nodes
    assert 0 < sum(verdicts) < len(verdicts)  # both outcomes were exercised


def test_import_names_the_bottleneck_that_local_checks_miss():
    # at 1.5 m/s every Anytown junction balances locally, but the mains out of the pump
    # station cannot carry the demand of hour 12
    opts = ImportOptions(min_diameter=8 * 0.0254, max_velocity=1.5)
    net, _ = import_inp(shipped_inp("Anytown"), opts, validate=False)
    validate_network(net)
    with pytest.raises(EpanetImportError, match=r"hour 12: .*'pipe:1'.*--max-velocity"):
        import_inp(shipped_inp("Anytown"), opts)


TINY_INP = """[TITLE]
tiny
[JUNCTIONS]
 J1  10  36  ;
 J2  10  0   ;
[RESERVOIRS]
 R1  50  ;
 R2  50  ;
[TANKS]
 T1  20  2  1  5  4  0  ;
[PIPES]
 P1  J1  R1  100  200  100  0  Open  ;
 P2  J1  T1  100  200  100  0  Open  ;
 P3  J2  R2  100  100  100  0  CV    ;
 P4  R1  R2  100  100  100  0  Open  ;
 P5  J1  J2  100  100  100  0  Closed  ;
[PATTERNS]
[OPTIONS]
 Units  CMH
[END]
"""


def test_links_at_reservoirs_leave_them(tmp_path):
    path = tmp_path / "tiny.inp"
    path.write_text(TINY_INP)
    net, report = import_inp(path)
    acts = {a.id: a for a in net.actuators}
    p1 = acts["pipe:P1"]  # drawn J1 -> R1: turned to leave the reservoir, one-way
    limit = 2.0 * math.pi / 4 * 0.2**2 * 3600
    assert (p1.from_node, p1.to_node, p1.q_min) == ("R1", "J1", 0.0)
    assert p1.q_max == pytest.approx(limit)
    assert acts["pipe:P2"].q_min == -acts["pipe:P2"].q_max  # two-way to the tank
    # P3 is a check valve into R2, P4 joins two reservoirs, P5 is closed: all dropped
    assert set(acts) == {"pipe:P1", "pipe:P2"}
    items = {i.topic: i for i in report.items}
    assert items["links into reservoirs"].examples == ["pipe:P3", "pipe:P4"]
    assert items["closed links"].examples == ["P5"]
    # R2 lost its links and J2 its only open link: an idle reservoir and an idle part
    assert [s.id for s in net.sources] == ["R1"]
    assert items["idle reservoirs"].examples == ["R2"]
    assert net.sources[0].capacity == pytest.approx(limit)
    assert "J2" not in net.node_ids()
    tank = net.tanks[0]
    area = math.pi / 4 * 4.0**2
    assert (tank.v_min, tank.v_max, tank.v0) == pytest.approx((area, 5 * area, 2 * area))


VALVES_INP = """[JUNCTIONS]
 J1  10  0  ;
 J3  10  5  ;
 J4  10  5  ;
 J5  10  5  ;
 J6  10  5  ;
[RESERVOIRS]
 R1  50  ;
[PIPES]
 P1  R1  J1  100  300  100  0  Open  ;
[VALVES]
 V1  J1  J3  100  FCV  10  0  ;
 V2  J1  J4  100  FCV  0   0  ;
 V3  J1  J5  100  PRV  30  0  ;
 V4  J1  J6  100  TCV  5   0  ;
[CONTROLS]
 LINK V2 20 AT TIME 2
[OPTIONS]
 Units  CMH
[END]
"""


def test_valves_map_to_one_or_two_way_limits(tmp_path):
    path = tmp_path / "valves.inp"
    path.write_text(VALVES_INP)
    net, report = import_inp(path, ImportOptions(max_velocity=1.0))
    acts = {a.id: a for a in net.actuators}
    limit = 1.0 * math.pi / 4 * 0.1**2 * 3600  # 100 mm at 1 m/s, m3/h
    assert (acts["valve:V1"].q_min, acts["valve:V1"].q_max) == (0.0, pytest.approx(10.0))
    # a flow setting that a control changes is no limit: the velocity limit applies
    assert acts["valve:V2"].q_max == pytest.approx(limit)
    assert (acts["valve:V3"].q_min, acts["valve:V3"].q_max) == (0.0, pytest.approx(limit))
    assert acts["valve:V4"].q_min == pytest.approx(-limit)
    assert all(a.kind == "valve" for k, a in acts.items() if k.startswith("valve:"))
    items = {i.topic: i for i in report.items}
    assert items["valve settings"].examples == ["V3", "V4"]
    assert items["controls and rules"].count == 1
