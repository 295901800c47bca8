"""The rerun dashboard: the probe message, what a recording holds (read back with rerun's own
reader), ``bpp dashboard`` beside a running service, and the served viewer in a real browser.

Every process a test starts runs in its own process group and is ended by it; every wait
is bounded. The browser test saves its screenshot under ``test-artifacts/`` (git-ignored).
"""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

rr = pytest.importorskip("rerun", reason="rerun-sdk is not installed")

from service_procs import wait_for  # noqa: E402

from services.config import validate_config  # noqa: E402
from services.dashboard import Dashboard, DashboardService, Outputs, open_recording  # noqa: E402
from services.learner import Learner  # noqa: E402
from services.learner_service import env_spaces  # noqa: E402
from services.messages import PolicyProbe  # noqa: E402
from services.probe import EvalTrace, Prober  # noqa: E402
from services.train import train  # noqa: E402
from services.transport import InProcessHub, InProcessTransport  # noqa: E402
from services.wire import Reason, WireError, decode_probe, encode_probe  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "test-artifacts"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8, 16], "head_widths": [16], "features_dim": 16},
    "hidden": [16],
}


def tiny(tmp_path: Path, run_id: str = "dash", **top):
    data = {
        "run_id": run_id,
        "seed": 2,
        "env": {"num_envs": 4, "wahba": {"n_matches": 8}},
        "algo": "sac",
        "head": {"kind": "bpp_rotation"},
        "sac": {"buffer_size": 500, "batch_size": 16, "learning_starts": 16, "net": NET},
        "total_steps": 96,
        "eval_every": 32,
        "eval_episodes": 20,
        "log_every": 16,
        "output_dir": str(tmp_path),
        "progress": False,
        **top,
    }
    return validate_config(data)


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """Rows by entity path (no leading slash), each a dict of columns, from rerun's reader."""
    out: dict[str, list[dict]] = {}
    for chunk in rr.chunk.RrdReader(str(path)).stream().to_chunks():
        columns = chunk.to_record_batch().to_pydict()
        n = len(next(iter(columns.values())))
        rows = out.setdefault(str(chunk.entity_path).lstrip("/"), [])
        rows.extend({k: v[i] for k, v in columns.items()} for i in range(n))
    return out


def series(rows: list[dict]) -> dict[int, float]:
    """``step -> value`` of a Scalars entity (the last value logged at a step)."""
    return {r["step"]: r["Scalars:scalars"][0] for r in sorted(rows, key=lambda r: r["step"])}


def texts(rows: list[dict]) -> list[str]:
    return [r["TextLog:text"][0] for r in rows]


def make_probe(**change) -> PolicyProbe:
    fields = {
        "source": "learner",
        "step": 64,
        "policy_version": 3,
        "incarnation": 0,
        "head": "bingham",
        "samples": np.array([[1, 0, 0, 0], [0, 0, 0, 1]], dtype=np.float32),
        # 90 degrees about z: x -> y, y -> -x.
        "mode": np.array([math.sqrt(0.5), 0, 0, math.sqrt(0.5)], dtype=np.float32),
        "target": np.array([[1, 0, 0, 0]], dtype=np.float32),
        "dispersion": np.array([-30, -20, -10], dtype=np.float32),
    }
    return PolicyProbe(**{**fields, **change})


# ---- the probe message ---------------------------------------------------------------
def test_probe_frames_round_trip_and_bad_ones_are_rejected_with_reasons():
    probe = make_probe()
    back = decode_probe(encode_probe(probe, "r"), "r", source="learner")
    for name in ("samples", "mode", "target", "dispersion"):
        np.testing.assert_array_equal(getattr(back, name), getattr(probe, name))
    assert (back.head, back.step, back.policy_version) == ("bingham", 64, 3)
    gaussian = make_probe(head="gaussian", target=np.zeros((0, 4), np.float32),
                          dispersion=np.ones(4, np.float32))  # fmt: skip
    assert decode_probe(encode_probe(gaussian, "r"), "r").target.shape == (0, 4)

    frame = bytearray(encode_probe(probe, "r"))
    start = bytes(frame).index(probe.samples.tobytes())
    frame[start : start + 4] = np.float32(2.0).tobytes()  # |q| = 2
    with pytest.raises(WireError) as err:
        decode_probe(bytes(frame), "r")
    assert err.value.reason == Reason.NOT_UNIT_QUATERNION
    with pytest.raises(WireError) as err:
        decode_probe(encode_probe(probe, "r"), "other")
    assert err.value.reason == Reason.WRONG_RUN
    with pytest.raises(ValueError, match="ascending"):
        make_probe(dispersion=np.array([-1, -2, -3], dtype=np.float32))


