"""``learner.publish_hz``: the learner's weights go out at most that often in the service,
whatever its update rate, and ``bpp train`` is unaffected by it."""

import itertools
import json
import time

import pytest
import torch
from tiny_config import tiny_config

from services.actor_service import ActorService
from services.learner_service import LearnerService
from services.train import train
from services.transport import InProcessHub, InProcessTransport
from services.wire import decode_weights


def config(tmp_path, publish_hz, run_id="rate", learner=None, **top):
    learner = {"publish_hz": publish_hz, **(learner or {})}
    return tiny_config(tmp_path, run_id, 4, log_every=1000, learner=learner, **top)


#: Fields of a metrics record that measure time, not the run.
TIMING = frozenset(
    {"wall_s", "steps_per_s", "env_steps_per_s", "updates_per_s", "loop_max_s",
     "loop_recent_max_s", "put_max_s", "put_recent_max_s"}
)  # fmt: skip


class Service:
    """An actor and a learner on one in-process hub, and every weights frame published."""

    def __init__(self, cfg, **learner_kw):
        hub = InProcessHub()
        transport = InProcessTransport(cfg.run_id, hub)
        self.actor = ActorService(cfg, transport, 0, threaded_outbox=False)
        self.frames: list[bytes] = []
        InProcessTransport(cfg.run_id, hub).subscribe_weights(self.frames.append)
        self.learner = LearnerService(
            cfg,
            InProcessTransport(cfg.run_id, hub),
            spaces=(self.actor.actor.obs_shape, self.actor.actor.action_space),
            **learner_kw,
        )
        self.cfg = cfg

    def versions(self) -> list[int]:
        manifest = self.actor.manifest
        return [decode_weights(f, self.cfg.run_id, manifest).version for f in self.frames]

    def train(self, batches: int) -> None:
        for _ in range(batches):
            self.actor.step()
            self.learner.step()


def test_publish_hz_bounds_the_weights_frames_whatever_the_update_rate(tmp_path):
    bounded = Service(config(tmp_path, publish_hz=1e-3, run_id="bounded"))
    bounded.train(20)
    assert bounded.learner.learner.version > 10  # many updates ...
    assert bounded.versions() == [0]  # ... and one publish (the first), for 1000 s
    bounded.learner.finish()  # the final weights go out at once
    assert bounded.versions() == [0, bounded.learner.learner.version]

    unbounded = Service(config(tmp_path, publish_hz=None, run_id="unbounded"))
    unbounded.train(20)
    version = unbounded.learner.learner.version
    assert unbounded.versions() == list(range(version + 1))  # every update (publish_every 1)


def test_a_version_held_back_goes_out_after_the_interval_without_a_new_update(tmp_path):
    service = Service(config(tmp_path, publish_hz=1.0))
    for _ in range(50):  # an update soon after a publish is held back for up to 1 s
        service.train(1)
        if service.versions()[-1] < service.learner.learner.version:
            break
    while service.learner.owed_updates():  # train what is due, without publishing
        service.learner.train_due()
    version = service.learner.learner.version
    assert version > 0 and service.versions()[-1] < version
    time.sleep(1.5 * service.learner.publish_interval_s)
    assert service.learner.step() == 0  # no data, no update: the held-back version goes out
    assert service.versions()[-1] == version


def test_publish_every_still_applies_under_publish_hz(tmp_path):
    cfg = config(tmp_path, publish_hz=1e6, learner={"publish_every": 4})
    service = Service(cfg)
    service.train(20)
    versions = service.versions()
    assert len(versions) > 2
    assert all(b - a >= 4 for a, b in itertools.pairwise(versions)), versions


def test_bpp_train_ignores_publish_hz(tmp_path):
    torch.set_num_threads(1)
    runs = {}
    for name, hz in (("unbounded", None), ("bounded", 1e-3)):
        cfg = config(tmp_path, publish_hz=hz, run_id=name, total_steps=96, eval_every=48)
        summary = train(cfg)
        lines = (tmp_path / name / "metrics.jsonl").read_text().splitlines()
        records = [{k: v for k, v in json.loads(x).items() if k not in TIMING} for x in lines]
        runs[name] = (summary["version"], json.dumps(summary["eval"]), records)
    assert runs["bounded"][0] > 10
    assert runs["bounded"] == runs["unbounded"]


