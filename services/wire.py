"""The wire codec: every message of :mod:`services.messages` to bytes and back, validated.

A frame is::

    offset 0   magic  b"BPPW"                        4 bytes
           4   schema version (SCHEMA_VERSION)       u16 little-endian
           6   message kind (:class:`Kind`)          u16
           8   header length H                       u32
          12   header: H bytes of UTF-8 JSON
      12 + H   zero padding up to S = align64(12 + H), the start of the array region
           S   the arrays, raw little-endian, in the header's order; array i starts at
               S + offset_i, where offset_0 = 0 and offset_i = align64(offset_{i-1} + nbytes_{i-1}),
               the gaps zero; the frame ends where the last array ends (at S without arrays)

The header is one JSON object: the message's scalar fields (``run_id`` and
those of its ``header()``, less ``schema_version``) plus ``arrays``, a list of
``{"name", "dtype", "shape", "offset", "nbytes"}`` with ``offset`` counted
from the start of the array region. Array offsets are multiples of 64 from the
frame start, so a frame in a 64-aligned buffer has 64-aligned arrays. The
layout is canonical: one message has exactly one encoding, and a decoder
rejects any other. The header is compact JSON (no whitespace) with its keys in
the encoder's order, each once, floats as Python's ``repr`` writes them and no
``\\u`` escapes (strings hold no control characters); the arrays are where
the layout puts them, with zero padding and no trailing bytes.

**Decoding** checks, in this order and before any array is read: the frame
size cap, the prefix (magic, version, kind), the header size cap, the header
JSON against a strict pydantic model of flat fields (no coercion, no unknown
keys; its JSON parser has a nesting limit), the header's canonical form
(``non_canonical``: a duplicate key, another key order, whitespace, another
number format, a ``\\u`` escape), the run id, the sender id
(:data:`ACTOR_ID_PATTERN`: at most :data:`MAX_ID_LENGTH` characters, not one of
:data:`RESERVED_IDS` for an actor, and equal to the key's last segment when
given), the counters (int64; a transition batch's ``first_seq <= seq`` and its
``actor_start`` below 2**53), each array's dtype (each field has exactly one),
shape (against the receiver's :class:`TransitionSpec` or weights manifest; no
negative sizes), byte count (shape times item size) and place, then the
frame's length and padding. Only then are the arrays made (read-only,
zero-copy ``np.frombuffer`` views of the input) and their values checked:
finite floats; observations, actions and rewards within the receiver's
:class:`Limits` (``out_of_range``; the defaults, ``|x| <= 1e6``, are far
beyond any real task, and stop a finite but absurd value such as 3e38 from
reaching a gradient step); 0/1 bools; unit quaternions in a Bingham head's
slot; 0/1/NaN successes. Every failure raises :class:`WireError` with a
:class:`Reason`; passing an object without the buffer protocol is a caller's
bug and raises ``TypeError``. :func:`peek_transitions` runs the checks up to
the counters alone, so a receiver that will drop a batch anyway (a full
queue) does not pay for the rest.

A frame of another schema version is refused as ``bad_version`` naming both
versions: schema 3 added a batch's ``actor_start`` and ``first_seq``, so a
sender of schema 2 must be upgraded with its receivers.

Nothing here pickles or evaluates input.
"""

from __future__ import annotations

import enum
import json
import math
import re
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError

from services.messages import (
    PROBE_ARRAYS,
    PROBE_DISPERSIONS,
    PROBE_UNIT_TOLERANCE,
    SCHEMA_VERSION,
    EpisodeReport,
    MetricsReport,
    PolicyProbe,
    TensorSpec,
    TransitionBatch,
    Weights,
)

if TYPE_CHECKING:
    from services.config import TransportConfig

__all__ = [
    "ACTOR_ID_PATTERN",
    "ALIGNMENT",
    "MAGIC",
    "MAX_ACTOR_START",
    "MAX_COUNTER",
    "MAX_ID_LENGTH",
    "QUATERNION_TOLERANCE",
    "RESERVED_IDS",
    "Kind",
    "Limits",
    "Reason",
    "TransitionHead",
    "TransitionSpec",
    "WireError",
    "decode_episodes",
    "decode_metrics",
    "decode_probe",
    "decode_transitions",
    "decode_weights",
    "encode_episodes",
    "encode_metrics",
    "encode_probe",
    "encode_transitions",
    "encode_weights",
    "peek_transitions",
    "weights_stamp",
]

MAGIC = b"BPPW"
#: Arrays start at multiples of this many bytes from the frame start.
ALIGNMENT = 64
#: Longest actor id or metrics source: ids go into key segments, metric names and acks, so
#: their length bounds every frame that names them.
MAX_ID_LENGTH = 64
#: Actor ids and metric sources are Zenoh key segments: no ``/``, ``*``, ``$``, ``?``, ``#``.
ACTOR_ID_PATTERN: str = rf"^[A-Za-z0-9_-]{{1,{MAX_ID_LENGTH}}}$"
#: Ids no actor may send as: the learner's own evaluations never travel as episode reports.
RESERVED_IDS = frozenset({"learner"})
#: A batch's ``actor_start`` is below 2**53, so that it is exact as a float (acks carry it).
MAX_ACTOR_START = 2**53 - 1
#: Largest ``| 1 - ||q|| |`` accepted for a quaternion in a Bingham head's action slot.
QUATERNION_TOLERANCE = 1e-3

