"""The C++ kernel loader: which kernels ship, and the fallback when one cannot be built."""

import pytest

from bpp import kernels


def test_shipped_kernels():
    assert kernels.available_kernels() == ["chebyshev", "kent"]


def test_disabled_by_environment(monkeypatch):
    monkeypatch.setenv("BPP_NATIVE", "0")
    # __wrapped__: the uncached loader, so the process-wide result is untouched.
    assert kernels.load.__wrapped__("chebyshev") is False


def test_missing_compiler_warns_and_falls_back(monkeypatch):
    monkeypatch.delenv("BPP_NATIVE", raising=False)
    monkeypatch.setenv("CXX", "/nonexistent/c++")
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
