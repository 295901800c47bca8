"""Pacing (``actor.max_unconsumed``) against SAC's rate limiter: a batch the learner drops
must not hold a paced actor, and a learner that takes no data is waited for."""

import threading
import time

from tiny_config import NET, tiny_config

from services.actor_service import ActorService
from services.learner_service import LearnerService
from services.transport import InProcessHub, InProcessTransport


def paced(tmp_path):
    return tiny_config(
        tmp_path,
        "paced",
        5,
        sac={"buffer_size": 500, "batch_size": 8, "learning_starts": 4, "net": NET},
        # 4 transitions a batch, one update per transition; at most 4 owed.
        actor={"steps_per_batch": 2, "max_unconsumed": 1},
        learner={"max_backlog": 4, "max_updates_per_pass": 1, "publish_hz": None},
    )


def waited(actor: ActorService, stop_after_s: float) -> float:
    """Seconds ``wait_for_learner`` waited, ended by a stop after ``stop_after_s``."""
    stop = threading.Event()
    timer = threading.Timer(stop_after_s, stop.set)
    start = time.monotonic()  # before the timer starts: a wait to the stop is >= stop_after_s
    timer.start()
    actor.wait_for_learner(stop, ack_timeout_s=60.0)
    timer.cancel()
    return time.monotonic() - start


def test_batches_dropped_by_the_rate_limiter_do_not_hold_a_paced_actor(tmp_path):
    cfg = paced(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    learner = LearnerService(
        cfg, InProcessTransport(cfg.run_id, hub),
        spaces=(actor.actor.obs_shape, actor.actor.action_space),
    )  # fmt: skip
    for _ in range(20):  # 4 transitions in, 1 update out a pass: it falls behind
        actor.step()
        learner.step()
        if not learner.ingest.taking:
            break
    assert learner.owed_updates() > cfg.learner.max_backlog and not learner.ingest.taking
    dropped = learner.ingest.dropped_queue
    actor.step()
    actor.step()  # both arrive while the learner takes no data: dropped undecoded
    assert learner.ingest.dropped_queue == dropped + 2
    learner.publish_acks()
    # Not taking: the paced actor waits (until the stop, here).
    assert waited(actor, 0.5) >= 0.5
    while learner.owed_updates() > cfg.learner.max_backlog:  # it trains its backlog off
        learner.step()
    assert learner.ingest.taking
    learner.publish_acks()
    # Its dropped batches are done with, and the learner takes data again: no wait. (A
    # learner that acknowledged only what it took held the actor here for good: its last
    # two batches were "not yet taken" forever, and every actor of a run ended so.)
    assert waited(actor, 3.0) < 1.0
    assert actor.step() is not None
