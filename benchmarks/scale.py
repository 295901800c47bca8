"""Scale: up to 512 simulated actors against a real ``bpp router`` and ``bpp learner``.

**What runs.** For each N of ``--actors``, on this host (loopback, free ports):
one ``bpp router`` (``--routers 2``: two, the second peered with the first,
identity ``i`` on router ``i % 2``), one ``bpp learner`` on router 0 with the
workload's config, and N *identities*: simulated actors, ``--per-process`` (64)
to a process. Each identity is what a real actor (``services.actor_service``)
is to the rest of the system, without envs or a policy:

- its own Zenoh client session, on which it declares what an actor declares
  (:class:`services.transport.ZenohTransport`): a subscriber to
  ``bpp/<run>/weights``, one to its acknowledgements ``bpp/<run>/acks/<id>``
  (when the config paces actors, ``actor.max_unconsumed``), a liveliness
  subscriber to ``bpp/<run>/alive/**`` and the token
  ``bpp/<run>/alive/actor/<id>``; on joining it queries
  ``bpp/<run>/weights/latest`` until an answer comes, and later asks it again
  (naming the weights it has) whenever no weights came for
  ``actor.weights_poll_s``;
- it decodes every acknowledgement, and its first weights and then one
  broadcast weights frame in ``--check-every`` K, with the codec's checks
  (:func:`services.wire.decode_weights` against the manifest of its first
  weights, :func:`services.wire.decode_metrics`), counting any that fail; the
  other weights frames it orders by their header alone
  (:func:`services.wire.weights_stamp`). K = 1, the default, is what a real
  actor does; a decode of Wahba's 84 KB weights costs milliseconds of Python,
  so at 10 frames/s hundreds of identities on this machine's two cores need
  K > 1 to leave the router and the learner any CPU (the report says which K);
- it sends transition batches of the config's shape (``T`` =
  ``actor.steps_per_batch`` or ``ppo.n_steps``, ``E`` = ``env.num_envs``, the
  observation shape and action slot the learner expects), at most ``--rate``
  a second, through an :class:`services.transport.Outbox` of
  ``actor.outbox`` frames, numbered ``seq = 0, 1, ...`` in one stream; each
  frame is encoded when it is sent, from a few random batches made at the
  start (:class:`benchmarks.workloads.Workload`), with the identity's id, seq
  and the weights version it holds;
- it paces itself as an actor does: it waits while more than
  ``actor.max_unconsumed`` of its batches are not yet done with by a learner
  that acknowledged within 2 s, or while that learner takes no data; under
  PPO it sends at most ``ppo.max_policy_lag + 1`` segments per weights
  version, then waits for newer weights;
- with ``--churn C`` it leaves about C times a minute (exponential
  intervals): it flushes its outbox, waits (at most 2 s) for the learner to be
  done with its last batch, closes its session (its token goes), stays away
  ``--away-s`` and joins again with a new session. A rejoining identity goes
  on with its stream (as an actor resumed from its state would), so the
  learner keeps one stream of books per identity.

**Shared between identities**: the process (its GIL, Zenoh's runtime threads,
the few random batches frames are made from) and nothing else; each has its
own session, threads (one loop, one outbox sender) and books. An identity
publishes no episode reports or metrics of its own: nothing in these runs
subscribes to them, so the router would only drop them. Measured here, one
process holding k client sessions with an identity's declarations: about 3
threads and 0.25 MiB (k = 64) to 0.46 MiB (k = 256) per session, on top of
the ~290 MiB of the process (torch comes with the codec); 64 identities, with
their loops and outboxes, made a process of about 330 threads and 370 MiB.
So 64 identities go to a process (8 processes for 512) by default. One GIL for
64 identities is the price: a receipt time is taken on entering the
identity's callback, so it includes the wait for the callbacks of the other
identities of its process that the same broadcast woke (each decodes the
frame there, as a real actor does). The busiest simulator process's CPU is
reported, and the report says when one used 90% of a core or more: its
latencies are then partly its own (``--per-process`` spreads the identities
over more processes, at ~300 MiB each). Decoding in a thread of the process
instead, so that a callback only notes the time, made the latencies worse
here (that thread and the callbacks then contend for the GIL), so it is not
done.

**Window.** Identities join, get weights and send; once every identity has
its first weights, ``--warmup`` seconds pass, then the window of
``--seconds``. At both ends the coordinator samples the router(s) and the
learner (``/proc/<pid>/stat`` utime + stime; ``VmRSS``; their TCP sockets
with ``ss -tinp``), and each identity's counters. After the window the
identities stop sending and flush; the books are then read from the
learner's metrics once it has heard of every batch sent (at most 60 s), and
the identities leave. A stop waits for each identity's loop to see it, so no
batch is sent after the count that the books compare with.

**Measures** (each per N):

- *updates/s* and *ingest* (transitions consumed per second): differences of
  ``n_updates`` and of the report's ``step`` between the learner's first
  metrics frame (``bpp/<run>/metrics/learner``, watched by the coordinator)
  at or after the window's start and its last one at or before its end,
  over the difference of their ``wall_time``.
- *weights latency*: the learner's session is opened with Zenoh's
  ``timestamping`` on (``transport.zenoh_config``, no code change), so every
  weights sample carries the learner's HLC time of its put (the system
  clock, shared by all processes of the host). The publish time of version v
  is that of the samples carrying v. For each identity and each version v
  > 0 published in the window while it was joined (and at least 1 s before
  the window's end, or before it left), the time until it had received v
  or a newer version (superseded versions are skipped, as an actor skips
  them; :func:`benchmarks.soak.broadcast_ms`); p50 and p99 over all such
  pairs. Versions no identity received have no known publish time and are
  not counted; versions an identity never reached are counted as missed.
- *bytes/s out of the router*, two ways. Receiving side: what the
  identities received (weights, ``weights/latest`` replies,
  acknowledgements; payload bytes) plus the transition frames they handed
  to Zenoh (all of which the router forwards to the learner) and the
  learner's metrics frames the coordinator received. Sockets: the sum of
  ``bytes_acked`` over the router processes' TCP sockets, differenced over
  the window (Zenoh's framing, liveliness, declarations and the link between
  two routers included; a socket opened in the window counts from 0, one
  closed in it, under churn, is lost). ``/proc/<pid>/io`` does not see them:
  Zenoh writes with ``send``, which its ``wchar`` does not count.
- *CPU* of the router(s), the learner and the simulator processes: seconds
  of utime + stime per second of the window.
- *learner RSS* when it is up (before any identity), at the window's start
  and at its end.
- *frame sizes*: the weights frame, the learner's metrics frames (they carry
  per-actor books, ``learner.metrics_actors`` is set to N) and the
  acknowledgements.
- *books*, per identity: ``sent`` (batches numbered), ``dropped`` (counted by
  its outbox), and from the learner's last metrics ``received``
  (``received/<id>``: arrived, taken or dropped by its queue), ``gaps``
  (``lost/gaps/<id>``) and ``tail`` (``sent - next_seq/<id>``). Every batch
  either reached the learner or was dropped and counted by its sender:
  ``unexplained = sent - received - dropped`` must be 0. The learner sees
  the same drops as gaps or as the tail: ``gaps + tail - dropped`` must be
  0. An identity that sent batches and that the learner has no books of is
  *missing*. Identities that could not join (no weights within 120 s) are
  listed; they send nothing.

**Targets**, as ratios against the N = 1 run of the same invocation:
updates/s at N = 256 at least 0.8 of N = 1 (at every N of the run, the ratio
is shown); weights p99 under 250 ms; learner RSS growth over the window under
100 MB; bytes out towards the identities (weights, replies and
acknowledgements, receiving side) within 1.2 of ``weights bytes x
learner.publish_hz x N`` plus the acknowledgements.

Run from the repository root: ``PYTHONPATH=. python -m benchmarks.scale --actors 1,8,32,128,512
--seconds 30 --workload wahba_sac [--routers 2] [--rate 10] [--churn 0] [--set key=value ...]
--out docs/results/scale``; writes ``scale.json`` (raw results), ``scale.md`` and ``scale.png``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from benchmarks.soak import WARM_KERNELS, broadcast_ms, free_port, rss_mb, status_field, stop
from benchmarks.workloads import Workload
from services.actor_service import actor_name
from services.config import TransportConfig
from services.transport import Outbox, ZenohTransport, open_zenoh
from services.wire import (
    MAX_ACTOR_START,
    Limits,
    TransitionSpec,
    WireError,
    decode_metrics,
    decode_weights,
    encode_transitions,
    weights_stamp,
)

REPO = Path(__file__).resolve().parents[1]
#: ``--workload`` names and their configs.
WORKLOADS = {
    "wahba_sac": "configs/wahba_sac_bpp.yaml",
    "wahba_ppo": "configs/wahba_ppo_bpp.yaml",
    "pickcube_sac": "configs/pickcube_sac_bpp.yaml",
    "pickcube_ppo": "configs/pickcube_ppo_bpp.yaml",
}
#: The learner's Zenoh settings on top of its own: each sample it puts carries its HLC time.
TIMESTAMPING = "{timestamping: {enabled: true}}\n"
#: Settings of every learner here: a run that does not end by itself, no evaluations or
#: periodic checkpoints, metrics every second.
LEARNER_SETS = (
    "total_steps=1000000000",
    "eval_every=0",
    "checkpoint_every=0",
    "progress=false",
    "learner.device=cpu",
    "learner.metrics_every_s=1.0",
)
#: ManiSkill tasks: one episode ends in every this many steps (PickCube-v1's time limit).
MANISKILL_EPISODE_STEPS = 50
#: An actor takes a learner silent this long as gone and stops pacing (ActorService).
ACK_TIMEOUT_S = 2.0
#: Versions published this close to the window's end (or to a leave) are not timed.
LATENCY_MARGIN_S = 1.0
#: The longest a join waits for its session and its first weights.
JOIN_DEADLINE_S = 120.0
#: How long a leave waits for the learner to be done with the identity's last batch.
LEAVE_WAIT_S = 2.0
#: How long the identities of a process have, together, to empty their outboxes.
FLUSH_S = 10.0
#: A simulator process this busy (cores) is a bottleneck of its own: the report says so.
SATURATED = 0.9
#: The targets of the issue, as the report checks them.
TARGET_UPDATES_N, TARGET_UPDATES_RATIO = 256, 0.8
TARGET_P99_MS = 250.0
TARGET_RSS_MB = 100.0
TARGET_FANOUT_RATIO = 1.2


# ---- what the workers are told (JSON on argv) -------------------------------------------------
class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class RunShape(_Model):
    """What an identity must know of the run: its frames and an actor's settings."""

    run_id: str
    obs_shape: tuple[int, ...]
    action_dim: int
    ppo: bool
    quaternion_slot: tuple[int, int] | None
    steps: int  # T
    envs: int  # E
    episodes: int  # finished in each batch
    max_unconsumed: int | None
    outbox: int
    weights_poll_s: float
    max_policy_lag: int
    sac_warmup: bool  # SAC acts at random (policy_version -1) before the first update

    def workload(self) -> Workload:
        spec = TransitionSpec(self.obs_shape, self.action_dim, self.ppo, self.quaternion_slot)
        # capacity: no replay buffer here.
        return Workload(self.run_id, spec, self.steps, self.envs, self.episodes, capacity=0)


