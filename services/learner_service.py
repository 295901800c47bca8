"""The learner service: a :class:`~services.learner.Learner` fed over a :class:`Transport`.

Data path, on the transport's thread (:meth:`LearnerService.on_transitions`)::

    frame -> decode + validate (services.wire) -> per-actor sequence check -> bounded queue

A frame that fails validation is counted under ``rejected/<reason>`` and
changes nothing else. A full queue drops its *oldest* batch
(``dropped/queue``); a jump in an actor's sequence numbers counts the batches
in between as lost (``lost/gaps``). Per actor, ``received/<actor>``,
``lost/gaps/<actor>`` and ``next_seq/<actor>`` close its books: of an
actor that never restarted, ``next_seq = received + gaps + s0``, with ``s0``
the number of the first batch that arrived (batches lost before it, such as
an outbox's drops at start-up, are not counted as gaps).

Main loop (:meth:`LearnerService.step`, run by :meth:`LearnerService.run`)::

    drain the queue into the learner (replay buffer / rollout)
    train what the schedule allows            SAC: a rate limiter; PPO: full rollouts
    publish weights every learner.publish_every updates
    log, evaluate, checkpoint on their schedules (env steps consumed)

**SAC's rate limiter** (as Reverb's): the gradient steps due are
:attr:`bpp.algos.SAC.updates_due`, the schedule of ``sac.replay_ratio`` or
``train_freq``/``gradient_steps`` applied to the transitions received from
all actors. The learner waits for data when it is ahead, and takes no more
data while it owes more than ``learner.max_backlog`` steps: then the ingest
queue fills and drops its oldest batches (``dropped/queue``), so the replay
ratio holds and the data the learner could not use is counted. The ratio
achieved is reported (``replay_ratio``), as are env steps consumed per
second.

**PPO** trains whenever a rollout is full. With ``ppo.max_policy_lag = 0``
(synchronous) data from older versions is dropped and counted
(``stale_dropped``), and actors wait for new weights after each segment.

**Incarnation.** Each start of the learner is an incarnation: 0 for a new
run, one more than the checkpoint's on ``--resume``. Weights carry it, so
actors follow a restarted learner whose version counter went back.

**Outputs** in ``run_dir = output_dir / run_id``: ``config.yaml``,
``metrics.jsonl`` (``"kind"`` ``"train"`` every ``log_every`` env steps,
``"eval"`` at each evaluation) and ``checkpoints/``. Metrics are also
published on ``bpp/<run>/metrics/learner``: every ``learner.metrics_every_s``,
with each ``train`` record (the same values), and after each evaluation of
its own (the record's fields prefixed ``eval/``) and after each checkpoint
(``checkpoint/step``, ``checkpoint/version``). With each evaluation goes
the policy probe (:mod:`services.probe`) on ``bpp/<run>/probe/learner``,
also every ``eval_every`` steps when an evaluation actor evaluates instead.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import yaml

from envs import WahbaBatch, make_from_config
from envs.factory import WAHBA
from envs.spaces import spaces_from_config
from services.actor import EnvGroup, Episodes, evaluate, sent_obs_shape, summarize
from services.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from services.config import ConfigError, RunConfig, with_legacy_head
from services.learner import Learner
from services.messages import EpisodeReport, MetricsReport, TransitionBatch
from services.probe import EvalTrace, Prober
from services.transport import Transport
from services.wire import (
    Limits,
    TransitionSpec,
    WireError,
    decode_episodes,
    decode_transitions,
    encode_metrics,
    encode_probe,
    encode_weights,
)

__all__ = [
    "EVAL_ACTOR_INDEX",
    "RESUMABLE_CHANGES",
    "LearnerService",
    "build_eval_group",
    "env_spaces",
    "quaternion_slot",
]

_log = logging.getLogger(__name__)

#: Config fields a resumed run may change; any other difference is an error.
RESUMABLE_CHANGES = frozenset(
    {
        "total_steps",
        "eval_every",
        "eval_episodes",
        "checkpoint_every",
        "log_every",
        "progress",
        "output_dir",
        "threads",
        "transport",
        "learner",
        "actor",
        "dashboard",
    }
)
#: Batches whose policy-version lag the lag metrics summarise.
RECENT_BATCHES = 1_000
#: Actor index whose episode seeds the evaluation episodes use (no training actor has it).
EVAL_ACTOR_INDEX = 1_000_000


def _json_safe(record: Mapping[str, Any]) -> dict[str, Any]:
    """NaN and inf as None, so that every line is strict JSON."""
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()
    }


def _crossed(before: int, after: int, every: int) -> bool:
    return every > 0 and after // every > before // every


def build_eval_group(config: RunConfig) -> EnvGroup:
    """The evaluation envs: one WahbaBatch of ``eval_episodes`` problems, or one env."""
    if config.env.name == WAHBA:
        env: Any = WahbaBatch(config.eval_episodes, config.env.wahba)
    else:
        env = [make_from_config(config.env)]
    return EnvGroup(env, config.seed, EVAL_ACTOR_INDEX)


def env_spaces(config: RunConfig) -> tuple[tuple[int, ...], gym.spaces.Box]:
    """``(obs_shape, action_space)`` of one env as actors send it (Wahba: ``(N, 6)`` points),
    from the config alone: the learner builds no env (no SAPIEN scene)."""
    obs_space, action_space = spaces_from_config(config.env)
    return sent_obs_shape(obs_space.shape, config.env.name == WAHBA), action_space


def quaternion_slot(config: RunConfig) -> tuple[int, int] | None:
    """``[start, stop)`` of a Bingham head's unit quaternion in the action vector, else None."""
    if not config.head.is_bingham:
        return None
    return (0, 4) if config.head.kind == "bpp_rotation" else (3, 7)


