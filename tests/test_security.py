"""Security of the bus: TLS, mutual TLS, user/password and the router's access control.

Process tests run a real router, coordinator and two agent processes on loopback with the
configs ``paracoord security init`` generates (mutual TLS, user/password, ACL), started
once for the module and always stopped. Attackers and observers are Zenoh sessions of
this process, each with a role's credentials, going through the real router.
"""

from __future__ import annotations

import json
import os
import re
import stat
import subprocess

import pytest

from paracoord import chaos_security as cs
from protocol import keys
from protocol.bus import security as sec
from tests.bus_helpers import ROOT, child_env, cli, wait_gone

pytestmark = pytest.mark.timeout(120)

D = "plant1"


# ----------------------------------------------------------------- generation (no processes)


def test_role_specs_parse_and_bad_ones_are_named():
    roles = sec.parse_roles(["coordinator", "agent:a0+a1", "client:bob@main+c2", "monitor",
                             "node:simulator/plant=plant/state"])
    assert [r.name for r in roles] == ["router", "coordinator-main", "agent-a0+a1",
                                       "client-bob", "monitor", "node-simulator-plant"]
    assert roles[2].agent_ids == ("a0", "a1") and roles[3].coordinators == ("main", "c2")
    assert all(sec.parse_role(r.spec) == r for r in roles)
    for bad, word in [("agent:", "agent id"), ("agent:a*", "'a*'"), ("wizard", "wizard"),
                      ("node:foo/x", "foo"), ("client:a@", "coordinator name")]:
        with pytest.raises(sec.SecurityError, match="role") as info:
            sec.parse_role(bad)
        assert word in str(info.value)
    with pytest.raises(sec.SecurityError, match="exactly one holder"):
        sec.parse_roles(["agent:a0", "agent:a0+a1"])


def _allowed(acl: dict, role: str, message: str, flow: str, key: str) -> bool:
    """Zenoh's decision as documented (DEFAULT_CONFIG.json5, access_control): default deny;
    allowed when a rule of a policy of the subject has the message and flow and one of its
    key expressions includes ``key`` (a concrete key here)."""
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    subjects = {s["id"] for s in acl["subjects"] if role in s.get("usernames", [])}
    rule_ids = {r for p in acl["policies"] if set(p["subjects"]) & subjects for r in p["rules"]}
    return any(r["permission"] == "allow" and message in r["messages"]
               and flow in r.get("flows", ["ingress", "egress"])
               and any(keys.matches(ke, key) for ke in r["key_exprs"])
               for r in acl["rules"] if r["id"] in rule_ids)


