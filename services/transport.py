"""Transports: how the services of one run exchange frames (opaque ``bytes``).

A :class:`Transport` moves frames made by :mod:`services.wire` on the keys of
one run (``<run>`` is the run id)::

    bpp/<run>/transitions/<actor>   actor -> learner       transition batches            BLOCK
    bpp/<run>/episodes/<actor>      actor -> learner, UI   finished training episodes    BLOCK
    bpp/<run>/eval/<actor>          actor -> learner, UI   evaluation episodes           BLOCK
    bpp/<run>/metrics/<source>      any -> UI              scalar metrics                DROP
    bpp/<run>/probe/<source>        learner -> UI          the policy's rotation dist.   DROP
    bpp/<run>/acks/<actor>          learner -> that actor  the last batch taken from it  DROP
    bpp/<run>/weights               learner -> actors      every published version       DROP
    bpp/<run>/weights/latest        queryable (learner)    the newest version, for joiners
    bpp/<run>/alive/<role>/<id>     liveliness tokens      who is running

Two implementations share the interface: :class:`ZenohTransport` (Eclipse
Zenoh 1.x, for ``bpp learner`` / ``bpp actor``) and :class:`InProcessTransport`
(for ``bpp train`` and tests), which delivers synchronously in the caller's
thread, so a single-process run stays deterministic.

Subscription handlers run on the transport's own thread (Zenoh's) and must
be quick: the learner decodes there and queues, the actor keeps only the
newest weights. A transport never pickles; it does not look inside frames.

**Congestion control** (the last column). A Zenoh router queues what it
forwards to each subscriber; when a subscriber stops reading (SIGSTOP, a long
env step, a hung process) that queue fills. A ``BLOCK`` put towards it then
waits inside Zenoh, about 5 s at a time, and a ``DROP`` put is dropped for
that subscriber alone. So what the next frame supersedes (weights, acks,
metrics, probes, and the replies of ``weights/latest``) goes ``DROP``: no
reader can stall the learner's loop, and a reader that fell behind fetches
the newest weights from ``weights/latest`` (an actor does so when no weights
came for ``actor.weights_poll_s``). Such a poll names the weights the actor
has (``newer_than``), and the learner answers it only with newer ones: a
learner that publishes rarely (PPO, a SAC learner waiting for data) would
otherwise send every actor its whole weights frame every
``actor.weights_poll_s``, unchanged. Transitions and episodes go ``BLOCK``, so
that Zenoh never drops a batch silently. The actor never calls put on its own
thread: it hands frames to an :class:`Outbox`, a bounded queue drained by a
sender thread, which drops the *oldest* frame when full and counts it.
Together with the per-actor sequence numbers in every batch
(:mod:`services.wire`), each batch is either received, counted as dropped by
its sender, or counted as lost (a gap) by the learner.
"""

from __future__ import annotations

import abc
import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from services.certificates import certificate_error
from services.config import TransportConfig

__all__ = [
    "CHANNELS",
    "SUPERSEDED",
    "AliveHandler",
    "FrameHandler",
    "InProcessHub",
    "InProcessTransport",
    "Outbox",
    "Transport",
    "ZenohTransport",
    "open_zenoh",
    "read_credentials",
    "zenoh_config",
]

_log = logging.getLogger(__name__)

#: Channels that carry frames from many sources, one key segment per source (for acks: per
#: recipient).
CHANNELS = ("transitions", "episodes", "eval", "metrics", "acks", "probe")
#: Channels whose frames the next one supersedes: put with ``CongestionControl.DROP``.
SUPERSEDED = frozenset({"metrics", "acks", "probe"})

#: ``handler(source, payload)``: ``source`` is the key's last segment (an actor id).
FrameHandler = Callable[[str, bytes], None]
#: ``handler(role, ident, alive)``: a liveliness token appeared (True) or went (False).
AliveHandler = Callable[[str, str, bool], None]


