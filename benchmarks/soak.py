"""Soak: two actors at full rate against one learner for minutes; memory, books, latency.

A router, a learner and two actors run as processes on this host (loopback,
a free port), as ``bpp launch`` runs them, with the actors unpaced
(``actor.max_unconsumed=null``): they step as fast as they can, and the
learner takes what its rate limiter allows and drops the rest, counted. The
learner and actors are the real services (``LearnerService``,
``ActorService`` over Zenoh), each with one hook that notes a time:

- the learner notes ``time.monotonic_ns`` before encoding each version it
  publishes; each actor notes when it decoded a version (``time.monotonic_ns``
  is one clock for every process of a host). The broadcast latency of
  version ``v`` is the time until the actor had decoded ``v`` or a newer one
  (superseded versions are skipped, as actors do); versions published in the
  first ``--warmup-s`` and the last 2 s are left out.
- every ``--sample-s`` seconds the resident set size (``VmRSS``) of the
  learner and of each actor is read from ``/proc``. The growth is the
  largest sample after ``--warmup-s`` minus the first sample after it.

At the end the actors are stopped (SIGTERM: each flushes its outbox, counts
what it could not send, and writes its final counters), then, 2 s later, the
learner (SIGTERM: it checkpoints). For each actor the books must close:

    sent (batches numbered) = received by the learner + dropped by the actor (counted)
                              + unexplained

where *dropped by the actor* is its outbox's transition drops plus
``dropped/no_learner``, and *unexplained* (batches neither received nor
counted by anyone) must be 0; the learner's own view (``lost/gaps`` and the
batches after the last one received) must not exceed the actor's drops. It
equals them unless the actor dropped batches before the first one the learner
received (an outbox filling at start-up): the learner cannot see those.
``rejected`` (frames that failed validation, in the learner and in the
actors) must be 0.

Run from the repository root: ``PYTHONPATH=. python -m benchmarks.soak [--minutes 10]
[--seconds S] [--config configs/wahba_sac_bpp.yaml] [--set key=value ...] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
ACTORS = 2
#: Settings of every soak run: unpaced actors, a replay that fills in the first minute,
#: no evaluations, a run that does not end by itself.
SOAK_SETS = (
    "actor.max_unconsumed=null",
    "sac.buffer_size=5000",
    "total_steps=1000000000",
    "eval_every=0",
    "checkpoint_every=0",
    "learner.metrics_every_s=1.0",
    "progress=false",
)

WARM_KERNELS = "from bpp import kernels; [kernels.load(k) for k in kernels.available_kernels()]"


# ---- workers (each its own process) ---------------------------------------------------------
def learner_worker(config_path: str, sets: list[str], out: Path) -> None:
    """A :class:`LearnerService` noting each publish in ``out/published.txt``; on SIGTERM it
    checkpoints, then writes its final metrics to ``out/learner.json``."""
    from services.config import load_config
    from services.learner_service import LearnerService
    from services.process import service_process
    from services.transport import ZenohTransport

    published = (out / "published.txt").open("w")

    class SoakLearner(LearnerService):
        def publish_weights(self) -> bool:
            t = time.monotonic_ns()  # before the encode: it is part of the broadcast
            if super().publish_weights():
                published.write(f"{self.learner.version} {t}\n")
                return True
            return False

    config = load_config(config_path, sets)
    stop = service_process("learner", config.threads)
    transport = ZenohTransport.open(config.run_id, config.transport, stop=stop)
    try:
        service = SoakLearner(config, transport, overwrite=True)
        service.run(stop)
        metrics = service.metrics()
        service.close()
    finally:
        transport.close()
        published.close()
    (out / "learner.json").write_text(json.dumps(metrics))
    os._exit(0)  # torch's interpreter teardown takes seconds on a busy machine


def actor_worker(config_path: str, sets: list[str], out: Path, index: int) -> None:
    """An :class:`ActorService` noting each decoded version in ``out/received<i>.txt``; on
    SIGTERM it closes (flushing its outbox) and writes its metrics to ``out/actor<i>.json``."""
    from services.actor_service import ActorService
    from services.config import load_config
    from services.process import service_process
    from services.transport import ZenohTransport

    received = (out / f"received{index}.txt").open("w", buffering=1)  # lines, for the parent

    class SoakActor(ActorService):
        def _on_weights(self, payload: bytes) -> None:
            super()._on_weights(payload)
            t = time.monotonic_ns()
            with self._lock:
                latest = self._latest
            if latest is not None:
                received.write(f"{latest.version} {t}\n")

    config = load_config(config_path, sets)
    stop = service_process(f"actor{index}", config.actor.threads)
    transport = ZenohTransport.open(config.run_id, config.transport, stop=stop)
    try:
        service = SoakActor(config, transport, index)
        service.run(stop)
        service.close()
        metrics = service.metrics()
    finally:
        transport.close()
        received.close()
    (out / f"actor{index}.json").write_text(json.dumps(metrics))
    os._exit(0)


# ---- the run -------------------------------------------------------------------------------
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def status_field(pid: int, field: str) -> int | None:
    """The number of ``field`` in ``/proc/<pid>/status`` (None once ``pid`` is gone)."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(f"{field}:"):
                return int(line.split()[1])
    except FileNotFoundError:
        pass
    return None


