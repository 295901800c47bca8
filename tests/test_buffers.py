"""Replay and rollout buffers, and GAE against hand-worked examples."""

import numpy as np
import pytest
import torch

from bpp.algos.buffers import ReplayBuffer, RolloutBuffer, compute_gae


def transitions(start: int, n: int, obs_dim: int = 2) -> dict[str, np.ndarray]:
    """Transition ``i`` carries ``i`` everywhere, so rows can be identified."""
    i = np.arange(start, start + n, dtype=np.float32)
    return {
        "obs": np.repeat(i[:, None], obs_dim, 1),
        "action": -i[:, None],
        "reward": 10 * i,
        "next_obs": np.repeat(i[:, None] + 0.5, obs_dim, 1),
        "terminated": (i % 2 == 0).astype(np.float32),
        "truncated": np.zeros(n, np.float32),
    }


def test_replay_memory_is_preallocated_and_reported():
    buf = ReplayBuffer(1000, (3,), 2)
    assert buf.nbytes == 1000 * (2 * 3 + 2 + 2) * 4
    assert buf.storage.dtype == torch.float32
    with pytest.raises(ValueError, match="max_bytes"):
        ReplayBuffer(1_000_000, (100,), 2, max_bytes=100 * 2**20)


def test_replay_wraparound_keeps_the_newest():
    buf = ReplayBuffer(5, (2,), 1)
    buf.add(transitions(0, 3))
    buf.add(transitions(3, 4))  # 7 written into 5 slots
    assert len(buf) == 5 and buf.pos == 2
    # Slots 0, 1 now hold transitions 5, 6; slots 2..4 still hold 2..4.
    assert buf.storage[:, 0].tolist() == [5, 6, 2, 3, 4]
    buf.add(transitions(100, 12))  # larger than the capacity: keep the last 5
    assert sorted(buf.storage[:, 0].tolist()) == [107, 108, 109, 110, 111]


def test_replay_sample_rows_are_consistent():
    buf = ReplayBuffer(50, (2,), 1, seed=3)
    buf.add(transitions(0, 20))
    s = buf.sample(64)
    assert s["obs"].shape == (64, 2) and s["action"].shape == (64, 1)
    assert s["reward"].shape == (64,) and s["terminated"].shape == (64,)
    i = s["obs"][:, 0]
    torch.testing.assert_close(s["action"][:, 0], -i)
    torch.testing.assert_close(s["reward"], 10 * i)
    torch.testing.assert_close(s["next_obs"][:, 1], i + 0.5)
    torch.testing.assert_close(s["terminated"], (i % 2 == 0).float())
    assert float(i.max()) <= 19


def test_replay_rejects_bad_batches():
    buf = ReplayBuffer(10, (2,), 1)
    bad = transitions(0, 3)
    bad["action"] = np.zeros((3, 2), np.float32)
    with pytest.raises(ValueError, match="'action' has shape"):
        buf.add(bad)
    nan = transitions(0, 3)
    nan["reward"][1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        buf.add(nan)
    with pytest.raises(ValueError, match="lacks keys"):
        buf.add({"obs": np.zeros((1, 2))})
    with pytest.raises(ValueError, match="empty"):
        buf.sample(4)


def test_replay_state_dict_restores_samples():
    a = ReplayBuffer(8, (2,), 1, seed=1)
    a.add(transitions(0, 11))
    b = ReplayBuffer(8, (2,), 1, seed=99)
    b.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.sample(16)["obs"], b.sample(16)["obs"])
    assert (a.pos, a.size) == (b.pos, b.size)


def col(*xs: float) -> torch.Tensor:
    return torch.tensor(xs, dtype=torch.float32).unsqueeze(1)  # (T, 1)


def test_gae_hand_example_with_termination():
    # gamma 0.9, lambda 0.8; the episode terminates at t = 2.
    # delta_2 = 3 - 1.5 = 1.5                       A_2 = 1.5
    # delta_1 = 2 + 0.9 * 1.5 - 1.0 = 2.35          A_1 = 2.35 + 0.72 * 1.5 = 3.43
    # delta_0 = 1 + 0.9 * 1.0 - 0.5 = 1.4           A_0 = 1.4 + 0.72 * 3.43 = 3.8696
    adv, ret = compute_gae(
        rewards=col(1, 2, 3),
        values=col(0.5, 1.0, 1.5),
        next_values=col(1.0, 1.5, 2.0),
        terminated=col(0, 0, 1),
        truncated=col(0, 0, 0),
        gamma=0.9,
        gae_lambda=0.8,
    )
    torch.testing.assert_close(adv, col(3.8696, 3.43, 1.5))
    torch.testing.assert_close(ret, col(4.3696, 4.43, 3.0))