def _check_channel(channel: str) -> None:
    if channel not in CHANNELS:
        raise ValueError(f"unknown channel {channel!r}; channels: {', '.join(CHANNELS)}")


class Transport(abc.ABC):
    """Frames between the services of the run ``run_id``; see the module docstring."""

    def __init__(self, run_id: str) -> None:
        self.run_id = run_id
        self.prefix = f"bpp/{run_id}"

    # ---- many-source channels ---------------------------------------------------
    @abc.abstractmethod
    def put(self, channel: str, source: str, payload: bytes) -> None:
        """Send ``payload`` on ``bpp/<run>/<channel>/<source>``. On a channel of
        :data:`SUPERSEDED` it never waits for a slow reader (the frame is dropped for that
        reader instead); on the others it may block while the network is congested (use an
        :class:`Outbox` where the caller must not block)."""

    @abc.abstractmethod
    def subscribe(self, channel: str, handler: FrameHandler, source: str | None = None) -> None:
        """Call ``handler(source, payload)`` for every frame on ``channel``: from all sources,
        or with ``source`` only those on ``bpp/<run>/<channel>/<source>``."""

    # ---- weights ------------------------------------------------------------------
    @abc.abstractmethod
    def publish_weights(self, payload: bytes, stamp: tuple[int, int] | None = None) -> None:
        """Send a weights frame to every subscriber, and serve it as the latest to queries;
        ``stamp``, its ``(incarnation, version)``, lets :meth:`fetch_weights` ask for newer
        weights only (the transport does not look inside frames)."""

    @abc.abstractmethod
    def subscribe_weights(self, handler: Callable[[bytes], None]) -> None:
        """Call ``handler(payload)`` for every weights frame published from now on."""

    @abc.abstractmethod
    def fetch_weights(
        self, timeout_s: float, newer_than: tuple[int, int] | None = None
    ) -> bytes | None:
        """The learner's latest weights frame, asked for now (for an actor that joins), or
        None if no learner answered within ``timeout_s``. With ``newer_than`` (the
        ``(incarnation, version)`` the caller has), a learner whose latest weights are not
        newer does not answer (None): unchanged weights are not sent again. A frame
        published without a stamp is always an answer."""

    # ---- liveliness -----------------------------------------------------------------
    @abc.abstractmethod
    def declare_alive(self, role: str, ident: str) -> None:
        """Announce ``bpp/<run>/alive/<role>/<ident>`` for as long as this transport is open."""

    @abc.abstractmethod
    def watch_alive(self, handler: AliveHandler) -> None:
        """Call ``handler(role, ident, alive)`` for tokens present now and every later change."""

    @abc.abstractmethod
    def close(self) -> None:
        """Undeclare everything and release the connection; idempotent."""


def _newer(stamp: tuple[int, int] | None, than: tuple[int, int] | None) -> bool:
    """Whether weights of ``stamp`` answer a query for weights newer than ``than``."""
    return stamp is None or than is None or tuple(stamp) > tuple(than)


def _stamp_parameter(value: str | None) -> tuple[int, int] | None:
    """``"<incarnation>.<version>"`` (a query's ``newer_than``) as a pair; None if malformed:
    then the query is answered in full, as one without it."""
    if value is None:
        return None
    incarnation, sep, version = value.partition(".")
    if not (sep and incarnation.isdigit() and version.isdigit()) or len(value) > 40:
        return None
    return int(incarnation), int(version)


def _only(source: str, handler: FrameHandler) -> FrameHandler:
    def filtered(got: str, payload: bytes) -> None:
        if got == source:
            handler(got, payload)

    return filtered


