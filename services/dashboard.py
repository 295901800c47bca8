"""The rerun dashboard of a run: curves, the policy's rotation distribution in 3-D, and logs.

A :class:`Dashboard` logs decoded messages of a run to a rerun
``RecordingStream``; a :class:`DashboardService` feeds one from a
:class:`~services.transport.Transport`, subscribed to::

    bpp/<run>/metrics/*    MetricsReport    learner and actors: losses, rates, counters
    bpp/<run>/episodes/*   EpisodeReport    actors' finished training episodes
    bpp/<run>/eval/*       EpisodeReport    an evaluation actor's episodes
    bpp/<run>/probe/*      PolicyProbe      the learner's policy probe, at each evaluation
    bpp/<run>/alive/**     liveliness       who joins and who leaves

Every value is logged on two time lines: ``step`` (env steps taken by the
learner; an actor's data takes the learner's latest step once the learner
has reported, its own step count before, so that all curves share one axis)
and ``wall`` (unix time). docs/dashboard.md lists
every entity path; :func:`blueprint` lays them out.

A frame that fails validation is logged as text with its reason and counted
(``messages/rejected_by_dashboard``); nothing else changes. Handlers run on
the transport's threads; one lock keeps each ``set_time`` with its ``log``
(rerun's time is per thread).

:func:`open_recording` makes the stream with its outputs: a file
(``--save``), a gRPC server plus the web viewer (``--serve``), or a running
viewer (``--connect``), several at once.
"""

from __future__ import annotations

import logging
import math
import threading
import time
import urllib.parse
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
import torch

from bpp.rotations import quat_to_matrix
from services.messages import EpisodeReport, MetricsReport, PolicyProbe
from services.transport import Transport
from services.wire import Limits, WireError, decode_episodes, decode_metrics, decode_probe

__all__ = [
    "APPLICATION_ID",
    "LEARNER_SERIES",
    "Dashboard",
    "DashboardService",
    "Outputs",
    "blueprint",
    "open_recording",
    "viewer_url",
]

_log = logging.getLogger(__name__)

#: The rerun application id of every bpp recording (the recording id is the run id).
APPLICATION_ID = "bpp"

#: Learner metrics drawn under their own entity paths (the others go to
#: ``metrics/<source>/<key>``).
LEARNER_SERIES: dict[str, str] = {
    "episode_return_mean": "return/train/mean",
    "eval/return_mean": "return/eval/learner",
    "eval/success_rate": "success/eval/learner",
    "eval/angle_error_deg": "angle_error_deg/eval/learner",
    "train/critic_loss": "loss/critic",
    "train/actor_loss": "loss/actor",
    "train/policy_loss": "loss/policy",
    "train/value_loss": "loss/value",
    "train/entropy": "entropy/entropy",
    "train/ent_coef": "entropy/temperature",
    "train/approx_kl": "ppo/approx_kl",
    "train/clip_fraction": "ppo/clip_fraction",
    "env_steps_per_s": "throughput/consumed",
    "updates_per_s": "throughput/updates_per_s",
    "replay_ratio": "replay_ratio/achieved",
    "actors_alive": "actors/alive_by_learner",
    "lag_min": "lag/min",
    "lag_mean": "lag/mean",
    "lag_max": "lag/max",
    "rejected_total": "messages/rejected_by_learner",
    "dropped/queue": "messages/dropped_queue",
    "lost/gaps": "messages/lost_gaps",
}
#: Actor metrics drawn under their own paths, with the actor id appended.
_ACTOR_SERIES = {
    "steps_per_s": "throughput/produced",
    "dropped/outbox": "messages/dropped_outbox",
}
#: How many metrics sources get a "recording" line in the log.
_SOURCES_LOGGED = 256
_AXIS_COLORS = np.array([[230, 60, 60], [60, 200, 60], [70, 110, 240]], dtype=np.uint8)
_TARGET_COLORS = np.array([[255, 190, 190], [190, 255, 190], [190, 210, 255]], dtype=np.uint8)
_DISPERSION_NAMES = {
    "bingham": ("z1", "z2", "z3"),
    "gaussian": ("std_w", "std_x", "std_y", "std_z"),
    "tangent": ("std_rx", "std_ry", "std_rz"),
}


