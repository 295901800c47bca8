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
