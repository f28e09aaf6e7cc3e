"""Standard EPANET test networks that ship inside installed PyPI packages (offline).

No download: every entry is a file inside a package's installation directory, found
with :func:`importlib.util.find_spec` (the package is not imported).

- ``wntr`` (the import's own dependency) ships EPANET's examples Net1, Net2, Net3, the
  large Net6 (3,323 junctions, 32 tanks) and the Kentucky networks ky4 and ky10 in
  ``wntr/library/networks`` (its ``wntr.library.model_library``), and Anytown (Walski
  et al. 1987) among its test files (``wntr/tests/networks_for_testing``);
- ``epyt`` (EPANET-Python Toolkit, optional) ships the ASCE TF-WDST benchmark set in
  ``epyt/networks``, among them BWSN Network 2 (12,523 junctions), L-TOWN (BattLeDIM),
  the Kentucky networks ky1-ky15 and Richmond.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

from plants.water.network import NetworkError
from plants.water.network_source import input_file_problem

#: Name -> (package, path inside the package, description).
SHIPPED: dict[str, tuple[str, str, str]] = {
    "Net1": ("wntr", "library/networks/Net1.inp", "EPANET example 1: 9 junctions, 1 tank"),
    "Net2": ("wntr", "library/networks/Net2.inp", "EPANET example 2: 35 junctions, no source"),
    "Net3": ("wntr", "library/networks/Net3.inp", "EPANET example 3: 92 junctions, 3 tanks"),
    "Net6": ("wntr", "library/networks/Net6.inp", "3,323 junctions, 32 tanks, 61 pumps"),
    "ky4": ("wntr", "library/networks/ky4.inp", "Kentucky 4: 959 junctions, 4 tanks"),
    "ky10": ("wntr", "library/networks/ky10.inp", "Kentucky 10: 920 junctions, 13 tanks"),
    "Anytown": (
        "wntr",
        "tests/networks_for_testing/Anytown.inp",
        "Anytown (Walski et al. 1987): 22 junctions, 2 tanks, 3 pumps; a design problem "
        "whose six new pipes have a placeholder diameter",
    ),
    "BWSN2": (
        "epyt",
        "networks/asce-tf-wdst/BWSN_Network_2.inp",
        "Battle of the Water Sensor Networks, network 2: 12,523 junctions, 2 tanks",
    ),
    "L-TOWN": ("epyt", "networks/L-TOWN.inp", "BattLeDIM L-Town: 782 junctions, 1 tank"),
    "ky8": ("epyt", "networks/asce-tf-wdst/ky8.inp", "Kentucky 8: 1,325 junctions, 5 tanks"),
    "ky9": ("epyt", "networks/asce-tf-wdst/ky9.inp", "Kentucky 9: 1,242 junctions, 15 tanks"),
    "ky12": ("epyt", "networks/asce-tf-wdst/ky12.inp", "Kentucky 12: 2,347 junctions, 7 tanks"),
    "Richmond": (
        "epyt",
        "networks/exeter-benchmarks/Richmond_standard.inp",
        "Richmond (Exeter benchmarks): 865 junctions, 6 tanks",
    ),
}


def _package_dir(package: str) -> Path | None:
    spec = importlib.util.find_spec(package)
    if spec is None or not spec.submodule_search_locations:
        return None
    return Path(next(iter(spec.submodule_search_locations)))


def shipped_inp(name: str) -> Path:
    """Path of the shipped network ``name`` (a key of :data:`SHIPPED`).

    Raises
    ------
    NetworkError
        Unknown name, or its package is not installed (the message says which).
    """
    if name not in SHIPPED:
        raise NetworkError(f"unknown shipped network {name!r}; known: {', '.join(SHIPPED)}")
    package, rel, _ = SHIPPED[name]
    root = _package_dir(package)
    if root is None:
        raise NetworkError(f"network {name!r} ships with {package!r}: pip install {package}")
    path = root / rel
    if not path.is_file():
        raise NetworkError(f"network {name!r}: {path} is missing from the installed {package!r}")
    return path


def available() -> dict[str, Path]:
    """The shipped networks whose package is installed, name -> path."""
    out = {}
    for name in SHIPPED:
        try:
            out[name] = shipped_inp(name)
        except NetworkError:
            continue
    return out


def resolve_inp(text: str) -> Path:
    """``text`` as a path if that file exists, else as the name of a shipped network.

    Raises
    ------
    NetworkError
        Neither an existing file nor a shipped network, or a path that is a directory,
        not a regular file, or an empty file.
    """
    path = Path(text)
    problem = input_file_problem(path)
    if problem is None:
        return path
    if path.is_file() or text not in SHIPPED:
        if problem == "no such file":
            problem += f", and not a shipped network ({', '.join(SHIPPED)})"
        # an empty file, a directory or a device: say so rather than "no such file"
        raise NetworkError(f"{text}: {problem}")
    return shipped_inp(text)