def rss_mb(pid: int) -> float:
    """Resident set size of ``pid`` in MiB (NaN once it is gone)."""
    kib = status_field(pid, "VmRSS")
    return math.nan if kib is None else kib / 1024


def stop(proc: subprocess.Popen, grace_s: float) -> int:
    """SIGTERM ``proc``'s process group; SIGKILL after ``grace_s``; its exit status."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        return proc.wait(grace_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        return proc.wait(10)


def read_times(path: Path) -> np.ndarray:
    """``(n, 2)`` int64 ``[version, t_ns]`` rows of a worker's notes."""
    rows = [line.split() for line in path.read_text().splitlines() if line.strip()]
    return np.array(rows, dtype=np.int64).reshape(-1, 2)


def broadcast_ms(published: np.ndarray, received: np.ndarray, t0: int, t1: int) -> np.ndarray:
    """Per version published in ``[t0, t1]`` (version > 0): ms until the actor had decoded
    it or a newer one; versions it never reached are left out."""
    if not len(received):
        return np.empty(0)
    order = np.argsort(received[:, 0], kind="stable")
    versions, times = received[order, 0], received[order, 1]
    first_from = np.minimum.accumulate(times[::-1])[::-1]  # min time over versions >= v[i]
    out = []
    for v, t in published:
        if v <= 0 or not t0 <= t <= t1:
            continue
        i = np.searchsorted(versions, v, side="left")
        if i < len(versions):
            out.append((first_from[i] - t) / 1e6)
    return np.asarray(out)


