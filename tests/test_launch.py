"""bpp launch: supervision of fake router/learner/actor processes (services.launch).

The children here are small scripts (``FAKE``) that record what happens to
them in an events file, one appended line per event, so the tests can check
who started, who got SIGTERM and in what order. Every run is bounded: the
in-process launcher runs in a thread joined with a timeout, the launcher
subprocess under ``communicate(timeout=...)``, and every fake exits by itself
after 40 s; whatever a test leaves running is killed by pid in its teardown.
"""

from __future__ import annotations

import io
import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from services.cli import main
from services.launch import (
    MAX_RESTART_DELAY_S,
    ChildSpec,
    Launcher,
    LaunchError,
    LaunchResult,
    MetricsTail,
    _prepare_recording,
    build_specs,
    dashboard_spec,
    parse_endpoint,
    recording_path,
    restart_delay,
)

REPO = Path(__file__).resolve().parents[1]

FAKE = r"""
import json, os, signal, socket, subprocess, sys, time

role, events, mode, args = sys.argv[1], sys.argv[2], sys.argv[3], sys.argv[4:]
stubborn = mode.startswith("stubborn-")  # ignores SIGTERM
mode = mode.removeprefix("stubborn-")


def event(*words):
    fd = os.open(events, os.O_WRONLY | os.O_APPEND | os.O_CREAT)
    os.write(fd, (" ".join(str(w) for w in words) + "\n").encode())
    os.close(fd)


def lines(kind, who):
    with open(events) as f:
        return [l for l in f.read().splitlines() if l.split()[:2] == [kind, who]]


def on_term(signum, frame):
    if mode == "learner-wait":
        time.sleep(0.3)  # writes its checkpoint
    event("term", role, time.monotonic())
    sys.exit(0)


signal.signal(signal.SIGTERM, signal.SIG_IGN if stubborn else on_term)
event("start", role, os.getpid(), time.monotonic())
print(f"{role} says hello")
print(f"{role} warns on stderr", file=sys.stderr)
if mode == "router":
    server = socket.socket()
    server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    server.bind(("127.0.0.1", int(args[0])))
    server.listen()
    if len(args) > 1:
        time.sleep(float(args[1]))
        sys.exit(5)
elif mode == "exit":
    time.sleep(float(args[1]))
    sys.exit(int(args[0]))
elif mode == "crash-with-grandchild":
    grandchild = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(40)"])
    event("grandchild", role, grandchild.pid)
    sys.exit(1)
elif mode == "learner-metrics":
    with open(args[0], "a") as f:
        for record in (
            {"kind": "train", "step": 500, "episode_return_mean": -3.0},
            {"kind": "eval", "step": 1000, "version": 7, "return_mean": -2.5, "success": None,
             "wall_s": 1.0},
            {"kind": "train", "step": 1000, "episode_return_mean": -2.0},
        ):
            f.write(json.dumps(record) + "\n")
    time.sleep(float(args[1]))
    sys.exit(0)
elif mode == "learner-after":
    # exit 0 once `args[0]` has started `args[1]` times, plus `args[2]` seconds
    while len(lines("start", args[0])) < int(args[1]):
        time.sleep(0.02)
    time.sleep(float(args[2]))
    sys.exit(0)
end = time.monotonic() + 40
while time.monotonic() < end:
    time.sleep(0.05)
sys.exit(7)
"""


# ---- helpers ------------------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs (a zombie does not)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


