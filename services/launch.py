"""``bpp launch``: a router, a learner and N actors as supervised processes on this host.

:func:`launch` turns a run config into child processes and hands them to a
:class:`Launcher`, which

- checks that the router's TCP port is free, starts the router and waits
  (bounded) until it listens, then starts the learner and the actors, each in
  its own session (``start_new_session``), so that a terminal's Ctrl-C reaches
  only the launcher;
- relays every line a child writes (stdout and stderr) prefixed by its role,
  ``[router]``, ``[learner]``, ``[actor0]``, ..., ``[eval]``, and logs its own
  decisions as ``[launch] ...``;
- restarts an actor that dies (a nonzero status or a signal) after a back-off
  of ``restart_delay_s * 2**(k-1)`` seconds before its ``k``-th restart,
  capped at :data:`MAX_RESTART_DELAY_S`, at most ``max_restarts`` times per
  actor; an actor that exits 0 on its own stays down;
- shows a progress bar driven by the learner's ``metrics.jsonl``;
- records the run, unless ``dashboard.record`` is off: a ``bpp dashboard``
  child (role ``[dashboard]``, started before the learner and stopped after it,
  not restarted) saves everything the services publish to
  ``<run_dir>/dashboard.rrd``, or ``dashboard-<k>.rrd`` for the k-th resume;
- stops when the learner exits 0 (it has consumed ``total_steps``), when the
  learner or the router fails, or on SIGINT/SIGTERM/SIGHUP, always in the same
  order: the actors (SIGTERM, then SIGKILL of their process groups after
  ``actor_grace_s``), the learner (SIGTERM, it checkpoints; SIGKILL after
  ``learner_grace_s``), the dashboard (it closes its recording;
  ``dashboard_grace_s``), the router (``router_grace_s``); with the default
  graces (3, 8, 3 and 2.5 s) all within 17 s. A second Ctrl-C skips the
  remaining graces.

With ``secure`` (``bpp launch --secure``) the run gets its own CA, router
certificate, passwords and access control first (:mod:`services.secure`), and
every link is TLS.

Exit status (:attr:`LaunchResult.status`): 0 when the learner finished or the
launcher was stopped by a signal, 1 when the learner or the router failed.
Every process is signalled through its own process group (its pid), never by
name; each child's pid is logged when it starts.
"""

from __future__ import annotations

import contextlib
import datetime
import errno
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TextIO

from tqdm import tqdm

from services.secure import DEFAULT_LIFETIME, SecureFiles, write_secrets

if TYPE_CHECKING:  # the launcher itself needs no torch
    from services.config import RunConfig

__all__ = [
    "DEFAULT_ROUTER",
    "MAX_RESTART_DELAY_S",
    "ChildSpec",
    "LaunchError",
    "LaunchResult",
    "Launcher",
    "MetricsTail",
    "build_specs",
    "check_port_free",
    "dashboard_spec",
    "launch",
    "parse_endpoint",
    "recording_path",
    "restart_delay",
    "secure_directory",
]

#: The router endpoint ``bpp launch`` uses unless ``--router`` says otherwise.
DEFAULT_ROUTER = "tcp/127.0.0.1:7447"
#: Cap on an actor's restart back-off (RLlib's delay between env-runner restarts).
MAX_RESTART_DELAY_S = 60.0
#: How long the router may take to listen (its process imports the package first).
ROUTER_READY_TIMEOUT_S = 60.0
#: The supervision loop's period.
POLL_S = 0.1
#: Fields of an ``eval`` record that describe the record, not the evaluation.
_EVAL_META = frozenset({"kind", "step", "version", "wall_s"})


class LaunchError(RuntimeError):
    """``bpp launch`` cannot start: a bad router endpoint, a port in use, a failed exec."""


@dataclass(frozen=True)
class ChildSpec:
    """One child process: its role (the log prefix, e.g. ``actor0``) and its full argv."""

    role: str
    argv: tuple[str, ...]


@dataclass(frozen=True)
class LaunchResult:
    """How a launch ended.

    ``reason`` is ``"finished"`` (the learner exited 0), ``"stopped"``
    (SIGINT, SIGTERM, SIGHUP or :meth:`Launcher.stop`), ``"learner failed"``
    or ``"router failed"``. ``steps`` is the largest ``step`` in
    ``metrics.jsonl`` (0 without one); ``final_eval`` the numeric fields of
    its last ``eval`` record (NaN where it has null), or ``None``.
    """

    status: int
    reason: Literal["finished", "stopped", "learner failed", "router failed"]
    steps: int
    final_eval: dict[str, float] | None


