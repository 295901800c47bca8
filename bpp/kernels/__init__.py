"""Optional C++ CPU kernels, compiled on first use by ``torch.utils.cpp_extension``.

Two hot paths are a few hundred small torch operations when written in
Python, and eager PyTorch spends most of their time in per-operation
overhead rather than arithmetic. Each is one fused loop in C++ here:

* ``chebyshev.cpp``: ``torch.ops.bpp.chebyshev_log_normalizer``, the float32
  evaluation of log N and its gradient (:mod:`bpp.normalizers.chebyshev_table`);
* ``kent.cpp``: the Kent rejection sampler (:mod:`bpp.distributions.kent`).

Each kernel is built the first time it is needed (a few seconds, cached under
``TORCH_EXTENSIONS_DIR``, by default ``~/.cache/torch_extensions``; ``make
setup`` builds them ahead with ``python -m bpp.kernels``). Building needs a
C++ compiler and ninja (a dependency of the package). Where it fails,
:func:`load` warns once and returns False, and callers use their pure-torch
path, which computes the same quantities (the tests compare the two).
Setting ``BPP_NATIVE=0`` skips the kernels.

**Built kernels are loaded directly.** Each build leaves a stamp beside its
library: the SHA-256 of the source, the compiler flags and the torch version.
:func:`load` loads a library whose stamp matches without torch's builder, so
with no compiler (a runtime image, deploy/Dockerfile, which builds them into
``TORCH_EXTENSIONS_DIR`` ahead) and without the builder's lock, which processes
starting together would otherwise queue on (and a killed build would leave
behind). A library built from other sources, flags or torch is never loaded;
the kernel is built again (or, with no compiler, the pure-torch path is used).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
import pathlib
import platform
import shutil
import warnings
from collections.abc import Iterator

__all__ = ["available_kernels", "load"]

_HERE = pathlib.Path(__file__).resolve().parent
_log = logging.getLogger(__name__)


def _cpu_flags() -> set[str]:
    try:
        text = pathlib.Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    for line in text.splitlines():
        if line.startswith("flags"):
            return set(line.split(":", 1)[1].split())
    return set()


def _arch_flags() -> tuple[str, list[str]]:
    """A name suffix and the compiler flags for this CPU's vector unit.

    AVX-512 (x86-64-v4) or AVX2 with FMA (x86-64-v3) where the CPU has them,
    else the compiler's default target; the suffix keeps builds for different
    targets apart in the cache.
    """
    if platform.machine() not in ("x86_64", "AMD64"):
        return "", []
    flags = _cpu_flags()
    if {"avx512f", "avx512dq", "avx512bw", "avx512vl"} <= flags:
        return "_v4", ["-march=x86-64-v4"]
    if {"avx2", "fma", "bmi2"} <= flags:
        return "_v3", ["-march=x86-64-v3"]
    return "", []


@contextlib.contextmanager
def _ninja_on_path() -> Iterator[None]:
    """Put the ``ninja`` package's binary on PATH while building, if PATH has none.

    torch's builder runs ``ninja`` from PATH; a virtual environment's own
    ``bin`` is not on PATH when its python is run directly.
    """
    if shutil.which("ninja") is not None:
        yield
        return
    try:
        import ninja
    except ImportError:
        yield
        return
    old = os.environ.get("PATH", "")
    os.environ["PATH"] = os.pathsep.join([ninja.BIN_DIR, old]) if old else ninja.BIN_DIR
    try:
        yield
    finally:
        os.environ["PATH"] = old


def available_kernels() -> list[str]:
    """Names of the kernels shipped with the package (``bpp/kernels/<name>.cpp``)."""
    return sorted(path.stem for path in _HERE.glob("*.cpp"))


def _warn_unavailable(name: str, why: str) -> None:
    warnings.warn(
        f"bpp: the C++ kernel {name!r} is unavailable ({why}); using the slower pure-torch "
        "path. Install a C++ compiler (Debian: `apt-get install g++`) and ninja "
        "(`pip install ninja`) to enable it.",
        RuntimeWarning,
        stacklevel=3,
    )


#: A build lock older than this is left by a build that was killed: torch's
#: builder would wait on it forever. A real build takes well under a minute.
STALE_LOCK_S = 600.0


def _clear_stale_lock(extension: str) -> None:
    """Remove ``<build root>/[*/]<extension>/lock`` if a killed build left it behind."""
    import time

    from torch.utils import cpp_extension

    root = pathlib.Path(
        os.environ.get("TORCH_EXTENSIONS_DIR") or cpp_extension.get_default_build_root()
    )
    for lock in [root / extension / "lock", *root.glob(f"*/{extension}/lock")]:
        try:
            age = time.time() - lock.stat().st_mtime
        except FileNotFoundError:
            continue
        if age > STALE_LOCK_S:
            _log.warning("removing the stale build lock %s (%.0f s old)", lock, age)
            lock.unlink(missing_ok=True)


def _stamp(name: str, cflags: list[str]) -> str:
    """What a build of ``name`` with ``cflags`` depends on: source, flags, torch."""
    import hashlib

    import torch

    source = hashlib.sha256((_HERE / f"{name}.cpp").read_bytes()).hexdigest()
    return f"source sha256 {source}\ncflags {' '.join(cflags)}\ntorch {torch.__version__}\n"


def _load_prebuilt(extension: str, stamp: str) -> bool:
    """Load the built library of ``extension`` if its stamp is ``stamp``; False if none is."""
    from torch.utils import cpp_extension

    # torch's own choice of directory: TORCH_EXTENSIONS_DIR/<extension>, else its user cache.
    try:
        directory = cpp_extension._get_build_directory(extension, verbose=False)
    except OSError:  # no such build, and no right to make its directory (a read-only image)
        return False
    library = pathlib.Path(directory) / f"{extension}.so"
    try:
        if library.with_suffix(".stamp").read_text() != stamp:
            return False
    except OSError:
        return False
    import torch

    torch.ops.load_library(str(library))
    return True


@functools.cache
def load(name: str) -> bool:
    """Load the kernel ``bpp/kernels/<name>.cpp``, built now if no build of these sources,
    flags and torch is there; False if unavailable.

    A library with a matching stamp is loaded directly: no compiler, no build lock, so the
    processes of a service that start together never wait on each other's build.
    """
    if os.environ.get("BPP_NATIVE", "1") == "0":
        return False
    suffix, arch = _arch_flags()
    extension, cflags = f"bpp_{name}{suffix}", ["-O3", *arch]
    stamp = _stamp(name, cflags)
    try:
        if _load_prebuilt(extension, stamp):
            _log.debug("loaded the built C++ kernel %s", name)
            return True
    except Exception as err:  # a damaged library: the torch path is still right
        _warn_unavailable(name, f"the built library failed to load: {err}")
        return False
    compiler = os.environ.get("CXX", "c++")
    if shutil.which(compiler) is None:
        _warn_unavailable(name, f"no C++ compiler {compiler!r} on PATH, and no built library")
        return False
    try:
        from torch.utils import cpp_extension

        _clear_stale_lock(extension)
        with _ninja_on_path():
            library = cpp_extension.load(
                name=extension,
                sources=[str(_HERE / f"{name}.cpp")],
                extra_cflags=cflags,
                is_python_module=False,
                verbose=False,
            )
        written = pathlib.Path(library).with_suffix(".stamp.tmp")
        written.write_text(stamp)
        os.replace(written, pathlib.Path(library).with_suffix(".stamp"))
    except Exception as err:  # any build failure means "use the torch path"
        # The first compiler diagnostic says more than torch's summary line.
        lines = str(err).strip().splitlines() or [""]
        detail = next((line for line in lines if "error:" in line), lines[0])
        _warn_unavailable(name, f"{type(err).__name__}: {detail.strip()[:300]}")
        return False
    _log.debug("loaded C++ kernel %s", name)
    return True
