"""The wire codec: round trips, zero-copy views, and one rejection per reason code."""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import numpy as np
import pytest
import torch

from services.config import TransportConfig, validate_config
from services.messages import (
    SCHEMA_VERSION,
    EpisodeReport,
    MetricsReport,
    TensorSpec,
    TransitionBatch,
    Weights,
    to_flat,
)
from services.policy import build_head, build_policy
from services.wire import (
    Kind,
    Limits,
    Reason,
    TransitionSpec,
    WireError,
    decode_episodes,
    decode_metrics,
    decode_transitions,
    decode_weights,
    encode_episodes,
    encode_metrics,
    encode_transitions,
    encode_weights,
)

RUN = "run-1"
ACTOR = "run-1-actor0"
PICK = TransitionSpec((42,), 8, ppo=False, quaternion_slot=(3, 7))
PICK_PPO = TransitionSpec((42,), 8, ppo=True, quaternion_slot=(3, 7))
WAHBA = TransitionSpec((32, 6), 4, ppo=False, quaternion_slot=(0, 4))
SMALL = TransitionSpec((3,), 4, ppo=False, quaternion_slot=(0, 4))


def unit(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.standard_normal((*shape, 4))
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


def make_batch(
    spec: TransitionSpec, T: int = 4, E: int = 3, episodes: int = 2, seed: int = 0, **over
) -> TransitionBatch:
    rng = np.random.default_rng(seed)
    action = rng.uniform(-1, 1, (T, E, spec.action_dim)).astype(np.float32)
    if spec.quaternion_slot is not None:
        action[..., spec.quaternion_slot[0] : spec.quaternion_slot[1]] = unit(rng, (T, E))
    fields = dict(
        actor_id=ACTOR,
        policy_version=7,
        seq=11,
        incarnation=2,
        obs=rng.standard_normal((T, E, *spec.obs_shape)).astype(np.float32),
        action=action,
        reward=rng.standard_normal((T, E)).astype(np.float32),
        next_obs=rng.standard_normal((T, E, *spec.obs_shape)).astype(np.float32),
        terminated=rng.random((T, E)) < 0.3,
        truncated=rng.random((T, E)) < 0.3,
        episode_return=rng.standard_normal(episodes),
        episode_length=rng.integers(1, 50, episodes),
        episode_success=np.array([1.0, 0.0, np.nan] * episodes, np.float32)[:episodes],
    )
    if spec.ppo:
        fields["log_prob"] = rng.standard_normal((T, E)).astype(np.float32)
        fields["value"] = rng.standard_normal((T, E)).astype(np.float32)
    fields.update(over)
    return TransitionBatch(**fields)


def make_weights(**over) -> Weights:
    spec = (TensorSpec("a", (2, 3), 0), TensorSpec("b", (4,), 6))
    fields = dict(version=3, manifest=spec, data=np.arange(10, dtype=np.float32), incarnation=1)
    fields.update(over)
    return Weights(**fields)


def make_episodes(k: int = 3, **over) -> EpisodeReport:
    fields = dict(
        actor_id=ACTOR,
        kind="eval",
        step=1200,
        policy_version=5,
        incarnation=1,
        returns=np.linspace(-3, 2, k),
        lengths=np.arange(1, k + 1, dtype=np.int64),
        successes=np.array([1, 0, np.nan] * k, np.float32)[:k],
        angle_errors=np.array([0.1, np.nan, 3.0] * k, np.float32)[:k],
    )
    fields.update(over)
    return EpisodeReport(**fields)


def make_metrics(**over) -> MetricsReport:
    fields = dict(
        source="learner",
        step=40,
        wall_time=1.8e9,
        values={"loss/actor": -0.5, "sps": 1200, "entropy": math.nan, "q": math.inf},
    )
    fields.update(over)
    return MetricsReport(**fields)


def assert_same(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> None:
    assert list(a) == list(b)
    for name in a:
        assert a[name].dtype == b[name].dtype, name
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


# ---- round trips ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "spec,episodes",
    [(PICK, 0), (PICK, 3), (PICK_PPO, 0), (PICK_PPO, 2), (WAHBA, 4)],
    ids=["sac", "sac-episodes", "ppo", "ppo-episodes", "wahba"],
)
def test_transitions_round_trip(spec, episodes):
    batch = make_batch(spec, episodes=episodes)
    frame = encode_transitions(batch, RUN)
    back = decode_transitions(frame, RUN, spec, actor_id=ACTOR)
    assert_same(batch.arrays(), back.arrays())
    assert back.header() == batch.header()
    assert (back.seq, back.incarnation, back.policy_version) == (11, 2, 7)
    assert encode_transitions(back, RUN) == frame  # one message, one encoding


def test_transitions_of_flat_obs_and_no_quaternion_slot():
    spec = TransitionSpec((5,), 2, ppo=False)
    batch = make_batch(spec, policy_version=-1)
    back = decode_transitions(encode_transitions(batch, RUN), RUN, spec)
    assert_same(batch.arrays(), back.arrays())
    assert back.policy_version == -1


def test_weights_round_trip_from_a_policy():
    config = validate_config({"env": {"wahba": {"n_matches": 8}}, "sac": {"net": {"hidden": [16]}}})
    head = build_head(config.head, gym.spaces.Box(-1, 1, (4,), np.float32))
    torch.manual_seed(0)
    policy = build_policy(config, (8, 6), head)
    weights = to_flat(policy.state_dict(), version=12, incarnation=3)
    frame = encode_weights(weights, RUN)
    back = decode_weights(frame, RUN, manifest=weights.manifest)
    assert back.stamp == (3, 12) and back.manifest == weights.manifest
    np.testing.assert_array_equal(back.data, weights.data)
    free = decode_weights(frame, RUN)  # no manifest to match: the frame's own
    assert free.manifest == weights.manifest
    policy.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in _tensors(free).items()})


