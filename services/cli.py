"""The ``bpp`` command line: one subcommand per role.

``bpp train --config configs/wahba_sac_bpp.yaml [--set key=value ...] [--resume | --overwrite]``
trains in single-process mode (:mod:`services.train`); ``bpp dashboard --run <id>``
draws a running service's run in rerun (:mod:`services.dashboard`). ``BPP_<SECTION>__<FIELD>``
environment variables set config fields too (:mod:`services.config`); ``--set``
wins over them. A bad config, override, variable or run directory prints
``bpp: error: ...`` naming the field and exits with status 2.

Each subcommand is a pair of functions here: ``_add_<name>`` declares its
arguments and ``_run_<name>`` runs it and returns the exit status.
"""

from __future__ import annotations

import argparse
import datetime
import logging
import math
import os
import socket
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn

from services.config import ConfigError, RunConfig, describe_env_overrides, load_config

__all__ = ["main"]


def _add_config_arguments(parser: argparse.ArgumentParser) -> None:
    """``--config`` and ``--set``, shared by every command that takes a run config."""
    # A container sets BPP_CONFIG once for every role (compose.yaml, deploy/k8s).
    default = os.environ.get("BPP_CONFIG") or None
    parser.add_argument(
        "--config",
        default=default,
        required=default is None,
        help="YAML run config (see configs/); default $BPP_CONFIG",
    )
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set sac.batch_size=64 (repeatable; "
        "wins over BPP_SAC__BATCH_SIZE=64-style environment variables)",
    )


def _add_resume_arguments(parser: argparse.ArgumentParser) -> argparse._MutuallyExclusiveGroup:
    """``--resume | --overwrite``: what to do with a run directory that already holds a run."""
    mode = parser.add_mutually_exclusive_group()
    mode.add_argument(
        "--resume", action="store_true", help="continue the run from its latest checkpoint"
    )
    mode.add_argument(
        "--overwrite", action="store_true", help="delete an existing run of this run_id first"
    )
    return mode


def _add_serve_arguments(parser: argparse.ArgumentParser) -> None:
    """``--serve`` and its ports: rerun's gRPC server plus its web viewer."""
    parser.add_argument(
        "--serve",
        action="store_true",
        help="serve the dashboard live: a rerun gRPC server and the web viewer",
    )
    parser.add_argument(
        "--grpc-port", type=int, default=9876, metavar="P", help="gRPC port (default 9876)"
    )
    parser.add_argument(
        "--web-port", type=int, default=9090, metavar="Q", help="web viewer port (default 9090)"
    )
    parser.add_argument(
        "--bind-ip",
        default="0.0.0.0",
        metavar="IP",
        help="address the gRPC server binds (default 0.0.0.0; 127.0.0.1 for this host only)",
    )


def _serve_outputs(args: argparse.Namespace) -> Any:
    from services.dashboard import Outputs

    return Outputs(
        save=Path(args.save) if getattr(args, "save", None) else None,
        serve=args.serve,
        grpc_port=args.grpc_port,
        web_port=args.web_port,
        bind_ip=args.bind_ip,
        connect=getattr(args, "connect", None),
    )


def _load(args: argparse.Namespace) -> RunConfig:
    return load_config(args.config, args.overrides, environ=os.environ)


def _format_eval(result: dict[str, float]) -> str:
    parts = []
    for key, value in result.items():
        if not (isinstance(value, float) and math.isnan(value)):
            parts.append(f"{key}={value:.4g}")
    return " ".join(parts)


# ---- bpp train ------------------------------------------------------------------
def _add_train(commands: argparse._SubParsersAction) -> None:
    train = commands.add_parser(
        "train",
        help="train in a single process (Actor and Learner joined directly)",
        description="Train in a single process. Outputs go to <output_dir>/<run_id>.",
    )
    _add_config_arguments(train)
    _add_resume_arguments(train)
    _add_serve_arguments(train)


