"""The bus on an Eclipse Zenoh session (zenoh-python 1.x).

Rules kept here (see the Zenoh pitfalls in the design notes):

* the session is opened in the process that uses it (never inherited through
  ``fork``) and closed by :meth:`ZenohBus.close` (or ``with ZenohBus(...)``);
* every :class:`zenoh.Query` is dropped after its reply (``with query:``),
  also when the handler fails or the bus closes with queries still queued;
* handlers run on the bus's own worker threads, never on Zenoh's threads;
* a requester reads its replies, and a server's threads their queries, from a
  Zenoh FIFO channel themselves (a Python callback on a Zenoh thread costs a
  GIL hand-off; a ring channel loses the replies still queued when the query
  ends);
* multicast scouting is off unless asked for, endpoints are explicit;
* waits are interruptible by Ctrl-C (zenoh-python checks signals while a
  channel blocks), with a deadline of our own on top of Zenoh's query timeout
  (kept by :data:`~protocol.bus.base.WAIT_WATCHER` while a wait blocks), and
  end at once on :meth:`PendingReply.cancel` (a cancellation token).

Command-line flags follow the zenoh-python examples: ``--mode``,
``--connect``, ``--listen``, ``--config``, ``--no-multicast-scouting`` (plus
``--multicast-scouting`` to turn it on, and ``--cfg KEY:VALUE``).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import re
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn

from protocol.bus.base import (
    WAIT_WATCHER,
    AliveCallback,
    Bus,
    BusError,
    BusTimeoutError,
    Declaration,
    DeclarationTracker,
    Handler,
    ImmediateFailure,
    PendingReply,
    RemoteError,
    SampleCallback,
    _safe_call,
    join_threads,
)
from protocol.qos import QoS

__all__ = ["ZenohBus", "ZenohOptions", "add_zenoh_arguments", "zenoh_options_from_args"]

log = logging.getLogger("paracoord.bus.zenoh")

#: Prefix of error replies sent by our servers (anything else is Zenoh's own, e.g. "Timeout").
_ERR_PREFIX = b"paracoord-remote-error: "
#: Extra seconds our own deadline waits beyond Zenoh's query timeout.
_GRACE_S = 2.0
#: Replies of one query held until read (more than one only for a wildcard or an error).
_REPLY_CAPACITY = 64
#: Queries held for a server's threads; beyond it Zenoh's receiving thread waits.
_QUERY_CAPACITY = 4096
#: Seconds :meth:`ZenohBus.serve`'s close waits for handlers still running.
_CLOSE_WAIT_S = 5.0
#: Step of a wait shorter than the request's deadline (a full wait blocks instead).
_SHORT_POLL_S = 0.001


@dataclass
class ZenohOptions:
    """How to open a Zenoh session.

    Attributes
    ----------
    mode : str
        ``"client"`` (default: talk through a router), ``"peer"`` or ``"router"``.
    connect : list of str
        Endpoints to connect to (e.g. ``tcp/127.0.0.1:7447``).
    listen : list of str
        Endpoints to listen on.
    config_file : str or None
        A Zenoh JSON5 configuration file, applied first.
    multicast_scouting : bool
        Multicast scouting (off by default: explicit endpoints only).
    cfg : list of str
        Extra ``KEY:VALUE`` settings (VALUE is JSON5), applied last.
    """

    mode: str = "client"
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    config_file: str | None = None
    multicast_scouting: bool = False
    cfg: list[str] = field(default_factory=list)

    def to_config(self) -> Any:
        """The :class:`zenoh.Config` (raises :class:`BusError` with a clear message)."""
        import zenoh

        try:
            conf = zenoh.Config.from_file(self.config_file) if self.config_file else zenoh.Config()
        except Exception as exc:
            raise BusError(f"cannot read Zenoh config {self.config_file!r}: "
                           f"{zenoh_message(exc)}") from exc
        try:
            conf.insert_json5("mode", json.dumps(self.mode))
            if self.connect:
                conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
            if self.listen:
                conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
            conf.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
            for item in self.cfg:
                key, sep, value = item.partition(":")
                if not sep:
                    raise BusError(f"--cfg expects KEY:VALUE, got {item!r}")
                conf.insert_json5(key, value)
        except BusError:
            raise
        except Exception as exc:
            raise BusError(f"invalid Zenoh configuration: {zenoh_message(exc)}") from exc
        return conf

    def describe(self) -> str:
        where = ", ".join(self.connect or self.listen) or "no explicit endpoint"
        return f"{self.mode} ({where})"


#: Zenoh's link protocols (``<protocol>/<address>[?<metadata>][#<config>]``), and those
#: whose address is ``HOST:PORT``.
_LINK_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws", "unixsock-stream", "unixpipe",
                             "serial", "vsock"})
_HOST_PORT_PROTOCOLS = frozenset({"tcp", "udp", "tls", "quic", "ws"})
#: The source location that Zenoh's Rust errors end with (`` at /path/file.rs:615.``).
_RUST_LOCATION = re.compile(r" at \S+\.rs:\d+\.?")


def zenoh_endpoint(text: str) -> str:
    """argparse type: a Zenoh endpoint such as ``tcp/127.0.0.1:7447``.

    Checked before a session is opened, so that a mistyped endpoint is a usage error
    with one line naming it (Zenoh itself refuses it only when the session opens).
    """
    protocol, sep, rest = text.partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not sep or protocol not in _LINK_PROTOCOLS or not address:
        raise argparse.ArgumentTypeError(
            f"expected PROTOCOL/ADDRESS such as tcp/127.0.0.1:7447 (protocols: "
            f"{', '.join(sorted(_LINK_PROTOCOLS))}), got {text!r}")
    if protocol in _HOST_PORT_PROTOCOLS:
        host, colon, port = address.rpartition(":")
        if not colon or not host or not port.isdigit() or int(port) > 65535:
            raise argparse.ArgumentTypeError(
                f"expected {protocol}/HOST:PORT with a port of 0-65535, got {text!r}")
    return text


def zenoh_config_file(text: str) -> str:
    """argparse type: a Zenoh configuration file that exists, can be read and parses.

    Parameters
    ----------
    text : str
        The path given to ``--config``.

    Returns
    -------
    str
        ``text``; a file Zenoh's own parser (``zenoh.Config.from_file``) accepts, so that
        a malformed one is bad input (exit 2) rather than a failure of the session.
    """
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory, expected a Zenoh "
                                         "config file")
    if not path.exists():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"{text!r} is not a regular file")
    if not os.access(path, os.R_OK):
        raise argparse.ArgumentTypeError(f"cannot read {text!r}")
    import zenoh

    try:
        zenoh.Config.from_file(text)
    except Exception as exc:  # zenoh raises its own ZError for every parse failure
        raise argparse.ArgumentTypeError(
            f"cannot parse Zenoh config {text}: {_config_parse_error(exc)}") from exc
    return text


def _config_parse_error(exc: BaseException) -> str:
    """Zenoh's parse error of a config file as one short line, with its line and column."""
    text = zenoh_message(exc)
    # serde's errors: 'JSON error: Message { msg: "...", location: Some(Location { line: 4,
    # column: 11 }) }'.
    serde = re.search(r'msg: "(.*)", location: (?:Some\(Location \{ line: (\d+), '
                      r"column: (\d+) \}\)|None)", text)
    if serde:
        where = f"line {serde[2]}, column {serde[3]}: " if serde[2] else ""
        return where + serde[1]
    # The JSON5 parser's: '--> 1:1 | 1 | not json {{{ | ^--- | = expected ...'.
    pest = re.match(r"--> (\d+):(\d+) .*\| = (.+)$", text)
    if pest:
        return f"line {pest[1]}, column {pest[2]}: {pest[3]}"
    return text