class Fakes:
    """Builds ChildSpecs of the fake script and reads back its events file."""

    def __init__(self, tmp: Path) -> None:
        self.script = tmp / "fake_child.py"
        self.script.write_text(FAKE)
        self.events = tmp / "events.txt"
        self.port = _free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"

    def spec(self, role: str, mode: str, *args: object) -> ChildSpec:
        argv = (sys.executable, str(self.script), role, str(self.events), mode)
        return ChildSpec(role, (*argv, *(str(a) for a in args)))

    def router(self, *args: object) -> ChildSpec:
        return self.spec("router", "router", self.port, *args)

    def lines(self) -> list[list[str]]:
        if not self.events.exists():
            return []
        return [line.split() for line in self.events.read_text().splitlines()]

    def of(self, kind: str) -> list[list[str]]:
        return [words for words in self.lines() if words[0] == kind]

    def pids(self) -> list[int]:
        return [int(w[2]) for w in self.lines() if w[0] in ("start", "grandchild")]

    def kill_leftovers(self) -> None:
        for pid in self.pids():
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.fixture
def fakes(tmp_path: Path):
    f = Fakes(tmp_path)
    try:
        yield f
    finally:
        f.kill_leftovers()


def _run_bounded(launcher: Launcher, timeout: float = 25.0) -> LaunchResult:
    """``launcher.run()`` in a thread; fails (after stopping it) if it takes over ``timeout``."""
    outcome: list[object] = []

    def target() -> None:
        try:
            outcome.append(launcher.run())
        except BaseException as err:
            outcome.append(err)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        launcher.stop()
        launcher.stop()
        thread.join(15.0)
        pytest.fail(f"the launcher ran past {timeout} s")
    if isinstance(outcome[0], BaseException):
        raise outcome[0]
    assert isinstance(outcome[0], LaunchResult)
    return outcome[0]


def _launcher(fakes: Fakes, learner: ChildSpec, actors: list[ChildSpec], **kw) -> Launcher:
    kw.setdefault("max_restarts", 0)
    kw.setdefault("restart_delay_s", 0.0)
    return Launcher(fakes.router(), learner, actors, router_endpoint=fakes.endpoint, **kw)


# ---- pure functions -------------------------------------------------------------------
def test_parse_endpoint():
    assert parse_endpoint("tcp/127.0.0.1:7447") == ("127.0.0.1", 7447)
    assert parse_endpoint("tcp/localhost:9000") == ("localhost", 9000)
    assert parse_endpoint("tcp/[::1]:7447") == ("::1", 7447)
    for bad in ("udp/127.0.0.1:7447", "127.0.0.1:7447", "tcp/127.0.0.1", "tcp/:7447", "tcp/h:0"):
        with pytest.raises(LaunchError, match="endpoint"):
            parse_endpoint(bad)


def test_restart_delay_doubles_up_to_the_cap():
    assert [restart_delay(k, 1.0) for k in (1, 2, 3, 4)] == [1.0, 2.0, 4.0, 8.0]
    assert restart_delay(7, 1.0) == MAX_RESTART_DELAY_S == 60.0
    assert restart_delay(10_000, 0.5) == 60.0
    assert restart_delay(3, 0.0) == 0.0
    with pytest.raises(ValueError, match="from 1"):
        restart_delay(0, 1.0)


def test_metrics_tail_reads_appended_records(tmp_path: Path):
    path = tmp_path / "metrics.jsonl"
    tail = MetricsTail(path)
    assert tail.read() == []  # no file yet
    path.write_text('{"kind": "train", "step": 1}\n{"kind": "ev')
    assert tail.read() == [{"kind": "train", "step": 1}]  # the partial line waits
    with path.open("a") as f:
        f.write('al", "step": 2}\n')
    assert tail.read() == [{"kind": "eval", "step": 2}]
    assert tail.read() == []
    assert tail.truncations == 0
    path.write_text('{"kind": "train", "step": 0}\n')  # cut back (a resumed learner)
    assert tail.read() == [{"kind": "train", "step": 0}]
    assert tail.truncations == 1


