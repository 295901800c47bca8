"""Training-run configuration: one pydantic model, loaded from YAML plus ``key=value`` overrides.

A run config is a YAML mapping with the fields of :class:`RunConfig`; nested
sections are the models of the library (``env:`` is :class:`envs.EnvConfig`,
``sac:`` / ``ppo:`` are :class:`bpp.algos.SACConfig` / :class:`bpp.algos.PPOConfig`,
whose ``net:`` is :class:`bpp.networks.NetworkConfig`). Every model forbids
unknown keys, so a typo is an error, and :class:`ConfigError` names the field
and what it allows::

    config = load_config("configs/wahba_sac_bpp.yaml", ["sac.batch_size=64", "seed=3"])

Override values are parsed as YAML scalars or flow collections
(``sac.net.hidden=[64,64]``, ``env.action_mode=delta``).

Environment variables are a third view of the same fields:
``BPP_<SECTION>__<FIELD>=value`` (``BPP_SAC__BATCH_SIZE=64``, ``BPP_SEED=3``),
as in pydantic-settings. Precedence is YAML file < environment < ``--set``.
Variables whose first part is not a :class:`RunConfig` field (such as
``BPP_NATIVE``, read by :mod:`bpp.kernels`) are not config and are left
alone; a wrong key below a real section is an error like any override.
"""

from __future__ import annotations

import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from bpp.algos import PPOConfig, SACConfig
from bpp.distributions.heads import (
    BINGHAM_DEFAULTS,
    BOX_KINDS,
    HEAD_KINDS,
    POSE_KINDS,
    ROTATION_KINDS,
    quaternion_slot,
)
from envs import WAHBA, EnvConfig

__all__ = [
    "ActorConfig",
    "ConfigError",
    "DashboardConfig",
    "HeadConfig",
    "LearnerConfig",
    "RunConfig",
    "TransportConfig",
    "apply_overrides",
    "describe_env_overrides",
    "env_overrides",
    "load_config",
    "with_legacy_head",
]

#: Prefix and nesting delimiter of config environment variables.
ENV_PREFIX = "BPP_"
ENV_NESTING = "__"

HeadKind = Literal[HEAD_KINDS]  # type: ignore[valid-type]

#: Kinds whose rotation action is a unit quaternion (a Bingham's, or the tangent head's
#: exponential map, w >= 0); the GPP kinds act with a raw 4-vector instead.
_UNIT_QUATERNION_KINDS = (
    "bpp_rotation",
    "bpp_pose",
    "bpp_pose_tanh",
    "gpp_tangent",
    "gpp_tangent_pose",
    "gpp_tangent_pose_tanh",
)


#: Bingham options that arrived after runs were checkpointed, with what a run saved without
#: them did (a default may differ from it: align_samples is true by default, z_bound
#: restoring and frame_offset 1 since the paired grid of docs/results/README.md).
LEGACY_BINGHAM_OPTIONS = {
    "align_samples": False,
    "z_bound": "clamp",
    "frame": "gram_schmidt",
    "frame_offset": 0.0,
}


#: Bingham options' defaults before the paired grid. Every run config saved before then holds
#: them (a config holds every field); a non-Bingham head reads them as today's.
EARLIER_BINGHAM_DEFAULTS = {"z_bound": "clamp", "frame_offset": 0.0}


def with_legacy_head(saved: Mapping[str, Any]) -> dict[str, Any]:
    """A config mapping from a checkpoint, with each Bingham option it lacks set to what the
    run did before the option existed (:data:`LEGACY_BINGHAM_OPTIONS`).

    So an old run keeps its meaning when it is read back (a resume then sees a change from
    the new defaults, and refuses it; a policy rebuilt from it is the one that was trained).
    Other kinds, and options the mapping holds, are left as they are.
    """
    out = dict(saved)
    head = out.get("head")
    if isinstance(head, Mapping) and str(head.get("kind", "bpp_rotation")).startswith("bpp_"):
        out["head"] = {**LEGACY_BINGHAM_OPTIONS, **head}
    return out


class ConfigError(ValueError):
    """A config file or override that does not validate; the message names the fields."""