class WorkerSpec(_Model):
    """One simulator process: its identities (``actor<i>`` for i in ``indices``; identity i
    on ``endpoints[i % len(endpoints)]``), their rate and churn, and where results go."""

    run: RunShape
    endpoints: list[str]
    indices: list[int]
    seed: int
    rate_hz: float
    churn_per_min: float
    away_s: float
    check_every: int = Field(ge=1)  # decode one broadcast weights frame in this many in full
    out: str  # results: <out>.json and <out>.npy


def run_shape(config_path: str, overrides: Sequence[str]) -> RunShape:
    """The :class:`RunShape` of a config, with the learner's own view of the frames
    (:func:`services.learner_service.env_spaces`, no env built)."""
    from envs import WAHBA
    from services.config import load_config
    from services.learner_service import env_spaces, quaternion_slot

    config = load_config(config_path, list(overrides))
    obs_shape, action_space = env_spaces(config)
    ppo = config.algo == "ppo"
    steps = config.ppo.n_steps if ppo else config.actor.steps_per_batch
    n = steps * config.env.num_envs
    episodes = n if config.env.name == WAHBA else n // MANISKILL_EPISODE_STEPS
    return RunShape(
        run_id=config.run_id,
        obs_shape=tuple(obs_shape),
        action_dim=int(action_space.shape[0]),
        ppo=ppo,
        quaternion_slot=quaternion_slot(config),
        steps=steps,
        envs=config.env.num_envs,
        episodes=episodes,
        max_unconsumed=config.actor.max_unconsumed,
        outbox=config.actor.outbox,
        weights_poll_s=config.actor.weights_poll_s,
        max_policy_lag=config.ppo.max_policy_lag,
        sac_warmup=not ppo and config.sac.learning_starts > 0,
    )


# ---- one identity (inside a worker) -----------------------------------------------------------
class Frames:
    """Transition frames of one run, encoded when sent from a few batches made once."""

    def __init__(self, run: RunShape, seed: int, count: int = 4) -> None:
        workload = run.workload()
        self.run_id = run.run_id
        self.batches = [workload.batch(seed * 1000 + k) for k in range(count)]

    def frame(self, actor: str, start: int, seq: int, stamp: tuple[int, int]) -> bytes:
        """Batch ``seq`` of ``actor``'s stream ``start``, acting with weights ``stamp``
        (``(incarnation, version)``; version -1: random warm-up actions)."""
        batch = dataclasses.replace(
            self.batches[seq % len(self.batches)],
            actor_id=actor,
            actor_start=start,
            first_seq=0,
            seq=seq,
            incarnation=stamp[0],
            policy_version=stamp[1],
        )
        return encode_transitions(batch, self.run_id)


@dataclasses.dataclass
class Counters:
    """What one identity counted (all of its joins together)."""

    sent: int = 0  # batches numbered (seq of the next one)
    sent_bytes: int = 0  # of the frames handed to the outbox
    dropped: int = 0  # batches its outboxes dropped (counted, never put)
    weights: int = 0  # weights frames received on bpp/<run>/weights
    weights_bytes: int = 0
    replies: int = 0  # weights frames received as answers of weights/latest
    reply_bytes: int = 0
    acks: int = 0
    ack_bytes: int = 0
    ack_min: int = 0
    ack_max: int = 0
    bad_weights: int = 0  # frames that failed the codec's checks
    bad_acks: int = 0
    alive_events: int = 0  # liveliness changes seen (all roles)
    polls: int = 0  # weights/latest queries after the join
    joins: int = 0