def soak(
    seconds: float,
    config: str,
    sets: Sequence[str],
    out: Path,
    sample_s: float,
    warmup_s: float,
) -> dict[str, Any]:
    """Run the soak (see the module doc) for ``seconds``; returns the report's numbers."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    all_sets = [
        *SOAK_SETS,
        *sets,
        f"output_dir={out / 'runs'}",
        "run_id=soak",
        "transport.mode=client",
        f"transport.connect=[{endpoint}]",
    ]
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    procs: dict[str, subprocess.Popen] = {}
    logs = (out / "soak.log").open("w")

    def spawn(name: str, argv: list[str]) -> subprocess.Popen:
        proc = subprocess.Popen(
            [sys.executable, *argv],
            cwd=REPO,
            env=env,
            stdout=logs,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        procs[name] = proc
        return proc

    worker = ["-m", "benchmarks.soak", "--worker"]
    samples: list[dict[str, float]] = []
    # Build (or find cached) the C++ kernels first, so no service compiles one mid-run.
    subprocess.run([sys.executable, "-c", WARM_KERNELS], cwd=REPO, env=env, check=True)
    try:
        spawn("router", ["-m", "services.cli", "router", "--listen", endpoint])
        spawn("learner", [*worker, "learner", config, json.dumps(all_sets), str(out)])
        for i in range(ACTORS):
            spawn(f"actor{i}", [*worker, f"actor{i}", config, json.dumps(all_sets), str(out)])
        # The clock starts when every actor has its first weights.
        deadline = time.monotonic() + 180
        notes = [out / f"received{i}.txt" for i in range(ACTORS)]
        while not all(p.exists() and p.stat().st_size > 0 for p in notes):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"the soak did not start; see {out / 'soak.log'}")
            time.sleep(0.2)
        start_ns = time.monotonic_ns()
        start = time.monotonic()
        while (elapsed := time.monotonic() - start) < seconds:
            if any(p.poll() is not None for p in procs.values()):
                raise RuntimeError(f"a process of the soak died; see {out / 'soak.log'}")
            row = {"t_s": elapsed}
            for name in ("learner", *(f"actor{i}" for i in range(ACTORS))):
                row[name] = rss_mb(procs[name].pid)
            samples.append(row)
            time.sleep(min(sample_s, max(seconds - elapsed, 0.0)))
        end_ns = time.monotonic_ns()
        statuses = {f"actor{i}": stop(procs[f"actor{i}"], 30) for i in range(ACTORS)}
        time.sleep(2.0)  # frames in flight reach the learner
        statuses["learner"] = stop(procs["learner"], 60)
    finally:
        for proc in procs.values():
            stop(proc, 10)
        logs.close()
    learner = json.loads((out / "learner.json").read_text())
    published = read_times(out / "published.txt")
    t0, t1 = start_ns + int(warmup_s * 1e9), end_ns - int(2e9)
    report: dict[str, Any] = {
        "seconds": seconds,
        "statuses": statuses,
        "samples": samples,
        "learner": {
            k: learner[k]
            for k in (
                "n_updates",
                "version",
                "batches_received",
                "dropped/queue",
                "lost/gaps",
                "rejected_total",
                "updates_per_s",
                "env_steps_per_s",
            )
        },
        "actors": {},
    }
    later = [s for s in samples if s["t_s"] >= warmup_s] or samples[-1:]
    report["rss_growth_mb"] = {
        name: max(s[name] for s in later) - later[0][name]
        for name in ("learner", *(f"actor{i}" for i in range(ACTORS)))
    }
    latencies = []
    for i in range(ACTORS):
        name = f"actor{i}"
        actor = json.loads((out / f"{name}.json").read_text())
        sent = int(actor["batches_sent"])
        dropped = int(actor.get("dropped/outbox/transitions", 0) + actor["dropped/no_learner"])
        received = int(learner.get(f"received/{name}", 0))
        gaps = int(learner.get(f"lost/gaps/{name}", 0))
        tail = sent - int(learner.get(f"next_seq/{name}", 0))
        lat = broadcast_ms(published, read_times(out / f"received{i}.txt"), t0, t1)
        latencies.append(lat)
        report["actors"][name] = {
            "sent": sent,
            "received": received,
            "dropped": dropped,
            "unexplained": sent - received - dropped,
            "learner_gaps_and_tail": gaps + tail,
            "rejected_weights": int(
                sum(v for k, v in actor.items() if k.startswith("rejected_weights/"))
            ),
            "steps_per_s": actor["steps_per_s"],
        }
    lat = np.concatenate(latencies)
    report["broadcast_ms"] = {
        "versions": int(lat.size),
        "p50": float(np.percentile(lat, 50)) if lat.size else math.nan,
        "p99": float(np.percentile(lat, 99)) if lat.size else math.nan,
        "max": float(lat.max()) if lat.size else math.nan,
    }
    report["rejected"] = int(learner["rejected_total"]) + sum(
        a["rejected_weights"] for a in report["actors"].values()
    )
    return report


def markdown(report: dict[str, Any]) -> str:
    """The report as the tables of benchmarks/README.md."""
    lines = ["| t (s) | learner RSS (MiB) | " + " | ".join(
        f"actor{i} RSS (MiB)" for i in range(ACTORS)) + " |"]  # fmt: skip
    lines.append("|---" * (ACTORS + 2) + "|")
    samples = report["samples"]
    step = max(1, len(samples) // 10)
    for s in [*samples[::step], *([samples[-1]] if (len(samples) - 1) % step else [])]:
        cells = [f"{s['t_s']:.0f}", f"{s['learner']:.0f}"]
        cells += [f"{s[f'actor{i}']:.0f}" for i in range(ACTORS)]
        lines.append("| " + " | ".join(cells) + " |")
    growth = report["rss_growth_mb"]
    lines += ["", "RSS growth after the warm-up (MiB): " + ", ".join(
        f"{k} {v:+.1f}" for k, v in growth.items())]  # fmt: skip
    lines += [
        "",
        "| actor | sent | received | dropped (counted by the actor) | unexplained | "
        "learner's gaps + tail | env steps/s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, a in report["actors"].items():
        lines.append(
            f"| {name} | {a['sent']} | {a['received']} | {a['dropped']} | {a['unexplained']} "
            f"| {a['learner_gaps_and_tail']} | {a['steps_per_s']:.0f} |"
        )
    b, learner = report["broadcast_ms"], report["learner"]
    lines += [
        "",
        f"Learner: {learner['n_updates']:.0f} updates ({learner['updates_per_s']:.1f}/s), "
        f"{learner['batches_received']:.0f} batches received, {learner['dropped/queue']:.0f} "
        f"dropped by its queue (counted); rejected {report['rejected']}.",
        f"Weight broadcast ({b['versions']} versions): p50 {b['p50']:.1f} ms, "
        f"p99 {b['p99']:.1f} ms, max {b['max']:.1f} ms.",
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["--worker"]:
        role, config, sets, out = argv[1], argv[2], json.loads(argv[3]), Path(argv[4])
        if role == "learner":
            learner_worker(config, sets, out)
        else:
            actor_worker(config, sets, out, int(role.removeprefix("actor")))
        return
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--seconds", type=float, default=None, help="overrides --minutes")
    parser.add_argument("--config", default="configs/wahba_sac_bpp.yaml")
    parser.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--sample-s", type=float, default=5.0)
    parser.add_argument("--warmup-s", type=float, default=60.0)
    parser.add_argument("--json", type=Path, default=None, help="also write the report here")
    parser.add_argument("--out", type=Path, default=None, help="keep logs and notes here")
    args = parser.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else 60.0 * args.minutes
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        report = soak(seconds, args.config, args.sets, args.out, args.sample_s, args.warmup_s)
    else:
        with tempfile.TemporaryDirectory(prefix="bpp-soak-") as tmp:
            report = soak(seconds, args.config, args.sets, Path(tmp), args.sample_s, args.warmup_s)
    if args.json is not None:
        args.json.write_text(json.dumps(report, indent=1))
    print(markdown(report))


if __name__ == "__main__":
    main()