def zenoh_message(exc: BaseException) -> str:
    """A Zenoh error as one line, without the Rust source location it carries."""
    return " ".join(_RUST_LOCATION.sub("", str(exc)).split())


def add_zenoh_arguments(parser: argparse.ArgumentParser, default_mode: str = "client",
                        modes: Sequence[str] = ("peer", "client"), *,
                        listen_help: str = "Endpoint to listen on (repeatable).",
                        connect_help: str = "Endpoint to connect to, e.g. tcp/127.0.0.1:7447 "
                        "(repeatable).",
                        config_help: str = "A Zenoh JSON5 configuration file.") -> None:
    """Add the zenoh-python examples' connection flags to ``parser`` (``--mode`` only when
    there are ``modes`` to choose from: a router has none)."""
    group = parser.add_argument_group("zenoh")
    if modes:
        group.add_argument("--mode", "-m", dest="mode", choices=list(modes),
                           default=default_mode,
                           help=f"Zenoh session mode (default {default_mode}).")
    group.add_argument("--connect", "-e", dest="connect", metavar="ENDPOINT", action="append",
                       type=zenoh_endpoint, default=None, help=connect_help)
    group.add_argument("--listen", "-l", dest="listen", metavar="ENDPOINT", action="append",
                       type=zenoh_endpoint, default=None, help=listen_help)
    group.add_argument("--config", "-c", dest="config", metavar="FILE", default=None,
                       type=zenoh_config_file, help=config_help)
    group.add_argument("--no-multicast-scouting", dest="multicast_scouting",
                       action="store_false", default=False,
                       help="Disable multicast scouting (the default here).")
    group.add_argument("--multicast-scouting", dest="multicast_scouting", action="store_true",
                       help="Enable multicast scouting.")
    group.add_argument("--cfg", dest="cfg", metavar="KEY:VALUE", action="append", default=[],
                       type=zenoh_setting, help="Extra Zenoh setting, VALUE in JSON5, e.g. "
                       "--cfg='transport/unicast/max_links:2' (repeatable).")