# (role, message, flow, key, allowed): the brief's rules written out by hand.
_TABLE = [
    # only the coordinator sends solve/assign/update requests to agents
    ("coordinator-main", "query", "ingress", keys.agent_solve(D, "a0"), True),
    ("coordinator-main", "query", "ingress", keys.agent_assign(D, "a2"), True),
    ("coordinator-main", "query", "ingress", keys.agent_update(D, "a1"), True),
    ("agent-a0+a1", "query", "ingress", keys.agent_solve(D, "a2"), False),
    ("client-alice", "query", "ingress", keys.agent_assign(D, "a0"), False),
    ("monitor", "query", "ingress", keys.agent_info(D, "a0"), False),
    # only the holder of an id declares its queryables and token and replies on its keys
    ("agent-a0+a1", "declare_queryable", "ingress", keys.agent_solve(D, "a1"), True),
    ("agent-a0+a1", "reply", "ingress", keys.agent_solve(D, "a0"), True),
    ("agent-a0+a1", "liveliness_token", "ingress", keys.alive_agent(D, "a0"), True),
    ("agent-a0+a1", "query", "egress", keys.agent_solve(D, "a0"), True),
    ("agent-a2", "declare_queryable", "ingress", keys.agent_solve(D, "a0"), False),
    ("agent-a2", "reply", "ingress", keys.agent_solve(D, "a0"), False),
    ("agent-a2", "liveliness_token", "ingress", keys.alive_agent(D, "a0"), False),
    ("agent-a2", "query", "egress", keys.agent_solve(D, "a0"), False),
    ("client-alice", "reply", "ingress", keys.agent_solve(D, "a0"), False),
    ("coordinator-main", "declare_queryable", "ingress", keys.agent_solve(D, "a0"), False),
    ("coordinator-main", "liveliness_token", "ingress", keys.alive_agent(D, "a0"), False),
    # only clients with the right credentials reach a coordinator
    ("client-alice", "query", "ingress", keys.coordinator_solve(D), True),
    ("client-alice", "query", "ingress", keys.coordinator_update(D), True),
    ("client-alice", "query", "ingress", keys.coordinator_status(D), True),
    ("client-bob", "query", "ingress", keys.coordinator_solve(D), False),
    ("client-bob", "query", "ingress", keys.coordinator_solve(D, "c2"), True),
    ("agent-a2", "query", "ingress", keys.coordinator_solve(D), False),
    ("monitor", "query", "ingress", keys.coordinator_solve(D), False),
    ("monitor", "query", "ingress", keys.coordinator_status(D), True),
    ("coordinator-main", "reply", "ingress", keys.coordinator_solve(D), True),
    ("agent-a2", "reply", "ingress", keys.coordinator_solve(D), False),
    ("agent-a2", "declare_queryable", "ingress", keys.coordinator_solve(D), False),
    # nodes publish only their own topics and status keys
    ("node-simulator-plant", "put", "ingress", keys.topic(D, "plant", "state"), True),
    ("node-simulator-plant", "put", "ingress", keys.status_key(D, "simulator", "plant"), True),
    ("node-simulator-plant", "put", "ingress", keys.topic(D, "plant", "ref"), False),
    ("node-simulator-plant", "put", "ingress", keys.agent_status(D, "a0"), False),
    ("agent-a0+a1", "put", "ingress", keys.agent_status(D, "a1"), True),
    ("agent-a2", "put", "ingress", keys.agent_status(D, "a0"), False),
    ("agent-a2", "put", "ingress", keys.topic(D, "plant", "state"), False),
    ("client-alice", "put", "ingress", keys.coordinator_progress(D), False),
    ("coordinator-main", "put", "ingress", keys.coordinator_progress(D), True),
    ("coordinator-main", "put", "ingress", keys.agent_status(D, "a0"), False),
    # nobody deletes, nothing outside the deployment
    ("coordinator-main", "delete", "ingress", keys.agent_status(D, "a0"), False),
    ("coordinator-main", "query", "ingress", keys.agent_solve("other", "a0"), False),
    ("client-alice", "query", "ingress", "@/router/local", False),
]


def test_acl_rules_allow_exactly_what_the_roles_need():
    roles = sec.parse_roles(["coordinator", "agent:a0+a1", "agent:a2", "client:alice",
                             "client:bob@c2", "monitor", "node:simulator/plant=plant/state"])
    acl = sec.access_control(D, roles, mtls=True)
    wrong = [(role, msg, flow, key, want) for role, msg, flow, key, want in _TABLE
             if _allowed(acl, role, msg, flow, key) != want]
    assert not wrong, wrong
    # mTLS: a subject is a user name AND a certificate common name
    assert all(s["cert_common_names"] == s["usernames"] for s in acl["subjects"])
    notes = sec.rule_notes(D, roles)
    assert set(notes) == {r["id"] for r in acl["rules"]} and all(notes.values())


