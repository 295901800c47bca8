"""Plots and a results table from the run directories the runner left.

Only finished runs (``reproduce.json`` says so) enter curves and numbers;
planned cells without one are listed as pending, so a partial grid reads as
partial. Per group (task, algorithm, policy, mode; averaged over seeds):

* the curve of the mean eval return (and, on Wahba, the mean angle error in
  degrees) against env steps, with a band of +-1 standard deviation over
  seeds, each seed's curve interpolated onto the first seed's eval steps;
* the final eval return, success rate and angle error, mean +- std over
  seeds (population std, ``ddof=0``; a single seed shows no spread);
* steps to threshold: the first eval step at or above the task's threshold,
  averaged over the seeds that reach it (with how many did);
* wall-clock per run (the learner's ``wall_s``, summed over resumed legs) and
  the CPU seconds of its ``bpp`` processes (every leg's, where the runner
  recorded them), which, unlike wall-clock, do not grow with the machine's load;
* PPO's approximate KL and clip fraction over all training records, and
  where logged the exact KL of each update, its Bingham frame part and the
  median turn of the mode per update (``ppo.drift_samples``);
* collapses: evaluations at least :data:`COLLAPSE_DROP` below the best earlier
  evaluation of the same run;
* the normaliser's |error in log N| against the exact float64 value, median
  and max over 20000 points uniform on the paper's range ``[-500, 0]^3``.

Paired comparisons (:func:`paired_comparisons`) take the seeds two groups
share: per seed the difference of the final return and of the steps to
threshold (a run that never reaches it counts as its budget, the last
evaluation's step, which favours it), their mean, and a 95 % percentile
bootstrap interval of the mean over seeds (10,000 resamples of the seeds,
fixed generator).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.reproduce.grid import ALGOS, POLICIES, POLICY_LABELS, TASKS, Cell
from benchmarks.reproduce.runner import MARKER, read_marker, relative_to_repo

__all__ = ["RunResult", "comparisons", "load_runs", "normalizer_errors", "verdict", "write_report"]


@dataclass
class RunResult:
    """One finished run: its cell, eval curve and training diagnostics."""

    cell: Cell
    command: str
    steps: np.ndarray
    evals: dict[str, np.ndarray]
    wall_s: float
    legs: int
    kl: list[float] = field(default_factory=list)
    clip_fraction: list[float] = field(default_factory=list)
    drift: dict[str, list[float]] = field(default_factory=dict)
    cpu_s: float | None = None

    @property
    def final(self) -> dict[str, float]:
        return {k: float(v[-1]) for k, v in self.evals.items()}

    @property
    def collapses(self) -> int:
        """Evaluations at least :data:`COLLAPSE_DROP` below the best earlier one."""
        returns = self.evals["return_mean"]
        best = np.maximum.accumulate(returns)
        return int(np.sum(returns[1:] < best[:-1] - COLLAPSE_DROP))


#: A drop of the eval return, below the run's best earlier evaluation, that counts as a
#: collapse (a return of -1 is about a 41 degree error, -0.2 about 18 degrees).
COLLAPSE_DROP = 1.0
#: The per-update drift numbers PPO logs (``train/<name>``).
DRIFT_KEYS = ("update_kl_mean", "update_kl_frame_mean", "update_mode_turn_deg_median")


_EVAL_KEYS = ("return_mean", "success_rate", "angle_error_deg")


def _nan(value: Any) -> float:
    return float("nan") if value is None else float(value)


def load_runs(root: Path, preset: str) -> list[RunResult]:
    """Every finished run under ``root / preset`` (learner evaluations only)."""
    out = []
    base = root / preset
    if not base.is_dir():
        return out
    for directory in sorted(p for p in base.iterdir() if (p / MARKER).is_file()):
        marker = read_marker(directory)
        if not marker or not marker.get("finished"):
            continue
        evals: dict[int, dict[str, float]] = {}
        kl, clip = [], []
        drift: dict[str, list[float]] = defaultdict(list)
        for line in (directory / "metrics.jsonl").read_text().splitlines():
            if not line.strip():
                continue
            record = json.loads(line)
            if record["kind"] == "eval" and record.get("source") == "learner":
                evals[int(record["step"])] = {k: _nan(record.get(k)) for k in _EVAL_KEYS}
            elif record["kind"] == "train" and "train/approx_kl" in record:
                kl.append(float(record["train/approx_kl"]))
                clip.append(float(record["train/clip_fraction"]))
                for key in DRIFT_KEYS:
                    if f"train/{key}" in record:
                        drift[key].append(float(record[f"train/{key}"]))
        steps = np.array(sorted(evals), dtype=float)
        curves = {k: np.array([evals[int(s)][k] for s in steps]) for k in _EVAL_KEYS}
        out.append(
            RunResult(
                Cell(**marker["cell"]),
                marker["command"],
                steps,
                curves,
                float(marker["wall_s"]),
                len(marker["legs"]),
                kl,
                clip,
                dict(drift),
                _cpu_seconds(marker),
            )
        )
    return out


def _cpu_seconds(marker: dict[str, Any]) -> float | None:
    """The CPU seconds of every leg, or None if a leg was run without recording them."""
    legs = marker["legs"]
    if not legs or any("cpu_s" not in leg for leg in legs):
        return None
    return float(sum(leg["cpu_s"] for leg in legs))


def normalizer_errors(n: int = 20_000, seed: int = 0) -> dict[str, tuple[float, float]]:
    """policy -> (median, max) |error in log N| of its normaliser (float32 in, module doc)."""
    import torch

    from bpp.normalizers.exact import log_normalizer
    from bpp.normalizers.paper_mlp import load_paper_normalizer

    g = torch.Generator().manual_seed(seed)
    z = -500.0 * torch.rand(n, 3, generator=g, dtype=torch.float64)
    exact = log_normalizer(z)
    out = {}
    with torch.no_grad():
        for policy, value in (
            ("bpp_exact", log_normalizer(z.float())),
            ("bpp_paper_mlp", load_paper_normalizer().log_normalizer(z.float())),
        ):
            err = (value.double() - exact).abs()
            out[policy] = (float(err.median()), float(err.max()))
    return out


def _group(runs: Sequence[RunResult]) -> dict[tuple, list[RunResult]]:
    groups: dict[tuple, list[RunResult]] = defaultdict(list)
    for run in runs:
        groups[run.cell.group].append(run)
    for members in groups.values():
        members.sort(key=lambda r: r.cell.seed)
    return groups


def _curve(members: Sequence[RunResult], key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps, mean and std over seeds of ``key``, on the first seed's eval steps."""
    grid = members[0].steps
    ys = np.stack([np.interp(grid, r.steps, r.evals[key]) for r in members])
    return grid, ys.mean(0), ys.std(0)


