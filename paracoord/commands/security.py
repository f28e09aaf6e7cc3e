"""``paracoord security``: certificates, credentials, Zenoh configs and ACL rules per role.

``paracoord security init DIR --deployment D [--roles ...] [--users ...] [--tls | --mtls]``
writes, into ``DIR``:

* ``ca.pem`` / ``ca-key.pem`` (TLS modes): a self-signed CA of the deployment
  (keep ``ca-key.pem`` offline: it only issues certificates);
* ``<role>/cert.pem`` / ``<role>/key.pem``: the router's server certificate
  and, with ``--mtls``, one client certificate per role (common name = role);
* ``router/zenoh.json5``: listen endpoints, TLS, the user/password dictionary
  ``router/users.txt`` and the ``access_control`` rules (each commented);
* ``<role>/zenoh.json5``: the role's client config (endpoint, CA, own
  certificate, user and password);
* ``security.json``: roles, files, the command line of each role and every
  rule's meaning (no secrets).

Secret files (keys, passwords) are written with mode 0600. The processes
take their file with the usual ``--config`` flag (the router also needs
``--listen``, printed with the other command lines).

``paracoord security check --config FILE`` opens a session with a config and
says in one line why the router refused it, if it did.

The rules are documented in :mod:`protocol.bus.security` and docs/threat_model.md.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import sys
from pathlib import Path
from typing import Any

from paracoord.cli_args import int_within, port_number, positive_seconds
from protocol.bus.security import Bundle, SecurityError, build_bundle, parse_roles
from protocol.bus.zenoh_bus import zenoh_config_file

__all__ = ["main", "register", "router_hosts", "write_bundle"]

EXIT_USAGE = 2

#: Longest certificate validity ``--days`` accepts (100 years). The certificate library
#: stops at the year 9999 (Python's ``datetime``) and overflows past it; a fixed, round
#: bound is refused the same way every day, long before that.
MAX_DAYS = 36500

#: One RFC 1123 host name label: letters, digits and hyphens, 1-63 characters, no hyphen
#: at either end.
_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)")


def write_bundle(bundle: Bundle, directory: Path, force: bool = False) -> list[Path]:
    """Write every file of ``bundle`` under ``directory`` (secrets mode 0600).

    Raises
    ------
    SecurityError
        If ``directory`` already holds a bundle and ``force`` is false.
    """
    directory = Path(directory)
    if not force and (directory / "security.json").exists():
        raise SecurityError(f"{directory} already holds a security bundle (security.json); "
                            "use --force to replace it")
    written = []
    for rel, (text, secret) in sorted(bundle.files.items()):
        path = directory / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()
        # Create with the final mode: a secret is never readable by others, not even briefly.
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600 if secret else 0o644)
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        written.append(path)
    return written


def _split(items: list[str] | None) -> list[str]:
    return [p.strip() for item in items or [] for p in item.split(",") if p.strip()]


def _validity_days(text: str) -> int:
    """argparse type: a certificate validity in days, 1 to :data:`MAX_DAYS`."""
    return int_within(text, 1, MAX_DAYS, f"a number of days from 1 to {MAX_DAYS}")


def _is_host_name(name: str) -> bool:
    """``name`` is a DNS name by RFC 1123 (at most 253 characters, every label valid, the
    last not all digits: ``10.0.0`` is a mistyped address, not a name)."""
    labels = name.split(".")
    return (len(name) <= 253 and all(_LABEL.fullmatch(label) for label in labels)
            and not labels[-1].isdigit())


def router_hosts(text: str) -> list[str]:
    """argparse type: comma-separated names and IP addresses for the router certificate.

    Each item is an IPv4 or IPv6 address (:mod:`ipaddress`) or an RFC 1123 host name;
    empty items between commas are ignored, but at least one item is required (an empty
    list would otherwise fall back to the defaults without a word).

    Parameters
    ----------
    text : str
        The value of one ``--router-host``, e.g. ``"router,10.0.0.5"``.

    Returns
    -------
    list of str
        The names and addresses, in order.
    """
    hosts = [h.strip() for h in text.split(",") if h.strip()]
    if not hosts:
        raise argparse.ArgumentTypeError(
            f"expected host names or IP addresses separated by commas, got {text!r}")
    for host in hosts:
        try:
            ipaddress.ip_address(host)
        except ValueError:
            if not _is_host_name(host):
                raise argparse.ArgumentTypeError(
                    f"{host!r} is neither an IP address nor a valid host name (letters, "
                    "digits and hyphens, labels of 1-63 characters separated by dots)"
                    ) from None
    return hosts


def _endpoint(proto: str, host_port: str, what: str) -> str:
    host, sep, port = host_port.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise SecurityError(f"{what} {host_port!r}: expected HOST:PORT")
    return f"{proto}/{host_port}"


def _init(args: argparse.Namespace) -> int:
    mode = "mtls" if args.mtls else "tls" if args.tls else "tcp"
    proto = "tcp" if mode == "tcp" else "tls"
    port = args.port or (7447 if mode == "tcp" else 7448)
    if args.roles is None:
        args.roles = ["router,coordinator"] + ([] if args.users else ["client"])
    try:
        specs = _split(args.roles) + [f"client:{u}" for u in _split(args.users)]
        roles = parse_roles(specs)
        connect = [_endpoint(proto, c if ":" in c else f"{c}:{port}", "--connect")
                   for c in (_split(args.connect) or [f"127.0.0.1:{port}"])]
        listen = [_endpoint(proto, c if ":" in c else f"{c}:{port}", "--listen")
                  for c in (_split(args.listen) or [f"0.0.0.0:{port}"])]
        hosts = ([h for group in args.router_host for h in group] if args.router_host
                 else ["localhost", "127.0.0.1", "router"])
        directory = Path(args.dir)
        prefix = args.path_prefix or str(directory.resolve())
        bundle = build_bundle(args.deployment, roles, mode, connect=connect, listen=listen,
                              router_hosts=hosts, path_prefix=prefix, days=args.days)
        write_bundle(bundle, directory, force=args.force)
    except SecurityError as exc:
        print(f"paracoord security init: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:
        print(f"paracoord security init: error: cannot write {args.dir}: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.json:
        print(json.dumps(bundle.manifest))
        return 0
    print(f"security bundle of deployment {args.deployment!r} in {directory} ({mode}; "
          f"{len(roles)} roles, {len(bundle.manifest['rules'])} ACL rules, default deny)")
    if mode == "tcp":
        print("warning: without --tls or --mtls the links are not encrypted (user/password "
              "and ACL only)")
    for role in roles:
        print(f"  {role.name:<22} {bundle.commands[role.name]}")
    return 0


def _check(args: argparse.Namespace) -> int:
    from paracoord.security_probe import probe

    # Checked here, not by the parser, so that the other flags' errors do not depend on
    # the file; the probe's child would report a malformed config as a refused connection.
    try:
        zenoh_config_file(args.config)
    except argparse.ArgumentTypeError as exc:
        print(f"paracoord security check: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    result = probe(args.config, timeout_s=args.timeout)
    if args.json:
        print(json.dumps({"ok": result.ok, "reason": result.reason, "open_s": result.open_s}))
    elif result.ok:
        print(f"ok: session opened in {result.open_s:.3f} s")
    else:
        print(f"refused: {result.reason}")
    return 0 if result.ok else 1


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="security_command", metavar="ACTION")
    sub.required = True
    p = sub.add_parser("init", help="Generate CA, certificates, credentials, configs and ACL.",
                       description="Generate a deployment's CA, per-role certificates, "
                       "user/password credentials, per-role Zenoh configs and the router's "
                       "access_control rules (default deny).")
    p.add_argument("dir", metavar="DIR", help="Output directory.")
    p.add_argument("--deployment", "-d", required=True, help="Deployment name.")
    p.add_argument("--roles", action="append", default=None, metavar="LIST",
                   help="Comma-separated roles: router (always included), coordinator[:NAME], "
                   "agent:ID[+ID...], client[:USER[@COORD+COORD]], monitor[:USER], "
                   "node:KIND/NAME[=TOPIC+TOPIC] (default router,coordinator,client).")
    p.add_argument("--users", action="append", default=None, metavar="LIST",
                   help="Comma-separated client users allowed to submit (same as client:USER).")
    how = p.add_mutually_exclusive_group()
    how.add_argument("--tls", action="store_true",
                     help="TLS: the router proves its identity with a certificate of the CA.")
    how.add_argument("--mtls", action="store_true",
                     help="Mutual TLS: every role also presents its own certificate (its "
                     "common name is part of the ACL subject).")
    p.add_argument("--port", type=port_number, default=None,
                   help="Router port (default 7448 with TLS, 7447 without).")
    p.add_argument("--connect", action="append", default=None, metavar="HOST[:PORT]",
                   help="Where clients reach the router (default 127.0.0.1).")
    p.add_argument("--listen", action="append", default=None, metavar="HOST[:PORT]",
                   help="Router listen address (default 0.0.0.0).")
    p.add_argument("--router-host", action="append", default=None, metavar="NAME",
                   type=router_hosts,
                   help="Comma-separated host names (RFC 1123) and IP addresses in the router "
                   "certificate (default localhost,127.0.0.1,router).")
    p.add_argument("--path-prefix", default=None, metavar="PATH",
                   help="Where DIR is seen by the processes, e.g. /etc/paracoord/security in "
                   "containers (default: DIR's absolute path).")
    p.add_argument("--days", type=_validity_days, default=365,
                   help=f"Certificate validity in days, 1 to {MAX_DAYS} (default 365).")
    p.add_argument("--force", action="store_true", help="Replace an existing bundle in DIR.")
    p.add_argument("--json", action="store_true", help="Print the manifest as JSON.")
    p.set_defaults(func=_init)

    p = sub.add_parser("check", help="Open a session with a config; say why it is refused.",
                       description="Open a Zenoh session with a configuration file and print "
                       "'ok' or the reason the router refused it (TLS alert, untrusted "
                       "certificate, user/password).")
    p.add_argument("--config", "-c", required=True, metavar="FILE", help="Zenoh config file.")
    p.add_argument("--timeout", type=positive_seconds, default=20.0, metavar="SECONDS",
                   help="Deadline, more than 0 and at most a week (default 20 s).")
    p.add_argument("--json", action="store_true", help="Print JSON.")
    p.set_defaults(func=_check)


def _run(args: argparse.Namespace) -> int:
    try:
        return int(args.func(args))
    except KeyboardInterrupt:
        print("paracoord security: interrupted", file=sys.stderr)
        return 130


def register(subparsers: Any) -> None:
    """Add ``security`` (``init``, ``check``) to the ``paracoord`` subparsers."""
    p = subparsers.add_parser("security", help="TLS, credentials and ACL of a deployment.",
                              description="Generate and check the security setup of a "
                              "deployment (TLS / mutual TLS, user/password, access control).")
    _add_arguments(p)


def main(argv: list[str] | None = None) -> int:
    """``python -m paracoord.commands.security ...``."""
    parser = argparse.ArgumentParser(prog="paracoord security",
                                     description="TLS, credentials and ACL of a deployment.")
    _add_arguments(parser)
    args = parser.parse_args(argv)
    return _run(args)


if __name__ == "__main__":
    sys.exit(main())