def test_build_specs_passes_config_transport_and_roles():
    router, learner, actors = build_specs(
        "c.yaml",
        ["seed=3"],
        actors=2,
        eval_actor=True,
        router="tcp/127.0.0.1:9001",
        resume=True,
        python="py",
    )
    assert router == ChildSpec(
        "router", ("py", "-m", "services.cli", "router", "--listen", "tcp/127.0.0.1:9001")
    )
    sets = (
        "--set",
        "seed=3",
        "--set",
        "progress=false",
        "--set",
        "transport.mode=client",
        "--set",
        'transport.connect=["tcp/127.0.0.1:9001"]',
    )
    common = ("py", "-m", "services.cli")
    # With an eval actor, the learner leaves the periodic evaluations to it.
    periodic = ("--set", "learner.evaluate=false")
    assert learner == ChildSpec(
        "learner", (*common, "learner", "--config", "c.yaml", *sets, *periodic, "--resume")
    )
    assert [a.role for a in actors] == ["actor0", "actor1", "eval"]
    assert actors[1].argv == (*common, "actor", "--config", "c.yaml", *sets, "--index", "1")
    assert actors[2].argv[-3:] == ("--index", "2", "--eval")
    assert all("--resume" not in a.argv for a in actors)
    _, learner, plain = build_specs("c.yaml", [], actors=1, overwrite=True)
    assert learner.argv[-1] == "--overwrite"
    assert [a.role for a in plain] == ["actor0"]
    assert all("--overwrite" not in a.argv for a in plain)
    with pytest.raises(LaunchError, match="--actors"):
        build_specs("c.yaml", [], actors=0)


def test_the_recording_of_a_launch_never_replaces_another(tmp_path):
    run_dir = tmp_path / "run"
    assert recording_path(run_dir, resume=False) == run_dir / "dashboard.rrd"
    assert _prepare_recording(run_dir, resume=False, overwrite=False) == run_dir / "dashboard.rrd"
    with pytest.raises(LaunchError, match="--resume: no checkpoint"):
        _prepare_recording(run_dir, resume=True, overwrite=False)
    (run_dir / "checkpoints").mkdir(parents=True)
    (run_dir / "checkpoints" / "latest").write_text("step_000000000001\n")
    (run_dir / "dashboard.rrd").write_bytes(b"the first leg")
    # a new run in a run's directory would truncate its recording: refused before any start
    with pytest.raises(LaunchError, match="already holds a run"):
        _prepare_recording(run_dir, resume=False, overwrite=False)
    assert _prepare_recording(run_dir, resume=True, overwrite=False) == run_dir / "dashboard-1.rrd"
    (run_dir / "dashboard-1.rrd").write_bytes(b"the second leg")
    assert recording_path(run_dir, resume=True) == run_dir / "dashboard-2.rrd"
    # --overwrite empties the directory here, before the dashboard starts writing into it
    assert _prepare_recording(run_dir, resume=False, overwrite=True) == run_dir / "dashboard.rrd"
    assert not run_dir.exists()


def test_dashboard_spec_saves_the_recording_as_a_client_of_the_router(tmp_path):
    spec = dashboard_spec(
        "c.yaml", ["seed=3"], tmp_path / "r.rrd", router="tcp/127.0.0.1:9001", python="py"
    )
    assert spec.role == "dashboard"
    assert spec.argv[:6] == ("py", "-m", "services.cli", "dashboard", "--config", "c.yaml")
    assert 'transport.connect=["tcp/127.0.0.1:9001"]' in spec.argv
    assert spec.argv[-2:] == ("--save", str(tmp_path / "r.rrd"))


# ---- supervision ----------------------------------------------------------------------
def test_the_dashboard_starts_before_the_learner_and_stops_after_it(fakes: Fakes):
    out = io.StringIO()
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "exit", 0, 1.0),
        [fakes.spec("actor0", "wait")],
        dashboard=fakes.spec("dashboard", "wait"),
        out=out,
    )
    result = _run_bounded(launcher)
    assert (result.status, result.reason) == (0, "finished")
    log = out.getvalue().splitlines()
    started = [line.split()[2] for line in log if line.startswith("[launch] started ")]
    assert started == ["router", "dashboard", "learner", "actor0"]  # sees the first evaluation
    assert [w[1] for w in fakes.of("term")] == ["actor0", "dashboard", "router"]
    assert "[launch] dashboard stopped (status 0)" in out.getvalue()
    assert not any(_alive(pid) for pid in fakes.pids())