def _order(cell: Cell) -> tuple:
    return (
        list(TASKS).index(cell.task),
        ALGOS.index(cell.algo),
        cell.mode != "train",
        POLICIES.index(cell.policy),
    )


_COLORS = {
    "gpp": "tab:blue",
    "gpp_tangent": "tab:purple",
    "bpp_exact": "tab:red",
    "bpp_exact_old": "tab:orange",
    "bpp_paper_mlp": "tab:green",
}


def plot_task(task: str, groups: dict[tuple, list[RunResult]], path: Path, title: str) -> bool:
    """One PNG for ``task``: a column per algorithm, rows return (and Wahba angle error).

    Returns False (and writes nothing) when no run of ``task`` has finished.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mine = {g: m for g, m in groups.items() if g[1] == task}
    if not mine:
        return False
    algos = [a for a in ALGOS if any(g[2] == a for g in mine)]
    rows = ["return_mean", "angle_error_deg"] if task == "wahba" else ["return_mean"]
    if task != "wahba" and any(
        np.isfinite(r.evals["success_rate"]).any() for m in mine.values() for r in m
    ):
        rows.append("success_rate")
    names = {
        "return_mean": "eval return",
        "angle_error_deg": "angle error (deg)",
        "success_rate": "success rate",
    }
    fig, axes = plt.subplots(
        len(rows), len(algos), figsize=(5.2 * len(algos), 3.4 * len(rows)), squeeze=False
    )
    for j, algo in enumerate(algos):
        members_by_group = sorted(
            ((g, m) for g, m in mine.items() if g[2] == algo), key=lambda gm: _order(gm[1][0].cell)
        )
        for i, key in enumerate(rows):
            ax = axes[i][j]
            for _, members in members_by_group:
                cell = members[0].cell
                x, mean, std = _curve(members, key)
                style = "--" if cell.mode == "launch" else "-"
                color = _COLORS[cell.policy]
                ax.plot(x, mean, style, color=color, label=f"{cell.label} (n={len(members)})")
                ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.18, lw=0)
            ax.set_xlabel("env steps")
            ax.set_ylabel(names[key])
            ax.grid(alpha=0.3)
            if i == 0:
                ax.set_title(f"{task} / {algo.upper()}")
                ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def _pm(values: Sequence[float], digits: int = 2) -> str:
    v = np.asarray([x for x in values if math.isfinite(x)], dtype=float)
    if v.size == 0:
        return "—"
    if v.size == 1:  # one seed has no spread to show
        return f"{v[0]:.{digits}f}"
    return f"{v.mean():.{digits}f} ± {v.std():.{digits}f}"


def _steps_to(run: RunResult, metric: str, threshold: float) -> float | None:
    hit = np.nonzero(run.evals[metric] >= threshold)[0]
    return float(run.steps[hit[0]]) if hit.size else None


def table(groups: dict[tuple, list[RunResult]], planned: Sequence[Cell], errors: dict) -> str:
    """The markdown results table (one row per group with a finished run)."""
    counts: dict[tuple, int] = defaultdict(int)
    for cell in planned:
        counts[cell.group] += 1
    header = (
        "| task | algo | policy | seeds done | final eval return | success rate | "
        "angle error (deg) | steps to threshold | collapses (runs) | wall-clock per run (s) | "
        "CPU per run (s) | "
        "log N error median / max | PPO approx KL mean / max | PPO clip fraction mean | "
        "PPO update KL exact / frame part | PPO mode turn per update (deg) |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- "
        "| --- | --- |\n"
    )
    lines = []
    for group, members in sorted(groups.items(), key=lambda gm: _order(gm[1][0].cell)):
        cell = members[0].cell
        task = TASKS[cell.task]
        finals = [r.final for r in members]
        reached = [_steps_to(r, task.threshold_metric, task.threshold) for r in members]
        hits = [s for s in reached if s is not None]
        steps = f"{np.mean(hits):.0f}" if hits else "—"
        steps += f" ({len(hits)}/{len(members)})"
        err = errors.get(_NORMALIZER.get(cell.policy, ""))
        err_text = f"{err[0]:.2g} / {err[1]:.3g}" if err else "—"
        kl = [k for r in members for k in r.kl]
        clip = [c for r in members for c in r.clip_fraction]
        collapses = [r.collapses for r in members]
        drift = {k: [x for r in members for x in r.drift.get(k, [])] for k in DRIFT_KEYS}
        exact = drift["update_kl_mean"]
        frame = drift["update_kl_frame_mean"]
        turn = drift["update_mode_turn_deg_median"]
        cpu = [r.cpu_s for r in members if r.cpu_s is not None]
        cpu_text = f"{np.mean(cpu):.0f}" if cpu else "—"
        drift_text = f"{np.mean(exact):.3g}" if exact else "—"
        drift_text += f" / {np.mean(frame):.3g}" if frame else ""
        lines.append(
            f"| {cell.task} | {cell.algo.upper()} | {cell.label} "
            f"| {len(members)}/{max(counts.get(group, 0), len(members))} "
            f"| {_pm([f['return_mean'] for f in finals])} "
            f"| {_pm([f['success_rate'] for f in finals])} "
            f"| {_pm([f['angle_error_deg'] for f in finals], 1)} "
            f"| {steps} | {sum(collapses)} ({sum(c > 0 for c in collapses)}) "
            f"| {np.mean([r.wall_s for r in members]):.0f} | {cpu_text} | {err_text} "
            f"| {f'{np.mean(kl):.3g} / {np.max(kl):.3g}' if kl else '—'} "
            f"| {f'{np.mean(clip):.2f}' if clip else '—'} | {drift_text} "
            f"| {f'{np.median(turn):.1f}' if turn else '—'} |"
        )
    return header + "\n".join(lines) + "\n"


#: The normaliser each policy's log N error is that of.
_NORMALIZER = {
    "bpp_exact": "bpp_exact",
    "bpp_exact_old": "bpp_exact",
    "bpp_paper_mlp": "bpp_paper_mlp",
}

#: The comparisons the reproduction is about: (better-claimed, baseline).
COMPARISONS = (
    ("bpp_exact", "gpp"),
    ("bpp_exact", "gpp_tangent"),
    ("bpp_exact", "bpp_exact_old"),
    ("gpp_tangent", "gpp"),
    ("bpp_exact_old", "gpp"),
    ("bpp_paper_mlp", "gpp"),
    ("bpp_exact", "bpp_paper_mlp"),
)
#: Bootstrap resamples of the seeds for the paired intervals.
BOOTSTRAP = 10_000


def verdict(a: Sequence[float], b: Sequence[float]) -> str:
    """Whether final returns ``a`` beat ``b``: by the +-1 std bands over seeds."""
    ma, sa, mb, sb = np.mean(a), np.std(a), np.mean(b), np.std(b)
    if ma - sa > mb + sb:
        return "better (±1 std bands apart)"
    if mb - sb > ma + sa:
        return "worse (±1 std bands apart)"
    return f"{'higher' if ma > mb else 'lower'}, within noise (bands overlap)"


def comparisons(groups: dict[tuple, list[RunResult]]) -> str:
    """A markdown table of :data:`COMPARISONS` per task and algorithm (2+ seeds each),
    then each ``launch`` group against the single-process runs of its cell."""
    rows = []
    by_key = {(g[1], g[2], g[3]): m for g, m in groups.items() if g[4] == "train"}
    for task in TASKS:
        for algo in ALGOS:
            for a, b in COMPARISONS:
                ra, rb = by_key.get((task, algo, a)), by_key.get((task, algo, b))
                if not ra or not rb or min(len(ra), len(rb)) < 2:
                    continue
                fa = [r.final["return_mean"] for r in ra]
                fb = [r.final["return_mean"] for r in rb]
                same = {r.cell.seed for r in ra} == {r.cell.seed for r in rb}
                rows.append(
                    f"| {task} | {algo.upper()} | {POLICY_LABELS[a]} vs {POLICY_LABELS[b]} "
                    f"| {len(ra)} vs {len(rb)}{' (same seeds)' if same else ''} "
                    f"| {np.mean(fa) - np.mean(fb):+.2f} | {verdict(fa, fb)} |"
                )
    # The service against single-process training of the same cell: a launch
    # seed is compared with the seeds' band even when it is the only one.
    for group, launched in groups.items():
        if group[4] != "launch":
            continue
        single = by_key.get((group[1], group[2], group[3]))
        if not single:
            continue
        fa = [r.final["return_mean"] for r in launched]
        fb = [r.final["return_mean"] for r in single]
        rows.append(
            f"| {group[1]} | {group[2].upper()} | {launched[0].cell.label} vs "
            f"{POLICY_LABELS[group[3]]} (single process) | {len(fa)} vs {len(fb)} "
            f"| {np.mean(fa) - np.mean(fb):+.2f} | {verdict(fa, fb)} |"
        )
    if not rows:
        return "No comparison yet: each side needs at least 2 finished seeds.\n"
    header = (
        "| task | algo | comparison | seeds | difference of mean final returns | verdict |\n"
        "| --- | --- | --- | --- | --- | --- |\n"
    )
    return header + "\n".join(rows) + "\n"


def bootstrap_interval(
    differences: Sequence[float], resamples: int = BOOTSTRAP, seed: int = 0
) -> tuple[float, float, float]:
    """``(mean, low, high)``: the mean of paired ``differences`` and its 95 % percentile
    bootstrap interval (resampling the pairs with replacement, a fixed generator)."""
    d = np.asarray(differences, dtype=float)
    if d.size == 0:
        raise ValueError("a bootstrap interval needs at least one difference")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(resamples, d.size))].mean(1)
    low, high = np.percentile(means, [2.5, 97.5])
    return float(d.mean()), float(low), float(high)


def steps_or_budget(run: RunResult) -> tuple[float, bool]:
    """Steps to the task's threshold, or the run's budget (last eval step) if never reached."""
    task = TASKS[run.cell.task]
    reached = _steps_to(run, task.threshold_metric, task.threshold)
    return (reached, True) if reached is not None else (float(run.steps[-1]), False)


@dataclass(frozen=True)
class Paired:
    """One paired comparison of policy ``a`` against ``b`` on their shared seeds."""

    task: str
    algo: str
    a: str
    b: str
    seeds: tuple[int, ...]
    final: tuple[float, float, float]
    steps: tuple[float, float, float]
    reached: tuple[int, int]
    kl: tuple[float, float, float] | None


def paired(groups: dict[tuple, list[RunResult]]) -> list[Paired]:
    """:data:`COMPARISONS` per task and algorithm on the seeds both sides finished (2+)."""
    by_key = {(g[1], g[2], g[3]): m for g, m in groups.items() if g[4] == "train"}
    out = []
    for task in TASKS:
        for algo in ALGOS:
            for a, b in COMPARISONS:
                ra = {r.cell.seed: r for r in by_key.get((task, algo, a), [])}
                rb = {r.cell.seed: r for r in by_key.get((task, algo, b), [])}
                seeds = tuple(sorted(set(ra) & set(rb)))
                if len(seeds) < 2:
                    continue
                final = [ra[s].final["return_mean"] - rb[s].final["return_mean"] for s in seeds]
                sa = [steps_or_budget(ra[s]) for s in seeds]
                sb = [steps_or_budget(rb[s]) for s in seeds]
                steps = [x[0] - y[0] for x, y in zip(sa, sb, strict=True)]
                kl = None
                if all(ra[s].kl and rb[s].kl for s in seeds):
                    kl = bootstrap_interval([np.mean(ra[s].kl) - np.mean(rb[s].kl) for s in seeds])
                out.append(
                    Paired(
                        task,
                        algo,
                        a,
                        b,
                        seeds,
                        bootstrap_interval(final),
                        bootstrap_interval(steps),
                        (sum(x[1] for x in sa), sum(y[1] for y in sb)),
                        kl,
                    )
                )
    return out


def _ci(value: tuple[float, float, float], digits: int) -> str:
    return f"{value[0]:+.{digits}f} [{value[1]:+.{digits}f}, {value[2]:+.{digits}f}]"


def _paired_verdict(final: tuple[float, float, float], steps: tuple[float, float, float]) -> str:
    parts = []
    if final[1] > 0:
        parts.append("higher final return")
    elif final[2] < 0:
        parts.append("lower final return")
    if steps[2] < 0:
        parts.append("reaches the threshold sooner")
    elif steps[1] > 0:
        parts.append("reaches the threshold later")
    return "; ".join(parts) if parts else "no difference the intervals resolve"


def paired_comparisons(groups: dict[tuple, list[RunResult]]) -> str:
    """A markdown table of :func:`paired` (module docstring)."""
    rows = []
    for p in paired(groups):
        kl = _ci(p.kl, 3) if p.kl is not None and p.algo == "ppo" else "—"
        rows.append(
            f"| {p.task} | {p.algo.upper()} | {POLICY_LABELS[p.a]} − {POLICY_LABELS[p.b]} "
            f"| {len(p.seeds)} | {_ci(p.final, 3)} | {_ci(p.steps, 0)} "
            f"| {p.reached[0]}/{len(p.seeds)} vs {p.reached[1]}/{len(p.seeds)} | {kl} "
            f"| {_paired_verdict(p.final, p.steps)} |"
        )
    if not rows:
        return "No paired comparison yet: each side needs at least 2 shared finished seeds.\n"
    header = (
        "| task | algo | difference (a − b) | paired seeds | final return: mean [95 % CI] "
        "| steps to threshold: mean [95 % CI] | reached (a vs b) "
        "| PPO approx KL: mean [95 % CI] | what the intervals say (for a) |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
    )
    return header + "\n".join(rows) + "\n"


def plot_paired(pairs: Sequence[Paired], path: Path, title: str) -> bool:
    """Paired differences with their 95 % intervals, one row per comparison: final return
    (left) and steps to threshold (right), a column pair per algorithm."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pairs = [p for p in pairs if p.task == "wahba"]
    if not pairs:
        return False
    algos = [a for a in ALGOS if any(p.algo == a for p in pairs)]
    fig, axes = plt.subplots(
        len(algos), 2, figsize=(11, 0.55 * max(len(pairs), 4) + 1.5), squeeze=False
    )
    for i, algo in enumerate(algos):
        mine = [p for p in pairs if p.algo == algo]
        labels = [f"{POLICY_LABELS[p.a]} − {POLICY_LABELS[p.b]}" for p in mine]
        for j, (name, get) in enumerate(
            (("final eval return", lambda p: p.final), ("steps to threshold", lambda p: p.steps))
        ):
            ax = axes[i][j]
            for k, p in enumerate(mine):
                m, lo, hi = get(p)
                # Higher returns and fewer steps favour a.
                better, worse = (lo > 0, hi < 0) if j == 0 else (hi < 0, lo > 0)
                color = "tab:green" if better else "tab:red" if worse else "tab:gray"
                ax.errorbar(m, k, xerr=[[m - lo], [hi - m]], fmt="o", color=color, capsize=3)
            ax.axvline(0, color="k", lw=0.8)
            ax.set_yticks(range(len(mine)))
            ax.set_yticklabels(labels if j == 0 else [""] * len(mine), fontsize=8)
            ax.invert_yaxis()
            ax.set_xlabel(f"{name}: paired difference, mean and 95 % CI")
            ax.set_title(f"wahba / {algo.upper()} ({len(mine[0].seeds)} paired seeds)", fontsize=9)
            ax.grid(alpha=0.3, axis="x")
    fig.suptitle(title + " (green: a better, red: a worse, gray: unresolved)", fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_report(root: Path, preset: str, planned: Sequence[Cell], out: Path, repo: Path) -> Path:
    """Write ``out/<preset>.md`` and ``out/<preset>_<task>.png``; returns the markdown path."""
    runs = load_runs(root, preset)
    groups = _group(runs)
    done = {r.cell.run_id for r in runs}
    pending = [c for c in planned if c.run_id not in done]
    errors = normalizer_errors()
    out.mkdir(parents=True, exist_ok=True)
    title = f"preset {preset}: " + (
        "complete grid" if not pending else f"PARTIAL grid, {len(runs)} finished runs"
    )
    plots = [t for t in TASKS if plot_task(t, groups, out / f"{preset}_{t}.png", title)]
    thresholds = ", ".join(
        f"{t.name}: {t.threshold_metric} >= {t.threshold:g}" for t in TASKS.values()
    )
    status = "complete" if not pending else "PARTIAL"
    text = [
        f"# Reproduction results: preset `{preset}` ({status})\n",
        "Generated by `python -m benchmarks.reproduce --report` from the run directories "
        f"under `{relative_to_repo(root / preset, repo)}`; do not edit by hand.\n",
        f"Finished runs: {len(runs)}; planned cells not finished: {len(pending)}. "
        "Means ± std over the seeds done; only finished runs count.\n",
        f"Steps to threshold ({thresholds}): the first evaluation at or above it, mean over "
        "the seeds that reach it (how many did). The normaliser error is |error in log N| "
        "against the exact float64 value over 20000 points uniform on [-500, 0]^3 "
        "(float32 input).\n",
        table(groups, planned, errors),
        f"Collapses: evaluations at least {COLLAPSE_DROP:g} below the run's best earlier one, "
        "summed over seeds (in brackets: how many runs had one). PPO update KL: the exact KL "
        "from the policy before each update to the one after, on 512 rollout states, and for "
        "a Bingham the part of it the frame's turn alone makes; mode turn: the median over "
        "updates of the median angle the mode turned.\n",
        "## Paired comparisons\n",
        "Per shared seed, a − b; mean over seeds and a 95 % percentile bootstrap interval "
        f"({BOOTSTRAP} resamples of the seeds). Steps to threshold: a run that never reaches "
        "it counts as its budget. Positive final-return and negative steps differences "
        "favour a.\n",
        paired_comparisons(groups),
        "## Comparisons by ±1 std bands\n",
        "Final eval returns, mean ± std over seeds: *better* where the ±1 std bands do not "
        "overlap.\n",
        comparisons(groups),
    ]
    for t in plots:
        text.append(f"![{t}]({preset}_{t}.png)\n")
    if plot_paired(paired(groups), out / f"{preset}_wahba_paired.png", title):
        text.append(f"![wahba paired differences]({preset}_wahba_paired.png)\n")
    if pending:
        text.append("## Pending cells\n")
        text.append("Planned, not finished (a run directory may hold a run in progress):\n")
        by_group: dict[tuple, list[Cell]] = defaultdict(list)
        for cell in pending:
            by_group[cell.group].append(cell)
        for members in sorted(by_group.values(), key=lambda m: _order(m[0])):
            c = members[0]
            seeds = ", ".join(str(m.seed) for m in members)
            text.append(f"- {c.task} {c.algo.upper()} {c.label}: seeds {seeds}")
        text.append("")
    text.append("## Commands\n")
    text.append(
        "Each finished run's command, from the repository root (continued with `--resume` "
        "where it took several legs):\n"
    )
    for run in sorted(runs, key=lambda r: (_order(r.cell), r.cell.seed)):
        legs = f" ({run.legs} legs)" if run.legs > 1 else ""
        text.append(f"- `{run.cell.run_id}`{legs}: `{run.command}`")
    path = out / f"{preset}.md"
    path.write_text("\n".join(text) + "\n")
    return path