_PREFIX = struct.Struct("<4sHHI")
_ID = re.compile(ACTOR_ID_PATTERN)
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]+$")
_ZEROS = bytes(ALIGNMENT)
#: The dtypes a frame may hold, by their header names (all little-endian).
_DTYPES: dict[str, np.dtype[Any]] = {
    "float32": np.dtype("<f4"),
    "float64": np.dtype("<f8"),
    "int64": np.dtype("<i8"),
    "bool": np.dtype("?"),
}
_DTYPE_NAMES = {np.dtype(np.float32): "float32", np.dtype(np.float64): "float64",
                np.dtype(np.int64): "int64", np.dtype(np.bool_): "bool"}  # fmt: skip
_BOUNDS = ((1 - QUATERNION_TOLERANCE) ** 2, (1 + QUATERNION_TOLERANCE) ** 2)


class Kind(enum.IntEnum):
    """The message kind code in a frame's prefix."""

    TRANSITIONS = 1
    WEIGHTS = 2
    EPISODES = 3
    METRICS = 4
    PROBE = 5


class Reason(enum.StrEnum):
    """Why a frame was rejected."""

    TOO_LARGE = "too_large"  # frame over Limits.max_message_bytes
    HEADER_TOO_LARGE = "header_too_large"  # header over Limits.max_header_bytes
    TRUNCATED = "truncated"  # frame shorter than its prefix, header or arrays say
    TRAILING_BYTES = "trailing_bytes"  # bytes after the last array
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"  # another schema version
    BAD_KIND = "bad_kind"  # unknown kind, or not the kind this decoder reads
    BAD_HEADER = "bad_header"  # not JSON, wrong JSON types, an array listed twice
    MISSING_FIELD = "missing_field"  # a header field or an array absent
    UNEXPECTED_FIELD = "unexpected_field"  # a header field or array that does not belong
    WRONG_RUN = "wrong_run"  # another run's message
    BAD_ACTOR_ID = "bad_actor_id"  # sender id (or source) not a key segment, or not the key's
    BAD_DTYPE = "bad_dtype"  # not the one dtype the array must have
    BAD_SIZE = "bad_size"  # byte count is not shape times item size
    BAD_SHAPE = "bad_shape"  # not the shape the receiver expects
    BAD_LAYOUT = "bad_layout"  # an array not where the canonical layout puts it, non-zero padding
    NON_CANONICAL = "non_canonical"  # a duplicate key, key order, spacing, number form, \u
    NON_FINITE = "non_finite"  # NaN or inf where values must be finite
    OUT_OF_RANGE = "out_of_range"  # an observation, action or reward beyond Limits
    NOT_UNIT_QUATERNION = "not_unit_quaternion"  # a Bingham slot off the unit sphere
    BAD_MANIFEST = "bad_manifest"  # a weights manifest that does not tile or does not match
    BAD_VALUE = "bad_value"  # a counter, flag, kind or statistic out of its range


class WireError(ValueError):
    """A rejected frame: ``reason`` says which check failed, ``detail`` what was found."""

    def __init__(self, reason: Reason, detail: str) -> None:
        self.reason = Reason(reason)
        self.detail = detail
        super().__init__(f"{self.reason}: {detail}")


@dataclass(frozen=True)
class Limits:
    """What a receiver accepts: size caps (bytes), applied before parsing anything, and the
    largest magnitude of a transition's observations, actions and rewards."""

    max_message_bytes: int = 64 * 2**20
    max_header_bytes: int = 2**20
    max_abs_obs: float = 1e6
    max_abs_action: float = 1e6
    max_abs_reward: float = 1e6

    def __post_init__(self) -> None:
        if self.max_message_bytes < 1 or self.max_header_bytes < 1:
            raise ValueError(f"limits must be >= 1 byte, got {self}")
        if not all(
            b > 0 and math.isfinite(b)
            for b in (self.max_abs_obs, self.max_abs_action, self.max_abs_reward)
        ):
            raise ValueError(f"value bounds must be finite and > 0, got {self}")

    @classmethod
    def from_config(cls, transport: TransportConfig) -> Limits:
        """The limits of a run's ``transport`` section."""
        return cls(
            transport.max_message_bytes,
            transport.max_header_bytes,
            transport.max_abs_obs,
            transport.max_abs_action,
            transport.max_abs_reward,
        )


@dataclass(frozen=True)
class TransitionSpec:
    """What a receiver expects of transition batches.

    Args:
        obs_shape: shape of one observation (``(42,)``; Wahba ``(N, 6)``).
        action_dim: size of one action.
        ppo: whether batches carry ``log_prob`` and ``value`` (they must iff so).
        quaternion_slot: ``(start, stop)``, ``stop - start == 4``: the slice of the
            action holding a Bingham head's unit quaternion, whose norm must be 1
            within :data:`QUATERNION_TOLERANCE`; None for heads without one.
    """

    obs_shape: tuple[int, ...]
    action_dim: int
    ppo: bool
    quaternion_slot: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "obs_shape", tuple(int(s) for s in self.obs_shape))
        if any(s < 1 for s in self.obs_shape):
            raise ValueError(f"obs_shape must have sizes >= 1, got {self.obs_shape}")
        if self.action_dim < 1:
            raise ValueError(f"action_dim must be >= 1, got {self.action_dim}")
        if self.quaternion_slot is not None:
            start, stop = (int(i) for i in self.quaternion_slot)
            if not (start >= 0 and stop - start == 4 and stop <= self.action_dim):
                raise ValueError(
                    f"quaternion_slot must be (start, start + 4) within action_dim "
                    f"{self.action_dim}, got {self.quaternion_slot}"
                )
            object.__setattr__(self, "quaternion_slot", (start, stop))