def zenoh_setting(text: str) -> str:
    """argparse type of ``--cfg``: ``KEY:VALUE`` with a non-empty key (Zenoh judges the
    value when the session opens)."""
    key, sep, _value = text.partition(":")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE (e.g. "
                                         f"'transport/unicast/max_links:2'), got {text!r}")
    return text


def zenoh_options_from_args(args: argparse.Namespace, default_connect: Sequence[str] = ()
                            ) -> ZenohOptions:
    """:class:`ZenohOptions` from flags added by :func:`add_zenoh_arguments`.

    ``default_connect`` applies only when neither ``--connect`` nor ``--config`` is given
    (a configuration file brings its own endpoints).
    """
    if args.connect:
        connect = list(args.connect)
    else:
        connect = [] if getattr(args, "config", None) else list(default_connect)
    return ZenohOptions(
        mode=args.mode,
        connect=connect,
        listen=list(args.listen or []),
        config_file=args.config,
        multicast_scouting=bool(args.multicast_scouting),
        cfg=list(args.cfg or []),
    )


def _qos_options(zenoh: Any, qos: QoS | None) -> dict[str, Any]:
    """Keyword arguments of Zenoh's put/get/reply/declare_publisher for ``qos``."""
    if qos is None:
        return {}
    return {
        "priority": getattr(zenoh.Priority, qos.priority.upper()),
        "congestion_control": getattr(zenoh.CongestionControl, qos.congestion.upper()),
        "express": qos.express,
    }


class _ZenohPending(PendingReply):
    """A query in flight, its replies read from a Zenoh channel.

    Why a channel and not a callback: a Python callback runs on one of Zenoh's
    threads, which must take the GIL and then hand the reply to the waiting
    thread; the waiting thread reading the channel itself (the GIL released
    while it blocks, Ctrl-C still checked by zenoh-python) took the median
    round trip on loopback from 0.86-1.45 ms to 0.49-0.64 ms in alternating
    runs of ``paracoord bench bus --skip-solve``.
    """

    def __init__(self, key: str, timeout: float, replies: Any, token: Any, closed: type) -> None:
        self.key = key
        self.timeout = timeout
        self.deadline = time.monotonic() + timeout + _GRACE_S
        self.replies = replies
        self.token = token
        self._closed_error = closed
        self.errors: list[bytes] = []

    def cancel(self) -> None:
        super().cancel()
        self._end_query()

    def _end_query(self) -> None:
        with contextlib.suppress(Exception):
            self.token.cancel()  # ends a blocked recv: the channel closes

    def _expired(self) -> bool:
        return time.monotonic() >= self.deadline

    def _timeout(self) -> BusTimeoutError:
        return BusTimeoutError(f"no reply from {self.key!r} within {self.timeout:g} s")

    def result(self) -> bytes:
        reply = self.poll(math.inf)
        assert reply is not None  # an unbounded poll returns a reply or raises
        return reply

    def poll(self, timeout: float) -> bytes | None:
        end = time.monotonic() + max(0.0, timeout)
        while True:
            self._raise_if_cancelled(self.key)
            now = time.monotonic()
            if now >= self.deadline:
                raise self._timeout()
            try:
                # A wait to the deadline blocks: Zenoh's query timeout closes the channel,
                # and should it not, the watcher does at our deadline. A shorter wait
                # looks at the channel every millisecond.
                if end >= self.deadline:
                    with WAIT_WATCHER.watching(self._expired, self._end_query):
                        reply = self.replies.recv()
                else:
                    reply = self.replies.try_recv()
            except self._closed_error:
                self._raise_if_cancelled(self.key)
                if self._expired():
                    raise self._timeout() from None
                self._finished()
            if reply is None:
                if now >= end:
                    return None
                time.sleep(min(_SHORT_POLL_S, max(0.0, end - now)))
                continue
            data = self._ok_payload(reply)
            if data is not None:
                return data

    def _ok_payload(self, reply: Any) -> bytes | None:
        try:
            ok = reply.ok
            if ok is not None:
                return ok.payload.to_bytes()
            err = reply.err
            self.errors.append(err.payload.to_bytes() if err is not None else b"")
        except Exception as exc:
            self.errors.append(str(exc).encode())
        return None

    def _finished(self) -> NoReturn:
        """The query ended without an ok reply."""
        remote = [e for e in self.errors if e.startswith(_ERR_PREFIX)]
        if remote:
            raise RemoteError(remote[0][len(_ERR_PREFIX):].decode("utf-8", "replace"))
        detail = self.errors[0].decode("utf-8", "replace") if self.errors else "no reply"
        raise BusTimeoutError(f"no reply from {self.key!r} ({detail})")