class Identity:
    """One simulated actor (see the module docstring); :meth:`run` is its thread.

    The Zenoh callbacks (:meth:`_on_weights`, :meth:`_on_ack`, :meth:`_on_alive`) and
    the thread share the state below under :attr:`cond`, which they notify when weights or
    an acknowledgement arrive.
    """

    def __init__(
        self,
        index: int,
        spec: WorkerSpec,
        frames: Frames,
        rng: np.random.Generator,
    ) -> None:
        self.index = index
        self.name = actor_name(index)
        self.shape = spec.run
        self.endpoint = spec.endpoints[index % len(spec.endpoints)]
        self.spec = spec
        self.frames = frames
        self.rng = rng
        self.limits = Limits()
        self.start = int(rng.integers(0, MAX_ACTOR_START + 1))  # this identity's stream
        self.cond = threading.Condition()
        self.counters = Counters()
        self.newest: tuple[int, int] | None = None  # (incarnation, version) received
        self.weights_at = time.monotonic()  # when weights last came, or were asked for
        self.manifest: Any = None
        self.acked = -1  # our last batch the learner is done with
        self.taking = True
        self.acked_at = -math.inf
        self.segments: tuple[tuple[int, int] | None, int] = (None, 0)  # PPO: sent per version
        #: (incarnation, version, HLC publish time, receipt time), unix seconds.
        self.receipts: list[tuple[int, int, float, float]] = []
        #: [ready, left] unix times of each join (left NaN while joined).
        self.joined: list[list[float]] = []
        self.marks: dict[str, dict[str, float]] = {}
        self.stopped = threading.Event()  # set once the loop saw sending cleared, or ended
        self.transport: ZenohTransport | None = None
        self.outbox: Outbox | None = None
        self._weights_sub: Any = None

    # ---- Zenoh's threads ----------------------------------------------------------------
    def _on_weights(self, sample: Any) -> None:
        """Note the receipt time and the learner's publish time (the sample's HLC
        timestamp), count the frame and check it."""
        received = time.time()
        stamp = sample.timestamp
        published = stamp.get_time().timestamp() if stamp is not None else math.nan
        payload = sample.payload.to_bytes()
        with self.cond:
            self.counters.weights += 1
            self.counters.weights_bytes += len(payload)
            in_full = self.manifest is None or self.counters.weights % self.spec.check_every == 0
        if in_full:
            self.take_weights(payload, published, received)
        else:
            self.order_weights(payload, published, received)

    def _on_reply(self, payload: bytes) -> None:
        """A ``weights/latest`` answer (identity thread): counted and checked at once."""
        with self.cond:
            self.counters.replies += 1
            self.counters.reply_bytes += len(payload)
        self.take_weights(payload, math.nan, math.nan)

    def take_weights(self, payload: bytes, published: float, received: float) -> None:
        """Decode and keep the newest, noting a broadcast's receipt (``received`` not NaN);
        a frame that fails the codec's checks is counted."""
        try:
            weights = decode_weights(payload, self.shape.run_id, self.manifest, self.limits)
        except WireError:
            with self.cond:
                self.counters.bad_weights += 1
            return
        with self.cond:
            if self.manifest is None:
                self.manifest = weights.manifest  # every later frame must match it
            if not math.isnan(received):
                self.receipts.append((weights.incarnation, weights.version, published, received))
            if self.newest is None or weights.stamp > self.newest:
                self.newest = weights.stamp
            self.weights_at = time.monotonic()
            self.cond.notify_all()

    def order_weights(self, payload: bytes, published: float, received: float) -> None:
        """As :meth:`take_weights`, with the frame's stamp read from its header alone
        (:func:`services.wire.weights_stamp`): a decode costs milliseconds, and hundreds of
        identities share a core here; the learner's frames are checked in full 1 in
        ``check_every`` times."""
        try:
            stamp = weights_stamp(payload, self.limits)
        except WireError:
            with self.cond:
                self.counters.bad_weights += 1
            return
        with self.cond:
            self.receipts.append((*stamp, published, received))
            if self.newest is None or stamp > self.newest:
                self.newest = stamp
            self.weights_at = time.monotonic()
            self.cond.notify_all()

    def _on_ack(self, source: str, payload: bytes) -> None:
        """As :meth:`services.actor_service.ActorService._on_acks`: the last batch of our
        stream the learner is done with, and whether it takes data."""
        try:
            values = decode_metrics(
                payload, self.shape.run_id, self.limits, source=self.name
            ).values
        except WireError:
            with self.cond:
                self.counters.bad_acks += 1
            return
        done, start = values.get("done", values.get("seq")), values.get("start")
        with self.cond:
            c = self.counters
            c.acks += 1
            c.ack_bytes += len(payload)
            c.ack_min = min(c.ack_min or len(payload), len(payload))
            c.ack_max = max(c.ack_max, len(payload))
            self.acked_at = time.monotonic()
            self.taking = values.get("taking", 1.0) != 0.0
            if done is not None and start == self.start and math.isfinite(done):
                self.acked = int(done)
            self.cond.notify_all()

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        with self.cond:
            self.counters.alive_events += 1

    # ---- joining and leaving ------------------------------------------------------------------
    def join(self, quit_: threading.Event) -> bool:
        """Open a session, declare what an actor declares, and ask ``weights/latest`` until
        weights come (True), ``quit_`` is set or :data:`JOIN_DEADLINE_S` passes (False)."""
        deadline = time.monotonic() + JOIN_DEADLINE_S
        try:
            session = open_zenoh(
                TransportConfig(connect=[self.endpoint]), deadline_s=JOIN_DEADLINE_S, stop=quit_
            )
        except ConnectionError:
            return False
        transport = ZenohTransport(self.shape.run_id, session)
        self.transport = transport
        with self.cond:
            self.newest = None  # as a fresh actor: the join's weights come first
            self.counters.joins += 1
        # The actor's weights subscription, declared here for the samples' timestamps.
        self._weights_sub = session.declare_subscriber(
            f"{transport.prefix}/weights", self._on_weights
        )
        if self.shape.max_unconsumed is not None:
            transport.subscribe("acks", self._on_ack, source=self.name)
        transport.watch_alive(self._on_alive)
        transport.declare_alive("actor", self.name)
        self.outbox = Outbox(transport, self.shape.outbox)
        while not quit_.is_set() and time.monotonic() < deadline:
            payload = transport.fetch_weights(timeout_s=1.0)
            if payload is not None:
                self._on_reply(payload)
            with self.cond:
                if self.newest is not None:
                    self.joined.append([time.time(), math.nan])
                    return True
                self.cond.wait(0.2)
        self.leave()
        return False

    def leave(self) -> None:
        """Flush the outbox (what it cannot put in 2 s is counted as dropped), wait at most
        :data:`LEAVE_WAIT_S` for the learner to be done with our last batch (paced runs),
        then close the session: the token goes."""
        if self.outbox is not None:
            self.outbox.close(flush_s=2.0)
            with self.cond:
                self.counters.dropped += self.outbox.dropped
            self.outbox = None
        if self.shape.max_unconsumed is not None:
            deadline = time.monotonic() + LEAVE_WAIT_S
            with self.cond:
                while self.acked < self.counters.sent - 1 and time.monotonic() < deadline:
                    self.cond.wait(0.05)
        if self.transport is not None:
            with contextlib.suppress(Exception):  # a session already closing
                self._weights_sub.undeclare()
            self.transport.close()
            self.transport = None
        if self.joined and math.isnan(self.joined[-1][1]):
            self.joined[-1][1] = time.time()

    # ---- sending ----------------------------------------------------------------------------
    def _blocked(self) -> bool:
        """Whether the identity must wait (under :attr:`cond`): PPO's segments per version
        are out, or more than ``max_unconsumed`` batches are not done with by a learner
        that acknowledged recently, or that learner takes no data."""
        if self.shape.ppo:
            version, count = self.segments
            if version == self.newest and count > self.shape.max_policy_lag:
                return True
        window = self.shape.max_unconsumed
        if window is None or time.monotonic() - self.acked_at >= ACK_TIMEOUT_S:
            return False
        return self.counters.sent - 1 - self.acked > window or not self.taking

    def _send(self) -> None:
        with self.cond:
            stamp = self.newest or (0, 0)
            seq = self.counters.sent
            self.counters.sent += 1
            version, count = self.segments
            self.segments = (stamp, count + 1 if version == stamp else 1)
        if self.shape.sac_warmup and stamp[1] <= 0:
            stamp = (stamp[0], -1)
        frame = self.frames.frame(self.name, self.start, seq, stamp)
        with self.cond:
            self.counters.sent_bytes += len(frame)
        assert self.outbox is not None
        self.outbox.send("transitions", self.name, frame)

    def _poll_if_due(self) -> None:
        """Ask ``weights/latest`` for newer weights if none came for ``weights_poll_s``."""
        with self.cond:
            due = time.monotonic() - self.weights_at >= self.shape.weights_poll_s
            if due:
                self.weights_at = time.monotonic()
                self.counters.polls += 1
            have = self.newest
        if due and self.transport is not None:
            payload = self.transport.fetch_weights(timeout_s=0.5, newer_than=have)
            if payload is not None:
                self._on_reply(payload)

    def _next_leave(self) -> float:
        if self.spec.churn_per_min <= 0:
            return math.inf
        return time.monotonic() + float(self.rng.exponential(60.0 / self.spec.churn_per_min))

    def run(self, sending: threading.Event, quit_: threading.Event) -> None:
        """Join, then until ``quit_``: send while ``sending`` is set (paced, at most
        ``rate_hz`` a second), poll for weights, leave and rejoin on the churn's schedule;
        then leave. Every wait is bounded, so ``quit_`` is seen within 0.1 s."""
        try:
            self._loop(sending, quit_)
        finally:
            self.stopped.set()

    def _loop(self, sending: threading.Event, quit_: threading.Event) -> None:
        if not self.join(quit_):
            return
        period = 1.0 / self.spec.rate_hz
        next_send = time.monotonic()
        leave_at = self._next_leave()
        while not quit_.is_set():
            now = time.monotonic()
            if not sending.is_set():  # no send of this loop's can follow: stopped
                self.stopped.set()
                quit_.wait(0.05)
                continue
            if now >= leave_at:
                self.leave()
                if quit_.wait(self.spec.away_s) or not self.join(quit_):
                    return
                leave_at = self._next_leave()
                continue
            self._poll_if_due()
            with self.cond:
                if self._blocked():
                    self.cond.wait(0.05)
                    continue
            if now < next_send:
                quit_.wait(min(next_send - now, 0.05))
                continue
            self._send()
            next_send = max(next_send + period, now)
        self.leave()

    def flush(self, timeout_s: float) -> None:
        if self.outbox is not None:
            self.outbox.flush(timeout_s)

    def sent_books(self) -> dict[str, int]:
        """``sent`` and ``dropped`` so far (the current outbox's drops included)."""
        with self.cond:
            dropped = self.counters.dropped + (self.outbox.dropped if self.outbox else 0)
            return {"sent": self.counters.sent, "dropped": dropped}

    def mark(self, label: str) -> None:
        """Note the counters now, as ``marks[label]`` (with ``"t"``, unix seconds)."""
        with self.cond:
            values = {k: float(v) for k, v in dataclasses.asdict(self.counters).items()}
        self.marks[label] = {"t": time.time(), **values}

    def result(self) -> dict[str, Any]:
        return {
            "counters": dataclasses.asdict(self.counters),
            "joined": self.joined,
            "marks": self.marks,
            "stream": self.start,
        }