class HeadConfig(BaseModel):
    """The policy head (the same for SAC and PPO); see ``bpp.distributions.heads``."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: HeadKind = Field(
        "bpp_rotation",
        description="Head kind. Wahba: bpp_rotation, gpp_rotation (PPO), gpp_rotation_tanh "
        "(SAC), gpp_tangent (a Gaussian rotation vector, SAC and PPO). ManiSkill: bpp_pose / "
        "gpp_pose / gpp_tangent_pose (PPO), bpp_pose_tanh / gpp_pose_tanh / "
        "gpp_tangent_pose_tanh (SAC). Any bounded Box: gaussian, tanh_gaussian (bounds from "
        "the env's action space).",
    )
    z_max: float = Field(
        500.0, gt=0, description="Bingham kinds only: cap on the dispersion magnitudes |z|."
    )
    normalizer: Literal["exact", "mlp", "paper_mlp"] = Field(
        "exact",
        description="Bingham kinds only: the 'exact' normaliser, 'mlp' (a paper-style net "
        "fitted to log N) or 'paper_mlp' (the paper's net regressing N itself).",
    )
    gripper: bool = Field(True, description="Pose kinds only: include the gripper action.")
    rsample_grad: Literal["unbiased", "pathwise"] = Field(
        "unbiased",
        description="Bingham kinds only: the SAC actor's gradient in the dispersions. "
        "'unbiased' adds the score-function correction of reparameterised acceptance-rejection "
        "(Naesseth et al. 2017); 'pathwise' is the proposal's pathwise gradient alone (biased).",
    )
    mode_first: bool = Field(
        False,
        description="Bingham kinds only: the mode is the first of the four Gram-Schmidt "
        "vectors (v[3:7] normalised, as GPP's mode is) instead of the last (the paper's order).",
    )
    align_samples: bool = Field(
        True,
        description="Bingham kinds only: return each sample in its mode's hemisphere "
        "(q . mode >= 0): the same rotation and density, one sign per rotation for the critic. "
        "false: either sign, as the sampler draws it.",
    )
    z_bound: Literal["clamp", "restoring"] = Field(
        "restoring",
        description="Bingham kinds only: how |z| <= z_max is kept. 'clamp' (the paper's): "
        "max(z, -z_max), zero gradient beyond the cap, so a policy there gets no entropy "
        "gradient; 'restoring' (default): the same values, the gradient passed through the "
        "cap, and outputs beyond it pulled back by a penalty's gradient.",
    )
    frame: Literal["gram_schmidt", "polar"] = Field(
        "gram_schmidt",
        description="Bingham kinds only: the map from 16 outputs to the orthogonal frame M. "
        "'gram_schmidt' (the paper's) or 'polar' (the nearest orthogonal matrix, by SVD).",
    )
    frame_offset: float = Field(
        1.0,
        allow_inf_nan=False,
        description="Bingham kinds only: the frame map's input is the 16 outputs plus "
        "frame_offset * I (1, the default: unit scale from the start; 0: the paper's, at "
        "PPO's 0.01 output scale each update turns the frame 100 times further).",
    )

    @model_validator(mode="before")
    @classmethod
    def _earlier_defaults_are_todays(cls, data: Any) -> Any:
        """A non-Bingham head that holds a Bingham option's earlier default holds today's:
        the option does nothing there, so loading and resuming a run saved before the
        default changed see no difference (:data:`EARLIER_BINGHAM_DEFAULTS`)."""
        if isinstance(data, Mapping) and not str(data.get("kind", "bpp_rotation")).startswith(
            "bpp_"
        ):
            earlier = [k for k, v in EARLIER_BINGHAM_DEFAULTS.items() if k in data and data[k] == v]
            data = {**data, **{k: BINGHAM_DEFAULTS[k] for k in earlier}}
        return data

    @model_validator(mode="after")
    def _options_fit_kind(self) -> HeadConfig:
        if not self.is_bingham:
            changed = [k for k, v in BINGHAM_DEFAULTS.items() if getattr(self, k) != v]
            if changed:
                raise ValueError(
                    f"{', '.join(changed)} apply to Bingham kinds only, not {self.kind!r}"
                )
        if self.kind not in POSE_KINDS and not self.gripper:
            raise ValueError(f"gripper=false applies to pose kinds only, not {self.kind!r}")
        return self

    @property
    def is_bingham(self) -> bool:
        """Whether the rotation part is a Bingham distribution."""
        return self.kind.startswith("bpp_")

    @property
    def unit_quaternion_actions(self) -> bool:
        """Whether the rotation action is a unit quaternion (its warm-up actions differ)."""
        return self.kind in _UNIT_QUATERNION_KINDS

    @property
    def rotation_slot(self) -> slice | None:
        """Where the action holds the rotation's quaternion; None for the box kinds
        (:func:`bpp.distributions.heads.quaternion_slot`)."""
        return quaternion_slot(self.kind)


class TransportConfig(BaseModel):
    """How a service process reaches the others (Zenoh); ``bpp train`` runs in-process instead.

    Keys are ``bpp/<run_id>/...`` (docs/design.md). The defaults fit ``bpp launch``: every
    process is a Zenoh client of one router on loopback.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["client", "peer"] = Field(
        "client", description="Zenoh session mode: 'client' (through a router) or 'peer'."
    )
    connect: list[str] = Field(
        default_factory=lambda: ["tcp/127.0.0.1:7447"],
        description="Zenoh endpoints to connect to (the router), e.g. ['tcp/router:7447'].",
    )
    listen: list[str] = Field(
        default_factory=list, description="Zenoh endpoints to listen on (peers, routers)."
    )
    multicast_scouting: bool = Field(
        False, description="Zenoh multicast scouting (off: it does not cross hosts or Docker)."
    )
    shared_memory: bool = Field(
        False, description="Zenoh shared-memory transport (both ends on one host only)."
    )
    zenoh_config: Path | None = Field(
        None,
        description="A Zenoh JSON5 config file to start from (TLS, authentication, ACL); the "
        "fields above are applied on top of it.",
    )
    credentials_file: Path | None = Field(
        None,
        description="A file holding this service's Zenoh credentials as one 'user:password' "
        "line (user/password authentication), read when the session opens, so that no config "
        "holds the password.",
    )
    max_message_bytes: int = Field(
        64 * 2**20, ge=1024, description="Largest message a receiver decodes; larger are rejected."
    )
    max_header_bytes: int = Field(
        2**20, ge=256, description="Largest JSON header a receiver parses; larger are rejected."
    )
    max_abs_obs: float = Field(
        1e6,
        gt=0,
        allow_inf_nan=False,
        description="Largest |x| of an observation (obs, next_obs) in a transition batch; a batch "
        "with a larger one is rejected (rejected/out_of_range). No real task comes near 1e6; a "
        "finite but absurd value would wreck the networks.",
    )
    max_abs_action: float = Field(
        1e6,
        gt=0,
        allow_inf_nan=False,
        description="Largest |x| of an action in a transition batch; larger are rejected "
        "(rejected/out_of_range).",
    )
    max_abs_reward: float = Field(
        1e6,
        gt=0,
        allow_inf_nan=False,
        description="Largest |r| of a reward in a transition batch; larger are rejected "
        "(rejected/out_of_range). A reward of 3e38 is a finite float32 that makes SAC's "
        "parameters NaN in one step.",
    )