def test_prober_samples_from_its_own_generator_and_leaves_the_global_one_alone(tmp_path):
    config = tiny(tmp_path)
    obs_shape, space = env_spaces(config)
    torch.manual_seed(0)
    policy = Learner(config, obs_shape, space).algo.policy
    state = torch.get_rng_state()
    first = Prober(config).probe(policy, 0, 0, 0)
    assert torch.equal(torch.get_rng_state(), state)
    again = Prober(config).probe(policy, 0, 0, 0)
    np.testing.assert_array_equal(first.samples, again.samples)  # seeded by the run seed
    assert first.samples.shape == (config.dashboard.probe_samples, 4)
    np.testing.assert_allclose(np.linalg.norm(first.samples, axis=1), 1, atol=1e-5)
    assert first.samples[:, 0].min() >= 0 and first.target.shape == (1, 4)
    assert first.dispersion[0] <= first.dispersion[1] <= first.dispersion[2] <= 0


def test_actors_data_takes_the_learner_s_step_once_it_has_reported(tmp_path):
    from services.messages import EpisodeReport, MetricsReport

    path = tmp_path / "d.rrd"
    dashboard = Dashboard(open_recording("r", Outputs(save=path)))
    dashboard.log_metrics(MetricsReport("actor0", 50, 1.0, {"steps_per_s": 7.0}))
    dashboard.log_metrics(MetricsReport("learner", 30, 2.0, {"episode_return_mean": -5.0}))
    report = EpisodeReport(
        "actor0", "train", 90, 3, 0, np.array([-1.0, -3.0]), np.array([1, 1]),
        np.array([np.nan, np.nan], np.float32), np.array([np.nan, np.nan], np.float32),
    )  # fmt: skip
    dashboard.log_episodes(report)
    dashboard.close()
    rows = read_rrd(path)
    assert series(rows["throughput/produced/actor0"]) == {50: 7.0}  # before the learner
    assert series(rows["return/train/actor0"]) == {30: -2.0}  # the learner's step, the mean
    assert series(rows["return/train/mean"]) == {30: -5.0}
    assert "success/train/actor0" not in rows  # no success reported: no curve
    assert rows["return/train/mean"][0]["wall"] is not None


class _PoseEnv:
    """What :class:`EvalTrace` reads of a ManiSkill pose env: the TCP pose, the mode, the box."""

    action_mode = "next_best_pose"
    config = SimpleNamespace(workspace_low=(-0.5, -0.5, 0.0), workspace_high=(0.5, 0.5, 0.6))

    def tcp_pose_at_base(self):
        return np.array([0.1, 0.2, 0.3]), (0.0, 1.0, 0.0, 0.0)


def test_eval_trace_keeps_the_first_episode_s_achieved_and_commanded_poses():
    trace = EvalTrace()
    group = SimpleNamespace(obs=np.ones((1, 5), np.float32), envs=[_PoseEnv()], batched=False,
                            episode=[0])  # fmt: skip
    action = np.array([[0.9, 0.0, 0.1, 0.0, 0.0, 0.0, -2.0, 1.0]], dtype=np.float32)
    trace(group, action)
    group.obs, group.episode = np.zeros((1, 5), np.float32), [1]  # the next episode: ignored
    trace(group, action)
    achieved, target = trace.poses()
    np.testing.assert_array_equal(trace.first_obs, np.ones((1, 5)))
    np.testing.assert_allclose(achieved, [[0.1, 0.2, 0.3, 0, 1, 0, 0]])
    # translation clipped to the workspace; quaternion normalised with w >= 0 (here -z -> z)
    np.testing.assert_allclose(target, [[0.5, 0.0, 0.1, 0, 0, 0, 1]])


