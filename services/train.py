"""Single-process training: the actor and learner services on an in-process transport.

``bpp train`` runs the same :class:`~services.actor_service.ActorService` and
:class:`~services.learner_service.LearnerService` as ``bpp launch``, joined by
an :class:`~services.transport.InProcessTransport` that delivers each frame
synchronously, so one loop in one thread gives a deterministic run::

    actor.step()      # collect k vector steps, encode, "send": the learner decodes and queues
    learner.step()    # drain, train what the schedule allows, publish weights, log/eval/checkpoint

SAC collects one vector step per iteration (``k = 1``), so the learner's
schedule (``sac.replay_ratio``, or SB3's ``train_freq``/``gradient_steps``
per vector step) interleaves with acting exactly as SB3's ``learn`` loop
does; the services default to larger batches for the wire. PPO collects
``n_steps`` and trains on each full rollout. The learner publishes weights
every ``learner.publish_every`` updates; ``learner.publish_hz``, a bound in
wall-clock time for the service's fan-out, does not apply here, so the weights
an actor acts with never depend on the clock. Everything random is seeded
from ``config.seed``, so the same config gives the same numbers.

Outputs are the learner service's (``run_dir = output_dir / run_id``):
``config.yaml``, ``metrics.jsonl`` (``"kind"`` ``"train"`` every
``log_every`` steps or ``"eval"`` at each evaluation; ``step`` is env steps;
``wall_s``, ``steps_per_s``, ``env_steps_per_s`` and ``updates_per_s`` are
the only fields that vary between identical runs) and ``checkpoints/``, plus
the rerun dashboard (:mod:`services.dashboard`), fed on the same in-process
transport: ``dashboard.rrd`` unless ``dashboard.record`` is off (a resumed
run writes ``dashboard-<incarnation>.rrd``, which merges with the others when
opened together), and served live with ``serve``.

**Resume.** A checkpoint holds the learner (networks, optimizers, replay
buffer or PPO counters), the actor's counters, generators, stream id and sequence
number, and the process's torch/numpy/python generator states. It is taken
between loop iterations, where PPO's rollout is empty and every Wahba
episode is finished, so a resumed Wahba run continues to the same numbers as
an uninterrupted one. (A multi-step task restarts the episodes in flight at
the checkpoint, with their own seeds.) On resume, ``metrics.jsonl`` is cut
back to the checkpoint's step.
"""

from __future__ import annotations

import random
import time
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tqdm import tqdm

from envs import WAHBA
from services.actor_service import ActorService
from services.checkpoint import capture_rng_states, restore_rng_states
from services.config import RunConfig
from services.learner_service import LearnerService
from services.transport import InProcessHub, InProcessTransport

if TYPE_CHECKING:
    from services.dashboard import Outputs

__all__ = ["dashboard_outputs", "train"]


def _actor_state(service: ActorService) -> dict[str, Any]:
    return {**service.state_dict(), "rng": capture_rng_states()}


def _restore_actor(service: ActorService, state: dict[str, Any]) -> None:
    service.load_state_dict(state)
    restore_rng_states(state["rng"])


def dashboard_outputs(
    config: RunConfig, incarnation: int, serve: Outputs | None = None
) -> Outputs | None:
    """Where ``bpp train``'s dashboard goes: the run's recording (unless ``dashboard.record``
    is off) and ``serve``'s server; None for neither."""
    from services.dashboard import Outputs  # rerun, imported only where a dashboard is wanted

    save = None
    if config.dashboard.record:
        name = "dashboard.rrd" if incarnation == 0 else f"dashboard-{incarnation}.rrd"
        save = config.run_dir / name
    if serve is None:
        return Outputs(save=save) if save is not None else None
    return Outputs(
        save=save, serve=True, grpc_port=serve.grpc_port, web_port=serve.web_port,
        bind_ip=serve.bind_ip,
    )  # fmt: skip


def train(
    config: RunConfig,
    resume: bool = False,
    overwrite: bool = False,
    serve: Outputs | None = None,
) -> dict[str, Any]:
    """Run (or, with ``resume``, continue) ``config`` to ``total_steps``; see the module doc.

    ``serve``: also serve the dashboard live on its ports (its ``save`` is ignored).

    Returns a summary: ``run_dir``, ``steps``, ``version``, ``wall_s`` (this
    leg), ``episode_return_mean`` (last 100 training episodes) and the last
    evaluation's fields under ``eval``.
    """
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    hub = InProcessHub()
    steps_per_batch = config.ppo.n_steps if config.algo == "ppo" else 1
    actor = ActorService(
        config,
        InProcessTransport(config.run_id, hub),
        0,
        threaded_outbox=False,
        steps_per_batch=steps_per_batch,
    )
    learner_transport = InProcessTransport(config.run_id, hub)
    learner = LearnerService(
        config,
        learner_transport,
        resume=resume,
        overwrite=overwrite,
        spaces=(actor.actor.obs_shape, actor.actor.action_space),
        n_envs=actor.actor.n_envs,
        timed_publish=False,  # learner.publish_hz would make the run depend on the clock
    )
    if learner.extra_state:
        _restore_actor(actor, learner.extra_state)
    outputs = dashboard_outputs(config, learner.incarnation, serve)
    dashboard = None
    dashboard_transport = InProcessTransport(config.run_id, hub)
    if outputs is not None:
        from services.dashboard import Dashboard, DashboardService, open_recording

        maniskill = config.env.name != WAHBA
        dashboard = Dashboard(open_recording(config.run_id, outputs, config.algo, maniskill))
        DashboardService(dashboard, dashboard_transport)
    start = time.perf_counter()
    bar = tqdm(
        total=config.total_steps,
        initial=learner.steps,
        unit="step",
        disable=not config.progress,
        dynamic_ncols=True,
        mininterval=1.0,
        smoothing=0.05,
    )
    try:
        while not learner.done:
            before = learner.steps
            if actor.step() is None:
                raise RuntimeError(
                    "the actor waits for weights the learner will not publish: a PPO rollout "
                    "needs more samples than one actor collects (ppo.n_steps * env.num_envs)"
                )
            learner.step(before, extra=lambda: _actor_state(actor))
            bar.update(learner.steps - before)
            postfix = {"ret": f"{learner.learner.metrics()['episode_return_mean']:.3f}"}
            if learner.last_eval:
                postfix["eval"] = f"{learner.last_eval['return_mean']:.3f}"
            bar.set_postfix(postfix, refresh=False)
        while learner.owed_updates():  # the updates still due for the last transitions
            learner.step(learner.steps, extra=lambda: _actor_state(actor))
        bar.close()
        summary = learner.finish(_actor_state(actor))
    finally:
        bar.close()
        actor.close()
        learner.close()
        learner_transport.close()
        actor.transport.close()
        dashboard_transport.close()
        if dashboard is not None:
            dashboard.close()
    summary["wall_s"] = time.perf_counter() - start
    return summary
