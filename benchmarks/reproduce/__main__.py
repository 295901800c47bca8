"""``python -m benchmarks.reproduce``: run the grid (resuming), then write the report.

Examples, from the repository root::

    python -m benchmarks.reproduce --tasks wahba --algos sac          # Wahba SAC, 10 seeds
    python -m benchmarks.reproduce --tasks wahba --launch-seeds 0     # + one bpp launch cell
    python -m benchmarks.reproduce --tasks reachpose --algos sac --mode launch  # the service
    python -m benchmarks.reproduce --report                           # plots and table only
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.reproduce.grid import ALGOS, POLICIES, PRESETS, TASKS, make_cells
from benchmarks.reproduce.report import write_report
from benchmarks.reproduce.runner import run_cells

REPO = Path(__file__).resolve().parents[2]


def _names(text: str) -> list[str]:
    return [x for x in text.split(",") if x]


def _ints(text: str) -> list[int]:
    try:
        return [int(x) for x in text.split(",") if x]
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected comma-separated integers, got {text!r}"
        ) from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.reproduce", description=__doc__)
    p.add_argument("--preset", default="cpu", choices=list(PRESETS), help="default: cpu")
    p.add_argument("--tasks", type=_names, default=list(TASKS), help="comma-separated")
    p.add_argument("--algos", type=_names, default=list(ALGOS), help="comma-separated")
    p.add_argument(
        "--policies",
        type=_names,
        default=None,
        help=f"comma-separated, of {', '.join(POLICIES)} (default: each task's own; Wahba: "
        "gpp, gpp_tangent, bpp_exact, bpp_exact_old)",
    )
    p.add_argument(
        "--seeds", type=_ints, default=None, help="e.g. 0,1,2 (default: 10 Wahba, 3 ManiSkill)"
    )
    p.add_argument(
        "--launch-seeds",
        type=_ints,
        default=[],
        help="also run Wahba SAC BPP-exact through bpp launch --actors 2 with these seeds",
    )
    p.add_argument(
        "--mode",
        default="train",
        choices=["train", "launch"],
        help="how every cell runs: bpp train (default) or bpp launch --actors 2",
    )
    p.add_argument(
        "--root", type=Path, default=REPO / "runs" / "reproduce", help="run directories' root"
    )
    p.add_argument(
        "--out", type=Path, default=REPO / "docs" / "results", help="where the report goes"
    )
    p.add_argument(
        "--set",
        dest="extra",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an override for every cell, after the preset's (e.g. sac.learning_starts=64)",
    )
    p.add_argument("--jobs", type=int, default=1, help="cells run side by side (default 1)")
    p.add_argument("--report", action="store_true", help="only write plots and table")
    p.add_argument("--no-report", action="store_true", help="only run the cells")
    return p


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cells = make_cells(
            args.preset,
            args.tasks,
            args.algos,
            args.policies,
            args.seeds,
            args.launch_seeds,
            args.mode,
        )
    except ValueError as err:
        print(f"reproduce: error: {err}", file=sys.stderr)
        return 2
    status = 0
    if not args.report:
        try:
            states = run_cells(cells, args.root.resolve(), REPO, args.extra, args.jobs)
        except ValueError as err:
            print(f"reproduce: error: {err}", file=sys.stderr)
            return 2
        failed = [k for k, v in states.items() if v == "failed"]
        if failed:
            print(f"reproduce: {len(failed)} cells failed: {', '.join(failed)}", file=sys.stderr)
            status = 1
    if not args.no_report:
        path = write_report(args.root.resolve(), args.preset, cells, args.out, REPO)
        print(f"report: {path}")
    return status


if __name__ == "__main__":
    sys.exit(main())