class ZenohBus(DeclarationTracker, Bus):
    """:class:`~protocol.bus.base.Bus` on a Zenoh session.

    Parameters
    ----------
    options : ZenohOptions
        How to open the session (the default connects as a client to nothing:
        pass ``connect`` endpoints).

    Raises
    ------
    BusError
        If the session cannot be opened (e.g. no router at the endpoints).
    """

    def __init__(self, options: ZenohOptions | None = None) -> None:
        import zenoh

        self.options = options or ZenohOptions()
        self._zenoh = zenoh
        conf = self.options.to_config()
        try:
            self._session = zenoh.open(conf)
        except Exception as exc:
            raise BusError(f"cannot open a Zenoh session as {self.options.describe()}: "
                           f"{zenoh_message(exc)}") from exc
        self._init_tracking()
        self._publishers: dict[tuple[str, QoS | None], Any] = {}

    @property
    def session(self) -> Any:
        """The underlying :class:`zenoh.Session`."""
        return self._session

    # -- request/reply ------------------------------------------------------------

    def serve(self, key: str, handler: Handler, workers: int = 1,
              qos: QoS | None = None) -> Declaration:
        self._check_open()
        zenoh = self._zenoh
        wildcard = "*" in key
        # A reply travels with its query's priority and congestion control (Zenoh >= 1.1
        # ignores them on Query.reply); only express is the reply's own.
        reply_options = {"express": qos.express} if qos is not None else {}

        def run(query: Any) -> None:
            with query:
                reply_key = str(query.key_expr) if wildcard else key
                try:
                    payload = query.payload
                    data = payload.to_bytes() if payload is not None else b""
                    out = handler(data)
                except Exception as exc:
                    log.warning("handler of %s failed: %s", key, exc)
                    with contextlib.suppress(Exception):
                        query.reply_err(_ERR_PREFIX + f"{type(exc).__name__}: {exc}".encode())
                    return
                try:
                    query.reply(reply_key, bytes(out), **reply_options)
                except Exception as exc:  # the session closed meanwhile
                    log.debug("reply on %s failed: %s", key, exc)

        try:
            # Our threads read the queries from a Zenoh FIFO channel themselves, as a
            # requester reads its replies: a Python callback on Zenoh's thread would take
            # the GIL only to hand the query over to a worker.
            queryable = self._session.declare_queryable(
                key, zenoh.handlers.FifoChannel(_QUERY_CAPACITY), complete=True)
        except Exception as exc:
            raise BusError(f"cannot serve {key!r}: {exc}") from exc
        # Readers block on the channel's handler, not on the queryable: a thread blocked in
        # Queryable.recv holds it borrowed, and undeclare from another thread would fail.
        channel = queryable.handler
        stopping = threading.Event()

        def loop() -> None:
            while True:
                try:
                    query = channel.recv()
                except zenoh.ZError:  # undeclared: the channel is closed and empty
                    return
                if stopping.is_set():
                    with contextlib.suppress(Exception):
                        query.drop()
                    continue
                _safe_call(run, query)

        readers = [threading.Thread(target=loop, name=f"serve-{key}-{i}", daemon=True)
                   for i in range(max(1, workers))]
        for reader in readers:
            reader.start()

        def close() -> None:
            stopping.set()
            with contextlib.suppress(Exception):
                queryable.undeclare()
            join_threads(readers, _CLOSE_WAIT_S)

        return self._track(Declaration(close))

    def request_async(self, key: str, payload: bytes, timeout: float,
                      qos: QoS | None = None) -> PendingReply:
        if self._closed:
            return ImmediateFailure(BusError("bus is closed"))
        zenoh = self._zenoh
        token = zenoh.CancellationToken()
        try:
            # A FIFO: a ring channel drops the replies still queued once the query ends.
            # Zenoh's thread would block only on more unread replies than it holds.
            replies = self._session.get(
                key,
                zenoh.handlers.FifoChannel(_REPLY_CAPACITY),
                payload=bytes(payload),
                timeout=float(timeout),
                consolidation=zenoh.ConsolidationMode.NONE,
                cancellation_token=token,
                **_qos_options(zenoh, qos),
            )
        except Exception as exc:
            return ImmediateFailure(BusError(f"cannot send a request to {key!r}: {exc}"))
        return _ZenohPending(key, timeout, replies, token, zenoh.ZError)

    # -- publish/subscribe ------------------------------------------------------------

    def publish(self, key: str, payload: bytes, qos: QoS | None = None) -> None:
        self._check_open()
        with self._lock:
            pub = self._publishers.get((key, qos))
            if pub is None:
                pub = self._session.declare_publisher(key, **_qos_options(self._zenoh, qos))
                self._publishers[(key, qos)] = pub
        try:
            pub.put(bytes(payload))
        except Exception as exc:
            raise BusError(f"cannot publish on {key!r}: {exc}") from exc

    def subscribe(self, key: str, callback: SampleCallback) -> Declaration:
        self._check_open()

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.payload.to_bytes())

        try:
            sub = self._session.declare_subscriber(key, self._zenoh.handlers.Callback(on_sample))
        except Exception as exc:
            raise BusError(f"cannot subscribe to {key!r}: {exc}") from exc

        def close() -> None:
            with contextlib.suppress(Exception):
                sub.undeclare()

        return self._track(Declaration(close))

    # -- liveliness ---------------------------------------------------------------------

    def declare_alive(self, key: str) -> Declaration:
        self._check_open()
        try:
            token = self._session.liveliness().declare_token(key)
        except Exception as exc:
            raise BusError(f"cannot declare liveliness token {key!r}: {exc}") from exc

        def close() -> None:
            with contextlib.suppress(Exception):
                token.undeclare()

        return self._track(Declaration(close))

    def alive(self, prefix: str, timeout: float = 1.0) -> set[str]:
        self._check_open()
        found: set[str] = set()
        done = threading.Event()

        def on_reply(reply: Any) -> None:
            ok = reply.ok
            if ok is not None:
                found.add(str(ok.key_expr))

        expr = prefix.rstrip("/") + "/**"
        try:
            self._session.liveliness().get(
                expr, self._zenoh.handlers.Callback(on_reply, done.set), timeout=float(timeout))
        except Exception as exc:
            raise BusError(f"liveliness query {expr!r} failed: {exc}") from exc
        deadline = time.monotonic() + timeout + _GRACE_S
        while not done.wait(0.1):
            if time.monotonic() > deadline:
                break
        return set(found)

    def watch_alive(self, prefix: str, callback: AliveCallback) -> Declaration:
        self._check_open()
        zenoh = self._zenoh

        def on_sample(sample: Any) -> None:
            _safe_call(callback, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        expr = prefix.rstrip("/") + "/**"
        try:
            sub = self._session.liveliness().declare_subscriber(
                expr, zenoh.handlers.Callback(on_sample), history=True)
        except Exception as exc:
            raise BusError(f"cannot watch liveliness {expr!r}: {exc}") from exc

        def close() -> None:
            with contextlib.suppress(Exception):
                sub.undeclare()

        return self._track(Declaration(close))

    # -- lifetime -------------------------------------------------------------------------

    def close(self) -> None:
        if not self._release_all():
            return
        with self._lock:
            pubs, self._publishers = list(self._publishers.values()), {}
        for pub in pubs:
            with contextlib.suppress(Exception):
                pub.undeclare()
        with contextlib.suppress(Exception):
            self._session.close()
