"""The scale simulator (benchmarks/scale.py): 32 identities against a real router and learner.

The slow test runs the simulator for a 20 s window on the tiny Wahba config and
checks what it measured: every identity received weights, decoded every
frame of the learner's, and has balanced books (each batch it numbered
reached the learner or was dropped and counted by it, and the learner's gaps
and tail are exactly those drops); every process it started has ended and no
router port is left listening. The fast tests show that the books and the
latency analysis catch what they are meant to.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from service_procs import ROOT
from tiny_config import tiny_config

from benchmarks.scale import _book_totals, books, latencies, listening

N = 32


@pytest.mark.slow
def test_32_identities_get_weights_and_keep_their_books(tmp_path):
    pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
    # Paced, so that every identity subscribes to its acknowledgements too.
    config = tiny_config(tmp_path, "scale", 0, actor={"steps_per_batch": 2, "max_unconsumed": 2})
    path = tmp_path / "tiny.json"
    path.write_text(json.dumps(config.model_dump(mode="json")))
    out = tmp_path / "out"
    command = [sys.executable, "-m", "benchmarks.scale", "--actors", str(N), "--seconds", "20"]
    command += ["--config", str(path), "--out", str(out), "--runs", str(tmp_path / "runs")]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    # Generous: a loaded 2-core machine starts 4 Python processes and 32 sessions slowly.
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stdout[-4000:] + done.stderr[-4000:]
    report = json.loads((out / "scale.json").read_text())
    assert (out / "scale.md").read_text().startswith("# Scale")
    assert (out / "scale.png").stat().st_size > 0
    summary, raw = report["summaries"][0], report["raw"][0]
    identities = {name: x for w in raw["workers"].values() for name, x in w.items()}
    assert sorted(identities) == sorted(f"actor{i}" for i in range(N))
    for name, x in identities.items():
        counters = x["counters"]
        assert counters["weights"] > 0, (name, counters)  # broadcasts, not only the join reply
        assert counters["acks"] > 0, (name, counters)
        assert counters["bad_weights"] == counters["bad_acks"] == 0, (name, counters)
    assert summary["join_failures"] == [] and summary["identities"]["without_weights"] == []
    assert summary["identities"]["bad_frames"] == 0
    assert summary["weights"]["pairs"] > 0 and np.isfinite(summary["weights"]["p99_ms"])
    by_identity = summary["books_by_identity"]
    assert sorted(by_identity) == sorted(identities)
    for name, b in by_identity.items():
        assert b["sent"] > 0 and b["missing"] == 0, (name, b)
        assert b["unexplained"] == 0 and b["learner_view"] == 0, (name, b)
    assert summary["books"]["unbalanced"] == 0
    assert summary["updates_per_s"] > 0 and summary["ingest_per_s"] > 0
    # Everything it started has ended, and its routers' ports are free.
    assert set(summary["statuses"].values()) == {0}, summary["statuses"]
    assert raw["cleanup"]["groups_left"] == [] and raw["cleanup"]["ports_listening"] == []
    for name, pid in raw["cleanup"]["pids"].items():
        assert not _ours(pid), name
    ports = [int(e.rpartition(":")[2]) for e in raw["cleanup"]["endpoints"]]
    assert len(ports) == 1 and listening(ports) == []


def _ours(pid: int) -> bool:
    """Whether process ``pid`` is alive and one of the run's (its number may be reused)."""
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            cmdline = f.read()
    except FileNotFoundError:
        return False
    return b"benchmarks.scale" in cmdline or b"services.cli" in cmdline


def test_books_catch_a_missing_identity_and_a_batch_lost_on_the_way():
    sent = {
        "actor0": {"sent": 5, "dropped": 0},  # one batch neither received nor counted
        "actor1": {"sent": 4, "dropped": 1},  # balanced: its drop is the learner's gap
        "actor2": {"sent": 3, "dropped": 0},  # the learner has no books of it
    }
    learner = {
        "received/actor0": 4.0, "lost/gaps/actor0": 1.0, "next_seq/actor0": 5.0,
        "received/actor1": 3.0, "lost/gaps/actor1": 1.0, "next_seq/actor1": 4.0,
    }  # fmt: skip
    b = books(sent, learner)
    assert b["actor0"]["unexplained"] == 1 and b["actor0"]["learner_view"] == 1
    assert b["actor1"]["unexplained"] == 0 and b["actor1"]["learner_view"] == 0
    assert b["actor2"]["missing"] == 1 and b["actor2"]["unexplained"] == 3
    assert _book_totals(b)["unbalanced"] == 2


def test_latency_skips_superseded_versions_and_counts_the_missed():
    # Versions 1, 2, 3 published at 10.0, 10.1, 10.2 s. Identity 0 got 1 late (60 ms) and
    # then only 3 (2 superseded); identity 1 got 1 and nothing later.
    rows = [
        [0, 0, 1, 10.0, 10.06],
        [0, 0, 3, 10.2, 10.21],
        [1, 0, 1, 10.0, 10.005],
        [2, 0, 2, 10.1, 10.15],
    ]
    joined = {0: [[9.0, 20.0]], 1: [[9.0, 20.0]]}
    result = latencies(np.array(rows), joined, t0=9.5, t1=20.0)
    # Identity 0: 60, 110 (2 waits for 3), 10 ms; identity 1: 5 ms, then 2 and 3 missed.
    assert result["pairs"] == 4 and result["missed"] == 2
    assert result["max_ms"] == pytest.approx(110.0, abs=1e-3)
    assert result["versions_in_window"] == 3
