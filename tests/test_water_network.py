"""Water networks: generators, validation, file format, partitions, demand series."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest

from plants.water import (
    NetworkError,
    NetworkFormatError,
    PartitionError,
    auto_partition,
    barcelona_network,
    dumps,
    dwn3_network,
    interaction_actuators,
    load_network,
    loads,
    manual_partition,
    medium_network,
    save_network,
    scaled_network,
    single_group,
    validate_network,
)
from plants.water.data import dwn3_weekly_pattern, load_barcelona_partial, load_dwn3_demand
from plants.water.fileformat import network_to_dict
from plants.water.forecast import forecast_demand, synthetic_demand
from plants.water.profiles import actuator_prices, nominal_demand

pytestmark = pytest.mark.timeout(120)

MEDIUM = {"tanks": 12, "actuators": 16, "sources": 3, "complex_nodes": 3, "demands": 15}
BARCELONA = {"tanks": 67, "actuators": 111, "sources": 10, "complex_nodes": 15, "demands": 88}


@pytest.fixture(scope="module")
def dwn3():
    return dwn3_network()


@pytest.fixture(scope="module")
def medium():
    return medium_network(0)


@pytest.fixture(scope="module")
def barcelona():
    return barcelona_network(0)


# ------------------------------------------------------------------ counts


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_medium_counts_match_report(seed):
    net = medium_network(seed)
    assert net.counts() == MEDIUM
    validate_network(net)


@pytest.mark.parametrize("seed", [0, 3])
def test_barcelona_counts_match_report(seed):
    net = barcelona_network(seed)
    assert net.counts() == BARCELONA
    validate_network(net)


@pytest.mark.parametrize("k", [1, 3, 10])
def test_scaled_counts(k):
    net = scaled_network(k, seed=2)
    expected = {key: k * value for key, value in BARCELONA.items()}
    expected["actuators"] += 2 * (k - 1)
    assert net.counts() == expected
    validate_network(net)


def test_dwn3_matches_source_model(dwn3):
    assert dwn3.counts() == {
        "tanks": 3,
        "actuators": 6,
        "sources": 2,
        "complex_nodes": 2,
        "demands": 4,
    }
    # volumes as stored, flows converted from m3/s to m3/h
    assert [t.v_max for t in dwn3.tanks] == [470.0, 960.0, 3100.0]
    assert [t.v_safe for t in dwn3.tanks] == [42.0, 18.0, 270.0]
    assert dwn3.actuators[0].q_max == pytest.approx(12.97 * 3600)
    inc = dwn3.incidence()
    # the balance matrices of the source model (B / 3600, Gd / 3600, E, Ed)
    np.testing.assert_array_equal(
        inc.B, [[0, 0, 0, 1, 1, 0], [0, 0, 0, 0, 0, 1], [0, 0, 1, 0, 0, 0]]
    )
    np.testing.assert_array_equal(inc.Bd, [[-1, 0, 0, 0], [0, 0, -1, 0], [0, 0, 0, -1]])
    np.testing.assert_array_equal(inc.E, [[1, -1, -1, 0, 0, -1], [0, 1, 0, 0, -1, 0]])
    np.testing.assert_array_equal(inc.Ed, [[0, 0, 0, 0], [0, -1, 0, 0]])
    assert {s.price for s in dwn3.sources} == {0.1237, 0.0541}
    means = load_dwn3_demand().mean(axis=0)
    np.testing.assert_allclose([d.mean for d in dwn3.demands], means)
    assert sorted(a.id for a in dwn3.actuators if a.kind == "pump") == ["u3", "u4", "u5"]


def test_generators_are_deterministic():
    assert dumps(medium_network(5)) == dumps(medium_network(5))
    assert dumps(barcelona_network(5)) == dumps(barcelona_network(5))
    assert dumps(medium_network(5)) != dumps(medium_network(6))


# ----------------------------------------------------------------- realism


@pytest.mark.parametrize("make", [lambda: medium_network(0), lambda: barcelona_network(0)])
def test_generated_magnitudes_are_realistic(make):
    net = make()
    v_min, v_max, v_safe = net.volume_limits()
    assert v_max.min() >= 300.0 and v_max.max() <= 1e5
    assert np.all(v_min <= v_safe) and np.all(v_safe < v_max)
    q_min, q_max = net.flow_limits()
    assert np.all(q_min == 0.0)
    assert q_max.min() >= 36.0  # 0.01 m3/s
    assert q_max.max() <= 20 * 3600.0  # a few m3/s at most
    prices = actuator_prices(net, 0, 24)
    assert prices.min() >= 0.0 and prices.max() < 1.0
    assert any(len(set(net.tariffs[a.tariff])) > 1 for a in net.actuators if a.kind == "pump")
    for s in net.sources:
        assert 0.0 < s.price < 0.5
    demand = nominal_demand(net, 0, 168)
    pattern = dwn3_weekly_pattern()
    np.testing.assert_allclose(demand.mean(axis=0), [d.mean for d in net.demands])
    np.testing.assert_allclose(demand[:, 0] / net.demands[0].mean, pattern)


def test_barcelona_calibrated_on_partial_figures(barcelona):
    bcn = load_barcelona_partial()
    means = np.round([d.mean for d in barcelona.demands], 4)
    snapshot = np.round(bcn["demands"], 4)
    # the 88 demand means are the snapshot values, zeros replaced by 0.5-2 m3/h
    nonzero = snapshot[snapshot > 0]
    assert np.all(np.isin(nonzero, means))
    replaced = means[~np.isin(means, nonzero)]
    assert replaced.size == np.sum(snapshot == 0)
    assert np.all((replaced >= 0.5) & (replaced <= 2.0))
    total = sum(d.mean for d in barcelona.demands)
    assert 14000 < total < 14500  # about 4 m3/s
    tariffs = {tuple(v) for v in barcelona.tariffs.values()}
    hourly = {tuple(bcn["alpha2"][:, j]) for j in range(bcn["alpha2"].shape[1])}
    assert tariffs <= hourly


def test_each_tank_reachable_and_complex_nodes_have_in_and_out(barcelona):
    for c in barcelona.complex_nodes:
        assert any(a.to_node == c.id for a in barcelona.actuators)
        assert any(a.from_node == c.id for a in barcelona.actuators)
    # a tank without its feeding actuators is reported
    tank = barcelona.tanks[0].id
    cut = tuple(a for a in barcelona.actuators if a.to_node != tank)
    with pytest.raises(NetworkError, match="not reachable"):
        validate_network(replace(barcelona, actuators=cut))


# -------------------------------------------------------------- bad networks


def _replace_item(items, index, **changes):
    items = list(items)
    items[index] = replace(items[index], **changes)
    return tuple(items)


def test_unknown_node(dwn3):
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 1, to_node="NOPE"))
    with pytest.raises(NetworkError, match=r"actuator 'u2': unknown node 'NOPE' in to_node"):
        validate_network(bad)
    bad = replace(dwn3, demands=_replace_item(dwn3.demands, 0, node="X9"))
    with pytest.raises(NetworkError, match=r"demand 'd1': unknown node 'X9'"):
        validate_network(bad)


def test_disconnected_demand(dwn3):
    # T1 is fed by u4 (from S2) and u5 (from N2): drop u5 and send u4 to T2
    acts = _replace_item(dwn3.actuators, 3, to_node="T2")
    bad = replace(dwn3, actuators=tuple(a for a in acts if a.id != "u5"))
    with pytest.raises(NetworkError, match=r"disconnected demand 'd1': node 'T1' is not reachable"):
        validate_network(bad)


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("v_min", 500.0, r"tank 'T1': v_min = 500 > v_max = 470"),
        ("v_safe", 480.0, r"tank 'T1': safety volume 480 outside \[v_min, v_max\]"),
        ("v0", -1.0, r"tank 'T1': initial volume -1 outside \[v_min, v_max\]"),
        ("v_max", float("nan"), r"tank 'T1': volumes must be finite"),
    ],
)
def test_infeasible_tank_limits(dwn3, field, value, message):
    bad = replace(dwn3, tanks=_replace_item(dwn3.tanks, 0, **{field: value}))
    with pytest.raises(NetworkError, match=message):
        validate_network(bad)


def test_infeasible_flow_limits(dwn3):
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 2, q_min=10.0, q_max=5.0))
    with pytest.raises(NetworkError, match=r"actuator 'u3': q_min = 10 > q_max = 5"):
        validate_network(bad)


def test_infeasible_complex_node_balance(dwn3):
    # N2 must deliver demand d2 (~32 m3/h on average) but its inflow u2 is capped at 1 m3/h
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 1, q_max=1.0))
    with pytest.raises(NetworkError, match=r"complex node 'N2': mass balance infeasible"):
        validate_network(bad)
    # or its outflow u5 must carry so much that the demand cannot be met (u2 <= 1800)
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 4, q_min=1790.0, q_max=1800.0))
    with pytest.raises(NetworkError, match=r"complex node 'N2': mass balance infeasible"):
        validate_network(bad)


def test_source_limits(dwn3):
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 3, q_min=600.0, q_max=700.0))
    with pytest.raises(NetworkError, match=r"source 'S2': minimum outflow 600"):
        validate_network(bad)


def test_duplicate_ids(dwn3):
    bad = replace(dwn3, tanks=_replace_item(dwn3.tanks, 1, id="T1"))
    with pytest.raises(NetworkError, match=r"duplicate id 'T1'"):
        validate_network(bad)
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 0, id="N1"))
    with pytest.raises(NetworkError, match=r"duplicate id 'N1' \(used by a complex node and a"):
        validate_network(bad)


def test_other_reference_errors(dwn3):
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 2, tariff=None))
    with pytest.raises(NetworkError, match=r"actuator 'u3': a pump needs an electricity tariff"):
        validate_network(bad)
    bad = replace(dwn3, actuators=_replace_item(dwn3.actuators, 2, to_node="S1"))
    with pytest.raises(NetworkError, match=r"actuator 'u3': to_node 'S1' is a source"):
        validate_network(bad)
    bad = replace(dwn3, tanks=_replace_item(dwn3.tanks, 0, demands=()))
    with pytest.raises(NetworkError, match=r"demand 'd1' is at node 'T1' but no node lists it"):
        validate_network(bad)
    bad = replace(dwn3, demands=_replace_item(dwn3.demands, 0, pattern="summer"))
    with pytest.raises(NetworkError, match=r"demand 'd1': unknown demand pattern 'summer'"):
        validate_network(bad)


# ------------------------------------------------------------- file format


@pytest.mark.parametrize("make", [dwn3_network, lambda: medium_network(1), barcelona_network])
def test_file_round_trip(make, tmp_path):
    net = make()
    text = dumps(net)
    again = loads(text)
    assert again == net
    assert dumps(again) == text
    path = tmp_path / "net.json"
    save_network(net, path)
    assert load_network(path) == net
    assert json.loads(path.read_text())["format"] == "paracoord-water/1"


def _doc(net):
    return network_to_dict(net)


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(format="paracoord-water/9"), r"field 'format': expected"),
        (lambda d: d["tanks"][1].pop("v_max"), r"field 'tanks\[1\].v_max': missing required"),
        (lambda d: d["tanks"][0].update(vmax=3), r"field 'tanks\[0\].vmax': unknown field"),
        (
            lambda d: d["actuators"][2].update(q_max="big"),
            r"field 'actuators\[2\].q_max': expected a number",
        ),
        (
            lambda d: d["actuators"][0].update(kind="turbine"),
            r"field 'actuators\[0\].kind': expected 'pump' or 'valve'",
        ),
        (lambda d: d["sources"][0].update(price=True), r"field 'sources\[0\].price': expected"),
        (lambda d: d.update(tanks={}), r"field 'tanks': expected a list"),
        (lambda d: d["patterns"].update(empty=[]), r"field 'patterns.empty': must not be empty"),
        (lambda d: d.update(units={"flow": "m3/s"}), r"field 'units': units are fixed"),
        (lambda d: d.pop("demands"), r"field 'demands': missing required field"),
    ],
)
def test_file_errors_name_the_field(dwn3, mutate, message):
    doc = _doc(dwn3)
    mutate(doc)
    with pytest.raises(NetworkFormatError, match=message):
        loads(json.dumps(doc))


def test_file_semantic_errors_and_optional_fields(dwn3):
    doc = _doc(dwn3)
    doc["actuators"][0]["to"] = "T9"
    with pytest.raises(NetworkError, match=r"unknown node 'T9'"):
        loads(json.dumps(doc))
    assert loads(json.dumps(doc), validate=False).actuators[0].to_node == "T9"
    with pytest.raises(NetworkFormatError, match=r"field '<json>': not valid JSON"):
        loads("{")
    # node demand lists, tariff, energy and description are optional
    doc = _doc(dwn3)
    for item in doc["tanks"] + doc["complex_nodes"]:
        del item["demands"]
    for item in doc["actuators"]:
        item.pop("energy")
        if item["tariff"] is None:
            item.pop("tariff")
    doc.pop("description")
    doc.pop("units")
    net = loads(json.dumps(doc))
    assert net.tanks == dwn3.tanks and net.actuators == dwn3.actuators


# --------------------------------------------------------------- partitions


def _tank_counts(net, part):
    tanks = {t.id for t in net.tanks}
    return [sum(n in tanks for n in group) for group in part.groups]


@pytest.mark.parametrize("k", [1, 2, 3, 5, 8])
def test_auto_partition_is_balanced_complete_and_deterministic(barcelona, k):
    part = auto_partition(barcelona, k)
    assert part.n_groups == k
    nodes = [n for group in part.groups for n in group]
    assert sorted(nodes) == sorted(barcelona.node_ids())
    counts = _tank_counts(barcelona, part)
    assert min(counts) >= 1 and max(counts) - min(counts) <= 2
    assert auto_partition(barcelona, k) == part
    if k == 1:
        assert interaction_actuators(barcelona, part) == []


def test_auto_partition_sources_and_junctions_sit_next_to_a_tank(medium):
    part = auto_partition(medium, 3)
    where = part.group_of()
    tanks = {t.id for t in medium.tanks}
    for node in [c.id for c in medium.complex_nodes] + [s.id for s in medium.sources]:
        neighbours = {a.to_node for a in medium.actuators if a.from_node == node}
        neighbours |= {a.from_node for a in medium.actuators if a.to_node == node}
        tank_groups = {where[n] for n in neighbours if n in tanks}
        if tank_groups:
            assert where[node] in tank_groups


def test_manual_partition(dwn3):
    part = manual_partition(dwn3, [["T1"], ["T2", "T3"]], names=["east", "west"])
    where = part.group_of()
    assert part.names == ("east", "west")
    assert where["S2"] == 0  # feeds T1 only
    assert where["N2"] == 0  # feeds T1
    assert where["N1"] == 1 and where["S1"] == 1  # N1 feeds T2 and T3
    assert [dwn3.actuators[j].id for j in interaction_actuators(dwn3, part)] == ["u2"]
    assert single_group(dwn3).n_groups == 1
    with pytest.raises(PartitionError, match=r"tank 'T3' is in no group"):
        manual_partition(dwn3, [["T1"], ["T2"]])
    with pytest.raises(PartitionError, match=r"unknown node 'T7'"):
        manual_partition(dwn3, [["T1", "T7"], ["T2", "T3"]])
    with pytest.raises(PartitionError, match=r"node 'T1' is in groups 0 and 1"):
        manual_partition(dwn3, [["T1"], ["T1", "T2", "T3"]])
    with pytest.raises(PartitionError, match=r"n_groups must be in"):
        auto_partition(dwn3, 4)


# ------------------------------------------------------------ demand series


def test_forecast_of_a_periodic_history_is_the_pattern(medium):
    history = nominal_demand(medium, 0, 4 * 168)
    fc = forecast_demand(history, 3 * 168 + 5, 24)
    np.testing.assert_allclose(fc, nominal_demand(medium, 3 * 168 + 5, 24), rtol=0.15)
    weekly = forecast_demand(history, 3 * 168 + 5, 24, weekly_weight=1.0)
    np.testing.assert_allclose(weekly, nominal_demand(medium, 3 * 168 + 5, 24))
    with pytest.raises(ValueError, match="no history"):
        forecast_demand(history, 10, 5)


def test_synthetic_demand_is_seeded_noise_around_the_pattern(medium):
    a = synthetic_demand(medium, 24 * 7 * 8, seed=3, noise=0.1)
    b = synthetic_demand(medium, 24 * 7 * 8, seed=3, noise=0.1)
    np.testing.assert_array_equal(a, b)
    nominal = nominal_demand(medium, 0, a.shape[0])
    ratio = a / nominal
    assert abs(ratio.mean() - 1.0) < 0.02
    assert 0.07 < ratio.std() < 0.13
    assert np.all(a >= 0)


def test_synthetic_demand_of_an_hour_does_not_depend_on_the_length(medium):
    short = synthetic_demand(medium, 24 * 22, seed=5)
    long = synthetic_demand(medium, 24 * 30, seed=5)
    np.testing.assert_array_equal(long[: short.shape[0]], short)


def test_a_network_without_nodes_is_refused(dwn3):
    # It passed, and its MPC's partition failed with "n_groups must be an integer in [1, 0]".
    empty = replace(dwn3, tanks=(), actuators=(), sources=(), complex_nodes=(), demands=())
    with pytest.raises(NetworkError, match="no tanks, sources or complex nodes"):
        validate_network(empty)


def test_a_tank_that_cannot_change_its_volume_is_refused(dwn3):
    # Its storage cost divided by 1e-9: the MPC QP's parametric solve ran out of rounds.
    pinned = replace(dwn3, tanks=_replace_item(dwn3.tanks, 0, v_min=0.0, v_max=0.0, v_safe=0.0,
                                               v0=0.0))
    with pytest.raises(NetworkError, match=r"v_min = v_max = 0: a tank that cannot change"):
        validate_network(pinned)
