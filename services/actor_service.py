"""The actor service: an :class:`~services.actor.Actor` streaming over a :class:`Transport`.

One loop (:meth:`ActorService.run`), built from :meth:`ActorService.step`::

    swap in the newest weights (if any arrived)        never waits for the learner
    batch = actor.collect(k)                           k = actor.steps_per_batch (PPO: n_steps)
    outbox.send(encode(batch))                         bounded; the oldest drops, counted

Before its first batch the actor asks the learner for its latest weights
(``bpp/<run>/weights/latest``), retrying with a back-off and logging
"waiting for the learner at <endpoint>" every few seconds. After that it
never blocks on the learner, with one exception that is the definition of
PPO: once it has sent ``ppo.max_policy_lag + 1`` rollout segments with
version ``v`` (one, for synchronous PPO) it waits for a newer version
before collecting again, since the learner could not use more data of ``v``.
The learner's weights are put with ``CongestionControl.DROP`` (a reader that
stops must not stall the learner), so an actor that was slow may miss one:
while it waits for newer weights, and whenever none came for
``actor.weights_poll_s``, it asks ``weights/latest`` again, naming the
weights it has, so that only newer ones come back.

**Without a learner.** The actor watches the learner's liveliness token
(``bpp/<run>/alive/learner/*``). While none is alive, after one was, it keeps
stepping but drops each transition batch instead of sending it, counted in
``dropped/no_learner``; the batches keep their sequence numbers, so the next
learner counts them as gaps too. Its memory stays what it was: nothing
queues. It goes on sending as soon as a learner is back, and swaps in that
learner's weights when they arrive: each start of a learner has an
incarnation no earlier start of the run had, so its weights supersede the
old ones even when its version counter went back. (PPO actors wait for
newer weights after ``max_policy_lag + 1`` segments, as always.) This needs
the actor's role to be allowed to watch ``alive/**``; where the router's
access control denies it, the actor never sees the learner go.

**A failing env.** An env whose step raises is rebuilt, its episode in
flight dropped and the batch in progress discarded (``env_failures``,
``dropped/env_steps``); see :meth:`services.actor.Actor.collect`.

**Warm-up.** SAC acts uniformly at random until the learner's first update
(weights version 0 means "not trained yet"), so ``sac.learning_starts``
counts transitions across all actors, as one SB3 process counts its own.

**Identity.** Actor ``I`` sends as ``actor<I>`` on
``bpp/<run>/transitions/actor<I>``, numbers its batches ``seq = 0, 1, ...``
(``first_seq = 0``) under an ``actor_start`` drawn at random when the process
starts, and draws its policy noise from its own torch generator, seeded from
``(seed, I)``, so two actors of one run never produce the same stream. A
restarted actor has a new ``actor_start``: the learner sees a new stream
beginning at 0, not a replay.

**Pacing** (``actor.max_unconsumed``). The learner acknowledges on
``bpp/<run>/acks/<actor>``, to each actor alone, the last batch of that
actor's stream it is done with (taken, or dropped by its queue: a dropped
batch is never taken, so it must not hold the actor) and whether it takes data
at all (not while SAC's rate limiter owes it updates). The actor waits while
more than ``max_unconsumed`` of its batches are on their way to the learner
or in its queue, or while the learner takes no data, as long as the learner
acknowledged within 2 s.

**A broken session.** If the outbox's put raises a ``BaseException`` (a
Zenoh panic), the outbox logs it and stops, and :meth:`ActorService.run`
raises :class:`OutboxFailedError`: the process ends with an error, and
``bpp launch`` (or the container runtime) restarts it.

**Evaluation** (``--eval``): instead of training data, the actor runs the
mode action on ``eval_episodes`` episodes with each newer version (at most
every ``actor.eval_interval_s``) and publishes them on ``bpp/<run>/eval/<actor>``.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import secrets
import threading
import time
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from services.actor import Actor
from services.config import RunConfig
from services.messages import EpisodeReport, MetricsReport, TransitionBatch, Weights
from services.rollout import run_episodes, summarize
from services.transport import Outbox, Transport
from services.wire import (
    MAX_ACTOR_START,
    Limits,
    WireError,
    decode_metrics,
    decode_weights,
    encode_episodes,
    encode_metrics,
    encode_transitions,
)

__all__ = ["ActorService", "OutboxFailedError", "actor_name"]

_log = logging.getLogger(__name__)


class OutboxFailedError(RuntimeError):
    """The actor's outbox stopped: its session raised a panic (see :class:`Outbox`)."""


