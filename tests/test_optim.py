"""Subnormal flushing around training (bpp.algos.optim)."""

import numpy as np
import pytest
import torch

from bpp.algos import optim
from bpp.algos.ppo import PPO, PPOConfig
from bpp.algos.sac import SAC, SACConfig
from bpp.distributions.gaussian import DiagGaussianHead, TanhGaussianHead
from bpp.networks import NetworkConfig

SUBNORMAL = 1e-40  # float32 subnormals lie below 1.18e-38

needs_ftz = pytest.mark.skipif(
    not torch.set_flush_denormal(False), reason="this CPU cannot flush subnormals"
)


def recording_flush_state(fn, seen: list):
    """``fn``, noting whether flushing is on at each call."""

    def wrapped(*args):
        seen.append(optim.flushing_subnormals())
        return fn(*args)

    return wrapped


def float32_survives(value: float) -> bool:
    return float(torch.tensor(value, dtype=torch.float32) * 1.0) != 0.0


@needs_ftz
def test_block_flushes_subnormals_and_restores_the_setting():
    assert not optim.flushing_subnormals() and float32_survives(SUBNORMAL)
    with optim.subnormals_flushed():
        assert optim.flushing_subnormals() and not float32_survives(SUBNORMAL)
        assert float32_survives(1e-37)  # normal numbers are untouched
    assert not optim.flushing_subnormals() and float32_survives(SUBNORMAL)

    with pytest.raises(KeyError), optim.subnormals_flushed():
        raise KeyError("restored on the way out too")
    assert not optim.flushing_subnormals()


@needs_ftz
def test_a_caller_that_flushes_already_keeps_flushing():
    torch.set_flush_denormal(True)
    try:
        with optim.subnormals_flushed():
            assert optim.flushing_subnormals()
        assert optim.flushing_subnormals()
    finally:
        torch.set_flush_denormal(False)


@needs_ftz
def test_the_probe_does_not_depend_on_the_default_dtype():
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)  # 2^-140 is a normal float64
    try:
        assert not optim.flushing_subnormals()
        torch.set_flush_denormal(True)
        assert optim.flushing_subnormals()
    finally:
        torch.set_flush_denormal(False)
        torch.set_default_dtype(old)


@needs_ftz
def test_sac_updates_run_flushed(monkeypatch):
    torch.manual_seed(0)
    sac = SAC((3,), TanhGaussianHead(1, -1.0, 1.0), SACConfig(net=NetworkConfig(hidden=(8,))))
    rng = np.random.default_rng(0)
    sac.add(
        {
            "obs": rng.normal(size=(16, 3)),
            "action": rng.uniform(-1, 1, size=(16, 1)),
            "reward": rng.normal(size=16),
            "next_obs": rng.normal(size=(16, 3)),
            "terminated": np.zeros(16),
        }
    )
    seen = []
    monkeypatch.setattr(sac, "update", recording_flush_state(sac.update, seen))
    sac.train(2)
    assert seen == [True, True] and not optim.flushing_subnormals()


@needs_ftz
def test_ppo_steps_run_flushed(monkeypatch):
    torch.manual_seed(0)
    cfg = PPOConfig(n_steps=8, batch_size=4, n_epochs=2, net=NetworkConfig(hidden=(8,)))
    ppo = PPO((3,), DiagGaussianHead(1), cfg, state_independent=[1])
    obs = torch.randn(8, 1, 3)
    action, log_prob, value = ppo.policy.act_with_info(obs.reshape(8, 3))
    ppo.add(
        {
            "obs": obs,
            "action": action.reshape(8, 1, 1),
            "reward": torch.randn(8, 1),
            "next_obs": obs,
            "terminated": torch.zeros(8, 1),
            "truncated": torch.zeros(8, 1),
            "log_prob": log_prob.reshape(8, 1),
            "value": value.reshape(8, 1),
            "policy_version": ppo.version,
        }
    )
    seen = []
    monkeypatch.setattr(ppo, "_step", recording_flush_state(ppo._step, seen))
    ppo.train()
    assert seen == [True] * 4 and not optim.flushing_subnormals()


def head_numbers(head, params: torch.Tensor, action: torch.Tensor) -> list[torch.Tensor]:
    """log_prob, entropy, a reparameterised sample's log_prob, and their gradient."""
    params = params.detach().requires_grad_()
    dist = head.distribution(params)
    torch.manual_seed(3)
    sample, sample_log_prob = dist.rsample_with_log_prob()
    out = [dist.log_prob(action), dist.entropy(), sample, sample_log_prob]
    (grad,) = torch.autograd.grad(sum(o.sum() for o in out), params)
    return [o.detach() for o in out] + [grad]


@needs_ftz
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_policy_heads_compute_the_same_numbers_when_flushing(dtype):
    # SAC and PPO train with flushing on; the heads' maths must not depend on
    # subnormals, even at extreme dispersions (params scaled far out).
    from bpp.distributions.gaussian import TanhGPPRotationHead
    from bpp.distributions.pose import BinghamRotationHead

    gen = torch.Generator().manual_seed(0)
    for head, n_params in ((BinghamRotationHead(), 19), (TanhGPPRotationHead(), 8)):
        params = 6.0 * torch.randn(64, n_params, generator=gen, dtype=dtype)
        action = torch.nn.functional.normalize(
            torch.randn(64, 4, generator=gen, dtype=dtype), dim=-1
        )
        plain = head_numbers(head, params, action)
        with optim.subnormals_flushed():
            flushed = head_numbers(head, params, action)
        for a, b in zip(plain, flushed, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
