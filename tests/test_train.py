"""Single-process training: determinism, resume, the CLI, ``make run``/``make resume``, and a
short learning test."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from envs import WahbaBatch
from services.checkpoint import load_checkpoint
from services.cli import main
from services.config import ConfigError, RunConfig, validate_config
from services.learner_service import EVAL_ACTOR_INDEX
from services.rollout import EnvGroup, evaluate
from services.train import train

NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8, 16], "head_widths": [16], "features_dim": 16},
    "hidden": [16],
}
#: Fields of a metrics record that measure time, not the run, and the learner's
#: incarnation (one more after each resume).
TIMING = ("wall_s", "steps_per_s", "env_steps_per_s", "updates_per_s", "incarnation",
          "loop_max_s", "loop_recent_max_s", "put_max_s", "put_recent_max_s")  # fmt: skip
#: The learning test: Wahba over all of SO(3) (target angles up to MAX_ANGLE degrees),
#: LEARN_STEPS env steps of one env with LEARN_MATCHES vector pairs, SAC with LEARN_SAC.
MAX_ANGLE = 180.0
LEARN_STEPS = 8000
LEARN_MATCHES = 32
#: One env, train_freq=1, gradient_steps=1: one gradient step per transition, whether
#: SAC's schedule counts env steps or vector steps.
LEARN_SAC = {
    "learning_rate": 1e-3,
    "buffer_size": 20_000,
    "batch_size": 64,
    "learning_starts": 256,
    "train_freq": 1,
    "gradient_steps": 1,
    "n_critics": 1,
    "ent_coef": "auto_0.01",
    "net": {
        "encoder": "pointnet",
        "pointnet": {"conv_widths": [16, 32, 64], "head_widths": [64], "features_dim": 64},
        "hidden": [64, 64],
    },
}
#: The learned mode's mean angle error must be below this fraction of the identity's.
LEARNED_FRACTION = 0.85


def tiny(tmp_path, algo, run_id="run", **top):
    head = "bpp_rotation" if algo == "sac" else "gpp_rotation"
    data = {
        "run_id": run_id,
        "seed": 3,
        "env": {"num_envs": 4, "wahba": {"n_matches": 8}},
        "algo": algo,
        "head": {"kind": head},
        "sac": {"buffer_size": 500, "batch_size": 16, "learning_starts": 16, "net": NET},
        "ppo": {"n_steps": 8, "batch_size": 16, "n_epochs": 2, "net": NET},
        "eval_every": 32,
        "eval_episodes": 20,
        "log_every": 16,
        "output_dir": str(tmp_path),
        "progress": False,
        **top,
    }
    return validate_config(data)


def records(run_dir):
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(x).items() if k not in TIMING} for x in lines]


def final_weights(run_dir):
    state, meta = load_checkpoint(run_dir)
    policy = state["learner"]["algo"]["policy"]
    return meta, {k: v.clone() for k, v in policy.items()}


@pytest.mark.parametrize("algo,total", [("sac", 96), ("ppo", 128)])
def test_resumed_run_reaches_the_same_numbers_as_an_uninterrupted_one(tmp_path, algo, total):
    torch.set_num_threads(1)
    whole = train(tiny(tmp_path, algo, "whole", total_steps=total))
    train(tiny(tmp_path, algo, "split", total_steps=total // 2))
    resumed = train(tiny(tmp_path, algo, "split", total_steps=total), resume=True)
    assert whole["steps"] == resumed["steps"] == total
    assert whole["version"] == resumed["version"] > 0
    assert json.dumps(whole["eval"]) == json.dumps(resumed["eval"])  # NaN-aware equality
    meta_a, w_a = final_weights(tmp_path / "whole")
    meta_b, w_b = final_weights(tmp_path / "split")
    assert meta_a["weights_version"] == meta_b["weights_version"]
    for name, t in w_a.items():
        assert torch.equal(t, w_b[name]), name
    # The split run evaluates at the end of its first leg too (eval_every is 32).
    half = total // 2
    extra_eval = half % 32 != 0
    rec_a = records(tmp_path / "whole")
    rec_b = [
        r
        for r in records(tmp_path / "split")
        if not (extra_eval and r["kind"] == "eval" and r["step"] == half)
    ]
    assert rec_a == rec_b
    # Training changed the policy: the numbers compared above are not initial values.
    train(tiny(tmp_path, algo, "short", total_steps=total // 4))
    _, w_short = final_weights(tmp_path / "short")
    assert any(not torch.equal(w_short[k], w_a[k]) for k in w_a)


def test_resume_refuses_a_changed_config_and_a_fresh_run_refuses_an_old_one(tmp_path):
    torch.set_num_threads(1)
    train(tiny(tmp_path, "sac", total_steps=32))
    with pytest.raises(ConfigError, match="seed"):
        train(tiny(tmp_path, "sac", total_steps=64, seed=4), resume=True)
    with pytest.raises(ConfigError, match="--resume"):
        train(tiny(tmp_path, "sac", total_steps=64))
    summary = train(tiny(tmp_path, "sac", total_steps=32), overwrite=True)
    assert summary["steps"] == 32


def test_resume_takes_a_checkpoint_from_before_a_config_field_existed(tmp_path):
    """A field added to the code since the checkpoint (saved config without it) takes its
    default: not a change that refuses the resume."""
    torch.set_num_threads(1)
    train(tiny(tmp_path, "sac", total_steps=32))
    (document,) = (tmp_path / "run" / "checkpoints").glob("step_*/state.json")
    saved = json.loads(document.read_text())
    del saved["metadata"]["config"]["env"]["fault_at_step"]  # as written before it existed
    document.write_text(json.dumps(saved))
    assert train(tiny(tmp_path, "sac", total_steps=64), resume=True)["steps"] == 64


def test_resume_of_a_bingham_run_from_before_align_samples_keeps_its_random_signs(tmp_path):
    """A checkpoint without ``head.align_samples`` drew either sign: resuming it under the new
    default (aligned) is refused, and resuming with ``align_samples: false`` goes on."""
    torch.set_num_threads(1)
    train(tiny(tmp_path, "sac", total_steps=32))
    (document,) = (tmp_path / "run" / "checkpoints").glob("step_*/state.json")
    saved = json.loads(document.read_text())
    del saved["metadata"]["config"]["head"]["align_samples"]
    document.write_text(json.dumps(saved))
    with pytest.raises(ConfigError, match="differs from the checkpointed run in head"):
        train(tiny(tmp_path, "sac", total_steps=64), resume=True)
    old = tiny(tmp_path, "sac", total_steps=64).model_dump()
    old["head"]["align_samples"] = False
    assert train(RunConfig.model_validate(old), resume=True)["steps"] == 64


def test_resume_of_a_bingham_run_from_before_z_bound_and_frame_keeps_its_parameterisation(
    tmp_path,
):
    """A checkpoint without ``head.z_bound``, ``head.frame`` and ``head.frame_offset`` clamped z
    and took Gram-Schmidt of the raw outputs: resuming it with another bound or frame, or with
    today's defaults (the restoring bound and frame offset 1), is refused (the message names
    the head); resuming with the paper's map goes on, as does a new field of SAC whose default
    keeps the old behaviour (``sac.alpha_learning_rate``)."""
    torch.set_num_threads(1)
    paper = {"kind": "bpp_rotation", "z_bound": "clamp", "frame_offset": 0.0}
    train(tiny(tmp_path, "sac", total_steps=32, head=paper))
    (document,) = (tmp_path / "run" / "checkpoints").glob("step_*/state.json")
    saved = json.loads(document.read_text())
    for key in ("z_bound", "frame", "frame_offset"):
        del saved["metadata"]["config"]["head"][key]
    del saved["metadata"]["config"]["sac"]["alpha_learning_rate"]
    document.write_text(json.dumps(saved))
    for head in ({"z_bound": "restoring"}, {"frame": "polar"}, {"frame_offset": 1.0}):
        changed = tiny(tmp_path, "sac", total_steps=64, head={**paper, **head})
        with pytest.raises(ConfigError, match="differs from the checkpointed run in head"):
            train(changed, resume=True)
    defaults = tiny(tmp_path, "sac", total_steps=64)
    assert (defaults.head.z_bound, defaults.head.frame_offset) == ("restoring", 1.0)
    with pytest.raises(ConfigError, match="differs from the checkpointed run in head"):
        train(defaults, resume=True)
    assert train(tiny(tmp_path, "sac", total_steps=64, head=paper), resume=True)["steps"] == 64


def test_a_gaussian_run_saved_under_the_papers_bingham_defaults_resumes(tmp_path):
    """A GPP run saved before the Bingham defaults changed holds ``z_bound: clamp`` and
    ``frame_offset: 0``, which do nothing for its head: resuming it with today's defaults is
    no change of the run."""
    torch.set_num_threads(1)
    paper = {"kind": "gpp_rotation", "z_bound": "clamp", "frame_offset": 0.0}
    train(tiny(tmp_path, "ppo", total_steps=32, head=paper))
    assert train(tiny(tmp_path, "ppo", total_steps=64), resume=True)["steps"] == 64


def test_cli_trains_and_writes_the_run_directory(tmp_path, capsys):
    torch.set_num_threads(1)
    config = tmp_path / "c.yaml"
    config.write_text(json.dumps(tiny(tmp_path, "sac").model_dump(mode="json")))  # JSON is YAML
    assert main(["train", "--config", str(config), "--set", "total_steps=24"]) == 0
    out = capsys.readouterr().out
    assert "done: 24 env steps" in out and "final eval" in out
    run_dir = tmp_path / "run"
    assert (run_dir / "config.yaml").is_file() and (run_dir / "checkpoints" / "latest").is_file()
    # A train record every log_every (16) steps, and a last one at the end of the run.
    assert [(r["kind"], r["step"]) for r in records(run_dir)] == [
        ("train", 16), ("train", 24), ("eval", 24),
    ]  # fmt: skip
    assert main(["train", "--config", str(config)]) == 2
    assert "--resume" in capsys.readouterr().err


REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("make") is None, reason="needs make, for the README's commands")
def test_make_resume_continues_an_interrupted_make_run(tmp_path, free_port):
    """The README's recovery path: ``make run`` (the service), Ctrl-C after a checkpoint,
    ``make resume``."""
    venv = Path(sys.executable).parent.parent
    if not (venv / "bin" / "bpp").is_file():
        pytest.skip(f"no bpp console script in {venv} (pip install -e . there)")
    data = tiny(tmp_path, "sac", total_steps=10**6, checkpoint_every=256, eval_every=0)
    config = tmp_path / "tiny.yaml"
    config.write_text(json.dumps(data.model_dump(mode="json")))  # JSON is YAML
    runs = tmp_path / "runs"
    # No stray config variables, and no flags of a `make test` this runs under.
    inherited = ("MAKEFLAGS", "MFLAGS", "MAKELEVEL")
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("BPP_")}
    env = {k: v for k, v in env.items() if k not in inherited}
    # `-o setup`: the environment this test runs in is the set-up one.
    make = [
        "make", "-s", "-o", "setup", f"VENV={venv}", f"CONFIG={config}", f"RUNS={runs}",
        f"ROUTER=tcp/127.0.0.1:{free_port}",
    ]  # fmt: skip

    nothing = subprocess.run([*make, "resume"], cwd=REPO, env=env, capture_output=True, text=True)
    assert nothing.returncode != 0 and "no run of" in nothing.stderr

    log = tmp_path / "make-run.log"
    with log.open("w") as out:
        run = subprocess.Popen(
            [*make, "run"], cwd=REPO, env=env, stdout=out, stderr=out, start_new_session=True
        )
    try:
        deadline = time.monotonic() + 120
        while not list(runs.glob("tiny-*/checkpoints/latest")):
            assert run.poll() is None, log.read_text()
            assert time.monotonic() < deadline, "no checkpoint within 120 s"
            time.sleep(0.2)
        os.killpg(run.pid, signal.SIGINT)  # what Ctrl-C in the terminal sends
        run.wait(timeout=60)
    finally:
        if run.poll() is None:
            os.killpg(run.pid, signal.SIGKILL)
            run.wait()
    assert "[launch]" in log.read_text()
    (run_dir,) = runs.glob("tiny-*")
    # The launch's dashboard recorded the run, and stopped after the learner.
    assert (run_dir / "dashboard.rrd").stat().st_size > 0, log.read_text()
    assert "[dashboard] " in log.read_text() and "dashboard: closed" in log.read_text()
    _, meta = load_checkpoint(run_dir)
    interrupted_at = meta["steps"]
    assert 256 <= interrupted_at < 10**6
    # An older run of the same config: `make resume` must pick the newest.
    (runs / "tiny-20000101-000000").mkdir()

    target = interrupted_at + 512
    resumed = subprocess.run(
        [*make, "resume"],
        cwd=REPO,
        env={**env, "BPP_TOTAL_STEPS": str(target)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert f"environment overrides: total_steps={target} (BPP_TOTAL_STEPS)" in resumed.stderr
    done = int(resumed.stdout.split("done: ")[1].split()[0])
    batch = data.actor.steps_per_batch * data.env.num_envs  # the learner takes whole batches
    assert target <= done < target + batch
    assert f"run directory: {run_dir}" in resumed.stdout
    _, meta = load_checkpoint(run_dir)
    assert meta["incarnation"] >= 1 and meta["steps"] == done
    steps = [r["step"] for r in records(run_dir) if r["kind"] == "train"]
    assert steps == sorted(steps) and steps[-1] == done  # cut back, then continued
    assert (run_dir / "dashboard-1.rrd").stat().st_size > 0  # the resume's own recording


class IdentityPolicy(torch.nn.Module):
    """Acts with the identity rotation whatever it observes."""

    def act(self, obs: torch.Tensor, deterministic: bool = True) -> torch.Tensor:
        action = torch.zeros(obs.shape[0], 4)
        action[:, 0] = 1.0
        return action


@pytest.mark.slow
def test_sac_bpp_on_wahba_reads_its_observations(tmp_path):
    """The mode's mean angle error must be well below the best a blind policy can do.

    The targets' axes are uniform and their angles uniform on [0, MAX_ANGLE]: symmetric about
    the identity and thinning out with the angle. So a policy that ignores its observation, whose
    mode is one fixed rotation, does best with the identity, whose error is each target's own
    angle (mean MAX_ANGLE / 2). A uniformly random action errs by pi/2 + 2/pi (126.5 degrees).
    Passing needs mode actions that depend on the observed vector pairs.
    """
    torch.set_num_threads(1)
    config = tiny(
        tmp_path,
        "sac",
        total_steps=LEARN_STEPS,
        eval_every=0,
        eval_episodes=500,
        env={"num_envs": 1, "wahba": {"n_matches": LEARN_MATCHES, "max_angle_deg": MAX_ANGLE}},
        sac=LEARN_SAC,
    )
    summary = train(config)
    episodes = EnvGroup(
        WahbaBatch(config.eval_episodes, config.env.wahba), config.seed, EVAL_ACTOR_INDEX
    )
    identity = evaluate(IdentityPolicy(), episodes, config.eval_episodes)["angle_error_deg"]
    learned = summary["eval"]["angle_error_deg"]
    assert learned < LEARNED_FRACTION * identity, (learned, identity)
    assert np.isfinite(summary["episode_return_mean"])
