"""Shared test settings."""

import importlib.util
import os

import pytest
import torch


def simulator_missing() -> str | None:
    """Why ManiSkill cannot run here (a missing package or Vulkan device), or None."""
    for module in ("mani_skill", "sapien"):
        if importlib.util.find_spec(module) is None:
            return f"{module} is not installed; install the project's [sim] extra"
    from envs.maniskill.vulkan import VulkanUnavailableError, require_vulkan_device

    try:
        require_vulkan_device()
    except VulkanUnavailableError as err:
        return str(err)
    return None


@pytest.fixture(scope="session")
def simulator() -> None:
    """Skip (outside CI) when the simulator cannot run; in CI a missing one fails the test."""
    reason = simulator_missing()
    if reason is not None and os.environ.get("CI", "").lower() in ("", "false", "0"):
        pytest.skip(f"no simulator: {reason}")


@pytest.fixture(autouse=True)
def _sim_tests_need_the_simulator(request: pytest.FixtureRequest) -> None:
    """Tests marked ``sim`` (ManiSkill on SAPIEN) get the :func:`simulator` check."""
    if request.node.get_closest_marker("sim") is not None:
        request.getfixturevalue("simulator")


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
