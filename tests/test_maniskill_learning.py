"""A short ReachPose-v1 SAC run must learn: its mode beats staying still on the same episodes.

Marked ``slow`` and ``sim`` (ManiSkill on the CPU simulator). It trains the
shipped ``configs/reachpose_sac_bpp.yaml`` (next-best-pose actions, the BPP
pose head) for :data:`STEPS` actions with a smaller network, then evaluates
the learned mode and a policy that commands the TCP's current pose on the
learner's own evaluation episodes. Staying still is what an unreachable
command used to buy on ManiSkill's ``pd_ee_pose`` (the arm held its joints),
and it is the return to beat: a learner that never trains does worse than it
(checked when the test was written: with ``sac.learning_starts`` above the
budget, the final evaluation scores below staying still).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from services.config import validate_config
from services.learner_service import build_eval_group
from services.rollout import evaluate
from services.train import train

pytestmark = [
    pytest.mark.slow,
    pytest.mark.sim,
    pytest.mark.filterwarnings("ignore:__array_wrap__:DeprecationWarning"),
]

CONFIG = Path(__file__).resolve().parent.parent / "configs" / "reachpose_sac_bpp.yaml"
#: Actions of training; the first LEARNING_STARTS are uniform at random. At 3,000 actions
#: the mode had only begun to learn, and whether it beat staying still by the margin
#: depended on the machine's floating point; by 4,500 it is well clear of it.
STEPS = 4500
LEARNING_STARTS = 500
#: Both policies are scored on the same episodes; 100 keep the comparison's noise small.
EVAL_EPISODES = 100
#: ReachPose-v1's observation: the TCP pose (x, y, z, w, qx, qy, qz) is obs[25:32].
TCP_POSE = slice(25, 32)


class StayStill(torch.nn.Module):
    """Commands the TCP's current pose (from the observation), gripper open."""

    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        pose = obs[:, TCP_POSE]
        return torch.cat([pose, torch.ones(obs.shape[0], 1)], dim=-1)


def test_short_reachpose_sac_run_beats_staying_still(tmp_path) -> None:
    torch.set_num_threads(1)
    data = yaml.safe_load(CONFIG.read_text())
    data.update(
        output_dir=str(tmp_path),
        run_id="learn",
        progress=False,
        total_steps=STEPS,
        eval_every=0,
        eval_episodes=EVAL_EPISODES,
        checkpoint_every=0,
        log_every=STEPS,
    )
    data["sac"].update(learning_starts=LEARNING_STARTS, net={"hidden": [64, 64]})
    data["dashboard"] = {"record": False}
    config = validate_config(data)
    summary = train(config)
    learned = summary["eval"]["return_mean"]
    group = build_eval_group(config)
    try:
        still = evaluate(StayStill(), group, EVAL_EPISODES)["return_mean"]
    finally:
        group.close()
    assert np.isfinite(learned)
    assert learned > still + 0.5, (learned, still)
