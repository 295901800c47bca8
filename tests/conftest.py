"""Shared test settings."""

import pytest
import torch


@pytest.fixture(autouse=True)
def one_thread():
    """Small tensors: one thread is fastest and keeps the shared cores free."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def pick_free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port() -> int:
    return pick_free_port()


@pytest.fixture
def procs(tmp_path):
    """Service processes of one test (tests/service_procs.py), all ended at its end."""
    from service_procs import Procs

    p = Procs(tmp_path)
    yield p
    p.close()