class LearnerConfig(BaseModel):
    """The learner service: where it trains and how it feeds the actors."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="Where the learner trains: 'cuda' if available under 'auto'."
    )
    publish_every: int = Field(
        1, ge=1, description="Publish weights every this many policy updates."
    )
    publish_hz: float | None = Field(
        10.0,
        gt=0,
        allow_inf_nan=False,
        description="bpp learner: publish weights at most this many times a second, besides "
        "every publish_every updates, so that the weights fan-out is at most weights bytes x "
        "publish_hz x actors whatever the update rate (an actor that joins, or missed a "
        "frame, asks weights/latest). null: every publish_every updates. bpp train (one "
        "process) ignores it and publishes every publish_every updates, so that a run is "
        "deterministic.",
    )
    ingest_queue: int = Field(
        256,
        ge=1,
        description="Decoded batches waiting for the learner; a batch that arrives when this "
        "many wait is dropped undecoded (dropped/queue).",
    )
    ingest_bytes: int = Field(
        256 * 2**20,
        ge=1,
        description="Bytes of frames waiting for the learner (the frames' sizes summed); a "
        "batch that would take the queue past this is dropped undecoded (dropped/queue). An "
        "empty queue takes one frame of any size up to transport.max_message_bytes.",
    )
    max_senders: int = Field(
        4096,
        ge=1,
        description="Senders (actor ids) whose books the learner keeps. At the cap, a new "
        "sender takes the place of the one heard from longest ago among those without a "
        "liveliness token; with none such, its batch is rejected (rejected/too_many_senders).",
    )
    sender_ttl_s: float = Field(
        600.0,
        gt=0,
        description="A sender with no liveliness token and no batch for this long is folded "
        "into the totals (batches_received, lost/gaps) and forgotten (senders_folded).",
    )
    metrics_actors: int = Field(
        64,
        ge=0,
        description="Actors with their own books in the learner's metrics (received/<actor>, "
        "lost/gaps/<actor>, next_seq/<actor>): the live ones first, then those heard from last. "
        "The totals cover all.",
    )
    metrics_every_s: float = Field(
        2.0, gt=0, description="Publish metrics every this many seconds (learner and actors)."
    )
    acks_every_s: float = Field(
        0.05, gt=0, description="Publish the last batch taken from each actor this often."
    )
    evaluate: bool = Field(
        True,
        description="Evaluate in the learner every eval_every env steps (off when an eval "
        "actor does it: bpp launch --eval-actor). The final evaluation always runs.",
    )
    max_updates_per_pass: int = Field(
        16,
        ge=1,
        description="SAC: gradient steps per pass of the learner's loop, at most; between "
        "passes it takes data in, publishes and reports, so this bounds how long those wait.",
    )
    max_backlog: int = Field(
        64,
        ge=1,
        description="SAC: gradient steps the learner may owe before it stops taking data (the "
        "ingest queue then drops its oldest batches, counted); bounds any catch-up.",
    )


class ActorConfig(BaseModel):
    """The actor service: batch size on the wire, buffering, and restarts under bpp launch."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    steps_per_batch: int = Field(
        32, ge=1, description="SAC: vector steps per published batch (PPO: ppo.n_steps)."
    )
    outbox: int = Field(
        64, ge=1, description="Batches buffered while the network is slow; then the oldest drops."
    )
    threads: int = Field(1, ge=1, description="torch threads of an actor process.")
    eval_interval_s: float = Field(
        10.0, ge=0, description="An eval actor evaluates newer weights at most this often."
    )
    max_unconsumed: int | None = Field(
        None,
        ge=1,
        description="Flow control: wait while more than this many of the actor's batches "
        "are on their way to, or waiting in, a learner that acknowledged within the last 2 s, "
        "or while that learner takes no data (SAC's rate limiter); a batch the learner dropped "
        "does not count. An absent learner is never waited for. None: never wait; what the "
        "learner cannot take is dropped and counted.",
    )
    weights_poll_s: float = Field(
        1.0,
        gt=0,
        description="Ask the learner's weights/latest when no weights came for this long: "
        "weights are published with congestion control DROP, so an actor that was slow to "
        "read may miss one.",
    )
    max_restarts: int = Field(
        100, ge=0, description="bpp launch: restarts of a failed actor before it gives up."
    )
    restart_delay_s: float = Field(
        1.0, ge=0, description="bpp launch: first back-off before restarting an actor (doubles)."
    )


