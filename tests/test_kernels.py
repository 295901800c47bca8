"""The C++ kernel loader: which kernels ship, and the fallback when one cannot be built."""

import pytest

from bpp import kernels


def test_shipped_kernels():
    assert kernels.available_kernels() == ["chebyshev", "kent"]


def test_disabled_by_environment(monkeypatch):
    monkeypatch.setenv("BPP_NATIVE", "0")
    # __wrapped__: the uncached loader, so the process-wide result is untouched.
    assert kernels.load.__wrapped__("chebyshev") is False


def test_missing_compiler_warns_and_falls_back(monkeypatch, tmp_path):
    monkeypatch.delenv("BPP_NATIVE", raising=False)
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))  # no prebuilt library there
    with pytest.warns(RuntimeWarning, match=r"no C\+\+ compiler '/nonexistent/c\+\+'.*g\+\+"):
        assert kernels.load.__wrapped__("kent") is False


def test_a_stale_build_lock_is_removed_and_a_fresh_one_kept(tmp_path, monkeypatch):
    import os
    import time

    from bpp import kernels

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    stale = tmp_path / "py311_cpu" / "bpp_x" / "lock"
    stale.parent.mkdir(parents=True)
    stale.touch()
    old = time.time() - 2 * kernels.STALE_LOCK_S
    os.utime(stale, (old, old))
    fresh = tmp_path / "bpp_y" / "lock"
    fresh.parent.mkdir()
    fresh.touch()
    kernels._clear_stale_lock("bpp_x")
    kernels._clear_stale_lock("bpp_y")
    assert not stale.exists() and fresh.exists()


PREBUILT = r"""
import os, warnings
from bpp import kernels
warnings.simplefilter("ignore")
os.environ["CXX"] = "/nonexistent/c++"
print(kernels.load.__wrapped__("kent"))  # no compiler: the built library alone
del os.environ["CXX"]
print(kernels.load.__wrapped__("kent"))  # a compiler, and another process's build lock
"""


def test_a_built_kernel_loads_without_compiler_or_lock_only_if_its_stamp_matches(
    tmp_path, monkeypatch
):
    """As in the runtime image: no compiler, the library and its stamp under
    TORCH_EXTENSIONS_DIR. A stamp of other sources, flags or torch is never loaded. With a
    compiler, a build lock held by another process does not hold up a built kernel (torch's
    builder would wait on it)."""
    import os
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    from torch.utils import cpp_extension

    if not kernels.load("kent"):
        pytest.skip("no C++ compiler here to build the kernel first")
    extension = f"bpp_kent{kernels._arch_flags()[0]}"
    built = Path(cpp_extension._get_build_directory(extension, verbose=False))
    prebuilt = tmp_path / extension
    prebuilt.mkdir()
    for suffix in (".so", ".stamp"):
        shutil.copy(built / f"{extension}{suffix}", prebuilt / f"{extension}{suffix}")
    stamp = prebuilt / f"{extension}.stamp"
    good = stamp.read_text()

    monkeypatch.setenv("TORCH_EXTENSIONS_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", "/nonexistent/c++")
    monkeypatch.delenv("BPP_NATIVE", raising=False)
    stamp.write_text(good.replace("torch ", "torch 0.0.0-other-"))
    with pytest.warns(RuntimeWarning, match="no built library"):
        assert kernels.load.__wrapped__("kent") is False

    stamp.write_text(good)
    (prebuilt / "lock").touch()
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    out = subprocess.run(
        [sys.executable, "-c", PREBUILT], env=env, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", "True"]
