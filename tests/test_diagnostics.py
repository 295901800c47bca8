"""Update drift (exact KL, frame part, mode turn) and the Bingham policy's z diagnostics;
their use in SAC's and PPO's logs; SAC's temperature learning rate."""

from __future__ import annotations

import math

import pytest
import torch

from bpp.algos import PPO, SAC, PPOConfig, SACConfig
from bpp.distributions.diagnostics import (
    diagnostic_names,
    policy_diagnostics,
    rotation_slot,
    update_drift,
)
from bpp.distributions.heads import make_head
from bpp.distributions.pose import QUATERNION
from bpp.networks import NetworkConfig
from bpp.rotations import axis_angle_to_quat

F64 = torch.float64
NET = NetworkConfig(hidden=(16,))


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.mark.parametrize(
    "kind", ["gpp_rotation", "gpp_rotation_tanh", "gpp_tangent", "bpp_rotation", "bpp_pose"]
)
def test_update_kl_is_the_exact_kl(kind):
    head = make_head(kind)
    g = torch.Generator().manual_seed(0)
    before = torch.randn(3, head.n_params, generator=g, dtype=F64)
    after = before + 0.3 * torch.randn(3, head.n_params, generator=g, dtype=F64)
    p, q = head.distribution(before), head.distribution(after)
    drift = update_drift(head, p, q)
    torch.manual_seed(1)
    n = 20_000
    many = head.distribution(before.repeat(n, 1))
    x = many.sample()
    terms = (many.log_prob(x) - head.distribution(after.repeat(n, 1)).log_prob(x)).view(n, 3)
    sem = terms.std(0) / math.sqrt(n)
    assert bool(((drift["kl"] - terms.mean(0)).abs() < 4 * sem + 1e-3).all()), kind
    assert ("kl_frame" in drift) == kind.startswith("bpp")
    assert drift["mode_turn_deg"].shape == (3,)
    same = update_drift(head, p, head.distribution(before.clone()))
    assert torch.allclose(same["kl"], torch.zeros(3, dtype=F64), atol=1e-9)


def test_mode_turn_measures_the_angle_between_the_modes():
    head = make_head("gpp_tangent")
    before = torch.zeros(1, 6, dtype=F64)
    after = torch.tensor([[0.0, 0.0, 0.3, 0.0, 0.0, 0.0]], dtype=F64)
    drift = update_drift(head, head.distribution(before), head.distribution(after))
    turn = 2 * math.pi * math.tanh(0.3 / math.pi) / 2  # the squashed angle
    assert float(drift["mode_turn_deg"]) == pytest.approx(math.degrees(turn), rel=1e-6)
    # GPP: the normalised raw 4-vector's angle; its scale does not count.
    gpp = make_head("gpp_rotation")
    q = axis_angle_to_quat(torch.tensor([[0.0, 0.5, 0.0]], dtype=F64))
    p = torch.cat([torch.tensor([[1.0, 0, 0, 0]], dtype=F64), torch.zeros(1, 4, dtype=F64)], -1)
    r = torch.cat([3.0 * q, torch.zeros(1, 4, dtype=F64)], -1)
    drift = update_drift(gpp, gpp.distribution(p), gpp.distribution(r))
    assert float(drift["mode_turn_deg"]) == pytest.approx(math.degrees(0.5), rel=1e-6)
    assert rotation_slot(make_head("gpp_pose")) == QUATERNION
    assert rotation_slot(make_head("gaussian", action_dim=2)) is None


def test_bingham_diagnostics_count_the_states_at_the_cap():
    head = make_head("bpp_rotation", z_max=100.0)
    v = torch.zeros(4, 19)
    v[:2, :3] = 10.0  # far beyond the cap
    v[2:, :3] = 0.0  # z = (-3, -2, -1)
    diag = policy_diagnostics(head, head.distribution(v))
    assert list(diag) == list(diagnostic_names(head)) == ["z1_mean", "z_capped_fraction"]
    assert float(diag["z_capped_fraction"]) == 0.5
    assert float(diag["z1_mean"]) == pytest.approx((-100 - 100 - 3 - 3) / 4)
    assert diagnostic_names(make_head("gpp_tangent")) == ()
    assert diagnostic_names(make_head("bpp_pose_tanh")) == ("z1_mean", "z_capped_fraction")