# ---- header models ------------------------------------------------------------------------
class _Header(BaseModel):
    # strict: a JSON string is never an int, a float never an int; inf/NaN literals rejected.
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class _Array(_Header):
    name: str
    dtype: str
    shape: tuple[int, ...]
    offset: int
    nbytes: int


class _TransitionsHeader(_Header):
    run_id: str
    actor_id: str
    actor_start: int
    first_seq: int
    seq: int
    policy_version: int
    incarnation: int
    arrays: tuple[_Array, ...]


class _ManifestEntry(_Header):
    name: str
    shape: tuple[int, ...]
    offset: int


class _WeightsHeader(_Header):
    run_id: str
    version: int
    incarnation: int
    manifest: tuple[_ManifestEntry, ...]
    arrays: tuple[_Array, ...]


class _EpisodesHeader(_Header):
    run_id: str
    actor_id: str
    kind: str
    step: int
    policy_version: int
    incarnation: int
    arrays: tuple[_Array, ...]


class _MetricsHeader(_Header):
    run_id: str
    source: str
    step: int
    wall_time: float
    values: dict[str, float | None]
    arrays: tuple[_Array, ...]


class _ProbeHeader(_Header):
    run_id: str
    source: str
    step: int
    policy_version: int
    incarnation: int
    head: str
    arrays: tuple[_Array, ...]


