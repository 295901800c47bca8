"""A hung or hostile actor must not stall, crash or mislead the learner.

In process (the in-process transport; each test names the defect it guards against):
replayed frames, losses before the first batch that arrived, a forged evaluation,
absurd values and non-finite updates, a torn or unwritable ``metrics.jsonl``, decoding
frames the queue would drop, acknowledgements of one actor's size, repeated
incarnations, an outbox whose session panics, and a checkpoint's renames.

Over real processes on loopback (``@pytest.mark.slow``): an actor stopped with SIGSTOP
for 10 s, 20,000 distinct sender ids, and learner restarts that must each get a new
incarnation. Each prints what it measured (``pytest -s``).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from service_procs import MetricsWatch, rss_mb, wait_for, write_config
from tiny_config import NET, tiny_config

from services.actor_service import ActorService
from services.checkpoint import latest_checkpoint, load_checkpoint
from services.learner_service import LearnerService
from services.messages import EpisodeReport, to_flat
from services.transport import InProcessHub, InProcessTransport
from services.wire import decode_weights, encode_episodes, encode_transitions


def config(tmp_path: Path, algo: str = "sac", **top):
    return tiny_config(tmp_path, "hostile", 2, algo, log_every=8, **top)


def learner_of(cfg, hub: InProcessHub, actor: ActorService, **kw) -> LearnerService:
    spaces = (actor.actor.obs_shape, actor.actor.action_space)
    return LearnerService(cfg, InProcessTransport(cfg.run_id, hub), spaces=spaces, **kw)


def pair(cfg):
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    return hub, actor, learner_of(cfg, hub, actor)


def capture(hub: InProcessHub, run_id: str, channel: str) -> list[tuple[str, bytes]]:
    frames: list[tuple[str, bytes]] = []
    InProcessTransport(run_id, hub).subscribe(channel, lambda s, p: frames.append((s, p)))
    return frames


def eval_records(cfg) -> list[dict]:
    lines = (cfg.run_dir / "metrics.jsonl").read_text().splitlines()
    return [r for r in map(json.loads, lines) if r["kind"] == "eval"]


# ---- finding 12: replays and the first sequence number ------------------------------------
def test_a_replayed_frame_is_refused_and_not_trained_on_twice(tmp_path):
    """On 0b8a757 the old frame reset actor0's stream: phantom gaps, trained on twice."""
    cfg = config(tmp_path)
    hub, actor, learner = pair(cfg)
    sent = capture(hub, cfg.run_id, "transitions")
    for _ in range(5):
        actor.step()
    learner.drain()
    steps = learner.steps
    stranger = InProcessTransport(cfg.run_id, hub)
    stranger.put("transitions", "actor0", sent[1][1])  # seq 1, sent once more
    learner.drain()
    actor.step()  # seq 5
    learner.drain()
    m = learner.metrics()
    assert learner.steps == steps + actor.steps_per_batch * cfg.env.num_envs
    assert m["lost/gaps"] == 0 and m["next_seq/actor0"] == 6
    assert m["rejected/replayed"] == 1 and m["received/actor0"] == 6