def _sac_batch(n: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(2)
    q = torch.randn(n, 4, generator=g)
    return {
        "obs": torch.randn(n, 3, generator=g),
        "action": q / q.norm(dim=-1, keepdim=True),
        "reward": torch.randn(n, generator=g),
        "next_obs": torch.randn(n, 3, generator=g),
        "terminated": torch.zeros(n),
        "truncated": torch.zeros(n),
    }


def test_sac_logs_the_bingham_diagnostics_and_takes_its_own_temperature_rate():
    torch.manual_seed(3)
    cfg = SACConfig(net=NET, batch_size=16, learning_starts=0, ent_coef="auto_0.1",
                    alpha_learning_rate=0.05)  # fmt: skip
    sac = SAC((3,), make_head("bpp_rotation", z_bound="restoring"), cfg)
    assert sac.alpha_opt.param_groups[0]["lr"] == 0.05
    assert sac.actor_opt.param_groups[0]["lr"] == cfg.learning_rate
    sac.add(_sac_batch())
    metrics = sac.train(2)
    assert {"z1_mean", "z_capped_fraction"} <= set(metrics)
    # One Adam step moves log alpha by about its rate (the first step is sign-like).
    assert abs(math.log(float(sac.alpha[0])) - math.log(0.1)) == pytest.approx(0.1, rel=0.05)
    default = SAC((3,), make_head("gpp_tangent"), SACConfig(net=NET))
    assert default.alpha_opt.param_groups[0]["lr"] == SACConfig().learning_rate
    with pytest.raises(ValueError, match="alpha_learning_rate"):
        SACConfig(alpha_learning_rate=0.0)


def _segment(ppo: PPO, steps: int, envs: int) -> dict:
    g = torch.Generator().manual_seed(4)
    obs = torch.randn(steps, envs, 3, generator=g)
    action, log_prob, value = ppo.policy.act_with_info(obs.reshape(-1, 3))
    return {
        "obs": obs,
        "next_obs": torch.randn(steps, envs, 3, generator=g),
        "action": action.view(steps, envs, -1),
        "reward": torch.randn(steps, envs, generator=g),
        "terminated": torch.zeros(steps, envs),
        "truncated": torch.zeros(steps, envs),
        "log_prob": log_prob.view(steps, envs),
        "value": value.view(steps, envs),
        "policy_version": ppo.version,
    }


@pytest.mark.parametrize("kind", ["bpp_rotation", "gpp_tangent"])
def test_ppo_logs_the_update_drift_without_changing_the_update(kind):
    head = make_head(kind)
    indep = [3, 4, 5] if kind == "gpp_tangent" else []
    runs = {}
    for samples in (0, 64):
        torch.manual_seed(5)
        cfg = PPOConfig(net=NET, n_steps=16, batch_size=32, n_epochs=2, drift_samples=samples)
        ppo = PPO((3,), head, cfg, n_envs=4, state_independent=indep)
        torch.manual_seed(6)
        ppo.add(_segment(ppo, 16, 4))
        runs[samples] = (ppo.train(), torch.nn.utils.parameters_to_vector(ppo.params))
    (plain, weights_plain), (drift, weights_drift) = runs[0], runs[64]
    assert torch.equal(weights_plain, weights_drift)  # measuring draws nothing
    assert not any(k.startswith("update_") for k in plain)
    assert drift["update_kl_mean"] >= 0 and drift["update_kl_max"] >= drift["update_kl_mean"]
    assert 0 <= drift["update_mode_turn_deg_median"] <= drift["update_mode_turn_deg_p90"] <= 180
    assert ("update_kl_frame_mean" in drift) == (kind == "bpp_rotation")
    # The exact KL and PPO's k3 estimate of it agree roughly for a small update.
    assert drift["update_kl_mean"] == pytest.approx(drift["approx_kl"], rel=1.0, abs=0.05)