# ---- endpoints ------------------------------------------------------------------
def parse_endpoint(endpoint: str) -> tuple[str, int]:
    """``(host, port)`` of a ``tcp/HOST:PORT`` Zenoh endpoint (``tcp/[::1]:7447`` for IPv6).

    Raises :class:`LaunchError` for any other form: ``bpp launch`` runs its
    router on this host over TCP.
    """
    proto, sep, address = endpoint.partition("/")
    host, colon, port_text = address.rpartition(":")
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
    if proto != "tcp" or not sep or not colon or not host or not port_text.isdigit():
        raise LaunchError(
            f"router endpoint {endpoint!r} must look like tcp/HOST:PORT, e.g. {DEFAULT_ROUTER}"
        )
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise LaunchError(f"router endpoint {endpoint!r}: port {port} is not in 1..65535")
    return host, port


def _port_in_use(host: str, port: int) -> bool:
    """Whether a socket listens on ``(host, port)``: binding it fails with EADDRINUSE.

    ``SO_REUSEADDR`` lets the probe bind over connections in TIME_WAIT, which
    a router would not be refused by either.
    """
    try:
        addresses = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except socket.gaierror as err:
        raise LaunchError(f"router host {host!r} does not resolve: {err}") from None
    family, kind, proto, _, address = addresses[0]
    with socket.socket(family, kind, proto) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as err:
            if err.errno == errno.EADDRINUSE:
                return True
            raise LaunchError(f"cannot bind the router address {host}:{port}: {err}") from None
    return False


def check_port_free(endpoint: str) -> None:
    """Raise :class:`LaunchError` naming the port if something already listens on ``endpoint``."""
    host, port = parse_endpoint(endpoint)
    if _port_in_use(host, port):
        raise LaunchError(
            f"port {port} on {host} is already in use (another bpp launch or router?); "
            f"pick another with --router tcp/{host}:{port + 1 if port < 65535 else port - 1}"
        )


def restart_delay(restart: int, first_delay_s: float, cap_s: float = MAX_RESTART_DELAY_S) -> float:
    """Back-off before restart ``restart`` (from 1): ``first_delay_s * 2**(restart-1)``, capped."""
    if restart < 1:
        raise ValueError(f"restart counts from 1, got {restart}")
    return min(cap_s, first_delay_s * 2.0 ** min(restart - 1, 64))


# ---- metrics --------------------------------------------------------------------
class MetricsTail:
    """The JSON-lines records appended to ``path`` since the previous :meth:`read`.

    A missing file reads as no records; a trailing line without its newline
    waits for the next read; a file that shrank (a resumed learner cuts it
    back to its checkpoint, ``--overwrite`` starts it over) is read again from
    the start, and ``truncations`` counts those restarts.
    """

    def __init__(self, path: Path) -> None:
        self.path = path
        self.truncations = 0
        self._offset = 0
        self._partial = b""

    def read(self) -> list[dict[str, Any]]:
        try:
            size = self.path.stat().st_size
        except FileNotFoundError:
            return []
        if size < self._offset:
            self._offset, self._partial = 0, b""
            self.truncations += 1
        if size == self._offset:
            return []
        with self.path.open("rb") as f:
            f.seek(self._offset)
            data = f.read(size - self._offset)
        self._offset += len(data)
        *lines, self._partial = (self._partial + data).split(b"\n")
        records = []
        for line in lines:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict):
                records.append(record)
        return records


def _step(record: Mapping[str, Any]) -> int:
    step = record.get("step")
    return step if isinstance(step, int) else 0


def _final(metrics_path: Path | None) -> tuple[int, dict[str, float] | None]:
    """Largest step and the last eval record's fields, read afresh from the whole file."""
    if metrics_path is None:
        return 0, None
    steps, last_eval = 0, None
    for record in MetricsTail(metrics_path).read():
        steps = max(steps, _step(record))
        if record.get("kind") == "eval":
            last_eval = record
    if last_eval is None:
        return steps, None
    result = {
        k: (math.nan if v is None else float(v))
        for k, v in last_eval.items()
        if k not in _EVAL_META and (v is None or isinstance(v, int | float))
    }
    return steps, result


