"""The distributed service on loopback: router + learner + actors as real processes.

Each test starts its own router on a free port, ends every process it started
by its process group, and is bounded in time.
"""

import subprocess

import pytest
from service_procs import metrics_records, wait_for, write_config

pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")


@pytest.mark.slow
def test_router_learner_and_two_actors_train_together(procs, tmp_path, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port}"
    config = write_config(tmp_path / "c.yaml", "duo", tmp_path / "runs")
    link = ["--set", f"transport.connect=[{endpoint}]"]
    procs.start("router", "router", "--listen", endpoint)
    procs.start("learner", "learner", "--config", str(config), *link)
    for i in range(2):
        procs.start(f"actor{i}", "actor", "--config", str(config), "--index", str(i), *link)
    learner = procs.procs["learner"]
    try:
        learner.wait(150)  # bounded; a loaded 2-core machine needs more than a quiet one
    except subprocess.TimeoutExpired:
        raise AssertionError("learner did not finish:\n" + procs.log("learner")) from None
    assert learner.returncode == 0, procs.log("learner")
    for i in range(2):
        assert procs.stop(f"actor{i}") == 0, procs.log(f"actor{i}")
    assert procs.stop("router") == 0
    records = metrics_records(tmp_path / "runs" / "duo")
    train = [r for r in records if r["kind"] == "train"]
    last = train[-1]
    assert last["actors_seen"] == 2, last
    # SB3's schedule: one update per vector step (4 transitions) of an actor.
    assert last["n_updates"] == (1600 - 64) // 4 and last["version"] == last["n_updates"]
    # Paced actors (actor.max_unconsumed): nothing dropped on the way, nothing lost.
    assert last["rejected_total"] == 0 and last["lost/gaps"] == 0 and last["dropped/queue"] == 0
    # Actors acted with newer weights as they came: the recent batches were made by
    # policies at most a few hundred updates old, not by the first (version 0).
    assert 0 <= last["lag_min"] <= last["lag_mean"] <= last["lag_max"] < last["version"] / 2
    assert [r for r in records if r["kind"] == "eval"], "no final evaluation"
    assert (tmp_path / "runs" / "duo" / "checkpoints" / "latest").exists()
    for i in range(2):
        assert "acting with weights version" in procs.log(f"actor{i}")
    assert "actor actor0 joined" in procs.log("learner")


@pytest.mark.slow
def test_two_runs_on_one_router_never_see_each_other(procs, tmp_path, free_port):
    endpoint = f"tcp/127.0.0.1:{free_port}"
    link = ["--set", f"transport.connect=[{endpoint}]"]
    procs.start("router", "router", "--listen", endpoint)
    runs = {"alpha": 0, "beta": 5}  # run id -> the index of its one actor
    for run_id, index in runs.items():
        config = write_config(
            tmp_path / f"{run_id}.yaml", run_id, tmp_path / "runs", total_steps=800
        )
        procs.start(f"learner-{run_id}", "learner", "--config", str(config), *link)
        procs.start(
            f"actor-{run_id}", "actor", "--config", str(config), "--index", str(index), *link
        )
    for run_id in runs:
        learner = procs.procs[f"learner-{run_id}"]
        try:
            learner.wait(150)  # bounded; a loaded 2-core machine needs more than a quiet one
        except subprocess.TimeoutExpired:
            raise AssertionError(procs.log(f"learner-{run_id}")) from None
        assert learner.returncode == 0, procs.log(f"learner-{run_id}")
    for run_id, index in runs.items():
        last = [r for r in metrics_records(tmp_path / "runs" / run_id) if r["kind"] == "train"][-1]
        assert last["actors_seen"] == 1 and last["rejected_total"] == 0, last
        log = procs.log(f"learner-{run_id}")
        other = runs["beta" if run_id == "alpha" else "alpha"]
        assert f"actor actor{index} joined" in log
        assert f"actor{other} joined" not in log


@pytest.mark.slow
def test_sigterm_checkpoints_and_resume_continues_versions_and_incarnation(
    procs, tmp_path, free_port
):
    from services.checkpoint import load_checkpoint

    endpoint = f"tcp/127.0.0.1:{free_port}"
    link = ["--set", f"transport.connect=[{endpoint}]"]
    config = write_config(tmp_path / "c.yaml", "again", tmp_path / "runs", total_steps=100_000)
    run_dir = tmp_path / "runs" / "again"
    procs.start("router", "router", "--listen", endpoint)
    procs.start("learner", "learner", "--config", str(config), *link)
    procs.start("actor0", "actor", "--config", str(config), "--index", "0", *link)
    wait_for(
        lambda: any(r.get("n_updates", 0) > 50 for r in metrics_records(run_dir)),
        45,
        "the learner to train",
    )
    assert procs.stop("learner") == 0, procs.log("learner")
    _, meta = load_checkpoint(run_dir)
    assert meta["incarnation"] == 0 and meta["weights_version"] > 50
    first_version, first_steps = meta["weights_version"], meta["steps"]

    procs.start("learner2", "learner", "--config", str(config), *link, "--resume")
    wait_for(
        lambda: "following the restarted learner (incarnation 1" in procs.log("actor0"),
        45,
        "the actor to follow the resumed learner",
    )
    wait_for(
        lambda: any(
            r.get("incarnation") == 1 and r["n_updates"] > first_version + 20
            for r in metrics_records(run_dir)
        ),
        30,
        "the resumed learner to train on",
    )
    assert procs.stop("learner2") == 0, procs.log("learner2")
    _, meta = load_checkpoint(run_dir)
    assert meta["incarnation"] == 1
    assert meta["weights_version"] > first_version and meta["steps"] > first_steps
    assert "resumed" in procs.log("learner2")
