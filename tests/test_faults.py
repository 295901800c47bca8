"""The service under faults: each fault injected, recovery measured and bounded in time.

In-process tests cover the mechanisms (an env that raises, an absent learner,
a failed checkpoint write, the books across a resume). The real-process tests
(loopback, a free port, every process ended by its process group) inject the
faults into running services: kill -9 of an actor under ``bpp launch``, kill
-9 and SIGTERM of the learner, a restarted router, actors that start 10 s
before their learner, an env that raises, and a checkpoint directory that
cannot be written. Each prints what it measured (``pytest -s`` shows it).
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from service_procs import (
    ROOT,
    MetricsWatch,
    read_only,
    rss_mb,
    wait_for,
    write_config,
)
from tiny_config import tiny_config

from envs.faults import FaultyEnv, InjectedFaultError
from envs.wahba import WahbaEnv
from services.actor import Actor
from services.actor_service import ActorService
from services.checkpoint import latest_checkpoint, load_checkpoint, save_checkpoint
from services.learner_service import LearnerService
from services.messages import to_flat
from services.rollout import MAX_CONSECUTIVE_ENV_FAILURES, EnvFailureError
from services.transport import InProcessHub, InProcessTransport


def small_config(tmp_path: Path, **top):
    return tiny_config(tmp_path, "faults", 3, log_every=8, **top)


# ---- in process: the mechanisms -------------------------------------------------------------
@pytest.mark.parametrize("num_envs", [1, 3], ids=["gym-env", "wahba-batch"])
def test_a_failing_env_is_rebuilt_its_batch_dropped_and_counted(tmp_path, num_envs):
    fault_at = 6  # the 2nd step of the 2nd batch of 4, in every env built
    cfg = small_config(tmp_path, env={"num_envs": num_envs, "fault_at_step": fault_at})
    actor = Actor(cfg, 0, random_steps=10**9)
    first = actor.group.envs[0]
    assert isinstance(first, FaultyEnv)
    batches = [actor.collect(4) for _ in range(3)]
    E = actor.n_envs
    # Batch 2 and 3 each hit a failure at their 2nd step: 1 step of E transitions dropped.
    assert actor.group.failures == 2
    assert actor.steps_dropped == 2 * E and actor.steps == 3 * 4 * E
    assert actor.group.envs[0] is not first and actor.group.envs[0].calls == 4
    for batch in batches:
        assert batch.obs.shape[:2] == (4, E) and np.isfinite(batch.reward).all()
        # Wahba episodes last one step: every step of a delivered batch ended E episodes.
        assert batch.episode_return.shape == (4 * E,)


def test_an_env_that_fails_every_time_ends_the_actor_and_a_given_env_is_not_rebuilt(tmp_path):
    cfg = small_config(tmp_path, env={"num_envs": 1, "fault_at_step": 1})
    actor = Actor(cfg, 0, random_steps=10**9)
    with pytest.raises(EnvFailureError):
        actor.collect(2)
    assert actor.group.failures == MAX_CONSECUTIVE_ENV_FAILURES
    # Envs handed in (tests, benchmarks) have no recipe: their error propagates as it is.
    given = Actor(cfg, 0, random_steps=10**9, envs=[FaultyEnv(WahbaEnv(cfg.env.wahba), 1)])
    with pytest.raises(InjectedFaultError):
        given.collect(1)


def test_an_actor_drops_and_counts_batches_while_no_learner_lives(tmp_path):
    cfg = small_config(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    actor.actor.load_weights(to_flat(actor.actor.policy.state_dict(), 0))
    seen: list[bytes] = []
    InProcessTransport(cfg.run_id, hub).subscribe("transitions", lambda _s, p: seen.append(p))
    learner = InProcessTransport(cfg.run_id, hub)
    learner.declare_alive("learner", "learner0")
    actor.step()
    learner.close()  # its token goes: the learner is gone
    actor.step()
    actor.step()
    assert len(seen) == 1 and actor.seq == 3
    assert actor.metrics()["dropped/no_learner"] == 2
    InProcessTransport(cfg.run_id, hub).declare_alive("learner", "learner1")
    actor.step()
    assert len(seen) == 2 and actor.metrics()["dropped/no_learner"] == 2


def test_a_resumed_learner_counts_what_its_predecessor_lost_as_gaps(tmp_path):
    cfg = small_config(tmp_path)
    hub = InProcessHub()
    actor = ActorService(cfg, InProcessTransport(cfg.run_id, hub), 0, threaded_outbox=False)
    spaces = (actor.actor.obs_shape, actor.actor.action_space)
    first = LearnerService(cfg, InProcessTransport(cfg.run_id, hub), spaces=spaces)
    for _ in range(3):
        actor.step()
    first.drain()
    actor.step()  # seq 3: received, still queued at the checkpoint, so lost with the learner
    first.checkpoint()
    for _ in range(3):  # seq 4..6: taken in by a learner that dies before its next checkpoint
        actor.step()
    first.transport.close()
    second = LearnerService(cfg, InProcessTransport(cfg.run_id, hub), spaces=spaces, resume=True)
    batch = actor.step()  # seq 7
    m = second.metrics()
    assert batch.seq == 7 and second.incarnation == 1
    assert m["dropped/queue"] == 1  # seq 3
    assert m["lost/gaps"] == 3 and m["lost/gaps/actor0"] == 3  # seq 4..6
    assert m["received/actor0"] == 5 and m["next_seq/actor0"] == 8  # 0..3 restored, and 7


def test_a_checkpoint_of_the_same_step_replaces_it_and_latest_always_names_a_whole_one(
    tmp_path, monkeypatch
):
    """A SIGTERM checkpoint at the step of the periodic one: a crash while the old directory
    is removed (here rmtree raises) leaves ``latest`` naming the new, complete copy, and the
    next save promotes it instead of deleting it."""
    import shutil

    import torch

    import services.checkpoint as checkpoint

    save_checkpoint(tmp_path, 5, {"w": torch.zeros(3)}, {"n": 1})
    real_rmtree = shutil.rmtree

    def crash(path, *args, **kwargs):
        if Path(path).name == "step_000000000005":
            raise KeyboardInterrupt("killed mid-swap")
        real_rmtree(path, *args, **kwargs)

    monkeypatch.setattr(checkpoint.shutil, "rmtree", crash)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(tmp_path, 5, {"w": torch.ones(3)}, {"n": 2})
    monkeypatch.setattr(checkpoint.shutil, "rmtree", real_rmtree)
    assert latest_checkpoint(tmp_path).name == "step_000000000005.tmp"
    assert load_checkpoint(tmp_path)[1] == {"n": 2}
    save_checkpoint(tmp_path, 5, {"w": torch.full((3,), 2.0)}, {"n": 3})
    loaded, meta = load_checkpoint(tmp_path)
    assert latest_checkpoint(tmp_path).name == "step_000000000005"
    assert meta == {"n": 3} and torch.equal(loaded["w"], torch.full((3,), 2.0))
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "latest",
        "step_000000000005",
    ]


def test_a_failed_checkpoint_write_raises_oserror_and_keeps_the_previous_one(tmp_path):
    """A full disk, here a file-size limit (RLIMIT_FSIZE) in a child process: the tensor
    file's write fails inside safetensors, which must surface as an OSError."""
    import torch

    state = {"w": torch.arange(4096, dtype=torch.float32)}
    save_checkpoint(tmp_path, 1, state, {"n": 1})
    script = f"""
import resource, signal, torch
from services.checkpoint import save_checkpoint
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG
resource.setrlimit(resource.RLIMIT_FSIZE, (4096, resource.RLIM_INFINITY))
try:
    save_checkpoint({str(tmp_path)!r}, 2, {{"w": torch.ones(4096)}}, {{"n": 2}})
except OSError as err:
    print("OSError", err)
"""
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert out.stdout.startswith("OSError"), out.stdout + out.stderr
    assert latest_checkpoint(tmp_path).name == "step_000000000001"
    loaded, meta = load_checkpoint(tmp_path)
    assert meta == {"n": 1} and torch.equal(loaded["w"], state["w"])
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == [
        "latest",
        "step_000000000001",
    ]  # no partial step_2 left behind