# ---- a worker process -------------------------------------------------------------------------
def worker_main(spec: WorkerSpec) -> None:
    """A simulator process. Its identities join at once; it prints ``ready <JSON list>``
    once each has weights or has given up (the list names those that could not join within
    :data:`JOIN_DEADLINE_S`; they send nothing), then obeys stdin lines:
    ``mark <label>`` (note every identity's counters; prints ``marked``), ``stop`` (stop
    sending, flush; prints the JSON ``{"<id>": {"sent", "dropped"}}``) and ``quit`` (leave,
    write ``<out>.json`` and ``<out>.npy``; prints ``done``). End of input is ``quit``."""
    import logging

    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s worker %(levelname)s %(message)s", force=True
    )
    frames = Frames(spec.run, spec.seed)
    identities = [
        Identity(i, spec, frames, np.random.default_rng([spec.seed, i])) for i in spec.indices
    ]
    sending, quit_ = threading.Event(), threading.Event()
    sending.set()
    threads = [
        threading.Thread(target=x.run, args=(sending, quit_), name=x.name, daemon=True)
        for x in identities
    ]
    # SIGTERM (the coordinator giving up) ends the command loop; the identities still leave.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))
    try:
        for t in threads:
            t.start()
        deadline = time.monotonic() + JOIN_DEADLINE_S + 10
        while time.monotonic() < deadline:
            if all(x.joined for x in identities) or not any(t.is_alive() for t in threads):
                break
            time.sleep(0.1)
        failed = [x.name for x in identities if not x.joined]
        print(f"ready {json.dumps(failed)}", flush=True)
        _commands(identities, sending)
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        quit_.set()
        deadline = time.monotonic() + FLUSH_S + LEAVE_WAIT_S + 10  # they leave together
        for t in threads:
            t.join(timeout=max(deadline - time.monotonic(), 0.0))
        for x in identities:  # a thread that did not end in time: close what it holds
            if x.transport is not None:
                x.leave()
    rows = [
        (x.index, inc, ver, published, received)
        for x in identities
        for inc, ver, published, received in x.receipts
    ]
    np.save(f"{spec.out}.npy", np.array(rows, dtype=np.float64).reshape(-1, 5))
    result = {x.name: x.result() for x in identities}
    Path(f"{spec.out}.json").write_text(json.dumps(result))
    print("done", flush=True)


def _commands(identities: Sequence[Identity], sending: threading.Event) -> None:
    """The worker's stdin commands (see :func:`worker_main`), until ``quit`` or its end."""
    for line in sys.stdin:
        command, _, arg = line.strip().partition(" ")
        if command == "mark":
            for x in identities:
                x.mark(arg)
            print("marked", flush=True)
        elif command == "stop":
            sending.clear()
            deadline = time.monotonic() + FLUSH_S
            for x in identities:  # a send in progress completes, then what is queued goes
                x.stopped.wait(max(deadline - time.monotonic(), 0.0))
                x.flush(max(deadline - time.monotonic(), 0.0))
            print(json.dumps({x.name: x.sent_books() for x in identities}), flush=True)
        elif command == "quit":
            return


# ---- the coordinator's view of processes ------------------------------------------------------
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float:
    """utime + stime of ``pid`` (all its threads), seconds; NaN once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except FileNotFoundError:
        return math.nan
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def threads_of(pid: int) -> int:
    """Threads of ``pid`` (0 once it is gone)."""
    return status_field(pid, "Threads") or 0


def socket_bytes(pids: Sequence[int]) -> dict[str, int]:
    """``bytes_acked`` of every TCP socket the processes ``pids`` hold, by
    ``"<pid> <local> <peer>"`` (``ss -tinpH``; empty if ``ss`` is missing)."""
    try:
        out = subprocess.run(
            ["ss", "-tinpH"], capture_output=True, text=True, timeout=30, check=True
        ).stdout
    except (OSError, subprocess.SubprocessError):
        return {}
    wanted = {str(p) for p in pids}
    counts: dict[str, int] = {}
    key = None
    for line in out.splitlines():
        if not line.startswith(("\t", " ")):  # a socket: state, queues, addresses, users
            parts = line.split()
            owner = next((p for p in wanted if f"pid={p}," in line), None)
            key = f"{owner} {parts[3]} {parts[4]}" if owner and len(parts) >= 5 else None
        elif key is not None:
            for item in line.split():
                if item.startswith("bytes_acked:"):
                    counts[key] = int(item.split(":")[1])
            key = None
    return counts


def listening(ports: Sequence[int]) -> list[int]:
    """Those of ``ports`` that a socket on this host listens on (``ss -tlnH``)."""
    out = subprocess.run(["ss", "-tlnH"], capture_output=True, text=True, timeout=30).stdout
    found = {int(line.split()[3].rpartition(":")[2]) for line in out.splitlines() if line.split()}
    return sorted(found & set(ports))


class Process:
    """A child in its own process group, writing to ``<dir>/<name>.log``; with ``pipe``, its
    stdin is ours and its stdout lines come through :meth:`expect`."""

    def __init__(self, name: str, argv: list[str], log_dir: Path, pipe: bool = False) -> None:
        self.name = name
        env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
        with open(log_dir / f"{name}.log", "w") as log:  # the child keeps its own copy
            self.proc = subprocess.Popen(
                [sys.executable, *argv],
                cwd=REPO,
                env=env,
                stdin=subprocess.PIPE if pipe else subprocess.DEVNULL,
                stdout=subprocess.PIPE if pipe else log,
                stderr=log,
                text=True,
                start_new_session=True,
            )
        self.pid = self.proc.pid
        self.lines: queue.Queue[str] = queue.Queue()
        if pipe:
            threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.strip())
        self.lines.put("")  # end of output

    def send(self, line: str) -> None:
        """Write ``line`` to its stdin; RuntimeError if it has ended."""
        assert self.proc.stdin is not None
        try:
            self.proc.stdin.write(line + "\n")
            self.proc.stdin.flush()
        except BrokenPipeError:
            raise RuntimeError(f"{self.name} ended with status {self.proc.poll()}") from None

    def expect(self, timeout_s: float) -> str:
        """The child's next stdout line; RuntimeError after ``timeout_s`` or at its end."""
        try:
            line = self.lines.get(timeout=timeout_s)
        except queue.Empty:
            raise RuntimeError(f"{self.name}: no answer within {timeout_s:.0f} s") from None
        if not line and self.proc.poll() is not None:
            raise RuntimeError(f"{self.name} ended with status {self.proc.returncode}")
        return line

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, grace_s: float) -> int:
        """SIGTERM its group, SIGKILL after ``grace_s``; its exit status."""
        return stop(self.proc, grace_s)

    def group_gone(self) -> bool:
        """Whether no process of its group is left."""
        try:
            os.killpg(self.pid, 0)
        except ProcessLookupError:
            return True
        return False