def actor_name(index: int) -> str:
    """The id actor ``index`` sends as: ``actor<index>`` (a Zenoh key segment of at most
    :data:`services.wire.MAX_ID_LENGTH` characters, so ``index < 10**59``)."""
    if index < 0:
        raise ValueError(f"actor index must be >= 0, got {index}")
    name = f"actor{index}"
    if len(name) > 64:
        raise ValueError(f"actor index {index} gives an id of over 64 characters")
    return name


class ActorService:
    """An actor, its weights subscription and its outbox; see the module docstring.

    Args:
        config: the run config.
        transport: an open transport of the run.
        index: this actor's unique index.
        evaluation: run the evaluation loop instead of producing training data.
        threaded_outbox: send through a background :class:`Outbox` (processes); False
            sends inline in the caller's thread (single-process mode, deterministic).
        steps_per_batch: vector steps per batch; default ``actor.steps_per_batch``
            (PPO: ``ppo.n_steps``).
        envs: environments to own instead of building ``config.env`` (tests).
        actor_start: this process's stream id (default: drawn at random, below 2**53).
    """

    def __init__(
        self,
        config: RunConfig,
        transport: Transport,
        index: int,
        evaluation: bool = False,
        threaded_outbox: bool = True,
        steps_per_batch: int | None = None,
        envs: Any = None,
        actor_start: int | None = None,
    ) -> None:
        self.config = config
        self.transport = transport
        self.index = index
        self.name = actor_name(index)
        self.evaluation = evaluation
        self.limits = Limits.from_config(config.transport)
        warmup = config.sac.learning_starts if config.algo == "sac" else 0
        self.actor = Actor(config, index, random_steps=0, envs=envs, actor_id=self.name)
        self.warmup = warmup > 0
        self.generator = torch.Generator().manual_seed(
            int(np.random.SeedSequence([config.seed, index, 7]).generate_state(1)[0])
        )
        self.manifest = _manifest(self.actor)
        self.outbox = Outbox(transport, config.actor.outbox) if threaded_outbox else None
        if steps_per_batch is None:
            ppo = config.algo == "ppo"
            steps_per_batch = config.ppo.n_steps if ppo else config.actor.steps_per_batch
        self.steps_per_batch = steps_per_batch
        self.seq = 0
        self.actor_start = (
            secrets.randbelow(MAX_ACTOR_START + 1) if actor_start is None else actor_start
        )
        # PPO: how many segments went out with the weights in use.
        self.sent: tuple[tuple[int, int], int] = ((-1, -1), 0)
        self.weights_rejected: dict[str, int] = {}
        self.weights_loaded = 0
        self.eval_version: tuple[int, int] | None = None
        self._latest: Weights | None = None
        self._arrived = threading.Event()  # weights came since wait_for_weights last looked
        self._lock = threading.Lock()
        self._started = time.monotonic()
        self._last_metrics = 0.0
        self.acked = -1  # our last batch the learner is done with (taken or dropped)
        self.learner_taking = True  # whether the learner takes data (its last ack says)
        self._acked_at = -math.inf
        self.paced_s = 0.0  # time spent waiting for the learner (actor.max_unconsumed)
        self.learners: set[str] = set()  # learner tokens alive
        self.learner_gone = False  # a learner left and none is alive
        self.dropped_no_learner = 0
        self.weights_polls = 0
        self._weights_at = time.monotonic()  # when weights last came, or were last asked for
        transport.subscribe_weights(self._on_weights)
        if config.actor.max_unconsumed is not None:
            transport.subscribe("acks", self._on_acks, source=self.name)
        transport.watch_alive(self._on_alive)
        transport.declare_alive("actor", self.name)

    # ---- weights ------------------------------------------------------------------
    def _on_weights(self, payload: bytes) -> None:
        """Transport thread: decode, validate against our own layout, keep the newest."""
        try:
            weights = decode_weights(payload, self.config.run_id, self.manifest, self.limits)
        except WireError as err:
            with self._lock:
                key = str(err.reason)
                self.weights_rejected[key] = self.weights_rejected.get(key, 0) + 1
            _log.warning("%s: rejected weights: %s", self.name, err)
            return
        if weights.stamp < self.version:
            # Older than the weights in use: a stale learner, a late delivery, or a forgery.
            with self._lock:
                self.weights_rejected["stale"] = self.weights_rejected.get("stale", 0) + 1
            _log.warning(
                "%s: ignored weights %s, older than %s in use", self.name, weights.stamp,
                self.version,
            )  # fmt: skip
            return
        with self._lock:
            if self._latest is None or weights.stamp > self._latest.stamp:
                self._latest = weights
            self._weights_at = time.monotonic()
        self._arrived.set()

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        """Transport thread: track the learner's liveliness (see "Without a learner")."""
        if role != "learner":
            return
        with self._lock:
            if alive:
                self.learners.add(ident)
            else:
                self.learners.discard(ident)
            was_gone, self.learner_gone = self.learner_gone, not self.learners
            if was_gone and alive:  # what went before is no new learner's to take
                self.acked = max(self.acked, self.seq - 1)
        if self.learner_gone and not was_gone:
            _log.warning(
                "%s: the learner (%s) is gone; dropping batches, counted in "
                "dropped/no_learner, until one is back", self.name, ident,
            )  # fmt: skip
        elif was_gone and alive:
            _log.info("%s: learner %s is back; sending again", self.name, ident)

    def _on_acks(self, source: str, payload: bytes) -> None:
        """Our acknowledgement: ``{"seq", "start", "done", "taking"}``: the last batch the
        learner is done with (``done``; taken or dropped) of the stream ``start`` (-1: none
        yet), and whether it takes data now. One of another stream (our predecessor's) says
        that the learner is alive, and whether it takes data. From a learner that sends no
        ``done`` (an older one), ``seq``, the last batch taken, counts."""
        try:
            report = decode_metrics(payload, self.config.run_id, self.limits, source=self.name)
        except WireError as err:
            _log.warning("%s: rejected an acknowledgement: %s", self.name, err)
            return
        values = report.values
        done, start = values.get("done", values.get("seq")), values.get("start")
        taking = values.get("taking", 1.0)
        with self._lock:
            self._acked_at = time.monotonic()
            self.learner_taking = taking != 0.0
            if done is not None and start == self.actor_start and math.isfinite(done):
                self.acked = int(done)

    def wait_for_learner(self, stop: Any, ack_timeout_s: float = 2.0) -> None:
        """Flow control: while more than ``actor.max_unconsumed`` of our batches are on
        their way to, or waiting in, a learner that acknowledged recently, or while that
        learner takes no data, wait; never for an absent one."""
        window = self.config.actor.max_unconsumed
        if window is None:
            return
        start = time.monotonic()
        while not stop.is_set():
            with self._lock:
                ahead = self.seq - 1 - self.acked
                live = time.monotonic() - self._acked_at < ack_timeout_s
                taking = self.learner_taking
            if (ahead <= window and taking) or not live:
                break
            stop.wait(0.002)
        self.paced_s += time.monotonic() - start

    def _apply_newest(self) -> bool:
        with self._lock:
            latest, self._latest = self._latest, None
        if latest is None:
            return False
        incarnation = self.actor.incarnation
        if not self.actor.load_weights(latest):
            return False
        self.weights_loaded += 1
        if 0 <= incarnation < latest.incarnation:
            _log.info(
                "%s: following the restarted learner (incarnation %d, version %d)",
                self.name, latest.incarnation, latest.version,
            )  # fmt: skip
        return True

    def wait_for_weights(self, stop: threading.Event, poll_s: float = 0.5) -> bool:
        """Ask for the learner's latest weights until some arrive (True) or ``stop`` (False)."""
        last_log = -1e9
        delay = 0.1
        while not stop.is_set():
            self._arrived.clear()
            if self._apply_newest():
                return True
            payload = self.transport.fetch_weights(timeout_s=poll_s)
            if payload is not None:
                self._on_weights(payload)
                if self._apply_newest():
                    return True
            now = time.monotonic()
            if now - last_log >= 5.0:
                _log.warning(
                    "%s: waiting for the learner at %s",
                    self.name,
                    ", ".join(self.config.transport.connect) or "(in-process)",
                )
                last_log = now
            # Woken at once by a learner's first publish; stop is seen within a second.
            self._arrived.wait(delay)
            delay = min(2 * delay, 1.0)
        return False

    @property
    def version(self) -> tuple[int, int]:
        """``(incarnation, version)`` of the weights in use; ``(-1, -1)`` before any."""
        return self.actor.incarnation, self.actor.version

    # ---- one iteration ----------------------------------------------------------------
    def _send(self, channel: str, payload: bytes) -> None:
        if self.outbox is not None:
            self.outbox.send(channel, self.name, payload)
        else:
            self.transport.put(channel, self.name, payload)

    def must_wait(self) -> bool:
        """PPO: ``max_policy_lag + 1`` segments went out with these weights; wait for newer.

        Synchronous PPO (lag 0) sends one segment per version; with lag ``k``
        an actor collects ``k`` more while the learner trains, which is as far
        ahead as the learner can still use.
        """
        version, count = self.sent
        return (
            self.config.algo == "ppo"
            and version == self.version
            and count > self.config.ppo.max_policy_lag
        )

    def poll_weights(self, timeout_s: float = 0.5) -> bool:
        """Ask ``weights/latest`` if no weights came for ``actor.weights_poll_s`` (a publish
        dropped while this actor was slow to read); True if newer ones came of it."""
        with self._lock:
            due = time.monotonic() - self._weights_at >= self.config.actor.weights_poll_s
            gone = self.learner_gone
            if due:
                self._weights_at = time.monotonic()
        if not due or gone:
            return False
        self.weights_polls += 1
        # Only newer weights come back: unchanged ones are not sent again.
        have = self.version if self.version >= (0, 0) else None
        payload = self.transport.fetch_weights(timeout_s=timeout_s, newer_than=have)
        if payload is not None:
            self._on_weights(payload)
        return self._apply_newest()

    def step(self) -> TransitionBatch | None:
        """Swap in newer weights, then collect and send one batch; None if it must wait."""
        self._apply_newest()
        if self.must_wait():
            self.poll_weights()
            return None
        warmup = self.warmup and self.actor.version <= 0
        with torch.random.fork_rng(devices=[]):
            torch.set_rng_state(self.generator.get_state())
            batch = self.actor.collect(self.steps_per_batch, warmup=warmup)
            self.generator.set_state(torch.get_rng_state())
        batch = dataclasses.replace(
            batch,
            seq=self.seq,
            incarnation=self.actor.incarnation,
            actor_start=self.actor_start,
            first_seq=0,
        )
        self.seq += 1
        with self._lock:
            gone = self.learner_gone
            if gone:  # no one will take it: for the pacing it is consumed
                self.acked = max(self.acked, batch.seq)
        if gone:
            self.dropped_no_learner += 1
        else:
            self._send("transitions", encode_transitions(batch, self.config.run_id))
        if batch.episode_return.size:
            self._send("episodes", encode_episodes(self._episode_report(batch), self.config.run_id))
        version, count = self.sent
        self.sent = (self.version, count + 1 if version == self.version else 1)
        return batch

    def _episode_report(self, batch: TransitionBatch) -> EpisodeReport:
        k = batch.episode_return.shape[0]
        return EpisodeReport(
            actor_id=self.name,
            kind="train",
            step=self.actor.steps,
            policy_version=batch.policy_version,
            incarnation=self.actor.incarnation,
            returns=batch.episode_return,
            lengths=batch.episode_length,
            successes=batch.episode_success,
            angle_errors=np.full(k, np.nan, dtype=np.float32),
        )

    def evaluate_newest(self, eval_group: Any) -> bool:
        """``--eval``: evaluate the newest weights once, if newer than the last evaluated."""
        self._apply_newest()
        if self.actor.version < 0 or self.eval_version == self.version:
            return False
        n = self.config.eval_episodes
        episodes = run_episodes(self.actor.policy, eval_group, n)
        report = EpisodeReport(
            actor_id=self.name,
            kind="eval",
            step=self.actor.steps,
            policy_version=self.actor.version,
            incarnation=self.actor.incarnation,
            returns=np.asarray(episodes.returns[:n], dtype=np.float64),
            lengths=np.asarray(episodes.lengths[:n], dtype=np.int64),
            successes=np.asarray(episodes.successes[:n], dtype=np.float32),
            angle_errors=np.asarray(episodes.angle_errors[:n], dtype=np.float32),
        )
        self._send("eval", encode_episodes(report, self.config.run_id))
        self.eval_version = self.version
        _log.info(
            "%s: evaluated version %d: %s", self.name, self.actor.version, summarize(episodes, n)
        )
        return True

    def metrics(self) -> dict[str, float]:
        """What this actor reports on ``bpp/<run>/metrics/<actor>``."""
        elapsed = max(time.monotonic() - self._started, 1e-9)
        out = {
            "steps": float(self.actor.steps),
            "steps_per_s": self.actor.steps / elapsed,
            "version": float(self.actor.version),
            "incarnation": float(self.actor.incarnation),
            "batches_sent": float(self.seq),
            "weights_loaded": float(self.weights_loaded),
            "weights_polls": float(self.weights_polls),
            "paced_s": self.paced_s,
            "dropped/no_learner": float(self.dropped_no_learner),
            "env_failures": float(self.actor.group.failures),
            "dropped/env_steps": float(self.actor.steps_dropped),
        }
        if self.outbox is not None:
            out["dropped/outbox"] = float(self.outbox.dropped)
            out["dropped/outbox/transitions"] = float(
                self.outbox.dropped_by_channel.get("transitions", 0)
            )
            out["outbox_len"] = float(len(self.outbox))
            out["outbox_failures"] = float(self.outbox.failures)
        with self._lock:
            for reason, count in self.weights_rejected.items():
                out[f"rejected_weights/{reason}"] = float(count)
        return out

    def publish_metrics(self, every_s: float) -> None:
        """Publish :meth:`metrics` if ``every_s`` seconds passed since the last (0: now)."""
        now = time.monotonic()
        if now - self._last_metrics < every_s:
            return
        self._last_metrics = now
        report = MetricsReport(
            source=self.name, step=self.actor.steps, wall_time=time.time(), values=self.metrics()
        )
        self._send("metrics", encode_metrics(report, self.config.run_id))

    # ---- the process loop -----------------------------------------------------------
    def _check_outbox(self) -> None:
        if self.outbox is not None and self.outbox.failure is not None:
            err = self.outbox.failure
            raise OutboxFailedError(
                f"{self.name}: the outbox stopped after a put raised {type(err).__name__}: {err}"
            )

    def run(self, stop: threading.Event, eval_group: Any = None) -> None:
        """Until ``stop``: wait for weights, then produce (or evaluate) and publish.

        Raises :class:`OutboxFailedError` once the outbox has stopped (the process must end
        and be restarted)."""
        if not self.wait_for_weights(stop):
            return
        _log.info(
            "%s: acting with weights version %d (incarnation %d), %.2f s after it started",
            self.name, self.actor.version, self.actor.incarnation,
            time.monotonic() - self._started,
        )  # fmt: skip
        metrics_every = self.config.learner.metrics_every_s
        last_eval = -1e9
        while not stop.is_set():
            self._check_outbox()
            if self.evaluation:
                now = time.monotonic()
                if now - last_eval >= self.config.actor.eval_interval_s and self.evaluate_newest(
                    eval_group
                ):
                    last_eval = now
                else:
                    stop.wait(0.05)
            else:
                self.wait_for_learner(stop)
                if self.step() is None:
                    stop.wait(0.002)  # PPO: newer weights are on their way
                else:
                    self.poll_weights()
            self.publish_metrics(metrics_every)
        self.publish_metrics(0.0)  # the final counts, for whoever keeps the books

    # ---- checkpoints ----------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """What a resumed ``bpp train`` needs to go on as the same actor: the
        :class:`~services.actor.Actor`'s state (``"actor"``) and, under
        ``"actor_service"``, the batch sequence number, the stream (``actor_start``) and
        the warm-up generator's state. The process's generators are the caller's."""
        return {
            "actor": self.actor.state_dict(),
            "actor_service": {
                "seq": self.seq,
                "actor_start": self.actor_start,
                "generator": self.generator.get_state(),
            },
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`state_dict`'s output (one without ``actor_start``, from before it
        was kept, keeps this actor's)."""
        self.actor.load_state_dict(state["actor"])
        service = state["actor_service"]
        self.seq = int(service["seq"])
        # The same actor goes on: its stream too, so the learner's books see no restart.
        self.actor_start = int(service.get("actor_start", self.actor_start))
        self.generator.set_state(service["generator"])

    def close(self) -> None:
        if self.outbox is not None:
            self.outbox.close(flush_s=1.0)
        self.actor.close()


def _manifest(actor: Actor) -> tuple[Any, ...]:
    from services.messages import to_flat

    return to_flat(actor.policy.state_dict(), 0).manifest