# ---- children -------------------------------------------------------------------
@dataclass
class _Child:
    """A child process and its supervision state (restarts, back-off, whether it is down)."""

    spec: ChildSpec
    proc: subprocess.Popen[str] | None = None
    reader: threading.Thread | None = None
    restarts: int = 0
    restart_at: float | None = None
    gave_up: bool = False
    status: int | None = None
    swept: bool = False

    @property
    def role(self) -> str:
        return self.spec.role

    def running(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def signal_group(self, sig: signal.Signals) -> None:
        """``sig`` to the child's process group; it leads one (start_new_session), id = its pid."""
        if self.proc is None or self.swept:
            return
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, sig)

    def sweep(self) -> None:
        """SIGKILL whatever is left in the group of a child that has exited; once per process."""
        self.signal_group(signal.SIGKILL)
        self.swept = True


@dataclass
class _Output:
    """Thread-safe line output that keeps the progress bar intact."""

    out: TextIO
    lock: threading.Lock = field(default_factory=threading.Lock)
    broken: bool = False

    def line(self, text: str) -> None:
        with self.lock:
            if self.broken:
                return
            try:
                tqdm.write(text, file=self.out)
                self.out.flush()
            except (OSError, ValueError):  # a closed pipe or terminal: keep supervising
                self.broken = True