def test_certificates_verify_against_their_ca_only():
    """Checked with cryptography's own X.509 path validation (not our code)."""
    import datetime

    from cryptography import x509
    from cryptography.x509.verification import PolicyBuilder, Store, VerificationError

    ca, ca_key = sec.generate_ca("paracoord test CA")
    cert, _key = sec.issue_certificate(ca, ca_key, "router", hosts=["localhost", "127.0.0.1"],
                                       server=True, client=False)
    other, other_key = sec.generate_ca("paracoord test CA")  # same name, another key
    forged, _ = sec.issue_certificate(other, other_key, "router", hosts=["localhost"],
                                      server=True, client=False)
    store = Store([x509.load_pem_x509_certificate(ca.encode())])
    now = datetime.datetime.now(datetime.UTC)
    verifier = PolicyBuilder().store(store).time(now).build_server_verifier(
        x509.DNSName("localhost"))
    verifier.verify(x509.load_pem_x509_certificate(cert.encode()), [])
    with pytest.raises(VerificationError):
        verifier.verify(x509.load_pem_x509_certificate(forged.encode()), [])
    ip_verifier = PolicyBuilder().store(store).time(now).build_server_verifier(
        x509.IPAddress(__import__("ipaddress").ip_address("127.0.0.1")))
    ip_verifier.verify(x509.load_pem_x509_certificate(cert.encode()), [])


def test_init_writes_configs_zenoh_accepts_and_secrets_private(tmp_path):
    import zenoh

    from paracoord.commands.security import main

    out = tmp_path / "sec"
    assert main(["init", str(out), "--deployment", D, "--roles", "coordinator,agent:a0+a1",
                 "--users", "alice", "--mtls", "--port", "7999"]) == 0
    manifest = json.loads((out / "security.json").read_text())
    assert {r["name"] for r in manifest["roles"]} == {"router", "coordinator-main",
                                                     "agent-a0+a1", "client-alice"}
    for role in manifest["roles"]:
        conf = zenoh.Config.from_file(role["config"])  # schema-checked by Zenoh itself
        tls = json.loads(conf.get_json("transport/link/tls"))
        assert tls["root_ca_certificate"] == str(out.resolve() / "ca.pem")
        if role["name"] == "router":
            assert json.loads(conf.get_json("listen/endpoints")) == ["tls/0.0.0.0:7999"]
            assert tls["enable_mtls"] is True
        else:
            assert json.loads(conf.get_json("connect/endpoints")) == ["tls/127.0.0.1:7999"]
            assert tls["connect_certificate"].endswith(f"{role['name']}/cert.pem")
    users = (out / "router" / "users.txt").read_text().split()
    assert sorted(u.split(":")[0] for u in users) == ["agent-a0+a1", "client-alice",
                                                      "coordinator-main"]
    secret = [out / "ca-key.pem", out / "router" / "users.txt", out / "router" / "key.pem",
              out / "client-alice" / "zenoh.json5", out / "agent-a0+a1" / "key.pem"]
    for path in secret:
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
    assert stat.S_IMODE((out / "ca.pem").stat().st_mode) == 0o644
    password = users[0].split(":", 1)[1]
    assert password not in (out / "security.json").read_text()
    assert password not in (out / "router" / "zenoh.json5").read_text()


def test_certificates_of_no_validity_are_refused():
    # The CLI's parser refuses --days 0 first; the library checks its own callers.
    with pytest.raises(sec.SecurityError, match="validity must be positive"):
        sec.generate_ca("ca", days=0)
    ca_cert, ca_key = sec.generate_ca("ca")
    with pytest.raises(sec.SecurityError, match="validity must be positive"):
        sec.issue_certificate(ca_cert, ca_key, "agent", days=-1)


