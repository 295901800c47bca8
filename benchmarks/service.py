"""Service benchmarks: ingest, codec over Zenoh, actor efficiency, broadcast, end to end, scale.

- **Ingest**: what the learner does with each transition batch it receives,
  on one core (``torch.set_num_threads(1)``): :func:`services.wire.decode_transitions`
  (every check, zero-copy views) and ``ReplayBuffer.add(batch.as_flat())``,
  timed separately and together. Batches of 256 transitions shaped like
  PickCube-v1 state transitions (the observation shape read from the env;
  8-D pose action, quaternion slot 3:7; one env, so ``T = 256``, with 5
  episodes ending in it) and like the default Wahba run (32 points of 6,
  4-D action, slot 0:4, 8 envs, ``T = 32``, every step an episode); and
  PickCube batches of 1024, to show the per-message part of the cost. Also
  the sender's encode, for reference. Target: >= 300k transitions/s for
  PickCube (256). Times are the best of interleaved blocks (``timing.py``).
- **Codec over Zenoh**: a publisher subprocess puts the same frames to a
  subscriber in this process (peer to peer over TCP on 127.0.0.1, a free
  port, multicast scouting off, ``CongestionControl.BLOCK`` so that nothing
  is dropped; every message is counted). The variants are those of
  :func:`over_zenoh`: *raw* only takes the payload's bytes; *ours* also
  decodes each frame in zenoh's callback; *ours, decode thread* decodes in a
  worker thread fed by the callback; *ours + encode* also encodes each batch
  before its put. Rates are over the messages after a 10% warm-up, by the
  subscriber's clock; medians over interleaved trials. Target: ours / raw
  >= 0.8 in messages/s (MB/s is the same ratio: same frames).
- **Actor efficiency** (``actor``): env steps/s of actor 0 inside a running
  service (``bpp router`` and a training learner pinned to core 0 with
  ``os.sched_setaffinity``, the actor service's process to core 1), against
  ``Actor.collect(actor.steps_per_batch)`` alone in a process of its own
  (same envs and policy, one thread, core 1), for Wahba and PickCube-v1
  SAC-BPP. Alone and service windows alternate (``--rounds`` of
  ``--actor-seconds`` each) while the learner trains throughout; each
  service window is compared with the alone windows either side of it.
  Target: >= 0.9.
- **Weight broadcast** (``broadcast``), in the same runs: the learner notes
  ``time.monotonic_ns`` before encoding each version it publishes; the
  actor notes when it decoded a version and when it computed its first
  action with it. For each version published in a service window (versions
  > 0), the time until the actor had decoded, and had acted with, that
  version or a newer one (it skips superseded versions). The learner
  publishes after every update here (``train_due(max_updates=1)``; by
  default once per pass of the loop, of ``train_due``'s ``max_updates``).
  Target: p99 < 50 ms.
- **End to end** (``e2e``): ``bpp train`` and ``bpp launch --actors 1`` on
  ``configs/wahba_sac_bpp.yaml``, interleaved per seed, then
  ``bpp launch --actors 2``: final evaluation (last ``eval`` record of
  ``metrics.jsonl``), wall-clock seconds of the command, and the learner's
  ``env_steps_per_s`` (last ``train`` record).
- **Scale** (``scale``): what one learner (CPU, one thread, core 0) trains
  on per second, SAC at each config's schedule and PPO per rollout, over
  what one actor produces alone: the actors one learner can take.

Run: ``PYTHONPATH=. python benchmarks/service.py [--messages 3000] [--trials 3] [--skip-zenoh]
[--only ingest zenoh actor broadcast e2e scale] [--rounds 4] [--actor-seconds 10]
[--e2e-seeds 3] [--e2e-steps N]``
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import pathlib
import queue
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence

import numpy as np
import torch
from soak import free_port
from timing import best_block_times
from workloads import ACTOR, Workload, pickcube_obs_shape, workloads

from bpp.algos.buffers import ReplayBuffer
from services.wire import WireError, decode_transitions, encode_transitions

RUN = "bench"
KEY = f"bpp/{RUN}/transitions/{ACTOR}"
ACK_KEY = f"bpp/{RUN}/bench-ack"


# ---- ingest ------------------------------------------------------------------------------
def bench_ingest(w: Workload, frames: int = 8, calls: int = 100, blocks: int = 30) -> dict:
    """Seconds per batch of ingest (decode, then replay add) on one thread, and its split.

    The two stages run back to back, as in the learner, each timed inside the
    loop: timed alone, each would keep its own working set in cache and their
    sum would understate the whole. Of ``blocks`` blocks of ``calls`` batches,
    the fastest block counts. ``decode_alone`` and ``encode`` are
    best-block times of the stage alone.
    """
    torch.set_num_threads(1)
    # ReplayBuffer.add only reads the decoded (read-only) views; torch warns once about them.
    warnings.filterwarnings("ignore", "The given NumPy array is not writable")
    batches = [w.batch(seed) for seed in range(frames)]
    encoded = [encode_transitions(b, RUN) for b in batches]
    buffer = ReplayBuffer(w.capacity, w.spec.obs_shape, w.spec.action_dim)
    for i in range(w.capacity // (w.T * w.E) + 1):  # fill once: later writes overwrite
        buffer.add(batches[i % frames].as_flat())
    clock = time.perf_counter
    best = {"total": math.inf, "decode": 0.0, "insert": 0.0}
    source = itertools.cycle(encoded)
    for _ in range(blocks):
        decode = insert = 0.0
        for _ in range(calls):
            frame = next(source)
            t0 = clock()
            batch = decode_transitions(frame, RUN, w.spec, actor_id=ACTOR)
            t1 = clock()
            buffer.add(batch.as_flat())
            t2 = clock()
            decode += t1 - t0
            insert += t2 - t1
        if decode + insert < best["total"]:
            best = {"total": decode + insert, "decode": decode, "insert": insert}
    per_batch = {k: v / calls for k, v in best.items()}
    frames_cycle, raw_cycle = itertools.cycle(encoded), itertools.cycle(batches)
    alone = best_block_times(
        {
            "decode_alone": lambda: decode_transitions(
                next(frames_cycle), RUN, w.spec, actor_id=ACTOR
            ),
            "encode": lambda: encode_transitions(next(raw_cycle), RUN),
        },
        calls_per_block=calls,
        blocks=blocks,
    )
    return {
        **per_batch,
        **alone,
        "frame_bytes": float(len(encoded[0])),
        "rate": w.T * w.E / per_batch["total"],
    }


def ingest_rows(ws: Sequence[Workload]) -> list[list[str]]:
    rows = []
    for w in ws:
        r = bench_ingest(w)
        n = w.T * w.E
        rows.append(
            [
                w.name,
                f"{r['frame_bytes'] / 1024:.1f}",
                f"{r['decode'] * 1e6:.0f} ({r['decode'] / r['total']:.0%})",
                f"{r['insert'] * 1e6:.0f} ({r['insert'] / r['total']:.0%})",
                f"{r['total'] * 1e6:.0f}",
                f"{r['rate'] / 1e3:.0f}k",
                f"{r['decode_alone'] * 1e6:.0f}",
                f"{n / r['decode_alone'] / 1e3:.0f}k",
                f"{r['encode'] * 1e6:.0f}",
            ]
        )
    return rows


# ---- codec over Zenoh --------------------------------------------------------------------
def zenoh_config(listen: str | None = None, connect: str | None = None):
    import zenoh

    config = zenoh.Config()
    config.insert_json5("mode", '"peer"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5("listen/endpoints", f'["{listen or "tcp/127.0.0.1:0"}"]')
    if connect is not None:
        config.insert_json5("connect/endpoints", f'["{connect}"]')
    return config


def publish(workload: str, variant: str, connect: str, count: int, obs: int) -> None:
    """The publisher subprocess: ``count`` puts of one workload's frames, then wait for an ack."""
    import zenoh

    w = workloads((obs,))[workload]
    batches = [w.batch(seed) for seed in range(8)]
    frames = [encode_transitions(b, RUN) for b in batches]
    acked = threading.Event()
    session = zenoh.open(zenoh_config(connect=connect))
    try:
        ack = session.declare_subscriber(ACK_KEY, lambda _sample: acked.set())
        pub = session.declare_publisher(KEY, congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 20
        while not pub.matching_status.matching:
            if time.monotonic() > deadline:
                raise SystemExit("publisher: no subscriber matched within 20 s")
            time.sleep(0.01)
        for i in range(count):
            if variant == "ours + encode":
                pub.put(encode_transitions(batches[i % 8], RUN))
            else:
                pub.put(frames[i % 8])
        acked.wait(30)
        pub.undeclare()
        ack.undeclare()
    finally:
        session.close()


#: Subscriber variants: what the receiving side does with each message.
VARIANTS = ("raw", "ours", "ours, decode thread", "ours + encode")


def over_zenoh(
    w_key: str, w: Workload, variant: str, count: int, warmup: int, timeout: float
) -> dict[str, float]:
    """Messages/s and MB/s received by a subscriber here from a publisher subprocess.

    ``raw``: take the payload's bytes. ``ours``: also decode them, in zenoh's
    callback. ``ours, decode thread``: the callback queues the bytes and a
    worker thread decodes. ``ours + encode``: as ``ours``, and the publisher
    encodes every batch before its put.
    """
    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    state = {"n": 0, "bytes": 0, "errors": 0, "t0": 0.0, "t1": 0.0}
    done = threading.Event()

    def take(data: bytes, decode: bool) -> None:
        if decode:
            try:
                decode_transitions(data, RUN, w.spec, actor_id=ACTOR)
            except WireError:
                state["errors"] += 1
        state["n"] += 1
        if state["n"] > warmup:
            state["bytes"] += len(data)
        if state["n"] == warmup:
            state["t0"] = time.perf_counter()
        if state["n"] == count:
            state["t1"] = time.perf_counter()
            done.set()

    inbox: queue.SimpleQueue[bytes] = queue.SimpleQueue()

    def worker() -> None:
        while not done.is_set():
            try:
                take(inbox.get(timeout=0.5), decode=True)
            except queue.Empty:
                continue

    if variant == "ours, decode thread":
        threading.Thread(target=worker, daemon=True).start()

        def on_sample(sample) -> None:
            inbox.put(sample.payload.to_bytes())
    else:

        def on_sample(sample) -> None:
            take(sample.payload.to_bytes(), decode=variant != "raw")

    session = zenoh.open(zenoh_config(listen=endpoint))
    proc = None
    finished = False
    try:
        sub = session.declare_subscriber(KEY, on_sample)
        obs = w.spec.obs_shape[0]
        command = [sys.executable, os.path.abspath(__file__), "--publish", w_key, variant]
        command += ["--connect", endpoint, "--messages", str(count), "--obs", str(obs)]
        proc = subprocess.Popen(command)
        finished = done.wait(timeout)
        done.set()
        session.put(ACK_KEY, b"")
        proc.wait(timeout=15)
        sub.undeclare()
    finally:
        if proc is not None and proc.poll() is None:
            proc.kill()
            proc.wait()
        session.close()
    if not finished or state["errors"]:
        raise RuntimeError(
            f"{variant}: received {state['n']} of {count} in {timeout} s, "
            f"{state['errors']} decode errors"
        )
    seconds = state["t1"] - state["t0"]
    return {"msgs": (count - warmup) / seconds, "mbps": state["bytes"] / seconds / 1e6}


def zenoh_rows(ws: dict[str, Workload], count: int, trials: int) -> list[list[str]]:
    """One row per workload and variant: median over ``trials`` interleaved runs."""
    rows = []
    for key, w in ws.items():
        results: dict[str, list[dict[str, float]]] = {v: [] for v in VARIANTS}
        for _ in range(trials):
            for v in VARIANTS:
                results[v].append(over_zenoh(key, w, v, count, count // 10, timeout=120))
        med = {
            v: {k: float(np.median([r[k] for r in rs])) for k in ("msgs", "mbps")}
            for v, rs in results.items()
        }
        for v in VARIANTS:
            ratio = med[v]["msgs"] / med["raw"]["msgs"]
            rows.append(
                [
                    w.name,
                    v,
                    f"{med[v]['msgs']:.0f}",
                    f"{med[v]['mbps']:.0f}",
                    f"{med[v]['msgs'] * w.T * w.E / 1e3:.0f}k",
                    "" if v == "raw" else f"{ratio:.2f}",
                ]
            )
    return rows


# ---- actor efficiency and weight broadcast ---------------------------------------------------
#: The two runs these sections measure: (label, config).
ACTOR_RUNS = (
    ("Wahba SAC-BPP", "configs/wahba_sac_bpp.yaml"),
    ("PickCube-v1 SAC-BPP", "configs/pickcube_sac_bpp.yaml"),
)
LEARNER_CORE, ACTOR_CORE = 0, 1


def pinned(core: int) -> Callable[[], None]:
    """A ``preexec_fn`` that pins the child (and every thread it starts) to ``core``."""
    return lambda: os.sched_setaffinity(0, {core})


def service_overrides(endpoint: str, out: pathlib.Path, run_id: str) -> list[str]:
    return [
        "transport.mode=client",
        f"transport.connect=[{endpoint}]",
        f"output_dir={out}",
        f"run_id={run_id}",
        "progress=false",
    ]


def timed_learner(config_path: str, overrides: list[str], seconds: float, result: str) -> None:
    """Worker: a :class:`LearnerService` that notes when each published version left it.

    Trains for ``seconds`` (or until SIGTERM), then writes ``{"published": [[version, t_ns]]}``
    (``time.monotonic_ns``, the same clock in every process of the host) to ``result``.
    """
    import json

    from services.config import load_config
    from services.learner_service import LearnerService
    from services.process import service_process
    from services.transport import ZenohTransport

    class TimedLearnerService(LearnerService):
        def __init__(self, *a, **k) -> None:
            self.published: list[tuple[int, int]] = []
            super().__init__(*a, **k)

        def train_due(self, max_updates: int = 64) -> int:
            return super().train_due(max_updates=1)  # a publish after every update

        def publish_weights(self) -> bool:
            t = time.monotonic_ns()  # before the encode: it is part of the broadcast
            if super().publish_weights():
                self.published.append((self.learner.version, t))
                return True
            return False

    # Every update's weights go out (no learner.publish_hz bound): the broadcast of each.
    config = load_config(config_path, ["learner.publish_hz=null", *overrides])
    stop = service_process("learner", config.threads)
    timer = threading.Timer(seconds, stop.set)
    timer.daemon = True
    timer.start()
    transport = ZenohTransport.open(config.run_id, config.transport, stop=stop)
    try:
        service = TimedLearnerService(config, transport, overwrite=True)
        service.run(stop)
        metrics = service.metrics()
        service.close()
    finally:
        transport.close()
    summary = {k: metrics[k] for k in ("updates_per_s", "env_steps_per_s", "dropped/queue")}
    pathlib.Path(result).write_text(json.dumps({"published": service.published, **summary}))


def timed_actor(config_path: str, overrides: list[str], warmup: float, result: str) -> None:
    """Worker: an :class:`ActorService` over Zenoh, stepping in windows its parent asks for.

    Its loop is ``ActorService.run``'s for a training actor (``wait_for_learner``,
    ``step``, ``publish_metrics``), paused between windows. It prints ``ready`` once it
    acts with trained weights (version > 0) and ``warmup`` seconds more have
    passed; then each stdin line ``run S`` steps for ``S`` seconds and prints
    ``{"rate": env steps/s, "window": [t0, t1]}``; ``quit`` ends it. Notes, per
    weights version, when it was decoded (``received``) and when the first
    action was computed with it (``acted``), in ``time.monotonic_ns`` (one
    clock for every process of the host); writes them to ``result`` at the end.
    """
    import json

    from services.actor_service import ActorService
    from services.config import load_config
    from services.process import service_process
    from services.transport import ZenohTransport

    class TimedActorService(ActorService):
        def __init__(self, *a, **k) -> None:
            self.received: dict[int, int] = {}
            self.acted: dict[int, int] = {}
            super().__init__(*a, **k)
            act = self.actor._policy_actions

            def timed_act(obs: np.ndarray):
                out = act(obs)
                self.acted.setdefault(self.actor.version, time.monotonic_ns())
                return out

            self.actor._policy_actions = timed_act

        def _on_weights(self, payload: bytes) -> None:
            super()._on_weights(payload)
            with self._lock:
                if self._latest is not None:
                    self.received.setdefault(self._latest.version, time.monotonic_ns())

    config = load_config(config_path, overrides)
    stop = service_process("actor0", config.actor.threads)
    transport = ZenohTransport.open(config.run_id, config.transport, stop=stop)
    service = TimedActorService(config, transport, 0)
    go, idle = threading.Event(), threading.Event()

    def loop() -> None:
        if not service.wait_for_weights(stop):
            return
        while not stop.is_set():
            if not go.is_set():
                idle.set()
                go.wait(0.05)
                continue
            idle.clear()
            service.wait_for_learner(stop)
            if service.step() is None:
                stop.wait(0.002)
            service.publish_metrics(config.learner.metrics_every_s)

    def window(seconds: float) -> dict:
        go.set()
        s0, t0, w0 = service.actor.steps, time.perf_counter(), time.monotonic_ns()
        time.sleep(seconds)
        s1, t1, w1 = service.actor.steps, time.perf_counter(), time.monotonic_ns()
        go.clear()
        idle.wait(60)
        return {"rate": (s1 - s0) / (t1 - t0), "window": [w0, w1]}

    thread = threading.Thread(target=loop, daemon=True)
    thread.start()
    try:
        go.set()
        deadline = time.monotonic() + 300
        while service.actor.version <= 0:
            if time.monotonic() > deadline or not thread.is_alive():
                raise SystemExit("actor: no trained weights within 300 s")
            time.sleep(0.05)
        window(warmup)
        print("ready", flush=True)
        for line in sys.stdin:
            command = line.split()
            if command[0] == "quit":
                break
            print(json.dumps(window(float(command[1]))), flush=True)
    finally:
        stop.set()
        thread.join(30)
        metrics = service.metrics()
        service.close()
        transport.close()
    out = {
        "batch_steps": service.steps_per_batch * service.actor.n_envs,
        "received": service.received,
        "acted": service.acted,
        "dropped_outbox": metrics.get("dropped/outbox", 0.0),
    }
    pathlib.Path(result).write_text(json.dumps(out))


def actor_alone(config_path: str, overrides: list[str], seconds: float, result: str) -> None:
    """Worker: ``Actor.collect(actor.steps_per_batch)`` in a loop, no transport, one thread.

    The same envs and policy as the service's actor 0, acting with the policy
    (weights packed from its own initial parameters, version 1). Writes
    ``{"rate": env steps/s}`` to ``result``.
    """
    import json

    from services.actor import Actor
    from services.config import load_config
    from services.messages import to_flat

    torch.set_num_threads(1)
    config = load_config(config_path, overrides)
    actor = Actor(config, 0, actor_id="actor0")
    actor.load_weights(to_flat(actor.policy.state_dict(), 1))
    k = config.actor.steps_per_batch
    for _ in range(2):
        actor.collect(k)
    s0, t0 = actor.steps, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        actor.collect(k)
    rate = (actor.steps - s0) / (time.perf_counter() - t0)
    actor.close()
    pathlib.Path(result).write_text(json.dumps({"rate": rate}))


#: How a worker starts: from the repository root, so that ``envs`` is the package and not
#: ``benchmarks/envs.py``, with this module found through ``PYTHONPATH`` (:func:`worker_env`).
WORKER = ("-c", "import sys, service; service.run_worker(sys.argv[1:])")


def worker_env() -> dict[str, str]:
    path = os.pathsep.join([str(REPO), str(REPO / "benchmarks"), os.environ.get("PYTHONPATH", "")])
    return {**os.environ, "PYTHONPATH": path}


def worker(args: list[str], core: int, result: pathlib.Path, timeout: float) -> dict:
    """Run ``benchmarks/service.py --worker ...`` pinned to ``core``; its JSON result."""
    import json

    command = [sys.executable, *WORKER, *args, str(result)]
    subprocess.run(
        command,
        cwd=REPO,
        env=worker_env(),
        preexec_fn=pinned(core),
        check=True,
        timeout=timeout,
        stdout=subprocess.DEVNULL,
    )
    return json.loads(result.read_text())


def stop_group(proc: subprocess.Popen, grace: float) -> None:
    """SIGTERM ``proc``'s process group, SIGKILL after ``grace`` seconds."""
    if proc.poll() is None:
        os.killpg(proc.pid, 15)
        try:
            proc.wait(grace)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()


def reply(proc: subprocess.Popen) -> str:
    """The actor worker's next answer: ``ready`` or a JSON line (a simulator may print too)."""
    for line in proc.stdout:
        if line.startswith(("ready", "{")):
            return line.strip()
    return ""


def service_run(
    config: str, rounds: int, seconds: float, out: pathlib.Path, extra: Sequence[str] = ()
) -> dict[str, list | dict]:
    """Router + learner (core 0, training throughout) and an actor service (core 1); then
    ``rounds`` times: the actor alone (its own process, core 1, ``seconds``) and a window of
    the service's actor (``seconds``); and the actor alone once more.

    Returns the alone and service rates, the service windows, and the broadcast timestamps.
    """
    import json

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    run_id = "bench-" + pathlib.Path(config).stem.replace("_", "-")
    sets = [*service_overrides(endpoint, out, run_id), *extra]
    started: list[subprocess.Popen] = []
    log = (out / f"{run_id}.log").open("w")
    alone, service = [], []

    def spawn(command: list[str], core: int, **kw) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, *command],
            cwd=REPO,
            env=worker_env(),
            stderr=log,
            start_new_session=True,
            preexec_fn=pinned(core),
            **kw,
        )
        started.append(proc)
        return proc

    def alone_rate(i: int) -> float:
        command = ["alone", config, json.dumps(list(extra)), str(seconds)]
        return worker(command, ACTOR_CORE, out / f"alone{i}.json", 600)["rate"]

    try:
        spawn(["-m", "services.cli", "router", "--listen", endpoint], LEARNER_CORE, stdout=log)
        learner_cmd = [*WORKER, "learner", config, json.dumps(sets), "3600"]
        spawn([*learner_cmd, str(out / "learner.json")], LEARNER_CORE, stdout=log)
        actor_cmd = [*WORKER, "actor", config, json.dumps(sets), "5", str(out / "actor.json")]
        actor = spawn(
            actor_cmd, ACTOR_CORE, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        if reply(actor) != "ready":
            raise RuntimeError(f"the actor service did not start; see {log.name}")
        for i in range(rounds):
            alone.append(alone_rate(i))
            actor.stdin.write(f"run {seconds}\n")
            actor.stdin.flush()
            service.append(json.loads(reply(actor)))
        alone.append(alone_rate(rounds))
        actor.stdin.write("quit\n")
        actor.stdin.flush()
        actor.wait(60)
        stop_group(started[1], 60)  # the learner writes its timestamps on SIGTERM
    finally:
        for proc in reversed(started):
            stop_group(proc, 10)
        log.close()
    run = {
        "alone": alone,
        "service": service,
        "actor": json.loads((out / "actor.json").read_text()),
        "learner": json.loads((out / "learner.json").read_text()),
    }
    (out / "run.json").write_text(json.dumps(run))
    return run


def broadcast_latencies(run: dict) -> dict[str, np.ndarray]:
    """Milliseconds from the publish of each version ``v`` in a service window until the
    actor had decoded (``received``) and until it first acted (``acted``) with ``v`` or a
    newer version: the actor skips versions superseded before it gets to them."""

    def first_at_least(times: dict[str, int], v: int) -> float:
        later = [t for u, t in times.items() if int(u) >= v]
        return min(later) if later else math.nan

    # A version published in a window's last two batches may be first acted with only in the
    # next window: left out.
    batch_ns = [2e9 * run["actor"]["batch_steps"] / w["rate"] for w in run["service"]]
    windows = [
        (w0, w1 - margin)
        for (w0, w1), margin in zip([w["window"] for w in run["service"]], batch_ns, strict=True)
    ]

    def inside(t: int) -> bool:
        return any(w0 <= t <= w1 for w0, w1 in windows)

    published = [(int(v), t) for v, t in run["learner"]["published"] if inside(t) and v > 0]
    out = {}
    for key in ("received", "acted"):
        times = run["actor"][key]
        out[key] = np.array([(first_at_least(times, v) - t) / 1e6 for v, t in published])
        out[key] = out[key][np.isfinite(out[key])]
    out["published"] = np.array(len(published))
    out["versions_acted"] = np.array(sum(map(inside, run["actor"]["acted"].values())))
    return out


def actor_runs(args: argparse.Namespace) -> dict[str, dict]:
    """Each of :data:`ACTOR_RUNS` measured once, shared by the two sections that report it."""
    import tempfile

    if not hasattr(args, "_actor_runs"):
        args._actor_runs = {}
        for label, config in ACTOR_RUNS:
            if args.actor_runs and not any(key in config for key in args.actor_runs):
                continue
            out = pathlib.Path(tempfile.mkdtemp(prefix="bpp-actor-"))
            run = service_run(config, args.rounds, args.actor_seconds, out, args.actor_set)
            args._actor_runs[label + "".join(f", {s}" for s in args.actor_set)] = run
    return args._actor_runs


#: The learners the scale section times: (label, config).
SCALE_RUNS = (
    ("Wahba SAC-BPP", "configs/wahba_sac_bpp.yaml"),
    ("PickCube-v1 SAC-BPP", "configs/pickcube_sac_bpp.yaml"),
    ("Wahba PPO-BPP", "configs/wahba_ppo_bpp.yaml"),
    ("PickCube-v1 PPO-BPP", "configs/pickcube_ppo_bpp.yaml"),
)


def learner_rate(config_path: str, seconds: float, result: str) -> None:
    """Worker: env steps per second one learner (CPU, one thread) can train on.

    SAC: gradient steps per second on a replay buffer filled by an actor of the
    run (the learner's own loop, ``train_step(max_updates=64)``), divided by
    the schedule's updates per transition (measured: updates due per
    transition received). PPO: a full rollout (``n_steps * num_envs``
    samples, collected by an actor at version 0) over the time of its
    ``train_step`` (``n_epochs`` passes); the second of two rollouts counts.
    Also the actor's env steps/s while collecting, for reference. Writes JSON.
    """
    import json

    from services.actor import Actor
    from services.config import load_config
    from services.learner import Learner
    from services.messages import to_flat

    torch.set_num_threads(1)
    config = load_config(config_path, ["learner.device=cpu"])
    actor = Actor(config, 0, actor_id="actor0")
    learner = Learner(config, actor.obs_shape, actor.action_space, n_envs=actor.n_envs)
    clock = time.perf_counter
    if config.algo == "sac":
        actor.load_weights(to_flat(actor.policy.state_dict(), 1))
        t0 = clock()
        while learner.transitions_received < config.sac.learning_starts + 4096:
            learner.ingest(actor.collect(config.actor.steps_per_batch))
        actor_rate = actor.steps / (clock() - t0)
        due = learner.algo.updates_due
        per_transition = due / (learner.transitions_received - config.sac.learning_starts)
        learner.train_step(max_updates=16)  # warm-up
        done, t0 = learner.algo.n_updates, clock()
        while clock() - t0 < seconds and learner.algo.updates_due > 0:
            learner.train_step(max_updates=64)
        updates_per_s = (learner.algo.n_updates - done) / (clock() - t0)
        out = {"updates_per_s": updates_per_s, "per_transition": per_transition}
        out["rate"] = updates_per_s / per_transition
    else:
        times = []
        t_collect = 0.0
        for version in range(2):
            actor.load_weights(to_flat(actor.policy.state_dict(), version))
            t0 = clock()
            learner.ingest(actor.collect(config.ppo.n_steps))
            t_collect += clock() - t0
            t0 = clock()
            if learner.train_step() is None:
                raise RuntimeError("PPO: the rollout was not full after one segment")
            times.append(clock() - t0)
        rollout = config.ppo.n_steps * actor.n_envs
        actor_rate = 2 * rollout / t_collect
        out = {"rollout": rollout, "train_s": times[-1], "rate": rollout / times[-1]}
    out["actor_rate"] = actor_rate
    actor.close()
    pathlib.Path(result).write_text(json.dumps(out))


# ---- end to end ----------------------------------------------------------------------------
REPO = pathlib.Path(__file__).resolve().parents[1]


def last_records(metrics: pathlib.Path) -> dict[str, dict]:
    """The last ``train`` and ``eval`` records of a run's ``metrics.jsonl``."""
    import json

    last: dict[str, dict] = {}
    for line in metrics.read_text().splitlines():
        record = json.loads(line)
        last[record["kind"]] = record
    return last


def e2e_run(
    mode: str, config: str, seed: int, out: pathlib.Path, total_steps: int | None, timeout: float
) -> dict[str, float]:
    """One run of ``bpp train`` (``mode == "train"``) or ``bpp launch --actors N``
    (``mode == "launch N"``) in its own process group; wall seconds and its last records.

    The run is killed (its whole process group) if it outlives ``timeout``.
    """
    run_id = f"e2e-{mode.replace(' ', '')}-s{seed}"
    command = [sys.executable, "-m", "services.cli"]
    if mode == "train":
        command += ["train"]
    else:
        command += ["launch", "--actors", mode.split()[1], "--router"]
        command += [f"tcp/127.0.0.1:{free_port()}"]
    command += ["--config", config, "--overwrite"]
    sets = [f"seed={seed}", f"run_id={run_id}", f"output_dir={out}", "progress=false"]
    if total_steps is not None:
        sets.append(f"total_steps={total_steps}")
    for s in sets:
        command += ["--set", s]
    log = (out / f"{run_id}.log").open("w")
    start = time.perf_counter()
    proc = subprocess.Popen(
        command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True
    )
    try:
        status = proc.wait(timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, 15)  # the launcher stops its children in order
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, 9)
            proc.wait()
        raise RuntimeError(f"{run_id} ran past {timeout:.0f} s; see {log.name}") from None
    finally:
        log.close()
    wall = time.perf_counter() - start
    if status != 0:
        raise RuntimeError(f"{run_id} exited with {status}; see {log.name}")
    last = last_records(out / run_id / "metrics.jsonl")
    import yaml  # the run's own config.yaml: this process cannot import ``envs`` (see WORKER)

    starts = yaml.safe_load((out / run_id / "config.yaml").read_text())["sac"]["learning_starts"]
    final = last["eval"]  # SAC's version counts its updates
    return {
        "wall": wall,
        "eval": final["return_mean"],
        "eval_step": final["step"],
        "steps_per_s": last["train"]["env_steps_per_s"],
        "replay_ratio": final["version"] / max(final["step"] - starts, 1),
    }


# ---- output ------------------------------------------------------------------------------
def table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


SECTIONS: dict[str, Callable[[argparse.Namespace, dict[str, Workload]], str]] = {}


def section(name: str):
    def register(fn):
        SECTIONS[name] = fn
        return fn

    return register


@section("ingest")
def ingest_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    header = [
        "batch",
        "frame KiB",
        "decode µs (share)",
        "replay add µs (share)",
        "total µs",
        "ingest transitions/s",
        "decode alone µs",
        "decode alone transitions/s",
        "encode µs (actor)",
    ]
    return "### Learner ingest, one core\n\n" + table(header, ingest_rows(list(ws.values())))


@section("zenoh")
def zenoh_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    header = ["batch", "variant", "msgs/s", "MB/s", "transitions/s", "ours / raw"]
    rows = zenoh_rows(ws, args.messages, args.trials)
    title = f"### Codec over Zenoh ({args.messages} messages, median of {args.trials})"
    return title + "\n\n" + table(header, rows)


@section("e2e")
def e2e_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    import tempfile

    config = "configs/wahba_sac_bpp.yaml"
    out = pathlib.Path(args.e2e_dir or tempfile.mkdtemp(prefix="bpp-e2e-"))
    out.mkdir(parents=True, exist_ok=True)
    steps = args.e2e_steps
    rows = []
    results: dict[str, list[dict[str, float]]] = {}
    runs = [(m, s) for s in range(args.e2e_seeds) for m in ("train", "launch 1")]
    runs += [("launch 2", 0)] if args.e2e_actors2 else []
    for mode, seed in runs:  # interleaved, so slow spells of the machine hit both
        r = e2e_run(mode, config, seed, out, steps, args.e2e_timeout)
        results.setdefault(mode, []).append(r)
        rows.append(
            [
                f"`bpp {mode.replace(' ', ' --actors ')}`",
                str(seed),
                f"{r['eval']:.3f} (step {r['eval_step']})",
                f"{r['wall']:.0f}",
                f"{r['eval_step'] / r['wall']:.0f}",
                f"{r['steps_per_s']:.0f}",
                f"{r['replay_ratio']:.2f}",
            ]
        )
        print(" | ".join(rows[-1]), file=sys.stderr, flush=True)
    for mode, rs in results.items():
        if len(rs) > 1:
            ev, wall = [r["eval"] for r in rs], [r["wall"] for r in rs]
            rows.append(
                [
                    f"`bpp {mode.replace(' ', ' --actors ')}`",
                    "mean",
                    f"{np.mean(ev):.3f} ± {np.std(ev):.3f}",
                    f"{np.mean(wall):.0f}",
                    f"{np.mean([r['eval_step'] / r['wall'] for r in rs]):.0f}",
                    f"{np.mean([r['steps_per_s'] for r in rs]):.0f}",
                    "",
                ]
            )
    header = [
        "run",
        "seed",
        "final eval return_mean",
        "wall s",
        "env steps / wall s",
        "env_steps_per_s (last train record)",
        "replay ratio (final)",
    ]
    title = f"### End to end: {config}, total_steps={steps or 'as configured'}"
    return title + f" (runs in {out})\n\n" + table(header, rows)


@section("actor")
def actor_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    rows = []
    for label, run in actor_runs(args).items():
        alone, service = run["alone"], [w["rate"] for w in run["service"]]
        # each service window against the mean of the alone windows either side of it
        ratios = [r / ((alone[i] + alone[i + 1]) / 2) for i, r in enumerate(service)]
        rows.append(
            [
                label,
                " / ".join(f"{a:.0f}" for a in alone),
                " / ".join(f"{r:.0f}" for r in service),
                f"{np.median(ratios):.2f} ({min(ratios):.2f} to {max(ratios):.2f})",
                f"{run['learner']['updates_per_s']:.0f}",
                f"{run['actor']['dropped_outbox']:.0f}",
            ]
        )
    header = [
        "run",
        "alone env steps/s (windows in order)",
        "in service env steps/s (between them)",
        "service / alone, median (range)",
        "learner updates/s",
        "outbox drops",
    ]
    title = (
        f"### Actor efficiency (learner + router pinned to core {LEARNER_CORE}, actor to core "
        f"{ACTOR_CORE}; {args.rounds} rounds of {args.actor_seconds:.0f} s alone, "
        f"{args.actor_seconds:.0f} s in service)"
    )
    return title + "\n\n" + table(header, rows)


@section("broadcast")
def broadcast_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    rows = []
    for label, run in actor_runs(args).items():
        lat = broadcast_latencies(run)
        rates = [w["rate"] for w in run["service"]]
        rec, act = lat["received"], lat["acted"]
        rows.append(
            [
                label,
                f"{int(lat['published'])} / {int(lat['versions_acted'])}",
                f"{np.percentile(rec, 50):.1f}",
                f"{np.percentile(rec, 99):.1f}",
                f"{np.percentile(act, 50):.1f}",
                f"{np.percentile(act, 99):.1f}",
                f"{run['actor']['batch_steps'] / np.median(rates) * 1e3:.0f}",
            ]
        )
    header = [
        "policy",
        "versions published / acted with (in window)",
        "to decoded p50 ms",
        "to decoded p99 ms",
        "to acting p50 ms",
        "to acting p99 ms",
        "one batch ms",
    ]
    title = "### Weight broadcast latency (loopback, through the router; same runs as above)"
    return title + "\n\n" + table(header, rows)


@section("scale")
def scale_section(args: argparse.Namespace, ws: dict[str, Workload]) -> str:
    import tempfile

    out = pathlib.Path(tempfile.mkdtemp(prefix="bpp-scale-"))
    rows, lines = [], []
    for i, (label, config) in enumerate(SCALE_RUNS):
        r = worker(
            ["learner-rate", config, str(args.scale_seconds)], LEARNER_CORE, out / f"{i}.json", 900
        )
        n = r["rate"] / r["actor_rate"]
        if "updates_per_s" in r:
            how = f"{r['updates_per_s']:.0f} updates/s / {r['per_transition']:.2f} updates per step"
        else:
            how = f"{r['rollout']} samples / {r['train_s']:.2f} s per rollout"
        rows.append([label, how, f"{r['rate']:.0f}", f"{r['actor_rate']:.0f}", f"{n:.2f}"])
        lines.append(f"- {label}: actors = {r['rate']:.0f} / {r['actor_rate']:.0f} = {n:.2f}")
    header = [
        "run",
        "learner (one core)",
        "env steps/s the learner trains on",
        "env steps/s of one actor (alone)",
        "actors one learner takes",
    ]
    title = "### Scale on paper: actors per learner (learner on one core, CPU)"
    return title + "\n\n" + table(header, rows) + "\n\n" + "\n".join(lines)


def run_worker(argv: list[str]) -> None:
    import json

    kind, config, *rest = argv
    if kind == "alone":
        actor_alone(config, json.loads(rest[0]), float(rest[1]), rest[2])
    elif kind == "learner-rate":
        learner_rate(config, float(rest[0]), rest[1])
    elif kind == "learner":
        timed_learner(config, json.loads(rest[0]), float(rest[1]), rest[2])
    elif kind == "actor":
        timed_actor(config, json.loads(rest[0]), float(rest[1]), rest[2])
    else:
        raise SystemExit(f"unknown worker {kind!r}")


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=3000, help="messages per Zenoh run")
    parser.add_argument("--trials", type=int, default=3, help="Zenoh runs per variant")
    parser.add_argument("--skip-zenoh", action="store_true", help="ingest only")
    parser.add_argument("--only", nargs="+", metavar="SECTION", help="run only these sections")
    parser.add_argument("--e2e-seeds", type=int, default=3, help="seeds of each end-to-end run")
    parser.add_argument("--e2e-steps", type=int, default=None, help="total_steps (default: config)")
    parser.add_argument("--e2e-timeout", type=float, default=3600, help="seconds per run")
    parser.add_argument("--e2e-dir", default=None, help="run directories (default: a temp dir)")
    parser.add_argument(
        "--no-e2e-actors2", dest="e2e_actors2", action="store_false", help="skip --actors 2"
    )
    parser.add_argument("--obs", type=int, default=None, help="PickCube obs size (default: read)")
    parser.add_argument(
        "--publish", nargs=2, metavar=("WORKLOAD", "VARIANT"), help=argparse.SUPPRESS
    )
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    parser.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--actor-seconds", type=float, default=10, help="actor window, each")
    parser.add_argument("--rounds", type=int, default=4, help="alone/service window pairs")
    parser.add_argument(
        "--actor-runs", nargs="+", default=[], metavar="NAME", help="e.g. wahba (default: all)"
    )
    parser.add_argument(
        "--actor-set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for the actor/broadcast runs, e.g. actor.steps_per_batch=4",
    )
    parser.add_argument("--scale-seconds", type=float, default=15, help="SAC learner timing")
    args = parser.parse_args(argv)
    if args.worker:
        run_worker(args.worker)
        return
    if args.publish:
        publish(*args.publish, args.connect, args.messages, args.obs)
        return
    names = args.only or [n for n in SECTIONS if not (args.skip_zenoh and n == "zenoh")]
    unknown = sorted(set(names) - set(SECTIONS))
    if unknown:
        parser.error(f"unknown sections {unknown}; sections: {', '.join(SECTIONS)}")
    needs_obs = {"ingest", "zenoh"} & set(names)
    obs = (args.obs,) if args.obs else pickcube_obs_shape() if needs_obs else (1,)
    ws = workloads(obs)
    for name in names:
        print(SECTIONS[name](args, ws), end="\n\n", flush=True)


if __name__ == "__main__":
    main()
