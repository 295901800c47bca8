"""Service benchmarks: learner ingest on one core, and the wire codec over Zenoh.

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

Run: ``PYTHONPATH=. python benchmarks/service.py [--messages 3000] [--trials 3] [--skip-zenoh]``
"""

from __future__ import annotations

import argparse
import itertools
import math
import os
import pathlib
import queue
import socket
import subprocess
import sys
import threading
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from timing import best_block_times

from bpp.algos.buffers import ReplayBuffer
from services.messages import TransitionBatch
from services.wire import TransitionSpec, WireError, decode_transitions, encode_transitions

RUN = "bench"
ACTOR = "bench-actor0"
KEY = f"bpp/{RUN}/transitions/{ACTOR}"
ACK_KEY = f"bpp/{RUN}/bench-ack"


@dataclass(frozen=True)
class Workload:
    """One shape of transition batch: ``T x E`` transitions, ``episodes`` finished in it."""

    name: str
    spec: TransitionSpec
    T: int
    E: int
    episodes: int
    capacity: int  # replay buffer rows

    def batch(self, seed: int) -> TransitionBatch:
        """Random transitions of this shape: unit quaternions in the slot, values in range."""
        rng = np.random.default_rng(seed)
        shape = (self.T, self.E)
        action = rng.uniform(-1, 1, (*shape, self.spec.action_dim)).astype(np.float32)
        if self.spec.quaternion_slot is not None:
            a, b = self.spec.quaternion_slot
            q = rng.standard_normal((*shape, 4))
            action[..., a:b] = q / np.linalg.norm(q, axis=-1, keepdims=True)
        obs = rng.standard_normal((*shape, *self.spec.obs_shape)).astype(np.float32)
        done = rng.random(shape) < self.episodes / (self.T * self.E)
        return TransitionBatch(
            actor_id=ACTOR,
            policy_version=3,
            seq=seed,
            obs=obs,
            action=action,
            reward=rng.standard_normal(shape).astype(np.float32),
            next_obs=np.roll(obs, -1, axis=0),
            terminated=done,
            truncated=np.zeros(shape, bool),
            episode_return=rng.standard_normal(self.episodes),
            episode_length=np.full(self.episodes, max(1, self.T * self.E // self.episodes)),
            episode_success=(rng.random(self.episodes) < 0.5).astype(np.float32),
        )


def pickcube_obs_shape() -> tuple[int, ...]:
    """The state observation shape of PickCube-v1, read from the env (CPU sim).

    In a subprocess from the repository root: there ``envs`` is the package,
    not ``benchmarks/envs.py``, and SAPIEN stays out of the timed process.
    """
    code = (
        "import envs; e = envs.make('PickCube-v1', action_mode='delta', seed=0); "
        "print('obs_shape', *e.observation_space.shape); e.close()"
    )
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=root, capture_output=True, text=True, check=True
    )
    line = next(x for x in out.stdout.splitlines() if x.startswith("obs_shape "))
    return tuple(int(s) for s in line.split()[1:])


def workloads(pickcube_obs: tuple[int, ...]) -> dict[str, Workload]:
    return {
        "pickcube": Workload(
            f"PickCube-v1 state (obs {pickcube_obs}, action 8)",
            TransitionSpec(pickcube_obs, 8, ppo=False, quaternion_slot=(3, 7)),
            T=256,
            E=1,
            episodes=5,
            capacity=200_000,
        ),
        "pickcube-1024": Workload(
            f"PickCube-v1 state, 1024 per batch (obs {pickcube_obs}, action 8)",
            TransitionSpec(pickcube_obs, 8, ppo=False, quaternion_slot=(3, 7)),
            T=1024,
            E=1,
            episodes=20,
            capacity=200_000,
        ),
        "wahba": Workload(
            "Wahba (obs (32, 6), action 4)",
            TransitionSpec((32, 6), 4, ppo=False, quaternion_slot=(0, 4)),
            T=32,
            E=8,
            episodes=256,
            capacity=20_000,
        ),
    }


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
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=3000, help="messages per Zenoh run")
    parser.add_argument("--trials", type=int, default=3, help="Zenoh runs per variant")
    parser.add_argument("--skip-zenoh", action="store_true", help="ingest only")
    parser.add_argument("--obs", type=int, default=None, help="PickCube obs size (default: read)")
    parser.add_argument(
        "--publish", nargs=2, metavar=("WORKLOAD", "VARIANT"), help=argparse.SUPPRESS
    )
    parser.add_argument("--connect", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.publish:
        publish(*args.publish, args.connect, args.messages, args.obs)
        return
    obs = (args.obs,) if args.obs else pickcube_obs_shape()
    ws = workloads(obs)
    names = [n for n in SECTIONS if not (args.skip_zenoh and n == "zenoh")]
    for name in names:
        print(SECTIONS[name](args, ws), end="\n\n", flush=True)


if __name__ == "__main__":
    main()
