"""Scenario files: every shipped one loads, and a bad field is one line that names it."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from agents.uav.scenario import SCENARIOS, load
from agents.uav.scenario_file import MAX_HORIZON, MAX_VEHICLES

pytestmark = pytest.mark.timeout(120)

SCENARIO_DIR = Path(__file__).parents[1] / "agents" / "uav" / "scenarios"


def _doc(name: str) -> dict:
    return json.loads((SCENARIO_DIR / f"{name}.json").read_text())


def _set(path: str, value: object):
    """A mutation of a scenario document: ``path`` (dots, list indices) set to ``value``."""

    def apply(doc: dict) -> None:
        *parents, last = path.split(".")
        node = doc
        for key in parents:
            node = node[int(key)] if isinstance(node, list) else node[key]
        if isinstance(node, list):
            node[int(last)] = value
        else:
            node[last] = value

    return apply


# (scenario, mutation, words the one-line message must hold)
BAD = [
    ("single", _set("duration", -5.0), ["'duration'", "greater than 0"]),
    ("single", _set("T_hyb", 0.0), ["'T_hyb'"]),
    ("single", _set("vehicle_radius", float("nan")), ["'vehicle_radius'", "finite"]),
    ("single", _set("vehicles", []), ["'vehicles'"]),
    ("single", _set("vehicles.0.start", [0.0, 0.0]), ["'vehicles.0.start'"]),
    ("single", _set("vehicles.0.takeoff", -1.0), ["'vehicles.0.takeoff'"]),
    ("single", _set("hybrid.N", 0), ["'hybrid.N'"]),
    ("single", _set("hybrid.N", True), ["'hybrid.N'"]),
    ("single", _set("hybrid.alpha", "0.6"), ["'hybrid.alpha'"]),
    ("single", _set("hybrid.N_bin", 11), ["hybrid.N_bin (11) exceeds the horizon hybrid.N (10)"]),
    ("single", _set("central", {"rel_subopt": -1.0}), ["central.rel_subopt"]),
    ("single", _set("central", {"horizon": 3}), ["central.horizon"]),
    ("single", _set("obstacles.0.corner", [1.0, 1.0]), ["'obstacles.0.corner'"]),
    ("single", _set("obstacles.0.k", -1.0), ["'obstacles.0.k'"]),
    ("single", _set("obstacles.1.sphere_radius", 0.0), ["'obstacles.1.sphere_radius'"]),
    ("single", _set("bogus", 1), ["'bogus'", "not permitted"]),
    ("single", _set("vehicles.0.start", [2.5, 2.5, 2.7]), ["'leader' starts inside obstacle #0"]),
    ("single", _set("vehicles.0.target", [2.5, 2.5, 2.7]), ["target of 'leader'", "obstacle #0"]),
    ("formation", _set("vehicles.1.leader", "nobody"), ["'nobody' is not another vehicle"]),
    ("formation", _set("vehicles.1.leader", "f1"), ["'f1' is not another vehicle"]),
    ("formation", _set("vehicles.2.name", "f1"), ["vehicle names must differ"]),
    ("formation", _set("vehicles.1.offset", None), ["'f1' needs a leader and an offset"]),
    ("formation", _set("potential.r_q", 0.0), ["'potential.r_q'"]),
    ("formation", _set("central_formation", "psychic"), ["'central_formation'"]),
]


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_shipped_scenario_loads(name):
    sc = load(name)
    assert sc.vehicles and sc.duration > 0


def _cycle(doc: dict) -> None:
    doc["vehicles"][1]["leader"] = "f2"
    doc["vehicles"][2]["leader"] = "f1"


def _many(doc: dict) -> None:
    lead = doc["vehicles"][0]
    doc["vehicles"] = [lead] + [
        {"name": f"f{i}", "start": [-2.0 * i, -3.0 * i, 0.0], "leader": "leader",
         "offset": [1.0, 1.0, 0.0]} for i in range(1, MAX_VEHICLES + 1)]


# Scenarios that parse but make no sense (each was accepted and ran).
SENSELESS = [
    ("formation", _cycle, "cycle ('f1' -> 'f2' -> 'f1') and never reach 'leader'"),
    ("formation", _set("vehicles.1.target", [1.0, 1.0, 1.0]), "only the first vehicle has a"),
    ("single", _set("T_hyb", 84.0), "T_hyb (84 s) exceeds the duration (80 s)"),
    ("single", _set("duration", 1e300), "duration (1e+300 s) exceeds 3600 s"),
    ("single", _set("indices_from", 80.0), "indices_from (80 s) is not before the end"),
    ("single", _set("hybrid.alpha", -0.5), "'hybrid.alpha'"),
    ("single", _set("hybrid.alpha", 1e308), "'hybrid.alpha'"),
    ("single", _set("hybrid.beta", 0.0), "'hybrid.beta'"),
    ("formation", _set("potential.z_max", -100.0), "potential.z_max (-100) must lie above"),
    ("single", _set("central", {"N_bin": 50}), "central.N_bin (50) exceeds the horizon"),
    ("single", _set("hybrid.N", 10 ** 9), f"hybrid.N (1000000000) exceeds {MAX_HORIZON}"),
    ("single", _set("hybrid.N", 10 ** 30), "hybrid.N (1" + "0" * 30 + ")"),
    ("single", _set("central", {"N": 10 ** 9}), "central.N (1000000000) exceeds"),
    ("single", _set("vehicles.0.name", "a/b*#"), "'vehicles.0.name': use letters, digits"),
    ("formation", _many, f"'vehicles': List should have at most {MAX_VEHICLES} items"),
]


@pytest.mark.parametrize(("data", "needle"), [
    (b"[" * 100000, "nests arrays or objects too deeply"),
    (b"\xff\xfe{}", "not UTF-8 text (byte 0xff at offset 0)"),
    (b'{"duration": ' + b"9" * 5000 + b"}", "an integer of more than 4300 digits"),
    (b" " * (2 << 20), "is larger than 1048576 bytes"),
])
def test_an_unreadable_scenario_file_is_one_line(tmp_path, data, needle):
    path = tmp_path / "bad.json"
    path.write_bytes(data)
    with pytest.raises(ValueError) as info:
        load(str(path))
    message = str(info.value)
    assert message.startswith(f"scenario {str(path)!r} ") and needle in message, message
    assert "\n" not in message


@pytest.mark.skipif(not Path("/proc/self/mem").exists(), reason="needs Linux /proc")
def test_a_scenario_file_that_cannot_be_read_is_one_line():
    with pytest.raises(ValueError, match=r"cannot read scenario '/proc/self/mem'"):
        load("/proc/self/mem")


_ALL_BAD = BAD + [(name, mutate, (needle,)) for name, mutate, needle in SENSELESS]


@pytest.mark.parametrize(("name", "mutate", "words"), _ALL_BAD,
                         ids=[f"{n}-{'-'.join(w)[:40]}" for n, _m, w in _ALL_BAD])
def test_a_bad_field_is_one_line_naming_it(tmp_path, name, mutate, words):
    doc = copy.deepcopy(_doc(name))
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(ValueError) as info:
        load(str(path))
    message = str(info.value)
    assert message.startswith(f"scenario {str(path)!r}: ") and "\n" not in message
    assert all(w in message for w in words), message


@pytest.mark.parametrize(("text", "words"), [("{", "not JSON"), ("[1]", "one JSON object")])
def test_a_file_that_is_no_scenario_object_is_one_line(tmp_path, text, words):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(ValueError, match=words):
        load(str(path))


def test_the_cli_refuses_a_bad_scenario_before_it_simulates(tmp_path):
    doc = _doc("single")
    doc["hybrid"]["N"] = 0
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    r = subprocess.run([sys.executable, "-m", "paracoord.cli", "uav", "simulate", "--scenario",
                        str(path), "--duration", "3"], capture_output=True, text=True,
                       timeout=100)
    assert r.returncode == 2
    err = r.stderr.strip()
    assert "Traceback" not in err and "\n" not in err and "'hybrid.N'" in err