class DashboardConfig(BaseModel):
    """The rerun dashboard: the recording ``bpp train`` writes, and the learner's policy probe."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    record: bool = Field(
        True, description="bpp train: write the dashboard to <output_dir>/<run_id>/dashboard.rrd."
    )
    probe_samples: int = Field(
        256,
        ge=1,
        le=4096,
        description="Rotations the learner draws from its policy at the probe observation at "
        "each evaluation, for the dashboard's 3-D view.",
    )


class RunConfig(BaseModel):
    """One training run: environment, algorithm, policy head, budget and outputs.

    Step counts are environment steps (transitions, summed over envs).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    run_id: str = Field(
        "run",
        pattern=r"^[A-Za-z0-9_-]+$",
        description="Run name: the run directory under output_dir and the key prefix bpp/<run>.",
    )
    seed: int = Field(0, ge=0, description="Seed of everything: networks, sampling, envs.")
    env: EnvConfig = Field(default_factory=EnvConfig, description="The environment.")
    algo: Literal["sac", "ppo"] = Field("sac", description="Algorithm: 'sac' or 'ppo'.")
    sac: SACConfig = Field(
        default_factory=SACConfig, description="SAC settings (used when algo='sac')."
    )
    ppo: PPOConfig = Field(
        default_factory=PPOConfig, description="PPO settings (used when algo='ppo')."
    )
    head: HeadConfig = Field(default_factory=HeadConfig, description="The policy head.")
    transport: TransportConfig = Field(
        default_factory=TransportConfig, description="Zenoh transport of the services."
    )
    learner: LearnerConfig = Field(
        default_factory=LearnerConfig, description="The learner service."
    )
    actor: ActorConfig = Field(default_factory=ActorConfig, description="The actor services.")
    dashboard: DashboardConfig = Field(
        default_factory=DashboardConfig, description="The rerun dashboard."
    )
    total_steps: int = Field(10_000, ge=1, description="Environment steps to train for.")
    eval_every: int = Field(
        2_000, ge=0, description="Evaluate every this many env steps (0: only at the end)."
    )
    eval_episodes: int = Field(
        100, ge=1, description="Episodes per evaluation, with the mode action."
    )
    checkpoint_every: int = Field(
        0, ge=0, description="Checkpoint every this many env steps (0: only at the end)."
    )
    log_every: int = Field(
        1_000, ge=1, description="Write a training-metrics record every this many env steps."
    )
    output_dir: Path = Field(Path("runs"), description="Parent directory of run directories.")
    threads: int = Field(1, ge=1, description="torch intra-op threads (torch.set_num_threads).")
    progress: bool = Field(True, description="Show a progress bar.")

    @model_validator(mode="after")
    def _head_fits_env(self) -> RunConfig:
        # A rotation head acts on Wahba's quaternion, a pose head on the ManiSkill tasks'
        # 8-D pose; the box kinds fit any bounded Box action.
        kind = self.head.kind
        allowed: tuple[str, ...]
        if self.env.name == WAHBA:
            allowed = (*ROTATION_KINDS, *BOX_KINDS)
        else:
            allowed = (*POSE_KINDS, *BOX_KINDS)
        if kind not in allowed:
            raise ValueError(
                f"head.kind {kind!r} does not fit env {self.env.name!r}; allowed: "
                + ", ".join(allowed)
            )
        return self

    @property
    def run_dir(self) -> Path:
        """Where this run's checkpoints and logs go: ``output_dir / run_id``."""
        return self.output_dir / self.run_id


