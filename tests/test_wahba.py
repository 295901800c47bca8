"""The Wahba environment: reward identities, seeding, and batch == single."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import envs
from bpp.rotations import chordal_distance, quat_multiply, quat_to_matrix
from envs.wahba import WahbaBatch, WahbaConfig, WahbaEnv, score_quaternions

torch.set_num_threads(1)


def _episode(env: WahbaEnv, action=None):
    obs, _ = env.reset()
    obs2, reward, terminated, truncated, info = env.step(
        np.array([1.0, 0.0, 0.0, 0.0]) if action is None else action
    )
    assert terminated and not truncated
    np.testing.assert_array_equal(obs, obs2)
    return obs, reward, info


def test_reward_is_zero_for_the_true_quaternion_and_its_negation() -> None:
    env = WahbaEnv()
    for seed in range(5):
        env.reset(seed=seed)
        q_true = env.step(np.array([1.0, 0.0, 0.0, 0.0]))[4]["q_true"]
        for action in (q_true, -q_true, 2.5 * q_true, -0.3 * q_true):
            env.reset(seed=seed)  # the same problem again
            _, reward, _, _, info = env.step(action)
            assert reward == pytest.approx(0.0, abs=1e-12)
            assert info["angle_error"] == pytest.approx(0.0, abs=1e-6)


def test_reward_is_minus_eight_for_a_half_turn_error() -> None:
    env = WahbaEnv(seed=1)
    env.reset(seed=3)
    q_true = env.step(np.array([1.0, 0.0, 0.0, 0.0]))[4]["q_true"]
    for axis in np.eye(3):
        # q* (x) (0, n): R* followed by 180 degrees about n.
        wrong = quat_multiply(torch.tensor(q_true), torch.tensor([0.0, *axis], dtype=torch.float64))
        env.reset(seed=3)
        _, reward, _, _, info = env.step(wrong.numpy())
        assert reward == pytest.approx(-8.0, abs=1e-9)
        assert info["angle_error"] == pytest.approx(math.pi, abs=1e-6)


def test_reward_equals_minus_chordal_distance() -> None:
    rng = np.random.default_rng(0)
    batch = WahbaBatch(256, seed=5)
    batch.reset()
    actions = rng.normal(size=(256, 4))
    _, reward, _, _, info = batch.step(actions)
    unit = torch.tensor(actions / np.linalg.norm(actions, axis=1, keepdims=True))
    q_true = torch.tensor(info["q_true"])
    np.testing.assert_allclose(reward, -chordal_distance(unit, q_true).numpy(), atol=1e-12)
    frobenius = ((quat_to_matrix(unit) - quat_to_matrix(q_true)) ** 2).sum(dim=(-1, -2))
    np.testing.assert_allclose(reward, -frobenius.numpy(), atol=1e-9)
    assert reward.max() <= 0.0 and reward.min() >= -8.0


def test_observation_is_rotated_unit_vectors_with_noise() -> None:
    config = WahbaConfig(n_matches=100, noise_sigma=0.01)
    batch = WahbaBatch(64, config, seed=2)
    obs, _ = batch.reset()
    assert obs.shape == (64, 2, 3, 100) and obs.dtype == np.float32
    _, _, _, _, info = batch.step(np.tile([1.0, 0.0, 0.0, 0.0], (64, 1)))
    u, v = obs[:, 0].astype(np.float64), obs[:, 1].astype(np.float64)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-6)
    R = quat_to_matrix(torch.tensor(info["q_true"])).numpy()
    residual = v - R @ u
    assert residual.std() == pytest.approx(0.01, rel=0.05)
    assert abs(residual.mean()) < 1e-3
    # v = R u, not R^T u: the transposed guess leaves a large residual.
    assert np.abs(v - np.transpose(R, (0, 2, 1)) @ u).std() > 0.1


def test_max_angle_bounds_the_rotations() -> None:
    batch = WahbaBatch(2000, WahbaConfig(max_angle_deg=30.0), seed=0)
    batch.reset()
    _, _, _, _, info = batch.step(np.tile([1.0, 0.0, 0.0, 0.0], (2000, 1)))
    angle = np.degrees(info["angle_error"])  # error to the identity = angle of R
    assert angle.max() <= 30.0 + 1e-9 and angle.max() > 29.0
    # Angles are uniform on [0, max]: the mean is max / 2.
    assert angle.mean() == pytest.approx(15.0, abs=0.5)
    assert (info["q_true"][:, 0] >= 0.0).all()


def test_batch_equals_single_env_for_the_same_seed() -> None:
    config = WahbaConfig(n_matches=17)
    rng = np.random.default_rng(1)
    actions = rng.normal(size=(96, 4))
    single = WahbaEnv(config, seed=42)
    singles = [_episode(single, actions[i]) for i in range(96)]
    batch = WahbaBatch(48, config, seed=42)
    for start in (0, 48):
        obs, _ = batch.reset()
        _, reward, terminated, truncated, info = batch.step(actions[start : start + 48])
        assert terminated.all() and not truncated.any()
        for i in range(48):
            s_obs, s_reward, s_info = singles[start + i]
            np.testing.assert_array_equal(obs[i], s_obs)
            assert reward[i] == s_reward
            np.testing.assert_array_equal(info["q_true"][i], s_info["q_true"])
            assert info["angle_error"][i] == s_info["angle_error"]


def test_seeding_is_deterministic() -> None:
    a, b = WahbaEnv(seed=9), WahbaEnv(seed=9)
    for _ in range(3):
        np.testing.assert_array_equal(_episode(a)[0], _episode(b)[0])
    first = _episode(a)[0]
    again = WahbaEnv()
    np.testing.assert_array_equal(again.reset(seed=9)[0], WahbaEnv(seed=9).reset()[0])
    assert not np.array_equal(WahbaEnv(seed=10).reset()[0], WahbaEnv(seed=9).reset()[0])
    assert not np.array_equal(first, WahbaEnv(seed=9).reset()[0])  # episodes differ


@pytest.mark.parametrize(
    "action, message",
    [
        (np.zeros(4), "zero norm"),
        (np.array([np.nan, 0.0, 0.0, 1.0]), "NaN or inf"),
        (np.array([np.inf, 0.0, 0.0, 1.0]), "NaN or inf"),
        (np.array([1.0, 0.0, 0.0]), "quaternion"),
    ],
)
def test_bad_actions_raise(action: np.ndarray, message: str) -> None:
    env = WahbaEnv(seed=0)
    env.reset()
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_raises() -> None:
    env = WahbaEnv(seed=0)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    env.reset()
    env.step(np.array([1.0, 0.0, 0.0, 0.0]))
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.array([1.0, 0.0, 0.0, 0.0]))


def test_batch_accepts_torch_actions_and_checks_shape() -> None:
    batch = WahbaBatch(8, seed=0)
    batch.reset()
    actions = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
    reward = batch.step(actions)[1]
    batch.reset(seed=0)
    np.testing.assert_array_equal(reward, batch.step(actions.numpy())[1])
    batch.reset()
    with pytest.raises(ValueError, match="8 quaternion"):
        batch.step(np.ones((4, 4)))
    with pytest.raises(ValueError, match="rows"):
        score_quaternions(np.array([[1.0, 0, 0, 0], [0.0, 0, 0, 0]]), np.eye(4)[:2])


def test_gymnasium_registration_and_checker() -> None:
    env = gym.make("bpp/Wahba-v0", config=WahbaConfig(n_matches=10))
    assert env.observation_space.shape == (2, 3, 10)
    check_env(env.unwrapped, skip_render_check=True)
    env.close()


def test_factory_builds_single_and_batched_wahba() -> None:
    single = envs.make("bpp/Wahba-v0", seed=3, wahba={"n_matches": 12})
    assert isinstance(single, WahbaEnv)
    assert single.observation_space.shape == (2, 3, 12)
    assert single.action_space.shape == (envs.ROTATION_ACTION_DIM,)
    batch = envs.make("bpp/Wahba-v0", seed=3, num_envs=5, wahba={"n_matches": 12})
    assert isinstance(batch, WahbaBatch)
    assert batch.observation_space.shape == (5, 2, 3, 12)
    assert batch.single_action_space.shape == (4,)
    np.testing.assert_array_equal(batch.reset()[0][0], single.reset()[0])
    with pytest.raises(ValueError, match="action modes rotation"):
        envs.make("bpp/Wahba-v0", action_mode="delta")
    with pytest.raises(ValueError, match="n_matches"):
        envs.make("bpp/Wahba-v0", wahba={"n_matches": 1})
    with pytest.raises(ValueError, match="extra"):
        envs.make("bpp/Wahba-v0", wahba={"n_match": 10})


def test_spaces_from_config_match_the_built_wahba_env():
    from envs import EnvConfig, make_from_config
    from envs.spaces import spaces_from_config

    config = EnvConfig(wahba={"n_matches": 7})
    obs, action = spaces_from_config(config)
    env = make_from_config(config)
    assert env.observation_space == obs and env.action_space == action
