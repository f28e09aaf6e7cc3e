"""docker/: what can be checked without a Docker engine.

The compose file parses (with PyYAML when installed, else a small structural
check), every file it and the Dockerfile reference exists, every command in it
is accepted by the real CLI parser, and the Zenoh configurations (also with
their TLS templates switched on) load in zenoh.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import tomllib
from pathlib import Path

import pytest

from tests.bus_helpers import ROOT

pytestmark = pytest.mark.timeout(60)

DOCKER = ROOT / "docker"
_VAR = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)(?::-([^}]*))?\}")


def _interpolate(text: str) -> str:
    """Compose-style ``${VAR:-default}`` with the defaults (no environment)."""
    return _VAR.sub(lambda m: m.group(2) or "", text)


def _load_compose() -> dict:
    text = (DOCKER / "compose.yaml").read_text()
    try:
        import yaml
    except ImportError:
        return _tiny_compose(text)
    doc = yaml.safe_load(text)
    assert isinstance(doc, dict)
    return doc


def _tiny_compose(text: str) -> dict:
    """Structural check without PyYAML: indentation, no tabs, and each service's command."""
    assert "\t" not in text, "tabs are not allowed in YAML"
    services: dict[str, dict] = {}
    current = None
    lines = text.splitlines()
    for i, line in enumerate(lines):
        stripped = line.split("#", 1)[0].rstrip() if not line.lstrip().startswith("#") else ""
        if not stripped:
            continue
        indent = len(line) - len(line.lstrip(" "))
        assert indent % 2 == 0, f"line {i + 1}: odd indentation"
        m = re.match(r"^  ([A-Za-z0-9_-]+):\s*$", stripped)
        if m and stripped.startswith("  ") and not stripped.startswith("   "):
            in_services = any(ln.startswith("services:") for ln in lines[:i])
            if in_services:
                current = m.group(1)
                services[current] = {}
        if current and stripped.strip().startswith("command:"):
            block = stripped.split("command:", 1)[1]
            j = i
            while block.count("[") > block.count("]"):
                j += 1
                block += " " + lines[j].strip()
            services[current]["command"] = json.loads(block)
    return {"name": "paracoord", "services": services}


@pytest.fixture(scope="module")
def compose() -> dict:
    return _load_compose()


def test_compose_has_router_coordinator_and_agents(compose):
    services = compose["services"]
    assert {"router", "coordinator", "agent"} <= set(services)
    for name in ("router", "coordinator", "agent"):
        assert services[name]["command"][0] == name


def _parser():
    from paracoord.cli import build_parser

    return build_parser()


def _mounts(service: dict, security: Path) -> list[tuple[str, Path]]:
    """``(container path, host path)`` of a service's volumes: the repository's files, and
    the security bundle where the compose default (``./security``) would put it."""
    out = []
    for volume in service.get("volumes", []):
        source, target = _interpolate(str(volume)).split(":")[:2]
        if source == "./security" or source.startswith("./security/"):
            host = security / source[len("./security"):].lstrip("/")
        elif source.startswith("./"):
            host = DOCKER / source
        else:
            continue  # a user-provided data directory
        out.append((target, host))
    return out


def _in_host(argv: list[str], mounts: list[tuple[str, Path]]) -> list[str]:
    """``argv`` with container paths under a mount replaced by their host paths."""
    out = []
    for arg in argv:
        for target, host in mounts:
            if arg == target or arg.startswith(target + "/"):
                arg = str(host) + arg[len(target):]
                break
        out.append(arg)
    return out


def test_compose_commands_are_real_cli_commands(compose, tmp_path):
    from paracoord.cli import main

    parser = _parser()
    services = compose["services"]
    # The bundle the tls services mount, written by the compose's own security-init command
    # (the config files a command names are checked by the parser).
    security = tmp_path / "security"
    init = services["security-init"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(_in_host([_interpolate(str(a)) for a in init["command"]],
                             _mounts(init, security))) == 0
    for name, service in services.items():
        argv = _in_host([_interpolate(str(a)) for a in service["command"]],
                        _mounts(service, security))
        args = parser.parse_args(argv)  # exits (fails the test) on any unknown flag
        assert callable(args.func), name
        help_out = io.StringIO()
        with contextlib.redirect_stdout(help_out), pytest.raises(SystemExit) as info:
            parser.parse_args([argv[0], "--help"])
        assert info.value.code == 0 and "usage" in help_out.getvalue()


def test_compose_references_exist():
    """Build context, Dockerfile and every mounted file exist (read from the text itself)."""
    text = (DOCKER / "compose.yaml").read_text()
    live = "\n".join(line.split("#", 1)[0] for line in text.splitlines())
    contexts = re.findall(r"^\s+context:\s*(\S+)", live, re.M)
    dockerfiles = re.findall(r"^\s+dockerfile:\s*(\S+)", live, re.M)
    assert contexts and dockerfiles
    for context, dockerfile in zip(contexts, dockerfiles, strict=True):
        assert (DOCKER / context).is_dir()
        assert (DOCKER / context / dockerfile).is_file()
    mounts = re.findall(r"^\s+-\s+([^\s:]+):(/[^\s:]+)", live, re.M)
    assert mounts
    for source, _target in mounts:
        if "${" in source:
            continue  # a user-provided path
        assert (DOCKER / source).exists(), f"{source} does not exist"
    assert "image: paracoord:latest" in live


def test_dockerfile_installs_the_package_like_the_readme():
    dockerfile = (DOCKER / "Dockerfile").read_text()
    assert re.search(r"^FROM python:3\.\d+-slim", dockerfile, re.M)
    assert re.search(r"^RUN pip install \.", dockerfile, re.M)
    for line in dockerfile.splitlines():
        if line.startswith("COPY "):
            for src in line.split()[1:-1]:
                assert (ROOT / src).exists(), f"COPY source {src} missing"
    assert 'ENTRYPOINT ["paracoord"]' in dockerfile
    scripts = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["scripts"]
    assert "paracoord" in scripts
    readme = ROOT / "README.md"
    if readme.exists():
        assert "pip install ." in readme.read_text(), "README should install with pip install ."
    assert (DOCKER / "tls" / "README.md").is_file()


def _uncomment_tls(text: str) -> str:
    out = []
    for line in text.splitlines():
        s = line.lstrip()
        body = s[3:] if s.startswith("// ") else None
        if body and (body.startswith('"tls/') or re.match(r"[a-z_]+: ", body)):
            line = line[: len(line) - len(s)] + body
        out.append(line)
    return "\n".join(out)


@pytest.mark.parametrize("name", ["zenoh-router.json5", "zenoh-client.json5"])
def test_zenoh_configs_load(name, tmp_path):
    import zenoh

    path = DOCKER / name
    conf = zenoh.Config.from_file(str(path))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    tls = tmp_path / name
    tls.write_text(_uncomment_tls(path.read_text()))
    conf = zenoh.Config.from_file(str(tls))
    endpoints = json.loads(conf.get_json("listen/endpoints" if "router" in name
                                         else "connect/endpoints"))
    assert any(e.startswith("tls/") for e in endpoints)
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")).endswith("ca.pem")
