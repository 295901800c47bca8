"""Bad input from a stranger on the network: generated frames against a real learner and actor.

Hypothesis makes the frames (derandomized, so CI sees the same ones every run)
and checks each against the decoder in-process, so a failure shrinks to one
small frame. Then a foreign Zenoh session sends them all, in bulk, through a
router on loopback to a :class:`LearnerService` (or an :class:`ActorService`)
on a :class:`ZenohTransport`, and the service's counts by reason must equal
the decoder's, with its state unchanged.
"""

from __future__ import annotations

import collections
import contextlib
import copy
import ctypes
import gc
import json
import math
import struct
import time
import tracemalloc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pytest
import torch

pytest.importorskip("zenoh", reason="eclipse-zenoh is not installed")
hypothesis = pytest.importorskip("hypothesis", reason="hypothesis is not installed")
psutil = pytest.importorskip("psutil", reason="psutil is not installed")

from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from services.config import RunConfig, TransportConfig  # noqa: E402
from services.messages import (  # noqa: E402
    SCHEMA_VERSION,
    EpisodeReport,
    MetricsReport,
    TransitionBatch,
    Weights,
    to_flat,
)
from services.transport import ZenohTransport, open_zenoh, zenoh_config  # noqa: E402
from services.wire import (  # noqa: E402
    ALIGNMENT,
    MAGIC,
    Kind,
    Limits,
    Reason,
    TransitionSpec,
    WireError,
    decode_episodes,
    decode_probe,
    decode_transitions,
    decode_weights,
    encode_episodes,
    encode_metrics,
    encode_probe,
    encode_transitions,
    encode_weights,
)

RUN = "fuzz"
#: Small caps, so oversize frames stay cheap to make and send.
MAX_MESSAGE = 64 * 1024
MAX_HEADER = 8192
LIMITS = Limits(MAX_MESSAGE, MAX_HEADER)
N_MATCHES = 8
#: What the learner of :func:`learner_config` expects: Wahba points, a quaternion action.
SPEC = TransitionSpec((N_MATCHES, 6), 4, ppo=False, quaternion_slot=(0, 4))
PREFIX = struct.Struct("<4sHHI")
#: Frames generated per mutation, and rounds of sending them all.
PER_MUTATION = 48
ROUNDS = 3
#: RSS growth allowed over all rounds. Measured: 1.3 to 12.4 MB in 11 runs, up and down between
#: rounds rather than with the frames (Zenoh's buffers, the C heap); keeping the frames would
#: take about 10 MB a round.
RSS_BOUND_MB = 20.0
#: Python memory still allocated after rounds 2 and 3 that was allocated during them.
PYTHON_BOUND_MB = 0.5
NET = {
    "encoder": "pointnet",
    "pointnet": {"conv_widths": [8], "head_widths": [8], "features_dim": 8},
    "hidden": [8],
}


