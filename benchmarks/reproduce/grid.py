"""The grid: tasks, policies, presets, and the ``bpp`` command line of each cell.

A cell is one training run: a task, an algorithm, a policy, a seed and a mode
(``train``: ``bpp train``, single process and deterministic; ``launch``:
``bpp launch --actors 2``). Its command is a config from ``configs/`` plus
``--set`` overrides, in this order: the preset's, the caller's, then the
cell's identity (run id, seed, output directory, and the head settings that
define its policy), so that nothing can change which run a directory holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

__all__ = [
    "ALGOS",
    "POLICIES",
    "POLICY_CONFIGS",
    "POLICY_LABELS",
    "PRESETS",
    "TASKS",
    "TASK_POLICIES",
    "Cell",
    "Task",
    "make_cells",
]

Algo = Literal["sac", "ppo"]
Policy = Literal["gpp", "gpp_tangent", "bpp_exact", "bpp_exact_old", "bpp_paper_mlp"]
Mode = Literal["train", "launch"]

ALGOS: tuple[Algo, ...] = ("sac", "ppo")
POLICIES: tuple[Policy, ...] = ("gpp", "gpp_tangent", "bpp_exact", "bpp_exact_old", "bpp_paper_mlp")
POLICY_LABELS = {
    "gpp": "GPP",
    "gpp_tangent": "GPP-tangent",
    "bpp_exact": "BPP-exact",
    "bpp_exact_old": "BPP-exact (old defaults)",
    "bpp_paper_mlp": "BPP-paper-MLP",
}
#: Each policy's config (``configs/<task>_<algo>_<name>.yaml``) and the head settings it pins,
#: set last so that no ``--set`` can change which policy a run directory holds.
#: ``bpp_exact`` is BPP-exact with the Bingham parameterisation issue 23 proposes (the
#: restoring bound on z, Gram-Schmidt of the outputs plus the identity); ``bpp_exact_old``
#: with the one the paper (and this repository before issue 23) had: the clamp on z and
#: Gram-Schmidt of the raw outputs.
POLICY_CONFIGS: dict[str, tuple[str, tuple[str, ...]]] = {
    "gpp": ("gpp", ()),
    "gpp_tangent": ("tangent", ()),
    "bpp_exact": (
        "bpp",
        (
            "head.normalizer=exact",
            "head.z_bound=restoring",
            "head.frame=gram_schmidt",
            "head.frame_offset=1.0",
        ),
    ),
    "bpp_exact_old": (
        "bpp",
        (
            "head.normalizer=exact",
            "head.z_bound=clamp",
            "head.frame=gram_schmidt",
            "head.frame_offset=0.0",
        ),
    ),
    "bpp_paper_mlp": ("bpp", ("head.normalizer=paper_mlp",)),
}
#: Actor processes of a ``launch`` cell.
LAUNCH_ACTORS = 2


@dataclass(frozen=True)
class Task:
    """One task of the grid.

    ``threshold`` is the eval metric and value that "steps to threshold"
    counts to (the first evaluation at or above it); ``seeds`` the default
    number of seeds.
    """

    name: str
    config_stem: str
    seeds: int
    threshold_metric: str
    threshold: float


TASKS = {
    # A return of -1 is a chordal distance of 1, a rotation error of 41 degrees;
    # a uniform random rotation scores -6, the best fixed one -4.
    "wahba": Task("wahba", "wahba", 10, "return_mean", -1.0),
    "reachpose": Task("reachpose", "reachpose", 3, "success_rate", 0.5),
    "pickcube": Task("pickcube", "pickcube", 3, "success_rate", 0.5),
}

_WAHBA_SAC = [
    "total_steps=15000",
    "eval_every=1500",
    "eval_episodes=500",
    "checkpoint_every=2500",
    "log_every=500",
]
_WAHBA_PPO = [
    "total_steps=200000",
    "eval_every=10240",
    "eval_episodes=500",
    "checkpoint_every=20480",
    "log_every=2048",
]
_MANISKILL_SAC = [
    "total_steps=50000",
    "eval_every=5000",
    "eval_episodes=20",
    "checkpoint_every=5000",
    "log_every=2048",
]
# ReachPose in next_best_pose mode: one action is one target pose, held until the
# arm settles (about 12 control steps), and episodes are 5 actions long. 20,000
# actions is the budget of the task's target (success 0.8 for both heads).
_REACHPOSE_SAC = [
    "total_steps=20000",
    "eval_every=2000",
    "eval_episodes=20",
    "checkpoint_every=2500",
    "log_every=500",
]
_MANISKILL_PPO = [
    "total_steps=200000",
    "eval_every=20480",
    "eval_episodes=20",
    "checkpoint_every=20480",
    "log_every=2048",
]


#: The policies each task runs by default (and those it has configs for). Wahba: the
#: comparison of issue 23 (the quaternion and tangent Gaussians, BPP-exact with the new
#: and the old Bingham parameterisation); the paper-MLP normaliser by name. ManiSkill:
#: the shipped GPP and BPP configs.
TASK_POLICIES: dict[str, tuple[tuple[Policy, ...], tuple[Policy, ...]]] = {
    "wahba": (("gpp", "gpp_tangent", "bpp_exact", "bpp_exact_old"), POLICIES),
    "reachpose": (("gpp", "bpp_exact", "bpp_paper_mlp"), ("gpp", "bpp_exact", "bpp_paper_mlp")),
    "pickcube": (("gpp", "bpp_exact", "bpp_paper_mlp"), ("gpp", "bpp_exact", "bpp_paper_mlp")),
}


def _paper_wahba(algo: Algo) -> list[str]:
    """The paper's Wahba problem (100 matches) and PointNet widths, on top of the CPU preset."""
    return [
        "env.wahba.n_matches=100",
        f"{algo}.net.pointnet.conv_widths=[64,128,1024]",
        f"{algo}.net.pointnet.head_widths=[256,128]",
        f"{algo}.net.pointnet.features_dim=128",
    ]


