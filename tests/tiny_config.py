"""The tiny Wahba run config of the in-process service tests (one learner, a few actors)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from services.config import RunConfig, validate_config

#: A PointNet of width 8: fast enough for hundreds of updates in a test.
NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8], "head_widths": [8], "features_dim": 8},
    "hidden": [8],
}


def tiny_config(tmp_path: Path, run_id: str, seed: int, algo: str = "sac", **top: Any) -> RunConfig:
    """Wahba with 4 matches, 2 envs, batches of 2 steps, no periodic evaluation; SAC with
    the Bingham head or PPO with the Gaussian one. ``top`` replaces whole top-level fields."""
    head = "bpp_rotation" if algo == "sac" else "gpp_rotation"
    return validate_config(
        {
            "run_id": run_id,
            "seed": seed,
            "env": {"num_envs": 2, "wahba": {"n_matches": 4}},
            "algo": algo,
            "head": {"kind": head},
            "sac": {"buffer_size": 500, "batch_size": 8, "learning_starts": 8, "net": NET},
            "ppo": {"n_steps": 4, "batch_size": 8, "n_epochs": 1, "net": NET},
            "eval_every": 0,
            "eval_episodes": 4,
            "output_dir": str(tmp_path),
            "progress": False,
            "actor": {"steps_per_batch": 2},
            **top,
        }
    )