def test_gae_hand_example_with_truncation():
    # Truncated at t = 1: bootstrap from V(s'_1) = 4.0 but stop the recursion.
    # delta_2 = 3 + 0.9 * 2.0 - 1.5 = 3.3           A_2 = 3.3
    # delta_1 = 2 + 0.9 * 4.0 - 1.0 = 4.6           A_1 = 4.6
    # delta_0 = 1 + 0.9 * 1.0 - 0.5 = 1.4           A_0 = 1.4 + 0.72 * 4.6 = 4.712
    adv, _ = compute_gae(
        rewards=col(1, 2, 3),
        values=col(0.5, 1.0, 1.5),
        next_values=col(1.0, 4.0, 2.0),
        terminated=col(0, 0, 0),
        truncated=col(0, 1, 0),
        gamma=0.9,
        gae_lambda=0.8,
    )
    torch.testing.assert_close(adv, col(4.712, 4.6, 3.3))


def test_gae_envs_are_independent_and_shapes_checked():
    g = torch.Generator().manual_seed(0)
    r, v, nv = (torch.randn(6, 3, generator=g) for _ in range(3))
    term = (torch.rand(6, 3, generator=g) < 0.3).float()
    trunc = torch.zeros(6, 3)
    adv, _ = compute_gae(r, v, nv, term, trunc, 0.99, 0.95)
    for e in range(3):
        one, _ = compute_gae(*(x[:, e : e + 1] for x in (r, v, nv, term, trunc)), 0.99, 0.95)
        torch.testing.assert_close(adv[:, e : e + 1], one)
    with pytest.raises(ValueError, match="GAE inputs"):
        compute_gae(r, v, nv[:5], term, trunc, 0.99, 0.95)


def test_rollout_buffer_capacity_and_minibatches():
    buf = RolloutBuffer(10, (2,), 1)
    assert buf.nbytes == 10 * (2 + 1 + 4) * 4
    idx = torch.arange(12, dtype=torch.float32)
    kept = buf.add(idx[:, None].expand(12, 2), idx[:, None], idx, idx, idx, idx)
    assert kept == 10 and buf.full
    sizes, seen = [], []
    for mb in buf.minibatches(4, torch.Generator().manual_seed(0)):
        sizes.append(mb["obs"].shape[0])
        seen += mb["log_prob"].tolist()
        torch.testing.assert_close(mb["return"], mb["obs"][:, 0])
    assert sizes == [4, 4, 2]
    assert sorted(seen) == list(range(10))


needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")


@pytest.mark.parametrize("device", ["cpu", pytest.param("cuda", marks=needs_cuda)])
def test_buffers_on_a_device_store_and_sample_there_like_on_the_cpu(device):
    reference, buf = (
        ReplayBuffer(8, (2,), 1, seed=5),
        ReplayBuffer(8, (2,), 1, seed=5, device=device),
    )
    for b in (reference, buf):
        b.add(transitions(0, 11))
    assert buf.storage.device.type == device
    sample, expected = buf.sample(16), reference.sample(16)
    for k, v in sample.items():
        assert v.device.type == device
        torch.testing.assert_close(v.cpu(), expected[k])  # same indices on every device
    state = buf.state_dict()
    assert state["storage"].device.type == "cpu"
    reference.load_state_dict(state)
    torch.testing.assert_close(reference.sample(16)["obs"], buf.sample(16)["obs"].cpu())

    rollout = RolloutBuffer(6, (2,), 1, device=device)
    idx = torch.arange(6, dtype=torch.float32)
    rollout.add(idx[:, None].expand(6, 2), idx[:, None], idx, idx, idx, idx)
    batches = list(rollout.minibatches(4, torch.Generator().manual_seed(0)))
    assert all(v.device.type == device for mb in batches for v in mb.values())
    perm = torch.randperm(6, generator=torch.Generator().manual_seed(0))
    torch.testing.assert_close(torch.cat([mb["log_prob"] for mb in batches]).cpu(), perm.float())