class LearnerWatch:
    """A Zenoh client that keeps what the learner's metrics frames say
    (``bpp/<run>/metrics/learner``): per frame its receipt time, size, ``step``,
    ``wall_time`` and the counters below; and the values of the last one."""

    FIELDS = ("n_updates", "version", "batches_received", "dropped/queue", "lost/gaps",
              "transitions_received", "actors_alive", "rejected_total")  # fmt: skip

    def __init__(self, endpoint: str, run_id: str) -> None:
        self.run_id = run_id
        self.lock = threading.Lock()
        self.frames: list[dict[str, float]] = []
        self.last: dict[str, float] = {}
        self.bad = 0
        self.transport = ZenohTransport.open(
            run_id, TransportConfig(connect=[endpoint]), deadline_s=120
        )
        self.transport.subscribe("metrics", self._on_metrics, source="learner")

    def _on_metrics(self, source: str, payload: bytes) -> None:
        try:
            report = decode_metrics(payload, self.run_id, source="learner")
        except WireError:
            with self.lock:
                self.bad += 1
            return
        if "n_updates" not in report.values:  # an evaluation's or a checkpoint's frame
            return
        row = {"t": time.time(), "bytes": float(len(payload)), "step": float(report.step)}
        row["wall_time"] = report.wall_time
        row.update({k: report.values.get(k, math.nan) for k in self.FIELDS})
        with self.lock:
            self.frames.append(row)
            self.last = dict(report.values)

    def since(self, t: float) -> list[dict[str, float]]:
        with self.lock:
            return [f for f in self.frames if f["t"] >= t]

    def wait_frame_after(self, t: float, timeout_s: float) -> dict[str, float]:
        """The values of the first frame received after ``t``; RuntimeError after
        ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                if self.frames and self.frames[-1]["t"] > t:
                    return dict(self.last)
            time.sleep(0.1)
        raise RuntimeError(f"no learner metrics within {timeout_s:.0f} s")

    def close(self) -> None:
        self.transport.close()


# ---- one trial ------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Trial:
    """One measurement: N identities against one learner and ``routers`` routers."""

    config: str
    overrides: tuple[str, ...]
    n: int
    seconds: float
    warmup_s: float
    rate_hz: float
    churn_per_min: float
    away_s: float
    routers: int
    per_process: int
    seed: int
    check_every: int = 1


def sample(pids: Mapping[str, int]) -> dict[str, Any]:
    """CPU seconds, RSS (MiB) and threads of each named process, the time, and the TCP
    socket counters of those whose name starts with ``router``."""
    routers = [pid for name, pid in pids.items() if name.startswith("router")]
    return {
        "t": time.time(),
        "cpu": {name: cpu_seconds(pid) for name, pid in pids.items()},
        "rss": {name: rss_mb(pid) for name, pid in pids.items()},
        "threads": {name: threads_of(pid) for name, pid in pids.items()},
        "sockets": socket_bytes(routers),
    }


def start_services(
    trial: Trial, shape: RunShape, endpoints: list[str], out: Path, procs: dict[str, Process]
) -> LearnerWatch:
    """Start a router on each of ``endpoints`` (each after the first peered with the first)
    and the learner (its run under ``out/runs``); returns a :class:`LearnerWatch` that has
    seen the learner's first metrics."""
    for i, endpoint in enumerate(endpoints):
        argv = ["-m", "services.cli", "router", "--listen", endpoint]
        if i > 0:
            argv += ["--connect", endpoints[0]]
        procs[f"router{i}"] = Process(f"router{i}", argv, out)
    timestamping = out / "learner-zenoh.json5"
    timestamping.write_text(TIMESTAMPING)
    sets = [
        *LEARNER_SETS,
        *trial.overrides,
        f"run_id={shape.run_id}",
        f"output_dir={out / 'runs'}",
        "transport.mode=client",
        f"transport.connect=[{endpoints[0]}]",
        f"transport.zenoh_config={timestamping}",
        f"learner.metrics_actors={max(trial.n, 1)}",
    ]
    argv = ["-m", "services.cli", "learner", "--config", trial.config, "--overwrite"]
    for s in sets:
        argv += ["--set", s]
    procs["learner"] = Process("learner", argv, out)
    watch = LearnerWatch(endpoints[0], shape.run_id)
    watch.wait_frame_after(0.0, timeout_s=180)
    return watch


def start_workers(
    trial: Trial, shape: RunShape, endpoints: list[str], out: Path, procs: dict[str, Process]
) -> tuple[list[Process], list[str]]:
    """Start the simulator processes, ``per_process`` identities each, and wait until every
    identity has weights or has given up; returns the workers and the identities that could
    not join (RuntimeError if none could)."""
    workers = []
    for k, first in enumerate(range(0, trial.n, trial.per_process)):
        spec = WorkerSpec(
            run=shape,
            endpoints=endpoints,
            indices=list(range(first, min(first + trial.per_process, trial.n))),
            seed=trial.seed,
            rate_hz=trial.rate_hz,
            churn_per_min=trial.churn_per_min,
            away_s=trial.away_s,
            check_every=trial.check_every,
            out=str(out / f"worker{k}"),
        )
        argv = ["-m", "benchmarks.scale", "--worker", spec.model_dump_json()]
        procs[f"worker{k}"] = Process(f"worker{k}", argv, out, pipe=True)
        workers.append(procs[f"worker{k}"])
    failed: list[str] = []
    for w in workers:
        answer = w.expect(JOIN_DEADLINE_S + 60)
        if not answer.startswith("ready "):
            raise RuntimeError(f"{w.name}: {answer or 'no answer'}")
        failed += json.loads(answer.removeprefix("ready "))
    if len(failed) == trial.n:
        raise RuntimeError(f"no identity could join within {JOIN_DEADLINE_S:.0f} s")
    return workers, failed


def broadcast(workers: Sequence[Process], command: str, timeout_s: float) -> list[str]:
    """Send ``command`` to every worker, then collect one answer of each."""
    for w in workers:
        w.send(command)
    return [w.expect(timeout_s) for w in workers]


def wait_books(
    watch: LearnerWatch, sent: Mapping[str, Mapping[str, int]], after: float, timeout_s: float
) -> dict[str, float]:
    """The learner's metrics once they show, for every identity, every batch sent either
    received or dropped by its sender (``received/<id> + dropped == sent``), or the last
    ones after ``timeout_s`` (the books then show what is missing)."""
    deadline = time.monotonic() + timeout_s
    values = watch.wait_frame_after(after, timeout_s)
    while time.monotonic() < deadline:
        if all(
            values.get(f"received/{name}", 0.0) + b["dropped"] >= b["sent"]
            for name, b in sent.items()
        ):
            return values
        time.sleep(0.5)
        values = watch.wait_frame_after(after, timeout_s)
    return values