@pytest.mark.parametrize("bad", [0, -1.0, float("inf"), float("nan")])
def test_publish_hz_must_be_a_positive_finite_rate(tmp_path, bad):
    from services.config import ConfigError

    with pytest.raises(ConfigError, match=r"learner\.publish_hz"):
        config(tmp_path, publish_hz=bad)


def test_acks_keep_their_heartbeat_through_a_long_pass(tmp_path):
    """A pass of the loop takes up to max_updates_per_pass updates (seconds on a busy CPU);
    a paced actor takes a learner silent for 2 s as gone. So acknowledgements go out
    between updates too, not only between passes."""
    from services.learner_service import ACK_HEARTBEAT_S

    class SlowLearner(LearnerService):
        def train_due(self, max_updates: int = 16) -> int:
            time.sleep(0.1)  # a slow update
            return super().train_due(max_updates)

    cfg = config(
        tmp_path, publish_hz=None, learner={"max_updates_per_pass": 12},
        actor={"steps_per_batch": 2, "max_unconsumed": 2},
    )  # fmt: skip
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    acks: list[float] = []
    InProcessTransport(cfg.run_id, hub).subscribe("acks", lambda *_: acks.append(time.monotonic()))
    learner = SlowLearner(
        cfg, InProcessTransport(cfg.run_id, hub),
        spaces=(actor.actor.obs_shape, actor.actor.action_space),
    )  # fmt: skip
    for _ in range(8):  # 32 transitions: 24 updates owed after the warm-up of 8
        actor.step()
    learner.drain()
    assert learner.owed_updates() >= 12
    acks.clear()
    began = time.monotonic()
    assert learner.step() == 12
    took = time.monotonic() - began
    assert took >= 1.2
    # Every heartbeat interval of the pass had an acknowledgement (give or take an update).
    gaps = [b - a for a, b in itertools.pairwise([began, *acks])]
    assert len(acks) >= int(took / (ACK_HEARTBEAT_S + 0.2)), (took, acks)
    assert max(gaps) < ACK_HEARTBEAT_S + 0.5, gaps


def test_weights_latest_answers_a_poll_only_with_newer_weights():
    hub = InProcessHub()
    learner, actor = InProcessTransport("run", hub), InProcessTransport("run", hub)
    assert actor.fetch_weights(0.1) is None
    learner.publish_weights(b"v3", (1, 3))
    assert actor.fetch_weights(0.1) == b"v3"  # a joining actor: no stamp of its own
    assert actor.fetch_weights(0.1, newer_than=(1, 3)) is None  # it has them: nothing sent
    assert actor.fetch_weights(0.1, newer_than=(1, 2)) == b"v3"
    assert actor.fetch_weights(0.1, newer_than=(0, 9)) == b"v3"  # a newer incarnation
    assert actor.fetch_weights(0.1, newer_than=(2, 0)) is None  # a stale learner's
    learner.publish_weights(b"unstamped")
    assert actor.fetch_weights(0.1, newer_than=(9, 9)) == b"unstamped"


def test_a_polling_actor_that_has_the_newest_weights_gets_no_frame(tmp_path):
    """A learner that publishes rarely (PPO between rollouts, SAC waiting for data) was
    sent every actor its whole weights frame every actor.weights_poll_s, unchanged."""
    cfg = config(tmp_path, publish_hz=None, actor={"steps_per_batch": 2, "weights_poll_s": 0.05})
    service = Service(cfg)
    replies: list[bytes] = []
    fetch = service.actor.transport.fetch_weights

    def counted(*args, **kwargs):
        got = fetch(*args, **kwargs)
        if got is not None:
            replies.append(got)
        return got

    service.actor.transport.fetch_weights = counted
    service.actor.step()  # takes the learner's first weights (version 0)
    for _ in range(3):
        time.sleep(0.06)
        assert not service.actor.poll_weights()
    assert service.actor.weights_polls == 3 and replies == []