def _maniskill(task: str) -> dict[Algo, list[str]]:
    # ReachPose in absolute-target mode, the pose head's natural action.
    if task == "reachpose":
        mode = ["env.action_mode=next_best_pose"]
        return {"sac": [*mode, *_REACHPOSE_SAC], "ppo": [*mode, *_MANISKILL_PPO]}
    return {"sac": _MANISKILL_SAC, "ppo": _MANISKILL_PPO}


#: preset -> task -> algorithm -> overrides. ``cpu``: the shipped CPU-sized Wahba
#: configs (32 matches, the small PointNet); ``paper``: Wahba at the paper's size.
#: The ManiSkill cells are the same in both.
PRESETS: dict[str, dict[str, dict[Algo, list[str]]]] = {
    "cpu": {
        "wahba": {"sac": _WAHBA_SAC, "ppo": _WAHBA_PPO},
        "reachpose": _maniskill("reachpose"),
        "pickcube": _maniskill("pickcube"),
    },
    "paper": {
        "wahba": {
            "sac": [*_WAHBA_SAC, *_paper_wahba("sac")],
            "ppo": [*_WAHBA_PPO, *_paper_wahba("ppo")],
        },
        "reachpose": _maniskill("reachpose"),
        "pickcube": _maniskill("pickcube"),
    },
}


def _merge(items: Sequence[str]) -> list[str]:
    """``key=value`` items with each key once, its last value in its first place."""
    merged: dict[str, str] = {}
    for item in items:
        key, _, value = item.partition("=")
        merged[key.strip()] = value
    return [f"{k}={v}" for k, v in merged.items()]