def run_trial(trial: Trial, out: Path) -> dict[str, Any]:
    """Run ``trial`` (see the module docstring); returns its raw results. Every process it
    starts is ended (its process group) however it ends."""
    out.mkdir(parents=True, exist_ok=True)
    shape = run_shape(trial.config, trial.overrides)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    # Build (or find cached) the C++ kernels first, so that the learner compiles none mid-run.
    subprocess.run([sys.executable, "-c", WARM_KERNELS], cwd=REPO, env=env, check=True)
    procs: dict[str, Process] = {}
    watch = None
    endpoints = [f"tcp/127.0.0.1:{free_port()}" for _ in range(trial.routers)]
    result: dict[str, Any] = {"trial": dataclasses.asdict(trial), "shape": shape.model_dump()}
    try:
        watch = start_services(trial, shape, endpoints, out, procs)
        result["learner_up"] = sample({"learner": procs["learner"].pid})
        _progress(f"N = {trial.n}: the learner is up; identities joining")
        workers, result["join_failures"] = start_workers(trial, shape, endpoints, out, procs)
        _progress(
            f"N = {trial.n}: identities ready ({len(result['join_failures'])} could not "
            "join); warm-up, then the window"
        )
        time.sleep(trial.warmup_s)
        pids = {name: p.pid for name, p in procs.items()}
        result["start"] = sample(pids)
        broadcast(workers, "mark start", 60)
        end = time.monotonic() + trial.seconds
        while time.monotonic() < end:
            dead = [name for name, p in procs.items() if not p.alive()]
            if dead:
                raise RuntimeError(f"{', '.join(dead)} ended during the window; see {out}")
            time.sleep(min(1.0, max(end - time.monotonic(), 0.0)))
        result["end"] = sample(pids)
        broadcast(workers, "mark end", 60)
        _progress(f"N = {trial.n}: window over; stopping the identities, reading the books")
        stopped = time.time()
        sent: dict[str, dict[str, int]] = {}
        for answer in broadcast(workers, "stop", 120):
            sent.update(json.loads(answer))
        result["sent"] = sent
        result["learner_books"] = wait_books(watch, sent, stopped, timeout_s=60)
        for answer in broadcast(workers, "quit", 120):
            if answer != "done":
                raise RuntimeError(f"a worker answered {answer!r} to quit")
        result["metrics_frames"] = watch.since(0.0)
        result["bad_metrics"] = watch.bad
        result["workers"] = {
            name: json.loads((out / f"{name}.json").read_text()) for name in _names(workers)
        }
        receipts = [np.load(out / f"{name}.npy", allow_pickle=False) for name in _names(workers)]
        result["receipts"] = np.concatenate(receipts).tolist() if receipts else []
        result["statuses"] = {w.name: w.proc.wait(60) for w in workers}
        result["statuses"]["learner"] = procs["learner"].stop(120)  # SIGTERM: it checkpoints
    finally:
        if watch is not None:
            watch.close()
        for p in reversed(list(procs.values())):
            p.stop(10)
    result["cleanup"] = {
        "groups_left": [name for name, p in procs.items() if not p.group_gone()],
        "ports_listening": listening([int(e.rpartition(":")[2]) for e in endpoints]),
        "pids": {name: p.pid for name, p in procs.items()},
        "endpoints": endpoints,
    }
    return result


def _progress(text: str) -> None:
    print(f"{time.strftime('%H:%M:%S')} scale: {text}", file=sys.stderr, flush=True)


def _names(workers: Sequence[Process]) -> list[str]:
    return [w.name for w in workers]


# ---- analysis -------------------------------------------------------------------------------
def window_rates(frames: Sequence[Mapping[str, float]], t0: float, t1: float) -> dict[str, float]:
    """Per second of the learner's ``wall_time`` between its first metrics frame at or after
    ``t0`` and its last at or before ``t1``: updates, transitions consumed (``step``),
    batches arrived and batches its queue dropped; NaN if fewer than two frames fall in."""
    inside = [f for f in frames if t0 <= f["wall_time"] <= t1]
    if len(inside) < 2 or inside[-1]["wall_time"] <= inside[0]["wall_time"]:
        return {k: math.nan for k in ("updates_per_s", "ingest_per_s", "batches_per_s",
                                      "queue_drops_per_s")}  # fmt: skip
    a, b = inside[0], inside[-1]
    dt = b["wall_time"] - a["wall_time"]
    return {
        "updates_per_s": (b["n_updates"] - a["n_updates"]) / dt,
        "ingest_per_s": (b["step"] - a["step"]) / dt,
        "batches_per_s": (b["batches_received"] - a["batches_received"]) / dt,
        "queue_drops_per_s": (b["dropped/queue"] - a["dropped/queue"]) / dt,
    }


def latencies(
    receipts: np.ndarray, joined: Mapping[int, Sequence[Sequence[float]]], t0: float, t1: float
) -> dict[str, Any]:
    """Weights latency in ms (see the module docstring) from ``receipts`` rows
    ``[identity, incarnation, version, published, received]`` (unix seconds) and each
    identity's ``[ready, left]`` intervals: p50, p99, max, the pairs timed and missed, and
    the versions published in the window."""
    receipts = receipts[np.isfinite(receipts[:, 3])] if receipts.size else receipts.reshape(0, 5)
    # One learner incarnation here: the version orders the weights.
    versions = np.unique(receipts[:, 2])
    publish = np.array([receipts[receipts[:, 2] == v, 3].min() for v in versions])
    ns = 1e9
    published = np.stack([versions, publish * ns], axis=1).astype(np.int64)
    in_window = published[(published[:, 1] >= t0 * ns) & (published[:, 1] <= (t1 - 1) * ns)]
    out: list[np.ndarray] = []
    missed = 0
    for ident, intervals in joined.items():
        mine = receipts[receipts[:, 0] == ident]
        got = np.stack([mine[:, 2], mine[:, 4] * ns], axis=1).astype(np.int64)
        for ready, left in intervals:
            left = t1 if math.isnan(left) else min(left, t1)
            a, b = int(max(ready, t0) * ns), int((left - LATENCY_MARGIN_S) * ns)
            lat = broadcast_ms(published, got, a, b)
            timed = int(((published[:, 1] >= a) & (published[:, 1] <= b) & (published[:, 0] > 0))
                        .sum())  # fmt: skip
            missed += timed - lat.size
            out.append(lat)
    lat = np.concatenate(out) if out else np.empty(0)
    return {
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "max_ms": float(lat.max()) if lat.size else math.nan,
        "pairs": int(lat.size),
        "missed": missed,
        "versions_in_window": len(in_window),
    }


def books(
    sent: Mapping[str, Mapping[str, int]], learner: Mapping[str, float]
) -> dict[str, dict[str, int]]:
    """Each identity's books (see the module docstring) from what it ``sent`` (``sent``,
    ``dropped``) and the learner's metrics; ``missing`` 1 where it sent batches and the
    learner has no books of it."""
    out = {}
    for name, b in sent.items():
        received = learner.get(f"received/{name}")
        row = {"sent": int(b["sent"]), "dropped": int(b["dropped"]), "missing": 0}
        if received is None:
            row.update(missing=int(b["sent"] > 0), received=0, gaps=0, tail=int(b["sent"]))
        else:
            row["received"] = int(received)
            row["gaps"] = int(learner.get(f"lost/gaps/{name}", 0.0))
            row["tail"] = int(b["sent"] - learner.get(f"next_seq/{name}", 0.0))
        row["unexplained"] = row["sent"] - row["received"] - row["dropped"]
        row["learner_view"] = row["gaps"] + row["tail"] - row["dropped"]
        out[name] = row
    return out


