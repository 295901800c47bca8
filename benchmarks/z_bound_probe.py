"""Probe: can SAC's entropy term move a Bingham policy's z back from the cap?

A SAC actor loop with the true reward in place of the critic, on Wahba-like
one-step problems: the observation is the target rotation ``q*`` (4 numbers),
the policy an MLP ``4 -> 64 -> 64 -> 19`` with the Bingham head, and the
actor's loss SAC's, ``alpha log pi(a|s) - Q(s, a)`` with ``Q = -8 (1 - (a .
q*)^2)`` (the negative chordal distance, Wahba's reward), through the unbiased
score correction. The temperature is learned as SAC learns it, towards the
head's target entropy, from ``alpha0``.

Every policy starts *pinned*: the output layer's bias puts the three
dispersion sums ``excess`` nats beyond ``log z_max`` on every state, so z
sits at the cap and the entropy (about -10 at z = -500) lies far below the
target (-2.10), as in the reproduction's SAC-BPP seed 3. Per bound, the
probe logs the mean entropy, the share of states whose z1 is at the cap, and
alpha, every ``log_every`` updates.

Run: python benchmarks/z_bound_probe.py [--updates 3000] [--out docs/results/checks/z-bound]
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import torch
from torch import nn

from bpp.distributions.base import score_corrected_mean
from bpp.distributions.pose import BinghamRotationHead, bingham_target_entropy
from bpp.rotations import random_quaternion


def probe(
    z_bound: str,
    z_max: float,
    updates: int,
    alpha0: float,
    alpha_lr: float,
    excess: float,
    seed: int,
    log_every: int,
    batch: int = 64,
    lr: float = 1e-3,
) -> list[dict[str, float]]:
    """The logged rows of one run (see the module docstring)."""
    torch.manual_seed(seed)
    head = BinghamRotationHead(z_max=z_max, z_bound=z_bound)
    net = nn.Sequential(
        nn.Linear(4, 64), nn.ReLU(), nn.Linear(64, 64), nn.ReLU(), nn.Linear(64, 19)
    )
    with torch.no_grad():
        # e0 : e1 : e2 = 1 : 1 : 2, the total `excess` beyond the cap, on every state.
        base = math.log(z_max) + excess - math.log(4.0)
        net[-1].bias[:3] = torch.tensor([base, base, base + math.log(2.0)])
        net[-1].weight[:3] *= 0.01
    log_alpha = torch.tensor([math.log(alpha0)], requires_grad=True)
    actor_opt = torch.optim.Adam(net.parameters(), lr=lr)
    alpha_opt = torch.optim.Adam([log_alpha], lr=alpha_lr)
    target = bingham_target_entropy()
    rows = []
    for step in range(updates + 1):
        target_q = random_quaternion(batch)
        dist = head.distribution(net(target_q))
        action, log_prob, score = dist.rsample_with_log_prob_and_score()
        alpha = log_alpha.detach().exp()
        if step % log_every == 0:
            z1 = dist.bingham.z[:, 0].detach()
            rows.append(
                {
                    "update": step,
                    "entropy": float(dist.entropy().detach().mean()),
                    "z1_mean": float(z1.mean()),
                    "capped": float((z1 <= -z_max * (1 - 1e-4)).float().mean()),
                    "alpha": float(alpha),
                    "reward": float(-8 * (1 - (action.detach() * target_q).sum(-1) ** 2).mean()),
                }
            )
        if step == updates:
            break
        alpha_loss = -(log_alpha * (log_prob.detach() + target)).mean()
        alpha_opt.zero_grad()
        alpha_loss.backward()
        alpha_opt.step()
        q = -8.0 * (1.0 - (action * target_q).sum(-1) ** 2)
        loss = score_corrected_mean(alpha * log_prob - q, score)
        actor_opt.zero_grad()
        loss.backward()
        actor_opt.step()
    return rows


def first_release(rows: list[dict[str, float]]) -> int | None:
    """The first logged update at which no state's z1 is at the cap any more."""
    return next((int(r["update"]) for r in rows if r["capped"] == 0.0), None)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--updates", type=int, default=3000)
    p.add_argument("--log-every", type=int, default=100)
    p.add_argument("--alpha0", type=float, default=0.01)
    p.add_argument("--alpha-lr", type=float, default=1e-3)
    p.add_argument("--excess", type=float, default=1.0, help="nats beyond log z_max at start")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--out", type=Path, default=Path("docs/results/checks/z-bound"))
    args = p.parse_args()
    torch.set_num_threads(1)
    runs = {}
    for z_max in (500.0, 100.0):
        for bound in ("clamp", "restoring"):
            for seed in range(args.seeds):
                key = f"{bound}-zmax{z_max:g}-s{seed}"
                runs[key] = probe(
                    bound,
                    z_max,
                    args.updates,
                    args.alpha0,
                    args.alpha_lr,
                    args.excess,
                    seed,
                    args.log_every,
                )
                last = runs[key][-1]
                print(
                    f"{key}: released at {first_release(runs[key])}, final entropy "
                    f"{last['entropy']:.2f} capped {last['capped']:.2f} "
                    f"alpha {last['alpha']:.3g} reward {last['reward']:.2f}",
                    flush=True,
                )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "probe.json").write_text(
        json.dumps({"args": vars(args) | {"out": str(args.out)}, "runs": runs}, indent=1)
    )
    plot(runs, args.out / "probe.png", bingham_target_entropy())


def plot(runs: dict[str, list[dict[str, float]]], path: Path, target: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    colors = {"clamp": "tab:gray", "restoring": "tab:red"}
    for key, rows in runs.items():
        bound, zmax = key.split("-")[0], key.split("-")[1]
        style = "-" if zmax == "zmax500" else ":"
        x = [r["update"] for r in rows]
        label = f"{bound}, z_max {zmax[4:]}" if key.endswith("s0") else None
        axes[0].plot(x, [r["entropy"] for r in rows], style, color=colors[bound], label=label)
        axes[1].plot(x, [r["capped"] for r in rows], style, color=colors[bound])
        axes[2].plot(x, [r["alpha"] for r in rows], style, color=colors[bound])
    axes[0].axhline(target, color="k", lw=0.8, ls="--", label="target entropy")
    for ax, name in zip(
        axes, ("entropy", "share of states with z1 at the cap", "alpha"), strict=True
    ):
        ax.set_xlabel("actor updates")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[2].set_yscale("log")
    axes[0].legend(fontsize=8)
    fig.suptitle("SAC actor from a policy pinned at the z cap (true reward as critic)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
