"""A markdown table of tuning grids: one root per variant tried, one row per policy in it.

Each root is a ``python -m benchmarks.reproduce --root <root> --set ...`` grid (the
variant is its ``--set`` values, which the table reads back from each run's
command). Per row: the seeds, the final eval return (each seed's and the mean),
the steps to threshold (each seed's; a run that never reaches it shows its
budget with a ``>``), and for PPO the approximate KL over all updates, the exact
KL of each update and its Bingham frame part (means over updates and seeds), the
mode's turn in the first update and its median over updates, and CPU seconds
per run.

Run: ``python -m benchmarks.reproduce.tuning runs/tune/*``
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import numpy as np

from benchmarks.reproduce.grid import POLICY_LABELS, PRESETS
from benchmarks.reproduce.report import RunResult, load_runs, steps_or_budget

__all__ = ["tuning_table", "variant"]

_DRIFT = ("update_kl_mean", "update_kl_frame_mean", "update_mode_turn_deg_median")
#: ``--set`` keys that say which cell a run is, not which variant.
_IDENTITY = ("run_id", "seed", "output_dir", "progress", "head.normalizer")


def variant(run: RunResult) -> str:
    """The ``--set`` values of ``run``'s command beyond the preset's and the cell's own."""
    words = shlex.split(run.command)
    sets = [words[i + 1] for i, w in enumerate(words) if w == "--set"]
    preset = set(PRESETS[run.cell.preset][run.cell.task][run.cell.algo])
    keep = [s for s in sets if s not in preset and s.partition("=")[0] not in _IDENTITY]
    return " ".join(keep) or "(the shipped config)"


def _mean(values: list[float]) -> str:
    return f"{np.mean(values):.3g}" if values else "—"


def tuning_table(roots: list[Path], preset: str = "cpu") -> str:
    rows = []
    for root in roots:
        groups: dict[tuple[str, str, str], list[RunResult]] = {}
        for run in load_runs(root, preset):
            groups.setdefault((run.cell.algo, run.cell.policy, variant(run)), []).append(run)
        for (algo, policy, what), runs in sorted(groups.items()):
            runs.sort(key=lambda r: r.cell.seed)
            finals = [r.final["return_mean"] for r in runs]
            steps = []
            for r in runs:
                value, reached = steps_or_budget(r)
                steps.append(f"{value:.0f}" if reached else f">{value:.0f}")
            drift = {k: [x for r in runs for x in r.drift.get(k, [])] for k in _DRIFT}
            turns = drift["update_mode_turn_deg_median"]
            first = [r.drift[_DRIFT[2]][0] for r in runs if r.drift.get(_DRIFT[2])]
            cpu = [r.cpu_s for r in runs if r.cpu_s is not None]
            rows.append(
                f"| {root.name} | {algo.upper()} | {POLICY_LABELS[policy]} | `{what}` "
                f"| {', '.join(str(r.cell.seed) for r in runs)} "
                f"| {np.mean(finals):+.3f} ({', '.join(f'{f:+.2f}' for f in finals)}) "
                f"| {', '.join(steps)} "
                f"| {_mean([k for r in runs for k in r.kl])} | {_mean(drift['update_kl_mean'])} "
                f"| {_mean(drift['update_kl_frame_mean'])} "
                f"| {_mean(first) if first else '—'} "
                f"| {f'{np.median(turns):.1f}' if turns else '—'} | {_mean(cpu)} |"
            )
    header = (
        "| root | algo | policy | variant (`--set`) | seeds | final return: mean (each) "
        "| steps to threshold | PPO approx KL | PPO update KL | its frame part "
        "| first update's mode turn (deg) | median mode turn (deg) | CPU per run (s) |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n"
    )
    return header + "".join(row + "\n" for row in rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reproduce.tuning", description=__doc__)
    p.add_argument("roots", nargs="+", type=Path, help="grid roots, one per variant")
    p.add_argument("--preset", default="cpu")
    args = p.parse_args(argv)
    sys.stdout.write(tuning_table(sorted(args.roots), args.preset))
    return 0


if __name__ == "__main__":
    sys.exit(main())