# ---- what a recording holds -----------------------------------------------------------
def test_probe_is_drawn_as_rotated_axes_and_bad_frames_are_logged(tmp_path):
    path = tmp_path / "d.rrd"
    dashboard = Dashboard(open_recording("r", Outputs(save=path)))
    hub = InProcessHub()
    sender = InProcessTransport("r", hub)
    DashboardService(dashboard, InProcessTransport("r", hub))
    poses = np.array([[0.1, 0, 0.2, 1, 0, 0, 0], [0.3, 0, 0.2, 0, 1, 0, 0]], dtype=np.float32)
    probe = make_probe(ee_achieved=poses, ee_target=poses[::-1].copy())
    sender.put("probe", "learner", encode_probe(probe, "r"))
    sender.put("metrics", "learner", b"not a frame at all")
    sender.declare_alive("actor", "actor7")
    sender.close()
    dashboard.close()
    rows = read_rrd(path)
    points = np.array(rows["policy/samples"][0]["Points3D:positions"])
    # identity, then 180 degrees about z: x -> -x, y -> -y, z -> z
    expected = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [-1, 0, 0], [0, -1, 0], [0, 0, 1]]
    np.testing.assert_allclose(points, expected, atol=1e-6)
    mode = np.array(rows["policy/mode"][0]["Arrows3D:vectors"])
    np.testing.assert_allclose(mode, [[0, 1, 0], [-1, 0, 0], [0, 0, 1]], atol=1e-6)
    assert series(rows["angle_error_deg/probe_mode"]) == {64: pytest.approx(90, abs=1e-3)}
    assert series(rows["dispersion/z1"]) == {64: -30.0}
    achieved = sorted(rows["ee/achieved"], key=lambda r: r["eval_step"])
    assert [r["eval_step"] for r in achieved] == [0, 1] and achieved[0]["step"] == 64
    np.testing.assert_allclose(achieved[1]["Transform3D:translation"], [[0.3, 0, 0.2]], atol=1e-6)
    # (w, x, y, z) = (0, 1, 0, 0) goes to rerun as (x, y, z, w)
    np.testing.assert_allclose(achieved[1]["Transform3D:quaternion"], [[1, 0, 0, 0]])
    target_path = np.array(rows["ee/target_path"][0]["LineStrips3D:strips"][0])
    np.testing.assert_allclose(target_path, poses[::-1, :3], atol=1e-6)
    log = texts(rows["log"])
    assert any("rejected a frame on metrics/learner: bad_magic" in t for t in log), log
    assert "actor actor7 joined" in log and "actor actor7 left" in log
    assert series(rows["messages/rejected_by_dashboard"]) == {0: 1.0}
    assert [r["Scalars:scalars"][0] for r in rows["actors/alive"]] == [1.0, 0.0]


def test_bpp_train_records_the_run_as_metrics_jsonl_says(tmp_path):
    config = tiny(tmp_path, checkpoint_every=48)
    train(config)
    run_dir = config.run_dir
    rows = read_rrd(run_dir / "dashboard.rrd")
    reader = rr.chunk.RrdReader(str(run_dir / "dashboard.rrd"))
    assert [r.recording_id for r in reader.recordings()] == ["dash"]  # the run id
    assert len(reader.blueprints()) == 1  # the default layout travels with the recording
    records = [json.loads(x) for x in (run_dir / "metrics.jsonl").read_text().splitlines()]
    train_records = [r for r in records if r["kind"] == "train"]
    evals = [r for r in records if r["kind"] == "eval"]
    returns = series(rows["return/train/mean"])
    logged = {r["step"]: r["episode_return_mean"] for r in train_records}
    assert len(logged) >= 5
    for step, value in logged.items():
        assert returns[step] == pytest.approx(value, rel=1e-12), step
    eval_returns = series(rows["return/eval/learner"])
    assert eval_returns == {r["step"]: pytest.approx(r["return_mean"]) for r in evals}
    assert series(rows["angle_error_deg/eval/learner"]) == {
        r["step"]: pytest.approx(r["angle_error_deg"]) for r in evals
    }
    critic = series(rows["loss/critic"])
    for r in train_records:
        if "train/critic_loss" in r:
            assert critic[r["step"]] == pytest.approx(r["train/critic_loss"])
    # One probe per evaluation, the first one included, each of unit-norm points.
    probes = rows["policy/samples"]
    assert sorted(r["step"] for r in probes) == [r["step"] for r in evals]
    assert evals[0]["step"] == 32
    for r in probes:
        points = np.array(r["Points3D:positions"])
        assert points.shape == (3 * config.dashboard.probe_samples, 3)
        np.testing.assert_allclose(np.linalg.norm(points, axis=1), 1, atol=1e-5)
    assert len(rows["policy/target"]) == len(evals) and len(rows["policy/mode"]) == len(evals)
    assert set(series(rows["dispersion/z3"])) == {r["step"] for r in evals}
    for path in ("entropy/temperature", "throughput/consumed", "replay_ratio/achieved",
                 "lag/mean", "messages/rejected_by_learner", "return/train/actor0"):  # fmt: skip
        assert path in rows, path
    assert "wall" in rows["loss/critic"][0]
    log = texts(rows["log"])
    assert "actor actor0 joined" in log and any("checkpoint at step 48" in t for t in log), log


