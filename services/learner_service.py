"""The learner service: a :class:`~services.learner.Learner` fed over a :class:`Transport`.

Data path, on the transport's thread (:meth:`LearnerService.on_transitions`)::

    frame -> header checks (services.wire.peek_transitions) -> the sender's books (admit)
          -> decode + validate (services.wire) -> the sender's books -> bounded queue

A frame that fails validation is counted under ``rejected/<reason>`` and
changes nothing else; so is one its sender's stream has passed
(``rejected/replayed``) and a new sender's while the books are full of live
ones (``rejected/too_many_senders``). A frame that arrives while the queue is
full (``learner.ingest_queue`` batches or ``learner.ingest_bytes`` bytes) or
while the learner takes no data is dropped undecoded (``dropped/queue``). A
jump in a stream's sequence numbers counts the batches in between as lost
(``lost/gaps``), from the stream's ``first_seq`` on. The books, their bounds
(``learner.max_senders``, ``learner.sender_ttl_s``) and streams are
:mod:`services.ingest`'s. The metrics carry the books of at most
``learner.metrics_actors`` actors (``received/<actor>``,
``lost/gaps/<actor>``, ``next_seq/<actor>``: of an actor that never
restarted, ``next_seq = received + gaps``) and the totals of all.

**What goes out never waits for a reader.** Weights, acknowledgements, metrics
and probes are put with ``CongestionControl.DROP`` (:mod:`services.transport`),
so an actor that stops reading (SIGSTOP, a hung env) cannot stall this loop;
``loop_max_s`` is the longest pass of the loop so far (an in-learner
evaluation or a checkpoint counts) and ``loop_recent_max_s`` the longest
since the last metrics; ``put_max_s`` and ``put_recent_max_s`` are the same
for the longest single put (weights, an acknowledgement, metrics, a probe).
Each live actor gets its own acknowledgement on ``bpp/<run>/acks/<actor>``
(``{"seq", "start", "done", "taking"}``: the last batch taken from it, the
last it is done with, taken or dropped, and whether the learner takes data
now), when it changes and at least every :data:`ACK_HEARTBEAT_S`.

**Updates.** Each update's losses and new parameters are checked
(:meth:`services.learner.Learner.train_step`): a non-finite one is rolled
back, logged and counted (``rejected/non_finite_update``), and never
published or checkpointed.

**Evaluations** the learner runs itself are logged with ``"source":
"learner"``; those that come on ``bpp/<run>/eval/<actor>`` must name the
key's actor (no one may send as ``learner``), so none of them can stand in
for the learner's own, nor for its final evaluation.

Main loop (:meth:`LearnerService.step`, run by :meth:`LearnerService.run`)::

    drain the queue into the learner (replay buffer / rollout)
    train what the schedule allows            SAC: a rate limiter; PPO: full rollouts
    publish weights every learner.publish_every updates, at most learner.publish_hz a second
    acknowledge each paced actor every learner.acks_every_s (between updates too)
    log, evaluate, checkpoint on their schedules (env steps consumed)

**Weights** go out after every ``learner.publish_every`` updates, and no more
often than ``learner.publish_hz`` times a second (the first weights, and the
final ones, go out at once). So the fan-out, one frame per actor per publish,
is at most ``weights bytes x publish_hz x actors`` however fast the learner
trains; a version held back goes out on the first pass of the loop after the
interval, trained on or not. ``bpp/<run>/weights/latest`` answers with the
newest frame published (at most ``1 / publish_hz`` old), which an actor asks
for when it joins and when no weights came for ``actor.weights_poll_s``; to
an actor that names the weights it has, only if they are newer.
``bpp train`` runs without the time bound (``timed_publish=False``): its
actor then acts with weights that depend on the update count alone, never on
the wall clock, and a run is deterministic.

**SAC's rate limiter** (:class:`bpp.algos.RateLimiter`, Reverb's
``SampleToInsertRatio``): the gradient steps due are its ``owed``, the
schedule of ``sac.replay_ratio`` or ``train_freq``/``gradient_steps`` applied
to the transitions received from all actors. The learner waits for data when
it is ahead, and takes no more data while it owes more than
``learner.max_backlog`` steps (its error buffer): then the batches
that arrive are dropped undecoded (``dropped/queue``), so the replay ratio
holds and the data the learner could not use is counted. A pass takes at
most ``learner.max_updates_per_pass`` updates. The ratio
achieved is reported (``replay_ratio``), as are env steps consumed per
second.

**PPO** trains whenever a rollout is full. With ``ppo.max_policy_lag = 0``
(synchronous) data from older versions is dropped and counted
(``stale_dropped``), and actors wait for new weights after each segment.

**Incarnation.** Each start of the learner is an incarnation, and no two
starts of one run have the same one: it is one more than the largest of the
checkpoint's (on ``--resume``) and the last start's, which
``<run_dir>/incarnation`` keeps (written and fsynced, with its directory,
before the first weights go out; ``--overwrite`` keeps it too). Weights carry
it, so actors take a restarted learner's weights even when its version counter
went back: after a learner that died before its first checkpoint, and after
two resumes from one checkpoint.

**Outputs** in ``run_dir = output_dir / run_id``: ``config.yaml``,
``metrics.jsonl`` (``"kind"`` ``"train"`` every ``log_every`` env steps,
``"eval"`` at each evaluation), ``incarnation`` and ``checkpoints/``. A
failed write of ``metrics.jsonl`` (a full disk) is logged and counted
(``dropped/log_records``), its partial line removed, and training goes on. A
resume keeps the records up to the checkpoint's step, skipping (and saying
so) a last line that a kill cut short. Metrics are also
published on ``bpp/<run>/metrics/learner``: every ``learner.metrics_every_s``,
with each ``train`` record (the same values), and after each evaluation of
its own (the record's fields prefixed ``eval/``) and after each checkpoint
(``checkpoint/step``, ``checkpoint/version``). With each evaluation goes
the policy probe (:mod:`services.probe`) on ``bpp/<run>/probe/learner``,
also every ``eval_every`` steps when an evaluation actor evaluates instead.
"""

