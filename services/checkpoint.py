"""Checkpoints: tensors in safetensors, everything else in JSON, written atomically.

A checkpoint is a directory ``<run_dir>/checkpoints/step_<N>/`` holding

- ``tensors.safetensors``: every tensor of the state, keyed by its path in the
  state's nesting (``learner/algo/policy/mlp.0.weight``);
- ``state.json``: the caller's metadata plus the state's structure, in which
  each tensor is replaced by ``{"__tensor__": key}``. Dicts with non-string
  keys (optimizer states) and tuples are tagged so they come back as they went.

It is written as ``step_<N>.tmp``, fsynced, renamed into place with
:func:`os.replace`, and only then named in ``<run_dir>/checkpoints/latest``
(itself replaced atomically). After each rename the directory that holds it
is fsynced too, so that the rename itself survives a power loss, not only the
files' contents. A crash at any point leaves the previous checkpoint intact
and ``latest`` naming a complete one. Loading never uses
pickle or ``torch.load``; the JSON records the tensor file's size and SHA-256,
which are checked first.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import Tensor

__all__ = [
    "CHECKPOINT_FORMAT",
    "capture_rng_states",
    "latest_checkpoint",
    "load_checkpoint",
    "restore_rng_states",
    "save_checkpoint",
    "write_text_atomic",
]

#: Written into every ``state.json``; loading refuses anything else.
CHECKPOINT_FORMAT = "bpp-checkpoint/1"
_TENSORS = "tensors.safetensors"
_STATE = "state.json"
_LATEST = "latest"


def _encode(obj: Any, path: str, tensors: dict[str, Tensor]) -> Any:
    """JSON-able structure of ``obj``; tensors are moved into ``tensors`` under ``path``."""
    if isinstance(obj, Tensor):
        if path in tensors:
            raise ValueError(f"two tensors map to the checkpoint key {path!r}")
        # A clone: safetensors refuses shared or non-contiguous storage.
        tensors[path] = obj.detach().cpu().contiguous().clone()
        return {"__tensor__": path}
    if isinstance(obj, Mapping):
        if all(isinstance(k, str) and not k.startswith("__") for k in obj):
            return {k: _encode(v, f"{path}/{k}", tensors) for k, v in obj.items()}
        if not all(isinstance(k, str | int) and not isinstance(k, bool) for k in obj):
            raise ValueError(f"checkpoint state at {path!r} has keys that are not str or int")
        return {"__dict__": [[k, _encode(v, f"{path}/{k}", tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_encode(v, f"{path}/{i}", tensors) for i, v in enumerate(obj)]}
    if isinstance(obj, list):
        return [_encode(v, f"{path}/{i}", tensors) for i, v in enumerate(obj)]
    if obj is None or isinstance(obj, bool | int | float | str):
        return obj
    raise ValueError(f"cannot checkpoint {type(obj).__name__} at {path!r}")


def _decode(obj: Any, tensors: Mapping[str, Tensor]) -> Any:
    if isinstance(obj, dict):
        if set(obj) == {"__tensor__"}:
            key = obj["__tensor__"]
            if key not in tensors:
                raise ValueError(f"checkpoint names tensor {key!r}, which the tensor file lacks")
            return tensors[key]
        if set(obj) == {"__dict__"}:
            return {k: _decode(v, tensors) for k, v in obj["__dict__"]}
        if set(obj) == {"__tuple__"}:
            return tuple(_decode(v, tensors) for v in obj["__tuple__"])
        return {k: _decode(v, tensors) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_decode(v, tensors) for v in obj]
    return obj


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _replace(src: Path, dst: Path) -> None:
    """``os.replace``, then fsync the directory that holds ``dst``: a rename lives in the
    directory, and without that it may be lost in a power cut after the call returned."""
    os.replace(src, dst)
    _fsync(dst.parent)


def write_text_atomic(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` through a fsynced temporary file and a rename, then fsync
    ``path``'s directory: after it returns, ``path`` holds ``text`` even across a crash,
    and at no moment does it hold anything else than its old or its new text."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    _replace(tmp, path)


def save_checkpoint(
    run_dir: str | Path,
    step: int,
    state: Mapping[str, Any],
    metadata: Mapping[str, Any],
    keep: int = 2,
) -> Path:
    """Write ``state`` (nested dicts/lists/tuples of tensors and JSON scalars) at ``step``.

    ``metadata`` (JSON-able: config, counters, RNG states) goes into
    ``state.json`` beside the structure. The newest ``keep`` checkpoints are
    kept, older ones deleted. Returns the checkpoint directory. A failed write
    (a full disk, a read-only directory) raises OSError and leaves the previous
    checkpoint, and ``latest`` naming it, as they were.
    """
    if keep < 1:
        raise ValueError(f"keep must be >= 1, got {keep}")
    root = Path(run_dir) / "checkpoints"
    root.mkdir(parents=True, exist_ok=True)
    final = root / f"step_{step:012d}"
    tmp = root / f"step_{step:012d}.tmp"
    pointer = root / _LATEST
    if tmp.exists():
        if pointer.is_file() and pointer.read_text().strip() == tmp.name:
            _promote(root, tmp, final)  # a crash mid-swap below left latest naming tmp
        else:
            shutil.rmtree(tmp)
    tensors: dict[str, Tensor] = {}
    structure = _encode(dict(state), "", tensors)
    tmp.mkdir()
    try:
        _write(tmp, step, structure, tensors, metadata)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)  # a full disk should not keep the partial copy
        raise
    _promote(root, tmp, final)
    existing = sorted(p for p in root.glob("step_*") if p.is_dir() and not p.name.endswith(".tmp"))
    for old in existing[:-keep]:
        shutil.rmtree(old)
    return final


def _promote(root: Path, tmp: Path, final: Path) -> None:
    """Rename the complete checkpoint ``tmp`` to ``final`` and name it in ``latest``.

    A checkpoint of the same step as an existing one (a SIGTERM right after a periodic one)
    replaces it; ``latest`` names ``tmp`` while the old directory is removed, so at every
    moment it names a complete checkpoint.
    """
    if final.exists():
        write_text_atomic(root / _LATEST, tmp.name + "\n")
        shutil.rmtree(final)
    _replace(tmp, final)
    write_text_atomic(root / _LATEST, final.name + "\n")


def _write(
    tmp: Path,
    step: int,
    structure: Any,
    tensors: dict[str, Tensor],
    metadata: Mapping[str, Any],
) -> None:
    """The two files of a checkpoint into ``tmp``, fsynced; OSError if a write fails."""
    try:
        save_file(tensors, str(tmp / _TENSORS))
    except SafetensorError as err:  # its I/O errors (ENOSPC, EFBIG, EACCES) are not OSErrors
        raise OSError(f"cannot write {tmp / _TENSORS}: {err}") from err
    _fsync(tmp / _TENSORS)
    document = {
        "format": CHECKPOINT_FORMAT,
        "step": int(step),
        "tensor_file": {
            "bytes": (tmp / _TENSORS).stat().st_size,
            "sha256": _sha256(tmp / _TENSORS),
        },
        "metadata": dict(metadata),
        "state": structure,
    }
    with (tmp / _STATE).open("w") as f:
        json.dump(document, f)
        f.flush()
        os.fsync(f.fileno())
    _fsync(tmp)  # the two names in it, before it is renamed into place


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    """The checkpoint directory ``latest`` names, or None if the run has none."""
    root = Path(run_dir) / "checkpoints"
    pointer = root / _LATEST
    if not pointer.is_file():
        return None
    path = root / pointer.read_text().strip()
    if not (path / _STATE).is_file():
        raise ValueError(f"{pointer} names {path.name}, which is not a complete checkpoint")
    return path


def load_checkpoint(path: str | Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(state, metadata)`` of the checkpoint directory ``path`` (or of a run directory's
    latest). ValueError if it is missing, of another format, or its tensor file is damaged."""
    path = Path(path)
    if not (path / _STATE).is_file():
        latest = latest_checkpoint(path)
        if latest is None:
            raise ValueError(f"no checkpoint at {path}")
        path = latest
    document = json.loads((path / _STATE).read_text())
    if document.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} has format {document.get('format')!r}, expected {CHECKPOINT_FORMAT!r}"
        )
    tensor_path = path / _TENSORS
    expected = document["tensor_file"]
    if (
        tensor_path.stat().st_size != expected["bytes"]
        or _sha256(tensor_path) != expected["sha256"]
    ):
        raise ValueError(f"{tensor_path} does not match the size and SHA-256 in {_STATE}")
    tensors = load_file(str(tensor_path))
    return _decode(document["state"], tensors), document["metadata"]


def capture_rng_states() -> dict[str, Any]:
    """The process's global generators: torch (a tensor), numpy's legacy one and Python's."""
    np_state = np.random.get_state(legacy=False)
    return {
        "torch": torch.get_rng_state(),
        "numpy": {
            "bit_generator": np_state["bit_generator"],
            "key": [int(x) for x in np_state["state"]["key"]],
            "pos": int(np_state["state"]["pos"]),
            "has_gauss": int(np_state["has_gauss"]),
            "gauss": float(np_state["gauss"]),
        },
        "python": [random.getstate()[0], list(random.getstate()[1]), random.getstate()[2]],
    }


def restore_rng_states(states: Mapping[str, Any]) -> None:
    """Undo :func:`capture_rng_states` (after a round trip through a checkpoint)."""
    torch.set_rng_state(states["torch"])
    n = states["numpy"]
    np.random.set_state(
        {
            "bit_generator": n["bit_generator"],
            "state": {"key": np.asarray(n["key"], dtype=np.uint32), "pos": n["pos"]},
            "has_gauss": n["has_gauss"],
            "gauss": n["gauss"],
        }
    )
    version, internal, gauss = states["python"]
    random.setstate((version, tuple(internal), gauss))