@pytest.mark.parametrize("argv, word", [
    (["--deployment", "a/b"], "deployment"),
    (["--deployment", "p", "--roles", "agent:a0,agent:a0"], "twice"),
    (["--deployment", "p", "--connect", "nohostport:x"], "--connect"),
])
def test_init_bad_input_is_one_line_exit_2(tmp_path, capsys, argv, word):
    from paracoord.commands.security import main

    assert main(["init", str(tmp_path / "x"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("paracoord security init: error:") and word in err
    assert "\n" not in err and "Traceback" not in err


def _usage_error(capsys, argv: list[str]) -> str:
    """The one error line argparse prints for ``paracoord security ARGV`` (exit 2)."""
    from paracoord.commands.security import main

    with pytest.raises(SystemExit) as exit_:
        main(argv)
    assert exit_.value.code == 2
    return capsys.readouterr().err.strip().splitlines()[-1]


@pytest.mark.parametrize("flags, word", [
    (["--tls", "--days", "3000000"], "from 1 to 36500"),  # past the year 9999: OverflowError
    (["--tls", "--router-host", "bad host name!"], "'bad host name!' is neither"),
    (["--tls", "--router-host", "router,-edge"], "'-edge' is neither"),
    (["--tls", "--router-host", "10.0.0"], "'10.0.0' is neither"),
    (["--tls", "--router-host", ",,"], "expected host names or IP addresses"),
])
def test_init_refuses_bad_validity_and_router_hosts_before_writing(tmp_path, capsys, flags,
                                                                   word):
    err = _usage_error(capsys, ["init", str(tmp_path / "x"), "--deployment", "p", *flags])
    assert err.startswith("paracoord security init: error: argument --") and word in err
    assert not (tmp_path / "x").exists()


def test_init_puts_every_router_host_in_the_certificate(tmp_path, capsys):
    from cryptography import x509

    from paracoord.commands.security import main

    out = tmp_path / "sec"
    assert main(["init", str(out), "--deployment", D, "--tls", "--days", "36500",
                 "--router-host", "router.example.com, ::1", "--router-host", "10.0.0.5"]) == 0
    cert = x509.load_pem_x509_certificate((out / "router" / "cert.pem").read_bytes())
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert [str(n.value) for n in sans] == ["router.example.com", "::1", "10.0.0.5"]


def _zenoh_config(tmp_path, name: str, content: bytes) -> str:
    path = tmp_path / name
    path.write_bytes(content)
    return str(path)


@pytest.mark.parametrize("content, reason", [
    (b"not json {{{", "line 1, column 1: expected array, boolean"),
    (bytes(range(128, 256)), "stream did not contain valid UTF-8"),
    (b'{"mode": "bogus"}', "line 1, column 10: unknown variant `bogus`"),
    (b'{"mode": "client", "connect": {"endpoints": ["nonsense"]}}',
     "Endpoints must be of the form"),
])
def test_check_reports_a_malformed_config_as_bad_input(tmp_path, capsys, content, reason):
    from paracoord.commands.security import main

    cfg = _zenoh_config(tmp_path, "c.json5", content)
    # Not "refused: connection refused (bad config ...)", exit 1: no connection was tried.
    assert main(["check", "--config", cfg, "--timeout", "5"]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert err.startswith(f"paracoord security check: error: cannot parse Zenoh config {cfg}: ")
    assert reason in err and " at /" not in err and "\n" not in err
    assert captured.out == ""


@pytest.mark.parametrize("config, word", [
    (".", "'.' is a directory"),  # was "no such file '.'"
    ("no-such.json5", "no such file"),
])
def test_check_names_what_is_wrong_with_the_config_path(capsys, config, word):
    from paracoord.commands.security import main

    assert main(["check", "--config", config]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("paracoord security check: error: ") and word in err
    assert "\n" not in err


@pytest.mark.parametrize("flags, word", [
    (["--timeout", "1e308"], "at most 604800"),  # subprocess's deadline: OverflowError
    (["--timeout", "nan"], "at most 604800"),
    (["--timeout", "0"], "at most 604800"),
])
def test_check_bad_flags_are_usage_errors(tmp_path, capsys, flags, word):
    cfg = _zenoh_config(tmp_path, "c.json5", b'{"mode": "client"}')
    err = _usage_error(capsys, ["check", "--config", cfg, *flags])
    assert err.startswith("paracoord security check: error: argument --") and word in err


# ----------------------------------------------------------------- real processes


@pytest.fixture(scope="module")
def dep(tmp_path_factory):
    deployment = cs.SecureDeployment(tmp_path_factory.mktemp("secure"), "mtls")
    try:
        deployment.start()
        yield deployment
    finally:
        deployment.stop()
        assert wait_gone(deployment.deployment) == []


@pytest.fixture(scope="module")
def attack(dep):
    return cs.Attack(dep)


def test_solve_over_mutual_tls_equals_in_process(dep):
    problem = cs.small_problem(60)
    res = cs.solve_as(dep, "client-alice", problem)
    ref = cs.reference_solve(problem)
    assert res.status == ref.status == "optimal"
    assert res.iterations == ref.iterations
    assert res.lam.tobytes() == ref.lam.tobytes()
    assert [x.tobytes() for x in res.x] == [x.tobytes() for x in ref.x]
    assert sorted(res.info["placement"].values()) == ["a0", "a1", "a2"]


def test_valid_credentials_accepted(dep):
    assert cs.case_valid_credentials(dep)["outcome"] == "ok"


_EXPECTED_REASON = {
    "usrpwd_wrong_password": "refused the user/password",
    "usrpwd_no_credentials": "requires user/password",
    "usrpwd_unknown_user": "refused the user/password",
    "tls_client_without_ca": "not issued by a trusted CA",
    "tls_client_trusting_another_ca": "does not verify against the trusted CA",
    "mtls_client_without_certificate": "requires a client certificate",
    "mtls_certificate_from_another_ca": "rejected this client's certificate",
}


def test_bad_certificates_and_credentials_are_refused(dep):
    cases = [thunk() for thunk in cs.connection_cases(dep)]
    assert {c["name"] for c in cases} == set(_EXPECTED_REASON)
    for case in cases:
        assert case["outcome"] == "refused", case
        assert _EXPECTED_REASON[case["name"]] in case["detail"], case
        assert 0 <= case["detection_s"] < 5


def test_refusal_is_a_clear_one_line_error_in_the_real_cli(dep):
    cfg = dep.variant("cli-no-cert", "client-alice", mtls=False)
    r = subprocess.run(cli("submit", "--status", "--deployment", dep.deployment, "--config",
                           str(cfg), "--timeout", "5"), capture_output=True, text=True,
                       timeout=60, env=child_env(), cwd=str(ROOT))
    assert r.returncode == 1
    err = r.stderr.strip()
    assert err.startswith("paracoord submit: error: cannot open a Zenoh session")
    assert "Traceback" not in err and len(err.splitlines()) == 1
    r = subprocess.run(cli("security", "check", "--config", str(cfg)), capture_output=True,
                       text=True, timeout=60, env=child_env(), cwd=str(ROOT))
    assert r.returncode == 1
    assert r.stdout.strip() == ("refused: the router requires a client certificate "
                                "(mutual TLS) and got none")


def test_password_without_its_certificate_matches_no_acl_subject(dep):
    case = cs.case_stolen_password(dep)
    assert case["outcome"] == "refused", case


def test_acl_unauthorized_session_cannot_register_an_agent_id(attack):
    case = cs.case_register_agent_id(attack)
    assert case["outcome"] == "refused", case


def test_acl_unauthorized_session_cannot_answer_for_an_agent(attack):
    case = cs.case_answer_for_agent(attack)
    assert case["outcome"] == "refused", case
    assert attack.queries_received == 0


def test_acl_unauthorized_session_cannot_submit(attack):
    case = cs.case_submit_unauthorized(attack, cs.small_problem(61))
    assert case["outcome"] == "refused", case
    assert 0 <= case["detection_s"] < cs.REQUEST_TIMEOUT_S + 2.5


def test_acl_forged_samples_are_not_delivered(attack):
    case = cs.case_forged_samples(attack)
    assert case["outcome"] == "refused", case


def test_acl_result_unchanged_with_attackers_connected(dep, attack):
    """Run after the attack tests: their forged queryables and tokens are still declared."""
    assert attack.forgers, "the attack tests declared nothing"
    problem = cs.small_problem(62)
    res = cs.solve_as(dep, "client-alice", problem)
    ref = cs.reference_solve(problem)
    assert cs.same_bits(res, ref) == ""
    assert res.lam.tobytes() == ref.lam.tobytes()
    assert attack.queries_received == 0


@pytest.mark.parametrize("mode", ["tls", "tcp"])
def test_server_only_tls_and_plain_user_password_modes(tmp_path, mode):
    with cs.SecureDeployment(tmp_path, mode, services=False) as router:
        from paracoord.security_probe import probe

        ok = probe(router.config("client-alice"))
        assert ok.ok, ok.log
        bad = probe(router.variant("wrong", "client-alice", password="nope"))
        assert not bad.ok and "refused the user/password" in bad.reason
        if mode == "tls":
            no_ca = probe(router.variant("no-ca", "client-alice", ca=None))
            assert not no_ca.ok and "not issued by a trusted CA" in no_ca.reason
    assert wait_gone(router.deployment) == []


@pytest.mark.slow
def test_run_security_cases_library_call(tmp_path):
    cases = cs.run_security_cases(tmp_path, timeout_s=240)
    assert [c["name"] for c in cases] == list(cs.CASES)
    for case in cases:
        assert set(case) == {"name", "kind", "outcome", "detection_s", "detail"}
        assert case["kind"] == "security"
        assert case["outcome"] in ("ok", "refused"), case
        assert case["detection_s"] is None or case["detection_s"] >= 0
    assert os.listdir(tmp_path)
    assert wait_gone(str(tmp_path)) == []  # every process it started is stopped


def test_compose_tls_variant_matches_what_init_generates(tmp_path):
    """Run the compose file's security-init command (paths mapped to tmp_path) and check
    that every secured service's --config exists, is inside what the service mounts, and
    that everything the config names (CA, certificate, key) is mounted too."""
    import shlex

    import yaml

    from paracoord.commands.security import main

    services = yaml.safe_load((ROOT / "docker" / "compose.yaml").read_text())["services"]
    target = "/etc/paracoord/security"

    def interpolate(text: str) -> str:
        return re.sub(r"\$\{[A-Za-z_]+:-([^}]*)\}", r"\1", text)

    argv = [interpolate(a) for a in services["security-init"]["command"]]
    assert argv[:3] == ["security", "init", target]
    assert main([argv[1], str(tmp_path), "--path-prefix", target, *argv[3:]]) == 0
    secured = [n for n, s in services.items() if "tls" in s.get("profiles", [])]
    assert {"router-tls", "coordinator-tls", "agent-tls-0", "agent-tls-1"} <= set(secured)
    for name in secured:
        command = [interpolate(a) for a in services[name]["command"]]
        config = command[command.index("--config") + 1]
        mounts = [interpolate(v).split(":")[1] for v in services[name]["volumes"]]
        assert any(config.startswith(m + "/") for m in mounts), (name, config, mounts)
        assert target + "/ca-key.pem" not in mounts and target not in mounts, name
        local = tmp_path / config.removeprefix(target + "/")
        text = local.read_text()
        for path in set(re.findall(r'"(/etc/paracoord/security/[^"]+)"', text)):
            assert any(path == m or path.startswith(m + "/") for m in mounts), (name, path)
            assert (tmp_path / path.removeprefix(target + "/")).exists(), path
        if name == "router-tls":
            assert "tls/0.0.0.0:7448" in shlex.join(command)
    from cryptography import x509

    router = x509.load_pem_x509_certificate((tmp_path / "router" / "cert.pem").read_bytes())
    names = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "router-tls" in names.get_values_for_type(x509.DNSName)