class _Ingest:
    """The transport-thread side: counters and the bounded queue, under one lock."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.queue: deque[TransitionBatch] = deque()
        self.cond = threading.Condition()
        self.rejected: dict[str, int] = {}
        self.dropped_queue = 0
        self.lost_gaps = 0
        self.batches_received = 0
        self.next_seq: dict[str, int] = {}
        self.received_by: dict[str, int] = {}
        self.gaps_by: dict[str, int] = {}

    def reject(self, reason: str) -> None:
        with self.cond:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def push(self, batch: TransitionBatch) -> None:
        with self.cond:
            actor = batch.actor_id
            expected = self.next_seq.get(actor)
            if expected is not None and batch.seq > expected:
                self.lost_gaps += batch.seq - expected
                self.gaps_by[actor] = self.gaps_by.get(actor, 0) + batch.seq - expected
            # A sequence that starts over is a restarted actor: a new stream.
            self.next_seq[actor] = batch.seq + 1
            self.batches_received += 1
            self.received_by[actor] = self.received_by.get(actor, 0) + 1
            if len(self.queue) >= self.capacity:
                self.queue.popleft()
                self.dropped_queue += 1
            self.queue.append(batch)
            self.cond.notify()

    def counters(self) -> dict[str, Any]:
        """The counts a checkpoint keeps, so they run on across a resume.

        With them go the sequence numbers expected next from each actor: a resumed
        learner counts as lost (``lost/gaps``) every batch an actor numbered after the
        checkpoint, those its crashed predecessor took in and those sent while no learner
        ran alike. The batches still queued are counted as dropped by the queue: the
        checkpoint does not hold them, so a resumed learner never trains on them.
        """
        with self.cond:
            return {
                "rejected": dict(self.rejected),
                "dropped_queue": self.dropped_queue + len(self.queue),
                "lost_gaps": self.lost_gaps,
                "batches_received": self.batches_received,
                "next_seq": dict(self.next_seq),
                "received_by": dict(self.received_by),
                "gaps_by": dict(self.gaps_by),
            }

    def load_counters(self, saved: Mapping[str, Any]) -> None:
        def counts(key: str) -> dict[str, int]:
            return {str(k): int(v) for k, v in saved.get(key, {}).items()}

        with self.cond:
            self.rejected = counts("rejected")
            self.dropped_queue = int(saved.get("dropped_queue", 0))
            self.lost_gaps = int(saved.get("lost_gaps", 0))
            self.batches_received = int(saved.get("batches_received", 0))
            self.next_seq = counts("next_seq")
            self.received_by = counts("received_by")
            self.gaps_by = counts("gaps_by")

    def pop(self) -> TransitionBatch | None:
        with self.cond:
            return self.queue.popleft() if self.queue else None

    def wait(self, timeout_s: float) -> None:
        with self.cond:
            if not self.queue:
                self.cond.wait(timeout_s)


def _with_defaults(saved: Mapping[str, Any]) -> dict[str, Any]:
    """A checkpoint's config with the defaults of fields added since it was written, so that
    a field new to the code does not count as a change; as saved where it no longer validates
    (then the comparison names what differs).

    A field that arrived with a behaviour other than the old one as its default takes the old
    behaviour instead (:func:`~services.config.with_legacy_head`): a Bingham run from before
    ``head.align_samples`` drew either sign, one from before ``head.z_bound`` clamped z, so
    resuming it under the new defaults is a change the comparison must report.
    """
    saved = with_legacy_head(saved)
    try:
        return RunConfig.model_validate(saved).model_dump(mode="json")
    except ValueError:
        return saved


class LearnerService:
    """The learner, its ingest path, its outputs and its schedules; see the module docstring.

    Args:
        config: the run config.
        transport: an open transport of the run.
        resume: continue from the run directory's latest checkpoint.
        overwrite: delete an existing run of this run id first.
        spaces: ``(obs_shape, action_space)``; default :func:`env_spaces`.
        n_envs: envs per actor (SB3's per-vector-step schedule, PPO's rollout); default
            ``config.env.num_envs``.
        evaluator: evaluates the current policy in-process (default: the run's eval envs,
            when ``learner.evaluate``); None with ``learner.evaluate`` off.
    """

    def __init__(
        self,
        config: RunConfig,
        transport: Transport,
        resume: bool = False,
        overwrite: bool = False,
        spaces: tuple[tuple[int, ...], gym.spaces.Box] | None = None,
        n_envs: int | None = None,
    ) -> None:
        self.config = config
        self.transport = transport
        self.run_dir = config.run_dir
        self.metrics_path = self.run_dir / "metrics.jsonl"
        checkpoint = self._prepare_run_dir(resume, overwrite)
        obs_shape, action_space = spaces if spaces is not None else env_spaces(config)
        self.learner = Learner(
            config, obs_shape, action_space, n_envs=n_envs or config.env.num_envs
        )
        self.spec = TransitionSpec(
            obs_shape=tuple(obs_shape),
            action_dim=int(action_space.shape[0]),
            ppo=config.algo == "ppo",
            quaternion_slot=quaternion_slot(config),
        )
        self.limits = Limits.from_config(config.transport)
        self.ingest = _Ingest(config.learner.ingest_queue)
        self.incarnation = 0
        self.last_eval: dict[str, float] = {}
        self.extra_state: dict[str, Any] = {}
        self.wall_s = 0.0  # wall time of earlier incarnations
        self.actors_alive: set[str] = set()
        self.actors_seen: set[str] = set()
        self.taken_seq: dict[str, int] = {}  # the last batch taken from each actor
        self._last_acks = -math.inf
        self._lags: deque[int] = deque(maxlen=RECENT_BATCHES)  # policy-version lag of batches
        self._evals: deque[EpisodeReport] = deque(maxlen=64)
        self._eval_group: EnvGroup | None = None
        self._prober: Prober | None = None
        self._published: tuple[int, int] | None = None
        self._logged: tuple[int, int] | None = None  # (steps, updates) of the last train record
        self._start = time.monotonic()
        self._start_steps = 0
        self._start_updates = 0
        self._last_metrics = -math.inf
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint is not None:
            self._restore(checkpoint)
        self._start_steps = self.steps
        self._start_updates = self.learner.algo.n_updates
        (self.run_dir / "config.yaml").write_text(
            yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
        )
        transport.subscribe("transitions", self.on_transitions)
        transport.subscribe("eval", self.on_eval)
        transport.watch_alive(self.on_alive)
        transport.declare_alive("learner", f"learner{self.incarnation}")
        self.publish_weights()

    # ---- run directory ------------------------------------------------------------
    def _prepare_run_dir(self, resume: bool, overwrite: bool) -> Path | None:
        checkpoint = latest_checkpoint(self.run_dir) if self.run_dir.exists() else None
        if not resume and (checkpoint is not None or self.metrics_path.exists()):
            if not overwrite:
                raise ConfigError(
                    f"run directory {self.run_dir} already holds a run; pass --resume to "
                    "continue it, --overwrite to start it over, or --set run_id=<new name>"
                )
            shutil.rmtree(self.run_dir)
            checkpoint = None
        if resume and checkpoint is None:
            raise ConfigError(f"--resume: no checkpoint in {self.run_dir}")
        return checkpoint

    def _restore(self, checkpoint: Path) -> None:
        state, meta = load_checkpoint(checkpoint)
        saved, current = _with_defaults(meta["config"]), self.config.model_dump(mode="json")
        changed = sorted(
            k
            for k in set(saved) | set(current)
            if saved.get(k) != current.get(k) and k not in RESUMABLE_CHANGES
        )
        if changed:
            raise ConfigError(
                f"--resume: the config differs from the checkpointed run in {', '.join(changed)}"
                f"; only {', '.join(sorted(RESUMABLE_CHANGES))} may change"
            )
        self.learner.load_state_dict(state["learner"])
        self.extra_state = {k: v for k, v in state.items() if k != "learner"}
        self.incarnation = int(meta.get("incarnation", 0)) + 1
        self.last_eval = dict(meta["last_eval"])
        self.wall_s = float(meta["wall_s"])
        self.ingest.load_counters(meta.get("ingest", {}))
        if self.metrics_path.exists():
            kept = [
                line
                for line in self.metrics_path.read_text().splitlines()
                if line and json.loads(line)["step"] <= self.steps
            ]
            self.metrics_path.write_text("".join(line + "\n" for line in kept))
        _log.info(
            "resumed %s at step %d, version %d, incarnation %d",
            checkpoint,
            self.steps,
            self.learner.version,
            self.incarnation,
        )

    def checkpoint(self, extra: Mapping[str, Any] | None = None) -> Path | None:
        """Save the learner (and ``extra`` state) atomically; None if the write failed.

        A failed write is logged and leaves the previous checkpoint valid.
        """
        state = {"learner": self.learner.state_dict(), **(extra or {})}
        meta = {
            "config": self.config.model_dump(mode="json"),
            "steps": self.steps,
            "weights_version": self.learner.version,
            "incarnation": self.incarnation,
            "last_eval": self.last_eval,
            "wall_s": self.elapsed(),
            "ingest": self.ingest.counters(),
        }
        try:
            path = save_checkpoint(self.run_dir, self.steps, state, meta)
        except OSError as err:
            _log.error("checkpoint at step %d failed (training goes on): %s", self.steps, err)
            return None
        _log.info("checkpoint %s", path)
        version = float(self.learner.version)
        self.publish_metrics({"checkpoint/step": float(self.steps), "checkpoint/version": version})
        return path

    def log(self, record: Mapping[str, Any]) -> None:
        with self.metrics_path.open("a") as f:
            f.write(json.dumps(_json_safe(record)) + "\n")

    # ---- transport-thread handlers ------------------------------------------------
    def on_transitions(self, source: str, payload: bytes) -> None:
        """Decode, validate and queue one frame; a bad one is only counted."""
        try:
            batch = decode_transitions(
                payload, self.config.run_id, self.spec, self.limits, actor_id=source
            )
        except WireError as err:
            self.ingest.reject(str(err.reason))
            _log.debug("rejected a batch from %r: %s", source, err)
            return
        self.ingest.push(batch)

    def on_eval(self, source: str, payload: bytes) -> None:
        try:
            report = decode_episodes(payload, self.config.run_id, self.limits)
        except WireError as err:
            self.ingest.reject(str(err.reason))
            return
        with self.ingest.cond:
            self._evals.append(report)

    def on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role != "actor":
            return
        with self.ingest.cond:
            if alive:
                self.actors_alive.add(ident)
            else:
                self.actors_alive.discard(ident)
        _log.info("actor %s %s", ident, "joined" if alive else "left (liveliness lost)")

    # ---- the loop -----------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Env steps consumed: transitions kept for training (PPO's stale and overflow
        samples, received but dropped, do not count; ``transitions_received`` has all)."""
        return self.learner.algo.num_timesteps

    @property
    def done(self) -> bool:
        return self.steps >= self.config.total_steps

    def elapsed(self) -> float:
        return self.wall_s + time.monotonic() - self._start

    def owed_updates(self) -> int:
        """SAC: gradient steps the schedule asks for and the learner has not taken yet."""
        algo = self.learner.algo
        return max(algo.updates_due, 0) if self.config.algo == "sac" else 0

    def drain(self) -> int:
        """Move queued batches into the learner, one at a time, while it may take them;
        returns the transitions taken.

        It stops at ``total_steps``, while SAC owes more than ``learner.max_backlog``
        updates (the rate limiter: the learner trains before it takes more, and
        the queue, not the replay ratio, gives way), and when PPO's rollout is full.
        """
        taken = 0
        version = self.learner.version
        algo = self.learner.algo
        while not self.done:
            if self.config.algo == "sac" and self.owed_updates() > self.config.learner.max_backlog:
                break
            if self.config.algo == "ppo" and algo.ready:
                break
            batch = self.ingest.pop()
            if batch is None:
                break
            self.learner.ingest(batch)
            taken += batch.size
            self.actors_seen.add(batch.actor_id)
            self.taken_seq[batch.actor_id] = batch.seq
            if batch.policy_version >= 0 and batch.incarnation == self.incarnation:
                self._lags.append(version - batch.policy_version)
        return taken

    def train_due(self, max_updates: int = 16) -> int:
        """Train what the schedule allows, at most ``max_updates`` SAC steps; returns updates."""
        algo = self.learner.algo
        before = algo.n_updates
        if self.config.algo == "sac":
            due = self.owed_updates()
            if due == 0:
                return 0
            self.learner.train_step(max_updates=min(due, max_updates))
        else:
            self.learner.train_step()
        return algo.n_updates - before

    def publish_weights(self) -> bool:
        """Publish the current weights if ``publish_every`` updates passed since the last."""
        version = self.learner.version
        last = self._published
        if last is not None and version - last[1] < self.config.learner.publish_every:
            return False
        weights = self.learner.weights(incarnation=self.incarnation)
        self.transport.publish_weights(encode_weights(weights, self.config.run_id))
        self._published = (self.incarnation, version)
        return True

    def metrics(self) -> dict[str, float]:
        """The learner's metrics plus the service's counters (see the module docstring)."""
        out = self.learner.metrics()
        elapsed = max(time.monotonic() - self._start, 1e-9)
        consumed = self.steps - self._start_steps
        with self.ingest.cond:
            rejected = dict(self.ingest.rejected)
            out["dropped/queue"] = float(self.ingest.dropped_queue)
            out["lost/gaps"] = float(self.ingest.lost_gaps)
            out["batches_received"] = float(self.ingest.batches_received)
            out["actors_alive"] = float(len(self.actors_alive))
            for actor, n in sorted(self.ingest.received_by.items()):
                out[f"received/{actor}"] = float(n)
                out[f"lost/gaps/{actor}"] = float(self.ingest.gaps_by.get(actor, 0))
                out[f"next_seq/{actor}"] = float(self.ingest.next_seq[actor])
        out["actors_seen"] = float(len(self.actors_seen))
        out["rejected_total"] = float(sum(rejected.values()))
        out.update({f"rejected/{k}": float(v) for k, v in sorted(rejected.items())})
        out["incarnation"] = float(self.incarnation)
        out["env_steps_per_s"] = consumed / elapsed
        out["updates_per_s"] = (self.learner.algo.n_updates - self._start_updates) / elapsed
        if self.config.algo == "sac":
            trained_on = max(self.steps - self.config.sac.learning_starts, 0)
            out["replay_ratio"] = self.learner.algo.n_updates / trained_on if trained_on else 0.0
        lags = self._lags or [0]
        out["lag_min"], out["lag_max"] = float(min(lags)), float(max(lags))
        out["lag_mean"] = float(np.mean(lags))
        return out

    def evaluate(self) -> dict[str, float]:
        """Evaluate the current policy in-process and log an ``eval`` record."""
        if self._eval_group is None:
            self._eval_group = build_eval_group(self.config)
        policy, version = self.learner.algo.policy, self.learner.version
        trace = EvalTrace()
        result = evaluate(policy, self._eval_group, self.config.eval_episodes, on_step=trace)
        self._log_eval(result, version, "learner")
        values = {f"eval/{k}": v for k, v in result.items()}
        self.publish_metrics({**values, "eval/version": float(version)})
        self.publish_probe(trace)
        return result

    def publish_probe(self, trace: EvalTrace | None = None) -> bool:
        """Publish the policy probe (:mod:`services.probe`) of the current weights, with an
        evaluation's ``trace``; False where there is no probe observation yet (outside
        Wahba, before the learner's first evaluation)."""
        if self._prober is None:
            self._prober = Prober(self.config)
        if self._prober.obs is None and (trace is None or trace.first_obs is None):
            return False
        probe = self._prober.probe(
            self.learner.algo.policy, self.steps, self.learner.version, self.incarnation, trace
        )
        self.transport.put("probe", "learner", encode_probe(probe, self.config.run_id))
        return True

    def _log_eval(self, result: dict[str, float], version: int, source: str) -> None:
        self.last_eval = result
        record = {"kind": "eval", "step": self.steps, "version": version, "source": source}
        self.log({**record, **result, "wall_s": self.elapsed()})

    def _log_remote_evals(self) -> None:
        with self.ingest.cond:
            reports = list(self._evals)
            self._evals.clear()
        for r in reports:
            episodes = Episodes(
                r.returns.tolist(), r.lengths.tolist(), r.successes.tolist(),
                r.angle_errors.tolist(),
            )  # fmt: skip
            self._log_eval(summarize(episodes, len(episodes.returns)), r.policy_version, r.actor_id)

    def step(
        self, before: int | None = None, extra: Callable[[], Mapping[str, Any]] | None = None
    ) -> int:
        """One pass of the loop; returns updates taken. ``before``: the step count when the
        previous pass ended (for the log/eval/checkpoint schedules)."""
        start = self.steps if before is None else before
        self.drain()
        # Up to 16 updates a pass, in chunks of publish_every, each chunk's weights published.
        updates = 0
        chunk = self.config.learner.publish_every
        while updates < 16:
            done = self.train_due(max_updates=min(chunk, 16 - updates))
            updates += done
            self.publish_weights()
            if done == 0:
                break
        self.after_step(start, extra)
        return updates

    def after_step(self, before: int, extra: Callable[[], Mapping[str, Any]] | None = None) -> None:
        """Logs, evaluations, metrics and checkpoints whose schedule the last pass crossed."""
        cfg = self.config
        now = self.steps
        if _crossed(before, now, cfg.log_every):
            self.log_train()
        self._log_remote_evals()
        if _crossed(before, now, cfg.eval_every):
            if cfg.learner.evaluate:
                self.evaluate()
            else:  # an evaluation actor evaluates; the dashboard still gets the probe
                self.publish_probe()
        if time.monotonic() - self._last_acks >= cfg.learner.acks_every_s:
            self._last_acks = time.monotonic()
            self.publish_acks()
        if time.monotonic() - self._last_metrics >= cfg.learner.metrics_every_s:
            self._last_metrics = time.monotonic()
            self.publish_metrics()
        if _crossed(before, now, cfg.checkpoint_every) and not self.done:
            self.checkpoint(extra() if extra is not None else None)

    def log_train(self) -> None:
        """Append a ``train`` record of :meth:`metrics` to ``metrics.jsonl``."""
        self._logged = (self.steps, self.learner.algo.n_updates)
        metrics = self.metrics()
        self.log({"kind": "train", "step": self.steps, **metrics, "wall_s": self.elapsed()})
        self.publish_metrics(metrics)

    def publish_acks(self) -> None:
        """The last batch taken from each actor, for actors that pace themselves
        (``actor.max_unconsumed``); sent from the start, so that actors know a live
        learner is there before it took anything from them."""
        values = {actor: float(seq) for actor, seq in self.taken_seq.items()}
        report = MetricsReport(
            source="learner", step=self.steps, wall_time=time.time(), values=values
        )
        self.transport.put("acks", "learner", encode_metrics(report, self.config.run_id))

    def publish_metrics(self, values: Mapping[str, float] | None = None) -> None:
        """Publish ``values`` (default :meth:`metrics`) on ``bpp/<run>/metrics/learner``."""
        report = MetricsReport(
            source="learner",
            step=self.steps,
            wall_time=time.time(),
            values=dict(values) if values is not None else self.metrics(),
        )
        self.transport.put("metrics", "learner", encode_metrics(report, self.config.run_id))

    def finish(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Final train record and evaluation (unless current), checkpoint and weights."""
        self._log_remote_evals()
        if self._logged != (self.steps, self.learner.algo.n_updates):
            self.log_train()
        # The final evaluation is of the final policy: the last one may have come at
        # total_steps but before the updates the learner still owed then.
        last_eval = None
        if self.metrics_path.exists():
            for line in self.metrics_path.read_text().splitlines():
                record = json.loads(line)
                if record["kind"] == "eval" and record.get("source") == "learner":
                    last_eval = (record["step"], record["version"])
        if last_eval != (self.steps, self.learner.version):
            self.evaluate()
        self.checkpoint(extra)
        self._published = None
        self.publish_weights()
        self.publish_metrics()
        return {
            "run_dir": str(self.run_dir),
            "steps": self.steps,
            "version": self.learner.version,
            "wall_s": time.monotonic() - self._start,
            "episode_return_mean": self.learner.metrics()["episode_return_mean"],
            "eval": self.last_eval,
        }

    def run(self, stop: threading.Event) -> dict[str, Any] | None:
        """Train until ``total_steps`` (returns :meth:`finish`'s summary) or ``stop`` (checkpoints
        and returns None)."""
        _log.info(
            "learner of run %s (incarnation %d) waiting for actors", self.config.run_id,
            self.incarnation,
        )  # fmt: skip
        # At total_steps the learner stops taking data, then trains what it still owes.
        while not stop.is_set() and not (self.done and self.owed_updates() == 0):
            before = self.steps
            updates = self.step(before)
            if updates == 0 and self.steps == before:
                self.ingest.wait(0.02)
        if self.done and self.owed_updates() == 0:
            return self.finish()
        self.checkpoint()
        return None

    def close(self) -> None:
        if self._eval_group is not None:
            self._eval_group.close()
