"""Transports: in-process delivery, Zenoh through a router, the outbox's counted drops."""

import threading
import time

import pytest

from services.config import TransportConfig
from services.transport import (
    InProcessHub,
    InProcessTransport,
    Outbox,
    Transport,
    ZenohTransport,
    open_zenoh,
    zenoh_config,
)

zenoh = pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")


def wait_until(predicate, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def test_in_process_delivers_in_order_by_channel_and_run():
    hub = InProcessHub()
    a, b, other = (InProcessTransport(r, hub) for r in ("run", "run", "other"))
    got, other_got, weights = [], [], []
    b.subscribe("transitions", lambda src, p: got.append((src, p)))
    other.subscribe("transitions", lambda src, p: other_got.append(p))
    b.subscribe_weights(weights.append)
    a.put("transitions", "actor0", b"1")
    a.put("episodes", "actor0", b"not transitions")
    a.put("transitions", "actor1", b"2")
    assert got == [("actor0", b"1"), ("actor1", b"2")]
    assert other_got == []
    assert b.fetch_weights(0.1) is None
    a.publish_weights(b"w0")
    assert weights == [b"w0"] and b.fetch_weights(0.1) == b"w0"
    assert other.fetch_weights(0.1) is None
    with pytest.raises(ValueError, match="unknown channel"):
        a.put("weights", "x", b"")


def test_in_process_liveliness_reports_present_and_later_tokens():
    hub = InProcessHub()
    a, b, watcher = (InProcessTransport("run", hub) for _ in range(3))
    seen = []
    a.declare_alive("actor", "actor0")
    watcher.watch_alive(lambda role, ident, alive: seen.append((role, ident, alive)))
    b.declare_alive("learner", "learner0")
    a.close()
    assert seen == [
        ("actor", "actor0", True),
        ("learner", "learner0", True),
        ("actor", "actor0", False),
    ]


class _SlowTransport(Transport):
    """put blocks until released: a congested network."""

    def __init__(self):
        super().__init__("run")
        self.release = threading.Event()
        self.put_items = []

    def put(self, channel, source, payload):
        self.release.wait(5.0)
        self.put_items.append(payload)

    def subscribe(self, channel, handler): ...
    def publish_weights(self, payload): ...
    def subscribe_weights(self, handler): ...
    def fetch_weights(self, timeout_s): ...
    def declare_alive(self, role, ident): ...
    def watch_alive(self, handler): ...
    def close(self): ...


def test_outbox_never_blocks_and_counts_what_it_drops():
    slow = _SlowTransport()
    box = Outbox(slow, capacity=3)
    start = time.monotonic()
    for i in range(10):
        box.send("transitions", "actor0", bytes([i]))
    assert time.monotonic() - start < 0.5  # the sender never waited on the network
    assert wait_until(lambda: box.dropped >= 6)
    slow.release.set()
    assert box.flush(5.0)
    box.close()
    # Every frame is either put or counted as dropped, and the newest survive.
    assert box.sent + box.dropped == 10
    assert slow.put_items[-1] == bytes([9])
    assert box.dropped_by_channel == {"transitions": box.dropped}


def _router(port):
    return zenoh.open(
        zenoh_config(TransportConfig(), mode="router", listen=[f"tcp/127.0.0.1:{port}"])
    )


def test_zenoh_transports_meet_through_a_router(free_port):
    router = _router(free_port)
    cfg = TransportConfig(connect=[f"tcp/127.0.0.1:{free_port}"])
    learner = ZenohTransport.open("run", cfg, deadline_s=10)
    actor = ZenohTransport.open("run", cfg, deadline_s=10)
    stranger = ZenohTransport.open("other", cfg, deadline_s=10)
    try:
        got, strange, weights, alive = [], [], [], []
        learner.subscribe("transitions", lambda src, p: got.append((src, p)))
        stranger.subscribe("transitions", lambda src, p: strange.append(p))
        learner.watch_alive(lambda role, ident, up: alive.append((role, ident, up)))
        actor.subscribe_weights(weights.append)
        actor.declare_alive("actor", "actor0")
        assert wait_until(lambda: ("actor", "actor0", True) in alive)
        assert actor.fetch_weights(0.5) is None  # no learner has published yet
        learner.publish_weights(b"weights-v0")
        # The new queryable's declaration reaches the router asynchronously; a joining
        # actor retries its query the same way (ActorService.wait_for_weights).
        assert wait_until(lambda: actor.fetch_weights(0.5) == b"weights-v0", timeout_s=10)
        time.sleep(0.2)  # the weights subscriber's declaration reaches the router
        learner.publish_weights(b"weights-v1")
        actor.put("transitions", "actor0", b"batch")
        assert wait_until(lambda: got == [("actor0", b"batch")])
        assert wait_until(lambda: b"weights-v1" in weights)
        assert strange == []
        actor.close()
        assert wait_until(lambda: ("actor", "actor0", False) in alive)
    finally:
        for t in (learner, actor, stranger):
            t.close()
        router.close()


def test_open_zenoh_waits_for_the_router_and_gives_up_in_time(free_port):
    cfg = TransportConfig(connect=[f"tcp/127.0.0.1:{free_port}"])
    start = time.monotonic()
    with pytest.raises(ConnectionError, match="no Zenoh router"):
        open_zenoh(cfg, deadline_s=1.0)
    assert time.monotonic() - start < 5.0
    stop = threading.Event()
    stop.set()
    with pytest.raises(ConnectionError, match="stopped"):
        open_zenoh(cfg, deadline_s=None, stop=stop)
    router = _router(free_port)
    try:
        session = open_zenoh(cfg, deadline_s=10)
        session.close()
    finally:
        router.close()


def test_zenoh_config_refuses_a_missing_file(tmp_path):
    with pytest.raises(ValueError, match="does not exist"):
        zenoh_config(TransportConfig(zenoh_config=tmp_path / "nope.json5"))


def test_zenoh_weights_latest_answers_only_newer_weights_to_a_poll_that_names_its_own(free_port):
    router = _router(free_port)
    cfg = TransportConfig(connect=[f"tcp/127.0.0.1:{free_port}"])
    learner = ZenohTransport.open("run", cfg, deadline_s=10)
    actor = ZenohTransport.open("run", cfg, deadline_s=10)
    try:
        learner.publish_weights(b"v3", (1, 3))
        assert wait_until(lambda: actor.fetch_weights(0.5) == b"v3", timeout_s=10)
        assert actor.fetch_weights(0.5, newer_than=(1, 3)) is None
        assert actor.fetch_weights(0.5, newer_than=(1, 2)) == b"v3"
        assert actor.fetch_weights(0.5, newer_than=(0, 99)) == b"v3"
        # A malformed parameter is a plain query: answered in full.
        replies = actor.session.get("bpp/run/weights/latest?newer_than=x.1", timeout=0.5)
        assert [r.ok.payload.to_bytes() for r in replies if r.ok is not None] == [b"v3"]
    finally:
        for t in (learner, actor):
            t.close()
        router.close()