def _tensors(w: Weights) -> dict[str, np.ndarray]:
    return {s.name: w.data[s.offset : s.offset + s.numel].reshape(s.shape) for s in w.manifest}


@pytest.mark.parametrize("k", [0, 1, 5])
def test_episodes_round_trip(k):
    report = make_episodes(k)
    back = decode_episodes(encode_episodes(report, RUN), RUN, actor_id=ACTOR)
    assert_same(report.arrays(), back.arrays())
    assert back.header() == report.header() and back.size == k


def test_metrics_round_trip_with_non_finite_values():
    report = make_metrics()
    frame = encode_metrics(report, RUN)
    back = decode_metrics(frame, RUN, source="learner")
    assert (back.source, back.step, back.wall_time) == ("learner", 40, 1.8e9)
    assert back.values["loss/actor"] == -0.5 and back.values["sps"] == 1200.0
    assert math.isnan(back.values["entropy"]) and math.isnan(back.values["q"])  # inf too
    assert b"null" in frame and b"NaN" not in frame and b"Infinity" not in frame


# ---- views ----------------------------------------------------------------------------------
def _aligned_copy(frame: bytes) -> np.ndarray:
    buf = np.zeros(len(frame) + 64, np.uint8)
    start = -buf.ctypes.data % 64
    out = buf[start : start + len(frame)]
    out[:] = np.frombuffer(frame, np.uint8)
    return out


