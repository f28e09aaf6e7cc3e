"""Scenario files: every shipped one loads, and a bad field is one line that names it."""

from __future__ import annotations

import copy
import json
import subprocess
import sys
from pathlib import Path

import pytest

from agents.uav.scenario import SCENARIOS, load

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


@pytest.mark.parametrize(("name", "mutate", "words"), BAD,
                         ids=[f"{n}-{'-'.join(w)[:40]}" for n, _m, w in BAD])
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
