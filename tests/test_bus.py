"""InProcessBus and ZenohBus (on loopback) behave the same: request/reply, pub/sub, liveliness."""

from __future__ import annotations

import threading
import time

import pytest

from protocol.bus import (
    BusError,
    BusTimeoutError,
    InProcessBus,
    RemoteError,
    ReplyCache,
    RequestCancelledError,
)
from tests.bus_helpers import unique

pytestmark = pytest.mark.timeout(60)


@pytest.fixture(scope="module")
def router():
    from paracoord.router import EmbeddedRouter

    with EmbeddedRouter() as r:
        yield r


@pytest.fixture(params=["inprocess", "zenoh"])
def buses(request):
    """Two sessions on one network: (server side, client side)."""
    if request.param == "inprocess":
        a = InProcessBus()
        b = a.session()
    else:
        from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions

        endpoint = request.getfixturevalue("router").endpoint
        a = ZenohBus(ZenohOptions(mode="client", connect=[endpoint]))
        b = ZenohBus(ZenohOptions(mode="client", connect=[endpoint]))
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def _wait(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def _serve_ready(server, client, key, handler, workers=1):
    decl = server.serve(key, handler, workers)
    # A fresh queryable may need a moment to be routed: retry the first request.
    assert _wait(lambda: _try(client, key)), "server never became reachable"
    return decl


def _try(client, key):
    try:
        client.request(key, b"ping", 1.0)
        return True
    except BusTimeoutError:
        return False


def test_request_reply(buses):
    server, client = buses
    key = f"paracoord/{unique()}/agent/a/solve"
    _serve_ready(server, client, key, lambda p: p.upper() + b"!")
    assert client.request(key, b"abc", 5.0) == b"ABC!"
    big = bytes(range(256)) * 4000  # ~1 MB both ways
    assert client.request(key, big, 10.0) == big.upper() + b"!"
    pending = [client.request_async(key, f"m{i}".encode(), 5.0) for i in range(20)]
    assert [p.result() for p in pending] == [f"M{i}!".encode() for i in range(20)]


def test_no_server_is_a_fast_timeout(buses):
    _server, client = buses
    t0 = time.monotonic()
    with pytest.raises(BusTimeoutError):
        client.request(f"paracoord/{unique()}/agent/none/solve", b"x", 3.0)
    assert time.monotonic() - t0 < 3.0 + 2.5


def test_slow_server_times_out(buses):
    server, client = buses
    key = f"paracoord/{unique()}/slow"
    release = threading.Event()

    def handler(p):
        if p != b"ping":
            release.wait(5.0)
        return p

    _serve_ready(server, client, key, handler)
    t0 = time.monotonic()
    with pytest.raises(BusTimeoutError):
        client.request(key, b"slow", 0.3)
    assert time.monotonic() - t0 < 3.0
    release.set()


def _held_server(server, client, key):
    """A server that holds every request but pings until the returned event is set."""
    release = threading.Event()

    def handler(p):
        if p != b"ping":
            release.wait(10.0)
        return p

    _serve_ready(server, client, key, handler, workers=2)
    return release


def test_short_polls_return_nothing_then_the_reply(buses):
    server, client = buses
    key = f"paracoord/{unique()}/held"
    release = _held_server(server, client, key)
    pending = client.request_async(key, b"held", 10.0)
    t0 = time.monotonic()
    assert pending.poll(0.05) is None
    assert pending.poll(0.0) is None
    assert time.monotonic() - t0 < 2.0
    release.set()
    assert pending.result() == b"held"


def test_cancel_ends_a_blocked_wait_at_once(buses):
    server, client = buses
    key = f"paracoord/{unique()}/held"
    release = _held_server(server, client, key)
    pending = client.request_async(key, b"held", 10.0)
    timer = threading.Timer(0.2, pending.cancel)
    timer.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(RequestCancelledError):
            pending.result()
        assert time.monotonic() - t0 < 2.0  # not the request's 10 s
        with pytest.raises(RequestCancelledError):
            pending.poll(1.0)
    finally:
        timer.cancel()
        release.set()


def test_a_blocked_wait_ends_at_its_own_deadline(buses, monkeypatch):
    server, client = buses
    key = f"paracoord/{unique()}/held"
    release = _held_server(server, client, key)
    timeout = 0.4
    if not isinstance(client, InProcessBus):
        from protocol.bus import zenoh_bus

        # Our deadline 0.4 s after the request, Zenoh's own query timeout 4.6 s later:
        # the wait must not rely on Zenoh to end it.
        monkeypatch.setattr(zenoh_bus, "_GRACE_S", -4.6)
        timeout = 5.0
    t0 = time.monotonic()
    try:
        with pytest.raises(BusTimeoutError, match="within"):
            client.request_async(key, b"held", timeout).result()
        assert time.monotonic() - t0 < 2.0
    finally:
        release.set()


def test_a_lost_server_ends_the_wait_of_a_request_with_retries(buses):
    from coordinator.bus_transport import RetryPolicy, ServerLostError, request_with_retries

    server, client = buses
    key = f"paracoord/{unique()}/held"
    release = _held_server(server, client, key)
    start = time.monotonic()

    def lost():
        return "token gone" if time.monotonic() - start > 0.3 else None

    try:
        with pytest.raises(ServerLostError, match="token gone"):
            request_with_retries(client, key, b"held", RetryPolicy(timeout_s=10.0, retries=2),
                                 lost=lost)
        assert time.monotonic() - start < 3.0  # not 3 attempts of 10 s
    finally:
        release.set()


def test_workers_serve_requests_at_the_same_time(buses):
    server, client = buses
    key = f"paracoord/{unique()}/agent/a/solve"
    both = threading.Barrier(2, timeout=5.0)

    def handler(payload: bytes) -> bytes:
        if payload != b"ping":
            both.wait()  # returns only once a second worker has the other request
        return payload

    _serve_ready(server, client, key, handler, workers=2)
    pending = [client.request_async(key, f"r{i}".encode(), 10.0) for i in range(2)]
    assert sorted(p.result() for p in pending) == [b"r0", b"r1"]


def test_closing_a_server_drops_its_queued_requests(buses):
    server, client = buses
    key = f"paracoord/{unique()}/agent/a/solve"
    started, release = threading.Event(), threading.Event()

    def handler(payload: bytes) -> bytes:
        if payload == b"first":
            started.set()
            release.wait(10.0)
        return payload

    decl = _serve_ready(server, client, key, handler)
    first = client.request_async(key, b"first", 30.0)
    assert started.wait(5.0)
    queued = [client.request_async(key, f"q{i}".encode(), 30.0) for i in range(3)]
    time.sleep(0.2)  # the queued requests reach the server
    threading.Timer(0.3, release.set).start()
    decl.close()  # waits for the running handler, drops what is queued
    assert first.result() == b"first"
    t0 = time.monotonic()
    for pending in queued:
        with pytest.raises(BusError):
            pending.result()
    assert time.monotonic() - t0 < 5.0, "queued requests waited for their timeout"


def test_handler_error_is_remote_error(buses):
    server, client = buses
    key = f"paracoord/{unique()}/err"

    def handler(p):
        if p == b"ping":
            return b"pong"
        raise ValueError("bad input")

    _serve_ready(server, client, key, handler)
    with pytest.raises(RemoteError, match="bad input"):
        client.request(key, b"x", 5.0)
    assert client.request(key, b"ping", 5.0) == b"pong"  # server still serves


def test_publish_subscribe(buses):
    server, client = buses
    base = f"paracoord/{unique()}/topic"
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def on(key, payload):
        with lock:
            got.append((key, payload))

    sub = client.subscribe(f"{base}/*/state", on)
    time.sleep(0.3)  # let the subscription propagate
    for i in range(5):
        server.publish(f"{base}/uav{i % 2}/state", f"s{i}".encode())
    server.publish(f"{base}/uav0/other", b"ignored")
    assert _wait(lambda: len(got) >= 5)
    time.sleep(0.1)
    with lock:
        assert sorted(got) == sorted((f"{base}/uav{i % 2}/state", f"s{i}".encode())
                                     for i in range(5))
    sub.close()


def test_liveliness(buses):
    server, client = buses
    prefix = f"paracoord/{unique()}/alive/agent"
    events: list[tuple[str, bool]] = []
    watch = client.watch_alive(prefix, lambda k, alive: events.append((k, alive)))
    t1 = server.declare_alive(f"{prefix}/a0")
    t2 = server.declare_alive(f"{prefix}/a1")
    assert _wait(lambda: client.alive(prefix, 0.5) == {f"{prefix}/a0", f"{prefix}/a1"})
    assert _wait(lambda: {(f"{prefix}/a0", True), (f"{prefix}/a1", True)} <= set(events))
    t1.close()
    assert _wait(lambda: client.alive(prefix, 0.5) == {f"{prefix}/a1"})
    assert _wait(lambda: (f"{prefix}/a0", False) in events)
    t2.close()
    assert _wait(lambda: client.alive(prefix, 0.5) == set())
    watch.close()


def test_tokens_vanish_with_their_session(buses):
    server, client = buses
    prefix = f"paracoord/{unique()}/alive"
    server.declare_alive(f"{prefix}/x")
    assert _wait(lambda: client.alive(prefix, 0.5) == {f"{prefix}/x"})
    server.close()
    assert _wait(lambda: client.alive(prefix, 0.5) == set())
    with pytest.raises(BusError):
        server.publish(f"{prefix}/y", b"1")


def test_latest_samples_track_age_by_sample_time(buses):
    """A periodic node publishes stamped samples; the watcher's ages come from their stamps."""
    from protocol.samples import Sample, Vector, encode_sample
    from runtime.clock import WallClock
    from runtime.examples import SignalSource
    from runtime.host import NodeHost
    from runtime.latest import LatestSamples
    from runtime.wallclock import WallClockRunner

    server, client = buses
    deployment = unique("latest")
    node = SignalSource(period_s=0.05, seed=1)
    key = node.outputs["signal"].key(deployment)
    latest = LatestSamples(client, key, Vector)
    time.sleep(0.3)
    runner = WallClockRunner([NodeHost(node, server, deployment, WallClock())]).start()
    try:
        first = latest.wait(key, 5.0)
        assert first is not None and first.source == "signal"
        newer = latest.wait(key, 5.0, after_seq=first.seq + 3)
        assert newer is not None and newer.t > first.t
        assert 0 <= latest.age(key) < 0.5
    finally:
        runner.close()
    time.sleep(0.4)
    assert latest.age(key) > 0.35  # measured from the sample's own time, not from arrival
    # A sample stamped one hour ago is one hour old on arrival.
    old = Sample(topic="demo/signal", source="replay", seq=0, t=time.time() - 3600.0,
                 period_s=1.0, value=Vector(values=[1.0]))
    other = key.replace("/signal", "/replayed")
    latest_old = LatestSamples(client, other, Vector)
    time.sleep(0.3)
    server.publish(other, encode_sample(old))
    assert _wait(lambda: latest_old.get(other) is not None, 3.0)
    assert 3590 < latest_old.age(other) < 3700
    latest.close()
    latest_old.close()


def test_latest_samples_reject_wrong_types():
    from protocol.samples import Sample, Vector, encode_sample
    from protocol.status import Heartbeat
    from runtime.latest import LatestSamples

    bus = InProcessBus()
    latest = LatestSamples(bus, "t/*", Vector)
    bus.publish("t/a", b"not msgpack")
    hb = Heartbeat(kind="node", id="x", pid=1, host="h", uptime_s=0.0)
    bus.publish("t/a", encode_sample(Sample("x", "x", 0, 0.0, 1.0, hb)))
    bus.publish("t/a", encode_sample(Sample("x", "x", 1, 0.0, 1.0, Vector(values=[7.0]))))
    got = latest.get("t/a")
    assert got is not None and float(got.value.values[0]) == 7.0 and latest.rejected == 2
    bus.close()


def test_reply_cache_runs_once_per_request_id():
    cache = ReplyCache(capacity=2)
    calls = []
    gate = threading.Event()

    def compute():
        calls.append(1)
        gate.wait(2.0)
        return b"r"

    threads = [threading.Thread(target=lambda: cache.run("id1", compute)) for _ in range(5)]
    for t in threads:
        t.start()
    time.sleep(0.2)
    gate.set()
    for t in threads:
        t.join()
    assert len(calls) == 1 and cache.hits == 4
    assert cache.run("id1", lambda: b"other") == b"r"
    cache.run("id2", lambda: b"2")
    cache.run("id3", lambda: b"3")
    assert cache.run("id1", lambda: b"new") == b"new"  # evicted (capacity 2)


def test_reply_cache_retries_after_a_failed_owner():
    cache = ReplyCache()

    def boom():
        raise RuntimeError("x")

    with pytest.raises(RuntimeError):
        cache.run("a", boom)
    assert cache.run("a", lambda: b"ok") == b"ok"


def test_zenoh_publishers_carry_the_traffic_class(router):
    import zenoh

    from protocol.bus.zenoh_bus import ZenohBus, ZenohOptions
    from protocol.qos import QOS_CLASSES, SETPOINT, TELEMETRY

    with ZenohBus(ZenohOptions(mode="client", connect=[router.endpoint])) as bus:
        key = f"paracoord/{unique()}/topic/x"
        for qos in QOS_CLASSES.values():
            bus.publish(key, b"1", qos)
        pubs = bus._publishers
        assert pubs[(key, SETPOINT)].priority == zenoh.Priority.REAL_TIME
        assert pubs[(key, SETPOINT)].congestion_control == zenoh.CongestionControl.DROP
        assert pubs[(key, TELEMETRY)].priority == zenoh.Priority.DATA_LOW
        assert pubs[(key, QOS_CLASSES["SOLVE"])].congestion_control == \
            zenoh.CongestionControl.BLOCK