def _format_validation_error(err: ValidationError, model: type[BaseModel]) -> str:
    """One line per error: the dotted field, the problem, and the allowed keys where useful."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            parent = _model_at(model, [str(p) for p in e["loc"][:-1]])
            if parent is not None:
                msg += f"; allowed keys here: {', '.join(parent.model_fields)}"
        lines.append(f"  {loc}: {msg}")
    return "invalid config:\n" + "\n".join(lines)


def _submodel(annotation: Any) -> type[BaseModel] | None:
    """The BaseModel class inside ``annotation`` (``X`` or ``X | None``), if any."""
    candidates = [annotation, *typing.get_args(annotation)]
    for c in candidates:
        if isinstance(c, type) and issubclass(c, BaseModel):
            return c
    return None


def _model_at(model: type[BaseModel], path: Sequence[str]) -> type[BaseModel] | None:
    """The model class reached by following ``path`` through nested model fields."""
    current: type[BaseModel] | None = model
    for part in path:
        if current is None or part not in current.model_fields:
            return None
        current = _submodel(current.model_fields[part].annotation)
    return current


def apply_overrides(
    data: Mapping[str, Any], overrides: Sequence[str], model: type[BaseModel] = RunConfig
) -> dict[str, Any]:
    """``data`` with each ``"a.b.c=value"`` set; unknown keys raise :class:`ConfigError`.

    ``value`` is parsed as YAML (``3`` is an int, ``[64,64]`` a list, ``null``
    None). Keys are checked against ``model``'s fields as they are walked, so
    ``sac.lerning_rate=1`` fails naming ``sac.lerning_rate`` and listing the
    keys allowed under ``sac``.
    """
    out: dict[str, Any] = _deep_copy(data)
    for item in overrides:
        key, sep, raw = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ConfigError(
                f"override {item!r} must look like key=value (e.g. sac.batch_size=64)"
            )
        parts = key.split(".")
        current_model: type[BaseModel] | None = model
        node = out
        for depth, part in enumerate(parts):
            if current_model is None:
                parent = ".".join(parts[:depth])
                raise ConfigError(f"override {key!r}: {parent!r} is a value, not a section")
            if part not in current_model.model_fields:
                where = ".".join(parts[:depth]) or "the top level"
                raise ConfigError(
                    f"unknown config key {key!r}; allowed under {where}: "
                    + ", ".join(current_model.model_fields)
                )
            field = current_model.model_fields[part]
            if depth == len(parts) - 1:
                try:
                    node[part] = yaml.safe_load(raw) if raw.strip() else ""
                except yaml.YAMLError as err:
                    raise ConfigError(
                        f"override {key!r}: cannot parse value {raw!r}: {err}"
                    ) from err
            else:
                child = node.get(part)
                if not isinstance(child, dict):
                    child = {}
                    node[part] = child
                node = child
                current_model = _submodel(field.annotation)
    return out


def env_overrides(environ: Mapping[str, str], model: type[BaseModel] = RunConfig) -> list[str]:
    """The ``key=value`` overrides that ``BPP_*`` variables in ``environ`` spell.

    ``BPP_SAC__NET__HIDDEN=[64,64]`` becomes ``sac.net.hidden=[64,64]``
    (names are case-insensitive). Only variables whose first part names a
    field of ``model`` count; the rest are ignored. Sorted by key, so the
    result does not depend on the environment's order.
    """
    out = []
    for name, value in sorted(environ.items()):
        if not name.upper().startswith(ENV_PREFIX):
            continue
        parts = name[len(ENV_PREFIX) :].lower().split(ENV_NESTING)
        if parts[0] in model.model_fields:
            out.append(f"{'.'.join(parts)}={value}")
    return out


def describe_env_overrides(
    environ: Mapping[str, str], model: type[BaseModel] = RunConfig
) -> list[str]:
    """Each override of :func:`env_overrides` with the variable that sets it.

    ``{"BPP_SEED": "3"}`` gives ``["seed=3 (BPP_SEED)"]``; an environment with
    no config variables gives ``[]``. For the start of a run, so that a stray
    variable in the shell cannot change a run unseen.
    """
    out = []
    for item in env_overrides(environ, model):
        key = item.partition("=")[0]
        out.append(f"{item} ({ENV_PREFIX}{key.upper().replace('.', ENV_NESTING)})")
    return out


def _deep_copy(data: Mapping[str, Any]) -> dict[str, Any]:
    return {k: _deep_copy(v) if isinstance(v, Mapping) else v for k, v in data.items()}


def validate_config(data: Mapping[str, Any]) -> RunConfig:
    """``RunConfig`` from a plain mapping; :class:`ConfigError` naming each bad field."""
    try:
        return RunConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_format_validation_error(err, RunConfig)) from None


def load_config(
    path: str | Path | None,
    overrides: Sequence[str] = (),
    environ: Mapping[str, str] | None = None,
) -> RunConfig:
    """Read a YAML run config (or the defaults when ``path`` is None) and apply overrides.

    ``environ`` (e.g. ``os.environ``; default: none) supplies ``BPP_*``
    variables (:func:`env_overrides`), applied before ``overrides``, so that
    an explicit ``--set`` wins. Raises :class:`ConfigError` for a missing or
    malformed file, an unknown key, or a value the field does not allow (the
    message names the field, and for a variable, the variable).
    """
    data: Any = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r} does not exist")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"config file {str(p)!r} is not valid YAML: {err}") from err
        if not isinstance(data, dict):
            raise ConfigError(
                f"config file {str(p)!r} must hold a mapping, got {type(data).__name__}"
            )
    if environ is not None:
        for item in env_overrides(environ):
            key = item.partition("=")[0]
            variable = ENV_PREFIX + key.upper().replace(".", ENV_NESTING)
            try:
                data = apply_overrides(data, [item])
            except ConfigError as err:
                raise ConfigError(f"environment variable {variable}: {err}") from None
    return validate_config(apply_overrides(data, overrides))