def test_a_failed_dashboard_is_reported_and_the_run_goes_on(fakes: Fakes):
    out = io.StringIO()
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "exit", 0, 1.5),
        [fakes.spec("actor0", "wait")],
        dashboard=fakes.spec("dashboard", "exit", 2, 0.0),
        out=out,
    )
    result = _run_bounded(launcher)
    assert (result.status, result.reason) == (0, "finished")
    assert "[launch] dashboard exited with status 2; the run goes on unrecorded" in out.getvalue()
    assert len([w for w in fakes.of("start") if w[1] == "dashboard"]) == 1  # not restarted


# ---- supervision ----------------------------------------------------------------------
def test_learner_exit_0_ends_the_run_in_order_and_lines_are_prefixed(fakes: Fakes, tmp_path):
    metrics = tmp_path / "metrics.jsonl"
    out = io.StringIO()
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "learner-metrics", metrics, 1.5),
        [fakes.spec("actor0", "wait"), fakes.spec("actor1", "wait")],
        metrics_path=metrics,
        total_steps=1000,
        out=out,
    )
    start = time.monotonic()
    result = _run_bounded(launcher)
    assert time.monotonic() - start < 15
    assert (result.status, result.reason, result.steps) == (0, "finished", 1000)
    # the last eval record's own fields; NaN (null in JSON) stays NaN
    assert result.final_eval is not None
    assert sorted(result.final_eval) == ["return_mean", "success"]
    assert result.final_eval["return_mean"] == -2.5
    assert math.isnan(result.final_eval["success"])
    log = out.getvalue().splitlines()
    for role in ("router", "learner", "actor0", "actor1"):
        assert f"[{role}] {role} says hello" in log
        assert f"[{role}] {role} warns on stderr" in log
    assert "[launch] learner finished; stopping the actors and the router" in log
    # started router, learner, actors; then SIGTERM to the actors, then the router
    started = [line.split()[2] for line in log if line.startswith("[launch] started ")]
    assert started == ["router", "learner", "actor0", "actor1"]
    assert [w[1] for w in fakes.of("term")][-1] == "router"
    assert sorted(w[1] for w in fakes.of("term")) == ["actor0", "actor1", "router"]
    assert not any(_alive(pid) for pid in fakes.pids())


def test_crashed_actor_restarts_with_backoff_until_the_cap(fakes: Fakes):
    out = io.StringIO()
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "learner-after", "actor1", 3, 1.0),
        [fakes.spec("actor0", "exit", 0, 0.0), fakes.spec("actor1", "crash-with-grandchild")],
        max_restarts=2,
        restart_delay_s=0.3,
        out=out,
    )
    result = _run_bounded(launcher)
    assert (result.status, result.reason) == (0, "finished")
    starts = [float(w[3]) for w in fakes.of("start") if w[1] == "actor1"]
    assert len(starts) == 3  # the first run and max_restarts=2 restarts, no more
    gaps = [b - a for a, b in itertools.pairwise(starts)]
    assert 0.3 <= gaps[0] < 0.3 + 2.0
    assert 0.6 <= gaps[1] < 0.6 + 2.0  # doubled
    log = out.getvalue()
    assert "[launch] actor1 exited with status 1; restarting in 0.3 s (restart 1 of 2)" in log
    assert "[launch] actor1 exited with status 1; restarting in 0.6 s (restart 2 of 2)" in log
    assert "actor1 exited with status 1; not restarting it (2 of actor.max_restarts=2" in log
    # an actor that exits 0 stays down
    assert [w[1] for w in fakes.of("start")].count("actor0") == 1
    assert "[launch] actor0 exited with status 0; not restarting it" in log
    # each crashed actor's leftover child was killed with its process group
    grandchildren = [int(w[2]) for w in fakes.of("grandchild")]
    assert len(grandchildren) == 3
    assert not any(_alive(pid) for pid in fakes.pids())