def blueprint(algo: str = "sac", maniskill: bool = False) -> rrb.Blueprint:
    """The default layout: the policy's rotation distribution and the log on the left, the
    curves in a grid on the right (``algo`` ``"ppo"`` shows KL and clip fraction instead
    of the replay ratio; ``maniskill`` shows the success rate instead of Wahba's rotation
    error, and adds the end-effector poses of the evaluations)."""

    def series(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name)

    curves = [
        series("/return", "Episode return (train, eval)"),
        series("/success", "Success rate")
        if maniskill
        else series("/angle_error_deg", "Rotation error (deg)"),
        series("/loss", "Losses"),
        series("/entropy", "Entropy and temperature"),
        series("/ppo", "PPO: KL and clip fraction")
        if algo == "ppo"
        else series("/replay_ratio", "Replay ratio"),
        series("/throughput", "Env steps/s, updates/s"),
        series("/actors", "Actors alive"),
        series("/lag", "Policy-version lag"),
        series("/messages", "Rejected, dropped, lost"),
        series("/dispersion", "Dispersions"),
    ]
    left: list[Any] = [
        rrb.Spatial3DView(origin="/policy", name="Policy rotation distribution", line_grid=False)
    ]
    if maniskill:
        left.append(rrb.Spatial3DView(origin="/ee", name="End effector in evaluation (base frame)"))
    left.append(rrb.TextLogView(origin="/log", name="Log"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(*left, row_shares=[3, *([3] if maniskill else []), 1]),
            rrb.Grid(*curves, grid_columns=3),
            column_shares=[2, 3],
        ),
        rrb.TimePanel(timeline="step", state="collapsed"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


@dataclass(frozen=True)
class Outputs:
    """Where a recording goes: any of a file, a served viewer, a running viewer.

    ``serve``: a gRPC server on ``bind_ip:grpc_port`` and rerun's web viewer on
    ``web_port``, connected to it. ``connect``: a viewer's gRPC URL
    (``rerun+http://127.0.0.1:9876/proxy``).
    """

    save: Path | None = None
    serve: bool = False
    grpc_port: int = 9876
    web_port: int = 9090
    bind_ip: str = "0.0.0.0"
    connect: str | None = None

    def __post_init__(self) -> None:
        if self.save is None and not self.serve and self.connect is None:
            raise ValueError("a dashboard needs an output: save, serve or connect")


def open_recording(
    run_id: str, outputs: Outputs, algo: str = "sac", maniskill: bool = False
) -> rr.RecordingStream:
    """A recording of run ``run_id`` sent to ``outputs``, with the default :func:`blueprint`.

    The recording id is the run id, so the recordings of one run (a resumed
    ``bpp train`` writes a new file) merge when opened together.
    """
    # Every chunk carries its own schema, and rerun's default tick puts nearly every metric
    # report in chunks of its own (one per entity): a file alone gathers 10 s of rows per
    # chunk, which makes it several times smaller; a live viewer gets them within a second.
    live = outputs.serve or outputs.connect is not None
    batching = rr.ChunkBatcherConfig(flush_tick=1.0 if live else 10.0)
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=run_id, batcher_config=batching)
    sinks: list[Any] = []
    server = None
    if outputs.save is not None:
        Path(outputs.save).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(outputs.save)))
    if outputs.serve:
        server = rr.GrpcServerSink(outputs.bind_ip, port=outputs.grpc_port)
        sinks.append(server)
    if outputs.connect is not None:
        sinks.append(rr.GrpcSink(outputs.connect))
    rec.set_sinks(*sinks, default_blueprint=blueprint(algo, maniskill))
    if server is not None:
        rr.serve_web_viewer(web_port=outputs.web_port, open_browser=False, connect_to=server.uri)
        _log.info("dashboard: web viewer at %s", viewer_url(outputs))
    return rec


