"""The learner's books and queue (services.ingest): streams, replays, restarts, the bounds on
senders and bytes, and the books across a checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

from services.ingest import REPLAYED, STREAMS_PER_SENDER, TOO_MANY_SENDERS, Ingest
from services.messages import TransitionBatch
from services.wire import TransitionHead


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def batch(actor: str = "actor0", seq: int = 0, start: int = 7, first: int = 0) -> TransitionBatch:
    return TransitionBatch(
        actor_id=actor,
        policy_version=0,
        seq=seq,
        actor_start=start,
        first_seq=first,
        obs=np.zeros((1, 1, 3), np.float32),
        action=np.zeros((1, 1, 4), np.float32),
        reward=np.zeros((1, 1), np.float32),
        next_obs=np.zeros((1, 1, 3), np.float32),
        terminated=np.zeros((1, 1), bool),
        truncated=np.zeros((1, 1), bool),
    )


def head(b: TransitionBatch) -> TransitionHead:
    return TransitionHead(b.actor_id, b.actor_start, b.first_seq, b.seq, 0, 0)


def offer(ingest: Ingest, b: TransitionBatch, nbytes: int = 100) -> bool:
    """The learner's path for one decoded frame: admit, then push; True if it was queued."""
    queued = len(ingest.queue)
    if ingest.admit(head(b), nbytes):
        ingest.push(b, nbytes)
    return len(ingest.queue) > queued


def make(**kw) -> Ingest:
    args = {"capacity": 100, "max_bytes": 10**6, "max_senders": 8, "sender_ttl_s": 60.0}
    return Ingest(**{**args, **kw})


def test_a_replayed_frame_is_refused_and_trained_on_once():
    ingest = make()
    for seq in range(3):
        assert offer(ingest, batch(seq=seq))
    assert not offer(ingest, batch(seq=1))  # the old frame put once more
    assert not offer(ingest, batch(seq=2))  # the last one again
    m = ingest.metrics(10)
    assert m[f"rejected/{REPLAYED}"] == 2 and len(ingest.queue) == 3
    assert m["lost/gaps"] == 0 and m["next_seq/actor0"] == 3 and m["received/actor0"] == 3
    assert offer(ingest, batch(seq=3))  # the stream goes on


def test_a_new_start_id_is_a_restart_and_an_old_stream_stays_known():
    ingest = make()
    for seq in range(4):
        offer(ingest, batch(seq=seq, start=1))
    assert offer(ingest, batch(seq=0, start=2))  # the restarted process: a new stream at 0
    assert offer(ingest, batch(seq=1, start=2))
    # A late or replayed frame of the old stream is refused; the new stream is unharmed.
    assert not offer(ingest, batch(seq=2, start=1))
    m = ingest.metrics(10)
    assert m["lost/gaps"] == 0 and m["rejected/replayed"] == 1
    assert m["received/actor0"] == 6 and m["next_seq/actor0"] == 2
    # A forged stream under the actor's id does not block the genuine one.
    assert offer(ingest, batch(seq=50, start=99))
    assert offer(ingest, batch(seq=2, start=2))
    # Only the last STREAMS_PER_SENDER streams are remembered.
    for start in range(100, 100 + STREAMS_PER_SENDER):
        offer(ingest, batch(seq=0, start=start))
    assert len(ingest.senders["actor0"].streams) == STREAMS_PER_SENDER


def test_losses_before_the_first_received_batch_are_counted_from_first_seq():
    ingest = make()
    offer(ingest, batch(seq=5, first=0))  # an outbox dropped 0..4 at start-up
    offer(ingest, batch("actor1", seq=5, first=5))  # a sender that numbers from 5
    m = ingest.metrics(10)
    assert m["lost/gaps/actor0"] == 5 and m["lost/gaps/actor1"] == 0 and m["lost/gaps"] == 5
    # next_seq = received + gaps + first_seq
    assert m["next_seq/actor0"] == m["received/actor0"] + m["lost/gaps/actor0"] + 0


