"""The learner's ingest: bounded books of who sent what, and a bounded queue of batches.

Frames arrive on the transport's thread; :class:`Ingest` holds, under one lock,

- the **queue** of decoded batches waiting for the learner's loop, bounded in
  batches (``learner.ingest_queue``) and in bytes (``learner.ingest_bytes``, the
  frames' sizes summed; an empty queue takes one frame of any size);
- the **books** of each sender: its streams, the batches received from it,
  those lost on the way (gaps), the last one the learner took and the last one
  it is done with (taken, or dropped by its queue);
- the run's **totals**: ``batches_received``, ``lost/gaps``, ``dropped/queue``
  and ``rejected/<reason>``, which cover every sender, forgotten ones too.

**Streams.** A sender (an actor id) numbers its batches ``seq = first_seq,
first_seq + 1, ...`` within one *stream*, named by the ``actor_start`` that
its process drew when it started (:mod:`services.messages`). The books keep
the next ``seq`` expected of the :data:`STREAMS_PER_SENDER` streams of each
sender heard from last. A batch of a known stream with a ``seq`` below the
expected one is refused as ``replayed`` (a frame sent again, or an old frame
put once more); one above it counts the batches in between as lost
(``lost/gaps``). The first batch of a new stream (a restarted actor) counts
the batches from ``first_seq`` to its ``seq`` as lost, so that losses before
the first batch that arrived (an outbox's drops at start-up) are counted too.
Of a sender with one stream, ``next_seq = received + gaps + first_seq``.

**Bounds.** The books hold at most ``learner.max_senders`` senders. A sender
with no liveliness token (``alive/actor/<id>``) and no batch for
``learner.sender_ttl_s`` is folded into the totals and forgotten
(``senders_folded``; :meth:`Ingest.sweep`). A new sender at the cap takes the
place of the sender heard from longest ago among those without a token; if
every one has a token, its batch is refused (``too_many_senders``). The
liveliness tokens tracked are bounded likewise (``alive_untracked`` counts
those beyond). A forgotten sender heard from again starts new books: a
replay of its old frames is then not recognised, and its gaps restart from
``first_seq``.

**Acknowledgements** (:meth:`Ingest.acks_due`, for actors that pace
themselves): per live sender, the last batch taken from it, the last one the
learner is *done* with (taken, or dropped undecoded by its queue: a dropped
batch will never be taken, so a paced actor must not wait for it), and
whether the learner is taking data at all (:attr:`Ingest.taking`).

**Admission** (:meth:`Ingest.admit`, before the frame is decoded): a frame
is refused if there is no room for a new sender; it is *dropped undecoded*
(counted in ``dropped/queue``, its books advanced as if received) when the
queue is full or the learner is not taking data (:attr:`Ingest.taking`:
SAC's rate limiter owes too many updates, or the run is done). Decoding a
frame that would be dropped anyway costs the training loop the GIL for
nothing. A frame whose stream has passed its ``seq`` is refused as
``replayed``: after decoding (:meth:`Ingest.push`) if it is decoded, so that
a bad frame is refused for what the codec finds, or at once if it would be
dropped.
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, NamedTuple

from services.messages import TransitionBatch
from services.wire import ACTOR_ID_PATTERN, TransitionHead

__all__ = ["REPLAYED", "STREAMS_PER_SENDER", "TOO_MANY_SENDERS", "Ack", "Ingest", "Sender"]

#: Streams (process starts) remembered per sender.
STREAMS_PER_SENDER = 4
#: Reasons of the books (beside the codec's, :class:`services.wire.Reason`).
REPLAYED = "replayed"
TOO_MANY_SENDERS = "too_many_senders"

_ID = re.compile(ACTOR_ID_PATTERN)


class Ack(NamedTuple):
    """What the learner acknowledges to a paced actor (``bpp/<run>/acks/<actor>``).

    ``start`` is the stream (``actor_start``) of the last batch the learner is done with,
    ``done`` that batch's ``seq``, and ``seq`` the last batch of that stream it took (-1:
    none yet; all three -1: nothing received from the actor yet). ``taking``: whether the
    learner takes data now (not while SAC's rate limiter owes more than
    ``learner.max_backlog`` updates, nor after ``total_steps``).
    """

    actor: str
    seq: int
    start: int
    done: int
    taking: bool


def _pair(value: Any) -> tuple[int, int] | None:
    return None if value is None else (int(value[0]), int(value[1]))


@dataclass
class Sender:
    """One sender's books.

    ``streams`` maps ``actor_start`` to the next ``seq`` expected, the stream
    heard from last at the end (``None``: a stream restored from a checkpoint
    of before streams had ids, which the next stream continues).
    ``taken`` is ``(actor_start, seq)`` of the last batch the learner took, ``done`` of the
    last it is done with (taken, or dropped undecoded by its queue).
    """

    streams: dict[int | None, int] = field(default_factory=dict)
    received: int = 0
    gaps: int = 0
    taken: tuple[int, int] | None = None
    done: tuple[int, int] | None = None
    heard: float = 0.0

    def finish(self, start: int, seq: int) -> None:
        """The learner is done with batch ``seq`` of stream ``start`` (taken or dropped)."""
        if self.done is None or self.done[0] != start or seq > self.done[1]:
            self.done = (start, seq)

    @property
    def next_seq(self) -> int:
        """The next ``seq`` expected of the stream heard from last."""
        return next(reversed(self.streams.values()), 0)


class Ingest:
    """The learner's books and queue; see the module docstring.

    Args:
        capacity: batches the queue holds (``learner.ingest_queue``).
        max_bytes: bytes of frames the queue holds (``learner.ingest_bytes``).
        max_senders: senders the books hold (``learner.max_senders``).
        sender_ttl_s: how long a sender without a token is remembered after its last batch.
        clock: monotonic seconds (tests).
    """

    def __init__(
        self,
        capacity: int,
        max_bytes: int,
        max_senders: int,
        sender_ttl_s: float,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.capacity = capacity
        self.max_bytes = max_bytes
        self.max_senders = max_senders
        self.sender_ttl_s = sender_ttl_s
        self.clock = clock
        self.cond = threading.Condition()
        self.queue: deque[tuple[TransitionBatch, int]] = deque()
        self.queued_bytes = 0
        self.taking = True
        self.rejected: dict[str, int] = {}
        self.dropped_queue = 0
        self.lost_gaps = 0
        self.batches_received = 0
        self.senders: OrderedDict[str, Sender] = OrderedDict()  # heard from longest ago first
        self.senders_folded = 0
        self.actors_seen = 0  # senders the learner took a batch from (forgotten ones too)
        self.alive: set[str] = set()
        self.alive_untracked = 0
        self._acks_sent: dict[str, tuple[Ack, float]] = {}

    # ---- the transport thread ---------------------------------------------------------
    def reject(self, reason: str) -> None:
        with self.cond:
            self._reject(reason)

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def admit(self, head: TransitionHead, nbytes: int) -> bool:
        """Whether to decode the frame of ``head`` (``nbytes`` long) and :meth:`push` it.

        False: it was refused (``too_many_senders``; counted), or it is dropped undecoded
        because the queue is full or :attr:`taking` is off (counted in ``dropped/queue`` and
        entered in its sender's books, unless its stream passed it: then ``replayed``). A
        frame that is decoded is checked against its stream after the codec's checks, in
        :meth:`push`, so that a bad frame is refused for what the codec finds first."""
        with self.cond:
            if not self._make_room(head.actor_id):
                self._reject(TOO_MANY_SENDERS)
                return False
            if self._room(nbytes):
                return True
            if self._replayed(head):
                self._reject(REPLAYED)
            else:
                self._record(head).finish(head.actor_start, head.seq)
                self.dropped_queue += 1
            return False

    def push(self, batch: TransitionBatch, nbytes: int) -> None:
        """Book and queue a decoded batch that :meth:`admit` let through: refused if its
        stream passed its ``seq`` (``replayed``), dropped if the queue filled meanwhile."""
        head = TransitionHead(
            batch.actor_id, batch.actor_start, batch.first_seq, batch.seq,
            batch.policy_version, batch.incarnation,
        )  # fmt: skip
        with self.cond:
            if self._replayed(head):
                self._reject(REPLAYED)
                return
            if not self._make_room(head.actor_id):
                self._reject(TOO_MANY_SENDERS)
                return
            sender = self._record(head)
            if not self._room(nbytes):
                sender.finish(head.actor_start, head.seq)
                self.dropped_queue += 1
                return
            self.queue.append((batch, nbytes))
            self.queued_bytes += nbytes
            self.cond.notify()

    def _room(self, nbytes: int) -> bool:
        if not self.taking or len(self.queue) >= self.capacity:
            return False
        return not self.queue or self.queued_bytes + nbytes <= self.max_bytes

    def _make_room(self, actor: str) -> bool:
        """Whether ``actor`` has books or may have them (making room for it at the cap)."""
        if actor in self.senders or len(self.senders) < self.max_senders:
            return True
        return self._evict_one()

    def _replayed(self, head: TransitionHead) -> bool:
        """Whether ``head``'s stream is known and has passed its ``seq``."""
        sender = self.senders.get(head.actor_id)
        expected = None if sender is None else sender.streams.get(head.actor_start)
        return expected is not None and head.seq < expected

    def _evict_one(self) -> bool:
        """Forget the sender heard from longest ago that holds no liveliness token."""
        for actor in self.senders:
            if actor not in self.alive:
                self._fold(actor)
                return True
        return False

    def _fold(self, actor: str) -> None:
        # Its batches and gaps are in the totals already: forgetting it loses only its detail.
        del self.senders[actor]
        self._acks_sent.pop(actor, None)
        self.senders_folded += 1

    def _record(self, head: TransitionHead) -> Sender:
        sender = self.senders.get(head.actor_id)
        if sender is None:
            sender = self.senders[head.actor_id] = Sender()
        expected = sender.streams.pop(head.actor_start, None)
        if expected is None:
            legacy = sender.streams.pop(None, None)
            expected = legacy if legacy is not None and legacy <= head.seq else head.first_seq
        gap = head.seq - expected
        sender.gaps += gap
        self.lost_gaps += gap
        sender.streams[head.actor_start] = head.seq + 1
        while len(sender.streams) > STREAMS_PER_SENDER:
            del sender.streams[next(iter(sender.streams))]
        sender.received += 1
        self.batches_received += 1
        sender.heard = self.clock()
        self.senders.move_to_end(head.actor_id)
        return sender

    def set_alive(self, ident: str, alive: bool) -> None:
        """A liveliness token ``alive/actor/<ident>`` appeared (True) or went (False)."""
        with self.cond:
            if not alive:
                self.alive.discard(ident)
                self._acks_sent.pop(ident, None)
            elif _ID.fullmatch(ident) is None:
                self.alive_untracked += 1
            elif ident not in self.alive:
                if len(self.alive) >= self.max_senders:
                    self.alive_untracked += 1
                else:
                    self.alive.add(ident)

    # ---- the learner's loop -----------------------------------------------------------
    def pop(self) -> TransitionBatch | None:
        with self.cond:
            if not self.queue:
                return None
            batch, nbytes = self.queue.popleft()
            self.queued_bytes -= nbytes
            return batch

    def wait(self, timeout_s: float) -> None:
        with self.cond:
            if not self.queue:
                self.cond.wait(timeout_s)

    def mark_taken(self, batch: TransitionBatch) -> None:
        """The learner took ``batch``: what its sender's acknowledgement says."""
        with self.cond:
            sender = self.senders.get(batch.actor_id)
            if sender is None:  # forgotten while the batch waited
                return
            if sender.taken is None:
                self.actors_seen += 1
            sender.taken = (batch.actor_start, batch.seq)
            sender.finish(batch.actor_start, batch.seq)

    def sweep(self) -> int:
        """Fold the senders without a liveliness token whose last batch is older than the
        TTL; returns how many."""
        now = self.clock()
        with self.cond:
            stale = [
                actor
                for actor, sender in self.senders.items()
                if actor not in self.alive and now - sender.heard > self.sender_ttl_s
            ]
            for actor in stale:
                self._fold(actor)
            return len(stale)

    def acks_due(self, heartbeat_s: float) -> list[Ack]:
        """The :class:`Ack` of each live actor whose acknowledgement changed since its last
        one (or the learner started or stopped taking data), or whose last one is
        ``heartbeat_s`` old; marked as sent."""
        now = self.clock()
        out = []
        with self.cond:
            for actor in sorted(self.alive):
                sender = self.senders.get(actor)
                done = sender.done if sender is not None else None
                if sender is None or done is None:
                    ack = Ack(actor, -1, -1, -1, self.taking)
                else:
                    taken = sender.taken
                    seq = taken[1] if taken is not None and taken[0] == done[0] else -1
                    ack = Ack(actor, seq, done[0], done[1], self.taking)
                last = self._acks_sent.get(actor)
                if last is None or last[0] != ack or now - last[1] >= heartbeat_s:
                    self._acks_sent[actor] = (ack, now)
                    out.append(ack)
        return out

    # ---- reports ------------------------------------------------------------------------
    def metrics(self, detail: int) -> dict[str, float]:
        """The totals, plus ``received/<a>``, ``lost/gaps/<a>`` and ``next_seq/<a>`` for at
        most ``detail`` senders: the live ones, then those heard from last."""
        with self.cond:
            out = {
                "dropped/queue": float(self.dropped_queue),
                "lost/gaps": float(self.lost_gaps),
                "batches_received": float(self.batches_received),
                "actors_alive": float(len(self.alive)),
                "alive_untracked": float(self.alive_untracked),
                "actors_seen": float(self.actors_seen),
                "senders": float(len(self.senders)),
                "senders_folded": float(self.senders_folded),
                "ingest_len": float(len(self.queue)),
                "ingest_bytes": float(self.queued_bytes),
            }
            live = sorted(a for a in self.senders if a in self.alive)
            rest = [a for a in reversed(self.senders) if a not in self.alive]
            for actor in sorted([*live, *rest][:detail]):
                sender = self.senders[actor]
                out[f"received/{actor}"] = float(sender.received)
                out[f"lost/gaps/{actor}"] = float(sender.gaps)
                out[f"next_seq/{actor}"] = float(sender.next_seq)
            rejected = dict(self.rejected)
        out["rejected_total"] = float(sum(rejected.values()))
        out.update({f"rejected/{k}": float(v) for k, v in sorted(rejected.items())})
        return out

    def counters(self) -> dict[str, Any]:
        """What a checkpoint keeps, so that the books run on across a resume.

        A resumed learner counts as lost (``lost/gaps``) every batch an actor numbered
        after the checkpoint, those its crashed predecessor took in and those sent while no
        learner ran alike. The batches still queued are counted as dropped by the queue: the
        checkpoint does not hold them, so a resumed learner never trains on them.
        """
        with self.cond:
            return {
                "rejected": dict(self.rejected),
                "dropped_queue": self.dropped_queue + len(self.queue),
                "lost_gaps": self.lost_gaps,
                "batches_received": self.batches_received,
                "senders_folded": self.senders_folded,
                "actors_seen": self.actors_seen,
                "senders": {
                    actor: {
                        "streams": [[start, seq] for start, seq in s.streams.items()],
                        "received": s.received,
                        "gaps": s.gaps,
                        "taken": list(s.taken) if s.taken is not None else None,
                        "done": list(s.done) if s.done is not None else None,
                    }
                    for actor, s in self.senders.items()
                },
            }

    def load_counters(self, saved: Mapping[str, Any]) -> None:
        """Undo :meth:`counters` (or read the per-actor dicts of older checkpoints). Senders
        beyond ``max_senders`` (the cap was lowered) are folded, those heard from longest
        ago first; the TTL of the rest starts now."""

        def counts(key: str) -> dict[str, int]:
            return {str(k): int(v) for k, v in saved.get(key, {}).items()}

        now = self.clock()
        senders: OrderedDict[str, Sender] = OrderedDict()
        if "senders" in saved:
            for actor, s in saved["senders"].items():
                senders[str(actor)] = Sender(
                    streams={
                        (None if start is None else int(start)): int(seq)
                        for start, seq in s["streams"]
                    },
                    received=int(s["received"]),
                    gaps=int(s["gaps"]),
                    taken=_pair(s["taken"]),
                    # Before "done" was kept, what was taken is all that was known done.
                    done=_pair(s.get("done", s["taken"])),
                    heard=now,
                )
        else:  # one stream per actor, without an id
            gaps = counts("gaps_by")
            received = counts("received_by")
            for actor, seq in counts("next_seq").items():
                senders[actor] = Sender(
                    {None: seq}, received.get(actor, 0), gaps.get(actor, 0), heard=now
                )
        with self.cond:
            self.rejected = counts("rejected")
            self.dropped_queue = int(saved.get("dropped_queue", 0))
            self.lost_gaps = int(saved.get("lost_gaps", 0))
            self.batches_received = int(saved.get("batches_received", 0))
            self.senders_folded = int(saved.get("senders_folded", 0))
            self.actors_seen = int(saved.get("actors_seen", 0))
            self.senders = senders
            while len(self.senders) > self.max_senders:
                self._fold(next(iter(self.senders)))