def _delta(marks: Mapping[str, Mapping[str, float]], key: str) -> float:
    return marks["end"][key] - marks["start"][key]


def summarize(raw: Mapping[str, Any]) -> dict[str, Any]:
    """The measures of one trial's raw results (see the module docstring)."""
    start, end = raw["start"], raw["end"]
    t0, t1 = start["t"], end["t"]
    dt = t1 - t0
    identities = {name: x for w in raw["workers"].values() for name, x in w.items()}
    joined = {int(name.removeprefix("actor")): x["joined"] for name, x in identities.items()}
    receipts = np.array(raw["receipts"], dtype=np.float64).reshape(-1, 5)
    fanout = traffic = 0.0
    for x in identities.values():
        marks = x["marks"]
        span = marks["end"]["t"] - marks["start"]["t"]
        toward = sum(_delta(marks, k) for k in ("weights_bytes", "reply_bytes", "ack_bytes"))
        fanout += toward / span
        traffic += _delta(marks, "sent_bytes") / span
    frames = raw["metrics_frames"]
    metrics_bytes = [f["bytes"] for f in frames]
    in_window = [f for f in frames if t0 <= f["t"] <= t1]
    alive = [f["actors_alive"] for f in in_window]
    metrics_rate = sum(f["bytes"] for f in in_window) / dt
    sockets = sum(
        end["sockets"][k] - start["sockets"].get(k, 0) for k in end["sockets"]
    )  # fmt: skip
    weights_bytes = [
        x["counters"]["weights_bytes"] / x["counters"]["weights"]
        for x in identities.values()
        if x["counters"]["weights"]
    ]
    acks = [x["counters"] for x in identities.values() if x["counters"]["acks"]]
    ack_rate = sum(_delta(x["marks"], "ack_bytes") / dt for x in identities.values())
    cpu = {
        name: (end["cpu"][name] - start["cpu"][name]) / dt
        for name in start["cpu"]
        if not name.startswith("worker")
    }
    cpu["simulator_busiest"] = max(
        ((end["cpu"][n] - start["cpu"][n]) / dt for n in start["cpu"] if n.startswith("worker")),
        default=math.nan,
    )
    cpu["simulator"] = (
        sum(end["cpu"][n] - start["cpu"][n] for n in start["cpu"] if n.startswith("worker")) / dt
    )
    the_books = books(raw["sent"], raw["learner_books"])
    workers = [n for n in start["rss"] if n.startswith("worker")]
    return {
        "n": raw["trial"]["n"],
        "window_s": dt,
        **window_rates(frames, t0, t1),
        "weights": latencies(receipts, joined, t0, t1),
        "bytes_per_s": {
            "toward_identities": fanout,
            "transitions_to_learner": traffic,
            "metrics_to_watcher": metrics_rate,
            "receiving_side_total": fanout + traffic + metrics_rate,
            "router_sockets": sockets / dt if end["sockets"] else math.nan,
            "acks": ack_rate,
        },
        "cpu": cpu,
        "learner_rss_mb": {
            "up": raw["learner_up"]["rss"]["learner"],
            "start": start["rss"]["learner"],
            "end": end["rss"]["learner"],
        },
        "simulator": {
            "processes": len(workers),
            "rss_mb_start": [start["rss"][n] for n in workers],
            "rss_mb_end": [end["rss"][n] for n in workers],
            "threads": [start["threads"][n] for n in workers],
        },
        "join_failures": raw["join_failures"],
        "actors_alive": [min(alive, default=math.nan), max(alive, default=math.nan)],
        "frame_bytes": {
            "weights": float(np.mean(weights_bytes)) if weights_bytes else math.nan,
            "metrics_min": min(metrics_bytes, default=math.nan),
            "metrics_max": max(metrics_bytes, default=math.nan),
            "ack_min": min((c["ack_min"] for c in acks), default=math.nan),
            "ack_max": max((c["ack_max"] for c in acks), default=math.nan),
        },
        "books": _book_totals(the_books),
        "books_by_identity": the_books,
        "identities": {
            "without_weights": sorted(
                n for n, x in identities.items() if not x["counters"]["weights"]
            ),
            "bad_frames": sum(
                x["counters"]["bad_weights"] + x["counters"]["bad_acks"]
                for x in identities.values()
            )
            + raw["bad_metrics"],
            "joins": sum(x["counters"]["joins"] for x in identities.values()),
            "polls": sum(x["counters"]["polls"] for x in identities.values()),
            "alive_events": sum(x["counters"]["alive_events"] for x in identities.values()),
        },
        "learner": {k: raw["learner_books"].get(k, math.nan) for k in LearnerWatch.FIELDS},
        "statuses": raw["statuses"],
        "cleanup": raw["cleanup"],
    }


def _book_totals(by_identity: Mapping[str, Mapping[str, int]]) -> dict[str, int]:
    keys = ("sent", "received", "dropped", "gaps", "tail", "missing")
    totals = {k: sum(b[k] for b in by_identity.values()) for k in keys}
    totals["unbalanced"] = sum(
        1 for b in by_identity.values() if b["unexplained"] or b["learner_view"] or b["missing"]
    )
    return totals


def targets(
    summaries: Sequence[Mapping[str, Any]], publish_hz: float | None
) -> list[dict[str, Any]]:
    """The issue's targets, checked against the N = 1 run of the same invocation (absent:
    those that need it are not checked)."""
    base = next((s for s in summaries if s["n"] == 1), None)
    out = []
    for s in summaries:
        n = s["n"]
        row: dict[str, Any] = {"n": n}
        if base is not None and base["updates_per_s"] > 0:
            row["updates_ratio"] = s["updates_per_s"] / base["updates_per_s"]
            if n == TARGET_UPDATES_N:
                row["updates_ok"] = row["updates_ratio"] >= TARGET_UPDATES_RATIO
        row["p99_ok"] = s["weights"]["p99_ms"] < TARGET_P99_MS
        rss = s["learner_rss_mb"]
        row["rss_growth_mb"] = rss["end"] - rss["start"]
        row["rss_ok"] = row["rss_growth_mb"] < TARGET_RSS_MB
        if publish_hz is not None:
            bound = s["frame_bytes"]["weights"] * publish_hz * n + s["bytes_per_s"]["acks"]
            row["fanout_ratio"] = s["bytes_per_s"]["toward_identities"] / bound
            row["fanout_ok"] = row["fanout_ratio"] <= TARGET_FANOUT_RATIO
        out.append(row)
    return out


# ---- report -----------------------------------------------------------------------------------
def _f(x: float, digits: int = 0) -> str:
    return "n/a" if x is None or not math.isfinite(x) else f"{x:,.{digits}f}"