def viewer_url(outputs: Outputs, host: str = "127.0.0.1") -> str:
    """The address of the served web viewer, already pointed at the gRPC server."""
    grpc = urllib.parse.quote(f"rerun+http://{host}:{outputs.grpc_port}/proxy", safe="")
    return f"http://{host}:{outputs.web_port}/?url={grpc}"


def _great_circles(n: int = 96) -> list[np.ndarray]:
    t = np.linspace(0.0, 2.0 * math.pi, n)
    c, s, z = np.cos(t), np.sin(t), np.zeros_like(t)
    return [np.stack(p, axis=1).astype(np.float32) for p in ((c, s, z), (c, z, s), (z, c, s))]


def _axes(q: np.ndarray) -> np.ndarray:
    """``(..., 3, 3)``: row ``i`` is ``R(q) e_i``, the rotated ``i``-th axis."""
    matrices = quat_to_matrix(torch.from_numpy(np.asarray(q, dtype=np.float64)))
    return matrices.transpose(-1, -2).numpy()


def _finite_mean(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(a.mean()) if a.size else None


class Dashboard:
    """Logs a run's decoded messages to ``recording`` (see the module docstring for the paths)."""

    def __init__(self, recording: rr.RecordingStream) -> None:
        self.rec = recording
        self._lock = threading.Lock()
        self.learner_step = 0
        self._learner_seen = False
        self.alive: dict[str, set[str]] = {}
        self.rejected = 0
        self._rejected_by_reason: dict[str, float] = {}
        self._checkpoints: set[float] = set()
        self.rec.log(
            "policy/sphere",
            rr.LineStrips3D(_great_circles(), colors=[110, 110, 110], radii=0.003),
            static=True,
        )

    # ---- helpers --------------------------------------------------------------
    def _at(self, step: int, wall: float) -> None:
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("wall", timestamp=float(wall))

    def _scalar(self, path: str, value: float) -> None:
        if math.isfinite(value):
            self.rec.log(path, rr.Scalars([value]))

    def _text(self, text: str, level: str = "INFO") -> None:
        self.rec.log("log", rr.TextLog(text, level=level))

    def _global_step(self, step: int) -> int:
        """An actor's step on the shared axis: the learner's latest, once it has reported
        (an actor counts only its own steps, and may run ahead of what the learner took)."""
        return self.learner_step if self._learner_seen else int(step)

    # ---- messages ---------------------------------------------------------------
    def log_metrics(self, report: MetricsReport) -> None:
        """The known values at their panel's path (:data:`LEARNER_SERIES`, actors' rates and
        drops), every other one at ``metrics/<source>/<key>``; new rejections, evaluations
        and checkpoints also as text. (Each entity costs a chunk per flush, in the file and
        in the viewer, so no value is logged twice.)"""
        learner = report.source == "learner"
        with self._lock:
            if learner:
                self.learner_step = max(self.learner_step, report.step)
                self._learner_seen = True
            step = report.step if learner else self._global_step(report.step)
            self._at(step, report.wall_time)
            for key, value in report.values.items():
                if learner and key in LEARNER_SERIES:
                    self._scalar(LEARNER_SERIES[key], value)
                elif not learner and key in _ACTOR_SERIES:
                    self._scalar(f"{_ACTOR_SERIES[key]}/{report.source}", value)
                else:
                    self._scalar(f"metrics/{report.source}/{key}", value)
            if learner:
                self._learner_text(report)

    def _learner_text(self, report: MetricsReport) -> None:
        for key, value in sorted(report.values.items()):
            if key.startswith("rejected/"):
                before = self._rejected_by_reason.get(key, 0.0)
                if value > before:
                    reason = key.removeprefix("rejected/")
                    self._text(
                        f"learner rejected {value - before:.0f} frame(s): {reason} "
                        f"({value:.0f} in all)",
                        "WARN",
                    )
                    self._rejected_by_reason[key] = value
        checkpoint = report.values.get("checkpoint/step")
        if checkpoint is not None and checkpoint not in self._checkpoints:
            self._checkpoints.add(checkpoint)
            version = report.values.get("checkpoint/version", math.nan)
            self._text(f"checkpoint at step {checkpoint:.0f} (weights version {version:.0f})")
        if "eval/return_mean" in report.values:
            parts = [
                f"{k.removeprefix('eval/')}={v:.4g}"
                for k, v in report.values.items()
                if math.isfinite(v) and k != "eval/version"
            ]
            self._text(f"evaluation at step {report.step}: {' '.join(parts)}")

    def log_episodes(self, report: EpisodeReport) -> None:
        """An actor's finished episodes: mean return, success rate and (eval) rotation error,
        at ``<return|success|angle_error_deg>/<train|eval>/<actor>``."""
        with self._lock:
            self._at(self._global_step(report.step), time.time())
            where = f"{report.kind}/{report.actor_id}"
            self._scalar(f"return/{where}", float(report.returns.mean()))
            success = _finite_mean(report.successes)
            if success is not None:
                self._scalar(f"success/{where}", success)
            angle = _finite_mean(report.angle_errors)
            if angle is not None:
                self._scalar(f"angle_error_deg/{where}", math.degrees(angle))

    def log_probe(self, probe: PolicyProbe, wall: float | None = None) -> None:
        """The policy's rotation distribution at the probe observation.

        ``policy/samples``: the rotated x, y and z axes of every sample, points
        on the unit sphere (red, green, blue); ``policy/mode``: the mode's
        axes as bold arrows; ``policy/target``: the target's axes (pale, thin);
        ``dispersion/<name>``: the dispersions (Bingham z, Gaussian stds);
        ``angle_error_deg/probe_mode``: the mode's angle to the target;
        ``ee/achieved`` and ``ee/target``: the evaluation's end-effector poses, one
        transform per control step on the time line ``eval_step`` (the last one at the
        evaluation's ``step``), and their paths ``ee/achieved_path``, ``ee/target_path``.
        """
        samples = _axes(probe.samples).reshape(-1, 3).astype(np.float32)
        colors = np.tile(_AXIS_COLORS, (probe.samples.shape[0], 1))
        mode = _axes(probe.mode).astype(np.float32)
        with self._lock:
            self._at(probe.step, time.time() if wall is None else wall)
            self.rec.log("policy/samples", rr.Points3D(samples, colors=colors, radii=0.012))
            self.rec.log(
                "policy/mode",
                rr.Arrows3D(vectors=mode, colors=_AXIS_COLORS, radii=0.03, labels=["x", "y", "z"]),
            )
            for name, value in zip(
                _DISPERSION_NAMES[probe.head], probe.dispersion.tolist(), strict=True
            ):
                self._scalar(f"dispersion/{name}", value)
            if probe.target.shape[0]:
                target = _axes(probe.target[0]).astype(np.float32)
                self.rec.log(
                    "policy/target", rr.Arrows3D(vectors=target, colors=_TARGET_COLORS, radii=0.012)
                )
                dot = abs(float(np.dot(probe.mode.astype(np.float64), probe.target[0])))
                self._scalar("angle_error_deg/probe_mode", math.degrees(2 * math.acos(min(dot, 1))))
            self._poses("ee/achieved", probe.ee_achieved, _AXIS_COLORS[0])
            self._poses("ee/target", probe.ee_target, _TARGET_COLORS[2])

    def _poses(self, path: str, poses: np.ndarray, color: np.ndarray) -> None:
        if not poses.shape[0]:
            return
        self.rec.log(f"{path}_path", rr.LineStrips3D([poses[:, :3]], colors=color, radii=0.003))
        for t, pose in enumerate(poses):
            self.rec.set_time("eval_step", sequence=t)
            w, x, y, z = pose[3:].tolist()
            self.rec.log(
                path,
                rr.Transform3D(translation=pose[:3], quaternion=rr.Quaternion(xyzw=[x, y, z, w])),
                rr.TransformAxes3D(0.06),
            )
        self.rec.disable_timeline("eval_step")

    def log_alive(self, role: str, ident: str, alive: bool) -> None:
        """A liveliness token came or went: a text line and ``actors/alive``."""
        with self._lock:
            members = self.alive.setdefault(role, set())
            if alive == (ident in members):
                return
            (members.add if alive else members.discard)(ident)
            self._at(self.learner_step, time.time())
            event = "joined" if alive else "left"
            self._text(f"{role} {ident} {event}", "INFO" if alive else "WARN")
            if role == "actor":
                self._scalar("actors/alive", float(len(members)))

    def log_rejected(self, channel: str, source: str, err: WireError) -> None:
        """A frame the dashboard could not decode: its reason as text, and a count."""
        with self._lock:
            self.rejected += 1
            self._at(self.learner_step, time.time())
            self._text(f"rejected a frame on {channel}/{source}: {err}", "WARN")
            self._scalar("messages/rejected_by_dashboard", float(self.rejected))

    def close(self) -> None:
        """Flush everything to the outputs and end the recording."""
        self.rec.flush()
        self.rec.disconnect()


class DashboardService:
    """Feeds ``dashboard`` from ``transport`` (the channels of the module docstring).

    Args:
        dashboard: where the decoded messages go.
        transport: an open transport of the run.
        limits: size caps applied before decoding (default :class:`Limits`).
    """

    def __init__(
        self, dashboard: Dashboard, transport: Transport, limits: Limits | None = None
    ) -> None:
        self.dashboard = dashboard
        self.transport = transport
        self.limits = limits if limits is not None else Limits()
        self.received: dict[str, int] = {}
        self._count_lock = threading.Lock()
        self._sources: set[str] = set()
        transport.subscribe("metrics", self._handler("metrics", self._on_metrics))
        transport.subscribe("episodes", self._handler("episodes", self._on_episodes))
        transport.subscribe("eval", self._handler("eval", self._on_episodes))
        transport.subscribe("probe", self._handler("probe", self._on_probe))
        transport.watch_alive(dashboard.log_alive)

    def _handler(self, channel: str, on_frame: Any) -> Any:
        def handle(source: str, payload: bytes) -> None:
            try:
                on_frame(source, payload)
            except WireError as err:
                self.dashboard.log_rejected(channel, source, err)
                return
            with self._count_lock:
                self.received[channel] = self.received.get(channel, 0) + 1

        return handle

    def _on_metrics(self, source: str, payload: bytes) -> None:
        run = self.transport.run_id
        self.dashboard.log_metrics(decode_metrics(payload, run, self.limits, source=source))
        # Say when a source's curves start (bounded: ids from pod churn never end).
        with self._count_lock:  # callbacks may run on several Zenoh threads
            new = source not in self._sources and len(self._sources) < _SOURCES_LOGGED
            if new:
                self._sources.add(source)
        if new:
            _log.info("dashboard: recording the metrics of %s", source)

    def _on_episodes(self, source: str, payload: bytes) -> None:
        run = self.transport.run_id
        self.dashboard.log_episodes(decode_episodes(payload, run, self.limits, actor_id=source))

    def _on_probe(self, source: str, payload: bytes) -> None:
        run = self.transport.run_id
        self.dashboard.log_probe(decode_probe(payload, run, self.limits, source=source))

    def counts(self) -> Mapping[str, int]:
        """Frames logged so far, by channel."""
        with self._count_lock:
            return dict(self.received)