def _run_train(args: argparse.Namespace) -> int:
    from services.train import train

    config = _load(args)
    serve = None
    if args.serve:
        from services.dashboard import viewer_url

        serve = _serve_outputs(args)
        print(f"dashboard: {viewer_url(serve)}", flush=True)
    summary = train(config, resume=args.resume, overwrite=args.overwrite, serve=serve)
    print(
        f"done: {summary['steps']} env steps, weights version {summary['version']}, "
        f"{summary['wall_s']:.1f} s; train episode_return_mean "
        f"{summary['episode_return_mean']:.4g}"
    )
    print(f"final eval (mode action): {_format_eval(summary['eval'])}")
    print(f"run directory: {summary['run_dir']}")
    return 0


# ---- bpp router -------------------------------------------------------------------
def _add_router(commands: argparse._SubParsersAction) -> None:
    router = commands.add_parser(
        "router",
        help="run a Zenoh router for the services",
        description="Run a Zenoh router (through zenoh's Python API) until SIGTERM or Ctrl-C.",
    )
    router.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default "
        "tcp/127.0.0.1:7447)",
    )
    router.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="another router to peer with, e.g. tcp/router-b:7447 (repeatable)",
    )
    router.add_argument(
        "--zenoh-config", default=None, help="Zenoh JSON5 config to start from (TLS, ACL)"
    )


def _run_router(args: argparse.Namespace) -> int:
    from services.config import TransportConfig
    from services.process import service_process
    from services.router import run_router

    stop = service_process("router", threads=1)
    try:
        config = TransportConfig(connect=args.connect, zenoh_config=args.zenoh_config)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    run_router(config, args.listen or ["tcp/127.0.0.1:7447"], stop)
    _exit_now(0)


# ---- bpp learner ------------------------------------------------------------------
def _add_learner(commands: argparse._SubParsersAction) -> None:
    learner = commands.add_parser(
        "learner",
        help="run the learner service (SAC or PPO over Zenoh)",
        description="Train on the transitions actors stream; publish weights and metrics. "
        "Exits 0 after total_steps env steps, or after a checkpoint on SIGTERM/Ctrl-C.",
    )
    _add_config_arguments(learner)
    _add_resume_arguments(learner).add_argument(
        "--resume-if-exists",
        action="store_true",
        help="resume if the run directory holds a checkpoint, else start the run (for a "
        "container that is restarted: compose.yaml, deploy/k8s)",
    )