def test_a_full_queue_or_a_learner_that_takes_no_data_drops_frames_undecoded():
    ingest = make(capacity=2, max_bytes=250)
    assert ingest.admit(head(batch(seq=0)), 100)
    ingest.push(batch(seq=0), 100)
    assert offer(ingest, batch(seq=1), 100)
    assert not ingest.admit(head(batch(seq=2)), 100)  # two batches: full
    ingest.pop()
    assert not ingest.admit(head(batch(seq=3)), 200)  # 100 + 200 bytes > 250
    assert offer(ingest, batch(seq=4), 150)
    ingest.pop(), ingest.pop()
    assert offer(ingest, batch(seq=5), 10**5)  # an empty queue takes one frame of any size
    ingest.pop()
    ingest.taking = False
    assert not ingest.admit(head(batch(seq=6)), 10)
    assert not ingest.admit(head(batch(seq=6)), 10)  # the same frame again: a replay
    m = ingest.metrics(10)
    # Dropped frames move the books as received ones: no gaps, next_seq at 7.
    assert m["dropped/queue"] == 3 and m["rejected/replayed"] == 1
    assert m["lost/gaps"] == 0 and m["next_seq/actor0"] == 7 and m["received/actor0"] == 7
    assert m["ingest_bytes"] == 0 and ingest.queued_bytes == 0


def test_senders_are_bounded_by_max_senders_and_the_ttl():
    clock = Clock()
    ingest = make(max_senders=3, sender_ttl_s=10.0, clock=clock)
    ingest.set_alive("live0", True)
    ingest.set_alive("live1", True)
    offer(ingest, batch("live0"))
    offer(ingest, batch("live1"))
    for i in range(20):  # strangers without tokens churn through the one free place
        clock.t += 0.1
        assert offer(ingest, batch(f"s{i}"))
    assert list(ingest.senders) == ["live0", "live1", "s19"]
    m = ingest.metrics(10)
    assert m["senders_folded"] == 19 and m["batches_received"] == 22
    # With every place held by a live sender, a new one is refused.
    ingest.set_alive("live2", True)
    clock.t += 1
    offer(ingest, batch("live2"))  # takes s19's place: it has no token
    assert not offer(ingest, batch("s99"))
    assert ingest.metrics(10)[f"rejected/{TOO_MANY_SENDERS}"] == 1
    # The TTL folds senders without a token only.
    ingest.set_alive("live2", False)
    clock.t += 11
    assert ingest.sweep() == 1 and list(ingest.senders) == ["live0", "live1"]


def test_metrics_and_acks_stay_bounded_and_name_live_actors_first():
    clock = Clock()
    ingest = make(max_senders=4096, clock=clock)
    for i in range(20_000):
        offer(ingest, batch(f"stranger{i:05d}-" + "x" * 50))
    ingest.set_alive("actor1", True)
    offer(ingest, batch("actor1"))
    m = ingest.metrics(8)
    detailed = sorted(k[len("received/") :] for k in m if k.startswith("received/"))
    assert len(detailed) == 8 and "actor1" in detailed
    assert m["senders"] == 4096 and m["senders_folded"] == 20_001 - 4096
    assert m["batches_received"] == 20_001
    ingest.mark_taken(ingest.pop())
    # Only live actors get acks. The queue was full: actor1's batch 0 was dropped, so the
    # learner is done with it, and took nothing from it.
    assert ingest.acks_due(0.5) == [("actor1", -1, 7, 0, True)]
    assert ingest.acks_due(0.5) == []  # unchanged: none until the heartbeat
    clock.t += 0.6
    assert ingest.acks_due(0.5) == [("actor1", -1, 7, 0, True)]
    # A live token set is bounded too.
    for i in range(5000):
        ingest.set_alive(f"a{i}", True)
    ingest.set_alive("not/a/segment", True)
    assert len(ingest.alive) == 4096 and ingest.alive_untracked == 5000 - 4095 + 1