def test_actor_killed_by_a_signal_is_restarted(fakes: Fakes):
    out = io.StringIO()
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "learner-after", "actor0", 2, 0.3),
        [fakes.spec("actor0", "wait")],
        max_restarts=5,
        restart_delay_s=0.1,
        out=out,
    )
    thread = threading.Thread(target=lambda: _run_bounded(launcher), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not fakes.of("start")[2:] and time.monotonic() < deadline:
        time.sleep(0.05)
    first_actor = next(int(w[2]) for w in fakes.of("start") if w[1] == "actor0")
    os.kill(first_actor, signal.SIGKILL)
    thread.join(25)
    assert not thread.is_alive()
    assert "[launch] actor0 exited with status -9; restarting in 0.1 s (restart 1 of 5)" in (
        out.getvalue()
    )
    assert [w[1] for w in fakes.of("start")].count("actor0") == 2


def test_learner_crash_stops_everything_and_fails(fakes: Fakes):
    out = io.StringIO()
    launcher = _launcher(
        fakes, fakes.spec("learner", "exit", 3, 0.5), [fakes.spec("actor0", "wait")], out=out
    )
    result = _run_bounded(launcher)
    assert (result.status, result.reason) == (1, "learner failed")
    assert "[launch] learner exited with status 3; shutting down" in out.getvalue()
    assert [w[1] for w in fakes.of("term")] == ["actor0", "router"]
    assert not any(_alive(pid) for pid in fakes.pids())


def test_router_crash_stops_everything_and_fails(fakes: Fakes):
    out = io.StringIO()
    launcher = Launcher(
        fakes.router(1.0),
        fakes.spec("learner", "learner-wait"),
        [fakes.spec("actor0", "wait")],
        router_endpoint=fakes.endpoint,
        max_restarts=0,
        restart_delay_s=0.0,
        out=out,
    )
    result = _run_bounded(launcher)
    assert (result.status, result.reason) == (1, "router failed")
    assert "[launch] router exited with status 5; shutting down" in out.getvalue()
    assert [w[1] for w in fakes.of("term")] == ["actor0", "learner"]


def test_a_second_stop_skips_the_grace(fakes: Fakes):
    launcher = _launcher(
        fakes,
        fakes.spec("learner", "learner-wait"),
        [fakes.spec("actor0", "stubborn-wait")],
        actor_grace_s=20.0,
        out=io.StringIO(),
    )
    thread = threading.Thread(target=lambda: _run_bounded(launcher), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while len(fakes.of("start")) < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    launcher.stop()
    time.sleep(0.5)
    start = time.monotonic()
    launcher.stop()
    thread.join(25)
    assert not thread.is_alive()
    assert time.monotonic() - start < 5  # not the 20 s grace
    assert "actor0" not in [w[1] for w in fakes.of("term")]
    assert not any(_alive(pid) for pid in fakes.pids())


def test_shutdown_of_children_that_ignore_sigterm_takes_under_15_s(fakes: Fakes):
    out = io.StringIO()
    launcher = Launcher(
        fakes.spec("router", "stubborn-router", fakes.port),
        fakes.spec("learner", "stubborn-wait"),
        [fakes.spec("actor0", "stubborn-wait"), fakes.spec("actor1", "stubborn-wait")],
        router_endpoint=fakes.endpoint,
        max_restarts=0,
        restart_delay_s=0.0,
        out=out,
    )
    thread = threading.Thread(target=lambda: _run_bounded(launcher), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while len(fakes.of("start")) < 4 and time.monotonic() < deadline:
        time.sleep(0.05)
    start = time.monotonic()
    launcher.stop()
    thread.join(25)
    elapsed = time.monotonic() - start
    assert not thread.is_alive()
    # each waited its whole grace (3 + 8 + 2.5 s) and was killed
    assert 13.5 <= elapsed < 15
    log = out.getvalue()
    for role, grace in (("actor0", 3), ("actor1", 3), ("learner", 8), ("router", 2.5)):
        assert f"[launch] {role} did not stop within {grace:.1f} s; killed" in log
    assert not any(_alive(pid) for pid in fakes.pids())


LAUNCHER = r"""
import sys
from services.launch import ChildSpec, Launcher

fake, events, port = sys.argv[1:4]


def spec(role, mode, *args):
    return ChildSpec(role, (sys.executable, fake, role, events, mode, *args))


launcher = Launcher(
    spec("router", "router", port),
    spec("learner", "learner-wait"),
    [spec("actor0", "wait"), spec("actor1", "stubborn-wait")],
    router_endpoint=f"tcp/127.0.0.1:{port}",
    max_restarts=0,
    restart_delay_s=0.0,
)
sys.exit(launcher.run().status)
"""


@pytest.mark.parametrize(
    "sig", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP], ids=["SIGTERM", "SIGINT", "SIGHUP"]
)
def test_signal_to_the_launcher_shuts_down_in_order(fakes: Fakes, tmp_path: Path, sig):
    script = tmp_path / "launcher.py"
    script.write_text(LAUNCHER)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen(
        [sys.executable, str(script), str(fakes.script), str(fakes.events), str(fakes.port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + 25
        while len(fakes.of("start")) < 4 and time.monotonic() < deadline:
            assert proc.poll() is None, proc.communicate()[0]
            time.sleep(0.05)
        assert len(fakes.of("start")) == 4
        start = time.monotonic()
        os.kill(proc.pid, sig)
        output, _ = proc.communicate(timeout=20)
        elapsed = time.monotonic() - start
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 0, output
    assert elapsed < 15, output
    # actor0 first (actor1 ignores SIGTERM and is killed after the grace), then learner, router
    assert [w[1] for w in fakes.of("term")] == ["actor0", "learner", "router"], output
    assert "[launch] actor1 did not stop within 3.0 s; killed" in output
    assert "[launch] stop requested; shutting down" in output
    assert not any(_alive(pid) for pid in fakes.pids())
    with socket.socket() as s:  # the router's port is free again
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", fakes.port))


# ---- refusals -------------------------------------------------------------------------
def test_port_in_use_is_refused_before_anything_starts(fakes: Fakes, capsys):
    with socket.socket() as busy:
        busy.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        busy.bind(("127.0.0.1", fakes.port))
        busy.listen()
        launcher = _launcher(fakes, fakes.spec("learner", "wait"), [fakes.spec("actor0", "wait")])
        with pytest.raises(LaunchError, match=f"port {fakes.port} .* in use") as err:
            launcher.run()
        assert f"--router tcp/127.0.0.1:{fakes.port + 1}" in str(err.value)
        assert fakes.lines() == []  # nothing was started
        config = str(REPO / "configs" / "wahba_sac_bpp.yaml")
        status = main(["launch", "--config", config, "--router", fakes.endpoint])
    assert status == 2
    message = capsys.readouterr().err
    assert message.startswith("bpp: error: port ")
    assert "--router tcp/127.0.0.1:" in message


def test_cli_refuses_a_bad_config_and_bad_router(capsys, tmp_path):
    config = str(REPO / "configs" / "wahba_sac_bpp.yaml")
    assert main(["launch", "--config", config, "--set", "actor.max_restarts=-1"]) == 2
    assert "actor.max_restarts" in capsys.readouterr().err
    assert main(["launch", "--config", config, "--router", "udp/127.0.0.1:7447"]) == 2
    assert "tcp/HOST:PORT" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["launch", "--config", config, "--actors", "0"])
    assert "at least 1" in capsys.readouterr().err