class Launcher:
    """Supervises a router, a learner and actors (see the module doc for the policy).

    ``router``, ``learner`` and ``actors`` are started in that order with
    ``env`` (default ``os.environ``) plus ``PYTHONUNBUFFERED=1``.
    ``router_endpoint`` must be free before the start and listening before the
    learner starts. ``metrics_path`` and ``total_steps`` drive the progress
    bar (shown when ``progress``); the bar goes to stderr, lines to ``out``.
    Graces are seconds between SIGTERM and SIGKILL. :meth:`run` blocks until
    the launch ends and returns its :class:`LaunchResult`; :meth:`stop` ends
    it from another thread (SIGINT, SIGTERM and SIGHUP do when :meth:`run`
    runs in the main thread).
    """

    def __init__(
        self,
        router: ChildSpec,
        learner: ChildSpec,
        actors: Sequence[ChildSpec],
        *,
        router_endpoint: str,
        max_restarts: int,
        restart_delay_s: float,
        metrics_path: Path | None = None,
        total_steps: int | None = None,
        progress: bool = False,
        out: TextIO | None = None,
        env: Mapping[str, str] | None = None,
        actor_grace_s: float = 3.0,
        learner_grace_s: float = 8.0,
        router_grace_s: float = 2.5,
        router_ready_s: float = ROUTER_READY_TIMEOUT_S,
        dashboard: ChildSpec | None = None,
        dashboard_grace_s: float = 3.0,
    ) -> None:
        roles = [router.role, learner.role, *(a.role for a in actors)]
        roles += [dashboard.role] if dashboard is not None else []
        if len(set(roles)) != len(roles):
            raise ValueError(f"child roles must be distinct, got {roles}")
        if max_restarts < 0 or restart_delay_s < 0:
            raise ValueError("max_restarts and restart_delay_s must be >= 0")
        self.router_endpoint = router_endpoint
        self.max_restarts = max_restarts
        self.restart_delay_s = restart_delay_s
        self.metrics_path = metrics_path
        self.total_steps = total_steps
        self.progress = progress
        self._output = _Output(out if out is not None else sys.stdout)
        self._env = {**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"}
        self.actor_grace_s = actor_grace_s
        self.learner_grace_s = learner_grace_s
        self.router_grace_s = router_grace_s
        self.router_ready_s = router_ready_s
        self.dashboard_grace_s = dashboard_grace_s
        self._dashboard = _Child(dashboard) if dashboard is not None else None
        self._router = _Child(router)
        self._learner = _Child(learner)
        self._actors = [_Child(a) for a in actors]
        self._stop = threading.Event()
        self._signals = 0
        self._signals_at_shutdown = 0
        self._said_no_actors = False
        self._postfix: dict[str, str] = {}

    # ---- public -----------------------------------------------------------------
    def stop(self) -> None:
        """Ask :meth:`run` to shut down in order (a second call skips the remaining graces)."""
        self._signals += 1
        self._stop.set()

    def run(self) -> LaunchResult:
        """Start everything, supervise until the launch ends, stop everything; see the class doc."""
        check_port_free(self.router_endpoint)
        restore = self._install_signal_handlers()
        try:
            reason = self._supervise()
        finally:
            self._shutdown()
            restore()
        steps, final_eval = _final(self.metrics_path)
        status = 0 if reason in ("finished", "stopped") else 1
        return LaunchResult(status, reason, steps, final_eval)

    # ---- output -----------------------------------------------------------------
    def log(self, message: str) -> None:
        self._output.line(f"[launch] {message}")

    def _relay(self, child: _Child, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        with proc.stdout:
            for line in proc.stdout:
                text = line.rstrip("\n")
                self._output.line(f"[{child.role}] {text}")

    # ---- signals ----------------------------------------------------------------
    def _install_signal_handlers(self) -> Callable[[], None]:
        if threading.current_thread() is not threading.main_thread():
            return lambda: None

        def handler(signum: int, _frame: Any) -> None:
            self.stop()

        signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
        previous = {sig: signal.signal(sig, handler) for sig in signals}

        def restore() -> None:
            for sig, old in previous.items():
                signal.signal(sig, old)

        return restore

    # ---- starting ---------------------------------------------------------------
    def _start(self, child: _Child) -> None:
        try:
            proc = subprocess.Popen(
                child.spec.argv,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.STDOUT,
                text=True,
                errors="replace",
                env=self._env,
                start_new_session=True,
            )
        except OSError as err:
            raise LaunchError(f"cannot start {child.role} ({child.spec.argv[0]}): {err}") from None
        child.proc, child.status, child.restart_at, child.swept = proc, None, None, False
        child.reader = threading.Thread(
            target=self._relay, args=(child, proc), name=f"relay-{child.role}", daemon=True
        )
        child.reader.start()
        self.log(f"started {child.role} (pid {proc.pid})")

    def _wait_router_ready(self) -> bool:
        """Whether the router listens within ``router_ready_s`` (False also when stopped)."""
        host, port = parse_endpoint(self.router_endpoint)
        deadline = time.monotonic() + self.router_ready_s
        while time.monotonic() < deadline and not self._stop.is_set():
            if not self._router.running():
                self._report_router_exit()
                return False
            if _port_in_use(host, port):
                return True
            self._stop.wait(POLL_S)
        if not self._stop.is_set():
            self.log(
                f"router is not listening on {self.router_endpoint} after "
                f"{self.router_ready_s:.0f} s; shutting down"
            )
        return False

    # ---- supervision ------------------------------------------------------------
    def _supervise(self) -> Literal["finished", "stopped", "learner failed", "router failed"]:
        self._start(self._router)
        if not self._wait_router_ready():
            return "stopped" if self._stop.is_set() else "router failed"
        if self._dashboard is not None:  # first, so that it sees the learner's first evaluation
            self._start(self._dashboard)
        self._start(self._learner)
        for actor in self._actors:
            self._start(actor)

        tail = MetricsTail(self.metrics_path) if self.metrics_path is not None else None
        earlier = tail.read() if tail is not None else []  # a resumed run's
        bar = tqdm(
            total=self.total_steps,
            initial=max((_step(r) for r in earlier), default=0),
            unit="step",
            disable=not self.progress or tail is None,
            dynamic_ncols=True,
            mininterval=1.0,
            smoothing=0.05,
        )
        try:
            while True:
                # the learner first: one that finished just before a signal has finished
                assert self._learner.proc is not None
                status = self._learner.proc.poll()
                if status == 0:
                    self.log("learner finished; stopping the actors and the router")
                    return "finished"
                if status is not None:
                    self.log(f"learner exited with status {status}; shutting down")
                    return "learner failed"
                if self._stop.is_set():
                    self.log("stop requested; shutting down")
                    return "stopped"
                if not self._router.running():
                    self._report_router_exit()
                    return "router failed"
                now = time.monotonic()
                for actor in self._actors:
                    self._supervise_actor(actor, now)
                self._check_any_actor()
                self._check_dashboard()
                if tail is not None:
                    self._update_bar(bar, tail)
                self._stop.wait(POLL_S)
        finally:
            bar.close()

    def _report_router_exit(self) -> None:
        assert self._router.proc is not None
        self.log(f"router exited with status {self._router.proc.poll()}; shutting down")

    def _supervise_actor(self, actor: _Child, now: float) -> None:
        if actor.gave_up:
            return
        if actor.restart_at is not None:
            if now >= actor.restart_at:
                actor.restarts += 1
                self._start(actor)
            return
        if actor.proc is None or actor.status is not None:
            return
        status = actor.proc.poll()
        if status is None:
            return
        actor.status = status
        actor.sweep()
        if status == 0:
            self.log(f"{actor.role} exited with status 0; not restarting it")
            actor.gave_up = True
        elif actor.restarts >= self.max_restarts:
            self.log(
                f"{actor.role} exited with status {status}; not restarting it "
                f"({actor.restarts} of actor.max_restarts={self.max_restarts} restarts used)"
            )
            actor.gave_up = True
        else:
            delay = restart_delay(actor.restarts + 1, self.restart_delay_s)
            self.log(
                f"{actor.role} exited with status {status}; restarting in {delay:.1f} s "
                f"(restart {actor.restarts + 1} of {self.max_restarts})"
            )
            actor.restart_at = now + delay

    def _check_dashboard(self) -> None:
        dashboard = self._dashboard
        if dashboard is None or dashboard.proc is None or dashboard.status is not None:
            return
        status = dashboard.proc.poll()
        if status is not None:
            dashboard.status = status
            dashboard.sweep()
            self.log(f"dashboard exited with status {status}; the run goes on unrecorded")

    def _check_any_actor(self) -> None:
        if self._actors and not self._said_no_actors and all(a.gave_up for a in self._actors):
            self._said_no_actors = True
            self.log("no actor is left running; the learner waits for data (Ctrl-C stops)")

    def _update_bar(self, bar: tqdm, tail: MetricsTail) -> None:
        """Steps from the newest records; ``ret``/``eval`` as ``bpp train`` shows them."""
        truncations = tail.truncations
        records = tail.read()
        if tail.truncations != truncations:
            bar.reset(total=self.total_steps)
        if not records:
            return
        step = max(_step(r) for r in records)
        if step > bar.n:
            bar.update(step - bar.n)
        for record in records:
            kind = record.get("kind")
            value = record.get("episode_return_mean" if kind == "train" else "return_mean")
            if kind in ("train", "eval") and isinstance(value, int | float):
                self._postfix["ret" if kind == "train" else "eval"] = f"{value:.3f}"
        bar.set_postfix(self._postfix, refresh=False)

    # ---- shutdown ---------------------------------------------------------------
    def _shutdown(self) -> None:
        """Actors, then the learner, then the router: SIGTERM, wait the grace, SIGKILL."""
        self._signals_at_shutdown = self._signals
        for actor in self._actors:
            actor.restart_at = None
        self._stop_children(self._actors, self.actor_grace_s)
        self._stop_children([self._learner], self.learner_grace_s)
        dashboard = [self._dashboard] if self._dashboard is not None else []
        self._stop_children(dashboard, self.dashboard_grace_s)
        self._stop_children([self._router], self.router_grace_s)
        for child in (*self._actors, self._learner, *dashboard, self._router):
            if child.reader is not None:
                child.reader.join(timeout=1.0)

    def _stop_children(self, children: Sequence[_Child], grace_s: float) -> None:
        running = [c for c in children if c.running()]
        for child in running:
            child.signal_group(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while any(c.running() for c in running) and time.monotonic() < deadline:
            if self._signals > self._signals_at_shutdown:
                break  # Ctrl-C during the shutdown: no more grace
            time.sleep(0.02)
        for child in children:
            if child.proc is None or child.swept:
                continue
            late = child.running()
            child.sweep()
            try:
                status = child.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.log(f"{child.role} (pid {child.proc.pid}) survived SIGKILL")
                continue
            if late:
                self.log(f"{child.role} did not stop within {grace_s:.1f} s; killed")
            elif child in running:
                self.log(f"{child.role} stopped (status {status})")


# ---- from a config ----------------------------------------------------------------
def build_specs(
    config_path: str,
    overrides: Sequence[str],
    *,
    actors: int,
    eval_actor: bool = False,
    router: str = DEFAULT_ROUTER,
    resume: bool = False,
    overwrite: bool = False,
    python: str = sys.executable,
    secure: SecureFiles | None = None,
) -> tuple[ChildSpec, ChildSpec, list[ChildSpec]]:
    """The router, learner and actor commands of a launch (``python -m services.cli ...``).

    Learner and actors get ``--config config_path``, the user's ``overrides``,
    then ``progress=false`` (the launcher draws the bar) and a client
    transport to ``router``; ``--resume`` and ``--overwrite`` go to the learner only. Actors
    have indices ``0..actors-1``; with ``eval_actor`` one more, ``--eval``,
    at index ``actors``, with role ``eval``. With ``secure`` (:mod:`services.secure`)
    every link is TLS on ``router``'s host and port, the router checks passwords and
    its access control, and each child gets its role's Zenoh config and password file.
    """
    if actors < 1:
        raise LaunchError(f"--actors must be at least 1, got {actors}")
    if resume and overwrite:
        raise LaunchError("--resume and --overwrite exclude each other")
    endpoint = _client_endpoint(router, secure)
    cli = (python, "-m", "services.cli")
    common = _client_arguments(config_path, overrides, endpoint)
    router_argv: tuple[str, ...] = (*cli, "router", "--listen", endpoint)
    if secure is not None:
        router_argv += ("--zenoh-config", str(secure.router_config))
    router_spec = ChildSpec("router", router_argv)
    learner_common = (*common, *_credentials(secure, "learner"))
    actor_common = (*common, *_credentials(secure, "actor"))
    mode = ("--resume",) if resume else ("--overwrite",) if overwrite else ()
    # An eval actor takes over the periodic evaluations (the learner keeps the final one).
    periodic = ("--set", "learner.evaluate=false") if eval_actor else ()
    learner_spec = ChildSpec("learner", (*cli, "learner", *learner_common, *periodic, *mode))
    actor_specs = [
        ChildSpec(f"actor{i}", (*cli, "actor", *actor_common, "--index", str(i)))
        for i in range(actors)
    ]
    if eval_actor:
        actor_specs.append(
            ChildSpec("eval", (*cli, "actor", *actor_common, "--index", str(actors), "--eval"))
        )
    return router_spec, learner_spec, actor_specs


def _client_endpoint(router: str, secure: SecureFiles | None) -> str:
    """Where the children connect: ``router``, over TLS on its host and port when secure."""
    parse_endpoint(router)
    return router if secure is None else "tls/" + router.partition("/")[2]


def _client_arguments(config_path: str, overrides: Sequence[str], endpoint: str) -> tuple[str, ...]:
    """``--config`` and the ``--set`` items every child but the router gets."""
    sets: list[str] = []
    for item in (
        *overrides,
        "progress=false",
        "transport.mode=client",
        f"transport.connect={json.dumps([endpoint])}",
    ):
        sets += ["--set", item]
    return ("--config", config_path, *sets)


def dashboard_spec(
    config_path: str,
    overrides: Sequence[str],
    recording: Path,
    *,
    router: str = DEFAULT_ROUTER,
    python: str = sys.executable,
    secure: SecureFiles | None = None,
) -> ChildSpec:
    """The ``bpp dashboard --save recording`` child of a launch, a client of ``router`` like
    the learner and actors (with the dashboard role's credentials when ``secure``)."""
    common = _client_arguments(config_path, overrides, _client_endpoint(router, secure))
    argv = (python, "-m", "services.cli", "dashboard", *common, *_credentials(secure, "dashboard"))
    return ChildSpec("dashboard", (*argv, "--save", str(recording)))


def recording_path(run_dir: Path, resume: bool) -> Path:
    """A launch's recording: ``run_dir/dashboard.rrd`` for a new run; for a resume the first
    ``dashboard-<k>.rrd`` (k >= 1) not yet there, so that no recording is overwritten (a resumed
    ``bpp train`` names its own by incarnation)."""
    if not resume:
        return run_dir / "dashboard.rrd"
    k = 1
    while (run_dir / f"dashboard-{k}.rrd").exists():
        k += 1
    return run_dir / f"dashboard-{k}.rrd"


def _prepare_recording(run_dir: Path, resume: bool, overwrite: bool) -> Path:
    """The recording path of a launch, after the run directory checks the learner makes.

    The dashboard starts before the learner, so they are made here first: a new run must
    not truncate the recording of a run already in ``run_dir``, and ``overwrite`` empties
    ``run_dir`` here, since the learner would delete the recording just begun.
    """
    has_checkpoint = (run_dir / "checkpoints" / "latest").is_file()
    if resume and not has_checkpoint:
        raise LaunchError(f"--resume: no checkpoint in {run_dir}")
    if not resume and (has_checkpoint or (run_dir / "metrics.jsonl").exists()):
        if not overwrite:
            raise LaunchError(
                f"run directory {run_dir} already holds a run; pass --resume to continue it, "
                "--overwrite to start it over, or --set run_id=<new name>"
            )
        shutil.rmtree(run_dir)
    return recording_path(run_dir, resume)


def _credentials(secure: SecureFiles | None, role: str) -> tuple[str, ...]:
    """``--set`` items that give a child ``role``'s Zenoh config and credentials file."""
    if secure is None:
        return ()
    config, credentials = secure.client_config(role), secure.credentials_file(role)
    return (
        "--set", f"transport.zenoh_config={json.dumps(str(config))}",
        "--set", f"transport.credentials_file={json.dumps(str(credentials))}",
    )  # fmt: skip


def secure_directory(config: RunConfig) -> Path:
    """Where ``bpp launch --secure`` writes a run's certificates and passwords:
    ``output_dir/.secure/<run_id>``, outside the run directory, which ``--overwrite`` empties
    while the services still read these files."""
    return config.output_dir / ".secure" / config.run_id


def launch(
    config: RunConfig,
    config_path: str,
    overrides: Sequence[str],
    *,
    actors: int,
    eval_actor: bool = False,
    router: str = DEFAULT_ROUTER,
    resume: bool = False,
    overwrite: bool = False,
    secure: bool = False,
    cert_lifetime: datetime.timedelta = DEFAULT_LIFETIME,
) -> LaunchResult:
    """Run ``config`` as a router, a learner and ``actors`` actors; see :class:`Launcher`.

    ``secure``: first make a new CA, router certificate, passwords and access control for
    the run in :func:`secure_directory` (:func:`services.secure.write_secrets`), with
    certificates valid for ``cert_lifetime``, and run every link over TLS with them (see
    :func:`build_specs`).

    ``config`` is the config the children will load from ``config_path`` and
    ``overrides`` (the same environment too); it supplies the restart policy
    (``actor.max_restarts``, ``actor.restart_delay_s``), the metrics file
    (``run_dir / "metrics.jsonl"``), ``total_steps`` and ``progress``. For PPO
    without ``ppo.rollout_samples`` the rollout is one segment from each
    actor, ``actors * n_steps * num_envs`` samples, as SB3 with all their envs.
    """
    overrides = list(overrides)
    if config.algo == "ppo" and config.ppo.rollout_samples is None:
        per_actor = config.ppo.n_steps * config.env.num_envs
        overrides.append(f"ppo.rollout_samples={actors * per_actor}")
    files = None
    if secure:
        host, _ = parse_endpoint(router)
        hosts = list(dict.fromkeys((host, "localhost", "127.0.0.1")))
        files = write_secrets(secure_directory(config), config.run_id, hosts, cert_lifetime)
    dashboard = None
    if config.dashboard.record:
        recording = _prepare_recording(config.run_dir, resume, overwrite)
        overwrite = False  # done: the learner must not delete the recording begun before it
        dashboard = dashboard_spec(config_path, overrides, recording, router=router, secure=files)
    router_spec, learner_spec, actor_specs = build_specs(
        config_path,
        overrides,
        actors=actors,
        eval_actor=eval_actor,
        router=router,
        resume=resume,
        overwrite=overwrite,
        secure=files,
    )
    launcher = Launcher(
        router_spec,
        learner_spec,
        actor_specs,
        router_endpoint=router,
        max_restarts=config.actor.max_restarts,
        restart_delay_s=config.actor.restart_delay_s,
        metrics_path=config.run_dir / "metrics.jsonl",
        total_steps=config.total_steps,
        progress=config.progress,
        dashboard=dashboard,
    )
    if files is not None:
        launcher.log(
            f"TLS, passwords and access control of this run in {files.directory}; a dashboard "
            f"connects with transport.zenoh_config={files.client_config('dashboard')} and "
            f"transport.credentials_file={files.credentials_file('dashboard')}"
        )
    return launcher.run()