from __future__ import annotations

import contextlib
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
from services.checkpoint import (
    latest_checkpoint,
    load_checkpoint,
    save_checkpoint,
    write_text_atomic,
)
from services.config import ConfigError, RunConfig, with_legacy_head
from services.ingest import Ingest
from services.learner import NON_FINITE_UPDATE, Learner
from services.messages import EpisodeReport, MetricsReport
from services.probe import EvalTrace, Prober
from services.rollout import EnvGroup, Episodes, evaluate, sent_obs_shape, summarize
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
    peek_transitions,
)

__all__ = [
    "EVAL_ACTOR_INDEX",
    "RESUMABLE_CHANGES",
    "LearnerService",
    "build_eval_group",
    "env_spaces",
    "quaternion_slot",
    "read_records",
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
#: An acknowledgement goes to each live actor at least this often, changed or not.
ACK_HEARTBEAT_S = 0.5
#: How often senders past their TTL are folded.
SWEEP_EVERY_S = 1.0
#: The file, in the run directory, that holds the incarnation of the learner's last start.
INCARNATION_FILE = "incarnation"
#: A failed metrics write is logged at most this often (it is counted every time).
LOG_ERROR_EVERY_S = 60.0


def _json_safe(record: Mapping[str, Any]) -> dict[str, Any]:
    """NaN and inf as None, so that every line is strict JSON."""
    return {
        k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in record.items()
    }


def _crossed(before: int, after: int, every: int) -> bool:
    return every > 0 and after // every > before // every


def read_records(path: Path) -> tuple[list[tuple[str, dict[str, Any]]], str | None]:
    """``([(line, record), ...], torn)`` of a ``metrics.jsonl``: each line and its record,
    and the last line if a kill cut it short (it does not parse; it is left out), else None.

    ConfigError naming the line for any other line that is not a JSON object.
    """
    lines = path.read_text(errors="replace").split("\n")
    while lines and not lines[-1].strip():
        lines.pop()
    out: list[tuple[str, dict[str, Any]]] = []
    for number, line in enumerate(lines, 1):
        try:
            record = json.loads(line)
        except ValueError:
            record = None
        if not isinstance(record, dict):
            if number == len(lines):
                return out, line
            raise ConfigError(f"{path}: line {number} is not a JSON record: {line[:80]!r}")
        out.append((line, record))
    return out, None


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
    """``[start, stop)`` of the unit quaternion in the action vector of a head that acts with
    one (a Bingham's, the tangent head's exponential map), else None."""
    head = config.head
    slot = head.rotation_slot
    if not head.unit_quaternion_actions or slot is None:
        return None
    return (slot.start, slot.stop)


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
        timed_publish: apply ``learner.publish_hz`` (False: publish by the update count
            alone, as ``bpp train`` does, so that a run is deterministic).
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
        timed_publish: bool = True,
    ) -> None:
        self.config = config
        self.transport = transport
        self.run_dir = config.run_dir
        self.metrics_path = self.run_dir / "metrics.jsonl"
        previous = self._last_incarnation()  # read first: --overwrite keeps it
        checkpoint = self._prepare_run_dir(resume, overwrite)
        obs_shape, action_space = spaces if spaces is not None else env_spaces(config)
        self.learner = Learner(
            config, obs_shape, action_space, n_envs=n_envs or config.env.num_envs
        )
        self.spec = TransitionSpec(
            obs_shape=tuple(obs_shape),
            action_dim=int(action_space.shape[0]),
            ppo=self.learner.on_policy,
            quaternion_slot=quaternion_slot(config),
        )
        self.limits = Limits.from_config(config.transport)
        lc = config.learner
        self.ingest = Ingest(lc.ingest_queue, lc.ingest_bytes, lc.max_senders, lc.sender_ttl_s)
        self.incarnation = 0
        self.last_eval: dict[str, float] = {}
        self.extra_state: dict[str, Any] = {}
        self.wall_s = 0.0  # wall time of earlier incarnations
        self.log_failures = 0
        self._log_error_at = -math.inf
        self.loop_max_s = 0.0
        self._loop_recent_max_s = 0.0
        self.put_max_s = 0.0
        self._put_recent_max_s = 0.0
        self._last_sweep = time.monotonic()
        self._last_acks = -math.inf
        self._lags: deque[int] = deque(maxlen=RECENT_BATCHES)  # policy-version lag of batches
        self._evals: deque[EpisodeReport] = deque(maxlen=64)
        self._eval_group: EnvGroup | None = None
        self._prober: Prober | None = None
        self._published: tuple[int, int] | None = None
        hz = config.learner.publish_hz
        self.publish_interval_s = 1.0 / hz if timed_publish and hz is not None else 0.0
        self._published_at = -math.inf
        self._logged: tuple[int, int] | None = None  # (steps, updates) of the last train record
        self._start = time.monotonic()
        self._start_steps = 0
        self._start_updates = 0
        self._last_metrics = -math.inf
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if checkpoint is not None:
            self._restore(checkpoint)
        self.incarnation = max(self.incarnation, previous + 1)
        write_text_atomic(self.run_dir / INCARNATION_FILE, f"{self.incarnation}\n")
        self._start_steps = self.steps
        self._start_updates = self.learner.n_updates
        (self.run_dir / "config.yaml").write_text(
            yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
        )
        transport.subscribe("transitions", self.on_transitions)
        transport.subscribe("eval", self.on_eval)
        transport.watch_alive(self.on_alive)
        transport.declare_alive("learner", f"learner{self.incarnation}")
        self.publish_weights()

    # ---- run directory ------------------------------------------------------------
    def _last_incarnation(self) -> int:
        """The incarnation of this run's last learner start, -1 if none started."""
        path = self.run_dir / INCARNATION_FILE
        try:
            text = path.read_text()
        except FileNotFoundError:
            return -1
        try:
            value = int(text.strip())
        except ValueError:
            value = -1
        if value < 0:
            raise ConfigError(
                f"{path} must hold the last learner start's incarnation (an integer >= 0), "
                f"got {text[:40]!r}; if it is damaged, write into it the largest incarnation "
                "any learner of this run had (its log says 'incarnation N')"
            )
        return value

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
            records, torn = read_records(self.metrics_path)
            if torn is not None:
                _log.warning(
                    "%s: skipped its last line, cut short (%d characters: %r), as a kill "
                    "leaves it", self.metrics_path, len(torn), torn[:60],
                )  # fmt: skip
            kept = [line for line, record in records if record.get("step", 0) <= self.steps]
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

    def log(self, record: Mapping[str, Any]) -> bool:
        """Append ``record`` to ``metrics.jsonl``; False if the write failed (a full disk):
        then the partial line is cut off again, the failure is counted
        (``dropped/log_records``) and logged, and training goes on."""
        line = (json.dumps(_json_safe(record)) + "\n").encode()
        try:
            with self.metrics_path.open("ab") as f:
                start = f.tell()
                try:
                    f.write(line)
                    f.flush()
                except OSError:
                    # A partial line would corrupt the next record appended.
                    with contextlib.suppress(OSError):
                        f.truncate(start)
                    raise
        except OSError as err:
            self.log_failures += 1
            if time.monotonic() - self._log_error_at >= LOG_ERROR_EVERY_S:
                self._log_error_at = time.monotonic()
                _log.error(
                    "writing %s failed (training goes on; %d records lost so far): %s",
                    self.metrics_path, self.log_failures, err,
                )  # fmt: skip
            return False
        return True

    # ---- transport-thread handlers ------------------------------------------------
    def on_transitions(self, source: str, payload: bytes) -> None:
        """Check, book, decode and queue one frame (see the module docstring); a bad one is
        only counted."""
        run = self.config.run_id
        try:
            head = peek_transitions(payload, run, self.limits, actor_id=source)
        except WireError as err:
            self.ingest.reject(str(err.reason))
            _log.debug("rejected a batch from %r: %s", source[:80], err)
            return
        nbytes = len(payload)
        if not self.ingest.admit(head, nbytes):
            return
        try:
            batch = decode_transitions(payload, run, self.spec, self.limits, actor_id=source)
        except WireError as err:
            self.ingest.reject(str(err.reason))
            _log.debug("rejected a batch from %r: %s", source[:80], err)
            return
        self.ingest.push(batch, nbytes)

    def on_eval(self, source: str, payload: bytes) -> None:
        """An evaluation actor's report; its id must be the key's (and cannot be the
        learner's: :data:`services.wire.RESERVED_IDS`)."""
        try:
            report = decode_episodes(payload, self.config.run_id, self.limits, actor_id=source)
        except WireError as err:
            self.ingest.reject(str(err.reason))
            return
        with self.ingest.cond:
            self._evals.append(report)

    def on_alive(self, role: str, ident: str, alive: bool) -> None:
        if role != "actor":
            return
        self.ingest.set_alive(ident, alive)
        shown = ident if len(ident) <= 80 else ident[:80] + "..."
        _log.info("actor %s %s", shown, "joined" if alive else "left (liveliness lost)")

    # ---- the loop -----------------------------------------------------------------
    @property
    def steps(self) -> int:
        """Env steps consumed: transitions kept for training (PPO's stale and overflow
        samples, received but dropped, do not count; ``transitions_received`` has all)."""
        return self.learner.steps

    @property
    def done(self) -> bool:
        return self.steps >= self.config.total_steps

    def elapsed(self) -> float:
        return self.wall_s + time.monotonic() - self._start

    def owed_updates(self) -> int:
        """SAC: gradient steps the rate limiter asks for and the learner has not taken yet."""
        return self.learner.owed_updates()

    def drain(self) -> int:
        """Move queued batches into the learner, one at a time, while it may take them;
        returns the transitions taken.

        It stops at ``total_steps``, while SAC owes more than ``learner.max_backlog``
        updates (the rate limiter's ``can_insert``: the learner trains before it takes
        more, and the queue, not the replay ratio, gives way), and when PPO's rollout is
        full.
        """
        taken = 0
        version = self.learner.version
        while not self.done and self.learner.accepts_data():
            batch = self.ingest.pop()
            if batch is None:
                break
            self.learner.ingest(batch)
            taken += batch.size
            self.ingest.mark_taken(batch)
            if batch.policy_version >= 0 and batch.incarnation == self.incarnation:
                self._lags.append(version - batch.policy_version)
        return taken

    def train_due(self, max_updates: int | None = None) -> int:
        """Train what the schedule allows, at most ``max_updates`` SAC steps (default
        ``learner.max_updates_per_pass``); returns updates."""
        before = self.learner.n_updates
        if max_updates is None:
            max_updates = self.config.learner.max_updates_per_pass
        self.learner.train_step(max_updates=max_updates)
        return self.learner.n_updates - before

    def publish_weights(self) -> bool:
        """Publish the current weights if ``publish_every`` updates and ``publish_interval_s``
        (``1 / learner.publish_hz``) passed since the last publish; the first always goes."""
        version = self.learner.version
        last = self._published
        if last is not None and (
            version - last[1] < self.config.learner.publish_every
            or time.monotonic() - self._published_at < self.publish_interval_s
        ):
            return False
        weights = self.learner.weights(incarnation=self.incarnation)
        frame = encode_weights(weights, self.config.run_id)
        self._timed(self.transport.publish_weights, frame, (self.incarnation, version))
        self._published = (self.incarnation, version)
        self._published_at = time.monotonic()
        return True

    def metrics(self) -> dict[str, float]:
        """The learner's metrics plus the service's counters (see the module docstring)."""
        out = self.learner.metrics()
        elapsed = max(time.monotonic() - self._start, 1e-9)
        consumed = self.steps - self._start_steps
        out.update(self.ingest.metrics(self.config.learner.metrics_actors))
        if self.learner.non_finite_updates:
            out[f"rejected/{NON_FINITE_UPDATE}"] = float(self.learner.non_finite_updates)
            out["rejected_total"] += float(self.learner.non_finite_updates)
        out["dropped/log_records"] = float(self.log_failures)
        out["loop_max_s"] = self.loop_max_s
        out["loop_recent_max_s"] = self._loop_recent_max_s
        out["put_max_s"] = self.put_max_s
        out["put_recent_max_s"] = self._put_recent_max_s
        out["incarnation"] = float(self.incarnation)
        out["env_steps_per_s"] = consumed / elapsed
        out["updates_per_s"] = (self.learner.n_updates - self._start_updates) / elapsed
        limiter = self.learner.rate_limiter
        if limiter is not None:
            out["replay_ratio"] = limiter.achieved()
        lags = self._lags or [0]
        out["lag_min"], out["lag_max"] = float(min(lags)), float(max(lags))
        out["lag_mean"] = float(np.mean(lags))
        return out

    def evaluate(self) -> dict[str, float]:
        """Evaluate the current policy in-process and log an ``eval`` record."""
        if self._eval_group is None:
            self._eval_group = build_eval_group(self.config)
        policy, version = self.learner.policy, self.learner.version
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
            self.learner.policy, self.steps, self.learner.version, self.incarnation, trace
        )
        self._timed(self.transport.put, "probe", "learner", encode_probe(probe, self.config.run_id))
        return True

    def _log_eval(self, result: dict[str, float], version: int, source: str) -> None:
        if source == "learner":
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
        began = time.monotonic()
        start = self.steps if before is None else before
        self.drain()
        # Up to max_updates_per_pass updates a pass, in chunks of publish_every, each chunk's
        # weights published if publish_hz allows: a bound on how long data and publishes wait
        # for the loop. A pass with no update still publishes a version held back.
        updates = 0
        chunk = self.config.learner.publish_every
        most = self.config.learner.max_updates_per_pass
        while updates < most:
            done = self.train_due(max_updates=min(chunk, most - updates))
            updates += done
            self.publish_weights()
            self.publish_acks_if_due()  # a long pass must not silence them (ACK_TIMEOUT)
            if done == 0:
                break
        self.ingest.taking = not self.done and self.learner.accepts_data()
        self.after_step(start, extra)
        took = time.monotonic() - began
        self.loop_max_s = max(self.loop_max_s, took)
        self._loop_recent_max_s = max(self._loop_recent_max_s, took)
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
        self.publish_acks_if_due()
        if time.monotonic() - self._last_sweep >= SWEEP_EVERY_S:
            self._last_sweep = time.monotonic()
            self.ingest.sweep()
        if time.monotonic() - self._last_metrics >= cfg.learner.metrics_every_s:
            self._last_metrics = time.monotonic()
            self.publish_metrics()
            self._loop_recent_max_s = self._put_recent_max_s = 0.0
        if _crossed(before, now, cfg.checkpoint_every) and not self.done:
            self.checkpoint(extra() if extra is not None else None)

    def log_train(self) -> None:
        """Append a ``train`` record of :meth:`metrics` to ``metrics.jsonl``."""
        self._logged = (self.steps, self.learner.n_updates)
        metrics = self.metrics()
        self.log({"kind": "train", "step": self.steps, **metrics, "wall_s": self.elapsed()})
        self.publish_metrics(metrics)

    def publish_acks_if_due(self) -> int:
        """:meth:`publish_acks` if ``learner.acks_every_s`` passed since it last ran, else 0.

        It runs between the updates of a pass too, so that a paced actor hears from the
        learner at least every :data:`ACK_HEARTBEAT_S` plus an update, however many updates a
        pass takes (an actor takes a learner silent for 2 s as gone)."""
        if time.monotonic() - self._last_acks < self.config.learner.acks_every_s:
            return 0
        self._last_acks = time.monotonic()
        return self.publish_acks()

    def publish_acks(self) -> int:
        """Acknowledge, on ``bpp/<run>/acks/<actor>``, to each live actor that paces itself
        (``actor.max_unconsumed``) its :class:`services.ingest.Ack`: ``{"seq", "start",
        "done", "taking"}``, the last batch taken from it, its stream, the last batch the
        learner is done with (taken, or dropped by its queue) and whether it takes data now
        (1 or 0); when it changed, and every :data:`ACK_HEARTBEAT_S` regardless, so that
        actors know a live learner is there before it took anything from them. One frame of
        constant size per actor. Returns the frames sent."""
        due = self.ingest.acks_due(ACK_HEARTBEAT_S)
        now = time.time()
        for actor, seq, start, done, taking in due:
            values = {"seq": float(seq), "start": float(start), "done": float(done),
                      "taking": float(taking)}  # fmt: skip
            report = MetricsReport(source=actor, step=self.steps, wall_time=now, values=values)
            self._timed(
                self.transport.put, "acks", actor, encode_metrics(report, self.config.run_id)
            )
        return len(due)

    def publish_metrics(self, values: Mapping[str, float] | None = None) -> None:
        """Publish ``values`` (default :meth:`metrics`) on ``bpp/<run>/metrics/learner``."""
        report = MetricsReport(
            source="learner",
            step=self.steps,
            wall_time=time.time(),
            values=dict(values) if values is not None else self.metrics(),
        )
        frame = encode_metrics(report, self.config.run_id)
        self._timed(self.transport.put, "metrics", "learner", frame)

    def _timed(self, send: Callable[..., None], *args: Any) -> None:
        """``send(*args)``, its duration kept in ``put_max_s`` / ``put_recent_max_s``: what
        goes out must never wait for a reader (see the module docstring)."""
        began = time.monotonic()
        send(*args)
        took = time.monotonic() - began
        self.put_max_s = max(self.put_max_s, took)
        self._put_recent_max_s = max(self._put_recent_max_s, took)

    def finish(self, extra: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Final train record and evaluation (unless current), checkpoint and weights."""
        self._log_remote_evals()
        if self._logged != (self.steps, self.learner.n_updates):
            self.log_train()
        # The final evaluation is of the final policy: the last one may have come at
        # total_steps but before the updates the learner still owed then.
        last_eval = None
        if self.metrics_path.exists():
            for _, record in read_records(self.metrics_path)[0]:
                if record.get("kind") == "eval" and record.get("source") == "learner":
                    last_eval = (record.get("step"), record.get("version"))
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
