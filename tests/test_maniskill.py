"""ManiSkill3 pose tasks behind the pose action adapter (CPU sim, CPU render).

Tests marked ``sim`` need mani_skill, sapien and a Vulkan device
(``scripts/setup_vulkan.sh``). Where one is missing they skip, saying which and
what to install, except in CI (``CI`` set and not ``false``/``0``), where they
run and fail: CI must have the simulator (``tests/conftest.py``). Envs are built once per module and
reset with a fixed seed in each test, because building one costs up to a few
seconds.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import envs
from bpp.distributions import pose
from envs.maniskill.config import ManiSkillConfig
from envs.maniskill.layout import POSE_ACTION_LAYOUT
from envs.maniskill.pose_action import (
    MAX_STEP_ROTATION_FRACTION,
    clip_rotation,
    quat_to_euler_xyz,
    unit_quaternion,
    validate_pose_action,
)
from envs.maniskill.vulkan import VulkanUnavailableError, require_vulkan_device

torch.set_num_threads(1)
sim = pytest.mark.sim
# ManiSkill 3.0.1 calls np.isnan on torch tensors, which numpy 2 flags on every step.
pytestmark = pytest.mark.filterwarnings("ignore:__array_wrap__:DeprecationWarning")

GRIPPER_DOWN = np.array([0.0, 1.0, 0.0, 0.0])


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    from bpp.rotations import quat_multiply

    return quat_multiply(torch.as_tensor(a, dtype=torch.float64), torch.as_tensor(b)).numpy()


def _angle(q1: np.ndarray, q2: np.ndarray) -> float:
    return 2.0 * math.acos(min(1.0, abs(float(np.dot(q1, q2)))))


# ----------------------------------------------------------------- no simulator


def test_layout_matches_policy_heads() -> None:
    assert POSE_ACTION_LAYOUT.translation == pose.TRANSLATION == slice(0, 3)
    assert POSE_ACTION_LAYOUT.quaternion == pose.QUATERNION == slice(3, 7)
    assert POSE_ACTION_LAYOUT.gripper == pose.GRIPPER == slice(7, 8)
    assert envs.POSE_ACTION_DIM == 8 and envs.ROTATION_ACTION_DIM == 4


def test_unit_quaternion_is_sign_invariant() -> None:
    rng = np.random.default_rng(0)
    for q in [*rng.normal(size=(20, 4)), np.array([0.0, -0.3, 0.0, 0.4])]:
        a, b = unit_quaternion(q), unit_quaternion(-q)
        assert a == b
        assert math.isclose(math.sqrt(sum(v * v for v in a)), 1.0, rel_tol=1e-12)
        assert a[0] >= 0.0


@pytest.mark.parametrize(
    "bad, message",
    [
        ([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], "zero norm"),
        ([0.0, np.nan, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0], "NaN or inf in its translation"),
        ([0.0, 0.0, 0.0, np.inf, 0.0, 0.0, 0.0, 0.0], "NaN or inf in its quaternion"),
        ([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -np.inf], "NaN or inf in its gripper"),
        ([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], "shape"),
    ],
)
def test_validate_rejects_bad_actions(bad: list[float], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        validate_pose_action(bad)


def test_clip_rotation_keeps_axis_and_saturates_angle() -> None:
    q = unit_quaternion([math.cos(1.2), 0.0, math.sin(1.2), 0.0])  # 2.4 rad about +y
    w, x, y, z = clip_rotation(q, 0.1)
    assert math.isclose(2.0 * math.atan2(y, w), 0.1, rel_tol=1e-12)
    assert x == 0.0 and z == 0.0 and y > 0.0
    # A rotation within the limit is sent as it is, so the error rotation converges.
    small = unit_quaternion([math.cos(0.03), 0.0, 0.0, -math.sin(0.03)])  # 0.06 rad about -z
    assert clip_rotation(small, 0.1) == small
    assert clip_rotation((1.0, 0.0, 0.0, 0.0), 0.1) == (1.0, 0.0, 0.0, 0.0)


def test_factory_rejects_bad_config() -> None:
    with pytest.raises(ValueError, match="allowed: bpp/Wahba-v0, ReachPose-v1"):
        envs.make("Reach-v9")
    with pytest.raises(ValueError, match="action modes delta, next_best_pose"):
        envs.make("PickCube-v1", action_mode="rotation")
    with pytest.raises(ValueError, match="workspace"):
        ManiSkillConfig(pose_action={"workspace_low": (1, 0, 0), "workspace_high": (0, 1, 1)})
    with pytest.raises(ValueError, match="both workspace_low and workspace_high"):
        ManiSkillConfig(pose_action={"workspace_low": (0, 0, 0)})
    with pytest.raises(ValueError, match="lingering"):
        ManiSkillConfig(reward_mode="dense")  # episode_end 'success' by default
    assert ManiSkillConfig(reward_mode="dense", episode_end="time_limit").reward_offset == 0.0
    assert ManiSkillConfig().reward_offset == -1.0


def test_workspaces_resolve_per_task() -> None:
    from envs.maniskill.config import DEFAULT_WORKSPACE, TASK_WORKSPACES, resolve_workspace

    config = ManiSkillConfig()
    reach = config.reach_pose
    low, high = resolve_workspace("ReachPose-v1", config)
    np.testing.assert_allclose(low, np.array(reach.target_low) - reach.workspace_margin)
    np.testing.assert_allclose(high, np.array(reach.target_high) + reach.workspace_margin)
    assert resolve_workspace("PickCube-v1", config) == TASK_WORKSPACES["PickCube-v1"]
    assert resolve_workspace("LiftPegUpright-v1", config) == DEFAULT_WORKSPACE
    own = ManiSkillConfig(pose_action={"workspace_low": (0, 0, 0), "workspace_high": (1, 1, 1)})
    assert resolve_workspace("ReachPose-v1", own) == ((0, 0, 0), (1, 1, 1))


# -------------------------------------------------------------------- simulator


@sim
def test_euler_conversion_matches_maniskill() -> None:
    from mani_skill.utils.geometry import rotation_conversions as rc

    from bpp.rotations import quat_to_matrix

    rng = np.random.default_rng(1)
    quats = rng.normal(size=(64, 4))
    for q in quats:
        uq = unit_quaternion(q)
        ours = torch.tensor(quat_to_euler_xyz(uq), dtype=torch.float64)
        matrix = quat_to_matrix(torch.tensor(uq, dtype=torch.float64))
        ref = rc.matrix_to_euler_angles(matrix, "XYZ")
        # Compare rotations, not angles: at gimbal lock the angles are not unique.
        back = rc.euler_angles_to_matrix(ours, "XYZ")
        assert torch.allclose(back, matrix, atol=1e-12)
        assert torch.allclose(rc.euler_angles_to_matrix(ref, "XYZ"), matrix, atol=1e-6)


@sim
def test_largest_step_rotation_is_not_clipped_by_controller() -> None:
    # The controller clips its Euler-angle vector to norm 0.1 rad; our largest
    # step must stay below that for every axis.
    limit = 0.1
    rng = np.random.default_rng(2)
    for axis in rng.normal(size=(2000, 3)):
        axis /= np.linalg.norm(axis)
        q = unit_quaternion([0.0, *axis])  # 180 degrees: the largest rotation
        step = clip_rotation(q, MAX_STEP_ROTATION_FRACTION * limit)
        assert np.linalg.norm(quat_to_euler_xyz(step)) < limit


@pytest.fixture(scope="module")
def pick_delta(simulator):
    env = envs.make("PickCube-v1", action_mode="delta", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def pick_pose(simulator):
    env = envs.make("PickCube-v1", action_mode="next_best_pose", seed=0)
    yield env
    env.close()


@pytest.fixture(scope="module")
def reach_pose(simulator):
    env = envs.make("ReachPose-v1", action_mode="next_best_pose", seed=0)
    yield env
    env.close()


@sim
def test_vulkan_device_found_and_error_says_what_to_install(monkeypatch) -> None:
    import sapien

    require_vulkan_device()

    def no_driver(device):
        raise RuntimeError("vk::createInstanceUnique: ErrorIncompatibleDriver")

    monkeypatch.setattr(sapien.render, "RenderSystem", no_driver)
    with pytest.raises(VulkanUnavailableError, match="mesa-vulkan-drivers") as err:
        require_vulkan_device()
    assert "bookworm-backports" in str(err.value) and ">= 24" in str(err.value)


@sim
@pytest.mark.parametrize("task", ["ReachPose-v1", "LiftPegUpright-v1", "PegInsertionSide-v1"])
@pytest.mark.parametrize("mode", ["delta", "next_best_pose"])
def test_task_resets_and_steps(task: str, mode: str) -> None:
    env = envs.make(task, action_mode=mode, seed=1)
    obs, info = env.reset()
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    assert env.action_space.shape == (8,)
    rng = np.random.default_rng(0)
    for _ in range(2):
        action = env.action_space.sample()
        action[3:7] = rng.normal(size=4)
        obs, reward, terminated, truncated, info = env.step(action)
        assert obs.shape == env.observation_space.shape and np.isfinite(obs).all()
        assert isinstance(reward, float) and math.isfinite(reward)
        assert isinstance(terminated, bool) and isinstance(truncated, bool)
        assert isinstance(info["success"], bool)
        assert -1.0 <= reward <= 0.0  # normalized dense, shifted: success ends the episode
        if task == "ReachPose-v1":  # the reward of the state the step leaves
            weight = env.env.unwrapped.task_config.rotation_weight
            error = info["position_error"] + weight * info["chordal_error"]
            steepness = env.env.unwrapped.task_config.reward_steepness
            expected = 0.0 if info["success"] else -math.tanh(steepness * error)
            assert reward == pytest.approx(expected, rel=1e-5, abs=1e-6)
    env.close()


@sim
def test_pick_cube_both_modes_step(pick_delta, pick_pose) -> None:
    for env in (pick_delta, pick_pose):
        obs, _ = env.reset(seed=0)
        assert obs.shape == (42,)
        _, reward, _, _, info = env.step(np.array([0, 0, 0.3, 1, 0, 0, 0, 1.0]))
        assert math.isfinite(reward) and "is_grasped" in info


@sim
def test_delta_step_commands_the_documented_pose(pick_delta) -> None:
    env = pick_delta
    env.reset(seed=0)
    arm = env.env.unwrapped.agent.controller.controllers["arm"]
    p0, q0 = env.tcp_pose_at_base()
    t = np.array([0.5, -0.3, 0.2])
    half = math.pi / 4  # a 90 degree rotation about +z of the base
    action = np.array([*t, math.cos(half), 0.0, 0.0, math.sin(half), 1.0])
    env.step(action)
    # Translation: 0.1 m per unit, base axes.
    np.testing.assert_allclose(arm._target_pose.p[0].numpy(), p0 + 0.1 * t, atol=1e-6)
    # Rotation: min(theta, 0.099) rad about +z, left-multiplied (base frame).
    angle = MAX_STEP_ROTATION_FRACTION * 0.1
    delta = np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])
    expected = _quat_mul(delta, np.array(q0))
    assert _angle(arm._target_pose.q[0].numpy().astype(np.float64), expected) < 1e-5
    # The arm really turns the positive way about +z (ManiSkill 3.0.1 reverses
    # its rotation commands; the adapter must undo that).
    for _ in range(4):
        env.step(action)
    _, q1 = env.tcp_pose_at_base()
    relative = _quat_mul(np.array(q1), np.array([q0[0], -q0[1], -q0[2], -q0[3]]))
    assert relative[3] * relative[0] > 0.02


@sim
def test_delta_clips_target_to_workspace() -> None:
    ceiling = 0.21  # the rest TCP is about 0.18 m above the base
    env = envs.make(
        "LiftPegUpright-v1",
        action_mode="delta",
        seed=0,
        maniskill={
            "pose_action": {
                "workspace_low": (0.2, -0.5, 0.005),
                "workspace_high": (0.85, 0.5, ceiling),
            }
        },
    )
    env.reset()
    p0, _ = env.tcp_pose_at_base()
    assert p0[2] < ceiling < p0[2] + 0.1
    arm = env.env.unwrapped.agent.controller.controllers["arm"]
    env.step(np.array([0, 0, 5.0, 1, 0, 0, 0, 1]))  # asks for +0.5 m: clipped twice
    assert float(arm._target_pose.p[0, 2]) == pytest.approx(ceiling, abs=1e-6)
    env.close()


def _fresh_rollout(task: str, mode: str, seed: int, actions: np.ndarray) -> np.ndarray:
    """Observations of one episode on a newly built env.

    PhysX keeps contact caches across ``reset`` (they are not part of
    ManiSkill's state), so bit-for-bit comparisons use envs with the same history.
    """
    env = envs.make(task, action_mode=mode, seed=seed)
    first, _ = env.reset()
    trajectory = [first] + [env.step(a)[0] for a in actions]
    trajectory.append(env.reset()[0])  # seedless: follows from the first seed
    env.close()
    return np.stack(trajectory)


@sim
def test_quaternion_sign_does_not_matter() -> None:
    rng = np.random.default_rng(3)
    actions = rng.uniform(-1, 1, size=(4, 8))
    flipped = actions.copy()
    flipped[:, 3:7] *= -1.0
    np.testing.assert_array_equal(
        _fresh_rollout("PickCube-v1", "delta", 5, actions),
        _fresh_rollout("PickCube-v1", "delta", 5, flipped),
    )
    targets = np.array([[0.5, 0.1, 0.3, 0.2, 0.9, -0.3, 0.1, 1.0]])
    flipped = targets.copy()
    flipped[:, 3:7] *= -1.0
    np.testing.assert_array_equal(
        _fresh_rollout("ReachPose-v1", "next_best_pose", 5, targets),
        _fresh_rollout("ReachPose-v1", "next_best_pose", 5, flipped),
    )


@sim
def test_same_seed_same_trajectory() -> None:
    actions = np.random.default_rng(4).uniform(-1, 1, size=(5, 8))
    run_a = _fresh_rollout("PickCube-v1", "delta", 11, actions)
    run_b = _fresh_rollout("PickCube-v1", "delta", 11, actions)
    np.testing.assert_array_equal(run_a, run_b)
    run_c = _fresh_rollout("PickCube-v1", "delta", 12, actions)
    assert not np.array_equal(run_a[0], run_c[0])
    assert not np.array_equal(run_a[-1], run_a[0])  # the next episode is a new one
    # reset(seed=...) seeds like make(seed=...).
    env = envs.make("PickCube-v1", action_mode="delta", seed=99)
    np.testing.assert_array_equal(env.reset(seed=11)[0], run_a[0])
    env.close()


@sim
def test_bad_action_never_reaches_physics(pick_delta) -> None:
    env = pick_delta
    env.reset(seed=0)
    robot = env.env.unwrapped.agent.robot
    qpos = robot.get_qpos().clone()
    steps = int(env.env.unwrapped.elapsed_steps[0])
    for bad in ([0, 0, 0, 0, 0, 0, 0, 1.0], [np.nan, 0, 0, 1, 0, 0, 0, 1.0]):
        with pytest.raises(ValueError):
            env.step(np.array(bad))
    assert int(env.env.unwrapped.elapsed_steps[0]) == steps
    assert torch.equal(robot.get_qpos(), qpos)


@sim
def test_next_best_pose_reaches_reachable_target(pick_pose) -> None:
    env = pick_pose
    env.reset(seed=0)
    p0, q0 = env.tcp_pose_at_base()
    turn = np.array([math.cos(math.pi / 12), 0.0, 0.0, math.sin(math.pi / 12)])  # 30 deg
    target_q = _quat_mul(turn, np.array(q0))
    target_p = p0 + np.array([0.05, 0.05, 0.1])
    _, _, _, _, info = env.step(np.concatenate([target_p, target_q, [1.0]]))
    assert info["ik_converged"] and info["target_reached"]
    assert 1 < info["control_steps"] < env.config.hold_steps  # the hold ended on settling
    p1, q1 = env.tcp_pose_at_base()
    assert np.linalg.norm(p1 - target_p) <= env.config.position_tolerance
    assert _angle(np.array(q1), target_q) <= math.radians(env.config.rotation_tolerance_deg)
    # Held steps skip ManiSkill's observation, but every control step is counted.
    assert int(env.env.unwrapped.elapsed_steps[0]) == info["control_steps"]


@sim
def test_next_best_pose_observation_is_the_final_state(pick_pose) -> None:
    env = pick_pose
    env.reset(seed=3)
    obs, *_ = env.step(np.array([0.6, 0.05, 0.2, 0.0, 1.0, 0.0, 0.0, -1.0]))
    art = env._articulation
    np.testing.assert_allclose(obs[:9], art.qpos, atol=1e-6)  # qpos leads the state vector
    np.testing.assert_allclose(obs[9:18], art.qvel, atol=1e-6)
    assert np.abs(art.qvel).max() <= env.config.settle_speed  # settled, not cut off


@sim
def test_next_best_pose_clips_target_to_workspace(pick_pose) -> None:
    env = pick_pose
    env.reset(seed=0)
    high, low = env.config.workspace_high, env.config.workspace_low
    clipped = np.array([high[0], 0.0, low[2] + 0.1])
    # Far beyond the box: sent as the clipped target, which is reachable.
    _, _, _, _, info = env.step(np.array([5.0, 0.0, low[2] + 0.1, 0, 1, 0, 0, 1.0]))
    p1, _ = env.tcp_pose_at_base()
    assert info["ik_converged"]
    assert np.linalg.norm(p1 - clipped) <= env.config.position_tolerance


def _reach_error(env) -> float:
    info = env.env.unwrapped.evaluate()
    return float(info["position_error"][0])


@sim
def test_unreachable_command_moves_the_arm_within_joint_limits() -> None:
    """Best-effort IK: a command the arm cannot meet still moves it as far towards it as
    it can, with every joint target inside the limits, and pays for where the arm went;
    it is no way to hold still (ManiSkill's pd_ee_pose keeps the joints when its IK fails)."""
    wide = {"workspace_low": (-1.5, -1.5, -0.5), "workspace_high": (1.5, 1.5, 1.5)}
    env = envs.make(
        "ReachPose-v1", action_mode="next_best_pose", seed=0, maniskill={"pose_action": wide}
    )
    try:
        obs, _ = env.reset(seed=4)
        start_error = _reach_error(env)
        p0, q0 = env.tcp_pose_at_base()
        _, stay_reward, *_ = env.step(np.concatenate([p0, q0, [1.0]]))
        obs, _ = env.reset(seed=4)
        target = obs[18:25].astype(np.float64)
        # Along the line through the target, 1.4 m from the base: beyond the Panda's reach.
        direction = (target[:3] - p0) / np.linalg.norm(target[:3] - p0)
        along = direction @ p0
        far = p0 + direction * (-along + math.sqrt(along**2 - p0 @ p0 + 1.4**2))
        assert np.linalg.norm(far) == pytest.approx(1.4)
        _, reward, _, _, info = env.step(np.concatenate([far, target[3:], [1.0]]))
        assert not info["ik_converged"] and not info["target_reached"]
        assert 0.0 < info["ik_fraction"] < 1.0
        arm = env.env.unwrapped.agent.controller.controllers["arm"]
        q_target = arm._target_qpos[0].numpy()
        limits = np.concatenate([j.get_limits() for j in env._articulation.get_active_joints()])
        assert np.all(q_target >= limits[:7, 0]) and np.all(q_target <= limits[:7, 1])
        p1, _ = env.tcp_pose_at_base()
        assert np.linalg.norm(far - p1) < np.linalg.norm(far - p0) - 0.1  # went towards it
        assert _reach_error(env) < start_error
        assert reward > stay_reward
    finally:
        env.close()


@sim
def test_reach_pose_targets_are_reachable_within_joint_limits(reach_pose) -> None:
    task = reach_pose.env.unwrapped
    for seed in range(40):
        reach_pose.reset(seed=seed)
        qpos0 = reach_pose._articulation.qpos
        import sapien

        target = sapien.Pose(p=task._target_p[0].numpy(), q=task._target_q[0].numpy())
        solution = task._ik.solve(target, qpos0)
        assert solution.converged, seed
        assert task._ik.within_limits(solution.qpos)


@sim
def test_reach_pose_success_reward_and_targets(reach_pose) -> None:
    cfg = reach_pose.env.unwrapped.task_config
    obs, _ = reach_pose.reset(seed=2)
    target, tcp, relative = obs[18:25], obs[25:32], obs[32:39]
    assert obs.shape == (39,)
    assert target[3] >= 0.0 and tcp[3] >= 0.0 and relative[3] >= 0.0
    np.testing.assert_allclose(relative[:3], target[:3] - tcp[:3], atol=1e-6)
    turn = _quat_mul(target[3:].astype(np.float64), np.array([1, -1, -1, -1]) * tcp[3:])
    assert _angle(turn, relative[3:].astype(np.float64)) < 1e-4
    assert np.all(target[:3] >= cfg.target_low) and np.all(target[:3] <= cfg.target_high)
    assert _angle(target[3:].astype(np.float64), GRIPPER_DOWN) <= math.radians(
        cfg.max_orientation_angle_deg
    )
    # A pose off the target costs; sending the target solves the task and costs nothing.
    _, reward, terminated, _, info = reach_pose.step(
        np.concatenate([target[:3] + np.array([0.0, 0.0, 0.05]), target[3:], [1.0]])
    )
    assert not terminated and -1.0 < reward < -0.1
    _, reward, terminated, _, info = reach_pose.step(np.concatenate([target, [1.0]]))
    assert info["success"] and terminated
    assert info["position_error"] <= cfg.position_threshold
    assert info["rotation_error"] <= math.radians(cfg.rotation_threshold_deg)
    assert reward == 0.0  # the last held step's reward (normalized 1, shifted by -1), not a sum


@sim
def test_reach_pose_cone_is_haar_uniform_at_180_degrees() -> None:
    from envs.maniskill.reach_pose import sample_cone_quaternion

    rng = np.random.RandomState(0)
    angles = np.array(
        [_angle(sample_cone_quaternion(rng, tuple(GRIPPER_DOWN), math.pi), GRIPPER_DOWN)
         for _ in range(4000)]
    )  # fmt: skip
    # Haar measure: p(theta) = (1 - cos theta) / pi, mean pi/2 + 2/pi = 2.2074.
    assert abs(angles.mean() - (math.pi / 2 + 2 / math.pi)) < 0.03
    small = [
        _angle(sample_cone_quaternion(rng, tuple(GRIPPER_DOWN), 0.3), GRIPPER_DOWN)
        for _ in range(500)
    ]
    assert max(small) <= 0.3 + 1e-9 and max(small) > 0.28


@sim
def test_failed_reset_names_the_task() -> None:
    unreachable = {"target_low": (3.0, 3.0, 3.0), "target_high": (3.1, 3.1, 3.1)}
    with pytest.raises(RuntimeError, match="ReachPose-v1"):
        envs.make(
            "ReachPose-v1",
            maniskill={"reach_pose": {**unreachable, "max_sampling_attempts": 2}},
        )


@sim
def test_failed_reset_of_built_env_names_the_task(reach_pose, monkeypatch) -> None:
    def broken_reset(**kwargs):
        raise RuntimeError("physx scene lost")

    monkeypatch.setattr(reach_pose.env, "reset", broken_reset)
    with pytest.raises(RuntimeError, match=r"reset of ManiSkill task 'ReachPose-v1' failed"):
        reach_pose.reset(seed=0)


@sim
@pytest.mark.parametrize("task", envs.MANISKILL_TASKS)
@pytest.mark.parametrize("mode", ["delta", "next_best_pose"])
def test_spaces_from_config_match_the_built_env(task, mode):
    from envs import EnvConfig, make_from_config
    from envs.spaces import spaces_from_config

    config = EnvConfig(name=task, action_mode=mode)
    obs, action = spaces_from_config(config)
    env = make_from_config(config)
    try:
        assert env.observation_space.shape == obs.shape
        np.testing.assert_array_equal(env.action_space.low, action.low)
        np.testing.assert_array_equal(env.action_space.high, action.high)
    finally:
        env.close()


@sim
@pytest.mark.parametrize(
    ("task", "mode"),
    [
        ("ReachPose-v1", "next_best_pose"),
        ("ReachPose-v1", "delta"),
        ("PickCube-v1", "next_best_pose"),
        ("PickCube-v1", "delta"),
    ],
)
def test_scripted_oracle_succeeds_through_the_adapter(task: str, mode: str) -> None:
    from envs.maniskill.oracles import oracle_for, run_episode

    env = envs.make(task, action_mode=mode, seed=0)
    oracle = oracle_for(task)
    try:
        for seed in (100, 101, 102):
            total, info, terminated, steps = run_episode(env, oracle, seed)
            assert info["success"] and terminated, (seed, info)
            assert -float(steps) <= total <= 0.0
            if mode == "next_best_pose":
                assert steps == (1 if task == "ReachPose-v1" else 3)
    finally:
        env.close()


@sim
@pytest.mark.parametrize("mode", ["next_best_pose", "delta"])
def test_pick_cube_success_pays_more_than_hovering_over_the_goal(mode: str) -> None:
    """Under PickCube-v1's own dense reward, which is positive while the episode ends on
    success, hovering 4 cm above the goal out-earned placing the cube (110 against 43):
    the return-maximising policy avoided success. The defaults must reward success."""
    from envs.maniskill.oracles import PickCubeHover, PickCubeOracle, run_episode

    env = envs.make("PickCube-v1", action_mode=mode, seed=0)
    try:
        for seed in (200, 201):
            success, _, succeeded, _ = run_episode(env, PickCubeOracle(), seed)
            hover, info, ended, _ = run_episode(env, PickCubeHover(0.04), seed)
            assert succeeded and not ended and not info["success"]
            assert success > hover + 1.0, (seed, success, hover)
    finally:
        env.close()


@sim
def test_an_actor_steps_several_maniskill_envs_with_one_policy_call() -> None:
    from services.actor import Actor
    from services.config import RunConfig

    config = RunConfig(
        env={"name": "PickCube-v1", "action_mode": "delta", "num_envs": 3},
        algo="sac",
        head={"kind": "bpp_pose_tanh"},
    )
    actor = Actor(config, actor_index=0, random_steps=0)
    try:
        assert actor.group.n_envs == 3 and len(actor.group.envs) == 3
        calls = []
        act = actor.policy.act
        actor.policy.act = lambda x, *a, **k: calls.append(x.shape) or act(x, *a, **k)
        actor.version = 0  # act with the initial weights
        batch = actor.collect(4, warmup=False)
        assert batch.obs.shape[:2] == (4, 3)
        assert calls == [(3, 42)] * 4  # one batched call per vector step
        # The three envs run three different episodes.
        first = batch.obs[0]
        assert not np.array_equal(first[0], first[1]) and not np.array_equal(first[1], first[2])
    finally:
        actor.close()


@sim
def test_next_best_pose_moves_the_arm_then_the_gripper(pick_pose) -> None:
    """One action can go down to the cube and close on it: the fingers close only once
    the arm has arrived (RLBench's MoveArmThenGripper). Closing while the arm moves
    would shut the fingers above the cube."""
    from envs.maniskill.oracles import PickCubeOracle

    env = pick_pose
    env.reset(seed=7)
    above, at_cube, _, _ = PickCubeOracle()._waypoints(env)
    position, q, _ = above
    _, _, _, _, info = env.step(np.concatenate([position, q, [1.0]]))
    assert not info["is_grasped"]
    position, q, _ = at_cube
    _, _, _, _, info = env.step(np.concatenate([position, q, [-1.0]]))
    assert info["is_grasped"]
    p1, _ = env.tcp_pose_at_base()
    assert np.linalg.norm(p1 - position) < 0.01
    # An unchanged gripper command adds no motion: the same pose again settles at once.
    _, _, _, _, info = env.step(np.concatenate([position, q, [-1.0]]))
    assert info["control_steps"] <= 3 and info["is_grasped"]