def test_the_recording_switch_and_determinism(tmp_path):
    on = tiny(tmp_path / "on", total_steps=48)
    off = tiny(tmp_path / "off", total_steps=48, dashboard={"record": False})
    train(on)
    train(off)
    assert (on.run_dir / "dashboard.rrd").exists() and not (off.run_dir / "dashboard.rrd").exists()
    timing = ("wall_s", "steps_per_s", "env_steps_per_s", "updates_per_s", "loop_max_s",
              "loop_recent_max_s", "put_max_s", "put_recent_max_s")  # fmt: skip

    def records(run_dir):
        lines = (run_dir / "metrics.jsonl").read_text().splitlines()
        return [{k: v for k, v in json.loads(x).items() if k not in timing} for x in lines]

    assert records(on.run_dir) == records(off.run_dir)


def test_the_learner_probes_on_schedule_when_an_eval_actor_evaluates(tmp_path):
    config = tiny(tmp_path, total_steps=64, learner={"evaluate": False})
    train(config)
    rows = read_rrd(config.run_dir / "dashboard.rrd")
    records = [json.loads(x) for x in (config.run_dir / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if r["kind"] == "eval"] == [64]  # the final one only
    assert {r["step"] for r in rows["policy/samples"]} == {32, 64}


# ---- processes ------------------------------------------------------------------------


@pytest.mark.slow
def test_bpp_dashboard_saves_a_running_service(procs, tmp_path, free_port):
    pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
    endpoint = f"tcp/127.0.0.1:{free_port}"
    config = tmp_path / "c.yaml"
    data = {
        "run_id": "live",
        "seed": 1,
        "env": {"num_envs": 4, "wahba": {"n_matches": 8}},
        "sac": {"buffer_size": 2000, "batch_size": 16, "learning_starts": 64, "net": NET},
        "total_steps": 1200,
        "eval_every": 600,
        "eval_episodes": 20,
        "log_every": 200,
        "output_dir": str(tmp_path / "runs"),
        "progress": False,
        "actor": {"steps_per_batch": 4, "max_unconsumed": 2},
        "learner": {"metrics_every_s": 0.5},
        "transport": {"connect": [endpoint]},
    }
    config.write_text(json.dumps(data))
    rrd = tmp_path / "live.rrd"
    from conftest import pick_free_port

    grpc_port, web_port = pick_free_port(), pick_free_port()
    # The dashboard first, serving and saving as compose runs it: it waits for the router
    # that bpp launch starts.
    procs.start("dashboard", "dashboard", "--run", "live", "--config", str(config), "--serve",
                "--grpc-port", str(grpc_port), "--web-port", str(web_port), "--bind-ip",
                "127.0.0.1", "--save", str(rrd))  # fmt: skip
    launch = procs.start("launch", "launch", "--config", str(config), "--actors", "2",
                         "--router", endpoint)  # fmt: skip
    wait_for(lambda: "web viewer at" in procs.log("dashboard"), 60, "the web viewer")
    with urllib.request.urlopen(f"http://127.0.0.1:{web_port}/", timeout=10) as page:
        assert page.status == 200 and b"rerun" in page.read().lower()
    try:
        launch.wait(90)
    except subprocess.TimeoutExpired:
        raise AssertionError("bpp launch did not finish:\n" + procs.log("launch")) from None
    assert launch.returncode == 0, procs.log("launch")
    assert procs.stop("dashboard", timeout_s=20.0) == 0, procs.log("dashboard")
    assert "dashboard: closed" in procs.log("dashboard")
    for source in ("actor0", "actor1", "learner"):
        assert procs.log("dashboard").count(f"recording the metrics of {source}\n") == 1
    rows = read_rrd(rrd)
    for actor in ("actor0", "actor1"):
        assert f"metrics/{actor}/batches_sent" in rows, sorted(rows)
        assert f"throughput/produced/{actor}" in rows and f"return/train/{actor}" in rows
    for path in ("metrics/learner/n_updates", "return/train/mean", "loss/critic", "lag/max"):
        assert path in rows, path
    steps = series(rows["metrics/learner/num_timesteps"])
    assert max(steps.values()) == 1200
    assert len(rows["policy/samples"]) >= 2  # the evaluation at 600 and the final one
    log = texts(rows["log"])
    assert "actor actor0 joined" in log and "actor actor1 joined" in log, log


SERVE = r"""
import sys, time
from services.config import validate_config
from services.dashboard import Dashboard, Outputs, open_recording
from services.learner import Learner
from services.learner_service import env_spaces
from services.messages import MetricsReport
from services.probe import Prober

grpc_port, web_port = int(sys.argv[1]), int(sys.argv[2])
config = validate_config({"env": {"wahba": {"n_matches": 8}}})
obs_shape, space = env_spaces(config)
policy = Learner(config, obs_shape, space).algo.policy
outputs = Outputs(serve=True, grpc_port=grpc_port, web_port=web_port, bind_ip="127.0.0.1")
dashboard = Dashboard(open_recording("browser", outputs))
prober = Prober(config)
for i in range(40):
    values = {"episode_return_mean": -6 + i / 10, "train/critic_loss": 1 / (1 + i)}
    dashboard.log_metrics(MetricsReport("learner", 100 * i, time.time(), values))
dashboard.log_probe(prober.probe(policy, 4000, 40, 0))
dashboard.rec.flush()
print("serving", flush=True)
time.sleep(float(sys.argv[3]))
"""


@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="no chromium binary (make setup installs it)")
def test_the_served_viewer_renders_in_headless_chromium(procs, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    from conftest import pick_free_port

    grpc_port, web_port = pick_free_port(), pick_free_port()
    server = procs.start(
        "serve", sys.executable, "-c", SERVE, str(grpc_port), str(web_port), "150", module=False
    )
    wait_for(lambda: "serving" in procs.log("serve") or server.poll() is not None, 60, "serving")
    assert server.poll() is None, procs.log("serve")
    grpc = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
    url = f"http://127.0.0.1:{web_port}/?url={grpc}"
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "dashboard-browser.png"
    flags = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--disable-background-networking",
             "--disable-component-update", "--no-first-run"]  # fmt: skip
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=flags)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url, timeout=30_000)
            page.wait_for_selector("canvas", timeout=30_000)
            deadline = time.monotonic() + 75
            variance, axes = 0.0, [0, 0, 0]
            while time.monotonic() < deadline:
                page.wait_for_timeout(5_000)
                box = page.locator("canvas").first.bounding_box()
                page.screenshot(path=str(shot))
                variance, axes = _canvas_stats(shot, box)
                if variance > 100 and min(axes) > 50:
                    break
        finally:
            browser.close()
    assert variance > 100, f"the viewer's canvas stayed blank (variance {variance:.1f}); see {shot}"
    # The 3-D view drew the probe: red, green and blue axis points and arrows.
    assert min(axes) > 50, f"pixels of the x, y, z colours: {axes}; see {shot}"


def _canvas_stats(png: Path, box: dict | None) -> tuple[float, list[int]]:
    """Grey-level variance of the screenshot inside the canvas, and how many of its pixels
    have the colours of the x, y and z axes (red, green, blue)."""
    from PIL import Image

    image = np.asarray(Image.open(png).convert("RGB"), dtype=np.float64)
    if box is not None:
        x0, y0 = int(box["x"]), int(box["y"])
        image = image[y0 : y0 + int(box["height"]), x0 : x0 + int(box["width"])]
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    axes = [
        int(((r > 180) & (g < 110) & (b < 110)).sum()),
        int(((g > 160) & (r < 110) & (b < 110)).sum()),
        int(((b > 200) & (r < 120) & (g < 160)).sum()),
    ]
    return float(image.mean(-1).var()), axes