# ---- frames ---------------------------------------------------------------------------
def unit_quaternions(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    q = rng.standard_normal((*shape, 4))
    return (q / np.linalg.norm(q, axis=-1, keepdims=True)).astype(np.float32)


def valid_batch(seed: int, T: int = 2, E: int = 2, K: int = 1, actor: str = "actor0", seq: int = 0):
    rng = np.random.default_rng(seed)
    return TransitionBatch(
        actor_id=actor,
        policy_version=0,
        seq=seq,
        obs=rng.standard_normal((T, E, *SPEC.obs_shape)).astype(np.float32),
        action=unit_quaternions(rng, (T, E)),
        reward=rng.standard_normal((T, E)).astype(np.float32),
        next_obs=rng.standard_normal((T, E, *SPEC.obs_shape)).astype(np.float32),
        terminated=rng.random((T, E)) < 0.3,
        truncated=np.zeros((T, E), bool),
        episode_return=rng.standard_normal(K),
        episode_length=rng.integers(1, 50, K),
        episode_success=np.full(K, np.nan, np.float32),
    )


def split(frame: bytes) -> tuple[dict, bytes]:
    """``(header, array region)`` of a frame made by ``encode_*``."""
    hlen = PREFIX.unpack_from(frame)[3]
    start = -(-(12 + hlen) // ALIGNMENT) * ALIGNMENT
    return json.loads(frame[12 : 12 + hlen]), frame[start:]


def canonical(header: dict) -> bytes:
    """A header's JSON as the encoder writes it (compact, UTF-8)."""
    return json.dumps(header, separators=(",", ":"), ensure_ascii=False).encode()


def join(header: dict | bytes, body: bytes, kind: int = Kind.TRANSITIONS, hlen: int | None = None):
    """A frame of ``header`` (a dict, or raw bytes) and ``body``, padded canonically."""
    raw = header if isinstance(header, bytes) else canonical(header)
    start = -(-(12 + len(raw)) // ALIGNMENT) * ALIGNMENT
    prefix = PREFIX.pack(MAGIC, SCHEMA_VERSION, kind, len(raw) if hlen is None else hlen)
    return prefix + raw + bytes(start - 12 - len(raw)) + body


def entry(header: dict, name: str) -> dict:
    return next(a for a in header["arrays"] if a["name"] == name)


def relayout(header: dict) -> None:
    """Give every array the offset and byte count its shape and dtype imply."""
    size = {"float32": 4, "float64": 8, "int64": 8, "bool": 1}
    end = 0
    for a in header["arrays"]:
        a["offset"] = -(-end // ALIGNMENT) * ALIGNMENT
        a["nbytes"] = math.prod(a["shape"]) * size.get(a["dtype"], 1)
        end = a["offset"] + a["nbytes"]


@dataclass(frozen=True)
class Bad:
    """A frame to send on ``bpp/<run>/transitions/<key>``, and the reasons it may be refused for."""

    what: str
    key: str
    payload: bytes
    reasons: frozenset[str]


ARRAYS = ("obs", "next_obs", "action", "reward", "terminated", "truncated",
          "episode_return", "episode_length", "episode_success")  # fmt: skip
FLOATS = ("obs", "next_obs", "action", "reward", "episode_return")
DTYPES = ("float32", "float64", "int64", "bool", "uint8", "<f4", "complex64", "object", "")
BAD_IDS = ("a/b", "*", "**", "a*", "$*", "actor0\n", "", "act or", "ac:tor", "ü", "a?b", "a#b",
           "a" * 65, "learner")  # fmt: skip

#: Each mutation: ``draw -> (what, key, payload, allowed reasons)``.
MUTATIONS: dict[str, Callable] = {}


def mutation(fn: Callable) -> Callable:
    MUTATIONS[fn.__name__] = fn
    return fn


def draw_base(draw) -> tuple[TransitionBatch, bytes]:
    T = draw(st.integers(1, 3))
    E = draw(st.integers(1, 3))
    K = draw(st.integers(0, 2))
    batch = valid_batch(draw(st.integers(0, 2**16)), T, E, K)
    return batch, encode_transitions(batch, RUN)


def rebuilt(batch: TransitionBatch, **arrays) -> TransitionBatch:
    fields = {f: getattr(batch, f) for f in ("actor_id", "policy_version", "seq", "incarnation")}
    fields.update({name: arrays.get(name, getattr(batch, name)) for name in ARRAYS})
    return TransitionBatch(**fields)


@mutation
def random_bytes(draw):
    size = st.one_of(st.binary(max_size=11), st.binary(min_size=12, max_size=2000))
    return draw(size), {"truncated", "bad_magic"}


@mutation
def truncated(draw):
    _, frame = draw_base(draw)
    return frame[: draw(st.integers(0, len(frame) - 1))], {"truncated"}


@mutation
def wrong_magic(draw):
    _, frame = draw_base(draw)
    magic = draw(st.binary(min_size=4, max_size=4).filter(lambda m: m != MAGIC))
    return magic + frame[4:], {"bad_magic"}


@mutation
def wrong_version(draw):
    _, frame = draw_base(draw)
    version = draw(st.integers(0, 2**16 - 1).filter(lambda v: v != SCHEMA_VERSION))
    return frame[:4] + struct.pack("<H", version) + frame[6:], {"bad_version"}


@mutation
def wrong_kind(draw):
    batch, frame = draw_base(draw)
    choice = draw(st.sampled_from(("code", "weights", "episodes", "metrics")))
    if choice == "code":
        code = draw(st.integers(0, 2**16 - 1).filter(lambda k: k != Kind.TRANSITIONS))
        return frame[:6] + struct.pack("<H", code) + frame[8:], {"bad_kind"}
    if choice == "weights":
        w = to_flat({"w": torch.ones(3)}, 0)
        return encode_weights(w, RUN), {"bad_kind"}
    if choice == "episodes":
        k = batch.episode_return.shape[0]
        report = EpisodeReport(
            actor_id="actor0", kind="train", step=1, policy_version=0, incarnation=0,
            returns=batch.episode_return, lengths=batch.episode_length,
            successes=batch.episode_success, angle_errors=np.full(k, np.nan, np.float32),
        )  # fmt: skip
        return encode_episodes(report, RUN), {"bad_kind"}
    report = MetricsReport(source="actor0", step=1, wall_time=1.0, values={"x": 1.0})
    return encode_metrics(report, RUN), {"bad_kind"}


@mutation
def garbage_header(draw):
    _, frame = draw_base(draw)
    raw = draw(
        st.one_of(
            st.binary(max_size=400),
            st.text(max_size=200).map(str.encode),
            st.recursive(
                st.none()
                | st.booleans()
                | st.integers()
                | st.floats(allow_nan=False)
                | st.text(max_size=10),
                lambda inner: (
                    st.lists(inner, max_size=4)
                    | st.dictionaries(st.text(max_size=8), inner, max_size=4)
                ),
                max_leaves=20,
            ).map(lambda v: json.dumps(v).encode()),
        )
    )
    return join(raw, split(frame)[1]), {"bad_header", "missing_field", "unexpected_field"}


@mutation
def deeply_nested(draw):
    _, frame = draw_base(draw)
    depth = draw(st.integers(50, 3000))
    nest = "[" * depth + "]" * depth
    raw = draw(st.sampled_from((nest, '{"run_id":' + nest + "}", '{"arrays":' + nest + "}")))
    return join(raw.encode(), split(frame)[1]), {"bad_header", "missing_field"}


@mutation
def huge_header(draw):
    header, body = split(draw_base(draw)[1])
    if draw(st.booleans()):  # a real one, over the cap
        header["pad"] = "x" * draw(st.integers(MAX_HEADER, 4 * MAX_HEADER))
        return join(header, body), {"header_too_large"}
    # a header length that claims more than the cap, in a short frame
    return join(header, body, hlen=draw(st.integers(MAX_HEADER + 1, 2**32 - 1))), {
        "header_too_large"
    }


@mutation
def header_length_lies(draw):
    header, _ = split(draw_base(draw)[1])
    raw = canonical(header)
    true = len(raw)
    lie = draw(st.integers(0, MAX_HEADER).filter(lambda n: n != true))
    frame = join(raw, b"", hlen=lie)[: 12 + true]  # no arrays: the header is all there is
    # Shorter: the JSON is cut (or, cut right after an object, lacks the arrays' bytes).
    return frame, {"truncated", "bad_header", "missing_field"}


@mutation
def declared_sizes_too_large(draw):
    header, body = split(draw_base(draw)[1])
    if draw(st.booleans()):
        # Every array consistent with a huge T x E: the frame holds a tiny part of it.
        T, E = draw(st.integers(10**3, 10**9)), draw(st.integers(10**3, 10**6))
        for a in header["arrays"]:
            if a["name"] not in ("episode_return", "episode_length", "episode_success"):
                a["shape"] = [T, E, *a["shape"][2:]]
        relayout(header)
        return join(header, body), {"truncated"}
    a = entry(header, draw(st.sampled_from(ARRAYS)))
    a["nbytes"] = draw(st.integers(a["nbytes"] + 1, 2**62))
    return join(header, body), {"bad_size"}


@mutation
def wrong_dtype(draw):
    header, body = split(draw_base(draw)[1])
    a = entry(header, draw(st.sampled_from(ARRAYS)))
    a["dtype"] = draw(st.sampled_from(DTYPES).filter(lambda d: d != a["dtype"]))
    return join(header, body), {"bad_dtype"}


@mutation
def shape_mismatch(draw):
    header, body = split(draw_base(draw)[1])
    name = draw(st.sampled_from(ARRAYS))
    a = entry(header, name)
    shape = draw(
        st.lists(st.integers(0, 10), min_size=0, max_size=5).filter(lambda s: s != a["shape"])
    )
    a["shape"] = shape
    # episode_return sets K: its own byte count no longer fits, or the next array's shape.
    return join(header, body), {"bad_shape", "bad_size"}


@mutation
def negative_count(draw):
    """K = -1 with byte counts and offsets made to fit: refused for the shape, not read."""
    _, frame = draw_base(draw)
    header, body = split(frame)
    eps = [entry(header, n) for n in ("episode_return", "episode_length", "episode_success")]
    start = eps[0]["offset"]
    for a in eps:
        a["shape"], a["offset"] = [-1], start
        a["nbytes"] = -4 if a["dtype"] == "float32" else -8
    return join(header, body[: max(start - 4, 0)]), {"bad_shape"}


@mutation
def nan_inf(draw):
    batch, _ = draw_base(draw)
    names = [n for n in FLOATS if getattr(batch, n).size]
    name = draw(st.sampled_from(names))
    a = getattr(batch, name).copy()
    a.reshape(-1)[draw(st.integers(0, a.size - 1))] = draw(
        st.sampled_from((np.nan, np.inf, -np.inf))
    )
    return encode_transitions(rebuilt(batch, **{name: a}), RUN), {"non_finite"}


@mutation
def non_unit_quaternion(draw):
    batch, _ = draw_base(draw)
    action = batch.action.copy()
    scale = draw(st.one_of(st.floats(0.0, 0.99), st.floats(1.01, 1e6)))
    t = draw(st.integers(0, action.shape[0] - 1))
    e = draw(st.integers(0, action.shape[1] - 1))
    action[t, e] *= np.float32(scale)
    return encode_transitions(rebuilt(batch, action=action), RUN), {"not_unit_quaternion"}


@mutation
def wrong_run(draw):
    batch, _ = draw_base(draw)
    run = draw(st.from_regex(r"\A[A-Za-z0-9_-]{1,12}\Z").filter(lambda r: r != RUN))
    return encode_transitions(batch, run), {"wrong_run"}


@mutation
def bad_actor_id(draw):
    header, body = split(draw_base(draw)[1])
    header["actor_id"] = draw(st.sampled_from(BAD_IDS))
    return join(header, body), {"bad_actor_id"}


@mutation
def oversize(draw):
    _, frame = draw_base(draw)
    size = draw(st.integers(MAX_MESSAGE + 1, 4 * MAX_MESSAGE))
    return frame + bytes(size - len(frame)), {"too_large"}


@mutation
def trailing_bytes(draw):
    _, frame = draw_base(draw)
    return frame + draw(st.binary(min_size=1, max_size=200)), {"trailing_bytes"}


@mutation
def bad_layout(draw):
    header, body = split(draw_base(draw)[1])
    if draw(st.booleans()):
        a = entry(header, draw(st.sampled_from(ARRAYS)))
        a["offset"] += draw(st.sampled_from((-64, -1, 1, 64, 2**40)))
        return join(header, body), {"bad_layout"}
    frame = bytearray(join(header, body))
    hlen = PREFIX.unpack_from(frame)[3]
    start = -(-(12 + hlen) // ALIGNMENT) * ALIGNMENT
    if start == 12 + hlen:  # no padding after the header: make some
        header["pad"] = "x"
        return join(header, body), {"unexpected_field"}
    frame[draw(st.integers(12 + hlen, start - 1))] = draw(st.integers(1, 255))
    return bytes(frame), {"bad_layout"}


@mutation
def bad_counters(draw):
    header, body = split(draw_base(draw)[1])
    field = draw(st.sampled_from(("seq", "policy_version", "incarnation")))
    value = draw(
        st.one_of(
            st.sampled_from((-2, -(2**63), 2**63, 10**30)),
            st.sampled_from(("1", 1.5, True, None, [1], {"a": 1})),
        )
    )
    if field == "policy_version" and value == -1:
        value = -2
    header[field] = value
    ok_type = isinstance(value, int) and not isinstance(value, bool)
    return join(header, body), {"bad_value"} if ok_type else {"bad_header"}


@mutation
def bad_values(draw):
    batch, _ = draw_base(draw)
    if batch.episode_return.size == 0:
        batch = valid_batch(1, 1, 1, 1)
    choice = draw(st.sampled_from(("flag", "length", "success")))
    if choice == "flag":
        header, body = split(encode_transitions(batch, RUN))
        a = entry(header, draw(st.sampled_from(("terminated", "truncated"))))
        raw = bytearray(body)
        raw[a["offset"] + draw(st.integers(0, a["nbytes"] - 1))] = draw(st.integers(2, 255))
        return join(header, bytes(raw)), {"bad_value"}
    if choice == "length":
        lengths = batch.episode_length.copy()
        lengths[0] = draw(st.integers(-(2**63), 0))
        return encode_transitions(rebuilt(batch, episode_length=lengths), RUN), {"bad_value"}
    success = batch.episode_success.copy()
    success[0] = draw(st.floats(-1e9, 1e9).filter(lambda v: np.float32(v) not in (0, 1)))
    return encode_transitions(rebuilt(batch, episode_success=success), RUN), {"bad_value"}


@mutation
def missing_field(draw):
    header, body = split(draw_base(draw)[1])
    if draw(st.booleans()):
        del header[draw(st.sampled_from(("run_id", "actor_id", "seq", "policy_version",
                                          "incarnation", "arrays")))]  # fmt: skip
    else:
        name = draw(st.sampled_from(ARRAYS))
        header["arrays"] = [a for a in header["arrays"] if a["name"] != name]
    return join(header, body), {"missing_field"}


@mutation
def extra_field(draw):
    header, body = split(draw_base(draw)[1])
    if draw(st.booleans()):
        header[draw(st.sampled_from(("schema_version", "extra", "kind", "__class__")))] = 1
        return join(header, body), {"unexpected_field"}
    if draw(st.booleans()):  # PPO's arrays to a SAC learner, or names nobody knows
        name = draw(st.sampled_from(("log_prob", "value", "weights", "obs2")))
        header["arrays"].append({**entry(header, "reward"), "name": name})
        return join(header, body), {"unexpected_field"}
    header["arrays"].append(copy.deepcopy(entry(header, draw(st.sampled_from(ARRAYS)))))
    return join(header, body), {"bad_header"}  # an array listed twice


@mutation
def non_canonical(draw):
    """The same header content written another way: a duplicate key, another key order,
    whitespace, a ``\\u`` escape, another number form."""
    header, body = split(draw_base(draw)[1])
    raw = canonical(header)
    choice = draw(st.sampled_from(("duplicate", "order", "spaces", "escape", "number")))
    if choice == "duplicate":
        key = draw(st.sampled_from(("seq", "actor_id", "incarnation", "run_id")))
        value = json.dumps(header[key], separators=(",", ":")).encode()
        raw = raw.replace(f'"{key}":'.encode(), f'"{key}":{value.decode()},"{key}":'.encode(), 1)
    elif choice == "order":
        keys = list(header)
        i = draw(st.integers(0, len(keys) - 2))
        keys[i], keys[i + 1] = keys[i + 1], keys[i]
        raw = canonical({k: header[k] for k in keys})
    elif choice == "spaces":
        raw = json.dumps(
            header, separators=draw(st.sampled_from(((", ", ":"), (",", ": "))))
        ).encode()
    elif choice == "escape":
        raw = raw.replace(b'"actor0"', b'"act\\u006fr0"')
    else:
        raw = raw.replace(
            b'"seq":0', draw(st.sampled_from((b'"seq":0e0', b'"seq":-0', b'"seq":00')))
        )
    return join(raw, body), {"non_canonical", "bad_header"}


@mutation
def absurd_values(draw):
    """Finite values beyond the codec's bounds (|x| <= 1e6 by default)."""
    batch, _ = draw_base(draw)
    name = draw(st.sampled_from(("obs", "next_obs", "action", "reward")))
    a = getattr(batch, name).copy()
    big = draw(st.floats(1.0001e6, 3.4e38)) * draw(st.sampled_from((1, -1)))
    a.reshape(-1)[draw(st.integers(0, a.size - 1))] = np.float32(big)
    return encode_transitions(rebuilt(batch, **{name: a}), RUN), {"out_of_range"}


@mutation
def key_mismatch(draw):
    _, frame = draw_base(draw)
    key = draw(st.sampled_from(("actor1", "*", "**", "actor0$*", "learner")))
    return frame, {"bad_actor_id"}, key


def _collect(what: str, per_mutation: int, out: list[tuple[Bad, str]]) -> None:
    make = MUTATIONS[what]

    @settings(
        max_examples=per_mutation,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=list(HealthCheck),
    )
    @given(st.data())
    def check(data) -> None:
        made = make(data.draw)
        key = made[2] if len(made) > 2 else "actor0"
        bad = Bad(what, key, bytes(made[0]), frozenset(made[1]))
        with pytest.raises(WireError) as caught:
            decode_transitions(bad.payload, RUN, SPEC, LIMITS, actor_id=key)
        reason = str(caught.value.reason)
        assert reason in bad.reasons, (what, caught.value)
        out.append((bad, reason))

    check()


def generate(per_mutation: int) -> list[tuple[Bad, str]]:
    """``per_mutation`` frames of each mutation, each with the reason the decoder refuses it
    for (checked to be one the mutation allows; a failure shrinks to a small frame)."""
    out: list[tuple[Bad, str]] = []
    for what in MUTATIONS:
        _collect(what, per_mutation, out)
    return out


def test_counters_beyond_int64_and_negative_episode_counts_are_refused():
    header, body = split(encode_transitions(valid_batch(0), RUN))
    for field, value in (("seq", 2**63), ("incarnation", 10**40), ("policy_version", 2**63)):
        with pytest.raises(WireError, match=f"bad_value: {field} must be in"):
            decode_transitions(join({**header, field: value}, body), RUN, SPEC, LIMITS)
    edge = join({**header, "seq": 2**63 - 1}, body)
    assert decode_transitions(edge, RUN, SPEC, LIMITS).seq == 2**63 - 1
    report = EpisodeReport(
        actor_id="actor0", kind="eval", step=1, policy_version=0, incarnation=0,
        returns=np.zeros(1), lengths=np.ones(1, np.int64), successes=np.ones(1, np.float32),
        angle_errors=np.zeros(1, np.float32),
    )  # fmt: skip
    header, body = split(encode_episodes(report, RUN))
    for a in header["arrays"]:
        a["shape"] = [-1]
    relayout(header)
    with pytest.raises(WireError, match="bad_shape: array 'returns' must be"):
        decode_episodes(join(header, body, kind=Kind.EPISODES), RUN, LIMITS)


def probe_frame() -> bytes:
    from services.messages import PolicyProbe

    h = math.sqrt(0.5)
    probe = PolicyProbe(
        source="learner", step=64, policy_version=3, incarnation=0, head="bingham",
        samples=np.array([[1, 0, 0, 0], [0, 0, 0, 1]], np.float32),
        mode=np.array([h, 0, 0, h], np.float32), target=np.array([[1, 0, 0, 0]], np.float32),
        dispersion=np.array([-30, -20, -10], np.float32),
        ee_achieved=np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (3, 1)),
        ee_target=np.tile(np.array([0, 0, 0, 1, 0, 0, 0], np.float32), (3, 1)),
    )  # fmt: skip
    return encode_probe(probe, RUN)


@settings(max_examples=400, derandomize=True, database=None, deadline=None)
@given(
    counts=st.fixed_dictionaries(
        {n: st.integers(-5, 4) for n in ("samples", "target", "ee_achieved", "ee_target")}
    ),
    cut=st.integers(-80, 80),
)
def test_probe_frames_with_negative_counts_raise_wire_errors_only(counts, cut):
    """On 0b8a757 a negative count of targets, with the byte counts and offsets made to fit,
    reached ``np.frombuffer`` and raised a plain ValueError (cannot reshape), which the
    dashboard's handler does not catch."""
    header, body = split(probe_frame())
    for a in header["arrays"]:
        if a["name"] in counts:
            a["shape"] = [counts[a["name"]], *a["shape"][1:]]
    relayout(header)
    end = max(0, header["arrays"][-1]["offset"] + header["arrays"][-1]["nbytes"] + cut)
    frame = join(header, (body + bytes(4096))[:end], kind=Kind.PROBE)
    try:
        decode_probe(frame, RUN)
    except WireError as err:
        if min(counts.values()) < 0:
            assert err.reason is Reason.BAD_SHAPE, err


# ---- the network ------------------------------------------------------------------------
class Net:
    """A router on a free loopback port and client sessions of it, all closed at the end."""

    def __init__(self, port: int):
        import zenoh

        self.endpoint = f"tcp/127.0.0.1:{port}"
        self.transport = TransportConfig(connect=[self.endpoint])
        self.router = zenoh.open(
            zenoh_config(self.transport, mode="router", listen=[self.endpoint])
        )
        self.sessions: list = []

    def client(self):
        session = open_zenoh(self.transport, deadline_s=10)
        self.sessions.append(session)
        return session

    def close(self):
        for s in self.sessions:  # closing twice (a transport closed its own) is harmless
            s.close()
        self.router.close()


@pytest.fixture
def net(free_port):
    n = Net(free_port)
    yield n
    n.close()


def learner_config(tmp_path) -> RunConfig:
    return RunConfig.model_validate(
        {
            "run_id": RUN,
            "seed": 3,
            "env": {"num_envs": 2, "wahba": {"n_matches": N_MATCHES}},
            "algo": "sac",
            "head": {"kind": "bpp_rotation"},
            "sac": {"buffer_size": 512, "batch_size": 8, "learning_starts": 8, "net": NET},
            "total_steps": 10**6,
            "eval_every": 0,
            "log_every": 10**6,
            "output_dir": str(tmp_path),
            "progress": False,
            "learner": {"evaluate": False},
            "transport": {"max_message_bytes": MAX_MESSAGE, "max_header_bytes": MAX_HEADER},
        }
    )


def wait_for(predicate, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(0.02)


def settle(service) -> None:
    """Run the learner's loop until it has taken everything queued and owes no update."""
    for _ in range(200):
        service.step()
        if not service.ingest.queue and service.owed_updates() == 0:
            return
    raise AssertionError("the learner did not settle")


def snapshot(service) -> dict:
    algo = service.learner.algo
    counters = service.ingest.counters()
    counters.pop("rejected")
    metrics = {k: v for k, v in service.learner.metrics().items() if not k.endswith("_per_s")}
    return {
        "replay": algo.replay.storage.clone(),
        "replay_pos": (algo.replay.pos, algo.replay.size),
        "policy": {k: v.clone() for k, v in algo.policy.state_dict().items()},
        "counters": counters,
        "metrics": metrics,
        "version": service.learner.version,
    }


def assert_same(before: dict, after: dict) -> None:
    assert torch.equal(before["replay"], after["replay"])
    assert before["replay_pos"] == after["replay_pos"]
    assert before["policy"].keys() == after["policy"].keys()
    for k, v in before["policy"].items():
        assert torch.equal(v, after["policy"][k]), k
    for k in ("counters", "metrics", "version"):
        assert before[k] == after[k] or _nan_equal(before[k], after[k]), k


def _nan_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(
        x == y or (isinstance(x, float) and math.isnan(x) and math.isnan(y))
        for x, y in zip(a.values(), (b[k] for k in a), strict=True)
    )


def rss_mb() -> float:
    """This process's resident memory, after handing freed heap back to the system (glibc
    keeps freed blocks otherwise, which would read as growth), in MiB."""
    gc.collect()
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    return psutil.Process().memory_info().rss / 2**20


class Stranger:
    """A foreign Zenoh session that puts raw bytes on any key (one blocking publisher per key)."""

    def __init__(self, session):
        import zenoh

        self.session = session
        self.block = zenoh.CongestionControl.BLOCK
        self.publishers: dict = {}

    def put(self, key: str, payload: bytes) -> None:
        if key not in self.publishers:
            self.publishers[key] = self.session.declare_publisher(
                key, congestion_control=self.block
            )
        self.publishers[key].put(payload)

    def close(self) -> None:
        for p in self.publishers.values():
            p.undeclare()


def test_generated_bad_frames_are_refused_and_counted_by_the_learner(net, tmp_path):
    from services.learner_service import LearnerService

    frames = generate(PER_MUTATION)
    assert len(frames) >= 1000
    assert {bad.what for bad, _ in frames} == set(MUTATIONS)
    expected = collections.Counter(reason for _, reason in frames)

    service = LearnerService(learner_config(tmp_path), ZenohTransport(RUN, net.client()))
    stranger = Stranger(net.client())
    try:
        # Real data first, so that the buffer, counters and weights have something to keep.
        time.sleep(0.3)  # the learner's subscription reaches the router
        for seq in range(8):
            batch = valid_batch(seq, seq=seq)
            stranger.put(f"bpp/{RUN}/transitions/actor0", encode_transitions(batch, RUN))
        wait_for(lambda: service.ingest.batches_received == 8, 10, "the valid batches")
        settle(service)
        assert service.learner.algo.n_updates > 0 and len(service.learner.algo.replay) == 32
        before = snapshot(service)
        rss = [rss_mb()]

        def rejected() -> dict[str, int]:
            return service.ingest.counters()["rejected"]

        # Keys the learner does not listen on: another run's, and ids with '/'.
        for bad, _ in frames[:50]:
            stranger.put(f"bpp/other/transitions/{bad.key}", bad.payload)
            stranger.put(f"bpp/{RUN}/transitions/a/{bad.key}", bad.payload)
        # The same frames ROUNDS times: the first warms zenoh's buffers and the heap up, the
        # others show whether memory grows with the frames refused.
        for r in range(1, ROUNDS + 1):
            if r == 2:
                tracemalloc.start()
            start = time.monotonic()
            for bad, _ in frames:
                stranger.put(f"bpp/{RUN}/transitions/{bad.key}", bad.payload)
            total = r * len(frames)
            wait_for(lambda n=total: sum(rejected().values()) >= n, 30, "the rejections")
            took = time.monotonic() - start
            settle(service)
            rss.append(rss_mb())
            print(
                f"\nround {r}: {len(frames)} frames refused in {took:.1f} s, RSS {rss[-1]:.1f} MB"
            )
        gc.collect()
        kept_mb = tracemalloc.get_traced_memory()[0] / 2**20
        tracemalloc.stop()
        time.sleep(0.3)  # nothing more may arrive
        got = rejected()
        print(f"by reason (one round): {dict(sorted(expected.items()))}")
        assert got == {k: ROUNDS * v for k, v in expected.items()}
        assert_same(before, snapshot(service))
        metrics = service.metrics()
        assert metrics["rejected_total"] == ROUNDS * len(frames)
        assert all(metrics[f"rejected/{k}"] == ROUNDS * v for k, v in expected.items())
        print(
            f"RSS growth: {rss[1] - rss[0]:.1f} MB in round 1, {rss[-1] - rss[1]:.1f} MB after; "
            f"Python memory kept from rounds 2-{ROUNDS}: {kept_mb:.3f} MB"
        )
        assert rss[-1] - rss[0] < RSS_BOUND_MB
        assert kept_mb < PYTHON_BOUND_MB

        # The pipe still works, and a change would show: one more valid batch is taken.
        batch = valid_batch(99, seq=8)
        stranger.put(f"bpp/{RUN}/transitions/actor0", encode_transitions(batch, RUN))
        wait_for(lambda: service.ingest.batches_received == 9, 10, "the last valid batch")
        settle(service)
        assert len(service.learner.algo.replay) == 36
        assert not torch.equal(before["replay"], service.learner.algo.replay.storage)
    finally:
        stranger.close()
        service.transport.close()
        service.close()


# ---- forged weights -------------------------------------------------------------------------
WEIGHTS_PER_MUTATION = 20
WEIGHT_MUTATIONS = ("rename", "reshape", "drop", "extra", "non_finite", "older_incarnation",
                    "older_version", "wrong_run", "garbage", "truncated")  # fmt: skip


def forged_weights(draw, genuine: Weights, what: str) -> tuple[bytes, str | None]:
    """A forged weights frame of kind ``what``, and the reason an actor must refuse it for
    (None: whichever the decoder finds first)."""
    frame = encode_weights(genuine, RUN)
    header, body = split(frame)
    if what in ("rename", "reshape", "drop", "extra"):
        manifest = header["manifest"]
        i = draw(st.integers(0, len(manifest) - 1))
        if what == "rename":
            manifest[i]["name"] = manifest[i]["name"] + draw(st.sampled_from(("_", ".x", "2")))
        elif what == "reshape":  # same number of floats, another shape
            n = math.prod(manifest[i]["shape"])
            manifest[i]["shape"] = [n, 1] if len(manifest[i]["shape"]) != 2 else [n]
        elif what == "drop":
            gone = manifest.pop(i)
            size = math.prod(gone["shape"])
            for m in manifest[i:]:
                m["offset"] -= size
            body = body[: len(body) - 4 * size]
            header["arrays"][0]["shape"] = [header["arrays"][0]["shape"][0] - size]
            header["arrays"][0]["nbytes"] -= 4 * size
        else:
            total = header["arrays"][0]["shape"][0]
            manifest.append({"name": "backdoor", "shape": [2], "offset": total})
            header["arrays"][0]["shape"] = [total + 2]
            header["arrays"][0]["nbytes"] += 8
            body = body + bytes(8)
        return join(header, body, kind=Kind.WEIGHTS), "bad_manifest"
    if what == "non_finite":
        data = genuine.data.copy()
        data[draw(st.integers(0, data.size - 1))] = draw(st.sampled_from((np.nan, np.inf, -np.inf)))
        w = Weights(genuine.version + 1, genuine.manifest, data, genuine.incarnation)
        return encode_weights(w, RUN), "non_finite"
    if what == "older_incarnation":
        w = Weights(draw(st.integers(genuine.version + 1, 10**6)), genuine.manifest,
                    genuine.data * 0, draw(st.integers(0, genuine.incarnation - 1)))  # fmt: skip
        return encode_weights(w, RUN), "stale"
    if what == "older_version":
        w = Weights(draw(st.integers(0, genuine.version - 1)), genuine.manifest, genuine.data * 0,
                    genuine.incarnation)  # fmt: skip
        return encode_weights(w, RUN), "stale"
    if what == "wrong_run":
        run = draw(st.from_regex(r"\A[A-Za-z0-9_-]{1,12}\Z").filter(lambda r: r != RUN))
        return encode_weights(genuine, run), "wrong_run"
    if what == "garbage":
        return draw(st.binary(max_size=200)), None  # truncated or bad_magic
    return frame[: draw(st.integers(0, len(frame) - 1))], "truncated"


def forge(genuine: Weights, what: str, n: int) -> list[tuple[bytes, str | None]]:
    out: list[tuple[bytes, str | None]] = []

    @settings(max_examples=n, derandomize=True, database=None, deadline=None,
              suppress_health_check=list(HealthCheck))  # fmt: skip
    @given(st.data())
    def collect(data):
        out.append(forged_weights(data.draw, genuine, what))

    collect()
    return out


def test_forged_weights_are_refused_and_counted_by_an_actor(net, tmp_path):
    from services.actor_service import ActorService

    config = learner_config(tmp_path)
    actor = ActorService(config, ZenohTransport(RUN, net.client()), 0, threaded_outbox=False)
    learner = ZenohTransport(RUN, net.client())
    # The stranger puts with BLOCK: a transport's weights go DROP, which may drop a burst.
    stranger = Stranger(net.client())
    try:
        state = {k: v + 0.5 for k, v in actor.actor.policy.state_dict().items()}
        genuine = to_flat(state, 7, incarnation=3)
        time.sleep(0.3)
        learner.publish_weights(encode_weights(genuine, RUN))
        wait_for(lambda: actor._apply_newest() or actor.version == (3, 7), 10, "genuine weights")
        assert actor.version == (3, 7)
        policy = {k: v.clone() for k, v in actor.actor.policy.state_dict().items()}

        forged: list[tuple[bytes, str | None]] = []
        for what in WEIGHT_MUTATIONS:
            forged += forge(genuine, what, WEIGHTS_PER_MUTATION)
        expected: collections.Counter = collections.Counter()
        for payload, reason in forged:
            if reason is None:
                with pytest.raises(WireError) as caught:
                    decode_weights(payload, RUN, actor.manifest, actor.limits)
                reason = str(caught.value.reason)
            expected[reason] += 1
        assert {"bad_manifest", "non_finite", "stale", "wrong_run"} <= expected.keys()
        for payload, _ in forged:
            stranger.put(f"bpp/{RUN}/weights", payload)
        total = sum(expected.values())
        wait_for(lambda: sum(actor.weights_rejected.values()) >= total, 20, "weights refusals")
        time.sleep(0.2)
        assert actor.weights_rejected == dict(expected)
        assert not actor._apply_newest()
        assert actor.version == (3, 7)
        for k, v in actor.actor.policy.state_dict().items():
            assert torch.equal(v, policy[k]), k
        metrics = actor.metrics()
        assert all(metrics[f"rejected_weights/{k}"] == v for k, v in expected.items())
        print(f"\n{total} forged weights refused by reason: {dict(sorted(expected.items()))}")
    finally:
        stranger.close()
        for t in (learner, actor.transport):
            t.close()
        actor.close()
