"""The bus interface: bytes in, bytes out, deadlines enforced, no numerics.

Three patterns, served by every implementation
(:class:`~protocol.bus.inprocess.InProcessBus`, :class:`~protocol.bus.zenoh_bus.ZenohBus`,
and wrappers such as :class:`~protocol.bus.faults.FaultyBus`):

request/reply
    :meth:`Bus.serve` runs ``handler(payload) -> reply`` on worker threads (never on
    the transport's own threads); :meth:`Bus.request` / :meth:`Bus.request_async`
    send one request and wait at most ``timeout`` seconds for the first reply.
    A request that gets no reply raises :class:`BusTimeoutError` (also when nobody
    serves the key: some transports cannot tell the two apart). Retrying is
    the caller's business, with the *same* request id inside the payload, so
    that servers can answer a repeat from :class:`ReplyCache`.
publish/subscribe
    :meth:`Bus.publish` / :meth:`Bus.subscribe`: bytes only. Typed, stamped
    periodic samples (staleness measured from the sample's own time) are built
    on top by :mod:`protocol.samples` and :mod:`runtime.node`.
liveliness
    :meth:`Bus.declare_alive` holds a token while the declaring process (or
    bus) lives; :meth:`Bus.alive` lists the live tokens under a prefix and
    :meth:`Bus.watch_alive` reports appearances and disappearances.

Every publication, request and reply may name a traffic class of
:mod:`protocol.qos` (priority, congestion control, express); ``None`` leaves
the transport's defaults.
"""

from __future__ import annotations

import contextlib
import itertools
import logging
import queue
import threading
import time
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from typing import Any

from protocol.qos import QoS

__all__ = [
    "WAIT_WATCHER",
    "Bus",
    "BusError",
    "BusTimeoutError",
    "Declaration",
    "PendingReply",
    "RemoteError",
    "ReplyCache",
    "RequestCancelledError",
    "WaitWatcher",
    "WorkerPool",
]

log = logging.getLogger("paracoord.bus")

Handler = Callable[[bytes], bytes]
SampleCallback = Callable[[str, bytes], None]
AliveCallback = Callable[[str, bool], None]


class BusError(RuntimeError):
    """A bus operation failed (connection, session closed, remote failure)."""


class BusTimeoutError(BusError):
    """No reply arrived within the deadline (or no server answers the key)."""


class RemoteError(BusError):
    """The server's handler raised instead of replying."""


class RequestCancelledError(BusTimeoutError):
    """The wait for a reply was ended by :meth:`PendingReply.cancel` (e.g. its server is gone)."""


class Declaration:
    """Handle of something declared on a bus; :meth:`close` undeclares it (idempotent)."""

    def __init__(self, close: Callable[[], None] | None = None) -> None:
        self._close = close
        self._lock = threading.Lock()

    def close(self) -> None:
        with self._lock:
            fn, self._close = self._close, None
        if fn is not None:
            fn()

    def __enter__(self) -> Declaration:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def close_all(decls: list[Declaration]) -> None:
    """Close declarations newest first; a failing close is logged, never raised."""
    for decl in reversed(decls):
        try:
            decl.close()
        except Exception as exc:  # closing must go on for the others
            logging.getLogger(__name__).debug("close failed: %s", exc)


class DeclarationTracker:
    """What every bus implementation keeps: its open declarations, closed in reverse on close.

    Subclasses call :meth:`_init_tracking` in ``__init__``, register every
    declaration with :meth:`_track`, and release them with :meth:`_release_all`.
    """

    def _init_tracking(self) -> None:
        self._lock = threading.Lock()
        self._closed = False
        self._decls: list[Declaration] = []

    def _track(self, decl: Declaration) -> Declaration:
        with self._lock:
            if self._closed:
                decl.close()
                raise BusError("bus is closed")
            self._decls.append(decl)
        return decl

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("bus is closed")

    def _release_all(self) -> bool:
        """Mark closed and close every declaration; False if it was closed already."""
        with self._lock:
            if self._closed:
                return False
            self._closed = True
            decls, self._decls = self._decls, []
        for decl in reversed(decls):
            decl.close()
        return True


class PendingReply(ABC):
    """A request in flight."""

    _cancelled = False

    @abstractmethod
    def poll(self, timeout: float) -> bytes | None:
        """Wait at most ``timeout`` seconds for the reply; ``None`` if it has not come yet.

        Raises
        ------
        BusTimeoutError
            If the request's own deadline passed without a reply.
        RemoteError
            If the server's handler failed.
        """

    def result(self) -> bytes:
        """Wait for the reply (until the request's deadline).

        Raises
        ------
        BusTimeoutError
            If no reply arrived within the request's timeout.
        RemoteError
            If the server's handler failed.
        """
        while True:
            reply = self.poll(_RESULT_POLL_S)
            if reply is not None:
                return reply

    def cancel(self) -> None:
        """Stop waiting: a wait in progress or to come raises :class:`RequestCancelledError`.

        Called from another thread (e.g. when the server's liveliness token
        vanished). A reply that arrives afterwards is ignored.
        """
        self._cancelled = True

    def _raise_if_cancelled(self, key: str) -> None:
        if self._cancelled:
            raise RequestCancelledError(f"the wait for a reply from {key!r} was cancelled")


