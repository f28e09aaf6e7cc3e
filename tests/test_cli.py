"""The command line: JSON contract of `paracoord solve`, clear errors, no tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from plants.random_qp import random_problem
from protocol.qpformat import save_problem
from tests.engine_oracle import with_stiff_entry

pytestmark = pytest.mark.timeout(300)

DATA = Path(__file__).parent / "data"


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "paracoord.cli", *args], capture_output=True, text=True,
        timeout=240,
    )


@pytest.mark.parametrize("method", ["parametric", "lbfgs", "admm", "centralized"])
def test_solve_json_has_the_promised_fields(tmp_path, method):
    path = tmp_path / "p.json"
    save_problem(random_problem(3, 6, 4, seed=1), path)
    out = _run("solve", str(path), "--method", method, "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    for key in ("status", "objective", "x", "lambda", "iterations", "effective_iterations",
                "solve_time_s", "coupling_residual"):
        assert key in doc
    assert doc["status"] == "optimal"
    assert len(doc["x"]) == 3


def test_parametric_and_centralized_agree_through_the_cli(tmp_path):
    path = tmp_path / "p.msgpack"
    save_problem(random_problem(4, 8, 5, seed=2), path)
    par = json.loads(_run("solve", str(path), "--json").stdout)
    cen = json.loads(_run("solve", str(path), "--method", "centralized", "--json").stdout)
    assert abs(par["objective"] - cen["objective"]) <= 1e-6 * (1 + abs(cen["objective"]))


def test_the_interior_point_start_is_a_flag_of_solve(tmp_path):
    path = tmp_path / "p.json"
    save_problem(random_problem(4, 8, 5, seed=2), path)
    par = json.loads(_run("solve", str(path), "--cold-start", "interior_point", "--json").stdout)
    cen = json.loads(_run("solve", str(path), "--method", "centralized", "--json").stdout)
    assert par["status"] == "optimal"
    assert par["interior_start"]["rounds"] >= 1 and par["interior_start"]["converged"]
    assert par["iterations"] > par["interior_start"]["rounds"]
    assert abs(par["objective"] - cen["objective"]) <= 1e-6 * (1 + abs(cen["objective"]))
    text = _run("solve", str(path), "--cold-start", "interior_point")
    assert "interior start:" in text.stdout and "converged" in text.stdout
    bad = _run("solve", str(path), "--cold-start", "barrier")
    assert bad.returncode == 2 and "invalid choice" in bad.stderr and "Traceback" not in bad.stderr


def test_solve_says_when_the_exact_steps_stalled_into_the_interior_point_method(tmp_path):
    # One Hessian entry times 1e6: the exact steps from zeros crawl (tests of the engine).
    problem = with_stiff_entry(random_problem(2, 4, 9, seed=79008, kind="psd"), 0, 0)
    path = tmp_path / "p.json"
    save_problem(problem, path)
    par = json.loads(_run("solve", str(path), "--json").stdout)
    cen = json.loads(_run("solve", str(path), "--method", "centralized", "--json").stdout)
    assert par["status"] == "optimal"
    assert par["interior_start"]["after_stall"] and par["interior_start"]["converged"]
    assert abs(par["objective"] - cen["objective"]) <= 1e-8 * (1 + abs(cen["objective"]))
    assert "after the exact steps stalled" in _run("solve", str(path)).stdout


def test_infeasible_problem_reports_status_and_message(tmp_path):
    path = tmp_path / "p.json"
    save_problem(random_problem(3, 6, 4, seed=0, kind="infeasible_coupling"), path)
    out = _run("solve", str(path), "--json")
    doc = json.loads(out.stdout)
    assert doc["status"] == "infeasible"
    assert doc["message"]
    assert out.returncode == 1


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('{"format": "paracoord-qp/2", "subproblems": [], "coupling": {"M": [], "n": []}}',
         "paracoord-qp/1"),
        ("{not json", "JSON"),
        ('{"format": "paracoord-qp/1", "subproblems": [{"name": "a", "H": [[1, 0], [0, 1]],'
         ' "f": [1, "x"]}], "coupling": {"M": [[[1, 0]]], "n": [0]}}', "'f'"),
        ('{"format": "paracoord-qp/1", "subproblems": [{"name": "a", "H": [[1, 2], [0, 1]],'
         ' "f": [1, 1]}], "coupling": {"M": [[[1, 0]]], "n": [0]}}', "symmetric"),
        ('{"format": "paracoord-qp/1", "subproblems": [{"name": "a", "H": [[-1, 0], [0, 1]],'
         ' "f": [1, 1]}], "coupling": {"M": [[[1, 0]]], "n": [0]}}', "'H'"),
        ('{"format": "paracoord-qp/1", "subproblems": [{"name": "a", "H": [[1, 0], [0, 1]],'
         ' "f": [1, NaN]}], "coupling": {"M": [[[1, 0]]], "n": [0]}}', "'f'"),
        ('{"format": "paracoord-qp/1", "subproblems": [{"name": "a", "H": [[1, 0], [0, 1]],'
         ' "f": [1, 1]}], "coupling": {"M": [[[1, 0, 3]]], "n": [0]}}', "'M'"),
    ],
)
def test_bad_input_is_one_clear_line(tmp_path, text, needle):
    path = tmp_path / "bad.json"
    path.write_text(text)
    out = _run("solve", str(path))
    assert out.returncode == 2
    assert "Traceback" not in out.stderr
    assert needle in out.stderr
    as_json = json.loads(_run("solve", str(path), "--json").stdout)
    assert as_json["status"] == "error"
    assert needle in as_json["message"]


def test_bench_random_prints_a_table_with_every_method():
    out = _run("bench", "random", "--subsystems", "3", "--size", "6", "--no-progress", "--json")
    assert out.returncode == 0, out.stderr
    report = json.loads(out.stdout)
    methods = report["cases"][0]["methods"]
    assert set(methods) == {"centralized", "parametric", "lbfgs", "admm"}
    assert methods["parametric"]["objective_rel_error"] <= 1e-6


#: Every command the README documents, with its subcommands.
COMMANDS = {
    (): ["solve", "agent", "coordinator", "router", "launch", "submit", "node", "nodes",
         "demo", "bench"],
    ("bench",): ["random", "bus", "water"],
    ("launch",): ["water", "random", "file"],
    ("nodes",): ["list", "demo"],
}


def _help(*argv: str) -> str:
    import contextlib
    import io

    from paracoord.cli import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as info:
        main([*argv, "--help"])
    assert info.value.code == 0, argv
    return out.getvalue()


def test_console_script_help_lists_every_command():
    out = _run("--help")
    assert out.returncode == 0, out.stderr
    assert all(f"    {name}" in out.stdout for name in COMMANDS[()])


@pytest.mark.parametrize("prefix", sorted(COMMANDS))
def test_help_lists_every_command(prefix):
    text = _help(*prefix)
    for name in COMMANDS[prefix]:
        assert f"    {name}" in text, (prefix, name)
        assert "usage: paracoord" in _help(*prefix, name), (prefix, name)


#: Flags whose bad values must stop the command before it starts anything: each was
#: accepted before (``launch --port 99999`` hung until its deadline, ``bench bus
#: --agents 0`` ran, ``solve --tol nan`` ran ADMM to its round limit, ``launch water
#: --groups 0`` took the default, ``bench random --kind nope`` was an internal error,
#: ``--subsystems 10,,5`` dropped the empty item, ``--seed -1`` was an internal error,
#: ``security init --days 0`` wrote expired certificates, ``hier simulate --bus --kill
#: himpc@nan`` ran and then failed with an internal error, ``uav simulate --bus --kill
#: plan-leader@nan`` ran without the kill, ``--plots`` into a directory that cannot be
#: made ran the whole benchmark or scenario and then failed). The flags that their commands check
#: with a message of their own (``uav simulate --duration``, ``coordinator --retries``, ...)
#: are tested there.
BAD_NUMBERS = [
    (["solve", "p.json", "--tol", "nan"], "--tol"),
    (["solve", "p.json", "--tol", "-1"], "--tol"),
    (["bench", "bus", "--agents", "0"], "--agents"),
    (["bench", "bus", "--segments", "-1"], "--segments"),
    (["bench", "bus", "--subsystems", "0"], "--subsystems"),
    (["bench", "bus", "--max-seconds", "inf"], "--max-seconds"),
    (["bench", "water", "--workers", "0"], "--workers"),
    (["bench", "water", "--tol", "0"], "--tol"),
    (["bench", "random", "--tol", "0"], "--tol"),
    (["bench", "random", "--kind", "nope"], "--kind"),
    (["bench", "random", "--subsystems", "10,,5"], "--subsystems"),
    (["launch", "random", "--kind", "nope"], "--kind"),
    (["launch", "random", "--subsystems", "0"], "--subsystems"),
    (["launch", "random", "--coupling", "-1"], "--coupling"),
    (["launch", "random", "--seed", "-1"], "--seed"),
    (["launch", "random", "--agents", "0"], "--agents"),
    (["launch", "water", "--horizon", "0"], "--horizon"),
    (["bench", "random", "--seed", "-1"], "--seed"),
    (["bench", "bus", "--seed", "-1"], "--seed"),
    (["bench", "water", "--seed", "-1"], "--seed"),
    (["nodes", "demo", "--duration", "nan"], "--duration"),
    (["nodes", "demo", "--seed", "-1"], "--seed"),
    (["nodes", "demo", "--bus", "--kill", "a@nan"], "--kill"),
    (["nodes", "demo", "--bus", "--kill", "@3"], "--kill"),
    (["hier", "simulate", "--controller", "himpc", "--bus", "--kill", "himpc@nan"], "--kill"),
    (["hier", "simulate", "--controller", "hinone", "--bus", "--kill", "x"], "--kill"),
    (["uav", "simulate", "--bus", "--kill", "plan-leader@-1"], "--kill"),
    (["uav", "simulate", "--stop", "plan-leader@inf"], "--stop"),
    (["uav", "simulate", "--plots", "/proc/paracoord-plots"], "--plots"),
    (["hier", "simulate", "--controller", "himpc", "--plots", "/proc/paracoord-plots"],
     "--plots"),
    (["bench", "water", "--plots", "/proc/paracoord-plots"], "--plots"),
    (["security", "init", "d", "-d", "x", "--days", "0"], "--days"),
    (["launch", "random", "--port", "99999"], "--port"),
    (["launch", "random", "--ids-per-agent", "0"], "--ids-per-agent"),
    (["launch", "random", "--timeout", "-5"], "--timeout"),
    (["launch", "random", "--request-timeout", "0"], "--request-timeout"),
    (["launch", "water", "--groups", "0"], "--groups"),
    (["launch", "water", "--scale", "0"], "--scale"),
    (["submit", "--status", "--discover-timeout", "0"], "--discover-timeout"),
    (["submit", "--status", "--agents", "0"], "--agents"),
    (["nodes", "list", "--wait", "-1"], "--wait"),
    # Values that hung the command or overflowed a timer:
    (["nodes", "list", "--wait", "1e9"], "--wait"),
    (["nodes", "demo", "--duration", "1e9"], "--duration"),
    (["submit", "--status", "--timeout", "1e300"], "--timeout"),
    (["submit", "--status", "--discover-timeout", "1e300"], "--discover-timeout"),
    (["submit", "--status", "--agents", "99999999999999999999"], "--agents"),
    (["submit", "--status", "-d", "a b"], "--deployment/-d"),
    (["submit", "--status", "--coordinator", "a/b"], "--coordinator"),
    (["router", "-d", "a b"], "--deployment/-d"),
    (["nodes", "list", "-d", "a*"], "--deployment/-d"),
    (["bench", "bus", "--skip-solve", "--requests", "99999999999999"], "--requests"),
    (["bench", "bus", "--max-seconds", "1e300"], "--max-seconds"),
    (["submit", "--status", "--cfg", "nonsense"], "--cfg"),
    (["node", "x:y", "--status-period", "nan"], "--status-period"),
    (["node", "x:y", "--max-message-mb", "inf"], "--max-message-mb"),
    (["agent", "--id", "a0", "--max-message-mb", "nan"], "--max-message-mb"),
    (["security", "init", "d", "-d", "x", "--port", "0"], "--port"),
    (["security", "check", "-c", "z.json5", "--timeout", "0"], "--timeout"),
    (["uav", "simulate", "--bus", "--speed", "inf"], "--speed"),
    (["hier", "simulate", "--controller", "himpc", "--bus", "--speed", "0"], "--speed"),
    (["hier", "simulate", "--controller", "himpc", "--out", "/proc/paracoord/x.npz"], "--out"),
    (["hier", "simulate", "--controller", "himpc", "--out", "/tmp"], "--out"),
    (["water", "import", "Net1", "-o", "/nonexistent/net1.json"], "-o/--output"),
    (["launch", "random", "--log-dir", "/proc/paracoord-logs"], "--log-dir"),
    (["chaos", "--keep-logs", "/proc/paracoord-logs"], "--keep-logs"),
]


BAD_BUS_FLAGS = [
    (["router", "--listen", "bogus"], "--listen"),
    (["router", "--listen", "tcp/127.0.0.1:99999"], "--listen"),
    (["router", "--connect", "tcp/:7447"], "--connect"),
    (["router", "--config", "/nonexistent/zenoh.json5"], "--config"),
    (["coordinator", "--deployment", "d", "--connect", "tcp/localhost"], "--connect"),
    (["agent", "--id", "s0", "--listen", "http/127.0.0.1:80"], "--listen"),
    (["submit", "--status", "--connect", "tcp/localhost:7447x"], "--connect"),
    (["submit", "--status", "--config", "/"], "--config"),
    (["nodes", "list", "--connect", "udp"], "--connect"),
]


@pytest.mark.parametrize(("argv", "flag"), BAD_NUMBERS + BAD_BUS_FLAGS,
                         ids=[" ".join(a) for a, _ in BAD_NUMBERS + BAD_BUS_FLAGS])
def test_bad_flags_are_refused_by_the_parser(argv, flag, capsys):
    from paracoord.cli import build_parser

    with pytest.raises(SystemExit) as info:
        build_parser().parse_args(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert f"argument {flag}" in err, err
    assert "Traceback" not in err


def test_an_update_file_that_is_a_device_is_refused_at_once():
    out = _run("submit", "--update", "/dev/zero", "--connect", "tcp/127.0.0.1:1")
    assert out.returncode == 2 and "is a device" in out.stderr, out.stderr


@pytest.mark.parametrize("text", ["0.5", "3", "1e-9"])
def test_positive_numbers_are_accepted(text):
    from paracoord.cli_args import positive_float

    assert positive_float(text) == float(text)


@pytest.mark.parametrize(("params", "needle"), [("{bad", "--params: not valid JSON"),
                                                 ("[1]", "--params must be a JSON object")])
def test_node_params_that_are_no_json_object_are_one_clear_line(params, needle):
    out = _run("node", "runtime.examples:make_node", "--params", params)
    err = out.stderr.strip()
    assert out.returncode == 2
    assert err.startswith(f"paracoord node: error: {needle}") and "\n" not in err, err


@pytest.mark.parametrize("flags", [["--max-recoveries", "-1"], ["--retries", "-1"],
                                   ["--request-timeout", "0"]])
def test_coordinator_refuses_bad_counts_before_it_connects(flags):
    # Port 1 on loopback: a session would fail, so exit code 2 means the check came first.
    out = _run("coordinator", "--deployment", "d", "--connect", "tcp/127.0.0.1:1", *flags)
    assert out.returncode == 2, out.stderr
    assert flags[0] in out.stderr and "Traceback" not in out.stderr


def test_a_writable_directory_is_made_with_its_parents(tmp_path):
    from paracoord.cli_args import writable_directory

    target = tmp_path / "a" / "b"
    assert writable_directory(str(target)) == str(target) and target.is_dir()


def test_number_types_draw_their_lines():
    import argparse as ap

    from paracoord.cli_args import nonnegative_int, port_number, positive_float

    assert nonnegative_int("0") == 0
    assert port_number("1") == 1 and port_number("65535") == 65535
    for fn, text in [(nonnegative_int, "-1"), (nonnegative_int, "1.5"), (port_number, "0"),
                     (port_number, "65536"), (positive_float, "0"),
                     (positive_float, "nan"), (positive_float, "-inf")]:
        with pytest.raises(ap.ArgumentTypeError):
            fn(text)


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1:7447", "tcp/0.0.0.0:0", "tls/router:7448",
                                      "tcp/[::1]:7447", "udp/10.0.0.1:7447?iface=eth0",
                                      "unixsock-stream//tmp/zenoh.sock", "quic/h:1#x=y"])
def test_good_endpoints_are_accepted(endpoint):
    from protocol.bus.zenoh_bus import zenoh_endpoint

    assert zenoh_endpoint(endpoint) == endpoint


def test_a_zenoh_error_loses_its_rust_source_location():
    from protocol.bus.zenoh_bus import zenoh_message

    raw = RuntimeError('Json5Err(Message { msg: "Endpoints must be ...: bogus at /root/.cargo/'
                       'git/x/endpoint.rs:615.", location: None }) at /root/.cargo/x/config.rs:86.')
    assert zenoh_message(raw) == ('Json5Err(Message { msg: "Endpoints must be ...: bogus", '
                                  'location: None })')


@pytest.mark.parametrize(("argv", "needle"), [
    (["uav", "simulate", "--speed", "2"], "--speed and --compare apply to --bus runs only"),
    (["uav", "simulate", "--compare"], "--speed and --compare apply to --bus runs only"),
    (["uav", "simulate", "--bus", "--stop", "plan-leader@3"], "--stop applies to lock-step"),
    (["hier", "simulate", "--controller", "himpc", "--speed", "2"], "apply to --bus runs only"),
])
def test_flags_of_the_other_mode_are_refused_before_the_run(argv, needle):
    out = _run(*argv)
    assert out.returncode == 2, out.stderr
    assert needle in out.stderr and "Traceback" not in out.stderr


def test_an_output_file_needs_a_writable_directory(tmp_path):
    import argparse as ap

    from paracoord.cli_args import output_file

    assert output_file(str(tmp_path / "run.npz")) == str(tmp_path / "run.npz")
    assert output_file("run.json") == "run.json"  # the current directory
    for bad in [str(tmp_path), str(tmp_path / "missing" / "run.npz")]:
        with pytest.raises(ap.ArgumentTypeError):
            output_file(bad)


@pytest.mark.parametrize(("content", "needle"), [
    (None, "cannot read --update file"),
    ("{bad", "is not JSON"),
    (b"\xff\xfe", "is not UTF-8 text"),
    ('{"updates": {"s0": {"f": [1, 2], "f": [3]}}}', "the key 'f' is given twice"),
    ('{"updates": {"s0": {"lb": [5.0, null]}}}', "['lb'][1] must be a number, got null"),
    ('{"updates": {"s0": {"f": ["a", 1.0]}}}', "['f'][0] must be a number"),
    ('{"n": 3}', "'n' must be a list of numbers"),
    ("[" * 100000, "nests arrays or objects too deeply"),
    ("[1, 2]", "one JSON object"),
    ('{"warm_start": "no"}', "'warm_start' must be true or false"),
    ('{"updates": {"s0": {"H": [1]}}}', "unknown field(s) ['H']"),
])
def test_a_bad_update_file_is_one_line_naming_the_problem(tmp_path, content, needle):
    from paracoord.commands.service import _read_updates

    path = tmp_path / "update.json"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        path.write_text(content)
    with pytest.raises(ValueError) as info:
        _read_updates(str(path))
    assert needle in str(info.value) and "\n" not in str(info.value)


@pytest.mark.parametrize("flags", [
    ["--subsystems", "99999999999999999999", "--size", "3"],  # an OverflowError inside numpy
    ["--subsystems", "2", "--size", "3", "--coupling", "99999999999"],
    ["--subsystems", "2", "--size", "3", "--methods", ","],  # an empty table, exit 0
])
def test_bench_random_refuses_what_it_cannot_build_or_would_not_run(flags, capsys):
    from paracoord.cli import main

    assert main(["bench", "random", *flags, "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("paracoord: error: ") and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize(("content", "needle"), [
    ("not json {{{", "cannot parse Zenoh config"),
    ('{ mode: "bogus" }', "unknown variant `bogus`"),
    (None, "is a directory"),
])
@pytest.mark.parametrize("command", [["router"], ["submit", "--status"], ["nodes", "list"]])
def test_a_zenoh_config_that_zenoh_cannot_read_is_refused_by_the_parser(
        command, content, needle, tmp_path, capsys):
    # A malformed file was accepted and the session then failed with exit 1.
    from paracoord.cli import build_parser

    path = tmp_path / "zenoh.json5"
    if content is None:
        path.mkdir()
    else:
        path.write_text(content)
    with pytest.raises(SystemExit) as info:
        build_parser().parse_args([*command, "--config", str(path)])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --config" in err and needle in err, err


def test_output_into_a_closed_pipe_ends_quietly():
    # `paracoord ... | head -1`: the table's write failed and printed an internal error.
    import os

    read_end, write_end = os.pipe()
    os.close(read_end)
    try:
        out = subprocess.run(
            [sys.executable, "-m", "paracoord.cli", "bench", "random", "--subsystems", "2",
             "--size", "3", "--methods", "centralized", "--no-progress"],
            stdout=write_end, stderr=subprocess.PIPE, text=True, timeout=240)
    finally:
        os.close(write_end)
    assert out.returncode == 141, out.stderr
    assert out.stderr == ""


def test_solve_refuses_devices_and_limits_the_centralized_iterations(tmp_path):
    out = _run("solve", "/dev/zero")  # was read until memory ran out
    assert out.returncode == 2 and "is a device" in out.stderr
    path = tmp_path / "p.json"
    save_problem(random_problem(3, 5, 2, seed=0), path)
    out = _run("solve", str(path), "--method", "centralized", "--max-iterations", "1", "--json")
    assert out.returncode == 1 and json.loads(out.stdout)["status"] == "max_iterations"


@pytest.mark.parametrize("methods", ["", ","])
def test_water_qp_solve_without_a_method_is_refused(methods):
    out = _run("water", "qp", "dwn3", "--groups", "2", "--horizon", "4", "--solve", methods)
    assert out.returncode == 2 and "--solve names no method" in out.stderr
