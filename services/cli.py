"""The ``bpp`` command line.

``bpp train --config configs/wahba_sac_bpp.yaml [--set key=value ...] [--resume | --overwrite]``
trains in single-process mode (:mod:`services.train`). ``BPP_<SECTION>__<FIELD>``
environment variables set config fields too (:mod:`services.config`); ``--set``
wins over them. A bad config, override, variable or run directory prints
``bpp: error: ...`` naming the field and exits with status 2.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence

from services.config import ConfigError, describe_env_overrides, load_config
from services.train import train

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpp", description="Bingham Policy Parameterization: training and services."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    train = commands.add_parser(
        "train",
        help="train in a single process (Actor and Learner joined directly)",
        description="Train in a single process. Outputs go to <output_dir>/<run_id>.",
    )
    train.add_argument("--config", required=True, help="YAML run config (see configs/)")
    train.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set sac.batch_size=64 (repeatable; "
        "wins over BPP_SAC__BATCH_SIZE=64-style environment variables)",
    )
    mode = train.add_mutually_exclusive_group()
    mode.add_argument(
        "--resume", action="store_true", help="continue the run from its latest checkpoint"
    )
    mode.add_argument(
        "--overwrite", action="store_true", help="delete an existing run of this run_id first"
    )
    return parser


def _format_eval(result: dict[str, float]) -> str:
    parts = []
    for key, value in result.items():
        if not (isinstance(value, float) and math.isnan(value)):
            parts.append(f"{key}={value:.4g}")
    return " ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bpp`` console script; returns the exit status."""
    parser = _parser()
    args = parser.parse_args(argv)
    if overrides := describe_env_overrides(os.environ):
        print(f"bpp: environment overrides: {', '.join(overrides)}", file=sys.stderr)
    if args.command == "train":
        try:
            config = load_config(args.config, args.overrides, environ=os.environ)
            summary = train(config, resume=args.resume, overwrite=args.overwrite)
        except ConfigError as err:
            print(f"bpp: error: {err}", file=sys.stderr)
            return 2
        print(
            f"done: {summary['steps']} env steps, weights version {summary['version']}, "
            f"{summary['wall_s']:.1f} s; train episode_return_mean "
            f"{summary['episode_return_mean']:.4g}"
        )
        print(f"final eval (mode action): {_format_eval(summary['eval'])}")
        print(f"run directory: {summary['run_dir']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