#: How often :meth:`PendingReply.result` looks at a cancel while it waits by polling.
_RESULT_POLL_S = 0.05


class WaitWatcher:
    """One daemon thread that ends blocked waits from outside.

    A wait that blocks on its reply (cheaper than waking up to poll) registers a
    ``check`` and an ``end`` with :meth:`watching`; every :data:`WATCH_PERIOD_S`
    the thread calls ``end()`` for every registered wait whose ``check()`` is
    true (its deadline passed, its server is known to be gone).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._waits: dict[int, tuple[Callable[[], bool], Callable[[], None]]] = {}
        self._ids = itertools.count()
        self._thread: threading.Thread | None = None

    @contextlib.contextmanager
    def watching(self, check: Callable[[], bool], end: Callable[[], None]) -> Iterator[None]:
        """Watch ``check`` for the duration of the ``with`` block."""
        with self._cond:
            wait_id = next(self._ids)
            self._waits[wait_id] = (check, end)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._run, name="wait-watcher",
                                                daemon=True)
                self._thread.start()
            self._cond.notify()
        try:
            yield
        finally:
            with self._cond:
                self._waits.pop(wait_id, None)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._waits:
                    self._cond.wait()
                waits = list(self._waits.values())
            for check, end in waits:
                try:
                    if check():
                        end()
                except Exception as exc:  # a faulty check must not stop the others
                    log.debug("wait check failed: %s", exc)
            time.sleep(WATCH_PERIOD_S)


#: How often :class:`WaitWatcher` looks at the waits it watches.
WATCH_PERIOD_S = 0.05
#: The process's one :class:`WaitWatcher`.
WAIT_WATCHER = WaitWatcher()


class FuturePending(PendingReply):
    """:class:`PendingReply` backed by a :class:`concurrent.futures.Future` and a deadline."""

    def __init__(self, future: Future, deadline: float, key: str) -> None:
        self._future = future
        self._deadline = deadline
        self._key = key

    def poll(self, timeout: float) -> bytes | None:
        self._raise_if_cancelled(self._key)
        remaining = self._deadline - time.monotonic()
        if remaining <= 0:
            if self._future.done():
                return self._future.result(timeout=0)
            raise BusTimeoutError(f"no reply from {self._key!r} within the timeout")
        try:
            return self._future.result(timeout=max(0.0, min(remaining, timeout)))
        except TimeoutError:
            return None


class ImmediateFailure(PendingReply):
    """A request that failed before it was sent."""

    def __init__(self, error: BusError) -> None:
        self._error = error

    def poll(self, timeout: float) -> bytes | None:
        raise self._error


class Bus(ABC):
    """Abstract bus: request/reply, publish/subscribe and liveliness over byte payloads."""

    # -- request/reply ----------------------------------------------------------

    @abstractmethod
    def serve(self, key: str, handler: Handler, workers: int = 1,
              qos: QoS | None = None) -> Declaration:
        """Answer requests on ``key`` with ``handler(payload) -> reply``.

        Parameters
        ----------
        key : str
            Concrete key expression.
        handler : callable
            Runs on one of ``workers`` threads owned by the bus; requests on one
            key are handled in arrival order when ``workers == 1``. An exception
            becomes a :class:`RemoteError` at the requester.
        workers : int
            Worker threads for this key.
        qos : QoS, optional
            Traffic class of the replies.
        """

    @abstractmethod
    def request_async(self, key: str, payload: bytes, timeout: float,
                      qos: QoS | None = None) -> PendingReply:
        """Send a request without waiting; :meth:`PendingReply.result` waits."""

    def request(self, key: str, payload: bytes, timeout: float,
                qos: QoS | None = None) -> bytes:
        """Send a request and wait at most ``timeout`` seconds for the reply."""
        return self.request_async(key, payload, timeout, qos).result()

    # -- publish/subscribe --------------------------------------------------------

    @abstractmethod
    def publish(self, key: str, payload: bytes, qos: QoS | None = None) -> None:
        """Publish one sample on ``key`` (fire and forget) in traffic class ``qos``."""

    @abstractmethod
    def subscribe(self, key: str, callback: SampleCallback) -> Declaration:
        """Call ``callback(key, payload)`` for every sample matching ``key`` (wildcards allowed).

        Callbacks run on bus threads and must return quickly.
        """

    # -- liveliness ---------------------------------------------------------------

    @abstractmethod
    def declare_alive(self, key: str) -> Declaration:
        """Declare a liveliness token on ``key`` until the declaration is closed."""

    @abstractmethod
    def alive(self, prefix: str, timeout: float = 1.0) -> set[str]:
        """Keys of the live tokens equal to ``prefix`` or under ``prefix/``."""

    @abstractmethod
    def watch_alive(self, prefix: str, callback: AliveCallback) -> Declaration:
        """Call ``callback(key, alive)`` when a token under ``prefix`` appears or vanishes.

        Tokens already alive are reported once at declaration.
        """

    # -- lifetime -------------------------------------------------------------------

    def close(self) -> None:  # noqa: B027 - optional hook
        """Undeclare everything and release the connection (idempotent)."""

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _safe_call(fn: Callable[..., Any], *args: Any) -> None:
    try:
        fn(*args)
    except Exception:  # a user callback must never kill a bus thread
        log.exception("bus callback failed")


def join_threads(threads: list[threading.Thread], timeout: float) -> None:
    """Join ``threads`` within ``timeout`` seconds in all, skipping the calling thread (a
    handler that closes its own server or pool)."""
    current = threading.current_thread()
    deadline = time.monotonic() + timeout
    for t in threads:
        if t is not current:
            t.join(max(0.0, deadline - time.monotonic()))


class WorkerPool:
    """Worker threads that process queued items; unprocessed items are discarded on close.

    Parameters
    ----------
    name : str
        Thread name prefix.
    workers : int
        Number of threads.
    run : callable
        ``run(item)`` for every submitted item.
    discard : callable, optional
        ``discard(item)`` for items still queued at :meth:`close` (e.g. drop a query).
    """

    _STOP = object()

    def __init__(self, name: str, workers: int, run: Callable[[Any], None],
                 discard: Callable[[Any], None] | None = None) -> None:
        self._queue: queue.Queue = queue.Queue()
        self._run = run
        self._discard = discard
        self._closed = False
        self._lock = threading.Lock()
        self._threads = [
            threading.Thread(target=self._loop, name=f"{name}-{i}", daemon=True)
            for i in range(max(1, workers))
        ]
        for t in self._threads:
            t.start()

    def submit(self, item: Any) -> None:
        with self._lock:
            if not self._closed:
                self._queue.put(item)
                return
        if self._discard is not None:
            _safe_call(self._discard, item)

    def _loop(self) -> None:
        while True:
            item = self._queue.get()
            if item is self._STOP:
                return
            _safe_call(self._run, item)

    def close(self, timeout: float = 5.0) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
        leftovers = []
        while True:
            try:
                leftovers.append(self._queue.get_nowait())
            except queue.Empty:
                break
        for _ in self._threads:
            self._queue.put(self._STOP)
        for item in leftovers:
            if item is not self._STOP and self._discard is not None:
                _safe_call(self._discard, item)
        join_threads(self._threads, timeout)


class ReplyCache:
    """Idempotency by request id: recent replies, and in-flight requests waited for.

    ``run(request_id, compute)`` returns the cached reply of a repeated id; a
    repeat that arrives while the first is still being computed waits for it
    instead of computing again.

    Parameters
    ----------
    capacity : int
        Replies remembered (least recently used are forgotten first).
    """

    def __init__(self, capacity: int = 256) -> None:
        self.capacity = capacity
        self._done: OrderedDict[str, bytes] = OrderedDict()
        self._inflight: dict[str, threading.Event] = {}
        self._lock = threading.Lock()
        self.hits = 0

    def run(self, request_id: str, compute: Callable[[], bytes]) -> bytes:
        while True:
            with self._lock:
                if request_id in self._done:
                    self._done.move_to_end(request_id)
                    self.hits += 1
                    return self._done[request_id]
                event = self._inflight.get(request_id)
                if event is None:
                    event = threading.Event()
                    self._inflight[request_id] = event
                    break
            event.wait()
            # The owner finished (stored its reply) or failed (nothing stored): look again.
            with self._lock:
                if request_id not in self._done and request_id not in self._inflight:
                    # the owner raised; compute ourselves
                    self._inflight[request_id] = event = threading.Event()
                    break
        reply: bytes | None = None
        try:
            reply = compute()
            return reply
        finally:
            with self._lock:
                if reply is not None:
                    self._done[request_id] = reply
                    while len(self._done) > self.capacity:
                        self._done.popitem(last=False)
                self._inflight.pop(request_id, None)
            event.set()

    def clear(self) -> None:
        with self._lock:
            self._done.clear()