@dataclass(frozen=True)
class Cell:
    """One run of the grid; :meth:`command` is its ``bpp`` command line."""

    preset: str
    task: str
    algo: Algo
    policy: Policy
    seed: int
    mode: Mode = "train"

    @property
    def run_id(self) -> str:
        suffix = f"-launch{LAUNCH_ACTORS}" if self.mode == "launch" else ""
        return f"{self.task}-{self.algo}-{self.policy}-s{self.seed}{suffix}"

    @property
    def label(self) -> str:
        """The policy's name in plots and tables (with the mode for launch cells)."""
        label = POLICY_LABELS[self.policy]
        return f"{label} (launch, {LAUNCH_ACTORS} actors)" if self.mode == "launch" else label

    @property
    def group(self) -> tuple[str, str, str, str, str]:
        """What seeds are averaged over: everything but the seed."""
        return (self.preset, self.task, self.algo, self.policy, self.mode)

    def config_path(self, repo: Path) -> Path:
        head = POLICY_CONFIGS[self.policy][0]
        return repo / "configs" / f"{TASKS[self.task].config_stem}_{self.algo}_{head}.yaml"

    def overrides(self, output_dir: Path, extra: Sequence[str] = ()) -> list[str]:
        """The ``--set`` values: preset, ``extra``, then the cell's identity (last one wins)."""
        identity = [
            f"run_id={self.run_id}",
            f"seed={self.seed}",
            f"output_dir={output_dir}",
            "progress=false",
        ]
        identity += POLICY_CONFIGS[self.policy][1]
        return _merge([*PRESETS[self.preset][self.task][self.algo], *extra, *identity])

    def command(
        self, repo: Path, output_dir: Path, extra: Sequence[str] = (), router: str | None = None
    ) -> list[str]:
        """``bpp`` arguments (without the program, and without ``--resume``/``--overwrite``).

        ``router`` (``tcp/127.0.0.1:PORT``) is required for launch cells.
        """
        config = self.config_path(repo)
        if config.is_relative_to(repo):
            config = config.relative_to(repo)
        args = ["train"] if self.mode == "train" else ["launch", "--actors", str(LAUNCH_ACTORS)]
        if self.mode == "launch":
            if router is None:
                raise ValueError(f"launch cell {self.run_id} needs a router endpoint")
            args += ["--router", router]
        args += ["--config", str(config)]
        for item in self.overrides(output_dir, extra):
            args += ["--set", item]
        return args


def make_cells(
    preset: str,
    tasks: Sequence[str],
    algos: Sequence[str],
    policies: Sequence[str] | None,
    seeds: Sequence[int] | None,
    launch_seeds: Sequence[int] = (),
    mode: Mode = "train",
) -> list[Cell]:
    """The cells in running order: by task, algorithm, seed, then policy.

    ``policies=None`` takes each task's defaults (:data:`TASK_POLICIES`), ``seeds=None``
    its default count (0..n-1). ``mode`` is how every cell runs (``"launch"``: ``bpp
    launch --actors 2``). ``launch_seeds`` adds Wahba SAC BPP-exact launch cells after
    that task's SAC cells, to set the service beside single-process training. Unknown
    names, and a policy a task has no config for, raise ``ValueError`` listing the
    allowed ones.
    """
    if mode not in ("train", "launch"):
        raise ValueError(f"unknown mode {mode!r}; allowed: train, launch")
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; allowed: {', '.join(PRESETS)}")
    for kind, given, allowed in (
        ("task", tasks, tuple(TASKS)),
        ("algorithm", algos, ALGOS),
        ("policy", policies or (), POLICIES),
    ):
        bad = [x for x in given if x not in allowed]
        if bad:
            raise ValueError(f"unknown {kind} {bad[0]!r}; allowed: {', '.join(allowed)}")
    if launch_seeds and not ("wahba" in tasks and "sac" in algos):
        raise ValueError("launch cells are Wahba SAC BPP-exact: include task wahba and algo sac")
    for task in tasks:
        bad = [x for x in policies or () if x not in TASK_POLICIES[task][1]]
        if bad:
            raise ValueError(
                f"policy {bad[0]!r} has no {task} configs; allowed: "
                + ", ".join(TASK_POLICIES[task][1])
            )
    cells = []
    for task in tasks:
        task_seeds = list(range(TASKS[task].seeds)) if seeds is None else list(seeds)
        task_policies = TASK_POLICIES[task][0] if policies is None else policies
        for algo in algos:
            for seed in task_seeds:
                for policy in task_policies:
                    cells.append(Cell(preset, task, algo, policy, seed, mode))  # type: ignore[arg-type]
            if task == "wahba" and algo == "sac":
                for seed in launch_seeds:
                    cells.append(Cell(preset, task, "sac", "bpp_exact", seed, "launch"))
    return cells