# ---- in-process ---------------------------------------------------------------------------
class InProcessHub:
    """The shared "network" of :class:`InProcessTransport` s: subscribers and tokens by run."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.subscribers: dict[str, list[FrameHandler]] = {}
        self.latest_weights: dict[str, tuple[bytes, tuple[int, int] | None]] = {}
        self.tokens: set[str] = set()
        self.alive_watchers: list[tuple[str, AliveHandler]] = []


class InProcessTransport(Transport):
    """Delivery by direct calls, in the caller's thread, in order; for one process.

    Transports made on the same :class:`InProcessHub` see each other, and only
    within one run id, as Zenoh sessions on one router do.
    """

    def __init__(self, run_id: str, hub: InProcessHub | None = None) -> None:
        super().__init__(run_id)
        self.hub = hub or InProcessHub()
        self._tokens: list[str] = []
        self._closed = False

    def _deliver(self, topic: str, source: str, payload: bytes) -> None:
        with self.hub.lock:
            handlers = list(self.hub.subscribers.get(topic, ()))
        for handler in handlers:
            handler(source, payload)

    def put(self, channel: str, source: str, payload: bytes) -> None:
        _check_channel(channel)
        self._deliver(f"{self.prefix}/{channel}", source, payload)

    def subscribe(self, channel: str, handler: FrameHandler, source: str | None = None) -> None:
        _check_channel(channel)
        if source is not None:
            handler = _only(source, handler)
        with self.hub.lock:
            self.hub.subscribers.setdefault(f"{self.prefix}/{channel}", []).append(handler)

    def publish_weights(self, payload: bytes, stamp: tuple[int, int] | None = None) -> None:
        with self.hub.lock:
            self.hub.latest_weights[self.run_id] = (payload, stamp)
        self._deliver(f"{self.prefix}/weights", "", payload)

    def subscribe_weights(self, handler: Callable[[bytes], None]) -> None:
        with self.hub.lock:
            self.hub.subscribers.setdefault(f"{self.prefix}/weights", []).append(
                lambda _source, payload: handler(payload)
            )

    def fetch_weights(
        self, timeout_s: float, newer_than: tuple[int, int] | None = None
    ) -> bytes | None:
        with self.hub.lock:
            payload, stamp = self.hub.latest_weights.get(self.run_id, (None, None))
        return payload if _newer(stamp, newer_than) else None

    def declare_alive(self, role: str, ident: str) -> None:
        key = f"{self.prefix}/alive/{role}/{ident}"
        with self.hub.lock:
            self.hub.tokens.add(key)
            watchers = list(self.hub.alive_watchers)
        self._tokens.append(key)
        self._notify(watchers, key, True)

    def watch_alive(self, handler: AliveHandler) -> None:
        with self.hub.lock:
            self.hub.alive_watchers.append((self.prefix, handler))
            present = sorted(t for t in self.hub.tokens if t.startswith(self.prefix + "/alive/"))
        for key in present:
            self._notify([(self.prefix, handler)], key, True)

    @staticmethod
    def _notify(watchers: list[tuple[str, AliveHandler]], key: str, alive: bool) -> None:
        prefix, _, rest = key.partition("/alive/")
        role, _, ident = rest.partition("/")
        for watched, handler in watchers:
            if watched == prefix:
                handler(role, ident, alive)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self.hub.lock:
            for key in self._tokens:
                self.hub.tokens.discard(key)
            watchers = list(self.hub.alive_watchers)
        for key in self._tokens:
            self._notify(watchers, key, False)


# ---- Zenoh ----------------------------------------------------------------------------------
def zenoh_config(
    config: TransportConfig, mode: str | None = None, listen: list[str] | None = None
) -> Any:
    """The ``zenoh.Config`` of ``config`` (``mode``/``listen`` override it, for a router).

    Starts from ``config.zenoh_config`` (a JSON5 file: TLS, authentication,
    access control) when given, and the user and password of user/password
    authentication from ``config.credentials_file`` (one ``user:password``
    line; ValueError if it is missing or malformed). A client keeps retrying
    its router once connected (``connect/retry``), so a restarted router is
    rejoined.
    """
    import zenoh

    if config.zenoh_config is not None:
        if not config.zenoh_config.is_file():
            raise ValueError(f"transport.zenoh_config {str(config.zenoh_config)!r} does not exist")
        conf = zenoh.Config.from_file(str(config.zenoh_config))
    else:
        conf = zenoh.Config()
    settings: dict[str, Any] = {
        "mode": mode or config.mode,
        "scouting/multicast/enabled": config.multicast_scouting,
        "transport/shared_memory/enabled": config.shared_memory,
        "connect/exit_on_failure": False,
        "connect/retry": {
            "period_init_ms": 100,
            "period_max_ms": 1000,
            "period_increase_factor": 2,
        },
    }
    if config.credentials_file is not None:
        user, password = read_credentials(config.credentials_file)
        settings["transport/auth/usrpwd/user"] = user
        settings["transport/auth/usrpwd/password"] = password
    endpoints = listen if listen is not None else config.listen
    if endpoints:
        settings["listen/endpoints"] = endpoints
    if config.connect:  # for a router: the routers it peers with
        settings["connect/endpoints"] = config.connect
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


def read_credentials(path: Path) -> tuple[str, str]:
    """``(user, password)`` from a file of one ``user:password`` line (the format of a Zenoh
    router's ``usrpwd`` dictionary); ValueError naming the file if it is not that."""
    try:
        line = path.read_text().strip()
    except OSError as err:
        raise ValueError(f"transport.credentials_file {str(path)!r}: {err.strerror}") from None
    user, sep, password = line.partition(":")
    if not (sep and user and password) or "\n" in line:
        raise ValueError(
            f"transport.credentials_file {str(path)!r} must hold one line 'user:password'"
        )
    return user, password


def open_zenoh(
    config: TransportConfig,
    deadline_s: float | None = None,
    stop: threading.Event | None = None,
    log_every_s: float = 5.0,
) -> Any:
    """``zenoh.open`` with retries while the router is not up yet.

    Logs "waiting for the router at <endpoint>" every ``log_every_s``. Gives
    up (ConnectionError) after ``deadline_s`` seconds (None: keep trying) or
    once ``stop`` is set. When a TLS certificate on the way is out of date, the
    log line and the error (:class:`services.certificates.CertificateError`)
    say "certificate expired" instead, naming which one and when. A config
    Zenoh refuses (``zenoh.ZError``) or a bad ``credentials_file``
    (ValueError) raises at once.
    """
    import zenoh

    # A bad config file or credentials fail here, at once, not as a missing router.
    zenoh_config(config)
    start = time.monotonic()
    last_log = -log_every_s
    delay = 0.1
    while True:
        try:
            return zenoh.open(zenoh_config(config))
        except zenoh.ZError as err:
            waited = time.monotonic() - start
            # Zenoh reports an expired certificate as a missing router: look for one.
            if deadline_s is not None and waited >= deadline_s:
                raise certificate_error(config) or ConnectionError(
                    f"no Zenoh router at {', '.join(config.connect)} after {waited:.0f} s: {err}"
                ) from None
            if waited - last_log >= log_every_s:
                waiting = f"waiting for the router at {', '.join(config.connect)}"
                _log.warning("%s", certificate_error(config) or waiting)
                last_log = waited
        if stop is not None and stop.wait(delay):
            raise ConnectionError("stopped while waiting for the router")
        if stop is None:
            time.sleep(delay)
        delay = min(2 * delay, 1.0)


class ZenohTransport(Transport):
    """The run's keys on a Zenoh session (client of a router, or peer).

    Weights are served by a queryable on ``bpp/<run>/weights/latest``, which
    answers with the newest frame given to :meth:`publish_weights`. Each key
    gets one publisher, ``DROP`` or ``BLOCK`` as the module docstring says.
    """

    def __init__(self, run_id: str, session: Any) -> None:
        import zenoh

        super().__init__(run_id)
        self._zenoh = zenoh
        self.session = session
        self._entities: list[Any] = []
        self._publishers: dict[str, Any] = {}
        self._latest: bytes | None = None
        self._latest_stamp: tuple[int, int] | None = None
        self._queryable: Any = None
        self._lock = threading.Lock()
        self._closed = False

    @classmethod
    def open(
        cls,
        run_id: str,
        config: TransportConfig,
        deadline_s: float | None = None,
        stop: threading.Event | None = None,
    ) -> ZenohTransport:
        """Connect as ``config`` says (see :func:`open_zenoh`)."""
        return cls(run_id, open_zenoh(config, deadline_s, stop))

    def _publisher(self, key: str, drop: bool) -> Any:
        pub = self._publishers.get(key)
        if pub is None:
            control = self._zenoh.CongestionControl
            pub = self.session.declare_publisher(
                key, congestion_control=control.DROP if drop else control.BLOCK
            )
            self._publishers[key] = pub
        return pub

    def put(self, channel: str, source: str, payload: bytes) -> None:
        _check_channel(channel)
        key = f"{self.prefix}/{channel}/{source}"
        self._publisher(key, channel in SUPERSEDED).put(payload)

    def subscribe(self, channel: str, handler: FrameHandler, source: str | None = None) -> None:
        _check_channel(channel)

        def on_sample(sample: Any) -> None:
            got = str(sample.key_expr).rsplit("/", 1)[1]
            handler(got, sample.payload.to_bytes())

        key = f"{self.prefix}/{channel}/{'*' if source is None else source}"
        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def publish_weights(self, payload: bytes, stamp: tuple[int, int] | None = None) -> None:
        with self._lock:
            self._latest = payload
            self._latest_stamp = stamp
            if self._queryable is None:
                self._queryable = self.session.declare_queryable(
                    f"{self.prefix}/weights/latest", self._answer
                )
                self._entities.append(self._queryable)
        self._publisher(f"{self.prefix}/weights", drop=True).put(payload)

    def _answer(self, query: Any) -> None:
        with self._lock:
            latest, stamp = self._latest, self._latest_stamp
        if latest is None:
            return
        try:
            than = _stamp_parameter(query.parameters.get("newer_than"))
        except Exception:  # parameters zenoh cannot read: answer as to a plain query
            than = None
        if _newer(stamp, than):
            query.reply(f"{self.prefix}/weights/latest", latest)

    def subscribe_weights(self, handler: Callable[[bytes], None]) -> None:
        self._entities.append(
            self.session.declare_subscriber(
                f"{self.prefix}/weights", lambda sample: handler(sample.payload.to_bytes())
            )
        )

    def fetch_weights(
        self, timeout_s: float, newer_than: tuple[int, int] | None = None
    ) -> bytes | None:
        selector = f"{self.prefix}/weights/latest"
        if newer_than is not None:
            selector += f"?newer_than={int(newer_than[0])}.{int(newer_than[1])}"
        # The reply takes the query's congestion control: DROP, so that a querier that
        # stopped reading cannot stall the learner's queryable.
        replies = self.session.get(
            selector,
            timeout=timeout_s,
            congestion_control=self._zenoh.CongestionControl.DROP,
        )
        newest = None
        for reply in replies:
            if reply.ok is not None:
                newest = reply.ok.payload.to_bytes()
        return newest

    def declare_alive(self, role: str, ident: str) -> None:
        self._entities.append(
            self.session.liveliness().declare_token(f"{self.prefix}/alive/{role}/{ident}")
        )

    def watch_alive(self, handler: AliveHandler) -> None:
        def on_sample(sample: Any) -> None:
            rest = str(sample.key_expr)[len(self.prefix) + len("/alive/") :]
            role, _, ident = rest.partition("/")
            handler(role, ident, sample.kind == self._zenoh.SampleKind.PUT)

        self._entities.append(
            self.session.liveliness().declare_subscriber(
                f"{self.prefix}/alive/**", on_sample, history=True
            )
        )

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for entity in [*self._entities, *self._publishers.values()]:
            try:
                entity.undeclare()
            except Exception as err:  # a session already closing; close it anyway
                _log.debug("undeclare failed: %s", err)
        self.session.close()


# ---- the actor's outbox -------------------------------------------------------------------
class Outbox:
    """A bounded queue of frames and the thread that puts them, so the caller never blocks.

    :meth:`send` enqueues and returns at once; when ``capacity`` frames are
    waiting, the oldest is dropped and counted in :attr:`dropped` (per
    channel in :attr:`dropped_by_channel`). :attr:`sent` counts frames handed
    to the transport. :meth:`close` gives the sender ``flush_s`` seconds to
    empty the queue, then counts what is left as dropped.

    A put that raises an ``Exception`` (a closed or broken session) is counted
    as a drop and the sender goes on. One that raises anything else, such as
    Zenoh's ``pyo3_runtime.PanicException`` (a ``BaseException``), means the
    session cannot be trusted: it is logged, counted in :attr:`failures`, kept
    in :attr:`failure`, and the sender thread ends; the owner must end its
    process (:class:`services.actor_service.ActorService` does, with an error,
    so that its supervisor restarts it). Frames sent after that are dropped and
    counted.
    """

    def __init__(self, transport: Transport, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"outbox capacity must be >= 1, got {capacity}")
        self.transport = transport
        self.capacity = capacity
        self._queue: deque[tuple[str, str, bytes]] = deque()
        self._cond = threading.Condition()
        self._stopping = False
        self.sent = 0
        self.dropped = 0
        self.dropped_by_channel: dict[str, int] = {}
        self.failures = 0
        self.failure: BaseException | None = None
        self._busy = False
        self._thread = threading.Thread(target=self._run, name="bpp-outbox", daemon=True)
        self._thread.start()

    def send(self, channel: str, source: str, payload: bytes) -> None:
        _check_channel(channel)
        with self._cond:
            if self.failure is not None:  # no sender thread is left to put it
                self._count_drop(channel)
                return
            if len(self._queue) >= self.capacity:
                old_channel = self._queue.popleft()[0]
                self._count_drop(old_channel)
            self._queue.append((channel, source, payload))
            self._cond.notify()

    def _count_drop(self, channel: str) -> None:
        self.dropped += 1
        self.dropped_by_channel[channel] = self.dropped_by_channel.get(channel, 0) + 1

    def __len__(self) -> int:
        with self._cond:
            return len(self._queue) + int(self._busy)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._stopping:
                    self._cond.wait()
                if not self._queue:
                    return
                item = self._queue.popleft()
                self._busy = True
            try:
                self.transport.put(*item)
                self.sent += 1
            except Exception as err:  # a closed or broken session: count it, keep going
                self._count_drop(item[0])
                _log.warning("put on %s failed: %s", item[0], err)
            except BaseException as err:  # a Zenoh panic: this session is done for
                with self._cond:
                    self.failures += 1
                    self.failure = err
                    self._count_drop(item[0])
                    while self._queue:
                        self._count_drop(self._queue.popleft()[0])
                    self._busy = False
                    self._cond.notify_all()
                _log.error(
                    "put on %s raised %s: %s; the outbox stops", item[0], type(err).__name__, err
                )
                return
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def flush(self, timeout_s: float) -> bool:
        """Wait until every queued frame is put (True) or ``timeout_s`` passes (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._queue or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, flush_s: float = 2.0) -> None:
        self.flush(flush_s)
        with self._cond:
            self._stopping = True
            while self._queue:
                self._count_drop(self._queue.popleft()[0])
            self._cond.notify_all()
        self._thread.join(timeout=flush_s)