def _exit_now(status: int) -> NoReturn:
    """End a service process at once: its sessions are closed by now, and the
    interpreter's teardown of torch's modules takes seconds on a busy machine, too long
    for a service told to stop."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(status)


def _serve(role: str, threads: int, config: RunConfig, body: Callable[..., int]) -> int:
    """Run ``body(transport, stop)`` as the service process ``role``: logging, signals and a
    Zenoh session that waits for its router and is closed however ``body`` ends.

    The process then ends at once with ``body``'s status (:func:`_exit_now`).
    """
    from services.process import service_process
    from services.transport import ZenohTransport

    stop = service_process(role, threads)
    status = 1
    try:
        transport = ZenohTransport.open(config.run_id, config.transport, stop=stop)
    except ConnectionError:  # stopped while it waited for the router
        status = 0
    else:
        try:
            status = body(transport, stop)
        finally:
            transport.close()
            logging.getLogger("services").info("%s: closed", role)
    _exit_now(status)


def _checkpoint_exists(config: RunConfig) -> bool:
    """``--resume-if-exists``: whether the run directory holds a checkpoint to resume from.

    Without one, a ``metrics.jsonl`` there is the record of an earlier start that ended
    before its first checkpoint; nothing can continue from it, so it is removed and the
    run starts over (the rest of the directory, a dashboard's recording say, stays).
    """
    from services.checkpoint import latest_checkpoint

    if config.run_dir.is_dir() and latest_checkpoint(config.run_dir) is not None:
        return True
    stale = config.run_dir / "metrics.jsonl"
    if stale.exists():
        print(f"bpp: no checkpoint in {config.run_dir}; starting the run over", file=sys.stderr)
        stale.unlink()
    return False


def _run_learner(args: argparse.Namespace) -> int:
    from services.learner_service import LearnerService

    config = _load(args)
    resume = args.resume or (args.resume_if_exists and _checkpoint_exists(config))

    def body(transport: Any, stop: threading.Event) -> int:
        service = LearnerService(config, transport, resume=resume, overwrite=args.overwrite)
        try:
            summary = service.run(stop)
        finally:
            service.close()
        if summary is not None:
            print(f"final eval (mode action): {_format_eval(summary['eval'])}")
            print(f"run directory: {summary['run_dir']}")
        return 0

    return _serve("learner", config.threads, config, body)


# ---- bpp actor --------------------------------------------------------------------
def _add_actor(commands: argparse._SubParsersAction) -> None:
    actor = commands.add_parser(
        "actor",
        help="run an actor service (env stepping with the newest weights)",
        description="Step the run's environments with the newest weights and stream the "
        "transitions to the learner. Waits while no learner answers.",
    )
    _add_config_arguments(actor)
    _add_index_argument(actor)
    actor.add_argument(
        "--eval", action="store_true", help="evaluate the newest weights instead of training"
    )


def _add_index_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--index",
        default=None,
        metavar="N|hostname",
        help="this actor's unique index, or 'hostname' to derive it from $HOSTNAME (one per "
        "replica: compose --scale, kubectl scale; default: $BPP_ACTOR_INDEX, else 0)",
    )


#: Decimal hostname parts shorter than this are indices as written (StatefulSet ordinals).
_DECIMAL_DIGITS = 9
#: Longest hostname part read as an index: its id, ``actor<index>``, stays within 64 characters.
_MAX_PART = 36


def index_from_hostname(hostname: str) -> int:
    """An actor index from a replica's hostname, distinct for distinct replicas.

    The hostname's last ``-``-separated part, lower-cased. Up to 9 decimal digits without a
    leading zero (``0`` itself included) are the index as written: a StatefulSet's
    ``bpp-actor-3`` is 3. Any other ``[0-9a-z]`` string ``p`` of at most 36 characters is
    ``10**9 + int("1" + p, 36)``: the leading ``1`` keeps strings of different lengths apart
    (``010`` and ``00a`` are distinct), and the offset keeps them apart from the decimal
    indices. That covers Docker's default hostname, the container id's first 12 hex digits
    (compose), and a Deployment's pod name ``bpp-actor-<hash>-<5 chars>``. The map is
    one-to-one, so replicas get distinct indices exactly when those parts differ, as
    container ids and live pod names do.
    """
    part = hostname.strip().lower().rsplit("-", 1)[-1]
    if not part or not all(c in "0123456789abcdefghijklmnopqrstuvwxyz" for c in part):
        raise ConfigError(
            f"cannot derive an actor index from the hostname {hostname!r}: its last '-' part "
            "must be letters and digits; pass --index N"
        )
    if len(part) > _MAX_PART:
        raise ConfigError(
            f"cannot derive an actor index from the hostname {hostname!r}: its last '-' part "
            f"has over {_MAX_PART} characters; pass --index N"
        )
    canonical = part == "0" or not part.startswith("0")
    if part.isdigit() and canonical and len(part) <= _DECIMAL_DIGITS:
        return int(part)
    return 10**_DECIMAL_DIGITS + int("1" + part, 36)


def _actor_index(args: argparse.Namespace) -> int:
    source = "--index" if args.index is not None else "BPP_ACTOR_INDEX"
    raw = args.index if args.index is not None else os.environ.get("BPP_ACTOR_INDEX", "0")
    if raw.strip().lower() == "hostname":
        return index_from_hostname(os.environ.get("HOSTNAME") or socket.gethostname())
    try:
        index = int(raw)
    except ValueError:
        raise ConfigError(f"{source} must be an integer or 'hostname', got {raw!r}") from None
    if index < 0:
        raise ConfigError(f"the actor index must be >= 0, got {index}")
    return index


def _run_actor(args: argparse.Namespace) -> int:
    from services.actor_service import ActorService
    from services.learner_service import build_eval_group

    config = _load(args)
    index = _actor_index(args)

    def body(transport: Any, stop: threading.Event) -> int:
        service = ActorService(config, transport, index, evaluation=args.eval)
        eval_group = build_eval_group(config) if args.eval else None
        try:
            service.run(stop, eval_group)
        finally:
            service.close()
            if eval_group is not None:
                eval_group.close()
        return 0

    return _serve(f"actor{index}", config.actor.threads, config, body)


# ---- bpp launch -----------------------------------------------------------------
def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _lifetime(text: str) -> datetime.timedelta:
    from services.secure import parse_duration

    try:
        return parse_duration(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _add_launch(commands: argparse._SubParsersAction) -> None:
    from services.launch import DEFAULT_ROUTER

    launch = commands.add_parser(
        "launch",
        help="run a router, a learner and N actors on this host, supervised",
        description="Start a Zenoh router, a learner and N actors as local processes, relay "
        "their logs, restart failed actors, and stop them all in order when the learner "
        "finishes or on Ctrl-C. Exit status 1 if the learner or the router fails.",
    )
    _add_config_arguments(launch)
    launch.add_argument(
        "--actors", type=_positive_int, default=1, metavar="N", help="actor processes (default 1)"
    )
    launch.add_argument(
        "--eval-actor", action="store_true", help="also run an evaluation actor (actor --eval)"
    )
    launch.add_argument(
        "--router",
        default=DEFAULT_ROUTER,
        metavar="ENDPOINT",
        help=f"the router's endpoint, tcp/HOST:PORT (default {DEFAULT_ROUTER})",
    )
    launch.add_argument(
        "--secure",
        action="store_true",
        help="make a CA, certificates and passwords for the run and use them: TLS on the "
        "router's port, user/password authentication and access control (docs/security.md)",
    )
    launch.add_argument(
        "--cert-lifetime",
        type=_lifetime,
        default="30d",
        metavar="LIFETIME",
        help="with --secure: how long the run's certificates are valid, e.g. 30d, 12h, 90m "
        "(default 30d); after that no process can (re)connect",
    )
    _add_resume_arguments(launch)


def _run_launch(args: argparse.Namespace) -> int:
    from services.launch import LaunchError, launch

    config = _load(args)
    try:
        result = launch(
            config,
            args.config,
            args.overrides,
            actors=args.actors,
            eval_actor=args.eval_actor,
            router=args.router,
            resume=args.resume,
            overwrite=args.overwrite,
            secure=args.secure,
            cert_lifetime=args.cert_lifetime,
        )
    except LaunchError as err:
        print(f"bpp: error: {err}", file=sys.stderr)
        return 2
    if result.reason == "finished":
        print(f"done: {result.steps} env steps")
        if result.final_eval is not None:
            print(f"final eval (mode action): {_format_eval(result.final_eval)}")
        else:
            print("final eval: none recorded in metrics.jsonl")
    elif result.reason == "stopped":
        print(
            f"stopped at step {result.steps} of {config.total_steps}; continue with "
            "bpp launch ... --resume"
        )
    else:
        print(f"{result.reason}; see the [launch] lines above")
    print(f"run directory: {config.run_dir}")
    return result.status


# ---- bpp health -----------------------------------------------------------------
def _add_health(commands: argparse._SubParsersAction) -> None:
    from services.health import ROLES

    health = commands.add_parser(
        "health",
        help="check that a service of the run is up (container healthchecks, probes)",
        description="Exit 0 if the router is reached and, for --role learner, a learner is "
        "alive and its loop publishes metrics; for --role actor, that actor is alive. "
        "Exit 1 otherwise. One line on stdout says what was seen.",
    )
    _add_config_arguments(health)
    health.add_argument("--role", choices=ROLES, required=True, help="the service to check")
    _add_index_argument(health)
    health.add_argument(
        "--timeout", type=float, default=10.0, metavar="S", help="bound of each step (10 s)"
    )


def _run_health(args: argparse.Namespace) -> int:
    from services.actor_service import actor_name
    from services.health import check_health

    config = _load(args)
    actor = actor_name(_actor_index(args)) if args.role == "actor" else None
    try:
        report = check_health(config, args.role, actor, timeout_s=args.timeout)
    except ValueError as err:
        raise ConfigError(str(err)) from None
    print(f"{'healthy' if report.healthy else 'unhealthy'}: {report.detail}", flush=True)
    _exit_now(0 if report.healthy else 1)


# ---- bpp dashboard --------------------------------------------------------------
def _add_dashboard(commands: argparse._SubParsersAction) -> None:
    dashboard = commands.add_parser(
        "dashboard",
        help="draw a running service's run in rerun (serve, stream to a viewer, or save)",
        description="Subscribe to a run's metrics, episodes, evaluations, policy probes and "
        "liveliness over Zenoh and log them to rerun, until SIGTERM or Ctrl-C. --serve may "
        "go with --save.",
    )
    dashboard.add_argument(
        "--run", default=None, metavar="ID", help="the run id (default: the config's run_id)"
    )
    dashboard.add_argument(
        "--config",
        default=os.environ.get("BPP_CONFIG") or None,
        help="the run's YAML config (transport, algo; optional; default $BPP_CONFIG)",
    )
    dashboard.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config field, e.g. --set transport.connect=[tcp/router:7447]",
    )
    _add_serve_arguments(dashboard)
    dashboard.add_argument(
        "--connect", default=None, metavar="URL", help="stream to a running viewer's gRPC URL"
    )
    dashboard.add_argument("--save", default=None, metavar="FILE.rrd", help="write a recording")


def _run_dashboard(args: argparse.Namespace) -> int:
    from envs import WAHBA
    from services.dashboard import Dashboard, DashboardService, open_recording
    from services.wire import Limits

    overrides = [*args.overrides, *([f"run_id={args.run}"] if args.run is not None else [])]
    config = load_config(args.config, overrides, environ=os.environ)
    try:
        outputs = _serve_outputs(args)
    except ValueError:
        raise ConfigError("bpp dashboard needs --serve, --connect URL or --save FILE.rrd") from None

    def body(transport: Any, stop: threading.Event) -> int:
        maniskill = config.env.name != WAHBA
        try:
            recording = open_recording(config.run_id, outputs, config.algo, maniskill)
        except (OSError, RuntimeError) as err:  # a port in use, a file that cannot be written
            print(f"bpp: error: cannot open the dashboard's outputs: {err}", file=sys.stderr)
            return 2
        dashboard = Dashboard(recording)
        DashboardService(dashboard, transport, Limits.from_config(config.transport))
        logging.getLogger("services").info("dashboard of run %s: listening", config.run_id)
        stop.wait()
        transport.close()  # no more frames, then the recording's last bytes
        dashboard.close()
        return 0

    return _serve("dashboard", 1, config, body)


#: name -> (declare arguments, run); the order is the order of ``bpp --help``.
COMMANDS: dict[
    str,
    tuple[Callable[[argparse._SubParsersAction], None], Callable[[argparse.Namespace], int]],
] = {
    "train": (_add_train, _run_train),
    "router": (_add_router, _run_router),
    "learner": (_add_learner, _run_learner),
    "actor": (_add_actor, _run_actor),
    "launch": (_add_launch, _run_launch),
    "health": (_add_health, _run_health),
    "dashboard": (_add_dashboard, _run_dashboard),
}


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpp", description="Bingham Policy Parameterization: training and services."
    )
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add, _ in COMMANDS.values():
        add(commands)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``bpp`` console script; returns the exit status."""
    args = _parser().parse_args(argv)
    if overrides := describe_env_overrides(os.environ):
        print(f"bpp: environment overrides: {', '.join(overrides)}", file=sys.stderr)
    _, run = COMMANDS[args.command]
    try:
        return run(args)
    except ConfigError as err:
        print(f"bpp: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
