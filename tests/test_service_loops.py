"""The actor and learner services joined by the in-process transport: the counters,
the rate limiter, the evaluation path and the weights rules, without processes."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pytest
import torch
from tiny_config import tiny_config

from services.actor_service import ActorService
from services.learner_service import LearnerService
from services.messages import TransitionBatch
from services.transport import InProcessHub, InProcessTransport
from services.wire import encode_transitions, encode_weights


def config(tmp_path, algo="sac", **top):
    return tiny_config(tmp_path, "loop", 2, algo, eval_episodes=6, log_every=8, **top)


def pair(cfg, **learner_kw):
    """An actor and a learner on one hub; the learner publishes by its update count alone
    (``timed_publish=False``, as in ``bpp train``) unless ``learner_kw`` says otherwise."""
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    learner = LearnerService(
        cfg,
        InProcessTransport(cfg.run_id, hub),
        spaces=(actor.actor.obs_shape, actor.actor.action_space),
        **{"timed_publish": False, **learner_kw},
    )
    return hub, actor, learner


def test_a_rejected_batch_changes_nothing_but_its_counter(tmp_path):
    cfg = config(tmp_path)
    hub, actor, learner = pair(cfg)
    good = actor.step()
    learner.drain()
    before = (len(learner.learner.algo.replay), learner.steps, learner.learner.version)
    before_storage = learner.learner.algo.replay.storage.clone()
    bad = dataclasses.replace(good, seq=7, reward=np.full_like(good.reward, np.nan))
    stranger = InProcessTransport(cfg.run_id, hub)
    stranger.put("transitions", "actor0", encode_transitions(bad, cfg.run_id))
    stranger.put("transitions", "actor0", b"not a frame" * 8)
    stranger.put("transitions", "actor9", encode_transitions(good, cfg.run_id))  # id != key
    learner.drain()
    after = (len(learner.learner.algo.replay), learner.steps, learner.learner.version)
    assert after == before
    assert np.array_equal(learner.learner.algo.replay.storage, before_storage)
    m = learner.metrics()
    assert m["rejected_total"] == 3
    assert m["rejected/non_finite"] == 1 and m["rejected/bad_magic"] == 1
    assert m["rejected/bad_actor_id"] == 1
    assert m["lost/gaps"] == 0  # rejected batches do not move the sequence


def test_sequence_gaps_are_lost_batches_and_a_full_queue_drops_what_arrives(tmp_path):
    cfg = config(tmp_path, learner={"ingest_queue": 2})
    hub, actor, learner = pair(cfg)
    batches = [actor.step() for _ in range(5)]  # seq 0..4: the queue keeps 0 and 1
    assert learner.ingest.dropped_queue == 3
    learner.drain()
    stranger = InProcessTransport(cfg.run_id, hub)
    skipped = dataclasses.replace(batches[-1], seq=9)  # 5..8 never arrived
    stranger.put("transitions", "actor0", encode_transitions(skipped, cfg.run_id))
    m = learner.metrics()
    assert m["dropped/queue"] == 3 and m["lost/gaps"] == 4 and m["batches_received"] == 6


def test_the_rate_limiter_holds_the_replay_ratio_and_stops_taking_data_when_owed(tmp_path):
    cfg = config(
        tmp_path, sac={**config(tmp_path).sac.model_dump(), "replay_ratio": 0.5},
        learner={"max_backlog": 4},
    )  # fmt: skip
    _, actor, learner = pair(cfg)
    for _ in range(10):
        actor.step()  # 40 transitions queued, learner idle
    learner.drain()
    # It took data only until it owed more than 4 updates: 8 warm-up + 12 transitions.
    assert learner.owed_updates() > 4 and learner.steps < 40
    while learner.owed_updates():
        learner.train_due()
        learner.drain()
    assert learner.steps == 40 and learner.learner.version == (40 - 8) // 2


def test_the_learner_s_rate_limiter_is_sac_s_with_max_backlog_as_its_error_buffer(tmp_path):
    cfg = config(
        tmp_path, sac={**config(tmp_path).sac.model_dump(), "replay_ratio": 0.5},
        learner={"max_backlog": 4, "max_updates_per_pass": 3},
    )  # fmt: skip
    _, actor, learner = pair(cfg)
    limiter = learner.learner.rate_limiter
    assert limiter is learner.learner.algo.rate_limiter
    assert (limiter.samples_per_insert, limiter.min_size_to_sample) == (0.5, 8)
    assert limiter.error_buffer == 4
    for _ in range(4):
        actor.step()  # 16 transitions: 4 updates owed, at the error buffer
    learner.drain()
    assert learner.owed_updates() == limiter.owed == 4 and learner.learner.accepts_data()
    # train_due takes at most learner.max_updates_per_pass updates unless told otherwise.
    assert learner.train_due() == 3 and learner.owed_updates() == 1
    assert learner.metrics()["replay_ratio"] == limiter.achieved() == 3 / 8
    ppo_cfg = config(tmp_path / "ppo", "ppo")
    ppo = LearnerService(ppo_cfg, InProcessTransport(ppo_cfg.run_id, InProcessHub()))
    assert ppo.learner.rate_limiter is None and ppo.owed_updates() == 0


def test_eval_actor_reports_become_eval_records(tmp_path):
    from services.learner_service import build_eval_group

    cfg = config(tmp_path)
    hub = InProcessHub()
    learner = LearnerService(cfg, InProcessTransport(cfg.run_id, hub))
    evaluator = ActorService(
        cfg, InProcessTransport(cfg.run_id, hub), 3, evaluation=True, threaded_outbox=False
    )
    group = build_eval_group(cfg)
    assert evaluator.wait_for_weights(stop=_Never())
    assert evaluator.evaluate_newest(group)
    assert not evaluator.evaluate_newest(group)  # nothing newer to evaluate
    learner.after_step(learner.steps)
    (record,) = [
        json.loads(line)
        for line in (cfg.run_dir / "metrics.jsonl").read_text().splitlines()
        if json.loads(line)["kind"] == "eval"
    ]
    assert record["source"] == "actor3" and record["version"] == 0
    assert np.isfinite(record["angle_error_deg"]) and record["length_mean"] == 1.0


class _Never:
    def is_set(self):
        return False

    def wait(self, timeout):
        return False


def test_actor_follows_a_restarted_learner_and_refuses_forged_weights(tmp_path):
    cfg = config(tmp_path)
    _, actor, learner = pair(cfg)
    actor.step()
    assert actor.version == (0, 0)
    weights = learner.learner.weights(incarnation=0)
    older = dataclasses.replace(weights, version=5, incarnation=0)
    actor._on_weights(encode_weights(older, cfg.run_id))
    actor._apply_newest()
    assert actor.version == (0, 5)
    restarted = dataclasses.replace(weights, version=1, incarnation=1)
    actor._on_weights(encode_weights(restarted, cfg.run_id))
    actor._apply_newest()
    assert actor.version == (1, 1)  # a newer incarnation wins with a lower version
    stale = dataclasses.replace(weights, version=9, incarnation=0)
    actor._on_weights(encode_weights(stale, cfg.run_id))
    assert not actor._apply_newest() and actor.version == (1, 1)
    forged = dataclasses.replace(weights, version=10, incarnation=1, data=weights.data * np.nan)
    actor._on_weights(encode_weights(forged, cfg.run_id))
    assert actor.version == (1, 1) and actor.metrics()["rejected_weights/non_finite"] == 1


@pytest.mark.parametrize("lag", [0, 1])
def test_ppo_actor_sends_lag_plus_one_segments_per_version(tmp_path, lag):
    cfg = config(tmp_path, "ppo", ppo={**config(tmp_path).ppo.model_dump(), "max_policy_lag": lag})
    _, actor, learner = pair(cfg)
    sent = [actor.step() for _ in range(lag + 2)]
    assert all(isinstance(b, TransitionBatch) for b in sent[: lag + 1])
    assert sent[lag + 1] is None  # waits for newer weights
    learner.step()  # a rollout (one segment of 4 x 2) is full: train, publish version 1
    assert learner.learner.version == 1
    assert isinstance(actor.step(), TransitionBatch) and actor.version == (0, 1)


def test_a_paced_actor_waits_for_a_live_learner_only(tmp_path):
    import threading
    import time

    cfg = config(tmp_path, actor={"steps_per_batch": 2, "max_unconsumed": 1})
    _, actor, learner = pair(cfg)
    stop = threading.Event()
    for _ in range(3):
        actor.step()  # seq 0..2 queued; no acknowledgement has come yet
    start = time.monotonic()
    actor.wait_for_learner(stop)
    assert time.monotonic() - start < 0.1  # no learner has spoken: never wait for it
    learner.publish_acks()  # a live learner that took nothing yet: now the actor waits
    assert actor.acked == -1
    start = time.monotonic()
    actor.wait_for_learner(stop, ack_timeout_s=0.3)
    first_wait = time.monotonic() - start
    assert 0.2 < first_wait < 2.0
    learner.drain()
    learner.publish_acks()
    spoke = time.monotonic()  # in-process delivery: the actor hears it now
    assert actor.acked == 2
    for _ in range(3):
        actor.step()  # seq 3..5, not taken: 3 ahead of a live learner, window 1
    actor.wait_for_learner(stop, ack_timeout_s=0.3)
    # It waited until the learner's last word was too old, counted from that word
    # (the steps above may take most of the window on a loaded machine).
    assert 0.3 <= time.monotonic() - spoke < 2.5
    learner.drain()
    learner.publish_acks()
    start = time.monotonic()
    actor.wait_for_learner(stop)
    assert time.monotonic() - start < 0.1 and actor.acked == 5
    assert actor.metrics()["paced_s"] >= first_wait  # the waits are counted


def test_the_learner_and_the_probe_import_the_rollout_not_the_actor():
    code = (
        "import sys, services.learner_service, services.probe; "
        "assert 'services.rollout' in sys.modules; print('services.actor' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


def test_an_actor_service_s_state_resumes_the_same_actor_and_stream(tmp_path):
    cfg = config(tmp_path)
    _, actor, _ = pair(cfg)
    for _ in range(3):
        actor.step()
    state = actor.state_dict()
    assert state["actor_service"]["seq"] == 3
    other = ActorService(cfg, InProcessTransport(cfg.run_id, InProcessHub()), 0,
                         threaded_outbox=False, actor_start=actor.actor_start + 1)  # fmt: skip
    other.load_state_dict(state)
    assert (other.seq, other.actor_start) == (actor.seq, actor.actor_start)
    assert torch.equal(other.generator.get_state(), actor.generator.get_state())
    assert other.actor.state_dict() == actor.actor.state_dict()
    # A state from before actor_start was kept leaves the actor's own.
    old = {**state, "actor_service": {k: v for k, v in state["actor_service"].items()
                                      if k != "actor_start"}}  # fmt: skip
    third = ActorService(cfg, InProcessTransport(cfg.run_id, InProcessHub()), 0,
                         threaded_outbox=False, actor_start=5)  # fmt: skip
    third.load_state_dict(old)
    assert (third.seq, third.actor_start) == (3, 5)