def test_arrays_are_aligned_read_only_views_of_the_input():
    batch = make_batch(PICK_PPO, episodes=3)
    frame = encode_transitions(batch, RUN)
    whole = np.frombuffer(frame, np.uint8)
    back = decode_transitions(frame, RUN, PICK_PPO)
    header_len = struct.unpack_from("<I", frame, 8)[0]
    region = -(-(12 + header_len) // 64) * 64
    assert region % 64 == 0 and frame[12 + header_len : region] == bytes(region - 12 - header_len)
    for name, a in back.arrays().items():
        assert np.shares_memory(a, whole), name
        assert not a.flags.writeable, name
    # In a 64-aligned (and writable) buffer every array is 64-aligned and still read-only.
    buf = _aligned_copy(frame)
    back = decode_transitions(memoryview(buf), RUN, PICK_PPO)
    for name, a in back.arrays().items():
        assert a.ctypes.data % 64 == 0, name
        assert np.shares_memory(a, buf) and not a.flags.writeable, name
    assert back.as_flat()["obs"].base is not None  # reshapes, not copies
    w = decode_weights(memoryview(_aligned_copy(encode_weights(make_weights(), RUN))), RUN)
    assert w.data.ctypes.data % 64 == 0 and not w.data.flags.writeable


def test_decode_accepts_bytearray_and_refuses_objects_without_a_buffer():
    frame = encode_episodes(make_episodes(), RUN)
    back = decode_episodes(bytearray(frame), RUN)
    assert not back.returns.flags.writeable
    with pytest.raises(TypeError):
        decode_episodes("not bytes", RUN)  # type: ignore[arg-type]


def test_limits_from_config_and_wire_error_format():
    limits = Limits.from_config(TransportConfig(max_message_bytes=4096, max_header_bytes=512))
    assert limits == Limits(4096, 512)
    err = WireError(Reason.WRONG_RUN, "run 'a'")
    assert isinstance(err, ValueError) and str(err) == "wrong_run: run 'a'"
    assert err.reason is Reason.WRONG_RUN and err.detail == "run 'a'"


# ---- frame surgery for the rejection cases --------------------------------------------------
@dataclass
class Frame:
    magic: bytes
    version: int
    kind: int
    header: dict
    region: bytes  # the array region (after the header padding)

    @classmethod
    def parse(cls, frame: bytes) -> Frame:
        magic, version, kind, hlen = struct.unpack_from("<4sHHI", frame)
        start = -(-(12 + hlen) // 64) * 64
        return cls(magic, version, kind, json.loads(frame[12 : 12 + hlen]), frame[start:])

    def bytes(self, raw_header: bytes | None = None) -> bytes:
        if raw_header is None:  # canonical JSON, as the encoder writes it
            header = json.dumps(self.header, separators=(",", ":"), ensure_ascii=False).encode()
        else:
            header = raw_header
        prefix = struct.pack("<4sHHI", self.magic, self.version, self.kind, len(header))
        pad = -(12 + len(header)) % 64
        return prefix + header + bytes(pad) + self.region

    def array(self, name: str) -> dict:
        return next(a for a in self.header["arrays"] if a["name"] == name)


def edit(frame: bytes, change: Callable[[Frame], object]) -> bytes:
    """``frame`` after ``change`` edits its parsed parts (or returns the new bytes)."""
    f = Frame.parse(frame)
    out = change(f)
    return out if isinstance(out, bytes) else f.bytes()


def prefix(frame: bytes, **fields) -> bytes:
    """``frame`` with prefix fields (``magic``, ``version``, ``kind``) replaced."""
    return edit(frame, lambda f: vars(f).update(fields))


def head(frame: bytes, **fields) -> bytes:
    """``frame`` with header fields replaced (a value of ``...`` deletes the field)."""
    f = Frame.parse(frame)
    for k, v in fields.items():
        if v is ...:
            del f.header[k]
        else:
            f.header[k] = v
    return f.bytes()


def entry(frame: bytes, name: str, **fields) -> bytes:
    """``frame`` with fields of the header's entry for array ``name`` replaced."""
    return edit(frame, lambda f: f.array(name).update(fields))


def manifest(frame: bytes, i: int, **fields) -> bytes:
    """A weights ``frame`` with fields of manifest entry ``i`` replaced."""
    return edit(frame, lambda f: f.header["manifest"][i].update(fields))


def raw_header(frame: bytes, header: bytes) -> bytes:
    return edit(frame, lambda f: f.bytes(header))


def nonzero_padding(frame: bytes) -> bytes:
    hlen = struct.unpack_from("<I", frame, 8)[0]
    assert (12 + hlen) % 64 != 0
    out = bytearray(frame)
    out[12 + hlen] = 1
    return bytes(out)


def array_byte(frame: bytes, name: str, value: int) -> bytes:
    """``frame`` with the first byte of array ``name`` set to ``value``."""
    f = Frame.parse(frame)
    region = bytearray(f.region)
    region[f.array(name)["offset"]] = value
    f.region = bytes(region)
    return f.bytes()


SMALL_PPO = TransitionSpec((3,), 4, ppo=True, quaternion_slot=(0, 4))
SAC_FRAME = encode_transitions(make_batch(SMALL), RUN)
PPO_FRAME = encode_transitions(make_batch(SMALL_PPO), RUN)
WAHBA_FRAME = encode_transitions(make_batch(WAHBA), RUN)
WEIGHTS_FRAME = encode_weights(make_weights(), RUN)
EPISODES_FRAME = encode_episodes(make_episodes(), RUN)
METRICS_FRAME = encode_metrics(make_metrics(), RUN)


def batch_with(name: str, value, spec: TransitionSpec = SMALL) -> bytes:
    """A transitions frame whose array ``name`` has ``value`` in its first element."""
    arr = getattr(make_batch(spec), name).copy()
    arr.reshape(-1)[0] = value
    return encode_transitions(make_batch(spec, **{name: arr}), RUN)


def transitions(frame: bytes, spec: TransitionSpec = SMALL, **kw):
    return lambda: decode_transitions(frame, RUN, spec, **kw)


def weights(frame: bytes, **kw):
    return lambda: decode_weights(frame, RUN, **kw)


def episodes(frame: bytes, **kw):
    return lambda: decode_episodes(frame, RUN, **kw)


def metrics(frame: bytes, **kw):
    return lambda: decode_metrics(frame, RUN, **kw)


BAD_ROTATION = make_batch(SMALL).action.copy()
BAD_ROTATION[1, 2, :4] *= 1.0015
GOOD_ROTATION = make_batch(SMALL).action.copy()
GOOD_ROTATION[1, 2, :4] *= 1.0009
NAN_VALUE = make_batch(SMALL_PPO, value=np.full((4, 3), np.nan, np.float32))


def _raw(frame: bytes) -> bytes:
    return frame[12 : 12 + struct.unpack_from("<I", frame, 8)[0]]


_SAC_HEADER = json.loads(_raw(SAC_FRAME))
#: Headers that hold the same content as SAC_FRAME's, written another way.
SPACED = json.dumps(_SAC_HEADER).encode()  # json.dumps' default ", " and ": "
REORDERED = json.dumps(
    {"actor_id": _SAC_HEADER["actor_id"], **_SAC_HEADER}, separators=(",", ":")
).encode()
DUPLICATED = _raw(SAC_FRAME).replace(b'"seq":11,', b'"seq":10,"seq":11,')
ESCAPED = _raw(SAC_FRAME).replace(ACTOR.encode(), b"run-1-\\u0061ctor0")  # "a" as \u0061
INT_WALL_TIME = _raw(METRICS_FRAME).replace(b'"wall_time":1800000000.0', b'"wall_time":1800000000')
METRIC_TWICE = _raw(METRICS_FRAME).replace(b'"sps":1200.0', b'"sps":1.0,"sps":1200.0')
AN_ARRAY = {"name": "x", "dtype": "float32", "shape": [0], "offset": 0, "nbytes": 0}
SWAPPED = (TensorSpec("a", (3, 2), 0), TensorSpec("b", (4,), 6))

# (reason, id, a call that must raise WireError with that reason)
CASES: list[tuple[Reason, str, Callable[[], object]]] = [
    (Reason.TOO_LARGE, "frame", transitions(SAC_FRAME, limits=Limits(len(SAC_FRAME) - 1))),
    (Reason.HEADER_TOO_LARGE, "header", transitions(SAC_FRAME, limits=Limits(2**20, 100))),
    (Reason.TRUNCATED, "prefix", transitions(SAC_FRAME[:11])),
    (Reason.TRUNCATED, "header", transitions(SAC_FRAME[:40])),
    (Reason.TRUNCATED, "arrays", transitions(SAC_FRAME[:-1])),
    (Reason.TRAILING_BYTES, "zeros", transitions(SAC_FRAME + bytes(64))),
    (Reason.BAD_MAGIC, "magic", transitions(prefix(SAC_FRAME, magic=b"BPPX"))),
    (Reason.BAD_VERSION, "old", transitions(prefix(SAC_FRAME, version=SCHEMA_VERSION - 1))),
    (Reason.BAD_KIND, "weights-as-transitions", transitions(WEIGHTS_FRAME)),
    (Reason.BAD_KIND, "transitions-as-weights", weights(SAC_FRAME)),
    (Reason.BAD_KIND, "unknown", transitions(prefix(SAC_FRAME, kind=99))),
    (Reason.BAD_HEADER, "not-json", transitions(raw_header(SAC_FRAME, b"{not json"))),
    (Reason.BAD_HEADER, "not-utf8", transitions(raw_header(SAC_FRAME, b'{"run_id":"\xff"}'))),
    (Reason.BAD_HEADER, "deep", transitions(raw_header(SAC_FRAME, b"[" * 5000 + b"]" * 5000))),
    (Reason.BAD_HEADER, "not-object", transitions(raw_header(SAC_FRAME, b"[1, 2]"))),
    (Reason.BAD_HEADER, "string-seq", transitions(head(SAC_FRAME, seq="11"))),
    (Reason.BAD_HEADER, "float-seq", transitions(head(SAC_FRAME, seq=11.0))),
    (Reason.BAD_HEADER, "bool-seq", transitions(head(SAC_FRAME, seq=True))),
    (Reason.BAD_HEADER, "nan-literal", metrics(head(METRICS_FRAME, wall_time=math.nan))),
    (Reason.BAD_HEADER, "inf-literal", metrics(head(METRICS_FRAME, values={"a": math.inf}))),
    (
        Reason.BAD_HEADER,
        "array-twice",
        transitions(edit(SAC_FRAME, lambda f: f.header["arrays"].append(f.array("obs")))),
    ),
    (Reason.MISSING_FIELD, "seq", transitions(head(SAC_FRAME, seq=...))),
    (
        Reason.MISSING_FIELD,
        "entry-key",
        transitions(edit(SAC_FRAME, lambda f: f.array("obs").pop("nbytes"))),
    ),
    (
        Reason.MISSING_FIELD,
        "reward",
        transitions(edit(SAC_FRAME, lambda f: f.header["arrays"].remove(f.array("reward")))),
    ),
    (Reason.MISSING_FIELD, "ppo-fields", transitions(SAC_FRAME, spec=SMALL_PPO)),
    (Reason.UNEXPECTED_FIELD, "key", transitions(head(SAC_FRAME, priority=1))),
    (Reason.UNEXPECTED_FIELD, "ppo-fields", transitions(PPO_FRAME, spec=SMALL)),
    (Reason.UNEXPECTED_FIELD, "metrics-array", metrics(head(METRICS_FRAME, arrays=[AN_ARRAY]))),
    (Reason.WRONG_RUN, "run", lambda: decode_transitions(SAC_FRAME, "run-2", SMALL)),
    (Reason.BAD_ACTOR_ID, "slash", transitions(head(SAC_FRAME, actor_id="a/b"))),
    (Reason.BAD_ACTOR_ID, "wildcard", transitions(head(SAC_FRAME, actor_id="**"))),
    (Reason.BAD_ACTOR_ID, "empty", transitions(head(SAC_FRAME, actor_id=""))),
    (Reason.BAD_ACTOR_ID, "newline", transitions(head(SAC_FRAME, actor_id=ACTOR + "\n"))),
    (Reason.BAD_ACTOR_ID, "not-the-key", transitions(SAC_FRAME, actor_id="run-1-actor1")),
    (Reason.BAD_ACTOR_ID, "episodes-key", episodes(EPISODES_FRAME, actor_id="x")),
    (Reason.BAD_ACTOR_ID, "too-long", transitions(head(SAC_FRAME, actor_id="a" * 65))),
    (Reason.BAD_ACTOR_ID, "reserved", transitions(head(SAC_FRAME, actor_id="learner"))),
    (Reason.BAD_ACTOR_ID, "reserved-eval", episodes(head(EPISODES_FRAME, actor_id="learner"))),
    (Reason.BAD_ACTOR_ID, "long-source", metrics(head(METRICS_FRAME, source="s" * 65))),
    (Reason.BAD_ACTOR_ID, "metrics-source", metrics(METRICS_FRAME, source="actor3")),
    (Reason.BAD_DTYPE, "float64-reward", transitions(entry(SAC_FRAME, "reward", dtype="float64"))),
    (Reason.BAD_DTYPE, "unknown", transitions(entry(SAC_FRAME, "obs", dtype="object"))),
    (Reason.BAD_DTYPE, "int64-flags", transitions(entry(SAC_FRAME, "terminated", dtype="int64"))),
    (Reason.BAD_SIZE, "nbytes", transitions(entry(SAC_FRAME, "obs", nbytes=4 * 36 + 4))),
    (Reason.BAD_SIZE, "weights-nbytes", weights(entry(WEIGHTS_FRAME, "data", nbytes=36))),
    (Reason.BAD_SHAPE, "obs", transitions(SAC_FRAME, spec=TransitionSpec((4,), 4, ppo=False))),
    (Reason.BAD_SHAPE, "points", transitions(WAHBA_FRAME, TransitionSpec((16, 6), 4, ppo=False))),
    (Reason.BAD_SHAPE, "action-dim", transitions(SAC_FRAME, TransitionSpec((3,), 5, ppo=False))),
    (Reason.BAD_SHAPE, "reward-1d", transitions(entry(SAC_FRAME, "reward", shape=[12]))),
    (Reason.BAD_SHAPE, "empty-batch", transitions(entry(SAC_FRAME, "reward", shape=[0, 3]))),
    (
        Reason.BAD_SHAPE,
        "episodes-2d",
        transitions(entry(SAC_FRAME, "episode_return", shape=[1, 2])),
    ),
    (Reason.BAD_SHAPE, "huge-dims", weights(entry(WEIGHTS_FRAME, "data", shape=[0, 10**30]))),
    (Reason.BAD_LAYOUT, "offset", transitions(entry(SAC_FRAME, "obs", offset=64))),
    (Reason.BAD_LAYOUT, "overlap", transitions(entry(SAC_FRAME, "next_obs", offset=0))),
    (Reason.BAD_LAYOUT, "padding", transitions(nonzero_padding(SAC_FRAME))),
    (Reason.NON_CANONICAL, "spaces", transitions(raw_header(SAC_FRAME, SPACED))),
    (Reason.NON_CANONICAL, "key-order", transitions(raw_header(SAC_FRAME, REORDERED))),
    (Reason.NON_CANONICAL, "duplicate-key", transitions(raw_header(SAC_FRAME, DUPLICATED))),
    (Reason.NON_CANONICAL, "u-escape", transitions(raw_header(SAC_FRAME, ESCAPED))),
    (Reason.NON_CANONICAL, "int-float", metrics(raw_header(METRICS_FRAME, INT_WALL_TIME))),
    (Reason.NON_CANONICAL, "metric-twice", metrics(raw_header(METRICS_FRAME, METRIC_TWICE))),
    (Reason.OUT_OF_RANGE, "reward", transitions(batch_with("reward", 3e38))),
    (Reason.OUT_OF_RANGE, "obs", transitions(batch_with("obs", -2e6))),
    (Reason.OUT_OF_RANGE, "next-obs", transitions(batch_with("next_obs", 1e7))),
    (
        Reason.OUT_OF_RANGE,
        "action",
        transitions(
            batch_with("action", 5.0, PICK), PICK, limits=Limits(2**26, 2**20, max_abs_action=4.0)
        ),
    ),
    (Reason.NON_FINITE, "obs-nan", transitions(batch_with("obs", np.nan))),
    (Reason.NON_FINITE, "next-obs-inf", transitions(batch_with("next_obs", -np.inf))),
    (Reason.NON_FINITE, "reward", transitions(batch_with("reward", np.nan))),
    (Reason.NON_FINITE, "action", transitions(batch_with("action", np.inf))),
    (Reason.NON_FINITE, "value", transitions(encode_transitions(NAN_VALUE, RUN), SMALL_PPO)),
    (Reason.NON_FINITE, "episode-return", transitions(batch_with("episode_return", np.nan))),
    (
        Reason.NON_FINITE,
        "weights",
        weights(encode_weights(make_weights(data=np.full(10, np.inf, np.float32)), RUN)),
    ),
    (
        Reason.NON_FINITE,
        "report-return",
        episodes(encode_episodes(make_episodes(returns=np.array([0, np.nan, 1.0])), RUN)),
    ),
    (
        Reason.NOT_UNIT_QUATERNION,
        "long",
        transitions(encode_transitions(make_batch(SMALL, action=BAD_ROTATION), RUN)),
    ),
    (
        Reason.NOT_UNIT_QUATERNION,
        "zero",
        transitions(
            encode_transitions(make_batch(PICK, action=np.zeros((4, 3, 8), np.float32)), RUN), PICK
        ),
    ),
    (Reason.BAD_MANIFEST, "receiver's", weights(WEIGHTS_FRAME, manifest=SWAPPED)),
    (Reason.BAD_MANIFEST, "count", weights(WEIGHTS_FRAME, manifest=SWAPPED[:1])),
    (Reason.BAD_MANIFEST, "gap", weights(manifest(WEIGHTS_FRAME, 1, offset=7))),
    (Reason.BAD_MANIFEST, "short", weights(manifest(WEIGHTS_FRAME, 1, shape=[3]))),
    (Reason.BAD_MANIFEST, "twice", weights(manifest(WEIGHTS_FRAME, 1, name="a"))),
    (Reason.BAD_MANIFEST, "negative", weights(manifest(WEIGHTS_FRAME, 1, shape=[-4, -1]))),
    (Reason.BAD_VALUE, "seq", transitions(head(SAC_FRAME, seq=-1))),
    (Reason.BAD_VALUE, "seq-before-first", transitions(head(SAC_FRAME, first_seq=12))),
    (Reason.BAD_VALUE, "actor-start", transitions(head(SAC_FRAME, actor_start=2**53))),
    (Reason.BAD_VALUE, "policy-version", transitions(head(SAC_FRAME, policy_version=-2))),
    (Reason.BAD_VALUE, "incarnation", transitions(head(SAC_FRAME, incarnation=-1))),
    (Reason.BAD_VALUE, "weights-version", weights(head(WEIGHTS_FRAME, version=-1))),
    (Reason.BAD_VALUE, "bool-byte", transitions(array_byte(SAC_FRAME, "truncated", 2))),
    (Reason.BAD_VALUE, "success", transitions(batch_with("episode_success", 0.5))),
    (Reason.BAD_VALUE, "length", transitions(batch_with("episode_length", 0))),
    (Reason.BAD_VALUE, "episodes-kind", episodes(head(EPISODES_FRAME, kind="test"))),
    (Reason.BAD_VALUE, "metrics-step", metrics(head(METRICS_FRAME, step=-5))),
    (Reason.BAD_VALUE, "metric-name", metrics(head(METRICS_FRAME, values={"": 1.0}))),
    (
        Reason.BAD_VALUE,
        "angle",
        episodes(encode_episodes(make_episodes(angle_errors=np.array([4, 0, 0], np.float32)), RUN)),
    ),
]


def test_every_reason_has_a_case():
    assert {reason for reason, _, _ in CASES} == set(Reason)


@pytest.mark.parametrize(
    "reason,call", [(r, c) for r, _, c in CASES], ids=[f"{r}-{i}" for r, i, _ in CASES]
)
def test_rejects(reason, call):
    with pytest.raises(WireError) as info:
        call()
    assert info.value.reason is reason, str(info.value)


def test_a_quaternion_within_tolerance_passes():
    batch = make_batch(SMALL, action=GOOD_ROTATION)
    decode_transitions(encode_transitions(batch, RUN), RUN, SMALL)


def test_encode_refuses_ids_that_are_not_key_segments():
    with pytest.raises(WireError, match="bad_actor_id"):
        encode_transitions(make_batch(SMALL, actor_id="a/b"), RUN)
    with pytest.raises(WireError, match="bad_actor_id"):
        encode_weights(make_weights(), "run/*")
    with pytest.raises(WireError, match="bad_actor_id"):
        encode_metrics(make_metrics(source="actor 3"), RUN)


def test_transition_spec_checks_its_slot():
    with pytest.raises(ValueError, match="quaternion_slot"):
        TransitionSpec((3,), 8, ppo=False, quaternion_slot=(5, 9))
    with pytest.raises(ValueError, match="quaternion_slot"):
        TransitionSpec((3,), 8, ppo=False, quaternion_slot=(0, 3))


# ---- robustness -----------------------------------------------------------------------------
SMALL_FRAMES = {
    "transitions": (
        encode_transitions(make_batch(SMALL, T=1, E=2, episodes=1), RUN),
        lambda d: decode_transitions(d, RUN, SMALL),
    ),
    "weights": (WEIGHTS_FRAME, lambda d: decode_weights(d, RUN)),
    "episodes": (encode_episodes(make_episodes(1), RUN), lambda d: decode_episodes(d, RUN)),
    "metrics": (METRICS_FRAME, lambda d: decode_metrics(d, RUN)),
}


@pytest.mark.parametrize("kind", list(SMALL_FRAMES))
def test_every_truncation_is_rejected_as_truncated(kind):
    frame, decode = SMALL_FRAMES[kind]
    decode(frame)
    for cut in range(len(frame)):
        with pytest.raises(WireError) as info:
            decode(frame[:cut])
        assert info.value.reason is Reason.TRUNCATED, (cut, str(info.value))


@pytest.mark.parametrize("kind", list(SMALL_FRAMES))
def test_random_byte_flips_raise_only_wire_errors(kind):
    frame, decode = SMALL_FRAMES[kind]
    hlen = struct.unpack_from("<I", frame, 8)[0]
    rng = np.random.default_rng(0)
    rejected = 0
    for trial in range(1500):
        data = bytearray(frame)
        # Mostly the prefix and header; a quarter anywhere in the frame.
        end = len(frame) if trial % 4 == 0 else 12 + hlen
        for pos in rng.integers(0, end, rng.integers(1, 4)):
            data[pos] = int(rng.integers(0, 256))
        try:
            decode(bytes(data))
        except WireError:
            rejected += 1
    assert rejected > 1000


def test_kind_codes_are_distinct_and_stable():
    assert [k.value for k in Kind] == [1, 2, 3, 4, 5]


def test_a_frame_of_schema_2_is_refused_naming_both_versions():
    """A sender of the release before actor_start and first_seq: its frame (schema 2, its
    header without those fields) is refused before its header is read, with a reason."""
    header = json.loads(SAC_FRAME[12 : 12 + struct.unpack_from("<I", SAC_FRAME, 8)[0]])
    del header["actor_start"], header["first_seq"]
    old = Frame.parse(SAC_FRAME)
    old.version, old.header = 2, header
    with pytest.raises(WireError) as info:
        decode_transitions(old.bytes(), RUN, SMALL)
    assert info.value.reason is Reason.BAD_VERSION
    assert "schema version 2, this receiver reads 3" in str(info.value)
    assert "same bpp release" in str(info.value)


def test_ids_of_64_characters_pass_and_peek_checks_what_decode_checks_first():
    from services.wire import peek_transitions

    batch = make_batch(SMALL, actor_id="a" * 64, actor_start=2**53 - 1, first_seq=3, seq=5)
    frame = encode_transitions(batch, RUN)
    peeked = peek_transitions(frame, RUN, actor_id="a" * 64)
    back = decode_transitions(frame, RUN, SMALL, actor_id="a" * 64)
    assert (peeked.actor_id, peeked.actor_start, peeked.first_seq, peeked.seq) == (
        "a" * 64, 2**53 - 1, 3, 5,
    )  # fmt: skip
    assert (back.actor_start, back.first_seq, back.seq) == (2**53 - 1, 3, 5)
    # A frame bad in its header fails peek with decode's reason; one bad in its arrays
    # passes peek.
    with pytest.raises(WireError, match="bad_value: seq must be in"):
        peek_transitions(head(SAC_FRAME, first_seq=99), RUN)
    bad = batch_with("reward", 3e38)
    peek_transitions(bad, RUN)
    with pytest.raises(WireError, match="out_of_range"):
        decode_transitions(bad, RUN, SMALL)


def test_weights_stamp_reads_the_version_from_the_header_and_checks_the_prefix():
    from services.wire import weights_stamp

    frame = encode_weights(make_weights(version=41, incarnation=2), RUN)
    assert weights_stamp(frame) == (2, 41)
    assert weights_stamp(encode_weights(make_weights(version=42, incarnation=2), RUN)) > (2, 41)
    with pytest.raises(WireError) as err:  # not a weights frame
        weights_stamp(encode_metrics(make_metrics(), RUN))
    assert err.value.reason == Reason.BAD_KIND
    with pytest.raises(WireError) as err:
        weights_stamp(frame[:11])
    assert err.value.reason == Reason.TRUNCATED
    bad = bytearray(frame)
    bad[12] = ord("[")  # the header is no longer a JSON object with the two keys
    with pytest.raises(WireError):
        weights_stamp(bytes(bad))