def markdown(report: Mapping[str, Any]) -> str:
    """The tables of ``scale.md``."""
    head = report["head"]
    lines = [
        f"# Scale: {head['workload']} ({head['config']}), {head['routers']} router(s)",
        "",
        f"Window {head['seconds']:.0f} s after {head['warmup_s']:.0f} s, identities at most "
        f"{head['rate_hz']:g} batches/s each, churn {head['churn_per_min']:g}/min, "
        f"{head['per_process']} identities a process, each decoding 1 weights frame in "
        f"{head.get('check_every', 1)} in full; weights {head['weights_kib']:.1f} KiB, "
        f"learner.publish_hz {head['publish_hz']}.",
        "",
        "| N | updates/s | ingest transitions/s | weights p50 ms | p99 ms | toward identities "
        "MB/s | router sockets MB/s | CPU router | CPU learner | CPU simulators "
        "| learner RSS MiB (start, end) | metrics frame KiB | ack B | dropped | gaps "
        "| unbalanced |",
        "|" + "---|" * 16,
    ]
    for s in report["summaries"]:
        rss = s["learner_rss_mb"]
        b = s["bytes_per_s"]
        router_cpu = sum(v for k, v in s["cpu"].items() if k.startswith("router"))
        lines.append(
            f"| {s['n']} | {_f(s['updates_per_s'], 1)} | {_f(s['ingest_per_s'])} "
            f"| {_f(s['weights']['p50_ms'], 1)} | {_f(s['weights']['p99_ms'], 1)} "
            f"| {_f(b['toward_identities'] / 1e6, 2)} | {_f(b['router_sockets'] / 1e6, 2)} "
            f"| {router_cpu:.0%} | {s['cpu']['learner']:.0%} | {s['cpu']['simulator']:.0%} "
            f"| {_f(rss['start'])}, {_f(rss['end'])} "
            f"| {_f(s['frame_bytes']['metrics_max'] / 1024, 1)} "
            f"| {_f(s['frame_bytes']['ack_max'])} | {s['books']['dropped']} "
            f"| {s['books']['gaps']} | {s['books']['unbalanced']} |"
        )
    for n, error in report["errors"].items():
        lines.append(f"\nN = {n} failed: {error}")
    for s in report["summaries"]:
        if s["cpu"]["simulator_busiest"] >= SATURATED:
            lines.append(
                f"\nN = {s['n']}: a simulator process used {s['cpu']['simulator_busiest']:.0%} "
                "of a core: its identities' receipts wait for its GIL, so the latencies are in "
                "part the simulator's (try a smaller --per-process)."
            )
        if s["join_failures"] or s["actors_alive"][0] < s["n"] - len(s["join_failures"]):
            lines.append(
                f"\nN = {s['n']}: {len(s['join_failures'])} identities could not join; the "
                f"learner's metrics counted {_f(s['actors_alive'][0])} to "
                f"{_f(s['actors_alive'][1])} actors alive in the window."
            )
    lines += [
        "",
        "Targets (against N = 1 of this invocation):",
        "",
        "| N | updates/s / N=1 | p99 < 250 ms | RSS growth MiB (< 100) "
        "| fan-out / bound (<= 1.2) |",
        "|---|---|---|---|---|",
    ]
    for t in report["targets"]:
        ratio = _f(t.get("updates_ratio", math.nan), 2)
        if "updates_ok" in t:
            ratio += " (target >= 0.8: " + ("met" if t["updates_ok"] else "missed") + ")"
        fan = _f(t.get("fanout_ratio", math.nan), 2)
        lines.append(
            f"| {t['n']} | {ratio} | {'met' if t['p99_ok'] else 'missed'} "
            f"| {_f(t['rss_growth_mb'], 1)} | {fan} |"
        )
    return "\n".join(lines) + "\n"


def plot(report: Mapping[str, Any], path: Path) -> None:
    """``scale.png``: each measure against N (log scale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = report["summaries"]
    n = [x["n"] for x in s]
    panels = {
        "updates/s": [x["updates_per_s"] for x in s],
        "ingest transitions/s": [x["ingest_per_s"] for x in s],
        "weights latency ms (p50, p99)": (
            [x["weights"]["p50_ms"] for x in s],
            [x["weights"]["p99_ms"] for x in s],
        ),
        "MB/s toward identities, router sockets": (
            [x["bytes_per_s"]["toward_identities"] / 1e6 for x in s],
            [x["bytes_per_s"]["router_sockets"] / 1e6 for x in s],
        ),
        "CPU (cores): router, learner": (
            [sum(v for k, v in x["cpu"].items() if k.startswith("router")) for x in s],
            [x["cpu"]["learner"] for x in s],
        ),
        "learner RSS MiB (start, end)": (
            [x["learner_rss_mb"]["start"] for x in s],
            [x["learner_rss_mb"]["end"] for x in s],
        ),
    }
    fig, axes = plt.subplots(2, 3, figsize=(13, 7))
    for ax, (title, ys) in zip(axes.flat, panels.items(), strict=True):
        for y in ys if isinstance(ys, tuple) else (ys,):
            ax.plot(n, y, marker="o")
        ax.set_xscale("log", base=2)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("N identities")
    fig.suptitle(f"Scale: {report['head']['workload']}, {report['head']['routers']} router(s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ---- command line ---------------------------------------------------------------------------
def _actors(text: str) -> list[int]:
    values = [int(x) for x in text.split(",") if x.strip()]
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(f"a list of N >= 1, got {text!r}")
    return values


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--worker"]:
        worker_main(WorkerSpec.model_validate_json(argv[1]))
        sys.stdout.flush()
        os._exit(0)  # the sessions are closed; torch's interpreter teardown takes seconds
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--actors", type=_actors, default=[1, 8, 32, 128, 512], metavar="N,N")
    parser.add_argument("--seconds", type=float, default=30.0, help="the window, each N")
    parser.add_argument("--warmup", type=float, default=5.0, help="seconds before the window")
    parser.add_argument("--workload", choices=sorted(WORKLOADS), default="wahba_sac")
    parser.add_argument("--config", default=None, help="a config instead of the workload's")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--routers", type=int, choices=(1, 2), default=1)
    parser.add_argument("--rate", type=float, default=10.0, help="batches/s per identity, most")
    parser.add_argument("--churn", type=float, default=0.0, help="leaves per identity a minute")
    parser.add_argument("--away-s", type=float, default=1.0, help="how long a leave lasts")
    parser.add_argument("--per-process", type=int, default=64, help="identities a process")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--check-every",
        type=_positive,
        default=1,
        metavar="K",
        help="decode 1 broadcast weights frame in K in full (the first always); the others "
        "are ordered by their header alone (default 1: every frame, as a real actor)",
    )
    parser.add_argument("--out", type=Path, default=None, help="scale.json, .md, .png here")
    parser.add_argument("--runs", type=Path, default=None, help="logs and run dirs (default tmp)")
    args = parser.parse_args(argv)
    from services.config import load_config

    config = args.config or WORKLOADS[args.workload]
    publish_hz = load_config(config, args.sets).learner.publish_hz
    runs = args.runs or Path(tempfile.mkdtemp(prefix="bpp-scale-"))
    report: dict[str, Any] = {
        "head": {
            "workload": args.workload if args.config is None else Path(config).stem,
            "config": config,
            "sets": args.sets,
            "routers": args.routers,
            "seconds": args.seconds,
            "warmup_s": args.warmup,
            "rate_hz": args.rate,
            "churn_per_min": args.churn,
            "per_process": args.per_process,
            "check_every": args.check_every,
            "publish_hz": publish_hz,
            "runs": str(runs),
        },
        "summaries": [],
        "errors": {},
        "raw": [],
    }
    for n in args.actors:
        trial = Trial(
            config, tuple(args.sets), n, args.seconds, args.warmup, args.rate, args.churn,
            args.away_s, args.routers, args.per_process, args.seed, args.check_every,
        )  # fmt: skip
        _progress(f"N = {n} ({runs / f'n{n}'})")
        try:
            result = run_trial(trial, runs / f"n{n}")
        except RuntimeError as err:  # a process failed or did not answer: the next N runs
            _progress(f"N = {n} failed: {err}")
            report["errors"][str(n)] = str(err)
        else:
            report["summaries"].append(summarize(result))
            # The receipts stay in the runs' directories (worker<k>.npy).
            report["raw"].append({k: v for k, v in result.items() if k != "receipts"})
        report["targets"] = targets(report["summaries"], publish_hz)
        text = write_report(report, args.out)  # after each N: a later failure loses nothing
    print(text)


def write_report(report: dict[str, Any], out: Path | None) -> str:
    """Write ``scale.json``, ``scale.md`` and (once some N succeeded) ``scale.png`` to
    ``out``; returns ``scale.md``'s text."""
    weights = [s["frame_bytes"]["weights"] for s in report["summaries"]]
    report["head"]["weights_kib"] = float(np.nanmean(weights)) / 1024 if weights else math.nan
    text = markdown(report)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "scale.json").write_text(json.dumps(_json_safe(report), indent=1))
        (out / "scale.md").write_text(text)
        if report["summaries"]:
            plot(report, out / "scale.png")
    return text


def _json_safe(value: Any) -> Any:
    """``value`` with NaN and infinities as None (strict JSON)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    return value


if __name__ == "__main__":
    main()