def test_acks_name_the_stream_and_follow_what_was_taken():
    ingest = make()
    ingest.set_alive("actor0", True)
    for seq in range(3):
        offer(ingest, batch(seq=seq, start=5))
    ingest.mark_taken(ingest.pop())
    ingest.mark_taken(ingest.pop())
    assert ingest.acks_due(10.0) == [("actor0", 1, 5, 1, True)]
    ingest.mark_taken(ingest.pop())
    assert ingest.acks_due(10.0) == [("actor0", 2, 5, 2, True)]
    assert ingest.metrics(0)["actors_seen"] == 1


def test_acks_count_a_dropped_batch_as_done_and_say_whether_the_learner_takes_data():
    ingest = make()
    ingest.set_alive("actor0", True)
    offer(ingest, batch(seq=0, start=5))
    ingest.mark_taken(ingest.pop())
    ingest.taking = False  # the rate limiter: what arrives now is dropped
    offer(ingest, batch(seq=1, start=5))
    offer(ingest, batch(seq=2, start=5))
    assert ingest.dropped_queue == 2
    # Taken: 0; done with: up to 2 (dropped batches are never taken); not taking.
    assert ingest.acks_due(10.0) == [("actor0", 0, 5, 2, False)]
    ingest.taking = True
    assert ingest.acks_due(10.0) == [("actor0", 0, 5, 2, True)]  # a change: sent at once
    offer(ingest, batch(seq=3, start=5))
    assert ingest.acks_due(10.0) == []  # queued, not done: nothing changed
    ingest.mark_taken(ingest.pop())
    assert ingest.acks_due(10.0) == [("actor0", 3, 5, 3, True)]
    # A restarted actor's first batch is dropped: its stream is named, nothing taken from it.
    ingest.taking = False
    offer(ingest, batch(seq=0, start=6))
    assert ingest.acks_due(10.0) == [("actor0", -1, 6, 0, False)]


def test_the_books_survive_a_checkpoint_and_an_old_checkpoint_still_loads():
    ingest = make()
    ingest.set_alive("actor0", True)
    for seq in range(3):
        offer(ingest, batch(seq=seq, start=5))
    offer(ingest, batch("actor1", seq=2, start=6))
    ingest.mark_taken(ingest.pop())
    ingest.reject("bad_magic")
    saved = ingest.counters()
    assert saved["dropped_queue"] == 3  # the queued ones: the checkpoint does not hold them
    again = make()
    again.load_counters(saved)
    assert not offer(again, batch(seq=1, start=5))  # still a replay after the resume
    assert offer(again, batch(seq=4, start=5))  # seq 3 was lost with the old learner
    m = again.metrics(10)
    assert m["lost/gaps/actor0"] == 1 and m["lost/gaps/actor1"] == 2 and m["lost/gaps"] == 3
    assert m["rejected/bad_magic"] == 1 and m["actors_seen"] == 1
    # A checkpoint of before streams (one stream per actor, no id): the next stream goes on.
    old = {"next_seq": {"actor0": 4}, "received_by": {"actor0": 4}, "gaps_by": {"actor0": 0},
           "lost_gaps": 0, "batches_received": 4}  # fmt: skip
    legacy = make()
    legacy.load_counters(old)
    assert offer(legacy, batch(seq=6, start=9))
    assert legacy.metrics(10)["lost/gaps/actor0"] == 2
    # A lower cap on resume folds the senders heard from longest ago.
    small = make(max_senders=1)
    small.load_counters(saved)
    assert list(small.senders) == ["actor1"] and small.senders_folded == 1


@pytest.mark.parametrize("bad", ["actor0/x", "", "a" * 65])
def test_tokens_that_are_not_actor_ids_are_not_tracked(bad):
    ingest = make()
    ingest.set_alive(bad, True)
    assert not ingest.alive and ingest.alive_untracked == 1