def test_batches_lost_before_the_first_that_arrived_are_counted(tmp_path):
    """On 0b8a757 the learner counted gaps only after the first batch it received."""
    cfg = config(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    actor.actor.load_weights(to_flat(actor.actor.policy.state_dict(), 0))
    for _ in range(3):
        actor.step()  # seq 0..2 put while nobody listens: lost
    learner = learner_of(cfg, hub, actor)
    actor.step()
    m = learner.metrics()
    assert m["received/actor0"] == 1 and m["lost/gaps/actor0"] == 3 and m["lost/gaps"] == 3
    assert m["next_seq/actor0"] == m["received/actor0"] + m["lost/gaps/actor0"]


# ---- finding 4: a forged evaluation ------------------------------------------------------
@pytest.mark.parametrize("key", ["actor0", "learner"])
def test_a_forged_evaluation_does_not_speak_for_the_learner(tmp_path, key):
    """On 0b8a757 a report saying actor_id 'learner' became the learner's own eval, and at
    the final version it took the place of the final evaluation."""
    cfg = config(tmp_path, total_steps=16)
    hub, actor, learner = pair(cfg)
    while not learner.done:
        actor.step()
        learner.step()
    while learner.owed_updates():
        learner.step()
    forged = EpisodeReport(
        actor_id="learner", kind="eval", step=learner.steps,
        policy_version=learner.learner.version, incarnation=learner.incarnation,
        returns=np.full(4, 1e6), lengths=np.ones(4, np.int64),
        successes=np.ones(4, np.float32), angle_errors=np.zeros(4, np.float32),
    )  # fmt: skip
    # The stranger's own frame: the encoder refuses the reserved id, so write it by hand.
    frame = encode_episodes(dataclasses.replace(forged, actor_id="x" * 7), cfg.run_id)
    frame = frame.replace(b'"actor_id":"xxxxxxx"', b'"actor_id":"learner"')
    InProcessTransport(cfg.run_id, hub).put("eval", key, frame)
    summary = learner.finish()
    records = eval_records(cfg)
    assert all(r["return_mean"] != 1e6 for r in records), records
    own = [r for r in records if r["source"] == "learner"]
    assert own and own[-1]["version"] == learner.learner.version
    assert summary["eval"]["return_mean"] == own[-1]["return_mean"] < 0
    assert learner.metrics()["rejected/bad_actor_id"] == 1


# ---- finding 5: absurd values, non-finite updates -----------------------------------------
def test_a_finite_but_absurd_reward_is_refused_and_the_learner_trains_on(tmp_path):
    """On 0b8a757 a reward of 3e38 (a finite float32) made SAC's parameters NaN."""
    cfg = config(tmp_path)
    hub, actor, learner = pair(cfg)
    good = actor.step()
    absurd = dataclasses.replace(good, seq=1, reward=np.full_like(good.reward, 3e38))
    InProcessTransport(cfg.run_id, hub).put(
        "transitions", "actor0", encode_transitions(absurd, cfg.run_id)
    )
    for _ in range(10):
        actor.step()
        learner.step()
    assert learner.metrics()["rejected/out_of_range"] == 1
    assert learner.learner.version > 0
    assert all(torch.isfinite(p).all() for p in learner.learner.algo.policy.parameters())


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_a_non_finite_update_is_rolled_back_and_never_published(tmp_path, algo):
    """Data past the codec's bounds that still breaks an update (here put straight into the
    learner): on 0b8a757 NaN parameters were published and checkpointed, and SAC then died
    in the Bingham sampler."""
    cfg = config(tmp_path, algo)
    hub, actor, learner = pair(cfg)
    published = []
    InProcessTransport(cfg.run_id, hub).subscribe_weights(published.append)
    good = actor.step()
    learner.step()
    before = {k: v.clone() for k, v in learner.learner.algo.policy.state_dict().items()}
    for i in range(8):
        bad = dataclasses.replace(
            good, seq=100 + i, reward=np.full_like(good.reward, 3e38),
            policy_version=learner.learner.version,
        )  # fmt: skip
        learner.learner.ingest(bad)  # past the codec: what a wrong but in-range value could do
        learner.step()
    after = learner.learner.algo.policy.state_dict()
    assert all(torch.isfinite(v).all() for v in after.values())
    m = learner.metrics()
    assert m["rejected/non_finite_update"] >= 1 and learner.learner.non_finite_updates >= 1
    if algo == "ppo":  # every round was bad: the policy is the one before them
        assert all(torch.equal(before[k], after[k]) for k in before)
        assert learner.learner.version >= 1  # a new version, so synchronous actors go on
    for payload in published:  # every weights frame is finite (decoding checks it)
        decode_weights(payload, cfg.run_id)
    path = learner.checkpoint()
    state, _ = load_checkpoint(path)
    assert all(torch.isfinite(t).all() for t in state["learner"]["algo"]["policy"].values())
    # and it trains on good data afterwards (SAC: the sampler still works).
    for _ in range(6):
        actor.step()
        learner.step()
    assert all(torch.isfinite(p).all() for p in learner.learner.algo.policy.parameters())


@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_a_rolled_back_round_leaves_every_tensor_as_it_was(tmp_path, algo):
    """Networks, SAC's temperature and the optimizers' moments after a rollback are those of
    before the round, to the bit; the counters moved on."""
    import copy

    from services.learner import Learner

    cfg = config(tmp_path, algo)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    actor.actor.load_weights(to_flat(actor.actor.policy.state_dict(), 0))
    good = actor.step()
    learner = Learner(cfg, actor.actor.obs_shape, actor.actor.action_space, n_envs=2)
    for i in range(4):  # a good round first, so that the optimizers hold moments
        learner.ingest(dataclasses.replace(good, seq=i))
    assert learner.train_step() is not None
    bad = dataclasses.replace(good, reward=np.full_like(good.reward, 3e38))
    for _ in range(4):  # every row of the replay (or the rollout) now
        learner.ingest(dataclasses.replace(bad, policy_version=learner.version))
    sac = algo == "sac"
    state = learner.algo.state_dict(include_replay=False) if sac else learner.algo.state_dict()
    before = copy.deepcopy(state)
    if sac:
        learner.algo.replay.pos = learner.algo.replay.size = 0  # sample only the bad rows
        learner.ingest(dataclasses.replace(bad, policy_version=learner.version))
    updates = learner.algo.n_updates
    assert learner.train_step() is None and learner.non_finite_updates == 1
    assert learner.algo.n_updates > updates
    after = learner.algo.state_dict(include_replay=False) if sac else learner.algo.state_dict()

    def same(a, b, where=""):
        if isinstance(a, torch.Tensor):
            assert torch.equal(a, b), where
        elif isinstance(a, dict):
            for k in a:
                same(a[k], b[k], f"{where}/{k}")

    for key in before:
        if key not in ("n_updates", "num_timesteps", "version", "generator"):
            same(before[key], after[key], key)


# ---- findings 9 and 10: metrics.jsonl -----------------------------------------------------
def test_resume_skips_a_torn_last_metrics_line_and_says_so(tmp_path, caplog):
    """On 0b8a757 the partial line a kill leaves stopped --resume with a JSONDecodeError."""
    cfg = config(tmp_path)
    hub, actor, learner = pair(cfg)
    for _ in range(6):
        actor.step()
        learner.step()
    learner.checkpoint()
    learner.transport.close()
    with (cfg.run_dir / "metrics.jsonl").open("a") as f:
        f.write('{"kind": "train", "step": 1, "version"')  # the kill came mid-line
    resumed = learner_of(cfg, hub, actor, resume=True)
    assert "skipped its last line, cut short" in caplog.text
    lines = (cfg.run_dir / "metrics.jsonl").read_text().splitlines()
    assert all(json.loads(line) for line in lines)
    resumed.log_train()
    assert json.loads((cfg.run_dir / "metrics.jsonl").read_text().splitlines()[-1])


def test_a_full_disk_at_a_metrics_write_is_logged_and_training_goes_on(tmp_path, caplog):
    """``metrics.jsonl`` on /dev/full: every write fails with ENOSPC. On 0b8a757 the OSError
    ended the learner at its next record."""
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full here")
    cfg = config(tmp_path)
    _, actor, learner = pair(cfg)
    (cfg.run_dir / "metrics.jsonl").symlink_to("/dev/full")
    for _ in range(12):
        actor.step()
        learner.step()
    assert learner.learner.version > 0 and learner.steps >= 3 * cfg.log_every
    assert learner.metrics()["dropped/log_records"] >= 3
    assert "failed (training goes on" in caplog.text and "No space left" in caplog.text


def test_a_failed_metrics_write_leaves_no_partial_line(tmp_path, monkeypatch):
    """A write that fails part way (a disk that fills during it): the partial line is cut
    off, so the next record is not glued to it."""
    cfg = config(tmp_path)
    _, _, learner = pair(cfg)
    learner.log({"kind": "train", "step": 0})
    real_open = Path.open

    class Half:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.f.close()

        def tell(self):
            return self.f.tell()

        def truncate(self, n):
            return self.f.truncate(n)

        def write(self, data):
            self.f.write(data[: len(data) // 2])
            self.f.flush()
            raise OSError(28, "No space left on device")

        def flush(self):
            self.f.flush()

    monkeypatch.setattr(Path, "open", lambda self, *a, **k: Half(real_open(self, *a, **k)))
    assert not learner.log({"kind": "train", "step": 1, "padding": "x" * 100})
    monkeypatch.setattr(Path, "open", real_open)
    assert learner.log({"kind": "train", "step": 2})
    lines = (cfg.run_dir / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(line)["step"] for line in lines] == [0, 2]


# ---- finding 11: frames the queue would drop are not decoded -------------------------------
def test_frames_are_not_decoded_while_the_learner_takes_no_data(tmp_path, monkeypatch):
    """On 0b8a757 every frame was decoded and validated, holding the GIL, even when the
    rate limiter was not taking data and the queue would drop it."""
    import services.learner_service as ls

    calls = []
    real = ls.decode_transitions
    monkeypatch.setattr(ls, "decode_transitions", lambda *a, **k: calls.append(1) or real(*a, **k))
    cfg = config(tmp_path, learner={"max_backlog": 1, "ingest_queue": 4})
    _, actor, learner = pair(cfg)
    for _ in range(8):
        actor.step()
    learner.step()  # takes data until it owes > 1 update; then stops taking
    while learner.owed_updates() <= cfg.learner.max_backlog and not learner.done:
        actor.step()
        learner.drain()
    learner.ingest.taking = False  # what step() sets while it owes more than max_backlog
    decoded = len(calls)
    for _ in range(20):
        actor.step()
    m = learner.metrics()
    assert len(calls) == decoded  # none of the 20 was decoded
    assert m["dropped/queue"] >= 20 and m["lost/gaps"] == 0


def test_the_ingest_queue_is_bounded_in_bytes(tmp_path):
    """On 0b8a757 the queue held learner.ingest_queue batches of any size."""
    cfg = config(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    actor.actor.load_weights(to_flat(actor.actor.policy.state_dict(), 0))
    frame = len(encode_transitions(actor.step(), cfg.run_id))  # every batch's size
    cfg = config(tmp_path, learner={"ingest_bytes": 3 * frame, "ingest_queue": 256})
    learner = learner_of(cfg, hub, actor)
    for _ in range(10):
        actor.step()
    m = learner.metrics()
    assert len(learner.ingest.queue) == 3 and m["ingest_bytes"] == 3 * frame
    assert m["dropped/queue"] == 7


# ---- finding 2 (in process): one acknowledgement per actor, of constant size ----------------
def test_each_actor_gets_its_own_acknowledgement_of_constant_size(tmp_path):
    """On 0b8a757 one frame listed every actor ever seen, and every actor read all of it."""
    cfg = config(tmp_path, actor={"steps_per_batch": 2, "max_unconsumed": 2})
    hub = InProcessHub()
    actors = [
        ActorService(cfg, InProcessTransport(cfg.run_id, hub), i, threaded_outbox=False)
        for i in range(20)
    ]
    learner = learner_of(cfg, hub, actors[0])
    acks = capture(hub, cfg.run_id, "acks")
    for a in actors:
        a.step()
    learner.drain()
    learner.publish_acks()
    assert sorted(s for s, _ in acks) == sorted(a.name for a in actors)
    sizes = {len(p) for _, p in acks}
    assert max(sizes) - min(sizes) <= 8  # the actor's name and numbers differ in length only
    assert all(a.acked == 0 for a in actors)  # each read its own: batch 0 taken


# ---- finding 3 (in process): incarnations ------------------------------------------------
@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_every_learner_start_gets_an_incarnation_no_earlier_start_had(tmp_path, algo):
    """On 0b8a757 a learner that died before its first checkpoint restarted at incarnation
    0, and two resumes from one checkpoint both got its incarnation + 1: the actors then
    refused the new learner's weights as stale (and synchronous PPO deadlocked)."""
    from services.cli import _checkpoint_exists

    cfg = config(tmp_path, algo)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    seen = []

    def start(resume: bool) -> LearnerService:
        learner = learner_of(cfg, hub, actor, resume=resume)
        seen.append(learner.incarnation)
        return learner

    def train_a_little(learner: LearnerService, rounds: int = 6) -> None:
        for _ in range(rounds):
            actor.step()
            learner.step()

    first = start(resume=False)
    train_a_little(first)
    first.transport.close()  # dies before its first checkpoint
    second = start(resume=_checkpoint_exists(cfg))  # --resume-if-exists: starts over
    train_a_little(second)
    assert actor.version[0] == second.incarnation  # the actor took the new learner's weights
    second.checkpoint()
    train_a_little(second)
    second.transport.close()
    third = start(resume=True)
    train_a_little(third)
    third.transport.close()  # dies before its next checkpoint
    fourth = start(resume=True)  # from the same checkpoint as the third
    train_a_little(fourth)
    assert len(set(seen)) == len(seen) == 4, seen
    assert seen == sorted(seen)
    assert actor.version[0] == fourth.incarnation and actor.metrics()["weights_loaded"] >= 4
    assert (cfg.run_dir / "incarnation").read_text().strip() == str(fourth.incarnation)


def test_overwrite_keeps_the_incarnation_counter(tmp_path):
    cfg = config(tmp_path)
    hub, actor, learner = pair(cfg)
    learner.checkpoint()
    again = learner_of(cfg, hub, actor, overwrite=True)
    assert again.incarnation == learner.incarnation + 1 and again.steps == 0


# ---- finding 14: an outbox whose session panics; a checkpoint's renames ----------------------
class Panic(BaseException):
    """What pyo3 raises for a Rust panic: ``pyo3_runtime.PanicException`` is a BaseException."""


class PanickingTransport(InProcessTransport):
    def put(self, channel, source, payload):
        if channel == "transitions":
            raise Panic("zenoh panicked")
        super().put(channel, source, payload)


def test_a_panic_in_the_outbox_is_logged_counted_and_ends_the_actor(tmp_path, caplog):
    """On 0b8a757 the sender thread died silently (it caught Exception only); the actor
    stepped on, its outbox filled and dropped everything, and nobody restarted it."""
    cfg = config(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, PanickingTransport(cfg.run_id, hub), 0)
    learner = learner_of(cfg, hub, actor)
    stop = threading.Event()
    timer = threading.Timer(10.0, stop.set)  # bounds the test on code that never raises
    timer.start()
    try:  # OutboxFailedError, a RuntimeError
        with pytest.raises(RuntimeError, match="the outbox stopped after a put raised Panic"):
            actor.run(stop)
    finally:
        timer.cancel()
        actor.close()
    assert not stop.is_set()
    assert actor.outbox.failures == 1 and actor.metrics()["outbox_failures"] == 1
    assert "raised Panic: zenoh panicked; the outbox stops" in caplog.text
    learner.close()


def test_a_checkpoint_fsyncs_the_directories_of_its_renames(tmp_path, monkeypatch):
    """On 0b8a757 the directory holding a renamed checkpoint (and ``latest``) was never
    fsynced, so a power cut could lose the rename that the save had reported done."""
    import services.checkpoint as checkpoint

    events = []
    real_replace, real_open = os.replace, os.open
    opened: dict[int, str] = {}

    def replace(src, dst):
        events.append(("replace", str(dst)))
        real_replace(src, dst)

    def open_(path, flags, *a):
        fd = real_open(path, flags, *a)
        opened[fd] = str(path)
        return fd

    def fsync(fd):
        events.append(("fsync", opened.get(fd, f"fd {fd}")))

    monkeypatch.setattr(checkpoint.os, "replace", replace)
    monkeypatch.setattr(checkpoint.os, "open", open_)
    monkeypatch.setattr(checkpoint.os, "fsync", fsync)
    path = checkpoint.save_checkpoint(tmp_path, 3, {"w": torch.ones(2)}, {"n": 1})
    root = str(path.parent)
    for i, (what, where) in enumerate(events):
        if what == "replace":
            assert ("fsync", str(Path(where).parent)) in events[i + 1 :], (where, events)
    assert ("fsync", root) in events and ("fsync", str(path) + ".tmp") in events
    monkeypatch.undo()
    assert latest_checkpoint(tmp_path) == path and load_checkpoint(path)[1] == {"n": 1}


# ---- real processes ------------------------------------------------------------------------
pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")


def report(title: str, **numbers: float | str) -> None:
    cells = ", ".join(
        f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}" for k, v in numbers.items()
    )
    print(f"\n[hostile] {title}: {cells}")


def _links(endpoint: str) -> list[str]:
    return ["--set", f"transport.connect=[{endpoint}]"]


def _router_listening(endpoint: str) -> bool:
    from services.launch import _port_in_use, parse_endpoint

    return _port_in_use(*parse_endpoint(endpoint))


class FrameClock:
    """Arrival times and sizes of every frame on a key, through the test's own session; for
    metrics frames (``run`` given) their values too."""

    def __init__(self, session, key: str, run: str | None = None) -> None:
        from services.wire import decode_metrics

        self.times: list[float] = []
        self.sizes: list[int] = []
        self.values: list[dict[str, float]] = []
        self.last: bytes | None = None
        self._lock = threading.Lock()

        def on_sample(sample) -> None:
            payload = sample.payload.to_bytes()
            values = decode_metrics(payload, run).values if run is not None else {}
            with self._lock:
                self.times.append(time.monotonic())
                self.sizes.append(len(payload))
                self.values.append(values)
                self.last = payload

        self._sub = session.declare_subscriber(key, on_sample)

    def between(self, after: float, before: float) -> list[dict[str, float]]:
        """The values of the frames that arrived in ``[after, before]``."""
        with self._lock:
            return [v for t, v in zip(self.times, self.values, strict=True) if after <= t <= before]

    def longest_gap(self, after: float, before: float) -> float:
        with self._lock:
            ts = [after, *(t for t in self.times if after <= t <= before), before]
        return max(b - a for a, b in itertools.pairwise(ts))

    def close(self) -> None:
        self._sub.undeclare()


@pytest.mark.slow
def test_an_actor_stopped_for_10_s_stalls_neither_the_learner_nor_the_other_actor(
    procs, tmp_path, free_port
):
    """SIGSTOP of actor0 (it stops reading its weights, acks and everything). On 0b8a757 the
    learner's BLOCK puts of weights and acks then waited about 5 s at a time: its update
    count stood still, actor1 got no weights, and its loop passes took seconds."""
    import zenoh

    from services.config import TransportConfig
    from services.transport import zenoh_config

    endpoint = f"tcp/127.0.0.1:{free_port}"
    # Weights of about 60 kB (as a real policy's, and more), so that a reader that stops
    # fills the router's queue towards it within seconds; passes of at most 4 updates, so
    # that a pass stays far below 1 s on a busy machine too.
    net = {"encoder": "pointnet", "pointnet": {"conv_widths": [16, 32], "head_widths": [32],
           "features_dim": 32}, "hidden": [64, 64]}  # fmt: skip
    config = write_config(
        tmp_path / "c.yaml", "stall", tmp_path / "runs", total_steps=10**7,
        sac={"buffer_size": 4000, "batch_size": 16, "learning_starts": 64, "net": net},
        learner={"metrics_every_s": 0.5, "max_updates_per_pass": 4},
    )  # fmt: skip
    cfg = ["--config", str(config), *_links(endpoint)]
    procs.start("router", "router", "--listen", endpoint)
    wait_for(lambda: _router_listening(endpoint), 60, "the router")
    watch = MetricsWatch(endpoint, "stall")
    session = zenoh.open(zenoh_config(TransportConfig(connect=[endpoint])))
    beats = FrameClock(session, "bpp/stall/metrics/learner", "stall")
    try:
        procs.start("learner", "learner", *cfg)
        procs.start("actor0", "actor", *cfg, "--index", "0")
        procs.start("actor1", "actor", *cfg, "--index", "1")
        wait_for(lambda: watch.get("learner", "n_updates") > 50, 120, "the learner to train")
        wait_for(lambda: watch.get("actor1", "version") > 0, 30, "actor1 to get weights")
        # From a steady state: in one full-suite run, actor1 had only its join reply
        # (version 1) for over 7 s after it joined, before any stop.
        joined = watch.get("actor1", "version")
        wait_for(lambda: watch.get("actor1", "version") > joined + 5, 30, "actor1 to follow")
        time.sleep(2.0)
        before = watch.latest_of("learner"), watch.latest_of("actor1")
        os.killpg(procs.procs["actor0"].pid, signal.SIGSTOP)
        t_stop = time.monotonic()
        try:
            samples = []
            while time.monotonic() - t_stop < 10.0:
                time.sleep(1.0)
                samples.append((watch.get("learner", "n_updates"), watch.get("actor1", "version")))
        finally:
            os.killpg(procs.procs["actor0"].pid, signal.SIGCONT)
        t_cont = time.monotonic()
        time.sleep(1.5)  # the next metrics of the learner and of actor1
        learner = watch.latest_of("learner")
        gap = beats.longest_gap(t_stop, t_cont)
        # Growing throughout: in each half of the stop, not only before it began.
        half = len(samples) // 2
        assert samples[half][0] > before[0]["n_updates"] and samples[-1][0] > samples[half][0]
        assert samples[half][1] > before[1]["version"] and samples[-1][1] > samples[half][1]
        # Metrics come every 0.5 s from the loop: a stalled loop shows as a gap.
        assert gap < 1.0 + 0.5 + 0.5, gap
        # No put waited, and no pass of the loop took over 1 s, in any metrics period of the
        # stop (and the one after it).
        during = [v for v in beats.between(t_stop, t_cont + 1.0) if "loop_recent_max_s" in v]
        longest = max(v["loop_recent_max_s"] for v in during)
        longest_put = max(v["put_recent_max_s"] for v in during)
        assert len(during) >= 10, during
        assert longest_put < 1.0 and longest < 1.0, during
        wait_for(lambda: watch.get("actor0", "version") >= learner["version"], 30, "catch-up")
        report(
            "actor0 SIGSTOP 10 s",
            learner_updates_during=str(int(samples[-1][0] - before[0]["n_updates"])),
            actor1_versions_during=str(int(samples[-1][1] - before[1]["version"])),
            longest_loop_pass_while_stopped_s=longest,
            longest_put_while_stopped_s=longest_put,
            longest_loop_pass_since_start_s=learner["loop_max_s"],
            longest_gap_between_learner_metrics_s=gap,
            actor0_weights_polls=str(int(watch.get("actor0", "weights_polls"))),
        )
    finally:
        beats.close()
        session.close()
        watch.close()


def _with_actor_id(frame: bytes, actor: str) -> bytes:
    """``frame`` with its header's actor id replaced (the encoder refuses a bad one)."""
    import struct

    hlen = struct.unpack_from("<I", frame, 8)[0]
    start = -(-(12 + hlen) // 64) * 64
    header = json.loads(frame[12 : 12 + hlen])
    header["actor_id"] = actor
    raw = json.dumps(header, separators=(",", ":")).encode()
    pad = -(12 + len(raw)) % 64
    return frame[:8] + struct.pack("<I", len(raw)) + raw + bytes(pad) + frame[start:]


def _tiny_batch(actor: str, seq: int = 0):
    from services.messages import TransitionBatch

    q = np.array([[[1.0, 0.0, 0.0, 0.0]]], np.float32)
    return TransitionBatch(
        actor_id=actor, policy_version=-1, seq=seq, actor_start=1,
        obs=np.zeros((1, 1, 8, 6), np.float32), action=q, reward=np.zeros((1, 1), np.float32),
        next_obs=np.zeros((1, 1, 8, 6), np.float32), terminated=np.ones((1, 1), bool),
        truncated=np.zeros((1, 1), bool),
    )  # fmt: skip


@pytest.mark.slow
def test_twenty_thousand_sender_ids_leave_the_learner_healthy(procs, tmp_path, free_port):
    """A stranger with the actor role sends one batch under each of 20,000 ids (pod churn,
    or an attack), some of them 64 characters long, and ids of 65 characters. On 0b8a757
    the learner's metrics and acks frames outgrew max_header_bytes: receivers rejected
    them, ``bpp health --role learner`` said unhealthy, pacing went off, and a resume
    (the ids were checkpointed) was broken again."""
    import zenoh

    from services.config import TransportConfig, load_config
    from services.health import check_health
    from services.transport import zenoh_config
    from services.wire import decode_metrics

    endpoint = f"tcp/127.0.0.1:{free_port}"
    config = write_config(tmp_path / "c.yaml", "crowd", tmp_path / "runs", total_steps=10**7)
    run = load_config(config, ["transport.connect=[" + endpoint + "]"])
    cfg = ["--config", str(config), *_links(endpoint)]
    procs.start("router", "router", "--listen", endpoint)
    wait_for(lambda: _router_listening(endpoint), 60, "the router")
    session = zenoh.open(zenoh_config(TransportConfig(connect=[endpoint])))
    beats = FrameClock(session, "bpp/crowd/metrics/learner")
    acks = FrameClock(session, "bpp/crowd/acks/*")
    try:
        procs.start("learner", "learner", *cfg)
        procs.start("actor0", "actor", *cfg, "--index", "0")
        wait_for(lambda: "actor actor0 joined" in procs.log("learner"), 90, "the learner")
        health = check_health(run, "learner", timeout_s=20)
        assert health.healthy, health.detail
        wait_for(lambda: beats.last is not None, 30, "the learner's metrics")
        wait_for(
            lambda: decode_metrics(beats.last, "crowd").values.get("received/actor0", 0) > 0,
            60,
            "a batch of actor0",
        )
        rss_before = rss_mb(procs.procs["learner"].pid)
        ids = [f"pod{i:05d}" for i in range(19_990)] + [f"{i}" + "z" * 63 for i in range(10)]
        assert max(map(len, ids)) == 64
        control = zenoh.CongestionControl.BLOCK
        t_send = time.monotonic()
        for name in ids:
            session.put(
                f"bpp/crowd/transitions/{name}", encode_transitions(_tiny_batch(name), "crowd"),
                congestion_control=control,
            )  # fmt: skip
        for i in range(5):
            name = f"{i}" + "y" * 64  # 65 characters: refused
            frame = _with_actor_id(encode_transitions(_tiny_batch("a"), "crowd"), name)
            session.put(f"bpp/crowd/transitions/{name}", frame, congestion_control=control)

        def metrics() -> dict[str, float]:
            return (
                decode_metrics(beats.last, "crowd", source="learner").values if beats.last else {}
            )

        wait_for(
            lambda: (
                metrics().get("batches_received", 0) >= 20_000
                and metrics().get("rejected/bad_actor_id", 0) >= 5
            ),
            240,
            "the learner to book 20,000 senders",
        )
        took = time.monotonic() - t_send
        time.sleep(1.0)
        values = metrics()
        rss_after = rss_mb(procs.procs["learner"].pid)
        health = check_health(run, "learner", timeout_s=20)
        assert health.healthy, health.detail
        assert values["senders"] <= 4096 and values["senders_folded"] >= 20_000 - 4096
        detailed = [k for k in values if k.startswith("received/")]
        assert len(detailed) <= 64 and "received/actor0" in detailed
        limit = run.transport.max_header_bytes
        metrics_max, acks_max = max(beats.sizes[-20:]), max(acks.sizes) if acks.sizes else 0
        assert metrics_max < limit / 8 and acks_max < 512
        # The actor is still paced by its own acknowledgement.
        assert procs.procs["actor0"].poll() is None

        # A resume from the checkpoint SIGTERM writes stays healthy.
        procs.stop("learner")
        _, meta = load_checkpoint(tmp_path / "runs" / "crowd")
        assert len(meta["ingest"]["senders"]) <= 4096
        procs.start("learner2", "learner", *cfg, "--resume")
        wait_for(lambda: "waiting for actors" in procs.log("learner2"), 90, "the resume")
        assert "resumed" in procs.log("learner2")
        health = check_health(run, "learner", timeout_s=20)
        assert health.healthy, health.detail
        report(
            "20,000 sender ids",
            booked_in_s=took,
            learner_rss_before_mib=rss_before,
            learner_rss_after_mib=rss_after,
            metrics_frame_bytes=str(metrics_max),
            ack_frame_bytes=str(acks_max),
            max_header_bytes=str(limit),
            senders_kept=str(int(values["senders"])),
            senders_folded=str(int(values["senders_folded"])),
            checkpoint_state_json_bytes=str(
                (latest_checkpoint(tmp_path / "runs" / "crowd") / "state.json").stat().st_size
            ),
        )
    finally:
        beats.close()
        acks.close()
        session.close()


def _incarnation_config(tmp_path: Path, algo: str) -> Path:
    extra = {}
    if algo == "ppo":
        extra = {
            "head": {"kind": "gpp_rotation"},
            "ppo": {"n_steps": 8, "batch_size": 32, "n_epochs": 1, "net": NET,
                    "rollout_samples": 32, "max_policy_lag": 0},
            "actor": {"steps_per_batch": 8},
        }  # fmt: skip
    return write_config(
        tmp_path / f"{algo}.yaml", f"inc-{algo}", tmp_path / "runs", total_steps=10**7,
        algo=algo, **extra,
    )  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("algo", ["sac", "ppo"])
def test_restarted_learners_get_new_incarnations_and_the_actors_follow(
    procs, tmp_path, free_port, algo
):
    """kill -9 of a learner before its first checkpoint, then of a resumed one before its
    next; each new start (``--resume-if-exists``, as in compose and Kubernetes) must get an
    incarnation no earlier start had, and the actor must act with its weights (for
    synchronous PPO: the learner's version must grow again). On 0b8a757 the second start
    was incarnation 0 again and the fourth repeated the third's."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    run = f"inc-{algo}"
    config = _incarnation_config(tmp_path, algo)
    cfg = ["--config", str(config), *_links(endpoint)]
    procs.start("router", "router", "--listen", endpoint)
    wait_for(lambda: _router_listening(endpoint), 60, "the router")
    watch = MetricsWatch(endpoint, run)
    run_dir = tmp_path / "runs" / run
    try:
        procs.start("actor0", "actor", *cfg, "--index", "0")
        incarnations = []

        def start(name: str, until_version: int) -> None:
            t0 = time.monotonic()
            procs.start(name, "learner", *cfg, "--resume-if-exists")
            wait_for(lambda: "waiting for actors" in procs.log(name), 90, f"{name} to start")
            inc = int(procs.log(name).split("(incarnation ")[1].split(")")[0])
            incarnations.append(inc)
            wait_for(
                lambda: (
                    watch.get("learner", "incarnation") == inc
                    and watch.get("actor0", "incarnation") == inc
                    and watch.get("learner", "version") >= until_version
                ),
                90,
                f"the actor to act with {name}'s weights and {name} to train",
            )
            report(
                f"{algo} {name}", incarnation=str(inc), start_to_following_s=time.monotonic() - t0
            )

        start("learner1", 3)
        procs.stop("learner1", signal.SIGKILL)  # before any checkpoint
        assert latest_checkpoint(run_dir) is None
        start("learner2", 3)
        procs.stop("learner2")  # SIGTERM: a checkpoint
        ckpt = latest_checkpoint(run_dir)
        start("learner3", load_checkpoint(ckpt)[1]["weights_version"] + 3)
        procs.stop("learner3", signal.SIGKILL)  # dies before its next checkpoint
        assert latest_checkpoint(run_dir) == ckpt
        start("learner4", load_checkpoint(ckpt)[1]["weights_version"] + 3)
        assert len(set(incarnations)) == 4 and incarnations == sorted(incarnations), incarnations
        assert "following the restarted learner" in procs.log("actor0")
        assert "ignored weights" not in procs.log("actor0")
        assert procs.stop("learner4") == 0
        assert procs.stop("actor0") == 0
    finally:
        watch.close()
