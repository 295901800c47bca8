"""The Actor/Learner core: messages, weights versions, schedules, determinism, checkpoints."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from envs import WahbaEnv
from services.actor import Actor
from services.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from services.config import validate_config
from services.learner import Learner
from services.messages import TensorSpec, TransitionBatch, Weights, from_flat, to_flat
from services.rollout import EnvGroup, Episodes, wahba_points

NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8, 16], "head_widths": [16], "features_dim": 16},
    "hidden": [16],
}


def tiny(algo="sac", kind="bpp_rotation", seed=0, num_envs=4):
    return validate_config(
        {
            "seed": seed,
            "env": {"num_envs": num_envs, "wahba": {"n_matches": 8}},
            "algo": algo,
            "head": {"kind": kind},
            "sac": {"buffer_size": 500, "batch_size": 16, "learning_starts": 16, "net": NET},
            "ppo": {"n_steps": 8, "batch_size": 16, "n_epochs": 2, "net": NET},
        }
    )


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def make_pair(config):
    torch.manual_seed(config.seed)
    random_steps = config.sac.learning_starts if config.algo == "sac" else 0
    actor = Actor(config, random_steps=random_steps)
    learner = Learner(config, actor.obs_shape, actor.action_space, n_envs=actor.n_envs)
    return actor, learner


# ---- messages ----------------------------------------------------------------
def test_weights_round_trip_and_manifest():
    _, learner = make_pair(tiny())
    state = learner.algo.policy.state_dict()
    w = to_flat(state, version=7)
    assert w.version == 7 and w.data.dtype == np.float32
    assert w.data.size == sum(t.numel() for t in state.values())
    back = from_flat(w)
    assert list(back) == list(state)
    for name, t in state.items():
        torch.testing.assert_close(back[name], t, rtol=0, atol=0)
    json.dumps(w.header())  # the header is plain JSON
    # The buffer is a copy: changing the module later does not change it.
    with torch.no_grad():
        next(learner.algo.policy.parameters()).add_(1.0)
    torch.testing.assert_close(from_flat(w)[next(iter(state))], back[next(iter(state))])


def test_weights_reject_bad_buffers_and_manifests():
    spec = (TensorSpec("a", (2, 3), 0), TensorSpec("b", (4,), 6))
    Weights(0, spec, np.zeros(10, np.float32))
    with pytest.raises(ValueError, match="covers 10 floats"):
        Weights(0, spec, np.zeros(11, np.float32))
    with pytest.raises(ValueError, match="offset"):
        Weights(0, (TensorSpec("a", (2, 3), 0), TensorSpec("b", (4,), 7)), np.zeros(11, np.float32))
    with pytest.raises(ValueError, match="float32"):
        Weights(0, spec, np.zeros(10, np.float64))
    with pytest.raises(ValueError, match="not a float32 tensor"):
        to_flat({"steps": torch.zeros(2, dtype=torch.int64)}, 0)


def test_transition_batch_names_a_wrong_field():
    T, E = 2, 3
    fields = dict(
        actor_id="a",
        policy_version=0,
        obs=np.zeros((T, E, 5), np.float32),
        action=np.zeros((T, E, 4), np.float32),
        reward=np.zeros((T, E), np.float32),
        next_obs=np.zeros((T, E, 5), np.float32),
        terminated=np.zeros((T, E), bool),
        truncated=np.zeros((T, E), bool),
    )
    batch = TransitionBatch(**fields)
    assert batch.size == 6 and batch.as_flat()["obs"].shape == (6, 5)
    with pytest.raises(ValueError, match="reward must be float32"):
        TransitionBatch(**{**fields, "reward": np.zeros((T, E))})
    with pytest.raises(ValueError, match="next_obs"):
        TransitionBatch(**{**fields, "next_obs": np.zeros((T, E, 6), np.float32)})
    with pytest.raises(ValueError, match="log_prob and value"):
        TransitionBatch(**fields, log_prob=np.zeros((T, E), np.float32))


# ---- actor ---------------------------------------------------------------------
def test_wahba_points_pair_u_and_v_of_each_point():
    obs = np.arange(2 * 3 * 5, dtype=np.float32).reshape(2, 3, 5)
    points = wahba_points(obs)
    assert points.shape == (5, 6)
    for j in range(5):
        np.testing.assert_array_equal(points[j], np.concatenate([obs[0, :, j], obs[1, :, j]]))


def test_actor_swaps_in_only_newer_weights():
    actor, learner = make_pair(tiny())
    w0 = learner.weights()
    assert actor.load_weights(w0) and actor.version == 0
    changed = {k: v + 1.0 for k, v in from_flat(w0).items()}
    w1 = to_flat(changed, 1)
    assert actor.load_weights(w1) and actor.version == 1
    assert not actor.load_weights(w0)  # older: ignored
    assert not actor.load_weights(to_flat(from_flat(w0), 1))  # same version: ignored
    for name, t in actor.policy.state_dict().items():
        torch.testing.assert_close(t, changed[name])


def test_actor_is_deterministic_and_tags_batches():
    def run(seed):
        actor, learner = make_pair(tiny(seed=seed))
        warm = actor.collect(4)  # 16 transitions: exactly the warm-up
        actor.load_weights(learner.weights())
        acted = actor.collect(2)
        return warm, acted

    (w1, a1), (w2, a2), (w3, _) = run(0), run(0), run(1)
    assert w1.policy_version == -1 and a1.policy_version == 0
    for x, y in ((w1, w2), (a1, a2)):
        for name, arr in x.arrays().items():
            np.testing.assert_array_equal(arr, y.arrays()[name], err_msg=name)
    assert not np.array_equal(w1.obs, w3.obs)
    assert not np.array_equal(w1.action, w3.action)
    # Bingham warm-up actions are unit quaternions; every Wahba step ends 4 episodes.
    np.testing.assert_allclose(np.linalg.norm(w1.action, axis=-1), 1.0, rtol=1e-5)
    assert w1.obs.shape == (4, 4, 8, 6) and w1.episode_return.shape == (16,)
    np.testing.assert_allclose(np.sort(w1.episode_return), np.sort(w1.reward.ravel()), rtol=1e-6)
    assert w1.terminated.all() and not w1.truncated.any()


def test_actor_without_weights_refuses_to_act_after_warm_up():
    actor, _ = make_pair(tiny())
    actor.collect(4)
    with pytest.raises(RuntimeError, match="no weights"):
        actor.collect(1)


def test_env_group_resets_finished_episodes_and_keeps_the_final_observation():
    envs = [gym.wrappers.TimeLimit(gym.make("Pendulum-v1").unwrapped, 3) for _ in range(2)]
    group = EnvGroup(envs, seed=5)
    episodes = Episodes.empty()
    first = group.obs.copy()
    for t in range(3):
        before = group.obs.copy()
        next_obs, _, terminated, truncated = group.step(np.zeros((2, 1)), episodes)
        if t < 2:
            np.testing.assert_array_equal(group.obs, next_obs)
            assert not truncated.any()
    assert truncated.all() and not terminated.any()
    assert episodes.lengths == [3, 3] and len(episodes.returns) == 2
    assert not np.array_equal(group.obs, next_obs)  # reset to episode 1
    assert not np.array_equal(before, next_obs)
    assert group.episode == [1, 1]
    group.restart([0, 0])
    np.testing.assert_array_equal(group.obs, first)  # episode 0 again, same seed


# ---- learner ---------------------------------------------------------------------
def test_sac_learner_follows_learning_starts_and_train_freq():
    """SB3's schedule counts vector steps of one actor: with 4 envs, train_freq=1 and
    gradient_steps=1 mean one gradient step per 4 transitions, as SB3 with 4 envs."""
    actor, learner = make_pair(tiny())
    learner.ingest(actor.collect(4))  # 16 transitions = learning_starts
    assert learner.train_step() is None and learner.version == 0
    actor.load_weights(learner.weights())
    learner.ingest(actor.collect(2))  # 2 vector steps beyond learning_starts: 2 updates
    metrics = learner.train_step()
    assert metrics is not None and learner.version == 2
    assert learner.train_step() is None
    m = learner.metrics()
    assert m["replay_size"] == 24 and m["episodes"] == 24 and m["version"] == 2
    assert np.isfinite(m["train/critic_loss"])


def test_sac_learner_holds_an_explicit_replay_ratio():
    config = tiny()
    config = config.model_copy(update={"sac": config.sac.model_copy(update={"replay_ratio": 1.0})})
    actor, learner = make_pair(config)
    learner.ingest(actor.collect(4))  # learning_starts
    actor.load_weights(learner.weights())
    learner.ingest(actor.collect(2))  # 8 transitions at one update each
    assert learner.train_step() is not None and learner.version == 8
    assert learner.train_step() is None


def test_ppo_learner_trains_on_full_rollouts_and_drops_stale_ones():
    actor, learner = make_pair(tiny("ppo", "gpp_rotation"))
    actor.load_weights(learner.weights())
    batch = actor.collect(8)  # n_steps 8 x 4 envs = one rollout
    assert batch.log_prob is not None and batch.policy_version == 0
    assert learner.ingest(batch) == 32
    assert learner.train_step() is not None and learner.version == 1
    assert learner.ingest(batch) == 0  # version 0 is stale now
    assert learner.metrics()["stale_dropped"] == 32
    assert learner.train_step() is None
    assert actor.load_weights(learner.weights()) and actor.version == 1
    assert learner.ingest(actor.collect(4)) == 16


def test_learner_state_survives_a_checkpoint_and_continues_identically(tmp_path):
    actor, learner = make_pair(tiny())
    learner.ingest(actor.collect(4))
    actor.load_weights(learner.weights())
    learner.ingest(actor.collect(2))
    assert learner.train_step() is not None
    save_checkpoint(tmp_path, 24, {"learner": learner.state_dict(), "rng": torch.get_rng_state()},
                    {"note": "x"})  # fmt: skip
    state, meta = load_checkpoint(tmp_path)
    assert meta == {"note": "x"}
    _, other = make_pair(tiny(seed=1))  # different initial parameters
    other.load_state_dict(state["learner"])
    np.testing.assert_array_equal(other.weights().data, learner.weights().data)
    torch.set_rng_state(state["rng"])
    a = learner.algo.train(3)
    torch.set_rng_state(state["rng"])
    b = other.algo.train(3)
    assert a == b
    np.testing.assert_array_equal(other.weights().data, learner.weights().data)


# ---- checkpoints -------------------------------------------------------------------
def test_checkpoint_round_trips_nested_state_and_keeps_the_newest(tmp_path):
    state = {
        "opt": {"state": {0: {"step": torch.tensor(3.0)}}, "groups": [{"betas": (0.9, 0.999)}]},
        "gen": torch.Generator().manual_seed(4).get_state(),
        "vals": [1, 2.5, None, "s", True],
    }
    for step in (10, 20, 30):
        save_checkpoint(tmp_path, step, state, {"step": step}, keep=2)
    assert latest_checkpoint(tmp_path).name == "step_000000000030"
    assert len(list((tmp_path / "checkpoints").glob("step_*"))) == 2
    back, meta = load_checkpoint(tmp_path)
    assert meta == {"step": 30}
    assert back["opt"]["state"][0]["step"].item() == 3.0
    assert back["opt"]["groups"][0]["betas"] == (0.9, 0.999)
    assert torch.equal(back["gen"], state["gen"]) and back["vals"] == state["vals"]


def test_damaged_checkpoint_is_refused(tmp_path):
    path = save_checkpoint(tmp_path, 1, {"w": torch.ones(4)}, {})
    data = bytearray((path / "tensors.safetensors").read_bytes())
    data[-1] ^= 0xFF
    (path / "tensors.safetensors").write_bytes(bytes(data))
    with pytest.raises(ValueError, match="SHA-256"):
        load_checkpoint(path)
    with pytest.raises(ValueError, match="no checkpoint"):
        load_checkpoint(tmp_path / "elsewhere")


def test_wahba_env_list_matches_observation_layout():
    group = EnvGroup([WahbaEnv(), WahbaEnv()], seed=0)
    assert group.obs.shape == (2, 100, 6) and group.obs_shape == (100, 6)


@pytest.mark.parametrize("kind", ["bpp_rotation", "gpp_tangent", "gpp_rotation_tanh"])
def test_warm_up_actions_are_the_heads_kind_of_rotation(kind):
    """Unit quaternions for the heads that act with them (the tangent head's with w >= 0, as
    its exponential map gives), the action box for a raw 4-vector."""
    actor = Actor(tiny(kind=kind, num_envs=64), random_steps=4)
    a = actor.random_actions()
    norms = np.linalg.norm(a, axis=1)
    if kind == "gpp_rotation_tanh":
        assert not np.allclose(norms, 1.0) and (np.abs(a) <= 1).all()
    else:
        assert np.allclose(norms, 1.0, atol=1e-6)
        assert (a[:, 0] >= 0).all() == (kind == "gpp_tangent")


@pytest.mark.parametrize(
    ("kind", "slot"), [("bpp_rotation", (0, 4)), ("gpp_tangent", (0, 4)), ("gpp_rotation", None)]
)
def test_learner_checks_unit_quaternions_of_the_heads_that_act_with_them(kind, slot):
    """The tangent head's exponential map gives unit quaternions, as a Bingham's samples are;
    a batch off the unit sphere from either is refused (GPP's raw 4-vector is not checked)."""
    from services.learner_service import quaternion_slot

    assert quaternion_slot(tiny(kind=kind)) == slot
