"""Run configs: every shipped YAML validates, and bad input names the field and what it allows."""

import os
from pathlib import Path

import gymnasium as gym
import pytest
import torch

from services.cli import main
from services.config import (
    ConfigError,
    HeadConfig,
    RunConfig,
    apply_overrides,
    describe_env_overrides,
    load_config,
)

REPO = Path(__file__).parent.parent
CONFIGS = sorted((REPO / "configs").glob("*.yaml"))


def test_configs_exist_for_every_env_algo_and_head():
    names = {p.stem for p in CONFIGS}
    for env in ("wahba", "reachpose", "pickcube", "liftpegupright", "peginsertionside"):
        for algo in ("sac", "ppo"):
            for head in ("bpp", "gpp"):
                assert f"{env}_{algo}_{head}" in names


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_shipped_config_validates_and_matches_its_name(path):
    config = load_config(path)
    env, algo, head = path.stem.split("_")
    assert config.algo == algo
    prefix = {"bpp": "bpp_", "gpp": "gpp_", "tangent": "gpp_tangent"}[head]
    assert config.head.kind.startswith(prefix)
    assert ("Wahba" in config.env.name) == (env == "wahba")


def test_overrides_parse_yaml_values_and_nest():
    config = load_config(None, ["seed=3", "sac.net.hidden=[32, 16]", "sac.ent_coef=auto_0.1"])
    assert config.seed == 3
    assert config.sac.net.hidden == (32, 16)
    assert config.sac.ent_coef == "auto_0.1"
    assert RunConfig().seed == 0  # defaults untouched


def test_unknown_override_key_names_it_and_lists_the_allowed_keys():
    with pytest.raises(ConfigError) as err:
        load_config(None, ["sac.lerning_rate=1e-3"])
    message = str(err.value)
    assert "sac.lerning_rate" in message
    assert "learning_rate" in message and "batch_size" in message


def test_override_through_a_value_and_without_equals_sign_are_errors():
    with pytest.raises(ConfigError, match="'seed' is a value"):
        apply_overrides({}, ["seed.x=1"])
    with pytest.raises(ConfigError, match="key=value"):
        apply_overrides({}, ["seed"])


def test_bad_literal_names_the_field_and_the_allowed_values():
    with pytest.raises(ConfigError) as err:
        load_config(None, ["algo=dqn"])
    assert "algo" in str(err.value) and "'sac'" in str(err.value) and "'ppo'" in str(err.value)


def test_unknown_env_name_lists_the_environments():
    with pytest.raises(ConfigError) as err:
        load_config(None, ["env.name=CartPole-v1"])
    assert "env.name" in str(err.value) and "PickCube-v1" in str(err.value)


def test_head_must_fit_the_env():
    with pytest.raises(ConfigError) as err:
        load_config(None, ["head.kind=bpp_pose"])
    assert "head.kind" in str(err.value) and "bpp_rotation" in str(err.value)
    with pytest.raises(ConfigError, match="gripper"):
        load_config(None, ["head.gripper=false"])
    with pytest.raises(ConfigError, match="mode_first"):
        load_config(None, ["head.kind=gpp_rotation", "head.mode_first=true"])
    with pytest.raises(ConfigError, match="align_samples"):
        load_config(None, ["head.kind=gpp_rotation", "head.align_samples=false"])