# ---- real processes ---------------------------------------------------------------------------
pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")


def report(title: str, **numbers: float | str) -> None:
    """One line of the fault table: what the test measured."""
    cells = ", ".join(
        f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}" for k, v in numbers.items()
    )
    print(f"\n[fault] {title}: {cells}")


class Lines:
    """The lines of a running process's output, each stamped with when it was read."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen) -> None:
        for line in proc.stdout:
            with self._lock:
                self.lines.append((time.monotonic(), line.rstrip("\n")))

    def find(self, pattern: str, after: float = 0.0) -> tuple[float, re.Match] | None:
        """The first line read after ``after`` that matches ``pattern``, and its stamp."""
        with self._lock:
            lines = list(self.lines)
        for t, line in lines:
            if t >= after and (m := re.search(pattern, line)):
                return t, m
        return None

    def wait(self, pattern: str, timeout_s: float, after: float = 0.0) -> tuple[float, re.Match]:
        wait_for(lambda: self.find(pattern, after), timeout_s, f"a line matching {pattern!r}")
        return self.find(pattern, after)

    def text(self) -> str:
        with self._lock:
            return "\n".join(line for _, line in self.lines)


@pytest.mark.slow
def test_kill_9_of_an_actor_under_launch(tmp_path, free_port):
    """The learner keeps training and logs the lost liveliness within 2 s; bpp launch
    restarts the actor, which acts with the learner's latest weights within 2 s of its
    service starting; SIGTERM to the launcher then stops all, the learner with a checkpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    run_dir = tmp_path / "runs" / "kill-actor"
    config = write_config(tmp_path / "c.yaml", "kill-actor", tmp_path / "runs", total_steps=10**6)
    argv = ["launch", "--actors", "2", "--config", str(config), "--router", endpoint]
    launcher = subprocess.Popen(
        [sys.executable, "-m", "services.cli", *argv, "--set", "actor.restart_delay_s=0.5"],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    out = Lines(launcher)
    watch = None
    try:
        out.wait(r"\[actor0\].*acting with weights", 60)
        out.wait(r"\[actor1\].*acting with weights", 30)
        watch = MetricsWatch(endpoint, "kill-actor")
        wait_for(lambda: watch.get("learner", "n_updates") > 20, 30, "the learner to train")
        _, started = out.wait(r"\[launch\] started actor0 \(pid (\d+)\)", 1)
        t_kill = time.monotonic()
        os.kill(int(started.group(1)), signal.SIGKILL)
        updates_at_kill = watch.get("learner", "n_updates")
        version_at_kill = watch.get("learner", "version")
        t_lost, _ = out.wait(r"\[learner\].*actor actor0 left \(liveliness lost\)", 10, t_kill)
        t_restart, _ = out.wait(r"\[launch\] started actor0 \(pid \d+\)", 15, t_kill)
        version_at_restart = watch.get("learner", "version")
        # The old stream is over (metrics every 0.5 s): every batch it put arrived.
        time.sleep(max(0.0, t_kill + 1.2 - time.monotonic()))
        received_old = watch.get("learner", "received/actor0")
        assert watch.get("learner", "lost/gaps/actor0") == 0
        assert watch.get("learner", "next_seq/actor0") == received_old
        t_act, acting = out.wait(
            r"\[actor0\].*acting with weights version (\d+) \(incarnation 0\), ([\d.]+) s after",
            60,
            t_restart,
        )
        version_at_act = watch.get("learner", "version")  # published at most 0.5 s ago
        # The learner trained on (actor1) while actor0 was down.
        assert watch.get("learner", "n_updates") > updates_at_kill
        assert t_lost - t_kill < 2.0
        # Its first action used the weights the learner had when it came back, or newer.
        assert int(acting.group(1)) >= version_at_restart >= version_at_kill
        assert float(acting.group(2)) < 2.0
        wait_for(
            lambda: watch.get("learner", "received/actor0") > received_old + 5,
            20,
            "batches of the restarted actor",
        )
        report(
            "kill -9 actor",
            liveliness_lost_logged_s=t_lost - t_kill,
            restart_after_s=t_restart - t_kill,
            process_start_to_acting_s=t_act - t_restart,
            service_start_to_acting_s=float(acting.group(2)),
            version_acted=acting.group(1),
            learner_version_at_restart=str(int(version_at_restart)),
            learner_version_when_it_acted=str(int(version_at_act)),
            batches_of_killed_actor_received=str(int(received_old)),
            of_them_lost_on_the_way="0",
        )
        t_term = time.monotonic()
        launcher.send_signal(signal.SIGTERM)
        assert launcher.wait(30) == 0
        assert out.find(r"\[launch\] learner stopped \(status 0\)"), out.text()
        assert out.find(r"\[learner\].*checkpoint .*step_"), out.text()
        assert load_checkpoint(run_dir)[1]["steps"] > 0
        report("SIGTERM (launcher, in order)", all_stopped_s=time.monotonic() - t_term)
    finally:
        if watch is not None:
            watch.close()
        if launcher.poll() is None:  # the test failed: the launcher cannot stop its children
            launcher.send_signal(signal.SIGKILL)
            launcher.wait(10)
            for _, line in out.lines:
                if m := re.search(r"\[launch\] started \w+ \(pid (\d+)\)", line):
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(int(m.group(1)), signal.SIGKILL)


def _links(endpoint: str) -> list[str]:
    return ["--set", f"transport.connect=[{endpoint}]"]


def _router_listening(endpoint: str) -> bool:
    from services.launch import _port_in_use, parse_endpoint

    return _port_in_use(*parse_endpoint(endpoint))


@pytest.mark.slow
def test_late_learner_failing_env_and_router_restart(procs, tmp_path, free_port):
    """Actors start 10 s before the learner, wait, then run; actor0's env raises every 10
    steps and is rebuilt, counted; the router is killed and restarted on its port, and every
    session reconnects: both actors' batches reach the learner again and it trains on."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    config = write_config(tmp_path / "c.yaml", "late", tmp_path / "runs", total_steps=10**6)
    cfg = ["--config", str(config), *_links(endpoint)]
    procs.start("router", "router", "--listen", endpoint)
    wait_for(lambda: _router_listening(endpoint), 60, "the router")
    watch = MetricsWatch(endpoint, "late")
    try:
        procs.start("actor0", "actor", *cfg, "--index", "0", "--set", "env.fault_at_step=10")
        procs.start("actor1", "actor", *cfg, "--index", "1")
        t_actors = time.monotonic()
        for name in ("actor0", "actor1"):
            wait_for(lambda n=name: "waiting for the learner" in procs.log(n), 40, f"{name} waits")
        time.sleep(max(0.0, t_actors + 10.0 - time.monotonic()))
        procs.start("learner", "learner", *cfg)
        t_learner = time.monotonic()
        t_ready = wait_for(lambda: "waiting for actors" in procs.log("learner"), 60, "learner")
        t_acting = max(
            wait_for(lambda n=n: "acting with weights" in procs.log(n), 30, f"{n} to act")
            for n in ("actor0", "actor1")
        )
        assert all(procs.procs[n].poll() is None for n in ("actor0", "actor1"))
        report(
            "out-of-order start (learner 10 s late)",
            learner_started_after_actors_s=t_learner - t_actors,
            learner_ready_to_both_acting_s=t_acting - t_ready,
        )

        # A failing env: logged, rebuilt, its batch dropped and counted; the actor goes on.
        wait_for(lambda: watch.get("actor0", "env_failures") >= 3, 60, "env failures")
        received = watch.get("learner", "received/actor0")
        wait_for(lambda: watch.get("learner", "received/actor0") > received + 5, 30, "more batches")
        log0 = procs.log("actor0")
        assert "failed in step (InjectedFaultError" in log0 and "rebuilding it" in log0
        assert procs.procs["actor0"].poll() is None
        failures = watch.get("actor0", "env_failures")
        steps = watch.get("actor0", "steps")
        report(
            "crashing env (every 10 steps)",
            env_failures=str(int(failures)),
            env_steps_dropped=str(int(watch.get("actor0", "dropped/env_steps"))),
            env_steps_produced=str(int(steps)),
        )

        # The router dies (kill -9) and a new one comes up on the same port.
        before = {n: watch.get("learner", f"received/{n}") for n in ("actor0", "actor1")}
        updates = watch.get("learner", "n_updates")
        dropped_before = sum(watch.get(n, "dropped/no_learner") for n in ("actor0", "actor1"))
        gaps_before = watch.get("learner", "lost/gaps")
        procs.stop("router", signal.SIGKILL)
        t_kill = time.monotonic()
        procs.start("router2", "router", "--listen", endpoint)
        t_up = wait_for(lambda: _router_listening(endpoint), 60, "the new router")

        t_rejoined = max(
            wait_for(lambda n=n: "is back; sending again" in procs.log(n), 30, f"{n} reconnects")
            for n in ("actor0", "actor1")
        )

        def recovered() -> bool:
            return (
                all(watch.get("learner", f"received/{n}") > before[n] + 1 for n in before)
                and watch.get("learner", "n_updates") > updates
            )

        t_back = wait_for(recovered, 30, "training to go on through the new router")
        assert all(procs.procs[n].poll() is None for n in ("learner", "actor0", "actor1"))
        time.sleep(1.0)  # the next metrics of everyone
        dropped = sum(watch.get(n, "dropped/no_learner") for n in ("actor0", "actor1"))
        report(
            "router kill -9 and restart",
            router_down_s=t_up - t_kill,
            new_router_up_to_actors_reconnected_s=t_rejoined - t_up,
            new_router_up_to_new_batches_trained_on_s=t_back - t_up,
            batches_dropped_by_actors=str(int(dropped - dropped_before)),
            learner_gaps=str(int(watch.get("learner", "lost/gaps") - gaps_before)),
        )
        for name in ("actor0", "actor1", "learner"):
            assert procs.stop(name) == 0, procs.log(name)
    finally:
        watch.close()


def _books(watch: MetricsWatch, actor: str) -> tuple[float, float, float]:
    """An actor's env steps, batches numbered and batches dropped for want of a learner."""
    values = watch.latest_of(actor)
    return (
        values.get("steps", 0.0),
        values.get("batches_sent", 0.0),
        values.get("dropped/no_learner", 0.0),
    )


@pytest.mark.slow
def test_learner_kill_9_resume_failed_checkpoint_and_sigterm(procs, tmp_path, free_port):
    """A checkpoint directory that cannot be written: the learner logs it and trains on, the
    previous checkpoint stays loadable. kill -9 of the learner: the actors step on, dropping
    and counting, without growing; ``--resume`` continues the updates, the version, the
    incarnation and the replay buffer from the last checkpoint, and the actors follow.
    SIGTERM then checkpoints and exits 0."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    run_dir = tmp_path / "runs" / "crash"
    config = write_config(
        tmp_path / "c.yaml", "crash", tmp_path / "runs", total_steps=10**6, checkpoint_every=256
    )
    cfg = ["--config", str(config), *_links(endpoint)]
    actors = ("actor0", "actor1")
    procs.start("router", "router", "--listen", endpoint)
    wait_for(lambda: _router_listening(endpoint), 60, "the router")
    watch = MetricsWatch(endpoint, "crash")
    try:
        procs.start("learner", "learner", *cfg)
        for i, name in enumerate(actors):
            procs.start(name, "actor", *cfg, "--index", str(i))
        wait_for(lambda: latest_checkpoint(run_dir) is not None, 90, "a first checkpoint")

        # A checkpoint write that fails.
        checkpoints = run_dir / "checkpoints"
        with read_only(checkpoints):
            t_read_only = time.monotonic()
            previous = latest_checkpoint(run_dir)
            t_fail = wait_for(
                lambda: "failed (training goes on)" in procs.log("learner"), 60, "a failed write"
            )
            updates = watch.get("learner", "n_updates")
            wait_for(lambda: watch.get("learner", "n_updates") > updates + 10, 30, "training")
            assert latest_checkpoint(run_dir) == previous
            load_checkpoint(run_dir)  # still valid
        t_writable = time.monotonic()
        t_ok = wait_for(lambda: latest_checkpoint(run_dir) != previous, 60, "the next checkpoint")
        assert procs.procs["learner"].poll() is None
        report(
            "checkpoint dir read-only",
            failed_write_logged_after_s=t_fail - t_read_only,
            next_checkpoint_after_writable_s=t_ok - t_writable,
        )

        # kill -9 of the learner.
        rss_before = {n: rss_mb(procs.procs[n].pid) for n in actors}
        procs.stop("learner", signal.SIGKILL)
        t_kill = time.monotonic()
        last = latest_checkpoint(run_dir)  # the last one the dead learner wrote
        state, meta = load_checkpoint(last)
        t_noticed = max(
            wait_for(lambda n=n: "is gone; dropping batches" in procs.log(n), 10, f"{n} notices")
            for n in actors
        )
        wait_for(  # a metrics frame of each actor from after its notice
            lambda: all(watch.get(n, "dropped/no_learner") > 0 for n in actors), 10, "drops"
        )
        books = {n: _books(watch, n) for n in actors}
        time.sleep(3.0)
        for n in actors:
            assert procs.procs[n].poll() is None, procs.log(n)
            steps, sent, dropped = (b - a for a, b in zip(books[n], _books(watch, n), strict=True))
            assert steps > 0 and sent > 0  # stepping on
            # Nothing is buffered: every batch made while no learner lives is dropped and
            # counted (one may be between its numbering and its drop in a metrics frame).
            assert 0 <= sent - dropped <= 1, (sent, dropped)
            # A crash guard only: a young actor's RSS grows by tens of MiB while torch warms
            # up (see the soak), which hides any buffering; the books above do not.
            assert rss_mb(procs.procs[n].pid) - rss_before[n] < 64.0

        procs.start("learner2", "learner", *cfg, "--resume")
        t_start = time.monotonic()
        t_resumed = wait_for(lambda: "resumed" in procs.log("learner2"), 60, "the resume")
        resumed = re.search(
            r"at step (\d+), version (\d+), incarnation (\d+)", procs.log("learner2")
        )
        assert resumed, procs.log("learner2")
        assert int(resumed.group(1)) == meta["steps"]
        assert int(resumed.group(2)) == meta["weights_version"]
        assert int(resumed.group(3)) == meta["incarnation"] + 1 == 1
        t_follow = max(
            wait_for(
                lambda n=n: "following the restarted learner (incarnation 1" in procs.log(n),
                30,
                f"{n} to follow",
            )
            for n in actors
        )
        # SAC's replay buffer is in the checkpoint the resume came from.
        assert f"resumed {last}" in procs.log("learner2")
        replay = state["learner"]["algo"]["replay"]
        assert replay["size"] == min(meta["steps"], 2000) > 0
        # and the resumed learner holds it from its first metrics on (a fresh replay would
        # start empty and fill by 16 rows a batch).
        wait_for(lambda: watch.get("learner", "incarnation") == 1, 30, "the resumed metrics")
        assert watch.get("learner", "replay_size") >= replay["size"]
        wait_for(
            lambda: (
                watch.get("learner", "incarnation") == 1
                and watch.get("learner", "n_updates") > meta["weights_version"] + 10
            ),
            30,
            "the resumed learner to train on",
        )
        # The gaps are counted when each actor's first batch after the resume arrives (the
        # resumed learner may first train its backlog on the restored replay alone).
        books = meta["ingest"]["senders"]
        received = {n: books[n]["received"] for n in actors if n in books}
        wait_for(
            lambda: all(watch.get("learner", f"received/{n}") > received.get(n, 0) for n in actors),
            30,
            "a batch from each actor at the resumed learner",
        )
        dropped_while_down = sum(watch.get(n, "dropped/no_learner") for n in actors)
        lost = watch.get("learner", "lost/gaps") - meta["ingest"]["lost_gaps"]
        assert lost >= dropped_while_down > 0
        report(
            "learner kill -9, --resume",
            actors_noticed_s=t_noticed - t_kill,
            resume_start_to_resumed_s=t_resumed - t_start,
            resume_start_to_actors_following_s=t_follow - t_start,
            batches_lost_counted_as_gaps=str(int(lost)),
            of_them_dropped_by_actors_while_no_learner=str(int(dropped_while_down)),
            of_them_received_after_the_checkpoint=str(int(lost - dropped_while_down)),
        )

        # SIGTERM: a checkpoint, then exit 0.
        for n in actors:
            assert procs.stop(n) == 0, procs.log(n)
        t_term = time.monotonic()
        assert procs.stop("learner2") == 0, procs.log("learner2")
        t_exit = time.monotonic()
        _, final = load_checkpoint(run_dir)
        assert final["incarnation"] == 1 and final["steps"] >= meta["steps"]
        assert "SIGTERM: stopping" in procs.log("learner2")
        report("learner SIGTERM", checkpoint_and_exit_s=t_exit - t_term)
    finally:
        watch.close()