# ---- encoding ---------------------------------------------------------------------------
def _align(n: int) -> int:
    return -(-n // ALIGNMENT) * ALIGNMENT


def _check_id(what: str, value: str, pattern: re.Pattern[str] = _ID) -> None:
    # fullmatch: with match, "$" would let a trailing newline through.
    if not isinstance(value, str) or pattern.fullmatch(value) is None:
        shown = value if not isinstance(value, str) or len(value) <= 80 else value[:80] + "..."
        raise WireError(Reason.BAD_ACTOR_ID, f"{what} {shown!r} does not match {pattern.pattern}")


def _check_actor(value: str) -> None:
    _check_id("actor id", value)
    if value in RESERVED_IDS:
        raise WireError(Reason.BAD_ACTOR_ID, f"actor id {value!r} is reserved for the learner")


def _header_bytes(header: Mapping[str, Any]) -> bytes:
    """The canonical JSON of a header: compact, keys in the given order, floats by ``repr``,
    non-ASCII as UTF-8; ValueError for a string that would need a ``\\u`` escape."""
    text = json.dumps(header, separators=(",", ":"), allow_nan=False, ensure_ascii=False)
    if _has_escape(text):
        raise ValueError("a header string holds a control character (it would need a \\u escape)")
    return text.encode()


def _has_escape(text: str) -> bool:
    # In JSON as json.dumps writes it, a doubled backslash is an escaped backslash; any
    # backslash-u left once those are gone starts an escape.
    return "\\u" in text.replace("\\\\", "")


def _encode(kind: Kind, run_id: str, fields: dict[str, Any], arrays: Mapping[str, Any]) -> bytes:
    """The frame of ``fields`` (JSON scalars) and ``arrays`` (numpy, in order)."""
    _check_id("run id", run_id, _RUN_ID)
    fields = {k: v for k, v in fields.items() if k != "schema_version"}
    entries = []
    blobs: list[bytes | memoryview] = []
    end = 0
    for name, a in arrays.items():
        dtype = _DTYPE_NAMES.get(a.dtype)
        if dtype is None:
            raise ValueError(
                f"array {name!r} has dtype {a.dtype}; the wire carries {list(_DTYPES)}"
            )
        a = np.ascontiguousarray(a, dtype=_DTYPES[dtype])
        offset = _align(end)
        blobs.append(_ZEROS[: offset - end])
        blobs.append(a.reshape(-1).view(np.uint8).data)
        entries.append(
            {"name": name, "dtype": dtype, "shape": list(a.shape), "offset": offset,
             "nbytes": a.nbytes}
        )  # fmt: skip
        end = offset + a.nbytes
    header = _header_bytes({"run_id": run_id, **fields, "arrays": entries})
    prefix = _PREFIX.pack(MAGIC, SCHEMA_VERSION, kind, len(header))
    start = _align(_PREFIX.size + len(header))
    return b"".join([prefix, header, _ZEROS[: start - _PREFIX.size - len(header)], *blobs])


def encode_transitions(batch: TransitionBatch, run_id: str) -> bytes:
    """The frame of ``batch`` (``WireError`` ``bad_actor_id`` if its id is not a key segment of
    at most :data:`MAX_ID_LENGTH` characters, or is reserved)."""
    _check_actor(batch.actor_id)
    return _encode(Kind.TRANSITIONS, run_id, batch.header(), batch.arrays())


def encode_weights(weights: Weights, run_id: str) -> bytes:
    """The frame of ``weights``: the manifest in the header, ``data`` the one array."""
    return _encode(Kind.WEIGHTS, run_id, weights.header(), weights.arrays())


def encode_episodes(report: EpisodeReport, run_id: str) -> bytes:
    """The frame of an episode report (its id checked as in :func:`encode_transitions`)."""
    _check_actor(report.actor_id)
    return _encode(Kind.EPISODES, run_id, report.header(), report.arrays())


def encode_metrics(report: MetricsReport, run_id: str) -> bytes:
    """The frame of a metrics report: all in the header, NaN and inf as ``null``."""
    _check_id("metrics source", report.source)
    return _encode(Kind.METRICS, run_id, report.header(), {})


def encode_probe(probe: PolicyProbe, run_id: str) -> bytes:
    """The frame of a policy probe."""
    _check_id("probe source", probe.source)
    return _encode(Kind.PROBE, run_id, probe.header(), probe.arrays())


# ---- decoding ---------------------------------------------------------------------------
def _open(data: Any, kind: Kind, limits: Limits) -> tuple[memoryview, int, int]:
    """``(bytes view, header length, array region start)`` once the prefix checks pass."""
    view = memoryview(data)  # TypeError for objects without the buffer protocol
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B")
    n = view.nbytes
    if n > limits.max_message_bytes:
        raise WireError(
            Reason.TOO_LARGE, f"frame of {n} bytes over the cap of {limits.max_message_bytes}"
        )
    if n < _PREFIX.size:
        raise WireError(Reason.TRUNCATED, f"frame of {n} bytes is shorter than its prefix")
    magic, version, code, hlen = _PREFIX.unpack_from(view)
    if magic != MAGIC:
        raise WireError(Reason.BAD_MAGIC, f"frame starts with {bytes(magic)!r}, not {MAGIC!r}")
    if version != SCHEMA_VERSION:
        raise WireError(
            Reason.BAD_VERSION,
            f"schema version {version}, this receiver reads {SCHEMA_VERSION} (every process "
            "of a run must run the same bpp release)",
        )
    if code != kind:
        got = Kind(code).name.lower() if code in set(Kind) else f"unknown kind {code}"
        raise WireError(Reason.BAD_KIND, f"frame holds {got}, expected {kind.name.lower()}")
    if hlen > limits.max_header_bytes:
        raise WireError(
            Reason.HEADER_TOO_LARGE,
            f"header of {hlen} bytes over the cap of {limits.max_header_bytes}",
        )
    if _PREFIX.size + hlen > n:
        raise WireError(Reason.TRUNCATED, f"frame of {n} bytes ends inside its {hlen}-byte header")
    return view, hlen, _align(_PREFIX.size + hlen)


def _parse(model: type[_Header], view: memoryview, hlen: int) -> Any:
    raw = view[_PREFIX.size : _PREFIX.size + hlen].tobytes()
    try:
        header = model.model_validate_json(raw)
    except ValidationError as err:
        e = err.errors(include_url=False)[0]
        where = ".".join(str(p) for p in e["loc"])
        if e["type"] == "missing":
            raise WireError(Reason.MISSING_FIELD, f"header lacks {where!r}") from None
        if e["type"] == "extra_forbidden":
            raise WireError(Reason.UNEXPECTED_FIELD, f"header has unknown {where!r}") from None
        raise WireError(Reason.BAD_HEADER, f"{where or 'header'}: {e['msg']}") from None
    # The model holds what a lenient reading kept (the last of duplicate keys, any order);
    # the one encoding of that content must be the bytes that came.
    try:
        canonical = _header_bytes(header.model_dump(mode="json"))
    except ValueError:
        canonical = b""
    if canonical != raw:
        raise WireError(Reason.NON_CANONICAL, _why_not_canonical(raw))
    return header


def _why_not_canonical(raw: bytes) -> str:
    """What makes a header that validated differ from its canonical bytes."""
    duplicates: list[str] = []

    def pairs(items: list[tuple[str, Any]]) -> dict[str, Any]:
        keys = [k for k, _ in items]
        duplicates.extend(k for k in keys if keys.count(k) > 1)
        return dict(items)

    text = raw.decode()  # the model's parser read it as UTF-8 already
    json.loads(text, object_pairs_hook=pairs)  # parsed once already: depth and syntax are fine
    if duplicates:
        return f"the header names {duplicates[0]!r} twice"
    if _has_escape(text):
        return "the header holds a \\u escape (strings are UTF-8 without control characters)"
    return (
        "the header is not in its one encoding (compact JSON, keys in the encoder's order, "
        "floats as repr writes them)"
    )


def _check_common(header: Any, run_id: str) -> None:
    if header.run_id != run_id:
        raise WireError(Reason.WRONG_RUN, f"run {header.run_id!r}, this receiver is {run_id!r}")


def _check_sender(what: str, got: str, key: str | None, actor: bool = False) -> None:
    if actor:
        _check_actor(got)
    else:
        _check_id(what, got)
    if key is not None and got != key:
        raise WireError(Reason.BAD_ACTOR_ID, f"{what} {got!r} sent on the key of {key!r}")


#: Largest counter (seq, version, incarnation, step) a frame may carry: an int64.
MAX_COUNTER = 2**63 - 1


def _check_counter(name: str, value: int, minimum: int) -> None:
    if not minimum <= value <= MAX_COUNTER:
        raise WireError(Reason.BAD_VALUE, f"{name} must be in [{minimum}, 2**63 - 1], got {value}")


def _entries(header: Any, names: Sequence[str]) -> dict[str, _Array]:
    """The header's array entries by name: exactly ``names``, each once."""
    out: dict[str, _Array] = {}
    for e in header.arrays:
        if e.name in out:
            raise WireError(Reason.BAD_HEADER, f"array {e.name!r} is listed twice")
        out[e.name] = e
    if len(out) != len(names) or out.keys() != set(names):
        missing = [n for n in names if n not in out]
        if missing:
            raise WireError(Reason.MISSING_FIELD, f"arrays {missing} are absent")
        extra = [n for n in out if n not in names]
        raise WireError(Reason.UNEXPECTED_FIELD, f"arrays {extra} do not belong here")
    return out


def _arrays(
    view: memoryview,
    hlen: int,
    start: int,
    header: Any,
    expect: Mapping[str, tuple[str, tuple[int, ...]]],
) -> dict[str, np.ndarray]:
    """Check each array's dtype, shape, size and place, and the frame's end; then map them.

    ``expect`` maps each name to its dtype name and shape; ``header.arrays``
    has exactly these names (see :func:`_entries`).
    """
    end = 0
    gaps = [(_PREFIX.size + hlen, start)]
    for e in header.arrays:
        dtype, shape = expect[e.name]
        if any(s < 0 for s in shape):
            raise WireError(Reason.BAD_SHAPE, f"array {e.name!r} has a negative size: {shape}")
        if e.dtype != dtype:
            raise WireError(Reason.BAD_DTYPE, f"array {e.name!r} is {e.dtype}, must be {dtype}")
        if e.shape != shape:
            raise WireError(
                Reason.BAD_SHAPE, f"array {e.name!r} has shape {e.shape}, expected {shape}"
            )
        need = math.prod(shape) * _DTYPES[dtype].itemsize
        if e.nbytes != need:
            raise WireError(
                Reason.BAD_SIZE,
                f"array {e.name!r} of shape {shape} {dtype} takes {need} bytes, the header "
                f"says {e.nbytes}",
            )
        offset = _align(end)
        if e.offset != offset:
            raise WireError(
                Reason.BAD_LAYOUT, f"array {e.name!r} at offset {e.offset}, must be at {offset}"
            )
        gaps.append((start + end, start + offset))
        end = offset + need
    n = view.nbytes
    if start + end > n:
        raise WireError(Reason.TRUNCATED, f"frame of {n} bytes, its arrays end at {start + end}")
    if start + end < n:
        raise WireError(Reason.TRAILING_BYTES, f"{n - start - end} bytes after the last array")
    for lo, hi in gaps:
        if hi > lo and view[lo:hi] != _ZEROS[: hi - lo]:
            raise WireError(Reason.BAD_LAYOUT, f"non-zero padding in bytes [{lo}, {hi})")
    out = {}
    for e in header.arrays:
        dtype, shape = expect[e.name]
        a = np.frombuffer(view, _DTYPES[dtype], math.prod(shape), start + e.offset)
        a.flags.writeable = False
        out[e.name] = a.reshape(shape)
    return out


def _finite(name: str, a: np.ndarray) -> None:
    if not np.isfinite(a).all():
        raise WireError(Reason.NON_FINITE, f"array {name!r} holds NaN or inf")


def _bounded(name: str, a: np.ndarray, bound: float) -> None:
    """``|a| <= bound`` everywhere (``a`` is finite already)."""
    largest = float(np.abs(a).max()) if a.size else 0.0
    if largest > bound:
        raise WireError(
            Reason.OUT_OF_RANGE,
            f"array {name!r} holds |x| up to {largest:.3g}, over the bound {bound:g}",
        )


def _flags(name: str, a: np.ndarray) -> None:
    # A bool byte other than 0 or 1 is truthy but compares unequal to True.
    if a.size and a.view(np.uint8).max() > 1:
        raise WireError(Reason.BAD_VALUE, f"array {name!r} holds bytes other than 0 and 1")


def _successes(name: str, a: np.ndarray) -> None:
    if not ((a == 0) | (a == 1) | np.isnan(a)).all():
        raise WireError(Reason.BAD_VALUE, f"array {name!r} holds values other than 0, 1, NaN")


def _lengths(name: str, a: np.ndarray) -> None:
    if a.size and a.min() < 1:
        raise WireError(Reason.BAD_VALUE, f"array {name!r} holds episode lengths below 1")


def _build(cls: type, **fields: Any) -> Any:
    """``cls(**fields)``; its own validation is a second line that the checks above pass."""
    try:
        return cls(**fields)
    except ValueError as err:
        raise WireError(Reason.BAD_VALUE, str(err)) from None


_SAC_ARRAYS = ("obs", "next_obs", "action", "reward", "terminated", "truncated")
_EPISODE_ARRAYS = ("episode_return", "episode_length", "episode_success")
_SAC_NAMES = (*_SAC_ARRAYS, *_EPISODE_ARRAYS)
_PPO_NAMES = (*_SAC_ARRAYS, "log_prob", "value", *_EPISODE_ARRAYS)


@dataclass(frozen=True)
class TransitionHead:
    """The header of a transitions frame that passed every check up to its counters (see
    :func:`peek_transitions`): who sent it and where it stands in the sender's stream."""

    actor_id: str
    actor_start: int
    first_seq: int
    seq: int
    policy_version: int
    incarnation: int


def _open_transitions(
    data: bytes | memoryview, run_id: str, limits: Limits, actor_id: str | None
) -> tuple[memoryview, int, int, _TransitionsHeader]:
    view, hlen, start = _open(data, Kind.TRANSITIONS, limits)
    h: _TransitionsHeader = _parse(_TransitionsHeader, view, hlen)
    _check_common(h, run_id)
    _check_sender("actor id", h.actor_id, actor_id, actor=True)
    if not 0 <= h.actor_start <= MAX_ACTOR_START:
        raise WireError(
            Reason.BAD_VALUE, f"actor_start must be in [0, 2**53 - 1], got {h.actor_start}"
        )
    _check_counter("first_seq", h.first_seq, 0)
    _check_counter("seq", h.seq, h.first_seq)
    _check_counter("policy_version", h.policy_version, -1)
    _check_counter("incarnation", h.incarnation, 0)
    return view, hlen, start, h


def peek_transitions(
    data: bytes | memoryview,
    run_id: str,
    limits: Limits = Limits(),
    actor_id: str | None = None,
) -> TransitionHead:
    """The header of a transitions frame, checked as :func:`decode_transitions` checks it up to
    its counters (the same reasons, in the same order); its arrays are not looked at."""
    _, _, _, h = _open_transitions(data, run_id, limits, actor_id)
    return TransitionHead(
        h.actor_id, h.actor_start, h.first_seq, h.seq, h.policy_version, h.incarnation
    )


def decode_transitions(
    data: bytes | memoryview,
    run_id: str,
    spec: TransitionSpec,
    limits: Limits = Limits(),
    actor_id: str | None = None,
) -> TransitionBatch:
    """The batch in ``data``, checked against ``spec``; ``WireError`` naming the first problem.

    ``actor_id`` is the last segment of the key it came on (None: not
    checked); the header's must equal it. The arrays are read-only views of
    ``data`` (keep ``data`` alive and unchanged while they are used).
    """
    view, hlen, start, h = _open_transitions(data, run_id, limits, actor_id)
    entries = _entries(h, _PPO_NAMES if spec.ppo else _SAC_NAMES)
    reward = entries["reward"].shape
    if len(reward) != 2 or min(reward) < 1:
        raise WireError(Reason.BAD_SHAPE, f"array 'reward' must be (T, E) >= 1, got {reward}")
    k = entries["episode_return"].shape
    if len(k) != 1 or k[0] < 0:
        raise WireError(Reason.BAD_SHAPE, f"array 'episode_return' must be (K,), got {k}")
    obs = (*reward, *spec.obs_shape)
    expect = {
        "obs": ("float32", obs),
        "next_obs": ("float32", obs),
        "action": ("float32", (*reward, spec.action_dim)),
        "reward": ("float32", reward),
        "terminated": ("bool", reward),
        "truncated": ("bool", reward),
        "log_prob": ("float32", reward),
        "value": ("float32", reward),
        "episode_return": ("float64", k),
        "episode_length": ("int64", k),
        "episode_success": ("float32", k),
    }
    a = _arrays(view, hlen, start, h, expect)
    for name in ("obs", "next_obs", "action", "reward", "episode_return"):
        _finite(name, a[name])
    if spec.ppo:
        _finite("log_prob", a["log_prob"])
        _finite("value", a["value"])
    _bounded("obs", a["obs"], limits.max_abs_obs)
    _bounded("next_obs", a["next_obs"], limits.max_abs_obs)
    _bounded("action", a["action"], limits.max_abs_action)
    _bounded("reward", a["reward"], limits.max_abs_reward)
    _flags("terminated", a["terminated"])
    _flags("truncated", a["truncated"])
    _lengths("episode_length", a["episode_length"])
    _successes("episode_success", a["episode_success"])
    if spec.quaternion_slot is not None:
        q = a["action"][..., spec.quaternion_slot[0] : spec.quaternion_slot[1]]
        norm2 = np.einsum("...i,...i->...", q, q)
        if not ((norm2 >= _BOUNDS[0]) & (norm2 <= _BOUNDS[1])).all():
            worst = float(np.abs(np.sqrt(norm2) - 1).max())
            raise WireError(
                Reason.NOT_UNIT_QUATERNION,
                f"action[..., {spec.quaternion_slot[0]}:{spec.quaternion_slot[1]}] has "
                f"|1 - |q|| up to {worst:.3g}, over {QUATERNION_TOLERANCE}",
            )
    return _build(
        TransitionBatch,
        actor_id=h.actor_id,
        policy_version=h.policy_version,
        seq=h.seq,
        incarnation=h.incarnation,
        actor_start=h.actor_start,
        first_seq=h.first_seq,
        log_prob=a.get("log_prob"),
        value=a.get("value"),
        **{name: a[name] for name in (*_SAC_ARRAYS, *_EPISODE_ARRAYS)},
    )


#: Largest size of one manifest dimension (and most dimensions) a decoder accepts.
_MAX_DIM = 2**31 - 1
_MAX_NDIM = 32


def decode_weights(
    data: bytes | memoryview,
    run_id: str,
    manifest: Sequence[TensorSpec] | None = None,
    limits: Limits = Limits(),
) -> Weights:
    """The weights in ``data``; ``WireError`` naming the first problem.

    ``manifest`` is the receiver's own layout (names, shapes, offsets, in
    order); if given, the frame's must equal it exactly. ``data`` of the
    result is a read-only view of ``data``.
    """
    view, hlen, start = _open(data, Kind.WEIGHTS, limits)
    h: _WeightsHeader = _parse(_WeightsHeader, view, hlen)
    _check_common(h, run_id)
    _check_counter("version", h.version, 0)
    _check_counter("incarnation", h.incarnation, 0)
    shape = _entries(h, ("data",))["data"].shape
    if len(shape) != 1:
        raise WireError(Reason.BAD_SHAPE, f"array 'data' must be 1-D, got shape {shape}")
    offset = 0
    names: set[str] = set()
    for m in h.manifest:
        if m.name in names:
            raise WireError(Reason.BAD_MANIFEST, f"manifest names {m.name!r} twice")
        names.add(m.name)
        if len(m.shape) > _MAX_NDIM or any(not 0 <= s <= _MAX_DIM for s in m.shape):
            raise WireError(Reason.BAD_MANIFEST, f"manifest entry {m.name!r} has shape {m.shape}")
        if m.offset != offset:
            raise WireError(
                Reason.BAD_MANIFEST,
                f"manifest entry {m.name!r} at offset {m.offset}, expected {offset}",
            )
        offset += math.prod(m.shape)
    if offset != shape[0]:
        raise WireError(
            Reason.BAD_MANIFEST, f"manifest covers {offset} floats, the data has {shape[0]}"
        )
    specs: tuple[TensorSpec, ...]
    if manifest is not None:
        specs = tuple(manifest)
        if len(specs) != len(h.manifest):
            raise WireError(
                Reason.BAD_MANIFEST,
                f"manifest has {len(h.manifest)} tensors, this receiver expects {len(specs)}",
            )
        for mine, theirs in zip(specs, h.manifest, strict=True):
            expected = (mine.name, tuple(mine.shape), mine.offset)
            got = (theirs.name, theirs.shape, theirs.offset)
            if got != expected:
                raise WireError(
                    Reason.BAD_MANIFEST,
                    f"manifest entry {got} where this receiver expects {expected}",
                )
    else:
        specs = tuple(TensorSpec(m.name, m.shape, m.offset) for m in h.manifest)
    a = _arrays(view, hlen, start, h, {"data": ("float32", shape)})
    _finite("data", a["data"])
    return _build(
        Weights, version=h.version, incarnation=h.incarnation, manifest=specs, data=a["data"]
    )


def weights_stamp(data: bytes | memoryview, limits: Limits = Limits()) -> tuple[int, int]:
    """``(incarnation, version)`` of a weights frame, read from its header alone.

    Only the prefix is checked (size caps, magic, schema version, kind) and the header
    read as JSON; nothing else :func:`decode_weights` checks is. It is for a receiver that
    decoded an earlier frame of the same sender in full and needs only to order this one
    (the scale benchmark's simulated actors, hundreds to a core); ``WireError`` when the
    two numbers cannot be read.
    """
    view, hlen, _ = _open(data, Kind.WEIGHTS, limits)
    try:
        header = json.loads(view[_PREFIX.size : _PREFIX.size + hlen].tobytes())
        stamp = (header["incarnation"], header["version"])
    except (ValueError, KeyError, TypeError) as err:
        raise WireError(Reason.BAD_HEADER, f"weights header unreadable: {err}") from None
    for name, value in zip(("incarnation", "version"), stamp, strict=True):
        if type(value) is not int:
            raise WireError(Reason.BAD_VALUE, f"{name} must be an integer, got {value!r}")
        _check_counter(name, value, 0)  # decode_weights's bounds
    return stamp


def decode_episodes(
    data: bytes | memoryview,
    run_id: str,
    limits: Limits = Limits(),
    actor_id: str | None = None,
) -> EpisodeReport:
    """The episode report in ``data``; ``WireError`` naming the first problem.

    ``actor_id`` as in :func:`decode_transitions`. Returns must be finite,
    lengths >= 1, successes 0, 1 or NaN, angle errors NaN or in ``[0, pi]``.
    """
    view, hlen, start = _open(data, Kind.EPISODES, limits)
    h: _EpisodesHeader = _parse(_EpisodesHeader, view, hlen)
    _check_common(h, run_id)
    _check_sender("actor id", h.actor_id, actor_id, actor=True)
    if h.kind not in ("train", "eval"):
        raise WireError(Reason.BAD_VALUE, f"kind must be 'train' or 'eval', got {h.kind!r}")
    _check_counter("step", h.step, 0)
    _check_counter("policy_version", h.policy_version, -1)
    _check_counter("incarnation", h.incarnation, 0)
    k = _entries(h, _REPORT_NAMES)["returns"].shape
    if len(k) != 1 or k[0] < 0:
        raise WireError(Reason.BAD_SHAPE, f"array 'returns' must be (K,), got {k}")
    expect = {
        "returns": ("float64", k),
        "lengths": ("int64", k),
        "successes": ("float32", k),
        "angle_errors": ("float32", k),
    }
    a = _arrays(view, hlen, start, h, expect)
    _finite("returns", a["returns"])
    _lengths("lengths", a["lengths"])
    _successes("successes", a["successes"])
    angle = a["angle_errors"]
    if not ((angle >= 0) & (angle <= _MAX_ANGLE) | np.isnan(angle)).all():
        raise WireError(Reason.BAD_VALUE, "array 'angle_errors' holds values outside [0, pi]")
    return _build(
        EpisodeReport,
        actor_id=h.actor_id,
        kind=h.kind,
        step=h.step,
        policy_version=h.policy_version,
        incarnation=h.incarnation,
        **a,
    )


_REPORT_NAMES = ("returns", "lengths", "successes", "angle_errors")
#: pi, plus float32 rounding (float32(pi) > pi).
_MAX_ANGLE = math.pi + 1e-6


def decode_metrics(
    data: bytes | memoryview,
    run_id: str,
    limits: Limits = Limits(),
    source: str | None = None,
) -> MetricsReport:
    """The metrics report in ``data`` (``null`` values become NaN); ``WireError`` if malformed.

    ``source`` is the last segment of the key it came on (None: not checked).
    """
    view, hlen, start = _open(data, Kind.METRICS, limits)
    h: _MetricsHeader = _parse(_MetricsHeader, view, hlen)
    _check_common(h, run_id)
    _check_sender("metrics source", h.source, source)
    _check_counter("step", h.step, 0)
    _entries(h, ())
    _arrays(view, hlen, start, h, {})
    if "" in h.values:
        raise WireError(Reason.BAD_VALUE, "a metric has an empty name")
    values = {k: math.nan if v is None else v for k, v in h.values.items()}
    return _build(MetricsReport, source=h.source, step=h.step, wall_time=h.wall_time, values=values)


def decode_probe(
    data: bytes | memoryview,
    run_id: str,
    limits: Limits = Limits(),
    source: str | None = None,
) -> PolicyProbe:
    """The policy probe in ``data``; ``WireError`` naming the first problem.

    ``source`` as in :func:`decode_metrics`. At least one sample, at most one
    target, as many commanded poses as achieved ones or none, finite values,
    unit quaternions, and the head's dispersions (Bingham: 3 ascending values
    <= 0; Gaussian: 4 positive ones).
    """
    view, hlen, start = _open(data, Kind.PROBE, limits)
    h: _ProbeHeader = _parse(_ProbeHeader, view, hlen)
    _check_common(h, run_id)
    _check_sender("probe source", h.source, source)
    _check_counter("step", h.step, 0)
    _check_counter("policy_version", h.policy_version, 0)
    _check_counter("incarnation", h.incarnation, 0)
    if h.head not in PROBE_DISPERSIONS:
        raise WireError(Reason.BAD_VALUE, f"head must be 'bingham' or 'gaussian', got {h.head!r}")
    entries = _entries(h, PROBE_ARRAYS)
    s, k = entries["samples"].shape, entries["target"].shape
    if len(s) != 2 or s[0] < 1 or len(k) != 2 or k[0] > 1:
        raise WireError(
            Reason.BAD_SHAPE,
            f"'samples' must be (S >= 1, 4) and 'target' (0 or 1, 4), got {s} and {k}",
        )
    t, t_target = entries["ee_achieved"].shape, entries["ee_target"].shape
    if len(t) != 2 or len(t_target) != 2 or t_target[0] not in (0, t[0]):
        raise WireError(
            Reason.BAD_SHAPE,
            f"'ee_achieved' must be (T, 7) and 'ee_target' (T or 0, 7), got {t} and {t_target}",
        )
    expect = {
        "samples": ("float32", (s[0], 4)),
        "mode": ("float32", (4,)),
        "target": ("float32", (k[0], 4)),
        "dispersion": ("float32", (PROBE_DISPERSIONS[h.head],)),
        "ee_achieved": ("float32", (t[0], 7)),
        "ee_target": ("float32", (t_target[0], 7)),
    }
    a = _arrays(view, hlen, start, h, expect)
    for name in PROBE_ARRAYS:
        _finite(name, a[name])
    quaternions = {
        "samples": a["samples"], "mode": a["mode"], "target": a["target"],
        "ee_achieved": a["ee_achieved"][:, 3:], "ee_target": a["ee_target"][:, 3:],
    }  # fmt: skip
    for name, q in quaternions.items():
        q = q.astype(np.float64)
        if q.size and np.abs(np.linalg.norm(q, axis=-1) - 1).max() > PROBE_UNIT_TOLERANCE:
            raise WireError(
                Reason.NOT_UNIT_QUATERNION, f"array {name!r} holds quaternions that are not unit"
            )
    return _build(
        PolicyProbe,
        source=h.source,
        step=h.step,
        policy_version=h.policy_version,
        incarnation=h.incarnation,
        head=h.head,
        **a,
    )