def test_tangent_kinds_and_the_new_bingham_options_fit_their_envs_and_kinds():
    from services.policy import build_head, ppo_state_independent

    config = load_config(None, ["head.kind=gpp_tangent"])
    head = build_head(config.head, gym.spaces.Box(-1.0, 1.0, (4,)))
    assert (head.n_params, head.action_dim) == (6, 4)
    assert ppo_state_independent(head) == [3, 4, 5]
    assert config.head.unit_quaternion_actions and config.head.rotation_slot == slice(0, 4)
    pose = load_config(None, ["env.name=PickCube-v1", "head.kind=gpp_tangent_pose_tanh"])
    assert pose.head.rotation_slot == slice(3, 7)
    pose_head = build_head(pose.head, gym.spaces.Box(-1.0, 1.0, (8,)))
    assert ppo_state_independent(pose_head) == [3, 4, 5, 9, 10, 11, 13]
    with pytest.raises(ConfigError, match=r"head\.kind"):
        load_config(None, ["head.kind=gpp_tangent_pose"])  # a pose head on Wahba
    with pytest.raises(ConfigError, match="frame, frame_offset apply to Bingham kinds only"):
        load_config(None, ["head.kind=gpp_tangent", "head.frame=polar", "head.frame_offset=2"])
    with pytest.raises(ConfigError, match="frame_offset"):
        load_config(None, ["head.frame_offset=.inf"])
    with pytest.raises(ConfigError, match="z_bound"):
        load_config(None, ["head.z_bound=soft"])
    bpp = load_config(None, ["head.z_bound=restoring", "head.frame=polar", "head.frame_offset=1"])
    head = build_head(bpp.head, gym.spaces.Box(-1.0, 1.0, (4,)))
    assert (head.z_bound, head.frame, head.frame_offset) == ("restoring", "polar", 1.0)
    bpp_pose = load_config(
        None, ["env.name=PickCube-v1", "head.kind=bpp_pose_tanh", "head.frame=polar"]
    )
    assert build_head(bpp_pose.head, gym.spaces.Box(-1.0, 1.0, (8,))).rotation.frame == "polar"
    assert not load_config(None, ["head.kind=gpp_rotation"]).head.unit_quaternion_actions


def test_state_independent_z_makes_the_bingham_dispersions_ppo_constants():
    from services.policy import build_head, build_policy, ppo_state_independent

    config = load_config(REPO / "configs/wahba_ppo_bpp.yaml", ["ppo.state_independent_z=true"])
    box = gym.spaces.Box(-1.0, 1.0, (4,))
    head = build_head(config.head, box)
    assert ppo_state_independent(head, True) == [0, 1, 2] and ppo_state_independent(head) == []
    pose = build_head(HeadConfig(kind="bpp_pose"), gym.spaces.Box(-1.0, 1.0, (8,)))
    assert ppo_state_independent(pose, True) == [0, 1, 2, 22, 23, 24, 26]
    torch.manual_seed(0)
    policy = build_policy(config, (32, 6), head)
    z = policy.distribution(torch.randn(5, 32, 6)).bingham.z
    assert torch.allclose(z, torch.tensor([-3.0, -2.0, -1.0]).expand(5, 3))
    assert policy.pi[-1].out_features == 16


def test_a_gaussian_run_saved_before_the_bingham_defaults_changed_still_loads():
    """A run config holds every field, so a GPP run saved under the paper's map holds
    ``z_bound: clamp`` and ``frame_offset: 0``; reading it back must not call them a
    Bingham option set on a Gaussian head."""
    for kind in ("gpp_rotation", "gpp_rotation_tanh", "gpp_tangent"):
        saved = load_config(None, [f"head.kind={kind}"]).model_dump(mode="json")
        saved["head"].update(z_bound="clamp", frame_offset=0.0)
        assert RunConfig.model_validate(saved).head.kind == kind
    with pytest.raises(ConfigError, match="frame_offset apply to Bingham kinds only"):
        load_config(None, ["head.kind=gpp_rotation", "head.frame_offset=0.5"])


def test_mode_first_reaches_the_head():
    from services.policy import build_head

    config = load_config(None, ["head.mode_first=true"])
    head = build_head(config.head, gym.spaces.Box(-1.0, 1.0, (4,)))
    params = torch.randn(3, 19, generator=torch.Generator().manual_seed(0))
    mode = head.distribution(params).mode
    # frame_offset (1 by default) adds I to the four vectors: e1 to the first.
    first = params[:, 3:7] + torch.tensor([1.0, 0.0, 0.0, 0.0])
    assert torch.allclose(mode, first / first.norm(dim=-1, keepdim=True))


def test_unknown_key_in_a_file_names_it(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("algo: sac\nsac:\n  batchsize: 64\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    assert "sac.batchsize" in str(err.value) and "batch_size" in str(err.value)


def test_missing_and_non_mapping_files_are_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_config(tmp_path / "nope.yaml")
    path = tmp_path / "list.yaml"
    path.write_text("- 1\n- 2\n")
    with pytest.raises(ConfigError, match="mapping"):
        load_config(path)


def test_cli_prints_the_error_and_exits_2(tmp_path, capsys):
    path = tmp_path / "bad.yaml"
    path.write_text("total_steps: -5\n")
    assert main(["train", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("bpp: error:") and "total_steps" in err
    assert main(["train", "--config", str(path), "--set", "nosuchkey=1"]) == 2
    assert "nosuchkey" in capsys.readouterr().err


def test_environment_variables_set_fields_below_set_overrides():
    environ = {
        "BPP_SAC__BATCH_SIZE": "64",
        "bpp_sac__net__hidden": "[32,32]",  # names are case-insensitive
        "BPP_SEED": "7",
        "BPP_NATIVE": "0",  # not a config field: left to bpp.kernels
        "HOME": "/root",
    }
    config = load_config(CONFIGS[0], ["seed=9"], environ=environ)
    assert config.sac.batch_size == 64
    assert config.sac.net.hidden == (32, 32)
    assert config.seed == 9  # --set wins over the environment
    assert load_config(None, environ=environ).seed == 7
    assert load_config(None).seed == 0  # no environment unless one is passed


def test_bad_environment_variable_names_the_variable():
    with pytest.raises(ConfigError, match=r"BPP_SAC__LERNING_RATE.*allowed under sac"):
        load_config(None, environ={"BPP_SAC__LERNING_RATE": "1e-3"})
    with pytest.raises(ConfigError, match=r"sac\.batch_size"):
        load_config(None, environ={"BPP_SAC__BATCH_SIZE": "-1"})


def test_environment_overrides_are_described_with_their_variables():
    environ = {
        "BPP_SAC__BATCH_SIZE": "64",
        "bpp_sac__net__hidden": "[32,32]",
        "BPP_SEED": "7",
        "BPP_NATIVE": "0",
        "HOME": "/root",
    }
    assert describe_env_overrides(environ) == [
        "sac.batch_size=64 (BPP_SAC__BATCH_SIZE)",
        "seed=7 (BPP_SEED)",
        "sac.net.hidden=[32,32] (BPP_SAC__NET__HIDDEN)",
    ]
    assert describe_env_overrides({"BPP_NATIVE": "0", "HOME": "/root"}) == []


def test_cli_reads_environment_variables_and_says_so(tmp_path, capsys, monkeypatch):
    for name in [n for n in os.environ if n.upper().startswith("BPP_")]:
        monkeypatch.delenv(name)
    path = tmp_path / "bad.yaml"
    path.write_text("total_steps: -5\n")
    assert main(["train", "--config", str(path)]) == 2
    assert "environment overrides" not in capsys.readouterr().err
    monkeypatch.setenv("BPP_TOTAL_STEPS", "-5")
    monkeypatch.setenv("BPP_SEED", "3")
    assert main(["train", "--config", str(CONFIGS[0])]) == 2
    err = capsys.readouterr().err.splitlines()
    applied = "seed=3 (BPP_SEED), total_steps=-5 (BPP_TOTAL_STEPS)"
    assert err[0] == f"bpp: environment overrides: {applied}"
    assert err[1].startswith("bpp: error:") and "total_steps" in err[2]


@pytest.mark.parametrize("env_name", ["bpp/Wahba-v0", "ReachPose-v1", "PickCube-v1"])
def test_every_head_writes_its_quaternion_where_the_env_reads_it(env_name):
    from bpp.distributions.heads import HEAD_KINDS
    from envs.spaces import action_quaternion_slot, spaces_from_config
    from services.policy import build_head

    fitted = 0
    for kind in HEAD_KINDS:
        try:
            config = load_config(None, [f"env.name={env_name}", f"head.kind={kind}"])
        except ConfigError:
            continue  # a kind this env refuses
        fitted += 1
        env_slot = action_quaternion_slot(config.env)
        head_slot = config.head.rotation_slot
        assert head_slot in (None, env_slot), (kind, head_slot, env_slot)
        if head_slot is None:
            continue
        # The head's samples carry a unit (or raw) quaternion exactly there.
        _, space = spaces_from_config(config.env)
        head = build_head(config.head, space)
        params = torch.randn(3, head.n_params)
        q = head.distribution(params).mode[:, env_slot]
        assert q.shape == (3, 4)
        if config.head.unit_quaternion_actions:
            torch.testing.assert_close(q.norm(dim=-1), torch.ones(3))
    assert fitted >= 6
